"""The env's compiled observation assembly (maicbf_env/_kernels.py) writes the numpy code's
observation bit for bit (signed zeros of absent entries included), on the same trajectory."""

from __future__ import annotations

import numpy as np
import pytest

import maicbf_env
from maicbf_env import _kernels

pytestmark = pytest.mark.skipif(not _kernels.available(), reason="numba is not installed")


@pytest.mark.parametrize(
    "kw",
    [
        dict(n_agents=300, world="maze"),
        dict(n_agents=64, world="empty"),
        dict(n_agents=200, world="maze", dynamics="double_integrator"),
        dict(n_agents=40, world="maze", sensing_radius=0.8),
    ],
)
def test_compiled_obs_match_numpy(kw, monkeypatch):
    envs = [maicbf_env.parallel_env(max_steps=10**6, **kw) for _ in range(2)]
    rng = np.random.default_rng(0)
    outs = []
    for e in envs:
        o, _ = e.reset(seed=3)
        outs.append(np.stack([o[a] for a in e.possible_agents]))
    sws = [e.unwrapped.swarm for e in envs]
    absent = 0
    for t in range(25):
        np.testing.assert_array_equal(outs[0].view(np.uint32), outs[1].view(np.uint32))
        lim = sws[0].model.u_limit
        u = rng.uniform(-1, 1, (sws[0].n, len(lim))) * lim * 2.0
        res = []
        for k, sw in enumerate(sws):
            monkeypatch.setattr(_kernels, "enabled", (lambda: False) if k == 0 else (lambda: True))
            res.append(sw.step(u))
        outs = [r.obs for r in res]
        for key in res[0].info:
            np.testing.assert_array_equal(res[0].info[key], res[1].info[key], err_msg=key)
        np.testing.assert_array_equal(res[0].reward, res[1].reward)
        lay = sws[0].layout
        absent += int((~lay.structured(outs[0]).neighbour_mask).sum() + (~lay.structured(outs[0]).wall_mask).sum())
    np.testing.assert_array_equal(outs[0].view(np.uint32), outs[1].view(np.uint32))
    assert absent > 0  # the absent-entry branches ran


@pytest.mark.parametrize("use_kernel", [False, True])
def test_neighbours_equal_the_tree_query(use_kernel, monkeypatch):
    """Swarm.neighbors (Verlet lists, numpy or kernel picks) = cKDTree.query without the self
    column, step after step (list rebuilds and reuses), and with exact ties (agents on a lattice)."""
    from scipy.spatial import cKDTree

    monkeypatch.setattr(_kernels, "enabled", lambda: use_kernel)
    env = maicbf_env.parallel_env(n_agents=400, world="empty", max_steps=10**6)
    env.reset(seed=1)
    sw = env.unwrapped.swarm
    rng = np.random.default_rng(2)
    c = sw.config
    for t in range(30):
        if t == 20:  # a lattice: many equal distances (ambiguous rows take the tree query)
            g = np.stack(np.meshgrid(np.arange(20), np.arange(20)), -1).reshape(-1, 2) * 0.4 + 1.0
            sw.state[:, sw.model.pos_idx[:2]] = g
        d, idx = sw.neighbors()
        pos = sw.positions
        rd, ri = cKDTree(pos).query(pos, k=c.n_neighbors + 1, distance_upper_bound=c.sensing_radius)
        np.testing.assert_array_equal(d, rd[:, 1:])
        fin = np.isfinite(rd[:, 1:])
        np.testing.assert_array_equal(np.where(fin, idx, -1), np.where(fin, ri[:, 1:], -1))
        lim = sw.model.u_limit
        sw.step(rng.uniform(-1, 1, (sw.n, len(lim))) * lim)


@pytest.mark.parametrize("world", ["maze", "paper_maze"])
def test_wall_picks_kernel_matches_numpy(world, monkeypatch):
    """World.nearest_walls from the short lists: the kernel's picks give the numpy code's distances,
    wall indices and closest points bit for bit (signed zeros included), step after step, with
    points on cell corners and edges (ties, rows redone exactly) and at -0.0."""
    worlds = []
    for _ in range(2):  # one world per path: each keeps (and re-lists) its own short lists
        env = maicbf_env.parallel_env(n_agents=400, world=world)
        env.reset(seed=0)
        worlds.append(env.unwrapped.swarm.world)
    rng = np.random.default_rng(0)
    xy = env.unwrapped.swarm.positions[:, :2].copy()
    vel = rng.normal(0, 0.01, xy.shape)
    seen_lists = 0
    for t in range(40):
        xy = xy + vel
        if t == 20:
            xy[:50] = np.round(xy[:50] * 4) / 4  # grid corners and edges: equal distances
            xy[50:60, 1] = -0.0
        if t == 30:
            xy[100:200] += rng.normal(0, 0.5, (100, 2))  # jumps: many rows re-listed, lists widen
        outs = []
        for on, w in zip((False, True), worlds):
            monkeypatch.setattr(_kernels, "enabled", lambda on=on: on)
            outs.append(w.nearest_walls(xy, 4, 1.5))
        for a, b in zip(*outs):
            assert a.dtype == b.dtype and a.shape == b.shape
            if a.dtype == np.float64:
                a, b = a.view(np.int64), b.view(np.int64)
            np.testing.assert_array_equal(a, b)
        la, lb = (next(iter(w._grid_tables().lists.values())) for w in worlds)
        if la.walls is not None:
            seen_lists += 1
            np.testing.assert_array_equal(la.walls, lb.walls)
            np.testing.assert_array_equal(la.reach2, lb.reach2)
            np.testing.assert_array_equal(la.origin, lb.origin)
            for ca, cb in zip(la.boxes, lb.boxes):
                np.testing.assert_array_equal(ca, cb)
    assert seen_lists > 30  # the short lists (the kernels' input and output) were in use


@pytest.mark.parametrize("world", ["maze", "empty"])
def test_route_waypoints_reuse_the_observation(world):
    """Swarm.route_waypoints() (the safety filter's momentum route hook) = world.next_waypoint at
    the current positions: the latest observation's while the agents have not moved, recomputed
    once they have (state edited behind the swarm's back)."""
    env = maicbf_env.parallel_env(n_agents=64, world=world)
    env.reset(seed=0)
    sw = env.unwrapped.swarm

    def fresh():
        return sw.world.next_waypoint(np.ascontiguousarray(sw.positions[:, :2]), sw.goals[:, :2])[0]

    for _ in range(5):
        sw.step(np.full((sw.n, sw.n_input), 0.1))
        np.testing.assert_array_equal(sw.route_waypoints(), fresh())
    before = sw.route_waypoints()
    sw.state[:, sw.model.pos_idx[0]] += 0.6  # moved without a step: not the cached answer
    if world == "maze":
        assert not np.array_equal(before, fresh())  # some agents changed cell
    np.testing.assert_array_equal(sw.route_waypoints(), fresh())
    assert sw.route_waypoints() is not sw.route_waypoints()  # callers get their own copy


@pytest.mark.parametrize("dim, side, radius", [(3, 40.0, 2.1), (2, 20.0, 1.0), (3, 2.0, 1.0)])
def test_verlet_lists_kernel_match_the_pair_query(dim, side, radius):
    """The neighbour search's lists built on a grid = cKDTree.query_pairs(radius) plus self, per
    agent (pairs at exactly the radius included); a crowd is refused (the tree answers)."""
    from scipy.spatial import cKDTree

    rng = np.random.default_rng(dim)
    n = 1500
    pos = rng.uniform(0, side, (n, dim))
    pos[:10] = np.round(pos[:10])
    pos[10:20] = pos[:10]
    pos[10:20, 0] += radius
    lst, crowd = _kernels.verlet_lists(pos, radius, 64)
    if side < 5:  # 1500 agents in 2 m x 2 m: a crowd
        assert lst is None and crowd
        return
    ref = [{i} for i in range(n)]
    for a, b in cKDTree(pos).query_pairs(radius, output_type="ndarray"):
        ref[a].add(b)
        ref[b].add(a)
    assert [set(lst[:, i][lst[:, i] < n].tolist()) for i in range(n)] == ref
    assert lst.shape[0] == max(len(s) for s in ref)


@pytest.mark.parametrize("seed", [0, 1])
def test_waypoint_kernels_match_numpy(seed, monkeypatch):
    """World.next_waypoint with its cache's per-row work and the last leg in kernels = the numpy
    code, bit for bit (waypoints, remaining lengths and the cache's cells, origins and margins),
    step after step, cells changing, points on cell edges, a jump of many rows, and -0.0."""
    worlds = []
    for _ in range(2):  # one world per path: each keeps its own cache
        env = maicbf_env.parallel_env(n_agents=300, world="maze")
        env.reset(seed=seed)
        worlds.append(env.unwrapped.swarm.world)
    sw = env.unwrapped.swarm
    rng = np.random.default_rng(seed)
    xy = sw.positions[:, :2].copy()
    goals = sw.goals[:, :2].copy()
    vel = rng.normal(0, 0.05, xy.shape)
    changed, prev = 0, None
    for t in range(40):
        xy = xy + vel
        if t == 15:
            xy[:30] = np.round(xy[:30] / worlds[0].grid_cell) * worlds[0].grid_cell  # on cell edges
            xy[30:40, 0] = -0.0
        if t == 25:
            xy[50:150] += rng.normal(0, 2.0, (100, 2))
        outs = []
        for on, w in zip((False, True), worlds):
            monkeypatch.setattr(_kernels, "enabled", lambda on=on: on)
            outs.append(w.next_waypoint(xy, goals))
        for a, b in zip(*outs):
            np.testing.assert_array_equal(a.view(np.int64), b.view(np.int64))
        ca, cb = (w._wp_cache for w in worlds)
        for name in ("cells", "origin", "margin2", "next_cells", "hops"):
            np.testing.assert_array_equal(getattr(ca, name), getattr(cb, name), err_msg=name)
        changed += prev is not None and not np.array_equal(prev, ca.cells)
        prev = ca.cells
    assert changed > 10  # cells changed on most steps (the cache's update branches ran)


@pytest.mark.parametrize("n_agents", [64, 1024])
def test_next_cell_kernel_matches_numpy(n_agents, monkeypatch):
    """The maze tree's next cell and hops (binary lifting) from the kernel = the numpy code, on
    random cell pairs (same cell, ancestors, siblings)."""
    env = maicbf_env.parallel_env(n_agents=n_agents, world="maze")
    env.reset(seed=1)
    w = env.unwrapped.swarm.world
    rng = np.random.default_rng(0)
    G = w.n_cells_side**2
    a, b = rng.integers(0, G, 4000), rng.integers(0, G, 4000)
    b[:100] = a[:100]
    b[100:200] = w.maze_tree["parent"][a[100:200]]
    outs = []
    for on in (False, True):
        monkeypatch.setattr(_kernels, "enabled", lambda on=on: on)
        outs.append(w._next_cell(a, b))
    for x, y in zip(*outs):
        np.testing.assert_array_equal(x, y)
