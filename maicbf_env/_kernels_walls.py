"""Env kernels over the walls: the wall picks from the short lists, the lists' rebuild (relist), and
the exact nearest walls from a (cell, candidate) table (``worlds.py`` / ``scene_worlds.py``'s numpy
code is the reference: the same answers bit for bit)."""

from __future__ import annotations

import math

import numpy as np

from ._kernels_jit import lazy_jit

__all__ = ["wall_picks", "relist", "relist_write", "grid_walls"]


@lazy_jit
def _wall_picks_kernel(px, py, lx0, lx1, ly0, ly1, walls, kk, S, bits, radius, lim2, pad, d, idx, pts, ok):
    """``World._picks_from_lists`` then ``_finish_picks`` in one loop per point: the per-axis gaps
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
        for li in range(W):
            # interval_gap: np.maximum's (a >= b ? a : b), twice
            a = lx0[li, i] - x
            t = x - lx1[li, i]
            a = a if a >= t else t
            a = a if a >= 0.0 else 0.0
            b = ly0[li, i] - y
            t = y - ly1[li, i]
            b = b if b >= t else t
            b = b if b >= 0.0 else 0.0
            gx[li] = a
            gy[li] = b
            t = a * a
            t += b * b
            d2[li] = t
            keys[li] = (d2bits[li] & ~low) | li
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
    _wall_picks_kernel(
        np.ascontiguousarray(xy[:, 0]),
        np.ascontiguousarray(xy[:, 1]),
        c[0],
        c[1],
        c[2],
        c[3],
        np.ascontiguousarray(walls, dtype=np.int64),
        int(kk),
        int(S),
        int(bits),
        float(radius),
        float(lim2),
        np.asarray(pad, dtype=np.float64),
        d,
        idx,
        pts,
        ok,
    )
    return d, idx, pts, ok


@lazy_jit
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


@lazy_jit
def _relist_write(redo, cols, cnt, walls, b0, b1, b2, b3, w0, w1, w2, w3):
    """Write the rows' new lists into columns ``redo`` of the (W, n) lists (-1 and the pad box
    below each row's kept walls)."""
    W = walls.shape[0]
    for r in range(len(redo)):
        c = redo[r]
        for li in range(W):
            k = cols[r, li] if li < cnt[r] else -1
            walls[li, c] = k
            b0[li, c] = w0[k]
            b1[li, c] = w1[k]
            b2[li, c] = w2[k]
            b3[li, c] = w3[k]


def relist(rxy, g, cs, cell_boxes, grid, kk, radius, skin):
    """(cols (R, C), cnt (R,), reach2 (R,)) of ``_relist_kernel``."""
    R, C = len(rxy), grid.shape[1]
    cols = np.empty((R, C), dtype=np.int64)
    cnt = np.empty(R, dtype=np.int64)
    reach2 = np.empty(R)
    x0, y0, x1, y1 = cell_boxes
    _relist_kernel(
        np.ascontiguousarray(rxy[:, 0]),
        np.ascontiguousarray(rxy[:, 1]),
        int(g),
        float(cs),
        x0,
        y0,
        x1,
        y1,
        grid,
        int(kk),
        float(radius),
        float(skin),
        cols,
        cnt,
        reach2,
    )
    return cols, cnt, reach2


def relist_write(redo, cols, cnt, walls, boxes, wall_coords):
    _relist_write(np.ascontiguousarray(redo, dtype=np.int64), cols, cnt, walls, *boxes, *wall_coords)


@lazy_jit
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
    _grid_walls_kernel(
        np.ascontiguousarray(xy, dtype=np.float64),
        np.ascontiguousarray(cells, dtype=np.int64),
        grid,
        walls_padded,
        int(kk),
        float(radius),
        d,
        idx,
        pts,
    )
    return d, pts, idx
