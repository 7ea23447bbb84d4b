"""The paper's pipeline (safety="paper"), its trigger predictor, and the altitude rules as named
options of k(x) (not MA-ICBF)."""

import numpy as np
import pytest

import maicbf_env
from maicbf_env import policies
from maicbf_env.dynamics import make_model
from maicbf_env.learning.paper_pipeline import (
    PaperConfig,
    PaperMPCICBF,
    PaperTriggerCounter,
    policy_rollout,
    predict_collisions,
)
from maicbf_env.runner import rollout

R = 0.1


# ----------------------------------------------------------------------------- the predictor
def test_predictor_matches_a_hand_computed_rollout():
    """Two double integrators at rest 0.5 m apart, each holding 0.2 m/s^2 towards the other: the gap
    after k steps is 0.5 - 0.2 (k dt)^2 (exact ZOH), below 2r = 0.2 m first at k = 25 (0.1875 m);
    at k = 24 it is 0.5 - 0.2 * 1.2^2 = 0.212 m."""
    model = make_model("double_integrator")
    x = np.zeros((2, 4))
    x[1, 0] = 0.5
    u = np.array([[0.2, 0.0], [-0.2, 0.0]])
    aim = x[:, :2].copy()
    pos = policy_rollout(model, x, u, aim, 25, mode="hold")
    gaps = pos[:, 1, 0] - pos[:, 0, 0]
    assert np.allclose(gaps, 0.5 - 0.2 * (np.arange(26) * 0.05) ** 2, atol=1e-12)
    flag, dmin = predict_collisions(model, x, u, aim, R, 24, mode="hold")
    assert not flag.any()  # (the pair cannot come within 2r in 24 steps: not even paired, dmin inf)
    flag, dmin = predict_collisions(model, x, u, aim, R, 25, mode="hold")
    assert flag.all() and dmin == pytest.approx([0.1875, 0.1875], abs=1e-12)
    # far-apart agents (beyond the sensing radius) are never paired
    flag, _ = predict_collisions(model, x, u, aim, R, 25, mode="hold", sensing_radius=0.4)
    assert not flag.any()


def test_closed_loop_prediction_is_k_of_the_predicted_state_plus_the_held_residual():
    model = make_model("quadrotor")
    rng = np.random.default_rng(0)
    x = np.zeros((3, 8))
    x[:, :3] = rng.uniform(0, 3, (3, 3))
    x[:, 3:6] = rng.uniform(-0.1, 0.1, (3, 3))
    aim = x[:, :3] + rng.uniform(-2, 2, (3, 3))
    u0 = model.nominal(x[:, :3] - aim, x) + 0.01
    pos = policy_rollout(model, x, u0, aim, 7)
    xs = x.copy()
    for t in range(7):  # the rollout by hand
        u = np.clip(model.nominal(xs[:, :3] - aim, xs) + 0.01, -model.u_limit, model.u_limit)
        xs = model.step(xs, u)
        assert np.allclose(pos[t + 1], xs[:, :3], atol=1e-12)


# ----------------------------------------------------------------------------- the MPC-ICBF
def test_mpc_icbf_leaves_a_safe_proposal_alone_and_keeps_the_input_box():
    model = make_model("quadrotor")
    mpc = PaperMPCICBF(model, R)
    x = np.zeros((1, 8))
    nb = np.zeros((1, 1, 8))
    nb[0, 0, 0] = 5.0  # a neighbour 5 m away at rest
    u_nn = np.array([[0.1, 0.0, 0.05]])
    u, hc, req = mpc.solve(x, u_nn, u_nn, nb, np.ones((1, 1), bool), np.zeros((1, 1, 3)))
    assert np.allclose(u, u_nn) and hc[0] >= req[0]
    # the input rows are in ICBF form: from rest, a command may take only about alpha of the room to its limit
    u, _, _ = mpc.solve(x, u_nn, np.zeros((1, 3)), nb, np.ones((1, 1), bool), np.zeros((1, 1, 3)))
    assert 0 < u[0, 0] < 0.3 * model.u_limit[0]
    # closing fast on a near neighbour: the answer changes, and stays within the limits
    x[0, 3] = 0.2
    nb[0, 0, 0], nb[0, 0, 3] = 1.0, -0.2
    u, hc, req = mpc.solve(
        x, np.array([[0.2, 0.0, 0.0]]), np.zeros((1, 3)), nb, np.ones((1, 1), bool), np.zeros((1, 1, 3))
    )
    assert u[0, 0] < 0.2 and np.all(np.abs(u) <= model.u_limit + 1e-15)


def test_paper_config_checks_its_options():
    with pytest.raises(ValueError, match="horizon"):
        PaperConfig(horizon=0)
    with pytest.raises(ValueError, match="mode"):
        PaperConfig(mode="sound")


# ----------------------------------------------------------------------------- safety="paper"
def test_paper_pipeline_on_a_head_on_pair_triggers_before_the_pair_is_closer_than_2r():
    starts = np.array([[3.0, 5.0, 1.0], [7.0, 5.0, 1.0]])
    goals = starts[::-1].copy()
    env = maicbf_env.parallel_env(n_agents=2, world="empty", max_steps=330)
    sw = env.unwrapped.swarm
    seen = []  # (triggered on this step, the pair's distance after it)

    def record(t, r):
        seen.append(
            (bool(r.info["filter_paper_triggered"].any()), float(np.linalg.norm(np.diff(sw.positions, axis=0))))
        )

    res = rollout(env, "nominal", safety="paper", seed=0, options={"starts": starts, "goals": goals}, on_step=record)
    trig = [i for i, (f, _) in enumerate(seen) if f]
    assert trig, "the paper's trigger never fired on a head-on pair"
    first = trig[0]
    at_trigger = seen[first - 1][1] if first else 4.0  # the distance the predictor saw when it fired
    assert at_trigger > 2 * R
    assert min(d for _, d in seen) > 2 * R  # measured: the pair stops 0.24 m apart (and deadlocks there)
    assert res.safety == "paper" and res.filter_counters["paper_triggers"] >= len(trig)
    assert res.metrics["input_violations"] == 0


def test_paper_trigger_counter_beside_the_sound_filter():
    c = PaperTriggerCounter("nominal")
    res = rollout({"n_agents": 32, "world": "empty", "area_size": 5.0, "max_steps": 60}, c, safety="mpc-icbf", seed=0)
    assert c.triggers >= 0 and res.metrics["n_collided"] == 0
    assert c.name == "nominal"


# ----------------------------------------------------------------------------- the altitude rules are k(x)'s
def test_altitude_rules_are_named_options_of_the_nominal_controller():
    env = maicbf_env.parallel_env(n_agents=16, world="maze")
    o, _ = env.reset(seed=1)
    obs = np.stack([o[a] for a in env.possible_agents])
    spread = policies.make("nominal[rule=spread]", env)
    assert spread.name == "nominal[rule=spread]"
    layers = policies.make("nominal[rule=layers]", env)
    ref = maicbf_env.controllers.NominalPolicy(env, altitude_layers=True, layer_until=2.0)
    assert np.array_equal(layers.act(obs), ref.act(obs))
    # spread: every agent in transit aims at lo + s (hi - lo), s its place in the band of goals
    sw = env.unwrapped.swarm
    c = sw.config
    lo, hi = c.agent_radius + 0.2, c.arena_height - c.agent_radius - 0.12
    s = np.clip((sw.goals[:, 2] - c.z_band[0]) / (c.z_band[1] - c.z_band[0]), 0, 1)
    wp = spread.layout.waypoint_rel(obs).astype(float)
    transit = maicbf_env.controllers.in_transit(wp, spread.layout.goal_error(obs).astype(float), 2.0)
    assert transit.sum() >= 8
    wp[:, 2] = np.where(transit, lo + s * (hi - lo) - sw.positions[:, 2], wp[:, 2])
    assert np.allclose(spread.act(obs), sw.model.nominal(-wp, spread.layout.own_state(obs).astype(float)), atol=1e-5)
    with pytest.raises(ValueError, match="rule"):
        policies.make("nominal[rule=nope]", env)
    with pytest.raises(ValueError, match="both"):
        policies.make("nominal[rule=spread]", env, rule="layers")


def test_the_fitted_spread_rule_is_the_old_m64_controller_and_no_longer_ma_icbf():
    pytest.importorskip("torch")
    from maicbf_env.learning.ma_icbf import CHECKPOINT_DIR, load_policy

    for world in ("maze", "empty"):
        path = CHECKPOINT_DIR / f"ma-icbf_{world}_m64.pt"
        if not path.is_file():
            continue
        env = maicbf_env.parallel_env(n_agents=32, world=world)
        o, _ = env.reset(seed=2)
        obs = np.stack([o[a] for a in env.possible_agents])
        old = load_policy(env, path=path)
        last = old.controller.head[-1]
        assert not last.weight.any() and not last.bias.any()  # its network adds exactly zero
        new = policies.make(f"nominal[rule=fitted-spread,world={world}]", env)
        assert np.allclose(old.act(obs), new.act(obs), atol=1e-6)
        with pytest.raises(ValueError, match="not a learned MA-ICBF"):
            policies.load("ma-icbf", m=64, world=world)


# ----------------------------------------------------------------------------- the learned certificate as the constraint
def test_learned_constraint_option_is_checked_and_needs_a_certificate():
    with pytest.raises(ValueError, match="constraints"):
        PaperConfig(constraints="neural")
    with pytest.raises(ValueError, match="certificate"):
        rollout({"n_agents": 4, "max_steps": 5}, "nominal", safety=PaperConfig(constraints="learned"), seed=0)


def test_learned_icbf_step_keeps_a_satisfied_proposal_and_otherwise_meets_its_constraint():
    """LearnedICBF.solve: where p^T (u_NN - u_prev) >= -dt (grad_x h f + alpha h) it returns u_NN
    (in the box); elsewhere the returned u meets the linear constraint (up to the box clip, which
    the test avoids by small proposals) and is the closest such u to u_NN (it moves along p)."""
    pytest.importorskip("torch")
    from maicbf_env.learning.ma_icbf import load_policy
    from maicbf_env.learning.paper_pipeline import LearnedICBF, certificate_terms

    pol = load_policy(m=16, world="empty")
    env = maicbf_env.parallel_env(n_agents=32, max_steps=50)
    obs_d, _ = env.reset(seed=3)
    obs = np.stack([obs_d[a] for a in env.possible_agents])
    sw = env.unwrapped.swarm
    rng = np.random.default_rng(0)
    lim = sw.model.u_limit
    u_prev = rng.uniform(-0.3, 0.3, (32, sw.n_input)) * lim
    u_nn = rng.uniform(-0.3, 0.3, (32, sw.n_input)) * lim
    u_nb = np.zeros((32, pol.layout.n_neighbors, sw.n_input))
    solver = LearnedICBF(pol, sw.model)
    u, h0 = solver.solve(obs, u_nn, u_prev, u_nb)
    h, p, lf = certificate_terms(pol, obs, u_prev, u_nb)
    assert np.allclose(h0, h)
    need = np.einsum("ae,ae->a", p, u_prev) - sw.model.dt * (lf + solver.alpha * h)
    ok = np.einsum("ae,ae->a", p, u_nn) >= need
    assert np.array_equal(u[ok], u_nn[ok])
    inside = (np.abs(u) < lim - 1e-9).all(axis=1) & ~ok
    assert ok.any() and inside.any()  # both branches are exercised by these draws
    assert np.all(np.einsum("ae,ae->a", p[inside], u[inside]) >= need[inside] - 1e-6)
    move = u[inside] - u_nn[inside]
    cos = np.einsum("ae,ae->a", move, p[inside]) / (np.linalg.norm(move, axis=1) * np.linalg.norm(p[inside], axis=1))
    assert np.allclose(cos, 1.0, atol=1e-6)


def test_paper_pipeline_with_the_learned_constraint_runs_and_counts_its_triggers():
    from maicbf_env.learning.ma_icbf import load_policy

    pol = load_policy(m=16, world="empty")
    seen = []

    def record(t, r):  # the agents the MPC took over have their commands clipped to the box
        flag = r.info["filter_paper_triggered"]
        seen.append((int(flag.sum()), bool(r.info["input_violation"][flag].any())))

    starts = np.array([[4.2, 5.0, 1.0], [5.8, 5.0, 1.0]])  # a head-on pair 1.6 m apart: the predictor fires
    res = rollout(
        {"n_agents": 2, "world": "empty", "max_steps": 150},
        pol,
        safety=PaperConfig(constraints="learned"),
        seed=0,
        options={"starts": starts, "goals": starts[::-1].copy()},
        on_step=record,
    )
    assert res.filter_counters["steps"] == 150
    assert res.filter_counters["paper_triggers"] == sum(k for k, _ in seen) > 0
    assert not any(bad for _, bad in seen)
