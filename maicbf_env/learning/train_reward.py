"""The training rewards of the MARL baselines.

``TaskReward`` is the navigation task reward of InforMARL's public code (its MPE ``navigation_graph``
scenario, on which InforMARL's paper also trains its MAPPO baseline): per agent-step ``-distance to
goal`` (``+goal_reward`` instead once within the reach tolerance) and ``-collision_penalty`` per step
in collision; no input-limit term (neither original has one).  The faithful MAPPO and InforMARL
train on it.  The distance is the env's own remaining-distance metric (straight distance in the
empty world, the path length in the maze).

``TrainReward`` (the residual variants and PIC): the env's reward with two
training-only changes, each measured on the earliest residual checkpoints (benchmarks/results/archive/baselines_record.md, "Training
reward and schedules").  Evaluation, the logged ``episode_return`` and every table use the env's
own reward.

- ``collision_penalty``: charged per agent-step in collision (agent or wall) instead of the env's 1.
  The env pays 10 per metre of progress, so at 1 per step a pass through a neighbour costs less
  than the speed that caused it buys (MPE's and InforMARL's navigation tasks make a collision cost
  several goal-distances of reward).
- ``margin``: the penalty is charged within ``margin`` metres of a collision (agent distance below
  2r + margin, wall distance below r + margin), a safety margin that gives the penalty some steps
  of warning.  Without it (penalty 10, the caps below) MAPPO in the maze learned to stop hitting
  agents (44 -> 0 agent-collision steps against k(x) in eight 300-step episodes) by swerving,
  and hit walls instead (0 -> 351): k(x) itself passes maze corners 0.19 m from the walls (1 % of
  its agent-steps within 0.2 m), 9 cm outside a collision.
- ``cap_progress``: the progress term is capped at the distance the agent actually flew that step (in
  the env's path metric: horizontal distance + |dz|), and at ``v_max * dt``, what the model's speed
  envelope (0.2 m/s for the quadrotor) allows in one step.
  In the maze the env's progress is the drop of the remaining maze-path length (distance to the next
  cell centre + one cell per remaining hop), which falls by whole cells when an unfiltered agent
  flies through a wall into a cell further along its path (walls are not physical for an unfiltered
  policy).  Measured on an early residual ``mappo_maze.pt`` (8 agents, seeds 10000-10001, 600 steps):
  44.4 of its 84.0 m of progress were more progress than distance flown.  In the empty world progress
  is the drop of the straight distance to the goal, never more than the distance flown.  The speed
  cap: with the distance cap alone (and the collision penalty 10), MAPPO in the maze still declined
  (evaluation 100 -> 69 % collision-free over 84k env steps), its agents above 0.2 m/s on 29 % of
  agent-steps against 0 % for k(x): immediate progress from speed is credited at once, the
  collisions it causes later and noisily.  Above the envelope the extra progress now earns nothing.

The tracker works on the batch API: ``reset(obs)`` after ``env.reset``, then ``__call__(res)`` after
each ``env.step_array`` -> (training reward, env reward), arrays of shape (N,).  Per agent, batched.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = ["TrainReward", "TaskReward"]


@dataclass
class TrainReward:
    """Rewrites one env's step rewards into the training reward (see the module docstring)."""

    env: object  # a maicbf_env ParallelEnv (or its unwrapped env)
    collision_penalty: float = 1.0
    cap_progress: bool = False
    margin: float = 0.0  # metres added to the collision distances (2r to agents, r to walls) for the penalty

    def __post_init__(self):
        if not (np.isfinite(self.collision_penalty) and self.collision_penalty >= 0):
            raise ValueError(f"collision_penalty must be a finite number >= 0, got {self.collision_penalty!r}")
        if not (np.isfinite(self.margin) and self.margin >= 0):
            raise ValueError(f"margin must be a finite number >= 0, got {self.margin!r}")
        base = getattr(self.env, "unwrapped", self.env)
        self.layout = base.layout
        self.config = base.swarm.config  # the env's reward weights
        self._pos = list(self.layout.pos_idx)
        v_max = getattr(base.swarm.model, "v_max", None)
        self._step_cap = float(v_max) * float(self.config.dt) if v_max else None
        self._prev = None
        self._reached = None

    def reset(self, obs: np.ndarray) -> None:
        """obs (N, obs_dim) of the episode's first step."""
        self._prev = self.layout.own_state(np.asarray(obs, dtype=np.float64))[:, self._pos]
        self._reached = np.zeros(len(obs), dtype=bool)

    def __call__(self, res) -> tuple[np.ndarray, np.ndarray]:
        """A ``StepResult`` -> (training reward, env reward), float32 (N,)."""
        if self._prev is None:
            raise RuntimeError("TrainReward: call reset(obs) after env.reset first")
        c, info = self.config, res.info
        r = np.asarray(res.reward, dtype=np.float64)
        col = (np.asarray(info["collision_agent"]) | np.asarray(info["collision_wall"])).astype(np.float64)
        pos = self.layout.own_state(np.asarray(res.obs, dtype=np.float64))[:, self._pos]  # p - goal: deltas are dp
        # the penalty: the env's 1 per collision step replaced by collision_penalty per step within the
        # collision distances + margin (a real collision always counts)
        near = col.astype(bool)
        if self.margin > 0:
            near = (
                near
                | (np.asarray(info["min_distance"]) < 2 * c.agent_radius + self.margin)
                | (np.asarray(info["min_wall_distance"]) < c.agent_radius + self.margin)
            )
        train = r + c.collision_penalty * col - self.collision_penalty * near
        if self.cap_progress and c.progress_weight > 0:
            reached = np.asarray(info["reached"], dtype=bool)
            arrived = reached & ~self._reached
            # the env's reward, term by term (swarm.py): recover the progress term
            progress = (
                r
                - c.goal_bonus * arrived
                + c.collision_penalty * col
                + c.violation_penalty * np.asarray(info["input_violation"], dtype=np.float64)
                + c.out_of_bounds_penalty * np.asarray(info["out_of_bounds"], dtype=np.float64)
            ) / c.progress_weight
            # in the env's path metric: horizontal length + |dz| (remaining = xy path + |z - goal_z|)
            dp = pos - self._prev
            flown = np.linalg.norm(dp[:, :2], axis=1) + np.abs(dp[:, 2:]).sum(axis=1)
            # 0.1 mm of slack: float32 observations round positions by ~1e-6 m; a wall crossing is ~1 m
            # ... and at what an agent within the speed envelope can fly in one step: progress bought by
            # flying faster than the envelope earns nothing more (it still risks collisions)
            if self._step_cap is not None:
                flown = np.minimum(flown, self._step_cap)
            train = train - c.progress_weight * np.clip(progress - flown - 1e-4, 0.0, None)
            self._reached |= reached
        self._prev = pos
        return train.astype(np.float32), r.astype(np.float32)


@dataclass
class TaskReward:
    """InforMARL's navigation reward (see the module docstring), batched over the env's rows.

    Per agent-step: ``-dist_weight * d`` (``+goal_reward`` instead where the agent is within the
    reach tolerance), ``-collision_penalty`` where it is in collision (agent or wall).  Defaults: the
    public code's (``collision_rew`` 5, ``goal_rew`` 5, the distance unweighted)."""

    env: object
    dist_weight: float = 1.0
    goal_reward: float = 5.0
    collision_penalty: float = 5.0

    def __post_init__(self):
        for k in ("dist_weight", "goal_reward", "collision_penalty"):
            v = getattr(self, k)
            if not (np.isfinite(v) and v >= 0):
                raise ValueError(f"{k} must be a finite number >= 0, got {v!r}")
        self._base = getattr(self.env, "unwrapped", self.env)
        self.layout = self._base.layout
        self._pos = list(self.layout.pos_idx)

    def reset(self, obs: np.ndarray) -> None:
        """Nothing to remember (kept for the TrainReward interface)."""

    def _distance(self, res) -> np.ndarray:
        # the env's remaining distance after this step (Swarm and the vector swarm keep it)
        rem = getattr(self._base.swarm, "_remaining", None)
        if rem is not None and np.shape(rem) == np.shape(res.reward):
            return np.asarray(rem, dtype=np.float64)
        d = self.layout.own_state(np.asarray(res.obs, dtype=np.float64))[:, self._pos]  # p - goal
        return np.linalg.norm(d, axis=1)

    def __call__(self, res) -> tuple[np.ndarray, np.ndarray]:
        """A ``StepResult`` -> (training reward, env reward), float32 (N,)."""
        info = res.info
        col = np.asarray(info["collision_agent"]) | np.asarray(info["collision_wall"])
        reached = np.asarray(info["reached"], dtype=bool)
        train = np.where(reached, self.goal_reward, -self.dist_weight * self._distance(res))
        train = train - self.collision_penalty * col
        return train.astype(np.float32), np.asarray(res.reward, dtype=np.float32)
