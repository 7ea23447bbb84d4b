"""An SB3 ``VecEnv`` view of a ``vector_env``: one SB3 env per (scene, agent), no SuperSuit loop.

    from stable_baselines3 import PPO
    venv = maicbf_env.vector_env(64, n_agents=8, world="maze")
    model = PPO("MlpPolicy", maicbf_env.sb3_vec.SB3VecEnv(venv), seed=0).learn(100_000)

Every agent of every scene is one SB3 sub-env (parameter sharing, as SuperSuit's
``pettingzoo_env_to_vec_env_v1`` does): observations (E N, obs_dim), actions (E N, m), rewards and
dones (E N,).  A scene that ends is reset by the vector env (auto-reset); its agents' infos carry
``terminal_observation`` and ``TimeLimit.truncated``, as SB3 expects.  Works over
``ICBFSafetyWrapper(vector_env(...))`` too (SB3 then learns on filtered commands).
"""

from __future__ import annotations

import numpy as np
from stable_baselines3.common.vec_env.base_vec_env import VecEnv

__all__ = ["SB3VecEnv"]


class SB3VecEnv(VecEnv):
    """SB3's ``VecEnv`` over the E x N agents of a ``vector_env`` (see the module docstring)."""

    def __init__(self, venv, info_keys: tuple[str, ...] = ("cost", "reached")):
        base = venv.unwrapped
        if not getattr(base, "is_vector_swarm", False):
            raise TypeError(f"SB3VecEnv needs a maicbf_env vector_env, got {type(venv).__name__}")
        if not base.autoreset:
            raise ValueError("SB3VecEnv needs a vector_env with autoreset=True (SB3 never calls reset mid-run)")
        self.venv = venv
        self.info_keys = tuple(info_keys)
        self.E, self.N = base.num_envs, base.n_agents
        super().__init__(self.E * self.N, base.agent_observation_space, base.agent_action_space)
        self._actions = None
        self._seed = None

    def reset(self) -> np.ndarray:
        seed, self._seed = self._seed, None
        obs, _ = self.venv.reset(seed=seed)
        return obs.reshape(self.num_envs, -1)

    def step_async(self, actions: np.ndarray) -> None:
        self._actions = np.asarray(actions).reshape(self.E, self.N, -1)

    def step_wait(self):
        obs, rew, term, trunc, info = self.venv.step(self._actions)
        n = self.num_envs
        dones = (term | trunc).reshape(n)
        infos = [{} for _ in range(n)]
        for key in self.info_keys:
            if key in info:
                for i, v in enumerate(np.asarray(info[key]).reshape(n).tolist()):
                    infos[i][key] = v
        if dones.any():
            final = info["final_obs"].reshape(n, -1)
            truncated = (trunc & ~term).reshape(n)
            for i in np.flatnonzero(dones):
                infos[i]["terminal_observation"] = final[i]
                infos[i]["TimeLimit.truncated"] = bool(truncated[i])
        return obs.reshape(n, -1), rew.reshape(n).astype(np.float32), dones, infos

    def seed(self, seed: int | None = None):
        self._seed = seed
        return [None if seed is None else seed + k for k in range(self.E)]

    def close(self) -> None:
        self.venv.close()

    def get_attr(self, attr_name, indices=None):
        return [getattr(self.venv.unwrapped, attr_name)] * len(self._get_indices(indices))

    def set_attr(self, attr_name, value, indices=None) -> None:
        setattr(self.venv.unwrapped, attr_name, value)

    def env_method(self, method_name, *method_args, indices=None, **method_kwargs):
        out = getattr(self.venv.unwrapped, method_name)(*method_args, **method_kwargs)
        return [out] * len(self._get_indices(indices))

    def env_is_wrapped(self, wrapper_class, indices=None):
        return [False] * len(self._get_indices(indices))

    def get_images(self):
        return []
