"""Compiled kernels of the static obstacles' rows: the walls (two passes: the near walls, then their
rows) and the floor and ceiling planes (the numpy path's ``NumpyBackend.wall_rows`` / ``altitude_rows``)."""

from __future__ import annotations

import math

import numpy as np

from .numba_support import jit

__all__ = ["wall_rows", "plane_rows"]


@jit
def _wall_near_kernel(
    px, py, cells, grid, x0, y0, x1, y1, thr, near_lim, predict, r, unsafe, cstart, corder, nstart, ncount, nbox
):
    """The wall rows' candidate stage: per agent, its candidate walls that meet the axis-gap superset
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


@jit
def _wall_kernel(
    nstart, ncount, nbox, pos, zero, full, neg_reach, row_slack, gain, rmc, c0, brake, min_barrier, ra, rs, rn, rh
):
    """The wall rows' row stage, agent by agent in index order: per near wall (from the candidate
    stage) and sample the clearance to the box, the certified barrier and the rows (half = c0 -
    distance)."""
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


def wall_rows(
    px,
    py,
    cells,
    tabs,
    thr,
    near_lim,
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
    """Wall rows for every agent: updates brake / unsafe / min_barrier in place, returns the row
    part (agent, sample, normal, half) in the numpy path's order (agent-major, wall, sample)."""
    N, S, m = len(px), zero.shape[1], gain.shape[2]
    G = tabs.grid.shape[0]
    cstart, corder = np.empty(G + 1, np.int64), np.empty(N, np.int64)
    nstart, ncount = np.empty(N, np.int64), np.empty(N, np.int64)
    ncap = 4 * N + 64
    while True:
        nbox = np.empty((ncap, 4))
        k = _wall_near_kernel(
            px,
            py,
            cells,
            tabs.grid,
            tabs.x0,
            tabs.y0,
            tabs.x1,
            tabs.y1,
            thr,
            near_lim,
            predict,
            r,
            unsafe,
            cstart,
            corder,
            nstart,
            ncount,
            nbox,
        )
        if k >= 0:
            break
        ncap = min(ncap * 4, N * tabs.grid.shape[1] + 1)
    cap = max(1024, S * k + 1)  # at most S rows per near wall: one pass
    while True:
        ra, rs, rh = np.empty(cap, np.int64), np.empty(cap, np.int64), np.empty(cap)
        rn = np.empty((cap, m))
        # work on copies of the flags: a call stopped by a full buffer is redone from scratch
        b, mb = brake.copy(), min_barrier.copy()
        kr, stop = _wall_kernel(
            nstart,
            ncount,
            nbox,
            positions,
            zero,
            full,
            neg_reach,
            row_slack,
            gain,
            r + mc,
            r + mc + tol,
            b,
            mb,
            ra,
            rs,
            rn,
            rh,
        )
        if stop == N:
            brake[:], min_barrier[:] = b, mb
            return ra[:kr], rs[:kr], rn[:kr], rh[:kr]
        cap *= 4


@jit
def _plane_kernel(
    ai, pos, axis, height, sign, zero, full, neg_reach, row_slack, gain, rmc, c0, brake, min_barrier, ra, rs, rn, rh
):
    """Rows for the plane z = 0 (sign +1: distance = z(s)) or z = height (sign -1: height - z(s))
    for the agents ``ai`` (``NumpyBackend.altitude_rows`` / ``RowCollector.add_plane``)."""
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


def plane_rows(ai, positions, axis, height, sign, zero, full, neg_reach, row_slack, gain, rmc, c0, brake, min_barrier):
    """Floor (sign +1) or ceiling (sign -1) rows of the agents ``ai``: (agent, sample, normal, half)."""
    cap, m = len(ai) * zero.shape[1], gain.shape[2]
    ra, rs, rh, rn = np.empty(cap, np.int64), np.empty(cap, np.int64), np.empty(cap), np.empty((cap, m))
    k = _plane_kernel(
        ai,
        positions,
        axis,
        float(height),
        float(sign),
        zero,
        full,
        neg_reach,
        row_slack,
        gain,
        rmc,
        c0,
        brake,
        min_barrier,
        ra,
        rs,
        rn,
        rh,
    )
    return ra[:k], rs[:k], rn[:k], rh[:k]
