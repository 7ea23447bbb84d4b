"""The learned-certificate baselines (MA-CBF, GCBF) from their shipped checkpoints, every agent count,
with and without ``ICBFSafetyWrapper``, through ``rollout``.

Per (method, world, N, filter) it runs the seeds, then prints a markdown table (mean and worst over
seeds) and writes every episode's row to ``benchmarks/results/bench_cbf_baselines.json`` after each
episode (``--resume`` skips the episodes already there, so an interrupted run continues).

    python benchmarks/bench_cbf_baselines.py                                   # the full set
    python benchmarks/bench_cbf_baselines.py --methods gcbf --worlds empty --agents 4 8 --seeds 0
    python benchmarks/bench_cbf_baselines.py --methods nominal --resume         # add k(x) alone as yardstick
    python benchmarks/bench_cbf_baselines.py --table-only                      # print the saved table

Their time per step beside the filter's: ``benchmarks/bench_cbf_speed.py``.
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

OUT = Path(__file__).parent / "results" / "bench_cbf_baselines.json"
METRICS = (
    "collision_avoidance_pct",
    "n_collided",
    "deadlocks",
    "ever_deadlocked",
    "input_violations",
    "reach_rate",
    "success_rate",
    "min_agent_distance",
)


def key(r: dict) -> tuple:
    return (r["method"], r["world"], r["n_agents"], r["safety"], r["seed"], r["steps"])


def run_one(method: str, world: str, n: int, safety: str, seed: int, steps: int, policies: dict) -> dict:
    # the reference k(x) alone ("nominal") is the yardstick both learned methods add to
    pol = "nominal" if method == "nominal" else policies.setdefault((method, world), load(method, world=world))
    res = rollout(
        {"n_agents": n, "world": world, "max_steps": steps},
        pol,
        safety=None if safety == "off" else safety,
        seed=seed,
        progress=True,
        label=f"{method} {world} N={n} {safety} seed={seed}",
    )
    m = res.metrics
    row = {"method": method, "world": world, "n_agents": n, "safety": safety, "seed": seed, "steps": res.steps}
    row.update({k: m[k] for k in METRICS})
    row.update(
        policy_ms_per_step=res.policy_ms_per_step,
        filter_ms_per_step=res.filter_ms_per_step,
        controller_ms_per_step=res.controller_ms_per_step,
        controller_us_per_agent=res.controller_us_per_agent,
        mpc_icbf_triggers=res.filter_counters.get("mpc_icbf_triggers", 0),
        wall_s=res.wall_s,
    )
    return row


def table(rows: list[dict]) -> str:
    groups: dict[tuple, list[dict]] = {}
    for r in rows:
        groups.setdefault((r["method"], r["world"], r["n_agents"], r["safety"], r["steps"]), []).append(r)
    lines = [
        "| method | world | N | filter | steps | seeds | collision avoidance % (mean / worst) | deadlocks "
        "(mean / worst) | input-violating agents (mean / worst) | reach (mean / worst) | success (mean / worst) "
        "| controller ms/step | us/agent/step | episode wall s |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    order = {"nominal": 0, "macbf": 1, "gcbf": 2}
    for k in sorted(groups, key=lambda k: (order.get(k[0], 9), k[1], k[2], k[3] != "off", k[4])):
        g = groups[k]

        def mw(name, worst=min, fmt="{:.1f}"):
            v = np.array([r[name] for r in g], dtype=float)
            return f"{fmt.format(v.mean())} / {fmt.format(worst(v))}"

        lines.append(
            f"| {k[0]} | {k[1]} | {k[2]} | {k[3]} | {k[4]} | {len(g)} | {mw('collision_avoidance_pct')} | "
            f"{mw('deadlocks', max)} | {mw('input_violations', max)} | "
            f"{mw('reach_rate', min, '{:.3f}')} | {mw('success_rate', min, '{:.3f}')} | "
            f"{np.mean([r['controller_ms_per_step'] for r in g]):.1f} | "
            f"{np.mean([r['controller_us_per_agent'] for r in g]):.0f} | "
            f"{np.mean([r['wall_s'] for r in g]):.0f} |"
        )
    return "\n".join(lines)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--methods", nargs="+", default=["macbf", "gcbf"], choices=["macbf", "gcbf", "nominal"])
    p.add_argument("--worlds", nargs="+", default=["empty", "maze"], choices=["empty", "maze"])
    p.add_argument("--agents", nargs="+", type=int, default=[4, 8, 16, 32, 64, 256, 1024])
    p.add_argument("--seeds", nargs="+", type=int, default=[0, 1])
    p.add_argument("--steps", type=int, default=400, help="episode length (env steps of dt 0.05 s)")
    p.add_argument("--safety", nargs="+", default=["off", "mpc-icbf"], choices=["off", "mpc-icbf", "nn+mpc"])
    p.add_argument("--out", default=str(OUT))
    p.add_argument("--resume", action="store_true", help="keep the rows already in OUT and skip their episodes")
    p.add_argument("--table-only", action="store_true")
    p.add_argument("--threads", type=int, default=1)
    a = p.parse_args(argv)
    import torch

    torch.set_num_threads(a.threads)
    out = Path(a.out)
    rows = json.loads(out.read_text())["rows"] if (a.resume or a.table_only) and out.is_file() else []
    if not a.table_only:
        done = {key(r) for r in rows}
        policies: dict = {}
        for n in a.agents:  # small swarms first: a cut-off run still has the cheap part of the table
            for method in a.methods:
                for world in a.worlds:
                    for safety in a.safety:
                        for seed in a.seeds:
                            k = (method, world, n, safety, seed, a.steps)
                            if k in done:
                                continue
                            t = time.perf_counter()
                            r = run_one(method, world, n, safety, seed, a.steps, policies)
                            rows.append(r)
                            atomic_write_text(out, json.dumps({"command": " ".join(sys.argv), "rows": rows}, indent=1))
                            print(
                                f"{method:5s} {world:5s} N={n:5d} {safety:8s} seed={seed} collision-free "
                                f"{r['collision_avoidance_pct']:.1f}% violators {r['input_violations']} reach "
                                f"{r['reach_rate']:.3f} ctrl {r['controller_ms_per_step']:.1f} ms/step "
                                f"({time.perf_counter() - t:.0f} s)",
                                flush=True,
                            )
    print(table(rows))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
