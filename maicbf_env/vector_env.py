"""Many scenes in one batched step: ``vector_env(num_envs=E, n_agents=N, **options)``.

``VectorSwarm`` is the core: E independent scenes of N agents held as (E N, ...) arrays in
scene-major order and stepped together (one dynamics map, one neighbour search that never
crosses scenes, one batched wall and route query: ``scene_worlds``).  ``MAICBFVectorEnv`` is its
Gymnasium-style edge: arrays (E, N, ...) in and out, infos as (E, N) arrays, auto-reset per scene.

Seeding rule (Gymnasium's vector convention): ``reset(seed=s)`` seeds scene k with ``s + k``; a
list of E seeds seeds scene k with ``seeds[k]``.  Scene k is then bit for bit
``parallel_env(**options).reset(seed=s + k)`` stepped with the same actions, episode after
episode (an auto-reset draws the scene's next episode from its own generator, as a later
``reset()`` without a seed does).

Auto-reset (``autoreset=True``, the default) follows Gymnasium's ``AutoresetMode.SAME_STEP``: the
step on which a scene's episode ends returns the first observation of its next episode, with the
last one in ``infos["final_obs"]`` (E, N, obs_dim), the ended step's infos in
``infos["final_info"]`` and the episode's metric summary in ``infos["final_metrics"]`` (a list,
None for scenes that did not end); ``infos["_final_obs"]`` (E,) says which scenes ended.
``autoreset=False`` (evaluation): stepping after the episode ended raises.
"""

from __future__ import annotations

import gymnasium
import numpy as np
from gymnasium.vector import AutoresetMode

from .scenes import VectorSwarm, swarm_config
from .swarm import SwarmConfig

__all__ = ["VectorSwarm", "MAICBFVectorEnv", "vector_env", "swarm_config"]


class MAICBFVectorEnv(gymnasium.vector.VectorEnv):
    """E independent swarm scenes as one vectorized env: arrays (E, N, ...) in and out.

    Spaces: ``single_observation_space`` / ``single_action_space`` are one scene's, (N, obs_dim)
    and (N, m); ``observation_space`` / ``action_space`` the batch's; ``agent_observation_space`` /
    ``agent_action_space`` one agent's.  ``state()`` is (E, N (n + d)) for centralized critics.
    The batched core is ``env.swarm`` (a ``VectorSwarm``).
    """

    metadata = {"autoreset_mode": AutoresetMode.SAME_STEP, "render_modes": []}
    is_vector_swarm = True  # ICBFSafetyWrapper(vector_env(...)) dispatches on it

    def __init__(self, num_envs: int, autoreset: bool = True, **options):
        if not isinstance(autoreset, bool):
            raise ValueError(f"autoreset must be True or False, got {autoreset!r}")
        self.swarm = VectorSwarm(num_envs, swarm_config(**options))
        sw = self.swarm
        self.num_envs = sw.num_envs
        self.n_agents = sw.n
        self.autoreset = autoreset
        if not autoreset:
            self.metadata = {**self.metadata, "autoreset_mode": AutoresetMode.DISABLED}
        lo, hi = sw.action_bounds()
        lo32, hi32 = lo.astype(np.float32), hi.astype(np.float32)
        N, E = sw.n, sw.num_envs
        self.agent_action_space = gymnasium.spaces.Box(lo32, hi32, dtype=np.float32)
        self.agent_observation_space = gymnasium.spaces.Box(-np.inf, np.inf, (sw.obs_dim,), dtype=np.float32)
        self.single_action_space = gymnasium.spaces.Box(np.tile(lo32, (N, 1)), np.tile(hi32, (N, 1)), dtype=np.float32)
        self.single_observation_space = gymnasium.spaces.Box(-np.inf, np.inf, (N, sw.obs_dim), dtype=np.float32)
        self.action_space = gymnasium.spaces.Box(np.tile(lo32, (E, N, 1)), np.tile(hi32, (E, N, 1)), dtype=np.float32)
        self.observation_space = gymnasium.spaces.Box(-np.inf, np.inf, (E, N, sw.obs_dim), dtype=np.float32)
        self.state_space = gymnasium.spaces.Box(-np.inf, np.inf, (E, sw.state_dim_global), dtype=np.float32)
        # set by ICBFSafetyWrapper: (E N, m) commands -> (safe commands, info arrays to merge)
        self.command_filter = None
        self._done = np.ones(E, dtype=bool)
        self.render_mode = None

    @property
    def config(self) -> SwarmConfig:
        return self.swarm.config

    @property
    def layout(self):
        return self.swarm.layout

    def state(self) -> np.ndarray:
        return self.swarm.global_state()

    def _shape(self, obs, info):
        E, N = self.num_envs, self.n_agents
        return obs.reshape(E, N, -1), {k: v.reshape(E, N, *np.shape(v)[1:]) for k, v in info.items()}

    def reset(self, *, seed=None, options: dict | None = None):
        """All scenes, or those of ``options["reset_mask"]`` ((E,) bool, Gymnasium's partial reset)."""
        options = dict(options or {})
        mask = options.pop("reset_mask", None)
        scenes = None
        if mask is not None:
            mask = np.asarray(mask)
            if mask.shape != (self.num_envs,) or mask.dtype != bool:
                raise ValueError(f"reset_mask must be a bool array of shape ({self.num_envs},), got {mask!r}")
            scenes = np.flatnonzero(mask)
        obs, info = self.swarm.reset(seed=seed, options=options, scenes=scenes)
        self._done[slice(None) if scenes is None else scenes] = False
        if self.command_filter is not None:
            info.update(self.command_filter.reset_info(self.swarm.rows))
        return self._shape(obs, info)

    @property
    def unwrapped(self):
        return self

    def step(self, actions):
        if self._done.any():
            raise RuntimeError("a scene's episode is over (autoreset=False): call reset() before step()")
        sw = self.swarm
        u = actions
        if self.command_filter is not None:  # it validates the proposals (shape, finite) first
            u, extra = self.command_filter(u)
        res = sw.step(u)
        info = res.info
        if self.command_filter is not None:
            info.update(extra)
        obs = res.obs
        E, N = self.num_envs, self.n_agents
        ended = res.truncated.reshape(E, N)[:, 0] | res.terminated.reshape(E, N).any(axis=1)
        obs_out, info_out = self._shape(obs, info)
        if ended.any():
            if self.autoreset:
                final_obs = obs_out.copy()
                final_info = {k: v.copy() for k, v in info_out.items()}
                metrics = [sw.episode_metrics(k) if ended[k] else None for k in range(E)]
                ks = np.flatnonzero(ended)
                new_obs, new_info = sw.reset(scenes=ks)
                if self.command_filter is not None:
                    new_info.update(self.command_filter.reset_info(sw.rows))
                new_obs, new_info = self._shape(new_obs, new_info)
                obs_out = np.where(ended[:, None, None], new_obs, obs_out)
                info_out = dict(info_out)
                info_out["final_obs"] = final_obs
                info_out["final_info"] = final_info
                info_out["final_metrics"] = metrics
                info_out["_final_obs"] = ended.copy()
                info_out["_final_info"] = ended.copy()
            else:
                self._done |= ended
        return (obs_out, res.reward.reshape(E, N), res.terminated.reshape(E, N), res.truncated.reshape(E, N), info_out)

    def episode_metrics(self, k: int | None = None):
        return self.swarm.episode_metrics(k)

    def close(self, **kwargs):
        pass


def vector_env(num_envs: int, n_agents: int = 64, autoreset: bool = True, **options) -> MAICBFVectorEnv:
    """E scenes of N agents stepped as one batch: ``maicbf_env.vector_env(num_envs=256, n_agents=8,
    world="maze")``; every ``parallel_env`` option applies to each scene."""
    return MAICBFVectorEnv(num_envs, autoreset=autoreset, n_agents=n_agents, **options)
