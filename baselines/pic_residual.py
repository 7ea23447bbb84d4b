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
import tempfile
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import torch
from torch import nn

from maicbf_env.learning.checkpoint import (CheckpointError, check_layout, load_checkpoint, load_state,
                                            save_checkpoint)
from maicbf_env.learning.encoders import mlp
from maicbf_env.learning.training import TrainingRun, base_parser, evaluate, positive_float, positive_int
from maicbf_env.learning.train_reward import TrainReward
from maicbf_env.obs import ObsLayout
from maicbf_env.policies import PolicyBase

__all__ = ["PICConfig", "PICActor", "PICCritic", "PICPolicy", "ObsFeatures", "train", "load_policy",
           "load", "train_cli", "CHECKPOINT_DIR"]

METHOD = "pic-residual"
CHECKPOINT_DIR = Path(__file__).resolve().parent.parent / "maicbf_env" / "checkpoints"
if not CHECKPOINT_DIR.is_dir():  # installed non-editable: baselines/ lives inside the package
    CHECKPOINT_DIR = Path(__file__).resolve().parent.parent / "checkpoints"


ACTION_MODES = ("velocity", "direct", "residual", "velocity_residual")
VELOCITY_MODES = ("velocity", "velocity_residual")  # the actor's output is a velocity reference
RESIDUAL_MODES = ("residual", "velocity_residual")  # ... added to k(x)'s (the critic judges the sum)


@dataclass
class PICConfig:
    # --- environment (ours: what the training env is)
    n_agents: int = 8
    world: str = "maze"
    dynamics: str = "quadrotor"
    max_steps: int = 300  # short training episodes (ours; a 10 m world takes 1000-2000 steps to cross)
    total_steps: int = 60_000  # env steps (each is one step of all N agents of one scene)
    seed: int = 0
    # scenes collected side by side, as one vector_env batch (each batch step is n_envs env steps;
    # every scene's decisions go to the replay buffer).  1: one env, as PIC's own code runs
    n_envs: int = 1
    # --- PIC defaults (IouJenLiu/PIC maddpg/main_vec.py) unless marked "ours"
    gamma: float = 0.95
    tau: float = 0.01
    hidden: int = 128
    actor_lr: float = 1e-2
    critic_lr: float = 1e-2
    batch_size: int = 1024
    buffer_size: int = 1_000_000  # decisions; allocated as min(buffer_size, what total_steps makes)
    update_every: int = 100  # env steps between update rounds (steps_per_actor/critic_update)
    actor_updates: int = 8  # updates_per_step
    critic_updates: int = 8  # critic_updates_per_step
    # exploration: PIC's scale 0.3 (of the action range), white Gaussian rather than OU (correlated
    # noise on "direct" tilt-rate actions integrates into metres-per-second drifts)
    noise_scale: float = 0.3
    grad_clip: float = 0.5
    action_reg: float = 1e-3  # penalty on the actor's pre-tanh output
    pool: str = "mean"  # gcn_mean (PIC also has gcn_max, its README's command; max can't add up a team's rewards)
    # ours: "agent" reads Q_i out of agent i's node embedding + the pool and learns it on agent i's
    # own reward (MADDPG's per-agent critics); "team" (PIC's cooperative critic, team-mean reward)
    # left each agent's action-gradient 1/N of the signal and it collapsed here (benchmarks/results/archive/baselines_record.md)
    critic_readout: str = "agent"
    lr_decay: bool = True  # linear to 0 over the second half of training (PIC lambda1)
    # ours: critic warm-up.  The actor's updates start after this many env steps, once the critic
    # has fitted Q of the near-k(x) behaviour; earlier, its action-gradient is noise that Adam turns
    # into a saturated residual within ~150 updates (measured: benchmarks/results/archive/baselines_record.md)
    actor_delay: int = 0
    # ours: "joint" = every agent's action from the actor in the actor's update (PIC's
    # code, the mean of the Q_i); "own" = MADDPG's per-agent update: in each sample one agent's
    # action comes from the actor, the others' stay the buffer's, and the loss is that agent's -Q_k.
    # With "joint" the gradient reaching every agent through the critic's pool over agents is the
    # same for all of them, and the actor learned one agent-constant drift (benchmarks/results/archive/baselines_record.md)
    actor_update: str = "joint"
    # ours: > 0 makes the actor's loss -q_weight * Q / mean|Q| + action_reg * logit^2
    # (TD3+BC's normalization, Fujimoto & Gu 2021, with its alpha 2.5), so with a residual mode and
    # action_reg ~1 the residual leaves k(x) only as far as the critic's gradient, in units of its
    # own scale, pays for.  0: PIC's plain -Q.  Why: every unregularized run here learned one
    # agent-constant drift within ~2000 env steps of actor training (benchmarks/results/archive/baselines_record.md)
    q_weight: float = 0.0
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
    action: str = "velocity"
    # ours: the actor decides every `action_repeat` env steps (0.5 s) and its command is held in
    # between (the velocity loop still runs every step).  At dt = 0.05 s one step of a command
    # barely moves this craft, so the critic's action-gradient was noise that Adam turned into a
    # saturated constant action (every mode collapsed once the actor trained, benchmarks/results/archive/baselines_record.md);
    # action repeat is the usual cure for DDPG on small-dt control.  gamma is per decision.
    action_repeat: int = 10
    v_scale: float = 3.0  # velocity references up to 3x the speed envelope (as the Box is 3x the limits)
    residual_scale: float = 1.0  # "residual": its range, in Box half-widths ("velocity_residual": in v_scale x envelope)
    goal_clip: float = 2.0  # goal / waypoint vectors: norm clipped to this (m), then divided by it
    eval_every: int = 0  # env steps between evaluations (0: total_steps / 20)
    # ship the actor of the best evaluation return (PIC's agents_best.ckpt) instead of the last one.
    # Off: here the best return was the untrained, hovering actor (before the actor's updates began)
    keep_best: bool = False
    eval_seeds: tuple[int, ...] = (1000, 1001)
    # ours: also write the actor of every evaluation as OUT/snapshots/pic-residual_<world>_<step>.pt (a policy
    # checkpoint, ~120 KB), so the shipped one can be chosen afterwards on held-out seeds
    snapshots: bool = False
    out: str = "runs/pic"
    # ours: the training env's penalty per agent-step in collision (the env's own is 1; evaluation and
    # the logged eval_return use the env's).  At 1 a maze corner cut through a wall pays for itself
    # in progress; see benchmarks/results/archive/baselines_record.md ("Training reward and schedules")
    train_collision_penalty: float = 1.0
    collision_margin: float = 0.0  # ours: the penalty applies this many metres outside a collision too
    cap_progress: bool = False  # ours: progress capped at the distance flown (maicbf_env/learning/train_reward.py)

    def __post_init__(self):
        if self.world not in ("empty", "maze"):
            raise ValueError(f"world must be 'empty' or 'maze', got {self.world!r}")
        if self.action not in ACTION_MODES:
            raise ValueError(f"action must be one of {ACTION_MODES}, got {self.action!r}")
        if self.critic_readout not in ("agent", "team"):
            raise ValueError(f"critic_readout must be 'agent' or 'team', got {self.critic_readout!r}")
        if self.actor_update not in ("joint", "own"):
            raise ValueError(f"actor_update must be 'joint' or 'own', got {self.actor_update!r}")
        if self.pool not in ("max", "mean"):
            raise ValueError(f"pool must be 'max' or 'mean', got {self.pool!r}")
        for name in ("n_agents", "max_steps", "total_steps", "hidden", "batch_size", "buffer_size",
                     "update_every", "actor_updates", "critic_updates", "action_repeat", "n_envs"):
            v = getattr(self, name)
            if not isinstance(v, (int, np.integer)) or isinstance(v, bool) or v < 1:
                raise ValueError(f"PICConfig.{name} must be a positive integer, got {v!r}")
        if self.n_agents < 2:
            raise ValueError("PIC's critic is a graph over agents: n_agents must be >= 2")
        for name in ("tau", "actor_lr", "critic_lr", "grad_clip", "goal_clip", "residual_scale", "v_scale"):
            if not (np.isfinite(getattr(self, name)) and getattr(self, name) > 0):
                raise ValueError(f"PICConfig.{name} must be positive, got {getattr(self, name)!r}")
        if not 0.0 <= self.gamma < 1.0:
            raise ValueError(f"gamma must be in [0, 1), got {self.gamma}")
        if self.noise_scale < 0 or self.action_reg < 0 or self.actor_delay < 0 or self.q_weight < 0:
            raise ValueError("noise_scale, action_reg and actor_delay must be >= 0")
        if not (np.isfinite(self.train_collision_penalty) and self.train_collision_penalty >= 0):
            raise ValueError(f"train_collision_penalty must be >= 0, got {self.train_collision_penalty!r}")
        self.eval_seeds = tuple(int(s) for s in self.eval_seeds)

    def env_kwargs(self, **over) -> dict:
        kw = {"n_agents": self.n_agents, "world": self.world, "dynamics": self.dynamics,
              "max_steps": self.max_steps}
        kw.update(over)
        return kw


# --------------------------------------------------------------------------- networks
class ObsFeatures(nn.Module):
    """The local observation -> O(1) features of the same size, through ``ObsLayout``.

    Goal and waypoint vectors get their norm clipped to ``goal_clip`` metres (beyond it only the
    direction matters to a local policy, and worlds grow with N: an unclipped goal 50 m away would
    be far outside what an 8-agent 10 m world showed the network); neighbour positions are divided
    by the sensing radius, wall points by the wall sensing radius."""

    def __init__(self, layout: ObsLayout, goal_clip: float, nb_scale: float, wall_scale: float):
        super().__init__()
        self.layout = layout
        self.goal_clip, self.nb_scale, self.wall_scale = float(goal_clip), float(nb_scale), float(wall_scale)
        self.pos = list(layout.pos_idx)
        self.dim = layout.dim

    def _clip(self, v: torch.Tensor) -> torch.Tensor:
        norm = v.norm(dim=-1, keepdim=True)
        return v / torch.clamp(norm / self.goal_clip, min=1.0) / self.goal_clip

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        s = self.layout.structured(obs)
        own = s.own.clone()
        own[..., self.pos] = self._clip(own[..., self.pos])
        nb = s.neighbours.clone()
        nb[..., self.pos] = nb[..., self.pos] / self.nb_scale
        lead = obs.shape[:-1]
        return torch.cat([own, self._clip(s.waypoint), nb.reshape(*lead, -1), s.neighbour_mask.to(obs.dtype),
                          (s.walls / self.wall_scale).reshape(*lead, -1), s.wall_mask.to(obs.dtype)], dim=-1)


class PICActor(nn.Module):
    """Local observation -> normalized action in [-1, 1] (times the Box half-width = physical)."""

    def __init__(self, features: ObsFeatures, m: int, hidden: int):
        super().__init__()
        self.features = features
        self.net = mlp([features.dim, hidden, hidden, m])
        with torch.no_grad():  # PIC's Actor: small initial output layer
            self.net[-1].weight.mul_(0.1)
            self.net[-1].bias.mul_(0.1)

    def forward(self, obs: torch.Tensor, with_logits: bool = False):
        logits = self.net(self.features(obs))
        return (torch.tanh(logits), logits) if with_logits else torch.tanh(logits)


class GraphConv(nn.Module):
    """PIC's GCN layer pair: relu(adj W x) + relu(V x) (IouJenLiu/PIC graph_net.GraphNet).

    PIC's code then divides by N; we don't (``adj`` already averages over the others): the two
    divisions shrink the critic's range by N^2 and with returns of tens here its TD loss grew
    instead of falling (benchmarks/results/archive/baselines_record.md)."""

    def __init__(self, in_dim: int, out_dim: int):
        super().__init__()
        self.gc = nn.Linear(in_dim, out_dim)
        self.self_loop = nn.Linear(in_dim, out_dim)

    def forward(self, x: torch.Tensor, adj: torch.Tensor) -> torch.Tensor:
        return torch.relu(adj @ self.gc(x)) + torch.relu(self.self_loop(x))


class PICCritic(nn.Module):
    """PIC's graph critic over the N agents: (B, N, node_dim) -> Q.

    ``readout="team"``: Q(s, a_1..a_N) of the team from the pool over agents, (B, 1), invariant to
    permuting the agents (PIC's cooperative critic).  ``readout="agent"``: Q_i for every agent from
    its own node embedding next to the same pool, (B, N, 1): MADDPG's per-agent critics shared by
    the homogeneous agents, each invariant to permuting the others (equivariant as a whole).
    The graph is fully connected over the N agents it was built for (a buffer of shape (N, N)):
    the input must have exactly N nodes of ``node_dim`` features."""

    def __init__(self, n_agents: int, node_dim: int, hidden: int = 128, pool: str = "max",
                 readout: str = "team"):
        super().__init__()
        self.n_agents, self.node_dim, self.pool, self.readout = int(n_agents), int(node_dim), pool, readout
        self.gc1 = GraphConv(node_dim, hidden)
        self.gc2 = GraphConv(hidden, hidden)
        self.q = nn.Linear(hidden if readout == "team" else 2 * hidden, 1)
        with torch.no_grad():
            self.q.weight.mul_(0.1)
            self.q.bias.mul_(0.1)
        self.register_buffer("adj", (torch.ones(n_agents, n_agents) - torch.eye(n_agents)) / n_agents)

    def forward(self, nodes: torch.Tensor) -> torch.Tensor:
        if nodes.dim() != 3 or nodes.shape[1:] != (self.n_agents, self.node_dim):
            raise ValueError(f"the PIC critic was built for {self.n_agents} agents x {self.node_dim} node "
                             f"features (batch, N, features); got shape {tuple(nodes.shape)}")
        h = self.gc2(self.gc1(nodes, self.adj), self.adj)
        pooled = h.max(dim=1).values if self.pool == "max" else h.mean(dim=1)
        if self.readout == "team":
            return self.q(pooled)
        return self.q(torch.cat([h, pooled.unsqueeze(1).expand_as(h)], dim=-1))


def critic_nodes(features: torch.Tensor, state: torch.Tensor, action: torch.Tensor, area: float,
                 pos_idx: list[int], n_state: int, aligned: bool = False) -> torch.Tensor:
    """Node features (B, N, n + d + F_obs + m [+ 3]): the agent's global-state part (state, goal;
    positions over the world side), its observation features and its normalized action; with
    ``aligned``, also the horizontal action along and across the waypoint direction and the
    vertical action times the waypoint's height offset (the action in the agent's path frame)."""
    st = state.clone()
    st[..., pos_idx] = st[..., pos_idx] / area
    st[..., n_state:] = st[..., n_state:] / area
    parts = [st, features, action]
    if aligned:  # features[n_state : n_state + d] is the (clipped) waypoint vector
        wp = features[..., n_state: n_state + 3]
        w = wp[..., :2] / wp[..., :2].norm(dim=-1, keepdim=True).clamp(min=1e-6)
        along = (action[..., :2] * w).sum(-1, keepdim=True)
        across = action[..., :1] * w[..., 1:2] - action[..., 1:2] * w[..., :1]
        parts.append(torch.cat([along, across, action[..., 2:3] * wp[..., 2:3]], dim=-1))
    return torch.cat(parts, dim=-1)


# --------------------------------------------------------------------------- policy
def nominal_velocity(model, u_nom: np.ndarray, x: np.ndarray) -> np.ndarray:
    """The velocity reference v with ``model.velocity_command(v, x) == u_nom`` (per agent, batched).

    Both models' velocity loops are affine and diagonal in v (u = velocity_command(0, x) + g * v),
    and their LQR k(x) is such a loop on a saturated position error, so k(x)'s velocity reference is
    (k(x) - velocity_command(0, x)) / g."""
    zero = np.zeros((x.shape[0], u_nom.shape[1]))
    base = model.velocity_command(zero, x)
    g = model.velocity_command(np.ones((1, u_nom.shape[1])), x[:1]) - model.velocity_command(zero[:1], x[:1])
    return (u_nom - base) / g


class PICPolicy(PolicyBase):
    """The trained actor as a ``BatchPolicy``: (N, obs_dim) -> (N, m) physical units."""

    name = METHOD

    def __init__(self, actor: PICActor, act_high: np.ndarray, mode: str = "direct", model=None,
                 residual_scale: float = 1.0, v_max: float = 0.0, repeat: int = 1, source: str = ""):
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
            model = {"dynamics": "quadrotor" if type(self.model).__name__ == "QuadrotorModel" else "double_integrator",
                     "dt": float(self.model.dt), "u_limit": [float(v) for v in self.model.u_limit]}
        return {"layout": f.layout.as_dict(), "hidden": self.actor.net[0].out_features,
                "m": self.actor.net[-1].out_features, "goal_clip": f.goal_clip, "nb_scale": f.nb_scale,
                "wall_scale": f.wall_scale, "act_high": [float(v) for v in self.act_high], "mode": self.mode,
                "model": model, "residual_scale": self.residual_scale, "v_max": self.v_max,
                "repeat": self.repeat}

    def save(self, path) -> Path:
        return save_checkpoint(path, method=METHOD, config={"actor": self.meta()},
                               state={"actor": self.actor.state_dict()})


def _build_model(meta: dict):
    res = meta.get("model")
    if res is None:
        return None
    from maicbf_env.dynamics import make_model

    model = make_model(res["dynamics"], dt=float(res["dt"]))
    if not np.allclose(model.u_limit, res["u_limit"]):
        raise CheckpointError(f"the checkpoint's inner loop had input limits {res['u_limit']}, "
                              f"the default {res['dynamics']} model has {list(map(float, model.u_limit))}")
    return model


def _build_actor(meta: dict) -> PICActor:
    layout = ObsLayout(**meta["layout"])
    return PICActor(ObsFeatures(layout, meta["goal_clip"], meta["nb_scale"], meta["wall_scale"]),
                    int(meta["m"]), int(meta["hidden"]))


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
            raise FileNotFoundError(f"no shipped PIC checkpoint {path}; train one with "
                                    f"`maicbf train pic-residual --world {world} --dynamics {dynamics}` and pass path=")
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
            raise CheckpointError(f"checkpoint {path} was trained with action bounds +-{meta['act_high']}, "
                                  f"the env has +-{list(map(float, high))}")
        if meta.get("model") and not np.isclose(swarm.model.dt, meta["model"]["dt"]):
            raise CheckpointError(f"checkpoint {path} was trained with dt={meta['model']['dt']}, "
                                  f"the env has dt={swarm.model.dt}")
        model = swarm.model if meta.get("model") else None  # the env's own model
    return PICPolicy(actor, np.asarray(meta["act_high"]), mode=meta.get("mode", "direct"), model=model,
                     residual_scale=float(meta.get("residual_scale", 1.0)), v_max=float(meta.get("v_max", 0.0)),
                     repeat=int(meta.get("repeat", 1)), source=str(path))


# --------------------------------------------------------------------------- training pieces
class Replay:
    """Preallocated ring buffer of joint transitions (one row = one env step of all N agents)."""

    KEYS = ("obs", "state", "act", "rew", "next_obs", "next_state", "nom", "next_nom")

    def __init__(self, capacity: int, n: int, obs_dim: int, state_dim: int, m: int):
        self.capacity, self.size, self.ptr = int(capacity), 0, 0
        self.data = {"obs": np.zeros((capacity, n, obs_dim), np.float32),
                     "state": np.zeros((capacity, n, state_dim), np.float32),
                     "act": np.zeros((capacity, n, m), np.float32), "rew": np.zeros((capacity, n), np.float32),
                     "next_obs": np.zeros((capacity, n, obs_dim), np.float32),
                     "next_state": np.zeros((capacity, n, state_dim), np.float32),
                     # k(x) in critic units at obs and next_obs (zeros but for the residual modes)
                     "nom": np.zeros((capacity, n, m), np.float32), "next_nom": np.zeros((capacity, n, m), np.float32)}

    def add(self, **row) -> None:
        for k in self.KEYS:
            self.data[k][self.ptr] = row[k]
        self.ptr = (self.ptr + 1) % self.capacity
        self.size = min(self.size + 1, self.capacity)

    def sample(self, batch: int, rng: np.random.Generator) -> dict[str, torch.Tensor]:
        idx = rng.integers(0, self.size, batch)
        return {k: torch.from_numpy(v[idx]) for k, v in self.data.items()}

    def save(self, path: Path) -> None:
        # numpy arrays only (np.load(allow_pickle=False) reads it back); atomic like the checkpoints
        path.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
        try:
            with os.fdopen(fd, "wb") as f:
                np.savez(f, size=self.size, ptr=self.ptr, **{k: v[: self.size] for k, v in self.data.items()})
            os.replace(tmp, path)
        except BaseException:
            Path(tmp).unlink(missing_ok=True)
            raise

    def load(self, path: Path) -> bool:
        try:
            with np.load(path, allow_pickle=False) as z:
                size, ptr = int(z["size"]), int(z["ptr"])
                if size > self.capacity or any(z[k].shape[1:] != self.data[k].shape[1:] for k in self.KEYS):
                    return False
                for k in self.KEYS:
                    self.data[k][:size] = z[k]
        except (OSError, ValueError, KeyError):
            return False
        self.size, self.ptr = size, ptr % self.capacity
        return True


def _soft_update(target: nn.Module, source: nn.Module, tau: float) -> None:
    with torch.no_grad():
        for t, s in zip(target.parameters(), source.parameters()):
            t.mul_(1.0 - tau).add_(s, alpha=tau)


def _optim_state(opt: torch.optim.Optimizer) -> dict[str, torch.Tensor]:
    """Adam's moments as a flat dict of tensors (what a weights-only checkpoint holds)."""
    out = {}
    for idx, st in opt.state_dict()["state"].items():
        for k, v in st.items():
            out[f"{idx}.{k}"] = v if torch.is_tensor(v) else torch.tensor(v)
    return out


def _load_optim(opt: torch.optim.Optimizer, flat: dict[str, torch.Tensor]) -> None:
    sd = opt.state_dict()
    state: dict[int, dict] = {}
    for key, v in flat.items():
        idx, k = key.split(".", 1)
        state.setdefault(int(idx), {})[k] = v
    sd["state"] = state
    opt.load_state_dict(sd)


class PICLearner:
    """Networks, targets, optimizers and the updates; everything a resume needs is in ``state()``."""

    def __init__(self, cfg: PICConfig, layout: ObsLayout, swarm_config, m: int, act_high: np.ndarray,
                 model=None):
        self.cfg = cfg
        self.model = model
        self.layout = layout
        self.act_high = np.asarray(act_high, dtype=float)
        self.area = float(swarm_config.area_size)
        feats = lambda: ObsFeatures(layout, cfg.goal_clip, swarm_config.sensing_radius,  # noqa: E731
                                    swarm_config.wall_sensing_radius)
        self.actor = PICActor(feats(), m, cfg.hidden)
        self.actor_target = PICActor(feats(), m, cfg.hidden)
        self.aligned = cfg.action in VELOCITY_MODES and layout.pos_dim == 3 and m == 3
        self.node_dim = layout.dim + layout.n_state + layout.pos_dim + m + (3 if self.aligned else 0)
        self.critic = PICCritic(cfg.n_agents, self.node_dim, cfg.hidden, cfg.pool, cfg.critic_readout)
        self.critic_target = PICCritic(cfg.n_agents, self.node_dim, cfg.hidden, cfg.pool, cfg.critic_readout)
        self.actor_target.load_state_dict(self.actor.state_dict())
        self.critic_target.load_state_dict(self.critic.state_dict())
        self.actor_opt = torch.optim.Adam(self.actor.parameters(), lr=cfg.actor_lr)
        self.critic_opt = torch.optim.Adam(self.critic.parameters(), lr=cfg.critic_lr)

    def nodes(self, actor: PICActor, obs, state, action) -> torch.Tensor:
        return critic_nodes(actor.features(obs), state, action, self.area, list(self.layout.pos_idx),
                            self.layout.n_state, aligned=self.aligned)

    def set_lr(self, step: int) -> float:
        """PIC's lambda1: constant for the first half, then linear to 0 at total_steps."""
        c = self.cfg
        frac = 1.0
        if c.lr_decay and step > c.total_steps / 2:
            frac = max(0.0, 1.0 - (step - c.total_steps / 2) / (c.total_steps / 2))
        for opt, lr in ((self.actor_opt, c.actor_lr), (self.critic_opt, c.critic_lr)):
            for g in opt.param_groups:
                g["lr"] = lr * frac
        return frac

    def update_critic(self, b: dict) -> float:
        c = self.cfg
        with torch.no_grad():
            a_next = self.critic_action(self.actor_target(b["next_obs"]), b["next_nom"])
            q_next = self.critic_target(self.nodes(self.actor_target, b["next_obs"], b["next_state"], a_next))
            # per-agent rewards for the per-agent readout, the team's mean for the team one
            r = b["rew"].unsqueeze(-1) if c.critic_readout == "agent" else b["rew"].mean(1, keepdim=True)
            y = r + c.gamma * q_next  # time-limit ends only: always bootstrap
        q = self.critic(self.nodes(self.actor, b["obs"], b["state"], b["act"]))
        loss = ((q - y) ** 2).mean()
        self.critic_opt.zero_grad()
        loss.backward()
        nn.utils.clip_grad_norm_(self.critic.parameters(), c.grad_clip)
        self.critic_opt.step()
        _soft_update(self.critic_target, self.critic, c.tau)
        return loss.item()

    def update_actor(self, b: dict) -> tuple[float, float]:
        c = self.cfg
        a, logits = self.actor(b["obs"], with_logits=True)
        a = self.critic_action(a, b["nom"])
        if c.actor_update == "own":  # MADDPG: agent k's action from the actor, the others' from the buffer
            bsz, n = a.shape[:2]
            k = torch.randint(n, (bsz,))
            own = torch.zeros(bsz, n, 1, dtype=torch.bool)
            own[torch.arange(bsz), k] = True
            a = torch.where(own, a, b["act"])
        q = self.critic(self.nodes(self.actor, b["obs"], b["state"], a))
        if c.actor_update == "own" and c.critic_readout == "agent":
            q = q[torch.arange(a.shape[0]), k]  # -Q_k: the value of the agent whose action moved
            logits = logits[torch.arange(a.shape[0]), k]
        q_term = q.mean() if c.q_weight <= 0 else c.q_weight * q.mean() / q.abs().mean().detach().clamp(min=1e-6)
        loss = -q_term + c.action_reg * (logits ** 2).mean()
        self.actor_opt.zero_grad()
        loss.backward()
        nn.utils.clip_grad_norm_(self.actor.parameters(), c.grad_clip)
        self.actor_opt.step()
        _soft_update(self.actor_target, self.actor, c.tau)
        _soft_update(self.critic_target, self.critic, c.tau)
        return loss.item(), q.mean().item()

    def critic_action(self, a: torch.Tensor, nom: torch.Tensor) -> torch.Tensor:
        if self.cfg.action in RESIDUAL_MODES:  # the critic judges the total: k(x) + residual
            return torch.clamp(nom + self.cfg.residual_scale * a, -1.0, 1.0)
        return a

    def policy(self) -> PICPolicy:
        v_max = self.cfg.v_scale * float(getattr(self.model, "speed_limit", 0.0) or 0.0)
        return PICPolicy(self.actor, self.act_high, mode=self.cfg.action,
                         model=None if self.cfg.action == "direct" else self.model,
                         residual_scale=self.cfg.residual_scale, v_max=v_max, repeat=self.cfg.action_repeat)

    def state(self) -> dict[str, dict]:
        return {"actor": self.actor.state_dict(), "actor_target": self.actor_target.state_dict(),
                "critic": self.critic.state_dict(), "critic_target": self.critic_target.state_dict(),
                "actor_opt": _optim_state(self.actor_opt), "critic_opt": _optim_state(self.critic_opt)}

    def load(self, state: dict, path) -> None:
        for name in ("actor", "actor_target", "critic", "critic_target"):
            load_state(getattr(self, name), state.get(name), path, name)
        try:
            _load_optim(self.actor_opt, state["actor_opt"])
            _load_optim(self.critic_opt, state["critic_opt"])
        except (KeyError, ValueError, RuntimeError) as err:
            raise CheckpointError(f"checkpoint {path} has unusable optimizer state: {err}") from None


def _rng_state(rng: np.random.Generator) -> dict:
    s = rng.bit_generator.state
    return {"bit_generator": s["bit_generator"], "state": str(s["state"]["state"]), "inc": str(s["state"]["inc"]),
            "has_uint32": int(s["has_uint32"]), "uinteger": int(s["uinteger"])}


def _set_rng_state(rng: np.random.Generator, d: dict) -> None:
    rng.bit_generator.state = {"bit_generator": d["bit_generator"],
                               "state": {"state": int(d["state"]), "inc": int(d["inc"])},
                               "has_uint32": int(d["has_uint32"]), "uinteger": int(d["uinteger"])}


# --------------------------------------------------------------------------- train
class PICRun(TrainingRun):
    """PIC's training on the shared loop: each round collects from ``n_envs`` scenes of one
    ``vector_env`` batch until the next update round (every ``update_every`` env steps), storing
    each scene's decisions (every ``action_repeat`` steps) as joint transitions, then runs PIC's
    actor and critic updates.  ``OUT/last.pt`` (+ ``OUT/replay.npz``) is written with each
    evaluation (the replay buffer is large)."""

    def __init__(self, cfg: PICConfig, progress: bool = True, command: str = ""):
        from maicbf_env.vector_env import vector_env

        eval_every = cfg.eval_every or max(cfg.update_every, cfg.total_steps // 20)
        super().__init__(cfg.out, cfg.total_steps, eval_every, progress, save_every="evaluation")
        self.cfg, self.command = cfg, command
        torch.manual_seed(cfg.seed)
        self.rng = np.random.default_rng(cfg.seed)
        self.E = E = cfg.n_envs
        self.env = vector_env(E, autoreset=False, **cfg.env_kwargs())  # E scenes in one array step
        self.train_reward = TrainReward(self.env, float(cfg.train_collision_penalty), bool(cfg.cap_progress),
                                        float(cfg.collision_margin))
        self.swarm = swarm = self.env.unwrapped.swarm
        layout, self.n, m = swarm.layout, cfg.n_agents, swarm.n_input
        self.m = m
        act_high = swarm.action_bounds()[1].astype(float)
        self.learner = PICLearner(cfg, layout, swarm.config, m, act_high, model=swarm.model)
        self.behaviour = self.learner.policy()
        decisions = cfg.total_steps // cfg.action_repeat + cfg.total_steps // cfg.max_steps + 1
        self.replay = Replay(min(cfg.buffer_size, decisions), self.n, layout.dim, layout.n_state + layout.pos_dim, m)
        self.episode, self.updates = 0, 0
        self.best_step = -1
        self.desc, self.title = f"pic-residual {cfg.world} N={self.n}", f"pic-residual {cfg.world}, N={self.n}"
        self.plot_keys = ("train_return", "eval_return", "q_loss", "eval_reach_rate", "eval_collision_avoidance_pct",
                          "eval_input_violations")
        self.recent: dict[str, list[float]] = {k: [] for k in ("return", "q_loss", "pi_loss", "q", "collided",
                                                                 "violated")}
        self.obs = None

    # --- checkpoints
    def _meta(self) -> dict:
        return {"actor": self.behaviour.meta(), "train": _cfg_dict(self.cfg)}

    def save_last(self) -> None:
        st = self.learner.state()
        st["torch_rng"] = {"state": torch.get_rng_state()}
        save_checkpoint(self.out / "last.pt", method=METHOD, config=self._meta(), state=st,
                        extra={"step": self.step, "episode": self.episode, "updates": self.updates,
                               "rng": _rng_state(self.rng), "best_return": self.best, "best_step": self.best_step,
                               "wall_s": round(self.wall, 1), "command": self.command})
        self.replay.save(self.out / "replay.npz")

    def restore_last(self) -> None:
        last = self.out / "last.pt"
        if not last.is_file():
            raise FileNotFoundError(f"--resume: no {last} to continue from")
        ck = load_checkpoint(last, method=METHOD)
        saved = ck["config"].get("train", {})
        for key in ("n_agents", "world", "dynamics", "max_steps", "hidden", "pool", "action", "residual_scale",
                    "v_scale", "action_repeat", "critic_readout"):
            if saved.get(key) != getattr(self.cfg, key):
                raise CheckpointError(f"{last} was trained with {key}={saved.get(key)!r}, this run has "
                                      f"{getattr(self.cfg, key)!r}")
        self.learner.load(ck["state"], last)
        ex = ck["extra"]
        self.step, self.episode, self.updates = int(ex["step"]), int(ex["episode"]), int(ex["updates"])
        self.best, self.best_step = float(ex.get("best_return", -float("inf"))), int(ex.get("best_step", -1))
        rows = self.log.rows if self.log is not None else []
        self.wall = float(ex.get("wall_s", rows[-1].get("wall_s", 0.0) if rows else 0.0))
        _set_rng_state(self.rng, ex["rng"])
        torch.set_rng_state(ck["state"]["torch_rng"]["state"])
        if not self.replay.load(self.out / "replay.npz"):
            print(f"pic: {self.out / 'replay.npz'} missing or unusable: refilling the replay buffer", file=sys.stderr)
        self.obs = None  # a resumed run starts a new episode

    def save_best(self) -> None:
        self.best_step = self.step
        save_checkpoint(self.out / "best.pt", method=METHOD, config=self._meta(),
                        state={"actor": self.learner.actor.state_dict()},
                        extra={"step": self.step, "return": self.best, "step_best": self.step})

    # --- collection
    def _reset_env(self) -> None:
        E, n = self.E, self.n
        o, _ = self.env.reset(seed=[int(self.cfg.seed * 1_000_003 + self.episode + e) for e in range(E)])
        self.obs = o.reshape(E * n, -1)
        self.train_reward.reset(self.obs)
        self.state = self.env.state().reshape(E, n, -1)
        self.pending = None  # the decision being held: its transition is stored when the next one starts
        self.ep_ret, self.ep_len = 0.0, 0
        self.ep_cols, self.ep_viol = np.zeros(E * n, bool), np.zeros(E * n, bool)

    def _store(self) -> None:
        """The held decision of every scene, as one joint transition per scene."""
        E, n, d = self.E, self.n, self.pending
        next_nom = self.behaviour.nominal(self.obs).reshape(E, n, -1)
        nxt = self.obs.reshape(E, n, -1)
        obs, act, nom = d["obs"].reshape(E, n, -1), d["act"].reshape(E, n, -1), d["nom"].reshape(E, n, -1)
        rew = d["rew"].reshape(E, n)
        for e in range(E):
            self.replay.add(obs=obs[e], state=d["state"][e], act=act[e], rew=rew[e], nom=nom[e], next_obs=nxt[e],
                            next_state=self.state[e], next_nom=next_nom[e])

    def iterate(self) -> dict:
        cfg, E, n = self.cfg, self.E, self.n
        if self.obs is None:
            self._reset_env()
        start = self.step
        stop = min(self.total_steps, (self.step // cfg.update_every + 1) * cfg.update_every, self.next_eval)
        beh = self.behaviour
        while self.step < stop:
            if self.ep_len % cfg.action_repeat == 0:  # a decision: close the previous one, take a new one
                if self.pending is not None:
                    self._store()
                noise = cfg.noise_scale * self.rng.standard_normal((E * n, self.m))
                a = np.clip(beh.critic_action(self.obs) + noise, -1.0, 1.0)
                self.pending = {"obs": self.obs, "state": self.state, "act": a, "rew": np.zeros(E * n),
                                "nom": beh.nominal(self.obs)}
            res = self.swarm.step(beh.to_input(self.obs, self.pending["act"]))
            r_train, r_env = self.train_reward(res)
            self.pending["rew"] = self.pending["rew"] + r_train  # summed over the held steps
            self.ep_ret += float(r_env.mean())  # the env's own reward: comparable with eval_return
            self.ep_cols |= res.info["collision_agent"] | res.info["collision_wall"]
            self.ep_viol |= res.info["input_violation"]
            self.ep_len += 1
            self.step += E
            self.obs, self.state = res.obs, self.env.state().reshape(E, n, -1)
            if res.truncated.all() or res.terminated.all():
                self._store()
                self.recent["return"].append(self.ep_ret)
                self.recent["collided"].append(float(self.ep_cols.mean()))
                self.recent["violated"].append(float(self.ep_viol.mean()))
                self.episode += E
                self._reset_env()
        # an update round per update_every env steps crossed (a batch step of E scenes may cross several)
        rounds = self.step // cfg.update_every - start // cfg.update_every
        for _ in range(rounds if self.replay.size >= cfg.batch_size else 0):
            learner, rng = self.learner, self.rng
            learner.set_lr(self.step)
            actor_updates = cfg.actor_updates if self.step > cfg.actor_delay else 0
            for _ in range(actor_updates):  # PIC: actor, then critic
                pl, q = learner.update_actor(self.replay.sample(cfg.batch_size, rng))
                self.recent["pi_loss"].append(pl)
                self.recent["q"].append(q)
            for _ in range(cfg.critic_updates):
                self.recent["q_loss"].append(learner.update_critic(self.replay.sample(cfg.batch_size, rng)))
            self.updates += actor_updates + cfg.critic_updates
        return {}

    def evaluate(self) -> dict:
        row = {"episode": self.episode, "updates": self.updates}
        for k, v in self.recent.items():
            if v:
                row[f"train_{k}" if k in ("return", "collided", "violated") else k] = float(np.mean(v))
        row["lr_frac"] = self.learner.set_lr(self.step)
        row.update(evaluate(self.learner.policy(), self.cfg.env_kwargs(), seeds=self.cfg.eval_seeds))
        row["eval_score"] = row["eval_return"]
        if self.cfg.snapshots:
            save_checkpoint(self.out / "snapshots" / f"pic-residual_{self.cfg.world}_{self.step:07d}.pt", method=METHOD,
                            config=self._meta(), state={"actor": self.learner.actor.state_dict()},
                            extra={"env_steps": self.step, "episodes": self.episode, "updates": self.updates,
                                   "actor_from_step": self.step, "eval_return": row["eval_return"],
                                   "command": self.command})
        self.recent = {k: [] for k in self.recent}
        return row

    def postfix(self, row: dict) -> dict:
        if not self.recent["return"] and "train_return" not in row:
            return {}
        ret = row.get("train_return", self.recent["return"][-1] if self.recent["return"] else float("nan"))
        return {"ret": f"{ret:.2f}"}


def train(config: PICConfig, *, resume: bool = False, progress: bool = True, save_to=None,
          command: str = "") -> Path:
    """Train PIC; returns the path of the final policy checkpoint (``OUT/pic-residual_<world>.pt``).

    ``OUT/last.pt`` (+ ``OUT/replay.npz``) hold everything a resume needs (networks, targets, Adam
    moments, counters, RNG states, the replay buffer); ``resume=True`` continues from them
    up to ``config.total_steps``.  ``save_to`` also writes the final policy there (e.g. the shipped
    checkpoint)."""
    cfg = config
    run = PICRun(cfg, progress=progress, command=command)
    try:
        run.run(resume=resume)
    finally:
        run.env.close()
    out, meta = run.out, run._meta()
    actor_state = run.learner.actor.state_dict()
    chosen = run.step
    if cfg.keep_best and (out / "best.pt").is_file() and run.best_step >= 0:
        actor_state = load_checkpoint(out / "best.pt", method=METHOD)["state"]["actor"]
        chosen = run.best_step
    extra = {"env_steps": run.step, "episodes": run.episode, "updates": run.updates, "actor_from_step": chosen,
             "best_eval_return": run.best, "wall_s": round(run.wall, 1), "command": command}
    final = save_checkpoint(out / f"pic-residual_{cfg.world}.pt", method=METHOD, config=meta,
                            state={"actor": actor_state}, extra=extra)
    if save_to is not None:
        save_checkpoint(save_to, method=METHOD, config=meta, state={"actor": actor_state}, extra=extra)
        return Path(save_to)
    return final


def export(src, dest, command: str = "") -> Path:
    """Write the actor of a run's ``last.pt`` or ``best.pt`` as a policy checkpoint (what ships)."""
    ck = load_checkpoint(src, method=METHOD)
    actor = ck["state"].get("actor")
    if actor is None or "actor" not in ck["config"]:
        raise CheckpointError(f"checkpoint {src} holds no PIC actor")
    ex = ck["extra"]
    extra = {"env_steps": ex.get("step"), "episodes": ex.get("episode"), "updates": ex.get("updates"),
             "actor_from_step": ex.get("step"), "exported_from": Path(src).name, "command": command}
    return save_checkpoint(dest, method=METHOD, config=ck["config"], state={"actor": actor}, extra=extra)


def _cfg_dict(cfg: PICConfig) -> dict:
    d = asdict(cfg)
    d["eval_seeds"] = list(cfg.eval_seeds)
    return d


def load(path: str | os.PathLike, env=None) -> PICPolicy:
    """The policy in the checkpoint at ``path`` (weights only; the actor alone) as a ``BatchPolicy``;
    ``env`` given: its observation layout and action Box are checked.  ``load_policy(world=...)``
    loads the shipped one."""
    return load_policy(env, path=path)

# --------------------------------------------------------------------------- CLI
def train_cli(argv: list[str] | None = None) -> int:
    """``maicbf train pic-residual --agents 8 --world maze --steps 60000 --out runs/pic-residual_maze [--ship]``."""
    d = PICConfig()
    p = base_parser(METHOD, default_steps=d.total_steps, default_agents=d.n_agents)
    p.add_argument("--max-steps", type=positive_int, default=d.max_steps, help="training episode length")
    p.add_argument("--n-envs", type=positive_int, default=d.n_envs,
                   help="scenes collected side by side as one vector_env batch (each batch step: n-envs env steps)")
    p.add_argument("--batch-size", type=positive_int, default=d.batch_size)
    p.add_argument("--update-every", type=positive_int, default=d.update_every,
                   help="env steps between update rounds")
    p.add_argument("--updates", type=positive_int, default=d.actor_updates, help="actor updates per round")
    p.add_argument("--critic-updates", type=positive_int, default=d.critic_updates, help="critic updates per round")
    p.add_argument("--actor-lr", type=positive_float, default=d.actor_lr)
    p.add_argument("--critic-lr", type=positive_float, default=d.critic_lr)
    p.add_argument("--gamma", type=float, default=d.gamma)
    p.add_argument("--noise", type=float, default=d.noise_scale, help="Gaussian exploration noise std (x Box half-width)")
    p.add_argument("--pool", choices=["max", "mean"], default=d.pool)
    p.add_argument("--critic-readout", choices=["agent", "team"], default=d.critic_readout)
    p.add_argument("--q-weight", type=float, default=d.q_weight,
                   help="> 0: actor loss -q_weight * Q / mean|Q| + action_reg * logit^2 (TD3+BC; 0: PIC's -Q)")
    p.add_argument("--actor-update", choices=["joint", "own"], default=d.actor_update,
                   help="joint: all agents' actions from the actor (PIC); own: one agent's per sample (MADDPG)")
    p.add_argument("--action-reg", type=float, default=d.action_reg,
                   help="penalty on the actor's pre-tanh output squared (PIC: 1e-3); with a residual mode it "
                        "keeps the residual small unless the critic's gradient says otherwise")
    p.add_argument("--buffer-size", type=positive_int, default=d.buffer_size)
    p.add_argument("--actor-delay", type=int, default=d.actor_delay, help="env steps of critic-only updates first")
    p.add_argument("--residual-scale", type=positive_float, default=d.residual_scale,
                   help="range of the actor's residual, in action-Box half-widths")
    p.add_argument("--action", choices=list(ACTION_MODES), default=d.action,
                   help="what the actor's output means (PICConfig.action)")
    p.add_argument("--action-repeat", type=positive_int, default=d.action_repeat,
                   help="env steps each decision is held")
    p.add_argument("--v-scale", type=positive_float, default=d.v_scale,
                   help="velocity references up to this x the speed envelope")
    p.add_argument("--collision-penalty", type=float, default=d.train_collision_penalty,
                   help="training-only penalty per agent-step in collision (the env's is 1; evaluation uses the env's)")
    p.add_argument("--collision-margin", type=float, default=d.collision_margin,
                   help="training-only: metres outside a collision where the collision penalty already applies")
    p.add_argument("--cap-progress", action="store_true",
                   help="training-only: progress reward capped at the distance flown (no reward for wall tunnelling)")
    p.add_argument("--keep-best", action="store_true",
                   help="final checkpoint = the actor of the best evaluation return (default: the last)")
    p.add_argument("--eval-seeds", type=int, nargs="+", default=list(d.eval_seeds),
                   help="seeds of the periodic evaluation (8 agents, max-steps long)")
    p.add_argument("--snapshots", action="store_true",
                   help="also save the actor at every evaluation in OUT/snapshots/ (to select on held-out seeds)")
    p.add_argument("--export", choices=["last", "best"], default=None,
                   help="no training: write OUT's last.pt / best.pt actor as the final checkpoint (with --ship)")
    p.add_argument("--ship", action="store_true",
                   help=f"also write the final policy to {CHECKPOINT_DIR}/pic-residual_<world>.pt (the shipped one)")
    a = p.parse_args(argv)
    from maicbf_env.learning.training import set_torch_threads

    set_torch_threads(a.threads)
    try:
        cfg = PICConfig(n_agents=a.agents, world=a.world, dynamics=a.dynamics, max_steps=a.max_steps, n_envs=a.n_envs,
                        total_steps=a.steps, seed=a.seed, batch_size=a.batch_size, update_every=a.update_every,
                        actor_updates=a.updates, critic_updates=a.critic_updates, actor_lr=a.actor_lr,
                        critic_lr=a.critic_lr, gamma=a.gamma, noise_scale=a.noise, action_reg=a.action_reg, actor_update=a.actor_update, q_weight=a.q_weight, pool=a.pool, critic_readout=a.critic_readout,
                        buffer_size=a.buffer_size, keep_best=a.keep_best, actor_delay=a.actor_delay, action=a.action, action_repeat=a.action_repeat, v_scale=a.v_scale, residual_scale=a.residual_scale, train_collision_penalty=a.collision_penalty, cap_progress=a.cap_progress, collision_margin=a.collision_margin, eval_every=a.eval_every or 0, eval_seeds=tuple(a.eval_seeds), snapshots=a.snapshots, out=a.out)
    except ValueError as err:
        p.error(str(err))
    ship = None
    if a.ship:
        suffix = "" if a.dynamics == "quadrotor" else f"_{a.dynamics}"
        ship = CHECKPOINT_DIR / f"pic-residual_{a.world}{suffix}.pt"
    command = "maicbf train pic-residual " + " ".join(shlex.quote(x) for x in (argv if argv is not None else sys.argv[1:]))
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
    print(json.dumps({"checkpoint": str(path), "log": str(Path(cfg.out) / "log.csv"),
                      "curve": str(Path(cfg.out) / "curve.png")}))
    return 0


if __name__ == "__main__":
    raise SystemExit(train_cli())
