"""Why the deadlock momentum does (not) act: the parts of its stuck test and the paper gradient's size.

    python benchmarks/momentum_probe.py 16 empty 4000 antipodal     # n world steps scenario
    python benchmarks/momentum_probe.py 128 maze 800 random

For the shipped MA-ICBF m = 16 under the sound filter with momentum "paper" and "geometric": agent-steps
the filter modified, agent-steps slower than 0.03 m/s and away from the goal, both at once, the
momentum's active agent-steps, and eta ||grad_x c|| (eta = 0.01) over all agents every 50 steps.
"""

import sys
import time

import numpy as np

from maicbf_env.env import parallel_env
from maicbf_env.learning.ma_icbf import load_policy
from maicbf_env.runner import rollout


def main(argv=None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    n, world, steps, scen = int(argv[0]), argv[1], int(argv[2]), argv[3]
    pol = load_policy(m=16)
    for kind in ("paper", "geometric"):
        env = parallel_env(n_agents=n, world=world, max_steps=steps)
        sw = env.unwrapped.swarm
        acc = {"mod": 0, "slow": 0, "slowmod": 0, "active": 0, "gall": []}

        def cb(t, res, sw=sw, acc=acc):
            info = res.info
            speed = np.linalg.norm(sw.velocities, axis=1)
            far = np.linalg.norm(sw.positions - sw.goals, axis=1) > 0.2
            mod = np.asarray(info["filter_modified"])
            slow = (speed < 0.03) & far
            acc["mod"] += int(mod.sum())
            acc["slow"] += int(slow.sum())
            acc["slowmod"] += int((slow & mod).sum())
            acc["active"] += int(np.asarray(info["filter_momentum_active"]).sum())
            if t % 50 == 0:
                acc["gall"].extend((0.01 * np.linalg.norm(pol.momentum_gradient(), axis=1)).tolist())

        t0 = time.time()
        opts = {"scenario": scen} if scen != "random" else None
        r = rollout(env, pol, safety={"mode": "mpc-icbf", "momentum": kind}, seed=0, options=opts, on_step=cb)
        ga = np.array(acc["gall"])
        print(
            kind,
            n,
            world,
            scen,
            "steps",
            r.steps,
            "reach",
            round(r.metrics["reach_rate"], 3),
            "dl",
            r.metrics["deadlocks"],
            "trig",
            r.metrics["mpc_icbf_triggers"],
            "modified",
            acc["mod"],
            "slow&far",
            acc["slow"],
            "slow&far&modified",
            acc["slowmod"],
            "momentum_active",
            acc["active"],
            "eta|grad c| median %.2e p99 %.2e max %.2e" % (np.median(ga), np.percentile(ga, 99), ga.max()),
            "%.0fs" % (time.time() - t0),
            flush=True,
        )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
