"""Attack and simple reference policies that act on the batch of all agents' observations.

Every policy here is a ``maicbf_env.policies.BatchPolicy``: ``act(obs) -> actions`` with ``obs`` the
(N, obs_dim) array of the env's observation layout (``maicbf_env.obs.ObsLayout``) and actions (N, m)
in physical units; calling the policy does the same on arrays or PettingZoo dicts.  Build them by
name with ``maicbf_env.policies.make("nominal", env)``.  They are what the safety filter is attacked with in the tests,
and the nominal controller is the paper's reference ``k(x)``.

* ``NominalPolicy``  — the reference controller k(x), defined in ``maicbf_env.controllers`` and
  re-exported here (with its helpers) for older imports.
* ``GoalGreedyPolicy`` — full-authority bang-bang push straight at the goal (ignores walls, other
  agents and the input limits).
* ``RandomPolicy`` — uniform over the whole action space (up to 3x the input limits).
* ``MaxInputPolicy`` — every input component at +-scale x its limit, sign redrawn now and then.
* ``ChaserPolicy`` — steers every agent at its nearest sensed neighbour (adversarial).
"""

from __future__ import annotations

import numpy as np

from maicbf_env.controllers import NominalPolicy, cruise_band, heading_layer, in_transit
from maicbf_env.policies import EnvPolicy

__all__ = [
    "NominalPolicy",
    "GoalGreedyPolicy",
    "RandomPolicy",
    "MaxInputPolicy",
    "ChaserPolicy",
    "cruise_band",
    "heading_layer",
    "in_transit",
]


class GoalGreedyPolicy(EnvPolicy):
    """Pushes straight at the goal with `scale` x the input limits (bang-bang on the LQR sign)."""

    name = "greedy"

    def __init__(self, env, scale: float = 1.0):
        super().__init__(env)
        self.scale = scale

    def act(self, obs):
        x = self.layout.own_state(obs).astype(float)
        err = self.layout.goal_error(obs).astype(float)  # p - goal
        u = self.model.nominal(err * 100.0, x)  # large gain: saturates toward the goal
        return np.sign(u) * self.model.u_limit * self.scale


class RandomPolicy(EnvPolicy):
    """Uniform over [-scale, scale] x input limits (default: the whole action space)."""

    name = "random"

    def __init__(self, env, scale: float = 3.0, seed: int | None = None):
        super().__init__(env)
        self.scale = scale
        self.rng = np.random.default_rng(seed)

    def reset(self, n_agents, seed=None):
        if seed is not None:
            self.rng = np.random.default_rng(seed)

    def act(self, obs):
        lim = self.model.u_limit * self.scale
        return self.rng.uniform(-lim, lim, (len(obs), len(lim)))


class MaxInputPolicy(EnvPolicy):
    """Every component at +-scale x its limit; each agent redraws its signs with prob. `switch`."""

    name = "max-input"

    def __init__(self, env, scale: float = 1.0, switch: float = 0.02, seed: int | None = None):
        super().__init__(env)
        self.scale, self.switch = scale, switch
        self.rng = np.random.default_rng(seed)
        self._signs = None

    def reset(self, n_agents, seed=None):
        self._signs = None
        if seed is not None:
            self.rng = np.random.default_rng(seed)

    def act(self, obs):
        m = len(self.model.u_limit)
        if self._signs is None or len(self._signs) != len(obs):
            self._signs = self.rng.choice([-1.0, 1.0], (len(obs), m))
        flip = self.rng.random(len(obs)) < self.switch
        self._signs[flip] = self.rng.choice([-1.0, 1.0], (int(flip.sum()), m))
        return self._signs * self.model.u_limit * self.scale


class ChaserPolicy(EnvPolicy):
    """Steers each agent at full authority toward its nearest sensed neighbour (goal if none)."""

    name = "chaser"

    def __init__(self, env, scale: float = 1.0):
        super().__init__(env)
        self.scale = scale

    def act(self, obs):
        x = self.layout.own_state(obs).astype(float)
        s = self.layout.structured(obs)
        target = self.layout.neighbour_positions(obs)[:, 0].astype(float)  # nearest neighbour, relative
        err = np.where(s.neighbour_mask[:, :1], -target, self.layout.goal_error(obs).astype(float))
        u = self.model.nominal(err * 100.0, x)
        return np.sign(u) * self.model.u_limit * self.scale
