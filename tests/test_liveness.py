"""Liveness of the nominal controller through the safety filter (issue 13, docs/deadlocks.md).

The antipodal swap (every agent heads for the antipode of its start: the textbook symmetric jam)
and a dense head-on corridor case in the perfect maze must resolve: every agent at its goal and no
agent deadlocked at the end, with zero collisions and input violations.  Episodes stop once every
agent has arrived (``bench_deadlock.run_cell``).  64 agents and the corridor are fast; 256 is slow.
"""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))
from bench_deadlock import run_cell  # noqa: E402

import maicbf_env  # noqa: E402

KEEP_RIGHT = {"keep_right": 0.15}  # the lanes bench_deadlock uses (docs/deadlocks.md)


def _check_resolved(row):
    print(f"\n{row['scenario']} N={row['n_agents']}: reach {row['reach_rate']} deadlocks {row['deadlocks']} "
          f"(authors {row['deadlocks_authors']}) all reached at {row['all_reached_at']} / {row['max_steps']}, "
          f"{row['wall_s']:.1f} s")
    assert row["n_collided"] == 0 and row["input_violations"] == 0
    assert row["min_agent_distance"] >= 0.2
    assert row["reach_rate"] == 1.0
    assert row["deadlocks"] == 0 and row["deadlocks_authors"] == 0
    assert row["all_reached_at"] is not None


@pytest.mark.parametrize("n", [64, pytest.param(256, marks=pytest.mark.slow)])
def test_antipodal_swap_resolves(n):
    row = run_cell("antipodal", n, True, seed=0, steps=6000 if n == 64 else 12000, policy_kwargs=KEEP_RIGHT,
                   progress=False)
    _check_resolved(row)


def corridor_case(world_seed: int = 3, hops: int = 5):
    """16 agents in a perfect maze of 8 x 8 cells: 8 start in two neighbouring cells at one end of a
    route of ``hops`` cells, 8 in two cells at the other end, and each group's goals are the other's
    starts: two opposite flows through the same one-cell (1.25 m) corridors."""
    env = maicbf_env.parallel_env(n_agents=16, world="maze", world_seed=world_seed)
    sw = env.unwrapped.swarm
    world = sw.build_world(world_seed)
    r = sw.config.agent_radius
    slots, _ = world.slots(r)
    cell = world.cell_of(slots)
    G = world.n_cells_side ** 2
    dist = np.array([[world._tree_distance(np.array([a]), np.array([b]))[0] for b in range(G)] for a in range(G)])
    # the first pair of cells (a, b) `hops` apart whose end cells each have a neighbour on the route
    # away from the other end (so that 8 agents fit at each end)
    for a in range(G):
        for b in range(a + 1, G):
            if dist[a, b] != hops:
                continue
            a2 = [c for c in range(G) if dist[a, c] == 1 and dist[c, b] == hops + 1]
            b2 = [c for c in range(G) if dist[b, c] == 1 and dist[c, a] == hops + 1]
            if a2 and b2 and (cell == a).sum() == (cell == b).sum() == (cell == a2[0]).sum() == (cell == b2[0]).sum() == 4:
                end_a = slots[np.isin(cell, [a, a2[0]])]
                end_b = slots[np.isin(cell, [b, b2[0]])]
                xy_s = np.concatenate([end_a, end_b])
                xy_g = np.concatenate([end_b, end_a])
                z = np.full((16, 1), 1.0)
                env.close()
                return np.concatenate([xy_s, z], 1), np.concatenate([xy_g, z], 1)
    raise AssertionError("no corridor found")


def test_dense_maze_corridor_resolves():
    starts, goals = corridor_case()
    row = run_cell("maze", 16, True, seed=0, policy_kwargs=KEEP_RIGHT, progress=False,
                   env_overrides={"world_seed": 3}, options={"starts": starts, "goals": goals})
    _check_resolved(row)
