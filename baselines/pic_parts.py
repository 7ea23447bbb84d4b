"""PIC's parts: its training helpers (the replay and optimizer state in weights-only form, soft target
updates) and its networks (the actor on its own observation, the permutation-invariant graph critic)."""

from __future__ import annotations

import os
import tempfile
from pathlib import Path

import numpy as np
import torch
from torch import nn

from maicbf_env.learning.buffer import RingBuffer
from maicbf_env.learning.checkpoint import load_optimizer_state, optimizer_state
from maicbf_env.learning.encoders import mlp
from maicbf_env.learning.ppo import ObsScale
from maicbf_env.obs import ObsLayout


def save_replay(buf: RingBuffer, path: Path) -> None:
    """The kept rows as plain numpy arrays (np.load(allow_pickle=False) reads them), written atomically."""
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "wb") as f:
            np.savez(f, size=buf.size, pos=buf.pos, **{k: v[: buf.size] for k, v in buf.data.items()})
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def load_replay(buf: RingBuffer, path: Path) -> bool:
    try:
        with np.load(path, allow_pickle=False) as z:
            size, pos = int(z["size"]), int(z["pos"])
            if size > buf.capacity or any(z[k].shape[1:] != v.shape[1:] for k, v in buf.data.items()):
                return False
            for k, v in buf.data.items():
                v[:size] = z[k]
    except (OSError, ValueError, KeyError):
        return False
    buf.size, buf.pos = size, pos % buf.capacity
    return True


# --------------------------------------------------------------------------- training pieces
def soft_update(target: nn.Module, source: nn.Module, tau: float) -> None:
    with torch.no_grad():
        for t, s in zip(target.parameters(), source.parameters()):
            t.mul_(1.0 - tau).add_(s, alpha=tau)


# PIC's names for the shared flat optimizer-state helpers
flat_optim = optimizer_state
load_optim = load_optimizer_state


# --------------------------------------------------------------------------- networks
class Actor(nn.Module):
    """Own observation -> action in [-1, 1]^m (times the Box half-width: the physical command).

    ``head="tanh"``: tanh of m outputs.  ``head="softmax"``: PIC's own action form on MPE, a softmax
    over 2m + 1 choices [stay, +e_1, -e_1, ..., +e_m, -e_m] whose action is p[+e_k] - p[-e_k] (MPE's
    force from its 5 discrete actions), explored by Gumbel noise on the logits.  Either way a zeroed
    output layer commands exactly 0."""

    def __init__(self, layout: ObsLayout, model, m: int, hidden: int = 128, head: str = "tanh"):
        super().__init__()
        if head not in ("tanh", "softmax"):
            raise ValueError(f"head must be 'tanh' or 'softmax', got {head!r}")
        self.head = head
        self.norm = ObsScale(layout, model)
        self.body = mlp([layout.dim, hidden, hidden], last_activation=True)
        self.mu = nn.Linear(hidden, m if head == "tanh" else 2 * m + 1)
        with torch.no_grad():  # PIC's Actor: a small initial output layer
            self.mu.weight.mul_(0.1)
            self.mu.bias.mul_(0.1)

    def logits(self, obs: torch.Tensor) -> torch.Tensor:
        return self.mu(self.body(self.norm(obs)))

    def squash(self, logits: torch.Tensor) -> torch.Tensor:
        if self.head == "tanh":
            return torch.tanh(logits)
        p = torch.softmax(logits, dim=-1)
        return p[..., 1::2] - p[..., 2::2]

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        return self.squash(self.logits(obs))


class GraphConv(nn.Module):
    """One PIC graph layer: relu(A W h) + relu(V h), A the (N, N) adjacency."""

    def __init__(self, in_dim: int, out_dim: int):
        super().__init__()
        self.w = nn.Linear(in_dim, out_dim)
        self.v = nn.Linear(in_dim, out_dim)

    def forward(self, h: torch.Tensor, adj: torch.Tensor) -> torch.Tensor:
        return torch.relu(adj @ self.w(h)) + torch.relu(self.v(h))


class Critic(nn.Module):
    """PIC's permutation-invariant critic: (obs (B, N, dim), act (B, N, m)) -> team Q (B,)."""

    def __init__(self, layout: ObsLayout, model, m: int, hidden: int = 128, pool: str = "mean"):
        super().__init__()
        self.norm, self.pool = ObsScale(layout, model), pool
        self.gc1 = GraphConv(layout.dim + m, hidden)
        self.gc2 = GraphConv(hidden, hidden)
        self.q = nn.Linear(hidden, 1)
        with torch.no_grad():
            self.q.weight.mul_(0.1)
            self.q.bias.mul_(0.1)

    def forward(self, obs: torch.Tensor, act: torch.Tensor) -> torch.Tensor:
        n = obs.shape[1]
        adj = (torch.ones(n, n, dtype=obs.dtype) - torch.eye(n, dtype=obs.dtype)) / n  # fully connected
        h = self.gc2(self.gc1(torch.cat([self.norm(obs), act], dim=-1), adj), adj)
        pooled = h.mean(dim=1) if self.pool == "mean" else h.max(dim=1).values
        return self.q(pooled).squeeze(-1)
