"""The claim under composition and abuse: one filter per env, every mode bounded in time on
any finite proposal, every backup reported, the env's Box rule before the filter, misconfigurations
refused when the wrapper is built, and a fast slice of the soak (``maicbf_env.soak``, run by ``benchmarks/soak.py``)."""

from __future__ import annotations

import pathlib
import time
import warnings

import numpy as np
import pytest

import maicbf_env
from maicbf_env.baselines.simple_policies import ChaserPolicy, MaxInputPolicy
from maicbf_env.wrappers import FilterConfig, ICBFSafetyWrapper, SafetyFilter

ROOT = pathlib.Path(__file__).resolve().parents[1]


# --------------------------------------------------------------------------- one filter per env
def test_second_wrapper_on_the_same_env_is_refused_naming_the_first():
    base = maicbf_env.parallel_env(n_agents=8, world="empty", max_steps=20)
    safe = ICBFSafetyWrapper(base)
    with pytest.raises(ValueError, match=r"already has a safety filter.*ICBFSafetyWrapper\(mode='mpc-icbf'\)"):
        ICBFSafetyWrapper(base, mode="off")
    with pytest.raises(ValueError, match="already has a safety filter"):
        ICBFSafetyWrapper(safe)  # wrapping the wrapper: the same base env
    # the first one still owns the slot and filters
    assert base.command_filter == safe._filter_commands
    safe.reset(seed=0)
    res = base.step_array(np.full((8, 3), 100.0))
    assert "filter_backup" in res.info and np.all(np.abs(base.swarm.state) < 1e3)


def test_detach_frees_the_slot():
    base = maicbf_env.parallel_env(n_agents=4, world="empty", max_steps=20)
    first = ICBFSafetyWrapper(base)
    first.detach()
    assert base.command_filter is None
    with pytest.raises(RuntimeError, match="detached"):
        first.reset(seed=0)
        first.step_array(np.zeros((4, 3)))
    second = ICBFSafetyWrapper(base, mode="nn+mpc")
    second.reset(seed=0)
    res = second.step_array(np.zeros((4, 3)))
    assert "filter_backup" in res.info


def test_rollout_frees_the_slot_of_the_filter_it_added():
    from maicbf_env.runner import rollout

    base = maicbf_env.parallel_env(n_agents=4, world="empty", max_steps=10)
    for mode in ("mpc-icbf", "nn+mpc"):  # a second rollout with a filter on the same env is not refused
        res = rollout(base, "nominal", safety=mode, steps=3)
        assert res.safety == mode
        assert base.command_filter is None


# --------------------------------------------------------------------------- the Box rule
def test_out_of_box_error_is_honoured_under_the_wrapper():
    base = maicbf_env.parallel_env(n_agents=4, world="empty", max_steps=20, out_of_box="error")
    env = ICBFSafetyWrapper(base)
    env.reset(seed=0)
    lim = env.swarm.model.u_limit * env.swarm.config.action_scale
    u = np.zeros((4, 3))
    u[2] = lim * 1.5
    state = env.swarm.state.copy()
    with pytest.raises(ValueError, match=r"agent_2 .* outside the action space .*out_of_box='error'"):
        env.step_array(u)
    np.testing.assert_array_equal(env.swarm.state, state)  # refused: nothing moved
    acts = {a: np.zeros(3, dtype=np.float32) for a in env.possible_agents}
    acts["agent_1"] = (lim * 2).astype(np.float32)
    with pytest.raises(ValueError, match="agent_1"):
        env.step(acts)


def test_out_of_box_clip_sets_action_clipped_and_clips_before_the_filter():
    env = ICBFSafetyWrapper(maicbf_env.parallel_env(n_agents=4, world="empty", max_steps=20))
    env.reset(seed=0)
    sw = env.swarm
    lo, hi = sw.action_bounds()
    seen = {}
    real = env.safety_filter.filter

    def spy(x, u, **kw):
        seen["u"] = u.copy()
        return real(x, u, **kw)

    env.safety_filter.filter = spy
    u = np.zeros((4, 3))
    u[1] = [1e300, -1e300, 5.0]
    u[3] = hi  # exactly at the Box edge: inside
    res = env.step_array(u)
    np.testing.assert_array_equal(res.info["action_clipped"], [False, True, False, False])
    np.testing.assert_array_equal(seen["u"][1], np.clip(u[1], lo, hi))
    assert np.all(seen["u"] >= lo) and np.all(seen["u"] <= hi)
    # the dict API reports it in infos
    acts = {a: np.zeros(3, dtype=np.float32) for a in env.possible_agents}
    acts["agent_0"] = np.array([1e30, 0, 0], dtype=np.float32)
    _, _, _, _, infos = env.step(acts)
    assert infos["agent_0"]["action_clipped"] and not infos["agent_1"]["action_clipped"]


# --------------------------------------------------------------------------- bounded in time
def _dense_chase(mode, magnitude, steps=30, n=32):
    env = ICBFSafetyWrapper(maicbf_env.parallel_env(n_agents=n, world="empty", max_steps=500, area_size=4.0), mode=mode)
    env.reset(seed=0)
    sw = env.swarm
    f = SafetyFilter(sw.model, sw.world, sw.config.agent_radius, sw.config.sensing_radius, FilterConfig(mode=mode))
    f.reset(sw.world, sw.n)
    pol = ChaserPolicy(env, scale=1.0)
    worst, triggered = 0.0, 0
    for _ in range(steps):
        u = np.sign(pol(sw.observe()[0])) * magnitude
        t0 = time.perf_counter()
        safe, rep = f.filter(sw.state, u)
        worst = max(worst, time.perf_counter() - t0)
        triggered += int(rep["triggered"].sum())
        assert np.all(np.abs(safe) <= sw.model.u_limit)
        res = sw.step(safe)
        assert not (res.info["collision_agent"].any() or res.info["collision_wall"].any())
    return worst, triggered


@pytest.mark.parametrize("magnitude", [1e6, 1.79e308])
def test_nn_mpc_is_bounded_on_huge_finite_proposals(magnitude):
    """The standalone filter (no Box rule in front): one step took seconds, 97 s in the issue."""
    worst, triggered = _dense_chase("nn+mpc", magnitude)
    assert triggered > 100
    assert worst < 0.5, f"worst nn+mpc step {worst:.3f} s on proposals of {magnitude:g}"


def test_exact_qp_time_budget_hands_the_rest_to_daqp(monkeypatch):
    import maicbf_env.wrappers.safety.solvers as solvers

    monkeypatch.setattr(solvers, "EXACT_QP_TIME_BUDGET", 0.0)  # every agent to DAQP at once
    worst, triggered = _dense_chase("nn+mpc", 3.0, steps=20)
    assert triggered > 0 and worst < 0.5


# --------------------------------------------------------------------------- every backup reported
def _trust_scale_zero_distance(sw, f):
    """A rest distance at which a pair sits at trust scale 0 without being braked."""
    p = sw.model.pos_idx
    for d in np.linspace(0.2, 0.3, 1001):
        x = np.zeros((2, sw.model.state_dim))
        x[:, p[0]] = [2.0, 2.0 + d]
        x[:, p[1]] = 2.0
        if len(p) == 3:
            x[:, p[2]] = 1.0
        lo, hi = sw.model.envelope_input_box(x)
        ub = np.clip(sw.model.backup(x), lo, hi)
        con = f.constraints(x, lo - ub, hi - ub)
        if (con.scale == 0).all() and not con.brake.any():
            return x, d
    raise AssertionError("no trust-scale-0 distance found")


@pytest.mark.parametrize("dynamics", ["quadrotor", "double_integrator"])
def test_backups_at_trust_scale_zero_are_reported(dynamics):
    env = ICBFSafetyWrapper(maicbf_env.parallel_env(n_agents=2, world="empty", dynamics=dynamics, max_steps=30))
    env.reset(seed=0)
    sw, f = env.swarm, env.safety_filter
    x, d = _trust_scale_zero_distance(sw, f)
    p = sw.model.pos_idx
    env.reset(seed=0, options={"starts": x[:, p], "goals": x[:, p][::-1].copy()})
    before = f.counters["backup"]
    pol = MaxInputPolicy(env, scale=1.0, seed=0)
    res = env.step_array(pol(sw.observe()[0]))
    lo, hi = sw.model.envelope_input_box(x)
    ub = np.clip(sw.model.backup(x), lo, hi)
    applied = (sw.state - x @ sw.model.A.T) @ np.linalg.pinv(sw.model.B).T
    np.testing.assert_allclose(applied, ub, atol=1e-12)  # exactly the backup
    assert res.info["filter_backup"].all(), f"distance {d}: backup applied but not reported"
    assert f.counters["backup"] - before == 2
    assert env.filter_counters["backup"] >= 2


# --------------------------------------------------------------------------- refused when built
def test_paper_momentum_without_its_hook_is_refused_when_built():
    base = maicbf_env.parallel_env(n_agents=4, world="empty", max_steps=20)
    with pytest.raises(ValueError, match=r"momentum='paper' needs its gradient hook.*momentum_gradient=fn"):
        ICBFSafetyWrapper(base, momentum="paper")
    assert base.command_filter is None  # nothing installed
    # not needed where the momentum does not run
    ICBFSafetyWrapper(maicbf_env.parallel_env(n_agents=4), momentum="paper", deadlock_momentum=False)
    ICBFSafetyWrapper(maicbf_env.parallel_env(n_agents=4), momentum="paper", mode="off")
    with pytest.raises(TypeError, match="momentum_gradient must be a callable"):
        ICBFSafetyWrapper(maicbf_env.parallel_env(n_agents=4), momentum="paper", momentum_gradient=3)
    env = ICBFSafetyWrapper(base, momentum="paper", momentum_gradient=lambda: np.zeros((4, 3)))
    with pytest.raises(ValueError, match="set_momentum_gradient"):
        env.set_momentum_gradient(None)
    env.reset(seed=0)
    env.step_array(np.zeros((4, 3)))


def test_short_sensing_is_refused_when_built_and_reported_when_allowed():
    base = maicbf_env.parallel_env(n_agents=2, world="empty", sensing_radius=1.0, max_steps=20)
    need = base.swarm.model.required_sensing_radius(base.swarm.config.agent_radius)
    with pytest.raises(ValueError, match=r"sensing_radius 1.000 m is below .*allow_short_sensing=True"):
        ICBFSafetyWrapper(base)
    assert base.command_filter is None
    with pytest.warns(UserWarning, match="does NOT hold"):
        env = ICBFSafetyWrapper(base, allow_short_sensing=True)
    # far apart (beyond the radius the claim needs): no assumption is broken yet
    env.reset(
        seed=0,
        options={"starts": [[1.0, 1.0], [1.0 + need + 0.5, 1.0]], "goals": [[1.0, 2.0], [1.0 + need + 0.5, 2.0]]},
    )
    res = env.step_array(np.zeros((2, 3)))
    assert not res.info["filter_assumption_violated"].any()
    # within the needed radius but beyond the sensed one: reported from this step
    env.reset(seed=0, options={"starts": [[1.0, 1.0], [2.5, 1.0]], "goals": [[1.0, 2.0], [2.5, 2.0]]})
    res = env.step_array(np.zeros((2, 3)))
    assert res.info["filter_assumption_violated"].all()
    assert env.filter_counters["assumption_violated"] >= 2


def test_double_integrator_start_shape_message():
    env = maicbf_env.parallel_env(n_agents=4, dynamics="double_integrator")
    with pytest.raises(ValueError) as err:
        env.reset(seed=0, options={"starts": np.zeros((4, 3)), "goals": np.ones((4, 3))})
    assert "shape (4, 2), got (4, 3)" in str(err.value) and "or (4, 2)" not in str(err.value)
    env = maicbf_env.parallel_env(n_agents=4)
    with pytest.raises(ValueError, match=r"shape \(4, 3\) or \(4, 2\)"):
        env.reset(seed=0, options={"starts": np.zeros((4, 5)), "goals": np.ones((4, 5))})


# --------------------------------------------------------------------------- a slice of the soak
def _soak():
    from maicbf_env import soak

    return soak


def test_soak_slice(tmp_path):
    soak = _soak()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        summary = soak.run(soak.families(scale="slice"), journal=tmp_path / "journal.jsonl", budget_s=None)
    assert summary["agent_steps"] == 16 * 40 + 16 * 40 + 16 * 30 + 8 * 30 + 4 * 8 * 30 and summary["families_run"] == 5
    assert summary["violations"] == 0 and summary["unreported_backups"] == 0, summary
    assert summary["min_pair_distance"] >= 0.2 and summary["min_wall_distance"] >= 0.1
    # resumes from the journal: nothing is run twice
    again = soak.run(soak.families(scale="slice"), journal=tmp_path / "journal.jsonl", budget_s=None)
    assert again["agent_steps"] == summary["agent_steps"]


def test_soak_checker_catches_an_unfiltered_collision_and_an_unreported_backup():
    soak = _soak()
    base = maicbf_env.parallel_env(n_agents=2, world="empty", max_steps=400)
    base.reset(seed=0, options={"starts": [[1.0, 1.0], [1.6, 1.0]], "goals": [[1.6, 1.0], [1.0, 1.0]]})
    chk = soak.Checker(base.swarm, substeps=3)
    lim = base.swarm.model.u_limit
    for _ in range(200):
        x0 = base.swarm.state.copy()
        u = np.array([[lim[0], 0, 0], [-lim[0], 0, 0]])
        res = base.swarm.step(u)
        chk.check(x0, u, res.info)
    assert chk.violations > 0
    # a step that applies the backup with filter_backup False is counted
    base.reset(seed=1)
    chk = soak.Checker(base.swarm, substeps=3)
    x0 = base.swarm.state.copy()
    ub = np.clip(base.swarm.model.backup(x0), *base.swarm.model.envelope_input_box(x0))
    res = base.swarm.step(ub)
    before = chk.unreported_backups
    chk.check(x0, ub + 0.1, {**res.info, "filter_backup": np.zeros(2, dtype=bool)})
    assert chk.unreported_backups == before + 2
