"""The dynamics pieces a learned certificate needs, in torch: the nominal k(x) and f on the observation.

Shared by MA-ICBF and any CBF-style learner (MA-CBF, GCBF) of this project:

    nominal = TorchNominal(model)             # the saturated LQR of ``model.nominal`` (equal to it)
    k = nominal.from_obs(obs, layout)         # k(x) on the flat observation, as NominalPolicy does
    xdot = obs_derivative(obs, u, u_nb, layout, A_c, B_c)   # d/dt of every observation slot

Everything is batched over leading dims and differentiable (autograd gives grad_x k f, etc.).
"""

from __future__ import annotations

import numpy as np
import torch
from torch import nn

from maicbf_env.obs import ObsLayout

__all__ = ["TorchNominal", "obs_derivative"]


class TorchNominal(nn.Module):
    """``model.nominal(err, x)`` in torch: the saturated LQR (quadrotor or double integrator).

    The gains and saturation radii are copied from the numpy model (buffers, so they travel in the
    checkpoint); ``forward`` equals ``model.nominal`` to float rounding (tests check it)."""

    def __init__(self, model):
        super().__init__()
        self.kind = model.name
        if self.kind == "quadrotor":
            self.register_buffer("K3", torch.as_tensor(model._K3, dtype=torch.float32))
            self.register_buffer("K2", torch.as_tensor(model._K2, dtype=torch.float32))
            self.register_buffer("e_max", torch.tensor([model.e_max_xy, model.e_max_z], dtype=torch.float32))
        elif self.kind == "double_integrator":
            self.register_buffer("K2", torch.as_tensor(model._K2, dtype=torch.float32))
            self.register_buffer("e_max", torch.tensor([model.e_max], dtype=torch.float32))
        else:
            raise ValueError(f"TorchNominal knows the quadrotor and double_integrator models, not {self.kind!r}")

    @staticmethod
    def _saturate(e: torch.Tensor, e_max: torch.Tensor) -> torch.Tensor:
        # norm-wise saturation as numpy's min(1, e_max / max(|e|, 1e-12)); the 1e-24 keeps the
        # gradient finite at e = 0 and changes nothing where the factor is 1
        n = torch.sqrt((e * e).sum(-1, keepdim=True) + 1e-24)
        return e * torch.clamp(e_max / torch.clamp(n, min=1e-12), max=1.0)

    def forward(self, err: torch.Tensor, x: torch.Tensor) -> torch.Tensor:
        if self.kind == "quadrotor":
            K3, K2 = self.K3, self.K2
            e_xy = self._saturate(err[..., :2], self.e_max[0])
            e_z = torch.maximum(torch.minimum(err[..., 2], self.e_max[1]), -self.e_max[1])
            u0 = -(K3[0] * e_xy[..., 0] + K3[1] * x[..., 3] + K3[2] * x[..., 6])
            u1 = -(K3[0] * e_xy[..., 1] + K3[1] * x[..., 4] + K3[2] * x[..., 7])
            u2 = -(K2[0] * e_z + K2[1] * x[..., 5])
            return torch.stack([u0, u1, u2], dim=-1)
        e = self._saturate(err, self.e_max[0])
        return -(self.K2[0] * e + self.K2[1] * x[..., 2:4])

    def from_obs(self, obs: torch.Tensor, layout: ObsLayout) -> torch.Tensor:
        """k(x) towards the next waypoint, read from the observation (as ``NominalPolicy``)."""
        return self(-layout.waypoint_rel(obs), layout.own_state(obs))


def obs_derivative(
    obs: torch.Tensor,
    u: torch.Tensor,
    u_nb: torch.Tensor | None,
    layout: ObsLayout,
    A_c: torch.Tensor,
    B_c: torch.Tensor,
) -> torch.Tensor:
    """d/dt of the flat observation under x_dot = A_c x + B_c u (every slot, same shape as obs).

    own        A_c x + B_c u (the goal is fixed, so p - goal moves with p)
    waypoint   -p_dot (the waypoint is fixed between switches)
    neighbours A_c (x_j - x_i) + B_c (u_j - u_i) where present; ``u_nb`` (..., K, m) are the
               neighbours' inputs (None: zero)
    walls      -(p_dot_xy . n) n with n the unit vector to the nearest wall point: exact on a face
               (the nearest point slides along it) and the right distance rate at a corner
    masks      0
    """
    own = layout.own_state(obs)
    own_dot = own @ A_c.T + u @ B_c.T
    pos = list(layout.pos_idx)
    p_dot = own_dot[..., pos]
    parts = [own_dot, -p_dot]
    n = layout.n_state
    if layout.n_neighbors:
        nb = layout.neighbour_block(obs)
        mask = nb[..., n:]
        du = -u.unsqueeze(-2) if u_nb is None else u_nb - u.unsqueeze(-2)
        rel_dot = (nb[..., :n] @ A_c.T + du @ B_c.T) * mask
        parts.append(torch.cat([rel_dot, torch.zeros_like(mask)], dim=-1).flatten(-2))
    if layout.n_wall_obs:
        wb = layout.wall_block(obs)
        w, wmask = wb[..., :2], wb[..., 2:]
        dist = torch.sqrt((w * w).sum(-1, keepdim=True) + 1e-12)
        nrm = w / dist
        vn = (p_dot[..., :2].unsqueeze(-2) * nrm).sum(-1, keepdim=True)
        parts.append(torch.cat([-vn * nrm * wmask, torch.zeros_like(wmask)], dim=-1).flatten(-2))
    return torch.cat(parts, dim=-1)


def model_matrices(model) -> tuple[torch.Tensor, torch.Tensor]:
    """(A_c, B_c) of a numpy model as float32 tensors."""
    return (
        torch.as_tensor(np.asarray(model.A_c), dtype=torch.float32),
        torch.as_tensor(np.asarray(model.B_c), dtype=torch.float32),
    )
