"""Where the filter's triggers fall, by the phase of each agent's trip.

    python scripts/diagnostics/trigger_phases.py --world maze --n 1024 --steps 1000 --seed 0 \\
        --policies nominal layers benchmarks/results/archive/pass6/cv4_maze_m64.pt

One episode per policy with the wrapper (mpc-icbf).  Every agent-step is put in one phase: reached
(within 0.2 m of its goal), last leg under 1 m, last leg over 1 m, transit (the waypoint is not the
goal); and, across the phases, climbing (|v_z| > 0.15 m/s) and high (above 1.6 m, over the band of
starts and goals).  Printed per phase: agent-steps, triggered agent-steps and their rate.
``nominal`` is k(x), ``layers`` k(x) with the hand altitude layers (``layer_until=2.0``), anything
else an ma-icbf checkpoint.
"""

from __future__ import annotations

import argparse
import time

import numpy as np
import torch

from maicbf_env.learning.ma_icbf import load_policy
from maicbf_env.runner import make_env, rollout


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--world", choices=["maze", "empty", "paper_maze"], default="maze")
    p.add_argument("--n", type=int, default=1024)
    p.add_argument("--steps", type=int, default=1000)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--policies", nargs="+", default=["nominal", "layers"])
    a = p.parse_args(argv)
    torch.set_num_threads(1)
    for spec in a.policies:
        if spec in ("nominal", "layers"):
            pol, kw = "nominal", ({"altitude_layers": True, "layer_until": 2.0} if spec == "layers" else None)
        else:
            pol, kw = load_policy(path=spec), None
        env, _ = make_env({"n_agents": a.n, "world": a.world, "max_steps": a.steps}, "mpc-icbf")
        sw = env.unwrapped.swarm
        count: dict[str, int] = {}

        def on_step(t, res):
            trig = np.asarray(res.info["filter_triggered"], bool)
            p, v = sw.positions, sw.velocities
            d_goal = np.linalg.norm((p - sw.goals)[:, :2], axis=1)
            last = np.linalg.norm(sw.route_waypoints()[:, :2] - sw.goals[:, :2], axis=1) < 1e-4
            reached = d_goal < sw.config.reach_tolerance
            phases = {
                "reached": reached,
                "last leg < 1 m": ~reached & last & (d_goal < 1.0),
                "last leg >= 1 m": ~reached & last & (d_goal >= 1.0),
                "transit": ~last & ~reached,
                "climbing": np.abs(v[:, 2]) > 0.15,
                "high (> 1.6 m)": p[:, 2] > 1.6,
            }
            for name, m in phases.items():
                count[name] = count.get(name, 0) + int(m.sum())
                count[name + ":trig"] = count.get(name + ":trig", 0) + int((m & trig).sum())

        t0 = time.perf_counter()
        r = rollout(env, pol, steps=a.steps, seed=a.seed, on_step=on_step, policy_kwargs=kw).row()
        env.close()
        print(
            f"== {a.world} n={a.n} {spec} seed {a.seed}: {r['mpc_icbf_triggers']} triggers, reach "
            f"{r['reach_rate']:.3f} ({time.perf_counter() - t0:.0f} s)"
        )
        for name in ("reached", "last leg < 1 m", "last leg >= 1 m", "transit", "climbing", "high (> 1.6 m)"):
            n, tr = count[name], count[name + ":trig"]
            print(f"   {name:16s} agent-steps {n:8d}  triggered {tr:7d}  ({tr / max(n, 1):.3f} per agent-step)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
