"""Decentralized, permutation-invariant networks on the local observation (torch).

Shared by MA-ICBF and the CBF-style baselines (any ``ObsLayout``, any linear model):

    scale = obs_scale(layout, model)                       # per-column scale making inputs O(1)
    ctrl = ControllerNet(layout, scale, u_limit)           # delta(x): added to the nominal k(x)
    cert = CertificateNet(layout, scale, u_limit)          # h(x, u): scalar, over state AND input

Both read the observation through ``ObsLayout`` (own state, waypoint, masked PointNet over the
neighbour block and over the wall block, ``encoders.LocalEncoder``), so 0..K neighbours work and
the output does not depend on the neighbours' order.  The certificate ignores the goal (the own
position, which is p - goal, and the waypoint): safety is translation invariant.
"""

from __future__ import annotations

import numpy as np
import torch
from torch import nn

from maicbf_env.obs import WALL_WIDTH, ObsLayout

from .encoders import PointNet, mlp

__all__ = ["obs_scale", "ControllerNet", "CertificateNet"]


def obs_scale(layout: ObsLayout, model, pos_scale: float = 1.0) -> np.ndarray:
    """(obs_dim,) divisors: positions by ``pos_scale`` metres, other states by their envelope bound
    (``model.state_bound``: the speed limit, the tilt bound), masks by 1."""
    bound = np.asarray(model.state_bound, dtype=float).copy()
    bound[list(layout.pos_idx)] = pos_scale
    bound[bound <= 0] = 1.0
    nb = np.concatenate([bound, [1.0]])
    wall = np.array([pos_scale, pos_scale, 1.0])
    s = np.concatenate(
        [bound, np.full(layout.pos_dim, pos_scale), np.tile(nb, layout.n_neighbors), np.tile(wall, layout.n_wall_obs)]
    )
    assert s.shape == (layout.dim,) and WALL_WIDTH == 3
    return s


class _ScaledObs(nn.Module):
    def __init__(self, layout: ObsLayout, scale: np.ndarray, u_limit: np.ndarray):
        super().__init__()
        self.layout = layout
        scale = np.asarray(scale, dtype=float)
        if scale.shape != (layout.dim,):
            raise ValueError(f"scale must have shape ({layout.dim},), got {scale.shape}")
        self.register_buffer("inv_scale", torch.as_tensor(1.0 / scale, dtype=torch.float32))
        self.register_buffer("u_limit", torch.as_tensor(np.asarray(u_limit, dtype=float), dtype=torch.float32))


HEAD_ACTIVATIONS = {"relu": nn.ReLU, "tanh": nn.Tanh}


class ControllerNet(_ScaledObs):
    """delta(x) in physical units (u = k(x) + delta(x)): own + waypoint + PointNet(nb) + PointNet(walls)
    -> MLP -> m outputs times the input limits."""

    def __init__(
        self, layout: ObsLayout, scale, u_limit, point_hidden=(64, 128), hidden=(128, 64), activation: str = "relu"
    ):
        super().__init__(layout, scale, u_limit)
        n, d = layout.n_state, layout.pos_dim
        self.nb = PointNet(n, tuple(point_hidden)) if layout.n_neighbors else None
        self.walls = PointNet(2, tuple(point_hidden)) if layout.n_wall_obs else None
        width = n + d + (point_hidden[-1] if self.nb else 0) + (point_hidden[-1] if self.walls else 0)
        # the head's hidden activation: "tanh" cannot die; with "relu" the pull of delta towards 0 on
        # most samples switches whole layers off (measured: 0 of 64 second-layer units active after
        # 50,000 vector-env steps), after which only the output bias can learn
        if activation not in HEAD_ACTIVATIONS:
            raise ValueError(f"activation must be one of {sorted(HEAD_ACTIVATIONS)}, got {activation!r}")
        self.head = mlp([width, *hidden, len(u_limit)], activation=HEAD_ACTIVATIONS[activation])

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        s = self.layout.structured(obs * self.inv_scale)
        parts = [s.own, s.waypoint]
        if self.nb is not None:
            parts.append(self.nb(s.neighbours, s.neighbour_mask))
        if self.walls is not None:
            parts.append(self.walls(s.walls, s.wall_mask))
        return self.head(torch.cat(parts, dim=-1)) * self.u_limit


class CertificateNet(_ScaledObs):
    """h(x, u): scalar per agent.  x = own non-position states + neighbour block + wall block (all
    relative, goal-free); u = the agent's own input (scaled by its limits)."""

    def __init__(self, layout: ObsLayout, scale, u_limit, point_hidden=(64, 128), hidden=(128, 64)):
        super().__init__(layout, scale, u_limit)
        n, m = layout.n_state, len(u_limit)
        self.nonpos = [i for i in range(n) if i not in layout.pos_idx]
        self.nb = PointNet(n, tuple(point_hidden)) if layout.n_neighbors else None
        self.walls = PointNet(2, tuple(point_hidden)) if layout.n_wall_obs else None
        width = len(self.nonpos) + m + (point_hidden[-1] if self.nb else 0) + (point_hidden[-1] if self.walls else 0)
        self.head = mlp([width, *hidden, 1])

    def forward(self, obs: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
        s = self.layout.structured(obs * self.inv_scale)
        parts = [s.own[..., self.nonpos], u / self.u_limit]
        if self.nb is not None:
            parts.append(self.nb(s.neighbours, s.neighbour_mask))
        if self.walls is not None:
            parts.append(self.walls(s.walls, s.wall_mask))
        return self.head(torch.cat(parts, dim=-1)).squeeze(-1)
