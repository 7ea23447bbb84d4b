"""Inputs users get wrong, the bounded arena, the floor plan across resets, costs, and memory."""

from __future__ import annotations

import gc
import math
import weakref

import numpy as np
import pytest

import maicbf_env
from maicbf_env.runner import rollout
from maicbf_env.swarm import SwarmConfig


def test_unknown_reset_option_is_an_error_listing_valid_ones():
    env = maicbf_env.parallel_env(n_agents=4)
    with pytest.raises(ValueError, match=r"unknown reset option.*'start'.*starts, goals, scenario, world_seed"):
        env.reset(seed=0, options={"start": np.zeros((4, 3))})
    with pytest.raises(ValueError, match="must be a dict"):
        env.reset(options=[1, 2])
    env.reset(seed=0, options={"options": 1})  # what PettingZoo's parallel_api_test sends


def test_world_seed_keeps_the_floor_plan_and_can_be_read_before_reset():
    env = maicbf_env.parallel_env(n_agents=8, world="maze", world_seed=3)
    plan = env.swarm.build_world()
    env.reset(seed=0)
    first = env.swarm.world.walls.copy()
    env.reset(seed=1)
    assert np.array_equal(env.swarm.world.walls, first) and np.array_equal(plan.walls, first)
    free = maicbf_env.parallel_env(n_agents=8, world="maze")
    free.reset(seed=0)
    a = free.swarm.world.walls.copy()
    free.reset(seed=1)
    assert not np.array_equal(free.swarm.world.walls, a)  # without a world_seed every reset draws a maze
    # per reset as an option, and starts placed against the walls known in advance
    free.reset(seed=5, options={"world_seed": 3})
    assert np.array_equal(free.swarm.world.walls, first)
    s_xy, g_xy = plan.sample_starts_goals(8, 0.1, np.random.default_rng(0))
    env.reset(seed=9, options={"starts": s_xy, "goals": g_xy})
    np.testing.assert_allclose(env.swarm.positions[:, :2], s_xy)


def test_bad_start_values_name_the_option_and_unknown_agents_are_refused():
    env = maicbf_env.parallel_env(n_agents=4)
    with pytest.raises(ValueError, match="'starts'"):
        env.reset(options={"starts": "abc", "goals": np.zeros((4, 2))})
    with pytest.raises(ValueError, match="unknown agent 'bogus'"):
        env.observation_space("bogus")
    with pytest.raises(ValueError, match="unknown agent"):
        env.action_space("agent_4")


def test_commands_outside_the_box_are_clipped_and_reported_or_refused():
    env = maicbf_env.parallel_env(n_agents=2, world="empty")
    env.reset(seed=0)
    u = np.zeros((2, 3))
    u[0] = 1e6
    res = env.step_array(u)
    hi = env.swarm.action_bounds()[1]
    assert res.info["action_clipped"].tolist() == [True, False]
    assert res.info["input_violation"][0]  # clipped to the Box, still beyond the limits: counted
    assert np.all(np.abs(env.swarm.velocities[0]) <= hi[2] * 0.05 + 1e-12)  # one step of the Box, not 1e6
    strict = maicbf_env.parallel_env(n_agents=2, world="empty", out_of_box="error")
    strict.reset(seed=0)
    with pytest.raises(ValueError, match="agent_0.*outside the action space"):
        strict.step_array(u)


def test_random_policy_stays_in_the_arena_and_leaving_is_flagged_and_costed():
    env = maicbf_env.parallel_env(n_agents=16, world="empty", max_steps=2000)
    lo, hi = None, None
    flags = {"oob": 0, "cost": 0.0, "cost_input": 0.0}

    def check(t, res):
        flags["oob"] += int(res.info["out_of_bounds"].sum())
        flags["cost"] += float(res.info["cost"].sum())
        flags["cost_input"] += float(res.info["cost_input"].sum())
        flags["last"] = res.info["out_of_bounds"]
        assert np.all(res.info["cost"][res.info["out_of_bounds"]] == 1.0)

    rollout(env, "random", seed=0, on_step=check)
    lo, hi = env.swarm.arena_bounds()
    pos = env.swarm.positions
    assert np.all(pos >= lo) and np.all(pos <= hi)  # clamped back into the arena box (xy and z)
    assert flags["oob"] > 0 and flags["cost"] >= flags["oob"] and flags["cost_input"] > 0


def test_filtered_agents_never_reach_the_arena_boundary_in_xy():
    """The boundary walls keep filtered agents r inside the arena, so the xy clamp never acts on them."""
    env = maicbf_env.parallel_env(n_agents=32, world="empty", max_steps=300)
    side, r = env.config.area_size, env.config.agent_radius

    def check(t, res):
        xy = env.swarm.positions[:, :2]
        assert np.all(xy >= r) and np.all(xy <= side - r)

    res = rollout(env, "random", safety="mpc-icbf", seed=1, on_step=check)
    assert res.metrics["collision_avoidance_pct"] == 100.0


@pytest.mark.parametrize(
    "option,value,match",
    [
        ("dt", 0.0, "dt must be a positive"),
        ("dt", math.nan, "dt must be"),
        ("dt", -0.05, "dt must be"),
        ("n_neighbors", -1, "n_neighbors must be an integer >= 0"),
        ("n_neighbors", 2.5, "n_neighbors must be an integer"),
        ("n_wall_obs", -1, "n_wall_obs must be"),
        ("wall_sensing_radius", math.nan, "wall_sensing_radius"),
        ("wall_sensing_radius", -1.0, "wall_sensing_radius"),
        ("reach_tolerance", -1.0, "reach_tolerance"),
        ("action_scale", 0.0, "action_scale"),
        ("action_scale", 0.5, "action_scale must be >= 1"),
        ("sensing_radius", math.nan, "sensing_radius"),
        ("sensing_radius", math.inf, "sensing_radius"),
        ("max_steps", 0, "max_steps"),
        ("area_size", -3.0, "area_size"),
        ("agent_radius", math.nan, "agent_radius"),
        ("z_band", (2.0, 1.0), "z_band"),
        ("z_band", "ab", "z_band"),
        ("deadlock_window", 0, "deadlock_window"),
        ("stop_speed", 0.0, "stop_speed"),
        ("goal_bonus", math.inf, "goal_bonus"),
        ("out_of_box", "wrap", "out_of_box"),
        ("world", "moon", "unknown world"),
        ("arena_height", 0.5, "arena_height"),
        ("world_seed", -1, "world_seed"),
        ("n_agents", 0, "n_agents"),
        ("n_agents", True, "n_agents"),
    ],
)
def test_every_env_option_is_validated_with_a_message_naming_it(option, value, match):
    with pytest.raises(ValueError, match=match):
        maicbf_env.parallel_env(n_agents=4, **{option: value}) if option != "n_agents" else maicbf_env.parallel_env(
            n_agents=value
        )


def test_collision_detection_does_not_depend_on_the_sensing_radius():
    env = maicbf_env.parallel_env(n_agents=2, world="empty", sensing_radius=0.05, max_steps=400)
    starts = np.array([[5.0, 5.0, 1.0], [5.3, 5.0, 1.0]])
    env.reset(seed=0, options={"starts": starts, "goals": starts[::-1].copy()})
    u = np.zeros((2, 3))
    for _ in range(200):  # push them together (no filter): they must be flagged when they meet
        x = env.swarm.state
        u[:, 0] = np.where(x[:, 0] < 5.15, 0.6, -0.6) - 3.0 * x[:, 6]
        res = env.step_array(np.clip(u, *env.swarm.action_bounds()))
        if res.info["collision_agent"].any():
            break
    d = np.linalg.norm(env.swarm.positions[0] - env.swarm.positions[1])
    assert res.info["collision_agent"].any() == (d < 0.2) and d < 0.2


def test_closed_env_is_garbage_collected():
    env = maicbf_env.parallel_env(n_agents=64)
    env.reset(seed=0)
    env.observation_space("agent_0")
    env.action_space("agent_1")
    ref = weakref.ref(env)
    env.close()
    del env
    gc.collect()
    assert ref() is None


def test_sb3_vec_env_accepts_seed():
    sb3 = pytest.importorskip("stable_baselines3")
    pytest.importorskip("supersuit")
    from maicbf_env.utils import sb3_vec_env

    def run():
        vec = sb3_vec_env(maicbf_env.parallel_env(n_agents=4, world="empty", max_steps=30), n_envs=2)
        model = sb3.PPO("MlpPolicy", vec, seed=0, n_steps=16, batch_size=32, n_epochs=1, device="cpu")
        model.learn(64)
        return model.predict(vec.reset(), deterministic=True)[0]

    a, b = run(), run()
    assert a.shape == (8, 3) and np.array_equal(a, b)


def test_config_defaults_resolve():
    env = maicbf_env.parallel_env(n_agents=4)
    c = env.config
    assert isinstance(c, SwarmConfig) and c.arena_height == c.z_band[1] + 1.5 and c.out_of_box == "clip"


def test_starts_exactly_2r_apart_are_accepted_as_separated():
    env = maicbf_env.parallel_env(n_agents=2, world="empty")
    r = env.config.agent_radius
    starts = np.array([[5.0, 5.0, 1.0], [5.0 + 2 * r, 5.0, 1.0]])
    env.reset(seed=0, options={"starts": starts, "goals": starts + [[0, 2.0, 0], [0, -2.0, 0]]})
    with pytest.raises(ValueError, match="overlap"):
        env.reset(
            seed=0,
            options={"starts": starts - [[0, 0, 0], [1e-9, 0, 0]], "goals": starts + [[0, 2.0, 0], [0, -2.0, 0]]},
        )


def test_out_of_bounds_flags_exactly_the_agents_that_left_and_are_put_back():
    """The flag is "left the arena box this step"; those agents are put back on its boundary
    (outward velocity zeroed), in xy and in altitude."""
    env = maicbf_env.parallel_env(n_agents=2, world="empty", max_steps=50)
    env.reset(seed=0)
    sw = env.swarm
    lo, hi = sw.arena_bounds()
    sw.state[0, 2], sw.state[0, 5] = 0.001, -0.2  # about to go through the floor
    sw.state[1, 2], sw.state[1, 5] = hi[2] - 0.001, 0.2  # through the ceiling
    res = env.step_array(np.zeros((2, 3)))
    assert res.info["out_of_bounds"].tolist() == [True, True]
    assert sw.positions[0, 2] == 0.0 and sw.velocities[0, 2] == 0.0
    assert sw.positions[1, 2] == hi[2] and sw.velocities[1, 2] == 0.0
    res = env.step_array(np.zeros((2, 3)))
    assert not res.info["out_of_bounds"].any()  # on the boundary is inside
