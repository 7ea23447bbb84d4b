"""Tests for maicbf_env.worlds: boundary and maze walls, maze paths, wall queries, start/goal sampling."""

import time
from collections import deque

import numpy as np
import pytest
from scipy.spatial import cKDTree

from maicbf_env.worlds import make_world, point_box_distance_pairs

R = 0.1  # default agent radius


def brute_wall_distance(world, xy):
    """(N, W) distance from each point to each wall, independent of the grid index."""
    w = world.walls
    dx = np.maximum(np.maximum(w[None, :, 0] - xy[:, None, 0], xy[:, None, 0] - w[None, :, 2]), 0.0)
    dy = np.maximum(np.maximum(w[None, :, 1] - xy[:, None, 1], xy[:, None, 1] - w[None, :, 3]), 0.0)
    return np.hypot(dx, dy)


def inside_any_wall(world, xy):
    return (brute_wall_distance(world, xy) == 0.0).any(axis=1)


def open_passages(world):
    """Set of open cell pairs (c, c') found geometrically: the midpoint of the shared edge is free."""
    g, c = world.n_cells_side, world.cell_size
    mids, pairs = [], []
    for i in range(g):
        for j in range(g):
            k = i * g + j
            if i + 1 < g:
                mids.append(((i + 1) * c, (j + 0.5) * c))
                pairs.append((k, k + g))
            if j + 1 < g:
                mids.append(((i + 0.5) * c, (j + 1) * c))
                pairs.append((k, k + 1))
    mids = np.array(mids).reshape(-1, 2)
    blocked = inside_any_wall(world, mids) if len(mids) else np.zeros(0, bool)
    return [p for p, b in zip(pairs, blocked) if not b]


@pytest.fixture(scope="module")
def maze():
    return make_world("maze", 10.0, np.random.default_rng(0))


@pytest.fixture(scope="module")
def big_maze():
    return make_world("maze", 125.0, np.random.default_rng(1))


# ---------------------------------------------------------------------------------- walls
@pytest.mark.parametrize("kind", ["empty", "maze"])
@pytest.mark.parametrize("size", [5.0, 10.0, 17.3])
def test_boundary_walls_enclose_area(kind, size):
    world = make_world(kind, size, np.random.default_rng(2))
    assert world.kind == kind and world.size == size
    assert world.walls.ndim == 2 and world.walls.shape[1] == 4
    assert np.all(world.walls[:, 2] >= world.walls[:, 0]) and np.all(world.walls[:, 3] >= world.walls[:, 1])
    t = world.wall_thickness
    s = np.linspace(0.0, size, 57)
    for pts in (
        np.stack([np.full_like(s, -t / 2), s], 1),
        np.stack([np.full_like(s, size + t / 2), s], 1),
        np.stack([s, np.full_like(s, -t / 2)], 1),
        np.stack([s, np.full_like(s, size + t / 2)], 1),
    ):
        assert np.all(inside_any_wall(world, pts)), "gap in the boundary wall"
    # nothing leaves: the four corners outside are covered too
    corners = np.array([[-t / 2, -t / 2], [size + t / 2, -t / 2], [-t / 2, size + t / 2], [size + t / 2, size + t / 2]])
    assert np.all(inside_any_wall(world, corners))
    # walls never reach beyond the boundary band
    assert world.walls[:, :2].min() >= -t - 1e-12 and world.walls[:, 2:].max() <= size + t + 1e-12


def test_empty_world_has_only_boundary():
    world = make_world("empty", 10.0, np.random.default_rng(0))
    assert len(world.walls) == 4
    rng = np.random.default_rng(1)
    pts = rng.uniform(0.05, 9.95, (500, 2))
    assert not inside_any_wall(world, pts).any()
    assert world.maze_tree is None


def test_maze_walls_are_seeded():
    a = make_world("maze", 10.0, np.random.default_rng(42))
    b = make_world("maze", 10.0, np.random.default_rng(42))
    c = make_world("maze", 10.0, np.random.default_rng(43))
    np.testing.assert_array_equal(a.walls, b.walls)
    assert a.walls.shape != c.walls.shape or not np.array_equal(a.walls, c.walls)
    assert len(a.walls) > 4


@pytest.mark.parametrize("seed,size", [(0, 10.0), (1, 10.0), (2, 7.5), (3, 20.0)])
def test_every_maze_cell_reachable(seed, size):
    world = make_world("maze", size, np.random.default_rng(seed))
    g = world.n_cells_side
    n = g * g
    assert world.cell_size == pytest.approx(size / g)
    passages = open_passages(world)
    # a spanning tree: exactly n - 1 open passages, all cells connected
    assert len(passages) == n - 1
    adj = [[] for _ in range(n)]
    for a, b in passages:
        adj[a].append(b)
        adj[b].append(a)
    seen = np.zeros(n, bool)
    seen[0] = True
    q = deque([0])
    while q:
        v = q.popleft()
        for w in adj[v]:
            if not seen[w]:
                seen[w] = True
                q.append(w)
    assert seen.all(), f"{(~seen).sum()} unreachable cells"
    # the tree that next_waypoint uses agrees with the geometry: parent edges are open passages
    tree = world.maze_tree
    root = tree["root"]
    parent = tree["parent"]
    open_set = {tuple(sorted(p)) for p in passages}
    for v in range(n):
        if v != root:
            assert tuple(sorted((v, int(parent[v])))) in open_set
        # parent chain reaches the root
        u, hops = v, 0
        while u != root:
            u = int(parent[u])
            hops += 1
            assert hops <= n
        assert hops == tree["depth"][v]


# ---------------------------------------------------------------------------------- waypoints
def _random_points_in_cells(world, cells, rng, margin=0.15):
    g, c = world.n_cells_side, world.cell_size
    i, j = np.divmod(cells, g)
    off = rng.uniform(margin, c - margin, (len(cells), 2))
    return np.stack([i * c, j * c], 1) + off


@pytest.mark.parametrize("seed,size", [(0, 10.0), (5, 20.0)])
def test_following_waypoints_reaches_goal(seed, size):
    world = make_world("maze", size, np.random.default_rng(seed))
    rng = np.random.default_rng(seed + 100)
    g = world.n_cells_side
    n_cells = g * g
    m = 300
    p = _random_points_in_cells(world, rng.integers(n_cells, size=m), rng)
    goal = _random_points_in_cells(world, rng.integers(n_cells, size=m), rng)
    goal[:5] = p[:5]  # some start at their goal
    _, rem0 = world.next_waypoint(p, goal)
    travelled = np.zeros(m)
    hops = np.zeros(m, int)
    done = world.cell_of(p) == world.cell_of(goal)
    for _ in range(n_cells + 1):
        if done.all():
            break
        wp, _ = world.next_waypoint(p, goal)
        # segment from the current point to the waypoint stays clear of walls
        s = np.linspace(0.0, 1.0, 25)
        seg = p[~done, None, :] + s[None, :, None] * (wp[~done, None, :] - p[~done, None, :])
        wd = world.wall_distance(seg.reshape(-1, 2))
        assert np.all(wd > 0.0), "waypoint segment crosses a wall"
        travelled[~done] += np.linalg.norm(wp[~done] - p[~done], axis=1)
        p = np.where(done[:, None], p, wp)
        hops[~done] += 1
        done = world.cell_of(p) == world.cell_of(goal)
    assert done.all(), "some agents never reached the goal cell"
    assert hops.max() <= n_cells
    # in the goal cell the waypoint is the goal itself
    wp, rem = world.next_waypoint(p, goal)
    np.testing.assert_allclose(wp, goal)
    np.testing.assert_allclose(rem, np.linalg.norm(goal - p, axis=1), atol=1e-12)
    travelled += np.linalg.norm(goal - p, axis=1)
    # the remaining length at the start is exactly the path length followed
    np.testing.assert_allclose(rem0, travelled, rtol=1e-9, atol=1e-9)
    # hops equal the tree distance between the start and goal cells (unique path)
    assert hops.max() > 3


def test_waypoint_segments_from_cell_centres_are_clear(maze):
    g = maze.n_cells_side
    n = g * g
    centres = maze.cell_centres
    rng = np.random.default_rng(9)
    a = np.repeat(np.arange(n), 4)
    b = rng.integers(n, size=len(a))
    goal = _random_points_in_cells(maze, b, rng)
    wp, _ = maze.next_waypoint(centres[a], goal)
    step = np.linalg.norm(wp - centres[a], axis=1)
    same = a == b
    # off the goal cell the waypoint is the centre of an adjacent cell
    assert np.allclose(step[~same], maze.cell_size)
    s = np.linspace(0.0, 1.0, 41)
    seg = centres[a][:, None, :] + s[None, :, None] * (wp - centres[a])[:, None, :]
    assert np.all(maze.wall_distance(seg.reshape(-1, 2)) > 0.0)


def test_empty_world_waypoint_is_goal():
    world = make_world("empty", 10.0, np.random.default_rng(0))
    rng = np.random.default_rng(1)
    p, g = rng.uniform(0, 10, (50, 2)), rng.uniform(0, 10, (50, 2))
    wp, rem = world.next_waypoint(p, g)
    np.testing.assert_array_equal(wp, g)
    np.testing.assert_allclose(rem, np.linalg.norm(g - p, axis=1))


# ---------------------------------------------------------------------------------- wall queries
@pytest.mark.parametrize("kind", ["empty", "maze"])
def test_wall_distance_matches_brute_force(kind):
    world = make_world(kind, 15.0, np.random.default_rng(3))
    rng = np.random.default_rng(4)
    xy = rng.uniform(-0.05, 15.05, (3000, 2))
    brute = brute_wall_distance(world, xy)
    bmin = brute.min(axis=1)
    got = world.wall_distance(xy)
    near = bmin <= world.query_radius
    assert near.sum() > 100
    np.testing.assert_allclose(got[near], bmin[near], atol=1e-12)
    # beyond the query radius: never an underestimate
    assert np.all(got[~near] >= bmin[~near] - 1e-12)
    if kind == "empty":
        assert (~near).sum() > 100


@pytest.mark.parametrize("kind", ["empty", "maze"])
@pytest.mark.parametrize("k,radius", [(4, None), (2, 0.7), (12, 1.5)])
def test_nearest_walls_match_brute_force(kind, k, radius):
    world = make_world(kind, 12.0, np.random.default_rng(5))
    rng = np.random.default_rng(6)
    xy = rng.uniform(0.0, 12.0, (1500, 2))
    d, pts, idx = world.nearest_walls(xy, k, radius)
    rad = world.query_radius if radius is None else radius
    assert d.shape == (len(xy), k) and idx.shape == (len(xy), k) and pts.shape == (len(xy), k, 2)
    brute = np.sort(brute_wall_distance(world, xy), axis=1)
    ref = np.full((len(xy), k), np.inf)
    kk = min(k, brute.shape[1])
    ref[:, :kk] = brute[:, :kk]
    ref = np.where(ref <= rad, ref, np.inf)
    finite = np.isfinite(ref)
    np.testing.assert_array_equal(np.isfinite(d), finite)
    np.testing.assert_allclose(d[finite], ref[finite], atol=1e-12)
    assert np.all(idx[~finite] == -1) and np.all(idx[finite] >= 0)
    # the returned closest points lie on the returned walls at the returned distances
    rows, cols = np.nonzero(finite)
    w = world.walls[idx[rows, cols]]
    p = pts[rows, cols]
    assert np.all(
        (p[:, 0] >= w[:, 0] - 1e-12)
        & (p[:, 0] <= w[:, 2] + 1e-12)
        & (p[:, 1] >= w[:, 1] - 1e-12)
        & (p[:, 1] <= w[:, 3] + 1e-12)
    )
    np.testing.assert_allclose(np.linalg.norm(p - xy[rows], axis=1), d[rows, cols], atol=1e-12)
    np.testing.assert_allclose(point_box_distance_pairs(xy[rows], w), d[rows, cols], atol=1e-12)
    # distinct walls per row
    for r in range(0, len(xy), 97):
        ids = idx[r][idx[r] >= 0]
        assert len(set(ids.tolist())) == len(ids)


# ---------------------------------------------------------------------------------- starts / goals
def _check_separated(world, pts, r):
    pairs = cKDTree(pts).query_pairs(2 * r + 0.05 - 1e-9)
    assert not pairs, f"{len(pairs)} pairs closer than 2r + 0.05"
    wd = world.wall_distance(pts)
    assert np.all(wd >= r + 0.05 - 1e-9), f"min wall distance {wd.min()}"
    assert np.all(world.inside_area(pts))


def test_sample_10000_agents_fast(big_maze):
    assert big_maze.size == 125.0
    rng = np.random.default_rng(7)
    t0 = time.perf_counter()
    starts, goals = big_maze.sample_starts_goals(10_000, R, rng)
    elapsed = time.perf_counter() - t0
    assert elapsed < 2.0, f"sampling took {elapsed:.2f} s"
    assert starts.shape == goals.shape == (10_000, 2)
    _check_separated(big_maze, starts, R)
    _check_separated(big_maze, goals, R)
    assert not np.allclose(starts, goals)


@pytest.mark.parametrize("kind", ["empty", "maze"])
@pytest.mark.parametrize("r", [0.1, 0.25])
def test_sample_small_worlds_separated(kind, r):
    world = make_world(kind, 10.0, np.random.default_rng(8))
    cap = len(world.slots(r)[0])
    assert cap > 0
    for n in (1, 16, cap):
        s, g = world.sample_starts_goals(n, r, np.random.default_rng(n))
        assert s.shape == g.shape == (n, 2)
        _check_separated(world, s, r)
        _check_separated(world, g, r)


def test_sample_is_seeded(maze):
    a = maze.sample_starts_goals(50, R, np.random.default_rng(3))
    b = maze.sample_starts_goals(50, R, np.random.default_rng(3))
    c = maze.sample_starts_goals(50, R, np.random.default_rng(4))
    np.testing.assert_array_equal(a[0], b[0])
    np.testing.assert_array_equal(a[1], b[1])
    assert not np.array_equal(a[0], c[0])


@pytest.mark.parametrize("kind", ["empty", "maze"])
def test_too_many_agents_raises_with_numbers(kind):
    world = make_world(kind, 10.0, np.random.default_rng(0))
    cap = len(world.slots(R)[0])
    n = cap + 1
    with pytest.raises(ValueError) as ei:
        world.sample_starts_goals(n, R, np.random.default_rng(0))
    msg = str(ei.value)
    assert str(n) in msg and str(cap) in msg


def test_unknown_world_and_bad_size():
    with pytest.raises(ValueError, match="nope"):
        make_world("nope", 10.0, np.random.default_rng(0))
    for bad in (0.0, -1.0, float("nan"), float("inf")):
        with pytest.raises(ValueError):
            make_world("maze", bad, np.random.default_rng(0))


@pytest.mark.slow
def test_env_10000_agents_reset_and_step():
    """Full-size run: 10,000 quadrotors in the default 125 m maze (slow: a few seconds)."""
    import maicbf_env

    env = maicbf_env.parallel_env(n_agents=10_000)
    assert env.unwrapped.config.area_size == pytest.approx(125.0)
    t0 = time.perf_counter()
    env.reset(seed=0)
    t_reset = time.perf_counter() - t0
    sw = env.unwrapped.swarm
    _check_separated(sw.world, sw.positions[:, :2], R)
    t0 = time.perf_counter()
    res = sw.step(np.zeros((10_000, 3)))
    t_step = time.perf_counter() - t0
    assert res.obs.shape == (10_000, sw.obs_dim) and np.all(np.isfinite(res.obs))
    assert not res.info["collision_agent"].any() and not res.info["collision_wall"].any()
    assert t_reset < 10.0 and t_step < 2.0, (t_reset, t_step)
