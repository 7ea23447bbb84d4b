"""PettingZoo API conformance and the documented behaviour of maicbf_env's env adapter."""

import pickle
import warnings

import cloudpickle
import numpy as np
import pytest
from pettingzoo.test import api_test, parallel_api_test, parallel_seed_test

import maicbf_env
from maicbf_env.metrics import EpisodeMetrics

WORLDS = ["empty", "maze"]
DYNAMICS = ["quadrotor", "double_integrator"]
INFO_TYPES = {
    "cost": float,
    "collision_agent": bool,
    "collision_wall": bool,
    "input_violation": bool,
    "reached": bool,
    "deadlocked": bool,
    "min_distance": float,
}


def zero_actions(env):
    m = env.unwrapped.swarm.n_input
    return {a: np.zeros(m, dtype=np.float32) for a in env.agents}


def random_actions(env, rng):
    sp = env.action_space(env.possible_agents[0])
    return {a: rng.uniform(sp.low, sp.high).astype(np.float32) for a in env.agents}


@pytest.fixture(autouse=True)
def _quiet():
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", message=".*observation space value is.*infinity.*")
        warnings.filterwarnings("ignore", message=".*render\\(\\) called without a render_mode.*")
        yield


# ---------------------------------------------------------------------------------- PettingZoo tests
@pytest.mark.parametrize("world", WORLDS)
@pytest.mark.parametrize("dynamics", DYNAMICS)
def test_pettingzoo_api_tests(world, dynamics):
    kw = dict(n_agents=8, world=world, dynamics=dynamics, max_steps=30)
    parallel_api_test(maicbf_env.parallel_env(**kw), num_cycles=100)
    parallel_seed_test(lambda: maicbf_env.parallel_env(**kw), num_cycles=30)
    api_test(maicbf_env.env(**kw), num_cycles=30)


# ---------------------------------------------------------------------------------- pickling
@pytest.mark.parametrize("dumper", [pickle, cloudpickle], ids=["pickle", "cloudpickle"])
@pytest.mark.parametrize("world", WORLDS)
def test_pickle_roundtrip_steps_identically(dumper, world):
    env = maicbf_env.parallel_env(n_agents=6, world=world, max_steps=40)
    env.reset(seed=11)
    rng = np.random.default_rng(0)
    for _ in range(3):
        env.step(random_actions(env, rng))
    clone = pickle.loads(dumper.dumps(env))
    assert clone is not env and clone.agents == env.agents
    np.testing.assert_array_equal(clone.unwrapped.swarm.state, env.unwrapped.swarm.state)
    np.testing.assert_array_equal(clone.unwrapped.swarm.world.walls, env.unwrapped.swarm.world.walls)
    for _ in range(5):
        acts = random_actions(env, rng)
        o1, r1, te1, tr1, i1 = env.step(acts)
        o2, r2, te2, tr2, i2 = clone.step(acts)
        for a in env.possible_agents:
            np.testing.assert_array_equal(o1[a], o2[a])
        assert r1 == r2 and te1 == te2 and tr1 == tr2 and i1 == i2
    np.testing.assert_array_equal(clone.unwrapped.swarm.state, env.unwrapped.swarm.state)
    # and the clone's rng continues the same way
    o1, _ = env.reset()
    o2, _ = clone.reset()
    np.testing.assert_array_equal(env.unwrapped.swarm.goals, clone.unwrapped.swarm.goals)


def test_pickle_with_renderer():
    env = maicbf_env.parallel_env(n_agents=4, world="empty", render_mode="rgb_array", max_steps=10)
    env.reset(seed=0)
    env.render()
    clone = cloudpickle.loads(cloudpickle.dumps(env))
    assert clone.render().ndim == 3
    env.close()
    clone.close()


# ---------------------------------------------------------------------------------- registry
def test_pettingzoo_make():
    import pettingzoo

    if not hasattr(pettingzoo, "make"):
        pytest.skip("installed pettingzoo has no registry")
    env = pettingzoo.make("parallel", "maicbf/Swarm-v0", n_agents=4)
    env = env.unwrapped if hasattr(env, "unwrapped") else env
    assert isinstance(env, maicbf_env.MAICBFParallelEnv)
    assert len(env.possible_agents) == 4
    obs, infos = env.reset(seed=0)
    assert set(obs) == set(env.possible_agents)


# ---------------------------------------------------------------------------------- defaults / spaces
def test_defaults():
    env = maicbf_env.parallel_env()
    c = env.unwrapped.config
    assert c.world == "maze" and c.dynamics == "quadrotor"
    assert isinstance(env.unwrapped.swarm.model, maicbf_env.QuadrotorModel)
    assert len(env.possible_agents) == c.n_agents
    assert env.possible_agents[3] == "agent_3"


@pytest.mark.parametrize("dynamics", DYNAMICS)
@pytest.mark.parametrize("r", [0.1, 0.2])
def test_default_sensing_radius_covers_filter_requirement(dynamics, r):
    env = maicbf_env.parallel_env(n_agents=4, dynamics=dynamics, agent_radius=r)
    model = env.unwrapped.swarm.model
    need = model.required_sensing_radius(r)
    sensing = env.unwrapped.config.sensing_radius
    assert need <= sensing <= need + 0.1 + 1e-9  # rounded up to 10 cm
    assert maicbf_env.parallel_env(n_agents=4, sensing_radius=3.3).unwrapped.config.sensing_radius == 3.3


@pytest.mark.parametrize(
    "n,side", [(1, 10.0), (8, 10.0), (64, 10.0), (65, 10.0 * np.sqrt(65 / 64)), (256, 20.0), (1024, 40.0)]
)
def test_default_area_size(n, side):
    env = maicbf_env.parallel_env(n_agents=n)
    assert env.unwrapped.config.area_size == pytest.approx(side, rel=1e-12)


def test_area_size_override():
    env = maicbf_env.parallel_env(n_agents=8, area_size=7.5, world="maze")
    assert env.unwrapped.config.area_size == 7.5
    env.reset(seed=0)
    w = env.unwrapped.swarm.world
    assert w.size == 7.5
    assert np.all(env.unwrapped.swarm.positions[:, :2] <= 7.5)
    env = maicbf_env.parallel_env(n_agents=256, area_size=30.0)
    assert env.unwrapped.config.area_size == 30.0


@pytest.mark.parametrize("dynamics", DYNAMICS)
@pytest.mark.parametrize("K,Kw", [(None, None), (3, 2), (0, 0)])
def test_observation_space_layout_size(dynamics, K, Kw):
    kw = {} if K is None else dict(n_neighbors=K, n_wall_obs=Kw)
    env = maicbf_env.parallel_env(n_agents=5, world="empty", dynamics=dynamics, **kw)
    model = env.unwrapped.swarm.model
    K = env.unwrapped.config.n_neighbors if K is None else K
    Kw = env.unwrapped.config.n_wall_obs if Kw is None else Kw
    n, d = model.state_dim, model.pos_dim
    expected = n + d + K * (n + 1) + Kw * 3
    for a in env.possible_agents:
        assert env.observation_space(a).shape == (expected,)
        assert env.observation_space(a).dtype == np.float32
    obs, _ = env.reset(seed=1)
    for a in env.possible_agents:
        assert obs[a].shape == (expected,) and obs[a].dtype == np.float32
        assert env.observation_space(a).contains(obs[a])
    if dynamics == "quadrotor" and K == 8:
        assert expected == 95


@pytest.mark.parametrize("dynamics", DYNAMICS)
def test_action_space_is_three_times_limits(dynamics):
    env = maicbf_env.parallel_env(n_agents=3, dynamics=dynamics)
    lim = env.unwrapped.swarm.model.u_limit
    sp = env.action_space("agent_0")
    assert sp.shape == lim.shape and sp.dtype == np.float32
    np.testing.assert_allclose(sp.high, 3 * lim, rtol=1e-6)
    np.testing.assert_allclose(sp.low, -3 * lim, rtol=1e-6)
    assert np.all(sp.high > lim)


def test_observation_layout_values():
    """Own state relative to goal, waypoint, neighbours nearest first with mask, walls with mask."""
    env = maicbf_env.parallel_env(
        n_agents=4,
        world="empty",
        dynamics="double_integrator",
        n_neighbors=2,
        n_wall_obs=2,
        sensing_radius=2.4,
        wall_sensing_radius=1.5,
    )
    starts = np.array([[2.0, 2.0], [2.0, 3.0], [2.0, 4.5], [0.5, 8.0]])
    goals = np.array([[8.0, 8.0], [8.0, 2.0], [5.0, 5.0], [3.0, 3.0]])
    obs, _ = env.reset(seed=0, options={"starts": starts, "goals": goals})
    o = obs["agent_0"]
    n, d, K, Kw = 4, 2, 2, 2
    np.testing.assert_allclose(o[:n], [2 - 8, 2 - 8, 0, 0])
    np.testing.assert_allclose(o[n : n + d], goals[0] - starts[0])  # empty world: waypoint = goal
    nb = o[n + d : n + d + K * (n + 1)].reshape(K, n + 1)
    np.testing.assert_allclose(nb[0], [0.0, 1.0, 0, 0, 1.0])  # agent 1 at distance 1
    np.testing.assert_allclose(nb[1], 0.0)  # agent 2 at 2.5 > 2.4: absent
    walls = o[n + d + K * (n + 1) :].reshape(Kw, 3)
    np.testing.assert_allclose(walls, 0.0)  # walls are 2 m away > 1.5
    o1 = obs["agent_1"].reshape(-1)
    nb1 = o1[n + d : n + d + K * (n + 1)].reshape(K, n + 1)
    np.testing.assert_allclose(nb1[0], [0.0, -1.0, 0, 0, 1.0])  # nearest first
    np.testing.assert_allclose(nb1[1], [0.0, 1.5, 0, 0, 1.0])
    o3 = obs["agent_3"]
    w3 = o3[n + d + K * (n + 1) :].reshape(Kw, 3)
    np.testing.assert_allclose(w3[0], [-0.5, 0.0, 1.0])
    np.testing.assert_allclose(w3[1], 0.0)


# ---------------------------------------------------------------------------------- infos / episode
def _check_infos(infos, agents):
    assert set(infos) == set(agents)
    for a in agents:
        for k, t in INFO_TYPES.items():
            assert k in infos[a], f"info key {k} missing"
            assert isinstance(infos[a][k], t), f"{k} is {type(infos[a][k])}, expected {t}"
        assert infos[a]["cost"] in (0.0, 1.0)
        assert infos[a]["cost"] == float(infos[a]["collision_agent"] or infos[a]["collision_wall"])
        assert infos[a]["min_distance"] > 0


@pytest.mark.parametrize("world", WORLDS)
@pytest.mark.parametrize("dynamics", DYNAMICS)
def test_infos_and_truncation(world, dynamics):
    T = 7
    env = maicbf_env.parallel_env(n_agents=6, world=world, dynamics=dynamics, max_steps=T)
    obs, infos = env.reset(seed=3)
    _check_infos(infos, env.possible_agents)
    assert env.agents == env.possible_agents
    rng = np.random.default_rng(0)
    for t in range(1, T + 1):
        obs, rew, term, trunc, infos = env.step(random_actions(env, rng))
        _check_infos(infos, env.possible_agents)
        assert set(rew) == set(term) == set(trunc) == set(obs) == set(env.possible_agents)
        assert all(isinstance(r, float) for r in rew.values())
        assert not any(term.values())
        if t < T:
            assert not any(trunc.values()), f"truncated early at step {t}"
            assert env.agents == env.possible_agents
        else:
            assert all(trunc.values())
    assert env.agents == []
    with pytest.raises(RuntimeError):
        env.step({})
    env.reset(seed=4)
    assert env.agents == env.possible_agents


@pytest.mark.parametrize("dynamics", DYNAMICS)
def test_out_of_limit_action_applied_and_flagged(dynamics):
    env = maicbf_env.parallel_env(n_agents=4, world="empty", dynamics=dynamics, max_steps=20)
    env.reset(seed=0)
    sw = env.unwrapped.swarm
    lim = sw.model.u_limit
    x0 = sw.state.copy()
    acts = {a: np.zeros(sw.n_input) for a in env.agents}
    acts["agent_1"] = 2 * lim
    acts["agent_2"] = -0.5 * lim
    _, rew, _, _, infos = env.step(acts)
    u = np.zeros((4, sw.n_input))
    u[1], u[2] = 2 * lim, -0.5 * lim
    np.testing.assert_allclose(sw.state, sw.model.step(x0, u), atol=1e-15)
    assert infos["agent_1"]["input_violation"] is True
    assert infos["agent_0"]["input_violation"] is False
    assert infos["agent_2"]["input_violation"] is False
    assert env.unwrapped.episode_metrics()["input_violations"] == 1
    # clip_actions: clipped to the limit and not flagged
    env = maicbf_env.parallel_env(n_agents=4, world="empty", dynamics=dynamics, max_steps=20, clip_actions=True)
    env.reset(seed=0)
    sw = env.unwrapped.swarm
    x0 = sw.state.copy()
    _, _, _, _, infos = env.step(acts)
    np.testing.assert_allclose(sw.state, sw.model.step(x0, np.clip(u, -lim, lim)), atol=1e-15)
    assert not any(i["input_violation"] for i in infos.values())
    assert env.unwrapped.episode_metrics()["input_violations"] == 0


# ---------------------------------------------------------------------------------- batch API
@pytest.mark.parametrize("world", WORLDS)
def test_batch_api_matches_dict_api(world):
    kw = dict(n_agents=10, world=world, max_steps=50)
    e1, e2, e3 = (maicbf_env.parallel_env(**kw) for _ in range(3))
    for e in (e1, e2, e3):
        e.reset(seed=5)
    rng = np.random.default_rng(1)
    for _ in range(6):
        d = random_actions(e1, rng)
        arr = np.stack([d[a] for a in e1.possible_agents])
        o1, r1, _, tr1, i1 = e1.step(d)
        res2 = e2.unwrapped.swarm.step(arr)
        res3 = e3.unwrapped.step_array(arr)
        for res in (res2, res3):
            np.testing.assert_array_equal(e1.unwrapped.swarm.state, e2.unwrapped.swarm.state)
            np.testing.assert_array_equal(np.stack([o1[a] for a in e1.possible_agents]), res.obs)
            np.testing.assert_array_equal(np.array([r1[a] for a in e1.possible_agents], np.float32), res.reward)
            np.testing.assert_array_equal([i1[a]["min_distance"] for a in e1.possible_agents], res.info["min_distance"])
        np.testing.assert_array_equal(e1.unwrapped.swarm.state, e3.unwrapped.swarm.state)
    assert e1.unwrapped.swarm.t == e2.unwrapped.swarm.t == 6


def test_episode_metrics():
    env = maicbf_env.parallel_env(n_agents=6, world="maze", max_steps=30)
    env.reset(seed=2)
    for _ in range(5):
        env.step(zero_actions(env))
    m = env.unwrapped.episode_metrics()
    assert isinstance(m, dict)
    for k in (
        "collision_avoidance_pct",
        "deadlocks",
        "input_violations",
        "reach_rate",
        "success_rate",
        "min_agent_distance",
        "min_wall_distance",
        "n_agents",
    ):
        assert k in m
    assert m["n_agents"] == 6
    assert m["collision_avoidance_pct"] == 100.0  # sampled starts are separated; zero input never moves
    assert m["input_violations"] == 0
    assert 0.0 <= m["reach_rate"] <= 1.0
    assert m["min_agent_distance"] >= 2 * 0.1 + 0.05 - 1e-9


def test_metrics_step_count_and_deadlock_window_match_offline():
    """The env's online metrics equal EpisodeMetrics fed with the per-step flags recomputed here
    from the recorded positions (brute-force distances)."""
    W = 3
    env = maicbf_env.parallel_env(
        n_agents=4, world="empty", dynamics="double_integrator", max_steps=20, deadlock_window=W, area_size=1.2
    )
    env.reset(seed=0)
    sw = env.unwrapped.swarm
    r = sw.config.agent_radius
    offline = EpisodeMetrics(sw.n, sw.metrics.config)
    first_deadlock = None

    def distances(pos):
        dist = np.linalg.norm(pos[:, None] - pos[None], axis=-1)
        np.fill_diagonal(dist, np.inf)
        wd = np.array(
            [
                min(
                    float(np.hypot(max(b[0] - p[0], 0, p[0] - b[2]), max(b[1] - p[1], 0, p[1] - b[3])))
                    for b in sw.world.walls
                )
                for p in pos
            ]
        )
        return dist.min(axis=1), wd

    nn0, wd0 = distances(sw.positions)  # the start counts with the first step
    for t in range(1, 6):
        u = np.zeros((4, 2))
        u[3] = [0.5, -0.5] if t == 1 else 0.0  # beyond the limits: one violation
        _, _, _, _, infos = env.step({a: u[i] for i, a in enumerate(env.possible_agents)})
        pos = sw.positions.copy()
        nn, wd = distances(pos)
        if t == 1:
            nn, wd = np.minimum(nn, nn0), np.minimum(wd, wd0)
        offline.update(
            collided_agent=nn < 2 * r,
            collided_wall=wd < r,
            input_violation=(np.abs(u) > sw.model.u_limit).any(axis=1),
            reached=np.linalg.norm(pos - sw.goals, axis=1) <= sw.config.reach_tolerance,
            speed=np.linalg.norm(sw.velocities, axis=1),
            min_agent_distance=nn,
            min_wall_distance=wd,
        )
        if first_deadlock is None and infos["agent_0"]["deadlocked"]:
            first_deadlock = t
    online = env.unwrapped.episode_metrics()
    expected = offline.summary()
    for key in (
        "steps",
        "n_collided_agent",
        "n_collided_wall",
        "input_violations",
        "deadlocks",
        "ever_deadlocked",
        "n_reached",
    ):
        assert online[key] == expected[key], key
    for key in ("min_agent_distance", "min_wall_distance"):
        assert online[key] == pytest.approx(expected[key], rel=1e-12), key
    assert online["steps"] == 5 and online["input_violations"] == 1
    assert first_deadlock == W  # agent_0 at rest: stopped for W consecutive steps


# ---------------------------------------------------------------------------------- reset options
def _grid(n, lo, hi):
    k = int(np.ceil(np.sqrt(n)))
    g = np.linspace(lo, hi, k)
    return np.array([(x, y) for x in g for y in g])[:n]


@pytest.mark.parametrize("dynamics", DYNAMICS)
def test_reset_with_given_starts_goals_empty(dynamics):
    env = maicbf_env.parallel_env(n_agents=9, world="empty", dynamics=dynamics)
    d = env.unwrapped.swarm.pos_dim
    starts = _grid(9, 1.0, 4.0)
    goals = _grid(9, 6.0, 9.0)
    if d == 3:
        starts = np.concatenate([starts, np.linspace(0.6, 1.4, 9)[:, None]], 1)
        goals = np.concatenate([goals, np.full((9, 1), 1.2)], 1)
    obs, _ = env.reset(seed=0, options={"starts": starts, "goals": goals})
    sw = env.unwrapped.swarm
    np.testing.assert_array_equal(sw.positions, starts)
    np.testing.assert_array_equal(sw.goals, goals)
    assert np.all(sw.velocities == 0)
    np.testing.assert_allclose(obs["agent_4"][sw.model.pos_idx], starts[4] - goals[4], atol=1e-6)
    if d == 3:  # (N, 2) is lifted to the middle of the z band
        obs, _ = env.reset(seed=0, options={"starts": starts[:, :2], "goals": goals[:, :2]})
        np.testing.assert_array_equal(sw.positions[:, :2], starts[:, :2])
        np.testing.assert_allclose(sw.positions[:, 2], np.mean(env.unwrapped.config.z_band))


def test_reset_with_given_starts_goals_maze():
    env = maicbf_env.parallel_env(n_agents=6, world="maze")
    env.reset(seed=7)
    centres = env.unwrapped.swarm.world.cell_centres
    starts, goals = centres[:6], centres[-6:]
    env.reset(seed=7, options={"starts": starts, "goals": goals})
    np.testing.assert_array_equal(env.unwrapped.swarm.positions[:, :2], starts)
    np.testing.assert_array_equal(env.unwrapped.swarm.goals[:, :2], goals)


def _bad_reset(env, starts, goals, match, seed=0):
    with pytest.raises(ValueError, match=match):
        env.reset(seed=seed, options={"starts": starts, "goals": goals})


def test_reset_options_validation():
    env = maicbf_env.parallel_env(n_agents=4, world="empty")
    good_s = np.array([[1.0, 1.0, 1.0], [2.0, 1.0, 1.0], [3.0, 1.0, 1.0], [4.0, 1.0, 1.0]])
    good_g = good_s + [0.0, 5.0, 0.0]
    env.reset(seed=0, options={"starts": good_s, "goals": good_g})  # sanity: accepted
    s = good_s.copy()
    s[2] = s[1] + [0.05, 0.0, 0.0]
    _bad_reset(env, s, good_g, r"agent_1 and agent_2 overlap")
    g = good_g.copy()
    g[3] = g[0]
    _bad_reset(env, good_s, g, r"goals.*agent_0 and agent_3 overlap")
    s = good_s.copy()
    s[3] = [-1.0, 5.0, 1.0]
    _bad_reset(env, s, good_g, r"agent_3.*outside the world")
    s = good_s.copy()
    s[0] = [12.0, 5.0, 1.0]
    _bad_reset(env, s, good_g, r"agent_0.*outside")
    s = good_s.copy()
    s[1] = [5.0, 0.05, 1.0]  # within r of the boundary wall
    _bad_reset(env, s, good_g, r"agent_1.*wall")
    for bad_shape in (good_s[:3], good_s[:, :1], np.zeros((4, 4)), good_s.ravel(), good_s[None]):
        _bad_reset(env, bad_shape, good_g, r"shape")
        _bad_reset(env, good_s, bad_shape, r"goals.*shape")
    s = good_s.copy()
    s[2, 1] = np.nan
    _bad_reset(env, s, good_g, r"agent_2.*not finite")
    g = good_g.copy()
    g[1, 0] = np.inf
    _bad_reset(env, good_s, g, r"agent_1.*not finite")
    with pytest.raises(ValueError, match="together"):
        env.reset(seed=0, options={"starts": good_s})


def test_reset_start_inside_maze_wall():
    env = maicbf_env.parallel_env(n_agents=4, world="maze")
    env.reset(seed=3)
    world = env.unwrapped.swarm.world
    centres = world.cell_centres
    inner = world.walls[4:]
    long_wall = inner[np.argmax(np.maximum(inner[:, 2] - inner[:, 0], inner[:, 3] - inner[:, 1]))]
    wall_mid = np.array([(long_wall[0] + long_wall[2]) / 2, (long_wall[1] + long_wall[3]) / 2])
    starts = np.concatenate([centres[[0, 5, 9]], wall_mid[None]])
    goals = centres[[20, 30, 40, 50]]
    _bad_reset(env, starts, goals, r"agent_3.*wall", seed=3)
    # and just short of r from the wall
    near = wall_mid + np.array([0.0, 0.0])
    if long_wall[2] - long_wall[0] > long_wall[3] - long_wall[1]:  # horizontal wall
        near[1] = long_wall[3] + 0.09
    else:
        near[0] = long_wall[2] + 0.09
    starts[3] = near
    _bad_reset(env, starts, goals, r"agent_3.*wall", seed=3)


def test_antipodal_empty_world():
    n = 12
    env = maicbf_env.parallel_env(n_agents=n, world="empty", scenario="antipodal")
    env.reset(seed=0)
    sw = env.unwrapped.swarm
    size = env.unwrapped.config.area_size
    centre = np.array([size / 2, size / 2])
    s, g = sw.positions[:, :2], sw.goals[:, :2]
    rad = np.linalg.norm(s - centre, axis=1)
    np.testing.assert_allclose(rad, rad[0], rtol=1e-12)
    assert 0 < rad[0] < size / 2
    np.testing.assert_allclose(g, 2 * centre - s, atol=1e-12)
    np.testing.assert_allclose(sw.goals[:, 2], sw.positions[:, 2])
    ang = np.sort(np.mod(np.arctan2(s[:, 1] - centre[1], s[:, 0] - centre[0]), 2 * np.pi))
    np.testing.assert_allclose(np.diff(ang), 2 * np.pi / n, atol=1e-9)
    # also via reset options on a 'random' env
    env2 = maicbf_env.parallel_env(n_agents=n, world="empty", dynamics="double_integrator")
    env2.reset(seed=0, options={"scenario": "antipodal"})
    np.testing.assert_allclose(env2.unwrapped.swarm.goals, 2 * centre - env2.unwrapped.swarm.positions)


def test_antipodal_maze_and_too_many_raise():
    env = maicbf_env.parallel_env(n_agents=8, world="maze", scenario="antipodal")
    with pytest.raises(ValueError, match="empty"):
        env.reset(seed=0)
    env = maicbf_env.parallel_env(n_agents=8, world="maze")
    with pytest.raises(ValueError, match="empty"):
        env.reset(seed=0, options={"scenario": "antipodal"})
    env = maicbf_env.parallel_env(n_agents=200, world="empty", scenario="antipodal")
    with pytest.raises(ValueError, match=r"200 agents"):
        env.reset(seed=0)
    env = maicbf_env.parallel_env(n_agents=100, world="empty", scenario="antipodal", area_size=10.0)
    with pytest.raises(ValueError, match=r"100 agents.*10\.00"):
        env.reset(seed=0)
    env = maicbf_env.parallel_env(n_agents=8, world="empty")
    with pytest.raises(ValueError, match="scenario"):
        env.reset(seed=0, options={"scenario": "nope"})


# ---------------------------------------------------------------------------------- render
@pytest.mark.parametrize("world", WORLDS)
def test_render_rgb_array(world):
    env = maicbf_env.parallel_env(n_agents=4, world=world, render_mode="rgb_array", max_steps=10)
    env.reset(seed=0)
    frame = env.render()
    assert isinstance(frame, np.ndarray) and frame.dtype == np.uint8
    assert frame.ndim == 3 and frame.shape[2] == 3 and frame.shape[0] > 10 and frame.shape[1] > 10
    assert frame.std() > 0  # not blank
    env.step(zero_actions(env))
    assert env.render().shape == frame.shape
    env.close()


def test_render_without_mode_returns_none():
    env = maicbf_env.parallel_env(n_agents=4, world="empty", max_steps=10)
    env.reset(seed=0)
    assert env.render() is None
    with pytest.raises(ValueError, match="render_mode"):
        maicbf_env.parallel_env(n_agents=4, render_mode="nope")


@pytest.mark.parametrize("n,K,Kw", [(1, 8, 4), (2, 8, 4), (3, 0, 0), (1, 0, 0)])
def test_small_swarms_and_no_neighbour_slots(n, K, Kw):
    env = maicbf_env.parallel_env(n_agents=n, n_neighbors=K, n_wall_obs=Kw, max_steps=3)
    obs, infos = env.reset(seed=0)
    model = env.unwrapped.swarm.model
    size = model.state_dim + model.pos_dim + K * (model.state_dim + 1) + Kw * 3
    assert all(o.shape == (size,) for o in obs.values())
    for _ in range(3):
        obs, _, _, trunc, infos = env.step(zero_actions(env))
        _check_infos(infos, env.possible_agents)
    assert all(trunc.values()) and env.agents == []
    if n == 1:
        assert infos["agent_0"]["min_distance"] == float("inf")
