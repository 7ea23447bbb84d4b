"""Route load of the perfect maze: for every corridor (tree edge) the number of agents whose route
crosses it in each direction, from the episode's starts and goals (no simulation).  In a perfect
maze there is one route between two cells, so this is the traffic every controller must pass.

    python scripts/diagnostics/maze_load.py --agents 1024 --seeds 0 1 2 3 4
"""

from __future__ import annotations

import argparse

import numpy as np

import maicbf_env


def edge_loads(n_agents: int, seed: int, top: int = 3):
    env = maicbf_env.parallel_env(n_agents=n_agents, world="maze")
    env.reset(seed=seed)
    sw = env.unwrapped.swarm
    w = sw.world
    t = w.maze_tree
    a = w.cell_of(np.ascontiguousarray(sw.positions[:, :2]))
    b = w.cell_of(np.ascontiguousarray(sw.goals[:, :2]))
    tin, tout = t["tin"], t["tout"]
    # an agent crosses edge (v, parent v) upwards when its start is in v's subtree and its goal is not
    ins_a = (tin[a][None] >= tin[:, None]) & (tin[a][None] < tout[:, None])  # (cells, agents)
    ins_b = (tin[b][None] >= tin[:, None]) & (tin[b][None] < tout[:, None])
    up, down = (ins_a & ~ins_b).sum(1), (~ins_a & ins_b).sum(1)
    up[t["root"]] = down[t["root"]] = 0
    order = np.argsort(-(up + down))[:top]
    g = w.n_cells_side
    _, route_len = w.next_waypoint(np.ascontiguousarray(sw.positions[:, :2]), sw.goals[:, :2])
    env.close()
    return [
        (int(v // g), int(v % g), int(t["parent"][v] // g), int(t["parent"][v] % g), int(up[v]), int(down[v]))
        for v in order
    ], route_len


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--agents", type=int, default=1024)
    p.add_argument("--seeds", nargs="+", type=int, default=[0, 1, 2, 3, 4])
    a = p.parse_args(argv)
    print(
        "| seed | busiest corridors: cell -> parent cell, agents crossing each way | route length (m) median / 95th pct / max "
        "| steps for the 95th pct at the 0.18 m/s cruise |"
    )
    print("|---|---|---|---|")
    for s in a.seeds:
        rows, length = edge_loads(a.agents, s)
        q = np.percentile(length, [50, 95, 100])
        print(
            f"| {s} | "
            + "; ".join(f"({i},{j})-({pi},{pj}): {u} + {d} = {u + d}" for i, j, pi, pj, u, d in rows)
            + f" | {q[0]:.0f} / {q[1]:.0f} / {q[2]:.0f} | {q[1] / 0.18 / 0.05:.0f} |"
        )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
