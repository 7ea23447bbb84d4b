"""The grid index over a floor plan's box walls: O(N) wall queries, not O(N W).

``WallIndex`` is the base of ``maicbf_env.worlds.World``: built once per world, it lists for every
index cell the walls within ``query_radius`` of any point of the cell (``wall_grid``, with
``walls_padded``: the walls and a far pad box for index -1) and answers the nearest-walls and
wall-distance queries of the observation, the metrics and the safety filter.  Repeated callers (the
env, every step) keep short per-row candidate lists; the compiled kernels (``maicbf_env._kernels``)
give the same answers bit for bit.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from . import _kernels
from .box_geometry import box_dist2, interval_gap, point_box_closest, point_box_distance_pairs

__all__ = ["WallIndex"]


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


class WallIndex:
    """The wall grid of a floor plan.  Its subclass (``World``) provides ``size``, ``walls`` (W, 4),
    ``cell_size``, ``n_cells_side`` and ``query_radius`` and calls ``_build_wall_grid()`` once."""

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

    def nearest_walls(
        self, xy: np.ndarray, k: int, radius: float | None = None
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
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
        if (
            kk >= 1
            and n > 0
            and isinstance(xy, np.ndarray)
            and xy.dtype == np.float64
            and xy.ndim == 2
            and xy.shape[1] == 2
            and n_cand < (1 << 16)
            and (np.abs(xy) < 1e8).all()
        ):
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
                self.wall_grid,
                wpad,
                tuple(np.where(pad, np.inf, boxes[..., q]) for q in range(4)),
                tuple(np.ascontiguousarray(wpad[:, q]) for q in (0, 2, 1, 3)),
                self.wall_grid.ravel(),
            )
        return tabs

    def _cell_offsets(self, tabs: _GridTables, cells, pts):
        """(dx, dy, d2) from each point to every candidate of its cell (pad: inf), (r, C) each."""
        x0, y0, x1, y1 = tabs.cell_boxes
        return box_dist2(x0[cells], x1[cells], y0[cells], y1[cells], pts[:, 0:1], pts[:, 1:2])

    def _cell_edge_margin(self, pts: np.ndarray, cells: np.ndarray) -> np.ndarray:
        """Distance from each point to its grid cell's edges (the grid's outer edges clip: inf),
        less a rounding allowance: a point that moves less than that stays in the cell."""
        g, cs = self.n_cells_side, self.grid_cell
        ci, cj = np.divmod(cells, g)
        m = np.minimum(
            np.where(ci > 0, pts[:, 0] - ci * cs, np.inf), np.where(ci < g - 1, (ci + 1) * cs - pts[:, 0], np.inf)
        )
        m = np.minimum(m, np.where(cj > 0, pts[:, 1] - cj * cs, np.inf))
        m = np.minimum(m, np.where(cj < g - 1, (cj + 1) * cs - pts[:, 1], np.inf))
        m -= 1e-9 * (1.0 + np.abs(pts).max(axis=1))
        return m

    def _nearest_fast(self, xy, kk, radius):
        tabs = self._grid_tables()
        lists, cells = self._short_lists(tabs, xy, kk, radius)
        if lists is None:
            picks = self._picks_from_grid(tabs, xy, cells, kk)
        elif _kernels.enabled():  # picks and finish in one kernel call (the same answers, bit for bit)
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
        if _kernels.enabled():  # the same lists from two kernel calls (bit for bit)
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
            boxes = tuple(
                np.concatenate([c, np.full((w - W, len(xy)), wc[-1])], 0) for c, wc in zip(boxes, tabs.wall_coords)
            )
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
        cols, cnt, reach2_new = _kernels.relist(
            rxy, self.n_cells_side, self.grid_cell, tabs.cell_boxes, self.wall_grid, kk, radius, skin
        )
        w = max(1, int(cnt.max(initial=0)))
        W, n = lists.walls.shape
        if w > W:  # widen (pad: -1, the far box)
            walls = np.concatenate([lists.walls, np.full((w - W, n), -1)], 0)
            boxes = tuple(
                np.concatenate([c, np.full((w - W, n), wc[-1])], 0) for c, wc in zip(lists.boxes, tabs.wall_coords)
            )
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
            _, _, d2 = self._cell_offsets(tabs, cells[s0 : s0 + block], xy[s0 : s0 + block])
            key = d2.view(np.int64)  # non-negative doubles order like their bit patterns
            key &= ~low
            key |= col
            key.sort(axis=1)
            sel[s0 : s0 + block] = key[:, :S]
        sel &= low
        sel = np.ascontiguousarray(sel.T)
        wall = np.take(tabs.grid_flat, sel + cells * width)
        bx0, bx1, by0, by1 = (np.take(c, wall) for c in tabs.wall_coords)
        pdx, pdy, pd2 = box_dist2(bx0, bx1, by0, by1, xy[:, 0], xy[:, 1])
        return _Picks(sel, wall, pdx, pdy, pd2, (bx0[:kk], bx1[:kk], by0[:kk], by1[:kk]), width)

    def _picks_from_lists(self, lists: _ShortLists, xy, kk) -> _Picks:
        """Picks among each point's short list."""
        n, width = len(xy), lists.walls.shape[0]
        S = min(kk + 2, width)
        low = _low_mask(width)
        lx0, lx1, ly0, ly1 = lists.boxes  # the listed walls' boxes (pad -1: the far box)
        ldx, ldy, d2 = box_dist2(lx0, lx1, ly0, ly1, xy[:, 0], xy[:, 1])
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
        return _Picks(
            sel, np.take(lists.walls, flat), np.take(ldx, flat), np.take(ldy, flat), np.take(d2, flat), boxes, width
        )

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
        ok = fine[: kk - 1].all(axis=0)
        if S < picks.width:  # S == kk + 2: a gap right after pick kk - 1, or a tie then a gap
            ok &= gap[kk - 1] | (tie[kk - 1] & gap[kk])
        else:  # every candidate was picked: nothing to separate from
            ok &= fine[kk - 1 :].all(axis=0)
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
            d[rows], idx[rows] = self._nearest_exact(
                xy[rows], self.cell_of(xy[rows]) if cells is None else cells[rows], kk, radius
            )
            pts[rows] = point_box_closest(xy[rows, None, :], self.walls_padded[idx[rows]])
        return d, idx, pts

    def wall_distance(self, xy: np.ndarray) -> np.ndarray:
        """(N,) distance to the nearest wall (inf when none within query_radius)."""
        cand = self.candidate_walls(xy)
        dist = point_box_distance_pairs(xy[:, None, :], self.walls_padded[cand])
        dist = np.where(cand >= 0, dist, np.inf)
        return dist.min(axis=1) if dist.shape[1] else np.full(len(xy), np.inf)
