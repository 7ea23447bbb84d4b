"""PPO's numerics shared by MAPPO and InforMARL: observation and value normalizers, GAE, the clipped
update."""

from __future__ import annotations

import numpy as np
import torch
from torch import nn

from maicbf_env.obs import ObsLayout

from .ppo_config import PPOConfig


# --------------------------------------------------------------------------- normalizers
class RunningNorm(nn.Module):
    """Per-feature running mean / variance of inputs (buffers: saved with the weights, frozen at eval).

    ``update(x, mask)`` folds a batch (rows where ``mask`` is True) into the statistics (Chan's
    parallel formula); ``forward`` standardizes and clips to +-``clip``."""

    def __init__(self, dim: int, clip: float = 10.0, eps: float = 1e-4, min_std: float = 1e-2):
        super().__init__()
        self.min_std = float(min_std)
        self.register_buffer("mean", torch.zeros(dim))
        self.register_buffer("var", torch.ones(dim))
        self.register_buffer("count", torch.tensor(eps))
        self.clip = float(clip)

    @torch.no_grad()
    def update(self, x: torch.Tensor, mask: torch.Tensor | None = None) -> None:
        x = x.reshape(-1, x.shape[-1])
        if mask is not None:
            x = x[mask.reshape(-1)]
        if x.shape[0] == 0:
            return
        b_mean, b_var, b_n = x.mean(0), x.var(0, unbiased=False), x.shape[0]
        delta, tot = b_mean - self.mean, self.count + b_n
        self.mean += delta * b_n / tot
        self.var.copy_((self.var * self.count + b_var * b_n + delta**2 * self.count * b_n / tot) / tot)
        self.count.copy_(tot)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        # std floor: a feature that never varied (velocities at rest, absent slots) stays O(1)
        return ((x - self.mean) / torch.sqrt(self.var).clamp(min=self.min_std)).clamp(-self.clip, self.clip)


class ObsScale(nn.Module):
    """Fixed physical scales of the local observation: (obs / scale) clipped to +-``clip``.

    Running statistics are the usual choice, but the actor must act at N = 1024 after training at
    N = 8: there neighbour slots are mostly empty, so their running std is tiny and every dense
    neighbourhood at evaluation would read as a 10-sigma input.  Physical scales mean the same at
    any N: positions relative to the goal / waypoint 2 m (clipped at 10 m), relative positions of
    neighbours and walls 1 m, velocities the speed envelope, other states (tilt) 0.1, masks 1."""

    def __init__(
        self, layout: ObsLayout, model, clip: float = 5.0, goal_m: float = 2.0, rel_m: float = 1.0, other: float = 0.1
    ):
        super().__init__()
        n = layout.n_state
        state = np.full(n, float(other))
        state[list(getattr(model, "vel_idx", []))] = float(model.v_max)
        own, rel = state.copy(), state.copy()
        own[list(layout.pos_idx)] = goal_m
        rel[list(layout.pos_idx)] = rel_m
        scale = np.ones(layout.dim)
        scale[layout.own] = own
        scale[layout.waypoint] = goal_m
        nb = np.ones((layout.n_neighbors, layout.neighbour_width))
        nb[:, :n] = rel
        scale[layout.neighbours] = nb.reshape(-1)
        wl = np.ones((layout.n_wall_obs, 3))
        wl[:, :2] = rel_m
        scale[layout.walls] = wl.reshape(-1)
        self.register_buffer("scale", torch.as_tensor(scale, dtype=torch.float32))
        self.clip = float(clip)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return (x / self.scale).clamp(-self.clip, self.clip)


class ValueNorm(nn.Module):
    """MAPPO's value normalization (on-policy/utils/valuenorm.py): debiased running mean and mean
    square of the returns with decay ``beta``; the critic predicts normalized returns."""

    def __init__(self, beta: float = 0.99999, eps: float = 1e-5):
        super().__init__()
        self.beta, self.eps = float(beta), float(eps)
        self.register_buffer("running_mean", torch.zeros(()))
        self.register_buffer("running_mean_sq", torch.zeros(()))
        self.register_buffer("debiasing_term", torch.zeros(()))

    def _stats(self):
        debias = self.debiasing_term.clamp(min=self.eps)
        mean = self.running_mean / debias
        var = (self.running_mean_sq / debias - mean**2).clamp(min=1e-2)
        return mean, var

    @torch.no_grad()
    def update(self, x: torch.Tensor) -> None:
        w = self.beta
        self.running_mean.mul_(w).add_(x.mean() * (1 - w))
        self.running_mean_sq.mul_(w).add_((x**2).mean() * (1 - w))
        self.debiasing_term.mul_(w).add_(1 - w)

    def normalize(self, x: torch.Tensor) -> torch.Tensor:
        mean, var = self._stats()
        return (x - mean) / torch.sqrt(var)

    def denormalize(self, x: torch.Tensor) -> torch.Tensor:
        mean, var = self._stats()
        return x * torch.sqrt(var) + mean


# --------------------------------------------------------------------------- math
def compute_gae(
    rewards: torch.Tensor, values: torch.Tensor, next_values: torch.Tensor, ends: torch.Tensor, gamma: float, lam: float
) -> tuple[torch.Tensor, torch.Tensor]:
    """GAE over a (T, B) rollout.  ``next_values[t]`` is V(s_{t+1}) of the same episode (at a
    truncation: the value of the final observation, so time-limit ends are bootstrapped, not treated
    as terminal); ``ends[t]`` marks the last step of an episode (stops the advantage recursion)."""
    T = rewards.shape[0]
    adv = torch.zeros_like(rewards)
    last = torch.zeros_like(rewards[0])
    for t in reversed(range(T)):
        delta = rewards[t] + gamma * next_values[t] - values[t]
        last = delta + gamma * lam * (1.0 - ends[t]) * last
        adv[t] = last
    return adv, adv + values


def _huber(err: torch.Tensor, delta: float) -> torch.Tensor:
    a = err.abs()
    return torch.where(a <= delta, 0.5 * err**2, delta * (a - 0.5 * delta))


def ppo_update(
    actor: nn.Module,
    critic: nn.Module,
    optimizer: torch.optim.Optimizer,
    batch: dict,
    cfg: PPOConfig,
    value_norm: ValueNorm | None,
    rng: torch.Generator,
) -> dict[str, float]:
    """Clipped-surrogate PPO with a clipped Huber value loss (MAPPO's r_mappo.py), over minibatches
    of whole envs' samples: ``batch`` holds obs (S, N, obs_dim), critic inputs, actions (S, N, m),
    logp, values (normalized), returns, advantages — S = T x E env-steps."""
    S = batch["obs"].shape[0]
    returns = batch["returns"]
    if value_norm is not None:
        value_norm.update(returns)
        target = value_norm.normalize(returns)
    else:
        target = returns
    adv = batch["adv"]
    adv = (adv - adv.mean()) / (adv.std() + 1e-5)
    stats: dict[str, list[float]] = {k: [] for k in ("policy_loss", "value_loss", "entropy", "approx_kl", "clip_frac")}
    mb = max(1, S // cfg.minibatches)
    params = [p for g in optimizer.param_groups for p in g["params"]]
    for _ in range(cfg.epochs):
        perm = torch.randperm(S, generator=rng)
        for start in range(0, S - mb + 1, mb):
            idx = perm[start : start + mb]
            dist = actor.dist(batch["obs"][idx], batch["offset"][idx] if "offset" in batch else None)
            logp = dist.log_prob(batch["act"][idx]).sum(-1)
            ratio = torch.exp(logp - batch["logp"][idx])
            a = adv[idx]
            pl = -torch.min(ratio * a, ratio.clamp(1 - cfg.clip, 1 + cfg.clip) * a).mean()
            ent = dist.entropy().sum(-1).mean()
            v = critic(batch["critic_in"][idx])
            v_old, tgt = batch["values"][idx], target[idx]
            v_clip = v_old + (v - v_old).clamp(-cfg.clip, cfg.clip)
            vl = torch.max(_huber(tgt - v, cfg.huber_delta), _huber(tgt - v_clip, cfg.huber_delta)).mean()
            loss = pl - cfg.entropy_coef * ent + cfg.value_coef * vl
            optimizer.zero_grad(set_to_none=True)
            loss.backward()
            nn.utils.clip_grad_norm_(params, cfg.max_grad_norm)
            optimizer.step()
            with torch.no_grad():
                log_ratio = logp - batch["logp"][idx]
                stats["approx_kl"].append(float(((ratio - 1) - log_ratio).mean()))
                stats["clip_frac"].append(float(((ratio - 1).abs() > cfg.clip).float().mean()))
            stats["policy_loss"].append(float(pl.detach()))
            stats["value_loss"].append(float(vl.detach()))
            stats["entropy"].append(float(ent.detach()))
    return {k: float(np.mean(v)) for k, v in stats.items()}
