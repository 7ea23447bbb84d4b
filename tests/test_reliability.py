"""Reliability of the safety claim: no accepted option voids it, the wrapper cannot be
fooled by composition or a stray reset, and the reports match what happened.

The distance / limit / altitude checks reuse ``SafetyMonitor`` of ``test_safety_attacks`` (it
rebuilds the applied command from the physics and measures distances at and within every step).
"""

from __future__ import annotations

import math
import warnings

import numpy as np
import pytest
from hypothesis import HealthCheck, Phase, given, reject, settings
from hypothesis import strategies as st
from pettingzoo.utils.wrappers import BaseParallelWrapper

import maicbf_env
from maicbf_env.baselines.simple_policies import MaxInputPolicy, RandomPolicy
from maicbf_env.dynamics import DoubleIntegratorModel, QuadrotorModel, make_model
from maicbf_env.wrappers import FilterConfig, ICBFSafetyWrapper
from maicbf_env.wrappers.safety.rows import ConstraintRows
from test_safety_attacks import AltitudeSeekerPolicy, ChaserPolicy, OscillatorPolicy, SafetyMonitor, WallChaserPolicy


# --------------------------------------------------------------------------- options
BAD_FILTER_OPTIONS = [
    ("feasibility_tolerance", 0.05),
    ("feasibility_tolerance", 1.0),
    ("feasibility_tolerance", math.nan),
    ("feasibility_tolerance", -1e-9),
    ("momentum_gamma", math.nan),
    ("momentum_gamma", math.inf),
    ("momentum_gamma", -0.1),
    ("momentum_gamma", 1.5),
    ("momentum_eta", math.nan),
    ("momentum_eta", math.inf),
    ("momentum_eta", -0.01),
    ("momentum_eps", math.nan),
    ("momentum_eps", -1.0),
    ("momentum_window", 0),
    ("momentum_window", 2.5),
    ("momentum_memory", -1),
    ("momentum_memory", 2.5),
    ("beta", math.nan),
    ("beta", math.inf),
    ("beta", 0.0),
    ("beta", -50.0),
    ("beta", 1e7),
    ("horizon", 0),
    ("horizon", -5),
    ("horizon", 2.5),
    ("sqp_iterations", 0),
    ("sqp_iterations", 1.5),
    ("tail_tolerance", 0.0),
    ("tail_tolerance", math.nan),
    ("icbf_alpha", math.nan),
    ("icbf_alpha", 0.0),
    ("icbf_alpha", 1.5),
    ("collision_prediction", "yes"),
    ("deadlock_momentum", None),
    ("momentum_route", "yes"),
    ("momentum_parked_turn", "no"),
    ("allow_short_sensing", 1),
    ("beta", "50"),
    ("qp_solver", "no_such_solver"),
]


@pytest.mark.parametrize("option, value", BAD_FILTER_OPTIONS)
def test_filter_config_names_option_value_and_range(option, value):
    with pytest.raises(ValueError) as err:
        FilterConfig(**{option: value})
    msg = str(err.value)
    assert option in msg and repr(value) in msg, msg
    if option not in (
        "collision_prediction",
        "deadlock_momentum",
        "momentum_route",
        "momentum_parked_turn",
        "allow_short_sensing",
        "qp_solver",
    ):
        assert "[" in msg or "(" in msg, msg  # the valid range


def test_filter_config_accepts_its_documented_ranges():
    FilterConfig(feasibility_tolerance=0.0)
    FilterConfig(
        feasibility_tolerance=0.01,
        momentum_gamma=1.0,
        momentum_eta=0.0,
        momentum_eps=0.0,
        momentum_window=1,
        beta=1e6,
        horizon=1,
        sqp_iterations=1,
        icbf_alpha=1.0,
        tail_tolerance=1.0,
    )


BAD_MODEL_OPTIONS = [
    (QuadrotorModel, "dt", 0.0),
    (QuadrotorModel, "dt", math.nan),
    (QuadrotorModel, "dt", math.inf),
    (QuadrotorModel, "dt", -0.05),
    (QuadrotorModel, "dt", 1.0),
    (QuadrotorModel, "speed_limit", -0.2),
    (QuadrotorModel, "speed_limit", 0.0),
    (QuadrotorModel, "tilt_rate_limit", math.nan),
    (QuadrotorModel, "vertical_limit", 0.0),
    (QuadrotorModel, "backup_rate", 0.0),
    (QuadrotorModel, "backup_z_rate", -1.0),
    (QuadrotorModel, "nominal_speed", 1.5),
    (DoubleIntegratorModel, "speed_limit", 0.0),
    (DoubleIntegratorModel, "accel_limit", math.nan),
    (DoubleIntegratorModel, "dt", 0.0),
    (DoubleIntegratorModel, "nominal_speed", 0.0),
]


@pytest.mark.parametrize("cls, option, value", BAD_MODEL_OPTIONS)
def test_model_options_name_option_value_and_range(cls, option, value):
    with pytest.raises(ValueError) as err:
        cls(**{option: value})
    msg = str(err.value)
    assert f"{cls.__name__}.{option}" in msg and repr(value) in msg and "(" in msg, msg


def test_model_combinations_that_cannot_be_built_say_why():
    with pytest.raises(ValueError, match="backup_rate.*tilt_rate_limit"):
        QuadrotorModel(speed_limit=5.0)
    with pytest.raises(ValueError, match="does not settle"):  # the motion bounds would be truncated
        QuadrotorModel(backup_rate=0.01)
    with pytest.raises(ValueError, match=r"unknown quadrotor model option\(s\) \['speed'\]"):
        make_model("quadrotor", speed=0.3)
    with pytest.raises(ValueError, match="QuadrotorModel.speed_limit"):
        maicbf_env.parallel_env(n_agents=2, model_kwargs=dict(speed_limit=-0.2))


# the env options of the issue: each error names the option (SwarmConfig.resolved, on main)
BAD_ENV_OPTIONS = [
    ("dt", 0.0),
    ("dt", math.nan),
    ("dt", math.inf),
    ("dt", -0.05),
    ("n_neighbors", -1),
    ("n_neighbors", 2.5),
    ("n_wall_obs", -1),
    ("wall_sensing_radius", math.nan),
    ("wall_sensing_radius", -1.0),
    ("reach_tolerance", -1.0),
    ("action_scale", 0.0),
    ("sensing_radius", math.nan),
    ("z_band", (0.0, 1.0)),
    ("arena_height", 1.55),
]


@pytest.mark.parametrize("option, value", BAD_ENV_OPTIONS)
def test_env_options_name_the_option(option, value):
    with pytest.raises(ValueError, match=option):
        maicbf_env.parallel_env(n_agents=2, **{option: value})


@pytest.mark.parametrize("gap", [0.6, 3.0])
def test_collisions_and_metrics_never_depend_on_the_sensing_radius(gap):
    """Sensing radius far below 2r, at the default and wide: the same collisions and the same
    minimum distance (head-on pair that overlaps, gap 0.6; a pair that never comes within the
    small sensing radius, gap 3.0 with opposite pushes)."""
    results = []
    for sensing in (0.01, None, 5.0):
        env = maicbf_env.parallel_env(
            n_agents=2,
            world="empty",
            dynamics="double_integrator",
            sensing_radius=sensing,
            max_steps=200,
            area_size=5.0,
        )
        env.reset(seed=0, options={"starts": [[1.0, 2.5], [1.0 + gap, 2.5]], "goals": [[2.0, 2.5], [0.5, 2.5]]})
        a = env.swarm.model.u_limit[0] * (1.0 if gap < 1 else -1.0)
        hits = 0
        for _ in range(40):
            res = env.step_array(np.array([[a, 0.0], [-a, 0.0]]))
            hits += int(res.info["collision_agent"].sum())
        m = env.episode_metrics()
        results.append((hits, m["n_collided_agent"], m["min_agent_distance"]))
    assert results[0] == results[1] == results[2], results
    if gap < 1:
        assert results[0][0] > 0 and results[0][1] == 2 and results[0][2] < 0.2
    else:
        assert results[0][0] == 0 and math.isfinite(results[0][2])


# --------------------------------------------------------------------------- composition and resets
def _monitored_steps(env, policy, steps, where, dict_api=False):
    sw = env.swarm
    mon = SafetyMonitor(env)
    obs = None
    o = sw.observe()[0]
    for t in range(steps):
        x_prev = sw.state.copy()
        if dict_api:
            if obs is None:
                obs = {a: o[i] for i, a in enumerate(env.possible_agents)}
            obs, _, _, _, infos = env.step(policy(obs))
            info = {
                k: np.array([infos[a][k] for a in env.possible_agents])
                for k in ("collision_agent", "collision_wall", "input_violation", "filter_assumption_violated")
            }
        else:
            res = env.step_array(policy(o))
            o, info = res.obs, res.info
        mon.check(x_prev, info, f"{where} step={t + 1}")
    return mon


@pytest.mark.parametrize("how", ["unwrapped.reset", "swarm.reset"])
def test_filter_rebinds_after_the_inner_env_is_reset(how):
    """A reset behind the wrapper's back (new maze, new starts): the filter follows the new world."""
    env = ICBFSafetyWrapper(maicbf_env.parallel_env(n_agents=24, world="maze", max_steps=400, area_size=5.0))
    env.reset(seed=0)
    pol = WallChaserPolicy(env)
    _monitored_steps(env, pol, 20, "before")
    old_world = env.swarm.world
    if how == "unwrapped.reset":
        env.unwrapped.reset(seed=1)
    else:
        env.unwrapped.swarm.reset(seed=1)
    assert env.swarm.world is not old_world
    mon = _monitored_steps(env, pol, 120, f"after {how}")
    assert env.safety_filter.world is env.swarm.world
    assert env.safety_filter.counters["steps"] == 120  # re-bound: a new episode's counters
    assert mon.min_wall >= 0.1


class ObsTransform(BaseParallelWrapper):
    """Observations x2 as float64 (keeps the last raw observation to check the format)."""

    def reset(self, seed=None, options=None):
        obs, infos = self.env.reset(seed=seed, options=options)
        self.raw = obs
        return {a: 2.0 * o.astype(np.float64) for a, o in obs.items()}, infos

    def step(self, actions):
        obs, rew, term, trunc, infos = self.env.step(actions)
        self.raw = obs
        return {a: 2.0 * o.astype(np.float64) for a, o in obs.items()}, rew, term, trunc, infos


class ActionTransform(BaseParallelWrapper):
    """The policy acts in units of 1/3 of the env's: actions x3 on the way in."""

    def step(self, actions):
        return self.env.step({a: 3.0 * np.asarray(u) for a, u in actions.items()})


def test_inner_observation_and_action_wrappers_keep_their_step():
    base = maicbf_env.parallel_env(n_agents=16, world="maze", max_steps=100, area_size=4.0)
    inner = ObsTransform(base)
    env = ICBFSafetyWrapper(ActionTransform(inner))
    obs0, infos0 = env.reset(seed=2)
    assert obs0["agent_0"].dtype == np.float64 and "filter_backup" in infos0["agent_0"]
    lim = base.swarm.model.u_limit
    rng = np.random.default_rng(0)

    def policy(obs):  # full authority in the outer units (x3 -> 3x the limits inside)
        return {a: rng.choice([-1.0, 1.0], 3) * lim for a in obs}

    # the monitor rebuilds the applied commands from the physics: within the limits (not 3x them),
    # so the filter acted on what the inner wrapper sent to the env
    mon = _monitored_steps(env, policy, 100, "obs+action wrappers", dict_api=True)
    assert mon.max_input_ratio > 0.99  # commands at the limits: the x3 reached the env and was filtered
    env.reset(seed=3)
    obs, _, _, _, infos = env.step(policy(env.possible_agents))
    raw = inner.raw
    assert obs["agent_0"].dtype == np.float64
    np.testing.assert_array_equal(obs["agent_0"], 2.0 * raw["agent_0"].astype(np.float64))
    assert "filter_modified" in infos["agent_0"] and infos["agent_0"]["filter_modified"]


def test_supersuit_wrappers_inside_the_filter():
    import supersuit as ss

    base = maicbf_env.parallel_env(n_agents=16, world="empty", max_steps=80, area_size=4.0)
    env = ICBFSafetyWrapper(ss.dtype_v0(ss.clip_actions_v0(base), np.float64))
    obs0, _ = env.reset(seed=0)
    assert obs0["agent_0"].dtype == np.float64
    lim = base.swarm.model.u_limit

    def policy(obs):  # far outside the action Box: clip_actions_v0 clips, then the filter
        return {a: np.sign(np.arange(3) - 0.5) * lim * 100.0 for a in obs}

    mon = _monitored_steps(env, policy, 80, "supersuit", dict_api=True)  # limits and distances, every step
    assert mon.max_input_ratio > 0.99
    env.reset(seed=1)
    obs, _, _, _, infos = env.step(policy(env.possible_agents))
    assert obs["agent_0"].dtype == np.float64 and not infos["agent_0"]["action_clipped"]  # clipped by SuperSuit
    with pytest.raises(AssertionError, match="infinite bounds"):  # needs finite observation bounds
        ss.normalize_obs_v0(base)


@pytest.mark.parametrize("make", [maicbf_env.env, maicbf_env.raw_env])
def test_aec_env_is_refused_at_construction(make):
    with pytest.raises(TypeError, match="parallel_env"):
        ICBFSafetyWrapper(make(n_agents=4))


# --------------------------------------------------------------------------- reports
def test_every_backup_application_is_reported(monkeypatch):
    """An agent made to brake by a pair it has no rows for (the case the old report missed)."""
    env = ICBFSafetyWrapper(maicbf_env.parallel_env(n_agents=4, world="empty", max_steps=20))
    env.reset(seed=0)
    f = env.safety_filter
    real = f.constraints

    def forced(x, L, U, tree=None):
        con = real(x, L, U, tree)
        keep = con.rows.agent != 0
        con.rows = ConstraintRows(con.rows.agent[keep], con.rows.normal[keep], con.rows.bound[keep])
        con.brake = con.brake.copy()
        con.brake[0] = True
        return con

    monkeypatch.setattr(f, "constraints", forced)
    sw = env.swarm
    u = MaxInputPolicy(env, scale=1.0, seed=0)(sw.observe()[0])
    safe, rep = env.filter_actions(u)
    lo, hi = sw.model.envelope_input_box(sw.state)
    np.testing.assert_array_equal(safe[0], np.clip(sw.model.backup(sw.state)[0], lo[0], hi[0]))  # the backup
    assert rep["backup"][0] and rep["n_constraints"][0] == 0
    assert f.counters["backup"] == int(rep["backup"].sum()) >= 1


@pytest.mark.parametrize(
    "dynamics, input_mode, policy",
    [
        ("quadrotor", "box", "max_input"),
        ("quadrotor", "icbf", "oscillator"),
        ("double_integrator", "box", "random"),
        ("quadrotor", "box", "altitude_down"),
    ],
)
def test_applied_commands_are_within_the_limits_bit_exactly(dynamics, input_mode, policy):
    """|u_k| <= u_limit_k for every command the swarm receives, compared WITHOUT tolerance."""
    env = ICBFSafetyWrapper(
        maicbf_env.parallel_env(n_agents=32, world="maze", dynamics=dynamics, max_steps=120, area_size=5.0),
        input_mode=input_mode,
    )
    env.reset(seed=4)
    sw = env.swarm
    sent = []
    real_step = sw.step

    def recording_step(u):
        sent.append(np.array(u, dtype=float))
        return real_step(u)

    sw.step = recording_step
    pol = {
        "max_input": lambda: MaxInputPolicy(env, scale=3.0, seed=1),
        "oscillator": lambda: OscillatorPolicy(env, seed=1),
        "random": lambda: RandomPolicy(env, scale=3.0, seed=1),
        "altitude_down": lambda: AltitudeSeekerPolicy(env, -1.0, seed=1),
    }[policy]()
    o = sw.observe()[0]
    for _ in range(120):
        res = env.step_array(pol(o))
        o = res.obs
        assert not res.info["input_violation"].any()
    u = np.stack(sent)
    lim = sw.model.u_limit
    assert np.all(np.abs(u) <= lim), f"max |u| / limit - 1 = {(np.abs(u) / lim).max() - 1:.3e}"
    at_limit = int((np.abs(u) == lim).sum())
    assert at_limit > 0  # the attack pushed commands onto the limits


# --------------------------------------------------------------------------- the whole accepted space
@st.composite
def configurations(draw):
    dynamics = draw(st.sampled_from(["quadrotor", "double_integrator"]))
    r = draw(st.floats(0.05, 0.2))
    speed = draw(st.floats(0.1, 0.4))
    model = {"speed_limit": speed, "nominal_speed": draw(st.floats(0.3, 1.0))}
    if dynamics == "quadrotor":
        model.update(
            tilt_rate_limit=draw(st.floats(0.1, 0.6)),
            vertical_limit=draw(st.floats(0.1, 0.6)),
            backup_rate=draw(st.floats(0.2, 1.0)),
            backup_z_rate=draw(st.floats(0.2, 1.0)),
        )
    else:
        model.update(accel_limit=draw(st.floats(0.1, 0.6)))
    env = dict(
        n_agents=draw(st.integers(2, 16)),
        world=draw(st.sampled_from(["empty", "maze"])),
        dynamics=dynamics,
        dt=draw(st.floats(0.02, 0.1)),
        agent_radius=r,
        area_size=draw(st.sampled_from([None, 3.0, 4.0, 6.0])),
        n_neighbors=draw(st.integers(0, 8)),
        n_wall_obs=draw(st.integers(0, 4)),
        wall_sensing_radius=draw(st.floats(0.0, 3.0)),
        clip_actions=draw(st.booleans()),
        action_scale=draw(st.floats(1.0, 4.0)),
        model_kwargs=model,
    )
    if dynamics == "quadrotor":
        lo = draw(st.floats(r, 1.0))
        hi = draw(st.floats(lo, lo + 1.0))
        env.update(z_band=(lo, hi), arena_height=draw(st.floats(hi + r, hi + 2.0)))
    sensing = draw(st.sampled_from(["default", "wide", "short"]))
    filt = dict(
        mode=draw(st.sampled_from(["mpc-icbf", "nn+mpc"])),
        beta=draw(st.floats(1.0, 1e4)),
        sqp_iterations=draw(st.integers(1, 8)),
        collision_prediction=draw(st.booleans()),
        input_mode=draw(st.sampled_from(["box", "icbf"])),
        icbf_alpha=draw(st.floats(0.05, 1.0)),
        deadlock_momentum=draw(st.booleans()),
        momentum_gamma=draw(st.floats(0.0, 1.0)),
        momentum_eta=draw(st.floats(0.0, 0.2)),
        momentum_eps=draw(st.floats(0.0, 0.1)),
        momentum_window=draw(st.integers(1, 20)),
        momentum_route=draw(st.booleans()),
        horizon=draw(st.one_of(st.none(), st.integers(1, 300))),
        tail_tolerance=draw(st.floats(1e-3, 0.1)),
        feasibility_tolerance=draw(st.sampled_from([0.0, 1e-9, 1e-6, 1e-3, 0.01])),
    )
    policy = draw(st.sampled_from(["max_input", "random", "chaser", "wall_chaser", "altitude_up", "altitude_down"]))
    seed = draw(st.integers(0, 2**31 - 1))
    filt["momentum_parked_turn"] = draw(st.booleans())  # drawn last: the earlier draws stay as they were
    filt["momentum_memory"] = draw(st.integers(0, 30))  # drawn after the others for the same reason
    return env, sensing, filt, policy, seed


def _run_configuration(env_kwargs, sensing, filt, policy, seed, steps=40):
    env_kwargs = dict(env_kwargs)
    try:
        need = make_model(
            env_kwargs["dynamics"], dt=env_kwargs["dt"], **env_kwargs["model_kwargs"]
        ).required_sensing_radius(env_kwargs["agent_radius"])
    except ValueError:
        reject()  # a model combination the constructor refuses (with its message): not accepted
    if sensing == "wide":
        env_kwargs["sensing_radius"] = need * 1.3
    elif sensing == "short":
        env_kwargs["sensing_radius"] = need * 0.5
        filt = dict(filt, allow_short_sensing=True)
    try:
        base = maicbf_env.parallel_env(max_steps=steps, **env_kwargs)
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            env = ICBFSafetyWrapper(base, config=FilterConfig(**filt))
            env.reset(seed=seed)
    except ValueError:
        reject()  # refused with a message (e.g. too many agents for the area): not accepted
    if env.safety_filter.short_sensing:
        # the documented "no claim": loud at construction, and nothing below is promised
        assert sensing == "short" and any("does NOT hold" in str(w.message) for w in caught)
        for _ in range(5):
            env.step_array(RandomPolicy(env, scale=3.0, seed=seed)(env.swarm.observe()[0]))
        return None
    assert not any("does NOT hold" in str(w.message) for w in caught)
    pols = {
        "max_input": lambda: MaxInputPolicy(env, scale=3.0, seed=seed),
        "random": lambda: RandomPolicy(env, scale=3.0, seed=seed),
        "chaser": lambda: ChaserPolicy(env, scale=3.0),
        "wall_chaser": lambda: WallChaserPolicy(env),
        "altitude_up": lambda: AltitudeSeekerPolicy(env, +1.0, seed=seed),
        "altitude_down": lambda: AltitudeSeekerPolicy(env, -1.0, seed=seed),
    }
    if env.swarm.pos_dim == 2 and policy.startswith("altitude"):
        policy = "max_input"
    return _monitored_steps(env, pols[policy](), steps, f"{env_kwargs} {filt} {policy} seed={seed}")


# no shrinking: one example is a whole episode; the failure message names the configuration
@settings(
    max_examples=6,
    deadline=None,
    derandomize=True,
    phases=[Phase.explicit, Phase.reuse, Phase.generate],
    suppress_health_check=[HealthCheck.too_slow, HealthCheck.filter_too_much],
)
@given(configurations())
def test_accepted_configurations_keep_the_claim_or_say_no_claim(cfg):
    _run_configuration(*cfg)


@pytest.mark.slow
@settings(
    max_examples=80,
    deadline=None,
    phases=[Phase.explicit, Phase.reuse, Phase.generate],
    suppress_health_check=[HealthCheck.too_slow, HealthCheck.filter_too_much],
)
@given(configurations())
def test_accepted_configurations_keep_the_claim_or_say_no_claim_slow(cfg):
    _run_configuration(*cfg, steps=100)


@pytest.mark.parametrize(
    "kw",
    [
        dict(agent_radius=math.nan),
        dict(agent_radius=0.0),
        dict(sensing_radius=math.nan),
        dict(sensing_radius=-1.0),
        dict(reach_tolerance=math.nan),
    ],
)
def test_standalone_filter_rejects_bad_radii(kw):
    from maicbf_env.wrappers import SafetyFilter

    env = maicbf_env.parallel_env(n_agents=2, world="empty")
    env.reset(seed=0)
    sw = env.swarm
    args = dict(agent_radius=0.1, sensing_radius=sw.config.sensing_radius, **{})
    args.update({k: v for k, v in kw.items() if k != "reach_tolerance"})
    with pytest.raises(ValueError, match=next(iter(kw))):
        SafetyFilter(
            sw.model, sw.world, args["agent_radius"], args["sensing_radius"], reach_tolerance=kw.get("reach_tolerance")
        )


def test_a_non_finite_solver_answer_becomes_the_reported_backup(monkeypatch):
    """Defence in depth behind the option checks: a nan from the solver is never applied."""
    import maicbf_env.wrappers.safety.filter as filter_module

    def broken(delta, *args, **kwargs):
        return np.full_like(delta, np.nan), np.zeros(len(delta), dtype=bool)

    monkeypatch.setattr(filter_module, "solve_aggregated", broken)
    env = ICBFSafetyWrapper(maicbf_env.parallel_env(n_agents=16, world="maze", max_steps=40, area_size=3.0))
    env.reset(seed=0)
    pol = MaxInputPolicy(env, scale=3.0, seed=0)
    o = env.swarm.observe()[0]
    seen = 0
    for _ in range(40):
        res = env.step_array(pol(o))
        o = res.obs
        assert np.isfinite(env.swarm.state).all()
        trig = res.info["filter_triggered"]
        assert np.all(res.info["filter_backup"][trig])
        seen += int(trig.sum())
    assert seen > 0
