"""Floor plans: the empty and the maze world, walls as axis-aligned boxes, start/goal sampling.

Everything is in metres in the xy plane; walls are full height (quadrotors fly in a vertical band).
The world is the square ``[0, size]^2`` closed by four boundary walls just outside it.  The maze
is a seeded random spanning tree (randomised Prim: a growing tree) on ``cell_size`` cells, like the
paper's figure, so every cell is reachable from every other through exactly one path.

Wall queries (distance to the nearest walls, nearby walls for the safety filter) go through a grid
index built once per world (``maicbf_env.wall_index``), so they cost O(N) per call, not O(N * W).
The walls themselves come from ``maicbf_env.floor_plans``, the point-box distances from
``maicbf_env.box_geometry``; their public names are importable from here too.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from . import _kernels
from .box_geometry import interval_gap, point_box_closest, point_box_distance_pairs
from .floor_plans import (
    PAPER_MAZE_BLOCKS,
    PAPER_MAZE_SIDE,
    PAPER_MAZE_Z_BAND,
    SIGHT_CLEARANCE,
    block_routes,
    boundary_walls,
    paper_maze_walls,
    perfect_maze,
    segments_clear,
)
from .wall_index import WallIndex

__all__ = [
    "World",
    "BlockWorld",
    "make_world",
    "point_box_distance_pairs",
    "point_box_closest",
    "interval_gap",
    "paper_maze_walls",
    "PAPER_MAZE_BLOCKS",
    "PAPER_MAZE_SIDE",
    "PAPER_MAZE_Z_BAND",
    "WORLDS",
]

WORLDS = ("empty", "maze", "paper_maze")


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
class World(WallIndex):
    """A floor plan with box walls and a grid index over them (``WallIndex``)."""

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
            _kernels._waypoint_plan_kernel(
                np.ascontiguousarray(goal_xy, dtype=np.float64),
                self.cell_centres,
                cache.cells,
                cache.goal_cells,
                cache.next_cells,
                cache.hops,
                float(self.cell_size),
                same,
                centre,
                beyond,
            )
            cache.legs = (same, centre, beyond)
        if cache.legs is None:
            same = cache.cells == cache.goal_cells
            g = goal_xy - self.cell_centres[cache.goal_cells]
            beyond = np.where(
                same, 0.0, cache.hops * self.cell_size + np.sqrt(g[..., 0] * g[..., 0] + g[..., 1] * g[..., 1])
            )
            cache.legs = (same, self.cell_centres[cache.next_cells], beyond)
        same, centre, beyond = cache.legs
        if cache.origin is not None and xy.dtype == np.float64 and _kernels.enabled():  # one kernel call, same values
            wp, rem = np.empty_like(centre), np.empty(len(xy))
            _kernels._waypoint_legs_kernel(
                np.ascontiguousarray(xy), np.ascontiguousarray(goal_xy, dtype=np.float64), same, centre, beyond, wp, rem
            )  # (contiguous: one compiled version)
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
        if (
            cache is not None
            and isinstance(xy, np.ndarray)
            and xy.dtype == np.float64
            and cache.tree is t
            and cache.centres is centres
            and cache.origin.shape == xy.shape
            and isinstance(goal_xy, np.ndarray)
            and goal_xy.dtype == cache.goals.dtype
            and goal_xy.shape == cache.goals.shape
            and np.array_equal(goal_xy, cache.goals)
        ):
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
                cache = self._wp_cache = _WaypointCache(
                    t, centres, origin, margin2, a, cache.goals, cache.goal_cells, nxt, hops, legs
                )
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
        """The cache-hit branch of ``_waypoint_cache`` with its per-row work in one kernel call (the
        same cells, origins and margins; new arrays, as there)."""
        N = len(xy)
        a, origin, margin2 = np.empty_like(cache.cells), np.empty_like(cache.origin), np.empty_like(cache.margin2)
        changed = np.empty(N, dtype=np.int64)
        nm, nc = _kernels._waypoint_moved_kernel(
            xy,
            cache.origin,
            cache.margin2,
            cache.cells,
            self.n_cells_side,
            float(self.grid_cell),
            a,
            origin,
            margin2,
            changed,
        )
        if nm == 0:
            return cache
        nxt, hops, legs = cache.next_cells, cache.hops, cache.legs
        if nc:
            changed = changed[:nc]
            nxt, hops = nxt.copy(), hops.copy()
            nxt[changed], hops[changed] = self._next_cell(a[changed], cache.goal_cells[changed])
            legs = None
        cache = self._wp_cache = _WaypointCache(
            cache.tree, cache.centres, origin, margin2, a, cache.goals, cache.goal_cells, nxt, hops, legs
        )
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
        return nxt, self.tree_distance(nxt, b)

    def tree_distance(self, a: np.ndarray, b: np.ndarray) -> np.ndarray:
        """Hops between maze cells a and b on the maze tree (elementwise; binary lifting to their
        lowest common ancestor)."""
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

    def sample_starts_goals(
        self, n: int, agent_radius: float, rng: np.random.Generator
    ) -> tuple[np.ndarray, np.ndarray]:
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


class BlockWorld(World):
    """An open floor with rectangular blocks (the paper's maze): several routes between two points.

    Routing: the straight line to the goal when it keeps ``SIGHT_CLEARANCE`` from every block;
    otherwise a shortest path on an 8-connected grid over the free cells (``block_routes``, cells
    of side/40, all-pairs tables computed once per process), with the waypoint the cell 4, 2 or 1
    hops ahead, the farthest of those the agent sees clearly, else the centre of its own cell (from
    which the next one is clear: neighbouring free cells, no corner cut).  Batched: a table lookup and a slab test per agent per step.
    The remaining length is the distance to the waypoint, plus the grid path from there, plus the
    goal's offset in its cell."""

    def __post_init__(self) -> None:
        super().__post_init__()
        self.route = block_routes()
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
        margin = min(SIGHT_CLEARANCE, 0.45 * self.route_cell)
        # the farthest of 4, 2, 1 hops ahead whose straight leg is clear, else the own cell's centre
        # (an agent off its cell's centre may not see the next one past a block's corner)
        direct = (a == b) | segments_clear(xy, goal_xy, self.blocks, margin)
        wp_cell = a.copy()
        todo = ~direct
        for k in (2, 1, 0):
            rows = np.flatnonzero(todo)
            far = r["hop"][k][a[rows], b[rows]].astype(np.int64)
            ok = segments_clear(xy[rows], self.route_centres[far], self.blocks, margin)
            wp_cell[rows[ok]] = far[ok]
            todo[rows[ok]] = False
            if not todo.any():
                break
        wp = self.route_centres[wp_cell]
        rest = r["dist"][wp_cell, b].astype(float) * self.route_cell + np.linalg.norm(
            goal_xy - self.route_centres[b], axis=-1
        )
        direct |= wp_cell == b
        wp = np.where(direct[:, None], goal_xy, wp)
        rem = np.linalg.norm(wp - xy, axis=-1) + np.where(direct, 0.0, rest)
        return wp, rem


def make_world(
    kind: str,
    size: float,
    rng: np.random.Generator,
    *,
    cell_size: float = 1.25,
    wall_thickness: float = 0.1,
    query_radius: float = 1.5,
    height: float | None = None,
) -> World:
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
    boundary = boundary_walls(size, wall_thickness)
    if kind == "paper_maze":  # fixed layout: rng unused
        world = BlockWorld(
            "paper_maze",
            size,
            np.concatenate([boundary, paper_maze_walls(size)]),
            cell,
            wall_thickness,
            query_radius,
            height=height,
        )
        world.cell_centres = (
            np.stack(np.meshgrid(np.arange(g), np.arange(g), indexing="ij"), -1).reshape(-1, 2) + 0.5
        ) * cell
        return world
    if kind == "empty":
        world = World("empty", size, boundary, cell, wall_thickness, query_radius, height=height)
        world.cell_centres = (
            np.stack(np.meshgrid(np.arange(g), np.arange(g), indexing="ij"), -1).reshape(-1, 2) + 0.5
        ) * cell
        return world
    inner, tree, centres = perfect_maze(g, cell, wall_thickness, rng)
    world = World(
        "maze", size, np.concatenate([boundary, inner]), cell, wall_thickness, query_radius, tree, height=height
    )
    world.cell_centres = centres
    return world
