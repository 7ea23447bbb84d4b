"""The foundation the methods stand on: ObsLayout, the BatchPolicy protocol and its adapters,
the registry, rollout, and PettingZoo's global state."""

from __future__ import annotations

import numpy as np
import pytest

import maicbf_env
from maicbf_env import policies
from maicbf_env.obs import ObsLayout
from maicbf_env.runner import rollout

TIMING = {"controller_ms_per_step", "controller_ms_per_agent_step"}


def _obs_array(env, obs_d):
    return np.stack([obs_d[a] for a in env.possible_agents])


@pytest.mark.parametrize("dynamics", ["quadrotor", "double_integrator"])
@pytest.mark.parametrize("world", ["maze", "empty"])
def test_obs_layout_round_trip(dynamics, world):
    """Reading the observation through the layout gives back the core's own arrays."""
    env = maicbf_env.parallel_env(n_agents=40, world=world, dynamics=dynamics, n_neighbors=5, n_wall_obs=3)
    obs = _obs_array(env, env.reset(seed=1)[0])
    for _ in range(20):
        res = env.step_array(policies.make("greedy", env).act(obs))
        obs = res.obs
    sw = env.swarm
    L = env.layout
    assert L == ObsLayout.of(env) and L.dim == obs.shape[1] == env.observation_space("agent_0").shape[0]
    s = L.structured(obs)
    pi = list(sw.model.pos_idx)
    np.testing.assert_allclose(s.own[:, pi], (sw.positions - sw.goals).astype(np.float32), rtol=0, atol=1e-6)
    d, idx = sw.neighbors()
    mask = np.isfinite(d)
    assert np.array_equal(s.neighbour_mask, mask)
    rel = sw.state[np.where(mask, idx, 0)] - sw.state[:, None, :]
    np.testing.assert_allclose(s.neighbours[mask], rel[mask].astype(np.float32), atol=1e-6)
    assert np.all(s.neighbours[~mask] == 0)
    wd, wp, _ = sw.world.nearest_walls(sw.positions[:, :2], 3, sw.config.wall_sensing_radius)
    assert np.array_equal(s.wall_mask, np.isfinite(wd))
    np.testing.assert_allclose(s.walls[s.wall_mask], (wp - sw.positions[:, None, :2])[s.wall_mask], atol=1e-5)
    # writing through the layout's views lands in the flat vector
    fresh = np.zeros_like(obs)
    L.neighbour_block(fresh)[..., L.n_state] = 1.0
    assert fresh[:, L.neighbours].reshape(len(obs), L.n_neighbors, -1)[..., -1].all()
    assert ObsLayout(**L.as_dict()) == L


def test_obs_layout_works_on_torch_and_leading_dims():
    torch = pytest.importorskip("torch")
    env = maicbf_env.parallel_env(n_agents=8, world="empty")
    obs = _obs_array(env, env.reset(seed=0)[0])
    L = env.layout
    t = torch.as_tensor(obs).reshape(2, 4, -1)
    s = L.structured(t)
    assert s.neighbours.shape == (2, 4, L.n_neighbors, L.n_state) and s.neighbour_mask.dtype == torch.bool
    np.testing.assert_array_equal(s.neighbours.reshape(8, L.n_neighbors, -1).numpy(), L.structured(obs).neighbours)
    with pytest.raises(ValueError, match="features"):
        L.structured(obs[:, :-1])


def test_global_state_shape_and_content():
    env = maicbf_env.parallel_env(n_agents=6, world="maze")
    with pytest.raises(RuntimeError, match="reset"):
        env.state()
    env.reset(seed=3)
    st = env.state()
    sw = env.swarm
    assert st.shape == env.state_space.shape == (6 * (sw.n_state + sw.pos_dim),) and st.dtype == np.float32
    per = st.reshape(6, -1)
    np.testing.assert_array_equal(per[:, : sw.n_state], sw.state.astype(np.float32))
    np.testing.assert_array_equal(per[:, sw.n_state :], sw.goals.astype(np.float32))
    assert env.state_space.contains(st)


def _metrics(res):
    return {k: v for k, v in res.metrics.items() if k not in TIMING}


@pytest.mark.parametrize("name", ["nominal", "random", "greedy"])
@pytest.mark.parametrize("safety", [None, "mpc-icbf"])
def test_rollout_is_deterministic_per_seed(name, safety):
    kw = dict(n_agents=24, world="maze", max_steps=60)
    a = rollout(kw, name, safety=safety, seed=5)
    b = rollout(kw, name, safety=safety, seed=5)
    assert _metrics(a) == _metrics(b) and a.filter_counters == b.filter_counters
    assert a.steps == 60 and a.safety == (safety or "off") and a.policy == name
    assert a.controller_ms_per_step > 0 and np.isfinite(a.controller_us_per_agent)
    row = a.row()
    assert row["n_agents"] == 24 and "collision_avoidance_pct" in row
    if safety:
        assert a.metrics["collision_avoidance_pct"] == 100.0 and a.filter_counters["steps"] == 60


def test_adapters_all_run_through_rollout():
    """A dict callable, an array callable, an SB3 model and a torch module are all policies."""
    torch = pytest.importorskip("torch")
    env = maicbf_env.parallel_env(n_agents=8, world="empty", max_steps=20)
    m = env.swarm.n_input
    nominal = policies.make("nominal", env)

    def array_fn(obs):
        return nominal.act(obs)

    def dict_fn(obs):
        return {a: nominal.act(o[None])[0] for a, o in obs.items()}

    ref = rollout(env, nominal, seed=0)
    for fn in (array_fn, dict_fn):
        res = rollout(env, fn, seed=0)
        assert _metrics(res) == _metrics(ref)
    pol = policies.as_policy(dict_fn, env)
    assert isinstance(pol, policies.BatchPolicy)
    rollout(env, pol, seed=0)
    assert pol.takes == "dict"

    class Zero(torch.nn.Module):
        def __init__(self):
            super().__init__()
            self.lin = torch.nn.Linear(env.layout.dim, m)
            torch.nn.init.zeros_(self.lin.weight)
            torch.nn.init.zeros_(self.lin.bias)

        def forward(self, x):
            return self.lin(x)

    res = rollout(env, Zero(), seed=0)
    assert res.policy == "Zero" and res.metrics["reach_rate"] == 0.0

    class FakeSB3:  # the SB3 interface: predict(obs, deterministic=...) -> (actions, state)
        def predict(self, obs, deterministic=True):
            assert deterministic
            return nominal.act(obs).astype(np.float32), None

    res = rollout(env, FakeSB3(), seed=0)
    assert res.policy == "sb3" and res.metrics["reach_rate"] == ref.metrics["reach_rate"]


def test_sb3_model_through_rollout():
    sb3 = pytest.importorskip("stable_baselines3")
    ss = pytest.importorskip("supersuit")
    env = maicbf_env.parallel_env(n_agents=4, world="empty", max_steps=30)
    vec = ss.concat_vec_envs_v1(ss.pettingzoo_env_to_vec_env_v1(env), 1, num_cpus=0, base_class="stable_baselines3")
    model = sb3.PPO("MlpPolicy", vec, n_steps=32, batch_size=32, n_epochs=1, device="cpu")
    res = rollout(maicbf_env.parallel_env(n_agents=16, world="empty", max_steps=30), model, safety="mpc-icbf", seed=0)
    assert res.policy == "sb3" and res.metrics["collision_avoidance_pct"] == 100.0
    assert res.metrics["input_violations"] == 0


def test_registry_and_errors():
    env = maicbf_env.parallel_env(n_agents=4, world="empty")
    assert {"nominal", "greedy", "random", "max-input", "chaser", "ma-icbf", "mappo"} <= set(policies.available())
    assert policies.make("maicbf_env.baselines.simple_policies:NominalPolicy", env).name == "nominal"
    with pytest.raises(ValueError, match="unknown policy"):
        policies.make("bogus", env)
    with pytest.raises(ValueError, match="cannot import"):
        policies.make("no_such_module:thing", env)
    with pytest.raises(ValueError, match="already registered"):
        policies.register("nominal", lambda env: None)
    policies.register("test-not-a-policy", lambda env: object())
    with pytest.raises(TypeError, match="not a BatchPolicy"):
        policies.make("test-not-a-policy", env)
    with pytest.raises(TypeError, match="cannot make a policy"):
        policies.as_policy(42, env)
    with pytest.raises(ValueError, match="steps"):
        rollout(env, "nominal", steps=0)
    with pytest.raises(ValueError, match="already wrapped"):
        from maicbf_env.wrappers import ICBFSafetyWrapper

        rollout(ICBFSafetyWrapper(env), "nominal", safety="mpc-icbf")


def test_rollout_frames_and_callback():
    seen = []
    res = rollout(
        dict(n_agents=4, world="empty", max_steps=10),
        "nominal",
        frame_every=5,
        on_step=lambda t, r: seen.append((t, r.obs.shape)),
    )
    assert len(res.frames) == 2 and res.frames[0].ndim == 3
    assert [t for t, _ in seen] == list(range(10))
