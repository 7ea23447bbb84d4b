"""Deadlocks, reach and safety of the nominal controller through ICBFSafetyWrapper (the liveness table).

Scenarios: ``antipodal`` swaps (the classic crossing deadlock test, empty world) and random starts and
goals in the worlds ``empty``, ``maze`` (perfect maze) and ``paper_maze`` (MA-CBF's blocks).  Every
cell (scenario, N, momentum, seed) is one episode; results are appended to a JSON-lines file as each
episode ends, so an interrupted run resumes where it stopped (``--resume``, on by default).

Two deadlock counts, both "at the end of the episode" and "ever":
* ``deadlocks``: the project's definition (``maicbf_env.metrics``): away from the goal and slower than
  0.01 m/s for 40 consecutive steps;
* ``deadlocks_authors``: the MA-ICBF authors' public code: away from the goal with ||u_xy|| < 0.01
  (the applied horizontal command) for 6 consecutive steps; the paper's 7 and 22 were counted so.

An episode stops early once every agent is at its goal (``--no-early-stop`` runs to max_steps): from
then on the nominal controller holds every agent at its goal and nobody moves, so the metrics at the
end equal those at that step (reach 1.0, no deadlock); ``steps`` records where it stopped.

    python benchmarks/bench_deadlock.py --worlds maze empty paper_maze --agents 256 --seeds 0 1 2 3 4
    python benchmarks/bench_deadlock.py --worlds antipodal --agents 64 256 --momentum on
    python benchmarks/bench_deadlock.py --summary benchmarks/results/liveness.jsonl   # table only
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

from maicbf_env.scenarios import liveness_episode, parse_kv

RESULTS = Path(__file__).parent / "results"
# the bench's nominal options per scenario (docs/deadlocks.md): lanes everywhere; the altitude layers
# in the perfect maze, where they were measured (they never act in the empty world,
# where the waypoint is the goal; in the paper's maze they were not run)
DEFAULT_POLICY_KW = {"maze": {"keep_right": 0.15, "altitude_layers": True}}
LANES = {"keep_right": 0.15}


def cell_key(r: dict) -> tuple:
    return (
        r["scenario"],
        r["n_agents"],
        bool(r["momentum"]),
        r["seed"],
        r.get("policy", "nominal"),
        json.dumps(r.get("policy_kwargs", {}), sort_keys=True),
        json.dumps(r.get("filter_kwargs", {}), sort_keys=True),
        r.get("max_steps_arg"),
    )


def load_rows(path: Path) -> list[dict]:
    if not path.exists():
        return []
    rows = []
    for line in path.read_text().splitlines():
        line = line.strip()
        if line:
            try:
                rows.append(json.loads(line))
            except json.JSONDecodeError:  # a line cut by an interruption: that cell reruns
                pass
    return rows


def summary_table(rows: list[dict]) -> str:
    """Markdown: one line per (scenario, N, momentum, variant): mean and worst over its seeds."""
    groups: dict = {}
    for r in rows:
        k = (
            r["scenario"],
            r["n_agents"],
            bool(r["momentum"]),
            json.dumps(r.get("policy_kwargs", {}), sort_keys=True),
            json.dumps(r.get("filter_kwargs", {}), sort_keys=True),
        )
        groups.setdefault(k, []).append(r)
    head = (
        "| world | N | momentum | variant | seeds | reach mean | reach worst | deadlocks end (40 steps) mean / worst "
        "| deadlocks end (authors) mean / worst | ever deadlocked mean | collided (worst) | input violations (worst) "
        "| min distance (m) | steps mean / max_steps | wall s mean |"
    )
    lines = [head, "|" + "---|" * (head.count("|") - 1)]
    for (sc, n, mom, pk, fk), rs in sorted(
        groups.items(), key=lambda kv: (kv[0][0], kv[0][1], kv[0][3], kv[0][4], kv[0][2])
    ):
        rs = sorted(rs, key=lambda r: r["seed"])
        reach = np.array([r["reach_rate"] for r in rs])
        dl = np.array([r["deadlocks"] for r in rs])
        da = np.array([r["deadlocks_authors"] for r in rs])
        ev = np.array([r["ever_deadlocked"] for r in rs])
        variant = ", ".join(x for x in (_kw(pk), _kw(fk)) if x) or "default"
        lines.append(
            f"| {sc} | {n} | {'on' if mom else 'off'} | {variant} | {','.join(str(r['seed']) for r in rs)} | "
            f"{reach.mean():.3f} | {reach.min():.3f} | {dl.mean():.1f} / {dl.max()} | {da.mean():.1f} / {da.max()} | "
            f"{ev.mean():.1f} | {max(r['n_collided'] for r in rs)} | {max(r['input_violations'] for r in rs)} | "
            f"{min(r['min_agent_distance'] for r in rs):.3f} | {np.mean([r['steps'] for r in rs]):.0f} / "
            f"{rs[0]['max_steps']} | {np.mean([r['wall_s'] for r in rs]):.0f} |"
        )
    return "\n".join(lines)


def _kw(js: str) -> str:
    d = json.loads(js)
    return " ".join(f"{k}={v}" for k, v in sorted(d.items()))


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument(
        "--worlds",
        nargs="+",
        default=["empty", "maze", "paper_maze"],
        help="scenarios: antipodal | empty | maze | paper_maze",
    )
    p.add_argument("--agents", nargs="+", type=int, default=[256])
    p.add_argument("--seeds", nargs="+", type=int, default=[0, 1, 2, 3, 4])
    p.add_argument("--momentum", choices=["both", "on", "off"], default="both")
    p.add_argument("--steps", type=int, default=None, help="max_steps (default: the env's default)")
    p.add_argument("--no-early-stop", action="store_true", help="run to max_steps even once every agent arrived")
    p.add_argument(
        "--policy-kw",
        nargs="*",
        default=None,
        help="nominal controller options, key=json-value (default: per world, DEFAULT_POLICY_KW: "
        "keep-right lanes of 0.15 m, plus the altitude layers in the perfect maze, "
        "docs/deadlocks.md; pass --policy-kw alone for the plain nominal)",
    )
    p.add_argument("--filter-kw", nargs="*", default=[], help="FilterConfig options, key=json-value")
    p.add_argument("--out", default=str(RESULTS / "liveness.jsonl"), help="JSON-lines results (appended)")
    p.add_argument("--no-resume", action="store_true", help="rerun cells already in --out")
    p.add_argument(
        "--summary",
        metavar="JSONL",
        nargs="+",
        help="print the table of results files and exit (a cell in several files: the last file's row; "
        "--worlds/--agents filter only when given)",
    )
    p.add_argument("--snapshots", metavar="DIR", help="also save each episode's snapshots (stall_timeline format) here")
    p.add_argument("--every", type=int, default=1000, help="steps between snapshots")
    p.add_argument(
        "--kernels",
        choices=["numba", "numpy"],
        default=None,
        help="--summary: only rows that ran this code path (rows before the field existed have none)",
    )
    p.add_argument("--quiet", action="store_true")
    args = p.parse_args(argv)
    argv_list = sys.argv[1:] if argv is None else list(argv)

    def given(flag):
        return flag in argv_list

    if args.summary:
        cells = {}
        for f in args.summary:
            for r in load_rows(Path(f)):
                cells[cell_key(r)] = r
        rows = [
            r
            for r in cells.values()
            if (not given("--worlds") or r["scenario"] in args.worlds)
            and (not given("--agents") or r["n_agents"] in args.agents)
            and (args.kernels is None or r.get("kernels") == args.kernels)
        ]
        print(summary_table(rows))
        return 0
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    if args.snapshots:
        Path(args.snapshots).mkdir(parents=True, exist_ok=True)
    fk = parse_kv(args.filter_kw)
    modes = {"both": [True, False], "on": [True], "off": [False]}[args.momentum]
    done = {cell_key(r) for r in load_rows(out)} if not args.no_resume else set()
    cells = [(w, n, mom, s) for n in args.agents for w in args.worlds for mom in modes for s in args.seeds]
    from tqdm import tqdm

    bar = tqdm(cells, desc="liveness cells", unit="episode", file=sys.stderr, disable=args.quiet)
    for w, n, mom, s in bar:
        pk = parse_kv(args.policy_kw) if args.policy_kw is not None else DEFAULT_POLICY_KW.get(w, LANES)
        probe_row = {
            "scenario": w,
            "n_agents": n,
            "momentum": mom,
            "seed": s,
            "policy": "nominal",
            "policy_kwargs": pk,
            "filter_kwargs": fk,
            "max_steps_arg": args.steps,
        }
        if cell_key(probe_row) in done:
            continue
        r = liveness_episode(
            w,
            n,
            mom,
            s,
            steps=args.steps,
            early_stop=not args.no_early_stop,
            policy_kwargs=pk or None,
            filter_kwargs=fk or None,
            progress=not args.quiet,
            snapshot=(
                str(Path(args.snapshots) / f"{w}_{n}_{'on' if mom else 'off'}_s{s}.npz") if args.snapshots else None
            ),
            snapshot_every=args.every,
        )
        r["max_steps_arg"] = args.steps
        with out.open("a") as f:  # one line per finished episode: an interruption loses at most the current one
            f.write(json.dumps(r) + "\n")
        tqdm.write(
            f"{w:10s} N={n:5d} momentum={'on ' if mom else 'off'} seed={s} reach {r['reach_rate']:.3f} "
            f"deadlocks {r['deadlocks']} (authors {r['deadlocks_authors']}) collided {r['n_collided']} "
            f"violations {r['input_violations']} steps {r['steps']}/{r['max_steps']} ({r['wall_s']:.0f} s)",
            file=sys.stderr,
        )
    rows = [r for r in load_rows(out) if r["n_agents"] in args.agents and r["scenario"] in args.worlds]
    print(summary_table(rows))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
