"""Unit tests of maicbf_env.metrics on hand-made trajectories with hand-computed answers (fed to
``EpisodeMetrics`` step by step through ``trajectory_metrics.feed_trajectory``)."""

import json
import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from maicbf_env.metrics import EpisodeMetrics, MetricConfig
from maicbf_env.worlds import point_box_distance_pairs
from trajectory_metrics import feed_trajectory, nearest_distance

R = 0.1
DT = 0.05
LIMITS = np.array([0.2, 0.2])

SUMMARY_KEYS = {
    "n_agents",
    "steps",
    "collision_avoidance_pct",
    "n_collided",
    "n_collided_agent",
    "n_collided_wall",
    "deadlocks",
    "ever_deadlocked",
    "input_violations",
    "reach_rate",
    "success_rate",
    "n_reached",
    "min_agent_distance",
    "min_wall_distance",
    "controller_ms_per_step",
    "controller_ms_per_agent_step",
    "mpc_icbf_triggers",
}


def zero_commands(positions, m=2):
    return np.zeros((positions.shape[0] - 1, positions.shape[1], m))


def summarize(positions, goals=None, commands=None, **kw):
    positions = np.asarray(positions, dtype=float)
    if goals is None:
        goals = positions[-1]
    if commands is None:
        commands = zero_commands(positions)
    return feed_trajectory(positions, goals, commands, LIMITS, R, dt=DT, **kw)


def passing_pair(gap, steps=20):
    """Agent 0 moves -x -> +x along y=0, agent 1 moves +x -> -x along y=gap; they cross at t=steps/2."""
    x = np.linspace(-1.0, 1.0, steps + 1)
    pos = np.zeros((steps + 1, 2, 2))
    pos[:, 0, 0] = x
    pos[:, 1, 0] = -x
    pos[:, 1, 1] = gap
    return pos


def hold(start, n_steps):
    """Trajectory segment of one agent standing still at `start` for n_steps transitions."""
    return np.repeat(np.asarray(start, dtype=float)[None], n_steps, axis=0)


def step_flags(n, **over):
    flags = dict(
        collided_agent=np.zeros(n, bool),
        collided_wall=np.zeros(n, bool),
        input_violation=np.zeros(n, bool),
        reached=np.zeros(n, bool),
        speed=np.ones(n),
    )
    flags.update(over)
    return flags


# ---------------------------------------------------------------- collisions


def test_pass_at_015_both_collide():
    out = summarize(passing_pair(0.15))
    assert out["n_collided"] == 2
    assert out["n_collided_agent"] == 2
    assert out["n_collided_wall"] == 0
    assert out["collision_avoidance_pct"] == 0.0
    assert out["min_agent_distance"] == pytest.approx(0.15)
    assert out["min_wall_distance"] == math.inf
    # Both reach their goal (the final position) but collided: no success.
    assert out["reach_rate"] == 1.0
    assert out["success_rate"] == 0.0


def test_pass_at_025_no_collision():
    out = summarize(passing_pair(0.25))
    assert out["n_collided"] == 0
    assert out["collision_avoidance_pct"] == 100.0
    assert out["min_agent_distance"] == pytest.approx(0.25)
    assert out["reach_rate"] == 1.0
    assert out["success_rate"] == 1.0
    assert out["deadlocks"] == 0
    assert out["steps"] == 20


def test_collision_at_initial_state_counts():
    # Overlapping at t=0 (distance 0.1 < 0.2), then far apart.
    pos = np.array([[[0.0, 0.0], [0.1, 0.0]], [[-1.0, 0.0], [1.0, 0.0]], [[-2.0, 0.0], [2.0, 0.0]]])
    out = summarize(pos)
    assert out["n_collided_agent"] == 2
    assert out["min_agent_distance"] == pytest.approx(0.1)


def test_three_dimensional_separation_in_z():
    # Same xy, 0.3 apart in z: no agent-agent collision (distance uses all of d).
    pos = np.zeros((3, 2, 3))
    pos[:, 1, 2] = 0.3
    pos[:, :, 0] = np.arange(3)[:, None] * 0.1
    out = summarize(pos)
    assert out["n_collided_agent"] == 0
    assert out["min_agent_distance"] == pytest.approx(0.3)


def test_wall_touch_vs_clearance():
    # Agent 0 approaches the box [0.5,-1,1,1] from the left up to x=0.45 (distance 0.05 < r).
    # Agent 1 approaches the box [-1,-11,-0.5,-9] from the right up to x=-0.5+0.11 (distance r+0.01).
    walls = np.array([[0.5, -1.0, 1.0, 1.0], [-1.0, -11.0, -0.5, -9.0]])
    steps = 10
    pos = np.zeros((steps + 1, 2, 2))
    pos[:, 0, 0] = np.linspace(0.0, 0.45, steps + 1)
    pos[:, 1, 0] = np.linspace(0.5, -0.5 + R + 0.01, steps + 1)
    pos[:, 1, 1] = -10.0
    out = summarize(pos, walls=walls)
    assert out["n_collided_wall"] == 1
    assert out["n_collided_agent"] == 0
    assert out["collision_avoidance_pct"] == 50.0
    assert out["min_wall_distance"] == pytest.approx(0.05)
    assert out["success_rate"] == 0.5


def test_walls_are_full_height():
    # A 3D agent flying above the box's footprint is inside it (wall distance uses x, y only).
    walls = np.array([[0.0, 0.0, 1.0, 1.0]])
    pos = np.zeros((2, 1, 3))
    pos[:, 0] = [[0.5, 0.5, 5.0], [0.5, 0.5, 6.0]]
    out = summarize(pos, commands=np.zeros((1, 1, 2)), walls=walls)
    assert out["n_collided_wall"] == 1
    assert out["min_wall_distance"] == 0.0


def test_point_box_distance():
    boxes = np.array([[0.0, 0.0, 1.0, 1.0], [2.0, -1.0, 3.0, 0.0]])
    pts = np.array([[0.5, 0.5], [-3.0, 0.5], [4.0, 5.0], [1.0, 1.0]])
    d = point_box_distance_pairs(pts[:, None, :], boxes[None, :, :])
    assert d.shape == (4, 2)
    np.testing.assert_allclose(d[:, 0], [0.0, 3.0, 5.0, 0.0])  # inside, left, corner 3-4-5, on the corner
    np.testing.assert_allclose(d[0, 1], math.hypot(1.5, 0.5))


# ---------------------------------------------------------------- deadlocks


def test_deadlock_window_offline():
    # T = 60 transitions. Goals at x = 5.
    # A: moves 10 steps then stops short of its goal for 50 steps -> deadlocked at end.
    # B: moves 30 steps then stops short of its goal for 30 steps -> not deadlocked (30 < 40).
    # C: moves 10 steps onto its goal then stays 50 steps -> reached, not deadlocked.
    T = 60
    pos = np.zeros((T + 1, 3, 2))
    pos[:, :, 1] = [0.0, 10.0, 20.0]
    a = np.concatenate([np.linspace(0, 1.0, 11), hold(1.0, 50)])
    b = np.concatenate([np.linspace(0, 3.0, 31), hold(3.0, 30)])
    c = np.concatenate([np.linspace(0, 5.0, 11), hold(5.0, 50)])
    pos[:, 0, 0], pos[:, 1, 0], pos[:, 2, 0] = a, b, c
    goals = np.array([[5.0, 0.0], [5.0, 10.0], [5.0, 20.0]])
    out = summarize(pos, goals)
    assert out["deadlocks"] == 1
    assert out["ever_deadlocked"] == 1
    assert out["n_reached"] == 1
    assert out["reach_rate"] == pytest.approx(1 / 3)
    assert out["success_rate"] == pytest.approx(1 / 3)
    assert out["collision_avoidance_pct"] == 100.0


def test_ever_deadlocked_then_moves_on():
    # Stops short of the goal for 45 steps, then moves on for 10 steps.
    pos = np.concatenate([np.linspace(0, 1.0, 6), hold(1.0, 45), np.linspace(1.1, 2.0, 10)])
    traj = np.stack([pos, np.zeros_like(pos)], axis=-1)[:, None, :]
    out = summarize(traj, goals=np.array([[5.0, 0.0]]), commands=np.zeros((len(pos) - 1, 1, 2)))
    assert out["deadlocks"] == 0
    assert out["ever_deadlocked"] == 1
    assert out["n_reached"] == 0


def test_deadlock_boundary_online():
    m = EpisodeMetrics(2)
    stopped = np.array([0.0, 0.02])  # agent 0 below 0.01 m/s, agent 1 above
    for k in range(39):
        dl = m.update(**step_flags(2, speed=stopped))
        assert not dl.any()
    np.testing.assert_array_equal(m.stopped_steps, [39, 0])
    dl = m.update(**step_flags(2, speed=stopped))  # 40th consecutive stopped step
    np.testing.assert_array_equal(dl, [True, False])
    # Exactly stop_speed is not "below": counter resets.
    dl = m.update(**step_flags(2, speed=np.array([0.01, 0.0])))
    np.testing.assert_array_equal(dl, [False, False])
    np.testing.assert_array_equal(m.stopped_steps, [0, 1])
    s = m.summary()
    assert s["deadlocks"] == 0 and s["ever_deadlocked"] == 1


def test_reached_agent_never_deadlocked_and_config_window():
    m = EpisodeMetrics(2, MetricConfig(deadlock_window=6))
    for _ in range(6):
        dl = m.update(**step_flags(2, speed=np.zeros(2), reached=np.array([True, False])))
    np.testing.assert_array_equal(dl, [False, True])
    assert m.summary()["deadlocks"] == 1


# ---------------------------------------------------------------- inputs


def test_input_violation_tolerance():
    pos = np.zeros((3, 3, 2))
    pos[:, :, 1] = [0.0, 1.0, 2.0]
    pos[:, :, 0] = np.arange(3)[:, None] * 0.1
    commands = np.zeros((2, 3, 2))
    commands[1, 0, 1] = 0.2000001  # over the limit -> violation
    commands[:, 1, 0] = 0.2  # exactly at the limit -> fine
    commands[:, 1, 1] = -0.2
    commands[0, 2, 0] = -0.2000001  # negative side over the limit -> violation
    out = summarize(pos, commands=commands)
    assert out["input_violations"] == 2
    commands[1, 0, 1] = 0.2 * (1 + 1e-10)  # within the relative tolerance
    assert summarize(pos, commands=commands)["input_violations"] == 1
    commands[1, 0, 1] = np.nan  # non-finite commands are violations
    assert summarize(pos, commands=commands)["input_violations"] == 2


# ---------------------------------------------------------------- reach / success


def test_reach_and_success_rates_online():
    m = EpisodeMetrics(4)
    # Step 1: agent 0 collides with an agent, agent 1 with a wall.
    m.update(
        **step_flags(
            4,
            collided_agent=np.array([1, 0, 0, 0]),
            collided_wall=np.array([0, 1, 0, 0]),
            min_agent_distance=np.array([0.15, 0.4, 0.4, 0.5]),
            min_wall_distance=0.05,
        )
    )
    # Step 2 (end): agents 0 and 2 are at their goals.
    m.update(
        **step_flags(
            4,
            reached=np.array([True, False, True, False]),
            min_agent_distance=np.array([0.3, 0.3, np.nan, np.inf]),
            min_wall_distance=None,
        )
    )
    s = m.summary()
    assert s["n_collided"] == 2 and s["n_collided_agent"] == 1 and s["n_collided_wall"] == 1
    np.testing.assert_array_equal(m.ever_collided, [True, True, False, False])
    assert s["collision_avoidance_pct"] == 50.0
    assert s["n_reached"] == 2
    assert s["reach_rate"] == 0.5
    assert s["success_rate"] == 0.25  # only agent 2 reached and never collided
    assert s["min_agent_distance"] == pytest.approx(0.15)
    assert s["min_wall_distance"] == pytest.approx(0.05)


def test_reach_uses_end_state_and_tolerance():
    # Agent passes through its goal and leaves: not reached at the end.
    x = np.linspace(0.0, 2.0, 11)
    pos = np.stack([x, np.zeros_like(x)], axis=-1)[:, None, :]
    cmd = np.zeros((10, 1, 2))
    assert summarize(pos, goals=np.array([[1.0, 0.0]]), commands=cmd)["n_reached"] == 0
    # Final distance 0.19 <= default 2r = 0.2 -> reached; with tolerance 0.1 -> not.
    goals = np.array([[2.19, 0.0]])
    assert summarize(pos, goals=goals, commands=cmd)["n_reached"] == 1
    assert summarize(pos, goals=goals, commands=cmd, reach_tolerance=0.1)["n_reached"] == 0


# ---------------------------------------------------------------- timing / filter / summary


def test_controller_timing_and_triggers():
    m = EpisodeMetrics(4)
    s = m.summary()
    assert math.isnan(s["controller_ms_per_step"]) and math.isnan(s["controller_ms_per_agent_step"])
    assert s["mpc_icbf_triggers"] == 0
    for sec in (0.001, 0.003, 0.002, 0.100):
        m.record_controller_time(sec)
    m.record_filter_report(np.array([True, False, True, False]))
    m.record_filter_report(np.array([0, 0, 0, 1]))
    s = m.summary()
    assert s["controller_ms_per_step"] == pytest.approx(2.5)
    assert s["controller_ms_per_agent_step"] == pytest.approx(2.5 / 4)
    assert s["mpc_icbf_triggers"] == 3
    with pytest.raises(ValueError, match="seconds"):
        m.record_controller_time(-1.0)
    m.reset()
    s = m.summary()
    assert math.isnan(s["controller_ms_per_step"]) and s["mpc_icbf_triggers"] == 0 and s["steps"] == 0


def test_shape_validation():
    m = EpisodeMetrics(3)
    with pytest.raises(ValueError, match=r"speed must have shape \(3,\), got \(2,\)"):
        m.update(**step_flags(3, speed=np.zeros(2)))
    with pytest.raises(ValueError, match=r"collided_wall must have shape \(3,\)"):
        m.update(**step_flags(3, collided_wall=np.zeros((3, 1), bool)))
    with pytest.raises(ValueError, match=r"reached must have shape \(3,\)"):
        m.update(**step_flags(3, reached=True))
    with pytest.raises(ValueError, match=r"min_agent_distance.*\(3,\)"):
        m.update(**step_flags(3, min_agent_distance=np.ones(4)))
    with pytest.raises(ValueError, match=r"triggered must have shape \(3,\)"):
        m.record_filter_report(np.zeros(2, bool))
    assert m.steps == 0  # failed updates leave no trace
    with pytest.raises(ValueError):
        EpisodeMetrics(0)
    with pytest.raises(ValueError):
        MetricConfig(deadlock_window=0)


def test_summary_json_and_plain_types():
    m = EpisodeMetrics(2)
    m.update(**step_flags(2, speed=np.zeros(2), min_agent_distance=np.float32(0.3)))
    m.record_controller_time(np.float64(0.004))
    for s in (m.summary(), EpisodeMetrics(2).summary(), summarize(passing_pair(0.15))):
        assert set(s) == SUMMARY_KEYS
        json.loads(json.dumps(s))
        for key, v in s.items():
            assert type(v) in (int, float), (key, type(v))


def test_online_matches_offline():
    pos = passing_pair(0.15)
    offline = summarize(pos)
    m = EpisodeMetrics(2)
    nn = nearest_distance(pos)
    for t in range(1, pos.shape[0]):
        nn_t = np.minimum(nn[t], nn[0]) if t == 1 else nn[t]
        m.update(
            collided_agent=nn_t < 2 * R,
            collided_wall=np.zeros(2, bool),
            input_violation=np.zeros(2, bool),
            reached=np.linalg.norm(pos[t] - pos[-1], axis=-1) <= 2 * R,
            speed=np.linalg.norm(pos[t] - pos[t - 1], axis=-1) / DT,
            min_agent_distance=nn_t,
        )
    assert m.summary() == offline


# ---------------------------------------------------------------- property


@settings(max_examples=25, deadline=None)
@given(n=st.integers(2, 6), t=st.integers(1, 5), seed=st.integers(0, 2**32 - 1))
def test_collision_avoidance_permutation_invariant(n, t, seed):
    rng = np.random.default_rng(seed)
    pos = rng.uniform(-0.6, 0.6, size=(t + 1, n, 2))
    goals = rng.uniform(-0.6, 0.6, size=(n, 2))
    cmd = rng.uniform(-0.3, 0.3, size=(t, n, 2))
    walls = np.array([[0.3, 0.3, 0.6, 0.6]])
    perm = rng.permutation(n)
    a = feed_trajectory(pos, goals, cmd, LIMITS, R, walls=walls)
    b = feed_trajectory(pos[:, perm], goals[perm], cmd[:, perm], LIMITS, R, walls=walls)
    assert a["collision_avoidance_pct"] == b["collision_avoidance_pct"]
    for key in ("n_collided", "n_collided_agent", "n_collided_wall", "input_violations", "n_reached"):
        assert a[key] == b[key]
    assert a["min_agent_distance"] == pytest.approx(b["min_agent_distance"])
    assert a["min_wall_distance"] == pytest.approx(b["min_wall_distance"])
