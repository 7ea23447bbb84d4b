"""MA-ICBF's learned part: a neural ICBF h(x, u) and a decentralized controller, trained jointly online.

    maicbf train ma-icbf --agents 16 --world maze --steps 70000 --seed 0 --out runs/ma-icbf_m16

    from maicbf_env.policies import load
    pi = load("ma-icbf", m=16)                                   # the shipped checkpoint
    rollout({"n_agents": 256, "world": "maze"}, pi, safety="mpc-icbf")   # MA-ICBF (learned + filter)
    rollout({"n_agents": 256, "world": "maze"}, pi, safety="nn+mpc")     # the paper's NN+MPC reference

The controller is u = k(x) + delta(x) (k the saturated LQR of the model, delta a PointNet network);
the certificate h(x, u) is trained with it by the loss of ``losses.py`` (paper eq. loss_h) on samples
the current controller produces in the env, kept in a ring buffer.  ``docs/learning.md`` has the
definitions, labels, budgets and results.
"""

from __future__ import annotations

import math
import shlex
import sys
import time
from dataclasses import asdict, dataclass, field, fields
from pathlib import Path

import numpy as np
import torch

from maicbf_env.obs import ObsLayout
from maicbf_env.policies import PolicyBase

from .buffer import RingBuffer
from .checkpoint import CheckpointError, check_layout, load_checkpoint, load_state, save_checkpoint
from .convention import AltitudeConvention, air_limits, band_limits
from .losses import ICBFLossConfig, icbf_loss, velocity_gain
from .nets import CertificateNet, ControllerNet, obs_scale
from .torch_dynamics import TorchNominal, model_matrices
from .training import TrainLog, base_parser, evaluate, positive_float, positive_int, set_torch_threads

__all__ = ["MAICBFConfig", "MAICBFPolicy", "train", "train_cli", "load_policy", "CHECKPOINT_DIR"]

METHOD = "ma-icbf"
CHECKPOINT_DIR = Path(__file__).resolve().parent.parent / "checkpoints"

# the fitted altitude conventions (convention.py): "altitude" aims at a cruise altitude by heading in
# the free air above the band of starts and goals; "spread" aims, over the whole air, at a mix of the
# heading's layer and the agent's own place in the band of goals, the mix fitted too (every agent of
# a flow keeps its own altitude)
CONVENTIONS = ("altitude", "spread")


def convention_limits(kind: str, z_band, arena_height: float, agent_radius: float) -> tuple[float, float]:
    """The (lo, hi) cruise altitudes of convention ``kind`` in an env with these settings."""
    if kind not in CONVENTIONS:
        raise ValueError(f"convention must be one of {CONVENTIONS}, got {kind!r}")
    if kind == "altitude":
        return band_limits(z_band, arena_height, agent_radius)
    return air_limits(arena_height, agent_radius)


@dataclass
class MAICBFConfig:
    """Every option of a training run (stored in the checkpoint)."""

    agents: int = 16
    world: str = "maze"
    dynamics: str = "quadrotor"
    steps: int = 70_000  # env steps (paper: 70,000 training steps)
    seed: int = 0
    lr: float = 1e-3  # paper
    batch: int = 128
    buffer: int = 20_000  # rows (agent samples) kept: the most recent ~1,250 env steps at 16 agents
    update_every: int = 8  # env steps between Adam updates (128 new agent samples at 16 agents)
    episode_steps: int = 1500  # training episodes (then a fresh start/goal draw)
    explore_noise: float = 0.1  # Gaussian exploration, fraction of the input limits
    eval_every: int = 5000
    eval_steps: int = 1500  # evaluation episode length (steps of 0.05 s)
    eval_seeds: int = 2
    grad_clip: float = 10.0
    point_hidden: tuple = (32, 64)
    hidden: tuple = (64, 64)
    activation: str = "relu"  # the controller head's hidden activation: relu | tanh (nets.ControllerNet)
    pos_scale: float = 1.0  # metres
    area_size: float | None = None  # training world side (None: the env's default, 10 m up to 64 agents)
    # filter in the loop: collect with the learned controller + ICBFSafetyWrapper in this mode (the
    # applied = filtered action goes to the env and the buffer; the loss's filter term imitates it)
    collect_safety: str | None = None
    zero_init: bool = False  # start the controller at delta = 0 (u = k(x)): its last layer zeroed
    init_certificate: str | None = None  # start the certificate from this ma-icbf checkpoint
    init_from: str | None = None  # start both networks from this ma-icbf checkpoint (continued training)
    loss: ICBFLossConfig = field(default_factory=ICBFLossConfig)
    # "icbf": the loss of eq. loss_h (+ the goal / filter / progress terms); "filtered-progress":
    # advantage-weighted regression on the progress bought through the filter (ma_icbf_progress.py)
    objective: str = "icbf"
    fp_horizon: int = 60  # steps over which an agent-step's return (progress - corr_penalty * corrections) is summed
    fp_lat: float = 0.3  # metres: exploration aims up to this far to either side of the waypoint
    # exploration cruise speed, fraction of k(x)'s: centred on 1 (an off-centre range biases the
    # weighted regression towards its mean where the advantage signal is weak: a first run with
    # 0.7-1.2 learned to fly slower), and within the envelope (k(x) cruises at 0.9 of it)
    fp_speed_lo: float = 0.85
    fp_speed_hi: float = 1.15
    fp_corr_penalty: float = 0.02  # metres of progress one unit of filter correction costs
    fp_beta: float = 1.0  # AWR temperature, in standard deviations of the advantage
    fp_fit_steps: int = 400  # Adam steps per round (value net, then controller)
    fp_paired: bool = False  # advantage from mirrored branches of the same swarm (common random numbers)
    fp_probe_frac: float = 0.15  # paired: fraction of the agents that explore in a branch pair
    # "es": evolution strategies on the swarm's progress through the filter (ma_icbf_es.py)
    es_params: str = "last"  # which controller parameters ES perturbs: last | head | all
    es_pairs: int = 8  # antithetic pairs per generation
    es_sigma: float = 0.02  # perturbation scale (parameter units)
    es_lr: float = 0.01  # Adam step on the parameters
    es_horizon: int = 400  # steps of each candidate episode
    es_seeds: int = 2  # episodes (env seeds, shared by all candidates of a generation) per candidate
    es_w_trigger: float = 0.5  # fitness cost of the trigger rate, in units of progress (fraction of v_max)
    es_w_modified: float = 0.0  # fitness cost of the modified rate (agent-steps the filter changed)
    es_reference: str | None = None  # "nominal": the costs apply to the rates above k(x)'s on the same starts
    es_weight_decay: float = 0.0  # pull on theta towards 0 (delta = 0 is k(x) when the last layer is ES's)
    es_progress: str = "route"  # "route": Swarm.remaining (3-D); "horizontal": its horizontal part
    es_w_correction: float = 0.0  # fitness cost of the filter's mean correction per agent-step
    # a fitted altitude convention (convention.py): k(x) aims at a cruise altitude that is a fitted
    # function of heading while in transit; None = the plain waypoint
    convention: str | None = None  # None | "altitude" | "spread"
    convention_harmonics: int = 4
    convention_until: float = 2.0  # transit distance D (metres): cruise while the goal is this far away
    convention_init_std: float = 0.01  # the small random asymmetry the search starts from
    convention_goal_heading: bool = False  # also a series on the goal's heading (maze: it does not turn at corners)
    convention_bounds: tuple | None = None  # (lo, hi) cruise altitudes, set from the training env
    convention_band: tuple | None = None  # spread: the band of goal altitudes (the env's z_band), set so too

    def as_dict(self) -> dict:
        d = asdict(self)
        d["point_hidden"], d["hidden"] = list(self.point_hidden), list(self.hidden)
        for k in ("convention_bounds", "convention_band"):
            if d[k] is not None:
                d[k] = list(d[k])
        return d

    @classmethod
    def from_dict(cls, d: dict) -> "MAICBFConfig":
        names = {f.name for f in fields(cls)}
        kw = {k: v for k, v in d.items() if k in names}
        kw["point_hidden"] = tuple(kw.get("point_hidden", (32, 64)))
        kw["hidden"] = tuple(kw.get("hidden", (64, 64)))
        for k in ("convention_bounds", "convention_band"):
            if kw.get(k) is not None:
                kw[k] = tuple(float(v) for v in kw[k])
        lnames = {f.name for f in fields(ICBFLossConfig)}
        kw["loss"] = ICBFLossConfig(**{k: v for k, v in dict(kw.get("loss", {})).items() if k in lnames})
        return cls(**kw)


def _env_kwargs(cfg: MAICBFConfig, n_agents: int | None = None, max_steps: int | None = None) -> dict:
    kw = {"n_agents": n_agents or cfg.agents, "world": cfg.world, "dynamics": cfg.dynamics,
          "max_steps": max_steps or cfg.episode_steps}
    if cfg.area_size is not None:
        kw["area_size"] = cfg.area_size
    return kw


class MAICBFPolicy(PolicyBase):
    """The learned controller u = k(x) + delta(x) as a ``BatchPolicy`` (and its certificate h).

    With ``cfg.convention == "altitude"`` k(x) tracks the aim of a learned
    ``AltitudeConvention`` (the cruise altitude by heading) instead of the plain waypoint; that needs
    each agent's own goal altitude, read from the env the policy is bound to (``bind(env)``; loading
    with an env, ``rollout`` and ``as_policy(policy, env)`` bind it)."""

    name = METHOD

    def __init__(self, layout: ObsLayout, model, cfg: MAICBFConfig, agent_radius: float):
        self.layout, self.cfg, self.agent_radius = layout, cfg, float(agent_radius)
        self.dynamics = model.name
        scale = obs_scale(layout, model, cfg.pos_scale)
        self.controller = ControllerNet(layout, scale, model.u_limit, cfg.point_hidden, cfg.hidden, cfg.activation)
        self.certificate = CertificateNet(layout, scale, model.u_limit, cfg.point_hidden, cfg.hidden)
        self.nominal = TorchNominal(model)
        self.A_c, self.B_c = model_matrices(model)
        self.u_limit = np.asarray(model.u_limit, dtype=float)
        # for the progress term: velocity after the horizon per unit constant input, and the envelope
        self.progress_gain = velocity_gain(model.A_c, model.B_c, model.vel_idx, cfg.loss.progress_horizon)
        self.progress_speed = float(getattr(model, "speed_limit", 1.0))
        self.convention, self._swarm = None, None
        if cfg.convention is not None:
            if cfg.convention not in CONVENTIONS:
                raise ValueError(f"convention must be None or one of {CONVENTIONS}, got {cfg.convention!r}")
            if cfg.convention_bounds is None or layout.pos_dim != 3:
                raise ValueError("the altitude convention needs 3-D agents and convention_bounds (lo, hi)")
            if cfg.convention == "spread" and cfg.convention_band is None:
                raise ValueError("the spread convention needs convention_band (the env's z_band of goal altitudes)")
            lo, hi = cfg.convention_bounds
            self.convention = AltitudeConvention(lo, hi, harmonics=int(cfg.convention_harmonics),
                                                 until=float(cfg.convention_until),
                                                 init_std=float(cfg.convention_init_std), seed=cfg.seed,
                                                 goal_heading=bool(cfg.convention_goal_heading),
                                                 spread_band=cfg.convention_band if cfg.convention == "spread" else None)

    def parameters(self):
        nets = [self.controller, self.certificate] + ([self.convention] if self.convention is not None else [])
        return [p for net in nets for p in net.parameters()]

    def bind(self, env) -> "MAICBFPolicy":
        """Remember the env's swarm: the altitude convention reads each agent's own goal altitude there
        (at every step, so resets with new goals are followed).  A no-op need for plain controllers.

        The convention's altitudes are relative (fractions of the free air, places in the band of
        goals), so binding also sets its bounds (and the spread convention's band) from this env's
        z_band, arena height and agent radius.  In the worlds it was trained in they are the same.
        The paper's maze has goals at 1-6 m under a 7.5 m ceiling, and there the training env's
        bounds would squeeze every flight under 2.78 m."""
        swarm = getattr(getattr(env, "unwrapped", env), "swarm", None)
        if swarm is None:
            raise TypeError(f"ma-icbf binds to a maicbf_env environment, got {type(env).__name__}")
        if self.convention is not None:
            c = swarm.config
            lo, hi = convention_limits(self.cfg.convention, c.z_band, c.arena_height, c.agent_radius)
            self.convention.bounds.copy_(torch.tensor([lo, hi], dtype=torch.float32))
            if self.convention.spread:
                self.convention.band.copy_(torch.tensor([float(v) for v in c.z_band], dtype=torch.float32))
        self._swarm = swarm
        return self

    def _goal_z(self, n: int) -> torch.Tensor:
        if self._swarm is None:
            raise RuntimeError("this ma-icbf controller has a learned altitude convention, which needs each agent's "
                               "goal altitude: bind it to its env first (policy.bind(env), or load it with env=...)")
        goals = self._swarm.goals
        if len(goals) != n:
            raise ValueError(f"ma-icbf: {n} observations for a bound env of {len(goals)} agents (bind the env "
                             f"these observations come from)")
        return torch.as_tensor(goals[:, 2], dtype=torch.float32)

    def aim(self, obs: torch.Tensor) -> torch.Tensor:
        """The waypoint k(x) tracks, relative to each agent (the plain one without a convention)."""
        wp = self.layout.waypoint_rel(obs)
        if self.convention is None:
            return wp
        return self.convention.aim(wp, self.layout.goal_error(obs), self._goal_z(obs.shape[0]))

    @torch.no_grad()
    def control(self, obs: torch.Tensor) -> torch.Tensor:
        u = self.nominal(-self.aim(obs), self.layout.own_state(obs))
        last = self.controller.head[-1]
        if not (bool(last.weight.any()) or bool(last.bias.any())):
            return u  # an all-zero output layer adds exactly 0 (the convention controllers): skip the network
        return u + self.controller(obs)

    def act(self, obs: np.ndarray) -> np.ndarray:
        o = torch.as_tensor(np.asarray(obs, dtype=np.float32))
        if o.ndim != 2 or o.shape[1] != self.layout.dim:
            raise ValueError(f"ma-icbf acts on (N, {self.layout.dim}) observations, got {tuple(o.shape)}")
        self._last_obs = o  # the state the filter is about to see (for momentum_gradient)
        u = self.control(o).double().numpy()
        if self.convention is not None:
            # a cruise-altitude switch (a new heading) can ask k(x)'s vertical channel for more than its
            # limit (measured: up to 1.31x on 21 of 512,000 agent-steps): the controller saturates
            # itself, in float64 against the model's limits (float32 0.2 is above 0.2)
            np.clip(u, -self.u_limit, self.u_limit, out=u)
        return u

    def momentum_gradient(self, obs: np.ndarray | None = None) -> np.ndarray:
        """(N, d) grad of c(x; theta) = ||u(x; theta_c) - k(x)||^2 = ||delta(x)||^2 w.r.t. each agent's
        own position, at ``obs`` (default: the last observation ``act`` saw) — the paper's deadlock
        momentum term, for ``FilterConfig(momentum="paper")``.  The position enters the observation
        as +p (own p - goal) and -p (waypoint, neighbours' x_j - x_i, wall points c - p)."""
        o = getattr(self, "_last_obs", None) if obs is None else torch.as_tensor(np.asarray(obs, dtype=np.float32))
        if o is None:
            raise RuntimeError("momentum_gradient: no observation yet (call act first or pass obs)")
        lay = self.layout
        x = o.detach().clone().requires_grad_(True)
        with torch.enable_grad():
            c = (self.controller(x) ** 2).sum()
            g = torch.autograd.grad(c, x)[0]
        pos = list(lay.pos_idx)
        grad = g[:, pos] - g[:, lay.waypoint]
        if lay.n_neighbors:
            nb = lay.neighbour_block(g)[..., pos] * lay.neighbour_block(o)[..., lay.n_state:]
            grad = grad - nb.sum(1)
        if lay.n_wall_obs:
            wb = lay.wall_block(g)[..., :2] * lay.wall_block(o)[..., 2:]
            grad[:, :2] = grad[:, :2] - wb.sum(1)
        return grad.double().numpy()

    @torch.no_grad()
    def h(self, obs: np.ndarray, u: np.ndarray) -> np.ndarray:
        """The learned certificate h(x, u) per agent (>= 0: certified safe state-input pair)."""
        return self.certificate(torch.as_tensor(np.asarray(obs, dtype=np.float32)),
                                torch.as_tensor(np.asarray(u, dtype=np.float32))).double().numpy()

    # ------------------------------------------------------------------ checkpoints
    def load_initial_weights(self, zero_last_layer: bool) -> None:
        """A run's starting weights: both networks from ``cfg.init_from``, the certificate from
        ``cfg.init_certificate``, then (``zero_last_layer``) the controller's output layer zeroed, so
        it starts at delta = 0, u = k(x) (on loaded features when ``init_from`` is given)."""
        for src, nets in ((self.cfg.init_from, ("controller", "certificate")),
                          (self.cfg.init_certificate, ("certificate",))):
            if src:
                ck = load_checkpoint(src, method=METHOD)
                check_layout(src, ck["config"]["layout"], self.layout)
                for name in nets:
                    load_state(getattr(self, name), ck["state"].get(name), src, name)
                if self.convention is not None and src == self.cfg.init_from and "convention" in ck["state"]:
                    load_state(self.convention, ck["state"]["convention"], src, "convention")
        if zero_last_layer:
            with torch.no_grad():
                self.controller.head[-1].weight.zero_()
                self.controller.head[-1].bias.zero_()

    def state(self) -> dict:
        st = {"controller": self.controller.state_dict(), "certificate": self.certificate.state_dict()}
        if self.convention is not None:
            st["convention"] = self.convention.state_dict()
        return st

    def save(self, path, extra: dict | None = None) -> Path:
        config = {"train": self.cfg.as_dict(), "layout": self.layout.as_dict(), "dynamics": self.dynamics,
                  "agent_radius": self.agent_radius}
        return save_checkpoint(path, method=METHOD, config=config, state=self.state(), extra=extra)

    @classmethod
    def from_checkpoint(cls, path, env=None) -> "MAICBFPolicy":
        from maicbf_env.dynamics import make_model

        ckpt = load_checkpoint(path, method=METHOD)
        conf = ckpt["config"]
        try:
            layout = ObsLayout(**conf["layout"])
            cfg = MAICBFConfig.from_dict(conf["train"])
            dynamics, radius = str(conf["dynamics"]), float(conf["agent_radius"])
        except (KeyError, TypeError, ValueError) as err:
            raise CheckpointError(f"checkpoint {path} has an unusable ma-icbf config: {err}") from None
        if env is not None:
            swarm = getattr(env.unwrapped, "swarm", None)
            if swarm is None:
                raise TypeError(f"ma-icbf needs a maicbf_env environment, got {type(env).__name__}")
            check_layout(path, conf["layout"], swarm.layout)
            if swarm.model.name != dynamics:
                raise CheckpointError(f"checkpoint {path} was trained on {dynamics!r} dynamics, the env has "
                                      f"{swarm.model.name!r}")
            model = swarm.model
        else:
            model = make_model(dynamics)
        pol = cls(layout, model, cfg, radius)
        load_state(pol.controller, ckpt["state"].get("controller"), path, "controller")
        load_state(pol.certificate, ckpt["state"].get("certificate"), path, "certificate")
        if pol.convention is not None:
            load_state(pol.convention, ckpt["state"].get("convention"), path, "convention")
        if env is not None:
            pol.bind(env)
        pol.extra = ckpt.get("extra", {})
        return pol


def load_policy(env=None, *, m: int = 16, world: str = "maze", path=None, **kw) -> MAICBFPolicy:
    """The shipped MA-ICBF controller trained with ``m`` agents (or the checkpoint at ``path``).

    ``world="empty"`` takes ``ma-icbf_empty_m{m}.pt`` where one ships (m = 16), else the maze
    checkpoint of that m (docs/learning.md measures both in the empty world).  With ``env`` the
    policy is bound to it.

    m = 64 is refused: the files ``ma-icbf_{maze,empty}_m64.pt`` hold an all-zero output layer and a
    10-number altitude rule fitted by evolution strategies, i.e. k(x) plus a hand-designed rule, not
    a learned MA-ICBF.  That rule is ``policies.load("nominal[rule=fitted-spread,world=maze]", env)``;
    ``path=`` still loads the file itself (its policy is then named ``nominal+fitted-spread``)."""
    if kw:
        raise TypeError(f"load_policy got unexpected options {sorted(kw)}; it takes env, m, world, path")
    if world not in ("maze", "empty"):
        raise ValueError(f"world must be 'maze' or 'empty', got {world!r}")
    if path is None:
        if m == 64:
            raise ValueError("ma-icbf m=64 is not a learned MA-ICBF: its network's output layer is zero and it is "
                             "k(x) plus a 10-coefficient altitude rule fitted by evolution strategies. Load that rule "
                             f"as nominal[rule=fitted-spread,world={world}] (or the hand rule nominal[rule=spread]); "
                             "the learned MA-ICBF ships for m = 4, 8, 16")
        shipped = sorted(CHECKPOINT_DIR.glob(f"{METHOD}_*.pt"))
        cands = [CHECKPOINT_DIR / f"{METHOD}_{world}_m{m}.pt", CHECKPOINT_DIR / f"{METHOD}_maze_m{m}.pt"]
        path = next((p for p in cands if p.is_file() and not p.name.endswith("_m64.pt")), None)
        if path is None:
            raise FileNotFoundError(f"no shipped ma-icbf checkpoint for m={m}; shipped: "
                                    f"{[p.name for p in shipped] or 'none'} (or pass path=...)")
    pol = MAICBFPolicy.from_checkpoint(path, env)
    if pol.convention is not None:
        pol.name = "nominal+fitted-spread" if pol.convention.spread else "nominal+fitted-altitude"
    return pol


# ---------------------------------------------------------------------- optimizer state (weights-only)
def _flat_adam(opt: torch.optim.Optimizer) -> dict[str, torch.Tensor]:
    out = {}
    for i, st in opt.state_dict()["state"].items():
        for k, v in st.items():
            out[f"{i}.{k}"] = v if torch.is_tensor(v) else torch.tensor(v)
    return out


def _unflat_adam(opt: torch.optim.Optimizer, flat: dict[str, torch.Tensor]) -> None:
    sd = opt.state_dict()
    state: dict[int, dict] = {}
    for key, v in flat.items():
        i, k = key.split(".", 1)
        state.setdefault(int(i), {})[k] = v
    sd["state"] = state
    opt.load_state_dict(sd)


# ---------------------------------------------------------------------- training
def _neighbour_inputs(swarm, u: np.ndarray) -> np.ndarray:
    """(N, K, m) inputs applied by each agent's observed neighbours, in the observation's slot order
    (``Swarm.neighbors`` is what the observation was written from); zeros where absent."""
    return _neighbour_inputs_at(swarm, u, swarm.neighbors()[1])


def _neighbour_inputs_at(swarm, u: np.ndarray, idx: np.ndarray) -> np.ndarray:
    """(N, K, m) ``u`` of the neighbours ``idx`` (N, K) (index N where absent -> zeros)."""
    upad = np.concatenate([u, np.zeros((1, u.shape[1]))], 0)
    return upad[np.minimum(idx, swarm.n)].astype(np.float32)


def train(cfg: MAICBFConfig, out: str | Path, resume: bool = False, progress: bool = True,
          command: str | None = None) -> MAICBFPolicy:
    """Online training: run the current controller, keep recent samples, Adam on the loss, repeat."""
    from maicbf_env.env import parallel_env

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    torch.manual_seed(cfg.seed)
    env = parallel_env(**_env_kwargs(cfg))
    base = env.unwrapped
    sw = base.swarm
    policy = MAICBFPolicy(sw.layout, sw.model, cfg, sw.config.agent_radius)
    opt = torch.optim.Adam(policy.parameters(), lr=cfg.lr)
    start, wall0 = 0, 0.0
    log = TrainLog(out, resume=resume)
    if start == 0 and not resume:
        # --zero-init and --init-from exclude each other here (the CLI says so); were both set,
        # the loaded controller would win, as it always has
        policy.load_initial_weights(zero_last_layer=cfg.zero_init and not cfg.init_from)
    if resume:
        last = out / "last.pt"
        if not last.is_file():
            raise FileNotFoundError(f"--resume: no {last} to continue from")
        ckpt = load_checkpoint(last, method=METHOD)
        check_layout(last, ckpt["config"]["layout"], sw.layout)
        load_state(policy.controller, ckpt["state"].get("controller"), last, "controller")
        load_state(policy.certificate, ckpt["state"].get("certificate"), last, "certificate")
        if "optimizer" in ckpt["state"]:
            _unflat_adam(opt, ckpt["state"]["optimizer"])
        start = int(ckpt["extra"].get("step", 0))
        wall0 = float(ckpt["extra"].get("wall_s", 0.0))
        log.rows = [r for r in log.rows if int(r.get("step", 0)) <= start]
    rng = np.random.default_rng(cfg.seed + start)
    gen = torch.Generator().manual_seed(cfg.seed + start)
    lay = sw.layout
    fields_ = {"obs": (lay.dim,), "u_nb": (lay.n_neighbors, sw.n_input)}
    applied: dict[str, np.ndarray] = {}
    if cfg.collect_safety:
        from maicbf_env.wrappers import FilterConfig, ICBFSafetyWrapper

        wrapper = ICBFSafetyWrapper(env, config=FilterConfig(mode=cfg.collect_safety))
        hook = base.command_filter

        def capture(a):  # the wrapper's hook, keeping the applied action (the env step filters once)
            safe, extra = hook(a)
            # the imitation target: where the filter corrected the proposal, not where it fell back to
            # its braking backup law (a last resort, not counted as a trigger, and no action to learn)
            applied["u"], applied["modified"] = safe, extra["filter_modified"] & ~extra["filter_backup"]
            return safe, extra

        base.command_filter = capture
        fields_.update(u_f=(sw.n_input,), modified=())
    buf = RingBuffer(cfg.buffer, **fields_)
    ep = int(rng.integers(1 << 30))
    obs, _ = base.reset(seed=ep)
    obs = np.stack([obs[a] for a in base.possible_agents])
    noise = cfg.explore_noise * sw.model.u_limit
    eval_kwargs = _env_kwargs(cfg, max_steps=cfg.eval_steps)
    eval_seeds = [10_000 + i for i in range(cfg.eval_seeds)]
    stats_acc: dict[str, list[float]] = {}
    t0 = time.perf_counter()

    def save(name: str) -> Path:
        extra = {"step": step_done, "wall_s": wall0 + time.perf_counter() - t0, "command": command or "",
                 "env_steps": step_done, "agent_samples": step_done * sw.n}
        state = policy.state()
        if name == "last.pt":
            state["optimizer"] = _flat_adam(opt)
        return save_checkpoint(out / name, method=METHOD,
                               config={"train": cfg.as_dict(), "layout": lay.as_dict(), "dynamics": sw.model.name,
                                       "agent_radius": policy.agent_radius},
                               state=state, extra=extra)

    def do_eval() -> None:
        row = {"step": step_done, "wall_s": round(wall0 + time.perf_counter() - t0, 1)}
        row.update({k: float(np.mean(v)) for k, v in stats_acc.items()})
        stats_acc.clear()
        row.update(evaluate(policy, eval_kwargs, seeds=eval_seeds))
        if cfg.collect_safety:  # the controller as it is used: under the filter
            ev = evaluate(policy, eval_kwargs, seeds=eval_seeds, safety=cfg.collect_safety,
                          extra_keys=("mpc_icbf_triggers",))
            row.update({k.replace("eval_", "evalf_", 1): v for k, v in ev.items()})
        log.append(**row)
        log.plot(["loss", "loss_deriv", "loss_safe", "loss_unsafe", "eval_reach_rate",
                  "eval_collision_avoidance_pct"] + (["loss_filter", "evalf_mpc_icbf_triggers", "evalf_reach_rate"]
                                                     if cfg.collect_safety else []), title=f"ma-icbf, {cfg.agents} agents, {cfg.world}")
        save("last.pt")
        save(f"step_{step_done}.pt")  # every evaluated controller (weights only, ~150 KB): for selection
        if bar is not None:
            bar.write(f"step {step_done}: loss {row.get('loss', float('nan')):.4f} "
                      f"reach {row['eval_reach_rate']:.3f} safe% {row['eval_collision_avoidance_pct']:.1f}")

    bar = None
    iterator = range(start, cfg.steps)
    if progress:
        from tqdm import tqdm

        bar = tqdm(iterator, desc=f"ma-icbf m={cfg.agents} {cfg.world}", unit="step", file=sys.stderr,
                   initial=start, total=cfg.steps, mininterval=2.0)
        iterator = bar
    step_done = start
    if start == 0:
        do_eval()  # the untrained net's row: where the curve starts
    for step in iterator:
        with torch.no_grad():
            u = policy.act(obs) + rng.normal(0.0, 1.0, (sw.n, sw.n_input)) * noise
        o_prev, nb_idx = obs, sw.neighbors()[1]  # the neighbours the observation was written from
        res = base.step_array(u)
        if cfg.collect_safety:  # the neighbours' APPLIED inputs are the filtered ones
            u_app = applied["u"]
            buf.add(obs=o_prev, u_nb=_neighbour_inputs_at(sw, u_app, nb_idx), u_f=u_app,
                    modified=applied["modified"].astype(np.float32))
            stats_acc.setdefault("frac_filter_modified", []).append(float(applied["modified"].mean()))
        else:
            buf.add(obs=o_prev, u_nb=_neighbour_inputs_at(sw, u, nb_idx))
        obs = res.obs
        if res.truncated.all():
            ep = int(rng.integers(1 << 30))
            o, _ = base.reset(seed=ep)
            obs = np.stack([o[a] for a in base.possible_agents])
        step_done = step + 1
        if step % cfg.update_every == 0 and len(buf) >= cfg.batch:
            b = buf.sample(cfg.batch, rng)
            loss, st = icbf_loss(policy.controller, policy.certificate, policy.nominal,
                                 torch.from_numpy(b["obs"]), torch.from_numpy(b["u_nb"]), lay,
                                 policy.A_c, policy.B_c, policy.agent_radius, cfg.loss, gen,
                                 u_filtered=torch.from_numpy(b["u_f"]) if "u_f" in b else None,
                                 modified=torch.from_numpy(b["modified"]) > 0.5 if "modified" in b else None,
                                 progress_gain=policy.progress_gain, progress_speed=policy.progress_speed)
            opt.zero_grad(set_to_none=True)
            loss.backward()
            torch.nn.utils.clip_grad_norm_(policy.parameters(), cfg.grad_clip)
            opt.step()
            for k, v in st.items():
                if math.isfinite(v):
                    stats_acc.setdefault(k, []).append(v)
            if bar is not None and step % 200 == 0:
                bar.set_postfix(loss=f"{st['loss']:.4f}", refresh=False)
        if step_done % cfg.eval_every == 0 or step_done == cfg.steps:
            do_eval()
    if bar is not None:
        bar.close()
    env.close()
    save("final.pt")
    return policy


def _train(cfg: MAICBFConfig, out, resume: bool, progress: bool, command: str | None):
    if cfg.convention is not None and cfg.objective != "es":
        raise ValueError("a learned convention (--convention) is trained by --objective es only: its rule is shared "
                         "by every agent, so its credit is the whole swarm's")
    if cfg.objective == "es":
        from .ma_icbf_es import train_es

        return train_es(cfg, out, resume=resume, progress=progress, command=command)
    if cfg.objective == "filtered-progress":
        from .ma_icbf_progress import train_progress

        return train_progress(cfg, out, resume=resume, progress=progress, command=command)
    return train(cfg, out, resume=resume, progress=progress, command=command)


def train_cli(argv: list[str]) -> int:
    p = base_parser(METHOD, default_steps=70_000, default_agents=16)
    d = MAICBFConfig()
    p.add_argument("--lr", type=positive_float, default=d.lr)
    p.add_argument("--batch", type=positive_int, default=d.batch)
    p.add_argument("--buffer", type=positive_int, default=d.buffer, help="agent samples kept")
    p.add_argument("--update-every", type=positive_int, default=d.update_every, help="env steps per update")
    p.add_argument("--episode-steps", type=positive_int, default=d.episode_steps)
    p.add_argument("--eval-steps", type=positive_int, default=d.eval_steps)
    p.add_argument("--eval-seeds", type=positive_int, default=d.eval_seeds)
    p.add_argument("--explore-noise", type=float, default=d.explore_noise)
    p.add_argument("--hidden", type=positive_int, nargs="+", default=list(d.hidden))
    p.add_argument("--point-hidden", type=positive_int, nargs="+", default=list(d.point_hidden))
    p.add_argument("--deriv-reduction", choices=["mean", "active"], default=d.loss.deriv_reduction)
    p.add_argument("--margin-deriv", type=float, default=d.loss.margin_deriv)
    p.add_argument("--w-deriv", type=float, default=d.loss.w_deriv, help="weight of the derivative hinge")
    p.add_argument("--w-goal", type=float, default=d.loss.w_goal, help="weight of the goal term ||delta/u_max||^2")
    p.add_argument("--w-filter", type=float, default=d.loss.w_filter,
                   help="weight of the filter term (needs --collect-safety)")
    p.add_argument("--w-goal-free", type=float, default=d.loss.w_goal_free,
                   help="extra goal-term weight where the filter let the proposal pass (needs --collect-safety)")
    p.add_argument("--w-progress", type=float, default=d.loss.w_progress,
                   help="weight of the progress term: the learned part must not slow the agent along its route "
                        "where the filter lets the proposal pass")
    p.add_argument("--progress-horizon", type=positive_float, default=d.loss.progress_horizon,
                   help="seconds of constant input over which the progress term measures the velocity change")
    p.add_argument("--filter-mode", choices=["full", "lateral"], default=d.loss.filter_mode,
                   help="filter term on the whole correction, or only on its steering / speeding-up part")
    p.add_argument("--collect-safety", choices=["mpc-icbf", "nn+mpc"], default=None,
                   help="collect with the learned controller + ICBFSafetyWrapper in this mode (filter in the loop)")
    p.add_argument("--area-size", type=positive_float, default=None, help="training world side in metres")
    p.add_argument("--zero-init", action="store_true", help="start the controller at delta = 0 (u = k(x))")
    p.add_argument("--init-certificate", default=None, help="start the certificate from this ma-icbf checkpoint")
    p.add_argument("--init-from", default=None,
                   help="start both networks from this ma-icbf checkpoint (continue a shipped controller)")
    p.add_argument("--objective", choices=["icbf", "filtered-progress", "es"], default=d.objective,
                   help="icbf: the paper's loss (+ options above); filtered-progress: advantage-weighted regression "
                        "on the route progress bought through the safety filter; "
                        "es: evolution strategies on the whole swarm's progress through the filter")
    p.add_argument("--fp-horizon", type=positive_int, default=d.fp_horizon, help="filtered-progress: return horizon (steps)")
    p.add_argument("--fp-lat", type=float, default=d.fp_lat, help="filtered-progress: lateral exploration (m)")
    p.add_argument("--fp-speed", type=positive_float, nargs=2, default=[d.fp_speed_lo, d.fp_speed_hi],
                   help="filtered-progress: exploration cruise-speed range, fraction of k(x)'s")
    p.add_argument("--fp-corr-penalty", type=float, default=d.fp_corr_penalty,
                   help="filtered-progress: metres of progress one unit of filter correction costs")
    p.add_argument("--fp-beta", type=positive_float, default=d.fp_beta, help="filtered-progress: AWR temperature")
    p.add_argument("--fp-fit-steps", type=positive_int, default=d.fp_fit_steps,
                   help="filtered-progress: Adam steps per round")
    p.add_argument("--fp-paired", action="store_true",
                   help="filtered-progress: advantages from mirrored branches of the same swarm instead of a value net")
    p.add_argument("--fp-probe-frac", type=positive_float, default=d.fp_probe_frac,
                   help="filtered-progress --fp-paired: fraction of the agents exploring in each branch pair")
    p.add_argument("--es-params", choices=["last", "head", "all", "convention", "convention+last"],
                   default=d.es_params,
                   help="es: the parameters perturbed (the controller's output layer, head MLP, all; the learned "
                        "convention's, alone or with the output layer)")
    p.add_argument("--convention", choices=list(CONVENTIONS), default=None,
                   help="a learned altitude convention: while in transit k(x) aims at a cruise altitude learned as a "
                        "function of heading above the band of goals (altitude), or over the whole air mixed with the "
                        "agent's own place in the band of goals, the mix fitted too (spread) (needs --objective es)")
    p.add_argument("--convention-harmonics", type=positive_int, default=d.convention_harmonics,
                   help="convention: Fourier harmonics of the heading")
    p.add_argument("--convention-until", type=positive_float, default=d.convention_until,
                   help="convention: cruise while the goal is at least this far away horizontally (metres)")
    p.add_argument("--convention-goal-heading", action="store_true",
                   help="convention: a series on the goal's heading too (the maze's waypoint heading turns at corners)")
    p.add_argument("--es-progress", choices=["route", "horizontal"], default=d.es_progress,
                   help="es: the progress scored: along the route in 3-D (the reach metric's distance), or its "
                        "horizontal part (a climb beside the horizontal travel is not lost progress)")
    p.add_argument("--convention-init-std", type=float, default=d.convention_init_std,
                   help="convention: std of the random start of its coefficients (0: one cruise altitude)")
    p.add_argument("--es-pairs", type=positive_int, default=d.es_pairs, help="es: antithetic pairs per generation")
    p.add_argument("--es-sigma", type=positive_float, default=d.es_sigma, help="es: perturbation scale")
    p.add_argument("--es-lr", type=positive_float, default=d.es_lr, help="es: Adam step size")
    p.add_argument("--es-horizon", type=positive_int, default=d.es_horizon, help="es: steps per candidate episode")
    p.add_argument("--es-seeds", type=positive_int, default=d.es_seeds, help="es: episodes per candidate")
    p.add_argument("--es-w-trigger", type=float, default=d.es_w_trigger,
                   help="es: fitness cost of the filter's trigger rate (progress units)")
    p.add_argument("--es-w-modified", type=float, default=d.es_w_modified,
                   help="es: fitness cost of the fraction of agent-steps whose proposal the filter changed")
    p.add_argument("--es-w-correction", type=float, default=d.es_w_correction,
                   help="es: fitness cost of the filter's mean correction per agent-step")
    p.add_argument("--es-reference", choices=["nominal"], default=None,
                   help="es: charge only the trigger / modified rates above k(x)'s on the same starts")
    p.add_argument("--es-weight-decay", type=float, default=d.es_weight_decay, help="es: pull of theta towards 0")
    a = p.parse_args(argv)
    if a.objective == "es" and min(a.es_w_trigger, a.es_w_modified, a.es_w_correction, a.es_weight_decay) < 0:
        p.error("--es-w-trigger, --es-w-modified, --es-w-correction and --es-weight-decay must be >= 0")
    if a.convention and a.objective != "es":
        p.error("--convention needs --objective es (a shared rule: its credit is the whole swarm's)")
    if a.es_params.startswith("convention") and not a.convention:
        p.error(f"--es-params {a.es_params} needs --convention altitude or spread")
    if a.convention and a.dynamics != "quadrotor":
        p.error(f"--convention {a.convention} needs quadrotor dynamics (3-D agents)")
    if a.convention_init_std < 0:
        p.error("--convention-init-std must be >= 0")
    if a.objective == "filtered-progress":
        if a.fp_probe_frac > 1:
            p.error("--fp-probe-frac must be in (0, 1]")
        if a.fp_lat < 0 or a.fp_corr_penalty < 0:
            p.error("--fp-lat and --fp-corr-penalty must be >= 0")
        if a.fp_speed[0] > a.fp_speed[1]:
            p.error("--fp-speed LO HI needs LO <= HI")
        if a.fp_horizon >= a.episode_steps:
            p.error("--fp-horizon must be shorter than --episode-steps")
    if a.w_filter > 0 and not a.collect_safety:
        p.error("--w-filter > 0 needs --collect-safety (the filter's actions are its target)")
    if a.w_goal_free > 0 and not a.collect_safety:
        p.error("--w-goal-free > 0 needs --collect-safety")
    if a.zero_init and a.init_from and a.objective != "es":
        p.error("--zero-init and --init-from exclude each other (except with --objective es: load, then zero "
                "the controller's last layer)")
    if min(a.w_deriv, a.w_goal, a.w_filter, a.w_goal_free, a.w_progress) < 0:
        p.error("loss weights must be >= 0")
    if a.explore_noise < 0:
        p.error("--explore-noise must be >= 0")
    set_torch_threads(a.threads)
    cfg = MAICBFConfig(agents=a.agents, world=a.world, dynamics=a.dynamics, steps=a.steps, seed=a.seed, lr=a.lr,
                       batch=a.batch, buffer=a.buffer, update_every=a.update_every, episode_steps=a.episode_steps,
                       explore_noise=a.explore_noise,
                       eval_every=a.eval_every or max(1, a.steps // 14), eval_steps=a.eval_steps,
                       eval_seeds=a.eval_seeds, hidden=tuple(a.hidden), point_hidden=tuple(a.point_hidden),
                       area_size=a.area_size, collect_safety=a.collect_safety, zero_init=a.zero_init,
                       init_certificate=a.init_certificate, init_from=a.init_from,
                       loss=ICBFLossConfig(deriv_reduction=a.deriv_reduction, margin_deriv=a.margin_deriv,
                                           w_deriv=a.w_deriv, w_goal=a.w_goal, w_filter=a.w_filter,
                                           w_goal_free=a.w_goal_free, w_progress=a.w_progress,
                                           progress_horizon=a.progress_horizon, filter_mode=a.filter_mode),
                       objective=a.objective, fp_horizon=a.fp_horizon, fp_lat=a.fp_lat, fp_speed_lo=a.fp_speed[0],
                       fp_speed_hi=a.fp_speed[1], fp_corr_penalty=a.fp_corr_penalty, fp_beta=a.fp_beta,
                       fp_fit_steps=a.fp_fit_steps, fp_paired=a.fp_paired, fp_probe_frac=a.fp_probe_frac,
                       es_params=a.es_params, es_pairs=a.es_pairs, es_sigma=a.es_sigma, es_lr=a.es_lr,
                       es_horizon=a.es_horizon, es_seeds=a.es_seeds, es_w_trigger=a.es_w_trigger,
                       es_w_modified=a.es_w_modified, es_reference=a.es_reference,
                       es_weight_decay=a.es_weight_decay, convention=a.convention,
                       convention_harmonics=a.convention_harmonics, convention_until=a.convention_until,
                       convention_init_std=a.convention_init_std,
                       convention_goal_heading=a.convention_goal_heading, es_progress=a.es_progress,
                       es_w_correction=a.es_w_correction)
    command = "maicbf train ma-icbf " + " ".join(shlex.quote(x) for x in argv)
    t0 = time.perf_counter()
    _train(cfg, a.out, resume=a.resume, progress=not a.quiet, command=command)
    print(f"done: {cfg.steps} env steps (this call {time.perf_counter() - t0:.0f} s); wrote {Path(a.out) / 'final.pt'}, "
          f"{Path(a.out) / 'log.csv'}, {Path(a.out) / 'curve.png'}")
    return 0
