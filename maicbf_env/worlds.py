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

__all__ = ["World", "make_world", "point_box_distance_pairs"]


def point_box_closest(points: np.ndarray, boxes: np.ndarray) -> np.ndarray:
    """Closest point of each box to each point; points (..., 2), boxes (..., 4) broadcast."""
    return np.stack(
        (np.clip(points[..., 0], boxes[..., 0], boxes[..., 2]), np.clip(points[..., 1], boxes[..., 1], boxes[..., 3])),
        axis=-1,
    )


def point_box_distance_pairs(points: np.ndarray, boxes: np.ndarray) -> np.ndarray:
    """Distance from points (..., 2) to boxes (..., 4), elementwise with broadcasting (0 inside)."""
    dx = np.maximum(np.maximum(boxes[..., 0] - points[..., 0], points[..., 0] - boxes[..., 2]), 0.0)
    dy = np.maximum(np.maximum(boxes[..., 1] - points[..., 1], points[..., 1] - boxes[..., 3]), 0.0)
    return np.hypot(dx, dy)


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
    tree: dict | None = field(default=None, repr=False)

    def __post_init__(self) -> None:
        self.n_cells_side = max(1, int(round(self.size / self.cell_size)))
        self._build_index()

    # ------------------------------------------------------------------ grid index
    def _build_index(self) -> None:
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
                sx = np.maximum(np.maximum(w[:, 0] - cell_box[:, 2], cell_box[:, 0] - w[:, 2]), 0)
                sy = np.maximum(np.maximum(w[:, 1] - cell_box[:, 3], cell_box[:, 1] - w[:, 3]), 0)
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
        self._index = index
        self._index_cell = c
        # padded wall array: the pad row (index -1) is a box far away
        far = np.array([[1e9, 1e9, 1e9 + 1, 1e9 + 1]])
        self._walls_padded = np.concatenate([w, far], axis=0) if len(w) else far

    def cell_of(self, xy: np.ndarray) -> np.ndarray:
        g = self.n_cells_side
        ij = np.clip((xy / self._index_cell).astype(np.int64), 0, g - 1)
        return ij[..., 0] * g + ij[..., 1]

    def candidate_walls(self, xy: np.ndarray) -> np.ndarray:
        """(N, K) wall indices (padded with -1) containing every wall within query_radius of xy."""
        return self._index[self.cell_of(xy)]

    def nearest_walls(self, xy: np.ndarray, k: int, radius: float | None = None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The k nearest walls (within ``radius`` <= query_radius) of each point.

        Returns (distance (N, k) with inf padding, closest point (N, k, 2), wall index (N, k), -1 pad).
        Walls at exactly the same distance (e.g. two walls sharing the closest corner) come in their
        ``candidate_walls`` order (ascending wall index).

        Fast path: the k + 1 nearest candidates are picked on squared distances packed with the
        candidate's column into one int64 key (one SIMD partition + sort per row), then only their
        distances are computed exactly, with the same expression as ``point_box_distance_pairs``.
        Rows where rounding could make that pick differ from the exact one (two distinct distances
        within 1e-9 relative, or one within 1e-9 of ``radius``) are redone exactly on all candidates.
        """
        radius = self.query_radius if radius is None else radius
        n_cand = self._index.shape[1]
        kk = min(k, n_cand)
        wpad = self._walls_padded

        def exact(pts_xy, cells):
            """Reference: exact distances to all candidates, stable order (ties by column)."""
            cand = self._index[cells]
            dist = point_box_distance_pairs(pts_xy[:, None, :], wpad[cand])
            dist = np.where((cand >= 0) & (dist <= radius), dist, np.inf)
            part = np.argsort(dist, axis=1, kind="stable")[:, :kk]
            dd = np.take_along_axis(dist, part, 1)
            return dd, np.where(np.isfinite(dd), np.take_along_axis(cand, part, 1), -1)

        n = len(xy)
        pts = None
        if not (kk >= 1 and n > 0 and isinstance(xy, np.ndarray) and xy.dtype == np.float64 and xy.ndim == 2
                and xy.shape[1] == 2 and n_cand < (1 << 16)):
            xy = np.asarray(xy)
            d, idx = exact(xy, self.cell_of(xy))
        else:
            cache = self.__dict__.get("_nw_tables")
            if cache is None or cache[0] is not self._index or cache[1] is not wpad:
                boxes = wpad[self._index]  # (G, C, 4); pad columns -> a box infinitely far away
                pad = self._index < 0
                cache = (self._index, wpad, tuple(np.where(pad, np.inf, boxes[..., q]) for q in range(4)),
                         tuple(np.ascontiguousarray(wpad[:, q]) for q in range(4)))
                self._nw_tables = cache
            (x0t, y0t, x1t, y1t), (wx0, wy0, wx1, wy1) = cache[2], cache[3]
            cells = self.cell_of(xy)
            S = min(kk + 2, n_cand)  # picks: kk, and two more to see past exact ties at the boundary
            bits = max(1, (n_cand - 1).bit_length())
            low = np.int64((1 << bits) - 1)
            col = np.arange(n_cand, dtype=np.int64)
            sel = np.empty((n, S), dtype=np.int64)
            block = 2048  # rows per block, so that the (block, C) temporaries stay in cache
            for s0 in range(0, n, block):
                cb = cells[s0:s0 + block]
                px = xy[s0:s0 + block, 0:1]
                py = xy[s0:s0 + block, 1:2]
                dx = x0t[cb]
                dx -= px
                t = x1t[cb]
                np.subtract(px, t, out=t)
                np.maximum(dx, t, out=dx)
                np.maximum(dx, 0.0, out=dx)
                dy = y0t[cb]
                dy -= py
                t = y1t[cb]
                np.subtract(py, t, out=t)
                np.maximum(dy, t, out=dy)
                np.maximum(dy, 0.0, out=dy)
                dx *= dx
                dy *= dy
                dx += dy
                key = dx.view(np.int64)  # non-negative doubles order like their bit patterns
                key &= ~low
                key |= col
                if S < n_cand:
                    key = np.partition(key, S - 1, axis=1)[:, :S]
                key.sort(axis=1)
                sel[s0:s0 + block] = key
            sel &= low
            widx = self._index[cells[:, None], sel]  # (N, S) wall indices of the picks, -1 pad
            px, py = xy[:, 0:1], xy[:, 1:2]
            h = np.hypot(np.maximum(np.maximum(wx0[widx] - px, px - wx1[widx]), 0.0),
                         np.maximum(np.maximum(wy0[widx] - py, py - wy1[widx]), 0.0))
            h[widx < 0] = np.inf
            # The picks are in exact (distance, column) order, and hold the exact first kk, unless
            # rounding could have swapped two distances: consecutive picks must be separated by a
            # relative gap (or be exact ties in column order, or lie beyond the radius), and after
            # pick kk - 1 a gap must separate the picks from every candidate not picked.
            lim = radius * (1.0 + 1e-9) if radius > 0 else radius
            hl, hr = h[:, :-1], h[:, 1:]
            cut = (hr > hl * (1.0 + 1e-9)) | ~(hl <= lim)  # everything after is farther / beyond
            fine = cut | ((hr == hl) & (sel[:, 1:] > sel[:, :-1]))
            bad = ~fine[:, :kk - 1].all(axis=1)
            tail_cut, tail_fine = cut[:, kk - 1:], fine[:, kk - 1:]
            bad |= (~tail_fine & (np.cumsum(tail_cut, axis=1) == 0)).any(axis=1)
            if S < n_cand:
                bad |= ~tail_cut.any(axis=1)
            bad |= ((h > radius) & (h <= lim)).any(axis=1)
            d = h[:, :kk]
            d = np.where(d <= radius, d, np.inf)
            idx = np.where(np.isfinite(d), widx[:, :kk], -1)
            if bad.any():
                rows = np.flatnonzero(bad)
                d[rows], idx[rows] = exact(xy[rows], cells[rows])
            # point_box_closest(xy[:, None, :], wpad[idx]) from contiguous coordinate gathers
            pts = np.stack((np.clip(px, wx0[idx], wx1[idx]), np.clip(py, wy0[idx], wy1[idx])), axis=-1)
        if pts is None:
            pts = point_box_closest(xy[:, None, :], wpad[idx])
        if kk < k:  # pad to k columns
            pad = k - kk
            d = np.concatenate([d, np.full((len(xy), pad), np.inf)], 1)
            idx = np.concatenate([idx, np.full((len(xy), pad), -1)], 1)
            pts = np.concatenate([pts, np.zeros((len(xy), pad, 2))], 1)
        return d, pts, idx

    def wall_distance(self, xy: np.ndarray) -> np.ndarray:
        """(N,) distance to the nearest wall (inf when none within query_radius)."""
        cand = self.candidate_walls(xy)
        dist = point_box_distance_pairs(xy[:, None, :], self._walls_padded[cand])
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
        """
        if self.tree is None:
            d = np.linalg.norm(goal_xy - xy, axis=-1)
            return goal_xy.copy(), d
        t = self.tree
        a = self.cell_of(xy)
        b = self.cell_of(goal_xy)
        depth, tin, tout, up = t["depth"], t["tin"], t["tout"], t["up"]
        is_anc = (tin[a] <= tin[b]) & (tin[b] < tout[a])
        # ancestor of b at depth[a] + 1 (valid where is_anc and a != b)
        steps = np.where(is_anc & (a != b), depth[b] - depth[a] - 1, 0)
        node = b.copy()
        for j in range(up.shape[0]):
            sel = (steps >> j) & 1 == 1
            node = np.where(sel, up[j][node], node)
        nxt = np.where(a == b, b, np.where(is_anc, node, t["parent"][a]))
        centre = self.cell_centres[nxt]
        wp = np.where((a == b)[:, None], goal_xy, centre)
        # hops from nxt to b: depth[nxt] + depth[b] - 2 depth[lca]
        hops = self._tree_distance(nxt, b)
        rem = np.linalg.norm(wp - xy, axis=-1) + np.where(a == b, 0.0, hops * self.cell_size
                                                           + np.linalg.norm(goal_xy - self.cell_centres[b], axis=-1))
        return wp, rem

    def _tree_distance(self, a: np.ndarray, b: np.ndarray) -> np.ndarray:
        t = self.tree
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


def make_world(kind: str, size: float, rng: np.random.Generator, *, cell_size: float = 1.25,
               wall_thickness: float = 0.1, query_radius: float = 1.5) -> World:
    """Build the 'empty' or 'maze' world of side ``size`` (metres)."""
    if kind not in ("empty", "maze"):
        raise ValueError(f"unknown world {kind!r}; expected 'empty' or 'maze'")
    if not np.isfinite(size) or size <= 0:
        raise ValueError(f"area_size must be a positive number, got {size}")
    g = max(1, int(round(size / cell_size)))
    cell = size / g  # cells tile the area exactly
    boundary = _boundary_walls(size, wall_thickness)
    if kind == "empty":
        world = World("empty", size, boundary, cell, wall_thickness, query_radius)
        world.cell_centres = (np.stack(np.meshgrid(np.arange(g), np.arange(g), indexing="ij"), -1).reshape(-1, 2) + 0.5) * cell
        return world
    inner, tree, centres = _maze(g, cell, wall_thickness, rng)
    world = World("maze", size, np.concatenate([boundary, inner]), cell, wall_thickness, query_radius, tree)
    world.cell_centres = centres
    return world
