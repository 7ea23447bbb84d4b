"""``ICBFSafetyWrapper``: a PettingZoo ParallelEnv that filters every action through the MPC-ICBF.

    env = ICBFSafetyWrapper(maicbf_env.parallel_env(n_agents=256))
    obs, infos = env.reset(seed=0)
    obs, rew, term, trunc, infos = env.step(any_policy(obs))   # applied commands are safe

Each agent's ``infos`` gains the filter's report under ``"filter"``-prefixed keys; the running
counts (MPC-ICBF triggers, exact QPs, backups, momentum steps) are in ``env.filter_counters``.

The filter sits at the base env's command slot (``MAICBFParallelEnv.command_filter``), between the
actions and the core: other ParallelEnv wrappers inside this one (observation or action transforms,
SuperSuit's) keep their ``step``, and whatever command reaches the swarm, by any path, is filtered.
The filter re-binds to the swarm's world and agents whenever the swarm was reset (by this wrapper,
an inner wrapper or the base env directly).
"""

from __future__ import annotations

import time

import numpy as np
from pettingzoo import AECEnv
from pettingzoo.utils.wrappers import BaseParallelWrapper

from .safety import REPORT_KEYS, FilterConfig, SafetyFilter

__all__ = ["ICBFSafetyWrapper"]


class ICBFSafetyWrapper(BaseParallelWrapper):
    """Applies the safety filter to the proposed actions of every agent, for any policy.

    Keyword options are those of :class:`FilterConfig` (``mode``, ``beta``, ``deadlock_momentum``,
    ``input_mode``, ``collision_prediction``, ``qp_solver`` ...) or pass ``config=FilterConfig(...)``.
    ``env``: a maicbf_env ParallelEnv, possibly inside other ParallelEnv wrappers.
    """

    def __new__(cls, env=None, *args, **kwargs):
        # a maicbf_env vector_env gets the batched wrapper (the same options and claim per scene)
        if cls is ICBFSafetyWrapper and getattr(getattr(env, "unwrapped", None), "is_vector_swarm", False):
            from .vector_wrapper import VectorICBFSafetyWrapper

            return VectorICBFSafetyWrapper(env, *args, **kwargs)
        return super().__new__(cls)

    def __init__(self, env, config: FilterConfig | None = None, **kwargs):
        if isinstance(env, AECEnv):
            raise TypeError("ICBFSafetyWrapper filters a ParallelEnv; got an AEC env: wrap "
                            "maicbf_env.parallel_env(...) (not maicbf_env.env() / raw_env())")
        base = getattr(env, "unwrapped", None)
        if not hasattr(base, "swarm") or not hasattr(base, "command_filter"):
            raise TypeError("ICBFSafetyWrapper needs a maicbf_env ParallelEnv (env.unwrapped.swarm), "
                            f"got {type(env).__name__}")
        if config is not None and kwargs:
            raise ValueError("pass either config=FilterConfig(...) or keyword options, not both")
        if config is not None and not isinstance(config, FilterConfig):
            raise TypeError(f"config must be a FilterConfig, got {type(config).__name__}")
        super().__init__(env)
        self.filter_config = config or FilterConfig(**kwargs)
        self._base = base
        base.render_label = f"filtered ({self.filter_config.mode})"  # frames say which run they show
        self.safety_filter: SafetyFilter | None = None
        self._episode = None  # the swarm episode the filter is bound to
        self.last_filter_time = float("nan")
        self._momentum_gradient = None
        base.command_filter = self._filter_commands  # every command to the swarm goes through here

    def set_momentum_gradient(self, fn) -> None:
        """The hook of ``FilterConfig(momentum="paper")``: ``fn() -> (N, d)`` array, grad_x c(x; theta)
        of each agent's position at the current state (a learned policy provides it, e.g.
        ``MAICBFPolicy.momentum_gradient``; ``rollout`` sets it)."""
        if fn is not None and not callable(fn):
            raise TypeError("set_momentum_gradient needs a callable () -> (N, d) array, or None")
        self._momentum_gradient = fn
        if self.safety_filter is not None:
            self.safety_filter.momentum.gradient = fn

    @property
    def swarm(self):
        return self._base.swarm

    @property
    def filter_counters(self) -> dict:
        """Running totals of the episode: the filter's counters and the metrics' trigger count."""
        if self.safety_filter is None:
            return {}
        triggers = self.swarm.episode_metrics()["mpc_icbf_triggers"]
        return {"mpc_icbf_triggers": triggers, **self.safety_filter.counters}

    def _bind(self) -> None:
        """Bind the filter to the swarm's current episode (world and agents); build it once."""
        sw = self.swarm
        if sw.world is None:
            raise RuntimeError("call reset() before step()")
        if self.safety_filter is None:
            c = sw.config
            self.safety_filter = SafetyFilter(sw.model, sw.world, c.agent_radius, c.sensing_radius,
                                              self.filter_config, reach_tolerance=c.reach_tolerance)
        self.safety_filter.reset(sw.world, sw.n)
        self.safety_filter.momentum.gradient = self._momentum_gradient
        self.safety_filter.momentum.route = self._route if self.filter_config.momentum_route else None
        self._episode = sw.episode

    def _route(self) -> np.ndarray:
        """Each agent's next waypoint on its route (xy), the one its observation holds."""
        return self.swarm.route_waypoints()  # the latest observation's, while the agents have not moved

    def reset(self, seed=None, options=None):
        obs, infos = self.env.reset(seed=seed, options=options)
        self._bind()
        for a in infos:
            infos[a].update({f"filter_{k}": False for k in REPORT_KEYS})
            infos[a]["filter_min_barrier"] = float("inf")
            infos[a]["filter_correction"] = 0.0
            infos[a]["filter_n_constraints"] = 0
        return obs, infos

    def filter_actions(self, actions: np.ndarray) -> tuple[np.ndarray, dict]:
        """Batch API: (N, m) proposed actions -> (N, m) safe actions and the per-agent report."""
        sw = self.swarm
        if self._episode != sw.episode:  # the swarm was reset behind our back: new world, new agents
            self._bind()
        u = sw.validate_actions(actions)
        t0 = time.perf_counter()
        f = self.safety_filter
        # the kernels find the pairs without a tree (the momentum builds one only for stuck agents)
        tree = sw.cached_position_tree() if f.use_kernels else sw.position_tree()
        safe, rep = f.filter(sw.state, u, goals=sw.goals, tree=tree)
        self.last_filter_time = time.perf_counter() - t0
        sw.record_filter_report(rep["triggered"])
        return safe, rep

    def _filter_commands(self, actions: np.ndarray):
        safe, rep = self.filter_actions(actions)
        return safe, {f"filter_{k}": v for k, v in rep.items()}

    def step_array(self, actions: np.ndarray):
        """Batch API: (N, m) commands (the core's units: inner wrappers' action transforms are not
        applied) -> the core's StepResult with the report under ``filter_*`` info keys."""
        return self._base.step_array(actions)

    def step(self, actions: dict):
        # through the inner wrappers (their action and observation formats); the base env filters
        return self.env.step(actions)

    def episode_metrics(self) -> dict:
        return self._base.episode_metrics()
