"""The maicbf_env swarm as a BenchMARL task (BenchMARL is built on TorchRL).

    pip install torch==2.13.0 torchvision==0.28.0   # your torch and ITS torchvision first (docs/clients.md)
    pip install -e ".[benchmarl]"                   # in its own venv: BenchMARL 1.5 pins torchrl<0.12
    python examples/benchmarl_task.py --algorithm mappo --agents 4 --iters 3
    python examples/benchmarl_task.py --algorithm ippo --safety      # through ICBFSafetyWrapper
    python examples/benchmarl_task.py --algorithm maddpg --model gnn   # GraphConv actor (torch_geometric)

In your own BenchMARL code:

    from benchmarl.algorithms import MappoConfig
    from benchmarl.experiment import Experiment, ExperimentConfig
    from benchmarl.models.mlp import MlpConfig
    from benchmarl_task import MAICBFSwarmTask     # examples/ on sys.path, or copy the class

    task = MAICBFSwarmTask("swarm", {"n_agents": 8, "world": "maze", "max_steps": 500, "safety": True})
    Experiment(task=task, algorithm_config=MappoConfig.get_from_yaml(), model_config=MlpConfig.get_from_yaml(),
               critic_model_config=MlpConfig.get_from_yaml(), seed=0, config=ExperimentConfig.get_from_yaml()).run()

The task config is the env's keyword options (``maicbf_env.parallel_env(**config)``) plus ``safety``:
``False`` (raw env), ``True`` (``ICBFSafetyWrapper`` with its defaults) or a dict of ``FilterConfig``
options.  Actions are continuous only.  The env gives BenchMARL the global state (``env.state()``)
for centralised critics (MAPPO, MADDPG ...), and the per-agent infos (``cost``, ``collision_*``,
``input_violation``, ``filter_*`` ...) reach the collected batches, where BenchMARL's logger records
their means as ``collection/agent/info/<key>`` (``min_distance`` is ``inf`` when an agent senses no
neighbour, so its mean is often ``inf``).
"""

from __future__ import annotations

import argparse
import copy
from typing import Callable, Dict, List, Optional

import torch
from benchmarl.environments.common import TaskClass
from torchrl.data import Composite
from torchrl.envs import EnvBase
from torchrl.envs.libs.pettingzoo import PettingZooWrapper

import maicbf_env

_SAFETY_KEY = "safety"


def make_env(config: dict, seed: Optional[int] = None, device="cpu") -> EnvBase:
    """The TorchRL env BenchMARL runs: the PettingZoo ParallelEnv (optionally filtered) in TorchRL's
    ``PettingZooWrapper`` (no ``parallel=`` keyword: TorchRL detects a ParallelEnv by its type)."""
    config = dict(config)
    safety = config.pop(_SAFETY_KEY, False)
    env = maicbf_env.parallel_env(**config)
    if safety:
        from maicbf_env.wrappers import ICBFSafetyWrapper

        env = ICBFSafetyWrapper(env, **(safety if isinstance(safety, dict) else {}))
    return PettingZooWrapper(env, return_state=True, seed=seed, device=device)


class MAICBFSwarmTask(TaskClass):
    """A BenchMARL ``TaskClass`` for the maicbf_env swarm (one agent group ``"agent"``)."""

    def get_env_fun(
        self, num_envs: int, continuous_actions: bool, seed: Optional[int], device
    ) -> Callable[[], EnvBase]:
        if not continuous_actions:
            raise ValueError("the maicbf_env swarm has continuous actions only")
        config = copy.deepcopy(self.config)
        # num_envs is ignored: BenchMARL wraps a non-vectorised env in a SerialEnv of num_envs copies
        return lambda: make_env(config, seed=seed, device=device)

    def supports_continuous_actions(self) -> bool:
        return True

    def supports_discrete_actions(self) -> bool:
        return False

    def has_state(self) -> bool:
        return True

    def has_render(self, env: EnvBase) -> bool:
        return False

    def max_steps(self, env: EnvBase) -> int:
        return int(env._env.unwrapped.config.max_steps)

    def group_map(self, env: EnvBase) -> Dict[str, List[str]]:
        return env.group_map

    def _only(self, env: EnvBase, key: str) -> Composite:
        spec = env.observation_spec.clone()
        for group in self.group_map(env):
            for k in list(spec[group].keys()):
                if k != key:
                    del spec[group][k]
        del spec["state"]
        return spec

    def observation_spec(self, env: EnvBase) -> Composite:
        return self._only(env, "observation")

    def info_spec(self, env: EnvBase) -> Optional[Composite]:
        return self._only(env, "info")

    def state_spec(self, env: EnvBase) -> Optional[Composite]:
        return Composite({"state": env.observation_spec["state"].clone()})

    def action_spec(self, env: EnvBase) -> Composite:
        return env.full_action_spec

    def action_mask_spec(self, env: EnvBase) -> Optional[Composite]:
        return None

    @staticmethod
    def env_name() -> str:
        return "maicbf_env"


def actor_model(kind: str = "mlp"):
    """BenchMARL model configs: ``"mlp"``, or ``"gnn"`` = MLP -> GraphConv over the fully connected
    agent graph -> MLP (needs torch_geometric).  BenchMARL's ``topology="from_pos"`` (edges within a
    radius) needs a per-agent position entry in the observation tensordict, which this env does not
    give (its observation is one flat vector, positions relative to the goal): not used here."""
    from benchmarl.models.mlp import MlpConfig

    def mlp(cells):
        return MlpConfig(num_cells=cells, layer_class=torch.nn.Linear, activation_class=torch.nn.Tanh)

    if kind == "mlp":
        return mlp([32, 32])
    if kind == "gnn":
        import torch_geometric
        from benchmarl.models import GnnConfig, SequenceModelConfig

        gnn = GnnConfig(
            topology="full", self_loops=False, gnn_class=torch_geometric.nn.conv.GraphConv, gnn_kwargs={"aggr": "add"}
        )
        return SequenceModelConfig(model_configs=[mlp([32]), gnn, mlp([32])], intermediate_sizes=[32, 32])
    raise ValueError(f"model must be 'mlp' or 'gnn', got {kind!r}")


def experiment(
    algorithm: str = "mappo",
    n_agents: int = 4,
    iters: int = 3,
    safety: bool = False,
    seed: int = 0,
    max_steps: int = 50,
    frames_per_batch: int = 200,
    world: str = "empty",
    save_folder: str | None = None,
    model: str = "mlp",
):
    """A tiny BenchMARL experiment on the swarm (CPU, no evaluation, CSV logger only); the critic is
    an MLP (MAPPO's on the global state)."""
    from benchmarl.algorithms import IppoConfig, MaddpgConfig, MappoConfig
    from benchmarl.experiment import Experiment, ExperimentConfig

    algorithms = {"mappo": MappoConfig, "ippo": IppoConfig, "maddpg": MaddpgConfig}
    if algorithm not in algorithms:
        raise ValueError(f"algorithm must be one of {sorted(algorithms)}, got {algorithm!r}")
    cfg = ExperimentConfig.get_from_yaml()
    cfg.sampling_device = cfg.train_device = cfg.buffer_device = "cpu"
    cfg.max_n_iters = iters
    cfg.max_n_frames = None
    cfg.on_policy_collected_frames_per_batch = frames_per_batch
    cfg.on_policy_n_envs_per_worker = 1
    cfg.on_policy_n_minibatch_iters = 2
    cfg.on_policy_minibatch_size = min(100, frames_per_batch)
    cfg.off_policy_collected_frames_per_batch = frames_per_batch  # MADDPG
    cfg.off_policy_n_envs_per_worker = 1
    cfg.off_policy_n_optimizer_steps = 4
    cfg.off_policy_train_batch_size = min(100, frames_per_batch)
    cfg.off_policy_memory_size = 10 * frames_per_batch
    cfg.evaluation = False
    cfg.render = False
    cfg.loggers = ["csv"]
    cfg.create_json = False
    cfg.checkpoint_interval = 0
    cfg.checkpoint_at_end = False
    if save_folder is not None:
        cfg.save_folder = save_folder
    task = MAICBFSwarmTask("swarm", {"n_agents": n_agents, "world": world, "max_steps": max_steps, _SAFETY_KEY: safety})
    return Experiment(
        task=task,
        algorithm_config=algorithms[algorithm].get_from_yaml(),
        model_config=actor_model(model),
        critic_model_config=actor_model("mlp"),
        seed=seed,
        config=cfg,
    )


def main(argv=None) -> int:
    from maicbf_env.learning.training import positive_int

    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--algorithm", choices=["mappo", "ippo", "maddpg"], default="mappo")
    p.add_argument("--agents", type=positive_int, default=4)
    p.add_argument("--iters", type=positive_int, default=3)
    p.add_argument("--max-steps", type=positive_int, default=50)
    p.add_argument("--frames-per-batch", type=positive_int, default=200)
    p.add_argument("--world", choices=["empty", "maze"], default="empty")
    p.add_argument("--model", choices=["mlp", "gnn"], default="mlp", help="actor model (gnn needs torch_geometric)")
    p.add_argument("--safety", action="store_true", help="run the env through ICBFSafetyWrapper")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", default=None, help="BenchMARL save folder (default: the current directory)")
    a = p.parse_args(argv)
    torch.set_num_threads(1)
    exp = experiment(
        a.algorithm, a.agents, a.iters, a.safety, a.seed, a.max_steps, a.frames_per_batch, a.world, a.out, a.model
    )
    exp.run()
    print(f"done: {exp.n_iters_performed} iterations, {exp.total_frames} frames, results in {exp.folder_name}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
