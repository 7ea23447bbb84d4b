"""The MARL baselines' training reward (maicbf_env/learning/train_reward.py)."""

from types import SimpleNamespace

import numpy as np
import pytest

import maicbf_env
from maicbf_env.learning.train_reward import TrainReward
from maicbf_env.policies import make


def _info(n, col=None, reached=None):
    z = np.zeros(n, dtype=bool)
    return {
        "collision_agent": z.copy() if col is None else col,
        "collision_wall": z.copy(),
        "input_violation": z.copy(),
        "out_of_bounds": z.copy(),
        "reached": z.copy() if reached is None else reached,
    }


def test_collision_penalty_and_progress_cap_on_a_synthetic_step():
    env = maicbf_env.parallel_env(n_agents=3, world="maze")
    obs, _ = env.reset(seed=0)
    obs = np.stack([obs[a] for a in env.possible_agents])
    lay = env.unwrapped.layout
    pos = list(lay.own.start + i for i in lay.pos_idx)
    tr = TrainReward(env, collision_penalty=10.0, cap_progress=True)
    tr.reset(obs)
    nxt = obs.copy()
    nxt[:, pos[0]] += [0.005, 0.005, 0.03]  # flown this step (m); the envelope allows 0.2 m/s x 0.05 s = 0.01
    progress = np.array([0.004, 0.5, 0.03])  # agent 1: 0.5 m of path progress (a wall crossed)
    col = np.array([False, False, True])
    env_r = (10.0 * progress - 1.0 * col).astype(np.float32)
    train, env_out = tr(SimpleNamespace(obs=nxt, reward=env_r, info=_info(3, col=col)))
    np.testing.assert_allclose(env_out, env_r, atol=1e-6)
    # agent 0 unchanged; agent 1 paid only for the 0.005 m it flew; agent 2 flew 0.03 m, paid for the
    # envelope's 0.01 m, and pays 10 per collision step (0.1 mm slack on each cap)
    np.testing.assert_allclose(train, [0.04, 0.05 + 1e-3, 0.1 + 1e-3 - 10.0], atol=1e-4)


def test_defaults_are_the_env_reward_and_empty_world_progress_is_capped_only_above_the_envelope():
    env = maicbf_env.parallel_env(n_agents=4, world="empty", max_steps=50)
    o, _ = env.reset(seed=1)
    obs = np.stack([o[a] for a in env.possible_agents])
    lay = env.unwrapped.layout
    cap = env.unwrapped.swarm.model.v_max * env.unwrapped.swarm.config.dt
    plain, capped = TrainReward(env), TrainReward(env, cap_progress=True)
    plain.reset(obs)
    capped.reset(obs)
    pol = make("nominal", env)
    pol.reset(4, 1)
    for _ in range(50):
        prev = lay.own_state(obs)[:, :3].astype(np.float64)
        res = env.unwrapped.step_array(pol.act(obs))
        obs = res.obs
        a, e = plain(res)
        b, _ = capped(res)
        np.testing.assert_allclose(a, res.reward, atol=1e-6)
        assert np.array_equal(e, res.reward)
        # straight-line progress never exceeds the distance flown: only the envelope cap can bind
        dp = lay.own_state(obs)[:, :3] - prev
        within = np.linalg.norm(dp[:, :2], axis=1) + np.abs(dp[:, 2]) <= cap
        np.testing.assert_allclose(b[within], res.reward[within], atol=1e-5)
        assert np.all(b <= res.reward + 1e-6)


def test_bad_options_and_order():
    env = maicbf_env.parallel_env(n_agents=2, world="empty")
    with pytest.raises(ValueError, match="collision_penalty"):
        TrainReward(env, collision_penalty=-1.0)
    with pytest.raises(RuntimeError, match="reset"):
        TrainReward(env)(SimpleNamespace(obs=np.zeros((2, 95)), reward=np.zeros(2), info=_info(2)))


def test_margin_charges_the_penalty_near_a_collision():
    env = maicbf_env.parallel_env(n_agents=3, world="empty")
    o, _ = env.reset(seed=0)
    obs = np.stack([o[a] for a in env.possible_agents])
    r = env.unwrapped.swarm.config.agent_radius
    tr = TrainReward(env, collision_penalty=10.0, margin=0.1)
    tr.reset(obs)
    info = _info(3)
    info["min_distance"] = np.array([2 * r + 0.05, 2 * r + 0.5, 2 * r + 0.5])  # agent 0 near a neighbour
    info["min_wall_distance"] = np.array([5.0, r + 0.05, 5.0])  # agent 1 near a wall
    train, env_r = tr(SimpleNamespace(obs=obs, reward=np.zeros(3, np.float32), info=info))
    np.testing.assert_allclose(train, [-10.0, -10.0, 0.0])
    np.testing.assert_allclose(env_r, 0.0)
    with pytest.raises(ValueError, match="margin"):
        TrainReward(env, margin=-0.1)
