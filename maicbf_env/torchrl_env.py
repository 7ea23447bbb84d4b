"""A native TorchRL ``EnvBase`` over ``vector_env``: batch size [E], one group "agents" of N.

    from maicbf_env.torchrl_env import MAICBFTorchRLEnv
    env = MAICBFTorchRLEnv(num_envs=64, n_agents=8, world="maze")        # any vector_env option
    td = env.rollout(100)             # td["agents", "observation"]: (E, T, N, obs_dim)

The layout follows TorchRL's VMAS wrapper: ``("agents", "observation")`` (E, N, obs_dim),
``("agents", "action")`` (E, N, m) bounded by the action Box, ``("agents", "reward")`` (E, N, 1),
``("agents", "info", key)`` (E, N) for the env's info keys, ``state`` (E, N (n + d)) for
centralized critics, and ``done`` / ``terminated`` / ``truncated`` (E, 1) per scene.  TorchRL's
partial resets (``"_reset"`` (E, 1)) reset only those scenes.  ``safety=`` takes
``ICBFSafetyWrapper``'s options ("mpc-icbf", a ``FilterConfig`` or a dict) and filters every step.
Needs the ``torchrl`` extra.
"""

from __future__ import annotations

import numpy as np
import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.data import Bounded, Categorical, Composite, Unbounded
from torchrl.envs import EnvBase

from .vector_env import vector_env

__all__ = ["MAICBFTorchRLEnv", "INFO_KEYS"]

INFO_KEYS = ("cost", "cost_input", "collision_agent", "collision_wall", "input_violation", "reached")


class MAICBFTorchRLEnv(EnvBase):
    """TorchRL env of E scenes x N agents (see the module docstring)."""

    def __init__(self, num_envs: int, n_agents: int = 8, safety=None, info_keys=INFO_KEYS, **options):
        venv = vector_env(num_envs, n_agents=n_agents, autoreset=False, **options)
        if safety is not None:
            from .runner import safety_config
            from .wrappers import ICBFSafetyWrapper

            config = safety_config(safety)
            venv = ICBFSafetyWrapper(venv, config=config) if config is not None else venv
        self.venv = venv
        base = venv.unwrapped
        E, N = base.num_envs, base.n_agents
        super().__init__(device="cpu", batch_size=torch.Size([E]))
        self.n_agents, self.info_keys = N, tuple(info_keys)
        obs_dim = base.swarm.obs_dim
        lo, hi = base.swarm.action_bounds()
        m = len(lo)
        group = (E, N)
        self.observation_spec = Composite(
            agents=Composite(
                observation=Unbounded(shape=(*group, obs_dim), dtype=torch.float32),
                info=Composite({k: Unbounded(shape=group, dtype=torch.float32) for k in self.info_keys}, shape=group),
                shape=group,
            ),
            state=Unbounded(shape=(E, base.swarm.state_dim_global), dtype=torch.float32),
            shape=(E,),
        )
        self.action_spec = Composite(
            agents=Composite(
                action=Bounded(
                    low=torch.as_tensor(np.tile(lo, (E, N, 1)), dtype=torch.float32),
                    high=torch.as_tensor(np.tile(hi, (E, N, 1)), dtype=torch.float32),
                    shape=(*group, m),
                    dtype=torch.float32,
                ),
                shape=group,
            ),
            shape=(E,),
        )
        self.reward_spec = Composite(
            agents=Composite(reward=Unbounded(shape=(*group, 1), dtype=torch.float32), shape=group), shape=(E,)
        )
        flag = {k: Categorical(n=2, shape=(E, 1), dtype=torch.bool) for k in ("done", "terminated", "truncated")}
        self.done_spec = Composite(flag, shape=(E,))
        self._seed = None

    def _out(self, obs, info, reward=None, term=None, trunc=None) -> TensorDictBase:
        E, N = self.batch_size[0], self.n_agents
        agents = {
            "observation": torch.as_tensor(obs, dtype=torch.float32),
            "info": TensorDict(
                {k: torch.as_tensor(np.asarray(info[k], dtype=np.float32)) for k in self.info_keys}, batch_size=(E, N)
            ),
        }
        if reward is not None:
            agents["reward"] = torch.as_tensor(reward, dtype=torch.float32).unsqueeze(-1)
        term = np.zeros((E, N), bool) if term is None else term
        trunc = np.zeros((E, N), bool) if trunc is None else trunc
        t = torch.as_tensor(term.any(axis=1, keepdims=True))
        tr = torch.as_tensor(trunc.any(axis=1, keepdims=True))
        return TensorDict(
            {
                "agents": TensorDict(agents, batch_size=(E, N)),
                "state": torch.as_tensor(self.venv.unwrapped.state()),
                "terminated": t,
                "truncated": tr,
                "done": t | tr,
            },
            batch_size=(E,),
        )

    def _reset(self, tensordict: TensorDictBase | None = None, **kwargs) -> TensorDictBase:
        options = {}
        if tensordict is not None and "_reset" in tensordict.keys():
            mask = tensordict.get("_reset").reshape(-1).cpu().numpy().astype(bool)
            if not mask.all():
                options["reset_mask"] = mask
        seed, self._seed = self._seed, None
        obs, info = self.venv.reset(seed=seed, options=options or None)
        return self._out(obs, info)

    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        act = tensordict.get(("agents", "action")).detach().cpu().numpy().astype(np.float64)
        obs, rew, term, trunc, info = self.venv.step(act)
        return self._out(obs, info, rew, term, trunc)

    def _set_seed(self, seed: int | None):
        self._seed = seed
        return seed
