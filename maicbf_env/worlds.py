"""Floor plans: the empty and the maze world, walls as axis-aligned boxes, start/goal sampling.

Everything is in metres in the xy plane; walls are full height (quadrotors fly in a vertical band).
The world is the square ``[0, size]^2`` closed by four boundary walls just outside it.  The maze
is a seeded random spanning tree (randomised depth-first search) on ``cell_size`` cells, like the
paper's figure, so every cell is reachable from every other through exactly one path.

Wall queries (distance to the nearest walls, nearby walls for the safety filter) go through a grid
index built once per world, so they cost O(N) per call, not O(N * W).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from . import _kernels

__all__ = ["World", "BlockWorld", "make_world", "point_box_distance_pairs", "paper_maze_walls",
           "PAPER_MAZE_BLOCKS", "PAPER_MAZE_Z_BAND", "WORLDS"]

WORLDS = ("empty", "maze", "paper_maze")


def point_box_closest(points: np.ndarray, boxes: np.ndarray) -> np.ndarray:
    """Closest point of each box to each point; points (..., 2), boxes (..., 4) broadcast."""
    return np.stack(
        (np.clip(points[..., 0], boxes[..., 0], boxes[..., 2]), np.clip(points[..., 1], boxes[..., 1], boxes[..., 3])),
        axis=-1,
    )


def interval_gap(lo, hi, box_lo, box_hi) -> np.ndarray:
    """Gap between the intervals [lo, hi] and [box_lo, box_hi] (0 where they overlap), elementwise:
    ``max(box_lo - hi, lo - box_hi, 0)``; a point is the interval lo = hi.  The one expression of
    every point-box and cell-box distance here (and in the metrics and the safety filter)."""
    gap = np.asarray(box_lo - hi)
    np.maximum(gap, lo - box_hi, out=gap)
    np.maximum(gap, 0.0, out=gap)
    return gap


def point_box_distance_pairs(points: np.ndarray, boxes: np.ndarray) -> np.ndarray:
    """Distance from points (..., 2) to boxes (..., 4), elementwise with broadcasting (0 inside)."""
    px, py = points[..., 0], points[..., 1]
    return np.hypot(interval_gap(px, px, boxes[..., 0], boxes[..., 2]), interval_gap(py, py, boxes[..., 1], boxes[..., 3]))


def _box_dist2(x0, x1, y0, y1, px, py):
    """Per-axis gaps and squared distance from points (px, py) to boxes [x0, x1] x [y0, y1]."""
    dx = interval_gap(px, px, x0, x1)
    dy = interval_gap(py, py, y0, y1)
    d2 = dx * dx
    d2 += dy * dy
    return dx, dy, d2


def _low_mask(width: int) -> np.int64:
    """Mask of the low bits that hold a column index below ``width`` in a packed sort key."""
    return np.int64((1 << max(1, (width - 1).bit_length())) - 1)


@dataclass
class _GridTables:
    """The wall grid as per-cell box coordinates ((G, C) each, pad columns: a box at infinity),
    the walls' coordinates ((W + 1,) each, the pad box last), and the short candidate lists kept
    for repeated callers (keyed by (k, radius, n))."""

    grid: np.ndarray
    walls_padded: np.ndarray
    cell_boxes: tuple  # (x0, y0, x1, y1)
    wall_coords: tuple  # (x0, x1, y0, y1)
    grid_flat: np.ndarray
    lists: dict = field(default_factory=dict)


@dataclass
class _ShortLists:
    """Per point (column), the walls that can still be among its k nearest while it stays within
    sqrt(reach2) of ``origin``: wall indices (L, N) (-1: the pad box) and their boxes (x0, x1, y0, y1).
    ``walls`` None: the caller was seen once, no lists yet."""

    origin: np.ndarray
    reach2: np.ndarray | None = None
    walls: np.ndarray | None = None
    boxes: tuple | None = None


@dataclass
class _Picks:
    """The k + 2 nearest candidates per point, sample-major (S, N): their column in the scanned
    set, wall index, per-axis offsets and squared distance; boxes of the first k."""

    col: np.ndarray
    wall: np.ndarray
    dx: np.ndarray
    dy: np.ndarray
    d2: np.ndarray
    boxes: tuple  # (x0, x1, y0, y1), (k, N) each
    width: int  # candidates scanned per point


@dataclass
class _WaypointCache:
    """``next_waypoint``'s per-row state for one set of goals: every part of the answer but the last
    leg depends only on (cell, goal cell), and a row keeps its cell while it stays closer to
    ``origin`` than sqrt(margin2)."""

    tree: dict
    centres: np.ndarray
    origin: np.ndarray
    margin2: np.ndarray
    cells: np.ndarray
    goals: np.ndarray
    goal_cells: np.ndarray
    next_cells: np.ndarray
    hops: np.ndarray
    legs: tuple | None = None  # (same cell, next centre, path length beyond the waypoint)


@dataclass
class World:
    """A floor plan with box walls and a grid index over them."""

    kind: str
    size: float
    walls: np.ndarray  # (W, 4) [xmin, ymin, xmax, ymax]
    cell_size: float
    wall_thickness: float
    query_radius: float  # the grid index returns every wall within this distance of a point
    # maze tree over cells (None for the empty world): parent, depth, Euler tour times, lifting table
    maze_tree: dict | None = field(default=None, repr=False)
    # the arena's ceiling over the floor z = 0 (metres) for 3-D agents; None: planar (no altitude)
    height: float | None = None

    def __post_init__(self) -> None:
        self.n_cells_side = max(1, int(round(self.size / self.cell_size)))
        self._build_wall_grid()

    # ------------------------------------------------------------------ grid index
    def _build_wall_grid(self) -> None:
        """For each index cell, the walls within ``query_radius`` of any point of the cell.

        Built from each wall's neighbourhood of cells (O(W) pairs), not a cells x walls table."""
        g = self.n_cells_side
        c = self.size / g
        w = self.walls
        r = self.query_radius
        reach = int(np.ceil(r / c)) + 1
        i0 = np.clip(np.floor(w[:, 0] / c).astype(np.int64), 0, g - 1)
        j0 = np.clip(np.floor(w[:, 1] / c).astype(np.int64), 0, g - 1)
        span_i = np.clip(np.ceil((w[:, 2] - w[:, 0]) / c).astype(np.int64), 0, g)
        span_j = np.clip(np.ceil((w[:, 3] - w[:, 1]) / c).astype(np.int64), 0, g)
        rows, cols = [], []
        widx = np.arange(len(w))
        for di in range(-reach, int(span_i.max(initial=0)) + reach + 1):
            for dj in range(-reach, int(span_j.max(initial=0)) + reach + 1):
                ci, cj = i0 + di, j0 + dj
                ok = (ci >= 0) & (ci < g) & (cj >= 0) & (cj < g) & (di <= span_i + reach) & (dj <= span_j + reach)
                if not ok.any():
                    continue
                cell_box = np.stack([ci * c, cj * c, (ci + 1) * c, (cj + 1) * c], 1)
                sx = interval_gap(cell_box[:, 0], cell_box[:, 2], w[:, 0], w[:, 2])
                sy = interval_gap(cell_box[:, 1], cell_box[:, 3], w[:, 1], w[:, 3])
                ok &= np.hypot(sx, sy) <= r
                rows.append((ci * g + cj)[ok])
                cols.append(widx[ok])
        rows = np.concatenate(rows) if rows else np.zeros(0, np.int64)
        cols = np.concatenate(cols) if cols else np.zeros(0, np.int64)
        order = np.lexsort((cols, rows))
        rows, cols = rows[order], cols[order]
        counts = np.bincount(rows, minlength=g * g)
        kmax = max(1, int(counts.max(initial=0)))
        index = np.full((g * g, kmax), -1, dtype=np.int64)
        starts = np.concatenate([[0], np.cumsum(counts)[:-1]])
        slot = np.arange(len(rows)) - starts[rows]
        index[rows, slot] = cols
        self.wall_grid = index
        self.grid_cell = c
        # padded wall array: the pad row (index -1) is a box far away
        far = np.array([[1e9, 1e9, 1e9 + 1, 1e9 + 1]])
        self.walls_padded = np.concatenate([w, far], axis=0) if len(w) else far

    def cell_of(self, xy: np.ndarray) -> np.ndarray:
        g = self.n_cells_side
        ij = np.clip((xy / self.grid_cell).astype(np.int64), 0, g - 1)
        return ij[..., 0] * g + ij[..., 1]

    def candidate_walls(self, xy: np.ndarray) -> np.ndarray:
        """(N, K) wall indices (padded with -1) containing every wall within query_radius of xy."""
        return self.wall_grid[self.cell_of(xy)]

    def nearest_walls(self, xy: np.ndarray, k: int, radius: float | None = None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The k nearest walls (within ``radius`` <= query_radius) of each point.

        Returns (distance (N, k) with inf padding, closest point (N, k, 2), wall index (N, k), -1 pad).
        Walls at exactly the same distance (e.g. two walls sharing the closest corner) come in their
        ``candidate_walls`` order (ascending wall index).

        The result is the exact one of ``_nearest_exact`` (every candidate's distance by
        ``point_box_distance_pairs``, stable order); it is computed faster:

        * the k + 2 nearest candidates are picked on squared distances packed with the candidate's
          column into one sort key, and only the k kept get their exact distance; rows where the
          pick could differ from the exact order (two picks that are neither an exact tie, i.e. the
          same offsets to their walls, nor 4e-9 apart in squared distance) are redone exactly;
        * for a caller that asks again for the same rows (the environment, every step), each row
          keeps the short list of candidates that can still be among its k nearest while the point
          stays in its cell and within ``skin`` of where the list was made (walls farther than
          ``min(radius + skin, d_k + 2 skin)`` then, d_k the k-th distance, cannot be), so that
          only those are scanned; rows that moved are listed again.
        """
        radius = self.query_radius if radius is None else radius
        n_cand = self.wall_grid.shape[1]
        kk = min(k, n_cand)
        n = len(xy)
        if (kk >= 1 and n > 0 and isinstance(xy, np.ndarray) and xy.dtype == np.float64 and xy.ndim == 2
                and xy.shape[1] == 2 and n_cand < (1 << 16) and (np.abs(xy) < 1e8).all()):
            d, idx, pts = self._nearest_fast(xy, kk, radius)
        else:
            xy = np.asarray(xy)
            d, idx = self._nearest_exact(xy, self.cell_of(xy), kk, radius)
            pts = point_box_closest(xy[:, None, :], self.walls_padded[idx])
        if kk < k:  # pad to k columns
            pad = k - kk
            d = np.concatenate([d, np.full((len(xy), pad), np.inf)], 1)
            idx = np.concatenate([idx, np.full((len(xy), pad), -1)], 1)
            pts = np.concatenate([pts, np.zeros((len(xy), pad, 2))], 1)
        return d, pts, idx

    def _nearest_exact(self, xy, cells, kk, radius):
        """Reference: exact distances to all candidates, stable order (ties by column)."""
        cand = self.wall_grid[cells]
        dist = point_box_distance_pairs(xy[:, None, :], self.walls_padded[cand])
        dist = np.where((cand >= 0) & (dist <= radius), dist, np.inf)
        part = np.argsort(dist, axis=1, kind="stable")[:, :kk]
        dd = np.take_along_axis(dist, part, 1)
        return dd, np.where(np.isfinite(dd), np.take_along_axis(cand, part, 1), -1)

    def _grid_tables(self) -> _GridTables:
        tabs = self.__dict__.get("_nearest_tables")
        if tabs is None or tabs.grid is not self.wall_grid or tabs.walls_padded is not self.walls_padded:
            wpad = self.walls_padded
            boxes = wpad[self.wall_grid]  # (G, C, 4); pad columns -> a box infinitely far away
            pad = self.wall_grid < 0
            tabs = self._nearest_tables = _GridTables(
                self.wall_grid, wpad, tuple(np.where(pad, np.inf, boxes[..., q]) for q in range(4)),
                tuple(np.ascontiguousarray(wpad[:, q]) for q in (0, 2, 1, 3)), self.wall_grid.ravel())
        return tabs

    def _cell_offsets(self, tabs: _GridTables, cells, pts):
        """(dx, dy, d2) from each point to every candidate of its cell (pad: inf), (r, C) each."""
        x0, y0, x1, y1 = tabs.cell_boxes
        return _box_dist2(x0[cells], x1[cells], y0[cells], y1[cells], pts[:, 0:1], pts[:, 1:2])

    def _cell_edge_margin(self, pts: np.ndarray, cells: np.ndarray) -> np.ndarray:
        """Distance from each point to its grid cell's edges (the grid's outer edges clip: inf),
        less a rounding allowance: a point that moves less than that stays in the cell."""
        g, cs = self.n_cells_side, self.grid_cell
        ci, cj = np.divmod(cells, g)
        m = np.minimum(np.where(ci > 0, pts[:, 0] - ci * cs, np.inf),
                       np.where(ci < g - 1, (ci + 1) * cs - pts[:, 0], np.inf))
        m = np.minimum(m, np.where(cj > 0, pts[:, 1] - cj * cs, np.inf))
        m = np.minimum(m, np.where(cj < g - 1, (cj + 1) * cs - pts[:, 1], np.inf))
        m -= 1e-9 * (1.0 + np.abs(pts).max(axis=1))
        return m

    def _nearest_fast(self, xy, kk, radius):
        tabs = self._grid_tables()
        lists, cells = self._short_lists(tabs, xy, kk, radius)
        if lists is None:
            picks = self._picks_from_grid(tabs, xy, cells, kk)
        elif _kernels.enabled():  # picks and finish in one kernel pass (the same answers, bit for bit)
            pad = tuple(float(c[-1]) for c in tabs.wall_coords)
            d, idx, pts, ok = _kernels.wall_picks(xy, lists.walls, lists.boxes, kk, radius, pad)
            if not ok.all():
                rows = np.flatnonzero(~ok)
                d[rows], idx[rows] = self._nearest_exact(xy[rows], self.cell_of(xy[rows]), kk, radius)
                pts[rows] = point_box_closest(xy[rows, None, :], self.walls_padded[idx[rows]])
            return d, idx, pts
        else:
            picks = self._picks_from_lists(lists, xy, kk)
        return self._finish_picks(tabs, picks, xy, cells, kk, radius)

    def _short_lists(self, tabs: _GridTables, xy, kk, radius):
        """The rows' short candidate lists when this caller repeats itself (else None, with the
        rows' cells).  A row's list stays valid while its point is within sqrt(reach2) of where it
        was made: reach <= skin, and <= the distance from there to its cell's edges."""
        n = len(xy)
        skin = 0.08 * self.cell_size
        key = (kk, float(radius), n)
        ent = tabs.lists.pop(key, None)
        if ent is not None:  # most recently used last: eviction below drops the least recently used (a
            tabs.lists[key] = ent  # caller with a new row count every call must not evict the env's lists)
        lists = redo = None
        if ent is not None:
            e = xy - ent.origin
            e *= e
            e2 = e[:, 0] + e[:, 1]
            if ent.walls is None:  # seen once: lists pay off if the caller repeats its rows
                if np.count_nonzero(e2 < (0.99 * skin) ** 2) >= n / 2:
                    far = tuple(np.full((1, n), c[-1]) for c in tabs.wall_coords)
                    lists = _ShortLists(xy.copy(), np.zeros(n), np.full((1, n), -1), far)
                    redo = np.arange(n)
            else:
                valid = e2 < ent.reach2
                if np.count_nonzero(valid) >= n / 10:  # still mostly the same rows
                    lists, redo = ent, np.flatnonzero(~valid)
        if lists is None:  # first call, or other rows than last time: remember, no lists yet
            if ent is None and len(tabs.lists) >= 4:
                tabs.lists.pop(next(iter(tabs.lists)))
            tabs.lists[key] = _ShortLists(xy.copy())
            return None, self.cell_of(xy)
        if len(redo):
            tabs.lists[key] = lists = self._relist(tabs, lists, xy, redo, kk, radius, skin)
        return lists, None

    def _relist(self, tabs: _GridTables, lists: _ShortLists, xy, redo, kk, radius, skin) -> _ShortLists:
        """New lists with the rows ``redo`` listed again from their cells' candidates (new arrays,
        not in-place updates: a concurrent caller may be reading the old ones)."""
        rxy = xy[redo]
        if _kernels.enabled():  # the same lists in two kernel passes (bit for bit)
            return self._relist_compiled(tabs, lists, rxy, redo, kk, radius, skin)
        rc = self.cell_of(rxy)
        _, _, d2 = self._cell_offsets(tabs, rc, rxy)
        dk = np.sqrt(np.partition(d2, kk - 1, axis=1)[:, kk - 1])
        thr = np.minimum(radius + skin, dk + 2.0 * skin) * (1.0 + 1e-9) + 1e-12
        keep = d2 <= (thr * thr)[:, None]
        w = max(1, int(keep.sum(axis=1).max()))
        order = np.argsort(~keep, axis=1, kind="stable")[:, :w]  # kept, in column order
        new = np.take_along_axis(self.wall_grid[rc], order, 1)
        new[~np.take_along_axis(keep, order, 1)] = -1
        new = new.T
        walls, boxes = lists.walls, lists.boxes
        W = walls.shape[0]
        if w > W:  # widen (pad: -1, the far box)
            walls = np.concatenate([walls, np.full((w - W, len(xy)), -1)], 0)
            boxes = tuple(np.concatenate([c, np.full((w - W, len(xy)), wc[-1])], 0)
                          for c, wc in zip(boxes, tabs.wall_coords))
        else:
            walls, boxes = walls.copy(), tuple(c.copy() for c in boxes)
            if w < W:
                new = np.concatenate([new, np.full((W - w, len(redo)), -1)], 0)
        origin, reach2 = lists.origin.copy(), lists.reach2.copy()
        walls[:, redo] = new
        for c, wc in zip(boxes, tabs.wall_coords):
            c[:, redo] = np.take(wc, new)
        v = np.clip(np.minimum(self._cell_edge_margin(rxy, rc), 0.99 * skin), 0.0, None)
        origin[redo], reach2[redo] = rxy, v * v
        return _ShortLists(origin, reach2, walls, boxes)

    def _relist_compiled(self, tabs: _GridTables, lists: _ShortLists, rxy, redo, kk, radius, skin) -> _ShortLists:
        cols, cnt, reach2_new = _kernels.relist(rxy, self.n_cells_side, self.grid_cell, tabs.cell_boxes,
                                                self.wall_grid, kk, radius, skin)
        w = max(1, int(cnt.max(initial=0)))
        W, n = lists.walls.shape
        if w > W:  # widen (pad: -1, the far box)
            walls = np.concatenate([lists.walls, np.full((w - W, n), -1)], 0)
            boxes = tuple(np.concatenate([c, np.full((w - W, n), wc[-1])], 0)
                          for c, wc in zip(lists.boxes, tabs.wall_coords))
        else:
            # in place: copying the (W, n) arrays every step cost more than the re-listing at 10^4
            # rows.  The lists belong to this world, which one env and its filter call in turn
            walls, boxes = lists.walls, lists.boxes
        _kernels.relist_write(redo, cols, cnt, walls, boxes, tabs.wall_coords)
        origin, reach2 = lists.origin, lists.reach2
        origin[redo], reach2[redo] = rxy, reach2_new
        return _ShortLists(origin, reach2, walls, boxes)

    def _picks_from_grid(self, tabs: _GridTables, xy, cells, kk) -> _Picks:
        """Picks among every candidate of each point's cell."""
        n, width = len(xy), self.wall_grid.shape[1]
        S = min(kk + 2, width)  # kk, and two more to see past exact ties at the end
        low = _low_mask(width)
        col = np.arange(width, dtype=np.int64)
        sel = np.empty((n, S), dtype=np.int64)
        block = 2048  # rows per block, so that the (block, C) temporaries stay in cache
        for s0 in range(0, n, block):
            _, _, d2 = self._cell_offsets(tabs, cells[s0:s0 + block], xy[s0:s0 + block])
            key = d2.view(np.int64)  # non-negative doubles order like their bit patterns
            key &= ~low
            key |= col
            key.sort(axis=1)
            sel[s0:s0 + block] = key[:, :S]
        sel &= low
        sel = np.ascontiguousarray(sel.T)
        wall = np.take(tabs.grid_flat, sel + cells * width)
        bx0, bx1, by0, by1 = (np.take(c, wall) for c in tabs.wall_coords)
        pdx, pdy, pd2 = _box_dist2(bx0, bx1, by0, by1, xy[:, 0], xy[:, 1])
        return _Picks(sel, wall, pdx, pdy, pd2, (bx0[:kk], bx1[:kk], by0[:kk], by1[:kk]), width)

    def _picks_from_lists(self, lists: _ShortLists, xy, kk) -> _Picks:
        """Picks among each point's short list."""
        n, width = len(xy), lists.walls.shape[0]
        S = min(kk + 2, width)
        low = _low_mask(width)
        lx0, lx1, ly0, ly1 = lists.boxes  # the listed walls' boxes (pad -1: the far box)
        ldx, ldy, d2 = _box_dist2(lx0, lx1, ly0, ly1, xy[:, 0], xy[:, 1])
        # key: the squared distance with the list row in its lowest mantissa bits (finite and
        # non-negative, so doubles order like their bit patterns), sorted along rows
        key = d2.view(np.int64) & ~low
        key |= np.arange(width, dtype=np.int64)[:, None]
        key = np.ascontiguousarray(key.T).view(np.float64)
        key.sort(axis=1)
        sel = np.ascontiguousarray(key[:, :S].T).view(np.int64) & low
        flat = sel * n
        flat += np.arange(n)
        fk = flat[:kk]
        boxes = tuple(np.take(c, fk) for c in (lx0, lx1, ly0, ly1))
        return _Picks(sel, np.take(lists.walls, flat), np.take(ldx, flat), np.take(ldy, flat), np.take(d2, flat),
                      boxes, width)

    def _finish_picks(self, tabs: _GridTables, picks: _Picks, xy, cells, kk, radius):
        """(distance, wall index, closest point) of the first kk picks; rows whose picks could differ
        from the exact order are redone exactly."""
        n = len(xy)
        xr, yr = np.ascontiguousarray(xy[:, 0]), np.ascontiguousarray(xy[:, 1])
        pdx, pdy, pd2, sel = picks.dx, picks.dy, picks.d2, picks.col
        S = len(pd2)
        # The picks are in exact (distance, column) order and hold the exact first kk unless
        # rounding could have swapped two distances.  Consecutive picks must be 4e-9 apart in
        # squared distance (or lie beyond the radius), or be exact ties (the same offsets to
        # their boxes) in column order; after pick kk - 1 a gap must come before the picks
        # run out (it separates them from every candidate not picked).
        lim2 = (radius * (1.0 + 1e-9)) ** 2 if radius > 0 else -1.0
        gap = pd2[1:] > pd2[:-1] * (1.0 + 4e-9)
        gap |= pd2[:-1] > lim2
        xl, xh, yl, yh = pdx[:-1], pdx[1:], pdy[:-1], pdy[1:]
        tie = ((xh == xl) & (yh == yl)) | ((xh == yl) & (yh == xl))
        tie &= sel[1:] > sel[:-1]
        fine = tie | gap
        ok = fine[:kk - 1].all(axis=0)
        if S < picks.width:  # S == kk + 2: a gap right after pick kk - 1, or a tie then a gap
            ok &= gap[kk - 1] | (tie[kk - 1] & gap[kk])
        else:  # every candidate was picked: nothing to separate from
            ok &= fine[kk - 1:].all(axis=0)
        # exact distances of the first kk: the expression of point_box_distance_pairs
        m = min(kk, S)
        h = np.hypot(pdx[:m], pdy[:m])
        wk = picks.wall[:m]
        h[wk < 0] = np.inf
        dT = np.where(h <= radius, h, np.inf)
        fin = np.isfinite(dT)
        iT = np.where(fin, wk, -1)
        # point_box_closest(xy[:, None, :], walls_padded[idx]) from the boxes gathered above
        wx0, wx1, wy0, wy1 = tabs.wall_coords
        ex0, ex1, ey0, ey1 = (b[:m] for b in picks.boxes)
        if not fin.all():  # index -1: the pad box
            ex0, ex1 = np.where(fin, ex0, wx0[-1]), np.where(fin, ex1, wx1[-1])
            ey0, ey1 = np.where(fin, ey0, wy0[-1]), np.where(fin, ey1, wy1[-1])
        d = np.ascontiguousarray(dT.T)
        idx = np.ascontiguousarray(iT.T)
        pts = np.empty((n, m, 2))
        np.clip(xr, ex0, ex1, out=pts[:, :, 0].T)
        np.clip(yr, ey0, ey1, out=pts[:, :, 1].T)
        if m < kk:  # short lists: the rest are absent (index -1, the pad box)
            r = kk - m
            d = np.concatenate([d, np.full((n, r), np.inf)], 1)
            idx = np.concatenate([idx, np.full((n, r), -1)], 1)
            far = np.stack((np.clip(xr, wx0[-1], wx1[-1]), np.clip(yr, wy0[-1], wy1[-1])), axis=-1)
            pts = np.concatenate([pts, np.broadcast_to(far[:, None, :], (n, r, 2))], 1)
        if not ok.all():
            rows = np.flatnonzero(~ok)
            d[rows], idx[rows] = self._nearest_exact(xy[rows], self.cell_of(xy[rows]) if cells is None else cells[rows],
                                                     kk, radius)
            pts[rows] = point_box_closest(xy[rows, None, :], self.walls_padded[idx[rows]])
        return d, idx, pts

    def wall_distance(self, xy: np.ndarray) -> np.ndarray:
        """(N,) distance to the nearest wall (inf when none within query_radius)."""
        cand = self.candidate_walls(xy)
        dist = point_box_distance_pairs(xy[:, None, :], self.walls_padded[cand])
        dist = np.where(cand >= 0, dist, np.inf)
        return dist.min(axis=1) if dist.shape[1] else np.full(len(xy), np.inf)

    def inside_area(self, xy: np.ndarray) -> np.ndarray:
        return np.all((xy >= 0.0) & (xy <= self.size), axis=-1)

    # ------------------------------------------------------------------ maze paths
    def next_waypoint(self, xy: np.ndarray, goal_xy: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Next waypoint on the maze path to the goal and the remaining path length (metres).

        In the empty world the waypoint is the goal itself.  In the maze the waypoint is the
        centre of the next cell on the (unique) tree path, or the goal inside the goal cell; the
        remaining length is the distance to the waypoint plus cell_size per remaining cell hop.
        Vectorised: the next hop on a rooted tree is the parent unless the current cell is an
        ancestor of the goal cell, in which case it is the goal's ancestor one level below
        (found with a binary-lifting table).

        Everything but the last leg depends only on (cell, goal): it is cached between calls with
        the same goals, and only rows whose cell changed are recomputed (agents change cell once
        every many steps).
        """
        if self.maze_tree is None:
            d = np.linalg.norm(goal_xy - xy, axis=-1)
            return goal_xy.copy(), d
        cache = self._waypoint_cache(xy, goal_xy)
        if cache.legs is None and cache.origin is not None and _kernels.enabled():
            N = len(cache.cells)
            same, centre, beyond = np.empty(N, dtype=bool), np.empty((N, 2)), np.empty(N)
            _kernels._waypoint_plan_kernel(np.ascontiguousarray(goal_xy, dtype=np.float64), self.cell_centres,
                                           cache.cells, cache.goal_cells, cache.next_cells, cache.hops,
                                           float(self.cell_size), same, centre, beyond)
            cache.legs = (same, centre, beyond)
        if cache.legs is None:
            same = cache.cells == cache.goal_cells
            g = goal_xy - self.cell_centres[cache.goal_cells]
            beyond = np.where(same, 0.0, cache.hops * self.cell_size + np.sqrt(g[..., 0] * g[..., 0] + g[..., 1] * g[..., 1]))
            cache.legs = (same, self.cell_centres[cache.next_cells], beyond)
        same, centre, beyond = cache.legs
        if cache.origin is not None and xy.dtype == np.float64 and _kernels.enabled():  # one pass, same values
            wp, rem = np.empty_like(centre), np.empty(len(xy))
            _kernels._waypoint_legs_kernel(np.ascontiguousarray(xy), np.ascontiguousarray(goal_xy, dtype=np.float64),
                                           same, centre, beyond, wp, rem)  # (contiguous: one compiled version)
            return wp, rem
        wp = np.where(same[:, None], goal_xy, centre)
        v = wp - xy
        # == np.linalg.norm(v, axis=-1) + beyond, bit for bit (a two-term sum of squares)
        rem = np.sqrt(v[..., 0] * v[..., 0] + v[..., 1] * v[..., 1])
        rem += beyond
        return wp, rem

    def _waypoint_cache(self, xy, goal_xy) -> _WaypointCache:
        """The cache for these goals, with every row's cell current.  A row keeps its cell while it
        stays closer to where its cell was computed than that point was to the cell's edges."""
        t, centres = self.maze_tree, self.cell_centres
        cache = self.__dict__.get("_wp_cache")
        if (cache is not None and isinstance(xy, np.ndarray) and xy.dtype == np.float64 and cache.tree is t
                and cache.centres is centres and cache.origin.shape == xy.shape and isinstance(goal_xy, np.ndarray)
                and goal_xy.dtype == cache.goals.dtype and goal_xy.shape == cache.goals.shape
                and np.array_equal(goal_xy, cache.goals)):
            if _kernels.enabled() and xy.ndim == 2 and xy.shape[1] == 2 and np.isfinite(xy).all():
                return self._waypoint_cache_compiled(cache, np.ascontiguousarray(xy))
            e = xy - cache.origin
            e *= e
            moved = np.flatnonzero(~(e[:, 0] + e[:, 1] < cache.margin2))  # nan-safe: nan counts as moved
            if len(moved):
                a = cache.cells.copy()
                a[moved] = self.cell_of(xy[moved])
                changed = moved[a[moved] != cache.cells[moved]]
                origin, margin2 = cache.origin.copy(), cache.margin2.copy()
                origin[moved] = xy[moved]
                margin2[moved] = self._cell_margin2(xy[moved], a[moved])
                nxt, hops, legs = cache.next_cells, cache.hops, cache.legs
                if len(changed):
                    nxt, hops = nxt.copy(), hops.copy()
                    nxt[changed], hops[changed] = self._next_cell(a[changed], cache.goal_cells[changed])
                    legs = None
                cache = self._wp_cache = _WaypointCache(t, centres, origin, margin2, a, cache.goals,
                                                        cache.goal_cells, nxt, hops, legs)
            return cache
        a = self.cell_of(xy)
        b = self.cell_of(goal_xy)
        nxt, hops = self._next_cell(a, b)
        fresh = _WaypointCache(t, centres, None, None, a, np.array(goal_xy, copy=True), b, nxt, hops)
        if a.ndim == 1:  # kept for the next call (rows of points)
            fresh.origin = np.array(xy, dtype=float, copy=True)
            fresh.margin2 = self._cell_margin2(fresh.origin, a)
            self._wp_cache = fresh
        return fresh

    def _waypoint_cache_compiled(self, cache: _WaypointCache, xy) -> _WaypointCache:
        """The cache-hit branch of ``_waypoint_cache`` with its per-row work in one kernel pass (the
        same cells, origins and margins; new arrays, as there)."""
        N = len(xy)
        a, origin, margin2 = np.empty_like(cache.cells), np.empty_like(cache.origin), np.empty_like(cache.margin2)
        changed = np.empty(N, dtype=np.int64)
        nm, nc = _kernels._waypoint_moved_kernel(xy, cache.origin, cache.margin2, cache.cells, self.n_cells_side,
                                                 float(self.grid_cell), a, origin, margin2, changed)
        if nm == 0:
            return cache
        nxt, hops, legs = cache.next_cells, cache.hops, cache.legs
        if nc:
            changed = changed[:nc]
            nxt, hops = nxt.copy(), hops.copy()
            nxt[changed], hops[changed] = self._next_cell(a[changed], cache.goal_cells[changed])
            legs = None
        cache = self._wp_cache = _WaypointCache(cache.tree, cache.centres, origin, margin2, a, cache.goals,
                                                cache.goal_cells, nxt, hops, legs)
        return cache

    def _cell_margin2(self, pts, cells):
        """Squared distance a point may move and stay in its cell (-1: none)."""
        m = self._cell_edge_margin(pts, cells)
        return np.where(m > 0, m * m, -1.0)

    def _next_cell(self, a, b):
        """Next cell on the tree path from cells a to cells b, and its hops to b."""
        t = self.maze_tree
        depth, tin, tout, up = t["depth"], t["tin"], t["tout"], t["up"]
        if _kernels.enabled() and a.ndim == 1 and a.dtype == np.int64 and b.dtype == np.int64:
            nxt, hops = np.empty_like(a), np.empty_like(a)
            _kernels._next_cell_kernel(a, b, depth, tin, tout, up, t["parent"], nxt, hops)
            return nxt, hops
        is_anc = (tin[a] <= tin[b]) & (tin[b] < tout[a])
        # ancestor of b at depth[a] + 1 (valid where is_anc and a != b)
        steps = np.where(is_anc & (a != b), depth[b] - depth[a] - 1, 0)
        node = b.copy()
        for j in range(up.shape[0]):
            sel = (steps >> j) & 1 == 1
            node = np.where(sel, up[j][node], node)
        nxt = np.where(a == b, b, np.where(is_anc, node, t["parent"][a]))
        # hops from nxt to b: depth[nxt] + depth[b] - 2 depth[lca]
        return nxt, self._tree_distance(nxt, b)

    def _tree_distance(self, a: np.ndarray, b: np.ndarray) -> np.ndarray:
        t = self.maze_tree
        depth, up = t["depth"], t["up"]
        x, y = a.copy(), b.copy()
        # lift the deeper one
        swap = depth[x] < depth[y]
        x, y = np.where(swap, y, x), np.where(swap, x, y)
        diff = depth[x] - depth[y]
        for j in range(up.shape[0]):
            sel = (diff >> j) & 1 == 1
            x = np.where(sel, up[j][x], x)
        for j in range(up.shape[0] - 1, -1, -1):
            ux, uy = up[j][x], up[j][y]
            move = ux != uy
            x = np.where(move, ux, x)
            y = np.where(move, uy, y)
        lca = np.where(x == y, x, t["parent"][x])
        return depth[a] + depth[b] - 2 * depth[lca]

    # ------------------------------------------------------------------ start / goal sampling
    def slots(self, agent_radius: float) -> tuple[np.ndarray, np.ndarray]:
        """Candidate centres for starts and goals and the jitter each may take.

        A lattice of q x q slots per cell (q = 2 when they fit, else 1); jitter is bounded so that
        jittered points stay >= 2r + 5 cm apart and >= r + 5 cm from every wall.
        """
        clear = agent_radius + 0.1
        free = self.cell_size - self.wall_thickness
        q = 2 if free / 2 >= 2 * clear else (1 if free >= 2 * clear else 0)
        if q == 0:
            return np.zeros((0, 2)), np.zeros(0)
        g = self.n_cells_side
        offs = np.array([0.25, 0.75]) if q == 2 else np.array([0.5])
        sub = np.array(np.meshgrid(offs, offs, indexing="ij")).reshape(2, -1).T * self.cell_size
        base = np.stack(np.meshgrid(np.arange(g), np.arange(g), indexing="ij"), -1).reshape(-1, 2) * self.cell_size
        pts = (base[:, None, :] + sub[None]).reshape(-1, 2)
        wd = self.wall_distance(pts)
        ok = wd >= clear
        spacing = self.cell_size / q
        jit = np.minimum(0.5 * (spacing - 2 * agent_radius - 0.05), wd[ok] - agent_radius - 0.05)
        return pts[ok], np.maximum(jit, 0.0) / np.sqrt(2.0)

    def sample_starts_goals(self, n: int, agent_radius: float, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
        """n starts and n goals (xy), each set pairwise separated and clear of walls.

        Sampling without replacement from the slot lattice plus a bounded jitter: O(n) and
        collision-free by construction, so 10,000 agents cost no rejection loop.
        """
        slots, jit = self.slots(agent_radius)
        if n > len(slots):
            raise ValueError(
                f"cannot place {n} agents of radius {agent_radius} in the {self.kind} world of side "
                f"{self.size:.2f} m: it has room for at most {len(slots)} (increase area_size or lower n_agents)"
            )
        out = []
        for _ in range(2):
            pick = rng.choice(len(slots), n, replace=False)
            out.append(slots[pick] + rng.uniform(-1.0, 1.0, (n, 2)) * jit[pick, None])
        return out[0], out[1]


def _boundary_walls(size: float, t: float) -> np.ndarray:
    return np.array([
        [-t, -t, 0.0, size + t],
        [size, -t, size + t, size + t],
        [0.0, -t, size, 0.0],
        [0.0, size, size, size + t],
    ])


def _maze(g: int, cell: float, t: float, rng: np.random.Generator) -> tuple[np.ndarray, dict, np.ndarray]:
    """Random spanning tree by iterative randomised DFS over a g x g grid; returns interior wall
    boxes, the rooted tree (for paths) and the cell centres.  Loops here run once per reset over
    cells (not per step over agents)."""
    n = g * g
    visited = np.zeros(n, dtype=bool)
    parent = np.full(n, -1, dtype=np.int64)
    open_e = set()
    # Growing tree with a random frontier cell each time (randomised Prim): paths about 1.4x the
    # Manhattan distance, where a depth-first maze would give ~3x and long dead-end corridors.
    root = int(rng.integers(n))
    visited[root] = True
    frontier = [root]
    while frontier:
        k = int(rng.integers(len(frontier)))
        c = frontier[k]
        i, j = divmod(c, g)
        nb = [(i + di) * g + (j + dj) for di, dj in ((1, 0), (-1, 0), (0, 1), (0, -1))
              if 0 <= i + di < g and 0 <= j + dj < g and not visited[(i + di) * g + (j + dj)]]
        if not nb:
            frontier[k] = frontier[-1]
            frontier.pop()
            continue
        nxt = nb[int(rng.integers(len(nb)))]
        visited[nxt] = True
        parent[nxt] = c
        open_e.add((min(c, nxt), max(c, nxt)))
        frontier.append(nxt)
    walls = []
    for i in range(g):
        for j in range(g):
            c = i * g + j
            if i + 1 < g and (c, c + g) not in open_e:  # wall between (i, j) and (i+1, j): x = (i+1) cell
                x = (i + 1) * cell
                walls.append([x - t / 2, j * cell - t / 2, x + t / 2, (j + 1) * cell + t / 2])
            if j + 1 < g and (c, c + 1) not in open_e:
                y = (j + 1) * cell
                walls.append([i * cell - t / 2, y - t / 2, (i + 1) * cell + t / 2, y + t / 2])
    # Euler tour / depth on the rooted tree
    children = [[] for _ in range(n)]
    for v in range(n):
        if parent[v] >= 0:
            children[parent[v]].append(v)
    depth = np.zeros(n, dtype=np.int64)
    tin = np.zeros(n, dtype=np.int64)
    tout = np.zeros(n, dtype=np.int64)
    timer = 0
    st = [(root, 0)]
    while st:
        v, k = st.pop()
        if k == 0:
            tin[v] = timer
            timer += 1
        if k < len(children[v]):
            st.append((v, k + 1))
            ch = children[v][k]
            depth[ch] = depth[v] + 1
            st.append((ch, 0))
        else:
            tout[v] = timer
    par0 = np.where(parent < 0, root, parent)
    levels = max(1, int(np.ceil(np.log2(max(2, depth.max() + 1)))))
    up = np.zeros((levels, n), dtype=np.int64)
    up[0] = par0
    for k in range(1, levels):
        up[k] = up[k - 1][up[k - 1]]
    centres = (np.stack(np.meshgrid(np.arange(g), np.arange(g), indexing="ij"), -1).reshape(-1, 2) + 0.5) * cell
    tree = dict(root=root, parent=par0, depth=depth, tin=tin, tout=tout, up=up)
    w = np.array(walls, dtype=float).reshape(-1, 4)
    return w, tree, centres


# ---------------------------------------------------------------------------------- the paper's maze
# The 11 wall blocks of MA-CBF's drone ``Maze`` (MIT-REALM/macbf, drones/core.py, class Maze), the
# layout the MA-ICBF authors' code (abj247/maicbf, a fork of it) evaluates in: [x1, y1, x2, y2]
# corners in metres for a 20 m square (up to 64 agents), scaled by sqrt(max(1, N / 64)) with the
# square; the blocks are 6 m tall there.  Some corners are listed in either order;
# ``paper_maze_walls`` sorts them into [xmin, ymin, xmax, ymax].
PAPER_MAZE_BLOCKS = np.array([
    [3, 3, 6, 4], [3, 4, 4, 16], [3, 17, 6, 16],
    [8, 7, 12, 8], [8, 13, 12, 12],
    [11, 3, 12, 8], [11, 17, 12, 12],
    [10, 3, 17, 4], [10, 17, 17, 16],
    [14, 9, 16, 11], [16, 7, 17, 13],
], dtype=float)
PAPER_MAZE_SIDE = 20.0  # metres at scale 1 (N <= 64)
PAPER_MAZE_Z_BAND = (1.0, 6.0)  # MA-CBF draws goal heights in 1..6 m, below the 6 m blocks
_ROUTE_CELLS = 40  # routing grid 40 x 40: 0.5 m cells at scale 1; block edges lie on cell edges
_SIGHT_CLEARANCE = 0.2  # m a straight leg keeps from every block (free cell centres keep 0.25 at scale 1)
_ROUTE_CACHE: dict = {}


def paper_maze_walls(size: float) -> np.ndarray:
    """(11, 4) [xmin, ymin, xmax, ymax] blocks of the paper's maze in a square of side ``size``."""
    b = PAPER_MAZE_BLOCKS * (size / PAPER_MAZE_SIDE)
    return np.stack([np.minimum(b[:, 0], b[:, 2]), np.minimum(b[:, 1], b[:, 3]),
                     np.maximum(b[:, 0], b[:, 2]), np.maximum(b[:, 1], b[:, 3])], axis=1)


def _block_routes() -> dict:
    """All-pairs shortest paths over the paper maze's routing grid, in cell units of the unit square.

    The layout is the same at every scale, so this is computed once per process (~0.3 s, ~25 MB).
    8-connected grid of ``_ROUTE_CELLS``^2 cells; a diagonal step only where both cells beside it
    are free (no corner cutting); free cells step only into free cells, blocked cells (an unfiltered
    agent inside a block) step anywhere, so they are routed out and no free path enters a block.
    ``hop[k][a, b]`` is the cell 2^k hops from a on a shortest path to b (b itself when a == b)."""
    routes = _ROUTE_CACHE.get("routes")
    if routes is not None:
        return routes
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import dijkstra

    g = _ROUTE_CELLS
    G = g * g
    centres = (np.stack(np.meshgrid(np.arange(g), np.arange(g), indexing="ij"), -1).reshape(-1, 2) + 0.5) / g
    blocks = paper_maze_walls(1.0)
    blocked = ((centres[:, None, 0] > blocks[None, :, 0]) & (centres[:, None, 0] < blocks[None, :, 2])
               & (centres[:, None, 1] > blocks[None, :, 1]) & (centres[:, None, 1] < blocks[None, :, 3])).any(1)
    ii, jj = np.divmod(np.arange(G), g)
    moves = []  # per direction: target cell (G,), allowed (G,), step length
    for di in (-1, 0, 1):
        for dj in (-1, 0, 1):
            if di == 0 and dj == 0:
                continue
            ti, tj = ii + di, jj + dj
            ok = (ti >= 0) & (ti < g) & (tj >= 0) & (tj < g)
            t = np.where(ok, np.clip(ti, 0, g - 1) * g + np.clip(tj, 0, g - 1), np.arange(G))
            free_move = ~blocked[t]
            if di and dj:
                free_move &= ~blocked[ii * g + np.clip(tj, 0, g - 1)] & ~blocked[np.clip(ti, 0, g - 1) * g + jj]
            ok &= blocked | free_move
            moves.append((t, ok, float(np.hypot(di, dj))))
    src = np.concatenate([np.flatnonzero(ok) for _, ok, _ in moves])
    dst = np.concatenate([t[ok] for t, ok, _ in moves])
    w = np.concatenate([np.full(int(ok.sum()), s) for _, ok, s in moves])
    graph = coo_matrix((w, (src, dst)), shape=(G, G)).tocsr()
    # D[a, b] = length of a shortest path a -> b: Dijkstra from every b over the reversed graph
    dist = dijkstra(graph.T.tocsr(), directed=True).T
    # next hop: the move of a that minimises step + D[target, b], per direction over all b at once
    best = np.full((G, G), np.inf)
    nxt = np.repeat(np.arange(G)[:, None], G, 1)  # unreachable: stay
    for t, ok, step in moves:
        cand = np.where(ok[:, None], step + dist[t], np.inf)
        better = cand < best - 1e-9
        best = np.where(better, cand, best)
        nxt = np.where(better, t[:, None], nxt)
    np.fill_diagonal(nxt, np.arange(G))
    hop = [nxt.astype(np.int16)]
    cols = np.arange(G)[None, :]
    for _ in range(2):  # 2 and 4 hops ahead
        hop.append(hop[-1][hop[-1], cols])
    routes = dict(g=g, centres=centres, blocked=blocked, dist=dist.astype(np.float32), hop=hop)
    _ROUTE_CACHE["routes"] = routes
    return routes


def _segments_clear(p: np.ndarray, q: np.ndarray, boxes: np.ndarray, margin: float) -> np.ndarray:
    """(N,) whether each segment p -> q (N, 2) keeps more than ``margin`` from every box (B, 4):
    the slab test against the boxes grown by ``margin`` (their corners grown square, a little
    conservative), batched; only the (segment, box) pairs whose bounding boxes overlap are tested."""
    lo = boxes[:, :2] - margin
    hi = boxes[:, 2:] + margin
    smin, smax = np.minimum(p, q), np.maximum(p, q)
    near = ((smin[:, None, 0] <= hi[None, :, 0]) & (smax[:, None, 0] >= lo[None, :, 0])
            & (smin[:, None, 1] <= hi[None, :, 1]) & (smax[:, None, 1] >= lo[None, :, 1]))
    clear = np.ones(len(p), dtype=bool)
    i, k = np.nonzero(near)
    if not len(i):
        return clear
    o, d = p[i], q[i] - p[i]
    blo, bhi = lo[k], hi[k]
    still = d == 0.0  # an axis without motion: inside its slab (the bounding boxes overlap) for all t
    safe_d = np.where(still, 1.0, d)
    t1 = (blo - o) / safe_d
    t2 = (bhi - o) / safe_d
    tmin = np.where(still, -np.inf, np.minimum(t1, t2))
    tmax = np.where(still, np.inf, np.maximum(t1, t2))
    hit = np.maximum(np.maximum(tmin[:, 0], tmin[:, 1]), 0.0) <= np.minimum(np.minimum(tmax[:, 0], tmax[:, 1]), 1.0)
    clear[i[hit]] = False
    return clear


class BlockWorld(World):
    """An open floor with rectangular blocks (the paper's maze): several routes between two points.

    Routing: the straight line to the goal when it keeps ``_SIGHT_CLEARANCE`` from every block;
    otherwise a shortest path on an 8-connected grid over the free cells (``_block_routes``, cells
    of side/40, all-pairs tables computed once per process), with the waypoint the cell 4, 2 or 1
    hops ahead, the farthest of those the agent sees clearly, else the centre of its own cell (from
    which the next one is clear: neighbouring free cells, no corner cut).  Batched: a table lookup and a slab test per agent per step.
    The remaining length is the distance to the waypoint, plus the grid path from there, plus the
    goal's offset in its cell."""

    def __post_init__(self) -> None:
        super().__post_init__()
        self.route = _block_routes()
        self.blocks = paper_maze_walls(self.size)
        self.route_cell = self.size / self.route["g"]
        self.route_centres = self.route["centres"] * self.size

    def route_cell_of(self, xy: np.ndarray) -> np.ndarray:
        g = self.route["g"]
        ij = np.clip(np.floor(np.asarray(xy) / self.route_cell).astype(np.int64), 0, g - 1)
        return ij[..., 0] * g + ij[..., 1]

    def next_waypoint(self, xy: np.ndarray, goal_xy: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Next waypoint (N, 2) towards each goal and the remaining path length (N,), metres."""
        xy = np.asarray(xy, dtype=float)
        goal_xy = np.asarray(goal_xy, dtype=float)
        a, b = self.route_cell_of(xy), self.route_cell_of(goal_xy)
        r = self.route
        # a smaller square than MA-CBF's shrinks the gaps: keep the margin below half a cell
        margin = min(_SIGHT_CLEARANCE, 0.45 * self.route_cell)
        # the farthest of 4, 2, 1 hops ahead whose straight leg is clear, else the own cell's centre
        # (an agent off its cell's centre may not see the next one past a block's corner)
        direct = (a == b) | _segments_clear(xy, goal_xy, self.blocks, margin)
        wp_cell = a.copy()
        todo = ~direct
        for k in (2, 1, 0):
            rows = np.flatnonzero(todo)
            far = r["hop"][k][a[rows], b[rows]].astype(np.int64)
            ok = _segments_clear(xy[rows], self.route_centres[far], self.blocks, margin)
            wp_cell[rows[ok]] = far[ok]
            todo[rows[ok]] = False
            if not todo.any():
                break
        wp = self.route_centres[wp_cell]
        rest = r["dist"][wp_cell, b].astype(float) * self.route_cell + np.linalg.norm(goal_xy - self.route_centres[b], axis=-1)
        direct |= wp_cell == b
        wp = np.where(direct[:, None], goal_xy, wp)
        rem = np.linalg.norm(wp - xy, axis=-1) + np.where(direct, 0.0, rest)
        return wp, rem


def make_world(kind: str, size: float, rng: np.random.Generator, *, cell_size: float = 1.25,
               wall_thickness: float = 0.1, query_radius: float = 1.5, height: float | None = None) -> World:
    """Build the 'empty', 'maze' (perfect maze) or 'paper_maze' (MA-CBF's blocks) world of side
    ``size`` (metres); ``height``: the ceiling of the arena for 3-D agents (floor z = 0), None for
    planar agents."""
    if kind not in WORLDS:
        raise ValueError(f"unknown world {kind!r}; expected one of {', '.join(map(repr, WORLDS))}")
    if not np.isfinite(size) or size <= 0:
        raise ValueError(f"area_size must be a positive number, got {size}")
    if height is not None and not (np.isfinite(height) and height > 0):
        raise ValueError(f"arena height must be a positive number or None, got {height}")
    g = max(1, int(round(size / cell_size)))
    cell = size / g  # cells tile the area exactly
    boundary = _boundary_walls(size, wall_thickness)
    if kind == "paper_maze":  # fixed layout: rng unused
        world = BlockWorld("paper_maze", size, np.concatenate([boundary, paper_maze_walls(size)]), cell,
                           wall_thickness, query_radius, height=height)
        world.cell_centres = (np.stack(np.meshgrid(np.arange(g), np.arange(g), indexing="ij"), -1).reshape(-1, 2) + 0.5) * cell
        return world
    if kind == "empty":
        world = World("empty", size, boundary, cell, wall_thickness, query_radius, height=height)
        world.cell_centres = (np.stack(np.meshgrid(np.arange(g), np.arange(g), indexing="ij"), -1).reshape(-1, 2) + 0.5) * cell
        return world
    inner, tree, centres = _maze(g, cell, wall_thickness, rng)
    world = World("maze", size, np.concatenate([boundary, inner]), cell, wall_thickness, query_radius, tree,
                  height=height)
    world.cell_centres = centres
    return world
