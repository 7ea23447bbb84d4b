"""One liveness episode with snapshots every ``--every`` steps (positions, goals, speeds, waypoints,
reached, deadlocked): where and when a jam forms (docs/deadlocks.md).

    python scripts/diagnostics/stall_timeline.py maze 1024 3 out.npz [--every 1000] [--policy-kw k=v ...] [--filter-kw k=v ...]
"""

from __future__ import annotations

import argparse
import json
import time

import numpy as np

from maicbf_env.runner import make_env, rollout
from maicbf_env.scenarios import AllReached, LivenessProbe, parse_kv, scenario_env_kwargs


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("world")
    p.add_argument("agents", type=int)
    p.add_argument("seed", type=int)
    p.add_argument("out")
    p.add_argument("--steps", type=int, default=None)
    p.add_argument("--every", type=int, default=1000)
    p.add_argument("--momentum", choices=["on", "off"], default="on")
    p.add_argument("--policy-kw", nargs="*", default=["keep_right=0.15"])
    p.add_argument("--filter-kw", nargs="*", default=[])
    a = p.parse_args(argv)
    env, _ = make_env(
        scenario_env_kwargs(a.world, a.agents, a.steps),
        {"deadlock_momentum": a.momentum == "on", **parse_kv(a.filter_kw)},
    )
    probe = LivenessProbe(env, True)
    sw = env.unwrapped.swarm
    snaps: dict[str, list] = {k: [] for k in ("t", "pos", "vel", "wp", "reached", "dead", "dead_authors")}

    def hook(t, res):
        probe(t, res) if (t + 1) % a.every else None
        if (t + 1) % a.every == 0:
            wp, _ = sw.world.next_waypoint(np.ascontiguousarray(sw.positions[:, :2]), sw.goals[:, :2])
            snaps["t"].append(t + 1)
            snaps["pos"].append(sw.positions[:, :2].astype(np.float32))
            snaps["vel"].append(sw.state[:, 3:5].astype(np.float32))
            snaps["wp"].append(wp.astype(np.float32))
            snaps["reached"].append(np.asarray(res.info["reached"], bool))
            snaps["dead"].append(np.asarray(sw.metrics.deadlocked, bool).copy())
            snaps["dead_authors"].append(probe.now.copy())
            print(f"t={t + 1} reach {snaps['reached'][-1].mean():.3f} dead {snaps['dead'][-1].sum()}", flush=True)
            probe(t, res)

    t0 = time.perf_counter()
    try:
        res = rollout(env, "nominal", seed=a.seed, on_step=hook, policy_kwargs=parse_kv(a.policy_kw) or None)
        m = res.metrics
    except AllReached:
        m = env.episode_metrics()
    row = dict(
        reach=m["reach_rate"],
        deadlocks=m["deadlocks"],
        collided=m["n_collided"],
        violations=m["input_violations"],
        steps=m["steps"],
        wall=time.perf_counter() - t0,
    )
    np.savez_compressed(
        a.out,
        **{k: np.array(v) for k, v in snaps.items()},
        goals=sw.goals[:, :2].copy(),
        walls=sw.world.walls.copy(),
        size=sw.world.size,
        row=json.dumps(row),
    )
    print(json.dumps(row))
    env.close()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
