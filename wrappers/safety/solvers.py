"""The solvers: the batched closed form behind "mpc-icbf" and the exact per-agent QP.

* ``project_halfspace_box``: min ||x - d||^2 s.t. a.x >= b, lo <= x <= hi, for every agent at once,
  exactly (no iterations).
* ``solve_aggregated`` ("mpc-icbf"): each agent's rows are aggregated into ONE smooth constraint
  ``softmin_beta(g) = -(1/beta) log sum exp(-beta g) >= 0`` (which implies every ``g_k >= 0``),
  linearised a few times (SQP) and projected in closed form; every original row is then checked
  and the few agents that fail get the exact QP.
* ``solve_exact`` ("nn+mpc", and the fallback): one QP per agent, DAQP called directly.
* ``solve_qp_exact``: a single QP through qpsolvers (ProxQP with tight tolerances, DAQP backup).

Arrays of the closed form are component-major, (m, N): per-component rows are contiguous and the
dot products are lane sums (``sum_lanes``) rather than (N, m) gathers with 3-element inner loops.
"""

from __future__ import annotations

import time

import numpy as np

from .numerics import sum_lanes
from .rows import ConstraintRows

__all__ = [
    "project_halfspace_box",
    "aggregated_sqp",
    "solve_aggregated",
    "solve_exact",
    "solve_qp_exact",
    "PROXQP_SETTINGS",
]


# --------------------------------------------------------------------------- closed form
def project_halfspace_box(d: np.ndarray, a: np.ndarray, b: np.ndarray, lo: np.ndarray, hi: np.ndarray):
    """Batched exact solution of  min ||x - d||^2  s.t.  a.x >= b,  lo <= x <= hi.

    d, a, lo, hi: (N, m); b: (N,).  KKT: x(lam) = clip(d + lam a, lo, hi) with lam >= 0, and
    phi(lam) = a.x(lam) is non-decreasing and piecewise linear with at most 2m kinks: find the
    segment between kinks where phi crosses b, interpolate.  Exact, no iterations.
    Returns (x (N, m) float64, feasible (N,) bool); where infeasible, x maximises a.x over the box.
    """
    d, a, lo, hi = (np.asarray(v, dtype=float) for v in (d, a, lo, hi))
    b = np.asarray(b, dtype=float)
    if not (d.ndim == 2 and a.shape == lo.shape == hi.shape == d.shape and b.shape == d.shape[:1]):
        raise ValueError(
            f"d, a, lo, hi must be (N, m) and b (N,); got {d.shape}, {a.shape}, {b.shape}, {lo.shape}, {hi.shape}"
        )
    box = _ComponentBox(d, lo, hi)
    xT, feasible = box.project(np.ascontiguousarray(a.T), b)
    return np.ascontiguousarray(xT.T), feasible


class _ComponentBox:
    """The parts of ``project_halfspace_box`` that depend only on (d, lo, hi), component-major, so
    that an iterative caller (the SQP) projects onto several half-spaces at the cost of one."""

    def __init__(self, d: np.ndarray, lo: np.ndarray, hi: np.ndarray):
        self.dT, self.loT, self.hiT = (np.ascontiguousarray(v.T) for v in (d, lo, hi))
        self.x0T = np.clip(self.dT, self.loT, self.hiT)
        self.kink_num = np.stack([self.loT - self.dT, self.hiT - self.dT])  # (2, m, N)

    def project(self, aT: np.ndarray, b: np.ndarray):
        """aT (m, N), b (N,) -> (xT (m, N), feasible (N,)).

        Without sorting the kinks: phi is computed at every kink, and as it is non-decreasing in
        lam (also in floating point: each term is a monotone function of lam, and rounded sums are
        monotone), the crossing segment [l0, l1] is bounded by the largest kink (or 0) where
        phi < b and the smallest where phi >= b.  Zero components of a give infinite kinks, and
        the segment ends are not finite where no crossing exists (hence the errstate)."""
        dT, loT, hiT, x0T = self.dT, self.loT, self.hiT, self.x0T
        m, N = dT.shape
        with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
            phi0 = sum_lanes(list(aT * x0T))
            ok0 = phi0 >= b
            kinks = (self.kink_num / aT).reshape(2 * m, N)
            valid = np.isfinite(kinks) & (kinks > 0)
            # the largest kink saturates every moving component: phi is constant after it (0 if none)
            last = np.where(valid, kinks, 0.0).max(axis=0)
            kinks = np.where(valid, kinks, last)  # (2m, N)
            xs = kinks * aT[:, None, :]  # x(kink), per component: (m, 2m, N)
            xs += dT[:, None, :]
            np.maximum(xs, loT[:, None, :], out=xs)  # = np.clip (values), at less call overhead
            np.minimum(xs, hiT[:, None, :], out=xs)
            xs *= aT[:, None, :]
            phi = sum_lanes(list(xs))  # (2m, N)
            reach = phi >= b
            feasible = reach.any(axis=0)  # phi at the largest kink >= b
            l1 = np.where(reach, kinks, np.inf).min(axis=0)
            p1 = np.where(reach, phi, np.inf).min(axis=0)
            l0 = np.maximum(np.where(reach, -np.inf, kinks).max(axis=0), 0.0)
            p0 = np.maximum(np.where(reach, -np.inf, phi).max(axis=0), phi0)
            t = np.where(p1 > p0, (b - p0) / (p1 - p0), 1.0)
            lam_star = l0 + np.clip(t, 0.0, 1.0) * (l1 - l0)  # (not finite where unused below)
            xT = np.clip(dT + lam_star * aT, loT, hiT)
        xT = np.where(ok0, x0T, xT)
        ok = ok0 | feasible
        if ok.all():
            return xT, ok
        best = np.where(aT > 0, hiT, np.where(aT < 0, loT, x0T))  # argmax of a.x over the box
        return np.where(ok, xT, best), ok


class _AgentMajorRows:
    """The rows of a subset of agents, gathered agent-major (original order within an agent)."""

    def __init__(self, rows: ConstraintRows, agents: np.ndarray, n_total: int):
        local = np.full(n_total, -1, dtype=np.int64)
        local[agents] = np.arange(len(agents))
        li = local[rows.agent]
        sel = li >= 0
        li = li[sel]
        order = np.argsort(li, kind="stable")
        self.local = li[order]  # (R,) the row's agent, 0..T-1
        self.normal = np.ascontiguousarray(rows.normal[sel][order], dtype=float)
        self.bound = np.ascontiguousarray(rows.bound[sel][order], dtype=float)
        counts = np.bincount(self.local, minlength=len(agents))
        self.starts = np.zeros(len(agents) + 1, dtype=np.int64)
        np.cumsum(counts, out=self.starts[1:])
        self.counts = counts


# --------------------------------------------------------------------------- aggregated SQP
def aggregated_sqp(rows: ConstraintRows, agents, n_total: int, delta_des, L, U, delta, beta: float, iterations: int):
    """The log-sum-exp SQP for ``agents`` (T,) of the ``n_total``: ``delta_des``, ``L``, ``U`` and the
    start point ``delta`` are their (T, m) rows.  Each iteration linearises the aggregate at the
    iterate and projects onto that half-space in the box, in closed form.  Returns (x (T, m), the
    smallest row value a . x - b of each agent)."""
    sub = _AgentMajorRows(rows, agents, n_total)
    li, starts = sub.local, sub.starts[:-1]
    normalT = np.ascontiguousarray(sub.normal.T)
    bound = sub.bound
    box = _ComponentBox(delta_des, L, U)
    xk = np.ascontiguousarray(delta.T)  # iterate, component-major (m, T)

    def row_values(xk):  # a . delta - b per row
        return sum_lanes(list(normalT * xk[:, li])) - bound

    for _ in range(max(1, iterations)):
        g = row_values(xk)
        gmin = np.minimum.reduceat(g, starts)
        e = np.exp(-beta * (g - gmin[li]))
        ssum = np.add.reduceat(e, starts)
        soft = gmin - np.log(ssum) / beta
        w = e / ssum[li]
        gradT = np.add.reduceat(normalT * w, starts, axis=1)  # (m, T)
        # softmin(delta) ~ soft + grad.(delta - dk) >= 0
        xk, _ = box.project(gradT, sum_lanes(list(gradT * xk)) - soft)
    return xk.T, np.minimum.reduceat(row_values(xk), starts)


def solve_aggregated(
    delta,
    delta_des,
    L,
    U,
    rows: ConstraintRows,
    which,
    *,
    beta: float,
    iterations: int,
    tolerance: float,
    fallback_solver: str,
    sqp=aggregated_sqp,
):
    """Closed-form MPC-ICBF on the log-sum-exp aggregate for the agents in ``which``, then the
    exact check; the few that still violate an original row get the exact QP.  ``sqp``: the SQP
    (``aggregated_sqp``'s arguments and answer; the filter passes its backend's, which for the
    compiled kernels runs agent by agent in ``kernels.sqp_aggregated``, the same arithmetic).
    Returns (delta, exact (N,) bool)."""
    agents = np.nonzero(which)[0]
    x, smallest = sqp(
        rows, agents, len(delta), delta_des[agents], L[agents], U[agents], delta[agents], beta, iterations
    )
    return _finish_aggregated(
        delta, delta_des, L, U, rows, agents, x, smallest < -tolerance, fallback_solver, tolerance
    )


def _finish_aggregated(delta, delta_des, L, U, rows, agents, x, fail, fallback_solver, tolerance):
    """Write the SQP answers x (T, m) of ``agents``; the exact QP for those that ``fail``."""
    delta = delta.copy()
    delta[agents] = x
    exact = np.zeros(len(delta), dtype=bool)
    if fail.any():
        redo = np.zeros(len(delta), dtype=bool)
        redo[agents[fail]] = True
        delta, exact = solve_exact(delta, delta_des, L, U, rows, redo, fallback_solver, tolerance)
    return delta, exact


# --------------------------------------------------------------------------- exact QPs
def solve_exact(delta, delta_des, L, U, rows: ConstraintRows, which, solver: str, tolerance: float):
    """Exact per-row QP for the agents in ``which``: one solver call per agent (a Python loop, used
    for the few agents that need it, or for every triggered agent in 'nn+mpc' mode).

    The loop body is only the solver call: the rows are gathered agent-major once (each call gets
    contiguous slices), DAQP's bound arrays are built in one batch, and the check of the answers
    (clip to the box, every row within the tolerance) is batched.  Same decisions as
    ``solve_qp_exact`` + a per-agent check; the rare failures take that path.
    Returns (delta, exact (N,) bool)."""
    agents = np.nonzero(which)[0]
    delta = delta.copy()
    exact = np.zeros(len(delta), dtype=bool)
    T = len(agents)
    if T == 0:
        return delta, exact
    m = delta.shape[1]
    sub = _AgentMajorRows(rows, agents, len(delta))
    li, starts, A, b = sub.local, sub.starts, sub.normal, sub.bound
    dd = np.ascontiguousarray(delta_des[agents], dtype=float)
    Lk, Uk = np.ascontiguousarray(L[agents], dtype=float), np.ascontiguousarray(U[agents], dtype=float)
    X = np.full((T, m), np.nan)
    if solver == "daqp":
        import daqp

        # per agent: [simple bounds (m), rows (k)] laid out back to back, as _daqp_direct builds them
        off = starts + m * np.arange(T + 1)
        bl = np.empty(off[-1])
        bu = np.empty(off[-1])
        bpos = off[:-1, None] + np.arange(m)
        bl[bpos], bu[bpos] = Lk, Uk
        rpos = off[li] + m + (np.arange(len(li)) - starts[li])
        bl[rpos], bu[rpos] = b, 1e30
        f = -dd
        H = np.eye(m)
        sense = np.zeros(m + int(sub.counts.max(initial=0)), dtype=np.int32)
        solve = daqp.solve
        offl, stl = off.tolist(), starts.tolist()  # Python ints: cheaper slicing in the loop
        for t in range(T):
            o0, o1 = offl[t], offl[t + 1]
            x, _, flag, _ = solve(H, f[t], A[stl[t] : stl[t + 1]], bu[o0:o1], bl[o0:o1], sense[: o1 - o0])
            if flag == 1:
                X[t] = x
    ok = np.isfinite(X).all(axis=1)
    # bounded in time on any finite input: each solver call is iteration-capped, and once this call
    # has spent EXACT_QP_TIME_BUDGET the remaining agents go to DAQP (the same QP, an active-set
    # solver: microseconds); what no solver answers is scaled towards delta = 0 below (the claim holds)
    # (and proposals far outside the box, where one ProxQP call took seconds even capped, go to DAQP)
    deadline = time.perf_counter() + EXACT_QP_TIME_BUDGET
    scaled = np.abs(dd).max(axis=1) <= PROXQP_PROPOSAL_BOUND * (1.0 + np.maximum(np.abs(Lk), np.abs(Uk)).max(axis=1))
    for t in np.nonzero(~ok)[0]:  # other solvers, and DAQP failures: the general path
        s0, s1 = starts[t], starts[t + 1]
        name = solver if (scaled[t] and time.perf_counter() < deadline) else "daqp"
        x = solve_qp_exact(dd[t], A[s0:s1], b[s0:s1], Lk[t], Uk[t], name)
        if x is not None and np.all(np.isfinite(x)):
            X[t] = x
            ok[t] = True
    X = np.clip(np.where(ok[:, None], X, 0.0), Lk, Uk)
    g = np.einsum("ij,ij->i", A, X[li]) - b
    ok &= np.bincount(li, weights=~(g >= -tolerance), minlength=T) == 0
    for t in np.nonzero(~ok)[0]:
        # solver failed or returned an infeasible point: scale the best point towards
        # delta = 0 (always feasible) until every constraint holds
        s0, s1 = starts[t], starts[t + 1]
        X[t] = _scale_to_feasible(np.clip(dd[t], Lk[t], Uk[t]), A[s0:s1], b[s0:s1])
    delta[agents] = X
    exact[agents] = True
    return delta, exact


def _scale_to_feasible(x, A, b):
    """Largest theta in [0, 1] with A (theta x) >= b (b <= 0 so theta = 0 always works)."""
    ax = A @ x
    with np.errstate(divide="ignore", invalid="ignore"):
        lim = np.where(ax < b, b / ax, np.inf)
    theta = float(np.clip(np.min(lim, initial=1.0), 0.0, 1.0))
    return theta * x * (1 - 1e-12)


# max_iter: the iteration cap (ProxQP needs a few tens on these problems; on huge proposals, e.g.
# 1e6 x the limits, it never converges at these tolerances, and 100000 iterations took seconds per
# agent); beyond it DAQP answers
PROXQP_SETTINGS = dict(
    eps_abs=1e-11,
    eps_rel=0.0,
    check_duality_gap=True,
    eps_duality_gap_abs=1e-11,
    eps_duality_gap_rel=0.0,
    max_iter=1000,
)
# seconds of exact-QP solving per filter call with the requested solver; the rest go to DAQP (the
# same QP, ~40x faster per call): keeps a step with every agent triggered (hostile proposals) within
# ~10x a normal step (benchmarks/bench_hostile_step.py)
EXACT_QP_TIME_BUDGET = 0.001
# proposals (deviations from the backup) beyond this many times the box's size go to DAQP directly
PROXQP_PROPOSAL_BOUND = 1e3


def solve_qp_exact(delta_des, A, b, lo, hi, solver: str = "proxqp", backup_solver: str | None = "daqp"):
    """min ||x - delta_des||^2 s.t. A x >= b, lo <= x <= hi, with a real QP solver (qpsolvers).

    proxsuite's ProxQP is asked for tight tolerances AND a duality-gap check: with its default
    settings it reports SOLVED for wrong answers on a fraction of these tiny problems.  When it
    does not converge (about 2% of random instances at these tolerances) ``backup_solver`` answers.
    Returns x or None."""
    import qpsolvers

    m = len(delta_des)
    q = -np.asarray(delta_des, dtype=float)
    for name in (solver, backup_solver):
        if name is None:
            continue
        if name == "daqp":
            x = _daqp_direct(q, A, b, lo, hi)
        else:
            kwargs = PROXQP_SETTINGS if name == "proxqp" else {}
            x = qpsolvers.solve_qp(np.eye(m), q, G=-A, h=-b, lb=lo, ub=hi, solver=name, **kwargs)
        if x is not None and np.all(np.isfinite(x)):
            return x
    return None


def _daqp_direct(f, A, b, lo, hi):
    """DAQP called directly (qpsolvers adds ~10-40 us per call, which dominates problems this
    small): simple bounds first, then the rows b <= A x."""
    import daqp

    m = len(f)
    H = np.eye(m)
    bu = np.concatenate([hi, np.full(len(b), 1e30)])
    bl = np.concatenate([lo, b])
    sense = np.zeros(len(bu), dtype=np.int32)
    x, _, flag, _ = daqp.solve(
        H, np.ascontiguousarray(f, dtype=float), np.ascontiguousarray(A, dtype=float), bu, bl, sense
    )
    return np.asarray(x) if flag == 1 else None
