"""One Markdown table per run of ``examples/compare_baselines.py``: a row per (method, world, N,
filter, episode steps) with mean / worst over the seeds of what benchmarks/results/archive/baselines_record.md reports for the
learned-certificate baselines (collision avoidance, deadlocks, input-violating agents, reach,
success, controller time per step and per agent, episode wall time).

    python benchmarks/cbf_compare_table.py runs/cbf_grid/cells.jsonl [more.jsonl or results.csv ...]
    python benchmarks/cbf_compare_table.py --cost runs/cbf_grid/cells.jsonl ...   # what each size costs

``--cost``: a row per (method, N), both worlds and all seeds pooled: the controller's median ms
per step and us per agent per step, filter off and on, the measured wall time per episode step
(env + controller + metrics), and that times the env's default episode length at N (``max_steps``,
4 x side / (v_max dt)) = what one full-length episode would take at the measured rate.

``cells.jsonl`` holds every cell an output folder has run (over resumed and widened runs);
``results.csv`` only the last invocation's grid.

Worst = the smallest collision avoidance / reach / success and the largest deadlocks / violators
over the seeds; times are the mean over seeds of each episode's median step.
"""

from __future__ import annotations

import csv
import json
import sys
from collections import defaultdict
from statistics import mean

ORDER = {"nominal": 0, "macbf": 1, "gcbf": 2}


def _f(r: dict, k: str) -> float:
    return float(r[k])


def table(rows: list[dict]) -> str:
    groups: dict[tuple, list[dict]] = defaultdict(list)
    for r in rows:
        if r.get("status", "ok") != "ok":
            continue
        groups[(r["method"], r["world"], int(r["n_agents"]), r["filter"], r["steps"])].append(r)
    out = [
        "| method | world | N | filter | steps | seeds | collision avoidance % (mean / worst) | deadlocks "
        "(mean / worst) | input-violating agents (mean / worst) | reach (mean / worst) | success (mean / worst) "
        "| controller ms/step | us/agent/step | episode wall s |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    key = lambda k: (ORDER.get(k[0].split("[")[0], 9), k[0], k[1], k[2], k[3] != "off", k[4])  # noqa: E731
    for k in sorted(groups, key=key):
        rs = groups[k]
        ca, dl, iv = ([_f(r, c) for r in rs] for c in ("collision_avoidance_pct", "deadlocks", "input_violations"))
        re, su = ([_f(r, c) for r in rs] for c in ("reach_rate", "success_rate"))
        ms = mean(_f(r, "controller_ms_per_step") for r in rs)
        us = mean(_f(r, "controller_us_per_agent") for r in rs)
        wall = mean(_f(r, "cell_wall_s") for r in rs)
        out.append(
            f"| {k[0]} | {k[1]} | {k[2]} | {k[3]} | {k[4]} | {len(rs)} | {mean(ca):.1f} / {min(ca):.1f} | "
            f"{mean(dl):.1f} / {max(dl):.0f} | {mean(iv):.1f} / {max(iv):.0f} | {mean(re):.3f} / {min(re):.3f} | "
            f"{mean(su):.3f} / {min(su):.3f} | {ms:.1f} | {us:.0f} | {wall:.0f} |"
        )
    return "\n".join(out)


def default_steps(n: int) -> int:
    import maicbf_env

    return int(maicbf_env.parallel_env(n_agents=n, world="empty").unwrapped.swarm.config.max_steps)


def cost_table(rows: list[dict]) -> str:
    groups: dict[tuple, list[dict]] = defaultdict(list)
    for r in rows:
        if r.get("status", "ok") == "ok":
            groups[(r["method"], int(r["n_agents"]), r["filter"])].append(r)
    out = [
        "| method | N | episodes (off / on) | steps | controller ms/step off / on | us/agent/step off / on | "
        "wall ms per episode step off / on | episode wall s off / on | default episode (steps) | "
        "full-length episode at this rate, off / on |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]
    keys = sorted({(m, n) for m, n, _ in groups}, key=lambda k: (ORDER.get(k[0].split("[")[0], 9), k[0], k[1]))
    for m, n in keys:
        off, on = groups.get((m, n, "off"), []), groups.get((m, n, "on"), [])
        if not off or not on:
            continue
        ms = [mean(_f(r, "controller_ms_per_step") for r in g) for g in (off, on)]
        us = [mean(_f(r, "controller_us_per_agent") for r in g) for g in (off, on)]
        per = [mean(_f(r, "cell_wall_s") / _f(r, "steps") for r in g) for g in (off, on)]
        wall = [mean(_f(r, "cell_wall_s") for r in g) for g in (off, on)]
        steps = sorted({int(_f(r, "steps")) for r in off + on})
        full = default_steps(n)
        proj = [p * full for p in per]
        fmt = lambda s: f"{s / 60:.0f} min" if s >= 120 else f"{s:.0f} s"  # noqa: E731
        out.append(
            f"| {m} | {n} | {len(off)} / {len(on)} | {'/'.join(map(str, steps))} | {ms[0]:.1f} / {ms[1]:.1f} | "
            f"{us[0]:.0f} / {us[1]:.0f} | {1e3 * per[0]:.0f} / {1e3 * per[1]:.0f} | {wall[0]:.0f} / {wall[1]:.0f} | "
            f"{full} | {fmt(proj[0])} / {fmt(proj[1])} |"
        )
    return "\n".join(out)


def main(argv: list[str]) -> int:
    cost = "--cost" in argv
    argv = [a for a in argv if a != "--cost"]
    if not argv:
        print(__doc__, file=sys.stderr)
        return 2
    rows: dict[str, dict] = {}
    for path in argv:
        with open(path, newline="") as fh:
            if path.endswith(".jsonl"):  # a cell run again (here or in a later file) replaces the earlier record
                for line in fh:
                    if line.strip():
                        rec = json.loads(line)
                        rows[rec["key"]] = rec["row"]
            else:
                for i, r in enumerate(csv.DictReader(fh)):
                    rows[f"{path}#{i}"] = r
    print(cost_table(list(rows.values())) if cost else table(list(rows.values())))
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
