"""Env kernels of the maze routes: the waypoint cache's moved rows, the waypoint legs and their
plan, and the next cell on the maze tree's path (``worlds.py``'s numpy code is the reference)."""

from __future__ import annotations

import numpy as np

from ._kernels_jit import lazy_jit

__all__ = ["waypoint_moved_kernel", "waypoint_legs_kernel", "waypoint_plan_kernel", "next_cell_kernel"]


@lazy_jit
def waypoint_moved_kernel(xy, origin, margin2, cells, g, cs, a, origin_out, margin2_out, changed):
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


@lazy_jit
def waypoint_legs_kernel(xy, goal_xy, same, centre, beyond, wp, rem):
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


@lazy_jit
def waypoint_plan_kernel(goal_xy, centres, cells, goal_cells, next_cells, hops, cell_size, same, centre, beyond):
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


@lazy_jit
def next_cell_kernel(a, b, depth, tin, tout, up, parent, nxt, hops):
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
