"""The batched MPC-ICBF safety filter: (state, proposed actions) -> (safe actions, report).

The construction and the argument are in ``docs/safety.md``.  In short, per agent and step:

1. Plan = "apply u now, then the backup law".  For the linear models the plan's positions at the
   sample steps tau are affine in u: ``p(tau) = c(tau) + G(tau) (u - u_b)`` with ``c`` the pure
   backup prediction.  The state envelope and the input limits are a box on u (``envelope_input_box``),
   which contains the backup input, so input limits hold for every command this filter returns.
2. Collision prediction: a pair (or agent-wall pair) is considered only if the agents' displacement
   bounds (valid for every future step and every u in the box) can bring them within reach; the
   others cannot collide whatever the policy does.  Considered pairs give one half-constraint per
   sample, linear in u because distance is convex (its linearisation is a global lower bound).
3. If the backup-backup plan of a pair does not meet its own (margin-inflated) requirement at some
   sample, both agents of the pair apply the backup (they compute the same predicate from the same
   sensed states); this keeps the invariant "everyone braking from now on is collision-free".
4. ``mpc-icbf``: the per-agent constraints are aggregated into ONE smooth constraint
   ``softmin_beta(g) = -(1/beta) log sum exp(-beta g) >= 0`` (which implies every ``g_k >= 0``),
   solved in closed form (projection onto a half-space intersected with the box) after
   linearising 1-3 times; every original constraint is then checked exactly and the few agents that
   fail go to an exact QP.  ``nn+mpc`` solves the exact per-neighbour QP for every triggered agent.
5. Deadlock momentum (paper eq. deadlock_resolve): a stuck agent accumulates
   ``w_t = gamma w_{t-1} + eta grad``, its proposal becomes ``u - K_v w``, and the projection above
   is the minimum-norm correction Delta* that restores the constraints.

Implementation notes (speed; the arithmetic is unchanged, results are the same bit for bit): per-pair
and per-wall arrays are sample-major (S, P), so gathers copy whole rows and minima over the samples
are row reductions; the per-agent margins are computed in agent blocks that stay in cache; BLAS
products are issued in row blocks small enough to run on the calling thread (``_matmul``); every
pruning test is preceded by a cheaper necessary condition (a superset, with rounding allowance);
the aggregated SQP and ``project_halfspace_box`` work component-major, with np.einsum's summation
order reproduced (``_dot_lanes``); the exact fallback calls DAQP directly and checks in one batch.
"""

from __future__ import annotations

import time
import warnings
from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree

__all__ = ["FilterConfig", "SafetyFilter", "project_halfspace_box", "default_samples", "solve_qp_exact"]


# --------------------------------------------------------------------------- closed form
def project_halfspace_box(d: np.ndarray, a: np.ndarray, b: np.ndarray, lo: np.ndarray, hi: np.ndarray):
    """Batched exact solution of  min ||x - d||^2  s.t.  a.x >= b,  lo <= x <= hi.

    d, a, lo, hi: (N, m); b: (N,).  KKT: x(lam) = clip(d + lam a, lo, hi) with lam >= 0, and
    phi(lam) = a.x(lam) is non-decreasing and piecewise linear with at most 2m kinks: find the
    segment between kinks where phi crosses b, interpolate.  Exact, no iterations.
    Returns (x (N, m), feasible (N,) bool); where infeasible, x maximises a.x over the box.

    float64 inputs take ``_project_core`` (component-major arrays, no sort; the same values).
    """
    d, a, b, lo, hi = (np.asarray(v) for v in (d, a, b, lo, hi))
    if not (d.ndim == 2 and a.shape == lo.shape == hi.shape == d.shape and b.shape == d.shape[:1]
            and all(v.dtype == np.float64 for v in (d, a, b, lo, hi)) and _einsum_lanes_match(d.shape[1])):
        return _project_halfspace_box_rows(d, a, b, lo, hi)
    dT, aT, loT, hiT = (np.ascontiguousarray(v.T) for v in (d, a, lo, hi))
    x0T = np.clip(dT, loT, hiT)
    with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
        xT, feasible = _project_core(dT, loT, hiT, x0T, np.stack([loT - dT, hiT - dT]), aT, b)
    return np.ascontiguousarray(xT.T), feasible


def _project_core(dT, loT, hiT, x0T, kc, aT, b):
    """``project_halfspace_box`` on component-major data: dT, loT, hiT, aT (m, N),
    x0T = clip(dT, loT, hiT), kc = [loT - dT, hiT - dT] (2, m, N) (the parts that an iterative
    caller can keep between calls), b (N,).  Returns (xT (m, N), feasible (N,)).  Call it under
    np.errstate(divide="ignore", invalid="ignore", over="ignore"): zero components of a give
    infinite kinks, and the segment ends are not finite where no crossing exists.

    Same values as ``_project_halfspace_box_rows``, without sorting the kinks: phi is computed at
    every kink, and as it is non-decreasing in lam (also in floating point: each term is a monotone
    function of lam, and rounded sums are monotone), the crossing segment [l0, l1] is bounded by the
    largest kink (or 0) where phi < b and the smallest where phi >= b."""
    m, N = dT.shape
    phi0 = _dot_lanes(list(aT * x0T))
    ok0 = phi0 >= b
    kinks = (kc / aT).reshape(2 * m, N)
    valid = np.isfinite(kinks) & (kinks > 0)
    # the largest kink saturates every moving component: phi is constant after it (0 if none)
    last = np.where(valid, kinks, 0.0).max(axis=0)
    kinks = np.where(valid, kinks, last)  # (2m, N)
    xs = kinks * aT[:, None, :]  # x(kink), per component: (m, 2m, N)
    xs += dT[:, None, :]
    np.maximum(xs, loT[:, None, :], out=xs)  # = np.clip (values), at less call overhead
    np.minimum(xs, hiT[:, None, :], out=xs)
    xs *= aT[:, None, :]
    phi = _dot_lanes(list(xs))  # (2m, N)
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


def _project_halfspace_box_rows(d, a, b, lo, hi):
    """``project_halfspace_box`` in the row-major formulation (any dtype or layout)."""
    x0 = np.clip(d, lo, hi)
    phi0 = np.einsum("ij,ij->i", a, x0)
    ok0 = phi0 >= b
    with np.errstate(divide="ignore", invalid="ignore"):
        k1 = (lo - d) / a
        k2 = (hi - d) / a
    kinks = np.concatenate([k1, k2], axis=1)
    kinks = np.where(np.isfinite(kinks) & (kinks > 0), kinks, np.nan)
    # the largest kink saturates every moving component: phi is constant after it
    last = np.nanmax(np.where(np.isnan(kinks), -np.inf, kinks), axis=1)
    last = np.where(np.isfinite(last), last, 0.0)
    kinks = np.where(np.isnan(kinks), last[:, None], kinks)
    kinks.sort(axis=1)
    lam = np.concatenate([np.zeros((len(d), 1)), kinks], axis=1)  # (N, 2m+1)
    xs = np.clip(d[:, None, :] + lam[..., None] * a[:, None, :], lo[:, None, :], hi[:, None, :])
    phi = np.einsum("ikj,ij->ik", xs, a)
    reach = phi >= b[:, None]
    feasible = reach[:, -1]
    j = np.argmax(reach, axis=1)  # first kink index where phi >= b
    j = np.where(feasible, np.maximum(j, 1), 1)
    rows = np.arange(len(d))
    l0, l1 = lam[rows, j - 1], lam[rows, j]
    p0, p1 = phi[rows, j - 1], phi[rows, j]
    with np.errstate(divide="ignore", invalid="ignore"):
        t = np.where(p1 > p0, (b - p0) / (p1 - p0), 1.0)
    lam_star = l0 + np.clip(t, 0.0, 1.0) * (l1 - l0)
    x = np.clip(d + lam_star[:, None] * a, lo, hi)
    x = np.where(ok0[:, None], x0, x)
    best = np.where(a > 0, hi, np.where(a < 0, lo, x0))  # argmax of a.x over the box
    x = np.where((ok0 | feasible)[:, None], x, best)
    return x, ok0 | feasible


def _dot_lanes(products: list) -> np.ndarray:
    """Sum of the m arrays ``products`` in the order np.einsum uses for a short contraction (two
    lanes, even and odd terms, added last), so results match einsum's bit for bit."""
    even = products[0]
    for p in products[2::2]:
        even = even + p
    if len(products) == 1:
        return even
    odd = products[1]
    for p in products[3::2]:
        odd = odd + p
    return even + odd


_EINSUM_LANES: dict = {}


def _einsum_lanes_match(m: int) -> bool:
    """Whether ``_dot_lanes`` reproduces np.einsum('ij,ij->i') and ('ikj,ij->ik') for m terms on
    this numpy build (checked once per m on random data)."""
    ok = _EINSUM_LANES.get(m)
    if ok is None:
        rng = np.random.default_rng(m)
        a, x, xs = rng.standard_normal((64, m)), rng.standard_normal((64, m)), rng.standard_normal((64, 5, m))
        ok = (m >= 1 and np.array_equal(np.einsum("ij,ij->i", a, x), _dot_lanes([a[:, c] * x[:, c] for c in range(m)]))
              and np.array_equal(np.einsum("ikj,ij->ik", xs, a),
                                 _dot_lanes([xs[:, :, c] * a[:, None, c] for c in range(m)])))
        _EINSUM_LANES[m] = bool(ok)
    return _EINSUM_LANES[m]


def default_samples(horizon: int, dense: int = 4, growth: float = 1.5) -> np.ndarray:
    """Relative sample steps: every step for the first ``dense``, then geometric up to horizon.
    Sparse samples cost margins (motion between samples); dense ones cost time."""
    s = list(range(1, dense + 1))
    while s[-1] < horizon:
        s.append(min(horizon, int(np.ceil(s[-1] * growth))))
    return np.array(sorted(set(s)), dtype=np.int64)


PROXQP_SETTINGS = dict(eps_abs=1e-11, eps_rel=0.0, check_duality_gap=True, eps_duality_gap_abs=1e-11,
                       eps_duality_gap_rel=0.0, max_iter=100000)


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
    x, _, flag, _ = daqp.solve(H, np.ascontiguousarray(f, dtype=float), np.ascontiguousarray(A, dtype=float),
                               bu, bl, sense)
    return np.asarray(x) if flag == 1 else None


# --------------------------------------------------------------------------- small dense helpers
# OpenBLAS runs a product on several threads above about 2^18 multiply-adds.  The filter's products
# are thin (N x 8 times 8 x 70 and the like): threads gain little, and when the cores are shared
# every threaded call waits for the other threads' time slices (milliseconds).  So products are
# issued in row blocks below that size; each row's result is the same as in one call.
_SERIAL_BLAS_WORK = 1 << 17


def _matmul(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """a @ b for 2-D a (n, k) and b (k, c), in row blocks that OpenBLAS runs on the calling thread."""
    n, k = a.shape
    c = b.shape[1]
    rows = max(1, _SERIAL_BLAS_WORK // max(1, k * c))
    if n <= rows:
        return a @ b
    out = np.empty((n, c), dtype=np.result_type(a, b))
    for s in range(0, n, rows):
        np.matmul(a[s:s + rows], b, out=out[s:s + rows])
    return out


def _norm_groups(Z: np.ndarray, d: int) -> np.ndarray:
    """Euclidean norms of consecutive groups of d columns: (M, G*d) -> (M, G); the same sums, in the
    same order, as ``np.sqrt((Z.reshape(M, G, d) ** 2).sum(axis=2))`` without a short-axis reduce."""
    Z2 = Z * Z
    ss = Z2[:, 0::d] + Z2[:, 1::d] if d > 1 else Z2.copy()
    for k in range(2, d):
        ss += Z2[:, k::d]
    return np.sqrt(ss)


# --------------------------------------------------------------------------- configuration
@dataclass(frozen=True)
class FilterConfig:
    """Options of the safety filter.  Defaults follow the MA-ICBF paper where it gives values."""

    mode: str = "mpc-icbf"  # "mpc-icbf" | "nn+mpc" | "off"
    beta: float = 50.0  # log-sum-exp sharpness (paper: 50)
    sqp_iterations: int = 5  # linearisations of the aggregated constraint
    collision_prediction: bool = True  # prune pairs that cannot interact (paper's trigger)
    input_mode: str = "box"  # "box": project onto limits; "icbf": discrete integral CBF on the command
    icbf_alpha: float = 0.5  # "icbf": |u_t| <= u_max - (1 - alpha)(u_max - |u_{t-1}|)
    deadlock_momentum: bool = True
    momentum_gamma: float = 0.99  # paper
    momentum_eta: float = 0.01  # paper
    # The paper's threshold is 0.01 on ||u*||; here it is on the agent's speed (m/s).  Measured on
    # the 16-agent antipodal swap (docs/safety.md): 0.01 m/s and a 20-step window left 0% reached,
    # 0.03 m/s and 5 steps reached 100% with no collision.
    momentum_eps: float = 0.03
    momentum_window: int = 5  # steps an agent must be slow and modified before momentum starts
    horizon: int | None = None  # backup horizon (steps); default: until the tail bound < tail_tolerance
    tail_tolerance: float = 0.01  # metres
    qp_solver: str = "proxqp"  # qpsolvers name of proxsuite's ProxQP; used by "nn+mpc"
    fallback_qp_solver: str = "daqp"  # "mpc-icbf"'s exact fallback (3 variables: an active-set solver is ~40x faster)
    feasibility_tolerance: float = 1e-9
    allow_short_sensing: bool = False  # accept a sensing radius below what the argument needs (warns)

    def __post_init__(self):
        if self.mode not in ("mpc-icbf", "nn+mpc", "off"):
            raise ValueError(f"mode must be 'mpc-icbf', 'nn+mpc' or 'off', got {self.mode!r}")
        if self.input_mode not in ("box", "icbf"):
            raise ValueError(f"input_mode must be 'box' or 'icbf', got {self.input_mode!r}")
        if not 0.0 < self.icbf_alpha <= 1.0:
            raise ValueError("icbf_alpha must be in (0, 1]")
        if self.beta <= 0:
            raise ValueError("beta must be positive")
        import qpsolvers

        for name in (self.qp_solver, self.fallback_qp_solver):
            if name not in qpsolvers.available_solvers:
                raise ValueError(f"QP solver {name!r} is not available; installed: {qpsolvers.available_solvers}")


REPORT_KEYS = ("modified", "triggered", "momentum_active", "exact_qp", "backup", "assumption_violated",
               "min_barrier", "correction", "n_constraints")


class SafetyFilter:
    """Batched safety filter for a swarm of identical linear agents among box walls.

    ``filter(state, u_des, goals=None)`` returns ``(u_safe, report)``; ``report`` holds per-agent
    arrays (see ``REPORT_KEYS``).  The filter keeps a little state between steps (previous
    command for the ICBF input mode, deadlock momentum), so call ``reset()`` at episode start.
    """

    def __init__(self, model, world, agent_radius: float, sensing_radius: float,
                 config: FilterConfig | None = None, reach_tolerance: float | None = None):
        self.model, self.world = model, world
        self.r = float(agent_radius)
        self.sensing_radius = float(sensing_radius)
        self.config = config or FilterConfig()
        self.reach_tolerance = 2 * self.r if reach_tolerance is None else reach_tolerance
        m = model
        # continuous-time motion within one step, per agent
        self.step_margin = m.max_step_motion()
        H = self.config.horizon
        if H is None:
            # the horizon depends only on the model and the tolerance: cache it on the model, so that
            # the wrapper's per-reset rebuild is cheap
            cache = m.__dict__.setdefault("_filter_horizon_cache", {})
            H = cache.get(self.config.tail_tolerance)
            if H is None:
                H = 8
                while m.tail_bound(H) > self.config.tail_tolerance and H < 5000:
                    H = int(H * 1.25) + 1
                cache[self.config.tail_tolerance] = H
        self.horizon = H
        self.samples = default_samples(H)
        self._precompute()
        need = self.required_sensing_radius()
        if self.sensing_radius < need:
            msg = (f"sensing_radius {self.sensing_radius:.3f} m is below the {need:.3f} m the safety argument "
                   f"needs for this model and agent radius (docs/safety.md)")
            if not self.config.allow_short_sensing:
                raise ValueError(msg + "; raise it or pass FilterConfig(allow_short_sensing=True)")
            warnings.warn(msg + ": the no-collision guarantee does NOT hold", stacklevel=2)
        self.short_sensing = self.sensing_radius < need
        if world.query_radius < self._wall_reach_max:
            raise ValueError(f"world wall index radius {world.query_radius} < {self._wall_reach_max:.3f} m needed")
        self.reset(0)

    # ------------------------------------------------------------------ precomputation
    def _precompute(self) -> None:
        m = self.model
        n, d = m.state_dim, m.pos_dim
        P = np.zeros((d, n))
        P[np.arange(d), m.pos_idx] = 1.0
        E = m.envelope_matrix
        S = self.samples
        Mc, G, EA, EB = [], [], [], []
        for tau in S:
            Ak = np.linalg.matrix_power(m.A_cl, int(tau))
            Ak1 = np.linalg.matrix_power(m.A_cl, int(tau) - 1)
            Mc.append(P @ Ak)  # backup-predicted position
            G.append(P @ Ak1 @ m.B)  # effect of the first-step deviation
            EA.append(E @ Ak)
            EB.append(np.abs(E @ Ak1 @ m.B))
        self._Mc = np.concatenate(Mc, axis=0).T  # (n, S*d)
        self._G = np.stack(G)  # (S, d, m)
        self._EA = np.concatenate(EA, axis=0).T  # (n, S*q)
        self._EB = np.stack(EB)  # (S, q, m)
        self._EBt = self._EB.transpose(2, 0, 1).reshape(m.input_dim, -1)  # (m, S*q)
        self._Gnorm = np.linalg.norm(self._G, ord=2, axis=(1, 2))  # (S,) spectral norms
        gaps = np.diff(S)
        self._gap_motion = (gaps - 1) * m.max_step_motion()  # per agent, between consecutive samples
        # State-dependent gap bounds: within the gap after sample s the plan moves from its sample
        # point by (P (A_cl^tau - A_cl^tau_s)) x + (G(tau) - G(tau_s)) delta; take elementwise sups
        # over the gap, in envelope coordinates for the state part.
        Wg, dG = [], []
        Tinv, nonpos = m._env_inv, m._nonpos
        for k in range(len(S) - 1):
            A_s = np.linalg.matrix_power(m.A_cl, int(S[k]))
            G_s = P @ np.linalg.matrix_power(m.A_cl, int(S[k]) - 1) @ m.B
            w = np.zeros((d, len(m.envelope_bound)))
            g = np.zeros((d, m.input_dim))
            A_t, A_t1 = A_s.copy(), np.linalg.matrix_power(m.A_cl, int(S[k]) - 1)
            for _ in range(int(S[k + 1] - S[k]) - 1):
                A_t1 = A_t
                A_t = m.A_cl @ A_t
                w = np.maximum(w, np.abs(P @ (A_t - A_s)[:, nonpos] @ Tinv))
                g = np.maximum(g, np.abs(P @ A_t1 @ m.B - G_s))
            Wg.append(w)
            dG.append(g)
        self._Wgap = np.concatenate(Wg, axis=0).T if Wg else np.zeros((len(m.envelope_bound), 0))  # (q, (S-1)*d)
        self._dGgap = np.concatenate(dG, axis=0).T if dG else np.zeros((m.input_dim, 0))  # (m, (S-1)*d)
        self._D_max = m.max_plan_displacement()
        self._wall_reach_max = self._D_max + self.r + self.step_margin

    def required_sensing_radius(self) -> float:
        """Two agents farther apart than this cannot interact before the next step, whatever they do."""
        return self.model.required_sensing_radius(self.r)

    def reset(self, n_agents: int) -> None:
        self._u_prev = np.zeros((n_agents, self.model.input_dim))
        self._w = np.zeros((n_agents, self.model.pos_dim))
        self._stuck = np.zeros(n_agents, dtype=np.int64)
        self._last_dir = np.zeros((n_agents, self.model.pos_dim))
        self.counters = {"steps": 0, "mpc_icbf_triggers": 0, "exact_qp": 0, "backup": 0, "momentum": 0,
                         "assumption_violated": 0}
        self.last_timing = {}

    # ------------------------------------------------------------------ main entry
    def filter(self, state: np.ndarray, u_des: np.ndarray, goals: np.ndarray | None = None):
        """Safe commands for every agent.  state (N, n), u_des (N, m) finite; goals (N, d) optional
        (used by deadlock momentum to tell stuck agents from agents resting at their goal)."""
        t0 = time.perf_counter()
        model, cfg = self.model, self.config
        x = np.asarray(state, dtype=float)
        u_des = np.asarray(u_des, dtype=float)
        N, m = u_des.shape
        if x.shape != (N, model.state_dim):
            raise ValueError(f"state must have shape ({N}, {model.state_dim}), got {x.shape}")
        if not np.all(np.isfinite(u_des)):
            i = int(np.argmin(np.isfinite(u_des).all(axis=1)))
            raise ValueError(f"proposed action of agent_{i} is not finite: {u_des[i]}")
        if self._u_prev.shape[0] != N:
            self.reset(N)
        rep = {k: np.zeros(N, dtype=bool) for k in REPORT_KEYS}
        rep["min_barrier"] = np.full(N, np.inf)
        rep["correction"] = np.zeros(N)
        rep["n_constraints"] = np.zeros(N, dtype=np.int64)
        if cfg.mode == "off":
            self.counters["steps"] += 1
            return u_des.copy(), rep

        u_b = model.backup(x)
        lo, hi = model.envelope_input_box(x)
        bad_env = ~model.in_envelope(x) | np.any(lo > hi + 1e-12, axis=1)
        if cfg.input_mode == "icbf":
            lo, hi = self._icbf_box(lo, hi, u_b)
        # outside the envelope the guarantee does not hold: brake as hard as the limits allow
        lo = np.where(bad_env[:, None], -model.u_limit, lo)
        hi = np.where(bad_env[:, None], model.u_limit, hi)
        u_b_safe = np.clip(u_b, lo, hi)
        L, U = lo - u_b_safe, hi - u_b_safe

        delta_des = u_des - u_b_safe
        if cfg.deadlock_momentum:
            delta_des = delta_des + self._momentum_offset(x)

        t1 = time.perf_counter()
        rows, scale, brake, unsafe_now, min_h = self._constraints(x, L, U)
        # trust region: the margins were sized for |delta| <= scale * du_full
        du_full = np.maximum(np.abs(L), np.abs(U))
        L = np.maximum(L, -scale[:, None] * du_full)
        U = np.minimum(U, scale[:, None] * du_full)
        t2 = time.perf_counter()
        brake |= bad_env
        rep["assumption_violated"] = bad_env | unsafe_now
        rep["min_barrier"] = min_h

        delta = np.clip(delta_des, L, U)
        ra, rA, rb = rows
        counts = np.bincount(ra, minlength=N)
        rep["n_constraints"] = counts
        has = counts > 0
        trig = np.zeros(N, dtype=bool)
        exact = np.zeros(N, dtype=bool)
        if len(ra):
            g = np.einsum("ij,ij->i", rA, delta[ra]) - rb
            viol = np.bincount(ra, weights=(g < -cfg.feasibility_tolerance), minlength=N) > 0
            trig = viol & ~brake
            if trig.any():
                if cfg.mode == "mpc-icbf":
                    delta, exact = self._solve_aggregated(delta, delta_des, L, U, rows, trig)
                else:
                    delta, exact = self._solve_exact(delta, delta_des, L, U, rows, trig, cfg.qp_solver)
        delta = np.where(brake[:, None], 0.0, delta)
        # final exact check of every constraint (belt and braces): any failure -> backup
        if len(ra):
            g = np.einsum("ij,ij->i", rA, delta[ra]) - rb
            fail = np.bincount(ra, weights=(g < -cfg.feasibility_tolerance), minlength=N) > 0
            if fail.any():
                delta[fail] = 0.0
                brake |= fail
        u = u_b_safe + np.clip(delta, L, U)
        t3 = time.perf_counter()

        self._u_prev = u.copy()
        corr = _norm_groups(u - u_des, m)[:, 0]  # = np.linalg.norm(u - u_des, axis=1)
        rep["correction"] = corr
        rep["modified"] = corr > 1e-9
        rep["triggered"] = trig
        rep["exact_qp"] = exact
        rep["backup"] = brake & (has | bad_env)
        if cfg.deadlock_momentum:
            rep["momentum_active"] = self._update_momentum(x, rep, goals)
        c = self.counters
        c["steps"] += 1
        c["mpc_icbf_triggers"] += int(trig.sum())
        c["exact_qp"] += int(exact.sum())
        c["backup"] += int(rep["backup"].sum())
        c["momentum"] += int(rep["momentum_active"].sum())
        c["assumption_violated"] += int(rep["assumption_violated"].sum())
        self.last_timing = {"setup": t1 - t0, "constraints": t2 - t1, "solve": t3 - t2,
                            "total": time.perf_counter() - t0, **getattr(self, "_section_times", {})}
        return u, rep

    # ------------------------------------------------------------------ input ICBF
    def _icbf_box(self, lo, hi, u_b):
        """Discrete integral CBF on each command component: h = u_max - |u| decays at most by
        (1 - alpha) per step, so commands approach the limits gradually.  The backup input is kept
        admissible (safety first): the box is widened to contain it when needed."""
        a = self.config.icbf_alpha
        umax = self.model.u_limit
        bound = umax - (1.0 - a) * (umax - np.abs(self._u_prev))
        lo2 = np.maximum(lo, -bound)
        hi2 = np.minimum(hi, bound)
        lo2 = np.minimum(lo2, np.maximum(u_b, lo))
        hi2 = np.maximum(hi2, np.minimum(u_b, hi))
        return lo2, hi2

    # ------------------------------------------------------------------ constraints
    # trust-region scales tried for each agent's deviation from the backup (largest feasible wins)
    SCALES = np.array([1.0, 0.5, 0.25, 0.125, 0.0625, 0.03125, 0.0])
    _BLOCK = 256  # agents per block in _margins
    _WALL_CHUNK = 2048  # agent-wall pairs per chunk in _constraints
    _SCALES_DECREASING = bool(np.all(np.diff(SCALES) <= 0) and SCALES[-1] == 0.0)

    def _margins(self, x, du_full):
        """Backup-predicted sample positions and per-sample margins.

        margin[i, s, c] bounds how far agent i's plan can move between sample s and the next one
        (after the last sample: for ever) when its deviation from the backup is within
        SCALES[c] * du_full: the tightest of the uniform speed bound x gap, the state-dependent gap
        bound and the motion bound from the state at s.

        Returns ``(Cd, marg1, marg0, marg_at)``, sample-major: the sample positions per axis (d arrays
        (S, N)), the margins at scale 1 and at scale 0 (S, N), and ``marg_at(agents, samples)`` -> the
        margins of those (agent, sample) pairs at every scale, (n_scales, K).  Only the samples where
        an agent has constraint rows need every scale, so the (N, S, n_scales) array is never built."""
        model = self.model
        N = len(x)
        S, d = len(self.samples), model.pos_dim
        q = model.envelope_matrix.shape[0]
        tab = self.__dict__.get("_margin_tables")
        if tab is None:
            # C's columns regrouped axis-major (one (N, S) block per axis); disp_env_gain^T contiguous
            perm = (np.arange(S)[None, :] * d + np.arange(d)[:, None]).ravel()
            tab = self._margin_tables = (np.ascontiguousarray(self._Mc[:, perm]),
                                         np.ascontiguousarray(model.disp_env_gain.T))
        Mc_axis, g = tab
        gm = self._gap_motion
        SC = self.SCALES
        E = model.envelope_matrix
        Call = np.empty((d * S, N))  # sample positions, axis-major rows
        D0, Ds = np.empty((N, S)), np.empty((N, S))
        # gap bounds, with a last column (the last sample has none) that makes gs + gd SC = +inf
        gs, gd = np.full((N, S), np.inf), np.zeros((N, S))
        marg1, marg0 = np.empty((S, N)), np.empty((S, N))
        # Agent blocks: every quantity here is per agent, and a block's temporaries stay in cache
        # (whole-swarm temporaries are megabytes at a few thousand agents).
        for s0 in range(0, N, self._BLOCK):
            xb, db = x[s0:s0 + self._BLOCK], du_full[s0:s0 + self._BLOCK]
            nb, blk = len(xb), slice(s0, s0 + self._BLOCK)
            Call[:, blk] = _matmul(xb, Mc_axis).T
            Y0 = np.abs(_matmul(xb, self._EA)).reshape(nb * S, q)
            slack = _matmul(db, self._EBt).reshape(nb * S, q)  # |E A^(tau-1) B| du
            D0b = D0[blk] = _norm_groups(_matmul(Y0, g), d).reshape(nb, S)  # motion bound after each sample, delta = 0
            Dsb = Ds[blk] = _norm_groups(_matmul(slack, g), d).reshape(nb, S)  # extra for a full-box deviation
            # between samples: the tightest of the uniform speed bound, the state-dependent gap bound
            # and the motion bound from the sample on
            y = np.abs(_matmul(xb, E.T))
            gsb = gs[blk, :-1] = _norm_groups(_matmul(y, self._Wgap), d)  # (nb, S-1)
            gdb = gd[blk, :-1] = _norm_groups(_matmul(db, self._dGgap), d)
            # scale 1 and scale 0 (D + Ds * 0 = D): min(D0 + Ds SC, min(gap motion, gs + gd SC))
            m1 = D0b + Dsb
            m1[:, :-1] = np.minimum(m1[:, :-1], np.minimum(gm[None, :], gsb + gdb))
            marg1[:, blk] = m1.T
            m0 = D0b.copy()
            m0[:, :-1] = np.minimum(m0[:, :-1], np.minimum(gm[None, :], gsb))
            marg0[:, blk] = m0.T
        Cd = [Call[k * S:(k + 1) * S] for k in range(d)]

        gmx = np.append(gm, np.inf)

        def marg_at(n_idx, s_idx):
            # (n_scales, K) for K (agent, sample) pairs; at the last sample the gap term is +inf
            k = n_idx * S + s_idx
            sc = SC[:, None]
            mm = np.take(D0, k) + np.take(Ds, k) * sc
            np.minimum(mm, np.minimum(gmx[s_idx], np.take(gs, k) + np.take(gd, k) * sc), out=mm)
            return mm

        return Cd, marg1, marg0, marg_at

    def _constraints(self, x, L, U):
        """Constraint rows (agent, a, b) meaning a . delta >= b (b <= 0: delta = 0 satisfies them),
        the per-agent trust region scale, the brake set, agents whose current state is already
        unsafe, and each agent's smallest barrier value (slack at delta = 0 over its pairs/walls).

        Work is pruned in three sound steps: pairs whose relative displacement bound keeps them
        apart (collision prediction), walls the agent cannot reach, and rows that no command in the
        box can violate (b <= -|a| . du)."""
        model, world = self.model, self.world
        N = len(x)
        r, mc = self.r, self.step_margin
        tt = [time.perf_counter()]
        du_full = np.maximum(np.abs(L), np.abs(U))
        Cd, marg1, marg0, marg_at = self._margins(x, du_full)  # sample-major (S, N) arrays
        tt.append(time.perf_counter())
        margmax = marg1.max(axis=0)
        full = model.displacement_bound(x, du_full)
        pos = x[:, model.pos_idx]
        brake = np.zeros(N, dtype=bool)
        unsafe_now = np.zeros(N, dtype=bool)
        min_h = np.full(N, np.inf)
        S, d = len(self.samples), model.pos_dim
        Gk = [np.ascontiguousarray(self._G[:, k, :]) for k in range(d)]  # (S, m) per position axis
        Wg, Gg = model.disp_env_gain, model.disp_input_gain
        E = model.envelope_matrix
        parts = []  # (agent (R,), sample (R,), a (R, m), half (R,))

        dun = _norm_groups(du_full, du_full.shape[1])[:, 0]  # = np.linalg.norm(du_full, axis=1)
        negthr = -(self._Gnorm[:, None] * dun[None, :])  # (S, N): -|G(s)| |du|
        # Per-pair and per-wall arrays below are sample-major, (S, P): gathers take whole columns and
        # the minimum over the samples is a reduction over rows.

        # over the samples, the most a row's requirement can exceed its "half" (margin + |G| |du|)
        row_slack = (marg1 - negthr).max(axis=0)  # (N,)

        def add_rows(out, agent, comps, dist, c0, c1, sign):
            """Rows that some command in the trust box could violate (|a . delta| <= |G| |du|),
            appended to ``out``, with half = c0 - c1 * dist; the unit normal (``comps`` / ``dist``,
            per axis, (S, P) each) and a = sign * G(s)^T n are computed only for those.  Rows come
            pair-major, sample-minor.  Columns whose largest half (at the smallest distance) plus
            row_slack is < 0 (with a rounding allowance) have no row at any sample: they are
            skipped before the per-sample test."""
            cols = np.flatnonzero(c0 - c1 * dist.min(axis=0) + row_slack[agent] >= -1e-9)
            if len(cols) == 0:
                return
            if len(cols) < len(agent):
                agent, comps, dist = agent[cols], [c[:, cols] for c in comps], dist[:, cols]
            half = np.multiply(dist, c1)
            np.subtract(c0, half, out=half)  # c0 - c1 dist
            cand = np.take(marg1, agent, axis=1)
            cand += half
            cand = cand > np.take(negthr, agent, axis=1)  # half + marg1 > -|G| |du|, (S, P)
            if not cand.any():
                return
            p, sm = np.divmod(np.flatnonzero(cand.T), S)
            nrm = np.maximum(dist[sm, p], 1e-12)
            a = (comps[0][sm, p] / nrm)[:, None] * Gk[0][sm]
            for k in range(1, len(comps)):
                a = a + (comps[k][sm, p] / nrm)[:, None] * Gk[k][sm]
            out.append((agent[p], sm, sign * a, half[sm, p]))

        # ---- agent-agent: agent i takes r + mc + its own margin and half the predicted distance
        reach = full + margmax
        radius = min(2.0 * float(reach.max(initial=0.0)) + 2 * r + 2 * mc, self.sensing_radius)
        if not self.config.collision_prediction:
            radius = self.sensing_radius
        if N > 1:
            tree = cKDTree(pos)
            self._pos_tree = (pos, tree)  # reused by _blocking_normal for the same positions
            pairs = tree.query_pairs(radius, output_type="ndarray")
        else:
            self._pos_tree = None
            pairs = np.zeros((0, 2), int)
        if len(pairs):
            i, j = pairs[:, 0], pairs[:, 1]
            pc = [np.ascontiguousarray(pos[:, k]) for k in range(d)]
            dp = pc[0][i] - pc[0][j]
            ss = dp * dp
            for k in range(1, d):
                dp = pc[k][i] - pc[k][j]
                ss += dp * dp
            dist0 = np.sqrt(ss)
            unsafe = dist0 < 2 * r
            unsafe_now[i[unsafe]] = True
            unsafe_now[j[unsafe]] = True
            if self.config.collision_prediction:
                # The relative motion bound below is at most full_i + full_j (triangle inequality),
                # so pairs farther apart than reach_i + reach_j + 2r + 2mc cannot pass its test:
                # drop them first (with a rounding allowance), then apply the test itself.
                lim = reach[i] + reach[j] + (2 * r + 2 * mc)
                pre = np.flatnonzero(dist0 <= lim * (1.0 + 1e-9) + 1e-12)
                i, j, dist0 = i[pre], j[pre], dist0[pre]
                # relative motion bound: the pair's relative plan is linear in (x_i - x_j, delta_i - delta_j)
                rel = np.abs(_matmul(x[i] - x[j], E.T)) @ Wg.T + (du_full[i] + du_full[j]) @ Gg.T
                relb = _norm_groups(rel, rel.shape[1])[:, 0]
                keep = np.flatnonzero(dist0 - relb <= 2 * r + 2 * mc + margmax[i] + margmax[j])
                i, j = i[keep], j[keep]
            if len(i):
                # (in-place operations below: fewer fresh temporaries, the same arithmetic)
                dk = []  # (S, P) per axis
                for c in Cd:
                    t = np.take(c, i, axis=1)
                    dk.append(np.subtract(t, np.take(c, j, axis=1), out=t))
                dist = dk[0] * dk[0]
                tmp = np.empty_like(dist)
                for k in range(1, d):
                    dist += np.multiply(dk[k], dk[k], out=tmp)
                np.sqrt(dist, out=dist)
                # certified at the backup point (symmetric: both agents compute the same):
                # h0 = dist - (2r + 2mc + 2 max(marg0_i, marg0_j))
                h0 = np.maximum(np.take(marg0, i, axis=1), np.take(marg0, j, axis=1), out=tmp)
                h0 *= 2
                h0 += 2 * r + 2 * mc
                hmin = np.subtract(dist, h0, out=h0).min(axis=0)
                pair_brake = hmin < 0
                brake[i[pair_brake]] = True
                brake[j[pair_brake]] = True
                np.minimum.at(min_h, i, hmin)
                np.minimum.at(min_h, j, hmin)
                # half = r + mc - 0.5 * dist for both agents
                add_rows(parts, i, dk, dist, r + mc, 0.5, 1.0)
                add_rows(parts, j, dk, dist, r + mc, 0.5, -1.0)

        tt.append(time.perf_counter())
        # ---- walls (static: the agent takes the whole requirement)
        if len(world.walls):
            tabs = self._wall_tables()
            if tabs is None:
                cand = world.candidate_walls(pos[:, :2])  # (N, K)
                wpad = world._walls_padded
                bx0, by0, bx1, by1 = (wpad[:, q][cand] for q in range(4))  # (N, K) box coordinates
            else:  # the same arrays, as rows of per-cell tables
                cells = world.cell_of(pos[:, :2])
                cand = np.take(tabs[2], cells, axis=0)
                bx0, by0, bx1, by1 = (np.take(t, cells, axis=0) for t in tabs[3])
            K = cand.shape[1]
            if self.config.collision_prediction:
                # Superset of the walls kept below (and of those closer than r): the box distance is
                # at least its gap along each axis, so every axis gap must be within the agent's
                # threshold (with a rounding allowance).  The exact test runs on the survivors.
                thr = ((full + (r + mc + margmax)) * (1.0 + 1e-9) + 1e-12)[:, None]
                px, py = pos[:, 0:1], pos[:, 1:2]
                ok = bx0 <= px + thr
                ok &= bx1 >= px - thr
                ok &= by0 <= py + thr
                ok &= by1 >= py - thr
                fi = np.flatnonzero(ok)
            else:
                fi = np.flatnonzero(cand >= 0)
            ai = fi // K
            b0x, b0y, b1x, b1y = bx0.ravel()[fi], by0.ravel()[fi], bx1.ravel()[fi], by1.ravel()[fi]
            pxa, pya = pos[ai, 0], pos[ai, 1]
            # point_box_distance_pairs
            d0 = np.hypot(np.maximum(np.maximum(b0x - pxa, pxa - b1x), 0.0),
                          np.maximum(np.maximum(b0y - pya, pya - b1y), 0.0))
            valid = cand.ravel()[fi] >= 0
            unsafe_now[ai[valid & (d0 < r)]] = True
            if self.config.collision_prediction:
                near = np.flatnonzero(valid & (d0 - full[ai] <= (r + mc + margmax)[ai]))
            else:
                near = np.flatnonzero(valid)
            ai, b0x, b0y, b1x, b1y = ai[near], b0x[near], b0y[near], b1x[near], b1y[near]
            # per-sample work in chunks of agent-wall pairs, in order (the chunk's (S, Q) arrays stay
            # in cache at any swarm size)
            for q0 in range(0, len(ai), self._WALL_CHUNK):
                qs = slice(q0, q0 + self._WALL_CHUNK)
                aq = ai[qs]
                cx, cy = np.take(Cd[0], aq, axis=1), np.take(Cd[1], aq, axis=1)  # (S, Q)
                # offset from the closest box point (point_box_closest), per axis; in place
                ddx = np.clip(cx, b0x[qs], b1x[qs])
                np.subtract(cx, ddx, out=ddx)
                ddy = np.clip(cy, b0y[qs], b1y[qs])
                np.subtract(cy, ddy, out=ddy)
                dist = np.multiply(ddx, ddx, out=cx)
                dist += np.multiply(ddy, ddy, out=cy)
                np.sqrt(dist, out=dist)
                h0 = np.take(marg0, aq, axis=1)
                h0 += r + mc
                hmin = np.subtract(dist, h0, out=h0).min(axis=0)  # dist - (r + mc + marg0)
                brake[aq[hmin < 0]] = True
                np.minimum.at(min_h, aq, hmin)
                # full responsibility: "half" is the whole (r + mc) - distance
                add_rows(parts, aq, (ddx, ddy), dist, r + mc, 1.0, 1.0)
        tt.append(time.perf_counter())
        m = model.input_dim
        scale_idx = np.zeros(N, dtype=np.int64)
        if parts:
            ra = np.concatenate([p[0] for p in parts])
            rs = np.concatenate([p[1] for p in parts])
            rA = np.concatenate([p[2] for p in parts])
            rh = np.concatenate([p[3] for p in parts])
            if len(ra):
                # trust region: the largest scale whose rows all admit delta = 0, i.e. for every row
                # half + margin(scale) <= 0.  Reduce rows to (agent, sample) maxima first.
                key = ra * S + rs
                hmax = np.full(N * S, -np.inf)
                np.maximum.at(hmax, key, rh)
                # Only (agent, sample) pairs with rows enter the maximum (elsewhere hmax = -inf), and
                # only agents with rows can need a scale below 1.
                uk = np.flatnonzero(hmax > -np.inf)  # agent-major
                ka, ks = np.divmod(uk, S)
                need = hmax[uk] + marg_at(ka, ks)  # (n_sc, K): per (agent, sample), max over rows
                if self._SCALES_DECREASING:
                    # margins shrink with the scale, so the scales that fail form a leading run: the
                    # agent's index is the longest run over its samples (argmax of "all samples ok")
                    run = np.minimum(np.count_nonzero(~(need <= 0.0), axis=0), len(self.SCALES) - 1)
                    np.maximum.at(scale_idx, ka, run)
                else:
                    first = np.flatnonzero(np.concatenate(([True], ka[1:] != ka[:-1])))
                    ok = np.maximum.reduceat(need, first, axis=1) <= 0.0  # (n_sc, n_ua)
                    ok[-1] = True  # scale 0 (delta = 0): only the brake rule decides
                    scale_idx[ka[first]] = np.argmax(ok, axis=0)
                # Rows use the full-scale requirement clipped at "no worse than the backup plan"
                # (b <= 0).  That is stricter than the chosen scale needs (b(scale) <= min(b(1), 0)),
                # so it is sound, keeps delta = 0 feasible, and stops agents from pushing into the
                # smaller-scale margins (which would shrink their trust region until they freeze).
                rb = np.minimum(rh + marg1[rs, ra], 0.0)
            else:
                rb = np.zeros(0)
        else:
            ra, rA, rb = np.zeros(0, np.int64), np.zeros((0, m)), np.zeros(0)
        scale = self.SCALES[scale_idx]
        tt.append(time.perf_counter())
        self._section_times = dict(zip(("margins", "pairs", "walls", "rows"), np.diff(tt)))
        return (ra, rA, rb), scale, brake, unsafe_now, min_h

    def _wall_tables(self):
        """Per grid cell of the world's wall index, the candidate walls and their box coordinates
        ((G, K) arrays: ``world._walls_padded[world._index]``), so that a swarm's candidates are
        row gathers.  Valid while ``candidate_walls(xy)`` is ``_index[cell_of(xy)]``, which is
        checked once per world on the cell centres and random points; None otherwise."""
        world = self.world
        index, wpad = getattr(world, "_index", None), getattr(world, "_walls_padded", None)
        tabs = self.__dict__.get("_wall_tab_cache")
        if tabs is not None and tabs[0] is index and tabs[1] is wpad:
            return tabs if tabs[2] is not None else None
        tabs = (index, wpad, None, None)
        if isinstance(index, np.ndarray) and isinstance(wpad, np.ndarray) and hasattr(world, "cell_of"):
            rng = np.random.default_rng(0)
            pts = rng.uniform(-0.1 * world.size, 1.1 * world.size, (256, 2))
            pts = np.concatenate([pts, np.asarray(getattr(world, "cell_centres", np.zeros((0, 2))), dtype=float)])
            try:
                same = np.array_equal(world.candidate_walls(pts), index[world.cell_of(pts)])
            except Exception:  # pragma: no cover - a world without this structure
                same = False
            if same:
                tabs = (index, wpad, index, tuple(np.ascontiguousarray(wpad[index, q]) for q in range(4)))
        self._wall_tab_cache = tabs
        return tabs if tabs[2] is not None else None

    # ------------------------------------------------------------------ solvers
    def _solve_aggregated(self, delta, delta_des, L, U, rows, trig):
        """Closed-form MPC-ICBF on the log-sum-exp aggregate, then the exact check; the few agents
        that still violate an original constraint get the exact QP."""
        cfg = self.config
        ra, rA, rb = rows
        sel = trig[ra]
        ra_t, rA_t, rb_t = ra[sel], rA[sel], rb[sel]
        agents = np.nonzero(trig)[0]
        local = np.full(len(delta), -1)
        local[agents] = np.arange(len(agents))
        li = local[ra_t]
        order = np.argsort(li, kind="stable")
        li, rA_t, rb_t = li[order], rA_t[order], rb_t[order]
        starts = np.searchsorted(li, np.arange(len(agents)))
        dk = delta[agents].copy()
        dd, Lk, Uk = delta_des[agents], L[agents], U[agents]
        beta = cfg.beta
        m = dk.shape[1]
        if all(v.dtype == np.float64 for v in (dk, dd, Lk, Uk, rA_t, rb_t)) and _einsum_lanes_match(m):
            # Component-major iterate xk (m, T): the same operations as the loop in the else branch
            # (np.einsum's products and summation order, see _dot_lanes; project_halfspace_box's
            # constant parts computed once), without (R, m) gathers and 3-element inner loops.
            rAT = np.ascontiguousarray(rA_t.T)
            dT, loT, hiT = (np.ascontiguousarray(v.T) for v in (dd, Lk, Uk))
            x0T = np.clip(dT, loT, hiT)
            kc = np.stack([loT - dT, hiT - dT])
            xk = np.ascontiguousarray(dk.T)

            def gval(xk):  # np.einsum("ij,ij->i", rA_t, dk[li]) - rb_t
                return _dot_lanes(list(rAT * xk[:, li])) - rb_t

            with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
                for _ in range(max(1, cfg.sqp_iterations)):
                    g = gval(xk)
                    gmin = np.minimum.reduceat(g, starts)
                    e = np.exp(-beta * (g - gmin[li]))
                    ssum = np.add.reduceat(e, starts)
                    soft = gmin - np.log(ssum) / beta
                    w = e / ssum[li]
                    aT = np.add.reduceat(rAT * w, starts, axis=1)  # grad, (m, T)
                    # softmin(delta) ~ soft + grad.(delta - dk) >= 0
                    bb = _dot_lanes(list(aT * xk)) - soft
                    xk, _ = _project_core(dT, loT, hiT, x0T, kc, aT, bb)
            dk = np.ascontiguousarray(xk.T)
            g = gval(xk)
        else:
            for _ in range(max(1, cfg.sqp_iterations)):
                g = np.einsum("ij,ij->i", rA_t, dk[li]) - rb_t
                gmin = np.minimum.reduceat(g, starts)
                e = np.exp(-beta * (g - gmin[li]))
                ssum = np.add.reduceat(e, starts)
                soft = gmin - np.log(ssum) / beta
                w = e / ssum[li]
                grad = np.add.reduceat(w[:, None] * rA_t, starts)
                # softmin(delta) ~ soft + grad.(delta - dk) >= 0
                bb = np.einsum("ij,ij->i", grad, dk) - soft
                dk, _ = project_halfspace_box(dd, grad, bb, Lk, Uk)
            g = np.einsum("ij,ij->i", rA_t, dk[li]) - rb_t
        fail = np.minimum.reduceat(g, starts) < -cfg.feasibility_tolerance
        delta = delta.copy()
        delta[agents] = dk
        exact = np.zeros(len(delta), dtype=bool)
        if fail.any():
            which = np.zeros(len(delta), dtype=bool)
            which[agents[fail]] = True
            delta, exact = self._solve_exact(delta, delta_des, L, U, rows, which, cfg.fallback_qp_solver)
        return delta, exact

    def _solve_exact(self, delta, delta_des, L, U, rows, which, solver: str):
        """Exact per-constraint QP for the agents in ``which``: one solver call per agent (a Python
        loop, used for the few agents that need it, or for every triggered agent in 'nn+mpc' mode).

        The loop body is only the solver call: the rows are gathered agent-major once (each call
        gets contiguous slices), DAQP is called directly with its bound arrays built in one batch,
        and the check of the answers (clip to the box, every row within the tolerance) is batched.
        Same decisions as ``solve_qp_exact`` + per-agent check; the rare failures take that path."""
        cfg = self.config
        ra, rA, rb = rows
        agents = np.nonzero(which)[0]
        delta = delta.copy()
        exact = np.zeros(len(delta), dtype=bool)
        T = len(agents)
        if T == 0:
            return delta, exact
        m = delta.shape[1]
        local = np.full(len(delta), -1, dtype=np.int64)
        local[agents] = np.arange(T)
        li = local[ra]
        sel = li >= 0
        li = li[sel]
        order = np.argsort(li, kind="stable")  # agent-major, original row order within an agent
        li = li[order]
        rA_s = np.ascontiguousarray(rA[sel][order], dtype=float)
        rb_s = np.ascontiguousarray(rb[sel][order], dtype=float)
        cnt = np.bincount(li, minlength=T)
        starts = np.zeros(T + 1, dtype=np.int64)
        np.cumsum(cnt, out=starts[1:])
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
            bl[rpos], bu[rpos] = rb_s, 1e30
            f = -dd
            H = np.eye(m)
            sense = np.zeros(m + int(cnt.max(initial=0)), dtype=np.int32)
            solve = daqp.solve
            for t in range(T):
                o0, o1 = off[t], off[t + 1]
                x, _, flag, _ = solve(H, f[t], rA_s[starts[t]:starts[t + 1]], bu[o0:o1], bl[o0:o1], sense[:o1 - o0])
                if flag == 1:
                    X[t] = x
        ok = np.isfinite(X).all(axis=1)
        for t in np.nonzero(~ok)[0]:  # other solvers, and DAQP failures: the general path
            s0, s1 = starts[t], starts[t + 1]
            x = solve_qp_exact(dd[t], rA_s[s0:s1], rb_s[s0:s1], Lk[t], Uk[t], solver)
            if x is not None and np.all(np.isfinite(x)):
                X[t] = x
                ok[t] = True
        X = np.clip(np.where(ok[:, None], X, 0.0), Lk, Uk)
        g = np.einsum("ij,ij->i", rA_s, X[li]) - rb_s
        ok &= np.bincount(li, weights=~(g >= -cfg.feasibility_tolerance), minlength=T) == 0
        for t in np.nonzero(~ok)[0]:
            # solver failed or returned an infeasible point: scale the best point towards
            # delta = 0 (always feasible) until every constraint holds
            s0, s1 = starts[t], starts[t + 1]
            X[t] = self._scale_to_feasible(np.clip(dd[t], Lk[t], Uk[t]), rA_s[s0:s1], rb_s[s0:s1])
        delta[agents] = X
        exact[agents] = True
        return delta, exact

    @staticmethod
    def _scale_to_feasible(x, A, b):
        """Largest theta in [0, 1] with A (theta x) >= b (b <= 0 so theta = 0 always works)."""
        ax = A @ x
        with np.errstate(divide="ignore", invalid="ignore"):
            lim = np.where(ax < b, b / ax, np.inf)
        theta = float(np.clip(np.min(lim, initial=1.0), 0.0, 1.0))
        return theta * x * (1 - 1e-12)

    # ------------------------------------------------------------------ deadlock momentum
    def _momentum_offset(self, x):
        """Input offset from the momentum state: the agent is steered along -w (K_v (-w))."""
        model = self.model
        if not np.any(self._w):
            return 0.0
        v_ref = -self._w
        zero = np.zeros_like(v_ref)
        return model.velocity_command(v_ref, x) - model.velocity_command(zero, x)

    def _update_momentum(self, x, rep, goals):
        """w_t = gamma w_{t-1} + eta grad_x c for agents stuck away from their goal (speed below eps
        for momentum_window steps while the filter modifies their command); w decays otherwise.

        grad_x c is taken as minus the unit direction that lets the agent progress: the component of
        its goal direction tangent to the blocking constraint, or, when the blockage is head-on
        (tangent ~ 0), the blocking normal turned by +90 degrees about z (everyone turns the same
        way, which breaks symmetric deadlocks).
        """
        cfg, model = self.config, self.model
        N = len(x)
        d = model.pos_dim
        speed = np.linalg.norm(model.velocity(x), axis=1)
        pos = model.position(x)
        if goals is not None:
            far = np.linalg.norm(pos - goals, axis=1) > self.reach_tolerance
        else:
            far = np.ones(N, dtype=bool)
        stuck_now = (speed < cfg.momentum_eps) & far & rep["modified"]
        self._stuck = np.where(stuck_now, self._stuck + 1, 0)
        active = self._stuck >= cfg.momentum_window
        self._w *= cfg.momentum_gamma
        if active.any() and goals is not None:
            # blocking normal in the plane: the constraint-weighted mean of the rows' position normals,
            # approximated by the correction direction projected on the xy plane
            goal_dir = goals - pos
            if d == 3:
                goal_dir[:, 2] = 0.0
            gn = np.linalg.norm(goal_dir, axis=1, keepdims=True)
            goal_dir = goal_dir / np.maximum(gn, 1e-12)
            nrm = self._blocking_normal(x, active)
            tang = goal_dir - np.einsum("ij,ij->i", goal_dir, nrm)[:, None] * nrm
            tn = np.linalg.norm(tang, axis=1, keepdims=True)
            turn = np.zeros_like(nrm)
            turn[:, 0], turn[:, 1] = -nrm[:, 1], nrm[:, 0]
            # right-hand rule blended with the tangential progress direction: symmetric jams
            # (head-on pairs, antipodal swaps) turn into a roundabout instead of a standoff
            direction = tang + turn
            direction /= np.maximum(np.linalg.norm(direction, axis=1, keepdims=True), 1e-12)
            grad = -direction
            self._w[active] += cfg.momentum_eta * grad[active]
        # keep the momentum within the speed envelope
        wn = np.linalg.norm(self._w, axis=1, keepdims=True)
        self._w *= np.minimum(1.0, model.v_max / np.maximum(wn, 1e-12))
        return active

    def _blocking_normal(self, x, active):
        """Unit xy direction from the nearest neighbouring agent or wall towards the agent."""
        model, world = self.model, self.world
        pos = model.position(x)
        N, d = pos.shape
        nrm = np.zeros((N, d))
        idx = np.nonzero(active)[0]
        if len(idx) == 0:
            return nrm
        cached = self.__dict__.get("_pos_tree")
        if cached is not None and cached[0].shape == pos.shape and np.array_equal(cached[0], pos):
            tree = cached[1]  # built by _constraints this step
        else:
            tree = cKDTree(pos)
        dd, jj = tree.query(pos[idx], k=min(2, N))
        dd = np.atleast_2d(dd)
        jj = np.atleast_2d(jj)
        away = np.zeros((len(idx), d))
        if N > 1:
            away = pos[idx] - pos[jj[:, 1]]
            dist_a = dd[:, 1]
        else:
            dist_a = np.full(len(idx), np.inf)
        wd, wp, _ = world.nearest_walls(pos[idx, :2], 1)
        wall_closer = wd[:, 0] < dist_a
        away_w = np.zeros_like(away)
        away_w[:, :2] = pos[idx, :2] - wp[:, 0]
        away = np.where(wall_closer[:, None], away_w, away)
        if d == 3:
            away[:, 2] = 0.0
        nrm[idx] = away / np.maximum(np.linalg.norm(away, axis=1, keepdims=True), 1e-12)
        return nrm
