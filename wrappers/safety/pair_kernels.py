"""Compiled kernels of the agent-pair rows: the sorted pair search on a grid and the pair rows
(the numpy path's ``NumpyBackend.pair_rows``, one pair at a time, in the same order of operations)."""

from __future__ import annotations

import math

import numpy as np

from .margin_kernels import sparse_columns
from .numba_support import jit

__all__ = ["grid_pairs", "pair_rows"]


@jit
def _grid_pairs_kernel(
    px, py, pz, radius, h, x0, y0, ncx, ncy, cell, start, order, sx, sy, sz, out_i, out_j, cand, reach_w, r2mc, prune
):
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
        k = _grid_pairs_kernel(
            px,
            py,
            pz,
            float(radius),
            h,
            x0,
            y0,
            ncx,
            ncy,
            cell,
            start,
            order,
            sx,
            sy,
            sz,
            out_i,
            out_j,
            cand,
            rw,
            float(r2mc),
            prune,
        )
        if k >= 0:
            return out_i[:k], out_j[:k]
        cap, ccap = cap * 4, min(ccap * 4, N)


@jit
def _pair_kernel(
    ii,
    jj,
    pnow,
    x,
    du,
    reach_w,
    widest,
    Ep,
    Er,
    Ev,
    Wp,
    Wr,
    Wv,
    Gp,
    Gr,
    Gv,
    predict,
    r,
    r2mc,
    pos,
    zero,
    full,
    neg_reach,
    row_slack,
    gain,
    c0,
    brake,
    unsafe,
    min_barrier,
    ra,
    rs,
    rn,
    rh,
    na,
    ns,
    nn,
    nh,
):
    """Rows of the candidate pairs (ii[p], jj[p]) (``NumpyBackend.pair_rows`` from the pair
    list on); ``pnow`` (N, d) positions now; agent-major plan arrays: ``pos`` (N, d S) sample
    positions (axis-major columns), ``zero`` / ``full`` / ``neg_reach`` (N, S); ``gain`` (d, S, m).

    Per pair: the distance now (closer than 2r: unsafe), and with ``predict`` the two pruning tests
    (the triangle-inequality superset, then the relative motion bound |(x_i - x_j) E^T| Wenv^T +
    (du_i + du_j) Ginp^T).  For each kept pair and sample: dist = |p_i - p_j|, the certified
    barrier dist - (2r + 2mc + 2 max(zero margins)) (brake if < 0 anywhere), and a row for each
    agent where half = c0 - dist / 2 plus the margin can exceed the least a . delta in the box
    (``RowCollector.add``).  Rows of agent i go to (ra, rs, rn, rh), of agent j to (na, ns, nn,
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


def pair_rows(
    i,
    j,
    pnow,
    x,
    du,
    reach_w,
    widest,
    model,
    predict,
    r,
    mc,
    tol,
    positions,
    zero,
    full,
    neg_reach,
    row_slack,
    gain,
    brake,
    unsafe,
    min_barrier,
):
    """Pair rows for the candidate pairs (i, j): updates ``brake``, ``unsafe`` and ``min_barrier``
    in place and returns the two row parts (agent i's, then agent j's), each (agent, sample,
    normal, half), in the numpy path's order (pair-major, sample-minor)."""
    P, S = len(i), zero.shape[1]
    m = gain.shape[2]
    # rows need a pair that survives pruning: at most P S per side, usually far fewer
    cap = P * S
    bufs = [(np.empty(cap, np.int64), np.empty(cap, np.int64), np.empty((cap, m)), np.empty(cap)) for _ in range(2)]
    # rows of E, Wenv, Ginp as sparse triples (the transposes' columns)
    E, W, G = (
        sparse_columns(np.asarray(v, dtype=np.float64).T)
        for v in (model.envelope_matrix, model.disp_env_gain, model.disp_input_gain)
    )
    ki, kj = _pair_kernel(
        i,
        j,
        pnow,
        x,
        du,
        reach_w,
        widest,
        *E,
        *W,
        *G,
        predict,
        r,
        2 * r + 2 * mc,
        positions,
        zero,
        full,
        neg_reach,
        row_slack,
        gain,
        r + mc + tol,
        brake,
        unsafe,
        min_barrier,
        *bufs[0],
        *bufs[1],
    )
    return [tuple(b[:k] for b in buf) for buf, k in zip(bufs, (ki, kj))]
