"""The compiled kernels (wrappers/safety/kernels.py) give the numpy path's answers, and the switch.

Scenes: both worlds, a few hundred agents driven towards their goals by the greedy policy through
the wrapper (so the filter is active: pairs, walls, triggers, exact-QP fallbacks), and a dense
crowded arena (close encounters, braking).  At every step both filters start from the same
internal state and must return the same commands, the same report and the same rows, to 1e-12.
"""

from __future__ import annotations

import numpy as np
import pytest

import maicbf_env
from maicbf_env.baselines.simple_policies import GoalGreedyPolicy
from maicbf_env.wrappers import FilterConfig, ICBFSafetyWrapper, SafetyFilter
from maicbf_env.wrappers.safety import kernels

pytestmark = pytest.mark.skipif(not kernels.available(), reason="numba is not installed")

TOL = 1e-12


def _filters(sw, **cfg):
    c = sw.config
    return [
        SafetyFilter(
            sw.model,
            sw.world,
            c.agent_radius,
            c.sensing_radius,
            FilterConfig(kernels=k, **cfg),
            reach_tolerance=c.reach_tolerance,
        )
        for k in ("numpy", "numba")
    ]


def _compare_run(env_kwargs, steps, seed=0, **cfg):
    env = ICBFSafetyWrapper(maicbf_env.parallel_env(max_steps=10**6, **env_kwargs))
    obs_d, _ = env.reset(seed=seed)
    obs = np.stack([obs_d[a] for a in env.unwrapped.possible_agents])
    pol = GoalGreedyPolicy(env)
    sw = env.swarm
    fn, fk = _filters(sw, **cfg)
    assert not fn.use_kernels and fk.use_kernels
    seen = {"triggered": 0, "backup": 0, "exact_qp": 0, "rows": 0}
    for _ in range(steps):
        u = np.asarray(pol(obs), dtype=float)
        internal = env.safety_filter.agent_state()
        outs = []
        for f in (fn, fk):
            f.reset(None, sw.n)
            f.set_agent_state(internal)
            con = f.constraints(sw.state, *_box(f, sw.state))
            outs.append((*f.filter(sw.state, u, goals=sw.goals), con))
        (ua, ra, ca), (ub, rb, cb) = outs
        np.testing.assert_allclose(ub, ua, rtol=0, atol=TOL)
        for key in ra:
            if ra[key].dtype.kind in "bi":
                np.testing.assert_array_equal(rb[key], ra[key], err_msg=key)
            else:
                np.testing.assert_allclose(rb[key], ra[key], rtol=0, atol=TOL, err_msg=key)
        np.testing.assert_array_equal(cb.rows.agent, ca.rows.agent)
        np.testing.assert_allclose(cb.rows.normal, ca.rows.normal, rtol=0, atol=TOL)
        np.testing.assert_allclose(cb.rows.bound, ca.rows.bound, rtol=0, atol=TOL)
        for name in ("scale", "brake", "unsafe_now"):
            np.testing.assert_array_equal(getattr(cb, name), getattr(ca, name), err_msg=name)
        np.testing.assert_allclose(cb.min_barrier, ca.min_barrier, rtol=0, atol=TOL)
        for key in ("triggered", "backup", "exact_qp"):
            seen[key] += int(ra[key].sum())
        seen["rows"] += len(ca.rows.agent)
        obs = env.step_array(u).obs
    env.close()
    return seen


def _box(f, x):
    lo, hi = f.model.envelope_input_box(x)
    ub = np.clip(f.model.backup(x), lo, hi)
    return lo - ub, hi - ub


@pytest.mark.parametrize("world,n", [("maze", 300), ("empty", 256)])
def test_kernels_match_numpy(world, n):
    seen = _compare_run(dict(n_agents=n, world=world), steps=25)
    # the scenes exercise what they are meant to: rows, triggered agents
    assert seen["rows"] > 0 and seen["triggered"] > 0, seen


@pytest.mark.parametrize("world", ["maze", "empty"])
def test_kernels_match_numpy_close_encounters(world):
    """Synthetic close encounters: half the agents moved to 0.15-0.45 m of another one (some
    closer than 2r: flagged unsafe), random velocities, random proposals; several seeds."""
    env = ICBFSafetyWrapper(maicbf_env.parallel_env(n_agents=400, world=world, max_steps=10**6))
    env.reset(seed=0)
    sw = env.swarm
    fn, fk = _filters(sw)
    vi, pi = sw.model.vel_idx, sw.model.pos_idx
    seen = {"backup": 0, "unsafe": 0, "triggered": 0}
    for seed in range(4):
        rng = np.random.default_rng(seed)
        x = sw.state.copy()
        movers = rng.permutation(sw.n)[: sw.n // 2]
        anchors = (movers + 1) % sw.n
        direction = rng.normal(size=(len(movers), len(pi)))
        direction[:, 2:] = 0.0  # side by side, at the anchor's height
        direction /= np.linalg.norm(direction, axis=1, keepdims=True)
        x[np.ix_(movers, pi)] = x[np.ix_(anchors, pi)] + rng.uniform(0.15, 0.45, (len(movers), 1)) * direction
        x[:, vi] = rng.uniform(-0.15, 0.15, (sw.n, len(vi)))
        u = rng.uniform(-1, 1, (sw.n, sw.model.input_dim)) * sw.model.u_limit
        outs = []
        for f in (fn, fk):
            f.reset(None, sw.n)
            outs.append(f.filter(x, u, goals=sw.goals))
        (ua, ra), (ub, rb) = outs
        np.testing.assert_allclose(ub, ua, rtol=0, atol=TOL)
        for key in ra:
            if ra[key].dtype.kind in "bi":
                np.testing.assert_array_equal(rb[key], ra[key], err_msg=key)
            else:
                np.testing.assert_allclose(rb[key], ra[key], rtol=0, atol=TOL, err_msg=key)
        seen["backup"] += int(ra["backup"].sum())
        seen["unsafe"] += int(ra["assumption_violated"].sum())
        seen["triggered"] += int(ra["triggered"].sum())
    env.close()
    assert all(v > 0 for v in seen.values()), seen


def test_kernels_match_numpy_double_integrator():
    """2-D agents (no floor or ceiling rows), maze."""
    seen = _compare_run(dict(n_agents=200, world="maze", dynamics="double_integrator"), steps=15)
    assert seen["rows"] > 0 and seen["triggered"] > 0, seen


def test_kernels_match_numpy_without_collision_prediction():
    seen = _compare_run(dict(n_agents=128, world="maze"), steps=8, collision_prediction=False)
    assert seen["rows"] > 0, seen


def test_projection_kernel_matches_closed_form():
    """The per-agent projection inside the SQP kernel = project_halfspace_box (also infeasible)."""
    from maicbf_env.wrappers.safety.solvers import project_halfspace_box

    rng = np.random.default_rng(3)
    T, m = 400, 3
    d = rng.normal(size=(T, m))
    a = rng.normal(size=(T, m))
    a[::7, 1] = 0.0  # zero components: infinite kinks
    lo = -rng.random((T, m))
    hi = rng.random((T, m))
    b = rng.normal(size=T)
    x_ref, ok_ref = project_halfspace_box(d, a, b, lo, hi)
    # one SQP iteration on a single row per agent is that projection (log-sum-exp of one row = the row)
    starts = np.arange(T + 1, dtype=np.int64)
    x0 = np.clip(d, lo, hi)  # any start: the linearisation of one linear row is the row (to rounding)
    x, gfin = kernels.sqp_aggregated(a, b, starts, d, lo, hi, x0, 50.0, 1)
    np.testing.assert_allclose(x, x_ref, rtol=0, atol=1e-12)
    assert not ok_ref.all() and ok_ref.any()


def test_kernel_choice(monkeypatch):
    with pytest.raises(ValueError, match="kernels"):
        FilterConfig(kernels="fortran")
    monkeypatch.setenv("MAICBF_KERNELS", "numpy")
    assert kernels.resolve("auto") is False
    assert kernels.resolve("numba") is True
    monkeypatch.setenv("MAICBF_KERNELS", "")
    assert kernels.resolve("auto") is True
    assert kernels.resolve("numpy") is False


def test_compiled_margins_match_plan_margins():
    """The compiled path's agent-major margins = BackupPlan.margins (positions, both scales, and
    the per-scale margins of PlanMargins.at), on a swarm state with random deviation boxes."""
    from maicbf_env.wrappers.safety.plan import TRUST_SCALES
    from maicbf_env.wrappers.safety.numba_backend import agent_major_margins

    env = ICBFSafetyWrapper(maicbf_env.parallel_env(n_agents=300, world="maze", max_steps=10**6))
    env.reset(seed=2)
    sw = env.swarm
    _, fk = _filters(sw)
    rng = np.random.default_rng(0)
    x = sw.state.copy()
    x[:, sw.model.vel_idx] = rng.uniform(-0.2, 0.2, (sw.n, len(sw.model.vel_idx)))
    du = rng.uniform(0, 1, (sw.n, sw.model.input_dim)) * sw.model.u_limit
    ref = fk.plan.margins(x, du)
    mg = agent_major_margins(fk.backend.plan_maps, x, du)
    S = len(fk.plan.samples)
    pos = mg.pos.reshape(sw.n, -1, S).transpose(1, 2, 0)  # (d, S, N) like ref.positions
    np.testing.assert_allclose(pos, np.stack(ref.positions), rtol=0, atol=TOL)
    np.testing.assert_allclose(mg.full.T, ref.full_scale, rtol=0, atol=TOL)
    np.testing.assert_allclose(mg.zero.T, ref.zero_scale, rtol=0, atol=TOL)
    agents, samples = np.repeat(np.arange(sw.n), S), np.tile(np.arange(S), sw.n)
    sc = TRUST_SCALES[:, None]
    k = agents * S + samples
    at = np.minimum(
        mg.mz.ravel()[k] + mg.md.ravel()[k] * sc,
        np.minimum(mg.gap_all[samples], mg.gs.ravel()[k] + mg.gd.ravel()[k] * sc),
    )
    np.testing.assert_allclose(at, ref.at(agents, samples), rtol=0, atol=TOL)
    # the per-agent reductions the row builders read (the numpy path's expressions)
    np.testing.assert_array_equal(mg.widest, mg.full.max(axis=1))  # exactly, from the same margins
    np.testing.assert_allclose(mg.widest, ref.full_scale.max(axis=0), rtol=0, atol=TOL)
    du_norm = np.linalg.norm(du, axis=1)
    neg_reach = -(fk.plan.deviation_gain_norm[:, None] * du_norm[None, :])
    np.testing.assert_allclose(mg.neg_reach, neg_reach.T, rtol=0, atol=TOL)
    np.testing.assert_allclose(mg.row_slack, (ref.full_scale - neg_reach).max(axis=0), rtol=0, atol=TOL)
    assert mg.reach is not None
    np.testing.assert_allclose(mg.reach, sw.model.displacement_bound(x, du), rtol=0, atol=TOL)


def test_agent_major_gather_matches_stable_sort():
    from maicbf_env.wrappers.safety.rows import ConstraintRows
    from maicbf_env.wrappers.safety.solvers import _AgentMajorRows

    rng = np.random.default_rng(5)
    N, R = 50, 400
    rows = ConstraintRows(rng.integers(0, N, R), rng.normal(size=(R, 3)), -rng.random(R))
    agents = np.sort(rng.choice(N, 20, replace=False))
    ref = _AgentMajorRows(rows, agents, N)
    normal, bound, starts = kernels.agent_major_rows(rows, agents, N)
    np.testing.assert_array_equal(normal, ref.normal)
    np.testing.assert_array_equal(bound, ref.bound)
    np.testing.assert_array_equal(starts, ref.starts)


@pytest.mark.parametrize("n, side, radius, dim", [(1024, 40.0, 1.86, 3), (500, 3.0, 1.0, 3), (400, 10.0, 0.5, 2)])
def test_grid_pairs_match_the_tree(n, side, radius, dim):
    """The compiled path's grid pair search = cKDTree.query_pairs, sorted (sparse, crowded, 2-D;
    with pairs at exactly the radius and on cell edges)."""
    from scipy.spatial import cKDTree

    from maicbf_env.wrappers.safety.numpy_backend import sorted_pairs

    rng = np.random.default_rng(n)
    p = rng.uniform(0, side, (n, dim))
    p[:10] = np.round(p[:10])
    p[10:20] = p[:10]
    p[10:20, 0] += radius
    i, j = kernels.grid_pairs(p, radius)
    ri, rj = sorted_pairs(cKDTree(p), radius)
    assert len(ri) > 0
    np.testing.assert_array_equal(i, ri)
    np.testing.assert_array_equal(j, rj)
    assert kernels.grid_pairs(np.full((3, dim), np.nan), radius) is None  # the caller falls back to the tree


@pytest.mark.parametrize("n, side, dim", [(1024, 40.0, 3), (300, 2.0, 3), (200, 10.0, 2), (2, 5.0, 3)])
def test_nearest_other_matches_the_tree(n, side, dim):
    """The momentum's compiled nearest-agent search = cKDTree.query(k=2)'s second column, bit for
    bit (sparse, crowded, 2-D, two agents; with coincident agents and agents far outside the
    crowd), and ties between different positions are flagged for the tree."""
    from scipy.spatial import cKDTree

    rng = np.random.default_rng(n)
    p = rng.uniform(0, side, (n, dim))
    if n > 20:
        p[1] = p[0]  # coincident: flagged, the tree answers
        p[-1, :2] = 50.0 * side  # a lone agent far from the rest (its search widens ring by ring)
    q = np.sort(rng.choice(n, max(1, n // 3), replace=False))
    if n > 20:
        q = np.union1d(q, [0, 1])
    dd, jj = cKDTree(p).query(p[q], k=2)
    d, j, ok = kernels.nearest_other(p, q)
    coincident = np.isin(q, [0, 1]) if n > 20 else np.zeros(len(q), bool)
    np.testing.assert_array_equal(ok, ~coincident)  # coincident agents: the tree's order is its own
    np.testing.assert_array_equal(d[ok], dd[ok, 1])
    np.testing.assert_array_equal(j[ok], jj[ok, 1])
    # a lattice: equal distances to agents at different positions -> not ok (the tree decides)
    lat = np.stack(np.meshgrid(np.arange(6.0), np.arange(6.0), [1.0]), -1).reshape(-1, 3)[:, :dim]
    assert not kernels.nearest_other(lat, np.arange(len(lat)))[2].any()
    assert kernels.nearest_other(np.full((3, dim), np.nan), np.arange(3)) is None


@pytest.mark.parametrize("world", ["maze", "empty"])
def test_momentum_update_kernel_matches_tree(world):
    """DeadlockMomentum.update with no tree (the compiled nearest-agent search) gives exactly the
    momentum of the tree path, stuck agents, agent and wall blockers included."""
    from scipy.spatial import cKDTree

    env = maicbf_env.parallel_env(n_agents=400, world=world)
    env.reset(seed=3)
    sw = env.unwrapped.swarm
    f = _filters(sw)[1]
    rng = np.random.default_rng(1)
    x = sw.state.copy()
    x[:, sw.model.vel_idx] = 0.0  # everyone slow
    pos = x[:, sw.model.pos_idx]
    pos[50:100] = pos[:50] + rng.uniform(-0.2, 0.2, (50, pos.shape[1]))  # close pairs: agent blockers
    x[:, sw.model.pos_idx] = pos
    modified = rng.random(sw.n) < 0.7
    w0 = rng.normal(0, 0.01, (sw.n, pos.shape[1]))
    outs = []
    for tree in (None, cKDTree(pos)):
        m = f.momentum
        m.reset(sw.n)
        m.stuck_steps[:] = m.window
        m.w[:] = w0
        active = m.update(x, modified, sw.goals, f.world, tree)
        outs.append((active, m.w.copy()))
    assert outs[0][0].sum() > 100
    np.testing.assert_array_equal(outs[0][0], outs[1][0])
    np.testing.assert_array_equal(outs[0][1], outs[1][1])


@pytest.mark.parametrize("dim", [3, 2])
def test_grid_pairs_prune_is_the_pair_kernels_first_test(dim):
    """grid_pairs(..., reach_w, r2mc) = the unpruned pairs that pass the pair kernel's first test,
    dist <= (reach_w_i + reach_w_j + r2mc)(1 + 1e-9) + 1e-12, in the same order."""
    rng = np.random.default_rng(dim)
    n, radius, r2mc = 800, 2.0, 0.25
    p = rng.uniform(0, 25, (n, dim))
    reach_w = rng.uniform(0, 0.6, n)
    i, j = kernels.grid_pairs(p, radius)
    d0 = np.sqrt(((p[i] - p[j]) ** 2).sum(axis=1))
    keep = d0 <= (reach_w[i] + reach_w[j] + r2mc) * (1.0 + 1e-9) + 1e-12
    assert 0 < keep.sum() < len(i)
    pi, pj = kernels.grid_pairs(p, radius, reach_w, r2mc)
    np.testing.assert_array_equal(pi, i[keep])
    np.testing.assert_array_equal(pj, j[keep])
