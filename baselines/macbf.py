"""MA-CBF (Qin, Zhang, Chen, Chen, Fan, ICLR 2021): decentralized neural barrier certificates learned
jointly with the controller, as the public code (MIT-REALM/macbf, ``drones/``) does it.

* Barrier ``h(x_i, x_j)`` per member (the top-K = 8 sensed neighbours within the observation radius
  1.0 m, and the sensed wall points as static agents): a per-member 1x1 "conv" 64-128-64-1 on the
  relative state, a kind flag and ``d - r``; members beyond the radius are masked to ``h = 0``.
* Controller: per-member 64-128 features, masked max-pool, concatenated with the own error
  ``x - x_ref`` (x_ref: the next waypoint), FC 64-128-64-3, *added* to the reference controller
  ``k(x)`` (the env's saturated LQR, ``model.nominal``).  No input limits: the commands are applied
  and the env counts the violations (the point of the comparison).
* Loss: ``relu(h + 0.05)`` on dangerous members, ``relu(-h + 1e-3)`` on safe ones, the discrete
  derivative condition ``h(s') - h(s) + dt * alpha * h >= 0`` with margins 0.08 / 0 / 0.03 on
  dangerous / safe / medium members (weights 3, 1, 2), and ``min(|u - k|, (u - k)^2)`` on agents
  with only safe members (weight 0.5); total x 10 plus weight decay 1e-8.  ``s'`` is the one-step
  prediction of *all* agents under their current actions (the joint condition of the paper).
* Training: on-policy; gradients accumulated over ``accum_steps`` env steps, then applied to the
  barrier for 10 updates, to the controller for the next 10, and so on.
* Test time: the action is refined by gradient steps (lr 1.0, 40 loops) on
  ``sum_j relu(-(h(s') - h(s) + dt * alpha * h))`` for agents that are not all-safe.

What differs from the public code, and why:
* Distances are scaled to this env (collision 2r = 0.2 m instead of 0.6 m): dangerous below
  0.8/0.6 x 2r, safe beyond 1.0/0.6 x 2r (walls: the same ratios of r).
* Walls enter the barrier as static members (the drone code leaves walls to its Dijkstra reference
  path; our metrics count wall collisions, so the certificate has to see them).
* The one-step prediction uses the env's exact discrete map (``model.A``, ``model.B``) instead of
  forward Euler, and network inputs are divided by fixed per-state scales (metres, the speed and
  tilt envelopes) and the controller's output is in units of the input limits, so that one learning
  rate fits all states.
* The refinement is decentralized: each agent refines its own input with its neighbours' inputs
  held at zero (a BatchPolicy sees observations only); the public evaluation refines all agents
  jointly through the whole swarm's graph.  Each agent keeps the best action it has seen, so
  refinement never increases its violation.
* Training scenes: 16 agents in a 3 m arena (the public Cityscape's encounter density scaled to our
  collision distance), a new scene every 400 steps; one update per ``accum_steps`` = 20 env steps
  at learning rate 1e-3 (public: one per 480-step scene at 1e-4, for 70,000 scenes): see
  ``benchmarks/results/archive/baselines_record.md`` for the budget and the measurements behind each choice.

    maicbf train macbf --world maze --steps 60000 --out runs/macbf_maze
    policy = maicbf_env.policies.load("macbf", world="maze")
"""

from __future__ import annotations

import logging
import math
import sys
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import torch

from maicbf_env.config_cli import (
    add_config_arguments,
    build_config,
    describe,
    from_dict,
    one_of,
    option,
    non_negative_int,
    positive,
    positive_int,
    require,
)
from maicbf_env.dynamics import make_model
from maicbf_env.learning.cbf_common import (
    FlatMembers,
    FlatStep,
    Members,
    check_env_fits,
    checkpoint_note,
    flatten_members,
    frozen,
    load_optimizer_state,
    optimizer_state,
    reference_action,
    refine_sgd,
    scene_neighbour_indices,
    segment_sum,
    shipped_checkpoint,
)
from maicbf_env.learning.checkpoint import CheckpointError, load_checkpoint, load_state, save_checkpoint
from maicbf_env.learning.training import TrainLog, evaluate, run_parser
from maicbf_env.obs import ObsLayout
from maicbf_env.policies import PolicyBase

from .macbf_refine import MacbfObjective
from .macbf_model import BarrierNet, ControllerNet, MacbfModel, macbf_loss  # (moved there)

__all__ = [
    "MacbfConfig",
    "BarrierNet",
    "ControllerNet",
    "MacbfPolicy",
    "macbf_loss",
    "train",
    "load_policy",
    "train_cli",
]

METHOD = "macbf"


WORLDS = ("empty", "maze")
DYNAMICS = ("quadrotor", "double_integrator")
ACTION_UNITS = ("physical", "limits")


@dataclass
class MacbfConfig:
    """Defaults from MIT-REALM/macbf ``drones/config.py`` and ``train.py`` unless noted."""

    # training scene: 16 agents (train.py) in a 3 m arena, the public Cityscape's encounter density
    # scaled to our collision distance (16 agents on a 1 m grid in 8 m with a 0.6 m collision
    # check = 16 agents in 2.7 m at our 0.2 m); 1.8 agents per m^2, 2.8x the evaluation's densest
    n_agents: int = option(16, flag="--agents", help="agents in the training env")
    # training scenes stepped as one batch (maicbf_env.vector_env): each array step gives n_envs
    # snapshots; n_envs = 1 is the single-scene training exactly (checked: weight hash)
    n_envs: int = option(
        1, flag="--envs", help="training scenes stepped as one batch (vector_env); 1 = the single-scene training"
    )
    world: str = option("maze", choices=WORLDS, help="training world")
    dynamics: str = option("quadrotor", choices=DYNAMICS, help="agent model")
    area_size: float = option(3.0, help="training arena side (m)")
    episode_steps: int = option(400, help="a new scene (new encounters) after this many env steps (public: 480)")
    steps: int = option(60_000, help="training env steps (the paper: 70,000 iterations of whole episodes)")
    seed: int = option(0, help="seed of the scenes and the initial weights")
    # sensing (TOP_K = 8, OBS_RADIUS = 1.0)
    obs_radius: float = option(1.0, help="sensing radius of the barrier's and controller's inputs (m)")
    # distances: the code's 0.6 (collision check) : 0.8 (DIST_MIN_THRES) : 1.0 (DIST_SAFE), scaled to 2r
    danger_ratio: float = option(0.8 / 0.6, help="dangerous below this x the collision distance")
    safe_ratio: float = option(1.0 / 0.6, help="safe beyond this x the collision distance")
    # barrier condition and loss (ALPHA_CBF, eps of loss_barrier / loss_derivatives, weights of train.py)
    alpha: float = option(1.0, help="class-K rate of the barrier condition (ALPHA_CBF)")
    eps_danger: float = option(5e-2, help="margin of the barrier loss on dangerous pairs")
    eps_safe: float = option(1e-3, help="margin of the barrier loss on safe pairs")
    eps_deriv: tuple[float, float, float] = option(
        (8e-2, 0.0, 3e-2), metavar=("DANGEROUS", "SAFE", "MEDIUM"), help="margins of the derivative loss"
    )
    weights: tuple[float, ...] = option(
        (1.0, 1.0, 3.0, 1.0, 2.0, 0.5), help="loss weights: dangerous, safe, d_dangerous, d_safe, d_medium, action"
    )
    loss_scale: float = option(10.0, help="the loss's overall scale")
    weight_decay: float = option(1e-8, help="L2 weight penalty")
    # units of the action hinge on u - k(x): "limits" (over the input limits, O(1) as the public
    # code's u is in its own units) or "physical" (weighs it u_limit^2 ~ 1/23 as much); measured
    # both, benchmarks/results/archive/baselines_record.md: "limits" refines to fewer collisions
    action_units: str = option(
        "limits", choices=ACTION_UNITS, help="units of the action hinge u - k(x) (public code: physical)"
    )
    # optimisation (LEARNING_RATE, INNER_LOOPS, the 10/10 alternation of train.py)
    lr: float = option(1e-3, help="Adam step size (public 1e-4 for 70,000 updates; ours has ~3,000)")
    accum_steps: int = option(20, help="array steps of gradient accumulation per update (public INNER_LOOPS = 40)")
    alternate_every: int = option(10, help="updates of one network before switching to the other")
    # test-time refinement (REFINE_LEARNING_RATE, REFINE_LOOPS)
    refine_lr: float = option(1.0, help="step size of the test-time action refinement")
    refine_loops: int = option(40, help="steps of the test-time action refinement")
    # networks (network_cbf, network_action)
    cbf_hidden: tuple[int, ...] = option((64, 128, 64), help="the barrier network's hidden widths")
    action_point_hidden: tuple[int, ...] = option((64, 128), help="the controller's per-neighbour widths")
    action_hidden: tuple[int, ...] = option((64, 128, 64), help="the controller's hidden widths")
    # logging
    log_every: int = option(2000, help="env steps between log rows")
    eval_every: int = option(20_000, help="env steps between evaluations (0: none)")
    eval_agents: int = option(16, help="agents of the periodic evaluation")
    eval_steps: int = option(600, help="steps of the periodic evaluation")

    def __post_init__(self):
        positive_int(
            self,
            "n_agents",
            "n_envs",
            "episode_steps",
            "steps",
            "accum_steps",
            "alternate_every",
            "refine_loops",
            "log_every",
            "eval_agents",
            "eval_steps",
        )
        non_negative_int(self, "eval_every")
        positive(
            self, "area_size", "obs_radius", "danger_ratio", "safe_ratio", "alpha", "lr", "refine_lr", "loss_scale"
        )
        require(
            self.safe_ratio > self.danger_ratio,
            f"{describe(self, 'safe_ratio')} must exceed {describe(self, 'danger_ratio')}",
        )
        one_of(self, "world", WORLDS)
        one_of(self, "dynamics", DYNAMICS)
        one_of(self, "action_units", ACTION_UNITS)
        require(
            len(self.weights) == 6 and len(self.eps_deriv) == 3,
            f"{describe(self, 'weights')} needs 6 numbers and {describe(self, 'eps_deriv')} 3",
        )

    def validate(self) -> "MacbfConfig":
        """Checks it again (a config changed after construction); returns it."""
        self.__post_init__()
        return self

    @classmethod
    def from_dict(cls, d: dict) -> "MacbfConfig":
        return from_dict(cls, d)


# --------------------------------------------------------------------------- policy
class MacbfPolicy(PolicyBase):
    """The trained MA-CBF controller with its test-time refinement, on (N, obs_dim) observations."""

    name = "macbf"

    def __init__(self, net: MacbfModel, refine: bool = True, refine_loops: int | None = None):
        self.net = net.eval()
        self.layout, self.model = net.layout, net.model
        self.refine = bool(refine)
        self.refine_loops = net.cfg.refine_loops if refine_loops is None else int(refine_loops)
        self.last_info: dict = {}

    def violation(self, obs_t: torch.Tensor, m: Members, h: torch.Tensor):
        """Per-agent refinement objective: sum_j relu(-(h(s') - h(s) + dt alpha h)) over present
        members, the neighbours' inputs held at zero (decentralized)."""

        def fn(u: torch.Tensor) -> torch.Tensor:
            deriv, nxt = self.net.derivative(obs_t, m, h, u)
            return torch.relu(-deriv * m.mask).sum(-1)

        return fn

    def flat_violation(self, obs_t: torch.Tensor, fm: FlatMembers, h_flat: torch.Tensor):
        """``violation`` on flat members (the refining agents' present members, P rows): the
        one-step prediction is affine in u_i (``FlatStep``, built once), so each refinement step is
        one barrier pass over P rows and one per-owner sum.  Equal to ``violation`` up to rounding."""
        net = self.net
        step = FlatStep(self.layout, net.A, net.B, self.layout.own_state(obs_t), fm)
        decay = net.model.dt * net.cfg.alpha * h_flat

        def fn(u: torch.Tensor) -> torch.Tensor:
            rel, dist = step(u)
            deriv = net.barrier_flat(rel, dist, fm.is_wall) - h_flat + decay
            return segment_sum(torch.relu(-deriv), fm.owner, fm.n_rows)

        return fn

    def flat_violation_grad(self, obs_t: torch.Tensor, fm: FlatMembers, h_flat: torch.Tensor) -> MacbfObjective:
        """``flat_violation`` with its gradient by an explicit backward pass through the barrier MLP
        (Linear / ReLU layers), the features and the affine one-step prediction: u (R, m) ->
        (violation (R,), d violation / du (R, m)); no autograd graph (``MacbfObjective``)."""
        return MacbfObjective(self.net, obs_t, fm, h_flat)

    def act(self, obs: np.ndarray) -> np.ndarray:
        """Batched over all agents on flat members (no per-agent Python, no N x N object); the
        refinement runs at most ``refine_loops`` gradient steps for the agents not all-safe whose
        condition fails, all together, each on its own input, until every one has met it."""
        obs = np.asarray(obs, dtype=np.float32)
        obs_t = torch.from_numpy(obs)
        u_ref = torch.from_numpy(reference_action(self.model, self.layout, obs).astype(np.float32))
        net = self.net
        with frozen(net), torch.inference_mode():
            m = net.members(obs_t)
            fm = flatten_members(m)
            u = net.action_flat(obs_t, fm, u_ref)
            self.last_info = {"refined_agents": 0, "iterations": 0}
            if not (self.refine and self.refine_loops > 0):
                return u.double().numpy()
            _, safe = net.labels(m)
            active = ~(~m.mask | safe).all(dim=-1)  # MA-CBF refines only when not everything is safe
            rows = torch.nonzero(active).squeeze(-1)
            if len(rows):  # only the agents that refine pay for it
                sub_fm, _ = fm.subset(active)  # their present members, renumbered 0..R-1
                # the barrier only where it is used: the refining agents' members
                h_flat = net.barrier_flat(sub_fm.rel, sub_fm.dist, sub_fm.is_wall)
                objective = MacbfObjective(net, obs_t.index_select(0, rows), sub_fm, h_flat)
                sub, info = refine_sgd(u.index_select(0, rows), objective, self.refine_loops, net.cfg.refine_lr)
                u[rows] = sub
                self.last_info = {k: v for k, v in info.items() if not torch.is_tensor(v)}
        return u.double().numpy()

    def save(self, path) -> Path:
        return _save(path, self.net, extra={})


# --------------------------------------------------------------------------- checkpoints
def _build(cfg: MacbfConfig, layout: ObsLayout, agent_radius: float, dt: float) -> MacbfModel:
    model = make_model(cfg.dynamics, dt=dt)
    return MacbfModel(layout, model, cfg, agent_radius)


def _save(path, net: MacbfModel, extra: dict, optim: dict | None = None) -> Path:
    state = {"cbf": net.cbf.state_dict(), "actor": net.actor.state_dict()}
    if optim:
        state.update(optim)
    return save_checkpoint(
        path,
        method=METHOD,
        config=asdict(net.cfg),
        state=state,
        extra={"layout": net.layout.as_dict(), "agent_radius": net.geo.agent_radius, "dt": net.model.dt, **extra},
    )


def _load_net(path) -> tuple[MacbfModel, dict]:
    ckpt = load_checkpoint(path, method=METHOD)
    extra = ckpt["extra"]
    try:
        cfg = MacbfConfig.from_dict(ckpt["config"]).validate()
        layout = ObsLayout(**extra["layout"])
        net = _build(cfg, layout, float(extra["agent_radius"]), float(extra["dt"]))
    except (KeyError, TypeError, ValueError) as err:
        raise CheckpointError(f"checkpoint {path} has an unusable config: {err}") from None
    load_state(net.cbf, ckpt["state"].get("cbf"), path, "cbf")
    load_state(net.actor, ckpt["state"].get("actor"), path, "actor")
    return net, ckpt


def load_policy(
    env=None, *, world: str = "maze", path=None, refine: bool = True, refine_loops: int | None = None
) -> MacbfPolicy:
    """The shipped MA-CBF policy for ``world`` (or the checkpoint at ``path``); ``env`` is checked
    to have the observation layout, dynamics and time step the checkpoint was trained on."""
    shipped = path is None
    path = Path(path) if path is not None else shipped_checkpoint(METHOD, world)
    net, ckpt = _load_net(path)
    if env is not None:
        check_env_fits(path, ckpt["extra"], env, net.cfg.dynamics, net.model.dt)
    pol = MacbfPolicy(net, refine=refine, refine_loops=refine_loops)
    # which file serves this world, and why (the maze checkpoint may serve the empty world)
    pol.checkpoint = path
    pol.checkpoint_note = checkpoint_note(METHOD, world if shipped else None, path, net.cfg.world)
    logging.getLogger(__name__).info(pol.checkpoint_note)
    return pol


# --------------------------------------------------------------------------- training
def train(
    config: MacbfConfig,
    out: str | Path = "runs/macbf",
    resume: bool = False,
    progress: bool = True,
    threads: int = 1,
    command: str | None = None,
) -> Path:
    """Train MA-CBF on-policy (gradient accumulation over ``accum_steps`` array steps of the
    ``n_envs`` scenes of one ``vector_env``, alternating barrier / controller updates); writes
    OUT/last.pt (resumable), OUT/final.pt (weights only), OUT/log.csv and OUT/curve.png.  ``steps``
    counts scene steps (one array step = n_envs of them).  Returns the path of final.pt."""
    cfg = config.validate()
    torch.set_num_threads(int(threads))
    torch.manual_seed(cfg.seed)
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    from maicbf_env.vector_env import vector_env

    E, N = cfg.n_envs, cfg.n_agents
    env = vector_env(
        E,
        n_agents=N,
        world=cfg.world,
        dynamics=cfg.dynamics,
        area_size=cfg.area_size,
        max_steps=cfg.episode_steps,
        autoreset=False,
    )
    swarm = env.unwrapped.swarm  # VectorSwarm: (E N, ...) rows; E = 1 steps the Swarm itself
    net = _build(cfg, swarm.layout, swarm.config.agent_radius, swarm.model.dt)
    opt_h = torch.optim.Adam(net.cbf.parameters(), lr=cfg.lr)
    opt_a = torch.optim.Adam(net.actor.parameters(), lr=cfg.lr)
    step, update, episode = 0, 0, 0
    log = TrainLog(out, resume=resume)
    if resume and (out / "last.pt").is_file():
        ck = load_checkpoint(out / "last.pt", method=METHOD)
        load_state(net.cbf, ck["state"]["cbf"], out / "last.pt", "cbf")
        load_state(net.actor, ck["state"]["actor"], out / "last.pt", "actor")
        load_optimizer_state(opt_h, ck["state"].get("opt_h", {}))
        load_optimizer_state(opt_a, ck["state"].get("opt_a", {}))
        step, update, episode = (int(ck["extra"][k]) for k in ("step", "update", "episode"))

    def reset_scenes():  # scene k of this batch of episodes: the (episode + k)-th training seed
        return swarm.reset(seed=[cfg.seed * 100_003 + episode + k for k in range(E)])[0]

    obs = reset_scenes()
    ep_t = 0
    window: dict[str, list[float]] = {}
    collided = np.zeros(E * N, bool)
    t0 = time.perf_counter()
    wall_before = float(log.rows[-1]["wall_s"]) if log.rows and "wall_s" in log.rows[-1] else 0.0
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=cfg.steps, initial=step, desc="macbf", unit="step", file=sys.stderr, smoothing=0.05)
    next_log = (step // cfg.log_every + 1) * cfg.log_every
    next_eval = (step // cfg.eval_every + 1) * cfg.eval_every if cfg.eval_every else None
    net.train()
    while step < cfg.steps:
        # Roll the current controller for accum_steps steps, then one loss on the batch of those
        # snapshots: with the weights fixed in between, exactly the gradient the public code
        # accumulates step by step (and ~10x cheaper in torch op overhead).
        b_obs, b_idx, b_ref = [], [], []
        for _ in range(cfg.accum_steps):
            idx = scene_neighbour_indices(swarm)  # (E, N, K), scene-local
            u_ref = reference_action(net.model, net.layout, obs).astype(np.float32)
            with torch.no_grad():
                o_t = torch.from_numpy(obs)
                u = net.action(o_t, net.members(o_t), torch.from_numpy(u_ref))
            b_obs.append(obs.reshape(E, N, -1))
            b_idx.append(idx)
            b_ref.append(u_ref.reshape(E, N, -1))
            res = swarm.step(u.double().numpy())
            collided |= res.info["collision_agent"] | res.info["collision_wall"]
            obs = res.obs
            step += E
            ep_t += 1
            if ep_t >= cfg.episode_steps:
                window.setdefault("episode_safe_rate", []).append(1.0 - collided.mean())
                window.setdefault("episode_reach_rate", []).append(float(res.info["reached"].mean()))
                episode += E
                obs = reset_scenes()
                collided[:] = False
                ep_t = 0
        opt_h.zero_grad(set_to_none=True)
        opt_a.zero_grad(set_to_none=True)
        # (accum_steps E) whole-scene snapshots, time-major
        loss, stats = macbf_loss(
            net,
            torch.from_numpy(np.concatenate(b_obs)),
            torch.from_numpy(np.concatenate(b_idx)),
            torch.from_numpy(np.concatenate(b_ref)),
        )
        loss.backward()
        for k, v in stats.items():
            if not math.isnan(v):
                window.setdefault(k, []).append(v)
        # alternate: 10 updates of the barrier, then 10 of the controller (train.py: istep // 10 % 2)
        (opt_h if (update // cfg.alternate_every) % 2 == 0 else opt_a).step()
        update += 1
        if bar is not None:
            bar.update(cfg.accum_steps * E)
        if step >= next_log or step >= cfg.steps:
            row = {
                "step": step,
                "update": update,
                "episode": episode,
                "wall_s": round(wall_before + time.perf_counter() - t0, 1),
            }
            row.update({k: float(np.mean(v)) for k, v in window.items()})
            if next_eval is not None and step >= next_eval:
                pol = MacbfPolicy(net, refine=True)
                row.update(
                    evaluate(
                        pol,
                        {
                            "n_agents": cfg.eval_agents,
                            "world": cfg.world,
                            "dynamics": cfg.dynamics,
                            "max_steps": cfg.eval_steps,
                        },
                        seeds=[10_000],
                    )
                )
                net.train()
                next_eval += cfg.eval_every
            log.append(**row)
            log.plot(
                [
                    "loss",
                    "acc_dang",
                    "acc_safe",
                    "acc_deriv",
                    "l_action",
                    "eval_collision_avoidance_pct",
                    "eval_reach_rate",
                ],
                title="MA-CBF training",
            )
            window = {}
            next_log += cfg.log_every
            _save(
                out / "last.pt",
                net,
                extra={"step": step, "update": update, "episode": episode},
                optim={"opt_h": optimizer_state(opt_h), "opt_a": optimizer_state(opt_a)},
            )
            if bar is not None:
                bar.set_postfix(loss=f"{row.get('loss', float('nan')):.3f}", acc_d=f"{row.get('acc_deriv', 0):.2f}")
    if bar is not None:
        bar.close()
    env.close()
    return _save(
        out / "final.pt",
        net,
        extra={
            "command": command or "",
            "step": step,
            "update": update,
            "episode": episode,
            "wall_s": round(wall_before + time.perf_counter() - t0, 1),
        },
    )


def parser():
    p = run_parser(METHOD, "train MA-CBF on maicbf_env")
    add_config_arguments(p, MacbfConfig)
    return p


def train_cli(argv: list[str] | None = None) -> int:
    """``maicbf train macbf ...``: every option a field of ``MacbfConfig``."""
    argv = sys.argv[1:] if argv is None else list(argv)
    p = parser()
    a = p.parse_args(argv)
    cfg = build_config(MacbfConfig, a, p)
    path = train(
        cfg,
        out=a.out,
        resume=a.resume,
        progress=not a.quiet,
        threads=a.threads,
        command=" ".join(["maicbf", "train", METHOD, *argv]),
    )
    print(f"macbf: wrote {path} (log {Path(a.out) / 'log.csv'}, curve {Path(a.out) / 'curve.png'})")
    return 0


if __name__ == "__main__":
    raise SystemExit(train_cli(sys.argv[1:]))
