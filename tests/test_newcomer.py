"""What a newcomer meets first: the CLI's version and help, ``python -m``, the package's
metadata files, lazy submodules without torch, the error texts, progress bars, the demo's pictures,
the README's shape; slow: the README's quickstart in a fresh venv."""

from __future__ import annotations

import os
import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

try:
    import tomllib
except ImportError:  # Python 3.10
    tomllib = pytest.importorskip("tomli")

import maicbf_env
from maicbf_env import cli

ROOT = Path(__file__).resolve().parents[1]


def _run(code: str, *args, env=None, timeout=300) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, *(["-c", code] if code else []), *args],
        capture_output=True,
        text=True,
        timeout=timeout,
        cwd=ROOT,
        env=env,
    )


def _pyproject() -> dict:
    return tomllib.loads((ROOT / "pyproject.toml").read_text())


# --------------------------------------------------------------------------- version, CLI, python -m


def test_version_matches_pyproject():
    assert maicbf_env.__version__ == _pyproject()["project"]["version"] == "0.3.0"


def test_cli_version(capsys):
    with pytest.raises(SystemExit) as exc:
        cli.main(["--version"])
    assert exc.value.code == 0
    assert capsys.readouterr().out.strip() == f"maicbf_env {maicbf_env.__version__}"


def test_python_dash_m_is_the_cli():
    out = subprocess.run(
        [sys.executable, "-m", "maicbf_env", "--version"], capture_output=True, text=True, cwd=ROOT, timeout=120
    )
    assert out.returncode == 0 and out.stdout.strip() == f"maicbf_env {maicbf_env.__version__}"
    helped = subprocess.run(
        [sys.executable, "-m", "maicbf_env", "--help"], capture_output=True, text=True, cwd=ROOT, timeout=120
    )
    assert helped.returncode == 0
    assert "demo" in helped.stdout and "train" in helped.stdout and "python -m maicbf_env" in helped.stdout


def test_console_script_is_declared():
    assert _pyproject()["project"]["scripts"]["maicbf"] == "maicbf_env.cli:main"


def test_demo_help_shows_the_defaults(capsys):
    with pytest.raises(SystemExit):
        cli.main(["demo", "--help"])
    text = " ".join(capsys.readouterr().out.split())  # argparse wraps lines
    for default in ("(default: 256)", "(default: maze)", "(default: 2000)", "(default: 20)", "(default: nominal)"):
        assert default in text, default


def test_cli_docstring_does_not_call_the_demo_the_main_job():
    assert "main job until" not in cli.__doc__
    assert "compare_baselines.py" in cli.__doc__


# --------------------------------------------------------------------------- package files


def test_license_is_mit_as_pyproject_says():
    text = (ROOT / "LICENSE").read_text()
    assert text.startswith("MIT License") and "WITHOUT WARRANTY OF ANY KIND" in text
    assert _pyproject()["project"]["license"] == {"text": "MIT"}


def test_py_typed_is_shipped():
    assert (ROOT / "maicbf_env" / "py.typed").is_file()
    assert "py.typed" in _pyproject()["tool"]["setuptools"]["package-data"]["maicbf_env"]


# --------------------------------------------------------------------------- lazy submodules, no torch


def test_submodules_reachable_after_a_bare_import_without_torch():
    code = (
        "import sys, maicbf_env\n"
        "p, r = maicbf_env.policies, maicbf_env.runner\n"
        "assert callable(p.make) and callable(r.rollout)\n"
        "assert 'policies' in dir(maicbf_env)\n"
        "assert 'torch' not in sys.modules, 'torch imported'\n"
        "print('ok')"
    )
    out = _run(code)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == "ok"


def test_unknown_attribute_is_still_an_attribute_error():
    with pytest.raises(AttributeError, match="no attribute 'polices'"):
        maicbf_env.polices


def test_missing_torch_names_the_learn_extra():
    code = (
        "import sys; sys.modules['torch'] = None\n"  # import torch now fails as if not installed
        "from maicbf_env import policies\n"
        "try:\n"
        "    policies.load('ma-icbf')\n"
        "except ImportError as e:\n"
        "    print(e)\n"
    )
    out = _run(code)
    assert out.returncode == 0, out.stderr
    msg = out.stdout.strip()
    assert len(msg.splitlines()) == 1
    assert "needs torch" in msg and "[learn]" in msg and "pip install 'maicbf_env[learn]'" in msg


def test_other_import_errors_keep_their_message():
    with pytest.raises(ValueError, match="cannot import policy factory 'no_such_module_xyz:f'"):
        maicbf_env.policies.make("no_such_module_xyz:f")


# --------------------------------------------------------------------------- error texts


def test_unknown_keyword_lists_the_valid_options():
    with pytest.raises(ValueError) as exc:
        maicbf_env.parallel_env(nagents=8)
    msg = str(exc.value)
    assert "\n" not in msg
    assert msg.startswith("unknown option 'nagents' (did you mean 'n_agents'?); valid options: n_agents, world,")
    assert "max_steps" in msg and "render_mode" in msg
    assert isinstance(exc.value, TypeError)  # code catching Python's "unexpected keyword" still does


def test_unknown_keywords_several_and_through_swarmconfig_and_aec():
    with pytest.raises(ValueError, match=r"unknown options 'wrld' \(did you mean 'world'\?\), 'zzz';"):
        maicbf_env.SwarmConfig(wrld="maze", zzz=1)
    with pytest.raises(ValueError, match="valid options"):
        maicbf_env.env(n_agent=4)
    with pytest.raises(ValueError, match="unknown world"):  # a bad value: the same kind of one-line error
        maicbf_env.parallel_env(n_agents=4, world="mase")


def test_swarmconfig_still_copies_pickles_and_replaces():
    import copy
    import dataclasses
    import pickle

    c = maicbf_env.SwarmConfig(n_agents=4, world="empty")
    assert pickle.loads(pickle.dumps(c)) == c == copy.deepcopy(c)
    assert dataclasses.replace(c, n_agents=8).n_agents == 8
    with pytest.raises(ValueError, match="unknown option"):
        dataclasses.replace(c, n_agentz=8)


# --------------------------------------------------------------------------- progress bars


def _short(progress, **kw):
    from maicbf_env.runner import rollout

    return rollout({"n_agents": 4, "world": "empty", "max_steps": 30}, "nominal", progress=progress, **kw)


def test_progress_true_shows_a_bar_with_eta(capsys):
    _short(True, label="my run")
    err = capsys.readouterr().err
    assert "my run" in err and ("step/s" in err or "s/step" in err)
    assert re.search(r"\d+/30", err)
    assert "<" in err  # tqdm's elapsed<remaining


def test_progress_false_and_short_auto_runs_print_nothing(capsys, monkeypatch):
    from maicbf_env import runner

    monkeypatch.delenv("MAICBF_PROGRESS", raising=False)
    monkeypatch.setattr(runner, "_interactive", lambda: True)
    _short(False)
    _short(None)  # auto: 30 steps end long before the delay
    assert capsys.readouterr().err == ""


def test_progress_auto_shows_once_an_episode_runs_long(capsys, monkeypatch):
    from maicbf_env import runner

    monkeypatch.delenv("MAICBF_PROGRESS", raising=False)
    monkeypatch.setattr(runner, "_interactive", lambda: True)  # as in a terminal
    assert runner._progress_mode(None) == (True, runner.PROGRESS_DELAY_S)
    monkeypatch.setattr(runner, "PROGRESS_DELAY_S", 0.0)
    _short(None)
    assert "/30" in capsys.readouterr().err
    monkeypatch.setenv("MAICBF_PROGRESS", "0")
    assert runner._progress_mode(None) == (False, 0.0)
    monkeypatch.setenv("MAICBF_PROGRESS", "1")
    assert runner._progress_mode(None) == (True, 0.0)
    assert runner._progress_mode(False) == (False, 0.0)  # an explicit argument beats the variable


def test_progress_env_variable_shows_the_bar(capsys, monkeypatch):
    monkeypatch.setenv("MAICBF_PROGRESS", "1")
    _short(None)
    assert "/30" in capsys.readouterr().err


def test_progress_rejects_other_types():
    with pytest.raises(TypeError, match="progress must be True, False or None"):
        _short("yes")


def test_pool_workers_stay_quiet_by_default():
    import multiprocessing

    ctx = multiprocessing.get_context("spawn")
    with ctx.Pool(1) as pool:
        assert pool.apply(_worker_progress_mode) == (False, pytest.approx(3.0))


def test_no_bar_by_default_when_stderr_is_not_a_terminal(monkeypatch):
    from maicbf_env import runner

    monkeypatch.delenv("MAICBF_PROGRESS", raising=False)
    monkeypatch.setattr(sys, "stderr", open(os.devnull, "w"))  # a log file
    try:
        assert runner._progress_mode(None)[0] is ("ipykernel" in sys.modules)
    finally:
        sys.stderr.close()


def _worker_progress_mode():
    os.environ.pop("MAICBF_PROGRESS", None)
    from maicbf_env import runner

    return runner._progress_mode(None)


# --------------------------------------------------------------------------- the demo's pictures

GOLD = np.array([235, 170, 0])
MAGENTA = np.array([200, 0, 200])


def _colour_px(frame, rgb, tol=30):
    return int((np.abs(frame.astype(int) - rgb).max(axis=-1) < tol).sum())


def _frames(filtered: bool, n=16, steps=40):
    from maicbf_env.wrappers import ICBFSafetyWrapper

    env = maicbf_env.parallel_env(n_agents=n, world="empty", area_size=3.0, max_steps=steps, render_mode="rgb_array")
    if filtered:
        env = ICBFSafetyWrapper(env)
    base = env.unwrapped
    pol = maicbf_env.policies.make("greedy", env, scale=2.0)
    pol.reset(n, 0)
    obs_d, _ = env.reset(seed=0)
    obs = np.stack([obs_d[a] for a in base.possible_agents])
    frames = [base.render()]
    for _ in range(steps):
        res = env.step_array(pol.act(obs)) if filtered else base.step_array(pol.act(obs))
        obs = res.obs
        if base.swarm.t % 10 == 0:
            frames.append(base.render())
    text = base._renderer._text.get_text()
    env.close()
    return frames, text


def test_demo_frames_mark_the_filter_and_count_it():
    frames, text = _frames(True)
    marked = sum(_colour_px(f, GOLD) + _colour_px(f, MAGENTA) for f in frames[1:])
    assert marked > 0, "a dense greedy swarm must show the filter's marks"
    m = re.search(r"filter on: ([\d,]+) commands modified, ([\d,]+) backups", text)
    assert m and int(m.group(1).replace(",", "")) > 0
    assert "step" in text and "collided so far: 0 agents" in text


def test_unfiltered_frames_have_no_marks_and_the_same_shape():
    frames_off, text_off = _frames(False)
    frames_on, _ = _frames(True)
    assert frames_off[0].shape == frames_on[0].shape  # the demo puts them side by side
    map_rows = slice(60, frames_off[0].shape[0] - 60)  # the map between the header and the legend
    assert all(_colour_px(f[map_rows], GOLD) == 0 and _colour_px(f[map_rows], MAGENTA) == 0 for f in frames_off)
    assert "filter off" in text_off


def test_title_is_kept_off_the_map():
    from maicbf_env.render import SwarmRenderer

    plain = SwarmRenderer((0, 0, 10, 10), np.zeros((0, 4)), 0.1, size_px=200)
    r = SwarmRenderer(
        (0, 0, 10, 10),
        np.zeros((0, 4)),
        0.1,
        size_px=200,
        title="a long title " * 3,
        header=3,
        legend=True,
        filter_legend=True,
    )
    far = np.array([[9.0, 1.0]])
    base = plain.frame(far, far)  # an empty map of the same size
    img = r.frame(far, far, step=5, text="t = 0.2 s\nfilter off")
    header_px = img.shape[0] - 200 - 44
    assert header_px > 0
    np.testing.assert_array_equal(img[header_px : header_px + 200], base)  # the map: not one pixel of text
    assert (img[:header_px] < 128).any()  # the text is in the header
    plain.close()
    r.close()


def test_cli_demo_writes_the_picture(tmp_path, capsys):
    assert (
        cli.main(
            [
                "demo",
                "--n-agents",
                "4",
                "--world",
                "empty",
                "--steps",
                "30",
                "--frame-every",
                "10",
                "--out",
                str(tmp_path),
                "--quiet",
            ]
        )
        == 0
    )
    out = capsys.readouterr().out
    png = tmp_path / "demo_empty_4_side_by_side.png"
    assert png.is_file() and f"picture: {png}" in out
    import imageio.v3 as iio

    assert iio.imread(png).ndim == 3


# --------------------------------------------------------------------------- README, CHANGELOG

SETUP_COMMANDS = (
    'python3 -m venv .venv && . .venv/bin/activate && pip install torch==2.13.0 && pip install -e ".[test]" '
    "&& python examples/compare_baselines.py --quick",
    'python3 -m venv .venv && . .venv/bin/activate && pip install torch==2.13.0 && pip install -e ".[test]" '
    "&& python -m pytest -q",
)


def test_readme_is_a_users_document():
    text = (ROOT / "README.md").read_text()
    lines = text.splitlines()
    assert len(lines) <= 200
    quick, setup = text.index("## Quickstart"), text.index("## Set-up")
    assert quick < setup < text.index("## Usage")
    for cmd in SETUP_COMMANDS:
        assert cmd in lines, cmd
    # one table and one figure: the results block, generated from a sweep (test_protocol.py checks it);
    # every other result table lives in the docs
    begin, end = text.index("<!-- results-block: "), text.index("<!-- /results-block -->")
    assert "| method |" not in text[:begin] + text[end:]
    assert "| method |" in text[begin:end] and "](docs/results.md)" in text[begin:end] and "![" in text[begin:end]
    assert "2026-12-23" in text and "2 CPU cores" in text
    assert (ROOT / "docs" / "img" / "quickstart_maze_32.png").is_file()


def test_changelog_versions():
    text = (ROOT / "CHANGELOG.md").read_text()
    heads = re.findall(r"^## (\d+\.\d+\.\d+)", text, re.M)
    assert heads == ["0.4.0", "0.3.0", "0.2.0", "0.1.0"]
    assert "## 0.4.0 (unreleased)" in text


def test_readme_links_resolve():
    for doc in [ROOT / "README.md", *(ROOT / "docs").glob("*.md")]:
        for target in re.findall(r"\]\(([^)#\s]+)\)", doc.read_text()):
            if "://" in target:
                continue
            assert (doc.parent / target).exists(), f"{doc.name}: broken link {target}"


# --------------------------------------------------------------------------- the quickstart, fresh venv


@pytest.mark.slow
def test_quickstart_in_a_fresh_venv(tmp_path):
    """The README's quickstart as written, in a new venv without torch (pip's cache makes it quick)."""
    block = re.search(r"## Quickstart.*?```bash\n(.*?)```", (ROOT / "README.md").read_text(), re.S).group(1)
    commands = [ln for ln in block.splitlines() if ln.strip()]
    assert commands[0].startswith("python3 -m venv .venv") and commands[1].startswith("maicbf demo")
    venv = tmp_path / ".venv"
    subprocess.run([sys.executable, "-m", "venv", str(venv)], check=True, timeout=300)
    pip = subprocess.run(
        [str(venv / "bin" / "pip"), "install", "-q", "-e", str(ROOT)], capture_output=True, text=True, timeout=900
    )
    assert pip.returncode == 0, pip.stderr[-2000:]
    env = {k: v for k, v in os.environ.items() if k != "VIRTUAL_ENV"}
    env["PATH"] = f"{venv / 'bin'}{os.pathsep}{env.get('PATH', '')}"
    demo = subprocess.run(commands[1].split(), capture_output=True, text=True, timeout=900, cwd=tmp_path, env=env)
    assert demo.returncode == 0, demo.stderr[-2000:]
    assert "| collision_avoidance_pct |" in demo.stdout
    assert (tmp_path / "quickstart" / "demo_maze_32_side_by_side.png").is_file()
    no_torch = subprocess.run([str(venv / "bin" / "python"), "-c", "import torch"], capture_output=True)
    assert no_torch.returncode != 0, "the quickstart must not need torch"
