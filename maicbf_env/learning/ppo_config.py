"""The PPO part of the on-policy baselines' configs (MAPPO, InforMARL), checked on construction.

Each field is also a ``maicbf train mappo|informarl`` option (``maicbf_env/config_cli.py``); the
method's config (``baselines/mappo.py``'s ``MAPPOConfig``) adds the run's fields.  The training
reward's settings are two groups, ``task_reward`` (``--task-*``) and ``env_reward``
(``--collision-penalty``, ``--cap-progress``, ``--collision-margin``); ``from_dict`` reads the flat
keys of older checkpoints (``task_goal_reward``, ``train_collision_penalty``, ...).
"""

from __future__ import annotations

from dataclasses import dataclass

from maicbf_env.config_cli import (
    finite,
    from_dict,
    group,
    in_range,
    non_negative,
    non_negative_int,
    one_of,
    option,
    positive,
    positive_int,
    require,
    to_dict,
)

__all__ = ["PPOConfig", "TaskRewardConfig", "EnvRewardConfig", "REWARDS"]

REWARDS = ("task", "env")


@dataclass
class TaskRewardConfig:
    """InforMARL's navigation reward (``reward="task"``, ``train_reward.TaskReward``)."""

    cli_prefix = "task"
    dist_weight: float = option(1.0, help="weight of the distance to the goal")
    goal_reward: float = option(5.0, aliases=("--goal-reward",), help="per step at the goal (InforMARL's goal_rew)")
    collision_penalty: float = option(5.0, help="per agent-step in collision (InforMARL's collision_rew)")

    def __post_init__(self):
        non_negative(self, "dist_weight", "goal_reward", "collision_penalty")


@dataclass
class EnvRewardConfig:
    """Training-only changes to the env's reward (``reward="env"``, ``train_reward.TrainReward``;
    that module has the why and the measurements, benchmarks/results/archive/baselines_record.md,
    "Training reward and schedules"): the penalty per agent-step in collision (the env's is 1), a
    margin outside collisions, and the progress term capped at the distance flown (in the maze an
    unfiltered agent earns whole cells of progress by flying through a wall).  Evaluation, the logged
    ``episode_return`` and every table use the env's own reward."""

    cli_prefix = ""
    collision_penalty: float = option(1.0, help="penalty per agent-step in collision (the env's is 1)")
    cap_progress: bool = option(False, help="progress capped at the distance flown (no reward for wall tunnelling)")
    collision_margin: float = option(0.0, help="metres outside a collision where the collision penalty already applies")

    def __post_init__(self):
        non_negative(self, "collision_penalty", "collision_margin")
        one_of(self, "cap_progress", (False, True))


@dataclass
class PPOConfig:
    """The PPO part of a method's config (MAPPO code defaults where it has one)."""

    lr: float = option(5e-4, help="Adam step size of actor and critic (MAPPO: lr = critic_lr = 5e-4)")
    clip: float = option(0.2, help="PPO ratio clip (and the value clip)")
    entropy_coef: float = option(0.01, flag="--entropy", help="entropy bonus coefficient")
    value_coef: float = option(1.0, help="weight of the value loss")
    gamma: float = option(0.99, help="discount")
    gae_lambda: float = option(0.95, help="GAE lambda")
    epochs: int = option(10, help="PPO epochs per iteration (MAPPO's MPE scripts: 10)")
    minibatches: int = option(4, help="minibatches per epoch")
    max_grad_norm: float = option(10.0, help="gradient-norm clip")
    huber_delta: float = option(10.0, help="Huber delta of the value loss")
    value_norm: bool = option(True, help="MAPPO's ValueNorm: the critic predicts normalized returns")
    # MAPPO's DiagGaussian starts at std 1 (log std 0): here one input limit, as actions are in
    # units of the input limits.  (The residual variants were trained from std 0.2, log std -1.609.)
    init_log_std: float = option(0.0, help="initial log std of the Gaussian, in input-limit units (MAPPO: 0)")
    adam_eps: float = option(1e-5, help="Adam epsilon")
    # residual=False (the methods as published): the actor's Gaussian mean is the network alone, the
    # tilt-rate commands learned from scratch.  residual=True is this project's variant
    # ("mappo-residual", "informarl-residual"): the mean is the env's reference controller k(x)
    # (saturated LQR to the next waypoint) plus the network, MA-CBF's controller structure.
    residual: bool = option(
        False,
        flag="--action",
        values={"direct": False, "residual": True},
        help="direct: the network alone (the published method); residual: Gaussian centred on "
        "k(x) + network (this project's variant)",
    )
    # the training reward: "task" = InforMARL's navigation reward (train_reward.TaskReward: -distance
    # to goal, +goal_reward within the reach tolerance, -collision_penalty per collision step; the
    # faithful methods); "env" = the env's reward with the training-only changes of ``env_reward``
    # (the residual variants)
    reward: str = option(
        "task",
        choices=REWARDS,
        help="task: InforMARL's navigation reward (--task-*); env: the env's reward with the "
        "training-only changes (--collision-penalty, --cap-progress, --collision-margin)",
    )
    task_reward: TaskRewardConfig = group(TaskRewardConfig, "reward task: InforMARL's navigation reward")
    env_reward: EnvRewardConfig = group(EnvRewardConfig, "reward env: the env's reward, changed for training only")
    # MAPPO's use_linear_lr_decay: lr linearly to 0 over the run (a curve that settles, not one that
    # keeps moving at full step size)
    lr_decay: bool = option(False, help="linear learning-rate decay to 0 over the run (MAPPO's use_linear_lr_decay)")
    # keep out/iter_<k>.pt every this many iterations (0: none): the candidates of a held-out selection
    snapshot_every: int = option(
        0, help="keep OUT/iter_<k>.pt every this many iterations (selection candidates; 0: none)"
    )

    def __post_init__(self):
        positive(self, "lr", "max_grad_norm", "huber_delta", "adam_eps")
        in_range(self, "clip", 0.0, 1.0, lo_open=True, hi_open=True)
        in_range(self, "gamma", 0.0, 1.0, lo_open=True)
        in_range(self, "gae_lambda", 0.0, 1.0)
        non_negative(self, "entropy_coef", "value_coef")
        finite(self, "init_log_std")
        positive_int(self, "epochs", "minibatches")
        non_negative_int(self, "snapshot_every")
        one_of(self, "reward", REWARDS)
        for name in ("value_norm", "residual", "lr_decay"):
            one_of(self, name, (False, True))
        for name, cls in (("task_reward", TaskRewardConfig), ("env_reward", EnvRewardConfig)):
            require(
                isinstance(getattr(self, name), cls),
                f"{type(self).__name__}.{name} must be a {cls.__name__}, got {type(getattr(self, name)).__name__}",
            )

    def as_dict(self) -> dict:
        return to_dict(self)

    @classmethod
    def from_dict(cls, d: dict):
        """A stored config: this format (the reward groups nested) or the flat one of older checkpoints."""
        return from_dict(cls, d, legacy=LEGACY_KEYS)


# the flat keys of older checkpoints -> their place in the groups
LEGACY_KEYS = {
    "task_dist_weight": "task_reward.dist_weight",
    "task_goal_reward": "task_reward.goal_reward",
    "task_collision_penalty": "task_reward.collision_penalty",
    "train_collision_penalty": "env_reward.collision_penalty",
    "cap_progress": "env_reward.cap_progress",
    "collision_margin": "env_reward.collision_margin",
}
