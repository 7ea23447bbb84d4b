"""Constraint rows ``a . delta >= b`` for agent pairs and agent-wall pairs, and the trust region.

At each sample the plan's distance to the other agent (or wall) must exceed the clearance
(2r or r, plus the step motion and the sample margins).  Distance is convex, so its linearisation
at the backup point is a global lower bound: each (pair, sample) gives one row, linear in the
first-step deviation delta.  A pair agent takes half of the requirement (both agents are filtered),
a wall agent all of it.  b <= 0 always (delta = 0, the backup, satisfies every row).

Work is pruned in sound steps: pairs whose relative displacement bound keeps them apart
(collision prediction), walls the agent cannot reach, and rows that no command in the trust box
can violate (b <= -|a| . du).  Every pruning test is preceded by a cheaper necessary condition (a
superset, with a rounding allowance).

``ConstraintBuilder.build`` runs the sections in that order (margins, pairs, walls, floor and
ceiling, trust region); the filter's backend computes each (``NumpyBackend`` on whole arrays,
``NumbaBackend`` on the compiled kernels: the same rows in the same order, to rounding).
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np
from scipy.spatial import cKDTree

from .plan import TRUST_SCALES, BackupPlan
from .protocols import FilterModel, FilterWorld

__all__ = ["ConstraintRows", "Constraints", "ConstraintBuilder", "WallTables"]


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


class ConstraintBuilder:
    """Builds the rows, the brake set and the trust region of one step (see the module notes): the
    sections in order, each computed by the ``backend`` (``NumpyBackend`` or ``NumbaBackend``)."""

    def __init__(
        self,
        model: FilterModel,
        plan: BackupPlan,
        backend,
        agent_radius: float,
        sensing_radius: float,
        collision_prediction: bool = True,
        tolerance: float = 0.0,
    ):
        self.model, self.plan = model, plan
        self.backend = backend
        self.agent_radius = float(agent_radius)
        # the solvers accept a row violated by up to ``tolerance``: every row's requirement is raised
        # by it, so an accepted point still meets the unraised one (docs/safety.md)
        self.tolerance = float(tolerance)
        self.sensing_radius = float(sensing_radius)
        self.collision_prediction = collision_prediction
        self.step_motion = model.max_step_motion()  # continuous motion within one step
        self.walls: WallTables | None = None
        self.height: float | None = None  # the ceiling (floor z = 0); None: no altitude rows
        self.world: FilterWorld | None = None

    def set_world(self, world: FilterWorld) -> None:
        if world is not self.world:
            self.world = world
            self.walls = WallTables.of(world) if len(world.walls) else None
        height = getattr(world, "height", None)
        if self.model.pos_dim >= 3:
            if height is None or not np.isfinite(height) or height < 2 * self.agent_radius:
                raise ValueError(
                    f"a world for 3-D agents must give its arena height (world.height, the "
                    f"ceiling over the floor z = 0) >= 2r = {2 * self.agent_radius}, got {height!r}"
                )
            self.height = float(height)

    def build(self, x: np.ndarray, L: np.ndarray, U: np.ndarray, tree: cKDTree | None = None) -> Constraints:
        """Rows for states x (N, n) and deviation box [L, U] (N, m); ``tree``: a cKDTree of the
        positions (built where the backend needs one and none is given)."""
        model, backend = self.model, self.backend
        N = len(x)
        times = [time.perf_counter()]
        du_full = np.maximum(np.abs(L), np.abs(U))
        mg = backend.margins(x, du_full)
        times.append(time.perf_counter())
        reach = mg.reach if mg.reach is not None else model.displacement_bound(x, du_full)
        pos = x[:, model.pos_idx]
        out = Constraints(None, None, np.zeros(N, dtype=bool), np.zeros(N, dtype=bool), np.full(N, np.inf))
        parts = backend.pair_rows(self, x, pos, du_full, reach, mg, tree, out) if N >= 2 else []
        times.append(time.perf_counter())
        if self.walls is not None:
            parts += backend.wall_rows(self, pos, reach, mg, out)
        if self.height is not None:
            parts += backend.altitude_rows(self, pos, reach, mg, out)
        times.append(time.perf_counter())
        out.rows, scale_idx = backend.trust_region(parts, mg, N)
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
