"""The safety filter over a ``vector_env``: every scene's commands filtered in one batched call.

``ICBFSafetyWrapper(maicbf_env.vector_env(...))`` returns this wrapper.  The filter sees the E
scenes laid side by side on one plane (``TiledWalls``: tiles farther apart than any sensing or wall
radius), so one call filters every agent of every scene and no constraint ever couples two scenes;
the claim of docs/safety.md holds per scene with the assumptions it states there.  The report is
merged into the infos as (E, N) ``filter_*`` arrays, the triggers into each scene's metrics.
"""

from __future__ import annotations

import time

import numpy as np
from scipy.spatial import cKDTree

from maicbf_env.scene_worlds import TiledWalls

from .icbf_wrapper import filter_options
from .safety import REPORT_KEYS, FilterConfig, SafetyFilter

__all__ = ["VectorICBFSafetyWrapper"]


class VectorICBFSafetyWrapper:
    """``ICBFSafetyWrapper`` for ``MAICBFVectorEnv``: the same options, arrays (E, N, ...) in and out."""

    def __init__(self, env, config: FilterConfig | None = None, momentum_gradient=None, **kwargs):
        base = env.unwrapped
        if not hasattr(base, "swarm") or not hasattr(base, "command_filter"):
            raise TypeError(f"VectorICBFSafetyWrapper needs a maicbf_env vector_env, got {type(env).__name__}")
        if base.command_filter is not None:
            owner = getattr(base.command_filter, "wrapper", base.command_filter)
            name = (
                f"{type(owner).__name__}(mode={owner.filter_config.mode!r}) at {id(owner):#x}"
                if isinstance(owner, VectorICBFSafetyWrapper)
                else repr(owner)
            )
            raise ValueError(
                f"this vector_env already has a safety filter in its command slot: {name}; a second "
                f"ICBFSafetyWrapper would replace it. Wrap a fresh env, or call detach() on the "
                f"existing wrapper first"
            )
        cfg = filter_options(config, kwargs, momentum_gradient, rows="E N")
        self.env = env
        self._base = base
        self.filter_config = cfg
        sw = base.swarm
        c = sw.config
        # tiles far enough apart that no sensing disc, wall query or backup plan reaches the next one
        reach = max(c.sensing_radius, c.wall_sensing_radius, sw.model.wall_reach(c.agent_radius), 1.5)
        self._pitch = c.area_size + 4.0 * reach + 1.0
        self.safety_filter = SafetyFilter(
            sw.model, None, c.agent_radius, c.sensing_radius, self.filter_config, reach_tolerance=c.reach_tolerance
        )
        self._tiles = None
        self._worlds = None
        self._scene_episode = None
        self._momentum_gradient = momentum_gradient
        self._detached = False
        self.last_filter_time = float("nan")
        self._slot = _CommandFilter(self)
        base.command_filter = self._slot

    def detach(self) -> None:
        """Free the vector env's command slot (it is unfiltered again; this wrapper can no longer step)."""
        if self._base.command_filter is self._slot:
            self._base.command_filter = None
        self._detached = True

    def _check_attached(self) -> None:
        if self._detached:
            raise RuntimeError("this ICBFSafetyWrapper was detached from its env: it no longer filters")

    # gymnasium VectorEnv surface, delegated
    def __getattr__(self, name):
        if name.startswith("_"):
            raise AttributeError(name)
        return getattr(self.env, name)

    @property
    def unwrapped(self):
        return self._base

    @property
    def swarm(self):
        return self._base.swarm

    def set_momentum_gradient(self, fn) -> None:
        """The hook of ``FilterConfig(momentum="paper")``: ``fn() -> (E N, d)`` array."""
        if fn is not None and not callable(fn):
            raise TypeError("set_momentum_gradient needs a callable () -> (E N, d) array, or None")
        if fn is None and self.filter_config.needs_momentum_gradient:
            raise ValueError(
                "FilterConfig.momentum='paper' needs its gradient hook: "
                "set_momentum_gradient(None) would leave it without one"
            )
        self._momentum_gradient = fn
        self.safety_filter.momentum.gradient = fn

    @property
    def filter_counters(self) -> dict:
        """Running totals over all scenes: the filter's counters and the scenes' trigger counts."""
        triggers = int(sum(m["mpc_icbf_triggers"] for m in self.swarm.episode_metrics()))
        return {"mpc_icbf_triggers": triggers, **self.safety_filter.counters}

    def _bind(self) -> None:
        """Re-bind after any scene was reset: new walls for those scenes; every other scene keeps
        its filter state (previous command, momentum)."""
        sw = self.swarm
        if sw.worlds is None:
            raise RuntimeError("call reset() before step()")
        f = self.safety_filter
        worlds = sw.world_list
        new_scenes = (
            np.ones(sw.num_envs, dtype=bool) if self._scene_episode is None else sw.scene_episode != self._scene_episode
        )
        keep = None
        if self._scene_episode is not None and not new_scenes.all():
            keep = f.agent_state()
        if self._worlds is None or any(a is not b for a, b in zip(worlds, self._worlds)):
            self._tiles = TiledWalls(worlds, self._pitch)
            self._worlds = list(worlds)
            self._row_offset = np.repeat(self._tiles.offsets, sw.n, axis=0)
        f.reset(self._tiles, sw.rows)
        if keep is not None:
            rows = np.repeat(new_scenes, sw.n)
            fresh = f.agent_state()
            for key, arr in keep.items():
                arr[rows] = fresh[key][rows]
            f.set_agent_state(keep)
        f.momentum.gradient = self._momentum_gradient
        f.momentum.route = self._route if self.filter_config.momentum_route else None
        self._scene_episode = sw.scene_episode.copy()
        self._episode = sw.episode

    def _tiled(self, arr: np.ndarray, idx) -> np.ndarray:
        out = np.array(arr, dtype=float, copy=True)
        out[:, idx[:2]] += self._row_offset
        return out

    def _route(self) -> np.ndarray:
        return self.swarm.route_waypoints() + self._row_offset

    def filter_actions(self, actions) -> tuple[np.ndarray, dict]:
        """(E, N, m) or (E N, m) proposals -> (E N, m) safe commands and the (E N,) report."""
        return self._filter(actions)[:2]

    def _filter(self, actions):
        self._check_attached()
        sw = self.swarm
        if self._scene_episode is None or self._episode != sw.episode:
            self._bind()
        u = sw.validate_actions(actions)
        # the env's Box rule before the filter (as for unfiltered commands): outside the action Box
        # (its float32 bounds) -> clipped and reported, or refused with out_of_box="error"
        u, clipped = sw.box_rule(u)
        t0 = time.perf_counter()
        pi = np.asarray(sw.model.pos_idx)
        x = self._tiled(sw.state, pi)
        goals = sw.goals.copy()
        goals[:, :2] += self._row_offset
        f = self.safety_filter
        tree = None if f.use_kernels else cKDTree(x[:, pi])
        safe, rep = f.filter(x, u, goals=goals, tree=tree)
        self.last_filter_time = time.perf_counter() - t0
        sw.record_filter_report(rep["triggered"])
        return safe, rep, clipped

    def reset(self, *, seed=None, options=None):
        self._check_attached()
        obs, infos = self.env.reset(seed=seed, options=options)
        self._bind()
        return obs, infos

    def step(self, actions):
        self._check_attached()
        return self.env.step(actions)

    def episode_metrics(self, k: int | None = None):
        return self._base.episode_metrics(k)

    def state(self):
        return self._base.state()

    def close(self, **kwargs):
        return self.env.close(**kwargs)


class _CommandFilter:
    """The vector env's command slot: (E N, m) -> (safe commands, ``filter_*`` info arrays)."""

    def __init__(self, wrapper: VectorICBFSafetyWrapper):
        self.wrapper = wrapper

    def __call__(self, actions):
        safe, rep, clipped = self.wrapper._filter(actions)
        extra = {f"filter_{k}": v for k, v in rep.items()}
        extra["action_clipped"] = clipped  # the proposal's, not the (always in-box) filtered command's
        return safe, extra

    def reset_info(self, rows: int) -> dict:
        """The report keys at a reset (nothing filtered yet), as the ParallelEnv wrapper gives them."""
        info = {f"filter_{k}": np.zeros(rows, dtype=bool) for k in REPORT_KEYS}
        info["filter_min_barrier"] = np.full(rows, np.inf)
        info["filter_correction"] = np.zeros(rows)
        info["filter_n_constraints"] = np.zeros(rows, dtype=np.int64)
        return info
