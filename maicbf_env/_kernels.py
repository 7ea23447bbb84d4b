"""Compiled (numba) kernels for the env's step: the observation assembly and the neighbour picks.

The numpy code in ``swarm.py`` stays the reference (and runs where numba is missing or
``MAICBF_KERNELS=numpy``); the kernel writes the same float32 values bit for bit (each entry is the
same float64 expression rounded once, absent entries the same signed zeros), which
tests/test_env_kernels.py checks.  Serial, on the calling thread, cached on disk.
"""

from __future__ import annotations

import importlib.util
import math
import os

import numpy as np

# numba is imported (and the kernels compiled or loaded from its cache) on the first step that
# uses them, not on ``import maicbf_env``
_AVAILABLE = importlib.util.find_spec("numba") is not None
_compiled: dict = {}


def available() -> bool:
    return _AVAILABLE


def enabled() -> bool:
    return _AVAILABLE and os.environ.get("MAICBF_KERNELS", "").strip().lower() != "numpy"


def _jit(fn):
    """A stand-in that compiles ``fn`` with numba on its first call (cached on disk)."""
    def call(*args):
        f = _compiled.get(fn.__name__)
        if f is None:
            import numba

            f = _compiled[fn.__name__] = numba.njit(cache=True, nogil=True, error_model="numpy")(fn)
        return f(*args)

    call.__name__ = call.__qualname__ = fn.__name__ + "_lazy"
    call.py_func = fn
    return call


@_jit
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
    """The (N, obs_dim) float32 observation (``Swarm._observe``'s blocks) in one pass."""
    N = state.shape[0]
    obs = np.empty((N, layout.dim), dtype=np.float32)
    K, Kw = d.shape[1], wd.shape[1]
    _obs_kernel(np.ascontiguousarray(state, dtype=np.float64), np.ascontiguousarray(goals, dtype=np.float64),
                np.ascontiguousarray(pos_idx, dtype=np.int64), np.ascontiguousarray(wp_rel, dtype=np.float64),
                np.ascontiguousarray(d, dtype=np.float64), np.ascontiguousarray(idx, dtype=np.int64),
                np.ascontiguousarray(wd, dtype=np.float64), np.ascontiguousarray(wpts, dtype=np.float64),
                np.ascontiguousarray(xy, dtype=np.float64), layout.waypoint.start,
                layout.neighbours.start if K else 0, layout.walls.start if Kw else 0, obs)
    return obs


@_jit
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
        for l in range(L):
            j = lst[l, i]
            acc = 0.0
            for c in range(dp):
                pj = pos[j, c] if j < N else 1e150
                t = pj - pos[i, c]
                acc += t * t
            d2[l] = acc
            keys[l] = (d2bits[l] & ~low) | l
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
            for l in range(L):  # the row in sorted order, negative (-1 - row) where not kept
                r = keys[l] & low
                if d2[r] <= thr * thr:
                    order_out[l, i] = r
                    cnt += 1
                else:
                    order_out[l, i] = -1 - r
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
    _picks_kernel(np.ascontiguousarray(pos, dtype=np.float64), np.ascontiguousarray(lst, dtype=np.int64), kk, S,
                  bits, float(radius), bool(rebuilt), d, idx, ok, order, keep)
    trimmed = None
    if rebuilt:
        width = max(1, int(keep.max(initial=0)))
        o = order[:width]
        kept = o >= 0
        sel = np.take_along_axis(lst, np.where(kept, o, -1 - o), axis=0)
        trimmed = np.where(kept, sel, N)
    return d, idx, ok, trimmed


@_jit
def _wall_picks_kernel(px, py, lx0, lx1, ly0, ly1, walls, kk, S, bits, radius, lim2, pad, d, idx, pts, ok):
    """``World._picks_from_lists`` then ``_finish_picks`` in one pass per point: the per-axis gaps
    and squared distances to its listed walls (``interval_gap``'s expression), the S smallest keys
    (squared distance with the list row in its lowest ``bits`` bits, as the numpy code sorts them),
    the ambiguity test, and the first kk picks' distance (hypot, inf beyond radius), wall index
    (-1 absent) and closest point (``np.clip``'s max-then-min; the pad box where absent).  Rows with
    ok False are redone exactly by the caller."""
    W, n = walls.shape
    low = (np.int64(1) << bits) - 1
    gx = np.empty(W)
    gy = np.empty(W)
    d2 = np.empty(W)
    keys = np.empty(W, dtype=np.int64)
    d2bits = d2.view(np.int64)
    m = min(kk, S)
    for i in range(n):
        x = px[i]
        y = py[i]
        for l in range(W):
            # interval_gap: np.maximum's (a >= b ? a : b), twice
            a = lx0[l, i] - x
            t = x - lx1[l, i]
            a = a if a >= t else t
            a = a if a >= 0.0 else 0.0
            b = ly0[l, i] - y
            t = y - ly1[l, i]
            b = b if b >= t else t
            b = b if b >= 0.0 else 0.0
            gx[l] = a
            gy[l] = b
            t = a * a
            t += b * b
            d2[l] = t
            keys[l] = (d2bits[l] & ~low) | l
        # partial insertion sort: the S smallest keys first, in order
        for u in range(1, W):
            v = keys[u]
            if u >= S and v >= keys[S - 1]:
                continue
            w = min(u, S) - 1
            if u >= S:
                keys[u] = keys[S - 1]
            while w >= 0 and keys[w] > v:
                if w + 1 < S:
                    keys[w + 1] = keys[w]
                w -= 1
            keys[w + 1] = v
        good = True
        for s in range(S - 1):
            r0 = keys[s] & low
            r1 = keys[s + 1] & low
            gap = d2[r1] > d2[r0] * (1.0 + 4e-9) or d2[r0] > lim2
            xl, xh, yl, yh = gx[r0], gx[r1], gy[r0], gy[r1]
            tie = ((xh == xl and yh == yl) or (xh == yl and yh == xl)) and r1 > r0
            if s < kk - 1:
                if not (tie or gap):
                    good = False
            elif S < W:
                if s == kk - 1:
                    if not gap:
                        # a tie then a gap: the next pair must be a gap
                        r2 = keys[s + 2] & low
                        gap2 = d2[r2] > d2[r1] * (1.0 + 4e-9) or d2[r1] > lim2
                        if not (tie and gap2):
                            good = False
            else:
                if not (tie or gap):
                    good = False
        ok[i] = good
        for s in range(m):
            r0 = keys[s] & low
            wk = walls[r0, i]
            h = math.hypot(gx[r0], gy[r0])
            if wk < 0:
                h = np.inf
            if h <= radius:
                d[i, s] = h
                idx[i, s] = wk
                bx0, bx1, by0, by1 = lx0[r0, i], lx1[r0, i], ly0[r0, i], ly1[r0, i]
            else:
                d[i, s] = np.inf
                idx[i, s] = -1
                bx0, bx1, by0, by1 = pad[0], pad[1], pad[2], pad[3]
            # np.clip's expression, signed zeros included: (x > lo ? x : lo), then (v < hi ? v : hi)
            v = x if x > bx0 else bx0
            pts[i, s, 0] = v if v < bx1 else bx1
            v = y if y > by0 else by0
            pts[i, s, 1] = v if v < by1 else by1
        for s in range(m, kk):
            d[i, s] = np.inf
            idx[i, s] = -1
            v = x if x > pad[0] else pad[0]
            pts[i, s, 0] = v if v < pad[1] else pad[1]
            v = y if y > pad[2] else pad[2]
            pts[i, s, 1] = v if v < pad[3] else pad[3]


def wall_picks(xy, walls, boxes, kk, radius, pad):
    """(d (n, kk), idx (n, kk), pts (n, kk, 2), ok (n,)) from the short lists (see the kernel)."""
    W, n = walls.shape
    S = min(kk + 2, W)
    bits = max(1, (W - 1).bit_length())
    lim2 = (radius * (1.0 + 1e-9)) ** 2 if radius > 0 else -1.0
    d = np.empty((n, kk))
    idx = np.empty((n, kk), dtype=np.int64)
    pts = np.empty((n, kk, 2))
    ok = np.empty(n, dtype=np.bool_)
    c = [np.ascontiguousarray(b, dtype=np.float64) for b in boxes]
    _wall_picks_kernel(np.ascontiguousarray(xy[:, 0]), np.ascontiguousarray(xy[:, 1]), c[0], c[1], c[2], c[3],
                       np.ascontiguousarray(walls, dtype=np.int64), int(kk), int(S), int(bits), float(radius),
                       float(lim2), np.asarray(pad, dtype=np.float64), d, idx, pts, ok)
    return d, idx, pts, ok


@_jit
def _relist_kernel(rx, ry, g, cs, cx0, cy0, cx1, cy1, grid, kk, radius, skin, cols, cnt, reach2):
    """``World._relist``'s per-row part: each point's grid cell (``cell_of``), the squared distances
    to the cell's candidates (``_cell_offsets``; pad columns inf), the kk-th smallest, the threshold
    min(radius + skin, d_k + 2 skin), the kept candidates in column order (cols (R, C), cnt), and
    the squared distance it may move and keep the list (``_cell_edge_margin``, clipped)."""
    R = len(rx)
    C = grid.shape[1]
    d2 = np.empty(C)
    best = np.empty(kk)
    for r in range(R):
        x = rx[r]
        y = ry[r]
        i = int(x / cs)
        i = min(max(i, 0), g - 1)
        j = int(y / cs)
        j = min(max(j, 0), g - 1)
        cell = i * g + j
        nb = 0
        for q in range(C):
            a = cx0[cell, q] - x
            t = x - cx1[cell, q]
            a = a if a >= t else t
            a = a if a >= 0.0 else 0.0
            b = cy0[cell, q] - y
            t = y - cy1[cell, q]
            b = b if b >= t else t
            b = b if b >= 0.0 else 0.0
            v = a * a
            v += b * b
            d2[q] = v
            # the kk smallest so far, sorted (insertion)
            if nb < kk:
                w = nb
                nb += 1
            elif v < best[kk - 1]:
                w = kk - 1
            else:
                continue
            while w > 0 and best[w - 1] > v:
                best[w] = best[w - 1]
                w -= 1
            best[w] = v
        dk = np.sqrt(best[kk - 1])
        thr = min(radius + skin, dk + 2.0 * skin) * (1.0 + 1e-9) + 1e-12
        t2 = thr * thr
        n = 0
        for q in range(C):
            if d2[q] <= t2:
                cols[r, n] = grid[cell, q]
                n += 1
        cnt[r] = n
        # _cell_edge_margin, then clip(min(m, 0.99 skin), 0) squared
        m = np.inf
        if i > 0:
            m = min(m, x - i * cs)
        if i < g - 1:
            m = min(m, (i + 1) * cs - x)
        if j > 0:
            m = min(m, y - j * cs)
        if j < g - 1:
            m = min(m, (j + 1) * cs - y)
        m -= 1e-9 * (1.0 + max(abs(x), abs(y)))
        m = min(m, 0.99 * skin)
        m = m if m > 0.0 else 0.0
        reach2[r] = m * m


@_jit
def _relist_write(redo, cols, cnt, walls, b0, b1, b2, b3, w0, w1, w2, w3):
    """Write the rows' new lists into columns ``redo`` of the (W, n) lists (-1 and the pad box
    below each row's kept walls)."""
    W = walls.shape[0]
    for r in range(len(redo)):
        c = redo[r]
        for l in range(W):
            k = cols[r, l] if l < cnt[r] else -1
            walls[l, c] = k
            b0[l, c] = w0[k]
            b1[l, c] = w1[k]
            b2[l, c] = w2[k]
            b3[l, c] = w3[k]


def relist(rxy, g, cs, cell_boxes, grid, kk, radius, skin):
    """(cols (R, C), cnt (R,), reach2 (R,)) of ``_relist_kernel``."""
    R, C = len(rxy), grid.shape[1]
    cols = np.empty((R, C), dtype=np.int64)
    cnt = np.empty(R, dtype=np.int64)
    reach2 = np.empty(R)
    x0, y0, x1, y1 = cell_boxes
    _relist_kernel(np.ascontiguousarray(rxy[:, 0]), np.ascontiguousarray(rxy[:, 1]), int(g), float(cs), x0, y0, x1,
                   y1, grid, int(kk), float(radius), float(skin), cols, cnt, reach2)
    return cols, cnt, reach2


def relist_write(redo, cols, cnt, walls, boxes, wall_coords):
    _relist_write(np.ascontiguousarray(redo, dtype=np.int64), cols, cnt, walls, *boxes, *wall_coords)


@_jit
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
    occ = _verlet_kernel(pos, h, r2, float(lo[0]), float(lo[1]), ncy, False, cell, start, order, cnt,
                         np.empty((1, 1), np.intp))
    if occ > max_occupancy:
        return None, True
    lst = np.full((int(cnt.max()), N), N, dtype=np.intp)
    _verlet_kernel(pos, h, r2, float(lo[0]), float(lo[1]), ncy, True, cell, start, order, cnt, lst)
    return lst, False


@_jit
def _waypoint_moved_kernel(xy, origin, margin2, cells, g, cs, a, origin_out, margin2_out, changed):
    """``World._waypoint_cache``'s per-call part: the rows that moved farther from where their cell
    was computed than their margin (nan counts as moved), their cell now (``cell_of``), origin and
    margin (``_cell_margin2``), into fresh arrays; ``changed`` gets the rows whose cell changed.
    Returns (moved, changed) counts."""
    N = len(xy)
    nm = 0
    nc = 0
    for r in range(N):
        x = xy[r, 0]
        y = xy[r, 1]
        e0 = x - origin[r, 0]
        e1 = y - origin[r, 1]
        if e0 * e0 + e1 * e1 < margin2[r]:
            a[r] = cells[r]
            origin_out[r, 0] = origin[r, 0]
            origin_out[r, 1] = origin[r, 1]
            margin2_out[r] = margin2[r]
            continue
        nm += 1
        i = min(max(int(x / cs), 0), g - 1)
        j = min(max(int(y / cs), 0), g - 1)
        c = i * g + j
        a[r] = c
        if c != cells[r]:
            changed[nc] = r
            nc += 1
        origin_out[r, 0] = x
        origin_out[r, 1] = y
        m = np.inf
        if i > 0:
            m = min(m, x - i * cs)
        if i < g - 1:
            m = min(m, (i + 1) * cs - x)
        if j > 0:
            m = min(m, y - j * cs)
        if j < g - 1:
            m = min(m, (j + 1) * cs - y)
        m -= 1e-9 * (1.0 + max(abs(x), abs(y)))
        margin2_out[r] = m * m if m > 0 else -1.0
    return nm, nc


@_jit
def _waypoint_legs_kernel(xy, goal_xy, same, centre, beyond, wp, rem):
    """``World.next_waypoint``'s last leg: the waypoint (the goal in its cell, else the next cell's
    centre) and the remaining length (the leg's norm, two squares, plus the path beyond)."""
    for r in range(len(xy)):
        if same[r]:
            w0, w1 = goal_xy[r, 0], goal_xy[r, 1]
        else:
            w0, w1 = centre[r, 0], centre[r, 1]
        wp[r, 0] = w0
        wp[r, 1] = w1
        v0 = w0 - xy[r, 0]
        v1 = w1 - xy[r, 1]
        t = np.sqrt(v0 * v0 + v1 * v1)
        t += beyond[r]
        rem[r] = t


@_jit
def _waypoint_plan_kernel(goal_xy, centres, cells, goal_cells, next_cells, hops, cell_size, same, centre, beyond):
    """``World.next_waypoint``'s cached legs: whether the row is in its goal's cell, the next cell's
    centre, and the path length beyond the waypoint (hops * cell size + the goal's offset from its
    cell's centre; 0 in the goal cell)."""
    for r in range(len(cells)):
        s = cells[r] == goal_cells[r]
        same[r] = s
        nc = next_cells[r]
        centre[r, 0] = centres[nc, 0]
        centre[r, 1] = centres[nc, 1]
        if s:
            beyond[r] = 0.0
        else:
            gc = goal_cells[r]
            g0 = goal_xy[r, 0] - centres[gc, 0]
            g1 = goal_xy[r, 1] - centres[gc, 1]
            beyond[r] = hops[r] * cell_size + np.sqrt(g0 * g0 + g1 * g1)


@_jit
def _next_cell_kernel(a, b, depth, tin, tout, up, parent, nxt, hops):
    """``World._next_cell`` (and ``_tree_distance``) row by row: the next cell on the maze tree's
    path from a to b (binary lifting) and its hops to b; integer arithmetic, the same answers."""
    L = up.shape[0]
    for r in range(len(a)):
        ar, br = a[r], b[r]
        anc = tin[ar] <= tin[br] and tin[br] < tout[ar]
        steps = depth[br] - depth[ar] - 1 if (anc and ar != br) else 0
        node = br
        for j in range(L):
            if (steps >> j) & 1 == 1:
                node = up[j, node]
        n = br if ar == br else (node if anc else parent[ar])
        nxt[r] = n
        x, y = n, br
        if depth[x] < depth[y]:
            x, y = y, x
        diff = depth[x] - depth[y]
        for j in range(L):
            if (diff >> j) & 1 == 1:
                x = up[j, x]
        for j in range(L - 1, -1, -1):
            ux, uy = up[j, x], up[j, y]
            if ux != uy:
                x, y = ux, uy
        lca = x if x == y else parent[x]
        hops[r] = depth[n] + depth[br] - 2 * depth[lca]


@_jit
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
    _nearest_other_kernel(pos, query, h, x0, y0, ncx, ncy, np.empty(N, np.int64),
                          np.empty(ncx * ncy + 1, np.int64), np.empty(N, np.int64), np.empty((N, d)), out_d, out_j,
                          ok)
    return out_d, out_j, ok


@_jit
def _grid_walls_kernel(xy, cells, grid, walls_padded, kk, radius, d_out, idx_out, pts_out):
    """``World._nearest_exact`` row by row on a (cell, candidate) wall table: each candidate's
    distance by ``point_box_distance_pairs``' expression (the gaps, then hypot), the kk nearest within
    radius kept in a stable insertion (ties in candidate order), inf / -1 beyond; the closest points
    by ``point_box_closest`` (the pad row -1 included)."""
    C = grid.shape[1]
    # hypot is the costly part: a candidate whose squared gap is clearly beyond the radius, or beyond
    # the kk-th kept one's, cannot be kept (hypot is within an ulp of sqrt(d2): the 1e-12 margin
    # leaves every possible tie to the exact comparison)
    lim2 = radius * radius * (1.0 + 1e-12)
    d2k = np.empty(kk)
    for r in range(xy.shape[0]):
        px, py = xy[r, 0], xy[r, 1]
        m = 0
        for c in range(C):
            w = grid[cells[r], c]
            if w < 0:
                continue
            gx = max(max(walls_padded[w, 0] - px, px - walls_padded[w, 2]), 0.0)
            gy = max(max(walls_padded[w, 1] - py, py - walls_padded[w, 3]), 0.0)
            g2 = gx * gx + gy * gy
            if g2 > lim2 or (m == kk and g2 > d2k[kk - 1] * (1.0 + 1e-12)):
                continue
            dd = math.hypot(gx, gy)
            if not dd <= radius:
                continue
            if m < kk or dd < d_out[r, m - 1]:
                j = m if m < kk else kk - 1
                while j > 0 and d_out[r, j - 1] > dd:
                    d_out[r, j] = d_out[r, j - 1]
                    idx_out[r, j] = idx_out[r, j - 1]
                    d2k[j] = d2k[j - 1]
                    j -= 1
                d_out[r, j] = dd
                idx_out[r, j] = w
                d2k[j] = g2
                if m < kk:
                    m += 1
        for j in range(m, kk):
            d_out[r, j] = np.inf
            idx_out[r, j] = -1
        for j in range(kk):
            w = idx_out[r, j]
            pts_out[r, j, 0] = min(max(px, walls_padded[w, 0]), walls_padded[w, 2])
            pts_out[r, j, 1] = min(max(py, walls_padded[w, 1]), walls_padded[w, 3])


def grid_walls(xy, cells, grid, walls_padded, kk, radius):
    """(distance (N, kk), closest point (N, kk, 2), wall index (N, kk)) from a wall table (see
    ``_grid_walls_kernel``)."""
    N = len(xy)
    d, idx, pts = np.empty((N, kk)), np.empty((N, kk), dtype=np.int64), np.empty((N, kk, 2))
    _grid_walls_kernel(np.ascontiguousarray(xy, dtype=np.float64), np.ascontiguousarray(cells, dtype=np.int64),
                       grid, walls_padded, int(kk), float(radius), d, idx, pts)
    return d, pts, idx
