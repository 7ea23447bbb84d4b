"""The floor plans' walls: the boundary, the perfect maze (a seeded random spanning tree over cells)
and the paper's maze (MA-CBF's 11 blocks) with its all-pairs route tables.

Walls are axis-aligned boxes ``[xmin, ymin, xmax, ymax]`` in metres; ``maicbf_env.worlds`` builds the
``World`` objects from these.
"""

from __future__ import annotations

import numpy as np

__all__ = [
    "boundary_walls",
    "perfect_maze",
    "paper_maze_walls",
    "block_routes",
    "segments_clear",
    "PAPER_MAZE_BLOCKS",
    "PAPER_MAZE_SIDE",
    "PAPER_MAZE_Z_BAND",
    "ROUTE_CELLS",
    "SIGHT_CLEARANCE",
]


def boundary_walls(size: float, t: float) -> np.ndarray:
    return np.array(
        [[-t, -t, 0.0, size + t], [size, -t, size + t, size + t], [0.0, -t, size, 0.0], [0.0, size, size, size + t]]
    )


def perfect_maze(g: int, cell: float, t: float, rng: np.random.Generator) -> tuple[np.ndarray, dict, np.ndarray]:
    """Random spanning tree over a g x g grid (randomised Prim); returns interior wall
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
        nb = [
            (i + di) * g + (j + dj)
            for di, dj in ((1, 0), (-1, 0), (0, 1), (0, -1))
            if 0 <= i + di < g and 0 <= j + dj < g and not visited[(i + di) * g + (j + dj)]
        ]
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
PAPER_MAZE_BLOCKS = np.array(
    [
        [3, 3, 6, 4],
        [3, 4, 4, 16],
        [3, 17, 6, 16],
        [8, 7, 12, 8],
        [8, 13, 12, 12],
        [11, 3, 12, 8],
        [11, 17, 12, 12],
        [10, 3, 17, 4],
        [10, 17, 17, 16],
        [14, 9, 16, 11],
        [16, 7, 17, 13],
    ],
    dtype=float,
)
PAPER_MAZE_SIDE = 20.0  # metres at scale 1 (N <= 64)
PAPER_MAZE_Z_BAND = (1.0, 6.0)  # MA-CBF draws goal heights in 1..6 m, below the 6 m blocks
ROUTE_CELLS = 40  # routing grid 40 x 40: 0.5 m cells at scale 1; block edges lie on cell edges
SIGHT_CLEARANCE = 0.2  # m a straight leg keeps from every block (free cell centres keep 0.25 at scale 1)
_ROUTE_CACHE: dict = {}


def paper_maze_walls(size: float) -> np.ndarray:
    """(11, 4) [xmin, ymin, xmax, ymax] blocks of the paper's maze in a square of side ``size``."""
    b = PAPER_MAZE_BLOCKS * (size / PAPER_MAZE_SIDE)
    return np.stack(
        [
            np.minimum(b[:, 0], b[:, 2]),
            np.minimum(b[:, 1], b[:, 3]),
            np.maximum(b[:, 0], b[:, 2]),
            np.maximum(b[:, 1], b[:, 3]),
        ],
        axis=1,
    )


def block_routes() -> dict:
    """All-pairs shortest paths over the paper maze's routing grid, in cell units of the unit square.

    The layout is the same at every scale, so this is computed once per process (~0.3 s, ~25 MB).
    8-connected grid of ``ROUTE_CELLS``^2 cells; a diagonal step only where both cells beside it
    are free (no corner cutting); free cells step only into free cells, blocked cells (an unfiltered
    agent inside a block) step anywhere, so they are routed out and no free path enters a block.
    ``hop[k][a, b]`` is the cell 2^k hops from a on a shortest path to b (b itself when a == b)."""
    routes = _ROUTE_CACHE.get("routes")
    if routes is not None:
        return routes
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import dijkstra

    g = ROUTE_CELLS
    G = g * g
    centres = (np.stack(np.meshgrid(np.arange(g), np.arange(g), indexing="ij"), -1).reshape(-1, 2) + 0.5) / g
    blocks = paper_maze_walls(1.0)
    blocked = (
        (centres[:, None, 0] > blocks[None, :, 0])
        & (centres[:, None, 0] < blocks[None, :, 2])
        & (centres[:, None, 1] > blocks[None, :, 1])
        & (centres[:, None, 1] < blocks[None, :, 3])
    ).any(1)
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


def segments_clear(p: np.ndarray, q: np.ndarray, boxes: np.ndarray, margin: float) -> np.ndarray:
    """(N,) whether each segment p -> q (N, 2) keeps more than ``margin`` from every box (B, 4):
    the slab test against the boxes grown by ``margin`` (their corners grown square, a little
    conservative), batched; only the (segment, box) pairs whose bounding boxes overlap are tested."""
    lo = boxes[:, :2] - margin
    hi = boxes[:, 2:] + margin
    smin, smax = np.minimum(p, q), np.maximum(p, q)
    near = (
        (smin[:, None, 0] <= hi[None, :, 0])
        & (smax[:, None, 0] >= lo[None, :, 0])
        & (smin[:, None, 1] <= hi[None, :, 1])
        & (smax[:, None, 1] >= lo[None, :, 1])
    )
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
