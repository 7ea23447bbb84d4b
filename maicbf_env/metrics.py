"""Episode metrics for multi-agent quadrotor swarms (MA-ICBF evaluation).

These definitions are the project's single source of truth: the online
accumulator :class:`EpisodeMetrics`, fed once per environment step by the swarm
with the flags of :func:`collisions` and :func:`input_violations` (a recorded
trajectory is summarised by feeding it the same way).

Definitions
-----------
Collision
    Agent ``i`` is in collision at a step if its distance to another agent's
    centre is ``< 2r`` (agent-agent) or its distance to a wall box is ``< r``
    (agent-wall), where ``r`` is the agent radius. Wall boxes are axis-aligned
    ``[xmin, ymin, xmax, ymax]`` in the xy plane and full height, so the wall
    distance uses the x and y coordinates only (0 inside a box).
    **Collision avoidance %** = 100 * fraction of agents that NEVER collided
    (with an agent or a wall) during the episode.
Input-constraint violations
    Number of agents whose applied command left the input limits at least once:
    componentwise ``|u_k| > limit_k * (1 + tol)`` with a relative tolerance
    ``tol = 1e-9`` (``MetricConfig.input_tolerance``). A non-finite command
    component (nan/inf) also counts as a violation.
Stopped
    An agent is stopped at a step when its speed is below ``stop_speed``
    (default 0.01 m/s, the paper's deadlock threshold 0.01).
Deadlocked
    An agent that is not at its goal and has been stopped for at least
    ``deadlock_window`` consecutive steps (default 40 steps = 2 s at
    dt = 0.05). The MA-ICBF authors' code used 6 steps at dt = 0.05 (0.3 s),
    which we find too short for input-limited quadrotors that take seconds to
    brake: a quadrotor slowing down before an obstacle would be miscounted.
    The window is counted in steps, so pick it for your ``dt``.
    **Deadlocks** (the headline number) = number of agents deadlocked at the
    END of the episode; ``ever_deadlocked`` = number of agents that were
    deadlocked at any step.
Reached
    Agent's distance to its goal ``<= reach_tolerance`` (default ``2r``,
    GCBF's convention; the caller passes the value).
    **Reach rate** = fraction of agents reached at the END of the episode;
    **success rate** = fraction reached at the end AND never collided.
Min distance
    The smallest agent-agent centre distance seen during the episode (over all
    agents and steps), and the smallest agent-wall distance (``inf`` if never
    reported).
Computation time
    Controller (policy + safety filter) wall time per step and per agent per
    step, when the caller reports it (median over steps; ``nan`` if none).
MPC-ICBF triggers
    Number of agent-steps on which the safety filter's MPC-ICBF was triggered,
    when the caller reports it (0 if none).

Everything is batched over agents with numpy arrays.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

__all__ = ["collisions", "MetricConfig", "EpisodeMetrics", "SceneMetrics", "summarize", "input_violations"]


@dataclass(frozen=True)
class MetricConfig:
    """Thresholds of the metric definitions (see the module docstring)."""

    stop_speed: float = 0.01
    deadlock_window: int = 40
    input_tolerance: float = 1e-9

    def __post_init__(self) -> None:
        if not (math.isfinite(self.stop_speed) and self.stop_speed >= 0):
            raise ValueError(f"stop_speed must be finite and >= 0, got {self.stop_speed!r}")
        if (
            isinstance(self.deadlock_window, bool)
            or int(self.deadlock_window) != self.deadlock_window
            or self.deadlock_window < 1
        ):
            raise ValueError(f"deadlock_window must be an integer >= 1, got {self.deadlock_window!r}")
        if not (math.isfinite(self.input_tolerance) and self.input_tolerance >= 0):
            raise ValueError(f"input_tolerance must be finite and >= 0, got {self.input_tolerance!r}")


def _per_agent(name: str, value, n: int, dtype) -> np.ndarray:
    arr = np.asarray(value)
    if arr.shape != (n,):
        raise ValueError(f"{name} must have shape ({n},), got {arr.shape}")
    return arr.astype(dtype, copy=False)


def _min_of(name: str, value, n: int) -> float | None:
    """Smallest non-nan entry of a scalar or (N,) distance report (None if nothing)."""
    if value is None:
        return None
    arr = np.asarray(value, dtype=float)
    if arr.ndim != 0 and arr.shape != (n,):
        raise ValueError(f"{name} must be a scalar or have shape ({n},), got {arr.shape}")
    arr = np.atleast_1d(arr)
    arr = arr[~np.isnan(arr)]
    if arr.size == 0:
        return None
    return float(arr.min())


class EpisodeMetrics:
    """Online accumulator fed once per environment step.

    Call :meth:`update` after every environment step with the per-agent flags
    of the new state, optionally :meth:`record_controller_time` and
    :meth:`record_filter_report`, and :meth:`summary` at the end.
    """

    def __init__(self, n_agents: int, config: MetricConfig = MetricConfig()):
        if isinstance(n_agents, bool) or int(n_agents) != n_agents or n_agents < 1:
            raise ValueError(f"n_agents must be an integer >= 1, got {n_agents!r}")
        if not isinstance(config, MetricConfig):
            raise TypeError(f"config must be a MetricConfig, got {type(config).__name__}")
        self.n_agents = int(n_agents)
        self.config = config
        self.reset()

    def reset(self) -> None:
        n = self.n_agents
        self._steps = 0
        self._ever_collided_agent = np.zeros(n, dtype=bool)
        self._ever_collided_wall = np.zeros(n, dtype=bool)
        self._ever_input_violation = np.zeros(n, dtype=bool)
        self._stopped_steps = np.zeros(n, dtype=np.int64)
        self._deadlocked = np.zeros(n, dtype=bool)
        self._ever_deadlocked = np.zeros(n, dtype=bool)
        self._reached = np.zeros(n, dtype=bool)
        self._min_agent_distance = math.inf
        self._min_wall_distance = math.inf
        self._controller_times: list[float] = []
        self._mpc_icbf_triggers = 0

    def update(
        self,
        *,
        collided_agent: np.ndarray,
        collided_wall: np.ndarray,
        input_violation: np.ndarray,
        reached: np.ndarray,
        speed: np.ndarray,
        min_agent_distance: np.ndarray | float | None = None,
        min_wall_distance: np.ndarray | float | None = None,
    ) -> np.ndarray:
        """Accumulate one step; returns the bool (N,) array ``deadlocked`` for this step.

        All per-agent arrays have shape (N,) (bool or float; nonzero means True
        for the flags). ``min_agent_distance`` / ``min_wall_distance`` are the
        per-agent (N,) or overall scalar smallest distances at this step.
        """
        n = self.n_agents
        collided_agent = _per_agent("collided_agent", collided_agent, n, bool)
        collided_wall = _per_agent("collided_wall", collided_wall, n, bool)
        input_violation = _per_agent("input_violation", input_violation, n, bool)
        reached = _per_agent("reached", reached, n, bool)
        speed = _per_agent("speed", speed, n, float)
        dmin_agent = _min_of("min_agent_distance", min_agent_distance, n)
        dmin_wall = _min_of("min_wall_distance", min_wall_distance, n)

        self._steps += 1
        self._ever_collided_agent |= collided_agent
        self._ever_collided_wall |= collided_wall
        self._ever_input_violation |= input_violation
        # nan speed compares False: not stopped.
        stopped = speed < self.config.stop_speed
        self._stopped_steps = np.where(stopped, self._stopped_steps + 1, 0)
        self._deadlocked = ~reached & (self._stopped_steps >= self.config.deadlock_window)
        self._ever_deadlocked |= self._deadlocked
        self._reached = reached.copy()
        if dmin_agent is not None:
            self._min_agent_distance = min(self._min_agent_distance, dmin_agent)
        if dmin_wall is not None:
            self._min_wall_distance = min(self._min_wall_distance, dmin_wall)
        return self._deadlocked.copy()

    def record_controller_time(self, seconds: float) -> None:
        """Record the wall time (s) of policy + safety filter for one step (all agents)."""
        seconds = float(seconds)
        if not (math.isfinite(seconds) and seconds >= 0):
            raise ValueError(f"seconds must be finite and >= 0, got {seconds!r}")
        self._controller_times.append(seconds)

    def record_filter_report(self, triggered: np.ndarray) -> None:
        """Record which agents' MPC-ICBF was triggered at this step (bool (N,))."""
        triggered = _per_agent("triggered", triggered, self.n_agents, bool)
        self._mpc_icbf_triggers += int(np.count_nonzero(triggered))

    @property
    def steps(self) -> int:
        return self._steps

    @property
    def stopped_steps(self) -> np.ndarray:
        """Current consecutive stopped-step counter, int (N,)."""
        return self._stopped_steps.copy()

    @property
    def ever_collided(self) -> np.ndarray:
        """Agents that collided (agent-agent or agent-wall) at least once, bool (N,)."""
        return self._ever_collided_agent | self._ever_collided_wall

    @property
    def deadlocked(self) -> np.ndarray:
        """Agents deadlocked at the latest step, bool (N,)."""
        return self._deadlocked.copy()

    def summary(self) -> dict[str, float | int]:
        """The episode's metrics as plain Python floats/ints (json-serialisable)."""
        return summarize(
            ever_collided_agent=self._ever_collided_agent,
            ever_collided_wall=self._ever_collided_wall,
            ever_input_violation=self._ever_input_violation,
            deadlocked=self._deadlocked,
            ever_deadlocked=self._ever_deadlocked,
            reached=self._reached,
            steps=self._steps,
            min_agent_distance=self._min_agent_distance,
            min_wall_distance=self._min_wall_distance,
            controller_times=self._controller_times,
            mpc_icbf_triggers=self._mpc_icbf_triggers,
        )


def summarize(
    *,
    ever_collided_agent,
    ever_collided_wall,
    ever_input_violation,
    deadlocked,
    ever_deadlocked,
    reached,
    steps,
    min_agent_distance,
    min_wall_distance,
    controller_times,
    mpc_icbf_triggers,
) -> dict:
    """The metric summary of one episode from its per-agent flags (N,) and scalars: the one
    definition behind ``EpisodeMetrics.summary`` and ``SceneMetrics.summary``."""
    n = len(reached)
    ever_collided = ever_collided_agent | ever_collided_wall
    n_collided = int(np.count_nonzero(ever_collided))
    n_reached = int(np.count_nonzero(reached))
    n_success = int(np.count_nonzero(reached & ~ever_collided))
    if len(controller_times):
        ms = float(np.median(np.asarray(controller_times))) * 1000.0
        ms_agent = ms / n
    else:  # nobody timed the controller (the dict loop does not; rollout() does)
        ms = ms_agent = math.nan
    return {
        "n_agents": n,
        "steps": int(steps),
        "collision_avoidance_pct": 100.0 * (n - n_collided) / n,
        "n_collided": n_collided,
        "n_collided_agent": int(np.count_nonzero(ever_collided_agent)),
        "n_collided_wall": int(np.count_nonzero(ever_collided_wall)),
        "deadlocks": int(np.count_nonzero(deadlocked)),
        "ever_deadlocked": int(np.count_nonzero(ever_deadlocked)),
        "input_violations": int(np.count_nonzero(ever_input_violation)),
        "reach_rate": n_reached / n,
        "success_rate": n_success / n,
        "n_reached": n_reached,
        "min_agent_distance": float(min_agent_distance),
        "min_wall_distance": float(min_wall_distance),
        "controller_ms_per_step": float(ms),
        "controller_ms_per_agent_step": float(ms_agent),
        "mpc_icbf_triggers": int(mpc_icbf_triggers),
    }


class SceneMetrics:
    """``EpisodeMetrics`` for E independent scenes of N agents, fed (E, N) arrays once per batched
    step; each scene has its own step count, minima, timings and trigger count, and ``reset(rows)``
    restarts only the scenes given.  ``summary(k)`` is scene k's ``EpisodeMetrics.summary()``."""

    def __init__(self, num_scenes: int, n_agents: int, config: MetricConfig = MetricConfig()):
        self.num_scenes, self.n_agents, self.config = int(num_scenes), int(n_agents), config
        E, n = self.num_scenes, self.n_agents
        self._steps = np.zeros(E, dtype=np.int64)
        self._ever_collided_agent = np.zeros((E, n), dtype=bool)
        self._ever_collided_wall = np.zeros((E, n), dtype=bool)
        self._ever_input_violation = np.zeros((E, n), dtype=bool)
        self._stopped_steps = np.zeros((E, n), dtype=np.int64)
        self._deadlocked = np.zeros((E, n), dtype=bool)
        self._ever_deadlocked = np.zeros((E, n), dtype=bool)
        self._reached = np.zeros((E, n), dtype=bool)
        self._min_agent_distance = np.full(E, math.inf)
        self._min_wall_distance = np.full(E, math.inf)
        self._controller_times: list[list[float]] = [[] for _ in range(E)]
        self._mpc_icbf_triggers = np.zeros(E, dtype=np.int64)

    def reset(self, scenes: np.ndarray | None = None) -> None:
        """Restart the scenes given (indices or an (E,) mask; all when None)."""
        sel = slice(None) if scenes is None else np.asarray(scenes)
        for arr in (
            self._steps,
            self._ever_collided_agent,
            self._ever_collided_wall,
            self._ever_input_violation,
            self._stopped_steps,
            self._deadlocked,
            self._ever_deadlocked,
            self._reached,
            self._mpc_icbf_triggers,
        ):
            arr[sel] = 0
        self._min_agent_distance[sel] = math.inf
        self._min_wall_distance[sel] = math.inf
        for k in np.arange(self.num_scenes)[sel]:
            self._controller_times[k] = []

    def update(
        self, *, collided_agent, collided_wall, input_violation, reached, speed, min_agent_distance, min_wall_distance
    ) -> np.ndarray:
        """Accumulate one step of every scene ((E, N) arrays); returns ``deadlocked`` (E, N)."""
        self._steps += 1
        self._ever_collided_agent |= collided_agent
        self._ever_collided_wall |= collided_wall
        self._ever_input_violation |= input_violation
        stopped = speed < self.config.stop_speed
        self._stopped_steps = np.where(stopped, self._stopped_steps + 1, 0)
        self._deadlocked = ~reached & (self._stopped_steps >= self.config.deadlock_window)
        self._ever_deadlocked |= self._deadlocked
        self._reached = reached.copy()
        # nan distances are skipped, as EpisodeMetrics does
        np.fmin(self._min_agent_distance, np.fmin.reduce(min_agent_distance, axis=1), out=self._min_agent_distance)
        np.fmin(self._min_wall_distance, np.fmin.reduce(min_wall_distance, axis=1), out=self._min_wall_distance)
        return self._deadlocked.copy()

    def record_controller_time(self, seconds: float, scenes=None) -> None:
        """The policy + filter wall time of one batched step, each scene charged its share (1/E)."""
        seconds = float(seconds)
        if not (math.isfinite(seconds) and seconds >= 0):
            raise ValueError(f"seconds must be finite and >= 0, got {seconds!r}")
        ks = range(self.num_scenes) if scenes is None else scenes
        share = seconds / self.num_scenes
        for k in ks:
            self._controller_times[k].append(share)

    def record_filter_report(self, triggered: np.ndarray) -> None:
        """Which agents' MPC-ICBF was triggered at this step, bool (E, N)."""
        self._mpc_icbf_triggers += np.count_nonzero(triggered, axis=1)

    @property
    def steps(self) -> np.ndarray:
        return self._steps.copy()

    @property
    def ever_collided(self) -> np.ndarray:
        return self._ever_collided_agent | self._ever_collided_wall

    def summary(self, k: int) -> dict[str, float | int]:
        """Scene k's metric summary (the keys and definitions of ``EpisodeMetrics.summary``)."""
        return summarize(
            ever_collided_agent=self._ever_collided_agent[k],
            ever_collided_wall=self._ever_collided_wall[k],
            ever_input_violation=self._ever_input_violation[k],
            deadlocked=self._deadlocked[k],
            ever_deadlocked=self._ever_deadlocked[k],
            reached=self._reached[k],
            steps=self._steps[k],
            min_agent_distance=self._min_agent_distance[k],
            min_wall_distance=self._min_wall_distance[k],
            controller_times=self._controller_times[k],
            mpc_icbf_triggers=self._mpc_icbf_triggers[k],
        )


def collisions(agent_distance, wall_distance, agent_radius: float) -> tuple[np.ndarray, np.ndarray]:
    """(agent-agent, agent-wall) collision flags from the distances to the nearest agent centre
    and to the nearest wall box: ``< 2r`` and ``< r`` (any shape, elementwise)."""
    return np.asarray(agent_distance) < 2.0 * agent_radius, np.asarray(wall_distance) < agent_radius


def input_violations(commands: np.ndarray, limits: np.ndarray, tolerance: float = 1e-9) -> np.ndarray:
    """(..., m) commands, (m,) symmetric limits -> (...) bool: some component out of limits.

    A component violates when ``|u_k| > limit_k * (1 + tolerance)`` or is non-finite.
    """
    commands = np.asarray(commands, dtype=float)
    limits = np.asarray(limits, dtype=float)
    if limits.ndim != 1:
        raise ValueError(f"limits must have shape (m,), got {limits.shape}")
    if commands.ndim < 1 or commands.shape[-1] != limits.shape[0]:
        raise ValueError(f"commands must have shape (..., {limits.shape[0]}), got {commands.shape}")
    if np.any(np.isnan(limits)) or np.any(limits < 0):
        raise ValueError("limits must be >= 0 (symmetric bounds)")
    bad = ~np.isfinite(commands) | (np.abs(commands) > limits * (1.0 + tolerance))
    return bad.any(axis=-1)
