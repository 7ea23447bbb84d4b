"""The paper's protocol: cells that end once every agent has arrived, and the --protocol paper grid."""

import dataclasses

from maicbf_env import compare
from maicbf_env.runner import rollout


def test_until_arrived_ends_the_episode_and_batches_agree():
    opts = {"n_agents": 4, "world": "empty", "max_steps": 3000}
    single = [rollout(opts, "nominal", seed=s, until_arrived=True) for s in (0, 1, 2)]
    assert all(r.metrics["reach_rate"] == 1.0 and r.steps < 3000 for r in single)
    full = rollout(opts, "nominal", seed=0)
    assert full.steps == 3000 and single[0].steps < full.steps
    batch = rollout(opts, "nominal", seed=0, num_envs=3, until_arrived=True)
    for a, b in zip(single, batch):
        assert a.steps == b.steps
        drop = ("controller_ms_per_step", "controller_ms_per_agent_step")
        assert {k: v for k, v in a.metrics.items() if k not in drop} == {
            k: v for k, v in b.metrics.items() if k not in drop
        }


def test_protocol_paper_grid(capsys):
    args = compare.build_parser().parse_args(["--protocol", "paper", "--generalization", "off"])
    grid = compare.grid_from_args(args)
    cells = grid.cells()
    # 9 methods x 3 worlds x 9 sizes x 5 seeds x filter on/off; NN+MPC and the paper's pipeline only
    # filtered (unfiltered, both are ma-icbf's network alone)
    assert len(cells) == 2160
    assert {c.method for c in cells if c.filter_mode == "paper"} == {"ma-icbf[safety=paper]"}
    assert all(c.until_arrived and c.steps is None for c in cells)
    assert {c.n_agents for c in cells} == {4, 8, 16, 32, 64, 128, 256, 512, 1024}
    assert compare.main(["--protocol", "paper", "--generalization", "off", "--dry-run"]) == 0
    assert capsys.readouterr().out.strip().splitlines()[-1] == "2160 cells"


# --------------------------------------------------------------------------- the report from a sweep's folder
import csv
import re
import shutil
from pathlib import Path

import numpy as np
import pytest

from maicbf_env.compare import page as _page

ROOT = Path(__file__).resolve().parents[1]
TINY = [
    "--methods",
    "nominal,greedy",
    "--worlds",
    "empty",
    "--agents",
    "4",
    "--seeds",
    "2",
    "--episode-steps",
    "20",
    "--generalization",
    "off",
    "--no-progress",
    "--no-figures",
]


def _markdown_table(text: str, heading: str) -> list[list[str]]:
    """The rows (cells as strings) of the first table after ``heading``."""
    rest = text[text.index(heading) :].splitlines()[1:]
    block = []
    for line in rest[next(i for i, x in enumerate(rest) if x.startswith("|")) :]:
        if not line.startswith("|"):
            break
        block.append([c.strip() for c in line.strip("|").split("|")])
    assert len(block) >= 3
    return block[2:]  # after the header and the rule


def _mean_worst(text: str) -> tuple[float, float]:
    m = re.fullmatch(r"(-?[\d.]+) \((-?[\d.]+)\)", text)
    assert m, text
    return float(m.group(1)), float(m.group(2))


@pytest.fixture(scope="module")
def tiny_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("tiny") / "run"
    assert compare.main(TINY + ["--out", str(out)]) == 0
    return out


def test_report_from_the_csv_alone_matches_the_csv(tiny_run, tmp_path):
    csv_only = tmp_path / "csv_only"
    csv_only.mkdir()
    shutil.copy(tiny_run / "results.csv", csv_only / "results.csv")
    assert compare.main(["--report", "--out", str(csv_only), "--no-figures"]) == 0
    summary = (csv_only / "summary.md").read_text()
    # the headline table, parsed back, equals the numbers computed here from results.csv
    with open(tiny_run / "results.csv") as f:
        rows = [r for r in csv.DictReader(f) if r["status"] == "ok"]
    assert len(rows) == 8
    table = _markdown_table(summary, "## Headline")
    assert [r[0] for r in table] == ["nominal", "greedy"]
    worst = {"collision_avoidance_pct": min, "input_violations": max, "deadlocks": max, "reach_rate": min}
    tol = {"collision_avoidance_pct": 0.051, "input_violations": 0.051, "deadlocks": 0.051, "reach_rate": 0.0051}
    for line in table:
        method = line[0]
        assert line[1] == "2 / 2"
        for i, metric in enumerate(worst):
            for j, filt in enumerate(("on", "off")):
                vals = [float(r[metric]) for r in rows if r["method"] == method and r["filter"] == filt]
                mean, w = _mean_worst(line[2 + 2 * i + j])
                assert abs(mean - np.mean(vals)) <= tol[metric], (method, metric, filt)
                assert abs(w - worst[metric](vals)) <= tol[metric], (method, metric, filt)
    # every table of the summary is the same from the CSV alone as from the journal
    full = (tiny_run / "summary.md").read_text()
    assert summary[summary.index("## Headline") :] == full[full.index("## Headline") :]
    # the per-world table of one metric, parsed back, equals the CSV too
    coll = _markdown_table(summary, "### Collision avoidance %")
    for line in coll:
        method, filt = line[0], line[1].split()[0]
        vals = [float(r["collision_avoidance_pct"]) for r in rows if r["method"] == method and r["filter"] == filt]
        assert _mean_worst(line[2]) == pytest.approx((np.mean(vals), min(vals)), abs=0.051)


def test_results_page_is_generated_and_deterministic(tiny_run, tmp_path):
    page_a = tmp_path / "a" / "results.md"
    texts = []
    for _ in range(2):
        assert compare.main(["--report", "--out", str(tiny_run), "--no-figures", "--results-page", str(page_a)]) == 0
        texts.append(page_a.read_text())
    a = texts[0]
    assert texts[1] == a  # the same folder gives the same text
    first = a.splitlines()[0]
    assert first.startswith("<!-- generated by `") and "--report" in first and "do not edit" in first
    assert "| code commit | `" in a and "| compute time |" in a and "s of sweep wall time" in a
    assert "not the paper's protocol" in a and "maicbf compare --protocol paper --report" in a
    assert "time histogram is not drawn" in a  # no ma-icbf / nn+mpc pair in this grid: it says so
    # regenerating from the CSV alone gives the same headline and tables as from the journal
    csv_only = tmp_path / "csv_only"
    csv_only.mkdir()
    shutil.copy(tiny_run / "results.csv", csv_only / "results.csv")
    rows, grid, config = _page.load_run(csv_only)
    again = _page.results_page(rows, grid, config, csv_only, page_a, "cmd")
    assert again == _page.results_page(*_page.load_run(csv_only), csv_only, page_a, "cmd")
    assert again[again.index("## Headline") :] == a[a.index("## Headline") :]


def test_readme_block_replaced_between_its_markers(tiny_run, tmp_path):
    readme = tmp_path / "README.md"
    readme.write_text(
        "# x\n\nbefore\n<!-- results-block: generated by `old`; do not edit by hand -->\nold\n"
        "<!-- /results-block -->\nafter\n"
    )
    page = tmp_path / "docs" / "results.md"
    assert (
        compare.main(
            ["--report", "--out", str(tiny_run), "--no-figures", "--results-page", str(page), "--readme", str(readme)]
        )
        == 0
    )
    text = readme.read_text()
    assert text.startswith("# x\n\nbefore\n<!-- results-block: generated by `") and text.endswith("-->\nafter\n")
    assert "old\n" not in text and "| nominal | 2 / 2 |" in text and "(docs/results.md)" in text
    readme.write_text("no markers\n")
    with pytest.raises(SystemExit):
        compare.main(["--report", "--out", str(tiny_run), "--no-figures", "--readme", str(readme)])


def test_report_without_a_run_is_a_clear_error(tmp_path, capsys):
    with pytest.raises(SystemExit) as err:
        compare.main(["--report", "--out", str(tmp_path / "nothing")])
    assert err.value.code == 2
    assert "no cells.jsonl and no results.csv" in capsys.readouterr().err


def test_generalization_table_both_trigger_counts():
    rows = []
    for safety, label in (("mpc-icbf", "ma-icbf[m=4]"), ("paper+backstop", "ma-icbf[m=4,safety=paper+backstop]")):
        for seed, (trig, paper, dead) in enumerate(((10, 3, 1), (20, 5, 2))):
            rows.append(
                dict(
                    method=label,
                    world="maze",
                    n_agents=256,
                    seed=seed,
                    filter="on",
                    safety=safety,
                    status="ok",
                    mpc_icbf_triggers=trig,
                    filter_paper_triggers=paper,
                    deadlocks=dead,
                )
            )
    lines = compare.generalization_markdown(rows)
    assert "| 4 | MA-ICBF + MPC-ICBF filter: triggers / deadlocks | 15 / 1.5 |" in lines
    assert (
        "| 4 | the paper's pipeline + the filter: paper triggers / filter triggers / deadlocks | 4 / 15 / 1.5 |"
        in lines
    )
    assert "| 4 | paper (reported): triggers / deadlocks | 21 / 6 |" in lines
    grid = compare.grid_of_rows(rows)
    assert grid.generalization == (4,) and grid.methods == ()


def test_protocol_generalization_cells_run_both_pipelines():
    grid = compare.Grid(
        methods=("ma-icbf",), worlds=("maze",), agents=(256, 512), seeds=(0,), filters=("on",), generalization=(8,)
    )
    gen = [c for c in grid.cells() if "m=8" in c.method]
    assert sorted((c.method, c.filter_mode, c.n_agents) for c in gen) == [
        ("ma-icbf[m=8,safety=paper+backstop]", "paper+backstop", 256),
        ("ma-icbf[m=8,safety=paper+backstop]", "paper+backstop", 512),
        ("ma-icbf[m=8]", "mpc-icbf", 256),
        ("ma-icbf[m=8]", "mpc-icbf", 512),
    ]


def test_docs_results_page_and_readme_block_are_the_generated_ones():
    """docs/results.md and the README's results block are what the command in the page's first line
    writes from the run folder it names: never edited by hand."""
    text = (ROOT / "docs" / "results.md").read_text()
    m = re.match(r"<!-- generated by `(.*?)` from (.*?)/; do not edit", text)
    assert m, text.splitlines()[0]
    command, out = m.group(1), ROOT / m.group(2)
    rows, grid, config = _page.load_run(out)
    stale = f"docs/results.md or the README's results block is not what the generator writes: run `{command}`"
    assert _page.results_page(rows, grid, config, Path(m.group(2)), Path("docs/results.md"), command) == text, stale
    readme = (ROOT / "README.md").read_text()
    block = _page.readme_block(
        rows, grid, config, Path(m.group(2)), Path("README.md"), Path("docs/results.md"), command
    )
    assert block in readme, stale


def test_time_histogram_finds_the_protocols_step_times(tmp_path):
    # the protocol's cells end when every agent has arrived and their step_ms files carry that mark
    # in the name; the rows do not record it: the MA-ICBF vs NN+MPC histogram must still find them
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from maicbf_env.compare import figures

    rows = []
    (tmp_path / "step_ms").mkdir()
    for method, safety in (("ma-icbf", "mpc-icbf"), ("nn+mpc", "nn+mpc")):
        row = dict(
            method=method, world="maze", n_agents=64, seed=0, filter="on", safety=safety,
            episode_steps="default", status="ok", policy_name="ma-icbf",
        )  # fmt: skip
        cell = dataclasses.replace(figures._cell_of_row(row), until_arrived=True)
        np.save(tmp_path / "step_ms" / f"{cell.slug}.npy", np.full(50, 2.0 if method == "ma-icbf" else 4.0))
        rows.append(row)
    path = figures._time_histogram(tmp_path, rows, plt, matplotlib)
    assert path is not None and path.is_file()
