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

One filter per env: wrapping an env whose base already has a filter in its command slot raises
``ValueError`` naming the existing one (``detach()`` frees the slot).  Proposals go through the env's
action Box rule first (``out_of_box="clip"``: clipped to the Box and ``action_clipped`` set;
``"error"``: refused), then through the filter.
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
    ``env``: a maicbf_env ParallelEnv, possibly inside other ParallelEnv wrappers, with no filter yet.
    ``momentum_gradient``: the hook of ``FilterConfig(momentum="paper")`` (see
    ``set_momentum_gradient``); that momentum is refused here without it.
    """

    def __new__(cls, env=None, *args, **kwargs):
        # a maicbf_env vector_env gets the batched wrapper (the same options and claim per scene)
        if cls is ICBFSafetyWrapper and getattr(getattr(env, "unwrapped", None), "is_vector_swarm", False):
            from .vector_wrapper import VectorICBFSafetyWrapper

            return VectorICBFSafetyWrapper(env, *args, **kwargs)
        return super().__new__(cls)

    def __init__(self, env, config: FilterConfig | None = None, momentum_gradient=None, **kwargs):
        if isinstance(env, AECEnv):
            raise TypeError(
                "ICBFSafetyWrapper filters a ParallelEnv; got an AEC env: wrap "
                "maicbf_env.parallel_env(...) (not maicbf_env.env() / raw_env())"
            )
        base = getattr(env, "unwrapped", None)
        if not hasattr(base, "swarm") or not hasattr(base, "command_filter"):
            raise TypeError(
                f"ICBFSafetyWrapper needs a maicbf_env ParallelEnv (env.unwrapped.swarm), got {type(env).__name__}"
            )
        existing = base.command_filter
        if existing is not None:
            # a second filter would silently take over the command slot of the first
            owner = getattr(existing, "__self__", None)
            name = (
                f"{type(owner).__name__}(mode={owner.filter_config.mode!r}) at {id(owner):#x}"
                if isinstance(owner, ICBFSafetyWrapper)
                else repr(existing)
            )
            raise ValueError(
                f"this env already has a safety filter in its command slot: {name}; a second "
                f"ICBFSafetyWrapper would replace it. Wrap a fresh env, or call detach() on the "
                f"existing wrapper first"
            )
        cfg = filter_options(config, kwargs, momentum_gradient)
        super().__init__(env)
        self.filter_config = cfg
        self._base = base
        sw = base.swarm
        c = sw.config
        # built here (its world comes at reset): a sensing radius the claim cannot use, and every
        # other option the filter checks, is refused now, not at the first reset
        self.safety_filter: SafetyFilter = SafetyFilter(
            sw.model, None, c.agent_radius, c.sensing_radius, cfg, reach_tolerance=c.reach_tolerance
        )
        base.render_label = f"filtered ({cfg.mode})"  # frames say which run they show
        self._episode = None  # the swarm episode the filter is bound to
        self.last_filter_time = float("nan")
        self._momentum_gradient = momentum_gradient
        self._detached = False
        base.command_filter = self._filter_commands  # every command to the swarm goes through here

    def detach(self) -> None:
        """Free the base env's command slot (the env is unfiltered again; this wrapper can no
        longer step).  Another ``ICBFSafetyWrapper`` may then wrap the env."""
        if self._base.command_filter == self._filter_commands:
            self._base.command_filter = None
            self._base.render_label = "unfiltered"
        self._detached = True

    def set_momentum_gradient(self, fn) -> None:
        """The hook of ``FilterConfig(momentum="paper")``: ``fn() -> (N, d)`` array, grad_x c(x; theta)
        of each agent's position at the current state (a learned policy provides it, e.g.
        ``MAICBFPolicy.momentum_gradient``; ``rollout`` sets it)."""
        if fn is not None and not callable(fn):
            raise TypeError("set_momentum_gradient needs a callable () -> (N, d) array, or None")
        if fn is None and self.filter_config.needs_momentum_gradient:
            raise ValueError(
                "FilterConfig.momentum='paper' needs its gradient hook: "
                "set_momentum_gradient(None) would leave it without one"
            )
        self._momentum_gradient = fn
        if self.safety_filter is not None:
            self.safety_filter.momentum.gradient = fn

    @property
    def swarm(self):
        return self._base.swarm

    @property
    def filter_counters(self) -> dict:
        """Running totals of the episode: the filter's counters and the metrics' trigger count."""
        if self._episode is None:
            return {}
        triggers = self.swarm.episode_metrics()["mpc_icbf_triggers"]
        return {"mpc_icbf_triggers": triggers, **self.safety_filter.counters}

    def _bind(self) -> None:
        """Bind the filter to the swarm's current episode (world and agents); build it once."""
        sw = self.swarm
        if sw.world is None:
            raise RuntimeError("call reset() before step()")
        self.safety_filter.reset(sw.world, sw.n)
        self.safety_filter.momentum.gradient = self._momentum_gradient
        self.safety_filter.momentum.route = self._route if self.filter_config.momentum_route else None
        self._episode = sw.episode

    def _route(self) -> np.ndarray:
        """Each agent's next waypoint on its route (xy), the one its observation holds."""
        return self.swarm.route_waypoints()  # the latest observation's, while the agents have not moved

    def _check_attached(self) -> None:
        if self._detached:
            raise RuntimeError("this ICBFSafetyWrapper was detached from its env: it no longer filters")

    def reset(self, seed=None, options=None):
        self._check_attached()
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
        return self._filter(actions)[:2]

    def _filter(self, actions):
        self._check_attached()
        sw = self.swarm
        if self._episode != sw.episode:  # the swarm was reset behind our back: new world, new agents
            self._bind()
        u = sw.validate_actions(actions)
        # the env's Box rule, before the filter (as Swarm.step applies it to unfiltered commands):
        # outside the action Box (judged against its float32 bounds) -> clipped and reported, or
        # refused with out_of_box="error"
        u, clipped = sw.box_rule(u)
        t0 = time.perf_counter()
        f = self.safety_filter
        # the kernels find the pairs without a tree (the momentum builds one only for stuck agents)
        tree = sw.cached_position_tree() if f.use_kernels else sw.position_tree()
        safe, rep = f.filter(sw.state, u, goals=sw.goals, tree=tree)
        self.last_filter_time = time.perf_counter() - t0
        sw.record_filter_report(rep["triggered"])
        return safe, rep, clipped

    def _filter_commands(self, actions: np.ndarray):
        safe, rep, clipped = self._filter(actions)
        extra = {f"filter_{k}": v for k, v in rep.items()}
        extra["action_clipped"] = clipped  # the proposal's, not the (always in-box) filtered command's
        return safe, extra

    def step_array(self, actions: np.ndarray):
        """Batch API: (N, m) commands (the core's units: inner wrappers' action transforms are not
        applied) -> the core's StepResult with the report under ``filter_*`` info keys."""
        self._check_attached()
        return self._base.step_array(actions)

    def step(self, actions: dict):
        # through the inner wrappers (their action and observation formats); the base env filters
        self._check_attached()
        return self.env.step(actions)

    def episode_metrics(self) -> dict:
        return self._base.episode_metrics()


def filter_options(config: FilterConfig | None, kwargs: dict, momentum_gradient, rows: str = "N") -> FilterConfig:
    """The wrapper's FilterConfig from ``config=`` or keyword options, refused when built where it
    cannot run (``momentum="paper"`` without its gradient hook); ``rows`` names the hook's rows."""
    if config is not None and kwargs:
        raise ValueError("pass either config=FilterConfig(...) or keyword options, not both")
    if config is not None and not isinstance(config, FilterConfig):
        raise TypeError(f"config must be a FilterConfig, got {type(config).__name__}")
    cfg = config or FilterConfig(**kwargs)
    if momentum_gradient is not None and not callable(momentum_gradient):
        raise TypeError(
            f"momentum_gradient must be a callable () -> ({rows}, d) array, or None, got "
            f"{type(momentum_gradient).__name__}"
        )
    if cfg.needs_momentum_gradient and momentum_gradient is None:
        raise ValueError(
            "FilterConfig.momentum='paper' needs its gradient hook: pass "
            f"ICBFSafetyWrapper(env, momentum_gradient=fn) (fn() -> ({rows}, d) grad_x c, e.g. "
            "MAICBFPolicy.momentum_gradient), or use momentum='geometric'"
        )
    return cfg
