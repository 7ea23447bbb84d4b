"""``NumbaBackend``: the sections of a filter step on the compiled kernels (``kernels.py``).

The same methods as ``NumpyBackend``, with the same rows in the same order and the same brake /
unsafe / barrier / scale decisions (to rounding).  The plan arrays are agent-major (N, S): a pair or
agent-wall kernel reads each agent's samples from a few consecutive cache lines instead of one line
per sample (what keeps the cost per agent flat at 10^4).  The command box and the finish run in one
kernel pass each for a linear model that does not override its maps (``kernels.LinearBox``); for any
other model those two sections are ``NumpyBackend``'s.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree

from maicbf_env.dynamics import LinearModel

from . import kernels
from .numpy_backend import NumpyBackend, sorted_pairs
from .plan import TRUST_SCALES, BackupPlan
from .protocols import FilterModel
from .rows import ConstraintRows, Constraints

__all__ = ["NumbaBackend", "PlanMaps", "AgentMajorMargins", "agent_major_margins"]


@dataclass
class AgentMajorMargins:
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


class PlanMaps:
    """The plan's linear maps side by side, x [P_axis | E_env | E^T] and du [|E A^(tau-1) B| | gap
    deviation gain], and the displacement / gap-state gains, as sparse columns for the margins
    kernel (the maps of per-axis decoupled dynamics are mostly zeros)."""

    def __init__(self, plan: BackupPlan):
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


def agent_major_margins(maps: PlanMaps, x: np.ndarray, du_full: np.ndarray, reuse: bool = False) -> AgentMajorMargins:
    """``BackupPlan.margins`` for the kernels, agent-major: the same quantities (to rounding: the
    sums are grouped differently), from one kernel on the sparse maps, without the transposes to
    (S, N); with the per-agent reductions the row builders need.  ``reuse``: write into the arrays
    of the previous reusing call (the build's own scratch: nothing it returns refers to them)."""
    out = kernels.margins(
        x,
        du_full,
        maps.Mx,
        maps.Md,
        maps.EG,
        maps.GSG,
        maps.gap_motion,
        maps.gain_norm,
        maps.W,
        maps.G,
        maps.d,
        maps.S,
        maps.q,
        out=maps.buffers if reuse else None,
    )
    if reuse:
        maps.buffers = out
    pos, full, zero, mz, md, gs, gd, widest, neg_reach, row_slack, reach = out
    return AgentMajorMargins(
        pos, full, zero, mz, md, gs, gd, maps.gap_all, widest, neg_reach, row_slack, reach if maps.reach_here else None
    )


class NumbaBackend(NumpyBackend):
    """``NumpyBackend``'s sections on the compiled kernels (see the module notes)."""

    name = "numba"
    compiled = True

    def __init__(self, model: FilterModel, plan: BackupPlan):
        super().__init__(model, plan)
        kernels.warm_up()  # compile / load the kernels here, not inside the first filtered step
        self.box = kernels.LinearBox.of(model)  # None: the command box and finish in numpy
        self.gain = np.ascontiguousarray(np.stack(plan.deviation_gain_axis))  # (d, S, m)
        self.plan_maps = PlanMaps(plan)

    # ------------------------------------------------------------------ the step around the rows
    def command_box(self, x, u_des, u_prev, icbf: bool, alpha: float):
        if self.box is None:
            return super().command_box(x, u_des, u_prev, icbf, alpha)
        return kernels.filter_setup(self.box, x, u_des, u_prev, icbf, alpha)

    def position_tree(self, x, tree, momentum: bool):
        """The tree as given: the kernels find the pairs on a grid, and the momentum builds a tree
        only when an agent is stuck."""
        return tree

    def trust_box(self, L, U, scale, delta_des):
        if self.box is None:
            return super().trust_box(L, U, scale, delta_des)
        return kernels.trust_box(L, U, scale, delta_des)

    def violated(self, rows: ConstraintRows, delta, tolerance: float) -> np.ndarray:
        """One pass over the rows, no temporaries (the same products and sums as the einsum)."""
        return kernels.rows_violated(rows, delta, tolerance)

    def aggregated_sqp(self, rows, agents, n_total, delta_des, L, U, delta, beta, iterations):
        normal, bound, starts = kernels.agent_major_rows(rows, agents, n_total)
        return kernels.sqp_aggregated(normal, bound, starts, delta_des, L, U, delta, beta, iterations)

    def finish(self, delta, brake, rows: ConstraintRows, tolerance, L, U, lo, hi, u_b_safe, u_des):
        if self.box is None:
            return super().finish(delta, brake, rows, tolerance, L, U, lo, hi, u_b_safe, u_des)
        return kernels.filter_finish(delta, brake, rows, tolerance, L, U, lo, hi, self.model.u_limit, u_b_safe, u_des)

    # ------------------------------------------------------------------ the rows
    def margins(self, x, du_full) -> AgentMajorMargins:
        return agent_major_margins(self.plan_maps, x, du_full, reuse=True)

    def pair_rows(self, builder, x, pos, du_full, reach, mg: AgentMajorMargins, tree, out: Constraints) -> list:
        if len(x) < 2:
            return []
        r, mc, tol = builder.agent_radius, builder.step_motion, builder.tolerance
        predict = bool(builder.collision_prediction)
        # the pairs within the query radius, sorted (as the numpy path sorts the tree's): one grid
        # pass in a kernel, the tree only for non-finite positions
        radius = builder.pair_query_radius(reach, mg.widest)
        reach_w = reach + mg.widest
        # with prediction the grid search also applies the pair kernel's first (cheap) pruning
        # test, which most pairs fail: the kernel then reads far fewer agents' plan rows
        ij = kernels.grid_pairs(pos, radius, reach_w if predict else None, 2 * r + 2 * mc)
        if ij is None:
            ij = sorted_pairs(cKDTree(pos) if tree is None else tree, radius)
        i, j = ij
        if not len(i):
            return []
        return kernels.pair_rows(
            i,
            j,
            np.ascontiguousarray(pos, dtype=float),
            np.ascontiguousarray(x, dtype=float),
            du_full,
            reach_w,
            mg.widest,
            self.model,
            predict,
            r,
            mc,
            tol,
            mg.pos,
            mg.zero,
            mg.full,
            mg.neg_reach,
            mg.row_slack,
            self.gain,
            out.brake,
            out.unsafe_now,
            out.min_barrier,
        )

    def wall_rows(self, builder, pos, reach, mg: AgentMajorMargins, out: Constraints) -> list:
        r, mc, tol = builder.agent_radius, builder.step_motion, builder.tolerance
        cells = builder.world.cell_of(pos[:, :2])
        thr = (reach + (r + mc + mg.widest)) * (1.0 + 1e-9) + 1e-12
        near_lim = np.stack([reach, r + mc + mg.widest], axis=1)
        px, py = np.ascontiguousarray(pos[:, 0]), np.ascontiguousarray(pos[:, 1])
        return [
            kernels.wall_rows(
                px,
                py,
                np.ascontiguousarray(cells, dtype=np.int64),
                builder.walls,
                thr,
                near_lim,
                bool(builder.collision_prediction),
                r,
                mc,
                tol,
                mg.pos,
                mg.zero,
                mg.full,
                mg.neg_reach,
                mg.row_slack,
                self.gain,
                out.brake,
                out.unsafe_now,
                out.min_barrier,
            )
        ]

    def altitude_rows(self, builder, pos, reach, mg: AgentMajorMargins, out: Constraints) -> list:
        r, mc, tol, H = builder.agent_radius, builder.step_motion, builder.tolerance, builder.height
        z = pos[:, 2]
        out.unsafe_now |= (z < r) | (z > H - r)
        parts = []
        for sign, gap in ((1.0, z), (-1.0, H - z)):  # floor, ceiling
            ai = (
                np.flatnonzero(gap - reach <= r + mc + mg.widest) if builder.collision_prediction else np.arange(len(z))
            )
            if len(ai):
                parts.append(
                    kernels.plane_rows(
                        ai.astype(np.int64),
                        mg.pos,
                        2,
                        H,
                        sign,
                        mg.zero,
                        mg.full,
                        mg.neg_reach,
                        mg.row_slack,
                        self.gain,
                        r + mc,
                        r + mc + tol,
                        out.brake,
                        out.min_barrier,
                    )
                )
        return parts

    def trust_region(self, parts: list, mg: AgentMajorMargins, N: int):
        parts = [p for p in parts if len(p[0])]
        if not parts:
            return ConstraintRows.empty(self.model.input_dim), np.zeros(N, dtype=np.int64)
        agent = np.concatenate([p[0] for p in parts])
        sample = np.concatenate([p[1] for p in parts])
        normal = np.concatenate([p[2] for p in parts])
        half = np.concatenate([p[3] for p in parts])
        bound, scale_idx = kernels.trust_region(
            agent, sample, half, mg.full, mg.mz, mg.md, mg.gs, mg.gd, mg.gap_all, TRUST_SCALES
        )
        return ConstraintRows(agent, normal, bound), scale_idx
