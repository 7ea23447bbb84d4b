"""MA-CBF's refinement objective on flat members, with its gradient written out.

For the agents that refine, the violation ``v_i(u_i) = sum_j relu(-(h(x_j' - x_i') - h_j + dt alpha h_j))``
over agent i's present members, the one-step prediction affine in u_i (``FlatStep``), and its
gradient d v_i / d u_i by an explicit backward pass through the barrier MLP.  Everything that does not
depend on u is computed once per step: the barrier's first layer on the prediction at u = 0 (its input
is affine in u, so the first layer is a constant (P, width) term minus a per-owner term ``u_i @ W``,
one small matrix product for all agents, plus the distance feature), the hinge's offset folded into
the last layer's bias.  ``subset(rows)`` re-packs the objective on some of its agents (the refinement
drops the finished ones), so the loop's cost follows the agents still refining.
"""

from __future__ import annotations

import torch

from maicbf_env.learning.cbf_common import FlatMembers, FlatStep
from maicbf_env.learning.cbf_refine import linear_layers

__all__ = ["MacbfObjective"]


class MacbfObjective:
    """u (R, m) -> (violation (R,), d violation / du (R, m)) for R refining agents (see the module)."""

    def __init__(self, net, obs_t: torch.Tensor, fm: FlatMembers, h_flat: torch.Tensor):
        layout, geo = net.layout, net.geo
        layers = linear_layers(net.cbf.net)
        if len(layers) < 2:
            raise ValueError("the MA-CBF barrier needs at least one hidden layer")
        n = layout.n_state
        pos = list(layout.pos_idx)
        step = FlatStep(layout, net.A, net.B, layout.own_state(obs_t), fm)
        W1, b1 = layers[0]
        s0 = geo.scale[0]
        W1x, w_kind, w_dist = W1[:, :n], W1[:, n], W1[:, n + 1] / s0  # input [rel / scale, kind, (d - r) / s0]
        kind = fm.is_wall.to(W1.dtype)
        r = torch.where(fm.is_wall, torch.tensor(geo.wall_thr[0]), torch.tensor(geo.agent_thr[0]))
        # first layer at u = 0 except the distance term: b1 + W1x (base / scale) + kind w_kind - r w_dist
        self.c1 = torch.addmm(b1, step.base / geo.scale, W1x.T) + kind.unsqueeze(-1) * w_kind - r.unsqueeze(-1) * w_dist
        self.base_pos = step.base[:, pos]
        # per member kind k (0 agent, 1 wall), rel = base - (B u)[owner] * keep_k: the u-dependent part
        # of the first layer and of the position, u @ [W1x (B * keep_k / scale) | (B * keep_k)[pos]]
        keeps = [torch.ones(n, dtype=W1.dtype), torch.ones(n, dtype=W1.dtype)]
        if layout.pos_dim == 3:  # walls are full height: no vertical offset
            keeps[1][pos[2]] = 0.0
        blocks = [torch.cat([(net.B.T * (k / geo.scale)) @ W1x.T, (net.B.T * k)[:, pos]], dim=1) for k in keeps]
        self.w_u = torch.cat(blocks, dim=1)  # (m, 2 (width + pos_dim))
        self.width = W1.shape[0]
        self.w_dist = w_dist.unsqueeze(0)  # (1, width)
        self.w_dist_col = w_dist.unsqueeze(-1)  # (width, 1)
        self.hidden = [(W, W.T, b) for W, b in layers[1:-1]]  # transposed once
        W_last, b_last = layers[-1]
        # deriv = h(x') - h + dt alpha h: the last layer's bias plus the offset, per member
        self.c_last = (b_last + (net.model.dt * net.cfg.alpha * h_flat - h_flat)).unsqueeze(-1)
        self.W_last_t = W_last.T
        self.neg_w_last = -W_last  # (1, last hidden)
        self.neg_w_u_t = -self.w_u.T.contiguous()
        self.kind = fm.is_wall.long()
        self.owner, self.n_rows = fm.owner, fm.n_rows
        self.slot = self.owner * 2 + self.kind

    def subset(self, rows: torch.Tensor) -> "MacbfObjective":
        """The objective of agents ``rows`` (ascending indices into its R rows), renumbered 0..len-1."""
        keep = torch.zeros(self.n_rows, dtype=torch.bool)
        keep[rows] = True
        sel = torch.nonzero(keep.index_select(0, self.owner)).squeeze(-1)
        out = object.__new__(MacbfObjective)
        out.__dict__.update(self.__dict__)
        for k in ("c1", "base_pos", "c_last", "kind"):
            setattr(out, k, getattr(self, k).index_select(0, sel))
        remap = torch.cumsum(keep.long(), 0) - 1
        out.owner = remap.index_select(0, self.owner.index_select(0, sel))
        out.n_rows = int(len(rows))
        out.slot = out.owner * 2 + out.kind
        return out

    def __call__(self, u: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        R, w = self.n_rows, self.width
        gu = torch.mm(u, self.w_u).view(2 * R, -1).index_select(0, self.slot)  # (P, width + pos_dim)
        rel_pos = self.base_pos - gu[:, w:]
        dist = torch.linalg.vector_norm(rel_pos, dim=-1, keepdim=True)
        x = torch.addcmul(self.c1 - gu[:, :w], dist, self.w_dist).relu_()
        acts = [x]
        for _, Wt, b in self.hidden:
            x = torch.addmm(b, x, Wt).relu_()
            acts.append(x)
        deriv = torch.addmm(self.c_last, x, self.W_last_t)  # (P, 1)
        # relu(-deriv) summed per owner: -(sum of min(deriv, 0))
        viol = u.new_zeros(R).index_add_(0, self.owner, deriv.clamp(max=0.0).view(-1), alpha=-1)
        # backward: d relu(-deriv) / d h(x') = -1 where deriv < 0
        g = torch.where(deriv < 0, self.neg_w_last, 0.0)
        for (W, _, _), a in zip(reversed(self.hidden), reversed(acts[1:])):
            g = torch.mm(torch.ops.aten.threshold_backward(g, a, 0.0), W)
        g = torch.ops.aten.threshold_backward(g, acts[0], 0.0)  # d v / d (first layer's output)
        # through x1 = c1 - gu_w + dist w_dist and dist = |base_pos - gu_pos|: d v / d gu = -[g, s rel_pos]
        s = torch.mm(g, self.w_dist_col) / dist.clamp(min=1e-12)
        per_owner = u.new_zeros(2 * R, gu.shape[1]).index_add_(0, self.slot, torch.cat([g, s * rel_pos], dim=1))
        return viol, torch.mm(per_owner.view(R, -1), self.neg_w_u_t)
