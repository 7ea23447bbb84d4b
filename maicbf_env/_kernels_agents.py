"""Env kernels over the agents: the observation assembly, the neighbour picks from the Verlet
lists, the lists themselves, and each agent's nearest other agent (``swarm.py``'s numpy code is the
reference: the same values bit for bit)."""

from __future__ import annotations

import math

import numpy as np

from ._kernels_jit import lazy_jit

__all__ = ["assemble_obs", "neighbour_picks", "verlet_lists", "nearest_other"]


@lazy_jit
def _obs_kernel(state, goals, pos_idx, wp_rel, d, idx, wd, wpts, xy, o_wp, o_nb, o_w, obs):
    """Per agent: own state (position minus goal), waypoint, the K neighbours' x_j - x_i and mask
    ((x_0 - x_i) * 0 where absent), the Kw wall points minus own xy and mask ((pad - x) * 0 where
    absent); float64 expressions rounded once into the float32 obs."""
    N, n = state.shape
    dp = len(pos_idx)
    K = d.shape[1]
    Kw = wd.shape[1]
    for i in range(N):
        for c in range(n):
            obs[i, c] = state[i, c]
        for k in range(dp):
            obs[i, pos_idx[k]] = state[i, pos_idx[k]] - goals[i, k]
            obs[i, o_wp + k] = wp_rel[i, k]
        for kk in range(K):
            base = o_nb + kk * (n + 1)
            if np.isfinite(d[i, kk]):
                j = idx[i, kk]
                for c in range(n):
                    obs[i, base + c] = state[j, c] - state[i, c]
                obs[i, base + n] = 1.0
            else:
                for c in range(n):
                    obs[i, base + c] = (state[0, c] - state[i, c]) * 0.0
                obs[i, base + n] = 0.0
        for kk in range(Kw):
            base = o_w + kk * 3
            ex = wpts[i, kk, 0] - xy[i, 0]
            ey = wpts[i, kk, 1] - xy[i, 1]
            if np.isfinite(wd[i, kk]):
                obs[i, base] = ex
                obs[i, base + 1] = ey
                obs[i, base + 2] = 1.0
            else:
                obs[i, base] = ex * 0.0
                obs[i, base + 1] = ey * 0.0
                obs[i, base + 2] = 0.0


def assemble_obs(layout, state, goals, pos_idx, wp_rel, d, idx, wd, wpts, xy):
    """The (N, obs_dim) float32 observation (``Swarm._observe``'s blocks) in one kernel call."""
    N = state.shape[0]
    obs = np.empty((N, layout.dim), dtype=np.float32)
    K, Kw = d.shape[1], wd.shape[1]
    _obs_kernel(
        np.ascontiguousarray(state, dtype=np.float64),
        np.ascontiguousarray(goals, dtype=np.float64),
        np.ascontiguousarray(pos_idx, dtype=np.int64),
        np.ascontiguousarray(wp_rel, dtype=np.float64),
        np.ascontiguousarray(d, dtype=np.float64),
        np.ascontiguousarray(idx, dtype=np.int64),
        np.ascontiguousarray(wd, dtype=np.float64),
        np.ascontiguousarray(wpts, dtype=np.float64),
        np.ascontiguousarray(xy, dtype=np.float64),
        layout.waypoint.start,
        layout.neighbours.start if K else 0,
        layout.walls.start if Kw else 0,
        obs,
    )
    return obs


@lazy_jit
def _picks_kernel(pos, lst, kk, S, bits, radius, rebuilt, d, idx, ok, order_out, keep_cnt):
    """``Swarm.neighbors``' picks from the Verlet lists lst (L, N) (index N: no agent): per agent
    the squared distances to its listed agents (summed over the axes in order, cKDTree's
    expression), the S smallest keys (the squared distance with the list row in its lowest
    ``bits`` bits, as the numpy code sorts them), the ambiguity test, and the kk nearest within
    radius (d, idx; inf / N beyond).  ``rebuilt``: also every row's full order (order_out (L, N))
    and how many entries lie within the lists' next threshold (keep_cnt), for the trimmed lists."""
    L, N = lst.shape
    dp = pos.shape[1]
    low = (np.int64(1) << bits) - 1
    d2 = np.empty(L)
    keys = np.empty(L, dtype=np.int64)
    d2bits = d2.view(np.int64)
    lo, hi = radius * (1.0 - 1e-12), radius * (1.0 + 1e-12)
    skin = 0.1 * radius
    m = min(S, kk)
    for i in range(N):
        for li in range(L):
            j = lst[li, i]
            acc = 0.0
            for c in range(dp):
                pj = pos[j, c] if j < N else 1e150
                t = pj - pos[i, c]
                acc += t * t
            d2[li] = acc
            keys[li] = (d2bits[li] & ~low) | li
        n_sorted = L if rebuilt else S
        # partial (or, on a rebuild, full) insertion sort of the keys: the n_sorted smallest first
        for u in range(1, L):
            v = keys[u]
            if u >= n_sorted and v >= keys[n_sorted - 1]:
                continue
            w = min(u, n_sorted) - 1
            if u >= n_sorted:
                keys[u] = keys[n_sorted - 1]
            while w >= 0 and keys[w] > v:
                if w + 1 < n_sorted:
                    keys[w + 1] = keys[w]
                w -= 1
            keys[w + 1] = v
        good = True
        prev = 0.0
        for s in range(S):
            r = keys[s] & low
            ds = np.sqrt(d2[r])
            if s > 0 and not (ds > prev * (1.0 + 1e-12) or prev > hi):
                good = False
            if ds >= lo and ds <= hi:
                good = False
            prev = ds
            if s < m:
                if ds < radius:
                    d[i, s] = ds
                    idx[i, s] = lst[r, i]
                else:
                    d[i, s] = np.inf
                    idx[i, s] = N
        for s in range(m, kk):
            d[i, s] = np.inf
            idx[i, s] = N
        ok[i] = good
        if rebuilt:
            dkk = d2[keys[kk - 1] & low] if L >= kk else np.inf
            thr = min(radius + skin, np.sqrt(dkk) + 2.0 * skin) * (1.0 + 1e-9)
            cnt = 0
            for li in range(L):  # the row in sorted order, negative (-1 - row) where not kept
                r = keys[li] & low
                if d2[r] <= thr * thr:
                    order_out[li, i] = r
                    cnt += 1
                else:
                    order_out[li, i] = -1 - r
            keep_cnt[i] = cnt


def neighbour_picks(pos, lst, kk, radius, rebuilt):
    """(d (N, kk), idx (N, kk), ok (N,), trimmed lists or None) from the Verlet lists (see the kernel)."""
    L, N = lst.shape
    S = min(kk + 1, L)
    bits = max(1, (L - 1).bit_length())
    d = np.empty((N, kk))
    idx = np.empty((N, kk), dtype=np.intp)
    ok = np.empty(N, dtype=np.bool_)
    order = np.empty((L, N) if rebuilt else (1, 1), dtype=np.int64)
    keep = np.empty(N if rebuilt else 1, dtype=np.int64)
    _picks_kernel(
        np.ascontiguousarray(pos, dtype=np.float64),
        np.ascontiguousarray(lst, dtype=np.int64),
        kk,
        S,
        bits,
        float(radius),
        bool(rebuilt),
        d,
        idx,
        ok,
        order,
        keep,
    )
    trimmed = None
    if rebuilt:
        width = max(1, int(keep.max(initial=0)))
        o = order[:width]
        kept = o >= 0
        sel = np.take_along_axis(lst, np.where(kept, o, -1 - o), axis=0)
        trimmed = np.where(kept, sel, N)
    return d, idx, ok, trimmed


@lazy_jit
def _verlet_kernel(pos, h, r2, x0, y0, ncy, fill_lists, cell, start, order, cnt, lst):
    """The Verlet lists of ``Swarm.neighbors``: for each agent every agent j (itself included) with
    |p_i - p_j|^2 <= r2 (squared distance summed over the axes in order: cKDTree.query_pairs'
    criterion), found on an xy grid of side h > sqrt(r2), cells floor(p / h) less (x0, y0).  First call (fill_lists False): the agents sorted by cell and cnt;
    returns the largest cell occupancy.  Second call: lst (L, N) (N: no agent)."""
    N, dp = pos.shape
    G = len(start) - 1
    ncx = G // ncy
    if not fill_lists:
        for t in range(G + 1):
            start[t] = 0
        for a in range(N):
            c = int(math.floor(pos[a, 0] / h) - x0) * ncy + int(math.floor(pos[a, 1] / h) - y0)
            cell[a] = c
            start[c + 1] += 1
        occ = 0
        for t in range(G):
            occ = max(occ, start[t + 1])
            start[t + 1] += start[t]
        fill = start[:G].copy()
        for a in range(N):  # agents in index order within each cell
            order[fill[cell[a]]] = a
            fill[cell[a]] += 1
    for i in range(N):
        ci = cell[i]
        cx, cy = ci // ncy, ci % ncy
        k = 0
        for gx in range(max(cx - 1, 0), min(cx + 2, ncx)):
            g0 = gx * ncy + max(cy - 1, 0)
            g1 = gx * ncy + min(cy + 1, ncy - 1)
            for t in range(start[g0], start[g1 + 1]):
                j = order[t]
                e = pos[i, 0] - pos[j, 0]
                s = e * e
                for c in range(1, dp):
                    e = pos[i, c] - pos[j, c]
                    s += e * e
                if s <= r2:
                    if fill_lists:
                        lst[k, i] = j
                    k += 1
        cnt[i] = k
    return 0 if fill_lists else occ


def verlet_lists(pos, radius, max_occupancy):
    """(lists, crowd): the (L, N) lists of every agent within ``radius`` of each (itself included;
    N pads; the same sets as ``cKDTree.query_pairs(radius)`` plus self, in index order), or None
    with crowd True when a radius-wide grid square holds more than ``max_occupancy`` agents, or
    None with crowd False when the grid would be mostly empty (a sparse spread: build them another
    way)."""
    N = len(pos)
    pos = np.ascontiguousarray(pos, dtype=np.float64)
    r2 = float(radius) * float(radius)
    # cells a little wider than the radius: a pair at exactly the radius lies in neighbouring cells
    # whatever the rounding of p / h
    h = float(radius) * (1.0 + 1e-9)
    lo = np.floor(pos[:, :2].min(axis=0) / h)
    span = np.floor(pos[:, :2].max(axis=0) / h) - lo + 1
    if not np.isfinite(span).all() or span[0] * span[1] > 16 * N + 4096:
        return None, False
    ncx, ncy = int(span[0]), int(span[1])
    cell, start, order = np.empty(N, np.int64), np.empty(ncx * ncy + 1, np.int64), np.empty(N, np.int64)
    cnt = np.empty(N, np.int64)
    occ = _verlet_kernel(
        pos, h, r2, float(lo[0]), float(lo[1]), ncy, False, cell, start, order, cnt, np.empty((1, 1), np.intp)
    )
    if occ > max_occupancy:
        return None, True
    lst = np.full((int(cnt.max()), N), N, dtype=np.intp)
    _verlet_kernel(pos, h, r2, float(lo[0]), float(lo[1]), ncy, True, cell, start, order, cnt, lst)
    return lst, False


@lazy_jit
def _nearest_other_kernel(pos, query, h, x0, y0, ncx, ncy, cell, start, order, sp, out_d, out_j, ok):
    """For each query agent i: its nearest other agent j (squared distance summed over the axes in
    order, as cKDTree does; out_d = its square root) on an xy grid of side h, searched ring by ring
    until no unvisited cell can hold a closer agent.  ok[q] False where the answer may not be
    cKDTree's: two agents at different positions at exactly the nearest distance, or an agent at
    the query agent's own position."""
    N, d = pos.shape
    ncell = ncx * ncy
    for t in range(ncell + 1):
        start[t] = 0
    for a in range(N):
        cx = min(max(int((pos[a, 0] - x0) / h), 0), ncx - 1)
        cy = min(max(int((pos[a, 1] - y0) / h), 0), ncy - 1)
        cell[a] = cx * ncy + cy
        start[cell[a] + 1] += 1
    for t in range(ncell):
        start[t + 1] += start[t]
    fill = start[:ncell].copy()
    for a in range(N):
        t = fill[cell[a]]
        order[t] = a
        for c in range(d):
            sp[t, c] = pos[a, c]
        fill[cell[a]] = t + 1
    rmax = max(ncx, ncy)
    for q in range(len(query)):
        i = query[q]
        ci = cell[i]
        cx, cy = ci // ncy, ci % ncy
        best, bj, tie = np.inf, -1, False
        for r in range(rmax + 1):
            # every agent in a cell at ring distance > r is at least r h away in x or y
            if r > 0 and best < (r - 1) * h * ((r - 1) * h) * (1.0 - 1e-9):
                break
            for gx in range(max(cx - r, 0), min(cx + r + 1, ncx)):
                edge = gx == cx - r or gx == cx + r
                step = 1 if edge else 2 * r
                gy = cy - r
                while gy <= cy + r:
                    if 0 <= gy < ncy:
                        g = gx * ncy + gy
                        for t in range(start[g], start[g + 1]):
                            j = order[t]
                            if j == i:
                                continue
                            e = pos[i, 0] - sp[t, 0]
                            s = e * e
                            for c in range(1, d):
                                e = pos[i, c] - sp[t, c]
                                s += e * e
                            if s < best:
                                best, bj, tie = s, j, False
                            elif s == best and s > 0.0 and not tie:
                                # a tie matters only between agents at different positions
                                for c in range(d):
                                    if sp[t, c] != pos[bj, c]:
                                        tie = True
                    if step == 0:
                        break
                    gy += step
        out_d[q] = np.sqrt(best)
        out_j[q] = bj
        # coincident agents: the tree orders them (and the agent itself) its own way
        ok[q] = not tie and best > 0.0


def nearest_other(pos, query):
    """(distance (Q,), index (Q,), ok (Q,)) of each query agent's nearest other agent: the second
    column of ``cKDTree(pos).query(pos[query], k=2)`` (bit for bit; ``ok`` False where two agents
    tie at that distance or one coincides with the query agent: the tree's choice is its own).  None when the positions
    are not all finite or N < 2 (the caller uses the tree)."""
    N, d = pos.shape
    if N < 2 or d < 2 or not np.isfinite(pos).all():
        return None
    pos = np.ascontiguousarray(pos, dtype=np.float64)
    query = np.ascontiguousarray(query, dtype=np.int64)
    x0, y0 = float(pos[:, 0].min()), float(pos[:, 1].min())
    ex, ey = float(pos[:, 0].max()) - x0, float(pos[:, 1].max()) - y0
    # about two agents per occupied cell; at most ~N cells
    h = max(np.sqrt(max(ex * ey, 1e-300) / N) * 1.5, max(ex, ey) / 4096.0, 1e-9)
    ncx, ncy = int(ex / h) + 1, int(ey / h) + 1
    Q = len(query)
    out_d, out_j, ok = np.empty(Q), np.empty(Q, np.int64), np.empty(Q, np.bool_)
    _nearest_other_kernel(
        pos,
        query,
        h,
        x0,
        y0,
        ncx,
        ncy,
        np.empty(N, np.int64),
        np.empty(ncx * ncy + 1, np.int64),
        np.empty(N, np.int64),
        np.empty((N, d)),
        out_d,
        out_j,
        ok,
    )
    return out_d, out_j, ok
