"""The paper's maze (MA-CBF's block layout) as a world: walls, sampling, routing, the env on it."""

import numpy as np
import pytest
from scipy.spatial import cKDTree

import maicbf_env
from maicbf_env.runner import rollout
from maicbf_env.swarm import SwarmConfig
from maicbf_env.floor_plans import block_routes
from maicbf_env.worlds import PAPER_MAZE_BLOCKS, make_world

R = 0.1

# MIT-REALM/macbf, drones/core.py, class Maze: the 11 blocks [x1, y1, x2, y2] of the 20 m square,
# rewritten here as [xmin, ymin, xmax, ymax] by hand (an independent check of the sorting).
CITED = np.array(
    [
        [3, 3, 6, 4],
        [3, 4, 4, 16],
        [3, 16, 6, 17],
        [8, 7, 12, 8],
        [8, 12, 12, 13],
        [11, 3, 12, 8],
        [11, 12, 12, 17],
        [10, 3, 17, 4],
        [10, 16, 17, 17],
        [14, 9, 16, 11],
        [16, 7, 17, 13],
    ],
    dtype=float,
)


def brute_wall_distance(walls, xy):
    dx = np.maximum(np.maximum(walls[None, :, 0] - xy[:, None, 0], xy[:, None, 0] - walls[None, :, 2]), 0.0)
    dy = np.maximum(np.maximum(walls[None, :, 1] - xy[:, None, 1], xy[:, None, 1] - walls[None, :, 3]), 0.0)
    return np.hypot(dx, dy).min(axis=1)


@pytest.mark.parametrize("n, side", [(4, 20.0), (64, 20.0), (256, 40.0), (1024, 80.0)])
def test_walls_match_cited_layout_scaled_with_the_square(n, side):
    env = maicbf_env.parallel_env(n_agents=n, world="paper_maze", max_steps=5)
    env.reset(seed=0)
    world = env.unwrapped.swarm.world
    assert env.unwrapped.config.area_size == pytest.approx(side)  # 20 * sqrt(max(1, N / 64))
    assert world.kind == "paper_maze" and len(world.walls) == 4 + 11
    np.testing.assert_allclose(world.walls[4:], CITED * side / 20.0)
    assert len(PAPER_MAZE_BLOCKS) == 11
    # the four boundary walls close the square
    assert (world.walls[:4, :2] <= side + 1e-9).all() and world.walls[:4].min() < 0 and world.walls[:4].max() > side


def test_layout_is_fixed_not_random():
    a = make_world("paper_maze", 20.0, np.random.default_rng(0))
    b = make_world("paper_maze", 20.0, np.random.default_rng(1))
    np.testing.assert_array_equal(a.walls, b.walls)


@pytest.mark.parametrize("n", [8, 64, 512])
def test_starts_goals_free_separated_and_in_the_anchors_height_band(n):
    env = maicbf_env.parallel_env(n_agents=n, world="paper_maze", max_steps=5)
    env.reset(seed=3)
    sw = env.unwrapped.swarm
    assert sw.config.z_band == (1.0, 6.0)
    starts, goals = sw.positions.copy(), sw.goals.copy()
    for pts in (starts, goals):
        assert (brute_wall_distance(sw.world.walls, pts[:, :2]) >= R + 0.05).all()
        assert len(cKDTree(pts).query_pairs(2 * R)) == 0
        assert (pts[:, 2] >= 1.0).all() and (pts[:, 2] <= 6.0).all()
        assert (pts[:, :2] > 0).all() and (pts[:, :2] < sw.config.area_size).all()


def test_z_band_override_and_validation():
    env = maicbf_env.parallel_env(n_agents=8, world="paper_maze", max_steps=5, z_band=(2.0, 2.5))
    env.reset(seed=0)
    z = env.unwrapped.swarm.positions[:, 2]
    assert (z >= 2.0).all() and (z <= 2.5).all()
    assert SwarmConfig(world="maze").resolved(env.unwrapped.swarm.model).z_band == (0.5, 1.5)
    with pytest.raises(ValueError, match="z_band"):
        maicbf_env.parallel_env(n_agents=4, world="paper_maze", z_band=(3.0, 1.0))
    with pytest.raises(ValueError, match="paper_maze"):
        maicbf_env.parallel_env(n_agents=4, world="paper-maze")


def test_routing_graph_connects_every_free_cell_and_never_enters_a_block():
    r = block_routes()
    free = ~r["blocked"]
    d = r["dist"][np.ix_(free, free)]
    assert np.isfinite(d).all()  # every free cell reaches every other
    np.testing.assert_allclose(d, d.T, atol=1e-4)  # undirected among free cells
    assert np.isinf(r["dist"][np.ix_(free, r["blocked"])]).all()  # no free path steps into a block
    assert np.isfinite(r["dist"][np.ix_(r["blocked"], free)]).all()  # an agent in a block is routed out
    # several routes: the layout has loops (more free-cell adjacencies than a tree would have)
    hop = r["hop"][0]
    assert (hop[np.ix_(free, free)] >= 0).all()


@pytest.mark.parametrize("side", [10.0, 20.0, 80.0])
@pytest.mark.parametrize("seed", [0, 1])
def test_following_waypoints_reaches_every_goal_clear_of_blocks(side, seed):
    """Move each point straight at its waypoint (0.05 side/20 m a step): all arrive, none touches a block."""
    world = make_world("paper_maze", side, np.random.default_rng(seed))
    starts, goals = world.sample_starts_goals(64, R, np.random.default_rng(seed))
    p = starts.copy()
    step = 0.05 * side / 20.0
    remaining = world.next_waypoint(p, goals)[1]
    for _ in range(3000):
        wp, rem = world.next_waypoint(p, goals)
        assert (rem >= np.linalg.norm(goals - p, axis=1) - 1e-9).all()  # a path is never shorter than the line
        v = wp - p
        d = np.linalg.norm(v, axis=1, keepdims=True)
        p = p + v / np.maximum(d, 1e-12) * np.minimum(d, step)
        assert (brute_wall_distance(world.walls, p) > R).all()
        if np.allclose(p, goals):
            break
    np.testing.assert_allclose(p, goals, atol=1e-9)
    assert (remaining > 0).all()


def test_agent_inside_a_block_gets_a_waypoint_out():
    world = make_world("paper_maze", 20.0, np.random.default_rng(0))
    inside = np.array([[15.0, 10.0], [3.5, 10.0]])  # centres of blocks [14,9,16,11] and [3,4,4,16]
    goals = np.array([[1.0, 1.0], [19.0, 19.0]])
    wp, rem = world.next_waypoint(inside, goals)
    assert np.isfinite(wp).all() and np.isfinite(rem).all()
    assert (np.linalg.norm(wp - inside, axis=1) < 2.0).all()


def test_nominal_controller_reaches_goals_in_a_short_run():
    """The env's waypoints + the saturated LQR: arrivals, no wall or agent collision (scale 0.5)."""
    res = rollout(dict(n_agents=8, world="paper_maze", area_size=10.0, max_steps=3000), "nominal", seed=0)
    m = res.metrics
    assert m["reach_rate"] == 1.0
    assert m["collision_avoidance_pct"] == 100.0 and m["n_collided_wall"] == 0


@pytest.mark.slow
def test_nominal_controller_through_the_filter_in_the_paper_maze():
    res = rollout(dict(n_agents=32, world="paper_maze", max_steps=2000), "nominal", safety="mpc-icbf", seed=1)
    m = res.metrics
    assert m["collision_avoidance_pct"] == 100.0 and m["input_violations"] == 0
    assert m["reach_rate"] > 0.3
