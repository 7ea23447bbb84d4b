"""``pic-residual``: this project's PIC variant (not PIC as published: that is ``baselines/pic.py``).
Its shipped ``pic-residual_<world>.pt`` (``policies.load("pic-residual", world=...)``) put the
actor's output on top of k(x)'s velocity reference: with a zero output it flies k(x).  What it is:

* **Actor** (deterministic, parameter-shared by all agents): an MLP on the agent's LOCAL observation
  only (two hidden layers of 128, as PIC's ``Actor``) with a ``tanh`` output.  By default
  (``action="velocity"``) that output is a velocity reference of up to 3x the 0.2 m/s speed
  envelope, turned into tilt-rate / vertical inputs by the model's own velocity loop and clipped to
  the env's action Box (+-3x the input limits): ``act`` returns physical inputs.  PIC never sees
  the input limits: violating them is expected and measured.  ``action="direct"`` (tanh x Box, PIC's
  plain actor) and ``"residual"`` (k(x) + tanh x Box) are kept; why velocity: ``PICConfig.action``.
  Because the actor reads only the env's fixed-size local observation (top-K neighbours, nearest
  walls), a policy trained with 8 agents acts at 1024.
* **Critic** (training only): PIC's graph-convolution critic Q(s, a_1..a_N).  One node per agent,
  node features = the agent's part of the global state ``env.state()`` (its full state and its goal,
  positions over the world side) + its local-observation features (PIC's code feeds each agent's
  observation to the critic) + its action (+ that action along / across the waypoint direction).
  Two GCN layers on the FULLY CONNECTED graph of the trained N agents (PIC's ``adj = (1 - I) / N``;
  each layer ``relu(adj W x) + relu(V x)``, as ``GraphNet`` in IouJenLiu/PIC, without its extra
  ``/ N``), mean pooling over agents (PIC's ``gcn_mean``; ``max`` selectable), hidden 128, and a
  linear Q head: per agent on [its node embedding, the pool] by default, on the pool alone for
  PIC's team critic (``critic_readout="team"``).  Its input size is fixed by the trained N; it is
  not saved in the shipped checkpoint and never used at evaluation.
* **MADDPG training**: replay buffer, target actor and critic with soft updates (tau), Gaussian
  exploration noise, grad-norm clip 0.5, a small penalty on the actor's pre-activation (PIC's
  ``1e-3 * logit**2``), linear learning-rate decay over the second half of training (PIC's
  ``lambda1``).  Q_i is learned on agent i's own reward (the team readout: on the mean of the
  agents' rewards, as PIC's shared-reward tasks); the actor ascends the mean of the Q_i.  Differences from the PIC code: the TD target uses the target actor
  (MADDPG; PIC's code uses the online one), no terminal masks (every episode ends by time limit, so
  we bootstrap through it), and the defaults marked "ours" below.

The defaults below are PIC's (and ours where marked); the shipped checkpoints were
trained with the overrides in benchmarks/results/archive/baselines_record.md: ``action="velocity_residual"`` (k(x)'s velocity
reference + the actor's residual), TD3+BC's normalized actor loss (``q_weight=2.5, action_reg=1``),
actor lr 1e-5, a smaller batch and a critic warm-up; every unregularized run collapsed into one
agent-constant drift (the diagnosis: benchmarks/results/archive/baselines_record.md, ``scripts/diagnostics/pic_diagnose.py``).

    from maicbf_env.baselines.pic_residual import PICConfig, train, load_policy
    ckpt = train(PICConfig(n_agents=8, world="maze", total_steps=22_000, batch_size=256, actor_lr=1e-5,
                           action="velocity_residual", residual_scale=0.5, q_weight=2.5, action_reg=1.0))
    policy = load_policy(world="maze")                     # the shipped checkpoint
    maicbf train pic-residual --agents 8 --world maze --steps 22000 --action velocity_residual --residual-scale 0.5
        #   --q-weight 2.5 --action-reg 1.0 --actor-lr 1e-5 ... --out runs/pic-residual_maze   # --resume, --ship
"""

from __future__ import annotations

import json
import os
import shlex
import sys
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import torch

from maicbf_env.config_cli import (
    add_config_arguments,
    build_config,
    describe,
    in_range,
    non_negative,
    non_negative_int,
    one_of,
    option,
    positive,
    positive_int,
    require,
)
from maicbf_env.learning.checkpoint import CheckpointError, check_layout, load_checkpoint, load_state, save_checkpoint
from maicbf_env.learning.training import run_parser
from maicbf_env.obs import ObsLayout
from maicbf_env.policies import PolicyBase

from .pic_residual_nets import ObsFeatures, PICActor, PICCritic, nominal_velocity

__all__ = [
    "PICConfig",
    "PICActor",
    "PICCritic",
    "PICPolicy",
    "ObsFeatures",
    "load_policy",
    "load",
    "train_cli",
    "parser",
    "CHECKPOINT_DIR",
]

METHOD = "pic-residual"
CHECKPOINT_DIR = Path(__file__).resolve().parent.parent / "maicbf_env" / "checkpoints"
if not CHECKPOINT_DIR.is_dir():  # installed non-editable: baselines/ lives inside the package
    CHECKPOINT_DIR = Path(__file__).resolve().parent.parent / "checkpoints"


WORLDS = ("empty", "maze")
DYNAMICS = ("quadrotor", "double_integrator")
ACTION_MODES = ("velocity", "direct", "residual", "velocity_residual")
VELOCITY_MODES = ("velocity", "velocity_residual")  # the actor's output is a velocity reference
RESIDUAL_MODES = ("residual", "velocity_residual")  # ... added to k(x)'s (the critic judges the sum)


@dataclass
class PICConfig:
    # --- environment (ours: what the training env is)
    n_agents: int = option(
        8, flag="--agents", help="agents in the training env (>= 2: the critic is a graph over agents)"
    )
    world: str = option("maze", choices=WORLDS, help="training world")
    dynamics: str = option("quadrotor", choices=DYNAMICS, help="agent model")
    # short training episodes (ours; a 10 m world takes 1000-2000 steps to cross)
    max_steps: int = option(300, help="training episode length")
    # env steps (each is one step of all N agents of one scene)
    total_steps: int = option(60_000, flag="--steps", help="training env steps")
    seed: int = option(0, help="seed of the scenes, the initial weights and the noise")
    # scenes collected side by side, as one vector_env batch (each batch step is n_envs env steps;
    # every scene's decisions go to the replay buffer).  1: one env, as PIC's own code runs
    n_envs: int = option(
        1, help="scenes collected side by side as one vector_env batch (each batch step: n-envs env steps)"
    )
    # --- PIC defaults (IouJenLiu/PIC maddpg/main_vec.py) unless marked "ours"
    gamma: float = option(0.95, help="discount per decision")
    tau: float = option(0.01, help="Polyak rate of the target networks")
    hidden: int = option(128, help="hidden width of actor and critic")
    actor_lr: float = option(1e-2, help="Adam step size of the actor")
    critic_lr: float = option(1e-2, help="Adam step size of the critic")
    batch_size: int = option(1024, help="decisions per update")
    # decisions; allocated as min(buffer_size, what total_steps makes)
    buffer_size: int = option(1_000_000, help="decisions kept (allocated as min(buffer-size, what --steps makes))")
    # env steps between update rounds (steps_per_actor/critic_update)
    update_every: int = option(100, help="env steps between update rounds")
    # updates_per_step
    actor_updates: int = option(8, flag="--updates", help="actor updates per round")
    # critic_updates_per_step
    critic_updates: int = option(8, help="critic updates per round")
    # exploration: PIC's scale 0.3 (of the action range), white Gaussian rather than OU (correlated
    # noise on "direct" tilt-rate actions integrates into metres-per-second drifts)
    noise_scale: float = option(0.3, flag="--noise", help="Gaussian exploration noise std (x Box half-width)")
    grad_clip: float = option(0.5, help="gradient-norm clip of actor and critic")
    # penalty on the actor's pre-tanh output
    action_reg: float = option(
        1e-3,
        help="penalty on the actor's pre-tanh output squared (PIC: 1e-3); with a residual "
        "mode it keeps the residual small unless the critic's gradient says "
        "otherwise",
    )
    # gcn_mean (PIC also has gcn_max, its README's command; max can't add up a team's rewards)
    pool: str = option("mean", choices=("max", "mean"), help="the critic's pooling over agents")
    # ours: "agent" reads Q_i out of agent i's node embedding + the pool and learns it on agent i's
    # own reward (MADDPG's per-agent critics); "team" (PIC's cooperative critic, team-mean reward)
    # left each agent's action-gradient 1/N of the signal and it collapsed here (benchmarks/results/archive/baselines_record.md)
    critic_readout: str = option(
        "agent",
        choices=("agent", "team"),
        help="agent: Q_i from agent i's node and the pool, on its own reward; team: PIC's team critic",
    )
    # linear to 0 over the second half of training (PIC lambda1)
    lr_decay: bool = option(True, help="learning rates linear to 0 over the second half of training (PIC's lambda1)")
    # ours: critic warm-up.  The actor's updates start after this many env steps, once the critic
    # has fitted Q of the near-k(x) behaviour; earlier, its action-gradient is noise that Adam turns
    # into a saturated residual within ~150 updates (measured: benchmarks/results/archive/baselines_record.md)
    actor_delay: int = option(0, help="env steps of critic-only updates first")
    # ours: "joint" = every agent's action from the actor in the actor's update (PIC's
    # code, the mean of the Q_i); "own" = MADDPG's per-agent update: in each sample one agent's
    # action comes from the actor, the others' stay the buffer's, and the loss is that agent's -Q_k.
    # With "joint" the gradient reaching every agent through the critic's pool over agents is the
    # same for all of them, and the actor learned one agent-constant drift (benchmarks/results/archive/baselines_record.md)
    actor_update: str = option(
        "joint",
        choices=("joint", "own"),
        help="joint: all agents' actions from the actor (PIC); own: one agent's per sample (MADDPG)",
    )
    # ours: > 0 makes the actor's loss -q_weight * Q / mean|Q| + action_reg * logit^2
    # (TD3+BC's normalization, Fujimoto & Gu 2021, with its alpha 2.5), so with a residual mode and
    # action_reg ~1 the residual leaves k(x) only as far as the critic's gradient, in units of its
    # own scale, pays for.  0: PIC's plain -Q.  Why: every unregularized run here learned one
    # agent-constant drift within ~2000 env steps of actor training (benchmarks/results/archive/baselines_record.md)
    q_weight: float = option(
        0.0, help="> 0: actor loss -q_weight * Q / mean|Q| + action_reg * logit^2 (TD3+BC; 0: PIC's -Q)"
    )
    # --- ours: observation scaling and evaluation
    # What the actor's output means (ours; benchmarks/results/archive/baselines_record.md has the measurements behind it):
    #   "velocity": a velocity reference, tanh * v_scale * the 0.2 m/s speed envelope, tracked by the
    #       model's own velocity loop (velocity_command: LQR gains on velocity and tilt), the result
    #       clipped to the action Box.  MPE, where PIC was made, has damped point masses whose
    #       actions act like velocities; this quadrotor is jerk-controlled (tilt-rate inputs, no
    #       drag), and raw commands integrate three times.
    #   "direct": tanh * the Box half-width (PIC's plain actor): training diverged here (agents
    #       leaving at metres per second, train return -800 per 200-step episode by 2000 steps).
    #   "residual": k(x) (saturated LQR to the waypoint) + residual_scale * tanh * Box: the critic's
    #       action-gradient pushed every agent the same way (a saturated constant residual) and
    #       the return collapsed once the actor trained.
    #   "velocity_residual": the velocity reference is k(x)'s own (the velocity that the
    #       saturated LQR to the waypoint tracks, so a zero output IS k(x)) + residual_scale * tanh *
    #       v_scale * envelope, the sum clipped to +-v_scale * envelope.  "velocity" starts from zero
    #       velocity (hovering), and its warm-up data (hover + noise) taught the critic the
    #       penalties of noise-driven drift into walls, not progress (measured: benchmarks/results/archive/baselines_record.md).
    action: str = option("velocity", choices=ACTION_MODES, help="what the actor's output means (PICConfig.action)")
    # ours: the actor decides every `action_repeat` env steps (0.5 s) and its command is held in
    # between (the velocity loop still runs every step).  At dt = 0.05 s one step of a command
    # barely moves this craft, so the critic's action-gradient was noise that Adam turned into a
    # saturated constant action (every mode collapsed once the actor trained, benchmarks/results/archive/baselines_record.md);
    # action repeat is the usual cure for DDPG on small-dt control.  gamma is per decision.
    action_repeat: int = option(10, help="env steps each decision is held")
    # velocity references up to 3x the speed envelope (as the Box is 3x the limits)
    v_scale: float = option(3.0, help="velocity references up to this x the speed envelope")
    # "residual": its range, in Box half-widths ("velocity_residual": in v_scale x envelope)
    residual_scale: float = option(1.0, help="range of the actor's residual, in action-Box half-widths")
    # goal / waypoint vectors: norm clipped to this (m), then divided by it
    goal_clip: float = option(2.0, help="goal / waypoint vectors: norm clipped to this (m), then divided by it")
    # env steps between evaluations (0: total_steps / 20)
    eval_every: int = option(0, help="env steps between evaluations (0: a 20th of --steps)")
    # ship the actor of the best evaluation return (PIC's agents_best.ckpt) instead of the last one.
    # Off: here the best return was the untrained, hovering actor (before the actor's updates began)
    keep_best: bool = option(
        False, help="final checkpoint = the actor of the best evaluation return (default: the last)"
    )
    eval_seeds: tuple[int, ...] = option(
        (1000, 1001), help="seeds of the periodic evaluation (8 agents, max-steps long)"
    )
    # ours: also write the actor of every evaluation as OUT/snapshots/pic-residual_<world>_<step>.pt (a policy
    # checkpoint, ~120 KB), so the shipped one can be chosen afterwards on held-out seeds
    snapshots: bool = option(
        False, help="also save the actor at every evaluation in OUT/snapshots/ (to select on held-out seeds)"
    )
    out: str = option("runs/pic", cli=False, help="folder of the run (the command line's --out)")
    # ours: the training env's penalty per agent-step in collision (the env's own is 1; evaluation and
    # the logged eval_return use the env's).  At 1 a maze corner cut through a wall pays for itself
    # in progress; see benchmarks/results/archive/baselines_record.md ("Training reward and schedules")
    train_collision_penalty: float = option(
        1.0,
        flag="--collision-penalty",
        help="training-only penalty per agent-step in collision (the env's is 1; evaluation uses the env's)",
    )
    # ours: the penalty applies this many metres outside a collision too
    collision_margin: float = option(
        0.0, help="training-only: metres outside a collision where the collision penalty already applies"
    )
    # ours: progress capped at the distance flown (maicbf_env/learning/train_reward.py)
    cap_progress: bool = option(
        False, help="training-only: progress reward capped at the distance flown (no reward for wall tunnelling)"
    )

    def __post_init__(self):
        one_of(self, "world", WORLDS)
        one_of(self, "dynamics", DYNAMICS)
        one_of(self, "action", ACTION_MODES)
        one_of(self, "critic_readout", ("agent", "team"))
        one_of(self, "actor_update", ("joint", "own"))
        one_of(self, "pool", ("max", "mean"))
        positive_int(
            self,
            "n_agents",
            "max_steps",
            "total_steps",
            "hidden",
            "batch_size",
            "buffer_size",
            "update_every",
            "actor_updates",
            "critic_updates",
            "action_repeat",
            "n_envs",
        )
        require(
            self.n_agents >= 2,
            f"PIC's critic is a graph over agents: {describe(self, 'n_agents')} must be >= 2, got {self.n_agents!r}",
        )
        positive(self, "tau", "actor_lr", "critic_lr", "grad_clip", "goal_clip", "residual_scale", "v_scale")
        in_range(self, "gamma", 0.0, 1.0, hi_open=True)
        non_negative(self, "noise_scale", "action_reg", "q_weight", "train_collision_penalty", "collision_margin")
        non_negative_int(self, "actor_delay", "eval_every")
        for name in ("lr_decay", "keep_best", "snapshots", "cap_progress"):
            one_of(self, name, (False, True))
        self.eval_seeds = tuple(int(s) for s in self.eval_seeds)

    def env_kwargs(self, **over) -> dict:
        kw = {"n_agents": self.n_agents, "world": self.world, "dynamics": self.dynamics, "max_steps": self.max_steps}
        kw.update(over)
        return kw


class PICPolicy(PolicyBase):
    """The trained actor as a ``BatchPolicy``: (N, obs_dim) -> (N, m) physical units."""

    name = METHOD

    def __init__(
        self,
        actor: PICActor,
        act_high: np.ndarray,
        mode: str = "direct",
        model=None,
        residual_scale: float = 1.0,
        v_max: float = 0.0,
        repeat: int = 1,
        source: str = "",
    ):
        if mode != "direct" and model is None:
            raise ValueError(f"PIC action mode {mode!r} needs the dynamics model")
        self.actor = actor.eval()
        self.act_high = np.asarray(act_high, dtype=float)
        self.layout = actor.features.layout
        self.mode, self.model = mode, model
        self.residual_scale, self.v_max = float(residual_scale), float(v_max)
        self.repeat = int(repeat)
        self.source = source
        self._held, self._t = None, 0

    def reset(self, n_agents: int, seed: int | None = None) -> None:
        self._held, self._t = None, 0  # a new episode decides at its first step

    def nominal(self, obs: np.ndarray) -> np.ndarray:
        """k(x) in critic units: / Box half-width ("residual"), its velocity reference / v_max
        ("velocity_residual"); zeros otherwise."""
        if self.mode not in RESIDUAL_MODES:
            return np.zeros((len(obs), len(self.act_high)))
        x = self.layout.own_state(obs).astype(float)
        u_nom = self.model.nominal(-self.layout.waypoint_rel(obs).astype(float), x)
        if self.mode == "residual":
            return u_nom / self.act_high
        return np.clip(nominal_velocity(self.model, u_nom, x) / self.v_max, -1.0, 1.0)

    def critic_action(self, obs: np.ndarray) -> np.ndarray:
        """The action the critic judges, in [-1, 1] (the actor's output; k(x) + it for "residual")."""
        obs = np.asarray(obs, dtype=np.float32)
        if obs.ndim != 2 or obs.shape[1] != self.layout.dim:
            raise ValueError(f"PIC acts on (N, {self.layout.dim}) observations, got shape {obs.shape}")
        with torch.no_grad():
            a = self.actor(torch.from_numpy(obs)).double().numpy()
        if self.mode in RESIDUAL_MODES:
            return np.clip(self.nominal(obs) + self.residual_scale * a, -1.0, 1.0)
        return a

    def to_input(self, obs: np.ndarray, a: np.ndarray) -> np.ndarray:
        """Critic-space action -> physical input in the action Box."""
        if self.mode in VELOCITY_MODES:
            x = self.layout.own_state(np.asarray(obs)).astype(float)
            return np.clip(self.model.velocity_command(a * self.v_max, x), -self.act_high, self.act_high)
        return a * self.act_high

    def act(self, obs: np.ndarray) -> np.ndarray:
        obs = np.asarray(obs, dtype=np.float32)
        if obs.ndim != 2 or obs.shape[1] != self.layout.dim:
            raise ValueError(f"PIC acts on (N, {self.layout.dim}) observations, got shape {obs.shape}")
        # decide every `repeat` steps and hold the decision (the inner loop runs every step)
        if self._held is None or self._t % self.repeat == 0 or len(self._held) != len(obs):
            self._held, self._t = self.critic_action(obs), 0
        self._t += 1
        return self.to_input(obs, self._held)

    def meta(self) -> dict:
        f = self.actor.features
        model = None
        if self.model is not None:  # what rebuilds the same inner loop at load time
            model = {
                "dynamics": "quadrotor" if type(self.model).__name__ == "QuadrotorModel" else "double_integrator",
                "dt": float(self.model.dt),
                "u_limit": [float(v) for v in self.model.u_limit],
            }
        return {
            "layout": f.layout.as_dict(),
            "hidden": self.actor.net[0].out_features,
            "m": self.actor.net[-1].out_features,
            "goal_clip": f.goal_clip,
            "nb_scale": f.nb_scale,
            "wall_scale": f.wall_scale,
            "act_high": [float(v) for v in self.act_high],
            "mode": self.mode,
            "model": model,
            "residual_scale": self.residual_scale,
            "v_max": self.v_max,
            "repeat": self.repeat,
        }

    def save(self, path) -> Path:
        return save_checkpoint(
            path, method=METHOD, config={"actor": self.meta()}, state={"actor": self.actor.state_dict()}
        )


def _build_model(meta: dict):
    res = meta.get("model")
    if res is None:
        return None
    from maicbf_env.dynamics import make_model

    model = make_model(res["dynamics"], dt=float(res["dt"]))
    if not np.allclose(model.u_limit, res["u_limit"]):
        raise CheckpointError(
            f"the checkpoint's inner loop had input limits {res['u_limit']}, "
            f"the default {res['dynamics']} model has {list(map(float, model.u_limit))}"
        )
    return model


def _build_actor(meta: dict) -> PICActor:
    layout = ObsLayout(**meta["layout"])
    return PICActor(
        ObsFeatures(layout, meta["goal_clip"], meta["nb_scale"], meta["wall_scale"]),
        int(meta["m"]),
        int(meta["hidden"]),
    )


def load_policy(env=None, *, world: str = "maze", path=None, dynamics: str = "quadrotor", **kw) -> PICPolicy:
    """The shipped PIC policy of ``world`` (``maicbf_env/checkpoints/pic-residual_<world>.pt``) or ``path``.

    With ``env``, checks that its observation layout and action Box are the ones trained on."""
    if kw:
        raise TypeError(f"load_policy('pic-residual') got unexpected options {sorted(kw)}")
    if path is None:
        if world not in ("empty", "maze"):
            raise ValueError(f"world must be 'empty' or 'maze', got {world!r}")
        suffix = "" if dynamics == "quadrotor" else f"_{dynamics}"
        path = CHECKPOINT_DIR / f"pic-residual_{world}{suffix}.pt"
        if not path.is_file():
            raise FileNotFoundError(
                f"no shipped PIC checkpoint {path}; train one with "
                f"`maicbf train pic-residual --world {world} --dynamics {dynamics}` and pass path="
            )
    ckpt = load_checkpoint(path, method=METHOD)
    meta = ckpt["config"].get("actor")
    if not isinstance(meta, dict):
        raise CheckpointError(f"checkpoint {path} has no PIC actor description")
    try:
        actor = _build_actor(meta)
        model = _build_model(meta)
    except (KeyError, TypeError, ValueError) as err:
        raise CheckpointError(f"checkpoint {path} has an unusable PIC actor description: {err}") from None
    load_state(actor, ckpt["state"].get("actor"), path, "actor")
    if env is not None:
        swarm = env.unwrapped.swarm
        check_layout(path, meta["layout"], swarm.layout)
        high = swarm.action_bounds()[1]
        if not np.allclose(high, meta["act_high"], rtol=1e-5):
            raise CheckpointError(
                f"checkpoint {path} was trained with action bounds +-{meta['act_high']}, "
                f"the env has +-{list(map(float, high))}"
            )
        if meta.get("model") and not np.isclose(swarm.model.dt, meta["model"]["dt"]):
            raise CheckpointError(
                f"checkpoint {path} was trained with dt={meta['model']['dt']}, the env has dt={swarm.model.dt}"
            )
        model = swarm.model if meta.get("model") else None  # the env's own model
    return PICPolicy(
        actor,
        np.asarray(meta["act_high"]),
        mode=meta.get("mode", "direct"),
        model=model,
        residual_scale=float(meta.get("residual_scale", 1.0)),
        v_max=float(meta.get("v_max", 0.0)),
        repeat=int(meta.get("repeat", 1)),
        source=str(path),
    )


def _cfg_dict(cfg: PICConfig) -> dict:
    d = asdict(cfg)
    d["eval_seeds"] = list(cfg.eval_seeds)
    return d


def load(path: str | os.PathLike, env=None) -> PICPolicy:
    """The policy in the checkpoint at ``path`` (weights only; the actor alone) as a ``BatchPolicy``;
    ``env`` given: its observation layout and action Box are checked.  ``load_policy(world=...)``
    loads the shipped one."""
    return load_policy(env, path=path)


# the training loop lives in pic_residual_train (it imports this module's config and policy)
_TRAINING = ("Replay", "PICLearner", "PICRun", "train", "export")


def __getattr__(name: str):
    if name in _TRAINING:
        from . import pic_residual_train

        return getattr(pic_residual_train, name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


# --------------------------------------------------------------------------- CLI
def parser():
    p = run_parser(METHOD, "train pic-residual (this project's PIC variant) on maicbf_env")
    add_config_arguments(p, PICConfig)
    p.add_argument(
        "--export",
        choices=["last", "best"],
        default=None,
        help="no training: write OUT's last.pt / best.pt actor as the final checkpoint (with --ship)",
    )
    p.add_argument(
        "--ship",
        action="store_true",
        help=f"also write the final policy to {CHECKPOINT_DIR}/pic-residual_<world>.pt (the shipped one)",
    )
    return p


def train_cli(argv: list[str] | None = None) -> int:
    """``maicbf train pic-residual --agents 8 --world maze --steps 60000 --out runs/pic-residual_maze``
    (``--resume``, ``--ship``, ``--export last|best``); every other option a field of ``PICConfig``."""
    p = parser()
    a = p.parse_args(argv)
    from maicbf_env.learning.training import set_torch_threads

    from .pic_residual_train import export, train

    set_torch_threads(a.threads)
    cfg = build_config(PICConfig, a, p, overrides={"out": a.out})
    ship = None
    if a.ship:
        suffix = "" if a.dynamics == "quadrotor" else f"_{a.dynamics}"
        ship = CHECKPOINT_DIR / f"pic-residual_{a.world}{suffix}.pt"
    command = "maicbf train pic-residual " + " ".join(
        shlex.quote(x) for x in (argv if argv is not None else sys.argv[1:])
    )
    if a.export:
        try:
            path = export(Path(a.out) / f"{a.export}.pt", ship or Path(a.out) / f"pic-residual_{a.world}.pt", command)
        except (FileNotFoundError, CheckpointError) as err:
            print(f"maicbf train pic-residual: {err}", file=sys.stderr)
            return 2
        print(json.dumps({"checkpoint": str(path)}))
        return 0
    try:
        path = train(cfg, resume=a.resume, progress=not a.quiet, save_to=ship, command=command)
    except KeyboardInterrupt:
        return 130
    except (FileNotFoundError, CheckpointError) as err:
        print(f"maicbf train pic-residual: {err}", file=sys.stderr)
        return 2
    print(
        json.dumps(
            {"checkpoint": str(path), "log": str(Path(cfg.out) / "log.csv"), "curve": str(Path(cfg.out) / "curve.png")}
        )
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(train_cli())
