"""MAPPO (Yu et al., "The Surprising Effectiveness of PPO in Cooperative Multi-Agent Games").

PPO with one parameter-shared Gaussian actor on each agent's LOCAL observation and a centralized
critic on the MAPPO paper's agent-specific global state: the agent's local observation plus a
fixed-size summary of ``env.state()`` — the mean- and max-pooled relative states of ALL other
agents (``x_j - x_i`` and ``goal_j - p_i``, 2 x (n + d) numbers), so the same critic works for any N.
The critic exists only in training; the shipped policy is the actor alone, so a policy trained with
8 agents acts at 1024.

As published (the default, ``residual=False``): the Gaussian's mean is the actor network alone —
the tilt-rate and vertical commands are learned from scratch, nothing hand-written underneath.
Defaults from the MAPPO code (marlbenchmark/on-policy): hidden 64 (two layers, ReLU, orthogonal
init, 0.01 gain on the action mean), lr 5e-4, clip 0.2, entropy 0.01, gamma 0.99, GAE lambda 0.95,
ValueNorm, Huber value loss (delta 10), clipped value loss, grad-norm 10, 10 epochs, Gaussian std 1
(here: one input limit, as actions are in units of the input limits).  The reward is the navigation
task's of InforMARL's public code, on which InforMARL's paper also trains its MAPPO baseline
(``maicbf_env.learning.train_reward.TaskReward``: -distance to goal per step, +5 at the goal, -5 per
collision step, no input-limit term).  Inputs use fixed physical scales (``ObsScale``) so they mean
the same at N = 8 and N = 1024.  Actions are output in physical units, not bounded by the limits
(the action Box is +-3x them): violating the limits is what an unfiltered MARL policy does, and it
is measured.

``mappo-residual`` (``policies.load("mappo-residual", world=...)``, ``residual=True``) is this
project's variant, not the published method: the mean is the env's reference controller k(x) plus
the network, trained on the env's reward (its checkpoints ``mappo-residual_<world>.pt``).

Why not stable-baselines3: no value normalization (one of MAPPO's five key choices), cloudpickled
checkpoints (this project ships weights-only ones), and one SuperSuit sub-env per agent where
``vector_env`` steps E scenes x N agents in one array call.  The PPO pieces are shared with
InforMARL: ``maicbf_env/learning/ppo.py``.

    # the shipped mappo_empty.pt (budget, curve and selection: docs/baselines_marl.md)
    maicbf train mappo --agents 8 --world empty --steps 1536000 --envs 32 --episode-steps 400 \
        --snapshot-every 10 --eval-steps 1500 --threads 1 --out outputs/runs/mappo_empty
    policy = maicbf_env.policies.load("mappo", world="empty")
"""

from __future__ import annotations

import sys
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from torch import nn

from maicbf_env.config_cli import non_negative_int, one_of, option, positive_int, require
from maicbf_env.learning.encoders import mlp
from maicbf_env.learning.ppo import ObsScale, PPOConfig, PPOPolicy, PPOTrainer, RunningNorm, load_ppo_policy, run_cli
from maicbf_env.obs import ObsLayout

__all__ = [
    "MAPPOConfig",
    "Actor",
    "Critic",
    "global_summary",
    "build",
    "train",
    "load_policy",
    "load_residual_policy",
    "load",
    "train_cli",
]

METHOD = "mappo"
WORLDS = ("empty", "maze")
DYNAMICS = ("quadrotor", "double_integrator")


@dataclass
class MAPPOConfig(PPOConfig):
    """MAPPO's training run: the PPO options and the env, network and evaluation settings."""

    n_agents: int = option(8, flag="--agents", help="agents in the training env")
    world: str = option("maze", choices=WORLDS, help="training world")
    dynamics: str = option("quadrotor", choices=DYNAMICS, help="agent model")
    n_envs: int = option(32, flag="--envs", help="vector_env scenes per iteration (each runs one whole episode)")
    episode_steps: int = option(400, help="training episode length (20 s at dt 0.05)")
    total_steps: int = option(
        1_536_000,
        flag="--steps",
        help="training env steps (one step of one scene of n_agents agents): 12.3M agent-steps",
    )
    hidden: int = option(64, help="width of the actor's and critic's hidden layers")
    seed: int = option(0, help="seed of the scenes, the initial weights and the sampling")
    eval_every: int = option(0, help="env steps between evaluations (0: a tenth of the run)")
    eval_agents: int = option(8, help="agents in evaluations")
    eval_steps: int = option(1500, help="evaluation episode length")
    eval_seeds: int = option(2, help="evaluation episodes")

    def __post_init__(self):
        super().__post_init__()
        positive_int(
            self,
            "n_agents",
            "n_envs",
            "episode_steps",
            "total_steps",
            "hidden",
            "eval_agents",
            "eval_steps",
            "eval_seeds",
        )
        non_negative_int(self, "eval_every")
        require(
            isinstance(self.seed, int) and not isinstance(self.seed, bool),
            f"{type(self).__name__}.seed (--seed) must be an integer, got {self.seed!r}",
        )
        one_of(self, "world", WORLDS)
        one_of(self, "dynamics", DYNAMICS)


def _init(module: nn.Module, gain: float) -> nn.Module:
    for m in module.modules():
        if isinstance(m, nn.Linear):
            nn.init.orthogonal_(m.weight, gain)
            nn.init.zeros_(m.bias)
    return module


class Actor(nn.Module):
    """Shared actor: local observation -> diagonal Gaussian over actions in input-limit units."""

    def __init__(self, layout: ObsLayout, model, act_dim: int, hidden: int = 64, init_log_std: float = 0.0):
        super().__init__()
        obs_dim = layout.dim
        self.norm = ObsScale(layout, model)  # fixed scales: the same meaning at any N
        self.body = _init(mlp([obs_dim, hidden, hidden], last_activation=True), np.sqrt(2))
        self.mean = _init(nn.Linear(hidden, act_dim), 0.01)
        self.log_std = nn.Parameter(torch.full((act_dim,), float(init_log_std)))

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        return self.mean(self.body(self.norm(obs)))

    def dist(self, obs: torch.Tensor, offset: torch.Tensor | None = None) -> torch.distributions.Normal:
        """offset: k(x) in input-limit units for residual actors (the mean is k(x) + network)."""
        mu = self(obs) if offset is None else self(obs) + offset
        return torch.distributions.Normal(mu, self.log_std.exp().expand_as(mu))

    def update_norm(self, obs: torch.Tensor) -> None:
        """Fixed input scales: nothing to update."""


def global_summary(states: torch.Tensor, n_state: int, pos_idx) -> torch.Tensor:
    """(E, N (n + d)) flat ``env.state()`` rows -> (E, N, 2 (n + d)): for each agent i the mean and
    the max over all j != i of ``[x_j - x_i, goal_j - p_i]`` (zeros when N = 1).  O(N^2) per env,
    which is fine at training sizes; never used at evaluation."""
    E = states.shape[0]
    w = n_state + len(pos_idx)
    per = states.reshape(E, -1, w)
    N = per.shape[1]
    x, g = per[..., :n_state], per[..., n_state:]
    p = x[..., list(pos_idx)]
    rel = torch.cat([x.unsqueeze(1) - x.unsqueeze(2), g.unsqueeze(1) - p.unsqueeze(2)], dim=-1)  # (E, i, j, w)
    if N == 1:
        return torch.zeros(E, 1, 2 * w, dtype=states.dtype)
    off = ~torch.eye(N, dtype=torch.bool).view(1, N, N, 1)
    mean = (rel * off).sum(2) / (N - 1)
    mx = rel.masked_fill(~off, float("-inf")).max(2).values
    return torch.cat([mean, mx], dim=-1)


class Critic(nn.Module):
    """Centralized critic on [local obs, global summary] -> normalized value (training only)."""

    def __init__(self, layout: ObsLayout, hidden: int = 64):
        super().__init__()
        self.n_state, self.pos_idx = layout.n_state, tuple(layout.pos_idx)
        self.summary_dim = 2 * (layout.n_state + layout.pos_dim)
        self.input_dim = layout.dim + self.summary_dim
        self.norm = RunningNorm(self.input_dim)
        self.net = nn.Sequential(
            _init(mlp([self.input_dim, hidden, hidden], last_activation=True), np.sqrt(2)),
            _init(nn.Linear(hidden, 1), 1.0),
        )

    def critic_input(self, obs: torch.Tensor, states: torch.Tensor) -> torch.Tensor:
        """obs (E, N, obs_dim), states (E, N (n + d)) -> (E, N, obs_dim + 2 (n + d))."""
        if states.shape[-1] != obs.shape[1] * (self.n_state + len(self.pos_idx)):
            raise ValueError(
                f"global state has {states.shape[-1]} numbers, expected N (n + d) = "
                f"{obs.shape[1] * (self.n_state + len(self.pos_idx))} for N = {obs.shape[1]}"
            )
        return torch.cat([obs, global_summary(states.float(), self.n_state, self.pos_idx)], dim=-1)

    def forward(self, cin: torch.Tensor) -> torch.Tensor:
        return self.net(self.norm(cin)).squeeze(-1)

    def update_norm(self, cin: torch.Tensor) -> None:
        self.norm.update(cin)


def build(config: dict, layout: ObsLayout) -> tuple[Actor, Critic]:
    """The networks of a config (a dict, as stored in checkpoints)."""
    from maicbf_env.dynamics import make_model

    model = make_model(config["dynamics"])
    actor = Actor(layout, model, model.input_dim, int(config["hidden"]), float(config["init_log_std"]))
    return actor, Critic(layout, int(config["hidden"]))


def train(
    config: MAPPOConfig, out: str | Path = "runs/mappo", resume: bool = False, progress: bool = True, command: str = ""
) -> Path:
    """Train MAPPO; returns the final checkpoint (``out/final.pt``; ``out/last.pt`` resumes)."""
    return PPOTrainer(METHOD, config, build, progress=progress, command=command).run(out, resume=resume)


def load_policy(
    env=None,
    *,
    world: str = "empty",
    path: str | Path | None = None,
    deterministic: bool = True,
    variant: str | None = None,
    **kwargs,
) -> PPOPolicy:
    """The shipped MAPPO actor for ``world`` (or the checkpoint at ``path``) as a ``BatchPolicy``;
    ``variant="residual"``: this project's k(x)-plus-residual version (``mappo-residual``)."""
    if kwargs:
        raise TypeError(f"mappo load_policy got unexpected options {sorted(kwargs)}")
    return load_ppo_policy(METHOD, build, env, world, path, deterministic, variant)


def load_residual_policy(
    env=None, *, world: str = "maze", path: str | Path | None = None, deterministic: bool = True, **kwargs
) -> PPOPolicy:
    """``policies.load("mappo-residual", world=...)``: the residual variant's shipped checkpoint."""
    return load_policy(env, world=world, path=path, deterministic=deterministic, variant="residual", **kwargs)


def load(path: str | Path, env=None) -> PPOPolicy:
    """The policy in the checkpoint at ``path`` (weights only; the actor alone) as a ``BatchPolicy``;
    ``env`` given: its observation layout is checked.  ``load_policy(world=...)`` loads the shipped one."""
    return load_policy(env, path=path)


def train_cli(argv: list[str] | None = None) -> int:
    """``maicbf train mappo --agents 8 --world empty --steps 1536000 ...``"""
    return run_cli(METHOD, MAPPOConfig, train, sys.argv[1:] if argv is None else list(argv), 1_536_000)


if __name__ == "__main__":
    raise SystemExit(train_cli())
