"""``ObsLayout``: the only code that knows the slices of the flat observation vector.

The core (``Swarm``) writes every block through it and every policy reads through it, so no method
parses the flat vector by hand.  Per agent (float32; ``n`` state dim, ``d`` position dim, ``K``
neighbours, ``Kw`` walls)::

    own        (n)           own state with the position made relative to the goal (x - [goal, 0..])
    waypoint   (d)           next waypoint on the maze path minus own position (the goal in the empty world)
    neighbours (K, n + 1)    x_j - x_i of the K nearest agents within the sensing radius, nearest first,
                             then a mask (1 = present); zero rows when absent
    walls      (Kw, 3)       nearest point of each of the Kw nearest walls within the wall sensing
                             radius minus own xy, then a mask; zero rows when absent

Every accessor works on numpy arrays and torch tensors alike, with any leading batch shape
(``(..., obs_dim)``): slicing and ``reshape`` are all it uses, so importing this module never
imports torch.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, NamedTuple

import numpy as np

__all__ = ["ObsLayout", "StructuredObs"]

WALL_WIDTH = 3  # (x, y) of the nearest wall point relative to the agent, then the mask


class StructuredObs(NamedTuple):
    """The observation split into arrays shaped for PointNet / GNN encoders (numpy or torch)."""

    own: Any  # (..., n) own state, position relative to the goal
    waypoint: Any  # (..., d) next waypoint relative to the agent
    neighbours: Any  # (..., K, n) relative states x_j - x_i (zeros where absent)
    neighbour_mask: Any  # (..., K) bool, True = present
    walls: Any  # (..., Kw, 2) nearest wall points relative to the agent (zeros where absent)
    wall_mask: Any  # (..., Kw) bool


@dataclass(frozen=True)
class ObsLayout:
    """Offsets of the observation blocks for one (state dim, position dim, K, Kw) combination."""

    n_state: int
    pos_dim: int
    n_neighbors: int
    n_wall_obs: int
    pos_idx: tuple[int, ...] = ()  # state indices of the position (default 0 .. pos_dim - 1)

    def __post_init__(self) -> None:
        # a tuple whatever came in (a checkpoint's JSON gives a list)
        object.__setattr__(self, "pos_idx", tuple(int(i) for i in self.pos_idx) or tuple(range(self.pos_dim)))
        for name in ("n_state", "pos_dim", "n_neighbors", "n_wall_obs"):
            v = getattr(self, name)
            if not isinstance(v, (int, np.integer)) or isinstance(v, bool) or v < 0:
                raise ValueError(f"ObsLayout.{name} must be a non-negative integer, got {v!r}")
        if self.n_state < 1 or self.pos_dim < 1 or self.pos_dim > self.n_state:
            raise ValueError(
                f"ObsLayout needs 1 <= pos_dim <= n_state, got n_state={self.n_state}, pos_dim={self.pos_dim}"
            )
        if len(self.pos_idx) != self.pos_dim or not all(0 <= i < self.n_state for i in self.pos_idx):
            raise ValueError(f"ObsLayout.pos_idx must hold pos_dim={self.pos_dim} state indices, got {self.pos_idx}")

    @classmethod
    def of(cls, env_or_swarm) -> "ObsLayout":
        """The layout of an env (any wrapper of a maicbf_env env) or of a ``Swarm``."""
        swarm = getattr(env_or_swarm, "swarm", None) or getattr(getattr(env_or_swarm, "unwrapped", None), "swarm", None)
        if swarm is None and hasattr(env_or_swarm, "layout"):
            swarm = env_or_swarm
        if swarm is None:
            raise TypeError(f"ObsLayout.of needs a maicbf_env env or Swarm, got {type(env_or_swarm).__name__}")
        return swarm.layout

    # ------------------------------------------------------------------ offsets
    @property
    def neighbour_width(self) -> int:
        return self.n_state + 1

    @property
    def own(self) -> slice:
        return slice(0, self.n_state)

    @property
    def waypoint(self) -> slice:
        return slice(self.n_state, self.n_state + self.pos_dim)

    @property
    def neighbours(self) -> slice:
        start = self.n_state + self.pos_dim
        return slice(start, start + self.n_neighbors * self.neighbour_width)

    @property
    def walls(self) -> slice:
        start = self.neighbours.stop
        return slice(start, start + self.n_wall_obs * WALL_WIDTH)

    @property
    def dim(self) -> int:
        return self.walls.stop

    def as_dict(self) -> dict[str, int]:
        """The four defining numbers (what a checkpoint stores to check it fits an env)."""
        return {
            "n_state": self.n_state,
            "pos_dim": self.pos_dim,
            "n_neighbors": self.n_neighbors,
            "n_wall_obs": self.n_wall_obs,
            "pos_idx": list(self.pos_idx),
        }

    # ------------------------------------------------------------------ views (numpy or torch)
    def _check(self, obs) -> None:
        if obs.shape[-1] != self.dim:
            raise ValueError(
                f"observation has {obs.shape[-1]} features, the layout expects {self.dim} "
                f"(n_state={self.n_state}, pos_dim={self.pos_dim}, K={self.n_neighbors}, "
                f"Kw={self.n_wall_obs})"
            )

    def neighbour_block(self, obs):
        """(..., K, n + 1) view of the neighbour block (relative states, then the mask column)."""
        self._check(obs)
        return obs[..., self.neighbours].reshape(*obs.shape[:-1], self.n_neighbors, self.neighbour_width)

    def wall_block(self, obs):
        """(..., Kw, 3) view of the wall block (relative point, then the mask column)."""
        self._check(obs)
        return obs[..., self.walls].reshape(*obs.shape[:-1], self.n_wall_obs, WALL_WIDTH)

    def own_state(self, obs):
        self._check(obs)
        return obs[..., self.own]

    def goal_error(self, obs):
        """p - goal: the position part of the own block, (..., d)."""
        self._check(obs)
        return obs[..., list(self.pos_idx)]

    def waypoint_rel(self, obs):
        self._check(obs)
        return obs[..., self.waypoint]

    def structured(self, obs) -> StructuredObs:
        """All blocks at once, as arrays for set encoders; masks are boolean."""
        nb = self.neighbour_block(obs)
        wb = self.wall_block(obs)
        return StructuredObs(
            own=obs[..., self.own],
            waypoint=obs[..., self.waypoint],
            neighbours=nb[..., : self.n_state],
            neighbour_mask=nb[..., self.n_state] > 0.5,
            walls=wb[..., :2],
            wall_mask=wb[..., 2] > 0.5,
        )

    def neighbour_positions(self, obs):
        """(..., K, d) relative positions of the neighbours."""
        return self.neighbour_block(obs)[..., list(self.pos_idx)]
