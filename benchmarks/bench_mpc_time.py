"""MA-ICBF vs NN+MPC: controller time per agent, the same learned controller under both filter modes.

    python benchmarks/bench_mpc_time.py                      # n = 256, 512, 1024, maze, 100 steps
    python benchmarks/bench_mpc_time.py --sizes 256 --steps 50 --m 8

The paper's Fig. ``scale_mpc`` (2.10 vs 4.14 ms per agent at 1024): MA-ICBF (one aggregated
log-sum-exp ICBF constraint per agent, "mpc-icbf") against NN+MPC (one QP per triggered agent with
all N-1 pairwise constraints, "nn+mpc").  Both are episodes of ``rollout`` with the shipped m-agent
checkpoint as the proposal and the same seed; the per-step filter time is read from the wrapper
(``last_filter_time``) after every step, the controller's own time is rollout's median.  The two
modes change the applied commands, so the states drift apart after the first triggered step; the
first steps are the same.  Prints a table and writes ``benchmarks/results/bench_mpc_time.json`` and
``docs/img/ma-icbf_mpc_time.png`` (median per-agent time bars, and the per-step histogram).
"""

from __future__ import annotations

import argparse
import platform
import sys
import time
from pathlib import Path

import numpy as np
import torch

from maicbf_env.io import atomic_write_bytes, atomic_write_json
from maicbf_env.learning.ma_icbf import load_policy
from maicbf_env.runner import make_env, rollout

ROOT = Path(__file__).resolve().parent.parent


def run(n, mode, pol, steps, seed, world):
    env, _ = make_env({"n_agents": n, "world": world, "max_steps": steps}, safety=mode)
    times = []
    res = rollout(env, pol, steps=steps, seed=seed, on_step=lambda t, r: times.append(env.last_filter_time))
    env.close()
    t = np.asarray(times)
    return {
        "n_agents": n,
        "mode": mode,
        "steps": res.steps,
        "policy_ms_per_step": res.policy_ms_per_step,
        "filter_ms_per_step_median": float(np.median(t) * 1e3),
        "controller_ms_per_agent": (res.policy_ms_per_step + float(np.median(t) * 1e3)) / n,
        "filter_us_per_agent_per_step": (t * 1e6 / n).tolist(),
        "mpc_icbf_triggers": res.metrics["mpc_icbf_triggers"],
        "collision_avoidance_pct": res.metrics["collision_avoidance_pct"],
    }


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--sizes", type=int, nargs="+", default=[256, 512, 1024])
    p.add_argument("--steps", type=int, default=100)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--m", type=int, default=16, help="shipped checkpoint (trained with m agents)")
    p.add_argument("--world", default="maze", choices=["maze", "empty", "paper_maze"])
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--out", default=str(ROOT / "benchmarks" / "results" / "bench_mpc_time.json"))
    p.add_argument("--png", default=str(ROOT / "docs" / "img" / "ma-icbf_mpc_time.png"))
    a = p.parse_args(argv)
    torch.set_num_threads(a.threads)
    pol = load_policy(m=a.m)
    rows = []
    for n in a.sizes:
        for mode in ("mpc-icbf", "nn+mpc"):
            t0 = time.perf_counter()
            rows.append(run(n, mode, pol, a.steps, a.seed, a.world))
            print(f"  n={n} {mode}: {time.perf_counter() - t0:.1f} s", file=sys.stderr)
    print(f"\nlearned controller (m={a.m}) + filter, {a.world}, {a.steps} steps, seed {a.seed}; medians over steps\n")
    print("| n | mode | policy ms/step | filter ms/step | controller ms/agent | triggers | collision-free % |")
    print("|---:|---|---:|---:|---:|---:|---:|")
    for r in rows:
        print(
            f"| {r['n_agents']} | {r['mode']} | {r['policy_ms_per_step']:.2f} | {r['filter_ms_per_step_median']:.2f} | "
            f"{r['controller_ms_per_agent'] * 1e3:.1f} us | {r['mpc_icbf_triggers']} | {r['collision_avoidance_pct']:.1f} |"
        )
    for n in a.sizes:
        mi, nn = [next(r for r in rows if r["n_agents"] == n and r["mode"] == m) for m in ("mpc-icbf", "nn+mpc")]
        print(
            f"n={n}: nn+mpc / mpc-icbf controller time per agent = "
            f"{nn['controller_ms_per_agent'] / mi['controller_ms_per_agent']:.2f}x; filter alone "
            f"{nn['filter_ms_per_step_median'] / mi['filter_ms_per_step_median']:.2f}x"
        )
    atomic_write_json(a.out, {"config": vars(a), "machine": platform.platform(), "rows": rows})
    import io

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 1 + len(a.sizes), figsize=(4 * (1 + len(a.sizes)), 3.4))
    x = np.arange(len(a.sizes))
    for j, (mode, col) in enumerate((("nn+mpc", "tab:orange"), ("mpc-icbf", "tab:purple"))):
        vals = [
            next(r for r in rows if r["n_agents"] == n and r["mode"] == mode)["controller_ms_per_agent"] * 1e3
            for n in a.sizes
        ]
        axes[0].bar(x + (j - 0.5) * 0.38, vals, 0.38, color=col, label="NN+MPC" if mode == "nn+mpc" else "MA-ICBF")
    axes[0].set_xticks(x, [str(n) for n in a.sizes])
    axes[0].set_xlabel("agents")
    axes[0].set_ylabel("controller time per agent (us, median)")
    axes[0].legend()
    for ax, n in zip(axes[1:], a.sizes):
        for mode, col in (("nn+mpc", "tab:orange"), ("mpc-icbf", "tab:purple")):
            r = next(r for r in rows if r["n_agents"] == n and r["mode"] == mode)
            ax.hist(
                r["filter_us_per_agent_per_step"],
                bins=30,
                alpha=0.6,
                color=col,
                label="NN+MPC" if mode == "nn+mpc" else "MA-ICBF",
            )
        ax.set_title(f"n = {n}: filter time per agent per step")
        ax.set_xlabel("us")
        ax.legend()
    fig.tight_layout()
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=100)
    plt.close(fig)
    atomic_write_bytes(a.png, buf.getvalue())
    print(f"wrote {a.out} and {a.png}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
