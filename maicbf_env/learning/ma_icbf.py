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
import sys
import time
from pathlib import Path

import numpy as np
import torch

from maicbf_env.obs import ObsLayout
from maicbf_env.policies import PolicyBase

from .buffer import RingBuffer
from .checkpoint import (
    CheckpointError,
    check_layout,
    load_checkpoint,
    load_optimizer_state,
    load_state,
    optimizer_state,
    save_checkpoint,
)
from .convention import AltitudeConvention
from .losses import icbf_loss, velocity_gain
from .ma_icbf_config import (
    CONVENTIONS,
    ConventionConfig,
    ESConfig,
    FilteredProgressConfig,
    MAICBFConfig,
    convention_limits,
)
from .nets import CertificateNet, ControllerNet, obs_scale
from .torch_dynamics import TorchNominal, model_matrices
from .training import TrainLog, evaluate

__all__ = [
    "MAICBFConfig",
    "FilteredProgressConfig",
    "ESConfig",
    "ConventionConfig",
    "CONVENTIONS",
    "convention_limits",
    "MAICBFPolicy",
    "train",
    "train_cli",
    "load_policy",
    "CHECKPOINT_DIR",
]

METHOD = "ma-icbf"
CHECKPOINT_DIR = Path(__file__).resolve().parent.parent / "checkpoints"


def _env_kwargs(cfg: MAICBFConfig, n_agents: int | None = None, max_steps: int | None = None) -> dict:
    kw = {
        "n_agents": n_agents or cfg.agents,
        "world": cfg.world,
        "dynamics": cfg.dynamics,
        "max_steps": max_steps or cfg.episode_steps,
    }
    if cfg.area_size is not None:
        kw["area_size"] = cfg.area_size
    return kw


class MAICBFPolicy(PolicyBase):
    """The learned controller u = k(x) + delta(x) as a ``BatchPolicy`` (and its certificate h).

    With a ``cfg.convention.kind`` k(x) tracks the aim of a learned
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
        cv = cfg.convention
        if cv.kind is not None:
            if cv.bounds is None or layout.pos_dim != 3:
                raise ValueError("the altitude convention needs 3-D agents and convention.bounds (lo, hi)")
            if cv.kind == "spread" and cv.band is None:
                raise ValueError("the spread convention needs convention.band (the env's z_band of goal altitudes)")
            lo, hi = cv.bounds
            self.convention = AltitudeConvention(
                lo,
                hi,
                harmonics=int(cv.harmonics),
                until=float(cv.until),
                init_std=float(cv.init_std),
                seed=cfg.seed,
                goal_heading=bool(cv.goal_heading),
                spread_band=cv.band if cv.kind == "spread" else None,
            )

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
            lo, hi = convention_limits(self.cfg.convention.kind, c.z_band, c.arena_height, c.agent_radius)
            self.convention.bounds.copy_(torch.tensor([lo, hi], dtype=torch.float32))
            if self.convention.spread:
                self.convention.band.copy_(torch.tensor([float(v) for v in c.z_band], dtype=torch.float32))
        self._swarm = swarm
        return self

    def _goal_z(self, n: int) -> torch.Tensor:
        if self._swarm is None:
            raise RuntimeError(
                "this ma-icbf controller has a learned altitude convention, which needs each agent's "
                "goal altitude: bind it to its env first (policy.bind(env), or load it with env=...)"
            )
        goals = self._swarm.goals
        if len(goals) != n:
            raise ValueError(
                f"ma-icbf: {n} observations for a bound env of {len(goals)} agents (bind the env "
                f"these observations come from)"
            )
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
            nb = lay.neighbour_block(g)[..., pos] * lay.neighbour_block(o)[..., lay.n_state :]
            grad = grad - nb.sum(1)
        if lay.n_wall_obs:
            wb = lay.wall_block(g)[..., :2] * lay.wall_block(o)[..., 2:]
            grad[:, :2] = grad[:, :2] - wb.sum(1)
        return grad.double().numpy()

    @torch.no_grad()
    def h(self, obs: np.ndarray, u: np.ndarray) -> np.ndarray:
        """The learned certificate h(x, u) per agent (>= 0: certified safe state-input pair)."""
        return (
            self.certificate(
                torch.as_tensor(np.asarray(obs, dtype=np.float32)), torch.as_tensor(np.asarray(u, dtype=np.float32))
            )
            .double()
            .numpy()
        )

    # ------------------------------------------------------------------ checkpoints
    def load_initial_weights(self, zero_last_layer: bool) -> None:
        """A run's starting weights: both networks from ``cfg.init_from``, the certificate from
        ``cfg.init_certificate``, then (``zero_last_layer``) the controller's output layer zeroed, so
        it starts at delta = 0, u = k(x) (on loaded features when ``init_from`` is given)."""
        for src, nets in (
            (self.cfg.init_from, ("controller", "certificate")),
            (self.cfg.init_certificate, ("certificate",)),
        ):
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
        config = {
            "train": self.cfg.as_dict(),
            "layout": self.layout.as_dict(),
            "dynamics": self.dynamics,
            "agent_radius": self.agent_radius,
        }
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
                raise CheckpointError(
                    f"checkpoint {path} was trained on {dynamics!r} dynamics, the env has {swarm.model.name!r}"
                )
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
            raise ValueError(
                "ma-icbf m=64 is not a learned MA-ICBF: its network's output layer is zero and it is "
                "k(x) plus a 10-coefficient altitude rule fitted by evolution strategies. Load that rule "
                f"as nominal[rule=fitted-spread,world={world}] (or the hand rule nominal[rule=spread]); "
                "the learned MA-ICBF ships for m = 4, 8, 16"
            )
        shipped = sorted(CHECKPOINT_DIR.glob(f"{METHOD}_*.pt"))
        cands = [CHECKPOINT_DIR / f"{METHOD}_{world}_m{m}.pt", CHECKPOINT_DIR / f"{METHOD}_maze_m{m}.pt"]
        path = next((p for p in cands if p.is_file() and not p.name.endswith("_m64.pt")), None)
        if path is None:
            raise FileNotFoundError(
                f"no shipped ma-icbf checkpoint for m={m}; shipped: "
                f"{[p.name for p in shipped] or 'none'} (or pass path=...)"
            )
    pol = MAICBFPolicy.from_checkpoint(path, env)
    if pol.convention is not None:
        pol.name = "nominal+fitted-spread" if pol.convention.spread else "nominal+fitted-altitude"
    return pol


# ---------------------------------------------------------------------- training
def _neighbour_inputs(swarm, u: np.ndarray) -> np.ndarray:
    """(N, K, m) inputs applied by each agent's observed neighbours, in the observation's slot order
    (``Swarm.neighbors`` is what the observation was written from); zeros where absent."""
    return _neighbour_inputs_at(swarm, u, swarm.neighbors()[1])


def _neighbour_inputs_at(swarm, u: np.ndarray, idx: np.ndarray) -> np.ndarray:
    """(N, K, m) ``u`` of the neighbours ``idx`` (N, K) (index N where absent -> zeros)."""
    upad = np.concatenate([u, np.zeros((1, u.shape[1]))], 0)
    return upad[np.minimum(idx, swarm.n)].astype(np.float32)


def train(
    cfg: MAICBFConfig, out: str | Path, resume: bool = False, progress: bool = True, command: str | None = None
) -> MAICBFPolicy:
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
            load_optimizer_state(opt, ckpt["state"]["optimizer"])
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
        extra = {
            "step": step_done,
            "wall_s": wall0 + time.perf_counter() - t0,
            "command": command or "",
            "env_steps": step_done,
            "agent_samples": step_done * sw.n,
        }
        state = policy.state()
        if name == "last.pt":
            state["optimizer"] = optimizer_state(opt)
        return save_checkpoint(
            out / name,
            method=METHOD,
            config={
                "train": cfg.as_dict(),
                "layout": lay.as_dict(),
                "dynamics": sw.model.name,
                "agent_radius": policy.agent_radius,
            },
            state=state,
            extra=extra,
        )

    def do_eval() -> None:
        row = {"step": step_done, "wall_s": round(wall0 + time.perf_counter() - t0, 1)}
        row.update({k: float(np.mean(v)) for k, v in stats_acc.items()})
        stats_acc.clear()
        row.update(evaluate(policy, eval_kwargs, seeds=eval_seeds))
        if cfg.collect_safety:  # the controller as it is used: under the filter
            ev = evaluate(
                policy, eval_kwargs, seeds=eval_seeds, safety=cfg.collect_safety, extra_keys=("mpc_icbf_triggers",)
            )
            row.update({k.replace("eval_", "evalf_", 1): v for k, v in ev.items()})
        log.append(**row)
        log.plot(
            ["loss", "loss_deriv", "loss_safe", "loss_unsafe", "eval_reach_rate", "eval_collision_avoidance_pct"]
            + (["loss_filter", "evalf_mpc_icbf_triggers", "evalf_reach_rate"] if cfg.collect_safety else []),
            title=f"ma-icbf, {cfg.agents} agents, {cfg.world}",
        )
        save("last.pt")
        save(f"step_{step_done}.pt")  # every evaluated controller (weights only, ~150 KB): for selection
        if bar is not None:
            bar.write(
                f"step {step_done}: loss {row.get('loss', float('nan')):.4f} "
                f"reach {row['eval_reach_rate']:.3f} safe% {row['eval_collision_avoidance_pct']:.1f}"
            )

    bar = None
    iterator = range(start, cfg.steps)
    if progress:
        from tqdm import tqdm

        bar = tqdm(
            iterator,
            desc=f"ma-icbf m={cfg.agents} {cfg.world}",
            unit="step",
            file=sys.stderr,
            initial=start,
            total=cfg.steps,
            mininterval=2.0,
        )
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
            buf.add(
                obs=o_prev,
                u_nb=_neighbour_inputs_at(sw, u_app, nb_idx),
                u_f=u_app,
                modified=applied["modified"].astype(np.float32),
            )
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
            loss, st = icbf_loss(
                policy.controller,
                policy.certificate,
                policy.nominal,
                torch.from_numpy(b["obs"]),
                torch.from_numpy(b["u_nb"]),
                lay,
                policy.A_c,
                policy.B_c,
                policy.agent_radius,
                cfg.loss,
                gen,
                u_filtered=torch.from_numpy(b["u_f"]) if "u_f" in b else None,
                modified=torch.from_numpy(b["modified"]) > 0.5 if "modified" in b else None,
                progress_gain=policy.progress_gain,
                progress_speed=policy.progress_speed,
            )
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


# the command line lives in ma_icbf_cli.py (re-exported here)
from .ma_icbf_cli import _train, train_cli  # noqa: E402, F401
