"""The shipped MARL baselines (MAPPO, InforMARL) at every agent count, without and with
ICBFSafetyWrapper (safety="mpc-icbf"): the experiments' metrics through ``rollout``.

Each policy is the shipped checkpoint of its world (trained with 8 agents), acting on local
observations only, so it runs at any N.  Prints one markdown table per method and world (mean over
seeds, worst in brackets) and writes every episode's row to benchmarks/results/bench_marl.json.

    python benchmarks/bench_marl.py                                   # N = 4 ... 1024, 2 seeds, 600 steps
    python benchmarks/bench_marl.py --methods mappo --worlds maze --agents 4 8 16 --seeds 0 1 2
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

from maicbf_env.io import atomic_write_text
from maicbf_env.policies import load
from maicbf_env.runner import rollout

AGENTS = [4, 8, 16, 32, 64, 256, 1024]
KEYS = [
    "collision_avoidance_pct",
    "n_collided",
    "deadlocks",
    "input_violations",
    "reach_rate",
    "success_rate",
    "min_agent_distance",
]
WORST = {
    "collision_avoidance_pct": min,
    "n_collided": max,
    "deadlocks": max,
    "input_violations": max,
    "reach_rate": min,
    "success_rate": min,
    "min_agent_distance": min,
}


def run_one(method: str, policy, world: str, n: int, seed: int, steps: int, safety) -> dict:
    res = rollout(
        {"n_agents": n, "world": world, "max_steps": steps},
        policy,
        safety=safety,
        seed=seed,
        progress=True,
        label=f"{method} {world} N={n} seed={seed} {'filtered' if safety else 'off'}",
    )
    row = {"method": method, "world": world, **res.row()}
    row["filter_mpc_icbf_triggers"] = res.filter_counters.get("mpc_icbf_triggers", 0) if safety else 0
    return row


def table(rows: list[dict]) -> str:
    out = [
        "| N | filter | collision avoidance % | agents collided | deadlocks | input violations | reach | success | "
        "min dist (m) | controller ms/step | us/agent/step | MPC-ICBF triggers |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    groups: dict[tuple, list[dict]] = {}
    for r in rows:
        groups.setdefault((r["n_agents"], r["safety"]), []).append(r)
    for (n, safety), rs in sorted(groups.items(), key=lambda kv: (kv[0][0], kv[0][1] != "off")):
        cell = []
        for k in KEYS:
            vals = np.array([r[k] for r in rs], dtype=float)
            mean, worst = vals.mean(), WORST[k](vals)
            if k in ("reach_rate", "success_rate", "min_agent_distance"):
                cell.append(f"{mean:.3f} ({worst:.3f})")
            elif k == "collision_avoidance_pct":
                cell.append(f"{mean:.1f} ({worst:.1f})")
            else:
                cell.append(f"{mean:.1f} ({worst:.0f})")
        ms = np.mean([r["controller_ms_per_step"] for r in rs])
        us = np.mean([r["controller_us_per_agent"] for r in rs])
        trig = np.mean([r["filter_mpc_icbf_triggers"] for r in rs])
        out.append(f"| {n} | {safety} | " + " | ".join(cell) + f" | {ms:.2f} | {us:.1f} | {trig:.0f} |")
    return "\n".join(out)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--methods", nargs="+", default=["mappo", "informarl"])
    p.add_argument("--worlds", nargs="+", choices=["empty", "maze"], default=["empty", "maze"])
    p.add_argument("--agents", nargs="+", type=int, default=AGENTS)
    p.add_argument("--seeds", nargs="+", type=int, default=[0, 1])
    p.add_argument("--steps", type=int, default=600, help="episode length (dt 0.05 s)")
    p.add_argument("--filter", choices=["both", "off", "on"], default="both")
    p.add_argument("--out", default=str(Path(__file__).parent / "results" / "bench_marl.json"))
    args = p.parse_args(argv)
    import torch

    torch.set_num_threads(1)
    safeties = {"both": [None, "mpc-icbf"], "off": [None], "on": ["mpc-icbf"]}[args.filter]
    rows: list[dict] = []
    out = Path(args.out)
    t0 = time.perf_counter()
    for method in args.methods:
        for world in args.worlds:
            policy = load(method, world=world)
            for n in args.agents:
                for seed in args.seeds:
                    for safety in safeties:
                        r = run_one(method, policy, world, n, seed, args.steps, safety)
                        rows.append(r)
                        print(
                            f"{method:9s} {world:5s} N={n:5d} seed={seed} {r['safety']:8s} "
                            f"collision-free {r['collision_avoidance_pct']:.1f}% violations {r['input_violations']} "
                            f"reach {r['reach_rate']:.3f} ({r['wall_s']:.0f} s)",
                            file=sys.stderr,
                            flush=True,
                        )
                        atomic_write_text(
                            out, json.dumps({"steps": args.steps, "seeds": args.seeds, "rows": rows}, indent=1)
                        )
    for method in args.methods:
        for world in args.worlds:
            sel = [r for r in rows if r["method"] == method and r["world"] == world]
            print(
                f"\n### {method}, {world} world: {args.steps} steps, seeds {args.seeds} "
                f"(mean over seeds, worst in brackets)\n"
            )
            print(table(sel))
    filtered = [r for r in rows if r["safety"] != "off"]
    if filtered:
        bad = [r for r in filtered if r["n_collided"] or r["input_violations"]]
        print(f"\nfiltered episodes: {len(filtered)}, with any collision or input violation: {len(bad)}")
    print(f"\nwrote {out} ({time.perf_counter() - t0:.0f} s)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
