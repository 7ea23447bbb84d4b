"""PettingZoo ParallelEnv adapter over the batched ``Swarm`` core: dicts in, dicts out.

Agents stay for the whole episode (a fixed agent set, as SuperSuit, RLlib and TorchRL expect);
``terminations`` are always False and every agent is truncated together at ``max_steps``.
"""

from __future__ import annotations

import gymnasium
import numpy as np
from pettingzoo import ParallelEnv
from pettingzoo.utils import parallel_to_aec, wrappers

from .swarm import Swarm, SwarmConfig

__all__ = ["MAICBFParallelEnv", "parallel_env", "env", "raw_env"]


class MAICBFParallelEnv(ParallelEnv):
    """Quadrotor (or double-integrator) swarm in an empty or maze world.

    Keyword options are those of :class:`maicbf_env.swarm.SwarmConfig` (``n_agents``, ``world``,
    ``dynamics``, ``max_steps``, ``area_size``, ``agent_radius``, ``sensing_radius``,
    ``n_neighbors``, ``clip_actions``, ``scenario`` ...) plus ``render_mode``.
    The batched core is ``env.swarm`` (also reachable as ``env.unwrapped.swarm``).
    """

    metadata = {
        "render_modes": ["human", "rgb_array"],
        "name": "maicbf_swarm_v0",
        "is_parallelizable": True,
        "render_fps": 20,
    }

    def __init__(self, render_mode: str | None = None, **kwargs):
        if render_mode not in (None, "human", "rgb_array"):
            raise ValueError(f"render_mode must be None, 'human' or 'rgb_array', got {render_mode!r}")
        self.swarm = Swarm(SwarmConfig(**kwargs))
        self.render_mode = render_mode
        self.possible_agents = [f"agent_{i}" for i in range(self.swarm.n)]
        self._agent_index = {a: i for i, a in enumerate(self.possible_agents)}
        self.agents: list[str] = []
        lo, hi = self.swarm.action_bounds()
        self._action_space = gymnasium.spaces.Box(lo.astype(np.float32), hi.astype(np.float32), dtype=np.float32)
        self._observation_space = gymnasium.spaces.Box(-np.inf, np.inf, (self.swarm.obs_dim,), dtype=np.float32)
        # PettingZoo's global-state API (centralized critics, TorchRL's return_state=True)
        self.state_space = gymnasium.spaces.Box(-np.inf, np.inf, (self.swarm.state_dim_global,), dtype=np.float32)
        self._renderer = None
        self._renderer_walls = None
        self._last_info = None
        self.render_label = "unfiltered"  # ICBFSafetyWrapper sets "filtered (mpc-icbf)" etc.
        # Set by ICBFSafetyWrapper: (N, m) commands -> (safe commands, info arrays to merge).  It sits
        # here, between the actions and the core, so that every path to the swarm (wrappers between
        # the filter and this env, this env's own step) applies filtered commands only.
        self.command_filter = None
        self._filter_tally = [0, 0]  # this episode's filter-modified and backup agent-steps (the frames' counters)
        self._filter_marks = None  # agents modified / backed up since the last frame (the frames' marks)

    @property
    def config(self) -> SwarmConfig:
        return self.swarm.config

    @property
    def layout(self):
        """The observation layout (``maicbf_env.obs.ObsLayout``): the slices of every observation."""
        return self.swarm.layout

    def state(self) -> np.ndarray:
        """Global state, flat float32 of length N (n + d): each agent's full state then its goal,
        in agent order (``[x_0, goal_0, x_1, goal_1, ...]``); see ``state_space``."""
        if self.swarm.world is None:
            raise RuntimeError("call reset() before state()")
        return self.swarm.global_state()

    # one shared Box per env (no functools.lru_cache: on a method it would keep every env alive)
    def observation_space(self, agent: str) -> gymnasium.spaces.Box:
        self._check_agent(agent)
        return self._observation_space

    def action_space(self, agent: str) -> gymnasium.spaces.Box:
        self._check_agent(agent)
        return self._action_space

    def _check_agent(self, agent) -> None:
        if agent not in self._agent_index:
            raise ValueError(f"unknown agent {agent!r}; agents are agent_0 .. agent_{self.swarm.n - 1}")

    # ------------------------------------------------------------------ dict <-> array edge
    def actions_to_array(self, actions: dict) -> np.ndarray:
        """Dict of per-agent actions -> (N, m) array; ValueError naming unknown or missing agents."""
        if not isinstance(actions, dict):
            raise ValueError(f"actions must be a dict keyed by agent name, got {type(actions).__name__}")
        m = self.swarm.n_input
        if len(actions) == self.swarm.n and list(actions) == self.possible_agents:
            # the usual case (every agent, in agent order: none unknown, none missing): one
            # conversion and one check for the whole swarm; anything unusual falls through to the
            # per-agent path and its messages
            try:
                arr = np.array(list(actions.values()), dtype=float)
            except (ValueError, TypeError):
                arr = None
            if arr is not None and arr.shape == (self.swarm.n, m) and np.isfinite(arr).all():
                return arr
        unknown = [a for a in actions if a not in self._agent_index]
        if unknown:
            raise ValueError(f"unknown agent(s) in actions: {unknown[:5]}")
        missing = [a for a in self.agents if a not in actions]
        if missing:
            raise ValueError(
                f"missing action(s) for agent(s): {missing[:5]}"
                + (f" and {len(missing) - 5} more" if len(missing) > 5 else "")
            )
        arr = np.empty((self.swarm.n, m))
        for a, v in actions.items():
            try:
                v = np.asarray(v, dtype=float)
            except (ValueError, TypeError):
                raise ValueError(f"action for {a} must be a numeric vector of shape ({m},), got {v!r:.80}") from None
            if v.shape != (m,):
                raise ValueError(f"action for {a} must have shape ({m},), got {v.shape}")
            if not np.all(np.isfinite(v)):
                raise ValueError(f"action for {a} is not finite: {v}")
            arr[self._agent_index[a]] = v
        return arr

    def _dicts(self, obs: np.ndarray, info: dict[str, np.ndarray]):
        names = self.possible_agents
        obs_d = dict(zip(names, obs))
        keys = tuple(info)
        if not keys:
            return obs_d, {a: {} for a in names}
        cols = [np.asarray(v).tolist() for v in info.values()]
        # one dict per agent with every key in order (copies of one template), then filled a key at
        # a time from that key's list: the same dicts as a comprehension, at about half its cost
        template = dict.fromkeys(keys)
        rows = [template.copy() for _ in names]
        for key, col in zip(keys, cols):
            for row, value in zip(rows, col):
                row[key] = value
        return obs_d, dict(zip(names, rows))

    # ------------------------------------------------------------------ API
    def reset(self, seed: int | None = None, options: dict | None = None):
        obs, info = self.swarm.reset(seed=seed, options=options)
        self._filter_tally = [0, 0]
        self._filter_marks = None
        self.agents = list(self.possible_agents)
        self._last_info = info
        obs_d, infos = self._dicts(obs, info)
        if self.render_mode == "human":
            self.render()
        return obs_d, infos

    def step(self, actions: dict):
        if not self.agents:
            raise RuntimeError("episode is over: call reset() before step()")
        return self.finish_step(self._step_core(self.actions_to_array(actions)))

    def _step_core(self, u):
        if self.command_filter is None:
            return self.swarm.step(u)
        u, extra = self.command_filter(u)
        res = self.swarm.step(u)
        res.info.update(extra)
        if "filter_modified" in extra and "filter_backup" in extra:
            mod, bak = np.asarray(extra["filter_modified"], bool), np.asarray(extra["filter_backup"], bool)
            self._filter_tally[0] += int(np.count_nonzero(mod))
            self._filter_tally[1] += int(np.count_nonzero(bak))
            if self.render_mode is not None:
                marks = self._filter_marks
                self._filter_marks = (mod.copy(), bak.copy()) if marks is None else (marks[0] | mod, marks[1] | bak)
        return res

    def step_array(self, actions: np.ndarray):
        """Batch API: (N, m) actions -> the Swarm's StepResult (arrays), no dicts."""
        if not self.agents:
            raise RuntimeError("episode is over: call reset() before step()")
        res = self._step_core(actions)
        self._last_info = res.info
        if res.truncated.any() or res.terminated.any():
            self.agents = []
        return res

    def finish_step(self, res):
        """The PettingZoo dicts of a core StepResult (and the end-of-episode bookkeeping)."""
        self._last_info = res.info
        obs_d, infos = self._dicts(res.obs, res.info)
        names = self.possible_agents
        rewards = dict(zip(names, res.reward.tolist()))
        any_term, any_trunc = bool(res.terminated.any()), bool(res.truncated.any())
        # on almost every step no agent ends: one shared value, no per-agent list (same dict)
        terms = dict(zip(names, res.terminated.tolist())) if any_term else dict.fromkeys(names, False)
        truncs = dict(zip(names, res.truncated.tolist())) if any_trunc else dict.fromkeys(names, False)
        if any_term or any_trunc:
            self.agents = []
        if self.render_mode == "human":
            self.render()
        return obs_d, rewards, terms, truncs, infos

    def episode_metrics(self) -> dict:
        return self.swarm.episode_metrics()

    def render(self):
        if self.render_mode is None:
            gymnasium.logger.warn("render() called without a render_mode; pass render_mode='rgb_array' or 'human'")
            return None
        from .render import SwarmRenderer

        data = self.swarm.render_data()
        if self._renderer is None or self._renderer_walls is not data["walls"]:  # a new maze each reset
            if self._renderer is not None:
                self._renderer.close()
            side = self.config.area_size
            # ~32 px per metre (agents of r = 0.1 m about 6 px wide) within 640..1280 px
            self._renderer = SwarmRenderer(
                data["area"],
                data["walls"],
                self.config.agent_radius,
                size_px=int(np.clip(32 * side, 640, 1280)),
                legend=True,
                min_agent_px=5.0,
                title=f"{self.config.world}, N={self.swarm.n}, {self.render_label}",
                header=3,
                filter_legend=True,
            )
            self._renderer_walls = data["walls"]
        info = self._last_info or {}
        collided = None
        if "collision_agent" in info:
            collided = np.asarray(info["collision_agent"]) | np.asarray(info["collision_wall"])
        ever = self.swarm.metrics.ever_collided
        text = f"t = {self.swarm.t * self.config.dt:6.1f} s   collided so far: {int(np.count_nonzero(ever))} agents"
        modified = backup = None
        if self.command_filter is None:
            text += "\nfilter off"
        else:  # marks: the agents the filter acted on since the last frame; counts: the episode's
            if self._filter_marks is not None:
                modified, backup = self._filter_marks
                self._filter_marks = None
            text += f"\nfilter on: {self._filter_tally[0]:,} commands modified, {self._filter_tally[1]:,} backups"
        frame = self._renderer.frame(
            data["positions"],
            data["goals"],
            collided=collided,
            reached=info.get("reached"),
            ever_collided=ever,
            step=self.swarm.t,
            text=text,
            modified=modified,
            backup=backup,
        )
        if self.render_mode == "rgb_array":
            return frame
        self._show(frame)
        return None

    def _show(self, frame: np.ndarray) -> None:
        import matplotlib.pyplot as plt

        if getattr(self, "_fig", None) is None:
            plt.ion()
            self._fig, ax = plt.subplots()
            ax.set_axis_off()
            self._im = ax.imshow(frame)
        else:
            self._im.set_data(frame)
        self._fig.canvas.draw_idle()
        plt.pause(0.001)

    def close(self):
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None
        if getattr(self, "_fig", None) is not None:
            import matplotlib.pyplot as plt

            plt.close(self._fig)
            self._fig = None

    def __getstate__(self):
        # the renderer and the cached spaces do not pickle; everything else is plain arrays
        state = self.__dict__.copy()
        state["_renderer"] = None
        state["_fig"] = None
        state.pop("_im", None)
        return state


def parallel_env(**kwargs) -> MAICBFParallelEnv:
    """The PettingZoo ParallelEnv: ``maicbf_env.parallel_env(n_agents=256, world='maze')``."""
    return MAICBFParallelEnv(**kwargs)


def raw_env(**kwargs):
    """The AEC version (PettingZoo's ``parallel_to_aec`` of the parallel env)."""
    return parallel_to_aec(parallel_env(**kwargs))


def env(**kwargs):
    """The AEC version with PettingZoo's standard order-enforcing wrapper."""
    return wrappers.OrderEnforcingWrapper(raw_env(**kwargs))
