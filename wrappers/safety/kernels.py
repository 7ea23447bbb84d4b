"""Compiled (numba) kernels for the filter's per-sample loops, and the switch between them and numpy.

The numpy path (``rows.py``, ``solvers.py``) works on whole (S, P) arrays: a few dozen array calls
per section, each with its temporaries.  These kernels do the same arithmetic one pair (or
agent-wall pair, or triggered agent) at a time, in the same order of operations, so the rows,
barriers and commands agree with the numpy path to rounding (tests/test_kernels.py checks 1e-12;
the pruning tests are the same inequalities, evaluated on the same numbers).

Selection: ``FilterConfig(kernels="auto" | "numba" | "numpy")``; "auto" uses numba when it imports
and the environment variable ``MAICBF_KERNELS`` is not ``numpy``.  The kernels run on the calling
thread (no ``parallel=True``: the machine's cores are shared, and a serial loop is deterministic).
They are compiled on first use and cached on disk (``cache=True``), so only the first process
after an install pays the compile (a few seconds); ``warm_up()`` triggers it explicitly.
"""

from __future__ import annotations

import math
import os

import numpy as np

try:  # numba is a core dependency, but the numpy path must work (and be testable) without it
    import numba as _nb
except ImportError:  # pragma: no cover - exercised only where numba is missing
    _nb = None

__all__ = ["available", "resolve", "pair_rows", "wall_rows", "sqp_aggregated", "warm_up"]

KERNEL_CHOICES = ("auto", "numba", "numpy")


def available() -> bool:
    return _nb is not None


def resolve(choice: str) -> bool:
    """True when the compiled kernels are to be used for ``FilterConfig.kernels == choice``."""
    if choice == "numpy":
        return False
    if choice == "numba":
        if _nb is None:
            raise ValueError("FilterConfig(kernels='numba'): numba is not installed (pip install numba)")
        return True
    return _nb is not None and os.environ.get("MAICBF_KERNELS", "").strip().lower() != "numpy"


def _jit(fn):
    if _nb is None:
        return fn
    # error_model="numpy": x / 0 gives inf/nan as in numpy (the projection relies on it), no exception
    return _nb.njit(cache=True, nogil=True, error_model="numpy")(fn)


# ---------------------------------------------------------------------------------- agent pairs
@_jit
def _pair_kernel(ii, jj, pnow, x, du, reach_w, widest, E, Wenv, Ginp, predict, r, r2mc, pos, zero, full, neg_reach,
                 row_slack, gain, c0, brake, unsafe, min_barrier, ra, rs, rn, rh, na, ns, nn, nh):
    """Rows of the candidate pairs (ii[p], jj[p]) (the numpy path's ``_pair_rows`` from the pair
    list on); ``pnow`` (N, d) positions now; agent-major plan arrays: ``pos`` (N, d S) sample
    positions (axis-major columns), ``zero`` / ``full`` / ``neg_reach`` (N, S); ``gain`` (d, S, m).

    Per pair: the distance now (closer than 2r: unsafe), and with ``predict`` the two pruning tests
    (the triangle-inequality superset, then the relative motion bound |(x_i - x_j) E^T| Wenv^T +
    (du_i + du_j) Ginp^T).  For each kept pair and sample: dist = |p_i - p_j|, the certified
    barrier dist - (2r + 2mc + 2 max(zero margins)) (brake if < 0 anywhere), and a row for each
    agent where half = c0 - dist / 2 plus the margin can exceed the least a . delta in the box
    (``_RowCollector.add``).  Rows of agent i go to (ra, rs, rn, rh), of agent j to (na, ns, nn,
    nh); returns both counts."""
    d, S, m = gain.shape
    n = x.shape[1]
    q = E.shape[0]
    P = len(ii)
    off = np.empty((d, S))
    dist = np.empty(S)
    y = np.empty(q)
    rel = np.empty(d)
    ki = 0
    kj = 0
    for p in range(P):
        i = ii[p]
        j = jj[p]
        o = pnow[i, 0] - pnow[j, 0]
        ss = o * o
        for k in range(1, d):
            o = pnow[i, k] - pnow[j, k]
            ss += o * o
        dist0 = math.sqrt(ss)
        if dist0 < 2 * r:
            unsafe[i] = True
            unsafe[j] = True
        if predict:
            lim = reach_w[i] + reach_w[j] + r2mc
            if not (dist0 <= lim * (1.0 + 1e-9) + 1e-12):
                continue
            for e in range(q):
                acc = 0.0
                for c in range(n):
                    acc += (x[i, c] - x[j, c]) * E[e, c]
                y[e] = abs(acc)
            for k in range(d):
                acc = 0.0
                for e in range(q):
                    acc += y[e] * Wenv[k, e]
                acc2 = 0.0
                for c in range(du.shape[1]):
                    acc2 += (du[i, c] + du[j, c]) * Ginp[k, c]
                rel[k] = acc + acc2
            ss = rel[0] * rel[0]
            for k in range(1, d):
                ss += rel[k] * rel[k]
            if not (dist0 - math.sqrt(ss) <= r2mc + widest[i] + widest[j]):
                continue
        hmin = np.inf
        dmin = np.inf
        for s in range(S):
            o = pos[i, s] - pos[j, s]
            off[0, s] = o
            ss = o * o
            for k in range(1, d):
                o = pos[i, k * S + s] - pos[j, k * S + s]
                off[k, s] = o
                ss += o * o
            dd = math.sqrt(ss)
            dist[s] = dd
            if dd < dmin:
                dmin = dd
            zi = zero[i, s]
            zj = zero[j, s]
            h0 = (zi if zi >= zj else zj) * 2.0 + r2mc
            h = dd - h0
            if h < hmin:
                hmin = h
        if hmin < 0:
            brake[i] = True
            brake[j] = True
        if hmin < min_barrier[i]:
            min_barrier[i] = hmin
        if hmin < min_barrier[j]:
            min_barrier[j] = hmin
        base = c0 - 0.5 * dmin
        take_i = base + row_slack[i] >= -1e-9
        take_j = base + row_slack[j] >= -1e-9
        if not (take_i or take_j):
            continue
        for s in range(S):
            half = c0 - dist[s] * 0.5
            ci = take_i and (full[i, s] + half > neg_reach[i, s])
            cj = take_j and (full[j, s] + half > neg_reach[j, s])
            if not (ci or cj):
                continue
            nrm = max(dist[s], 1e-12)
            for c in range(m):
                a = (off[0, s] / nrm) * gain[0, s, c]
                for k in range(1, d):
                    a = a + (off[k, s] / nrm) * gain[k, s, c]
                if ci:
                    rn[ki, c] = a
                if cj:
                    nn[kj, c] = -a
            if ci:
                ra[ki] = i
                rs[ki] = s
                rh[ki] = half
                ki += 1
            if cj:
                na[kj] = j
                ns[kj] = s
                nh[kj] = half
                kj += 1
    return ki, kj


def pair_rows(i, j, pnow, x, du, reach_w, widest, model, predict, r, mc, tol, positions, zero, full, neg_reach,
              row_slack, gain, brake, unsafe, min_barrier):
    """Pair rows for the candidate pairs (i, j): updates ``brake``, ``unsafe`` and ``min_barrier``
    in place and returns the two row parts (agent i's, then agent j's), each (agent, sample,
    normal, half), in the numpy path's order (pair-major, sample-minor)."""
    P, S = len(i), zero.shape[1]
    m = gain.shape[2]
    # rows need a pair that survives pruning: at most P S per side, usually far fewer
    cap = P * S
    bufs = [(np.empty(cap, np.int64), np.empty(cap, np.int64), np.empty((cap, m)), np.empty(cap)) for _ in range(2)]
    E, W, G = (np.ascontiguousarray(v, dtype=np.float64) for v in (model.envelope_matrix, model.disp_env_gain,
                                                                     model.disp_input_gain))
    ki, kj = _pair_kernel(i, j, pnow, x, du, reach_w, widest, E, W, G, predict, r, 2 * r + 2 * mc, positions, zero,
                          full, neg_reach,
                          row_slack, gain, r + mc + tol, brake, unsafe, min_barrier, *bufs[0], *bufs[1])
    return [tuple(b[:k] for b in buf) for buf, k in zip(bufs, (ki, kj))]


# ---------------------------------------------------------------------------------- walls
@_jit
def _wall_kernel(px, py, cells, grid, x0, y0, x1, y1, thr, near_lim, predict, r, pos, zero, full, neg_reach,
                 row_slack, gain, rmc, c0, brake, unsafe, min_barrier, ra, rs, rn, rh):
    """Rows of every agent against its candidate walls (the numpy path's ``_wall_rows``): per
    candidate the axis-gap superset test, the exact point-box distance and the reach test, then per
    sample the clearance to the box, the certified barrier and the rows (half = c0 - distance)."""
    N = len(px)
    K = grid.shape[1]
    S = zero.shape[1]
    m = gain.shape[2]
    ddx = np.empty(S)
    ddy = np.empty(S)
    dist = np.empty(S)
    kr = 0
    for a in range(N):
        cell = cells[a]
        pxa = px[a]
        pya = py[a]
        for q in range(K):
            w = grid[cell, q]
            bx0 = x0[cell, q]
            by0 = y0[cell, q]
            bx1 = x1[cell, q]
            by1 = y1[cell, q]
            if predict:
                t = thr[a]
                if not (bx0 <= pxa + t and bx1 >= pxa - t and by0 <= pya + t and by1 >= pya - t):
                    continue
            elif w < 0:
                continue
            if w < 0:
                continue
            gx = max(max(bx0 - pxa, pxa - bx1), 0.0)
            gy = max(max(by0 - pya, pya - by1), 0.0)
            d0 = math.hypot(gx, gy)
            if d0 < r:
                unsafe[a] = True
            if predict and not (d0 - near_lim[a, 0] <= near_lim[a, 1]):
                continue
            hmin = np.inf
            dmin = np.inf
            for s in range(S):
                cx = pos[a, s]
                cy = pos[a, S + s]
                ex = cx - min(max(cx, bx0), bx1)
                ey = cy - min(max(cy, by0), by1)
                ddx[s] = ex
                ddy[s] = ey
                dd = math.sqrt(ex * ex + ey * ey)
                dist[s] = dd
                if dd < dmin:
                    dmin = dd
                h = dd - (zero[a, s] + rmc)
                if h < hmin:
                    hmin = h
            if hmin < 0:
                brake[a] = True
            if hmin < min_barrier[a]:
                min_barrier[a] = hmin
            if not (c0 - dmin + row_slack[a] >= -1e-9):
                continue
            for s in range(S):
                half = c0 - dist[s]
                if not (full[a, s] + half > neg_reach[a, s]):
                    continue
                nrm = max(dist[s], 1e-12)
                for c in range(m):
                    rn[kr, c] = (ddx[s] / nrm) * gain[0, s, c] + (ddy[s] / nrm) * gain[1, s, c]
                ra[kr] = a
                rs[kr] = s
                rh[kr] = half
                kr += 1
                if kr == len(ra):  # buffer full: the caller grows it and calls again
                    return kr, a, q
    return kr, N, 0


def wall_rows(px, py, cells, tabs, thr, near_lim, predict, r, mc, tol, positions, zero, full, neg_reach,
              row_slack, gain, brake, unsafe, min_barrier):
    """Wall rows for every agent: updates brake / unsafe / min_barrier in place, returns the row
    part (agent, sample, normal, half) in the numpy path's order (agent-major, wall, sample)."""
    N, S, m = len(px), zero.shape[1], gain.shape[2]
    cap = max(1024, 4 * N * S)
    while True:
        ra, rs, rh = np.empty(cap, np.int64), np.empty(cap, np.int64), np.empty(cap)
        rn = np.empty((cap, m))
        # work on copies of the flags: a call stopped by a full buffer is redone from scratch
        b, u, mb = brake.copy(), unsafe.copy(), min_barrier.copy()
        k, stop, _ = _wall_kernel(px, py, cells, tabs.grid, tabs.x0, tabs.y0, tabs.x1, tabs.y1, thr, near_lim,
                                  predict, r, positions, zero, full, neg_reach, row_slack, gain, r + mc, r + mc + tol,
                                  b, u, mb, ra, rs, rn, rh)
        if stop == N:
            brake[:], unsafe[:], min_barrier[:] = b, u, mb
            return ra[:k], rs[:k], rn[:k], rh[:k]
        cap *= 4


# ---------------------------------------------------------------------------------- floor / ceiling
@_jit
def _plane_kernel(ai, pos, axis, height, sign, zero, full, neg_reach, row_slack, gain, rmc, c0, brake, min_barrier,
                  ra, rs, rn, rh):
    """Rows for the plane z = 0 (sign +1: distance = z(s)) or z = height (sign -1: height - z(s))
    for the agents ``ai`` (the numpy path's ``_altitude_rows`` / ``_RowCollector.add_plane``)."""
    S = zero.shape[1]
    m = gain.shape[2]
    kr = 0
    for p in range(len(ai)):
        a = ai[p]
        hmin = np.inf
        dmin = np.inf
        for s in range(S):
            zs = pos[a, axis * S + s]
            dd = zs if sign > 0 else height - zs
            if dd < dmin:
                dmin = dd
            h = dd - (zero[a, s] + rmc)
            if h < hmin:
                hmin = h
        if hmin < 0:
            brake[a] = True
        if hmin < min_barrier[a]:
            min_barrier[a] = hmin
        if not (c0 - dmin + row_slack[a] >= -1e-9):
            continue
        for s in range(S):
            zs = pos[a, axis * S + s]
            dd = zs if sign > 0 else height - zs
            half = c0 - dd
            if not (full[a, s] + half > neg_reach[a, s]):
                continue
            for c in range(m):
                rn[kr, c] = sign * gain[axis, s, c]
            ra[kr] = a
            rs[kr] = s
            rh[kr] = half
            kr += 1
    return kr


def plane_rows(ai, positions, axis, height, sign, zero, full, neg_reach, row_slack, gain, rmc, c0, brake,
               min_barrier):
    """Floor (sign +1) or ceiling (sign -1) rows of the agents ``ai``: (agent, sample, normal, half)."""
    cap, m = len(ai) * zero.shape[1], gain.shape[2]
    ra, rs, rh, rn = np.empty(cap, np.int64), np.empty(cap, np.int64), np.empty(cap), np.empty((cap, m))
    k = _plane_kernel(ai, positions, axis, float(height), float(sign), zero, full, neg_reach, row_slack, gain, rmc, c0,
                      brake, min_barrier, ra, rs, rn, rh)
    return ra[:k], rs[:k], rn[:k], rh[:k]


# ---------------------------------------------------------------------------------- trust region
@_jit
def _trust_kernel(agent, sample, half, full, mz, md, gs, gd, gap_all, scales, half_max, scale_idx, bound):
    """``ConstraintBuilder._trust_region`` after the concatenation: per (agent, sample) the largest
    half; per agent the number of trust scales whose margins fail some of its (agent, sample)
    maxima (capped at the last scale); the rows' bounds min(half + full-scale margin, 0)."""
    N, S = full.shape
    C = len(scales)
    for r in range(len(agent)):
        k = agent[r] * S + sample[r]
        if half[r] > half_max[k]:
            half_max[k] = half[r]
    for a in range(N):
        for s in range(S):
            hm = half_max[a * S + s]
            if hm == -np.inf:
                continue
            cnt = 0
            for c in range(C):
                sc = scales[c]
                mm = mz[a, s] + md[a, s] * sc
                mm = min(mm, min(gap_all[s], gs[a, s] + gd[a, s] * sc))
                if not (hm + mm <= 0.0):
                    cnt += 1
            run = min(cnt, C - 1)
            if run > scale_idx[a]:
                scale_idx[a] = run
    for r in range(len(agent)):
        bound[r] = min(half[r] + full[agent[r], sample[r]], 0.0)


def trust_region(agent, sample, half, full, mz, md, gs, gd, gap_all, scales):
    """(bound (R,), scale index (N,)) of the rows; plan arrays agent-major (N, S)."""
    N, S = full.shape
    half_max = np.full(N * S, -np.inf)
    scale_idx = np.zeros(N, np.int64)
    bound = np.empty(len(agent))
    _trust_kernel(agent, sample, half, full, mz, md, gs, gd, gap_all, scales, half_max, scale_idx, bound)
    return bound, scale_idx


# ---------------------------------------------------------------------------------- plan margins
def sparse_columns(M):
    """(ptr, rows, vals) of the exact non-zeros of each column of M (k, c): column c's entries are
    rows[ptr[c]:ptr[c+1]] (ascending), vals likewise.  The plan maps of decoupled per-axis dynamics
    are mostly zeros (2/3 to 3/4 of the entries); skipping exact zeros changes no sum."""
    M = np.asarray(M, dtype=np.float64)
    nz = M != 0.0
    ptr = np.zeros(M.shape[1] + 1, dtype=np.int64)
    np.cumsum(nz.sum(axis=0), out=ptr[1:])
    cols, rows = np.nonzero(nz.T)  # column-major order, rows ascending within a column
    return ptr, rows.astype(np.int64), np.ascontiguousarray(M[rows, cols])


@_jit
def _spdot(v, ptr, rows, vals, c):
    acc = 0.0
    for t in range(ptr[c], ptr[c + 1]):
        acc += v[rows[t]] * vals[t]
    return acc


@_jit
def _margins_kernel(x, du, xp, xr, xv, dp, dr, dv, ep, er, ev, gp, gr, gv, gap_motion, d, S, q, pos, full, zero,
                    mz_out, md_out, gs_out, gd_out):
    """The margins of ``BackupPlan.margins``, agent by agent, straight from x (N, n) and du (N, m):
    the columns of x [P_axis | E_env | E^T] and du [|E A^(tau-1) B| | gap deviation gain] (sparse,
    ``sparse_columns``: no (N, 117) product is written and read back), per sample the motion bound
    after it at delta = 0 (|E A^tau x| through the displacement gains, sparse too) and its full-box
    extra, the gap bounds, and their combinations at scale 1 and 0; the sample positions agent-major."""
    N = x.shape[0]
    dS = d * S
    Sq = S * q
    env = np.empty(q)
    slack = np.empty(q)
    y = np.empty(q)
    for a in range(N):
        xa = x[a]
        da = du[a]
        for c in range(dS):
            pos[a, c] = _spdot(xa, xp, xr, xv, c)
        for e in range(q):
            y[e] = abs(_spdot(xa, xp, xr, xv, dS + Sq + e))
        for s in range(S):
            for e in range(q):
                env[e] = abs(_spdot(xa, xp, xr, xv, dS + s * q + e))
                slack[e] = _spdot(da, dp, dr, dv, s * q + e)
            ss = 0.0
            tt = 0.0
            for k in range(d):
                v = _spdot(env, ep, er, ev, k)
                w = _spdot(slack, ep, er, ev, k)
                ss += v * v
                tt += w * w
            mz = math.sqrt(ss)
            md = math.sqrt(tt)
            mz_out[a, s] = mz
            md_out[a, s] = md
            m1 = mz + md
            m0 = mz
            if s < S - 1:
                ss = 0.0
                tt = 0.0
                for k in range(d):
                    v = _spdot(y, gp, gr, gv, s * d + k)
                    ss += v * v
                    w = _spdot(da, dp, dr, dv, Sq + s * d + k)
                    tt += w * w
                gs = math.sqrt(ss)
                gd = math.sqrt(tt)
                gs_out[a, s] = gs
                gd_out[a, s] = gd
                m1 = min(m1, min(gap_motion[s], gs + gd))
                m0 = min(m0, min(gap_motion[s], gs))
            else:
                gs_out[a, s] = np.inf
                gd_out[a, s] = 0.0
            full[a, s] = m1
            zero[a, s] = m0


def margins(x, du, Mx, Md, EG, GSG, gap_motion, d, S, q):
    """(pos (N, d S), full, zero, mz, md, gs, gd (N, S) each) for states x (N, n) and deviation
    boxes du (N, m); Mx, Md, EG, GSG: the maps as ``sparse_columns`` triples (see the kernel)."""
    N = x.shape[0]
    pos = np.empty((N, d * S))
    out = [np.empty((N, S)) for _ in range(6)]
    _margins_kernel(np.ascontiguousarray(x, dtype=np.float64), np.ascontiguousarray(du, dtype=np.float64), *Mx, *Md,
                    *EG, *GSG, gap_motion, d, S, q, pos, *out)
    return (pos, *out)


# ---------------------------------------------------------------------------------- row check
@_jit
def _violated_kernel(agent, normal, bound, delta, tol, out):
    m = normal.shape[1]
    prod = np.empty(m)
    for r in range(len(agent)):
        a = agent[r]
        for c in range(m):
            prod[c] = normal[r, c] * delta[a, c]
        if _lanes(prod) - bound[r] < -tol:
            out[a] = True


def rows_violated(rows, delta, tolerance):
    """``ConstraintRows.violated``: (N,) bool, agents with a row a . delta - b < -tolerance (the
    same products and sums, in the same order, as its einsum)."""
    out = np.zeros(len(delta), dtype=bool)
    _violated_kernel(rows.agent, rows.normal, rows.bound, np.ascontiguousarray(delta, dtype=np.float64),
                     float(tolerance), out)
    return out


# ---------------------------------------------------------------------------------- the SQP
@_jit
def _lanes(v):
    """Sum of v's entries in two lanes (even and odd terms, added last): ``numerics.sum_lanes``."""
    ev = v[0]
    for k in range(2, len(v), 2):
        ev = ev + v[k]
    if len(v) == 1:
        return ev
    od = v[1]
    for k in range(3, len(v), 2):
        od = od + v[k]
    return ev + od


@_jit
def _project(dv, lo, hi, a, b, out, prod, kinks, phis):
    """min ||x - dv||^2 s.t. a.x >= b, lo <= x <= hi, into ``out`` (``_ComponentBox.project`` for
    one agent: phi at every kink, the crossing segment, linear interpolation).  Returns feasible."""
    m = len(dv)
    for c in range(m):
        out[c] = min(max(dv[c], lo[c]), hi[c])
        prod[c] = a[c] * out[c]
    phi0 = _lanes(prod)
    if phi0 >= b:
        return True
    last = 0.0
    first = True
    for q in range(2 * m):
        c = q % m
        num = (lo[c] - dv[c]) if q < m else (hi[c] - dv[c])
        kk = num / a[c]
        if np.isfinite(kk) and kk > 0:
            kinks[q] = kk
            if first or kk > last:
                last = kk
                first = False
        else:
            kinks[q] = np.nan
    feasible = False
    l1 = np.inf
    p1 = np.inf
    l0 = -np.inf
    p0 = -np.inf
    for q in range(2 * m):
        kk = kinks[q]
        if not (kk == kk):  # invalid kink: the largest valid one (or 0)
            kk = last
            kinks[q] = kk
        for c in range(m):
            xc = kk * a[c] + dv[c]
            xc = min(max(xc, lo[c]), hi[c])
            prod[c] = xc * a[c]
        ph = _lanes(prod)
        phis[q] = ph
        if ph >= b:
            feasible = True
            if kk < l1:
                l1 = kk
            if ph < p1:
                p1 = ph
        else:
            if kk > l0:
                l0 = kk
            if ph > p0:
                p0 = ph
    if not feasible:
        for c in range(m):
            if a[c] > 0:
                out[c] = hi[c]
            elif a[c] < 0:
                out[c] = lo[c]
        return False
    l0 = max(l0, 0.0)
    p0 = max(p0, phi0)
    t = (b - p0) / (p1 - p0) if p1 > p0 else 1.0
    lam = l0 + min(max(t, 0.0), 1.0) * (l1 - l0)
    for c in range(m):
        out[c] = min(max(dv[c] + lam * a[c], lo[c]), hi[c])
    return True


@_jit
def _sqp_kernel(normal, bound, starts, dd, lo, hi, x, beta, iterations, gfin):
    """The log-sum-exp SQP of ``solvers.solve_aggregated`` for each agent t (rows starts[t] ..
    starts[t+1], agent-major); x (T, m) is the start point and is overwritten with the answer;
    gfin[t] = the smallest row value a.x - b at the answer."""
    T, m = x.shape
    prod = np.empty(m)
    grad = np.empty(m)
    xn = np.empty(m)
    kinks = np.empty(2 * m)
    phis = np.empty(2 * m)
    nmax = 0
    for t in range(T):
        nmax = max(nmax, starts[t + 1] - starts[t])
    g = np.empty(nmax)
    e = np.empty(nmax)
    for t in range(T):
        s0 = starts[t]
        n = starts[t + 1] - s0
        xt = x[t]
        for _ in range(max(1, iterations)):
            gmin = np.inf
            for k in range(n):
                for c in range(m):
                    prod[c] = normal[s0 + k, c] * xt[c]
                gk = _lanes(prod) - bound[s0 + k]
                g[k] = gk
                if gk < gmin:
                    gmin = gk
            ssum = 0.0
            for k in range(n):
                e[k] = math.exp(-beta * (g[k] - gmin))
                ssum += e[k]
            soft = gmin - math.log(ssum) / beta
            for c in range(m):
                grad[c] = 0.0
            for k in range(n):
                w = e[k] / ssum
                for c in range(m):
                    grad[c] += normal[s0 + k, c] * w
            for c in range(m):
                prod[c] = grad[c] * xt[c]
            rhs = _lanes(prod) - soft
            _project(dd[t], lo[t], hi[t], grad, rhs, xn, prod, kinks, phis)
            same = True
            for c in range(m):
                same = same and xt[c] == xn[c]
                xt[c] = xn[c]
            if same:  # a fixed point, bit for bit: the remaining iterations would repeat it
                break
        gmin = np.inf
        for k in range(n):
            for c in range(m):
                prod[c] = normal[s0 + k, c] * xt[c]
            gk = _lanes(prod) - bound[s0 + k]
            if gk < gmin:
                gmin = gk
        gfin[t] = gmin


@_jit
def _gather_kernel(agent, normal, bound, local, T, starts, nout, bout):
    """Counting sort of the rows of the agents with local[agent] >= 0 into agent-major order
    (rows keep their order within an agent, as a stable argsort would)."""
    m = normal.shape[1]
    for t in range(T + 1):
        starts[t] = 0
    for r in range(len(agent)):
        li = local[agent[r]]
        if li >= 0:
            starts[li + 1] += 1
    for t in range(T):
        starts[t + 1] += starts[t]
    fill = starts[:T].copy()
    for r in range(len(agent)):
        li = local[agent[r]]
        if li >= 0:
            k = fill[li]
            for c in range(m):
                nout[k, c] = normal[r, c]
            bout[k] = bound[r]
            fill[li] = k + 1


def agent_major_rows(rows, agents, n_total):
    """(normal, bound, starts) of the rows of ``agents``, agent-major (``solvers._AgentMajorRows``)."""
    local = np.full(n_total, -1, dtype=np.int64)
    local[agents] = np.arange(len(agents))
    counts = np.bincount(rows.agent, minlength=n_total)[agents]
    R = int(counts.sum())
    nout, bout = np.empty((R, rows.normal.shape[1])), np.empty(R)
    starts = np.empty(len(agents) + 1, dtype=np.int64)
    _gather_kernel(rows.agent, rows.normal, rows.bound, local, len(agents), starts, nout, bout)
    return nout, bout, starts


def sqp_aggregated(normal, bound, starts, dd, lo, hi, x0, beta, iterations):
    """(x (T, m), smallest row value per agent) of the aggregated SQP; inputs agent-major."""
    x = np.array(x0, dtype=float, order="C")
    gfin = np.empty(len(x))
    _sqp_kernel(np.ascontiguousarray(normal, dtype=float), np.ascontiguousarray(bound, dtype=float),
                np.ascontiguousarray(starts, dtype=np.int64), np.ascontiguousarray(dd, dtype=float),
                np.ascontiguousarray(lo, dtype=float), np.ascontiguousarray(hi, dtype=float), x, float(beta),
                int(iterations), gfin)
    return x, gfin


_WARM = False


def warm_up() -> None:
    """Compile (or load from the cache) every kernel now, on tiny inputs, so that no timed loop
    pays it; once per process.  A no-op without numba."""
    global _WARM
    if _nb is None or _WARM:
        return
    S, N, m, d = 2, 3, 3, 3
    pos = np.zeros((N, d * S))
    pos[1, :S] = 1.0
    z = np.zeros((N, S))
    g = np.ones((d, S, m))

    class _M:
        envelope_matrix = np.eye(2, 8)
        disp_env_gain = np.ones((d, 2))
        disp_input_gain = np.ones((d, m))

    for predict in (True, False):
        pair_rows(np.array([0], np.int64), np.array([1], np.int64), np.zeros((N, d)), np.zeros((N, 8)),
                  np.zeros((N, m)), np.ones(N), np.ones(N), _M, predict, 0.1, 0.0, 0.0, pos, z, z, z - 1, np.ones(N),
                  g, np.zeros(N, bool), np.zeros(N, bool), np.full(N, np.inf))

    class _T:
        grid = np.array([[0, -1]], np.int64)
        x0 = np.array([[0.5, np.inf]])
        y0 = np.array([[0.5, np.inf]])
        x1 = np.array([[1.0, np.inf]])
        y1 = np.array([[1.0, np.inf]])

    wall_rows(np.zeros(N), np.zeros(N), np.zeros(N, np.int64), _T, np.ones(N), np.ones((N, 2)), True, 0.1, 0.0,
              0.0, pos, z, z, z - 1, np.ones(N), g, np.zeros(N, bool), np.zeros(N, bool), np.full(N, np.inf))
    for sign in (1.0, -1.0):
        plane_rows(np.arange(N, dtype=np.int64), pos, 2, 1.0, sign, z, z, z - 1, np.ones(N), g, 0.1, 0.1,
                   np.zeros(N, bool), np.full(N, np.inf))
    trust_region(np.zeros(1, np.int64), np.zeros(1, np.int64), np.zeros(1), z, z, z, z, z, np.zeros(S),
                 np.array([1.0, 0.0]))
    sqp_aggregated(np.ones((1, m)), np.array([-0.5]), np.array([0, 1], np.int64), -np.ones((1, m)),
                   -np.ones((1, m)), np.ones((1, m)), np.zeros((1, m)), 50.0, 2)
    from .rows import ConstraintRows

    crow = ConstraintRows(np.zeros(1, np.int64), np.ones((1, m)), np.zeros(1))
    rows_violated(crow, np.zeros((N, m)), 0.0)
    agent_major_rows(crow, np.array([0], np.int64), N)
    q = 2
    margins(np.ones((N, 8)), np.ones((N, m)), sparse_columns(np.ones((8, d * S + S * q + q))),
            sparse_columns(np.ones((m, S * q + (S - 1) * d))), sparse_columns(np.ones((q, d))),
            sparse_columns(np.ones((q, (S - 1) * d))), np.ones(S - 1), d, S, q)
    _WARM = True
