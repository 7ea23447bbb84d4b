"""``pic-residual``'s networks: the observation features, the actor, PIC's graph-convolution critic
and the critic's node features (``baselines/pic_residual.py`` says what each is for)."""

from __future__ import annotations

import numpy as np
import torch
from torch import nn

from maicbf_env.learning.encoders import mlp
from maicbf_env.obs import ObsLayout

__all__ = ["ObsFeatures", "PICActor", "GraphConv", "PICCritic", "critic_nodes", "nominal_velocity"]


# --------------------------------------------------------------------------- networks
class ObsFeatures(nn.Module):
    """The local observation -> O(1) features of the same size, through ``ObsLayout``.

    Goal and waypoint vectors get their norm clipped to ``goal_clip`` metres (beyond it only the
    direction matters to a local policy, and worlds grow with N: an unclipped goal 50 m away would
    be far outside what an 8-agent 10 m world showed the network); neighbour positions are divided
    by the sensing radius, wall points by the wall sensing radius."""

    def __init__(self, layout: ObsLayout, goal_clip: float, nb_scale: float, wall_scale: float):
        super().__init__()
        self.layout = layout
        self.goal_clip, self.nb_scale, self.wall_scale = float(goal_clip), float(nb_scale), float(wall_scale)
        self.pos = list(layout.pos_idx)
        self.dim = layout.dim

    def _clip(self, v: torch.Tensor) -> torch.Tensor:
        norm = v.norm(dim=-1, keepdim=True)
        return v / torch.clamp(norm / self.goal_clip, min=1.0) / self.goal_clip

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        s = self.layout.structured(obs)
        own = s.own.clone()
        own[..., self.pos] = self._clip(own[..., self.pos])
        nb = s.neighbours.clone()
        nb[..., self.pos] = nb[..., self.pos] / self.nb_scale
        lead = obs.shape[:-1]
        return torch.cat(
            [
                own,
                self._clip(s.waypoint),
                nb.reshape(*lead, -1),
                s.neighbour_mask.to(obs.dtype),
                (s.walls / self.wall_scale).reshape(*lead, -1),
                s.wall_mask.to(obs.dtype),
            ],
            dim=-1,
        )


class PICActor(nn.Module):
    """Local observation -> normalized action in [-1, 1] (times the Box half-width = physical)."""

    def __init__(self, features: ObsFeatures, m: int, hidden: int):
        super().__init__()
        self.features = features
        self.net = mlp([features.dim, hidden, hidden, m])
        with torch.no_grad():  # PIC's Actor: small initial output layer
            self.net[-1].weight.mul_(0.1)
            self.net[-1].bias.mul_(0.1)

    def forward(self, obs: torch.Tensor, with_logits: bool = False):
        logits = self.net(self.features(obs))
        return (torch.tanh(logits), logits) if with_logits else torch.tanh(logits)


class GraphConv(nn.Module):
    """PIC's GCN layer pair: relu(adj W x) + relu(V x) (IouJenLiu/PIC graph_net.GraphNet).

    PIC's code then divides by N; we don't (``adj`` already averages over the others): the two
    divisions shrink the critic's range by N^2 and with returns of tens here its TD loss grew
    instead of falling (benchmarks/results/archive/baselines_record.md)."""

    def __init__(self, in_dim: int, out_dim: int):
        super().__init__()
        self.gc = nn.Linear(in_dim, out_dim)
        self.self_loop = nn.Linear(in_dim, out_dim)

    def forward(self, x: torch.Tensor, adj: torch.Tensor) -> torch.Tensor:
        return torch.relu(adj @ self.gc(x)) + torch.relu(self.self_loop(x))


class PICCritic(nn.Module):
    """PIC's graph critic over the N agents: (B, N, node_dim) -> Q.

    ``readout="team"``: Q(s, a_1..a_N) of the team from the pool over agents, (B, 1), invariant to
    permuting the agents (PIC's cooperative critic).  ``readout="agent"``: Q_i for every agent from
    its own node embedding next to the same pool, (B, N, 1): MADDPG's per-agent critics shared by
    the homogeneous agents, each invariant to permuting the others (equivariant as a whole).
    The graph is fully connected over the N agents it was built for (a buffer of shape (N, N)):
    the input must have exactly N nodes of ``node_dim`` features."""

    def __init__(self, n_agents: int, node_dim: int, hidden: int = 128, pool: str = "max", readout: str = "team"):
        super().__init__()
        self.n_agents, self.node_dim, self.pool, self.readout = int(n_agents), int(node_dim), pool, readout
        self.gc1 = GraphConv(node_dim, hidden)
        self.gc2 = GraphConv(hidden, hidden)
        self.q = nn.Linear(hidden if readout == "team" else 2 * hidden, 1)
        with torch.no_grad():
            self.q.weight.mul_(0.1)
            self.q.bias.mul_(0.1)
        self.register_buffer("adj", (torch.ones(n_agents, n_agents) - torch.eye(n_agents)) / n_agents)

    def forward(self, nodes: torch.Tensor) -> torch.Tensor:
        if nodes.dim() != 3 or nodes.shape[1:] != (self.n_agents, self.node_dim):
            raise ValueError(
                f"the PIC critic was built for {self.n_agents} agents x {self.node_dim} node "
                f"features (batch, N, features); got shape {tuple(nodes.shape)}"
            )
        h = self.gc2(self.gc1(nodes, self.adj), self.adj)
        pooled = h.max(dim=1).values if self.pool == "max" else h.mean(dim=1)
        if self.readout == "team":
            return self.q(pooled)
        return self.q(torch.cat([h, pooled.unsqueeze(1).expand_as(h)], dim=-1))


def critic_nodes(
    features: torch.Tensor,
    state: torch.Tensor,
    action: torch.Tensor,
    area: float,
    pos_idx: list[int],
    n_state: int,
    aligned: bool = False,
) -> torch.Tensor:
    """Node features (B, N, n + d + F_obs + m [+ 3]): the agent's global-state part (state, goal;
    positions over the world side), its observation features and its normalized action; with
    ``aligned``, also the horizontal action along and across the waypoint direction and the
    vertical action times the waypoint's height offset (the action in the agent's path frame)."""
    st = state.clone()
    st[..., pos_idx] = st[..., pos_idx] / area
    st[..., n_state:] = st[..., n_state:] / area
    parts = [st, features, action]
    if aligned:  # features[n_state : n_state + d] is the (clipped) waypoint vector
        wp = features[..., n_state : n_state + 3]
        w = wp[..., :2] / wp[..., :2].norm(dim=-1, keepdim=True).clamp(min=1e-6)
        along = (action[..., :2] * w).sum(-1, keepdim=True)
        across = action[..., :1] * w[..., 1:2] - action[..., 1:2] * w[..., :1]
        parts.append(torch.cat([along, across, action[..., 2:3] * wp[..., 2:3]], dim=-1))
    return torch.cat(parts, dim=-1)


# --------------------------------------------------------------------------- policy
def nominal_velocity(model, u_nom: np.ndarray, x: np.ndarray) -> np.ndarray:
    """The velocity reference v with ``model.velocity_command(v, x) == u_nom`` (per agent, batched).

    Both models' velocity loops are affine and diagonal in v (u = velocity_command(0, x) + g * v),
    and their LQR k(x) is such a loop on a saturated position error, so k(x)'s velocity reference is
    (k(x) - velocity_command(0, x)) / g."""
    zero = np.zeros((x.shape[0], u_nom.shape[1]))
    base = model.velocity_command(zero, x)
    g = model.velocity_command(np.ones((1, u_nom.shape[1])), x[:1]) - model.velocity_command(zero[:1], x[:1])
    return (u_nom - base) / g
