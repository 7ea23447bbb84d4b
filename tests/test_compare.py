"""The comparison sweep (maicbf_env.compare, examples/compare_baselines.py): files, resume, failures,
determinism, backends, CLI validation."""

import csv
import json
import subprocess
import sys

import numpy as np
import pytest

import maicbf_env.compare as compare
from maicbf_env import policies
from maicbf_env.compare import TIMING_COLS, Cell, Grid, main, parse_method, read_journal, run_cell, run_sweep

QUIET = dict(progress=False, log=lambda *a, **k: None)
TINY = dict(
    methods=("nominal", "greedy[scale=2.0]"),
    worlds=("empty", "maze"),
    agents=(4, 8),
    seeds=(0,),
    filters=("on", "off"),
    steps=15,
)


def read_csv(path):
    with open(path, newline="") as f:
        return list(csv.DictReader(f))


def comparable(rows):
    """Rows without the wall-clock columns, keyed by cell."""
    return {
        (r["method"], r["world"], r["n_agents"], r["seed"], r["filter"]): {
            k: v for k, v in r.items() if k not in TIMING_COLS
        }
        for r in rows
    }


class Boom(policies.PolicyBase):
    """A method that fails after a few steps (a bug in someone's policy)."""

    name = "boom"

    def __init__(self, env, after=3):
        self.after, self.t = after, 0

    def reset(self, n_agents, seed=None):
        self.t = 0

    def act(self, obs):
        self.t += 1
        if self.t > self.after:
            raise RuntimeError("boom at step %d" % self.t)
        return np.zeros((len(obs), 3))


def boom_factory(env, **kw):
    return Boom(env, **kw)


@pytest.fixture(scope="module")
def tiny_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("tiny")
    rows = run_sweep(Grid(**TINY), out, **QUIET)
    return out, rows


def test_tiny_sweep_writes_every_file_with_a_row_per_cell(tiny_run):
    out, rows = tiny_run
    grid = Grid(**TINY)
    cells = grid.cells()
    assert len(cells) == 2 * 2 * 2 * 1 * 2 == len(rows)
    csv_rows = read_csv(out / "results.csv")
    assert len(csv_rows) == len(cells)
    assert {(r["method"], r["world"], int(r["n_agents"]), int(r["seed"]), r["filter"]) for r in csv_rows} == {
        (c.method, c.world, c.n_agents, c.seed, c.filter) for c in cells
    }
    cols = list(csv_rows[0])
    for col in [
        "method",
        "world",
        "n_agents",
        "seed",
        "filter",
        "safety",
        "status",
        "error",
        "collision_avoidance_pct",
        "deadlocks",
        "input_violations",
        "reach_rate",
        "success_rate",
        "mpc_icbf_triggers",
        "controller_ms_per_step",
        "controller_ms_per_agent",
        "policy_ms_per_step",
        "filter_ms_per_step",
        "filter_mpc_icbf_triggers",
        "filter_backup",
        "filter_exact_qp",
        "min_agent_distance",
    ]:
        assert col in cols, col
    assert all(r["status"] == "ok" for r in csv_rows)
    assert {r["safety"] for r in csv_rows if r["filter"] == "on"} == {"mpc-icbf"}
    assert all(r["filter_mpc_icbf_triggers"] == "" for r in csv_rows if r["filter"] == "off")
    assert all(int(r["steps"]) == 15 for r in csv_rows)
    js = json.loads((out / "results.json").read_text())
    assert len(js) == len(cells) and set(js[0]) <= set(cols)
    # the journal: one line per finished cell
    assert len((out / "cells.jsonl").read_text().splitlines()) == len(cells)
    assert len(read_journal(out / "cells.jsonl")) == len(cells)
    md = (out / "summary.md").read_text()
    assert "mean (worst)" in md and "(1 seed;" in md and "## World `maze`" in md and "## World `empty`" in md
    assert "| greedy[scale=2.0] | off |" in md and "| nominal | on (mpc-icbf) |" in md
    for metric in compare.FIGURES:
        assert (out / f"compare_{metric}.png").stat().st_size > 1000
    cfg = json.loads((out / "config.json").read_text())
    assert cfg["grid"]["methods"] == ["nominal", "greedy[scale=2.0]"] and cfg["runs"][-1]["cells_to_run"] == 16
    assert len(list((out / "step_ms").glob("*.npy"))) == len(cells)


def test_filtered_nominal_is_safe_and_greedy_unfiltered_violates(tiny_run):
    _, rows = tiny_run
    for r in rows:
        if r["filter"] == "on":
            assert r["collision_avoidance_pct"] == 100.0 and r["input_violations"] == 0
        if r["method"] == "greedy[scale=2.0]" and r["filter"] == "off":
            assert r["input_violations"] == r["n_agents"]  # bang-bang beyond the limits, every agent


def test_resume_never_recomputes_a_finished_cell(tmp_path, monkeypatch):
    grid = Grid(**{**TINY, "worlds": ("empty",), "filters": ("off",)})
    calls = []
    real = compare.cell.run_cell

    def counting(cell, **kw):
        calls.append(cell.key)
        if len(calls) == 3:
            raise KeyboardInterrupt  # the user stops the sweep mid-grid
        return real(cell, **kw)

    monkeypatch.setattr(compare.cell, "run_cell", counting)
    with pytest.raises(KeyboardInterrupt):
        run_sweep(grid, tmp_path, **QUIET)
    assert len(read_journal(tmp_path / "cells.jsonl")) == 2
    with open(tmp_path / "cells.jsonl", "ab") as f:
        f.write(b'{"key": "torn li')  # a kill mid-write leaves a torn last line: skipped on read
    first = list(calls[:2])
    calls.clear()
    monkeypatch.setattr(compare.cell, "run_cell", lambda cell, **kw: (calls.append(cell.key), real(cell, **kw))[1])
    rows = run_sweep(grid, tmp_path, **QUIET)
    assert not set(first) & set(calls)  # the two finished cells were not run again
    assert len(calls) == len(grid.cells()) - 2 and len(rows) == len(grid.cells())
    calls.clear()
    run_sweep(grid, tmp_path, **QUIET)  # everything finished: nothing runs
    assert calls == []
    # a bigger grid runs only the new cells
    run_sweep(Grid(**{**TINY, "worlds": ("empty",), "filters": ("off",), "seeds": (0, 1)}), tmp_path, **QUIET)
    assert len(calls) == len(grid.cells()) and all(k.split("|")[3] == "1" for k in calls)


SUB = {**TINY, "worlds": ("maze",), "agents": (8,)}  # 4 cells of the tiny sweep


def subset(rows, grid):
    keys = {(c.method, c.world, str(c.n_agents), str(c.seed), c.filter) for c in grid.cells()}
    return {k: v for k, v in comparable(rows).items() if k in keys}


def test_resumed_sweep_gives_the_uninterrupted_csv(tmp_path, tiny_run, monkeypatch):
    out, _ = tiny_run
    real = compare.cell.run_cell
    n = []

    def stop_after_two(cell, **kw):
        n.append(1)
        if len(n) > 2:
            raise KeyboardInterrupt
        return real(cell, **kw)

    monkeypatch.setattr(compare.cell, "run_cell", stop_after_two)
    with pytest.raises(KeyboardInterrupt):
        run_sweep(Grid(**SUB), tmp_path, **QUIET)
    monkeypatch.setattr(compare.cell, "run_cell", real)
    run_sweep(Grid(**SUB), tmp_path, **QUIET)
    got = comparable(read_csv(tmp_path / "results.csv"))
    assert len(got) == 4 and got == subset(read_csv(out / "results.csv"), Grid(**SUB))


def test_a_method_that_raises_is_recorded_and_the_sweep_goes_on(tmp_path):
    policies.register("boom-test", boom_factory, overwrite=True)
    grid = Grid(
        methods=("boom-test", "nominal", "no_such_module.sub:factory"),
        worlds=("empty",),
        agents=(4,),
        seeds=(0,),
        filters=("on", "off"),
        steps=10,
    )
    rows = run_sweep(grid, tmp_path, **QUIET)
    by = {(r["method"], r["filter"]): r for r in rows}
    assert len(rows) == 6
    assert by[("boom-test", "on")]["status"] == "error" and "boom at step 4" in by[("boom-test", "on")]["error"]
    assert "no_such_module" in by[("no_such_module.sub:factory", "off")]["error"]
    assert by[("nominal", "on")]["status"] == "ok" and by[("nominal", "off")]["status"] == "ok"
    md = (tmp_path / "summary.md").read_text()
    assert "## Failed cells" in md and "boom-test" in md
    csv_rows = read_csv(tmp_path / "results.csv")
    assert [r["status"] for r in csv_rows].count("error") == 4
    # errors are retried on the next start (they are usually a missing module, since installed) ...
    rec = read_journal(tmp_path / "cells.jsonl")
    assert sum(r["row"]["status"] == "error" for r in rec.values()) == 4
    policies.register("boom-test", lambda env, **kw: Boom(env, after=10**6), overwrite=True)
    rows = run_sweep(grid, tmp_path, **QUIET)
    assert {(r["method"], r["status"]) for r in rows if r["method"] == "boom-test"} == {("boom-test", "ok")}


def test_same_cell_same_row_timings_aside():
    spec = parse_method("nominal")
    cell = Cell("nominal", "paper_maze", 6, 3, "on", 25, spec.policy, spec.filter_mode)
    a, b = run_cell(cell)["row"], run_cell(cell.as_dict())["row"]
    assert a["status"] == "ok"
    assert {k: v for k, v in a.items() if k not in TIMING_COLS} == {k: v for k, v in b.items() if k not in TIMING_COLS}


def test_method_specs_and_duplicates():
    assert parse_method("nn+mpc").policy == "ma-icbf" and parse_method("nn+mpc").filter_mode == "nn+mpc"
    assert parse_method("ma-icbf[m=4]").kwargs == {"m": 4}
    assert parse_method("nominal[safety=nn+mpc]").off_duplicate_of == "nominal"
    assert parse_method("maicbf_env.baselines.simple_policies:NominalPolicy").policy.endswith(":NominalPolicy")
    with pytest.raises(ValueError, match="unknown method"):
        parse_method("no-such-method")
    with pytest.raises(ValueError, match="safety"):
        parse_method("nominal[safety=cbf]")
    grid = Grid(methods=("ma-icbf", "nn+mpc"), worlds=("maze",), agents=(4,), seeds=(0, 1))
    cells = grid.cells()
    assert not [c for c in cells if c.method == "nn+mpc" and c.filter == "off"]  # = ma-icbf off
    assert len(cells) == 2 * 2 + 2
    assert any("not run twice" in s for s in grid.skipped())
    # the learned methods load the checkpoint of the world (the paper's maze: the maze one)
    c = next(c for c in Grid(methods=("mappo",), worlds=("paper_maze",), agents=(4,), seeds=(0,)).cells())
    row = run_cell(c)["row"]
    assert row["status"] == "error" or json.loads(row["policy_kwargs"])["world"] == "maze"


@pytest.mark.parametrize(
    "argv, msg",
    [
        (["--agents", "0"], "positive integer"),
        (["--agents", "4..x"], "positive integer"),
        (["--agents", "64..4"], "backwards"),
        (["--seeds", "0"], "positive integer"),
        (["--seeds", "2.5"], "positive integer"),
        (["--episode-steps", "-1"], "positive integer"),
        (["--workers", "0"], "positive integer"),
        (["--first-seed", "-1"], "non-negative"),
        (["--filter", "maybe"], "on, off"),
        (["--worlds", "moon"], "unknown world"),
        (["--methods", "nope"], "unknown method"),
        (["--gif", "nominal/maze/4"], "METHOD/WORLD/N/SEED"),
        (["--gif", "nominal/maze/4/0/half"], "on or off"),
        (["--register", "x"], "NAME=package.module:factory"),
        (["--address", "auto"], "needs --backend ray"),
        (["--backend", "spark"], "invalid choice"),
        (["--ray-runtime-env", "{bad", "--backend", "ray"], "JSON"),
        (["--generalization", "four"], "positive integer"),
    ],
)
def test_cli_rejects_bad_values_with_one_line(argv, msg, capsys):
    with pytest.raises(SystemExit) as e:
        main(argv + ["--dry-run"])
    assert e.value.code == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert msg in err[-1] and "Traceback" not in "\n".join(err)


def test_cli_dry_run_and_quick_grid(capsys):
    assert main(["--quick", "--dry-run", "--generalization", "off"]) == 0
    out = capsys.readouterr().out.strip().splitlines()
    n = int(out[-1].split()[0])
    assert n == len(out) - 1 and n > 0
    assert {line.split("|")[1] for line in out[:-1]} == {"empty", "maze", "paper_maze"}
    assert {line.split("|")[5] for line in out[:-1]} == {str(compare.QUICK["steps"])}
    assert main(["--agents", "4..32", "--methods", "nominal", "--worlds", "empty", "--seeds", "1", "--dry-run"]) == 0
    assert capsys.readouterr().out.strip().splitlines()[-1] == "8 cells"  # 4 sizes x 2 filters
    g = compare.grid_from_args(compare.build_parser().parse_args(["--agents", "4..32", "--methods", "nominal"]))
    assert g.agents == (4, 8, 16, 32)


def test_cli_end_to_end_with_a_gif(tmp_path, capsys):
    code = main(
        [
            "--methods",
            "nominal",
            "--worlds",
            "paper_maze",
            "--agents",
            "4",
            "--seeds",
            "1",
            "--filter",
            "on",
            "--episode-steps",
            "12",
            "--out",
            str(tmp_path),
            "--no-progress",
            "--gif",
            "nominal/paper_maze/4/0/on",
        ]
    )
    assert code == 0
    assert (tmp_path / "gif_nominal__paper_maze__4__0__on__12.gif").stat().st_size > 1000
    assert "Collision avoidance %" in capsys.readouterr().out


def test_importing_and_running_simple_methods_does_not_import_torch():
    code = (
        "import sys, maicbf_env.compare as c\n"
        "cell = c.Grid(methods=('nominal',), worlds=('maze',), agents=(4,), seeds=(0,), steps=5).cells()[0]\n"
        "assert c.run_cell(cell)['row']['status'] == 'ok'\n"
        "print('torch' in sys.modules)\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == "False"


def test_local_worker_processes_match_in_process(tmp_path, tiny_run):
    out, _ = tiny_run
    run_sweep(Grid(**SUB), tmp_path, workers=2, **QUIET)
    got = comparable(read_csv(tmp_path / "results.csv"))
    assert len(got) == 4 and got == subset(read_csv(out / "results.csv"), Grid(**SUB))


def test_ray_backend_matches_local(tmp_path, tiny_run):
    pytest.importorskip("ray", reason='Ray is an optional extra: pip install -e ".[ray]"')
    out, _ = tiny_run
    run_sweep(Grid(**TINY), tmp_path, backend="ray", workers=2, **QUIET)
    assert comparable(read_csv(tmp_path / "results.csv")) == comparable(read_csv(out / "results.csv"))


def test_maicbf_compare_is_the_example_script(capsys):
    from maicbf_env.cli import main as maicbf_main

    argv = ["--methods", "nominal", "--worlds", "empty", "--agents", "4,8", "--seeds", "2", "--dry-run"]
    assert maicbf_main(["compare", *argv]) == 0
    via_cli = capsys.readouterr().out
    assert main(argv) == 0
    assert capsys.readouterr().out == via_cli and via_cli.strip().endswith("8 cells")
    with pytest.raises(SystemExit) as e:
        maicbf_main(["compare", "--help"])
    assert e.value.code == 0 and capsys.readouterr().out.startswith("usage: maicbf compare")


def test_figure_offsets_keep_equal_lines_apart():
    from maicbf_env.compare.figures import x_offsets

    shift = x_offsets(list(compare.DEFAULT_METHODS))
    xs = sorted(shift.values())
    assert len(set(xs)) == 2 * len(compare.DEFAULT_METHODS)  # every (method, filter) line at its own x
    assert 2**-0.3 < xs[0] and xs[-1] < 2**0.3  # within a third of an octave of N: ticks still read


def test_a_changed_checkpoint_reruns_its_finished_cells(tmp_path, monkeypatch):
    # the journal records each learned cell's checkpoint fingerprint; a cell whose checkpoint file
    # has changed since (retrained, or a world's checkpoint added) is run again, the others are not
    ckpt = tmp_path / "ckpts"
    ckpt.mkdir()
    for name in ("macbf_empty.pt", "macbf_maze.pt"):
        (ckpt / name).write_bytes(b"weights-v1 " + name.encode())
    monkeypatch.setattr(compare.cell, "CHECKPOINTS", ckpt)  # what is fingerprinted (the policy loads the shipped one)
    grid = Grid(
        methods=("macbf", "nominal"), worlds=("empty", "maze"), agents=(4,), seeds=(0,), filters=("off",), steps=5
    )
    calls = []
    real = compare.cell.run_cell
    monkeypatch.setattr(compare.cell, "run_cell", lambda cell, **kw: (calls.append(cell.key), real(cell, **kw))[1])
    rows = run_sweep(grid, tmp_path / "out", figures=False, **QUIET)
    assert len(calls) == 4 and all(r["status"] == "ok" for r in rows)
    assert {r["method"]: bool(r.get("checkpoint_sha256")) for r in rows} == {"macbf": True, "nominal": False}
    calls.clear()
    run_sweep(grid, tmp_path / "out", figures=False, **QUIET)
    assert calls == []
    (ckpt / "macbf_maze.pt").write_bytes(b"weights-v2")  # the maze checkpoint retrained
    run_sweep(grid, tmp_path / "out", figures=False, **QUIET)
    assert [k.split("|")[:2] for k in calls] == [["macbf", "maze"]]
    calls.clear()
    (ckpt / "macbf_maze_extra.pt").write_bytes(b"")  # another file the maze cells could load
    run_sweep(grid, tmp_path / "out", figures=False, **QUIET)
    assert [k.split("|")[:2] for k in calls] == [["macbf", "maze"]]
    assert compare.cell.checkpoint_sha256(next(c for c in grid.cells() if c.method == "nominal")) == ""
