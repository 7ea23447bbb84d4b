"""Deadlock momentum (paper eq. deadlock_resolve) on antipodal swaps, momentum on vs off.

Every agent heads for the antipode of its start on a circle (empty world, NominalPolicy, quadrotor):
the textbook symmetric jam.  Both runs must be collision-free (the filter's job); with momentum
on, at least 90% of the agents must reach their goals within the episode.  The metrics of both
runs are printed (``-s``) for the record.

Measured (2-core CPU, this commit): 16 agents, 3000 steps, ~5.5 s per run: momentum on reach 1.0,
ever_deadlocked 4, all reached by step ~1770; momentum off reach 1.0 as well, but every agent was
deadlocked at some point and the last arrived at step ~2520.  8 agents (circle radius 4 m, same
3000 steps): momentum off ends in a standing jam (4 agents deadlocked, reach 0.0); momentum on 1.0.
"""

from __future__ import annotations

import time

import numpy as np
import pytest

import maicbf_env
from maicbf_env.runner import rollout

KEYS = (
    "reach_rate",
    "success_rate",
    "deadlocks",
    "ever_deadlocked",
    "n_reached",
    "n_collided",
    "input_violations",
    "min_agent_distance",
    "min_wall_distance",
    "steps",
)


def run_swap(n, momentum, max_steps=3000):
    counts = {"collision_flags": 0, "violation_flags": 0, "assumption_flags": 0, "all_reached_at": None}
    reached_once = np.zeros(n, dtype=bool)

    def check(t, res):
        counts["collision_flags"] += int(res.info["collision_agent"].sum() + res.info["collision_wall"].sum())
        counts["violation_flags"] += int(res.info["input_violation"].sum())
        counts["assumption_flags"] += int(np.asarray(res.info["filter_assumption_violated"]).sum())
        reached_once[:] |= res.info["reached"]
        if counts["all_reached_at"] is None and reached_once.all():
            counts["all_reached_at"] = t + 1

    t0 = time.perf_counter()
    res = rollout(
        dict(n_agents=n, world="empty", dynamics="quadrotor", scenario="antipodal", max_steps=max_steps),
        "nominal",
        safety={"deadlock_momentum": momentum},
        seed=0,
        on_step=check,
    )
    out = {k: res.metrics[k] for k in KEYS}
    out.update(counts, momentum_steps=res.filter_counters["momentum"], seconds=round(time.perf_counter() - t0, 2))
    print(
        f"\nantipodal N={n} momentum={'on' if momentum else 'off'}: "
        + ", ".join(f"{k}={v:.4g}" if isinstance(v, float) else f"{k}={v}" for k, v in out.items())
    )
    return out, maicbf_env.parallel_env(n_agents=n).config.agent_radius


def _check_safe(out, r):
    assert out["collision_flags"] == 0 and out["n_collided"] == 0
    assert out["violation_flags"] == 0 and out["input_violations"] == 0
    assert out["assumption_flags"] == 0
    assert out["min_agent_distance"] >= 2 * r and out["min_wall_distance"] >= r


@pytest.mark.parametrize("n", [16, 8])
def test_deadlock_momentum_antipodal_swap(n):
    on, r = run_swap(n, momentum=True)
    off, _ = run_swap(n, momentum=False)
    _check_safe(on, r)
    _check_safe(off, r)
    assert on["steps"] == off["steps"] == 3000
    assert on["reach_rate"] >= 0.9
    assert on["reach_rate"] >= off["reach_rate"]
    assert on["momentum_steps"] > 0 and off["momentum_steps"] == 0
