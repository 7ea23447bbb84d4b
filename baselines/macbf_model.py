"""MA-CBF's networks and loss: the barrier and the controller on the sensed members, and the loss of
its paper."""

from __future__ import annotations

import torch
from torch import nn

from maicbf_env.learning.cbf_common import (
    FlatMembers,
    Members,
    gather_neighbour_actions,
    member_labels,
    members_from_obs,
    sparse_apply,
    state_scale,
    step_members,
)
from maicbf_env.learning.cbf_refine import mlp_apply
from maicbf_env.learning.encoders import PointNet, mlp
from maicbf_env.obs import ObsLayout


# --------------------------------------------------------------------------- networks
class _Geometry(nn.Module):
    """Fixed, non-learned pieces shared by both nets: input scales, thresholds and the discrete model."""

    def __init__(self, layout: ObsLayout, model, cfg, agent_radius: float):
        super().__init__()
        self.layout = layout
        self.register_buffer("scale", torch.tensor(state_scale(model, cfg.obs_radius), dtype=torch.float32))
        r = self.agent_radius = float(agent_radius)
        self.agent_thr = (2 * r * cfg.danger_ratio, 2 * r * cfg.safe_ratio)
        self.wall_thr = (r * cfg.danger_ratio, r * cfg.safe_ratio)


def member_features(geo: _Geometry, m: Members) -> torch.Tensor:
    """[scaled relative state, is_wall, d - r_danger] per member (MA-CBF: [x, eye, d - r])."""
    kind = m.is_wall.to(m.rel.dtype).expand(m.rel.shape[:-1])
    r = torch.where(m.is_wall, torch.tensor(geo.wall_thr[0]), torch.tensor(geo.agent_thr[0]))
    d = torch.where(m.mask, m.dist, torch.zeros_like(m.dist))
    return torch.cat([m.rel / geo.scale, kind.unsqueeze(-1), (d - r).unsqueeze(-1) / geo.scale[0]], dim=-1)


def flat_features(geo: _Geometry, rel: torch.Tensor, dist: torch.Tensor, is_wall: torch.Tensor) -> torch.Tensor:
    """``member_features`` of flat (present) members: (P, n), (P,), (P,) -> (P, n + 2)."""
    r = torch.where(is_wall, torch.tensor(geo.wall_thr[0]), torch.tensor(geo.agent_thr[0]))
    return torch.cat(
        [rel / geo.scale, is_wall.to(rel.dtype).unsqueeze(-1), ((dist - r) / geo.scale[0]).unsqueeze(-1)], dim=-1
    )


class BarrierNet(nn.Module):
    """h per member: 1x1 conv stack 64-128-64-1 (ReLU), masked to 0 beyond the radius."""

    def __init__(self, n_state: int, hidden: tuple[int, ...]):
        super().__init__()
        self.net = mlp([n_state + 2, *hidden, 1])

    def forward(self, feats: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
        return sparse_apply(self.net, feats, mask, 1).squeeze(-1)  # h = 0 at masked slots, as x * mask


class ControllerNet(nn.Module):
    """u = k(x) + u_limit * FC(maxpool(conv(members)), own error)."""

    def __init__(self, n_state: int, m: int, point_hidden: tuple[int, ...], hidden: tuple[int, ...]):
        super().__init__()
        self.points = PointNet(n_state + 2, point_hidden)
        self.head = mlp([self.points.out_dim + n_state, *hidden, m])

    def forward(self, feats: torch.Tensor, mask: torch.Tensor, own_err: torch.Tensor) -> torch.Tensor:
        # PointNet's masked max-pool, its member layers run on the present members only
        h = sparse_apply(self.points.net, feats, mask, self.points.out_dim, fill=float("-inf"))
        pooled = h.max(dim=-2).values
        pooled = torch.where(mask.any(dim=-1, keepdim=True), pooled, torch.zeros_like(pooled))
        return self.head(torch.cat([pooled, own_err], dim=-1))


def own_error(layout: ObsLayout, obs: torch.Tensor, scale: torch.Tensor) -> torch.Tensor:
    """x - x_ref with x_ref the next waypoint at rest (MA-CBF's ``s - s_ref``), scaled."""
    own = layout.own_state(obs).clone()
    own[..., list(layout.pos_idx)] = -layout.waypoint_rel(obs)
    return own / scale


class MacbfModel(nn.Module):
    """Barrier + controller + the fixed geometry: everything the loss and the policy evaluate."""

    def __init__(self, layout: ObsLayout, model, cfg, agent_radius: float):
        super().__init__()
        self.cfg, self.layout, self.model = cfg, layout, model
        self.geo = _Geometry(layout, model, cfg, agent_radius)
        n, m = layout.n_state, model.input_dim
        self.cbf = BarrierNet(n, cfg.cbf_hidden)
        self.actor = ControllerNet(n, m, cfg.action_point_hidden, cfg.action_hidden)
        self.register_buffer("A", torch.tensor(model.A, dtype=torch.float32))
        self.register_buffer("B", torch.tensor(model.B, dtype=torch.float32))
        self.register_buffer("u_limit", torch.tensor(model.u_limit, dtype=torch.float32))

    def members(self, obs: torch.Tensor) -> Members:
        return members_from_obs(self.layout, obs, self.cfg.obs_radius)

    def barrier(self, m: Members) -> torch.Tensor:
        return self.cbf(member_features(self.geo, m), m.mask)

    def action(self, obs: torch.Tensor, m: Members, u_ref: torch.Tensor) -> torch.Tensor:
        out = self.actor(member_features(self.geo, m), m.mask, own_error(self.layout, obs, self.geo.scale))
        return u_ref + out * self.u_limit

    def labels(self, m: Members):
        return member_labels(m, agent=self.geo.agent_thr, wall=self.geo.wall_thr)

    # the acting path on flat members (the present ones only: no padded slot is computed)
    def barrier_flat(self, rel: torch.Tensor, dist: torch.Tensor, is_wall: torch.Tensor) -> torch.Tensor:
        return mlp_apply(self.cbf.net, flat_features(self.geo, rel, dist, is_wall)).squeeze(-1)

    def action_flat(self, obs: torch.Tensor, fm: FlatMembers, u_ref: torch.Tensor) -> torch.Tensor:
        """``action`` from flat members: the masked max-pool as a per-owner ``amax``."""
        feats = mlp_apply(self.actor.points.net, flat_features(self.geo, fm.rel, fm.dist, fm.is_wall))
        d = self.actor.points.out_dim
        # the member features end in a ReLU (>= 0): a max from 0 is the masked max, and 0 with no member
        pooled = feats.new_zeros((fm.n_rows, d)).scatter_reduce_(
            0, fm.owner.unsqueeze(-1).expand(-1, d), feats, "amax", include_self=True
        )
        out = mlp_apply(self.actor.head, torch.cat([pooled, own_error(self.layout, obs, self.geo.scale)], dim=-1))
        return u_ref + out * self.u_limit

    def derivative(self, obs, m: Members, h, u, u_nb=None) -> tuple[torch.Tensor, Members]:
        nxt = step_members(self.layout, self.A, self.B, obs, m, u, u_nb)
        h_next = self.barrier(nxt)
        return h_next - h + self.model.dt * self.cfg.alpha * h, nxt


def _masked_mean(x: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """Mean over each snapshot's masked entries (as the per-step loss of the public code), then
    over snapshots: (B, ...) -> scalar."""
    dims = tuple(range(1, x.dim()))
    return ((x * mask).sum(dims) / (1e-5 + mask.sum(dims))).mean()


def macbf_loss(net: MacbfModel, obs: torch.Tensor, idx: torch.Tensor, u_ref: torch.Tensor):
    """The MA-CBF loss on whole-swarm snapshots obs (B, N, D), neighbour indices idx (B, N, K),
    reference u_ref (B, N, m): the mean of the per-snapshot losses, so one call on B snapshots
    gives the gradient the public code accumulates over B steps.  Returns (loss, stats)."""
    cfg = net.cfg
    m = net.members(obs)
    h = net.barrier(m)
    u = net.action(obs, m, u_ref)
    u_nb = gather_neighbour_actions(u, idx)
    deriv, _ = net.derivative(obs, m, h, u, u_nb)
    danger, safe = net.labels(m)
    medium = m.mask & ~danger & ~safe
    dang_f, safe_f, med_f = danger.float(), safe.float(), medium.float()
    l_dang = _masked_mean(torch.relu(h + cfg.eps_danger), dang_f)
    l_safe = _masked_mean(torch.relu(-h + cfg.eps_safe), safe_f)
    e0, e1, e2 = cfg.eps_deriv
    l_ddang = _masked_mean(torch.relu(-deriv + e0), dang_f)
    l_dsafe = _masked_mean(torch.relu(-deriv + e1), safe_f)
    l_dmed = _masked_mean(torch.relu(-deriv + e2), med_f)
    du = (u - u_ref) if cfg.action_units == "physical" else (u - u_ref) / net.u_limit
    all_safe = (~m.mask | safe).all(dim=-1).float()  # every present member is safe
    l_act = (((torch.minimum(du.abs(), du * du).sum(-1) * all_safe).sum(-1)) / (1e-4 + all_safe.sum(-1))).mean()
    parts = [l_dang, l_safe, l_ddang, l_dsafe, l_dmed, l_act]
    loss = cfg.loss_scale * (
        sum(w * p for w, p in zip(cfg.weights, parts))
        + cfg.weight_decay * sum((p * p).sum() / 2 for p in net.parameters())
    )
    with torch.no_grad():

        def acc(cond, mask):
            n = mask.sum()
            return float((cond.float() * mask).sum() / n) if n > 0 else float("nan")

        stats = {
            "loss": float(loss),
            "l_dang": float(l_dang),
            "l_safe": float(l_safe),
            "l_deriv_dang": float(l_ddang),
            "l_deriv_safe": float(l_dsafe),
            "l_deriv_medium": float(l_dmed),
            "l_action": float(l_act),
            "acc_dang": acc(h <= 0, dang_f),
            "acc_safe": acc(h >= 0, safe_f),
            "acc_deriv": acc(deriv >= 0, m.mask.float()),
        }
    return loss, stats
