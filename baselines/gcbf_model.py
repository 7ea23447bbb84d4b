"""GCBF's configuration, networks and loss: the sensing graph, the message-passing layer with attention
aggregation (padded for training, flat for acting), the CBF and controller GNNs, the labels and the
loss.  The method, its sources and what differs from the public code: ``baselines.gcbf``."""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import nn
from torch.nn.utils.parametrizations import spectral_norm

from maicbf_env.config_cli import (
    describe,
    from_dict,
    in_range,
    non_negative_int,
    one_of,
    option,
    positive,
    positive_int,
    require,
)
from maicbf_env.learning.cbf_common import (
    FlatMembers,
    Members,
    gather_neighbour_actions,
    members_from_obs,
    segment_softmax,
    segment_sum,
    sparse_apply,
    state_scale,
    step_members,
)
from maicbf_env.learning.cbf_refine import Workspace, mlp_apply
from maicbf_env.learning.encoders import mlp
from maicbf_env.obs import ObsLayout

__all__ = ["GcbfConfig", "GraphLayer", "GcbfModel", "gcbf_loss", "sensing_graph"]


WORLDS = ("empty", "maze")
DYNAMICS = ("quadrotor", "double_integrator")
ACTION_UNITS = ("physical", "limits")


@dataclass
class GcbfConfig:
    """Defaults from MIT-REALM/gcbf-pytorch (``algo/gcbf.py``, ``trainer/hyperparams.yaml`` SimpleDrone,
    ``env/simple_drone.py``) unless noted."""

    n_agents: int = option(16, flag="--agents", help="agents in the training env")
    # training scenes stepped as one batch (maicbf_env.vector_env): each array step adds n_envs
    # snapshots to the buffer; n_envs = 1 is the single-scene training exactly (checked: weight hash)
    n_envs: int = option(
        1, flag="--envs", help="training scenes stepped as one batch (vector_env); 1 = the single-scene training"
    )
    world: str = option("maze", choices=WORLDS, help="training world")
    dynamics: str = option("quadrotor", choices=DYNAMICS, help="agent model")
    # SimpleDrone: 16 agents in 2 m with 0.05 m drones = 16 in 4 m at our 0.1 m (1.0 agents per m^2)
    area_size: float = option(4.0, help="training arena side (m)")
    episode_steps: int = option(400, help="a new scene (new encounters) after this many env steps")
    steps: int = option(24_000, help="training env steps")
    seed: int = option(0, help="seed of the scenes and the initial weights")
    sensing_radius: float = option(1.0, help="radius of the sensing graph (m; public comm_radius = 10 radii)")
    # labels, in agent radii (collision 2r with agents, r with walls; warning / safe zone 4r, 3r)
    warn_agent: float = option(4.0, help="warning zone around agents, in agent radii (> 2)")
    warn_wall: float = option(3.0, help="warning zone around walls, in agent radii (> 1)")
    cone: bool = option(True, help="the unsafe-direction cone inside the warning zone")
    # loss (SimpleDrone gcbf hyperparameters)
    alpha: float = option(1.0, help="class-K rate of the CBF condition")
    eps: float = option(0.02, help="margin of the CBF losses")
    coef_unsafe: float = option(1.0, help="weight of the unsafe-label loss")
    coef_safe: float = option(1.0, help="weight of the safe-label loss")
    coef_h_dot: float = option(0.5, help="weight of the derivative loss")
    coef_action: float = option(0.05, help="weight of the residual penalty")
    # units of ||residual||^2: "limits" (over the input limits) or "physical" (u_limit^2 ~ 1/23 as
    # much); measured both, benchmarks/results/archive/baselines_record.md: "physical" let the residual wreck k(x)
    action_units: str = option(
        "limits", choices=ACTION_UNITS, help="units of the residual penalty (public code: physical)"
    )
    # optimisation
    lr_cbf: float = option(1e-3, help="Adam step size of the CBF (public 3e-4 over 500k env steps; ours ~24k)")
    lr_actor: float = option(1e-3, help="Adam step size of the controller")
    grad_clip: float = option(1e-3, help="gradient-norm clip")
    update_every: int = option(100, help="env steps between updates (public batch_size 500)")
    inner_iter: int = option(10, help="gradient steps per update")
    batch_snapshots: int = option(64, help="snapshots per gradient step (public: batch_size // 5 segments of 3 graphs)")
    buffer_size: int = option(10_000, help="snapshots kept")
    # test-time refinement (GCBF.apply)
    refine_lr: float = option(0.1, help="step size of the test-time refinement")
    refine_iters: int = option(30, help="steps of the test-time refinement")
    refine_noise: float = option(30.0, help="noise of the test-time refinement")
    # networks (1/32 of the public widths: 2048 -> 64 hidden, 256 -> 32 messages, 1024 -> 64 features)
    phi_hidden: tuple[int, ...] = option((64, 64), help="hidden widths of the message network")
    phi_dim: int = option(32, help="message size")
    gate_hidden: tuple[int, ...] = option((32,), help="hidden widths of the attention gate")
    gamma_hidden: tuple[int, ...] = option((64, 64), help="hidden widths of the node update")
    feat_dim: int = option(64, help="node feature size")
    head_hidden: tuple[int, ...] = option((64, 32), help="hidden widths of the output heads")
    # continued training: start both nets from this gcbf checkpoint (its network config must match),
    # with the nominal acting with probability explore_start * (1 - step / steps) (public: 1 -> 0)
    init_from: str | None = option(None, help="start both networks from this gcbf checkpoint")
    explore_start: float = option(
        1.0, help="probability that the nominal acts at step 0, decaying linearly to 0 (public: 1)"
    )
    # logging
    log_every: int = option(2000, help="env steps between log rows")
    eval_every: int = option(10_000, help="env steps between evaluations (0: none)")
    eval_agents: int = option(16, help="agents of the periodic evaluation")
    eval_steps: int = option(1000, help="steps of the periodic evaluation")

    def __post_init__(self):
        positive_int(
            self,
            "n_agents",
            "n_envs",
            "episode_steps",
            "steps",
            "update_every",
            "inner_iter",
            "batch_snapshots",
            "buffer_size",
            "refine_iters",
            "phi_dim",
            "feat_dim",
            "log_every",
            "eval_agents",
            "eval_steps",
        )
        non_negative_int(self, "eval_every")
        positive(
            self,
            "area_size",
            "sensing_radius",
            "warn_agent",
            "warn_wall",
            "alpha",
            "lr_cbf",
            "lr_actor",
            "grad_clip",
            "refine_lr",
        )
        one_of(self, "world", WORLDS)
        one_of(self, "dynamics", DYNAMICS)
        one_of(self, "action_units", ACTION_UNITS)
        in_range(self, "explore_start", 0.0, 1.0)
        require(
            self.warn_agent > 2.0 and self.warn_wall > 1.0,
            f"the warning zones must lie beyond the collision distances (2r agents, r walls): "
            f"{describe(self, 'warn_agent')} > 2 and {describe(self, 'warn_wall')} > 1",
        )

    def validate(self) -> "GcbfConfig":
        """Checks it again (a config changed after construction); returns it."""
        self.__post_init__()
        return self

    @classmethod
    def from_dict(cls, d: dict) -> "GcbfConfig":
        return from_dict(cls, d)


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

    def forward_flat(
        self,
        x_i: torch.Tensor,
        x_j: torch.Tensor,
        e: torch.Tensor,
        owner: torch.Tensor,
        ws: Workspace | None = None,
        key: str = "layer",
    ) -> torch.Tensor:
        """``forward`` on flat edges: x_i (R, node), x_j (P, node), e (P, edge), owner (P,) -> (R, feat);
        the softmax and the sum over each agent's in-edges are segment operations (the padded
        ``forward``'s result up to rounding).  ``ws``: the acting path's reused buffers (inference)."""
        R = x_i.shape[0]
        msg = mlp_apply(self.phi, torch.cat([x_i[owner], x_j, e], dim=-1), ws, key + ".phi")
        a = segment_softmax(mlp_apply(self.gate, msg, ws, key + ".gate").squeeze(-1), owner, R)
        weighted = (
            torch.mul(a.unsqueeze(-1), msg)
            if ws is None
            else torch.mul(a.unsqueeze(-1), msg, out=ws.get(key + ".am", *msg.shape))
        )
        aggr = segment_sum(weighted, owner, R)
        return mlp_apply(self.gamma, torch.cat([aggr, x_i], dim=-1), ws, key + ".gamma")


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

    def barrier_flat(self, rel: torch.Tensor, fm: FlatMembers, ws: Workspace | None = None) -> torch.Tensor:
        """h per agent from flat edges ``rel`` (P, n) (fm: owners and kinds)."""
        x_i, x_j = self._flat_nodes(fm.is_wall, fm.n_rows, rel.dtype)
        feat = self.cbf_layer.forward_flat(x_i, x_j, rel / self.scale, fm.owner, ws, "cbf")
        return mlp_apply(self.cbf_head, feat, ws, "cbf.head").squeeze(-1).clone()

    def residual_flat(self, fm: FlatMembers, u_ref: torch.Tensor) -> torch.Tensor:
        x_i, x_j = self._flat_nodes(fm.is_wall, fm.n_rows, fm.rel.dtype)
        feat = self.actor_layer.forward_flat(x_i, x_j, fm.rel / self.scale, fm.owner)
        return mlp_apply(self.actor_head, torch.cat([feat, u_ref / self.u_limit], dim=-1))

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
    loss = cfg.coef_unsafe * l_unsafe + cfg.coef_safe * l_safe + cfg.coef_h_dot * l_hdot + cfg.coef_action * l_act
    with torch.no_grad():

        def acc(cond, mask):
            n = mask.sum()
            return float((cond.float() * mask).sum() / n) if n > 0 else float("nan")

        stats = {
            "loss": float(loss),
            "l_unsafe": float(l_unsafe),
            "l_safe": float(l_safe),
            "l_h_dot": float(l_hdot),
            "l_action": float(l_act),
            "acc_unsafe": acc(h < 0, uf),
            "acc_safe": acc(h >= 0, sf),
            "acc_h_dot": float((viol <= cfg.eps).float().mean()),
            "unsafe_frac": float(uf.mean()),
        }
    return loss, stats
