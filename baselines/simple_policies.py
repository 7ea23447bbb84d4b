"""Reference and attack policies that act on the batch of all agents' observations.

Every policy here is a callable ``policy(obs) -> actions`` with ``obs`` the (N, obs_dim) array of
the env's observation layout (``maicbf_env.swarm``) and actions (N, m) in physical units; ``act``
does the same on PettingZoo dicts.  They are what the safety filter is attacked with in the tests,
and the nominal controller is the paper's reference ``k(x)``.

* ``NominalPolicy``  — saturated LQR towards the next maze waypoint (the goal in the empty world);
  ignores other agents.  It is the k(x) the learned controller adds to.
* ``GoalGreedyPolicy`` — full-authority bang-bang push straight at the goal (ignores walls, other
  agents and the input limits).
* ``RandomPolicy`` — uniform over the whole action space (up to 3x the input limits).
* ``MaxInputPolicy`` — every input component at +-scale x its limit, sign redrawn now and then.
* ``ChaserPolicy`` — steers every agent at its nearest sensed neighbour (adversarial).
"""

from __future__ import annotations

import numpy as np

__all__ = ["Policy", "NominalPolicy", "GoalGreedyPolicy", "RandomPolicy", "MaxInputPolicy", "ChaserPolicy"]


class Policy:
    """Base: knows the observation layout and the model of the env it was built for."""

    def __init__(self, env):
        swarm = env.unwrapped.swarm
        self.model = swarm.model
        self.n_state, self.pos_dim = swarm.n_state, swarm.pos_dim
        self.K = swarm.config.n_neighbors
        self.agents = list(env.unwrapped.possible_agents)

    def __call__(self, obs):
        """(N, obs_dim) array -> (N, m) array, or {agent: obs} dict -> {agent: action} dict."""
        if isinstance(obs, dict):
            return self.act(obs)
        return self.batch(np.asarray(obs))

    def batch(self, obs: np.ndarray) -> np.ndarray:
        raise NotImplementedError

    def act(self, obs: dict) -> dict:
        """Dict API: {agent: obs} -> {agent: action}."""
        names = [a for a in self.agents if a in obs]
        out = self.batch(np.stack([obs[a] for a in names]))
        return dict(zip(names, out))

    # observation slices
    def own_state(self, obs):
        """Own state with the position re-expressed as absolute velocity etc. (position is p - goal)."""
        return obs[:, : self.n_state].astype(float)

    def waypoint_rel(self, obs):
        return obs[:, self.n_state:self.n_state + self.pos_dim].astype(float)

    def neighbours(self, obs):
        o = self.n_state + self.pos_dim
        blk = obs[:, o:o + self.K * (self.n_state + 1)].reshape(len(obs), self.K, self.n_state + 1)
        return blk[..., : self.n_state].astype(float), blk[..., -1] > 0.5


class NominalPolicy(Policy):
    """k(x): saturated LQR to the next waypoint; batched; ignores everyone else."""

    def batch(self, obs):
        x = self.own_state(obs)
        return self.model.nominal(-self.waypoint_rel(obs), x)


class GoalGreedyPolicy(Policy):
    """Pushes straight at the goal with `scale` x the input limits (bang-bang on the LQR sign)."""

    def __init__(self, env, scale: float = 1.0):
        super().__init__(env)
        self.scale = scale

    def batch(self, obs):
        x = self.own_state(obs)
        err = x[:, : self.pos_dim]  # p - goal
        u = self.model.nominal(err * 100.0, x)  # large gain: saturates toward the goal
        return np.sign(u) * self.model.u_limit * self.scale


class RandomPolicy(Policy):
    """Uniform over [-scale, scale] x input limits (default: the whole action space)."""

    def __init__(self, env, scale: float = 3.0, seed: int | None = None):
        super().__init__(env)
        self.scale = scale
        self.rng = np.random.default_rng(seed)

    def batch(self, obs):
        lim = self.model.u_limit * self.scale
        return self.rng.uniform(-lim, lim, (len(obs), len(lim)))


class MaxInputPolicy(Policy):
    """Every component at +-scale x its limit; each agent redraws its signs with prob. `switch`."""

    def __init__(self, env, scale: float = 1.0, switch: float = 0.02, seed: int | None = None):
        super().__init__(env)
        self.scale, self.switch = scale, switch
        self.rng = np.random.default_rng(seed)
        self._signs = None

    def batch(self, obs):
        m = len(self.model.u_limit)
        if self._signs is None or len(self._signs) != len(obs):
            self._signs = self.rng.choice([-1.0, 1.0], (len(obs), m))
        flip = self.rng.random(len(obs)) < self.switch
        self._signs[flip] = self.rng.choice([-1.0, 1.0], (int(flip.sum()), m))
        return self._signs * self.model.u_limit * self.scale


class ChaserPolicy(Policy):
    """Steers each agent at full authority toward its nearest sensed neighbour (goal if none)."""

    def __init__(self, env, scale: float = 1.0):
        super().__init__(env)
        self.scale = scale

    def batch(self, obs):
        x = self.own_state(obs)
        rel, mask = self.neighbours(obs)
        target = rel[:, 0, : self.pos_dim]  # nearest neighbour relative position
        err = np.where(mask[:, :1], -target, x[:, : self.pos_dim])
        u = self.model.nominal(err * 100.0, x)
        return np.sign(u) * self.model.u_limit * self.scale
