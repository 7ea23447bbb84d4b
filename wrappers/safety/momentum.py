"""Deadlock momentum (paper eq. deadlock_resolve): a stuck agent accumulates
``w_t = gamma w_{t-1} + eta grad``, its proposal becomes ``u - K_v w``, and the filter's projection
is then the minimum-norm correction Delta* that restores the constraints."""

from __future__ import annotations

import numpy as np
from scipy.spatial import cKDTree

from . import kernels
from .protocols import FilterModel, FilterWorld

__all__ = ["DeadlockMomentum"]

NEVER = 2**40  # steps since the last modification of an agent never modified
AGENT_BLOCK_RANGE = 0.6  # metres: 2.5x the closest certified pair distance (2r + 2 m_c = 0.236 m)


class DeadlockMomentum:
    """Per-agent momentum state and its update.

    An agent is stuck when it is away from its goal, slower than ``eps`` and its command was
    modified (this step, or within the last ``memory`` steps), for ``window`` consecutive steps.
    grad_x c is taken as minus the unit direction that lets it progress: the component of its goal
    direction tangent to the blocking constraint, or, when the blockage is head-on (tangent ~ 0),
    the blocking normal turned by +90 degrees about z (everyone turns the same way, which breaks
    symmetric deadlocks).
    """

    def __init__(
        self,
        model: FilterModel,
        gamma: float,
        eta: float,
        eps: float,
        window: int,
        reach_tolerance: float,
        kind: str = "geometric",
        parked_turn: bool = True,
        memory: int = 0,
    ):
        if kind not in ("geometric", "paper"):
            raise ValueError(f"momentum must be 'geometric' or 'paper', got {kind!r}")
        self.model = model
        self.kind = kind
        # "paper": a callable () -> (N, d) array, grad of c(x; theta) w.r.t. each agent's position at
        # the current state (the policy computes it; the filter never imports torch)
        self.gradient = None
        # route hook: a callable () -> (N, 2) array, each agent's next waypoint on its maze route
        # (the wrapper sets it from the world).  The progress direction then follows the corridor
        # instead of the straight line to the goal, which in a maze points into a wall.
        self.route = None
        self.gamma, self.eta, self.eps, self.window = gamma, eta, eps, window
        self.reach_tolerance = reach_tolerance
        self.parked_turn = bool(parked_turn)
        self.memory = int(memory)
        self.reset(0)

    def reset(self, n_agents: int) -> None:
        self.w = np.zeros((n_agents, self.model.pos_dim))
        self.stuck_steps = np.zeros(n_agents, dtype=np.int64)
        # steps since the agent's command was last modified (large: never)
        self.since_modified = np.full(n_agents, NEVER, dtype=np.int64)

    def offset(self, x: np.ndarray):
        """Input offset from the momentum state: the agent is steered along -w (K_v (-w))."""
        if not np.any(self.w):
            return 0.0
        v_ref = -self.w
        return self.model.velocity_command(v_ref, x) - self.model.velocity_command(np.zeros_like(v_ref), x)

    def update(
        self, x: np.ndarray, modified: np.ndarray, goals: np.ndarray | None, world: FilterWorld, tree: cKDTree | None
    ) -> np.ndarray:
        """Advance w for states x (N, n); ``tree``: a cKDTree of the positions (built if None).
        Returns the agents whose momentum is active (N,) bool."""
        model = self.model
        N = len(x)
        d = model.pos_dim
        speed = np.linalg.norm(model.velocity(x), axis=1)
        pos = model.position(x)
        if goals is not None:
            far = np.linalg.norm(pos - goals, axis=1) > self.reach_tolerance
        else:
            far = np.ones(N, dtype=bool)
        self.since_modified = np.where(modified, 0, np.minimum(self.since_modified + 1, NEVER))
        stuck_now = (speed < self.eps) & far & (self.since_modified <= self.memory)
        self.stuck_steps = np.where(stuck_now, self.stuck_steps + 1, 0)
        active = self.stuck_steps >= self.window
        self.w *= self.gamma
        if active.any() and self.kind == "paper":
            if self.gradient is None:
                raise ValueError(
                    "momentum='paper' needs grad_x c from the policy: "
                    "ICBFSafetyWrapper.set_momentum_gradient(fn) (rollout sets it from a policy "
                    "with momentum_gradient())"
                )
            g = np.asarray(self.gradient(), dtype=float)
            if g.shape != (N, d) or not np.all(np.isfinite(g)):
                raise ValueError(
                    f"the momentum gradient hook must return a finite ({N}, {d}) array, got shape {g.shape}"
                )
            self.w[active] += self.eta * g[active]  # paper eq. deadlock_resolve, as written
        elif active.any() and goals is not None:
            target = goals
            if self.route is not None:
                wp = np.asarray(self.route(), dtype=float)
                if wp.shape != (N, 2) or not np.all(np.isfinite(wp)):
                    raise ValueError(
                        f"the momentum route hook must return a finite ({N}, 2) array, got shape {wp.shape}"
                    )
                target = np.array(goals, dtype=float, copy=True)
                target[:, :2] = wp
            goal_dir = target - pos
            if d == 3:
                goal_dir[:, 2] = 0.0
            gn = np.linalg.norm(goal_dir, axis=1, keepdims=True)
            goal_dir = goal_dir / np.maximum(gn, 1e-12)
            nrm, by_agent, blocker = _blocking_normal(pos, active, world, tree)
            tang = goal_dir - np.einsum("ij,ij->i", goal_dir, nrm)[:, None] * nrm
            turn = np.zeros_like(nrm)
            turn[:, 0], turn[:, 1] = -nrm[:, 1], nrm[:, 0]
            # right-hand rule blended with the tangential progress direction: symmetric jams
            # (head-on pairs, antipodal swaps) turn into a roundabout instead of a standoff.  Only
            # against an agent: turning about a wall's normal pushes along the wall, backwards for
            # a wall on the right, and a wall alone never blocks progress along the route.
            turns = by_agent.copy()
            if not self.parked_turn:
                # a blocker parked at its goal will not move: turning about it (into the wall
                # beside it, in a corridor) only pins the agent; slide past it instead
                b = np.maximum(blocker, 0)
                turns &= np.linalg.norm(pos[b] - goals[b], axis=1) > self.reach_tolerance
            direction = tang + turn * turns[:, None]
            direction /= np.maximum(np.linalg.norm(direction, axis=1, keepdims=True), 1e-12)
            self.w[active] += self.eta * -direction[active]
        # keep the momentum within the speed envelope
        wn = np.linalg.norm(self.w, axis=1, keepdims=True)
        self.w *= np.minimum(1.0, model.v_max / np.maximum(wn, 1e-12))
        return active


def _nearest_two(pos: np.ndarray, idx: np.ndarray):
    """``cKDTree(pos).query(pos[idx], k=min(2, N))`` (each agent itself, then its nearest other
    agent) without building the tree: from the compiled grid search (``kernels.nearest_other``, the
    tree's answer bit for bit); the tree where the search can't answer (no numba, kernels off,
    non-finite positions, ties, coincident agents)."""
    if len(pos) >= 2 and kernels.resolve("auto"):
        near = kernels.nearest_other(pos, idx)
        if near is not None and near[2].all():
            return np.stack([np.zeros(len(idx)), near[0]], 1), np.stack([idx, near[1]], 1)
    return cKDTree(pos).query(pos[idx], k=min(2, len(pos)))


def _blocking_normal(pos: np.ndarray, active: np.ndarray, world: FilterWorld, tree: cKDTree | None):
    """Unit xy direction from the nearest neighbouring agent or wall towards each active agent,
    whether that blocker is an agent (N,) bool, and its index (N,) (-1: a wall or none)."""
    N, d = pos.shape
    nrm = np.zeros((N, d))
    by_agent = np.zeros(N, dtype=bool)
    blocker = np.full(N, -1, dtype=np.int64)
    idx = np.nonzero(active)[0]
    if len(idx) == 0:
        return nrm, by_agent, blocker
    if tree is None:
        dd, jj = _nearest_two(pos, idx)
    else:
        dd, jj = tree.query(pos[idx], k=min(2, N))
    dd = np.atleast_2d(dd)
    jj = np.atleast_2d(jj)
    away = np.zeros((len(idx), d))
    if N > 1:
        away = pos[idx] - pos[jj[:, 1]]
        dist_a = dd[:, 1]
    else:
        dist_a = np.full(len(idx), np.inf)
    wd, wp, _ = world.nearest_walls(pos[idx, :2], 1)
    # an agent within AGENT_BLOCK_RANGE is the blocker even when a wall is closer: agents block a
    # corridor, walls alone do not (the route runs along them)
    wall_closer = (wd[:, 0] < dist_a) & (dist_a > AGENT_BLOCK_RANGE)
    away_w = np.zeros_like(away)
    away_w[:, :2] = pos[idx, :2] - wp[:, 0]
    away = np.where(wall_closer[:, None], away_w, away)
    if d == 3:
        away[:, 2] = 0.0
    nrm[idx] = away / np.maximum(np.linalg.norm(away, axis=1, keepdims=True), 1e-12)
    by_agent[idx] = ~wall_closer
    if N > 1:
        blocker[idx] = np.where(wall_closer, -1, jj[:, 1])
    return nrm, by_agent, blocker
