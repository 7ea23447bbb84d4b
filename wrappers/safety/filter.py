"""``SafetyFilter``: (state, proposed actions) -> (safe actions, report), for a whole swarm at once.

One call (the argument is in ``docs/safety.md``):

1. Plan = "apply u now, then the backup law" (``plan.py``).  The state envelope and the input limits
   are a box on u (``envelope_input_box``) that contains the backup input, so input limits hold
   for every command this filter returns.
2. Rows for the pairs and walls that can interact before the plan ends (``rows.py``); a pair or
   wall whose backup-backup plan is not certified makes its agents brake (both agents of a pair
   compute the same predicate from the same sensed states).  That keeps the invariant "everyone
   braking from now on is collision-free".
3. The agents whose clipped proposal violates a row are solved: ``mpc-icbf`` in closed form on the
   aggregated constraint, ``nn+mpc`` by one exact QP each (``solvers.py``).
4. Deadlock momentum shifts the proposal of stuck agents before step 3 (``momentum.py``).

Each section runs on the filter's backend (``backends.py``), chosen once from ``FilterConfig.kernels``:
``NumbaBackend`` (compiled kernels) or ``NumpyBackend`` (whole-array numpy), the same answers to rounding.
"""

from __future__ import annotations

import time
import warnings

import numpy as np
from scipy.spatial import cKDTree

from .backends import FilterBackend, make_backend
from .config import REPORT_KEYS, FilterConfig
from .momentum import DeadlockMomentum
from .plan import BackupPlan, backup_horizon
from .protocols import FilterModel, FilterWorld
from .rows import ConstraintBuilder, Constraints
from .solvers import solve_aggregated, solve_exact

__all__ = ["SafetyFilter"]

# an applied command within this fraction of the limits of the backup input counts as the backup
# (report key "backup"): a solve that lands on delta = 0 does so only to rounding (~1e-16)
BACKUP_MATCH = 1e-9


class SafetyFilter:
    """Batched safety filter for a swarm of identical linear agents among box walls.

    ``filter(state, u_des, goals=None)`` returns ``(u_safe, report)``; ``report`` holds per-agent
    arrays (see ``REPORT_KEYS``).  The filter keeps a little state between steps (previous
    command for the ICBF input mode, deadlock momentum): call ``reset(world, n_agents)`` at every
    episode start (the model-dependent precomputation is kept; only the world's tables change).
    """

    def __init__(
        self,
        model: FilterModel,
        world: FilterWorld | None,
        agent_radius: float,
        sensing_radius: float,
        config: FilterConfig | None = None,
        reach_tolerance: float | None = None,
    ):
        self.model = model
        self.agent_radius = float(agent_radius)
        self.sensing_radius = float(sensing_radius)
        if not (np.isfinite(self.agent_radius) and self.agent_radius > 0):
            raise ValueError(f"agent_radius must be a positive finite number, got {agent_radius!r}")
        if not self.sensing_radius > 0:  # (False for nan)
            raise ValueError(f"sensing_radius must be a positive number, got {sensing_radius!r}")
        if reach_tolerance is not None and not (np.isfinite(reach_tolerance) and reach_tolerance >= 0):
            raise ValueError(f"reach_tolerance must be a finite number >= 0, got {reach_tolerance!r}")
        self.config = cfg = config or FilterConfig()
        self.reach_tolerance = 2 * self.agent_radius if reach_tolerance is None else reach_tolerance
        horizon = cfg.horizon if cfg.horizon is not None else backup_horizon(model, cfg.tail_tolerance)
        self.plan = BackupPlan(model, horizon)
        need = model.required_sensing_radius(self.agent_radius)
        if not self.sensing_radius >= need:
            msg = (
                f"sensing_radius {self.sensing_radius:.3f} m is below the {need:.3f} m the safety argument "
                f"needs for this model and agent radius (docs/safety.md)"
            )
            if not cfg.allow_short_sensing:
                raise ValueError(msg + "; raise it or pass FilterConfig(allow_short_sensing=True)")
            warnings.warn(msg + ": the no-collision guarantee does NOT hold", stacklevel=2)
        self.short_sensing = self.sensing_radius < need
        self.required_sensing_radius = float(need)
        self.backend: FilterBackend = make_backend(cfg.kernels, model, self.plan)
        self.rows = ConstraintBuilder(
            model,
            self.plan,
            self.backend,
            self.agent_radius,
            self.sensing_radius,
            cfg.collision_prediction,
            cfg.feasibility_tolerance,
        )
        self.momentum = DeadlockMomentum(
            model,
            cfg.momentum_gamma,
            cfg.momentum_eta,
            cfg.momentum_eps,
            cfg.momentum_window,
            self.reach_tolerance,
            kind=cfg.momentum,
            parked_turn=cfg.momentum_parked_turn,
            memory=cfg.momentum_memory,
        )
        self.world = None
        self.reset(world, 0)

    @property
    def use_kernels(self) -> bool:
        """True when the backend is the compiled kernels (``FilterConfig.kernels`` resolved)."""
        return self.backend.compiled

    @property
    def horizon(self) -> int:
        return self.plan.horizon

    @property
    def samples(self) -> np.ndarray:
        return self.plan.samples

    def reset(self, world: FilterWorld | None, n_agents: int) -> None:
        """Start an episode in ``world`` (None: keep the current one) with ``n_agents`` agents."""
        if world is not None:
            reach = self.model.wall_reach(self.agent_radius)
            if world.query_radius < reach:
                raise ValueError(f"world wall index radius {world.query_radius} < {reach:.3f} m needed")
            self.world = world
            self.rows.set_world(world)
        self._u_prev = np.zeros((n_agents, self.model.input_dim))
        self.momentum.reset(n_agents)
        self.counters = {"steps": 0, "exact_qp": 0, "backup": 0, "momentum": 0, "assumption_violated": 0}
        self.last_timing = {}

    def agent_state(self) -> dict:
        """Copies of the per-agent state carried between steps (for snapshots and benchmarks)."""
        return {
            "u_prev": self._u_prev.copy(),
            "momentum": self.momentum.w.copy(),
            "stuck_steps": self.momentum.stuck_steps.copy(),
            "since_modified": self.momentum.since_modified.copy(),
        }

    def set_agent_state(self, state: dict) -> None:
        self._u_prev = state["u_prev"].copy()
        self.momentum.w = state["momentum"].copy()
        self.momentum.stuck_steps = state["stuck_steps"].copy()
        if "since_modified" in state:
            self.momentum.since_modified = state["since_modified"].copy()

    # ------------------------------------------------------------------ main entry
    def filter(
        self, state: np.ndarray, u_des: np.ndarray, goals: np.ndarray | None = None, tree: cKDTree | None = None
    ):
        """Safe commands for every agent.  state (N, n), u_des (N, m) finite; goals (N, d) optional
        (used by deadlock momentum to tell stuck agents from agents resting at their goal);
        ``tree``: a cKDTree of the current positions when the caller has one (else built here)."""
        t0 = time.perf_counter()
        model, cfg = self.model, self.config
        if self.world is None:
            raise RuntimeError("call reset(world, n_agents) before filter()")
        x = np.asarray(state, dtype=float)
        u_des = np.asarray(u_des, dtype=float)
        N, m = u_des.shape
        if x.shape != (N, model.state_dim):
            raise ValueError(f"state must have shape ({N}, {model.state_dim}), got {x.shape}")
        if not np.all(np.isfinite(u_des)):
            i = int(np.argmin(np.isfinite(u_des).all(axis=1)))
            raise ValueError(f"proposed action of agent_{i} is not finite: {u_des[i]}")
        if self._u_prev.shape[0] != N:
            self.reset(None, N)
        rep = {k: np.zeros(N, dtype=bool) for k in REPORT_KEYS}
        rep["min_barrier"] = np.full(N, np.inf)
        rep["correction"] = np.zeros(N)
        rep["n_constraints"] = np.zeros(N, dtype=np.int64)
        if cfg.mode == "off":
            self.counters["steps"] += 1
            return u_des.copy(), rep

        backend = self.backend
        lo, hi, bad_env, u_b_safe, L, U, delta_des = backend.command_box(
            x, u_des, self._u_prev, cfg.input_mode == "icbf", cfg.icbf_alpha
        )
        if cfg.deadlock_momentum:
            delta_des = delta_des + self.momentum.offset(x)

        t1 = time.perf_counter()
        tree = backend.position_tree(x, tree, cfg.deadlock_momentum)
        con = self.constraints(x, L, U, tree)
        # trust region: the margins were sized for |delta| <= scale * du_full
        L, U, delta = backend.trust_box(L, U, con.scale, delta_des)
        t2 = time.perf_counter()
        brake = con.brake | bad_env
        rep["assumption_violated"] = bad_env | con.unsafe_now
        if self.short_sensing:  # allow_short_sensing=True: no claim for agents an unsensed agent could reach
            rep["assumption_violated"] |= self._unsensed_within_reach(x)
        rep["min_barrier"] = con.min_barrier

        rows = con.rows
        counts = np.bincount(rows.agent, minlength=N)
        rep["n_constraints"] = counts
        trig = np.zeros(N, dtype=bool)
        exact = np.zeros(N, dtype=bool)
        if len(rows.agent):
            trig = self._violated(rows, delta) & ~brake
            if trig.any():
                if cfg.mode == "mpc-icbf":
                    delta, exact = solve_aggregated(
                        delta,
                        delta_des,
                        L,
                        U,
                        rows,
                        trig,
                        beta=cfg.beta,
                        iterations=cfg.sqp_iterations,
                        tolerance=cfg.feasibility_tolerance,
                        fallback_solver=cfg.fallback_qp_solver,
                        sqp=backend.aggregated_sqp,
                    )
                else:
                    delta, exact = solve_exact(
                        delta, delta_des, L, U, rows, trig, cfg.qp_solver, cfg.feasibility_tolerance
                    )
        # final exact check of every row (belt and braces): any failure, or a non-finite answer
        # (the rows' comparisons are False for nan), -> backup.  Then clip last: the box [lo, hi]
        # lies within the limits, and rounding in u_b + delta must not step out of it (the limits
        # are promised bit-exactly; the rows absorb one ulp: their requirements carry the
        # feasibility tolerance)
        u, delta, brake, corr, modified = backend.finish(
            delta, brake, rows, cfg.feasibility_tolerance, L, U, lo, hi, u_b_safe, u_des
        )
        t3 = time.perf_counter()

        self._u_prev = u.copy()
        rep["correction"] = corr
        rep["modified"] = modified
        rep["triggered"] = trig
        rep["exact_qp"] = exact
        # every agent that was made to apply its backup law (delta = 0): braked, at trust scale 0
        # (its box is [0, 0] about the backup input, so it applies exactly the backup),
        # or whose answer is the backup input (within BACKUP_MATCH of the limits: a solve that landed
        # on delta = 0, to rounding) while its proposal was not: every application of the backup law
        landed = modified & (np.abs(u - u_b_safe) <= BACKUP_MATCH * model.u_limit).all(axis=1)
        rep["backup"] = brake | (con.scale == 0) | landed
        if cfg.deadlock_momentum:
            rep["momentum_active"] = self.momentum.update(x, rep["modified"], goals, self.world, tree)
        c = self.counters
        c["steps"] += 1
        c["exact_qp"] += int(exact.sum())
        c["backup"] += int(rep["backup"].sum())
        c["momentum"] += int(rep["momentum_active"].sum())
        c["assumption_violated"] += int(rep["assumption_violated"].sum())
        self.last_timing = {
            "setup": t1 - t0,
            "constraints": t2 - t1,
            "solve": t3 - t2,
            "total": time.perf_counter() - t0,
            **con.section_times,
        }
        return u, rep

    def _unsensed_within_reach(self, x) -> np.ndarray:
        """Agents with another agent beyond the sensing radius but within the radius the claim needs
        (only with allow_short_sensing=True): their pair is not constrained, and could collide."""
        out = np.zeros(len(x), dtype=bool)
        if len(x) < 2:
            return out
        pos = x[:, self.model.pos_idx]
        pairs = cKDTree(pos).query_pairs(self.required_sensing_radius, output_type="ndarray")
        if len(pairs):
            d = np.linalg.norm(pos[pairs[:, 0]] - pos[pairs[:, 1]], axis=1)
            far = pairs[d > self.sensing_radius]
            out[far[:, 0]] = True
            out[far[:, 1]] = True
        return out

    def _violated(self, rows, delta):
        """Agents with a row violated by more than the tolerance (the trigger test)."""
        return self.backend.violated(rows, delta, self.config.feasibility_tolerance)

    def constraints(self, x: np.ndarray, L: np.ndarray, U: np.ndarray, tree: cKDTree | None = None) -> Constraints:
        """The rows, trust scale, brake set, unsafe agents and barrier values for states x and the
        deviation box [L, U] (before the trust region), as ``filter`` computes them."""
        return self.rows.build(x, L, U, tree)
