"""``NumpyBackend``: every section of a filter step as whole-array numpy code (the reference path).

``SafetyFilter`` and ``ConstraintBuilder`` run the algorithm; a backend computes its sections: the
command box, the plan margins, the pair / wall / floor-and-ceiling rows, the rows' trust scale, the
trust box, the row check, the aggregated SQP and the finish.  ``NumbaBackend`` (``numba_backend.py``)
has the same methods on the compiled kernels and gives the same answers to rounding.

Per-pair arrays here are sample-major (S, P): gathers copy whole rows and minima over the samples
are row reductions.  Every pruning test is preceded by a cheaper necessary condition (a superset,
with a rounding allowance); the row rules themselves are in ``rows.py``'s module notes.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree

from maicbf_env.worlds import point_box_distance_pairs

from .numerics import group_norms, serial_matmul
from .plan import TRUST_SCALES, BackupPlan, PlanMargins
from .protocols import FilterModel
from .rows import ConstraintRows, Constraints
from .solvers import aggregated_sqp

__all__ = ["NumpyBackend", "SampleMajorMargins", "RowCollector", "sorted_pairs", "icbf_box"]

_WALL_CHUNK = 2048  # agent-wall pairs per chunk (a chunk's (S, Q) arrays stay in cache)


@dataclass
class SampleMajorMargins:
    """``BackupPlan.margins`` and the per-agent reductions the row sections need."""

    plan: PlanMargins
    widest: np.ndarray  # (N,) largest full-scale margin
    neg_reach: np.ndarray  # (S, N) -|G(s)| |du|: the least a . delta can be in the box
    row_slack: np.ndarray  # (N,) max over samples of full - neg_reach
    reach: np.ndarray | None = None  # (N,) model.displacement_bound(x, du) (None: not computed here)


class RowCollector:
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


def sorted_pairs(tree: cKDTree, radius: float):
    """The tree's pairs within radius (i < j), sorted by i then j: the rows' order does not depend
    on the tree's traversal, and the compiled path's grid search gives the same list."""
    pairs = tree.query_pairs(radius, output_type="ndarray")
    if not len(pairs):
        return np.zeros(0, np.int64), np.zeros(0, np.int64)
    key = pairs[:, 0].astype(np.int64) * len(tree.data) + pairs[:, 1]
    key.sort()
    return key // len(tree.data), key % len(tree.data)


def icbf_box(lo, hi, u_b, u_prev, u_limit, alpha):
    """Discrete integral CBF on each command component: h = u_max - |u| decays at most by
    (1 - alpha) per step, so commands approach the limits gradually.  The backup input is kept
    admissible (safety first): the box is widened to contain it when needed."""
    bound = u_limit - (1.0 - alpha) * (u_limit - np.abs(u_prev))
    lo2 = np.maximum(lo, -bound)
    hi2 = np.minimum(hi, bound)
    lo2 = np.minimum(lo2, np.maximum(u_b, lo))
    hi2 = np.maximum(hi2, np.minimum(u_b, hi))
    return lo2, hi2


class NumpyBackend:
    """The sections of one filter step in numpy (see the module notes); ``builder`` arguments are
    the ``ConstraintBuilder`` whose radius, step motion, tolerance, walls and ceiling apply."""

    name = "numpy"
    compiled = False

    def __init__(self, model: FilterModel, plan: BackupPlan):
        self.model, self.plan = model, plan

    # ------------------------------------------------------------------ the step around the rows
    def command_box(self, x, u_des, u_prev, icbf: bool, alpha: float):
        """(lo, hi, bad_env, u_b_safe, L, U, delta_des): the state envelope and the input limits as
        a box [lo, hi] on u (the ICBF box when ``icbf``), outside the envelope the whole limits; the
        backup input clipped into it, and the box and the proposal relative to that."""
        model = self.model
        u_b = model.backup(x)
        lo, hi = model.envelope_input_box(x)
        bad_env = ~model.in_envelope(x) | np.any(lo > hi + 1e-12, axis=1)
        if icbf:
            lo, hi = icbf_box(lo, hi, u_b, u_prev, model.u_limit, alpha)
        # outside the envelope the guarantee does not hold: brake as hard as the limits allow
        lo = np.where(bad_env[:, None], -model.u_limit, lo)
        hi = np.where(bad_env[:, None], model.u_limit, hi)
        u_b_safe = np.clip(u_b, lo, hi)
        return lo, hi, bad_env, u_b_safe, lo - u_b_safe, hi - u_b_safe, u_des - u_b_safe

    def position_tree(self, x, tree, momentum: bool):
        """The cKDTree of the positions shared by the pair search and the momentum (built here)."""
        if tree is None and (len(x) > 1 or momentum):
            tree = cKDTree(x[:, self.model.pos_idx])
        return tree

    def trust_box(self, L, U, scale, delta_des):
        """(L, U, delta): the box cut to |delta| <= scale * du_full (the margins were sized for it),
        and the proposal clipped into it."""
        du_full = np.maximum(np.abs(L), np.abs(U))
        L = np.maximum(L, -scale[:, None] * du_full)
        U = np.minimum(U, scale[:, None] * du_full)
        return L, U, np.clip(delta_des, L, U)

    def violated(self, rows: ConstraintRows, delta, tolerance: float) -> np.ndarray:
        """(N,) bool: agents with a row violated by more than ``tolerance``."""
        return rows.violated(delta, tolerance)

    def aggregated_sqp(self, rows, agents, n_total, delta_des, L, U, delta, beta, iterations):
        """(x (T, m), smallest row value per agent) of ``solvers.aggregated_sqp``."""
        return aggregated_sqp(rows, agents, n_total, delta_des, L, U, delta, beta, iterations)

    def finish(self, delta, brake, rows: ConstraintRows, tolerance, L, U, lo, hi, u_b_safe, u_des):
        """(u, delta, brake, correction, modified): braking agents get delta = 0; a non-finite delta
        or a row violated by more than the tolerance -> brake; u = clip(clip(u_b + clip(delta, L, U),
        lo, hi), limits); the correction |u - u_des| and whether it exceeds 1e-9."""
        model = self.model
        delta = np.where(brake[:, None], 0.0, delta)
        fail = ~np.isfinite(delta).all(axis=1)
        if len(rows.agent):
            fail |= self.violated(rows, delta, tolerance)
        if fail.any():
            delta[fail] = 0.0
            brake |= fail
        u = np.clip(np.clip(u_b_safe + np.clip(delta, L, U), lo, hi), -model.u_limit, model.u_limit)
        corr = group_norms(u - u_des, u_des.shape[1])[:, 0]  # = np.linalg.norm(u - u_des, axis=1)
        return u, delta, brake, corr, corr > 1e-9

    # ------------------------------------------------------------------ the rows
    def margins(self, x, du_full) -> SampleMajorMargins:
        margins = self.plan.margins(x, du_full)
        du_norm = group_norms(du_full, du_full.shape[1])[:, 0]  # = np.linalg.norm(du_full, axis=1)
        neg_reach = -(self.plan.deviation_gain_norm[:, None] * du_norm[None, :])  # (S, N)
        row_slack = (margins.full_scale - neg_reach).max(axis=0)  # (N,)
        return SampleMajorMargins(margins, margins.full_scale.max(axis=0), neg_reach, row_slack)

    def pair_rows(self, builder, x, pos, du_full, reach, mg: SampleMajorMargins, tree, out: Constraints) -> list:
        """Agent i takes r + mc + its own margin and half the predicted distance."""
        N, d = len(x), self.model.pos_dim
        r, mc = builder.agent_radius, builder.step_motion
        widest_margin = mg.widest
        radius = builder.pair_query_radius(reach, widest_margin)
        if N < 2:
            return []
        if tree is None:
            tree = cKDTree(pos)
        i, j = sorted_pairs(tree, radius)
        if not len(i):
            return []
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
        if builder.collision_prediction:
            # The relative motion bound below is at most reach_i + reach_j (triangle inequality),
            # so pairs farther apart than those + margins + 2r + 2mc cannot pass its test: drop
            # them first (with a rounding allowance), then apply the test itself.
            lim = (reach + widest_margin)[i] + (reach + widest_margin)[j] + (2 * r + 2 * mc)
            pre = np.flatnonzero(dist0 <= lim * (1.0 + 1e-9) + 1e-12)
            i, j, dist0 = i[pre], j[pre], dist0[pre]
            # relative motion bound: the pair's relative plan is linear in (x_i - x_j, delta_i - delta_j)
            model = self.model
            rel = (
                np.abs(serial_matmul(x[i] - x[j], model.envelope_matrix.T)) @ model.disp_env_gain.T
                + (du_full[i] + du_full[j]) @ model.disp_input_gain.T
            )
            rel_bound = group_norms(rel, rel.shape[1])[:, 0]
            keep = np.flatnonzero(dist0 - rel_bound <= 2 * r + 2 * mc + widest_margin[i] + widest_margin[j])
            i, j = i[keep], j[keep]
        if not len(i):
            return []
        margins = mg.plan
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
        tol = builder.tolerance
        rows = RowCollector(self.plan, margins, mg.neg_reach, mg.row_slack)
        rows.add(i, offsets, dist, r + mc + tol, 0.5, 1.0)  # half = r + mc + tol - 0.5 dist for both agents
        rows.add(j, offsets, dist, r + mc + tol, 0.5, -1.0)
        return rows.parts

    def wall_rows(self, builder, pos, reach, mg: SampleMajorMargins, out: Constraints) -> list:
        """Walls are static: the agent takes the whole requirement."""
        r, mc = builder.agent_radius, builder.step_motion
        widest_margin, margins = mg.widest, mg.plan
        tabs = builder.walls
        cells = builder.world.cell_of(pos[:, :2])
        cand = np.take(tabs.grid, cells, axis=0)  # (N, K)
        bx0, by0, bx1, by1 = (np.take(t, cells, axis=0) for t in (tabs.x0, tabs.y0, tabs.x1, tabs.y1))
        K = cand.shape[1]
        if builder.collision_prediction:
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
        if builder.collision_prediction:
            near = np.flatnonzero(valid & (d0 - reach[ai] <= (r + mc + widest_margin)[ai]))
        else:
            near = np.flatnonzero(valid)
        ai, b0x, b0y, b1x, b1y = ai[near], b0x[near], b0y[near], b1x[near], b1y[near]
        cx_all, cy_all = margins.positions[0], margins.positions[1]
        rows = RowCollector(self.plan, margins, mg.neg_reach, mg.row_slack)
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
            rows.add(aq, (ddx, ddy), dist, r + mc + builder.tolerance, 1.0, 1.0)  # half = (r + mc + tol) - distance
        return rows.parts

    def altitude_rows(self, builder, pos, reach, mg: SampleMajorMargins, out: Constraints) -> list:
        """The floor z = 0 and the ceiling z = height, like walls (static: full responsibility),
        with an exact normal: the plan's altitude at every sample stays within
        [r + mc + margin, height - r - mc - margin]."""
        r, mc, H = builder.agent_radius, builder.step_motion, builder.height
        widest_margin, margins = mg.widest, mg.plan
        z = pos[:, 2]
        zs = margins.positions[2]  # (S, N)
        out.unsafe_now |= (z < r) | (z > H - r)
        rows = RowCollector(self.plan, margins, mg.neg_reach, mg.row_slack)
        for sign, gap in ((1.0, z), (-1.0, H - z)):  # floor, ceiling: distance now
            if builder.collision_prediction:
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
            rows.add_plane(ai, dist, r + mc + builder.tolerance, 2, sign)
        return rows.parts

    def trust_region(self, parts: list, mg: SampleMajorMargins, N: int):
        """The rows, and per agent the index of the largest trust scale whose rows all admit
        delta = 0, i.e. for every row half + margin(scale) <= 0 (rows are first reduced to
        (agent, sample) maxima)."""
        margins = mg.plan
        m = self.model.input_dim
        S = len(self.plan.samples)
        scale_idx = np.zeros(N, dtype=np.int64)
        if not parts:
            return ConstraintRows.empty(m), scale_idx
        agent = np.concatenate([p[0] for p in parts])
        sample = np.concatenate([p[1] for p in parts])
        normal = np.concatenate([p[2] for p in parts])
        half = np.concatenate([p[3] for p in parts])
        if not len(agent):
            return ConstraintRows(agent, normal, np.zeros(0)), scale_idx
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
        return ConstraintRows(agent, normal, bound), scale_idx
