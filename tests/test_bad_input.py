"""Bad actions and bad configurations: clear ValueErrors, and no state change after an error."""

import copy

import numpy as np
import pytest

import maicbf_env

N = 5


_TEMPLATES: dict = {}


def make_env(**kw):
    """A freshly reset env (a deep copy of a cached one: building the model dominates the cost)."""
    kw = {"n_agents": N, "world": "maze", "max_steps": 40, **kw}
    key = tuple(sorted(kw.items()))
    if key not in _TEMPLATES:
        env = maicbf_env.parallel_env(**kw)
        env.reset(seed=123)
        _TEMPLATES[key] = env
    return copy.deepcopy(_TEMPLATES[key])


def valid_dict(env, scale=0.5):
    lim = env.unwrapped.swarm.model.u_limit
    return {a: scale * lim * (-1) ** i for i, a in enumerate(env.possible_agents)}


def snapshot(env):
    sw = env.unwrapped.swarm
    return sw.state.copy(), sw.t, sw.goals.copy(), list(env.agents), sw.episode_metrics()


def assert_unchanged(env, snap):
    state, t, goals, agents, metrics = snap
    sw = env.unwrapped.swarm
    np.testing.assert_array_equal(sw.state, state)
    assert sw.t == t
    np.testing.assert_array_equal(sw.goals, goals)
    assert env.agents == agents
    m = sw.episode_metrics()
    assert m["steps"] == metrics["steps"] and m["input_violations"] == metrics["input_violations"]


def check_error_then_recover(bad_call, match, **kw):
    """``bad_call(env)`` raises ValueError matching ``match``; nothing changed; a valid step then matches a
    twin env that never saw the bad input."""
    env, twin = make_env(**kw), make_env(**kw)
    # advance one valid step first so the state is not the trivial reset state
    env.step(valid_dict(env))
    twin.step(valid_dict(twin))
    snap = snapshot(env)
    with pytest.raises(ValueError, match=match):
        bad_call(env)
    assert_unchanged(env, snap)
    o1, r1, _, _, i1 = env.step(valid_dict(env, 0.25))
    o2, r2, _, _, i2 = twin.step(valid_dict(twin, 0.25))
    np.testing.assert_array_equal(env.unwrapped.swarm.state, twin.unwrapped.swarm.state)
    assert r1 == r2 and i1 == i2
    for a in env.possible_agents:
        np.testing.assert_array_equal(o1[a], o2[a])
    assert env.unwrapped.swarm.t == snap[1] + 1
    return env


DYN = ["quadrotor", "double_integrator"]


# ---------------------------------------------------------------------------------- dict API
def _with(env, agent, value):
    d = valid_dict(env)
    d[agent] = value
    return d


@pytest.mark.parametrize("dynamics", DYN)
@pytest.mark.parametrize("case", ["nan", "inf", "-inf", "short", "long", "2d", "scalar", "none"])
def test_dict_api_bad_action_names_agent(dynamics, case):
    m = 3 if dynamics == "quadrotor" else 2
    good = np.zeros(m)
    value = {
        "nan": np.where(np.arange(m) == 1, np.nan, good),
        "inf": np.where(np.arange(m) == 0, np.inf, good),
        "-inf": np.full(m, -np.inf),
        "short": np.zeros(m - 1),
        "long": np.zeros(m + 1),
        "2d": np.zeros((1, m)),
        "scalar": 0.0,
        "none": None,
    }[case]
    check_error_then_recover(lambda env: env.step(_with(env, "agent_3", value)), r"agent_3\b", dynamics=dynamics)


def _plus(name):
    def call(env):
        d = valid_dict(env)
        d[name] = np.zeros(3)
        return env.step(d)

    return call


def _minus(name):
    def call(env):
        d = valid_dict(env)
        del d[name]
        return env.step(d)

    return call


def test_dict_api_unknown_agent():
    check_error_then_recover(_plus("agent_99"), r"agent_99")
    check_error_then_recover(_plus("bob"), r"bob")
    check_error_then_recover(_plus("agent_5"), r"agent_5")  # one past the last agent


def test_dict_api_missing_agent():
    check_error_then_recover(_minus("agent_3"), r"agent_3\b")
    check_error_then_recover(_minus("agent_0"), r"agent_0\b")
    check_error_then_recover(lambda env: env.step({}), r"agent_0\b")


@pytest.mark.parametrize(
    "bad",
    [None, [0.0, 0.0, 0.0], np.zeros((N, 3)), "agent_0", 3.0, (np.zeros(3),) * N],
    ids=["none", "list", "array", "str", "float", "tuple"],
)
def test_dict_api_non_dict_actions(bad):
    check_error_then_recover(lambda env: env.step(bad), r"dict")


@pytest.mark.parametrize("value", ["abc", {}, object(), [0.0, 0.0, "x"]], ids=["str", "dict", "object", "mixed"])
def test_dict_api_non_numeric_action_names_agent(value):
    check_error_then_recover(lambda env: env.step(_with(env, "agent_3", value)), r"agent_3\b")


def test_dict_api_reports_first_bad_agent_of_several():
    env = make_env()
    d = valid_dict(env)
    d["agent_2"] = np.full(3, np.nan)
    d["agent_4"] = np.full(3, np.nan)
    with pytest.raises(ValueError, match=r"agent_2\b"):
        env.step(d)


# ---------------------------------------------------------------------------------- batch API
def _valid_array(env):
    return np.stack([v for v in valid_dict(env).values()])


def _batch(api):
    return (lambda env: env.unwrapped.swarm.step) if api == "swarm" else (lambda env: env.unwrapped.step_array)


@pytest.mark.parametrize("api", ["swarm", "step_array"])
@pytest.mark.parametrize("case", ["nan", "inf", "-inf"])
def test_batch_api_nonfinite_names_agent(api, case):
    def call(env):
        arr = _valid_array(env)
        arr[3, 1] = {"nan": np.nan, "inf": np.inf, "-inf": -np.inf}[case]
        return _batch(api)(env)(arr)

    check_error_then_recover(call, r"agent_3\b")


@pytest.mark.parametrize("api", ["swarm", "step_array"])
@pytest.mark.parametrize("shape", [(N - 1, 3), (N + 1, 3), (N, 2), (N, 4), (N * 3,), (1, N, 3), ()])
def test_batch_api_wrong_whole_shape(api, shape):
    check_error_then_recover(lambda env: _batch(api)(env)(np.zeros(shape)), r"shape.*\(5, 3\)")


def test_batch_api_accepts_lists_and_float32():
    env, twin = make_env(), make_env()
    arr = _valid_array(env)
    env.unwrapped.swarm.step(arr.tolist())
    twin.unwrapped.swarm.step(arr.astype(np.float32).astype(np.float64))
    np.testing.assert_allclose(env.unwrapped.swarm.state, twin.unwrapped.swarm.state, atol=1e-8)


def test_batch_api_ragged_row_raises_value_error():
    def call(env):
        rows = [list(r) for r in _valid_array(env)]
        rows[3] = rows[3][:2]
        return env.unwrapped.swarm.step(rows)

    check_error_then_recover(call, r".")


@pytest.mark.parametrize("case", ["ragged", "dict", "str_row"])
def test_batch_api_per_agent_bad_row_names_agent(case):
    def call(env):
        rows = [list(r) for r in _valid_array(env)]
        if case == "ragged":
            rows[3] = rows[3][:2]
            bad = rows
        elif case == "dict":
            bad = valid_dict(env)
        else:
            rows[3] = ["a", 0.0, 0.0]
            bad = rows
        return env.unwrapped.swarm.step(bad)

    check_error_then_recover(call, r"agent_3\b" if case != "dict" else r"array")


def test_step_before_reset_and_after_end():
    env = maicbf_env.parallel_env(n_agents=3, world="empty", max_steps=2)
    with pytest.raises(RuntimeError):
        env.unwrapped.swarm.step(np.zeros((3, 3)))
    with pytest.raises(RuntimeError):
        env.step({a: np.zeros(3) for a in env.possible_agents})
    env.reset(seed=0)
    for _ in range(2):
        env.step({a: np.zeros(3) for a in env.agents})
    with pytest.raises(RuntimeError, match="reset"):
        env.step({a: np.zeros(3) for a in env.possible_agents})
    with pytest.raises(RuntimeError, match="reset"):
        env.unwrapped.step_array(np.zeros((3, 3)))


# ---------------------------------------------------------------------------------- bad configs
@pytest.mark.parametrize("world", ["empty", "maze"])
def test_impossible_config_raises_on_reset(world):
    env = maicbf_env.parallel_env(n_agents=100000, area_size=10, world=world)
    with pytest.raises(ValueError) as ei:
        env.reset(seed=0)
    msg = str(ei.value)
    cap = len(env.unwrapped.swarm.world.slots(env.unwrapped.config.agent_radius)[0])
    assert "100000" in msg and str(cap) in msg and "10.00" in msg


@pytest.mark.parametrize(
    "kw,match",
    [
        (dict(world="nope"), "nope"),
        (dict(world="Maze"), "Maze"),
        (dict(dynamics="nope"), "nope"),
        (dict(dynamics="unicycle"), "unicycle"),
        (dict(scenario="nope"), "nope"),
        (dict(n_agents=0), "n_agents"),
        (dict(n_agents=-3), "n_agents"),
        (dict(n_agents=2.5), "n_agents"),
        (dict(n_agents="8"), "n_agents"),
        (dict(agent_radius=0.0), "agent_radius"),
        (dict(agent_radius=float("nan")), "agent_radius"),
        (dict(max_steps=0), "max_steps"),
        (dict(sensing_radius=-1.0), "sensing_radius"),
    ],
)
def test_bad_config_raises(kw, match):
    with pytest.raises(ValueError, match=match):
        maicbf_env.parallel_env(**kw)


def test_bad_config_via_aec_env():
    with pytest.raises(ValueError, match="nope"):
        maicbf_env.env(world="nope")
    with pytest.raises(ValueError):
        maicbf_env.parallel_env(n_agents=0)


@pytest.mark.parametrize("size", [0.0, -5.0, float("nan")])
def test_bad_area_size_raises(size):
    with pytest.raises(ValueError, match="area_size"):
        env = maicbf_env.parallel_env(n_agents=4, area_size=size)
        env.reset(seed=0)
