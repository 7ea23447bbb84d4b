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

__all__ = ["available", "resolve", "pair_rows", "wall_rows", "sqp_aggregated", "nearest_other", "warm_up"]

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
def _grid_pairs_kernel(px, py, pz, radius, h, x0, y0, ncx, ncy, cell, start, order, sx, sy, sz, out_i, out_j, cand,
                       reach_w, r2mc, prune):
    """Every pair (i, j), i < j, with |p_i - p_j|^2 <= radius^2 (the squared distance summed over
    x, y, z in that order, as cKDTree does), sorted by i then j; cells of side h >= radius in xy,
    so a pair lies in 3 x 3 neighbouring cells, and the positions are copied in cell order (the
    candidate loops read contiguous memory, branch-free).  ``prune``: keep only the pairs that pass
    the pair kernel's first test, dist <= (reach_w_i + reach_w_j + r2mc) (1 + 1e-9) + 1e-12 (the
    same expression, so the same pairs reach its later tests; most pairs fail it).  Returns the
    count, or -1 if a buffer is too short."""
    N = len(px)
    r2 = radius * radius
    ncell = ncx * ncy
    for t in range(ncell + 1):
        start[t] = 0
    for a in range(N):
        cx = min(max(int((px[a] - x0) / h), 0), ncx - 1)
        cy = min(max(int((py[a] - y0) / h), 0), ncy - 1)
        cell[a] = cx * ncy + cy
        start[cell[a] + 1] += 1
    for t in range(ncell):
        start[t + 1] += start[t]
    fill = start[:ncell].copy()
    for a in range(N):  # agents in index order within each cell
        t = fill[cell[a]]
        order[t] = a
        sx[t] = px[a]
        sy[t] = py[a]
        sz[t] = pz[a]
        fill[cell[a]] = t + 1
    k = 0
    for i in range(N):
        ci = cell[i]
        cx, cy = ci // ncy, ci % ncy
        xi, yi, zi = px[i], py[i], pz[i]
        nc = 0
        for gx in range(max(cx - 1, 0), min(cx + 2, ncx)):
            g0 = gx * ncy + max(cy - 1, 0)
            g1 = gx * ncy + min(cy + 1, ncy - 1)
            t0, t1 = start[g0], start[g1 + 1]  # the column's cells are consecutive
            if nc + (t1 - t0) > len(cand):
                return -1
            for t in range(t0, t1):  # branch-free: the tests are unpredictable
                dx = xi - sx[t]
                dy = yi - sy[t]
                dz = zi - sz[t]
                j = order[t]
                cand[nc] = j
                nc += (j > i) & (dx * dx + dy * dy + dz * dz <= r2)
        if prune:  # the pair kernel's triangle-inequality test, on the few within the radius
            kept = 0
            for u in range(nc):
                j = cand[u]
                o = px[i] - px[j]
                ss = o * o
                o = py[i] - py[j]
                ss += o * o
                o = pz[i] - pz[j]
                ss += o * o
                lim = reach_w[i] + reach_w[j] + r2mc
                if math.sqrt(ss) <= lim * (1.0 + 1e-9) + 1e-12:
                    cand[kept] = j
                    kept += 1
            nc = kept
        if k + nc > len(out_i):
            return -1
        # sort the candidates of agent i: insertion sort for the usual few, else quicksort (crowds)
        if nc > 24:
            cand[:nc].sort()
        for u in range(1, nc if nc <= 24 else 0):
            v = cand[u]
            w = u - 1
            while w >= 0 and cand[w] > v:
                cand[w + 1] = cand[w]
                w -= 1
            cand[w + 1] = v
        for u in range(nc):
            out_i[k] = i
            out_j[k] = cand[u]
            k += 1
    return k


def grid_pairs(pos, radius, reach_w=None, r2mc=0.0):
    """(i, j) int64 arrays of the pairs within ``radius`` (``cKDTree.query_pairs``'s set), sorted
    by i then j; None when the positions are not all finite (the caller uses the tree).  With
    ``reach_w`` (N,): only the pairs that pass ``pair_rows``' first pruning test (see the kernel)."""
    N, d = pos.shape
    if N < 2 or not (radius > 0) or not np.isfinite(pos).all():
        return None
    px = np.ascontiguousarray(pos[:, 0], dtype=np.float64)
    py = np.ascontiguousarray(pos[:, 1], dtype=np.float64)
    pz = np.ascontiguousarray(pos[:, 2], dtype=np.float64) if d >= 3 else np.zeros(N)
    if d > 3:
        return None
    x0, y0 = float(px.min()), float(py.min())
    ex, ey = float(px.max()) - x0, float(py.max()) - y0
    # cells of side >= radius, at most ~4 N of them
    # (a little wider than the radius: a pair at exactly the radius lies in neighbouring cells
    # whatever the rounding of (p - p0) / h)
    h = max(float(radius) * (1.0 + 1e-9), np.sqrt(max(ex * ey, 1e-300) / (4.0 * N)), max(ex, ey) / 4096.0)
    ncx, ncy = int(ex / h) + 1, int(ey / h) + 1
    cell, order = np.empty(N, np.int64), np.empty(N, np.int64)
    sx, sy, sz = np.empty(N), np.empty(N), np.empty(N)
    start = np.empty(ncx * ncy + 1, np.int64)
    cap, ccap = 16 * N, 256
    prune = reach_w is not None
    rw = np.ascontiguousarray(reach_w, dtype=np.float64) if prune else np.zeros(1)
    while True:
        out_i, out_j, cand = np.empty(cap, np.int64), np.empty(cap, np.int64), np.empty(ccap, np.int64)
        k = _grid_pairs_kernel(px, py, pz, float(radius), h, x0, y0, ncx, ncy, cell, start, order, sx, sy, sz, out_i,
                               out_j, cand, rw, float(r2mc), prune)
        if k >= 0:
            return out_i[:k], out_j[:k]
        cap, ccap = cap * 4, min(ccap * 4, N)


# ---------------------------------------------------------------------------------- nearest agent
def nearest_other(pos, query):
    """Each query agent's nearest other agent: ``maicbf_env._kernels.nearest_other`` (the core's
    kernel; the env's collision metric uses it too)."""
    from maicbf_env import _kernels as core

    return core.nearest_other(pos, query)


@_jit
def _pair_kernel(ii, jj, pnow, x, du, reach_w, widest, Ep, Er, Ev, Wp, Wr, Wv, Gp, Gr, Gv, predict, r, r2mc, pos,
                 zero, full, neg_reach, row_slack, gain, c0, brake, unsafe, min_barrier, ra, rs, rn, rh, na, ns, nn, nh):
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
    q = len(Ep) - 1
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
            # the same sums over the (exact) non-zeros only: E, Wenv and Ginp are mostly zeros
            for e in range(q):
                acc = 0.0
                for t in range(Ep[e], Ep[e + 1]):
                    c = Er[t]
                    acc += (x[i, c] - x[j, c]) * Ev[t]
                y[e] = abs(acc)
            for k in range(d):
                acc = 0.0
                for t in range(Wp[k], Wp[k + 1]):
                    acc += y[Wr[t]] * Wv[t]
                acc2 = 0.0
                for t in range(Gp[k], Gp[k + 1]):
                    c = Gr[t]
                    acc2 += (du[i, c] + du[j, c]) * Gv[t]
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
    # rows of E, Wenv, Ginp as sparse triples (the transposes' columns)
    E, W, G = (sparse_columns(np.asarray(v, dtype=np.float64).T) for v in (model.envelope_matrix, model.disp_env_gain,
                                                                            model.disp_input_gain))
    ki, kj = _pair_kernel(i, j, pnow, x, du, reach_w, widest, *E, *W, *G, predict, r, 2 * r + 2 * mc, positions, zero,
                          full, neg_reach,
                          row_slack, gain, r + mc + tol, brake, unsafe, min_barrier, *bufs[0], *bufs[1])
    return [tuple(b[:k] for b in buf) for buf, k in zip(bufs, (ki, kj))]


# ---------------------------------------------------------------------------------- walls
@_jit
def _wall_near_kernel(px, py, cells, grid, x0, y0, x1, y1, thr, near_lim, predict, r, unsafe, cstart, corder, nstart,
                      ncount, nbox):
    """First pass of the wall rows: per agent, its candidate walls that pass the axis-gap superset
    test, the exact point-box distance (``unsafe``) and the reach test, in candidate order, as boxes
    appended to ``nbox`` (nstart / ncount per agent).  The agents are visited in grid-cell order
    (a counting sort), so that the per-cell candidate tables, larger than the caches at 10^4 agents,
    are read cell after cell instead of at random.  Returns the count, or -1 if nbox is too short."""
    N = len(px)
    K = grid.shape[1]
    G = grid.shape[0]
    for t in range(G + 1):
        cstart[t] = 0
    for a in range(N):
        cstart[cells[a] + 1] += 1
    for t in range(G):
        cstart[t + 1] += cstart[t]
    for a in range(N):  # agents in index order within each cell
        c = cells[a]
        corder[cstart[c]] = a
        cstart[c] += 1
    k = 0
    for t in range(N):
        a = corder[t]
        cell = cells[a]
        pxa = px[a]
        pya = py[a]
        nstart[a] = k
        for q in range(K):
            w = grid[cell, q]
            bx0 = x0[cell, q]
            by0 = y0[cell, q]
            bx1 = x1[cell, q]
            by1 = y1[cell, q]
            if predict:
                tt = thr[a]
                if not (bx0 <= pxa + tt and bx1 >= pxa - tt and by0 <= pya + tt and by1 >= pya - tt):
                    continue
            if w < 0:
                continue
            gx = max(max(bx0 - pxa, pxa - bx1), 0.0)
            gy = max(max(by0 - pya, pya - by1), 0.0)
            if predict:
                # clearly beyond reach (with a rounding allowance): the exact test below would fail,
                # and d0 > r (near_lim[a, 1] >= r), so neither test needs hypot
                lim = (near_lim[a, 0] + near_lim[a, 1]) * (1.0 + 1e-9) + 1e-12
                if gx * gx + gy * gy > lim * lim:
                    continue
            d0 = math.hypot(gx, gy)
            if d0 < r:
                unsafe[a] = True
            if predict and not (d0 - near_lim[a, 0] <= near_lim[a, 1]):
                continue
            if k == nbox.shape[0]:
                return -1
            nbox[k, 0] = bx0
            nbox[k, 1] = by0
            nbox[k, 2] = bx1
            nbox[k, 3] = by1
            k += 1
        ncount[a] = k - nstart[a]
    return k


@_jit
def _wall_kernel(nstart, ncount, nbox, pos, zero, full, neg_reach, row_slack, gain, rmc, c0, brake, min_barrier,
                 ra, rs, rn, rh):
    """Second pass, agent by agent in index order: per near wall (first pass) and sample the
    clearance to the box, the certified barrier and the rows (half = c0 - distance)."""
    N = len(nstart)
    S = zero.shape[1]
    m = gain.shape[2]
    ddx = np.empty(S)
    ddy = np.empty(S)
    dist = np.empty(S)
    kr = 0
    for a in range(N):
        for e in range(nstart[a], nstart[a] + ncount[a]):
            bx0 = nbox[e, 0]
            by0 = nbox[e, 1]
            bx1 = nbox[e, 2]
            by1 = nbox[e, 3]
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
                    return kr, a
    return kr, N


def wall_rows(px, py, cells, tabs, thr, near_lim, predict, r, mc, tol, positions, zero, full, neg_reach,
              row_slack, gain, brake, unsafe, min_barrier):
    """Wall rows for every agent: updates brake / unsafe / min_barrier in place, returns the row
    part (agent, sample, normal, half) in the numpy path's order (agent-major, wall, sample)."""
    N, S, m = len(px), zero.shape[1], gain.shape[2]
    G = tabs.grid.shape[0]
    cstart, corder = np.empty(G + 1, np.int64), np.empty(N, np.int64)
    nstart, ncount = np.empty(N, np.int64), np.empty(N, np.int64)
    ncap = 4 * N + 64
    while True:
        nbox = np.empty((ncap, 4))
        k = _wall_near_kernel(px, py, cells, tabs.grid, tabs.x0, tabs.y0, tabs.x1, tabs.y1, thr, near_lim, predict,
                              r, unsafe, cstart, corder, nstart, ncount, nbox)
        if k >= 0:
            break
        ncap = min(ncap * 4, N * tabs.grid.shape[1] + 1)
    cap = max(1024, S * k + 1)  # at most S rows per near wall: one pass
    while True:
        ra, rs, rh = np.empty(cap, np.int64), np.empty(cap, np.int64), np.empty(cap)
        rn = np.empty((cap, m))
        # work on copies of the flags: a call stopped by a full buffer is redone from scratch
        b, mb = brake.copy(), min_barrier.copy()
        kr, stop = _wall_kernel(nstart, ncount, nbox, positions, zero, full, neg_reach, row_slack, gain, r + mc,
                                r + mc + tol, b, mb, ra, rs, rn, rh)
        if stop == N:
            brake[:], min_barrier[:] = b, mb
            return ra[:kr], rs[:kr], rn[:kr], rh[:kr]
        cap *= 4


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


_MARGIN_BLOCK = 64  # agents per block: the block's (columns, agents) temporaries stay in L1/L2


@_jit
def _spcols(vT, ptr, rows, vals, c0, c1, out, nb):
    """out[c - c0, :nb] = sum over column c's non-zeros of vT[row, :nb] * val, for c in [c0, c1)
    (agents innermost: contiguous, vectorised loops)."""
    for c in range(c0, c1):
        o = out[c - c0]
        for b in range(nb):
            o[b] = 0.0
        for t in range(ptr[c], ptr[c + 1]):
            r = vT[rows[t]]
            v = vals[t]
            for b in range(nb):
                o[b] += r[b] * v


@_jit
def _margins_kernel(x, du, xp, xr, xv, dp, dr, dv, ep, er, ev, gp, gr, gv, gap_motion, gain_norm, W, G, d, S, q,
                    pos, full, zero, mz_out, md_out, gs_out, gd_out, widest, neg_reach, row_slack, reach):
    """The margins of ``BackupPlan.margins`` straight from x (N, n) and du (N, m), a block of agents
    at a time: the columns of x [P_axis | E_env | E^T] and du [|E A^(tau-1) B| | gap deviation gain]
    (sparse, ``sparse_columns``; no (N, 117) product is written and read back), per sample the
    motion bound after it at delta = 0 (|E A^tau x| through the displacement gains, sparse too) and
    its full-box extra, the gap bounds, and their combinations at scale 1 and 0; outputs agent-major.
    Also per agent: the widest full-scale margin, -|G(s)| |du| per sample (neg_reach), the most a
    row's requirement can exceed its half (row_slack = max_s full - neg_reach), and when W is not
    empty the displacement bound |(|E x| W^T + du G^T)| (``LinearModel.displacement_bound``).
    Every sum runs over a column's non-zeros in order, agents innermost (vectorised)."""
    N, n = x.shape
    m = du.shape[1]
    B = _MARGIN_BLOCK
    dS = d * S
    Sq = S * q
    nX = dS + Sq + q
    nD = Sq + (S - 1) * d
    xT = np.empty((n, B))
    dT = np.empty((m, B))
    XA = np.empty((nX, B))
    DA = np.empty((nD, B))
    env = np.empty((q, B))
    slack = np.empty((q, B))
    y = np.empty((q, B))
    v = np.empty((1, B))
    w = np.empty((1, B))
    ss = np.empty(B)
    tt = np.empty(B)
    # the block's outputs sample-major (S, B), written out agent-major (contiguous rows) at the end
    o_full = np.empty((S, B))
    o_zero = np.empty((S, B))
    o_mz = np.empty((S, B))
    o_md = np.empty((S, B))
    o_gs = np.empty((S, B))
    o_gd = np.empty((S, B))
    for a0 in range(0, N, B):
        nb = min(B, N - a0)
        for b in range(nb):
            for j in range(n):
                xT[j, b] = x[a0 + b, j]
            for j in range(m):
                dT[j, b] = du[a0 + b, j]
        _spcols(xT, xp, xr, xv, 0, nX, XA, nb)
        _spcols(dT, dp, dr, dv, 0, nD, DA, nb)
        for e in range(q):
            for b in range(nb):
                y[e, b] = abs(XA[dS + Sq + e, b])
        for s in range(S):
            for e in range(q):
                for b in range(nb):
                    env[e, b] = abs(XA[dS + s * q + e, b])
                    slack[e, b] = DA[s * q + e, b]
            for b in range(nb):
                ss[b] = 0.0
                tt[b] = 0.0
            for k in range(d):
                _spcols(env, ep, er, ev, k, k + 1, v, nb)
                _spcols(slack, ep, er, ev, k, k + 1, w, nb)
                for b in range(nb):
                    ss[b] += v[0, b] * v[0, b]
                    tt[b] += w[0, b] * w[0, b]
            last = s == S - 1
            if not last:
                gm = gap_motion[s]
                for b in range(nb):
                    mz = math.sqrt(ss[b])
                    md = math.sqrt(tt[b])
                    o_mz[s, b] = mz
                    o_md[s, b] = md
                    ss[b] = mz
                    tt[b] = md
                for b in range(nb):
                    v[0, b] = 0.0
                mzv = ss.copy()
                mdv = tt.copy()
                for b in range(nb):
                    ss[b] = 0.0
                    tt[b] = 0.0
                for k in range(d):
                    _spcols(y, gp, gr, gv, s * d + k, s * d + k + 1, v, nb)
                    for b in range(nb):
                        ss[b] += v[0, b] * v[0, b]
                        g = DA[Sq + s * d + k, b]
                        tt[b] += g * g
                for b in range(nb):
                    gs = math.sqrt(ss[b])
                    gd = math.sqrt(tt[b])
                    o_gs[s, b] = gs
                    o_gd[s, b] = gd
                    o_full[s, b] = min(mzv[b] + mdv[b], min(gm, gs + gd))
                    o_zero[s, b] = min(mzv[b], min(gm, gs))
            else:
                for b in range(nb):
                    mz = math.sqrt(ss[b])
                    md = math.sqrt(tt[b])
                    o_mz[s, b] = mz
                    o_md[s, b] = md
                    o_gs[s, b] = np.inf
                    o_gd[s, b] = 0.0
                    o_full[s, b] = mz + md
                    o_zero[s, b] = mz
        for b in range(nb):
            a = a0 + b
            for c in range(dS):
                pos[a, c] = XA[c, b]
            dn = 0.0
            for c in range(m):
                dn += dT[c, b] * dT[c, b]
            dn = math.sqrt(dn)
            wm = -np.inf
            rs = -np.inf
            for s in range(S):
                f = o_full[s, b]
                nr = -(dn * gain_norm[s])
                neg_reach[a, s] = nr
                if f > wm or f != f:
                    wm = f
                if f - nr > rs or f - nr != f - nr:
                    rs = f - nr
            widest[a] = wm
            row_slack[a] = rs
            if W.shape[1] > 0:
                tot = 0.0
                for k in range(d):
                    acc = 0.0
                    for e in range(q):
                        acc += y[e, b] * W[k, e]
                    acc2 = 0.0
                    for c in range(m):
                        acc2 += dT[c, b] * G[k, c]
                    pa = acc + acc2
                    tot += pa * pa
                reach[a] = math.sqrt(tot)
            for s in range(S):
                full[a, s] = o_full[s, b]
                zero[a, s] = o_zero[s, b]
                mz_out[a, s] = o_mz[s, b]
                md_out[a, s] = o_md[s, b]
                gs_out[a, s] = o_gs[s, b]
                gd_out[a, s] = o_gd[s, b]


def margins(x, du, Mx, Md, EG, GSG, gap_motion, gain_norm, W, G, d, S, q, out=None):
    """(pos (N, d S), full, zero, mz, md, gs, gd (N, S) each, widest (N,), neg_reach (N, S),
    row_slack (N,), reach (N,)) for states x (N, n) and deviation boxes du (N, m); Mx, Md, EG, GSG:
    the maps as ``sparse_columns`` triples; W, G: the displacement gains (d, q), (d, m), or W with
    no columns to leave reach unset (see the kernel).  ``out``: the arrays of an earlier call with
    the same N, overwritten (at 10^4 agents they are 10 MB: fresh ones cost a page fault per 4 kB,
    as much as the kernel itself)."""
    N = x.shape[0]
    if out is None or out[0].shape != (N, d * S):
        out = ([np.empty((N, d * S))] + [np.empty((N, S)) for _ in range(6)]
               + [np.empty(N), np.empty((N, S)), np.empty(N), np.empty(N)])
    _margins_kernel(np.ascontiguousarray(x, dtype=np.float64), np.ascontiguousarray(du, dtype=np.float64), *Mx, *Md,
                    *EG, *GSG, gap_motion, gain_norm, W, G, d, S, q, *out)
    return tuple(out)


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


# ---------------------------------------------------------------------------------- the filter's box and finish
class LinearBox:
    """A linear model's arrays for ``filter_setup`` (``LinearModel.backup`` / ``in_envelope`` /
    ``envelope_input_box`` in one pass); ``of(model)`` is None for a model that overrides them."""

    def __init__(self, model):
        E = np.asarray(model.envelope_matrix, dtype=np.float64)
        self.F = np.ascontiguousarray(model.backup_gain, dtype=np.float64)
        self.E = np.ascontiguousarray(E)
        self.EA = np.ascontiguousarray(E @ model.A, dtype=np.float64)
        self.bound = np.ascontiguousarray(model.envelope_bound, dtype=np.float64)
        self.index = np.ascontiguousarray(model._env_input_index, dtype=np.int64)
        self.gain = np.ascontiguousarray(model._env_input_gain, dtype=np.float64)
        self.u_limit = np.ascontiguousarray(model.u_limit, dtype=np.float64)

    @classmethod
    def of(cls, model):
        from maicbf_env.dynamics import LinearModel

        if not isinstance(model, LinearModel):
            return None
        for name in ("backup", "in_envelope", "envelope_values", "envelope_input_box"):
            if getattr(type(model), name) is not getattr(LinearModel, name):
                return None
        return cls(model)


@_jit
def _setup_kernel(x, u_des, u_prev, F, E, EA, ebound, eidx, egain, ulim, icbf, alpha, lo, hi, ubs, L, U, ddes, bad):
    """Per agent: u_b = -F x, the envelope-and-limits box [lo, hi] (``envelope_input_box``), outside
    the envelope (or an empty box) the whole limits, the ICBF box when ``icbf``; u_b clipped into
    it, L, U = the box minus it, delta_des = u_des minus it (``SafetyFilter.filter``'s setup)."""
    N, n = x.shape
    m = F.shape[0]
    q = E.shape[0]
    ub = np.empty(m)
    for a in range(N):
        for c in range(m):
            lo[a, c] = -ulim[c]
            hi[a, c] = ulim[c]
            acc = 0.0
            for j in range(n):
                acc += x[a, j] * F[c, j]
            ub[c] = -acc
        inside = True
        for r in range(q):
            ex = 0.0
            ev = 0.0
            for j in range(n):
                ex += x[a, j] * EA[r, j]
                ev += x[a, j] * E[r, j]
            if not (abs(ev) / ebound[r] <= 1.0 + 1e-9):
                inside = False
            k = eidx[r]
            v = (-ebound[r] - ex) / egain[r]
            if v > lo[a, k] or v != v:
                lo[a, k] = v
            v = (ebound[r] - ex) / egain[r]
            if v < hi[a, k] or v != v:
                hi[a, k] = v
        empty = False
        for c in range(m):
            if lo[a, c] > hi[a, c] + 1e-12:
                empty = True
        b = empty or not inside
        bad[a] = b
        for c in range(m):
            l = lo[a, c]
            h = hi[a, c]
            if icbf:
                bnd = ulim[c] - (1.0 - alpha) * (ulim[c] - abs(u_prev[a, c]))
                l2 = max(l, -bnd)
                h2 = min(h, bnd)
                l2 = min(l2, max(ub[c], l))
                h2 = max(h2, min(ub[c], h))
                l, h = l2, h2
            if b:
                l = -ulim[c]
                h = ulim[c]
            lo[a, c] = l
            hi[a, c] = h
            u = min(max(ub[c], l), h)
            ubs[a, c] = u
            L[a, c] = l - u
            U[a, c] = h - u
            ddes[a, c] = u_des[a, c] - u


def filter_setup(box, x, u_des, u_prev, icbf, alpha):
    """(lo, hi, bad_env, u_b_safe, L, U, delta_des) of ``SafetyFilter.filter``'s setup in one pass."""
    N, m = u_des.shape
    lo, hi, ubs, L, U, dd = (np.empty((N, m)) for _ in range(6))
    bad = np.empty(N, dtype=np.bool_)
    _setup_kernel(np.ascontiguousarray(x, dtype=np.float64), np.ascontiguousarray(u_des, dtype=np.float64),
                  np.ascontiguousarray(u_prev, dtype=np.float64), box.F, box.E, box.EA, box.bound, box.index, box.gain,
                  box.u_limit, bool(icbf), float(alpha), lo, hi, ubs, L, U, dd, bad)
    return lo, hi, bad, ubs, L, U, dd


@_jit
def _trust_box_kernel(L, U, scale, ddes, delta):
    """The trust region |delta| <= scale max(|L|, |U|) on [L, U] (in place) and delta = clip(delta_des)."""
    N, m = L.shape
    for a in range(N):
        sc = scale[a]
        for c in range(m):
            l = L[a, c]
            u = U[a, c]
            du = max(abs(l), abs(u))
            l = max(l, -sc * du)
            u = min(u, sc * du)
            L[a, c] = l
            U[a, c] = u
            delta[a, c] = min(max(ddes[a, c], l), u)


def trust_box(L, U, scale, delta_des):
    """(L, U, delta) after the trust region (new arrays)."""
    L, U = np.array(L, dtype=np.float64), np.array(U, dtype=np.float64)
    delta = np.empty_like(L)
    _trust_box_kernel(L, U, np.ascontiguousarray(scale, dtype=np.float64),
                      np.ascontiguousarray(delta_des, dtype=np.float64), delta)
    return L, U, delta


@_jit
def _finish_kernel(delta, brake, agent, normal, bound, tol, L, U, lo, hi, ulim, ubs, u_des, u, corr, modified):
    """``SafetyFilter.filter``'s end: braking agents get delta = 0; a non-finite delta or a row
    violated by more than tol -> brake; u = clip(clip(u_b + clip(delta, L, U), lo, hi), limits);
    the correction |u - u_des| and whether it exceeds 1e-9.  ``delta`` and ``brake`` in place."""
    N, m = delta.shape
    for a in range(N):
        if brake[a]:
            for c in range(m):
                delta[a, c] = 0.0
        else:
            for c in range(m):
                if not np.isfinite(delta[a, c]):
                    brake[a] = True
            if brake[a]:
                for c in range(m):
                    delta[a, c] = 0.0
    prod = np.empty(m)
    for r in range(len(agent)):
        a = agent[r]
        if brake[a]:
            continue
        for c in range(m):
            prod[c] = normal[r, c] * delta[a, c]
        if _lanes(prod) - bound[r] < -tol:
            brake[a] = True
            for c in range(m):
                delta[a, c] = 0.0
    for a in range(N):
        ss = 0.0
        for c in range(m):
            v = min(max(ubs[a, c] + min(max(delta[a, c], L[a, c]), U[a, c]), lo[a, c]), hi[a, c])
            v = min(max(v, -ulim[c]), ulim[c])
            u[a, c] = v
            e = v - u_des[a, c]
            ss += e * e
        cr = math.sqrt(ss)
        corr[a] = cr
        modified[a] = cr > 1e-9


def filter_finish(delta, brake, rows, tol, L, U, lo, hi, u_limit, u_b_safe, u_des):
    """(u, delta, brake, correction, modified) of ``SafetyFilter.filter``'s end (see the kernel)."""
    delta = np.array(delta, dtype=np.float64)
    brake = np.array(brake, dtype=np.bool_)
    N, m = delta.shape
    u, corr, modified = np.empty((N, m)), np.empty(N), np.empty(N, dtype=np.bool_)
    _finish_kernel(delta, brake, rows.agent, rows.normal, rows.bound, float(tol), L, U, lo, hi, u_limit, u_b_safe,
                   np.ascontiguousarray(u_des, dtype=np.float64), u, corr, modified)
    return u, delta, brake, corr, modified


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

    for rw in (None, np.ones(3)):
        grid_pairs(np.array([[0.0, 0, 0], [0.1, 0, 0], [5, 5, 0]]), 0.5, rw, 0.2)
    nearest_other(np.array([[0.0, 0, 0], [0.1, 0, 0], [5, 5, 0]]), np.array([0, 2]))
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
    ones, zN = np.ones((N, m)), np.zeros(N)

    class _B:
        F, E, EA = np.ones((m, 8)), np.ones((2, 8)), np.ones((2, 8))
        bound, index, gain, u_limit = np.ones(2), np.zeros(2, np.int64), np.ones(2), np.ones(m)

    for icbf in (True, False):
        filter_setup(_B, np.zeros((N, 8)), ones, ones, icbf, 0.5)
    L, U, _ = trust_box(-ones, ones, np.ones(N), ones)
    filter_finish(ones, zN > 0, crow, 0.0, L, U, -ones, ones, np.ones(m), ones * 0, ones)
    agent_major_rows(crow, np.array([0], np.int64), N)
    q = 2
    margins(np.ones((N, 8)), np.ones((N, m)), sparse_columns(np.ones((8, d * S + S * q + q))),
            sparse_columns(np.ones((m, S * q + (S - 1) * d))), sparse_columns(np.ones((q, d))),
            sparse_columns(np.ones((q, (S - 1) * d))), np.ones(S - 1), np.ones(S), np.ones((d, q)), np.ones((d, m)),
            d, S, q)
    _WARM = True
