"""The learned-certificate baselines' test-time refinement: gradient steps on each agent's own input
until its barrier condition holds, batched over the agents, bounded (at most ``steps`` steps), with an
early exit once every agent has met its condition.

    u, info = refine_sgd(u0, objective, steps=40, lr=1.0)                  # MA-CBF
    r, info = refine_adam(r0, objective, steps=30, lr=0.1, noise=30.0)     # GCBF
    u, info = refine_actions(u0, violation, steps=40, lr=1.0)              # autograd, any violation(u)

An *objective* maps the inputs u (R, m) to ``(violation (R,), d violation / du (R, m))``, each row
depending on its own input only (the decentralized refinement).  One that also has
``subset(rows) -> objective`` on those rows (``rows``: a LongTensor into its R rows) lets the loop drop
the agents that are done: an agent's returned action is the best point it has seen, and once its
violation reaches 0 (the least a hinge can be) that point is final, so its later iterates change
nothing any other agent sees.  The loop then runs on the remaining agents only (re-packed whenever
their number falls to ``shrink`` of the rows iterated), so its cost follows the agents still
refining instead of all that started.  Dropping them is exact: every remaining agent's iterates are
the ones it would have had in the full batch (the random draws of GCBF's gradient noise are drawn for
all R rows, as before, and the remaining rows taken from them).
"""

from __future__ import annotations

import math
from typing import Callable

import numpy as np
import torch

__all__ = [
    "refine_actions",
    "refine_sgd",
    "refine_adam",
    "linear_layers",
    "mlp_forward",
    "mlp_backward",
    "mlp_apply",
    "Workspace",
]


def _check(steps: int, lr: float) -> None:
    if steps < 0 or not np.isfinite(lr) or lr <= 0:
        raise ValueError(f"refinement needs steps >= 0 and lr > 0, got steps={steps}, lr={lr}")


def refine_actions(
    u0: torch.Tensor,
    violation: Callable[[torch.Tensor], torch.Tensor],
    steps: int,
    lr: float,
    optimizer: str = "sgd",
    noise: float = 0.0,
    active: torch.Tensor | None = None,
    generator: torch.Generator | None = None,
) -> tuple[torch.Tensor, dict]:
    """Test-time refinement of the actions by gradient steps on the barrier condition, by autograd.

    ``violation(u) -> (N,)`` non-negative, per agent and depending only on that agent's own row of
    u (the decentralized form).  Each agent keeps the best action it has seen, so its violation
    never ends above where it started; agents with zero violation (or outside ``active``) are left
    alone.  ``optimizer`` "sgd" (MA-CBF: plain gradient steps on a residual) or "adam" (GCBF);
    ``noise`` scales GCBF's random perturbation of the gradient step.  The policies' acting paths use
    ``refine_sgd`` / ``refine_adam`` (the same iterates from an explicit gradient)."""
    _check(steps, lr)
    if optimizer not in ("sgd", "adam"):
        raise ValueError(f"optimizer must be 'sgd' or 'adam', got {optimizer!r}")
    u0 = u0.detach()
    with torch.no_grad():
        v0 = violation(u0)
    best_u, best_v = u0.clone(), v0.clone()
    todo = v0 > 0 if active is None else (v0 > 0) & active
    info = {"refined_agents": int(todo.sum()), "iterations": 0}
    if steps == 0 or not bool(todo.any()):
        return best_u, {**info, "violation_before": v0, "violation_after": best_v}
    res = torch.zeros_like(u0, requires_grad=True)
    opt = torch.optim.Adam([res], lr=lr) if optimizer == "adam" else torch.optim.SGD([res], lr=lr)
    rowmask = todo.unsqueeze(-1).to(u0.dtype)
    with torch.enable_grad():  # callers often act under no_grad; the refinement needs its gradients
        best_u, best_v = _descend(
            u0, violation, steps, lr, opt, res, rowmask, todo, best_u, best_v, noise, generator, info
        )
    with torch.no_grad():  # the last step's point too
        u = u0 + res.detach() * rowmask
        v = violation(u)
        better = v < best_v
        best_u = torch.where(better.unsqueeze(-1), u, best_u)
        best_v = torch.where(better, v, best_v)
    return best_u, {**info, "violation_before": v0, "violation_after": best_v}


def _descend(u0, violation, steps, lr, opt, res, rowmask, todo, best_u, best_v, noise, generator, info):
    for it in range(steps):
        opt.zero_grad(set_to_none=True)
        u = u0 + res * rowmask
        v = violation(u)
        with torch.no_grad():
            better = v < best_v
            best_u = torch.where(better.unsqueeze(-1), u.detach(), best_u)
            best_v = torch.where(better, v.detach(), best_v)
            still = todo & (v.detach() > 0)
        info["iterations"] = it + 1
        if not bool(still.any()):
            break
        v.sum().backward()  # rows are independent: the sum's gradient is each agent's own
        keep = still.unsqueeze(-1).to(u0.dtype)
        res.grad = res.grad * keep
        opt.step()
        if noise > 0:  # GCBF's random perturbation along the gradient, after the optimizer step
            with torch.no_grad():
                res -= noise * lr * torch.randn(res.shape, generator=generator, dtype=res.dtype) * res.grad * keep
    return best_u, best_v


def linear_layers(seq: torch.nn.Module) -> list[tuple[torch.Tensor, torch.Tensor]]:
    """(weight, bias) of each Linear of an ``mlp`` (Linear / ReLU ... Linear); parametrized weights
    (spectral norm) as they are now (inside ``frozen``: computed once)."""
    return [(m.weight, m.bias) for m in seq if isinstance(m, torch.nn.Linear)]


class Workspace:
    """Buffers an acting path keeps from one step to the next for its largest per-step tensors (the
    all-agent passes over thousands of member rows): ``get(key, rows, cols)`` is a (rows, cols) view
    of a buffer grown as needed.  Fresh buffers of that size each step come back from the allocator
    as new pages, and their page faults cost more than the layers' arithmetic.  Only for tensors
    consumed before the same key is asked for again (inside one ``act``, under inference mode)."""

    def __init__(self):
        self._bufs: dict = {}

    def get(self, key, rows: int, cols: int, dtype=torch.float32) -> torch.Tensor:
        b = self._bufs.get(key)
        if b is None or b.shape[0] < rows or b.shape[1] != cols or b.dtype != dtype:
            b = torch.empty(rows + rows // 4 + 16, cols, dtype=dtype)  # headroom: the row count varies
            self._bufs[key] = b
        return b[:rows]


def mlp_apply(seq: torch.nn.Module, x: torch.Tensor, ws: Workspace | None = None, key: str = "") -> torch.Tensor:
    """``seq(x)`` for an ``mlp`` (Linear / ReLU / Tanh modules) at inference, its activations in
    place: no second buffer per layer; with a ``Workspace`` the layers' outputs go to its buffers
    (``key`` names them; the result is a view of one, valid until the next call with that key)."""
    for i, mod in enumerate(seq):
        if isinstance(mod, torch.nn.Linear):
            if ws is None:
                x = torch.addmm(mod.bias, x, mod.weight.T)
            else:
                x = torch.addmm(mod.bias, x, mod.weight.T, out=ws.get((key, i), x.shape[0], mod.out_features))
        elif isinstance(mod, torch.nn.ReLU):
            x = x.relu_()
        elif isinstance(mod, torch.nn.Tanh):
            x = x.tanh_()
        elif isinstance(mod, torch.nn.Sequential):
            x = mlp_apply(mod, x, ws, f"{key}.{i}")
        else:
            x = mod(x)
    return x


def mlp_forward(layers, x: torch.Tensor) -> tuple[torch.Tensor, list[torch.Tensor]]:
    """An ``mlp`` forward (Linear / ReLU ... Linear) that keeps its hidden activations for
    ``mlp_backward`` (the ReLU's gradient passes where an activation is > 0)."""
    acts = []
    for i, (W, b) in enumerate(layers):
        x = torch.addmm(b, x, W.T)
        if i < len(layers) - 1:
            x = x.relu_()
            acts.append(x)
    return x, acts


def mlp_backward(layers, acts: list[torch.Tensor], g: torch.Tensor) -> torch.Tensor:
    """Gradient at the input of an ``mlp`` from the gradient ``g`` at its output (batched rows)."""
    g = g @ layers[-1][0]
    for (W, _), a in zip(reversed(layers[:-1]), reversed(acts)):
        g = torch.ops.aten.threshold_backward(g, a, 0.0) @ W
    return g


def _adam_step(res, grad, m1, m2, step_t, t: int, lr: float, b1: float, b2: float, eps: float):
    """One Adam step on (res, m1, m2) in place (torch's fused CPU kernel when this torch has it, the
    same update written out otherwise); ``step_t`` counts the steps (t after this one)."""
    if _FUSED_ADAM[0]:
        try:
            step_t += 1
            torch._fused_adam_(
                [res],
                [grad],
                [m1],
                [m2],
                [],
                [step_t],
                lr=lr,
                beta1=b1,
                beta2=b2,
                weight_decay=0.0,
                eps=eps,
                amsgrad=False,
                maximize=False,
            )
            return res, m1, m2
        except (AttributeError, RuntimeError, NotImplementedError):
            _FUSED_ADAM[0] = False
    m1 = m1 * b1 + grad * (1 - b1)
    m2 = m2 * b2 + grad * grad * (1 - b2)
    denom = (m2.sqrt() / math.sqrt(1 - b2**t)) + eps
    return res - (lr / (1 - b1**t)) * m1 / denom, m1, m2


_FUSED_ADAM = [hasattr(torch, "_fused_adam_")]


class _Batch:
    """The rows still iterated: their global indices, the objective on them, and their per-row state
    (tensors with a leading row axis), re-packed together when agents finish."""

    def __init__(self, objective, rows: torch.Tensor, n_all: int, state: dict[str, torch.Tensor]):
        self.packable = hasattr(objective, "subset")
        if self.packable and len(rows) < n_all:
            objective = objective.subset(rows)
        else:
            rows = torch.arange(n_all) if not self.packable else rows
        self.objective, self.rows = objective, rows
        self.state = {k: v.index_select(0, rows) for k, v in state.items()}

    def pack(self, keep_mask: torch.Tensor) -> None:
        keep = torch.nonzero(keep_mask).squeeze(-1)
        self.rows = self.rows.index_select(0, keep)
        self.objective = self.objective.subset(keep)
        self.state = {k: v.index_select(0, keep) for k, v in self.state.items()}


def refine_sgd(u0: torch.Tensor, objective, steps: int, lr: float, shrink: float = 0.75) -> tuple[torch.Tensor, dict]:
    """``refine_actions(..., optimizer="sgd")`` for an objective that returns its own gradient
    (the module docstring's contract): plain steps ``u <- u - lr dv/du`` for the agents whose
    violation is > 0, at most ``steps`` of them, each agent keeping the best point it has seen.
    With ``objective.subset`` the finished agents leave the batch (exact: a finished agent's step
    is zero, its point never moves again).  Returns (u, info)."""
    _check(steps, lr)
    with torch.inference_mode():
        u0 = u0.detach()
        v0, g0 = objective(u0)
        best_u, best_v = u0.clone(), v0.clone()
        todo = v0 > 0
        info = {"refined_agents": int(todo.sum()), "iterations": 0}
        if steps > 0 and info["refined_agents"]:
            b = _Batch(objective, torch.nonzero(todo).squeeze(-1), len(u0), {"u": u0, "v": v0, "g": g0})
            u, v, g = b.state["u"], b.state["v"], b.state["g"]
            bu, bv = u, v
            for it in range(steps):
                live = v > 0  # (a finished agent's violation stays 0: its step is zero)
                n_live = int(live.sum())
                info["iterations"] = it + 1
                if n_live == 0:
                    break
                if b.packable and n_live <= shrink * len(b.rows):
                    best_u[b.rows], best_v[b.rows] = bu, bv
                    b.state = {"u": u, "g": g, "bu": bu, "bv": bv}
                    b.pack(live)
                    u, g, bu, bv = (b.state[k] for k in ("u", "g", "bu", "bv"))
                    u = u - lr * g
                elif n_live == len(b.rows):
                    u = u - lr * g
                else:
                    u = u - lr * g * live.unsqueeze(-1).to(u.dtype)
                v, g = b.objective(u)
                better = v < bv
                bu = torch.where(better.unsqueeze(-1), u, bu)
                bv = torch.where(better, v, bv)
            best_u[b.rows], best_v[b.rows] = bu, bv
    return best_u, {**info, "violation_before": v0, "violation_after": best_v}


def refine_adam(
    u0: torch.Tensor,
    objective,
    steps: int,
    lr: float,
    noise: float = 0.0,
    generator: torch.Generator | None = None,
    betas: tuple[float, float] = (0.9, 0.999),
    eps: float = 1e-8,
    shrink: float = 0.75,
) -> tuple[torch.Tensor, dict]:
    """``refine_actions(..., optimizer="adam", noise=...)`` for an objective that returns its own
    gradient: torch's Adam update written out (one step counter for all agents; an agent's gradient
    is zeroed once it has met its condition), then GCBF's gradient noise ``- noise lr z dv/du`` with
    z drawn for all R rows from ``generator`` each step, as torch's Adam on the whole batch would.
    An agent that has met its condition keeps that point (the best it has seen; nothing lower
    exists), so with ``objective.subset`` it leaves the batch.  Returns (u, info)."""
    _check(steps, lr)
    b1, b2 = betas
    with torch.inference_mode():
        u0 = u0.detach()
        v0, g0 = objective(u0)
        best_u, best_v = u0.clone(), v0.clone()
        todo = v0 > 0
        info = {"refined_agents": int(todo.sum()), "iterations": 0}
        if steps > 0 and info["refined_agents"]:
            zero = torch.zeros_like(u0)
            b = _Batch(
                objective,
                torch.nonzero(todo).squeeze(-1),
                len(u0),
                {"u0": u0, "v": v0, "g": g0, "res": zero, "m1": zero, "m2": zero},
            )
            st = b.state
            live = todo.index_select(0, b.rows)  # not yet at violation 0
            u_start, v, g, res, m1, m2 = (st[k] for k in ("u0", "v", "g", "res", "m1", "m2"))
            bu, bv = u_start, v
            step_t = torch.zeros((), dtype=u0.dtype)
            for it in range(steps):
                live = live & (v > 0)
                n_live = int(live.sum())
                info["iterations"] = it + 1
                if n_live == 0:
                    break
                if b.packable and n_live <= shrink * len(b.rows):
                    best_u[b.rows], best_v[b.rows] = bu, bv
                    b.state = {"u0": u_start, "g": g, "res": res, "m1": m1, "m2": m2, "bu": bu, "bv": bv}
                    b.pack(live)
                    u_start, g, res, m1, m2, bu, bv = (b.state[k] for k in ("u0", "g", "res", "m1", "m2", "bu", "bv"))
                    live = torch.ones(len(b.rows), dtype=torch.bool)
                    grad = g
                elif n_live == len(b.rows):
                    grad = g
                else:
                    grad = g * live.unsqueeze(-1).to(u0.dtype)
                res, m1, m2 = _adam_step(res, grad, m1, m2, step_t, it + 1, lr, b1, b2, eps)
                if noise > 0:
                    z = torch.randn(u0.shape, generator=generator, dtype=u0.dtype)
                    res = res.addcmul_(z.index_select(0, b.rows), grad, value=-noise * lr)
                u = u_start + res
                v, g = b.objective(u)
                better = v < bv
                bu = torch.where(better.unsqueeze(-1), u, bu)
                bv = torch.where(better, v, bv)
            best_u[b.rows], best_v[b.rows] = bu, bv
    return best_u, {**info, "violation_before": v0, "violation_after": best_v}
