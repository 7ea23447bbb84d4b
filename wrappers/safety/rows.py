"""Constraint rows ``a . delta >= b`` for agent pairs and agent-wall pairs, and the trust region.

At each sample the plan's distance to the other agent (or wall) must exceed the clearance
(2r or r, plus the step motion and the sample margins).  Distance is convex, so its linearisation
at the backup point is a global lower bound: each (pair, sample) gives one row, linear in the
first-step deviation delta.  A pair agent takes half of the requirement (both agents are filtered),
a wall agent all of it.  b <= 0 always (delta = 0, the backup, satisfies every row).

Work is pruned in sound steps: pairs whose relative displacement bound keeps them apart
(collision prediction), walls the agent cannot reach, and rows that no command in the trust box
can violate (b <= -|a| . du).  Every pruning test is preceded by a cheaper necessary condition (a
superset, with a rounding allowance).  Per-pair arrays are sample-major (S, P): gathers copy whole
rows and minima over the samples are row reductions.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np
from scipy.spatial import cKDTree

from maicbf_env.worlds import point_box_distance_pairs

from . import kernels
from .numerics import group_norms, serial_matmul
from .plan import TRUST_SCALES, BackupPlan, PlanMargins
from .protocols import FilterModel, FilterWorld

__all__ = ["ConstraintRows", "Constraints", "ConstraintBuilder", "WallTables"]

_WALL_CHUNK = 2048  # agent-wall pairs per chunk (a chunk's (S, Q) arrays stay in cache)


@dataclass
class ConstraintRows:
    """Rows ``normal[k] . delta[agent[k]] >= bound[k]``."""

    agent: np.ndarray  # (R,) int
    normal: np.ndarray  # (R, m)
    bound: np.ndarray  # (R,), <= 0

    @classmethod
    def empty(cls, m: int) -> "ConstraintRows":
        return cls(np.zeros(0, np.int64), np.zeros((0, m)), np.zeros(0))

    def values(self, delta: np.ndarray) -> np.ndarray:
        """Row slacks a . delta[agent] - b (>= 0 where the row holds)."""
        return np.einsum("ij,ij->i", self.normal, delta[self.agent]) - self.bound

    def violated(self, delta: np.ndarray, tolerance: float) -> np.ndarray:
        """(N,) bool: agents with a row violated by more than ``tolerance``."""
        g = self.values(delta)
        return np.bincount(self.agent, weights=(g < -tolerance), minlength=len(delta)) > 0


@dataclass
class Constraints:
    """Everything ``ConstraintBuilder.build`` finds for one swarm state."""

    rows: ConstraintRows
    scale: np.ndarray  # (N,) trust-region scale: |delta| <= scale * du_full
    brake: np.ndarray  # (N,) bool: a pair or wall whose backup plan is not certified: apply the backup
    unsafe_now: np.ndarray  # (N,) bool: already closer than the clearance to an agent or wall
    min_barrier: np.ndarray  # (N,) smallest certified slack at delta = 0 over its pairs and walls
    section_times: dict = field(default_factory=dict)


@dataclass
class WallTables:
    """Per grid cell of a world's wall index, the candidate walls and their box coordinates
    ((G, K) arrays, ``walls_padded[wall_grid]``), so that a swarm's candidates are row gathers."""

    grid: np.ndarray
    x0: np.ndarray
    y0: np.ndarray
    x1: np.ndarray
    y1: np.ndarray

    @classmethod
    def of(cls, world: FilterWorld) -> "WallTables":
        grid, boxes = world.wall_grid, world.walls_padded
        return cls(grid, *(np.ascontiguousarray(boxes[grid, q]) for q in range(4)))


@dataclass
class _AgentMajorMargins:
    pos: np.ndarray  # (N, d S): sample positions, axis-major columns (k S + s)
    full: np.ndarray  # (N, S) full-scale margin
    zero: np.ndarray  # (N, S) zero-scale margin
    mz: np.ndarray  # (N, S) motion bound after the sample at delta = 0
    md: np.ndarray  # (N, S) its extra for a full-box deviation
    gs: np.ndarray  # (N, S) state part of the gap bound (+inf after the last sample)
    gd: np.ndarray  # (N, S) deviation part of the gap bound (0 after the last sample)
    gap_all: np.ndarray  # (S,) uniform gap motion (+inf after the last sample)
    widest: np.ndarray  # (N,) largest full-scale margin
    neg_reach: np.ndarray  # (N, S) -|G(s)| |du|: the least a . delta can be in the box
    row_slack: np.ndarray  # (N,) max over samples of full - neg_reach
    reach: np.ndarray | None  # (N,) model.displacement_bound(x, du) (None: not computed here)


class _CompiledPlanMaps:
    """The plan's linear maps side by side, x [P_axis | E_env | E^T] and du [|E A^(tau-1) B| | gap
    deviation gain], and the displacement / gap-state gains, as sparse columns for the margins
    kernel (the maps of per-axis decoupled dynamics are mostly zeros)."""

    def __init__(self, plan: BackupPlan):
        from maicbf_env.dynamics import LinearModel

        model = plan.model
        self.S, self.d, self.q = len(plan.samples), model.pos_dim, model.envelope_matrix.shape[0]
        Mx = np.hstack([plan.pos_from_state_axis, plan.env_from_state, np.asarray(model.envelope_matrix).T])
        Md = np.hstack([plan.env_deviation_gain, plan.gap_deviation_gain])
        self.Mx, self.Md = kernels.sparse_columns(Mx), kernels.sparse_columns(Md)
        self.EG = kernels.sparse_columns(plan.disp_env_gain_t)
        self.GSG = kernels.sparse_columns(plan.gap_state_gain)
        self.gap_motion = np.ascontiguousarray(plan.gap_motion, dtype=np.float64)
        self.gap_all = np.append(self.gap_motion, np.inf)
        self.gain_norm = np.ascontiguousarray(plan.deviation_gain_norm, dtype=np.float64)
        # the displacement bound in the kernel too, unless the model defines its own
        own = isinstance(model, LinearModel) and type(model).displacement_bound is LinearModel.displacement_bound
        self.W = np.ascontiguousarray(model.disp_env_gain if own else np.zeros((self.d, 0)), dtype=np.float64)
        self.G = np.ascontiguousarray(model.disp_input_gain, dtype=np.float64)
        self.reach_here = own
        self.buffers = None  # the margins' output arrays, reused from step to step


def _agent_major_margins(maps: _CompiledPlanMaps, x: np.ndarray, du_full: np.ndarray,
                         reuse: bool = False) -> _AgentMajorMargins:
    """``BackupPlan.margins`` for the kernels, agent-major: the same quantities (to rounding: the
    sums are grouped differently), from one kernel on the sparse maps, without the transposes to
    (S, N); with the per-agent reductions the row builders need.  ``reuse``: write into the arrays
    of the previous reusing call (the build's own scratch: nothing it returns refers to them)."""
    out = kernels.margins(x, du_full, maps.Mx, maps.Md, maps.EG, maps.GSG, maps.gap_motion, maps.gain_norm, maps.W,
                          maps.G, maps.d, maps.S, maps.q, out=maps.buffers if reuse else None)
    if reuse:
        maps.buffers = out
    pos, full, zero, mz, md, gs, gd, widest, neg_reach, row_slack, reach = out
    return _AgentMajorMargins(pos, full, zero, mz, md, gs, gd, maps.gap_all, widest, neg_reach, row_slack,
                              reach if maps.reach_here else None)


class _RowCollector:
    """Accumulates the rows that some command in the trust box could violate."""

    def __init__(self, plan: BackupPlan, margins: PlanMargins, neg_reach: np.ndarray, row_slack: np.ndarray):
        self.gain_axis = plan.deviation_gain_axis
        self.full_scale = margins.full_scale
        self.neg_reach = neg_reach  # (S, N): -|G(s)| |du|, the least a . delta can be in the box
        self.row_slack = row_slack  # (N,): the most a row's requirement can exceed its half
        self.n_samples = len(plan.samples)
        self.parts = []  # (agent (R,), sample (R,), a (R, m), half (R,))

    def add(self, agent, comps, dist, c0, c1, sign):
        """Rows with half = c0 - c1 * dist, for pairs (agent, comps per axis (S, P), dist (S, P)):
        kept where half + margin > -|G| |du|; the unit normal (comps / dist) and a = sign G(s)^T n
        are computed only for those.  Rows come pair-major, sample-minor.  Columns whose largest
        half (at the smallest distance) plus row_slack is < 0 have no row at any sample: skipped
        before the per-sample test."""
        S = self.n_samples
        cols = np.flatnonzero(c0 - c1 * dist.min(axis=0) + self.row_slack[agent] >= -1e-9)
        if len(cols) == 0:
            return
        if len(cols) < len(agent):
            agent, comps, dist = agent[cols], [c[:, cols] for c in comps], dist[:, cols]
        half = np.multiply(dist, c1)
        np.subtract(c0, half, out=half)  # c0 - c1 dist
        cand = np.take(self.full_scale, agent, axis=1)
        cand += half
        cand = cand > np.take(self.neg_reach, agent, axis=1)  # half + margin > -|G| |du|, (S, P)
        if not cand.any():
            return
        p, sm = np.divmod(np.flatnonzero(cand.T), S)
        nrm = np.maximum(dist[sm, p], 1e-12)
        gain = self.gain_axis
        a = (comps[0][sm, p] / nrm)[:, None] * gain[0][sm]
        for k in range(1, len(comps)):
            a = a + (comps[k][sm, p] / nrm)[:, None] * gain[k][sm]
        self.parts.append((agent[p], sm, sign * a, half[sm, p]))


    def add_plane(self, agent, dist, c0, axis, sign):
        """Rows for a plane normal to position axis ``axis`` (floor: sign +1, ceiling: -1): half =
        c0 - dist with ``dist`` (S, P) the plan's signed distance to the plane at each sample, and
        a = sign G_axis(s), kept as in ``add`` (the normal is exact: no linearisation)."""
        S = self.n_samples
        cols = np.flatnonzero(c0 - dist.min(axis=0) + self.row_slack[agent] >= -1e-9)
        if len(cols) == 0:
            return
        agent, dist = agent[cols], dist[:, cols]
        half = c0 - dist
        cand = np.take(self.full_scale, agent, axis=1) + half > np.take(self.neg_reach, agent, axis=1)
        if not cand.any():
            return
        p, sm = np.divmod(np.flatnonzero(cand.T), S)
        self.parts.append((agent[p], sm, sign * self.gain_axis[axis][sm], half[sm, p]))


def _sorted_pairs(tree: cKDTree, radius: float):
    """The tree's pairs within radius (i < j), sorted by i then j: the rows' order does not depend
    on the tree's traversal, and the compiled path's grid search gives the same list."""
    pairs = tree.query_pairs(radius, output_type="ndarray")
    if not len(pairs):
        return np.zeros(0, np.int64), np.zeros(0, np.int64)
    key = pairs[:, 0].astype(np.int64) * len(tree.data) + pairs[:, 1]
    key.sort()
    return key // len(tree.data), key % len(tree.data)


class ConstraintBuilder:
    """Builds the rows, the brake set and the trust region of one step (see the module notes)."""

    def __init__(self, model: FilterModel, plan: BackupPlan, agent_radius: float, sensing_radius: float,
                 collision_prediction: bool = True, tolerance: float = 0.0, compiled: bool = False):
        self.model, self.plan = model, plan
        # compiled: the per-sample pair and wall loops run in kernels.py (the same rows, in the same
        # order, to rounding); else the whole-array numpy code below
        self.compiled = bool(compiled)
        self._gain = np.ascontiguousarray(np.stack(plan.deviation_gain_axis))  # (d, S, m) for the kernels
        self._maps = _CompiledPlanMaps(plan) if self.compiled else None
        self.agent_radius = float(agent_radius)
        # the solvers accept a row violated by up to ``tolerance``: every row's requirement is raised
        # by it, so an accepted point still meets the unraised one (docs/safety.md)
        self.tolerance = float(tolerance)
        self.sensing_radius = float(sensing_radius)
        self.collision_prediction = collision_prediction
        self.step_motion = model.max_step_motion()  # continuous motion within one step
        self.walls: WallTables | None = None
        self.height: float | None = None  # the ceiling (floor z = 0); None: no altitude rows
        self._world = None

    def set_world(self, world: FilterWorld) -> None:
        if world is not self._world:
            self._world = world
            self.walls = WallTables.of(world) if len(world.walls) else None
        height = getattr(world, "height", None)
        if self.model.pos_dim >= 3:
            if height is None or not np.isfinite(height) or height < 2 * self.agent_radius:
                raise ValueError(f"a world for 3-D agents must give its arena height (world.height, the "
                                 f"ceiling over the floor z = 0) >= 2r = {2 * self.agent_radius}, got {height!r}")
            self.height = float(height)

    def build(self, x: np.ndarray, L: np.ndarray, U: np.ndarray, tree: cKDTree | None = None) -> Constraints:
        """Rows for states x (N, n) and deviation box [L, U] (N, m); ``tree``: a cKDTree of the
        positions (built here when not given)."""
        if self.compiled:
            return self._build_compiled(x, L, U, tree)
        model = self.model
        N = len(x)
        times = [time.perf_counter()]
        du_full = np.maximum(np.abs(L), np.abs(U))
        margins = self.plan.margins(x, du_full)
        times.append(time.perf_counter())
        widest_margin = margins.full_scale.max(axis=0)
        reach = model.displacement_bound(x, du_full)
        pos = x[:, model.pos_idx]
        out = Constraints(None, None, np.zeros(N, dtype=bool), np.zeros(N, dtype=bool), np.full(N, np.inf))
        du_norm = group_norms(du_full, du_full.shape[1])[:, 0]  # = np.linalg.norm(du_full, axis=1)
        neg_reach = -(self.plan.deviation_gain_norm[:, None] * du_norm[None, :])  # (S, N)
        row_slack = (margins.full_scale - neg_reach).max(axis=0)  # (N,)
        rows = _RowCollector(self.plan, margins, neg_reach, row_slack)
        self._pair_rows(x, pos, du_full, reach, widest_margin, margins, tree, rows, out)
        times.append(time.perf_counter())
        if self.walls is not None:
            self._wall_rows(pos, reach, widest_margin, margins, rows, out)
        if self.height is not None:
            self._altitude_rows(pos, reach, widest_margin, margins, rows, out)
        times.append(time.perf_counter())
        out.rows, out.scale = self._trust_region(rows.parts, margins, N)
        times.append(time.perf_counter())
        out.section_times = dict(zip(("margins", "pairs", "walls", "rows"), np.diff(times)))
        return out

    def _build_compiled(self, x, L, U, tree):
        """``build`` with the compiled kernels (kernels.py) on agent-major plan arrays: the same
        rows in the same order, the same brake / unsafe / barrier / scale decisions (to rounding).
        Agent-major: a pair or agent-wall kernel reads each agent's samples from a few consecutive
        cache lines instead of one line per sample (what keeps the cost per agent flat at 10^4)."""
        model, plan = self.model, self.plan
        N = len(x)
        r, mc, tol = self.agent_radius, self.step_motion, self.tolerance
        times = [time.perf_counter()]
        du_full = np.maximum(np.abs(L), np.abs(U))
        mg = _agent_major_margins(self._maps, x, du_full, reuse=True)
        times.append(time.perf_counter())
        widest_margin, neg_reach, row_slack = mg.widest, mg.neg_reach, mg.row_slack
        reach = mg.reach if mg.reach is not None else model.displacement_bound(x, du_full)
        pos = x[:, model.pos_idx]
        out = Constraints(None, None, np.zeros(N, dtype=bool), np.zeros(N, dtype=bool), np.full(N, np.inf))
        gain = self._gain
        parts = []
        predict = bool(self.collision_prediction)
        if N >= 2:
            # the pairs within the query radius, sorted (as the numpy path sorts the tree's): one
            # grid pass in a kernel, the tree only for non-finite positions
            radius = self.pair_query_radius(reach, widest_margin)
            reach_w = reach + widest_margin
            # with prediction the grid search also applies the pair kernel's first (cheap) pruning
            # test, which most pairs fail: the kernel then reads far fewer agents' plan rows
            ij = kernels.grid_pairs(pos, radius, reach_w if predict else None, 2 * r + 2 * mc)
            if ij is None:
                ij = _sorted_pairs(cKDTree(pos) if tree is None else tree, radius)
            i, j = ij
            if len(i):
                parts += kernels.pair_rows(
                    i, j, np.ascontiguousarray(pos, dtype=float), np.ascontiguousarray(x, dtype=float), du_full,
                    reach_w, widest_margin, model, predict, r, mc, tol, mg.pos, mg.zero, mg.full,
                    neg_reach, row_slack, gain, out.brake, out.unsafe_now, out.min_barrier)
        times.append(time.perf_counter())
        if self.walls is not None:
            cells = self._world.cell_of(pos[:, :2])
            thr = (reach + (r + mc + widest_margin)) * (1.0 + 1e-9) + 1e-12
            near_lim = np.stack([reach, r + mc + widest_margin], axis=1)
            px, py = np.ascontiguousarray(pos[:, 0]), np.ascontiguousarray(pos[:, 1])
            parts.append(kernels.wall_rows(
                px, py, np.ascontiguousarray(cells, dtype=np.int64), self.walls, thr, near_lim, predict, r, mc, tol,
                mg.pos, mg.zero, mg.full, neg_reach, row_slack, gain, out.brake, out.unsafe_now, out.min_barrier))
        if self.height is not None:
            H = self.height
            z = pos[:, 2]
            out.unsafe_now |= (z < r) | (z > H - r)
            for sign, gap in ((1.0, z), (-1.0, H - z)):  # floor, ceiling
                ai = np.flatnonzero(gap - reach <= r + mc + widest_margin) if predict else np.arange(N)
                if len(ai):
                    parts.append(kernels.plane_rows(ai.astype(np.int64), mg.pos, 2, H, sign, mg.zero, mg.full,
                                                    neg_reach, row_slack, gain, r + mc, r + mc + tol, out.brake,
                                                    out.min_barrier))
        times.append(time.perf_counter())
        parts = [p for p in parts if len(p[0])]
        m = model.input_dim
        if parts:
            agent = np.concatenate([p[0] for p in parts])
            sample = np.concatenate([p[1] for p in parts])
            normal = np.concatenate([p[2] for p in parts])
            half = np.concatenate([p[3] for p in parts])
            bound, scale_idx = kernels.trust_region(agent, sample, half, mg.full, mg.mz, mg.md, mg.gs, mg.gd,
                                                    mg.gap_all, TRUST_SCALES)
            out.rows = ConstraintRows(agent, normal, bound)
        else:
            out.rows, scale_idx = ConstraintRows.empty(m), np.zeros(N, dtype=np.int64)
        out.scale = TRUST_SCALES[scale_idx]
        times.append(time.perf_counter())
        out.section_times = dict(zip(("margins", "pairs", "walls", "rows"), np.diff(times)))
        return out

    def pair_query_radius(self, reach: np.ndarray, widest_margin: np.ndarray) -> float:
        """Pairs farther apart than this cannot interact (capped at the sensing radius)."""
        if not self.collision_prediction:
            return self.sensing_radius
        r, mc = self.agent_radius, self.step_motion
        return min(2.0 * float((reach + widest_margin).max(initial=0.0)) + 2 * r + 2 * mc, self.sensing_radius)

    # ------------------------------------------------------------------ agent-agent
    def _pair_rows(self, x, pos, du_full, reach, widest_margin, margins, tree, rows, out):
        """Agent i takes r + mc + its own margin and half the predicted distance."""
        N, d = len(x), self.model.pos_dim
        r, mc = self.agent_radius, self.step_motion
        radius = self.pair_query_radius(reach, widest_margin)
        if N < 2:
            return
        if tree is None:
            tree = cKDTree(pos)
        i, j = _sorted_pairs(tree, radius)
        if not len(i):
            return
        pc = [np.ascontiguousarray(pos[:, k]) for k in range(d)]
        dp = pc[0][i] - pc[0][j]
        ss = dp * dp
        for k in range(1, d):
            dp = pc[k][i] - pc[k][j]
            ss += dp * dp
        dist0 = np.sqrt(ss)
        unsafe = dist0 < 2 * r
        out.unsafe_now[i[unsafe]] = True
        out.unsafe_now[j[unsafe]] = True
        if self.collision_prediction:
            # The relative motion bound below is at most reach_i + reach_j (triangle inequality),
            # so pairs farther apart than those + margins + 2r + 2mc cannot pass its test: drop
            # them first (with a rounding allowance), then apply the test itself.
            lim = (reach + widest_margin)[i] + (reach + widest_margin)[j] + (2 * r + 2 * mc)
            pre = np.flatnonzero(dist0 <= lim * (1.0 + 1e-9) + 1e-12)
            i, j, dist0 = i[pre], j[pre], dist0[pre]
            # relative motion bound: the pair's relative plan is linear in (x_i - x_j, delta_i - delta_j)
            model = self.model
            rel = (np.abs(serial_matmul(x[i] - x[j], model.envelope_matrix.T)) @ model.disp_env_gain.T
                   + (du_full[i] + du_full[j]) @ model.disp_input_gain.T)
            rel_bound = group_norms(rel, rel.shape[1])[:, 0]
            keep = np.flatnonzero(dist0 - rel_bound <= 2 * r + 2 * mc + widest_margin[i] + widest_margin[j])
            i, j = i[keep], j[keep]
        if not len(i):
            return
        # (in-place operations below: fewer fresh temporaries, the same arithmetic)
        offsets = []  # (S, P) per axis
        for c in margins.positions:
            t = np.take(c, i, axis=1)
            offsets.append(np.subtract(t, np.take(c, j, axis=1), out=t))
        dist = offsets[0] * offsets[0]
        tmp = np.empty_like(dist)
        for k in range(1, d):
            dist += np.multiply(offsets[k], offsets[k], out=tmp)
        np.sqrt(dist, out=dist)
        # certified at the backup point (symmetric: both agents compute the same):
        # h0 = dist - (2r + 2mc + 2 max(zero-scale margin_i, _j))
        zero = margins.zero_scale
        h0 = np.maximum(np.take(zero, i, axis=1), np.take(zero, j, axis=1), out=tmp)
        h0 *= 2
        h0 += 2 * r + 2 * mc
        hmin = np.subtract(dist, h0, out=h0).min(axis=0)
        pair_brake = hmin < 0
        out.brake[i[pair_brake]] = True
        out.brake[j[pair_brake]] = True
        np.minimum.at(out.min_barrier, i, hmin)
        np.minimum.at(out.min_barrier, j, hmin)
        tol = self.tolerance
        rows.add(i, offsets, dist, r + mc + tol, 0.5, 1.0)  # half = r + mc + tol - 0.5 dist for both agents
        rows.add(j, offsets, dist, r + mc + tol, 0.5, -1.0)

    # ------------------------------------------------------------------ walls
    def _wall_rows(self, pos, reach, widest_margin, margins, rows, out):
        """Walls are static: the agent takes the whole requirement."""
        r, mc = self.agent_radius, self.step_motion
        tabs = self.walls
        cells = self._world.cell_of(pos[:, :2])
        cand = np.take(tabs.grid, cells, axis=0)  # (N, K)
        bx0, by0, bx1, by1 = (np.take(t, cells, axis=0) for t in (tabs.x0, tabs.y0, tabs.x1, tabs.y1))
        K = cand.shape[1]
        if self.collision_prediction:
            # Superset of the walls kept below (and of those closer than r): the box distance is
            # at least its gap along each axis, so every axis gap must be within the agent's
            # threshold (with a rounding allowance).  The exact test runs on the survivors.
            thr = ((reach + (r + mc + widest_margin)) * (1.0 + 1e-9) + 1e-12)[:, None]
            px, py = pos[:, 0:1], pos[:, 1:2]
            ok = bx0 <= px + thr
            ok &= bx1 >= px - thr
            ok &= by0 <= py + thr
            ok &= by1 >= py - thr
            fi = np.flatnonzero(ok)
        else:
            fi = np.flatnonzero(cand >= 0)
        ai = fi // K
        b0x, b0y, b1x, b1y = bx0.ravel()[fi], by0.ravel()[fi], bx1.ravel()[fi], by1.ravel()[fi]
        d0 = point_box_distance_pairs(pos[ai, :2], np.stack([b0x, b0y, b1x, b1y], axis=-1))
        valid = cand.ravel()[fi] >= 0
        out.unsafe_now[ai[valid & (d0 < r)]] = True
        if self.collision_prediction:
            near = np.flatnonzero(valid & (d0 - reach[ai] <= (r + mc + widest_margin)[ai]))
        else:
            near = np.flatnonzero(valid)
        ai, b0x, b0y, b1x, b1y = ai[near], b0x[near], b0y[near], b1x[near], b1y[near]
        cx_all, cy_all = margins.positions[0], margins.positions[1]
        for q0 in range(0, len(ai), _WALL_CHUNK):  # in order, chunk by chunk
            qs = slice(q0, q0 + _WALL_CHUNK)
            aq = ai[qs]
            cx, cy = np.take(cx_all, aq, axis=1), np.take(cy_all, aq, axis=1)  # (S, Q)
            # offset from the closest box point, per axis; in place
            ddx = np.clip(cx, b0x[qs], b1x[qs])
            np.subtract(cx, ddx, out=ddx)
            ddy = np.clip(cy, b0y[qs], b1y[qs])
            np.subtract(cy, ddy, out=ddy)
            dist = np.multiply(ddx, ddx, out=cx)
            dist += np.multiply(ddy, ddy, out=cy)
            np.sqrt(dist, out=dist)
            h0 = np.take(margins.zero_scale, aq, axis=1)
            h0 += r + mc
            hmin = np.subtract(dist, h0, out=h0).min(axis=0)  # dist - (r + mc + zero-scale margin)
            out.brake[aq[hmin < 0]] = True
            np.minimum.at(out.min_barrier, aq, hmin)
            rows.add(aq, (ddx, ddy), dist, r + mc + self.tolerance, 1.0, 1.0)  # half = (r + mc + tol) - distance

    # ------------------------------------------------------------------ floor and ceiling
    def _altitude_rows(self, pos, reach, widest_margin, margins, rows, out):
        """The floor z = 0 and the ceiling z = height, like walls (static: full responsibility),
        with an exact normal: the plan's altitude at every sample stays within
        [r + mc + margin, height - r - mc - margin]."""
        r, mc, H = self.agent_radius, self.step_motion, self.height
        z = pos[:, 2]
        zs = margins.positions[2]  # (S, N)
        out.unsafe_now |= (z < r) | (z > H - r)
        for sign, gap in ((1.0, z), (-1.0, H - z)):  # floor, ceiling: distance now
            if self.collision_prediction:
                ai = np.flatnonzero(gap - reach <= r + mc + widest_margin)
            else:
                ai = np.arange(len(z))
            if not len(ai):
                continue
            zs_a = np.take(zs, ai, axis=1)
            dist = zs_a if sign > 0 else H - zs_a  # signed distance of the plan to the plane
            h0 = np.take(margins.zero_scale, ai, axis=1)
            h0 += r + mc
            hmin = (dist - h0).min(axis=0)
            out.brake[ai[hmin < 0]] = True
            np.minimum.at(out.min_barrier, ai, hmin)
            rows.add_plane(ai, dist, r + mc + self.tolerance, 2, sign)

    # ------------------------------------------------------------------ trust region
    def _trust_region(self, parts, margins: PlanMargins, N: int):
        """The rows, and per agent the largest trust scale whose rows all admit delta = 0, i.e. for
        every row half + margin(scale) <= 0 (rows are first reduced to (agent, sample) maxima)."""
        m = self.model.input_dim
        S = len(self.plan.samples)
        scale_idx = np.zeros(N, dtype=np.int64)
        if not parts:
            return ConstraintRows.empty(m), TRUST_SCALES[scale_idx]
        agent = np.concatenate([p[0] for p in parts])
        sample = np.concatenate([p[1] for p in parts])
        normal = np.concatenate([p[2] for p in parts])
        half = np.concatenate([p[3] for p in parts])
        if not len(agent):
            return ConstraintRows(agent, normal, np.zeros(0)), TRUST_SCALES[scale_idx]
        key = agent * S + sample
        half_max = np.full(N * S, -np.inf)
        np.maximum.at(half_max, key, half)
        # only (agent, sample) pairs with rows enter the maximum, and only their agents can need
        # a scale below 1
        uk = np.flatnonzero(half_max > -np.inf)  # agent-major
        ka, ks = np.divmod(uk, S)
        need = half_max[uk] + margins.at(ka, ks)  # (n_scales, K)
        # margins shrink with the scale, so the scales that fail form a leading run: the agent's
        # index is the longest run over its samples (scale 0, delta = 0: only the brake rule decides)
        run = np.minimum(np.count_nonzero(~(need <= 0.0), axis=0), len(TRUST_SCALES) - 1)
        np.maximum.at(scale_idx, ka, run)
        # Rows use the full-scale requirement clipped at "no worse than the backup plan" (b <= 0).
        # That is stricter than the chosen scale needs (b(scale) <= min(b(1), 0)), so it is sound,
        # keeps delta = 0 feasible, and stops agents from pushing into the smaller-scale margins
        # (which would shrink their trust region until they freeze).
        bound = np.minimum(half + margins.full_scale[sample, agent], 0.0)
        return ConstraintRows(agent, normal, bound), TRUST_SCALES[scale_idx]
