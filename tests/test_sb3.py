"""A real RL client: parameter-shared PPO (stable-baselines3) through SuperSuit's vector-env wrappers,
on the raw env and through ``ICBFSafetyWrapper``.

The vector env is built with ``maicbf_env.utils.sb3_vec_env(env, n_envs, seed)``: SuperSuit's own
``concat_vec_envs_v1(..., base_class="stable_baselines3")`` has no working ``seed()``, so
``PPO(..., seed=0)`` on it fails with ``AttributeError: 'ConcatVecEnv' object has no attribute 'seed'``.
No ``render_mode`` and no ``black_death`` are needed (all agents stay for the whole episode and are
truncated together).  See docs/clients.md.
"""

import time

import numpy as np
import pytest

ss = pytest.importorskip("supersuit")
sb3 = pytest.importorskip("stable_baselines3")
torch = pytest.importorskip("torch")

import maicbf_env
from maicbf_env.utils import sb3_vec_env
from maicbf_env.wrappers import ICBFSafetyWrapper


def make_env(safe: bool, n_agents=4, max_steps=50):
    env = maicbf_env.parallel_env(n_agents=n_agents, world="empty", max_steps=max_steps)
    return ICBFSafetyWrapper(env) if safe else env


def make_vec(safe=False, n_agents=4, max_steps=50, n_envs=1, seed=0):
    env = make_env(safe, n_agents, max_steps)
    return env, sb3_vec_env(env, n_envs=n_envs, seed=seed)


pytestmark = pytest.mark.usefixtures("torch_one_thread")


@pytest.mark.parametrize("safe", [False, True], ids=["raw", "filtered"])
def test_vec_env_shapes_and_episode_boundaries(safe):
    env, vec = make_vec(safe, n_agents=4, max_steps=5)
    assert vec.num_envs == 4
    assert vec.observation_space.shape == env.observation_space("agent_0").shape
    assert vec.action_space.shape == env.action_space("agent_0").shape
    obs = vec.reset()
    assert obs.shape == (4, vec.observation_space.shape[0])
    dones_seen = []
    big = np.tile(env.action_space("agent_0").high, (4, 1))  # the Box corner: 3x the input limits
    for _ in range(12):
        obs, rew, dones, infos = vec.step(big)
        assert obs.shape[0] == rew.shape[0] == dones.shape[0] == len(infos) == 4
        assert np.all(np.isfinite(obs)) and np.all(np.isfinite(rew))
        dones_seen.append(bool(dones.all()))
        assert dones.all() or not dones.any()  # all agents end together
        assert "cost" in infos[0] and "cost_input" in infos[0]
        assert ("filter_triggered" in infos[0]) == safe
        # a command exactly at the (float32) Box edge, where SB3 clips to, is inside the Box
        assert not any(i["action_clipped"] for i in infos)
        if not dones.any():  # (at an auto-reset SuperSuit returns the new episode's reset infos)
            # unfiltered, the Box corner violates the input limits; the filter brings it back inside
            assert all(bool(i["input_violation"]) != safe for i in infos)
    # truncation at max_steps=5 -> auto-reset, episodes end at steps 5 and 10
    assert [i + 1 for i, d in enumerate(dones_seen) if d] == [5, 10]
    vec.close()


def test_box_edge_commands_are_accepted_by_out_of_box_error():
    # SB3 clips its actions to the float32 Box: those commands must not count as outside it
    env = maicbf_env.parallel_env(n_agents=2, world="empty", max_steps=5, out_of_box="error")
    env.reset(seed=0)
    sp = env.action_space("agent_0")
    _, _, _, _, infos = env.step({"agent_0": sp.high, "agent_1": sp.low})
    assert not infos["agent_0"]["action_clipped"] and infos["agent_0"]["input_violation"]
    with pytest.raises(ValueError, match="outside the action space"):
        env.step({"agent_0": sp.high * 1.001, "agent_1": sp.low})


def test_two_copies_are_seeded_apart_and_reproducibly():
    _, vec = make_vec(n_agents=3, n_envs=2, seed=7)
    a = vec.reset()
    _, vec2 = make_vec(n_agents=3, n_envs=2, seed=7)
    np.testing.assert_array_equal(a, vec2.reset())
    assert not np.array_equal(a[:3], a[3:])  # copy 1 gets seed 8, not the same episode


def _train(safe: bool, steps=256):
    torch.manual_seed(123)  # PPO(seed=0) must override this: both runs below still agree
    env, vec = make_vec(safe, n_agents=4, max_steps=50)
    model = sb3.PPO("MlpPolicy", vec, seed=0, n_steps=64, batch_size=64, n_epochs=1, device="cpu", verbose=0)
    params_before = [p.detach().clone() for p in model.policy.parameters()]
    model.learn(steps)
    return env, vec, model, params_before


@pytest.mark.parametrize("safe", [False, True], ids=["raw", "filtered"])
def test_ppo_parameter_shared_learn_and_predict(safe):
    t0 = time.perf_counter()
    env, vec, model, params_before = _train(safe)
    assert model.num_timesteps >= 256
    changed = any(not torch.equal(a, b) for a, b in zip(params_before, model.policy.parameters()))
    assert changed, "PPO did not update the shared policy"
    # PPO(seed=0) is reproducible through sb3_vec_env: a second run ends with the same weights
    _, vec2, model2, _ = _train(safe)
    for a, b in zip(model.policy.parameters(), model2.policy.parameters()):
        torch.testing.assert_close(a, b, rtol=0, atol=0)
    vec2.close()
    # predict actions for observations from the PettingZoo env (the same shared policy for every agent)
    obs, infos = env.reset(seed=0)
    assert ("filter_triggered" in infos["agent_0"]) == safe
    batch = np.stack([obs[a] for a in env.possible_agents])
    actions, _ = model.predict(batch, deterministic=True)
    assert actions.shape == (4,) + env.action_space("agent_0").shape
    assert np.all(np.isfinite(actions))
    sp = env.action_space("agent_0")
    assert np.all(actions >= sp.low - 1e-6) and np.all(actions <= sp.high + 1e-6)  # SB3 clips to the Box
    single, _ = model.predict(obs["agent_2"], deterministic=True)
    np.testing.assert_allclose(single, actions[2], atol=1e-6)
    # and those actions step the env (filtered: the applied commands respect the input limits)
    _, rew, _, _, infos = env.step({a: actions[i] for i, a in enumerate(env.possible_agents)})
    assert len(rew) == 4
    if safe:
        assert not any(infos[a]["input_violation"] for a in env.possible_agents)
    vec.close()
    assert time.perf_counter() - t0 < 60.0
