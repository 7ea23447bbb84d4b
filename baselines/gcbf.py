"""GCBF (Zhang, Garg, Fan, CoRL 2023): a graph control barrier function over the sensing graph,
learned with a distributed controller, as the public code (MIT-REALM/gcbf-pytorch) does it.

* The sensing graph: each agent's in-edges come from the agents and wall points within the sensing
  radius (1.0 m = 10 r, GCBF's ``comm_radius`` / ``drone_radius`` ratio; at most the K = 8 nearest
  agents and Kw = 4 wall points the env senses, GCBF's ``max_neighbors`` option).  Node features
  are the node kind (agent 0, wall point 1), edge features the relative state ``x_j - x_i``.  The
  graph is read from the observation's neighbour and wall blocks (``ObsLayout``), built in O(N)
  per step by the env's neighbour search, and kept padded as (N, K + Kw): never N x N.
* CBF: one GNN layer, message ``phi([x_i, x_j, e_ij])`` (spectral-normalised MLP), attention
  aggregation (a gate MLP, softmax over the in-edges), update ``gamma([aggr, x_i])``, then an MLP
  with tanh to one value ``h_i`` per agent.
* Controller: the same kind of layer (no spectral norm), its features with the reference control
  ``k(x)`` to an MLP that outputs a *residual*: ``u = clip(k(x) + residual)`` within the input
  limits (GCBF's env clamps its actions to their limits; here the limits are the paper's).
* Labels from distances: an agent is unsafe when a member is in collision (agents < 2r, walls < r)
  or within the warning zone (4r / 3r) with its velocity inside the collision cone of that member;
  safe when every member is beyond the warning zone.
* Loss: ``relu(h + eps)`` on unsafe agents, ``relu(-h + eps)`` on safe ones, ``relu(-h_dot - alpha h
  + eps)`` on all (``h_dot = (h(x') - h(x)) / dt`` with the links kept, every agent under its
  current action), and ``||residual||^2``; weights 1, 1, 0.5, 0.05 (SimpleDrone), alpha 1, eps 0.02.
  Both nets are updated together (Adam, gradient norm clipped to 1e-3), 10 inner iterations on
  balanced samples from the current and the older data.
  Exploration: the residual is zeroed (the nominal acts) with a probability that decays from 1 to 0.
* Test time: agents whose condition holds under the nominal input keep it; the others refine their
  residual with Adam (lr 0.1, at most 30 iterations, GCBF's random gradient noise x 30) on
  ``relu(-h_dot - alpha h)``.

What differs from the public code, and why:
* Widths are 1/32 of the public ones (2048 -> 64 hidden, 1024 -> 64 features): the public networks
  are ~20 M parameters, neither trainable on this 2-core machine in minutes, nor shippable under
  1 MB, nor runnable at 1024 agents in tens of milliseconds per step; 64 snapshots per inner
  iteration instead of ~300 graphs, for the same reason.
* The new-link correction of ``h_dot`` (a detached residue from re-linking the predicted graph) is
  left out: with K = 8 neighbours sensed to 1 m, links appear at the edge of the radius where they
  hardly move h.
* The refinement is decentralized (neighbours' inputs held at zero; the public ``apply`` steps the
  whole swarm's graph jointly) and each agent keeps the best residual it has seen, so refinement
  never increases its violation.
* The one-step prediction uses the env's exact discrete map; network inputs are scaled as MA-CBF's.
* Schedule for the budget: updates every 100 env steps (public 500), CBF learning rate 1e-3
  (public 3e-4; the actor's 1e-3 kept), 400-step scenes of 16 agents in a 4 m arena (SimpleDrone's
  2 m at half our agent radius); the residual penalty on the residual in units of the input limits.

    maicbf train gcbf --world maze --steps 24000 --out runs/gcbf_maze
    policy = maicbf_env.policies.load("gcbf", world="maze")
"""

from __future__ import annotations

import logging
import math
import sys
import time
from dataclasses import asdict, dataclass, fields
from pathlib import Path

import numpy as np
import torch
from torch import nn
from torch.nn.utils.parametrizations import spectral_norm

from maicbf_env.dynamics import make_model
from maicbf_env.learning.cbf_common import (FlatMembers, FlatStep, Members, SnapshotBuffer, check_env_fits,
                                            checkpoint_note, flatten_members, frozen, gather_neighbour_actions,
                                            load_optimizer_state, members_from_obs,
                                            linear_layers, mlp_backward, mlp_forward, optimizer_state, reference_action,
                                            refine_adam, scene_neighbour_indices,
                                            segment_softmax, segment_sum, shipped_checkpoint, sparse_apply,
                                            state_scale, step_members)
from maicbf_env.learning.checkpoint import CheckpointError, load_checkpoint, load_state, save_checkpoint
from maicbf_env.learning.encoders import mlp
from maicbf_env.learning.training import TrainLog, base_parser, evaluate, positive_float, positive_int
from maicbf_env.obs import ObsLayout
from maicbf_env.policies import PolicyBase

__all__ = ["GcbfConfig", "GraphLayer", "GcbfModel", "GcbfPolicy", "gcbf_loss", "sensing_graph", "train",
           "load_policy", "train_cli"]

METHOD = "gcbf"


@dataclass
class GcbfConfig:
    """Defaults from MIT-REALM/gcbf-pytorch (``algo/gcbf.py``, ``trainer/hyperparams.yaml`` SimpleDrone,
    ``env/simple_drone.py``) unless noted."""

    n_agents: int = 16
    # training scenes stepped as one batch (maicbf_env.vector_env): each array step adds n_envs
    # snapshots to the buffer; n_envs = 1 is the single-scene training exactly (checked: weight hash)
    n_envs: int = 1
    world: str = "maze"
    dynamics: str = "quadrotor"
    # SimpleDrone: 16 agents in 2 m with 0.05 m drones = 16 in 4 m at our 0.1 m (1.0 agents per m^2)
    area_size: float = 4.0
    episode_steps: int = 400  # a new scene (new encounters) after this many env steps
    steps: int = 24_000
    seed: int = 0
    sensing_radius: float = 1.0  # comm_radius = 10 drone radii
    # labels, in agent radii (collision 2r with agents, r with walls; warning / safe zone 4r, 3r)
    warn_agent: float = 4.0
    warn_wall: float = 3.0
    cone: bool = True  # the unsafe-direction cone inside the warning zone
    # loss (SimpleDrone gcbf hyperparameters)
    alpha: float = 1.0
    eps: float = 0.02
    coef_unsafe: float = 1.0
    coef_safe: float = 1.0
    coef_h_dot: float = 0.5
    coef_action: float = 0.05
    # units of ||residual||^2: "limits" (over the input limits) or "physical" (u_limit^2 ~ 1/23 as
    # much); measured both, benchmarks/results/archive/baselines_record.md: "physical" let the residual wreck k(x)
    action_units: str = "limits"
    # optimisation
    lr_cbf: float = 1e-3  # public 3e-4 over 500k env steps; ours ~24k
    lr_actor: float = 1e-3
    grad_clip: float = 1e-3
    update_every: int = 100  # env steps between updates (public batch_size 500)
    inner_iter: int = 10
    batch_snapshots: int = 64  # ours (public: batch_size // 5 segments of 3 graphs)
    buffer_size: int = 10_000
    # test-time refinement (GCBF.apply)
    refine_lr: float = 0.1
    refine_iters: int = 30
    refine_noise: float = 30.0
    # networks (1/32 of the public widths: 2048 -> 64 hidden, 256 -> 32 messages, 1024 -> 64 features)
    phi_hidden: tuple[int, ...] = (64, 64)
    phi_dim: int = 32
    gate_hidden: tuple[int, ...] = (32,)
    gamma_hidden: tuple[int, ...] = (64, 64)
    feat_dim: int = 64
    head_hidden: tuple[int, ...] = (64, 32)
    # continued training: start both nets from this gcbf checkpoint (its network config must match),
    # with the nominal acting with probability explore_start * (1 - step / steps) (public: 1 -> 0)
    init_from: str | None = None
    explore_start: float = 1.0
    # logging
    log_every: int = 2000
    eval_every: int = 10_000
    eval_agents: int = 16
    eval_steps: int = 1000

    def validate(self) -> "GcbfConfig":
        for f in ("n_agents", "n_envs", "episode_steps", "steps", "update_every", "inner_iter", "batch_snapshots",
                  "buffer_size", "refine_iters", "phi_dim", "feat_dim", "log_every", "eval_agents", "eval_steps"):
            v = getattr(self, f)
            if not isinstance(v, (int, np.integer)) or v < 1:
                raise ValueError(f"GcbfConfig.{f} must be a positive integer, got {v!r}")
        for f in ("area_size", "sensing_radius", "warn_agent", "warn_wall", "alpha", "lr_cbf", "lr_actor",
                  "grad_clip", "refine_lr"):
            v = getattr(self, f)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
                raise ValueError(f"GcbfConfig.{f} must be a positive finite number, got {v!r}")
        if self.world not in ("empty", "maze"):
            raise ValueError(f"GcbfConfig.world must be 'empty' or 'maze', got {self.world!r}")
        if self.action_units not in ("physical", "limits"):
            raise ValueError(f"GcbfConfig.action_units must be 'physical' or 'limits', got {self.action_units!r}")
        if not (isinstance(self.explore_start, (int, float)) and 0.0 <= self.explore_start <= 1.0):
            raise ValueError(f"GcbfConfig.explore_start must be in [0, 1], got {self.explore_start!r}")
        if self.warn_agent <= 2.0 or self.warn_wall <= 1.0:
            raise ValueError("the warning zones must lie beyond the collision distances (2r agents, r walls)")
        return self

    @classmethod
    def from_dict(cls, d: dict) -> "GcbfConfig":
        names = {f.name for f in fields(cls)}
        return cls(**{k: (tuple(v) if isinstance(v, list) else v) for k, v in d.items() if k in names})


# --------------------------------------------------------------------------- the sensing graph
def sensing_graph(layout: ObsLayout, obs: torch.Tensor, radius: float) -> Members:
    """Every agent's in-edges, padded (N, K + Kw): neighbour agents and wall points within
    ``radius``, from the observation blocks (the env found them in O(N)); no N x N object."""
    return members_from_obs(layout, obs, radius)


# --------------------------------------------------------------------------- networks
def _snmlp(sizes: list[int], lipschitz: bool) -> nn.Sequential:
    """GCBF's MLP: ReLU hidden layers, spectral-normalised linear maps for the CBF (``limit_lip``)."""
    net = mlp(sizes)
    if lipschitz:
        for i, layer in enumerate(net):
            if isinstance(layer, nn.Linear):
                net[i] = spectral_norm(layer)
    return net


class GraphLayer(nn.Module):
    """One message-passing layer with attention aggregation over the padded in-edges.

    msg_ij = phi([x_i, x_j, e_ij]); a_ij = softmax_j(gate(msg_ij)) over present edges;
    out_i = gamma([sum_j a_ij msg_ij, x_i]).  No edges: the aggregate is zero."""

    def __init__(self, node_dim: int, edge_dim: int, cfg: GcbfConfig, lipschitz: bool):
        super().__init__()
        self.phi = _snmlp([2 * node_dim + edge_dim, *cfg.phi_hidden, cfg.phi_dim], lipschitz)
        self.gate = mlp([cfg.phi_dim, *cfg.gate_hidden, 1])
        self.gamma = _snmlp([cfg.phi_dim + node_dim, *cfg.gamma_hidden, cfg.feat_dim], lipschitz)
        self.phi_dim = cfg.phi_dim

    def forward(self, x_i: torch.Tensor, x_j: torch.Tensor, e: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
        # x_i (..., node), x_j (..., M, node), e (..., M, edge), mask (..., M)
        xi = x_i.unsqueeze(-2).expand(*x_j.shape[:-1], x_i.shape[-1])
        # messages and gates on the present edges only (most padded slots are empty)
        msg = sparse_apply(self.phi, torch.cat([xi, x_j, e], dim=-1), mask, self.phi_dim)
        g = sparse_apply(self.gate, msg, mask, 1, fill=float("-inf")).squeeze(-1)
        a = torch.softmax(g, dim=-1)
        a = torch.where(mask, a, torch.zeros_like(a))  # rows without edges: softmax of -inf is nan
        aggr = (a.unsqueeze(-1) * msg).sum(-2)
        return self.gamma(torch.cat([aggr, x_i], dim=-1))

    def forward_flat(self, x_i: torch.Tensor, x_j: torch.Tensor, e: torch.Tensor, owner: torch.Tensor) -> torch.Tensor:
        """``forward`` on flat edges: x_i (R, node), x_j (P, node), e (P, edge), owner (P,) -> (R, feat);
        the softmax and the sum over each agent's in-edges are segment operations (the padded
        ``forward``'s result up to rounding)."""
        R = x_i.shape[0]
        msg = self.phi(torch.cat([x_i[owner], x_j, e], dim=-1))
        a = segment_softmax(self.gate(msg).squeeze(-1), owner, R)
        aggr = segment_sum(a.unsqueeze(-1) * msg, owner, R)
        return self.gamma(torch.cat([aggr, x_i], dim=-1))


class GcbfModel(nn.Module):
    """CBF GNN + controller GNN + the fixed geometry (scales, thresholds, discrete model)."""

    def __init__(self, layout: ObsLayout, model, cfg: GcbfConfig, agent_radius: float):
        super().__init__()
        self.cfg, self.layout, self.model = cfg, layout, model
        n, m = layout.n_state, model.input_dim
        self.agent_radius = float(agent_radius)
        self.register_buffer("scale", torch.tensor(state_scale(model, cfg.sensing_radius), dtype=torch.float32))
        self.register_buffer("A", torch.tensor(model.A, dtype=torch.float32))
        self.register_buffer("B", torch.tensor(model.B, dtype=torch.float32))
        self.register_buffer("u_limit", torch.tensor(model.u_limit, dtype=torch.float32))
        self.cbf_layer = GraphLayer(1, n, cfg, lipschitz=True)
        self.cbf_head = nn.Sequential(mlp([cfg.feat_dim, *cfg.head_hidden, 1]), nn.Tanh())
        self.actor_layer = GraphLayer(1, n, cfg, lipschitz=False)
        self.actor_head = mlp([cfg.feat_dim + m, *cfg.head_hidden, m])

    def graph(self, obs: torch.Tensor) -> Members:
        return sensing_graph(self.layout, obs, self.cfg.sensing_radius)

    def _nodes(self, g: Members):
        x_j = g.is_wall.to(g.rel.dtype).expand(g.mask.shape).unsqueeze(-1)
        x_i = torch.zeros(*g.mask.shape[:-1], 1, dtype=g.rel.dtype)
        return x_i, x_j

    def barrier(self, g: Members) -> torch.Tensor:
        x_i, x_j = self._nodes(g)
        return self.cbf_head(self.cbf_layer(x_i, x_j, g.rel / self.scale, g.mask)).squeeze(-1)

    def residual(self, g: Members, u_ref: torch.Tensor) -> torch.Tensor:
        """The controller's output, in units of the input limits."""
        x_i, x_j = self._nodes(g)
        feat = self.actor_layer(x_i, x_j, g.rel / self.scale, g.mask)
        return self.actor_head(torch.cat([feat, u_ref / self.u_limit], dim=-1))

    # the acting path on flat edges (the present in-edges only; FlatMembers)
    def _flat_nodes(self, is_wall: torch.Tensor, n_rows: int, dtype) -> tuple[torch.Tensor, torch.Tensor]:
        return torch.zeros(n_rows, 1, dtype=dtype), is_wall.to(dtype).unsqueeze(-1)

    def barrier_flat(self, rel: torch.Tensor, fm: FlatMembers) -> torch.Tensor:
        """h per agent from flat edges ``rel`` (P, n) (fm: owners and kinds)."""
        x_i, x_j = self._flat_nodes(fm.is_wall, fm.n_rows, rel.dtype)
        return self.cbf_head(self.cbf_layer.forward_flat(x_i, x_j, rel / self.scale, fm.owner)).squeeze(-1)

    def residual_flat(self, fm: FlatMembers, u_ref: torch.Tensor) -> torch.Tensor:
        x_i, x_j = self._flat_nodes(fm.is_wall, fm.n_rows, fm.rel.dtype)
        feat = self.actor_layer.forward_flat(x_i, x_j, fm.rel / self.scale, fm.owner)
        return self.actor_head(torch.cat([feat, u_ref / self.u_limit], dim=-1))

    def action(self, u_ref: torch.Tensor, res: torch.Tensor) -> torch.Tensor:
        return torch.clamp(u_ref + res * self.u_limit, -self.u_limit, self.u_limit)

    def h_dot_violation(self, obs, g: Members, h, u, u_nb=None, eps: float = 0.0) -> torch.Tensor:
        """relu(-h_dot - alpha h + eps) per agent, the links kept."""
        h_next = self.barrier(step_members(self.layout, self.A, self.B, obs, g, u, u_nb))
        h_dot = (h_next - h) / self.model.dt
        return torch.relu(-h_dot - self.cfg.alpha * h + eps)

    def labels(self, obs: torch.Tensor, g: Members) -> tuple[torch.Tensor, torch.Tensor]:
        """(unsafe, safe) per agent from distances (and GCBF's collision cone in the warning zone)."""
        r = self.agent_radius
        coll = torch.where(g.is_wall, torch.tensor(r), torch.tensor(2 * r))
        warn = torch.where(g.is_wall, torch.tensor(self.cfg.warn_wall * r), torch.tensor(self.cfg.warn_agent * r))
        collide = g.mask & (g.dist < coll)
        near = g.mask & (g.dist < warn)
        unsafe_m = collide
        if self.cfg.cone:
            pi = list(self.layout.pos_idx)
            vi = [i + len(pi) for i in pi]  # velocity follows position in the state (both models)
            v = self.layout.own_state(obs)[..., vi]
            vdir = v / (torch.linalg.vector_norm(v, dim=-1, keepdim=True) + 1e-5)
            pdir = g.rel[..., pi] / (g.dist.clamp(min=1e-6).unsqueeze(-1))  # i -> j
            inner = (pdir * vdir.unsqueeze(-2)).sum(-1)
            thr = torch.cos(torch.asin(torch.clamp(coll / g.dist.clamp(min=1e-6), max=1.0)))
            unsafe_m = unsafe_m | (near & (inner > thr))
        return unsafe_m.any(-1), ~near.any(-1)


def gcbf_loss(net: GcbfModel, obs: torch.Tensor, idx: torch.Tensor, u_ref: torch.Tensor):
    """The GCBF loss on snapshots obs (B, N, D), neighbour indices (B, N, K), reference (B, N, m)."""
    cfg = net.cfg
    g = net.graph(obs)
    h = net.barrier(g)
    res = net.residual(g, u_ref)
    u = net.action(u_ref, res)
    u_nb = gather_neighbour_actions(u, idx)
    unsafe, safe = net.labels(obs, g)
    uf, sf = unsafe.float(), safe.float()
    l_unsafe = (torch.relu(h + cfg.eps) * uf).sum() / uf.sum().clamp(min=1.0)
    l_safe = (torch.relu(-h + cfg.eps) * sf).sum() / sf.sum().clamp(min=1.0)
    viol = net.h_dot_violation(obs, g, h, u, u_nb, eps=cfg.eps)
    l_hdot = viol.mean()
    res_u = res * net.u_limit if cfg.action_units == "physical" else res
    l_act = (res_u * res_u).sum(-1).mean()
    loss = (cfg.coef_unsafe * l_unsafe + cfg.coef_safe * l_safe + cfg.coef_h_dot * l_hdot
            + cfg.coef_action * l_act)
    with torch.no_grad():
        def acc(cond, mask):
            n = mask.sum()
            return float((cond.float() * mask).sum() / n) if n > 0 else float("nan")

        stats = {"loss": float(loss), "l_unsafe": float(l_unsafe), "l_safe": float(l_safe), "l_h_dot": float(l_hdot),
                 "l_action": float(l_act), "acc_unsafe": acc(h < 0, uf), "acc_safe": acc(h >= 0, sf),
                 "acc_h_dot": float((viol <= cfg.eps).float().mean()), "unsafe_frac": float(uf.mean())}
    return loss, stats


# --------------------------------------------------------------------------- policy
class GcbfPolicy(PolicyBase):
    """The trained GCBF controller with its test-time refinement, on (N, obs_dim) observations."""

    name = "gcbf"

    def __init__(self, net: GcbfModel, refine: bool = True, refine_iters: int | None = None, seed: int = 0):
        self.net = net.eval()
        self.layout, self.model = net.layout, net.model
        self.refine = bool(refine)
        self.refine_iters = net.cfg.refine_iters if refine_iters is None else int(refine_iters)
        self.gen = torch.Generator().manual_seed(seed)
        self.last_info: dict = {}

    def reset(self, n_agents: int, seed: int | None = None) -> None:
        if seed is not None:
            self.gen.manual_seed(int(seed))

    def flat_violation(self, obs_t: torch.Tensor, fm: FlatMembers, h: torch.Tensor, u_ref: torch.Tensor):
        """residual -> relu(-h_dot - alpha h) per agent on flat edges (``FlatStep``: the one-step
        prediction is affine in the agent's own input, built once): ``h_dot_violation`` up to rounding."""
        net = self.net
        step = FlatStep(self.layout, net.A, net.B, self.layout.own_state(obs_t), fm)

        def fn(r: torch.Tensor) -> torch.Tensor:
            rel, _ = step(net.action(u_ref, r))
            h_dot = (net.barrier_flat(rel, fm) - h) / net.model.dt
            return torch.relu(-h_dot - net.cfg.alpha * h)
        return fn

    def flat_violation_grad(self, obs_t: torch.Tensor, fm: FlatMembers, h: torch.Tensor, u_ref: torch.Tensor):
        """``flat_violation`` with its gradient by an explicit backward pass (the clamp, the affine
        one-step prediction, the CBF layer's messages, attention softmax and sums over each agent's
        edges, its update MLP, the head and tanh): residual (R, m) -> (violation (R,), gradient (R, m)).
        No autograd graph: a refinement step is a fixed number of batched ops over the P edges."""
        net = self.net
        layer = net.cbf_layer
        step = FlatStep(self.layout, net.A, net.B, self.layout.own_state(obs_t), fm)
        phi, gate, gamma = linear_layers(layer.phi), linear_layers(layer.gate), linear_layers(layer.gamma)
        head = linear_layers(net.cbf_head[0])
        owner, R = fm.owner, fm.n_rows
        x_i, x_j = net._flat_nodes(fm.is_wall, R, h.dtype)
        xi_e = x_i[owner]
        dt, alpha = net.model.dt, net.cfg.alpha
        lim = net.u_limit

        def fn(r: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
            raw = u_ref + r * lim
            u = torch.clamp(raw, -lim, lim)
            rel, _ = step(u)
            msg, m_phi = mlp_forward(phi, torch.cat([xi_e, x_j, rel / net.scale], dim=-1))
            score, m_gate = mlp_forward(gate, msg)
            a = segment_softmax(score.squeeze(-1), owner, R)
            aggr = segment_sum(a.unsqueeze(-1) * msg, owner, R)
            feat, m_gamma = mlp_forward(gamma, torch.cat([aggr, x_i], dim=-1))
            pre, m_head = mlp_forward(head, feat)
            h_next = torch.tanh(pre.squeeze(-1))
            arg = -(h_next - h) / dt - alpha * h
            viol = torch.relu(arg)
            # backward
            g_pre = (-(arg > 0).to(h.dtype) / dt * (1 - h_next * h_next)).unsqueeze(-1)
            g_feat = mlp_backward(head, m_head, g_pre)
            g_aggr = mlp_backward(gamma, m_gamma, g_feat)[:, : msg.shape[-1]]
            g_ae = g_aggr[owner]  # (P, phi)
            g_a = (msg * g_ae).sum(-1)
            g_score = a * (g_a - segment_sum(a * g_a, owner, R)[owner])
            g_msg = a.unsqueeze(-1) * g_ae + mlp_backward(gate, m_gate, g_score.unsqueeze(-1))
            g_in = mlp_backward(phi, m_phi, g_msg)
            g_rel = g_in[:, x_i.shape[-1] + x_j.shape[-1]:] / net.scale
            g_u = segment_sum(-g_rel * step.keep, owner, R) @ net.B
            inside = (raw >= -lim) & (raw <= lim)  # where torch.clamp passes the gradient
            return viol, g_u * inside.to(h.dtype) * lim
        return fn

    def act(self, obs: np.ndarray) -> np.ndarray:
        """Batched over all agents on flat edges (no per-agent Python, no N x N object); the agents
        whose condition fails under k(x) refine their residual together, at most ``refine_iters``
        Adam steps, each on its own input."""
        obs = np.asarray(obs, dtype=np.float32)
        obs_t = torch.from_numpy(obs)
        u_ref = torch.from_numpy(reference_action(self.model, self.layout, obs).astype(np.float32))
        net = self.net
        self.last_info = {"refined_agents": 0, "iterations": 0}
        with frozen(net), torch.inference_mode():
            fm = flatten_members(net.graph(obs_t))
            res = net.residual_flat(fm, u_ref)
            if not self.refine or self.refine_iters <= 0:
                return self._limit(net.action(u_ref, res))
            h = net.barrier_flat(fm.rel, fm)
            # agents whose condition holds under the nominal input keep it (GCBF.apply)
            nominal_ok = self.flat_violation(obs_t, fm, h, u_ref)(torch.zeros_like(res)) <= 0
            res = torch.where(nominal_ok.unsqueeze(-1), torch.zeros_like(res), res)
            rows = torch.nonzero(~nominal_ok).squeeze(-1)
            if len(rows):
                sub_fm, _ = fm.subset(~nominal_ok)
                fn = self.flat_violation_grad(obs_t[rows], sub_fm, h[rows], u_ref[rows])
                sub, info = refine_adam(res[rows], fn, self.refine_iters, net.cfg.refine_lr,
                                        noise=net.cfg.refine_noise, generator=self.gen)
                res = res.clone()
                res[rows] = sub
                self.last_info = {k: v for k, v in info.items() if not torch.is_tensor(v)}
        return self._limit(net.action(u_ref, res).detach())

    def _limit(self, u: torch.Tensor) -> np.ndarray:
        # the clamp again in float64: float32 rounding of the limit would read as a violation
        lim = self.model.u_limit
        return np.clip(u.double().numpy(), -lim, lim)

    def save(self, path) -> Path:
        return _save(path, self.net, extra={})


# --------------------------------------------------------------------------- checkpoints
def _build(cfg: GcbfConfig, layout: ObsLayout, agent_radius: float, dt: float) -> GcbfModel:
    return GcbfModel(layout, make_model(cfg.dynamics, dt=dt), cfg, agent_radius)


def _weights(net: GcbfModel) -> dict:
    return {"cbf": {**{f"layer.{k}": v for k, v in net.cbf_layer.state_dict().items()},
                    **{f"head.{k}": v for k, v in net.cbf_head.state_dict().items()}},
            "actor": {**{f"layer.{k}": v for k, v in net.actor_layer.state_dict().items()},
                      **{f"head.{k}": v for k, v in net.actor_head.state_dict().items()}}}


def _load_weights(net: GcbfModel, state: dict, path) -> None:
    for part, layer, head in (("cbf", net.cbf_layer, net.cbf_head), ("actor", net.actor_layer, net.actor_head)):
        sd = state.get(part)
        if sd is None:
            raise CheckpointError(f"checkpoint {path} has no weights for {part!r}")
        load_state(layer, {k[6:]: v for k, v in sd.items() if k.startswith("layer.")}, path, f"{part} layer")
        load_state(head, {k[5:]: v for k, v in sd.items() if k.startswith("head.")}, path, f"{part} head")


def _save(path, net: GcbfModel, extra: dict, optim: dict | None = None) -> Path:
    state = _weights(net)
    if optim:
        state.update(optim)
    return save_checkpoint(path, method=METHOD, config=asdict(net.cfg), state=state,
                           extra={"layout": net.layout.as_dict(), "agent_radius": net.agent_radius,
                                  "dt": net.model.dt, **extra})


def _load_net(path) -> tuple[GcbfModel, dict]:
    ckpt = load_checkpoint(path, method=METHOD)
    extra = ckpt["extra"]
    try:
        cfg = GcbfConfig.from_dict(ckpt["config"]).validate()
        net = _build(cfg, ObsLayout(**extra["layout"]), float(extra["agent_radius"]), float(extra["dt"]))
    except (KeyError, TypeError, ValueError) as err:
        raise CheckpointError(f"checkpoint {path} has an unusable config: {err}") from None
    _load_weights(net, ckpt["state"], path)
    return net, ckpt


def load_policy(env=None, *, world: str = "maze", path=None, refine: bool = True,
                refine_iters: int | None = None, seed: int = 0) -> GcbfPolicy:
    """The shipped GCBF policy for ``world`` (or the checkpoint at ``path``); ``env`` is checked
    to have the observation layout, dynamics and time step the checkpoint was trained on."""
    shipped = path is None
    path = Path(path) if path is not None else shipped_checkpoint(METHOD, world)
    net, ckpt = _load_net(path)
    if env is not None:
        check_env_fits(path, ckpt["extra"], env, net.cfg.dynamics, net.model.dt)
    pol = GcbfPolicy(net, refine=refine, refine_iters=refine_iters, seed=seed)
    # which file serves this world, and why (the maze checkpoint may serve the empty world)
    pol.checkpoint = path
    pol.checkpoint_note = checkpoint_note(METHOD, world if shipped else None, path, net.cfg.world)
    logging.getLogger(__name__).info(pol.checkpoint_note)
    return pol


# --------------------------------------------------------------------------- training
def train(config: GcbfConfig, out: str | Path = "runs/gcbf", resume: bool = False, progress: bool = True,
          threads: int = 1, command: str | None = None) -> Path:
    """Train GCBF off-policy from a replay buffer of whole-scene snapshots, collected from the
    ``n_envs`` scenes of one ``vector_env`` (``steps`` and ``update_every`` count scene steps: one
    array step = n_envs of them, each one snapshot; exploration is drawn per scene); writes OUT/last.pt
    (resumable; the buffer is not saved, it refills), OUT/final.pt (weights only), OUT/log.csv,
    OUT/curve.png.  Returns the path of final.pt."""
    cfg = config.validate()
    torch.set_num_threads(int(threads))
    torch.manual_seed(cfg.seed)
    rng = np.random.default_rng(cfg.seed)
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    from maicbf_env.vector_env import vector_env

    E, N = cfg.n_envs, cfg.n_agents
    env = vector_env(E, n_agents=N, world=cfg.world, dynamics=cfg.dynamics, area_size=cfg.area_size,
                     max_steps=cfg.episode_steps, autoreset=False)
    swarm = env.unwrapped.swarm  # VectorSwarm: (E N, ...) rows; E = 1 steps the Swarm itself
    net = _build(cfg, swarm.layout, swarm.config.agent_radius, swarm.model.dt).eval()  # train() only in updates
    cbf_params = list(net.cbf_layer.parameters()) + list(net.cbf_head.parameters())
    actor_params = list(net.actor_layer.parameters()) + list(net.actor_head.parameters())
    opt_c = torch.optim.Adam(cbf_params, lr=cfg.lr_cbf)
    opt_a = torch.optim.Adam(actor_params, lr=cfg.lr_actor)
    step, episode = 0, 0
    log = TrainLog(out, resume=resume)
    if cfg.init_from and not (resume and (out / "last.pt").is_file()):
        src, ck = _load_net(cfg.init_from)
        if src.layout.as_dict() != swarm.layout.as_dict():
            raise CheckpointError(f"--init-from {cfg.init_from}: its observation layout differs from this env's")
        _load_weights(net, ck["state"], cfg.init_from)  # a width mismatch fails here, naming the file
    if resume and (out / "last.pt").is_file():
        ck = load_checkpoint(out / "last.pt", method=METHOD)
        _load_weights(net, ck["state"], out / "last.pt")
        load_optimizer_state(opt_c, ck["state"].get("opt_cbf", {}))
        load_optimizer_state(opt_a, ck["state"].get("opt_actor", {}))
        step, episode = int(ck["extra"]["step"]), int(ck["extra"]["episode"])
    buf = SnapshotBuffer(cfg.buffer_size, cfg.n_agents, swarm.layout.dim, swarm.layout.n_neighbors, seed=cfg.seed)
    def reset_scenes():  # scene k of this batch of episodes: the (episode + k)-th training seed
        return swarm.reset(seed=[cfg.seed * 100_003 + episode + k for k in range(E)])[0]

    obs = reset_scenes()
    ep_t = 0
    collided = np.zeros(E * N, bool)
    window: dict[str, list[float]] = {}
    t0 = time.perf_counter()
    wall_before = float(log.rows[-1]["wall_s"]) if log.rows and "wall_s" in log.rows[-1] else 0.0
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=cfg.steps, initial=step, desc="gcbf", unit="step", file=sys.stderr, smoothing=0.05)
    next_log = (step // cfg.log_every + 1) * cfg.log_every
    next_eval = (step // cfg.eval_every + 1) * cfg.eval_every if cfg.eval_every else None
    since_update = 0
    while step < cfg.steps:
        idx = scene_neighbour_indices(swarm)  # (E, N, K), scene-local
        u_ref = reference_action(net.model, net.layout, obs).astype(np.float32)
        with torch.no_grad():
            o_t, ur_t = torch.from_numpy(obs), torch.from_numpy(u_ref)
            g = net.graph(o_t)
            res = net.residual(g, ur_t)
            # exploration (Trainer.train): the nominal acts with probability 1 - step / steps, per scene
            nominal = rng.random(E) < cfg.explore_start * (1.0 - step / cfg.steps)
            res = torch.where(torch.from_numpy(np.repeat(nominal, N)).unsqueeze(-1), torch.zeros_like(res), res)
            u = net.action(ur_t, res)
            unsafe, _ = net.labels(o_t, g)
        buf.add_scenes(obs.reshape(E, N, -1), idx, unsafe.reshape(E, N).any(-1).numpy())
        r = swarm.step(u.double().numpy())
        collided |= r.info["collision_agent"] | r.info["collision_wall"]
        obs = r.obs
        step += E
        ep_t += 1
        since_update += E
        if ep_t >= cfg.episode_steps:
            window.setdefault("episode_safe_rate", []).append(1.0 - collided.mean())
            window.setdefault("episode_reach_rate", []).append(float(r.info["reached"].mean()))
            episode += E
            obs = reset_scenes()
            collided[:] = False
            ep_t = 0
        if since_update >= cfg.update_every:
            net.train()
            for _ in range(cfg.inner_iter):
                # half from the data since the last update, half from the older memory (when there is any)
                older = buf.size > since_update
                n_cur = cfg.batch_snapshots // 2 if older else cfg.batch_snapshots
                parts = [buf.sample(n_cur, balanced=True, newest=since_update)]
                if older:
                    parts.append(buf.sample(cfg.batch_snapshots - n_cur, balanced=True, skip_newest=since_update))
                batch = {k: torch.cat([p[k] for p in parts]) for k in parts[0]}
                ur_b = reference_action(net.model, net.layout, batch["obs"].numpy()).astype(np.float32)
                ur_b = torch.from_numpy(ur_b)
                loss, stats = gcbf_loss(net, batch["obs"], batch["idx"], ur_b)
                opt_c.zero_grad(set_to_none=True)
                opt_a.zero_grad(set_to_none=True)
                loss.backward()
                torch.nn.utils.clip_grad_norm_(cbf_params, cfg.grad_clip)
                torch.nn.utils.clip_grad_norm_(actor_params, cfg.grad_clip)
                opt_c.step()
                opt_a.step()
                for k, v in stats.items():
                    if not math.isnan(v):
                        window.setdefault(k, []).append(v)
            net.eval()
            since_update = 0
        if bar is not None:
            bar.update(E)
        if step >= next_log or step >= cfg.steps:
            row = {"step": step, "episode": episode, "wall_s": round(wall_before + time.perf_counter() - t0, 1)}
            row.update({k: float(np.mean(v)) for k, v in window.items()})
            if next_eval is not None and step >= next_eval:
                eval_env = {"n_agents": cfg.eval_agents, "world": cfg.world, "dynamics": cfg.dynamics,
                            "max_steps": cfg.eval_steps}
                row.update(evaluate(GcbfPolicy(net, refine=True), eval_env, seeds=[10_000]))
                next_eval += cfg.eval_every
            log.append(**row)
            log.plot(["loss", "acc_unsafe", "acc_safe", "acc_h_dot", "l_action", "eval_collision_avoidance_pct",
                      "eval_reach_rate"], title="GCBF training")
            window = {}
            next_log += cfg.log_every
            _save(out / "last.pt", net, extra={"step": step, "episode": episode},
                  optim={"opt_cbf": optimizer_state(opt_c), "opt_actor": optimizer_state(opt_a)})
            if bar is not None:
                bar.set_postfix(loss=f"{row.get('loss', float('nan')):.3f}")
    if bar is not None:
        bar.close()
    env.close()
    return _save(out / "final.pt", net, extra={"command": command or "", "step": step, "episode": episode,
                                                "wall_s": round(wall_before + time.perf_counter() - t0, 1)})


def train_cli(argv: list[str] | None = None) -> int:
    """``maicbf train gcbf ...``"""
    d = GcbfConfig()
    p = base_parser(METHOD, d.steps, default_agents=d.n_agents)
    p.add_argument("--area-size", type=positive_float, default=d.area_size, help="training arena side (m)")
    p.add_argument("--episode-steps", type=positive_int, default=d.episode_steps)
    p.add_argument("--update-every", type=positive_int, default=d.update_every)
    p.add_argument("--envs", type=positive_int, default=d.n_envs,
                   help="training scenes stepped as one batch (vector_env); 1 = the single-scene training")
    p.add_argument("--inner-iter", type=positive_int, default=d.inner_iter)
    p.add_argument("--lr-cbf", type=positive_float, default=d.lr_cbf)
    p.add_argument("--lr-actor", type=positive_float, default=d.lr_actor)
    p.add_argument("--batch-snapshots", type=positive_int, default=d.batch_snapshots)
    p.add_argument("--action-units", choices=("physical", "limits"), default=d.action_units,
                   help="units of the residual penalty (public code: physical)")
    p.add_argument("--log-every", type=positive_int, default=d.log_every)
    p.add_argument("--init-from", default=None, help="start both networks from this gcbf checkpoint")
    p.add_argument("--explore-start", type=float, default=d.explore_start,
                   help="probability that the nominal acts at step 0, decaying linearly to 0 (public: 1)")
    p.add_argument("--eval-agents", type=positive_int, default=d.eval_agents)
    p.add_argument("--eval-steps", type=positive_int, default=d.eval_steps)
    a = p.parse_args(argv)
    cfg = GcbfConfig(n_agents=a.agents, n_envs=a.envs, world=a.world, dynamics=a.dynamics, area_size=a.area_size,
                     episode_steps=a.episode_steps, steps=a.steps, seed=a.seed, update_every=a.update_every,
                     inner_iter=a.inner_iter, lr_cbf=a.lr_cbf, lr_actor=a.lr_actor,
                     batch_snapshots=a.batch_snapshots, action_units=a.action_units, log_every=a.log_every,
                     eval_every=a.eval_every if a.eval_every is not None else d.eval_every,
                     eval_agents=a.eval_agents, eval_steps=a.eval_steps, init_from=a.init_from,
                     explore_start=a.explore_start)
    if a.init_from is not None and not Path(a.init_from).is_file():
        p.error(f"--init-from: no checkpoint at {a.init_from!r}")
    try:
        cfg.validate()
    except ValueError as err:
        p.error(str(err))
    path = train(cfg, out=a.out, resume=a.resume, progress=not a.quiet, threads=a.threads,
                 command=" ".join(["maicbf", "train", METHOD, *(argv if argv is not None else sys.argv[1:])]))
    print(f"gcbf: wrote {path} (log {Path(a.out) / 'log.csv'}, curve {Path(a.out) / 'curve.png'})")
    return 0


if __name__ == "__main__":
    raise SystemExit(train_cli(sys.argv[1:]))
