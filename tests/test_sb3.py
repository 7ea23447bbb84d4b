"""A real RL client: parameter-shared PPO (stable-baselines3) through SuperSuit's vector-env wrappers.

Notes on what works with the installed versions: no ``render_mode`` and no ``black_death`` are needed
(all agents stay for the whole episode and are truncated together).  Do NOT pass ``seed=`` to PPO:
SB3 then calls ``env.seed()``, which SuperSuit's ``ConcatVecEnv`` does not have (AttributeError);
seed torch / the env instead.
"""

import time

import numpy as np
import pytest

ss = pytest.importorskip("supersuit")
sb3 = pytest.importorskip("stable_baselines3")
torch = pytest.importorskip("torch")

import maicbf_env  # noqa: E402


def make_vec(n_agents=4, max_steps=50):
    env = maicbf_env.parallel_env(n_agents=n_agents, world="empty", max_steps=max_steps)
    vec = ss.pettingzoo_env_to_vec_env_v1(env)
    vec = ss.concat_vec_envs_v1(vec, 1, num_cpus=0, base_class="stable_baselines3")
    return env, vec


def test_vec_env_shapes_and_episode_boundaries():
    env, vec = make_vec(n_agents=4, max_steps=5)
    assert vec.num_envs == 4
    assert vec.observation_space.shape == env.observation_space("agent_0").shape
    assert vec.action_space.shape == env.action_space("agent_0").shape
    obs = vec.reset()
    assert obs.shape == (4, vec.observation_space.shape[0])
    dones_seen = []
    for _ in range(12):
        obs, rew, dones, infos = vec.step(np.zeros((4,) + vec.action_space.shape, np.float32))
        assert obs.shape[0] == rew.shape[0] == dones.shape[0] == len(infos) == 4
        assert np.all(np.isfinite(obs)) and np.all(np.isfinite(rew))
        dones_seen.append(bool(dones.all()))
        assert dones.all() or not dones.any()  # all agents end together
        assert "cost" in infos[0]
    # truncation at max_steps=5 -> auto-reset, episodes end at steps 5 and 10
    assert [i + 1 for i, d in enumerate(dones_seen) if d] == [5, 10]
    vec.close()


def test_ppo_parameter_shared_learn_and_predict():
    t0 = time.perf_counter()
    torch.manual_seed(0)
    env, vec = make_vec(n_agents=4, max_steps=50)
    model = sb3.PPO("MlpPolicy", vec, n_steps=64, batch_size=64, n_epochs=1, device="cpu", verbose=0)
    params_before = [p.detach().clone() for p in model.policy.parameters()]
    model.learn(256)
    assert model.num_timesteps >= 256
    changed = any(not torch.equal(a, b) for a, b in zip(params_before, model.policy.parameters()))
    assert changed, "PPO did not update the shared policy"
    # predict actions for observations from the raw PettingZoo env (the same shared policy for every agent)
    obs, _ = env.reset(seed=0)
    batch = np.stack([obs[a] for a in env.possible_agents])
    actions, _ = model.predict(batch, deterministic=True)
    assert actions.shape == (4,) + env.action_space("agent_0").shape
    assert np.all(np.isfinite(actions))
    sp = env.action_space("agent_0")
    assert np.all(actions >= sp.low - 1e-6) and np.all(actions <= sp.high + 1e-6)  # SB3 clips to the Box
    single, _ = model.predict(obs["agent_2"], deterministic=True)
    np.testing.assert_allclose(single, actions[2], atol=1e-6)
    # and those actions step the env
    _, rew, _, _, _ = env.step({a: actions[i] for i, a in enumerate(env.possible_agents)})
    assert len(rew) == 4
    vec.close()
    assert time.perf_counter() - t0 < 30.0
