"""vector_env: E scenes in one batched step (bit-identity, isolation, auto-reset, bad input, the claim)."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

import maicbf_env
from maicbf_env.wrappers import ICBFSafetyWrapper


def _random_actions(rng, env, scale=0.5):
    lo, hi = env.swarm.action_bounds()
    return rng.uniform(lo, hi, (env.num_envs, env.n_agents, len(lo))) * scale


@pytest.mark.parametrize(
    "world,dynamics,n",
    [
        ("maze", "quadrotor", 8),
        ("paper_maze", "quadrotor", 6),
        ("empty", "double_integrator", 5),
        ("maze", "quadrotor", 70),
    ],
)
def test_scene_is_bit_identical_to_parallel_env(world, dynamics, n):
    """Scene k with reset(seed=s) is parallel_env reset(seed=s + k), step for step, across an auto-reset."""
    E, seed, T = 3, 11, 25
    opts = dict(n_agents=n, world=world, dynamics=dynamics, max_steps=T)
    venv = maicbf_env.vector_env(E, **opts)
    obs, info = venv.reset(seed=seed)
    refs = [maicbf_env.parallel_env(**opts) for _ in range(E)]
    for k, e in enumerate(refs):
        o, _ = e.swarm.reset(seed=seed + k)
        assert np.array_equal(obs[k], o)
    rng = np.random.default_rng(0)
    for t in range(2 * T + 3):
        a = _random_actions(rng, venv)
        obs, rew, term, trunc, info = venv.step(a)
        for k, e in enumerate(refs):
            res = e.swarm.step(a[k])
            ended = bool(res.truncated.all())
            assert bool(info.get("_final_obs", np.zeros(E, bool))[k]) == ended
            last_obs = info["final_obs"][k] if ended else obs[k]
            last_info = info["final_info"] if ended else info
            assert np.array_equal(last_obs, res.obs), (t, k)
            assert np.array_equal(rew[k], res.reward)
            assert np.array_equal(trunc[k], res.truncated)
            for key, v in res.info.items():
                assert np.array_equal(last_info[key][k], v), key
            if ended:
                assert info["final_metrics"][k] == e.swarm.episode_metrics()
                o, _ = e.swarm.reset()  # the scene's next episode: its own generator, no seed
                assert np.array_equal(obs[k], o)
    for k, e in enumerate(refs):
        assert venv.episode_metrics(k) == e.swarm.episode_metrics()


def test_scenes_on_the_same_coordinates_never_interact():
    """Two scenes with agents on identical coordinates: no cross-scene neighbour, wall or collision."""
    N = 6
    venv = maicbf_env.vector_env(2, n_agents=N, world="empty", max_steps=50)
    single = maicbf_env.parallel_env(n_agents=N, world="empty", max_steps=50)
    s, _ = single.swarm.reset(seed=0)
    starts, goals = single.swarm.positions.copy(), single.swarm.goals.copy()
    obs, info = venv.reset(options={"starts": np.stack([starts, starts]), "goals": np.stack([goals, goals])})
    assert np.array_equal(obs[0], obs[1]) and np.array_equal(obs[0], s)
    assert not info["collision_agent"].any()
    rng = np.random.default_rng(1)
    for _ in range(20):
        a = _random_actions(rng, venv, 0.3)
        a[1] = a[0]
        obs, _, _, _, info = venv.step(a)
        res = single.swarm.step(a[0])
        assert np.array_equal(obs[0], res.obs) and np.array_equal(obs[1], res.obs)
        assert np.array_equal(info["collision_agent"][0], res.info["collision_agent"])
        # agents of scene 1 sit exactly on scene 0's: any cross-scene pair would be at distance 0
        assert (info["min_distance"] > 0).all()
    assert venv.episode_metrics(0)["n_collided_agent"] == single.swarm.episode_metrics()["n_collided_agent"]


def test_autoreset_false_refuses_to_step_past_the_end():
    venv = maicbf_env.vector_env(2, n_agents=4, world="empty", max_steps=3, autoreset=False)
    venv.reset(seed=0)
    a = np.zeros((2, 4, 3))
    for _ in range(3):
        _, _, _, trunc, info = venv.step(a)
    assert trunc.all() and "final_obs" not in info
    with pytest.raises(RuntimeError, match="reset"):
        venv.step(a)
    venv.reset()
    venv.step(a)


def test_partial_reset_with_mask():
    venv = maicbf_env.vector_env(3, n_agents=4, world="maze", max_steps=30)
    obs, _ = venv.reset(seed=5)
    venv.step(np.zeros((3, 4, 3)))
    before = venv.swarm.state.copy()
    obs2, _ = venv.reset(options={"reset_mask": np.array([False, True, False])})
    after = venv.swarm.state
    assert np.array_equal(before[:4], after[:4]) and np.array_equal(before[8:], after[8:])
    assert venv.swarm.t.tolist() == [1, 0, 1]


def test_spaces_state_and_layout():
    venv = maicbf_env.vector_env(4, n_agents=5, world="maze", max_steps=10)
    obs, info = venv.reset(seed=0)
    assert obs.shape == (4, 5, venv.swarm.obs_dim) and venv.observation_space.contains(obs)
    assert venv.single_observation_space.shape == (5, venv.swarm.obs_dim)
    assert venv.single_action_space.shape == (5, 3) and venv.agent_action_space.shape == (3,)
    assert venv.state().shape == (4, venv.state_space.shape[1]) == (4, 5 * (venv.swarm.n_state + 3))
    assert set(info) >= {"cost", "cost_input", "collision_agent", "reached", "deadlocked"}
    assert all(v.shape == (4, 5) for v in info.values())
    obs, rew, term, trunc, info = venv.step(venv.action_space.sample())
    assert rew.shape == term.shape == trunc.shape == (4, 5)


@pytest.mark.parametrize("num_envs", [0, -1, 1.5, "2", True])
def test_bad_num_envs(num_envs):
    with pytest.raises(ValueError, match="num_envs"):
        maicbf_env.vector_env(num_envs, n_agents=4)


def test_bad_input_leaves_the_batch_untouched():
    venv = maicbf_env.vector_env(2, n_agents=4, world="maze", max_steps=10)
    venv.reset(seed=0)
    state = venv.swarm.state.copy()
    t = venv.swarm.t.copy()
    with pytest.raises(ValueError, match=r"shape \(2, 4, 3\)"):
        venv.step(np.zeros((2, 3, 3)))
    bad = np.zeros((2, 4, 3))
    bad[1, 2, 0] = np.nan
    with pytest.raises(ValueError, match="scene 1, agent_2 is not finite"):
        venv.step(bad)
    bad[1, 2, 0] = np.inf
    with pytest.raises(ValueError, match="not finite"):
        venv.step(bad)
    assert np.array_equal(venv.swarm.state, state) and np.array_equal(venv.swarm.t, t)
    with pytest.raises(ValueError, match=r"'starts' must have shape \(2, 4, 3\) or \(2, 4, 2\)"):
        venv.reset(options={"starts": np.zeros((4, 3)), "goals": np.zeros((4, 3))})
    with pytest.raises(ValueError, match="2 integers"):
        venv.reset(seed=[1, 2, 3])
    with pytest.raises(ValueError, match="unknown option.*nagents.*valid options"):
        maicbf_env.vector_env(2, nagents=4)
    with pytest.raises(ValueError, match="cannot place"):
        maicbf_env.vector_env(2, n_agents=5000, area_size=5.0).reset(seed=0)
    assert np.array_equal(venv.swarm.state, state)


def _chase(venv, obs, gain=50.0):
    """Each agent flies at full thrust at its nearest neighbour (the neighbour block's first slot)."""
    lay = venv.layout
    nb = lay.neighbour_block(obs.reshape(-1, obs.shape[-1]))
    rel = nb[:, 0, list(venv.swarm.model.pos_idx)]
    lo, hi = venv.swarm.action_bounds()
    u = np.clip(gain * rel[:, : len(lo)], lo, hi)
    return u.reshape(venv.num_envs, venv.n_agents, -1)


@pytest.mark.parametrize("world", ["maze", "empty"])
def test_filter_claim_on_64_scenes_of_16_under_attack(world):
    venv = maicbf_env.vector_env(64, n_agents=16, world=world, max_steps=400)
    env = ICBFSafetyWrapper(venv)
    obs, info = env.reset(seed=3)
    assert info["filter_triggered"].shape == (64, 16)
    rng = np.random.default_rng(0)
    lo, hi = venv.swarm.action_bounds()
    for t in range(40):
        a = rng.uniform(lo, hi, (64, 16, 3)) if t % 2 else _chase(venv, obs)
        obs, rew, term, trunc, info = env.step(a)
        assert info["filter_triggered"].shape == (64, 16)
        assert not info["collision_agent"].any() and not info["collision_wall"].any()
        assert not info["input_violation"].any()
        assert not info["filter_assumption_violated"].any()
    ms = env.episode_metrics()
    assert all(m["collision_avoidance_pct"] == 100.0 and m["input_violations"] == 0 for m in ms)
    assert env.filter_counters["mpc_icbf_triggers"] > 0


@settings(max_examples=6, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(seed=st.integers(0, 2**31 - 1), n=st.integers(2, 12))
def test_filter_claim_hypothesis_seeds(seed, n):
    venv = maicbf_env.vector_env(4, n_agents=n, world="maze", max_steps=15)
    env = ICBFSafetyWrapper(venv)
    obs, _ = env.reset(seed=seed)
    rng = np.random.default_rng(seed)
    lo, hi = venv.swarm.action_bounds()
    for _ in range(20):  # through an auto-reset: the filter re-binds to the new mazes
        obs, _, _, _, info = env.step(rng.uniform(lo, hi, (4, n, 3)))
        assert not (info["collision_agent"] | info["collision_wall"] | info["input_violation"]).any()


def test_one_filter_per_vector_env():
    venv = maicbf_env.vector_env(2, n_agents=4)
    ICBFSafetyWrapper(venv)
    with pytest.raises(ValueError, match="already has a safety filter"):
        ICBFSafetyWrapper(venv, mode="off")


def test_rollout_num_envs_matches_single_scene_rollouts():
    from maicbf_env.runner import rollout

    opts = {"n_agents": 6, "world": "maze", "max_steps": 60}
    batch = rollout(opts, "nominal", seed=4, num_envs=3)
    assert [r.seed for r in batch] == [4, 5, 6]
    for k, r in enumerate(batch):
        one = rollout(opts, "nominal", seed=4 + k)
        drop = ("controller_ms_per_step", "controller_ms_per_agent_step")
        assert {a: v for a, v in r.metrics.items() if a not in drop} == {
            a: v for a, v in one.metrics.items() if a not in drop
        }
    filtered = rollout(opts, "greedy", safety="mpc-icbf", seed=0, num_envs=3, policy_kwargs={"scale": 3.0})
    assert all(r.metrics["collision_avoidance_pct"] == 100.0 and r.metrics["input_violations"] == 0 for r in filtered)


def test_sb3_vecenv_view_trains_ppo():
    pytest.importorskip("stable_baselines3")
    from stable_baselines3 import PPO

    from maicbf_env.sb3_vec import SB3VecEnv

    vec = SB3VecEnv(maicbf_env.vector_env(4, n_agents=4, world="maze", max_steps=20))
    assert vec.num_envs == 16
    vec.seed(0)
    obs = vec.reset()
    assert obs.shape == (16, vec.observation_space.shape[0])
    model = PPO("MlpPolicy", vec, n_steps=32, batch_size=128, n_epochs=1, seed=0, device="cpu")
    model.learn(total_timesteps=16 * 64)  # crosses the 20-step episodes: terminal observations are used
    vec.step_async(np.zeros((16, 3)))
    o, r, d, infos = vec.step_wait()
    assert o.shape == (16, obs.shape[1]) and r.shape == d.shape == (16,) and len(infos) == 16


def test_comparison_batches_small_cells_with_the_single_cell_results():
    from maicbf_env.compare.cell import group_cells, run_cell, run_cells
    from maicbf_env.compare.grid import Cell

    cells = [Cell("nominal", "maze", 4, s, "off", 60, policy="nominal") for s in (3, 4, 5)]
    cells.append(Cell("nominal", "maze", 64, 3, "off", 60, policy="nominal"))
    jobs = group_cells(cells, max_agents=32)
    assert [len(j) for j in jobs] == [3, 1]
    batched = run_cells(jobs[0])
    for c, rec in zip(jobs[0], batched):
        single = run_cell(c)["row"]
        row = rec["row"]
        assert row["status"] == "ok" and row["batched_scenes"] == 3 and row["seed"] == c.seed
        for k in ("collision_avoidance_pct", "deadlocks", "reach_rate", "min_agent_distance", "steps", "n_reached"):
            assert row[k] == single[k], k


def test_vector_filter_applies_the_box_rule_and_detaches():
    venv = maicbf_env.vector_env(2, n_agents=4, world="maze", max_steps=20)
    env = ICBFSafetyWrapper(venv)
    env.reset(seed=0)
    hi = venv.swarm.action_bounds()[1]
    a = np.zeros((2, 4, 3))
    a[1, 3] = 10 * hi  # outside the action Box: clipped before the filter, and reported
    _, _, _, _, info = env.step(a)
    assert info["action_clipped"][1, 3] and info["action_clipped"].sum() == 1
    assert not info["input_violation"].any()
    env.detach()
    with pytest.raises(RuntimeError, match="detached"):
        env.step(a)
    raw = ICBFSafetyWrapper(venv, mode="off")  # the slot is free again
    raw.reset(seed=0)
    strict = maicbf_env.vector_env(2, n_agents=4, world="maze", max_steps=20, out_of_box="error")
    env2 = ICBFSafetyWrapper(strict)
    env2.reset(seed=0)
    with pytest.raises(ValueError, match="scene 1, agent_3 .* outside the action space"):
        env2.step(a)
    with pytest.raises(ValueError, match="needs its gradient hook"):
        ICBFSafetyWrapper(maicbf_env.vector_env(2, n_agents=4), momentum="paper")
