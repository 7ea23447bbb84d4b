"""Glue for the usual MARL clients (their packages are imported only when a helper is called).

from maicbf_env.utils import sb3_vec_env
vec = sb3_vec_env(maicbf_env.parallel_env(n_agents=8), n_envs=2, seed=0)
model = stable_baselines3.PPO("MlpPolicy", vec, seed=0)      # parameter-shared PPO
"""

from __future__ import annotations

__all__ = ["sb3_vec_env"]


def sb3_vec_env(env, n_envs: int = 1, seed: int | None = None):
    """A stable-baselines3 VecEnv over a PettingZoo ParallelEnv (one sub-env per agent, through
    SuperSuit), that can be seeded.

    SuperSuit's ``concat_vec_envs_v1(..., base_class="stable_baselines3")`` returns a wrapper whose
    ``seed()`` calls ``ConcatVecEnv.seed``, which does not exist, so ``PPO(..., seed=0)`` fails with
    ``AttributeError: 'ConcatVecEnv' object has no attribute 'seed'``.  This VecEnv keeps the seed and
    passes it to the next ``reset(seed=...)`` instead (copies of the env get seed, seed + 1, ...).
    """
    import supersuit as ss
    from supersuit.vector.sb3_vector_wrapper import SB3VecEnvWrapper

    if not isinstance(n_envs, int) or n_envs < 1:
        raise ValueError(f"n_envs must be a positive integer, got {n_envs!r}")

    class SeededSB3VecEnv(SB3VecEnvWrapper):
        def __init__(self, venv, seed):
            super().__init__(venv)
            self._next_seed = seed

        def seed(self, seed=None):
            self._next_seed = seed
            return [None if seed is None else seed + i for i in range(self.num_envs)]

        def reset(self, seed=None, options=None):
            if seed is not None:
                self._next_seed = seed
            seed, self._next_seed = self._next_seed, None
            observations, self.reset_infos = self.venv.reset(seed=seed, options=options)
            return observations

    vec = ss.pettingzoo_env_to_vec_env_v1(env)
    vec = ss.concat_vec_envs_v1(vec, n_envs, num_cpus=0, base_class="gymnasium")
    return SeededSB3VecEnv(vec, seed)
