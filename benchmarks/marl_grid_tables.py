"""The MARL part of benchmarks/results/archive/baselines_record.md from one ``examples/compare_baselines.py`` run's results.csv.

    python examples/compare_baselines.py --methods mappo,pic,informarl,nominal --worlds empty,maze \
        --agents 4..1024 --seeds 2 --episode-steps 600 --workers 1 --out outputs/compare_marl4
    python benchmarks/marl_grid_tables.py outputs/compare_marl4/results.csv

Prints, per world: one table per method with every N and filter off / on (collision avoidance %,
agents collided, input violations, deadlocks, reach, success, controller time per step and per
agent per step; mean (worst) over seeds), the unfiltered collision avoidance of each method minus
k(x)'s on the same seeds (what the learned residual adds), and the safety check over every
filtered episode (any collision or input violation is listed).  Exit status 1 if a filtered episode
had one.
"""

from __future__ import annotations

import argparse
import csv
from collections import defaultdict

import numpy as np

from maicbf_env.compare import PAPER  # the paper's reported numbers (experiments.md)

COLS = [  # (csv key, header, worst = min or max, format)
    ("collision_avoidance_pct", "collision avoidance %", min, "{:.1f}"),
    ("n_collided", "agents collided", max, "{:.1f}"),
    ("input_violations", "input violations", max, "{:.1f}"),
    ("deadlocks", "deadlocks", max, "{:.1f}"),
    ("reach_rate", "reach", min, "{:.3f}"),
    ("success_rate", "success", min, "{:.3f}"),
    ("controller_ms_per_step", "controller ms / step", max, "{:.3g}"),
    ("controller_ms_per_agent", "controller ms / agent / step", max, "{:.3g}"),
]


def cell(vals: list[float], worst, fmt: str) -> str:
    return f"{fmt.format(np.mean(vals))} ({fmt.format(worst(vals))})"


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("csv")
    a = p.parse_args(argv)
    rows = [r for r in csv.DictReader(open(a.csv)) if r["status"] == "ok"]
    failed = sum(1 for r in csv.DictReader(open(a.csv)) if r["status"] != "ok")
    by = defaultdict(list)
    for r in rows:
        by[(r["world"], r["method"], int(r["n_agents"]), r["filter"])].append(r)
    worlds = sorted({k[0] for k in by})
    methods = [m for m in ("mappo", "pic", "informarl", "nominal") if any(k[1] == m for k in by)]
    seeds = sorted({int(r["seed"]) for r in rows})
    print(
        f"{len(rows)} episodes ok, {failed} failed; seeds {seeds}; "
        f"episode steps {sorted({int(r['steps']) for r in rows})}\n"
    )
    for world in worlds:
        ns = sorted({k[2] for k in by if k[0] == world})
        for method in methods:
            print(f"#### {method}, {world} world (mean (worst) over {len(seeds)} seeds)\n")
            print("| N | filter | " + " | ".join(h for _, h, _, _ in COLS) + " |")
            print("|---|---|" + "---|" * len(COLS))
            for n in ns:
                for filt in ("off", "on"):
                    rs = by.get((world, method, n, filt))
                    if not rs:
                        continue
                    cells = [cell([float(r[k]) for r in rs], w, f) for k, _, w, f in COLS]
                    print(f"| {n} | {'mpc-icbf' if filt == 'on' else 'off'} | " + " | ".join(cells) + " |")
            print()
        if "nominal" in methods:
            print(f"#### {world}: unfiltered collision avoidance %, method minus k(x), mean over the same seeds\n")
            print("| method | " + " | ".join(f"N={n}" for n in ns) + " |")
            print("|---|" + "---|" * len(ns))
            for method in methods:
                if method == "nominal":
                    continue
                out = []
                for n in ns:
                    rm, rk = by.get((world, method, n, "off")), by.get((world, "nominal", n, "off"))
                    if not rm or not rk:
                        out.append("-")
                        continue
                    d = np.mean([float(r["collision_avoidance_pct"]) for r in rm]) - np.mean(
                        [float(r["collision_avoidance_pct"]) for r in rk]
                    )
                    out.append(f"{d:+.1f}")
                print(f"| {method} | " + " | ".join(out) + " |")
            print()
        paper = PAPER.get(("empty" if world == "empty" else "paper_maze", "collision_avoidance_pct"), {})
        pn = [n for n in (4, 8, 16, 32) if n in ns]
        if pn and any(m in paper for m in methods):
            src = "its empty world" if world == "empty" else "its maze (MA-CBF's layout; ours is this project's maze)"
            print(f"#### {world}: unfiltered collision avoidance %, ours (the paper's, {src})\n")
            print("| method | " + " | ".join(f"N={n}" for n in pn) + " |")
            print("|---|" + "---|" * len(pn))
            for method in methods:
                out = []
                for n in pn:
                    rm = by.get((world, method, n, "off"))
                    ours = f"{np.mean([float(r['collision_avoidance_pct']) for r in rm]):.1f}" if rm else "-"
                    out.append(f"{ours} ({paper.get(method, {}).get(n, '-')})")
                print(f"| {method} | " + " | ".join(out) + " |")
            print()
    bad = [r for r in rows if r["filter"] == "on" and (float(r["n_collided"]) > 0 or float(r["input_violations"]) > 0)]
    on = sum(1 for r in rows if r["filter"] == "on")
    print(f"filtered episodes: {on}; with any collision or input violation: {len(bad)}")
    for r in bad:
        print(
            f"  UNSAFE: {r['method']} {r['world']} N={r['n_agents']} seed {r['seed']}: "
            f"{r['n_collided']} collided, {r['input_violations']} violations"
        )
    return 1 if bad else 0


if __name__ == "__main__":
    raise SystemExit(main())
