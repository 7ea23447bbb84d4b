"""MA-ICBF's fitted altitude conventions: the cruise altitude by heading and the spread over the air
mixed with the agent's own place in the band of goals, fitted by ES."""

import math

import numpy as np
import pytest

torch = pytest.importorskip("torch")

import maicbf_env
from maicbf_env.learning.checkpoint import CheckpointError
from maicbf_env.learning.convention import AltitudeConvention, air_limits, band_limits
from maicbf_env.learning.ma_icbf import (
    CHECKPOINT_DIR,
    ConventionConfig,
    ESConfig,
    MAICBFConfig,
    MAICBFPolicy,
    convention_limits,
    load_policy,
    train_cli,
)
from maicbf_env.learning.ma_icbf_es import es_parameters, train_es
from maicbf_env.policies import as_policy
from maicbf_env.runner import rollout

torch.set_num_threads(1)
SMALL = dict(point_hidden=(8, 16), hidden=(16,))


def _policy(env, convention="altitude", **kw):
    sw = env.unwrapped.swarm
    c = sw.config
    cfg = MAICBFConfig(
        convention=ConventionConfig(
            kind=convention, bounds=convention_limits(convention, c.z_band, c.arena_height, c.agent_radius), **kw
        ),
        objective="es",
        **SMALL,
    )
    pol = MAICBFPolicy(sw.layout, sw.model, cfg, c.agent_radius)
    pol.load_initial_weights(zero_last_layer=True)  # delta = 0: only the convention changes k(x)'s aim
    return pol


def _obs(env, seed=0):
    o, _ = env.reset(seed=seed)
    return np.stack([o[a] for a in env.unwrapped.possible_agents])


def test_band_limits_leave_a_body_above_the_goal_band_and_below_the_ceiling():
    lo, hi = band_limits((0.5, 1.5), 3.0, 0.1)
    assert lo == pytest.approx(1.5 + 0.2 + 0.05) and hi == pytest.approx(3.0 - 0.1 - 0.12)
    with pytest.raises(ValueError, match="free air"):
        band_limits((0.5, 2.8), 3.0, 0.1)


def test_cruise_altitude_follows_the_heading_and_stays_in_the_band():
    conv = AltitudeConvention(1.0, 2.0, harmonics=2)
    phi = torch.tensor([0.0, math.pi / 2, math.pi, -math.pi / 2])
    np.testing.assert_allclose(conv.cruise_altitude(phi).detach().numpy(), 1.5, atol=1e-6)  # all zero: one altitude
    with torch.no_grad():
        conv.coef[1] = 0.5  # a_1 cos(phi): heading +x high, -x low
    z = conv.cruise_altitude(phi).detach().numpy()
    assert z[0] > 1.95 and z[2] < 1.05 and abs(z[1] - 1.5) < 1e-5 and abs(z[3] - 1.5) < 1e-5
    with torch.no_grad():
        conv.coef[1] = 1e3  # saturated: still inside [lo, hi]
    z = conv.cruise_altitude(torch.linspace(-4, 4, 101)).detach().numpy()
    assert z.min() >= 1.0 and z.max() <= 2.0


def test_the_aim_changes_only_the_altitude_and_only_in_transit():
    conv = AltitudeConvention(2.0, 2.5, harmonics=1, until=2.0)
    goal_err = torch.tensor([[-5.0, 0.0, 0.1], [-1.0, 0.0, 0.1], [-1.0, 0.0, 0.1]])  # p - goal
    wp = torch.tensor([[5.0, 0.0, -0.1], [1.0, 0.0, -0.1], [0.5, 0.5, 0.0]])  # rows 0, 1: waypoint = goal
    goal_z = torch.tensor([1.0, 1.0, 1.0])
    aim = conv.aim(wp, goal_err, goal_z)
    np.testing.assert_allclose(aim[:, :2].detach().numpy(), wp[:, :2].numpy())
    # row 0: goal 5 m away (>= D = 2 m): cruise at 2.25 m, own z is 1.1 m; row 1: last leg, 1 m away: the goal;
    # row 2: the waypoint is not the goal (maze transit): cruise
    np.testing.assert_allclose(aim[:, 2].detach().numpy(), [2.25 - 1.1, -0.1, 2.25 - 1.1], atol=1e-6)
    near = AltitudeConvention(2.0, 2.5, harmonics=1, until=6.0)  # D = 6 m: row 0 is on its last leg
    assert float(near.aim(wp, goal_err, goal_z)[0, 2].detach()) == pytest.approx(-0.1)
    with pytest.raises(ValueError, match="3-D"):
        conv.aim(wp[:, :2], goal_err[:, :2], goal_z)


def test_the_policy_needs_its_env_for_the_goal_altitudes_and_matches_k_of_x_on_the_last_leg():
    env = maicbf_env.parallel_env(n_agents=8, world="empty", area_size=6.0)
    pol = _policy(env)
    obs = _obs(env)
    with pytest.raises(RuntimeError, match="bind"):
        pol.act(obs)
    as_policy(pol, env)  # rollout's binding
    u = pol.act(obs)
    assert u.shape == (8, 3) and np.all(np.isfinite(u))
    with pytest.raises(ValueError, match="8 agents"):
        pol.act(obs[:4])
    from maicbf_env.policies import make

    k = make("nominal", env).act(obs)
    lay = env.unwrapped.layout
    far = np.linalg.norm(lay.goal_error(obs)[:, :2], axis=1) >= 2.0
    np.testing.assert_allclose(u[~far], k[~far], atol=1e-5)  # near the goal: k(x) itself
    assert far.any() and (~far).any()  # seed 0 in the 6 m world has agents of both kinds
    np.testing.assert_allclose(u[far, :2], k[far, :2], atol=1e-5)  # in transit only the vertical input differs
    assert np.abs(u[far, 2] - k[far, 2]).max() > 1e-3


def test_checkpoint_round_trip_keeps_the_convention_and_names_missing_weights(tmp_path):
    env = maicbf_env.parallel_env(n_agents=8, world="maze")
    pol = _policy(env)
    with torch.no_grad():
        pol.convention.coef[1:3] = torch.tensor([0.3, -0.2])
    pol.bind(env)
    path = pol.save(tmp_path / "c.pt")
    loaded = load_policy(env, path=path)  # loading with an env binds it
    obs = _obs(env, seed=2)
    np.testing.assert_allclose(loaded.act(obs), pol.act(obs), atol=1e-6)
    assert loaded.cfg.convention.bounds == pol.cfg.convention.bounds
    ck = torch.load(path, weights_only=True)
    del ck["state"]["convention"]
    torch.save(ck, tmp_path / "bad.pt")
    with pytest.raises(CheckpointError, match="convention"):
        MAICBFPolicy.from_checkpoint(tmp_path / "bad.pt")


def test_es_parameters_of_the_convention():
    env = maicbf_env.parallel_env(n_agents=4, world="maze")
    pol = _policy(env)
    conv = es_parameters(pol.controller, "convention", pol.convention)
    assert sum(p.numel() for p in conv) == 2 * 4 + 1  # a_0, (a_k, b_k) for 4 harmonics
    both = es_parameters(pol.controller, "convention+last", pol.convention)
    assert sum(p.numel() for p in both) == 9 + 16 * 3 + 3
    with pytest.raises(ValueError, match="convention"):
        es_parameters(pol.controller, "convention")


def test_a_tiny_convention_es_run_moves_only_the_convention_and_acts_safely_at_scale(tmp_path):
    cfg = MAICBFConfig(
        agents=8,
        world="empty",
        steps=2 * 2 * 1 * 20 * 2,
        eval_every=10**6,
        eval_steps=10,
        eval_seeds=1,
        objective="es",
        es=ESConfig(params="convention", pairs=2, seeds=1, horizon=20, progress="horizontal"),
        convention=ConventionConfig(kind="altitude"),
        seed=0,
        **SMALL,
    )
    pol = train_es(cfg, tmp_path, progress=False)
    start = MAICBFPolicy.from_checkpoint(tmp_path / "step_0.pt")
    assert float(start.controller.head[-1].weight.abs().sum()) == 0.0  # delta stays 0 ...
    assert float(pol.controller.head[-1].weight.abs().sum()) == 0.0
    assert not torch.equal(start.convention.coef, pol.convention.coef)  # ... the convention moved
    assert "convention" in (tmp_path / "log.csv").read_text()
    m = rollout(
        {"n_agents": 256, "world": "empty"},
        load_policy(path=tmp_path / "final.pt"),
        safety="mpc-icbf",
        steps=60,
        seed=3,
    ).metrics
    assert m["n_collided"] == 0 and m["input_violations"] == 0


def test_cli_checks_the_convention_options(tmp_path):
    base = ["--out", str(tmp_path), "--steps", "10"]
    with pytest.raises(SystemExit):  # trained by ES only
        train_cli(base + ["--convention", "altitude"])
    with pytest.raises(SystemExit):
        train_cli(base + ["--objective", "es", "--es-params", "convention"])
    with pytest.raises(SystemExit):
        train_cli(base + ["--objective", "es", "--convention", "altitude", "--dynamics", "double_integrator"])
    with pytest.raises(ValueError, match="objective es"):
        from maicbf_env.learning.ma_icbf import _train

        _train(MAICBFConfig(convention=ConventionConfig(kind="altitude")), tmp_path, False, False, None)
    cfg = MAICBFConfig(objective="es", convention=ConventionConfig(kind="altitude"))
    cfg.objective = "icbf"  # changed after construction: training still refuses it
    with pytest.raises(ValueError, match="objective es"):
        _train(cfg, tmp_path, False, False, None)


def test_horizontal_progress_leaves_out_the_vertical_distance():
    from maicbf_env.learning.ma_icbf_es import _remaining

    env = maicbf_env.parallel_env(n_agents=8, world="maze")
    env.reset(seed=0)
    sw = env.unwrapped.swarm
    dz = np.abs(sw.goals[:, 2] - sw.positions[:, 2])
    np.testing.assert_allclose(_remaining(sw, "route") - _remaining(sw, "horizontal"), dz)
    with pytest.raises(ValueError, match="es_progress"):
        _remaining(sw, "vertical")


def test_the_goal_heading_series_adds_2k_coefficients_and_reads_the_goal_direction():
    conv = AltitudeConvention(1.0, 2.0, harmonics=2, goal_heading=True)
    assert conv.coef.numel() == 5 + 4
    with torch.no_grad():
        conv.coef[5] = 0.5  # cos(psi) of the goal heading only
    wp = torch.tensor([[0.0, 3.0, 0.0], [0.0, 3.0, 0.0]])  # both fly +y to the next waypoint ...
    goal_err = torch.tensor([[-5.0, -5.0, 0.0], [5.0, -5.0, 0.0]])  # ... one's goal is to +x, the other's to -x
    z = conv.aim(wp, goal_err, torch.zeros(2))[:, 2].detach().numpy()
    assert z[0] > 1.9 and z[1] < 1.1


# ----------------------------------------------------------------------------- the shipped convention controller
SHIPPED_CONVENTION = [w for w in ("empty", "maze") if (CHECKPOINT_DIR / f"ma-icbf_{w}_m64.pt").is_file()]


@pytest.mark.skipif(not SHIPPED_CONVENTION, reason="no shipped convention checkpoint")
@pytest.mark.parametrize("world", SHIPPED_CONVENTION)
def test_the_shipped_convention_controller_loads_by_name_is_small_and_acts_safely(world):
    from maicbf_env import policies

    path = CHECKPOINT_DIR / f"ma-icbf_{world}_m64.pt"
    assert path.stat().st_size < 5 * 2**20
    with pytest.raises(ValueError, match="not a learned MA-ICBF"):  # no longer presented as MA-ICBF
        policies.load("ma-icbf", m=64, world=world)
    pol = load_policy(path=path)  # the file itself still loads, under an honest name
    assert pol.name == "nominal+fitted-spread"
    assert pol.convention is not None and pol.cfg.objective == "es" and pol.cfg.world == world
    res = rollout({"n_agents": 256, "world": world}, pol, safety="mpc-icbf", steps=50, seed=0)
    assert res.metrics["n_collided"] == 0 and res.metrics["input_violations"] == 0


@pytest.mark.slow
@pytest.mark.skipif(not SHIPPED_CONVENTION, reason="no shipped convention checkpoint")
@pytest.mark.parametrize("world", SHIPPED_CONVENTION)
def test_the_shipped_convention_controller_acts_safely_at_1024_through_the_wrapper(world):
    res = rollout(
        {"n_agents": 1024, "world": world},
        f"nominal[rule=fitted-spread,world={world}]",
        safety="mpc-icbf",
        steps=300,
        seed=1,
    )
    assert res.metrics["collision_avoidance_pct"] == 100.0 and res.metrics["n_collided"] == 0
    assert res.metrics["input_violations"] == 0


def test_a_convention_controller_keeps_its_proposals_inside_the_input_limits():
    env = maicbf_env.parallel_env(n_agents=32, world="empty", area_size=8.0)
    pol = _policy(env)
    with torch.no_grad():
        pol.convention.coef[1:5] = torch.tensor([0.8, -0.6, 0.5, 0.7])  # steep altitude changes with heading
    pol.bind(env)
    obs = _obs(env, seed=4)
    lim = env.unwrapped.swarm.model.u_limit
    for _ in range(60):
        u = pol.act(obs)
        assert np.all(np.abs(u) <= lim)  # exactly: the metrics count anything above the limit
        obs = env.unwrapped.step_array(u).obs


# ----------------------------------------------------------------------------- the spread convention
def test_air_limits_and_the_spread_convention_checks():
    lo, hi = air_limits(3.0, 0.1)
    assert lo == pytest.approx(0.3) and hi == pytest.approx(band_limits((0.5, 1.5), 3.0, 0.1)[1])
    assert convention_limits("spread", (0.5, 1.5), 3.0, 0.1) == (lo, hi)
    with pytest.raises(ValueError, match="free air"):
        air_limits(0.4, 0.1)
    with pytest.raises(ValueError, match="convention must be"):
        convention_limits("semicircular", (0.5, 1.5), 3.0, 0.1)
    with pytest.raises(ValueError, match="spread_band"):
        AltitudeConvention(0.3, 2.78, spread_band=(1.5, 0.5))
    env = maicbf_env.parallel_env(n_agents=4, world="maze")
    sw = env.unwrapped.swarm
    with pytest.raises(ValueError, match="convention.band"):
        MAICBFPolicy(
            sw.layout,
            sw.model,
            MAICBFConfig(convention=ConventionConfig(kind="spread", bounds=(0.3, 2.78)), objective="es", **SMALL),
            sw.config.agent_radius,
        )


def test_the_spread_weight_mixes_the_headings_layer_with_the_agents_own_place_in_the_band():
    conv = AltitudeConvention(0.3, 2.78, harmonics=1, spread_band=(0.5, 1.5))
    assert conv.coef.numel() == 3 + 1  # a_0, a_1, b_1 and the spread logit
    phi = torch.tensor([0.0, 0.0, math.pi, math.pi])
    goal_z = torch.tensor([0.5, 1.5, 0.5, 1.5])  # s = 0, 1, 0, 1
    with torch.no_grad():
        conv.coef[1] = 1e3  # cos(phi) saturated: +x's layer at the top, -x's at the bottom
        conv.coef[-1] = -1e3  # w = 0: layers only (the altitude form over the whole air)
    np.testing.assert_allclose(
        conv.cruise_altitude(phi, goal_z=goal_z).detach().numpy(), [2.78, 2.78, 0.3, 0.3], atol=1e-5
    )
    with torch.no_grad():
        conv.coef[-1] = 1e3  # w = 1: each agent at its own place, the heading no longer counts
    np.testing.assert_allclose(
        conv.cruise_altitude(phi, goal_z=goal_z).detach().numpy(), [0.3, 2.78, 0.3, 2.78], atol=1e-5
    )
    with torch.no_grad():
        conv.coef[-1] = 0.0  # w = 1/2: half the air by heading, half by place
    np.testing.assert_allclose(
        conv.cruise_altitude(phi, goal_z=goal_z).detach().numpy(),
        0.3 + 2.48 * np.array([0.5, 1.0, 0.0, 0.5]),
        atol=1e-5,
    )
    assert float(conv.spread_weight()) == pytest.approx(0.5) and "spread weight w 0.500" in conv.describe()
    # the aim: transit agents go to their altitude, the last leg to the goal
    wp = torch.tensor([[5.0, 0.0, 0.0], [1.0, 0.0, 0.0]])
    goal_err = -wp.clone()  # waypoint = goal: 5 m (transit) and 1 m (last leg) away; own z = goal z
    z = conv.aim(wp, goal_err, torch.tensor([1.5, 1.5]))[:, 2].detach().numpy()
    np.testing.assert_allclose(z, [0.3 + 2.48 - 1.5, 0.0], atol=1e-5)


def test_a_spread_convention_controller_round_trips_and_acts_inside_the_limits(tmp_path):
    env = maicbf_env.parallel_env(n_agents=16, world="maze")
    pol = _policy(env, convention="spread", band=env.unwrapped.swarm.config.z_band)
    assert pol.convention.spread and pol.cfg.convention.bounds == pytest.approx((0.3, 2.78))
    with torch.no_grad():
        pol.convention.coef[1:3] = torch.tensor([0.8, -0.5])
        pol.convention.coef[-1] = 0.1
    pol.bind(env)
    path = pol.save(tmp_path / "spread.pt")
    loaded = load_policy(env, path=path)
    assert loaded.cfg.convention.kind == "spread" and loaded.cfg.convention.band == (0.5, 1.5)
    assert float(loaded.convention.spread_weight()) == pytest.approx(float(pol.convention.spread_weight()))
    obs = _obs(env, seed=1)
    lim = env.unwrapped.swarm.model.u_limit
    for _ in range(30):
        u = loaded.act(obs)
        np.testing.assert_allclose(u, pol.act(obs), atol=1e-6)
        assert np.all(np.abs(u) <= lim)
        obs = env.unwrapped.step_array(u).obs


def test_an_all_zero_output_layer_skips_the_network_and_changes_nothing():
    env = maicbf_env.parallel_env(n_agents=12, world="maze")
    pol = _policy(env)
    pol.bind(env)
    o = torch.as_tensor(_obs(env, seed=5), dtype=torch.float32)
    with torch.no_grad():
        full = pol.nominal(-pol.aim(o), pol.layout.own_state(o)) + pol.controller(o)
    np.testing.assert_array_equal(pol.control(o).numpy(), full.numpy())  # the skip is exact
    with torch.no_grad():
        pol.controller.head[-1].bias[0] = 0.1  # a residual again: the network runs
    assert float((pol.control(o) - full)[:, 0].abs().min()) > 0.0


def test_binding_takes_the_conventions_bounds_from_the_env_it_acts_in():
    """The paper's maze has goals at 1-6 m under a 7.5 m ceiling: a spread controller trained in the
    3 m worlds takes that env's air and band when bound (not the training env's 0.3-2.78 m)."""
    train = maicbf_env.parallel_env(n_agents=8, world="maze")
    pol = _policy(train, convention="spread", band=train.unwrapped.swarm.config.z_band)
    pol.bind(train)
    np.testing.assert_allclose(pol.convention.bounds.numpy(), [0.3, 2.78], atol=1e-6)
    paper = maicbf_env.parallel_env(n_agents=8, world="paper_maze")
    c = paper.unwrapped.swarm.config
    pol.bind(paper)
    np.testing.assert_allclose(pol.convention.bounds.numpy(), air_limits(c.arena_height, c.agent_radius), atol=1e-6)
    np.testing.assert_allclose(pol.convention.band.numpy(), c.z_band, atol=1e-6)
    assert pol.cfg.convention.bounds == pytest.approx((0.3, 2.78))  # the checkpoint's config stays the training's
    obs = _obs(paper)
    assert np.all(np.abs(pol.act(obs)) <= paper.unwrapped.swarm.model.u_limit)
