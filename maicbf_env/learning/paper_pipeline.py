"""The paper's own run-time pipeline: the NN policy alone until its forward rollout predicts a
collision, then the paper's MPC-ICBF for that agent (``safety="paper"``).

    from maicbf_env.runner import rollout
    rollout({"n_agents": 256, "world": "maze"}, "ma-icbf", safety="paper")            # the paper's pipeline
    rollout({"n_agents": 256, "world": "maze"}, "ma-icbf", safety="paper+backstop")   # ... then the sound filter

Paper, section "Safety guarantee": "embed an optimization based framework such as MPC whenever a
collision is anticipated by forward propagating the agent's dynamics for a few time steps via the NN
based controller", with the MPC-ICBF of eq. (mpc_proposed_via_icbf) on the combined ICBF
h_c = -log(sum_j exp(-beta h^j(x)) + exp(-beta h^j(u))), beta = 50.

What this module implements (the paper leaves the h^j and the prediction open; the choices):

* **The predictor** (``predict_collisions``): every agent's policy rolled forward ``horizon`` steps
  (default 60 steps = 3 s: a head-on pair at cruise speed closes ~0.36 m/s and needs ~0.9 m to
  level out and brake under the input limits; a 2 s look-ahead flagged the pair at 0.97 m, where the
  combined h_c was already negative, and the pair collided).
  The rollout is closed-loop in k(x): at each predicted state the agent's input is k(x) towards its
  current aim (its waypoint) plus the NN's residual u_0 - k(x_0) held (the network's input, the
  neighbours' states, is not predicted; ``mode="hold"`` holds the whole command instead).  Every
  agent is rolled forward the same way (its neighbours' current proposals are the ones they send),
  and agent i is flagged when some sensed neighbour's predicted position comes closer than 2r at
  some step 0..horizon, or its own comes closer than r to a wall (checked every 5th predicted step;
  ``walls=False``: agents only).  This is the paper's trigger count.  (With agents only, the
  pipeline let 6-19 of 1,024 agents hit maze walls in 300 steps: the MPC's steering took agents
  that no neighbour flagged into walls k(x) then could not brake for.)
* **The MPC-ICBF** (``PaperMPCICBF``), for the flagged agents only: the decision is the agent's input
  u, held 10 steps (0.5 s, a move-blocked MPC, re-solved every step), then a braking law
  (``brake_gain``: an LQR brake within the limits), sampled in the hold and at the filter's plan
  samples of the tail.
  State constraints h^j(x) = predicted distance - 2r to each sensed neighbour (whose next state uses
  its previous applied input) and - r to each sensed wall point, at each sample of the tail;
  input constraints in ICBF form, h^u(u) = 1 -+ u_c / u_max,c per component.  The combined h_c is
  the paper's log-sum-exp over all of them (beta = 50; h in metres, divided by beta, which leaves
  the constraint's zero set and the condition below unchanged), and the discrete ICBF condition
  h_c(x+, u) >= (1 - alpha) h_c(x, u_prev) is solved as min ||u - u_NN||^2 by SQP on the linearised
  single constraint (closed form), then clipped to the input box (the input ICBF rows are
  soft inside h_c; the clip makes the limits exact).  The analytic h^j (not the learned
  certificate) are used: the paper's text writes h^j(x) and h^j(u) as the state and input
  constraints of the neighbours, and the learned h(x, u) is one agent's certificate over all its
  neighbours at once, with no per-neighbour term to aggregate.
* **The learned certificate as the constraint** (``PaperConfig(constraints="learned")``, measured
  beside the default): for the flagged agents the constraint is the policy's own ICBF h(x, u) in the
  paper's continuous form, h_dot + alpha h >= 0 with h_dot = grad_x h f(x, u) + grad_u h u_dot, u_dot
  taken as (u - u_prev) / dt and every term evaluated at (x, u_prev): one linear constraint
  p^T (u - u_prev) >= -dt (grad_x h f + alpha h), p = grad_u h, solved in closed form as
  min ||u - u_NN||^2 and clipped to the input box (``LearnedICBF``).  ``rollout`` binds the policy
  (``set_certificate``); a policy without a certificate is refused.
* It is **not** this project's sound discrete-time filter: the neighbours' next inputs are assumed,
  the log-sum-exp is linearised and the condition is a decay rate, not a certified plan.  Its
  collisions are measured and reported as they are; ``backstop=True`` passes its output through
  the sound filter (``ICBFSafetyWrapper``) as well, whose own triggers then count separately.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree

__all__ = [
    "PaperConfig",
    "predict_collisions",
    "policy_rollout",
    "PaperMPCICBF",
    "LearnedICBF",
    "PaperSafetyWrapper",
    "PaperTriggerCounter",
    "aims",
    "certificate_terms",
    "PAPER_MODES",
]

PAPER_MODES = ("paper", "paper+backstop")


@dataclass(frozen=True)
class PaperConfig:
    """Options of the paper's pipeline (defaults: the paper's beta; the rest this module's choices)."""

    mode: str = "paper"  # "paper" | "paper+backstop" (read by rollout)
    horizon: int = 60  # predictor steps (3 s at dt = 0.05 s)
    predict: str = "closed-loop"  # "closed-loop": k(x) re-evaluated + the NN residual held; "hold": u held
    beta: float = 50.0  # paper
    alpha: float = 0.2  # discrete ICBF decay: h_c(x+) >= (1 - alpha) h_c(x)
    sqp_iterations: int = 5
    mpc_hold: int = 10  # the MPC's decision u is held this many steps (0.5 s), then the braking backup
    walls: bool = True  # a predicted wall collision triggers too, and the sensed wall points are MPC rows
    # the MPC's constraint: "analytic" (distance and input ICBF rows, combined) | "learned" (the
    # policy's certificate h(x, u) in the paper's ICBF form; module notes)
    constraints: str = "analytic"
    momentum: str = "none"  # (rollout reads it: the paper pipeline has no deadlock momentum here)

    def __post_init__(self):
        if self.mode not in PAPER_MODES:
            raise ValueError(f"mode must be one of {PAPER_MODES}, got {self.mode!r}")
        if not (isinstance(self.horizon, (int, np.integer)) and 1 <= self.horizon <= 10_000):
            raise ValueError(f"horizon must be an integer in [1, 10000], got {self.horizon!r}")
        if self.predict not in ("closed-loop", "hold"):
            raise ValueError(f"predict must be 'closed-loop' or 'hold', got {self.predict!r}")
        if not (np.isfinite(self.beta) and self.beta > 0):
            raise ValueError(f"beta must be > 0, got {self.beta!r}")
        if not (0 < self.alpha <= 1):
            raise ValueError(f"alpha must be in (0, 1], got {self.alpha!r}")
        if self.constraints not in ("analytic", "learned"):
            raise ValueError(f"constraints must be 'analytic' or 'learned', got {self.constraints!r}")


def aims(swarm) -> np.ndarray:
    """(N, d) each agent's current aim in absolute coordinates: its next route waypoint (xy) at its
    goal's altitude (what the observation's waypoint block holds, plus the agent's position)."""
    wp = swarm.route_waypoints()
    if swarm.pos_dim == 3:
        return np.concatenate([wp, swarm.goals[:, 2:3]], axis=1)
    return wp


def policy_rollout(
    model, state: np.ndarray, u0: np.ndarray, aim: np.ndarray, horizon: int, mode: str = "closed-loop"
) -> np.ndarray:
    """(horizon + 1, N, d) predicted positions (index 0: now) of every agent under its policy rolled
    forward: ``mode="closed-loop"`` applies k(x_t; aim) + (u0 - k(x_0; aim)) at each predicted state
    (clipped to the input limits), ``"hold"`` applies u0 at every step."""
    x = np.asarray(state, dtype=float).copy()
    u0 = np.asarray(u0, dtype=float)
    lim = np.asarray(model.u_limit, dtype=float)
    pos = np.empty((horizon + 1, x.shape[0], len(model.pos_idx)))
    pos[0] = x[:, model.pos_idx]
    if mode == "closed-loop":
        res = u0 - model.nominal(x[:, model.pos_idx] - aim, x)
    u = np.clip(u0, -lim, lim)
    for t in range(1, horizon + 1):
        x = model.step(x, u)
        pos[t] = x[:, model.pos_idx]
        if mode == "closed-loop":
            u = np.clip(model.nominal(x[:, model.pos_idx] - aim, x) + res, -lim, lim)
    return pos


def predict_collisions(
    model,
    state: np.ndarray,
    u0: np.ndarray,
    aim: np.ndarray,
    agent_radius: float,
    horizon: int,
    mode: str = "closed-loop",
    sensing_radius: float = np.inf,
    world=None,
    wall_every: int = 5,
) -> tuple[np.ndarray, np.ndarray]:
    """The paper's trigger: (N,) bool, agent i's rollout comes closer than 2r to a neighbour's (one
    within ``sensing_radius`` now) at some step 0..horizon, or (``world`` given) closer than r to a
    wall at one of every ``wall_every``-th predicted steps and the last (the paper's neighbours are
    agents and obstacles); and (N,) the predicted closest distance to a sensed neighbour that could
    come within 2r in the rollout (inf where none could)."""
    pos = policy_rollout(model, state, u0, aim, horizon, mode)
    n = pos.shape[1]
    flag = np.zeros(n, dtype=bool)
    dmin = np.full(n, np.inf)
    wall_flag = np.zeros(n, dtype=bool)
    if world is not None and len(getattr(world, "walls", ())) and horizon:
        ts = sorted(set(range(wall_every, horizon + 1, wall_every)) | {horizon})
        xy = np.ascontiguousarray(pos[ts][..., :2].reshape(-1, 2))
        wd = world.wall_distance(xy).reshape(len(ts), n)
        wall_flag = (wd < agent_radius).any(axis=0)
    if n < 2:
        return wall_flag, dmin
    reach = float(np.max(np.linalg.norm(pos - pos[0], axis=-1))) if horizon else 0.0
    radius = min(2 * agent_radius + 2 * reach, sensing_radius)
    pairs = cKDTree(pos[0]).query_pairs(radius, output_type="ndarray")
    if len(pairs) == 0:
        return wall_flag, dmin
    i, j = pairs[:, 0], pairs[:, 1]
    d = np.linalg.norm(pos[:, i] - pos[:, j], axis=-1).min(axis=0)  # (P,) closest over the rollout
    np.minimum.at(dmin, i, d)
    np.minimum.at(dmin, j, d)
    flag = (dmin < 2 * agent_radius) | wall_flag
    return flag, dmin


# --------------------------------------------------------------------------- the MPC-ICBF
def brake_gain(model) -> np.ndarray:
    """(m, n) F of the MPC's braking tail u = -F x.  Quadrotor: per horizontal axis the discrete LQR
    on (v, s) with Q = diag(1, 0.1), R = 1 (from full speed it stays within the tilt-rate limit,
    0.193 of 0.209 rad/s, and stops in ~0.3 m; the filter's backup law, made for its certificate,
    needs ~0.67 m), vertically the backup's; other models: their backup law."""
    F = np.array(model.backup_gain, dtype=float)
    if getattr(model, "name", "") != "quadrotor":
        return F
    from scipy.linalg import solve_discrete_are

    from maicbf_env.dynamics import exact_zoh

    A2, B2 = exact_zoh(np.array([[0, 1.0], [0, 0]]), np.array([[0], [1.0]]), model.dt)
    Q, R = np.diag([1.0, 0.1]), np.array([[1.0]])
    P = solve_discrete_are(A2, B2, Q, R)
    K = np.linalg.solve(R + B2.T @ P @ B2, B2.T @ P @ A2)[0]
    for ax, (vi, si) in enumerate(((3, 6), (4, 7))):
        F[ax] = 0.0
        F[ax, vi], F[ax, si] = K[0], K[1]
    return F


def _onto_halfspace(u_ref: np.ndarray, g: np.ndarray, slack: np.ndarray) -> np.ndarray:
    """Per row, the closest point to ``u_ref`` with g^T (u - u_ref) >= -slack (``u_ref`` where slack >= 0)."""
    step = np.where(slack < 0, -slack / np.maximum(np.einsum("ae,ae->a", g, g), 1e-12), 0.0)
    return u_ref + step[:, None] * g


class PaperMPCICBF:
    """The paper's MPC-ICBF on one combined constraint h_c (module notes), for a set of agents.

    The prediction H(x, u) behind every constraint: the input u held for ``hold`` steps (the MPC's
    move-blocked decision), then the model's braking backup law, sampled at the hold's steps and at
    the filter's plan samples of the tail.  Each sample's position is linear in (x, u):
    p_k = Mx_k x + Mu_k u.  The discrete ICBF condition is h_c(H(x+, u)) >= (1 - alpha) h_c(H(x, u_prev))
    with x+ = A x + B u (neighbours: their previous applied input, held)."""

    def __init__(self, model, agent_radius: float, config: PaperConfig | None = None):
        from maicbf_env.wrappers.safety.plan import backup_horizon, default_samples

        self.model, self.r = model, float(agent_radius)
        self.cfg = config or PaperConfig()
        A, B = model.A, model.B
        n, m = model.state_dim, model.input_dim
        Acl = A - B @ brake_gain(model)
        M = int(self.cfg.mpc_hold)
        C = np.zeros((len(model.pos_idx), n))
        C[np.arange(len(model.pos_idx)), model.pos_idx] = 1.0
        Mx, Mu = [], []
        Ak, Sk = np.eye(n), np.zeros((n, m))
        for t in range(1, M + 1):  # the hold
            Sk = A @ Sk + B
            Ak = A @ Ak
            if t in (1, 2, 4) or t == M or t % 4 == 0:
                Mx.append(C @ Ak)
                Mu.append(C @ Sk)
        P, k_prev = np.eye(n), 0
        for k in default_samples(backup_horizon(model, 0.01)):  # the braking tail after the hold
            for _ in range(int(k) - k_prev):
                P = Acl @ P
            k_prev = int(k)
            Mx.append(C @ P @ Ak)
            Mu.append(C @ P @ Sk)
        self.Mx, self.Mu = np.stack(Mx), np.stack(Mu)  # (S, d, n), (S, d, m)
        # after one applied step: p_k(x+, u) = Mx_k A x + (Mx_k B + Mu_k) u
        self.MxA, self.G = self.Mx @ A, self.Mx @ B + self.Mu
        self.u_limit = np.asarray(model.u_limit, dtype=float)

    def _rows(self, x_i, u_prev_i, x_nb, nb_ok, u_nb, walls, wall_ok):
        """Per agent: the state rows h = ||c + G u|| - offset after one step (c, G), and their value
        now at (x, u_prev) (v0)."""
        A_ = len(x_i)
        S = self.Mx.shape[0]
        rel = x_i[:, None, :] - x_nb  # (A, K, n)
        # next step: Mx A (x_i - x_j) - G u_j + G u ; now: Mx (x_i - x_j) + Mu (u_prev_i - u_j)
        c = np.einsum("sdn,akn->aksd", self.MxA, rel) - np.einsum("sde,ake->aksd", self.G, u_nb)
        v0 = np.einsum("sdn,akn->aksd", self.Mx, rel) + np.einsum("sde,ake->aksd", self.Mu, u_prev_i[:, None, :] - u_nb)
        K = x_nb.shape[1]
        ok = np.broadcast_to(nb_ok[:, :, None], (A_, K, S)).reshape(A_, -1)
        d = c.shape[-1]
        rows = [(c.reshape(A_, -1, d), v0.reshape(A_, -1, d), np.tile(self.G, (K, 1, 1)), 2 * self.r, ok)]
        if walls is not None and walls.shape[1]:
            Kw = walls.shape[1]
            cw = np.einsum("sdn,an->asd", self.MxA[:, :2], x_i)[:, None] - walls[:, :, None, :]
            v0w = (np.einsum("sdn,an->asd", self.Mx[:, :2], x_i) + np.einsum("sde,ae->asd", self.Mu[:, :2], u_prev_i))[
                :, None
            ] - walls[:, :, None, :]
            okw = np.broadcast_to(wall_ok[:, :, None], (A_, Kw, S)).reshape(A_, -1)
            rows.append(
                (cw.reshape(A_, -1, 2), v0w.reshape(A_, -1, 2), np.tile(self.G[:, :2], (Kw, 1, 1)), self.r, okw)
            )
        return rows

    def _combine(self, hs, grads=None):
        beta = self.cfg.beta
        h = np.concatenate(hs, axis=1)  # (A, R)
        hmin = h.min(axis=1)
        w = np.exp(-beta * (h - hmin[:, None]))
        s = w.sum(axis=1)
        hc = hmin - np.log(s) / beta
        if grads is None:
            return hc, None
        return hc, np.einsum("ar,are->ae", w / s[:, None], np.concatenate(grads, axis=1))

    def _input_rows(self, u):
        hu = np.concatenate([1 - u / self.u_limit, 1 + u / self.u_limit], axis=1)  # the input ICBF rows
        eye = np.eye(len(self.u_limit)) / self.u_limit
        gu = np.concatenate(
            [-np.broadcast_to(eye, (len(u),) + eye.shape), np.broadcast_to(eye, (len(u),) + eye.shape)], axis=1
        )
        return hu, gu

    def h_c(self, rows, u):
        """h_c after one step with input u (A, m), and its gradient in u."""
        hs, grads = [], []
        for c, _, G, off, ok in rows:
            v = c + np.einsum("rde,ae->ard", G, u)
            dist = np.linalg.norm(v, axis=-1)
            hs.append(np.where(ok, dist - off, np.inf))
            unit = v / np.maximum(dist, 1e-12)[..., None]
            grads.append(np.where(ok[..., None], np.einsum("ard,rde->are", unit, G), 0.0))
        hu, gu = self._input_rows(u)
        return self._combine(hs + [hu], grads + [gu])

    def h_c_now(self, rows, u_prev):
        hs = [np.where(ok, np.linalg.norm(v0, axis=-1) - off, np.inf) for _, v0, _, off, ok in rows]
        return self._combine(hs + [self._input_rows(u_prev)[0]])[0]

    def solve(self, x_i, u_nn, u_prev, x_nb, nb_ok, u_nb, walls=None, wall_ok=None):
        """(A, m) inputs of the agents taken over: min ||u - u_nn||^2 s.t. the linearised
        h_c(x+, u) >= (1 - alpha) h_c(x, u_prev) (SQP), then clipped to the input box."""
        rows = self._rows(x_i, u_prev, x_nb, nb_ok, u_nb, walls, wall_ok)
        lim = self.u_limit
        req = (1 - self.cfg.alpha) * self.h_c_now(rows, u_prev)
        u_ref = np.clip(u_nn, -lim, lim)
        u = u_ref.copy()
        for _ in range(self.cfg.sqp_iterations):
            hc, g = self.h_c(rows, u)
            # h_c(u) + g (v - u) >= req: project u_ref onto that half-space, then onto the box
            u = np.clip(_onto_halfspace(u_ref, g, hc + np.einsum("ae,ae->a", g, u_ref - u) - req), -lim, lim)
        hc, _ = self.h_c(rows, u)
        return u, hc, req


def certificate_terms(policy, obs: np.ndarray, u0: np.ndarray, u_nb: np.ndarray):
    """The learned certificate's ICBF terms per row at (x, u0): h(x, u0), p = grad_u h (A, m) and
    grad_x h f(x, u0) (A,), f the observation's rate with the neighbours' inputs ``u_nb`` (A, K, m).
    ``policy``: an MA-ICBF policy (its ``certificate``, ``layout`` and model matrices ``A_c``, ``B_c``)."""
    import torch

    from .torch_dynamics import obs_derivative

    o = torch.as_tensor(np.asarray(obs, dtype=np.float32)).requires_grad_(True)
    u = torch.as_tensor(np.asarray(u0, dtype=np.float32)).requires_grad_(True)
    with torch.enable_grad():
        h = policy.certificate(o, u)
        gx, gu = torch.autograd.grad(h.sum(), (o, u))
    with torch.no_grad():
        f = obs_derivative(
            o.detach(),
            u.detach(),
            torch.as_tensor(np.asarray(u_nb, dtype=np.float32)),
            policy.layout,
            policy.A_c,
            policy.B_c,
        )
        lf = (gx * f).sum(-1)
    return h.detach().double().numpy(), gu.double().numpy(), lf.double().numpy()


class LearnedICBF:
    """The paper's MPC-ICBF step with the learned certificate as its constraint (module notes): per
    agent min ||u - u_NN||^2 s.t. p^T (u - u_prev) >= -dt (grad_x h f + alpha h), then the input box."""

    def __init__(self, policy, model):
        for name in ("certificate", "layout", "A_c", "B_c", "cfg"):
            if not hasattr(policy, name):
                raise ValueError(
                    f"PaperConfig(constraints='learned') needs an MA-ICBF policy with a learned "
                    f"certificate; {getattr(policy, 'name', type(policy).__name__)!r} has no {name}"
                )
        self.policy, self.dt = policy, float(model.dt)
        self.alpha = float(policy.cfg.loss.alpha)  # the certificate's class-K gain in training
        self.u_limit = np.asarray(model.u_limit, dtype=float)

    def solve(self, obs, u_nn, u_prev, u_nb):
        """(A, m) inputs and (A,) h(x, u_prev) of the agents taken over."""
        h0, p, lf = certificate_terms(self.policy, obs, u_prev, u_nb)
        need = np.einsum("ae,ae->a", p, u_prev) - self.dt * (lf + self.alpha * h0)  # p^T u >= need
        u_ref = np.clip(u_nn, -self.u_limit, self.u_limit)
        u = _onto_halfspace(u_ref, p, np.einsum("ae,ae->a", p, u_ref) - need)
        return np.clip(u, -self.u_limit, self.u_limit), h0


# --------------------------------------------------------------------------- the env wrapper
class PaperSafetyWrapper:
    """A maicbf_env env whose commands go through the paper's pipeline (for ``rollout``).

    It sits at the base env's command slot as ``ICBFSafetyWrapper`` does; with
    ``mode="paper+backstop"`` the sound filter's wrapper is installed inside and filters the
    pipeline's output (its triggers are the metrics' ``mpc_icbf_triggers``).  The paper's
    triggers are in ``filter_counters["paper_triggers"]`` (agent-steps the MPC-ICBF took over) and
    per step in the info key ``filter_paper_triggered``."""

    def __init__(self, env, config: PaperConfig | None = None):
        self.filter_config = config or PaperConfig()
        self.inner = env
        base = env.unwrapped
        if not hasattr(base, "swarm") or not hasattr(base, "command_filter"):
            raise TypeError("PaperSafetyWrapper needs a maicbf_env ParallelEnv")
        if base.command_filter is not None:  # one filter per env, as ICBFSafetyWrapper has it
            raise ValueError(
                f"this env already has a safety filter in its command slot: {base.command_filter!r}; "
                "wrap a fresh env, or detach() the existing wrapper first"
            )
        self.backstop = None
        if self.filter_config.mode == "paper+backstop":
            from maicbf_env.wrappers import ICBFSafetyWrapper

            self.backstop = ICBFSafetyWrapper(env)
            env = self.backstop
        self.env = env
        self._base = base
        self._next = base.command_filter  # the sound filter's hook (backstop) or None
        base.command_filter = self._filter_commands
        sw = base.swarm
        self.mpc = PaperMPCICBF(sw.model, sw.config.agent_radius, self.filter_config)
        self.learned = None  # LearnedICBF, bound by set_certificate (constraints="learned")
        self._obs = None  # the observation the policy acted on (the learned constraint's x)
        self.last_filter_time = float("nan")
        self.counters = {"paper_triggers": 0, "steps": 0}
        self._u_prev = None

    def __getattr__(self, name):
        return getattr(self.env, name)

    @property
    def unwrapped(self):
        return self._base

    @property
    def swarm(self):
        return self._base.swarm

    def set_momentum_gradient(self, fn):
        raise ValueError("safety='paper' has no deadlock momentum here")

    def set_certificate(self, policy) -> None:
        """``constraints="learned"``: the MPC's constraint is ``policy``'s certificate (``rollout`` binds it)."""
        self.learned = LearnedICBF(policy, self.swarm.model)

    def _remember(self, obs):
        self._obs = np.stack([obs[a] for a in self._base.possible_agents]) if isinstance(obs, dict) else np.asarray(obs)

    def detach(self) -> None:
        """Free the base env's command slot (and the backstop's): the env is unfiltered again."""
        if self._base.command_filter == self._filter_commands:
            self._base.command_filter = self._next
        if self.backstop is not None:
            self.backstop.detach()

    def reset(self, seed=None, options=None):
        out = self.env.reset(seed=seed, options=options)
        self._remember(out[0])
        self.counters = {"paper_triggers": 0, "steps": 0}
        self._u_prev = np.zeros((self.swarm.n, self.swarm.n_input))
        return out

    @property
    def filter_counters(self) -> dict:
        out = dict(self.counters)
        if self.backstop is not None:
            out.update(self.backstop.filter_counters)
        return out

    def filter_actions(self, actions):
        """(N, m) proposals -> (N, m) commands of the paper's pipeline (before any backstop) and the
        per-agent flags of the paper's trigger."""
        sw = self.swarm
        cfg = self.filter_config
        u = np.asarray(sw.validate_actions(actions), dtype=float)
        if self._u_prev is None or self._u_prev.shape != u.shape:
            self._u_prev = np.zeros_like(u)
        flag, _ = predict_collisions(
            sw.model,
            sw.state,
            u,
            aims(sw),
            sw.config.agent_radius,
            cfg.horizon,
            cfg.predict,
            sw.config.sensing_radius,
            sw.world if cfg.walls else None,
        )
        out = u.copy()
        idx = np.flatnonzero(flag)
        if len(idx):
            d, nb = sw.neighbors()  # the sensed neighbours (nearest first; index N where absent)
            d, nb = d[idx], nb[idx]
            ok = np.isfinite(d)
            safe = np.where(ok, nb, 0)
            x_nb = sw.state[safe]
            u_nb = self._u_prev[safe]
            walls = wall_ok = None
            if cfg.walls and sw.config.n_wall_obs:
                wd, wpts, _ = sw.world.nearest_walls(
                    np.ascontiguousarray(sw.positions[idx, :2]), sw.config.n_wall_obs, sw.config.wall_sensing_radius
                )
                wall_ok = np.isfinite(wd)
                walls = np.where(wall_ok[..., None], wpts, 0.0)
            if cfg.constraints == "learned":
                if self.learned is None or self._obs is None:
                    raise RuntimeError(
                        "PaperConfig(constraints='learned') needs the policy's certificate: "
                        "call set_certificate(policy) (rollout does) and reset() first"
                    )
                out[idx], _ = self.learned.solve(
                    self._obs[idx], u[idx], self._u_prev[idx], np.where(ok[..., None], u_nb, 0.0)
                )
            else:
                out[idx], _, _ = self.mpc.solve(
                    sw.state[idx], u[idx], self._u_prev[idx], x_nb, ok, u_nb, walls, wall_ok
                )
        self.counters["paper_triggers"] += int(flag.sum())
        self.counters["steps"] += 1
        return out, flag

    def _filter_commands(self, actions):
        t0 = time.perf_counter()
        u, flag = self.filter_actions(actions)
        extra = {"filter_paper_triggered": flag}
        if self._next is not None:
            u, more = self._next(u)
            extra.update(more)
        self._u_prev = np.asarray(u, dtype=float).copy()
        self.last_filter_time = time.perf_counter() - t0
        return u, extra

    def step_array(self, actions):
        res = self._base.step_array(actions)
        self._remember(res.obs)
        return res

    def step(self, actions):
        out = self.env.step(actions)
        self._remember(out[0])
        return out

    def episode_metrics(self) -> dict:
        return self._base.episode_metrics()

    def close(self):
        self.env.close()


class PaperTriggerCounter:
    """Wraps any policy and counts the paper's trigger on its proposals (beside whatever filter runs):
    ``counter.triggers`` agent-steps whose ``horizon``-step rollout predicts a collision."""

    def __init__(self, policy, horizon: int = 60, mode: str = "closed-loop", walls: bool = True):
        self.policy, self.horizon, self.mode, self.walls = policy, int(horizon), mode, bool(walls)
        self.name = getattr(policy, "name", "policy")
        self.triggers, self._swarm = 0, None

    def bind(self, env):
        from maicbf_env.policies import as_policy

        self.policy = as_policy(self.policy, env)
        self._swarm = env.unwrapped.swarm
        self.name = self.policy.name
        return self

    def reset(self, n_agents, seed=None):
        self.triggers = 0
        self.policy.reset(n_agents, seed)

    def act(self, obs):
        u = self.policy.act(obs)
        sw = self._swarm
        if sw is None:
            raise RuntimeError("PaperTriggerCounter: bind(env) first (rollout does)")
        flag, _ = predict_collisions(
            sw.model,
            sw.state,
            u,
            aims(sw),
            sw.config.agent_radius,
            self.horizon,
            self.mode,
            sw.config.sensing_radius,
            sw.world if self.walls else None,
        )
        self.triggers += int(flag.sum())
        return u

    def __getattr__(self, name):  # momentum_gradient, h, ... of the wrapped policy
        if name == "policy":
            raise AttributeError(name)
        return getattr(self.policy, name)
