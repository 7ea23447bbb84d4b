"""The floor plans of E scenes answered as one batch: wall search and routing for rows of agents.

Rows are agents in scene-major order (scene k holds rows k N .. k N + N - 1).  Every scene keeps
its own coordinates (the same square [0, side]^2), so a batched answer is computed from the same
numbers, in the same order, as the scene's own ``World`` would use: values are bit for bit those
of ``World.nearest_walls`` / ``wall_distance`` / ``next_waypoint`` on that scene alone.

* ``SharedWorld``: every scene has the same floor plan (the empty world, the paper's block maze,
  a maze with a fixed ``world_seed``): the one ``World`` answers all rows at once.
* ``StackedMazes``: a perfect maze per scene: the scenes' wall grids and maze trees are stacked
  into one table each, indexed by (scene, cell), so one gather answers every row.
"""

from __future__ import annotations

import numpy as np

from . import _kernels
from .box_geometry import point_box_closest, point_box_distance_pairs
from .worlds import World

__all__ = ["SceneWorlds", "SharedWorld", "StackedMazes", "TiledWalls", "scene_worlds"]


class SceneWorlds:
    """What ``VectorSwarm`` asks of the scenes' worlds; rows (E N, 2) in scene-major order."""

    worlds: list[World]

    def nearest_walls(self, xy: np.ndarray, k: int, radius: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        raise NotImplementedError

    def wall_distance(self, xy: np.ndarray, rows: np.ndarray) -> np.ndarray:
        raise NotImplementedError

    def next_waypoint(self, xy: np.ndarray, goal_xy: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        raise NotImplementedError


class SharedWorld(SceneWorlds):
    """All scenes on one floor plan."""

    def __init__(self, world: World, num_scenes: int):
        self.world = world
        self.worlds = [world] * num_scenes

    def nearest_walls(self, xy, k, radius):
        return self.world.nearest_walls(xy, k, radius)

    def wall_distance(self, xy, rows):
        return self.world.wall_distance(xy)

    def next_waypoint(self, xy, goal_xy):
        return self.world.next_waypoint(xy, goal_xy)


class StackedMazes(SceneWorlds):
    """A perfect maze per scene, stacked: cell c of scene k is row k G + c of every table."""

    def __init__(self, worlds: list[World], n_agents: int):
        w0 = worlds[0]
        if any(w.n_cells_side != w0.n_cells_side or w.grid_cell != w0.grid_cell or w.maze_tree is None for w in worlds):
            raise ValueError("StackedMazes needs mazes of one size and grid")
        self.worlds = worlds
        self.n = n_agents
        E = len(worlds)
        G = w0.n_cells_side**2  # index cells per scene (also the maze's cells: same grid)
        self.G = G
        self._proto = w0
        # walls: every scene's, then one far box (index -1) as in World.walls_padded
        counts = np.array([len(w.walls) for w in worlds])
        base = np.concatenate([[0], np.cumsum(counts)[:-1]])
        self.walls_padded = np.concatenate([w.walls for w in worlds] + [w0.walls_padded[-1:]], axis=0)
        kmax = max(w.wall_grid.shape[1] for w in worlds)
        grid = np.full((E, G, kmax), -1, dtype=np.int64)
        for s, w in enumerate(worlds):
            g = w.wall_grid
            grid[s, :, : g.shape[1]] = np.where(g >= 0, g + base[s], -1)
        self.wall_grid = grid.reshape(E * G, kmax)
        self.kmax_scene = np.array([w.wall_grid.shape[1] for w in worlds])
        # maze trees: node ids offset by scene (depth, tin, tout are per tree and compared within one)
        off = (np.arange(E) * G)[:, None]
        trees = [w.maze_tree for w in worlds]
        self.parent = (np.stack([t["parent"] for t in trees]) + off).reshape(-1)
        self.depth = np.concatenate([t["depth"] for t in trees])
        self.tin = np.concatenate([t["tin"] for t in trees])
        self.tout = np.concatenate([t["tout"] for t in trees])
        levels = max(t["up"].shape[0] for t in trees)
        up = np.empty((levels, E, G), dtype=np.int64)
        for s, t in enumerate(trees):
            u = t["up"]
            up[: u.shape[0], s] = u + s * G
            up[u.shape[0] :, s] = t["root"] + s * G  # a shallower tree: its deeper lifts reach its root
        self.up = up.reshape(levels, E * G)
        self.centres = np.concatenate([w.cell_centres for w in worlds], axis=0)
        self.cell_size = float(w0.cell_size)
        self.row_offset = np.repeat(np.arange(E, dtype=np.int64) * G, n_agents)

    def _cells(self, xy, rows=None):
        off = self.row_offset if rows is None else self.row_offset[rows]
        return self._proto.cell_of(xy) + off

    def nearest_walls(self, xy, k, radius):
        # World._nearest_exact on the stacked grid (World.nearest_walls' fast path gives the same)
        return _grid_nearest_walls(xy, self._cells(xy), self.wall_grid, self.walls_padded, k, radius)

    def wall_distance(self, xy, rows):
        cand = self.wall_grid[self._cells(xy, rows)]
        dist = point_box_distance_pairs(xy[:, None, :], self.walls_padded[cand])
        dist = np.where(cand >= 0, dist, np.inf)
        return dist.min(axis=1) if dist.shape[1] else np.full(len(xy), np.inf)

    def _next_cell(self, a, b):
        if _kernels.enabled():
            nxt, hops = np.empty_like(a), np.empty_like(a)
            _kernels._next_cell_kernel(a, b, self.depth, self.tin, self.tout, self.up, self.parent, nxt, hops)
            return nxt, hops
        depth, tin, tout, up = self.depth, self.tin, self.tout, self.up
        is_anc = (tin[a] <= tin[b]) & (tin[b] < tout[a])
        steps = np.where(is_anc & (a != b), depth[b] - depth[a] - 1, 0)
        node = b.copy()
        for j in range(up.shape[0]):
            node = np.where((steps >> j) & 1 == 1, up[j][node], node)
        nxt = np.where(a == b, b, np.where(is_anc, node, self.parent[a]))
        return nxt, self._tree_distance(nxt, b)

    def _tree_distance(self, a, b):
        depth, up = self.depth, self.up
        swap = depth[a] < depth[b]
        x, y = np.where(swap, b, a), np.where(swap, a, b)
        diff = depth[x] - depth[y]
        for j in range(up.shape[0]):
            x = np.where((diff >> j) & 1 == 1, up[j][x], x)
        for j in range(up.shape[0] - 1, -1, -1):
            ux, uy = up[j][x], up[j][y]
            move = ux != uy
            x, y = np.where(move, ux, x), np.where(move, uy, y)
        lca = np.where(x == y, x, self.parent[x])
        return depth[a] + depth[b] - 2 * depth[lca]

    def next_waypoint(self, xy, goal_xy):
        # World.next_waypoint's maze branch (its numpy expressions), every scene's tree at once
        a, b = self._cells(xy), self._cells(goal_xy)
        nxt, hops = self._next_cell(a, b)
        same = a == b
        g = goal_xy - self.centres[b]
        beyond = np.where(same, 0.0, hops * self.cell_size + np.sqrt(g[..., 0] * g[..., 0] + g[..., 1] * g[..., 1]))
        wp = np.where(same[:, None], goal_xy, self.centres[nxt])
        v = wp - xy
        rem = np.sqrt(v[..., 0] * v[..., 0] + v[..., 1] * v[..., 1])
        rem += beyond
        return wp, rem


def _grid_nearest_walls(xy, cells, grid, walls_padded, k, radius):
    """``World._nearest_exact`` on a (cell, candidate) wall table, padded to k columns (compiled
    where the kernels are on: the same values)."""
    kk = min(k, grid.shape[1])
    if _kernels.enabled() and kk >= 1:
        d, pts, idx = _kernels.grid_walls(xy, cells, grid, walls_padded, kk, radius)
    else:
        cand = grid[cells]
        dist = point_box_distance_pairs(xy[:, None, :], walls_padded[cand])
        dist = np.where((cand >= 0) & (dist <= radius), dist, np.inf)
        part = np.argsort(dist, axis=1, kind="stable")[:, :kk]
        d = np.take_along_axis(dist, part, 1)
        idx = np.where(np.isfinite(d), np.take_along_axis(cand, part, 1), -1)
        pts = point_box_closest(xy[:, None, :], walls_padded[idx])
    if kk < k:
        pad = k - kk
        d = np.concatenate([d, np.full((len(xy), pad), np.inf)], 1)
        idx = np.concatenate([idx, np.full((len(xy), pad), -1)], 1)
        pts = np.concatenate([pts, np.zeros((len(xy), pad, 2))], 1)
    return d, pts, idx


def scene_worlds(worlds: list[World], n_agents: int) -> SceneWorlds:
    """The batched view of these scenes' worlds: shared when they are one floor plan."""
    w0 = worlds[0]
    same = all(w is w0 for w in worlds) or all(
        w.kind == w0.kind and len(w.walls) == len(w0.walls) and np.array_equal(w.walls, w0.walls) for w in worlds
    )
    if same or w0.maze_tree is None:
        return SharedWorld(w0, len(worlds))
    return StackedMazes(worlds, n_agents)


class TiledWalls:
    """The walls of E scenes laid side by side on one plane, for the safety filter: scene k's walls
    shifted to its tile at ``offsets[k]``, tiles ``pitch`` apart (``pitch`` exceeds the side by more
    than any sensing or wall-query radius, so no constraint ever spans two scenes).  Implements the
    filter's ``FilterWorld`` protocol with the scenes' own grid tables stacked (no plane-sized grid):
    a point's tile, then its cell in the scene's grid."""

    def __init__(self, worlds: list[World], pitch: float):
        w0 = worlds[0]
        E = len(worlds)
        self.num_scenes, self.pitch = E, float(pitch)
        self.tiles = T = int(np.ceil(np.sqrt(E)))
        k = np.arange(E)
        self.offsets = np.stack([(k % T) * self.pitch, (k // T) * self.pitch], axis=1)
        self.height = w0.height
        self.query_radius = w0.query_radius
        self._proto = w0
        G = w0.n_cells_side**2
        self.G = G
        counts = np.array([len(w.walls) for w in worlds])
        base = np.concatenate([[0], np.cumsum(counts)[:-1]])
        shift = np.concatenate([self.offsets, self.offsets], axis=1)[:, [0, 1, 0, 1]]
        self.walls = np.concatenate([w.walls + shift[s] for s, w in enumerate(worlds)], axis=0)
        self.walls_padded = np.concatenate([self.walls, w0.walls_padded[-1:]], axis=0)
        kmax = max(w.wall_grid.shape[1] for w in worlds)
        grid = np.full((E, G, kmax), -1, dtype=np.int64)
        for s, w in enumerate(worlds):
            g = w.wall_grid
            grid[s, :, : g.shape[1]] = np.where(g >= 0, g + base[s], -1)
        self.wall_grid = grid.reshape(E * G, kmax)

    def scene_of(self, xy: np.ndarray) -> np.ndarray:
        T = self.tiles
        ij = np.clip(np.floor(np.asarray(xy) / self.pitch).astype(np.int64), 0, T - 1)
        return np.minimum(ij[..., 1] * T + ij[..., 0], self.num_scenes - 1)

    def cell_of(self, xy: np.ndarray) -> np.ndarray:
        xy = np.asarray(xy)
        k = self.scene_of(xy)
        return self._proto.cell_of(xy - self.offsets[k]) + k * self.G

    def nearest_walls(self, xy: np.ndarray, k: int, radius: float | None = None):
        radius = self.query_radius if radius is None else radius
        xy = np.asarray(xy, dtype=float)
        return _grid_nearest_walls(xy, self.cell_of(xy), self.wall_grid, self.walls_padded, k, radius)

    def wall_distance(self, xy: np.ndarray) -> np.ndarray:
        cand = self.wall_grid[self.cell_of(xy)]
        dist = point_box_distance_pairs(xy[:, None, :], self.walls_padded[cand])
        dist = np.where(cand >= 0, dist, np.inf)
        return dist.min(axis=1) if dist.shape[1] else np.full(len(xy), np.inf)
