"""Every ```python block of README.md and docs/*.md runs, so no documented snippet can rot.

Each block is one test (``test_snippet[README.md:L42]``), run on its own in a fresh namespace with the
working directory a temporary folder (what a snippet writes lands there) and ``examples/`` on
``sys.path`` (``from benchmarl_task import ...``). A block must therefore be whole: its own imports,
its own small sizes (an explicit ``max_steps``, few agents), so that it runs in seconds.

An HTML comment on the line just above the fence says how a block runs (docs/README: "Documented
snippets"); the markers, alone or joined by commas:

    <!-- snippet: slow -->                 runs with the slow tests only (``pytest -m slow``)
    <!-- snippet: needs torchrl, ray -->   skipped (with the reason) where a module is missing
    <!-- snippet: not run: <reason> -->    never executed (shown in the skip reason)

A block with no marker runs in the default test set. ``test_every_marker_is_known`` keeps the
markers honest (an unknown one is a failure, not a silent skip).
"""

from __future__ import annotations

import importlib.util
import re
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
DOC_FILES = [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md"))]
MARKER = re.compile(r"^\s*<!--\s*snippet:\s*(?P<body>.*?)\s*-->\s*$")
FENCE = re.compile(r"^(?P<indent>\s*)```(?P<lang>[\w+-]*)\s*$")


def extract_blocks(path: Path) -> list[dict]:
    """The fenced blocks of a Markdown file: language, first code line, code, markers above it."""
    lines = path.read_text(encoding="utf-8").splitlines()
    blocks, i = [], 0
    while i < len(lines):
        m = FENCE.match(lines[i])
        if not m:
            i += 1
            continue
        start, lang, indent = i, m.group("lang"), len(m.group("indent"))
        j = i + 1
        while j < len(lines) and not re.match(r"^\s*```\s*$", lines[j]):
            j += 1
        body = "\n".join(ln[indent:] if ln[:indent].isspace() else ln for ln in lines[start + 1 : j])
        k = start - 1
        while k >= 0 and not lines[k].strip():  # the marker may be separated by blank lines
            k -= 1
        mm = MARKER.match(lines[k]) if k >= 0 else None
        blocks.append(
            {"lang": lang, "line": start + 2, "code": body, "marker": mm.group("body") if mm else None, "file": path}
        )
        i = j + 1
    return blocks


def parse_marker(marker: str | None) -> dict:
    """``"slow, needs torchrl"`` -> {"slow": True, "needs": ["torchrl"], "not_run": None, "unknown": []}."""
    out = {"slow": False, "needs": [], "not_run": None, "unknown": []}
    if not marker:
        return out
    nr = re.search(r"not run:\s*(.+)$", marker)
    if nr:
        out["not_run"] = nr.group(1).strip()
        marker = marker[: nr.start()]
    parts = [p.strip() for p in marker.split(",") if p.strip()]
    in_needs = False  # "needs a, b": the names after "needs" up to the next keyword
    for p in parts:
        if p == "slow":
            out["slow"], in_needs = True, False
        elif p.startswith("needs "):
            out["needs"].append(p[6:].strip())
            in_needs = True
        elif in_needs and re.fullmatch(r"[\w.]+", p):
            out["needs"].append(p)
        else:
            out["unknown"].append(p)
    return out


def python_blocks() -> list:
    params = []
    for path in DOC_FILES:
        for b in extract_blocks(path):
            if b["lang"] != "python":
                continue
            spec = parse_marker(b["marker"])
            marks = [pytest.mark.slow] if spec["slow"] else []
            name = f"{path.relative_to(ROOT)}:L{b['line']}"
            params.append(pytest.param(b, spec, id=name, marks=marks))
    return params


@pytest.mark.parametrize(("block", "spec"), python_blocks())
def test_snippet(block, spec, tmp_path, monkeypatch):
    if spec["not_run"]:
        pytest.skip(f"marked not run: {spec['not_run']}")
    for module in spec["needs"]:
        if importlib.util.find_spec(module) is None:
            pytest.skip(f"needs {module} (not installed here)")
    monkeypatch.chdir(tmp_path)
    monkeypatch.syspath_prepend(str(ROOT / "examples"))
    monkeypatch.setenv("MAICBF_PROGRESS", "0")  # no progress bars in the test log
    code = compile(block["code"], f"{block['file'].name}:{block['line']}", "exec")
    namespace = {"__name__": "__snippet__"}
    try:
        exec(code, namespace)
    finally:
        for obj in list(namespace.values()):  # envs the snippet left open (renderers, figures)
            close = getattr(obj, "close", None)
            if callable(close) and type(obj).__module__.startswith("maicbf_env"):
                try:
                    close()
                except Exception:
                    pass


def test_every_marker_is_known():
    """A misspelt marker must fail here, not silently change how a block runs."""
    bad = []
    for path in DOC_FILES:
        lines = path.read_text(encoding="utf-8").splitlines()
        for n, ln in enumerate(lines, 1):
            m = MARKER.match(ln)
            if m and parse_marker(m.group("body"))["unknown"]:
                bad.append(f"{path.name}:{n}: {ln.strip()}")
            elif ln.lstrip().startswith("<!--") and "snippet" in ln and not m:
                bad.append(f"{path.name}:{n}: malformed: {ln.strip()}")
    assert not bad, "unknown snippet markers:\n" + "\n".join(bad)


def test_markers_sit_on_python_blocks():
    """Each marker is followed by a ```python block (a marker above prose does nothing)."""
    for path in DOC_FILES:
        lines = path.read_text(encoding="utf-8").splitlines()
        for n, ln in enumerate(lines):
            if MARKER.match(ln):
                k = n + 1
                while k < len(lines) and not lines[k].strip():
                    k += 1
                assert k < len(lines) and FENCE.match(lines[k]) and FENCE.match(lines[k]).group("lang") == "python", (
                    f"{path.name}:{n + 1}: a snippet marker must sit just above a ```python block"
                )


def test_there_are_snippets_and_the_default_set_runs_most():
    blocks = [b for p in DOC_FILES for b in extract_blocks(p) if b["lang"] == "python"]
    assert len(blocks) >= 5
    readme = [b for b in extract_blocks(ROOT / "README.md") if b["lang"] == "python"]
    assert readme and all(parse_marker(b["marker"])["not_run"] is None for b in readme), (
        "every README python block runs"
    )


def test_parse_marker():
    assert parse_marker(None) == {"slow": False, "needs": [], "not_run": None, "unknown": []}
    assert parse_marker("slow")["slow"]
    assert parse_marker("needs torchrl")["needs"] == ["torchrl"]
    assert parse_marker("slow, needs benchmarl, torch_geometric")["needs"] == ["benchmarl", "torch_geometric"]
    assert parse_marker("not run: starts a Ray cluster")["not_run"] == "starts a Ray cluster"
    assert parse_marker("sloww")["unknown"] == ["sloww"]


if __name__ == "__main__":  # list the blocks and how each runs
    for p in python_blocks():
        b, spec = p.values
        print(p.id, "slow" if spec["slow"] else "", spec["needs"] or "", spec["not_run"] or "")
