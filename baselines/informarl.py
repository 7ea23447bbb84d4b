"""InforMARL (Nayak et al., "Scalable Multi-Agent Reinforcement Learning through Intelligent
Information Aggregation", ICML 2023): MAPPO whose actor and critic aggregate the entities within
the sensing radius with a graph attention encoder.

Each agent's local graph is a star: the agent (ego node: own state relative to its goal, next
waypoint) and the entities it senses — up to K neighbour agents (relative states ``x_j - x_i``),
its own goal and next waypoint (relative positions), and up to Kw wall points (relative xy) —
exactly the sets ``ObsLayout`` exposes, with their masks.  Each entity type has its own embedding
(InforMARL's entity-type embedding); the ego node attends over the present entities with masked
multi-head attention, ``gnn_layers`` rounds, the heads averaged (InforMARL's TransformerConv with
``gnn_concat_heads=False``).  Dense masked attention over the fixed K + Kw + 2 slots is that graph
layer on the star graph without edge lists, so torch-geometric would add an install and nothing
else.  One difference to the original: the original's graph also links the sensed entities among
themselves; here only what the agent itself observes enters (its own observation), so the ego node
is the only one updated.

- Actor (local only, parameter-shared): [ego features, ego node embedding] -> MLP 64-64 ->
  Gaussian mean (InforMARL's ``actor_graph_aggr="node"``); it runs at any N.
- Critic (training only, centralized as in InforMARL): its own encoder embeds every agent's local
  graph; the value of agent i reads [h_i, mean over all agents j of its env h_j] (InforMARL's
  ``critic_graph_aggr="global"`` pooling).
Sizes are InforMARL's defaults: gnn_hidden_size 16 per head, 3 heads (averaged), 2 layers; the PPO
part and the reward are MAPPO's here (``baselines/mappo.py``, ``maicbf_env/learning/ppo.py``;
InforMARL's code uses the same MAPPO defaults and this navigation reward).  As published: the mean
is the network alone (``residual=False``).  ``informarl-residual`` is this project's k(x)-plus-
network variant (its checkpoints ``informarl-residual_<world>.pt``, the older 2-head layout).

    # the shipped informarl_empty.pt (budget, curve and selection: docs/baselines_marl.md)
    maicbf train informarl --agents 8 --world empty --steps 2304000 --envs 32 --episode-steps 400 \
        --snapshot-every 10 --eval-steps 1500 --threads 1 --out outputs/runs/informarl_empty
    policy = maicbf_env.policies.load("informarl", world="empty")
"""

from __future__ import annotations

import sys
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from torch import nn

from maicbf_env.config_cli import one_of, option, positive_int, require
from maicbf_env.learning.encoders import mlp
from maicbf_env.learning.ppo import ObsScale, PPOPolicy, PPOTrainer, load_ppo_policy, run_cli
from maicbf_env.obs import ObsLayout

from .mappo import MAPPOConfig, _init

__all__ = [
    "InforMARLConfig",
    "EntityAttention",
    "Actor",
    "Critic",
    "build",
    "train",
    "load_policy",
    "load_residual_policy",
    "load",
    "train_cli",
]

METHOD = "informarl"


@dataclass
class InforMARLConfig(MAPPOConfig):
    """InforMARL's training run: MAPPO's options and the entity attention's."""

    # the attention costs ~4x MAPPO's MLP per sample on a CPU: fewer epochs per iteration
    epochs: int = option(5, help="PPO epochs per iteration")
    gnn_dim: int = option(16, help="InforMARL's gnn_hidden_size (each head's width)")
    gnn_heads: int = option(3, help="InforMARL's gnn_num_heads")
    gnn_layers: int = option(2, help="InforMARL's gnn_layer_N")
    # InforMARL's gnn_concat_heads=False: the heads' messages are averaged, each head gnn_dim wide.
    # False: the residual variant's layout (gnn_dim split over the heads, concatenated)
    gnn_average_heads: bool = option(
        True,
        help="average the heads' messages (InforMARL's gnn_concat_heads=False); "
        "off: gnn_dim split over the heads, concatenated",
    )

    def __post_init__(self):
        super().__post_init__()
        positive_int(self, "gnn_dim", "gnn_heads", "gnn_layers")
        one_of(self, "gnn_average_heads", (False, True))
        require(
            self.gnn_average_heads or self.gnn_dim % self.gnn_heads == 0,
            f"InforMARLConfig.gnn_dim (--gnn-dim) = {self.gnn_dim} must be a multiple of gnn_heads (--gnn-heads) "
            f"= {self.gnn_heads} when the heads are concatenated (--no-gnn-average-heads)",
        )


class EntityAttention(nn.Module):
    """Ego node attending over its sensed entities: (..., obs_dim) -> (..., gnn_dim), plus the
    normalized ego features.  Masked entities never receive attention; the goal and the waypoint
    are always present, so the softmax always has support."""

    def __init__(
        self, layout: ObsLayout, model, dim: int = 16, heads: int = 2, layers: int = 2, average_heads: bool = False
    ):
        super().__init__()
        if not average_heads and dim % heads:
            raise ValueError(f"gnn_dim={dim} must be a multiple of gnn_heads={heads}")
        self.layout = layout
        n, d = layout.n_state, layout.pos_dim
        self.pos = list(layout.pos_idx)
        self.average = bool(average_heads)
        self.heads, self.dh = heads, (dim if average_heads else dim // heads)
        width = self.heads * self.dh  # all heads' queries, keys and values
        self.ego_dim = n + d
        self.scale = ObsScale(layout, model)  # fixed physical scales, the same at any N (see ObsScale)
        self.ego = nn.Sequential(nn.Linear(n + d, dim), nn.ReLU())
        self.embed = nn.ModuleDict(
            {
                "agent": nn.Linear(n, dim),
                "goal": nn.Linear(d, dim),
                "waypoint": nn.Linear(d, dim),
                "wall": nn.Linear(2, dim),
            }
        )
        # the entities are leaves of the star graph (their features never update), so their keys
        # and values are computed once; each round refines only the ego query
        self.kv = nn.Linear(dim, 2 * width)
        self.q = nn.ModuleList(nn.Linear(dim, width) for _ in range(layers))
        self.o = nn.ModuleList(nn.Linear(dim if average_heads else width, dim) for _ in range(layers))
        self.out_dim = dim

    def _parts(self, obs: torch.Tensor):
        s = self.layout.structured(self.scale(obs))
        goal = -s.own[..., self.pos]  # goal relative to the agent
        ego = torch.cat([s.own, s.waypoint], dim=-1)
        return ego, s, goal

    def forward(self, obs: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        ego_n, s, goal = self._parts(obs)
        ent = [self.embed["goal"](goal).unsqueeze(-2), self.embed["waypoint"](s.waypoint).unsqueeze(-2)]
        always = torch.ones(*obs.shape[:-1], 2, dtype=torch.bool)
        masks = [always]
        if self.layout.n_neighbors:
            ent.append(self.embed["agent"](s.neighbours))
            masks.append(s.neighbour_mask)
        if self.layout.n_wall_obs:
            ent.append(self.embed["wall"](s.walls))
            masks.append(s.wall_mask)
        ent = torch.relu(torch.cat(ent, dim=-2))  # (..., M, dim)
        mask = torch.cat(masks, dim=-1)  # (..., M)
        h = self.ego(ego_n)
        lead, M = h.shape[:-1], ent.shape[-2]
        k, v = self.kv(ent).view(*lead, M, 2, self.heads, self.dh).unbind(-3)  # (..., M, H, dh)
        absent = ~mask.unsqueeze(-1)  # (..., M, 1)
        for q, o in zip(self.q, self.o):
            qh = q(h).view(*lead, 1, self.heads, self.dh)
            # broadcast products, not einsum: CPU bmm over millions of 1 x dh x M products is slower
            score = (qh * k).sum(-1) / np.sqrt(self.dh)  # (..., M, H)
            att = torch.softmax(score.masked_fill(absent, float("-inf")), dim=-2)
            msg = (att.unsqueeze(-1) * v).sum(-3)  # (..., H, dh)
            msg = msg.mean(-2) if self.average else msg.reshape(*lead, -1)
            h = h + torch.relu(o(msg))
        return h, ego_n


class Actor(nn.Module):
    """Shared actor on the local graph -> diagonal Gaussian over actions in input-limit units."""

    def __init__(
        self,
        layout: ObsLayout,
        model,
        act_dim: int,
        hidden: int = 64,
        dim: int = 16,
        heads: int = 2,
        layers: int = 2,
        init_log_std: float = 0.0,
        average_heads: bool = False,
    ):
        super().__init__()
        self.gnn = EntityAttention(layout, model, dim, heads, layers, average_heads)
        self.body = _init(mlp([dim + self.gnn.ego_dim, hidden, hidden], last_activation=True), np.sqrt(2))
        self.mean = _init(nn.Linear(hidden, act_dim), 0.01)
        self.log_std = nn.Parameter(torch.full((act_dim,), float(init_log_std)))

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        h, ego = self.gnn(obs)
        return self.mean(self.body(torch.cat([ego, h], dim=-1)))

    def dist(self, obs: torch.Tensor, offset: torch.Tensor | None = None) -> torch.distributions.Normal:
        """offset: k(x) in input-limit units for residual actors (the mean is k(x) + network)."""
        mu = self(obs) if offset is None else self(obs) + offset
        return torch.distributions.Normal(mu, self.log_std.exp().expand_as(mu))

    def update_norm(self, obs: torch.Tensor) -> None:
        """Fixed input scales: nothing to update."""


class Critic(nn.Module):
    """Centralized critic: every agent's local-graph embedding, pooled over the env's agents."""

    def __init__(
        self,
        layout: ObsLayout,
        model,
        hidden: int = 64,
        dim: int = 16,
        heads: int = 2,
        layers: int = 2,
        average_heads: bool = False,
    ):
        super().__init__()
        self.layout = layout
        self.gnn = EntityAttention(layout, model, dim, heads, layers, average_heads)
        self.input_dim = layout.dim  # per agent; the critic reads all N rows of its env
        self.net = nn.Sequential(
            _init(mlp([2 * dim, hidden, hidden], last_activation=True), np.sqrt(2)), _init(nn.Linear(hidden, 1), 1.0)
        )

    def critic_input(self, obs: torch.Tensor, states: torch.Tensor) -> torch.Tensor:
        """obs (E, N, obs_dim): the whole env's observations (the global state enters through them:
        every agent's local graph); ``states`` is not needed."""
        if obs.ndim != 3 or obs.shape[-1] != self.layout.dim:
            raise ValueError(f"critic input must be (E, N, {self.layout.dim}), got {tuple(obs.shape)}")
        return obs

    def forward(self, cin: torch.Tensor) -> torch.Tensor:
        h, _ = self.gnn(cin)  # (..., N, dim)
        pooled = h.mean(dim=-2, keepdim=True).expand_as(h)
        return self.net(torch.cat([h, pooled], dim=-1)).squeeze(-1)

    def update_norm(self, cin: torch.Tensor) -> None:
        """Fixed input scales: nothing to update."""


def build(config: dict, layout: ObsLayout) -> tuple[Actor, Critic]:
    from maicbf_env.dynamics import make_model

    model = make_model(config["dynamics"])
    g = (int(config["gnn_dim"]), int(config["gnn_heads"]), int(config["gnn_layers"]))
    avg = bool(config.get("gnn_average_heads", False))  # absent: a residual-variant checkpoint
    actor = Actor(
        layout,
        model,
        model.input_dim,
        int(config["hidden"]),
        *g,
        init_log_std=float(config["init_log_std"]),
        average_heads=avg,
    )
    return actor, Critic(layout, model, int(config["hidden"]), *g, average_heads=avg)


def train(
    config: InforMARLConfig,
    out: str | Path = "runs/informarl",
    resume: bool = False,
    progress: bool = True,
    command: str = "",
) -> Path:
    """Train InforMARL; returns the final checkpoint (``out/final.pt``; ``out/last.pt`` resumes)."""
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
    """The shipped InforMARL actor for ``world`` (or the checkpoint at ``path``) as a ``BatchPolicy``;
    ``variant="residual"``: this project's k(x)-plus-residual version (``informarl-residual``)."""
    if kwargs:
        raise TypeError(f"informarl load_policy got unexpected options {sorted(kwargs)}")
    return load_ppo_policy(METHOD, build, env, world, path, deterministic, variant)


def load_residual_policy(
    env=None, *, world: str = "maze", path: str | Path | None = None, deterministic: bool = True, **kwargs
) -> PPOPolicy:
    """``policies.load("informarl-residual", world=...)``: the residual variant's shipped checkpoint."""
    return load_policy(env, world=world, path=path, deterministic=deterministic, variant="residual", **kwargs)


def load(path: str | Path, env=None) -> PPOPolicy:
    """The policy in the checkpoint at ``path`` (weights only; the actor alone) as a ``BatchPolicy``;
    ``env`` given: its observation layout is checked.  ``load_policy(world=...)`` loads the shipped one."""
    return load_policy(env, path=path)


def train_cli(argv: list[str] | None = None) -> int:
    """``maicbf train informarl --agents 8 --world empty --steps 1536000 ...``"""
    return run_cli(METHOD, InforMARLConfig, train, sys.argv[1:] if argv is None else list(argv), 1_536_000)


if __name__ == "__main__":
    raise SystemExit(train_cli())
