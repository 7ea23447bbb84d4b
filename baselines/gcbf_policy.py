"""GCBF's acting path: the trained controller with its test-time refinement, on all agents at once
(flat edges, no per-agent Python, no N x N object), and the refinement objective with its gradient
written out (``GcbfObjective``).  The method: ``baselines.gcbf``."""

from __future__ import annotations

import copy

import numpy as np
import torch
from torch import nn
from torch.nn.utils import parametrize

from maicbf_env.learning.cbf_common import FlatMembers, FlatStep, flatten_members, reference_action
from maicbf_env.learning.cbf_refine import Workspace, linear_layers, refine_adam
from maicbf_env.policies import PolicyBase

from .gcbf_model import GcbfModel

__all__ = ["GcbfPolicy", "GcbfObjective"]


class GcbfObjective:
    """residual r (R, m) -> (violation relu(-h_dot - alpha h) (R,), d violation / dr (R, m)) for R
    agents on their flat in-edges, the gradient by an explicit backward pass (the clamp, the affine
    one-step prediction, the CBF layer's messages, attention softmax and sums over each agent's
    edges, its update MLP, the head and tanh); no autograd graph.  What does not depend on r is
    computed once: the message MLP's first layer at u = 0 (its input ``[x_i = 0, kind, rel / scale]``
    is affine in u: a constant (P, width) term minus a per-owner term ``u_i @ W``), and the spectral-
    normalised weights.  ``value`` is the violation alone (GCBF's check of the nominal input on all
    agents); ``subset(rows)`` the objective of some agents (the refinement drops the finished ones)."""

    def __init__(
        self,
        net: GcbfModel,
        obs_t: torch.Tensor,
        fm: FlatMembers,
        h: torch.Tensor,
        u_ref: torch.Tensor,
        ws: Workspace | None = None,
    ):
        layout = net.layout
        layer = net.cbf_layer
        n = layout.n_state
        step = FlatStep(layout, net.A, net.B, layout.own_state(obs_t), fm)
        phi = linear_layers(layer.phi)
        W1, b1 = phi[0]  # input [x_i (node, 0 for every agent), x_j (node: kind), rel / scale]
        W1x = W1[:, 2:]
        c1 = None if ws is None else ws.get("objective.c1", len(fm.owner), W1.shape[0])
        self.c1 = torch.addmm(b1, step.base / net.scale, W1x.T, out=c1).addr_(fm.is_wall.to(W1.dtype), W1[:, 1])
        self.ws = ws
        keeps = [torch.ones(n, dtype=W1.dtype), torch.ones(n, dtype=W1.dtype)]
        if layout.pos_dim == 3:  # walls are full height: no vertical offset
            keeps[1][layout.pos_idx[2]] = 0.0
        w_u = torch.cat([(net.B.T * (k / net.scale)) @ W1x.T for k in keeps], dim=1)  # (m, 2 width)
        self.w_u = w_u
        self.neg_w_u_t_lim = -w_u.T * net.u_limit  # the gradient in u, times du/dr = u_limit inside the clamp
        gamma = linear_layers(layer.gamma)
        phi_dim = phi[-1][0].shape[0]
        # (W, W.T, b) per layer, transposed once; gamma's node input x_i is 0: its columns drop out
        self.phi = _prepared(phi[1:])
        self.gate = _prepared(linear_layers(layer.gate))
        self.gamma = _prepared([(gamma[0][0][:, :phi_dim], gamma[0][1]), *gamma[1:]])
        self.head = _prepared(linear_layers(net.cbf_head[0]))
        self.neg_inv_dt = torch.tensor(-1.0 / net.model.dt, dtype=W1.dtype)
        self.dt = net.model.dt
        self.h, self.ah = h, net.cfg.alpha * h
        self.u_ref, self.lim, self.neg_lim = u_ref, net.u_limit, -net.u_limit
        self.owner, self.n_rows = fm.owner, fm.n_rows
        self.kind = fm.is_wall.long()
        self.slot = self.owner * 2 + self.kind

    def subset(self, rows: torch.Tensor) -> "GcbfObjective":
        """The objective of agents ``rows`` (ascending indices into its R rows), renumbered 0..len-1."""
        keep = torch.zeros(self.n_rows, dtype=torch.bool)
        keep[rows] = True
        sel = torch.nonzero(keep.index_select(0, self.owner)).squeeze(-1)
        out = object.__new__(GcbfObjective)
        out.__dict__.update(self.__dict__)
        out.ws = None  # small: no shared buffers
        out.c1, out.kind = self.c1.index_select(0, sel), self.kind.index_select(0, sel)
        out.h, out.ah, out.u_ref = (getattr(self, k).index_select(0, rows) for k in ("h", "ah", "u_ref"))
        remap = torch.cumsum(keep.long(), 0) - 1
        out.owner = remap.index_select(0, self.owner.index_select(0, sel))
        out.n_rows = int(len(rows))
        out.slot = out.owner * 2 + out.kind
        return out

    def _forward(self, r: torch.Tensor, keep: bool):
        R, owner = self.n_rows, self.owner
        raw = torch.addcmul(self.u_ref, r, self.lim)
        u = torch.clamp(raw, self.neg_lim, self.lim)
        width = self.c1.shape[1]
        ws = None if keep else self.ws
        P = len(self.slot)
        buf = (lambda k, c: None) if ws is None else (lambda k, c: ws.get("objective." + k, P, c))
        x = torch.index_select(torch.mm(u, self.w_u).view(2 * R, width), 0, self.slot, out=buf("x1", width))
        x = x.neg_().add_(self.c1).relu_()  # c1 - (u W)[slot]
        acts_phi = [x]
        for i, (_, Wt, b) in enumerate(self.phi[:-1]):
            x = torch.addmm(b, x, Wt, out=buf(f"phi{i}", Wt.shape[1])).relu_()
            acts_phi.append(x)
        msg = torch.addmm(self.phi[-1][2], x, self.phi[-1][1], out=buf("msg", self.phi[-1][1].shape[1]))
        q, acts_gate = _forward(self.gate, msg, keep)
        score = q.view(-1)
        gmax = score.new_full((R,), float("-inf")).scatter_reduce_(0, owner, score, "amax", include_self=True)
        e = (score - gmax.index_select(0, owner)).exp_()
        a = (e / score.new_zeros(R).index_add_(0, owner, e).index_select(0, owner)).unsqueeze(-1)
        aggr = msg.new_zeros(R, msg.shape[1]).index_add_(0, owner, torch.mul(a, msg, out=buf("am", msg.shape[1])))
        feat, acts_gamma = _forward(self.gamma, aggr, keep)
        pre, acts_head = _forward(self.head, feat, keep)
        h_next = pre.view(-1).tanh()
        arg = (h_next - self.h).div_(-self.dt).sub_(self.ah)  # -(h' - h) / dt - alpha h
        return raw, acts_phi, msg, acts_gate, a, acts_gamma, acts_head, h_next, arg

    def value(self, r: torch.Tensor) -> torch.Tensor:
        return torch.relu(self._forward(r, keep=False)[-1])

    def __call__(self, r: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        raw, acts_phi, msg, acts_gate, a, acts_gamma, acts_head, h_next, arg = self._forward(r, keep=True)
        R, owner = self.n_rows, self.owner
        # d relu(arg) / d pre = -(arg > 0) / dt (1 - tanh^2)
        g = torch.where(arg > 0, torch.addcmul(self.neg_inv_dt, h_next, h_next, value=-self.neg_inv_dt), 0.0)
        g = g.unsqueeze(-1)
        g_aggr = _backward(self.gamma, acts_gamma, _backward(self.head, acts_head, g))
        g_ae = g_aggr.index_select(0, owner)  # (P, phi)
        g_a = torch.linalg.vecdot(msg, g_ae).unsqueeze(-1)
        ag = a * g_a
        g_score = ag - a * g_a.new_zeros(R, 1).index_add_(0, owner, ag).index_select(0, owner)
        g = torch.addcmul(_backward(self.gate, acts_gate, g_score), a, g_ae)
        g = torch.mm(g, self.phi[-1][0])
        for (W, _, _), act in zip(reversed(self.phi[:-1]), reversed(acts_phi[1:])):
            g = torch.mm(torch.ops.aten.threshold_backward(g, act, 0.0), W)
        g = torch.ops.aten.threshold_backward(g, acts_phi[0], 0.0)  # at the first layer's output
        per_owner = g.new_zeros(2 * R, g.shape[1]).index_add_(0, self.slot, g)
        g_u = torch.mm(per_owner.view(R, -1), self.neg_w_u_t_lim)  # d v / du * u_limit
        # where torch.clamp passes the gradient: |raw| <= u_limit
        return torch.relu(arg), torch.where(raw.abs() <= self.lim, g_u, 0.0)


def _plain_copy(net: GcbfModel) -> GcbfModel:
    """The acting copy of ``net``: each spectral-normalised Linear replaced by a plain one holding
    the normalised weight, computed once, no gradients.  Re-normalising each weight on every call
    (``parametrize``) costs more Python per step than the small layers' arithmetic, and the net is
    fixed while it acts.  (Not ``remove_parametrizations`` on a deep copy: that deletes the weight
    property from the parametrized class the original shares.)"""
    plain = copy.deepcopy(net).eval()
    with torch.no_grad():
        for parent in list(plain.modules()):
            for name, child in list(parent.named_children()):
                if isinstance(child, nn.Linear) and parametrize.is_parametrized(child):
                    flat = nn.Linear(child.in_features, child.out_features, bias=child.bias is not None)
                    flat.weight.copy_(child.weight)
                    if child.bias is not None:
                        flat.bias.copy_(child.bias)
                    setattr(parent, name, flat)
    return plain.requires_grad_(False)


def _prepared(layers):
    return [(W, W.T, b) for W, b in layers]


def _forward(layers, x: torch.Tensor, keep: bool):
    """Linear / ReLU ... Linear forward on (W, W.T, b) layers; the hidden activations kept (``keep``)."""
    acts = []
    for _, Wt, b in layers[:-1]:
        x = torch.addmm(b, x, Wt).relu_()
        if keep:
            acts.append(x)
    return torch.addmm(layers[-1][2], x, layers[-1][1]), acts


def _backward(layers, acts, g: torch.Tensor) -> torch.Tensor:
    g = torch.mm(g, layers[-1][0])
    for (W, _, _), act in zip(reversed(layers[:-1]), reversed(acts)):
        g = torch.mm(torch.ops.aten.threshold_backward(g, act, 0.0), W)
    return g


class GcbfPolicy(PolicyBase):
    """The trained GCBF controller with its test-time refinement, on (N, obs_dim) observations.
    It acts with a plain-weight copy of ``net`` made here (``acting_net``): a later change to
    ``net``'s weights needs a new policy."""

    name = "gcbf"

    def __init__(self, net: GcbfModel, refine: bool = True, refine_iters: int | None = None, seed: int = 0):
        self.net = net.eval()
        self.acting_net = _plain_copy(self.net)
        self.layout, self.model = net.layout, net.model
        self.refine = bool(refine)
        self.refine_iters = net.cfg.refine_iters if refine_iters is None else int(refine_iters)
        self.gen = torch.Generator().manual_seed(seed)
        self.ws = Workspace()  # the all-agent passes' buffers, reused from step to step
        self.last_info: dict = {}

    def reset(self, n_agents: int, seed: int | None = None) -> None:
        if seed is not None:
            self.gen.manual_seed(int(seed))

    def flat_violation(self, obs_t: torch.Tensor, fm: FlatMembers, h: torch.Tensor, u_ref: torch.Tensor):
        """residual -> relu(-h_dot - alpha h) per agent on flat edges (``FlatStep``: the one-step
        prediction is affine in the agent's own input, built once): ``h_dot_violation`` up to rounding."""
        net = self.acting_net
        step = FlatStep(self.layout, net.A, net.B, self.layout.own_state(obs_t), fm)

        def fn(r: torch.Tensor) -> torch.Tensor:
            rel, _ = step(net.action(u_ref, r))
            h_dot = (net.barrier_flat(rel, fm) - h) / net.model.dt
            return torch.relu(-h_dot - net.cfg.alpha * h)

        return fn

    def flat_violation_grad(
        self, obs_t: torch.Tensor, fm: FlatMembers, h: torch.Tensor, u_ref: torch.Tensor
    ) -> GcbfObjective:
        """``flat_violation`` with its gradient by an explicit backward pass: residual (R, m) ->
        (violation (R,), gradient (R, m)), no autograd graph (``GcbfObjective``)."""
        return GcbfObjective(self.acting_net, obs_t, fm, h, u_ref)

    def act(self, obs: np.ndarray) -> np.ndarray:
        """Batched over all agents on flat edges (no per-agent Python, no N x N object): agents whose
        condition holds under k(x) keep it (GCBF.apply); the others start from the controller's
        residual and refine it together, at most ``refine_iters`` Adam steps, each on its own input,
        until every one has met its condition."""
        obs = np.asarray(obs, dtype=np.float32)
        obs_t = torch.from_numpy(obs)
        u_ref = torch.from_numpy(reference_action(self.model, self.layout, obs).astype(np.float32))
        net = self.acting_net
        self.last_info = {"refined_agents": 0, "iterations": 0}
        with torch.inference_mode():
            fm = flatten_members(net.graph(obs_t))
            if not self.refine or self.refine_iters <= 0:
                return self._limit(net.action(u_ref, net.residual_flat(fm, u_ref)))
            h = net.barrier_flat(fm.rel, fm, self.ws)
            objective = GcbfObjective(net, obs_t, fm, h, u_ref, self.ws)
            res = torch.zeros_like(u_ref)
            nominal_ok = objective.value(res) <= 0
            rows = torch.nonzero(~nominal_ok).squeeze(-1)
            if len(rows):  # the controller only where its output is used
                sub_fm, _ = fm.subset(~nominal_ok)
                start = net.residual_flat(sub_fm, u_ref.index_select(0, rows))
                sub, info = refine_adam(
                    start,
                    objective.subset(rows),
                    self.refine_iters,
                    net.cfg.refine_lr,
                    noise=net.cfg.refine_noise,
                    generator=self.gen,
                )
                res[rows] = sub
                self.last_info = {k: v for k, v in info.items() if not torch.is_tensor(v)}
        return self._limit(net.action(u_ref, res))

    def _limit(self, u: torch.Tensor) -> np.ndarray:
        # the clamp again in float64: float32 rounding of the limit would read as a violation
        lim = self.model.u_limit
        return np.clip(u.double().numpy(), -lim, lim)

    def save(self, path):  # the net as trained (its spectral-norm parametrization kept)
        from .gcbf import _save

        return _save(path, self.net, extra={})
