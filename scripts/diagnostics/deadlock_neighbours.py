"""Who is deadlocked at the end of an episode, and what stands around them.

    python scripts/diagnostics/deadlock_neighbours.py --world empty --n 256 --steps 2000 --seed 101 \\
        --policy maicbf_env/checkpoints/ma-icbf_empty_m64.pt

One episode with the wrapper (mpc-icbf).  For every agent deadlocked at the end (the metrics'
definition: stopped for ``deadlock_window`` steps away from its goal): its position, goal, the step
its deadlock began, and its three nearest agents with their distances and whether they are parked
on their goals.  ``--policy nominal`` is k(x), anything else an ma-icbf checkpoint.
"""

from __future__ import annotations

import argparse

import numpy as np
import torch

from maicbf_env.learning.ma_icbf import load_policy
from maicbf_env.runner import make_env, rollout


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--world", choices=["maze", "empty", "paper_maze"], default="empty")
    p.add_argument("--n", type=int, default=256)
    p.add_argument("--steps", type=int, default=2000)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--policy", default="nominal")
    p.add_argument(
        "--parked-turn",
        choices=["on", "off"],
        default="on",
        help="the filter's momentum_parked_turn (off: slide past a parked blocker, docs/deadlocks.md)",
    )
    p.add_argument(
        "--momentum-memory",
        type=int,
        default=0,
        help="the filter's momentum_memory (steps a modification counts for the stuck test)",
    )
    a = p.parse_args(argv)
    torch.set_num_threads(1)
    env, _ = make_env(
        {"n_agents": a.n, "world": a.world, "max_steps": a.steps},
        {"mode": "mpc-icbf", "momentum_parked_turn": a.parked_turn == "on", "momentum_memory": a.momentum_memory},
    )
    sw = env.unwrapped.swarm
    since = np.full(a.n, -1)

    def on_step(t, res):
        d = sw.metrics.deadlocked
        since[d & (since < 0)] = t
        since[~d] = -1

    pol = "nominal" if a.policy == "nominal" else load_policy(path=a.policy)
    r = rollout(env, pol, steps=a.steps, seed=a.seed, on_step=on_step).row()
    print(
        f"{a.world} n={a.n} {a.policy} seed {a.seed}, {a.steps} steps, parked turn {a.parked_turn}, "
        f"momentum memory {a.momentum_memory}: "
        f"{r['deadlocks']} deadlocked at the end, reach {r['reach_rate']:.3f}, {r['mpc_icbf_triggers']} triggers"
    )
    p_, g = sw.positions, sw.goals
    tol = sw.config.reach_tolerance
    for i in np.flatnonzero(sw.metrics.deadlocked):
        dist = np.linalg.norm(p_ - p_[i], axis=1)
        dist[i] = np.inf
        near = np.argsort(dist)[:3]
        parked = [bool(np.linalg.norm(p_[j] - g[j]) < tol) for j in near]
        print(
            f"  agent {i} at {np.round(p_[i], 2).tolist()}, goal {np.linalg.norm(p_[i] - g[i]):.2f} m away, deadlocked "
            f"since step {since[i]}; nearest {near.tolist()} at {np.round(dist[near], 2).tolist()} m, parked {parked}"
        )
    env.close()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
