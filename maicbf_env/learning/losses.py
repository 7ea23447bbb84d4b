"""The MA-ICBF loss (paper eq. ``loss_h``), term by term, batched, by autograd.

Per agent sample (x, u) with x the flat local observation (``docs/learning.md`` defines it):

    derivative  (-p^T v + q + m_d)_+        p = grad_u h,  q = -(grad_x h f + grad_u h phi + alpha h),
                                            phi = grad_x k(x) f(x, u) (the nominal's rate),
                                            v = grad_x delta(x) f(x, u) (the learned part's rate):
                                            -p^T v + q = -(h_dot + alpha h) along the closed loop
    safe        (m_s - h)_+                 on safe states with admissible inputs
    unsafe      (h + m_u)_+                 on unsafe states (agent distance < 2r, wall distance < r,
                                            real and placed on purpose) and on inputs outside the
                                            limits (sampled on purpose: one component beyond its limit)
    goal        ||delta / u_max||^2         stay near the nominal k(x) (MA-CBF's action loss)
    input       sum_k (|u_k| / u_max,k - 1)_+   one-sided per-agent bound on the controller's command
    filter      ||(pi(x) - u_f) / u_max||^2 where the safety filter changed the proposal (u_f = the
                                            applied action, filter in the loop; ours, off by default)
    progress    (-w_hat . G delta / V)_+    where the filter let the proposal pass: the learned part must
                                            not slow the agent along its route (w_hat = unit vector to
                                            the next waypoint, G = velocity after a horizon per unit
                                            constant input); ours, off by default

Shared: any CBF-style learner (MA-CBF, GCBF) can reuse ``state_labels``, the samplers and hinges.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import torch

from maicbf_env.config_cli import finite, in_range, non_negative, one_of, option, positive
from maicbf_env.obs import ObsLayout

from .torch_dynamics import obs_derivative

__all__ = [
    "ICBFLossConfig",
    "state_labels",
    "place_unsafe_states",
    "unsafe_inputs",
    "box_inputs",
    "derivative_terms",
    "derivative_hinge",
    "safe_hinge",
    "unsafe_hinge",
    "goal_term",
    "input_bound_term",
    "filter_term",
    "progress_term",
    "lateral_filter_term",
    "velocity_gain",
    "icbf_loss",
]


FILTER_MODES = ("full", "lateral")
DERIV_REDUCTIONS = ("mean", "active")


@dataclass(frozen=True)
class ICBFLossConfig:
    """The loss's weights and margins (its command-line flags have no prefix: ``--w-goal``)."""

    cli_prefix = ""
    alpha: float = option(1.0, help="class-K gain of the derivative condition, alpha(h) = alpha h (1/s)")
    margin_deriv: float = option(0.0, help="margin of the derivative hinge")
    margin_safe: float = option(0.02, help="margin of the safe-state hinge")
    margin_unsafe: float = option(0.02, help="margin of the unsafe-state hinge")
    w_deriv: float = option(1.0, help="weight of the derivative hinge")
    w_safe: float = option(1.0, help="weight of the safe-state hinge")
    w_unsafe: float = option(1.0, help="weight of the unsafe-state (and unsafe-input) hinge")
    w_goal: float = option(0.05, help="weight of the goal term ||delta/u_max||^2")
    w_input: float = option(1.0, help="weight of the input-bound term")
    # filter term (ours, beyond eq. loss_h): pull the proposal towards the action the safety filter
    # applied on the samples where it changed the proposal (collected with the filter in the loop);
    # 0 = off (the paper's loss plus the goal and input terms only)
    w_filter: float = option(0.0, help="weight of the filter term (needs --collect-safety)")
    # and where the filter let the proposal pass: an extra goal term there (stay at k(x), which
    # keeps the speed towards the goal, where no correction is needed)
    w_goal_free: float = option(
        0.0, help="extra goal-term weight where the filter let the proposal pass (needs --collect-safety)"
    )
    # progress term (ours): one-sided, the along-route velocity the learned part removes, relative to
    # k(x) after ``progress_horizon`` seconds of constant input, on the samples where the filter let
    # the proposal pass (all samples without the filter in the loop); 0 = off
    w_progress: float = option(
        0.0,
        help="weight of the progress term: the learned part must not slow the agent "
        "along its route where the filter lets the proposal pass",
    )
    progress_horizon: float = option(
        1.0, help="seconds of constant input over which the progress term measures the velocity change"
    )
    # "full": the filter term pulls the whole proposal to the filtered action; "lateral": only the part
    # of the correction that steers (across the route) or speeds up along it, not the braking, in
    # velocity-change units after progress_horizon (needs progress_gain / progress_speed)
    filter_mode: str = option(
        "full",
        choices=FILTER_MODES,
        help="filter term on the whole correction, or only on its steering / speeding-up part",
    )
    unsafe_frac: float = option(0.5, help="placed-unsafe states and unsafe inputs, each this fraction of the batch")
    # "mean": the derivative hinge averaged over all safe samples; "active": over the violating ones
    # only (the paper's sum, normalised by the count, so rare violations are not diluted)
    deriv_reduction: str = option(
        "mean",
        choices=DERIV_REDUCTIONS,
        help="derivative hinge averaged over all safe samples (mean) or over the violating ones (active)",
    )

    def __post_init__(self):
        one_of(self, "deriv_reduction", DERIV_REDUCTIONS)
        one_of(self, "filter_mode", FILTER_MODES)
        positive(self, "alpha", "progress_horizon")
        finite(self, "margin_deriv")
        non_negative(
            self,
            "margin_safe",
            "margin_unsafe",
            "w_deriv",
            "w_safe",
            "w_unsafe",
            "w_goal",
            "w_input",
            "w_filter",
            "w_goal_free",
            "w_progress",
        )
        in_range(self, "unsafe_frac", 0.0, 1.0, lo_open=True)

    def as_dict(self) -> dict:
        return asdict(self)


def state_labels(obs: torch.Tensor, layout: ObsLayout, agent_radius: float):
    """(unsafe, min neighbour distance, min wall distance) from the observation: unsafe where a sensed
    agent is closer than 2r or a wall point closer than r (the env's collision tests)."""
    inf = torch.tensor(float("inf"), dtype=obs.dtype, device=obs.device)
    s = layout.structured(obs)
    if layout.n_neighbors:
        pos = s.neighbours[..., list(layout.pos_idx)]
        dn = torch.where(s.neighbour_mask, torch.linalg.vector_norm(pos, dim=-1), inf).amin(-1)
    else:
        dn = inf.expand(obs.shape[:-1])
    if layout.n_wall_obs:
        dw = torch.where(s.wall_mask, torch.linalg.vector_norm(s.walls, dim=-1), inf).amin(-1)
    else:
        dw = inf.expand(obs.shape[:-1])
    return (dn < 2 * agent_radius) | (dw < agent_radius), dn, dw


def place_unsafe_states(
    obs: torch.Tensor, layout: ObsLayout, agent_radius: float, gen: torch.Generator | None = None
) -> torch.Tensor:
    """Copies of ``obs`` made unsafe on purpose: half get an agent within 2r (the first neighbour
    slot), half a wall point within r (the first wall slot), at random directions and depths."""
    out = obs.detach().clone()
    B = out.shape[0]
    n, d = layout.n_state, layout.pos_dim
    which = (
        torch.rand(B, generator=gen) < 0.5
        if layout.n_wall_obs and layout.n_neighbors
        else torch.full((B,), bool(layout.n_neighbors))
    )
    if layout.n_neighbors:
        rows = torch.nonzero(which).squeeze(-1)
        nb = out[:, layout.neighbours].reshape(B, layout.n_neighbors, n + 1)
        dirn = torch.randn(len(rows), d, generator=gen)
        dirn = dirn / torch.linalg.vector_norm(dirn, dim=-1, keepdim=True).clamp(min=1e-6)
        depth = 2 * agent_radius * torch.rand(len(rows), 1, generator=gen)
        rel = nb[rows, 0]
        rel[:, list(layout.pos_idx)] = dirn * depth
        rel[:, n] = 1.0
        nb[rows, 0] = rel
        out[:, layout.neighbours] = nb.reshape(B, -1)
    if layout.n_wall_obs:
        rows = torch.nonzero(~which).squeeze(-1)
        wb = out[:, layout.walls].reshape(B, layout.n_wall_obs, 3)
        ang = 2 * torch.pi * torch.rand(len(rows), generator=gen)
        depth = agent_radius * torch.rand(len(rows), generator=gen)
        wb[rows, 0, 0] = depth * torch.cos(ang)
        wb[rows, 0, 1] = depth * torch.sin(ang)
        wb[rows, 0, 2] = 1.0
        out[:, layout.walls] = wb.reshape(B, -1)
    return out


def unsafe_inputs(u: torch.Tensor, u_limit: torch.Tensor, gen: torch.Generator | None = None) -> torch.Tensor:
    """``u`` with one random component pushed beyond its limit (1.02 to 3 times it, either sign)."""
    u = u.detach().clone()
    B, m = u.shape
    k = torch.randint(0, m, (B,), generator=gen)
    sign = torch.where(torch.rand(B, generator=gen) < 0.5, -1.0, 1.0)
    mag = 1.02 + 1.98 * torch.rand(B, generator=gen)
    u[torch.arange(B), k] = sign * mag * u_limit[k]
    return u


def box_inputs(B: int, u_limit: torch.Tensor, gen: torch.Generator | None = None) -> torch.Tensor:
    """Uniform admissible inputs (inside the box)."""
    return (2 * torch.rand(B, len(u_limit), generator=gen) - 1) * u_limit


def _grad(out, inputs, grad_outputs=None):
    """autograd.grad keeping the graph; an input the output does not use gets zeros (a network
    may ignore part of x, e.g. a constant certificate in the tests)."""
    gs = torch.autograd.grad(out, inputs, grad_outputs=grad_outputs, create_graph=True, allow_unused=True)
    return [torch.zeros_like(x) if g is None else g for g, x in zip(gs, inputs)]


def derivative_terms(
    ctrl,
    cert,
    nominal,
    obs: torch.Tensor,
    u_nb: torch.Tensor | None,
    layout: ObsLayout,
    A_c: torch.Tensor,
    B_c: torch.Tensor,
    alpha: float,
) -> dict[str, torch.Tensor]:
    """h, p, q, p^T phi, p^T v and h_dot at (x, pi(x)), pi = k + delta, with graphs kept for training.

    x enters h and the controller as two separate leaves so that grad_x h is the partial derivative
    (the paper's nabla_x h) and the controller's dependence on x is the separate rate v."""
    xh = obs.detach().requires_grad_(True)
    xc = obs.detach().requires_grad_(True)
    k = nominal.from_obs(xc, layout)
    delta = ctrl(xc)
    u = k + delta
    h = cert(xh, u)
    gx, p = _grad(h.sum(), (xh, u))
    f = obs_derivative(obs, u, u_nb, layout, A_c, B_c)
    lf = (gx * f).sum(-1)  # grad_x h f
    jk = _grad(k, (xc,), p)[0]  # (grad_x k)^T p
    jd = _grad(delta, (xc,), p)[0]  # (grad_x delta)^T p
    p_phi = (jk * f).sum(-1)  # grad_u h phi
    p_v = (jd * f).sum(-1)  # p^T v
    q = -(lf + p_phi + alpha * h)
    return {"h": h, "u": u, "delta": delta, "p": p, "q": q, "p_phi": p_phi, "p_v": p_v, "h_dot": lf + p_phi + p_v}


def derivative_hinge(p_v: torch.Tensor, q: torch.Tensor, margin: float = 0.0) -> torch.Tensor:
    """(-p^T v + q + margin)_+ per sample: zero where h_dot + alpha h >= margin."""
    return torch.relu(-p_v + q + margin)


def safe_hinge(h: torch.Tensor, margin: float = 0.0) -> torch.Tensor:
    return torch.relu(margin - h)


def unsafe_hinge(h: torch.Tensor, margin: float = 0.0) -> torch.Tensor:
    return torch.relu(h + margin)


def goal_term(delta: torch.Tensor, u_limit: torch.Tensor) -> torch.Tensor:
    return ((delta / u_limit) ** 2).sum(-1)


def filter_term(
    u: torch.Tensor, u_filtered: torch.Tensor, modified: torch.Tensor, u_limit: torch.Tensor
) -> torch.Tensor:
    """||(pi(x) - u_f) / u_max||^2 where the filter modified the proposal, 0 elsewhere (per sample):
    the proposal is pulled into the set the filter certifies, so the filter needs fewer corrections."""
    return (((u - u_filtered) / u_limit) ** 2).sum(-1) * modified.to(u.dtype)


def velocity_gain(A_c, B_c, vel_idx, horizon: float) -> torch.Tensor:
    """(d, m) G: the velocity change after ``horizon`` s of a constant input from rest,
    v(T) = P_v int_0^T exp(A_c s) ds B_c u (exact, via the augmented matrix exponential)."""
    import numpy as np
    import scipy.linalg

    A, B = np.asarray(A_c, dtype=float), np.asarray(B_c, dtype=float)
    n, m = B.shape
    M = np.zeros((n + m, n + m))
    M[:n, :n], M[:n, n:] = A, B
    gamma = scipy.linalg.expm(M * float(horizon))[:n, n:]
    return torch.as_tensor(gamma[np.asarray(vel_idx)], dtype=torch.float32)


def progress_term(delta: torch.Tensor, waypoint: torch.Tensor, gain: torch.Tensor, speed: float) -> torch.Tensor:
    """(-w_hat . G delta / V)_+ per sample: how much the learned part delta slows the agent along the
    direction to its next waypoint (relative to k(x), after the gain's horizon, in units of the speed
    envelope V). One-sided: speeding up along the route or steering sideways costs nothing here."""
    w_hat = waypoint / torch.clamp(waypoint.norm(dim=-1, keepdim=True), min=1e-6)
    dv = delta @ gain.T  # (B, d)
    return torch.relu(-(w_hat * dv).sum(-1) / float(speed))


def lateral_filter_term(
    u: torch.Tensor,
    u_filtered: torch.Tensor,
    modified: torch.Tensor,
    waypoint: torch.Tensor,
    gain: torch.Tensor,
    speed: float,
) -> torch.Tensor:
    """The filter term without the braking: with e = G (pi(x) - u_f) / V (the velocity the proposal
    adds over the filtered action after the gain's horizon) and w_hat the unit vector to the next
    waypoint, |e - (e.w_hat) w_hat|^2 + ((-e.w_hat)_+)^2 where the filter modified the proposal: imitate
    the filter's steering and its speeding up, leave its braking to the filter."""
    w_hat = waypoint / torch.clamp(waypoint.norm(dim=-1, keepdim=True), min=1e-6)
    e = (u - u_filtered) @ gain.T / float(speed)
    along = (e * w_hat).sum(-1)
    perp = e - along[:, None] * w_hat
    return ((perp**2).sum(-1) + torch.relu(-along) ** 2) * modified.to(u.dtype)


def input_bound_term(u: torch.Tensor, u_limit: torch.Tensor) -> torch.Tensor:
    """One-sided, per agent: how far each command component lies beyond its limit (relative)."""
    return torch.relu(u.abs() / u_limit - 1.0).sum(-1)


def _mean(x: torch.Tensor) -> torch.Tensor:
    return x.mean() if x.numel() else x.sum()  # an empty set contributes 0 (with a graph)


def icbf_loss(
    ctrl,
    cert,
    nominal,
    obs: torch.Tensor,
    u_nb: torch.Tensor | None,
    layout: ObsLayout,
    A_c: torch.Tensor,
    B_c: torch.Tensor,
    agent_radius: float,
    cfg: ICBFLossConfig,
    gen: torch.Generator | None = None,
    u_filtered: torch.Tensor | None = None,
    modified: torch.Tensor | None = None,
    progress_gain: torch.Tensor | None = None,
    progress_speed: float | None = None,
) -> tuple[torch.Tensor, dict[str, float]]:
    """Total loss on a batch of real samples (obs (B, D), neighbours' inputs (B, K, m)) and its terms.

    ``u_filtered`` (B, m) and ``modified`` (B,) bool: the action the safety filter applied at the
    sample and whether it differed from the proposal (filter-in-the-loop collection); needed when
    ``cfg.w_filter > 0``; ``progress_gain`` (d, m) (``velocity_gain``) and ``progress_speed`` (the
    speed envelope, m/s) when ``cfg.w_progress > 0``."""
    u_lim = ctrl.u_limit
    unsafe, _, _ = state_labels(obs, layout, agent_radius)
    safe = ~unsafe
    t = derivative_terms(ctrl, cert, nominal, obs, u_nb, layout, A_c, B_c, cfg.alpha)
    h, u = t["h"], t["u"]
    admissible = (u.detach().abs() <= u_lim).all(-1)
    hinge = derivative_hinge(t["p_v"], t["q"], cfg.margin_deriv)[safe]
    if cfg.deriv_reduction == "active":
        l_deriv = hinge.sum() / max(1, int((hinge > 0).sum()))
    else:
        l_deriv = _mean(hinge)
    # safe set: the controller's own pairs (when admissible) and uniform admissible inputs
    B = obs.shape[0]
    h_box = cert(obs, box_inputs(B, u_lim, gen))
    l_safe = _mean(
        torch.cat([safe_hinge(h[safe & admissible], cfg.margin_safe), safe_hinge(h_box[safe], cfg.margin_safe)])
    )
    # unsafe set: real unsafe states, placed unsafe states, and inputs beyond the limits (u detached:
    # these pairs train the certificate, not the controller)
    nu = max(1, int(cfg.unsafe_frac * B))
    idx = torch.randint(0, B, (nu,), generator=gen)
    x_us = place_unsafe_states(obs[idx], layout, agent_radius, gen)
    h_us_state = cert(x_us, u.detach()[idx])
    idx2 = torch.randint(0, B, (nu,), generator=gen)
    h_us_input = cert(obs[idx2], unsafe_inputs(u.detach()[idx2], u_lim, gen))
    h_real_us = cert(obs[unsafe], u.detach()[unsafe])
    l_unsafe = _mean(
        torch.cat(
            [
                unsafe_hinge(h_real_us, cfg.margin_unsafe),
                unsafe_hinge(h_us_state, cfg.margin_unsafe),
                unsafe_hinge(h_us_input, cfg.margin_unsafe),
            ]
        )
    )
    l_goal = _mean(goal_term(t["delta"], u_lim))
    l_input = _mean(input_bound_term(u, u_lim))
    if cfg.w_filter > 0:
        if u_filtered is None or modified is None:
            raise ValueError("w_filter > 0 needs u_filtered and modified (collect with the filter in the loop)")
        if u_filtered.shape != u.shape or modified.shape != u.shape[:1]:
            raise ValueError(
                f"u_filtered must be {tuple(u.shape)} and modified {tuple(u.shape[:1])}, got "
                f"{tuple(u_filtered.shape)} and {tuple(modified.shape)}"
            )
        if cfg.filter_mode == "lateral":
            if progress_gain is None or progress_speed is None:
                raise ValueError("filter_mode='lateral' needs progress_gain and progress_speed")
            l_filter = _mean(
                lateral_filter_term(
                    u, u_filtered, modified.bool(), obs[:, layout.waypoint], progress_gain, progress_speed
                )
            )
        else:
            l_filter = _mean(filter_term(u, u_filtered, modified.bool(), u_lim))
        l_free = _mean(goal_term(t["delta"], u_lim) * (~modified.bool()).to(u.dtype))
    else:
        l_filter = l_free = torch.zeros((), dtype=u.dtype)
    if cfg.w_progress > 0:
        if progress_gain is None or progress_speed is None:
            raise ValueError("w_progress > 0 needs progress_gain and progress_speed")
        prog = progress_term(t["delta"], obs[:, layout.waypoint], progress_gain, progress_speed)
        l_progress = _mean(prog * (~modified.bool()).to(u.dtype)) if modified is not None else _mean(prog)
    else:
        l_progress = torch.zeros((), dtype=u.dtype)
    total = (
        cfg.w_deriv * l_deriv
        + cfg.w_safe * l_safe
        + cfg.w_unsafe * l_unsafe
        + cfg.w_goal * l_goal
        + cfg.w_input * l_input
        + cfg.w_filter * l_filter
        + cfg.w_goal_free * l_free
        + cfg.w_progress * l_progress
    )
    with torch.no_grad():
        hs = h[safe]
        stats = {
            "loss": float(total),
            "loss_deriv": float(l_deriv),
            "loss_safe": float(l_safe),
            "loss_unsafe": float(l_unsafe),
            "loss_goal": float(l_goal),
            "loss_input": float(l_input),
            "loss_filter": float(l_filter),
            "loss_progress": float(l_progress),
            "frac_real_unsafe": float(unsafe.float().mean()),
            "acc_safe": float((hs >= 0).float().mean()) if hs.numel() else float("nan"),
            "acc_unsafe": float(torch.cat([h_us_state, h_us_input]).lt(0).float().mean()),
            "acc_deriv": float((t["h_dot"][safe] + cfg.alpha * hs >= 0).float().mean()) if hs.numel() else float("nan"),
        }
    return total, stats
