"""The safety filter's numerical building blocks, checked against real QP solvers.

* ``project_halfspace_box`` (the closed form behind "mpc-icbf") against quadprog and DAQP;
* the log-sum-exp aggregate's bounds (why ``softmin >= 0`` implies every per-row constraint);
* ``solve_qp_exact`` with ProxQP (no backup solver) and DAQP against quadprog;
* on real filter states: "mpc-icbf" and "nn+mpc" agree on who brakes, and both outputs satisfy
  every constraint row the filter itself builds, within the input limits.
"""

from __future__ import annotations

import warnings

import numpy as np
import pytest
import qpsolvers

import maicbf_env
from maicbf_env.baselines.simple_policies import GoalGreedyPolicy
from maicbf_env.wrappers import FilterConfig, ICBFSafetyWrapper, SafetyFilter, project_halfspace_box
from maicbf_env.wrappers.safety_filter import solve_qp_exact


# --------------------------------------------------------------------------- helpers
def _qp(d, A, b, lo, hi, solver):
    """min ||x - d||^2 s.t. A x >= b, lo <= x <= hi through qpsolvers (None when infeasible)."""
    m = len(d)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        return qpsolvers.solve_qp(
            np.eye(m), -np.asarray(d, float), G=-np.atleast_2d(A), h=-np.atleast_1d(b), lb=lo, ub=hi, solver=solver
        )


def _box_max(a, lo, hi):
    """max over the box of a . x (row-wise)."""
    return np.sum(np.maximum(a * lo, a * hi), axis=-1)


def _halfspace_instances(n, m, seed):
    """Random single-half-space instances of five kinds (n of each kind):

    0 generic, 1 the box alone satisfies the constraint (b below a . clip(d)), 2 a has zero
    components (one, or all of them), 3 infeasible (b above the box maximum), 4 degenerate boxes
    (some lo == hi, as the filter's zero trust region gives) with 0 in the box like the filter's.
    """
    rng = np.random.default_rng(seed)
    d = rng.normal(0, 2.0, (5 * n, m))
    lo = -rng.uniform(0.05, 2.0, (5 * n, m))
    hi = rng.uniform(0.05, 2.0, (5 * n, m))
    shift = rng.normal(0, 0.5, (5 * n, m))
    lo[: 4 * n] += shift[: 4 * n]
    hi[: 4 * n] += shift[: 4 * n]
    a = rng.normal(0, 1.0, (5 * n, m))
    kind = np.repeat(np.arange(5), n)
    # kind 2: zero components (all of a zero in a tenth of them)
    k2 = np.nonzero(kind == 2)[0]
    zero = rng.random((len(k2), m)) < 0.5
    zero[np.arange(len(k2)), rng.integers(0, m, len(k2))] = True
    zero[: len(k2) // 10] = True
    a[k2] = np.where(zero, 0.0, a[k2])
    # kind 4: degenerate boxes
    k4 = np.nonzero(kind == 4)[0]
    flat = rng.random((len(k4), m)) < 0.4
    lo[k4] = np.where(flat, 0.0, lo[k4])
    hi[k4] = np.where(flat, 0.0, hi[k4])
    bmax = _box_max(a, lo, hi)
    bmin = -_box_max(-a, lo, hi)
    # generic: b anywhere between the box minimum and a bit above the maximum
    b = bmin + rng.uniform(-0.2, 1.1, 5 * n) * (bmax - bmin) + rng.normal(0, 0.05, 5 * n)
    x0 = np.clip(d, lo, hi)
    ax0 = np.einsum("ij,ij->i", a, x0)
    k1 = kind == 1
    b[k1] = ax0[k1] - rng.uniform(0.0, 1.0, k1.sum())
    k3 = kind == 3
    b[k3] = bmax[k3] + rng.uniform(1e-6, 1.0, k3.sum())
    # zero rows: 0 >= b decides feasibility
    azero = np.all(a == 0.0, axis=1)
    b[azero & (kind == 2)] = rng.choice([-0.3, 0.0, 0.3], (azero & (kind == 2)).sum())
    return d, a, b, lo, hi, kind


# --------------------------------------------------------------------------- closed form
@pytest.mark.parametrize("m", [2, 3])
@pytest.mark.parametrize("solver", ["quadprog", "daqp"])
def test_project_halfspace_box_matches_qp_solver(m, solver):
    n_per_kind = 600  # 3000 instances per (m, solver): 12000 in all, >= 5000 per solver
    d, a, b, lo, hi, kind = _halfspace_instances(n_per_kind, m, seed=100 * m + len(solver))
    x, feasible = project_halfspace_box(d, a, b, lo, hi)
    assert x.shape == d.shape and feasible.shape == b.shape and feasible.dtype == bool
    bmax = _box_max(a, lo, hi)
    gap = bmax - b
    decided = np.abs(gap) > 1e-12  # ties (b == box maximum to rounding) are either answer
    # feasible flag false exactly when max over the box of a.x < b
    np.testing.assert_array_equal(feasible[decided], (bmax >= b)[decided])
    assert (~feasible[kind == 3]).all()
    assert feasible[kind == 1].all()
    # every answer lies in the box
    assert np.all(x >= lo - 1e-15) and np.all(x <= hi + 1e-15)
    # infeasible: the answer maximises a.x over the box
    inf = ~feasible
    np.testing.assert_allclose(np.einsum("ij,ij->i", a[inf], x[inf]), bmax[inf], atol=1e-12)
    # box alone satisfies the constraint: the answer is clip(d)
    np.testing.assert_array_equal(x[kind == 1], np.clip(d, lo, hi)[kind == 1])
    errs, n_feasible = [], 0
    for i in np.nonzero(feasible & decided)[0]:
        ref = _qp(d[i], a[i][None], b[i : i + 1], lo[i], hi[i], solver)
        assert ref is not None, f"{solver} found instance {i} infeasible; closed form says feasible"
        errs.append(np.abs(ref - x[i]).max())
        n_feasible += 1
        # and the closed form is feasible itself
        assert a[i] @ x[i] >= b[i] - 1e-12 * max(1.0, abs(b[i]))
    for i in np.nonzero(~feasible & decided)[0][:200]:
        assert _qp(d[i], a[i][None], b[i : i + 1], lo[i], hi[i], solver) is None
    errs = np.array(errs)
    print(f"\nm={m} {solver}: {len(d)} instances, {n_feasible} feasible, max |x - x_qp| = {errs.max():.2e}")
    assert n_feasible > 2000
    assert errs.max() < 1e-8


def test_project_halfspace_box_kinks_and_edge_cases():
    lo, hi = np.array([[-1.0, -1.0]]), np.array([[1.0, 1.0]])
    # d inside, constraint inactive -> d
    x, ok = project_halfspace_box(np.array([[0.2, 0.3]]), np.array([[1.0, 0.0]]), np.array([0.0]), lo, hi)
    np.testing.assert_allclose(x, [[0.2, 0.3]])
    assert ok.all()
    # zero normal with b > 0: infeasible, answer in the box
    x, ok = project_halfspace_box(np.array([[5.0, -5.0]]), np.zeros((1, 2)), np.array([0.1]), lo, hi)
    assert not ok[0] and np.all(np.abs(x) <= 1.0)
    # zero normal with b == 0: feasible, answer clip(d)
    x, ok = project_halfspace_box(np.array([[5.0, -5.0]]), np.zeros((1, 2)), np.array([0.0]), lo, hi)
    assert ok[0]
    np.testing.assert_allclose(x, [[1.0, -1.0]])
    # exactly on the box maximum: feasible, at the corner
    x, ok = project_halfspace_box(np.array([[0.0, 0.0]]), np.array([[1.0, 1.0]]), np.array([2.0]), lo, hi)
    assert ok[0]
    np.testing.assert_allclose(x, [[1.0, 1.0]], atol=1e-12)


# --------------------------------------------------------------------------- log-sum-exp aggregate
def _softmin(g, beta):
    gmin = g.min(axis=-1, keepdims=True)
    return (gmin - np.log(np.exp(-beta * (g - gmin)).sum(axis=-1, keepdims=True)) / beta)[..., 0]


@pytest.mark.parametrize("beta", [1.0, 10.0, 50.0, 500.0])
def test_log_sum_exp_aggregate_bounds(beta):
    rng = np.random.default_rng(int(beta))
    for K in (1, 2, 5, 30, 200):
        for m in (2, 3):
            A = rng.normal(0, 1, (400, K, m))
            b = rng.normal(0, 1, (400, K))
            x = rng.normal(0, 1, (400, m))
            g = np.einsum("nkj,nj->nk", A, x) - b
            s = _softmin(g, beta)
            # the naive formula agrees where it does not underflow
            ok = np.abs(beta * g).max(axis=1) < 600.0  # exp neither overflows nor goes subnormal
            with np.errstate(over="ignore", divide="ignore"):
                naive = -np.log(np.exp(-beta * g).sum(axis=1)) / beta
            np.testing.assert_allclose(s[ok], naive[ok], rtol=1e-9, atol=1e-9)
            gmin = g.min(axis=1)
            assert np.all(s <= gmin + 1e-12)
            assert np.all(s >= gmin - np.log(K) / beta - 1e-12)
            # hence softmin >= 0 implies every row g_k >= 0
            assert np.all(gmin[s >= 0] >= 0)


def test_log_sum_exp_gradient_is_convex_combination():
    """The gradient the filter linearises with is the softmax-weighted mean of the rows."""
    rng = np.random.default_rng(7)
    beta = 50.0
    A = rng.normal(0, 1, (12, 3))
    b = rng.normal(0, 0.1, 12)
    x = rng.normal(0, 0.1, 3)
    g = A @ x - b
    w = np.exp(-beta * (g - g.min()))
    w /= w.sum()
    grad = w @ A
    eps = 1e-6
    num = np.array(
        [(_softmin(A @ (x + eps * e) - b, beta) - _softmin(A @ (x - eps * e) - b, beta)) / (2 * eps) for e in np.eye(3)]
    )
    np.testing.assert_allclose(grad, num, atol=1e-6)
    assert np.all(w >= 0) and abs(w.sum() - 1) < 1e-12


# --------------------------------------------------------------------------- exact QP solvers
def _multi_row_instances(n, seed):
    """Filter-like QPs: m in {2, 3}, 1-25 rows, most feasible by construction (a point x0 in the
    box satisfies every row), some with delta = 0 feasible (b <= 0, 0 in the box), some infeasible."""
    rng = np.random.default_rng(seed)
    out = []
    for k in range(n):
        m = int(rng.choice([2, 3]))
        K = int(rng.integers(1, 26))
        lo = -rng.uniform(0.01, 1.0, m)
        hi = rng.uniform(0.01, 1.0, m)
        A = rng.normal(0, 1, (K, m))
        if rng.random() < 0.2:
            A[:, rng.integers(0, m)] = 0.0
        d = rng.normal(0, 1.0, m)
        kind = k % 4
        if kind == 0:  # filter-like: b <= 0 so delta = 0 is feasible
            b = -rng.exponential(0.2, K)
        elif kind in (1, 2):  # feasible through a random interior point
            x0 = rng.uniform(lo, hi)
            b = A @ x0 - rng.exponential(0.1, K) * (rng.random(K) < 0.7)
        else:  # likely infeasible: rows far above the box
            b = np.abs(A).sum(axis=1) * rng.uniform(0.5, 2.0, K)
        out.append((d, A, b, lo, hi))
    return out


def test_solve_qp_exact_proxqp_and_daqp_against_quadprog():
    insts = _multi_row_instances(600, seed=3)
    err_prox, err_daqp = [], []
    prox_none = prox_none_filter_like = prox_infeasible_answer = quadprog_fail = 0
    n_feasible = 0
    for i, (d, A, b, lo, hi) in enumerate(insts):
        ref = _qp(d, A, b, lo, hi, "quadprog")
        xp = solve_qp_exact(d, A, b, lo, hi, solver="proxqp", backup_solver=None)
        xd = solve_qp_exact(d, A, b, lo, hi, solver="daqp", backup_solver=None)
        if ref is None:
            if i % 4 != 3:
                # feasible by construction: quadprog (the reference) failed on a degenerate vertex
                # (several rows active at once); DAQP must still answer a feasible point
                quadprog_fail += 1
                assert xd is not None and np.min(A @ xd - b) >= -1e-9, f"instance {i}"
                continue
            # infeasible: the others must not claim a feasible answer
            if xd is not None:
                assert np.min(A @ xd - b) < -1e-9, f"instance {i}: DAQP answers a problem quadprog calls infeasible"
            if xp is not None and np.min(A @ xp - b) >= -1e-7:
                prox_infeasible_answer += 1
            continue
        n_feasible += 1
        assert xd is not None, f"instance {i}: DAQP failed on a feasible problem"
        err_daqp.append(np.abs(xd - ref).max())
        if xp is None:
            prox_none += 1
            prox_none_filter_like += i % 4 == 0
        else:
            err_prox.append(np.abs(xp - ref).max())
    err_prox, err_daqp = np.array(err_prox), np.array(err_daqp)
    print(
        f"\n{len(insts)} QPs, {n_feasible} feasible; proxqp: {len(err_prox)} answered, {prox_none} None, "
        f"({prox_none_filter_like} of them filter-like b <= 0 QPs), max err {err_prox.max():.2e}; daqp max err {err_daqp.max():.2e}; "
        f"proxqp answers on infeasible problems: {prox_infeasible_answer}; quadprog failures on feasible: {quadprog_fail}"
    )
    assert n_feasible > 350 and quadprog_fail < 0.05 * len(insts)
    # ProxQP at these tolerances does not converge on a fraction of the problems (measured: ~4% of
    # the filter-like ones, ~17% of those with several rows active at the optimum); solve_qp_exact
    # then hands over to its backup solver (see the next test)
    assert len(err_prox) >= 0.7 * n_feasible
    assert prox_none_filter_like <= 0.1 * (len(insts) / 4)
    assert err_prox.max() < 1e-7
    assert err_daqp.max() < 1e-9


def test_solve_qp_exact_default_backup_always_answers_feasible():
    """With its default DAQP backup, solve_qp_exact answers every feasible filter-like QP."""
    for d, A, b, lo, hi in _multi_row_instances(200, seed=11)[::4]:  # the b <= 0 kind
        x = solve_qp_exact(d, A, b, lo, hi)
        assert x is not None
        assert np.all(A @ x - b >= -1e-9) and np.all(x >= lo - 1e-9) and np.all(x <= hi + 1e-9)


# --------------------------------------------------------------------------- real filter states
def _filter_bounds(filt, x):
    """L, U and the backup exactly as ``SafetyFilter.filter`` builds them (input_mode 'box')."""
    model = filt.model
    u_b = model.backup(x)
    lo, hi = model.envelope_input_box(x)
    bad_env = ~model.in_envelope(x) | np.any(lo > hi + 1e-12, axis=1)
    lo = np.where(bad_env[:, None], -model.u_limit, lo)
    hi = np.where(bad_env[:, None], model.u_limit, hi)
    u_b_safe = np.clip(u_b, lo, hi)
    return u_b_safe, lo - u_b_safe, hi - u_b_safe, bad_env


def test_mpc_icbf_and_nn_mpc_agree_on_real_states():
    env = ICBFSafetyWrapper(maicbf_env.parallel_env(n_agents=64, world="maze", max_steps=60))
    obs, _ = env.reset(seed=5)
    sw = env.swarm
    cfg = sw.config
    pol = GoalGreedyPolicy(env, scale=3.0)
    filters = {
        mode: SafetyFilter(
            sw.model,
            sw.world,
            cfg.agent_radius,
            cfg.sensing_radius,
            FilterConfig(mode=mode),
            reach_tolerance=cfg.reach_tolerance,
        )
        for mode in ("mpc-icbf", "nn+mpc")
    }
    for f in filters.values():
        f.reset(sw.world, sw.n)
    lim = sw.model.u_limit
    o = np.stack([obs[a] for a in env.possible_agents])
    n_rows = n_triggered = 0
    max_diff = 0.0
    for step in range(50):
        x, u_des = sw.state.copy(), pol(o)
        outs = {mode: f.filter(x, u_des, goals=sw.goals) for mode, f in filters.items()}
        probe = filters["mpc-icbf"]
        u_b_safe, L, U, bad_env = _filter_bounds(probe, x)
        con = probe.constraints(x, L, U)
        ra, rA, rb = con.rows.agent, con.rows.normal, con.rows.bound
        scale, brake, unsafe_now = con.scale, con.brake, con.unsafe_now
        du_full = np.maximum(np.abs(L), np.abs(U))
        Lt = np.maximum(L, -scale[:, None] * du_full)
        Ut = np.minimum(U, scale[:, None] * du_full)
        assert not bad_env.any() and not unsafe_now.any()
        n_rows += len(ra)
        for mode, (u, rep) in outs.items():
            where = f"seed 5, N=64, maze, GoalGreedy x3, step {step}, mode {mode}"
            assert np.all(np.abs(u) <= lim * (1 + 1e-9)), where
            delta = u - u_b_safe
            assert np.all(delta >= Lt - 1e-12) and np.all(delta <= Ut + 1e-12), where
            if len(ra):
                g = np.einsum("ij,ij->i", rA, delta[ra]) - rb
                worst = int(np.argmin(g))
                assert g[worst] >= -1e-9, f"{where}: agent {ra[worst]} violates a row by {g[worst]:.3e}"
            assert not rep["assumption_violated"].any(), where
            # braked agents apply the backup (delta = 0)
            assert np.all(delta[rep["backup"]] == 0.0), where
        ra_, rb_ = outs["mpc-icbf"][1], outs["nn+mpc"][1]
        np.testing.assert_array_equal(ra_["backup"], rb_["backup"], err_msg=f"backup sets differ at step {step}")
        np.testing.assert_array_equal(
            ra_["triggered"], rb_["triggered"], err_msg=f"triggered sets differ at step {step}"
        )
        # the backup is reported wherever it is applied: braked, trust scale 0, or a solve that lands
        # on delta = 0
        landed = ra_["modified"] & (np.abs(outs["mpc-icbf"][0] - u_b_safe) <= 1e-9 * lim).all(axis=1)
        np.testing.assert_array_equal(
            ra_["backup"], (brake & (np.bincount(ra, minlength=sw.n) > 0)) | (scale == 0) | landed
        )
        n_triggered += int(ra_["triggered"].sum())
        max_diff = max(max_diff, float(np.abs(outs["mpc-icbf"][0] - outs["nn+mpc"][0]).max()))
        res = env.step_array(u_des)
        o = res.obs
        assert not (res.info["collision_agent"].any() or res.info["collision_wall"].any())
    print(
        f"\n50 steps: {n_rows} constraint rows, {n_triggered} triggered agent-steps, "
        f"max |u_mpc-icbf - u_nn+mpc| = {max_diff:.3e}"
    )
    assert n_triggered > 0 and n_rows > 0  # the comparison exercised the solvers
