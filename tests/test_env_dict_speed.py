"""The dict API's whole-swarm fast paths (env.py) give what the per-agent paths give."""

from __future__ import annotations

import numpy as np
import pytest

import maicbf_env


def _pair(n=32, seed=3):
    envs = [maicbf_env.parallel_env(n_agents=n, world="maze", max_steps=50) for _ in range(2)]
    for e in envs:
        e.reset(seed=seed)
    return envs


def test_ordered_and_shuffled_actions_step_alike():
    """In agent order (the fast path) and shuffled (the per-agent path): the same step."""
    a, b = _pair()
    rng = np.random.default_rng(0)
    for _ in range(5):
        u = rng.uniform(-1, 1, (a.swarm.n, a.swarm.n_input)) * a.swarm.model.u_limit
        names = list(a.possible_agents)
        ordered = {k: u[i].astype(np.float32) for i, k in enumerate(names)}
        shuffled = {k: ordered[k] for k in rng.permutation(names)}
        np.testing.assert_array_equal(a.actions_to_array(ordered), b.actions_to_array(shuffled))
        ra, rb = a.step(ordered), b.step(shuffled)
        for da, db in zip(ra, rb):
            assert list(da) == list(db)
            for k in da:
                if isinstance(da[k], dict):
                    assert da[k] == db[k]
                else:
                    np.testing.assert_array_equal(da[k], db[k])


def test_infos_are_plain_dicts_of_python_scalars():
    env = maicbf_env.parallel_env(n_agents=16, world="empty", max_steps=20)
    _, infos = env.reset(seed=0)
    _, _, _, _, infos = env.step({a: np.zeros(env.swarm.n_input) for a in env.agents})
    info = env._last_info
    for i, a in enumerate(env.possible_agents):
        assert type(infos[a]) is dict and list(infos[a]) == list(info)
        for k, v in info.items():
            assert infos[a][k] == v[i] and type(infos[a][k]) is type(v[i].item())


@pytest.mark.parametrize(
    "bad,match",
    [
        (np.array([0.0, np.nan, 0.0]), "action for agent_5 is not finite"),
        (np.zeros(4), r"action for agent_5 must have shape \(3,\)"),
        ("fast", "action for agent_5 must be a numeric vector"),
    ],
)
def test_fast_path_keeps_the_per_agent_messages(bad, match):
    env = maicbf_env.parallel_env(n_agents=8, world="empty", max_steps=20)
    env.reset(seed=0)
    act = {a: np.zeros(3) for a in env.agents}  # every agent, in order: the fast path is tried first
    act["agent_5"] = bad
    with pytest.raises(ValueError, match=match):
        env.step(act)


def test_wrapped_infos_and_key_fallback():
    """Through the safety wrapper (its filter_* keys join the info) the per-agent dicts hold every
    key in order, as Python scalars, each agent its own dict; keys of any kind come through."""
    from maicbf_env.wrappers import ICBFSafetyWrapper

    env = ICBFSafetyWrapper(maicbf_env.parallel_env(n_agents=32, world="maze", max_steps=20))
    env.reset(seed=0)
    _, _, _, _, infos = env.step({a: np.zeros(3) for a in env.agents})
    info = env.unwrapped._last_info
    assert any(k.startswith("filter_") for k in info)
    for i, a in enumerate(env.unwrapped.possible_agents):
        assert type(infos[a]) is dict and list(infos[a]) == list(info)
        assert infos[a] == {k: np.asarray(v).tolist()[i] for k, v in info.items()}
    infos["agent_0"]["mine"] = 1
    assert "mine" not in infos["agent_1"]
    base = env.unwrapped
    _, odd = base._dicts(np.zeros((32, 1)), {1: np.arange(32), "it's": np.ones(32), 'a "b"': np.zeros(32, bool)})
    assert odd["agent_3"] == {1: 3, "it's": 1.0, 'a "b"': False} and list(odd["agent_3"]) == [1, "it's", 'a "b"']
