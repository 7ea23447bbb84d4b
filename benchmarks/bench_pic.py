"""pic-residual's results table (this project's PIC variant): the shipped checkpoints in the empty and maze worlds at N = 4 .. 1024, with
and without ``ICBFSafetyWrapper`` (safety="mpc-icbf"), over several seeds, through ``rollout``.

    python benchmarks/bench_pic.py                       # the table of benchmarks/results/archive/baselines_record.md
    python benchmarks/bench_pic.py --agents 4 8 --seeds 0 --steps 200 --out /tmp/pic.json

Prints a markdown table (mean over seeds, and the worst seed) and writes every episode's row plus
the summary as JSON (default ``benchmarks/results/bench_pic.json``).
"""

from __future__ import annotations

import argparse
import json
import platform
import sys
import time
from pathlib import Path

import numpy as np

from maicbf_env.learning.checkpoint import atomic_write_text
from maicbf_env.learning.training import positive_int
from maicbf_env.runner import rollout

ROOT = Path(__file__).resolve().parent.parent

SUMMARY = [  # (row key, how the worst seed is taken)
    ("collision_avoidance_pct", min),
    ("deadlocks", max),
    ("input_violations", max),
    ("reach_rate", min),
    ("success_rate", min),
    ("controller_ms_per_step", max),
    ("controller_us_per_agent", max),
]


def decision_ms(policy, world: str, n: int, repeats: int = 20) -> float:
    """Median wall time of one actor decision for N agents: PIC decides every ``repeat`` steps and
    holds it, so rollout's median per-step time is a hold step's; this is the deciding step's."""
    import maicbf_env

    env = maicbf_env.parallel_env(n_agents=n, world=world)
    obs_d, _ = env.reset(seed=0)
    obs = np.stack([obs_d[a] for a in env.possible_agents])
    times = []
    for _ in range(repeats):
        policy.reset(n, 0)  # the next act() decides
        t0 = time.perf_counter()
        policy.act(obs)
        times.append(time.perf_counter() - t0)
    env.close()
    return 1e3 * float(np.median(times))


def summarize(rows: list[dict]) -> dict:
    out = {"seeds": len(rows)}
    for key, worst in SUMMARY:
        vals = [float(r[key]) for r in rows]
        out[key] = float(np.mean(vals))
        out[f"worst_{key}"] = float(worst(vals))
    return out


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--worlds", nargs="+", choices=["empty", "maze"], default=["empty", "maze"])
    p.add_argument("--agents", nargs="+", type=positive_int, default=[4, 8, 16, 32, 64, 256, 1024])
    p.add_argument("--seeds", nargs="+", type=int, default=[0, 1])
    p.add_argument("--steps", type=positive_int, default=1000, help="episode length (env steps, dt 0.05 s)")
    p.add_argument("--safety", nargs="+", choices=["off", "mpc-icbf"], default=["off", "mpc-icbf"])
    p.add_argument("--checkpoint-dir", default=None, help="load pic-residual_<world>.pt from here (default: shipped)")
    p.add_argument("--out", default=str(ROOT / "benchmarks" / "results" / "bench_pic.json"))
    a = p.parse_args(argv)

    import torch

    torch.set_num_threads(1)
    from maicbf_env.baselines.pic_residual import load_policy

    rows, summary = [], []
    t_all = time.perf_counter()
    for world in a.worlds:
        path = None if a.checkpoint_dir is None else Path(a.checkpoint_dir) / f"pic-residual_{world}.pt"
        policy = load_policy(world=world, path=path)
        for n in a.agents:
            dec = decision_ms(policy, world, n)
            for safety in a.safety:
                cell = []
                for seed in a.seeds:
                    res = rollout(
                        {"n_agents": n, "world": world, "max_steps": a.steps},
                        policy,
                        safety=None if safety == "off" else safety,
                        seed=seed,
                    )
                    row = res.row()
                    row["world"] = world
                    rows.append(row)
                    cell.append(row)
                    print(
                        f"  {world} N={n} {safety} seed={seed}: CA {row['collision_avoidance_pct']:.1f}% "
                        f"viol {row['input_violations']} reach {row['reach_rate']:.2f} "
                        f"{row['controller_ms_per_step']:.2f} ms/step ({res.wall_s:.0f} s)",
                        file=sys.stderr,
                    )
                summary.append({"world": world, "n_agents": n, "safety": safety, "decision_ms": dec, **summarize(cell)})
    head = (
        "| world | N | filter | collision avoidance % (worst) | deadlocks (worst) | input violations (worst) "
        "| reach (worst) | success (worst) | controller ms/step | us/agent | decision ms |"
    )
    lines = [head, "|" + "---|" * 11]
    for s in summary:
        lines.append(
            f"| {s['world']} | {s['n_agents']} | {s['safety']} | {s['collision_avoidance_pct']:.1f} "
            f"({s['worst_collision_avoidance_pct']:.1f}) | {s['deadlocks']:.1f} ({s['worst_deadlocks']:.0f}) "
            f"| {s['input_violations']:.1f} ({s['worst_input_violations']:.0f}) | {s['reach_rate']:.3f} "
            f"({s['worst_reach_rate']:.3f}) | {s['success_rate']:.3f} ({s['worst_success_rate']:.3f}) "
            f"| {s['controller_ms_per_step']:.2f} | {s['controller_us_per_agent']:.1f} "
            f"| {s['decision_ms']:.2f} |"
        )
    table = "\n".join(lines)
    print(table)
    doc = {
        "benchmark": "PIC shipped checkpoints, unfiltered and with ICBFSafetyWrapper (mpc-icbf)",
        "command": "python benchmarks/bench_pic.py " + " ".join(argv if argv is not None else sys.argv[1:]),
        "episode_steps": a.steps,
        "dt": 0.05,
        "seeds": a.seeds,
        "timing": "controller = policy + filter, median wall time per step (rollout); PIC decides every "
        "10th step and holds it: decision_ms = median wall time of a deciding step (actor + "
        "velocity loop) for N agents, without the filter",
        "machine": {
            "python": platform.python_version(),
            "platform": platform.platform(),
            "torch_threads": torch.get_num_threads(),
        },
        "wall_s": round(time.perf_counter() - t_all, 1),
        "summary": summary,
        "rows": rows,
        "table": table,
    }
    atomic_write_text(a.out, json.dumps(doc, indent=1, default=float))
    print(f"wrote {a.out}", file=sys.stderr)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
