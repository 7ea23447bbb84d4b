"""PIC: MADDPG with a Permutation Invariant Critic (Liu, Yeh & Schwing, CoRL 2019), as published.

One file in the CleanRL manner, checked against the public code (IouJenLiu/PIC: ``maddpg/main_vec.py``,
``ddpg_vec.py``, ``models/graph_net.py``) for structure and defaults; none of it is copied.

* **Actor** (deterministic, shared by the homogeneous agents, as PIC's code): an MLP 128-128 with
  ReLU on the agent's OWN observation through fixed physical scales (``ObsScale``), a linear output
  ``mu`` initialized at 0.1x (PIC's ``Actor``), PIC's own MPE action form (a softmax over stay and
  +- each input, the action p[+] - p[-], explored by Gumbel noise on the logits; ``--head tanh``:
  tanh and Gaussian noise instead; ``pic_parts.Actor``) times the env's action Box half-width;
  nothing hand-written underneath.
* **Critic** (training only): PIC's graph-convolution critic over all agents.  Node i = [agent i's
  observation (scaled), its action in [-1, 1]]; two layers ``relu(A W h) + relu(V h)`` on the fully
  connected agent graph (``A = (1 - I) / N``); mean pooling over agents (``gcn_mean``; ``max`` is
  PIC's other choice); a linear head (0.1x init) -> one Q of the team.  Permuting the agents leaves
  Q unchanged, and the graph is built for whatever N comes in.
* **MADDPG**: a replay of joint transitions, target actor and critic with Polyak averaging (tau),
  every ``update_every`` env steps ``actor_updates`` actor then ``critic_updates`` critic updates
  (PIC's order), both clipped at grad norm 0.5, the actor's loss ``-Q + 1e-3 * logits**2`` with every
  agent's action from the actor, learning rates linear to zero over the second half (``lambda1``).
* **Reward**: the faithful MAPPO's task reward (``TaskReward``: -distance to goal, +5 at it, -5 per
  collision step); the critic learns the team's mean, as PIC's tasks share one reward.

Departures from the PIC code, each for this env (docs/baselines_marl.md says why, with the budget,
curve, selection and measurements): gamma 0.975 (PIC's 0.95 per 0.1 s MPE step at dt = 0.05 s);
the TD target from the target actor (MADDPG); no extra ``/ N`` after each graph layer; a replay of
200k joint transitions, not 1M; E scenes stepped as one ``vector_env`` batch.

    # the shipped pic_empty.pt's run (then resumed with --steps 1500000: docs/baselines_marl.md, "PIC")
    maicbf train pic --agents 8 --world empty --steps 1000000 --envs 16 --episode-steps 400 \
        --batch-size 256 --eval-every 25000 --threads 1 --head softmax --out outputs/runs/pic_softmax_empty
    policy = maicbf_env.policies.load("pic", world="empty")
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
from torch import nn

from maicbf_env.config_cli import (
    add_config_arguments,
    build_config,
    in_range,
    non_negative,
    non_negative_int,
    one_of,
    option,
    positive,
    positive_int,
)
from maicbf_env.learning.buffer import RingBuffer
from maicbf_env.learning.checkpoint import CheckpointError, check_layout, load_checkpoint, load_state, save_checkpoint
from maicbf_env.learning.train_reward import TaskReward
from maicbf_env.learning.training import TrainingRun, evaluate, run_parser
from maicbf_env.obs import ObsLayout
from maicbf_env.policies import PolicyBase
from .pic_parts import Actor, Critic, flat_optim, load_optim, load_replay, save_replay, soft_update

__all__ = [
    "PICConfig",
    "Actor",
    "Critic",
    "PICPolicy",
    "PICRun",
    "train",
    "load_policy",
    "load",
    "train_cli",
    "CHECKPOINT_DIR",
]

METHOD = "pic"
CHECKPOINT_DIR = Path(__file__).resolve().parent.parent / "maicbf_env" / "checkpoints"
if not CHECKPOINT_DIR.is_dir():  # installed non-editable: baselines/ lives inside the package
    CHECKPOINT_DIR = Path(__file__).resolve().parent.parent / "checkpoints"


WORLDS = ("empty", "maze", "paper_maze")


@dataclass
class PICConfig:
    n_agents: int = option(8, flag="--agents", help="agents in the training env")
    world: str = option("empty", choices=WORLDS, help="training world")
    dynamics: str = option("quadrotor", choices=("quadrotor", "double_integrator"), help="agent model")
    n_envs: int = option(16, flag="--envs", help="scenes per vector_env batch step (each is n_envs env steps)")
    episode_steps: int = option(400, help="training episode length (20 s at dt 0.05, as the faithful MAPPO)")
    total_steps: int = option(250_000, flag="--steps", help="training env steps (one step of one scene)")
    seed: int = option(0, help="seed of the scenes, the initial weights and the noise")
    # PIC's defaults (maddpg/main_vec.py) unless the module docstring says otherwise
    gamma: float = option(0.975, help="discount per env step")
    tau: float = option(0.01, help="Polyak rate of the target networks")
    hidden: int = option(128, help="hidden width of actor and critic")
    actor_lr: float = option(1e-2, help="Adam step size of the actor")
    critic_lr: float = option(1e-2, help="Adam step size of the critic")
    batch_size: int = option(1024, help="transitions per update")
    buffer_size: int = option(200_000, help="joint transitions kept")
    update_every: int = option(100, help="env steps between update rounds (steps_per_actor/critic_update)")
    actor_updates: int = option(8, help="actor updates per round (updates_per_step)")
    critic_updates: int = option(8, help="critic updates per round (critic_updates_per_step)")
    noise: str = option(
        "gaussian",
        choices=("gaussian", "ou"),
        help="exploration noise (ou: theta 0.15, sigma 0.2 x noise-scale, as PIC's OUNoise)",
    )
    noise_scale: float = option(0.3, help="exploration noise, x Box half-width")
    grad_clip: float = option(0.5, help="gradient-norm clip of actor and critic")
    action_reg: float = option(1e-3, help="penalty on the actor's logits (pre-tanh / pre-softmax) squared")
    pool: str = option("mean", choices=("mean", "max"), help="the critic's pooling over agents")
    head: str = option(
        "softmax",
        choices=("tanh", "softmax"),
        help="actor output: PIC's MPE form (softmax over stay/+-each input, Gumbel exploration), or tanh "
        "(explored by --noise / --noise-scale, which the softmax head does not use)",
    )
    lr_decay: bool = option(
        True, help="learning rates linear to 0 over the second half (--no-lr-decay: PIC's --fixed_lr)"
    )
    # the task reward (train_reward.TaskReward; the faithful MAPPO's)
    task_dist_weight: float = option(1.0, help="task reward: weight of -distance to goal")
    task_goal_reward: float = option(5.0, help="task reward: bonus within the reach tolerance")
    task_collision_penalty: float = option(5.0, help="task reward: penalty per collision step")
    # evaluation during training (N = eval_agents, eval_steps long, seeds 10000..)
    eval_every: int = option(0, help="env steps between evaluations (0: a 25th of --steps)")
    eval_agents: int = option(8, help="agents of the periodic evaluation")
    eval_steps: int = option(1500, help="steps of the periodic evaluation")
    eval_seeds: int = option(2, help="episodes of the periodic evaluation (seeds 10000..)")
    snapshot_every: int = option(1, help="keep OUT/snap_<step>.pt every this many evaluations (0: none)")

    def __post_init__(self):
        one_of(self, "world", WORLDS)
        one_of(self, "dynamics", ("quadrotor", "double_integrator"))
        one_of(self, "noise", ("gaussian", "ou"))
        one_of(self, "pool", ("mean", "max"))
        one_of(self, "head", ("tanh", "softmax"))
        positive_int(
            self,
            "n_agents",
            "n_envs",
            "episode_steps",
            "total_steps",
            "hidden",
            "batch_size",
            "buffer_size",
            "update_every",
            "actor_updates",
            "critic_updates",
            "eval_agents",
            "eval_steps",
            "eval_seeds",
        )
        positive(self, "tau", "actor_lr", "critic_lr", "grad_clip")
        in_range(self, "gamma", 0.0, 1.0, hi_open=True)
        in_range(self, "tau", 0.0, 1.0, lo_open=True)
        non_negative(
            self, "noise_scale", "action_reg", "task_dist_weight", "task_goal_reward", "task_collision_penalty"
        )
        non_negative_int(self, "eval_every", "snapshot_every")


# --------------------------------------------------------------------------- policy
class PICPolicy(PolicyBase):
    """The actor as a ``BatchPolicy``: (N, obs_dim) -> (N, m) physical inputs in the action Box."""

    name = METHOD

    def __init__(self, actor: Actor, layout: ObsLayout, act_high, meta: dict | None = None):
        self.actor = actor
        self.layout = layout
        self.act_high = np.asarray(act_high, dtype=np.float64)
        self.meta = meta or {}

    def act(self, obs: np.ndarray) -> np.ndarray:
        obs = np.asarray(obs, dtype=np.float32)
        if obs.ndim != 2 or obs.shape[1] != self.layout.dim:
            raise ValueError(f"pic expects observations of shape (N, {self.layout.dim}), got {obs.shape}")
        with torch.no_grad():
            a = self.actor(torch.from_numpy(obs)).double().numpy()
        return a * self.act_high

    def save(self, path) -> Path:
        return save_checkpoint(
            path, method=METHOD, config={"actor": self.meta}, state={"actor": self.actor.state_dict()}
        )


def _actor_meta(layout: ObsLayout, cfg: PICConfig, m: int, act_high) -> dict:
    return {
        "arch": f"pic-mlp-{cfg.head}",
        "layout": layout.as_dict(),
        "dynamics": cfg.dynamics,
        "hidden": int(cfg.hidden),
        "m": int(m),
        "act_high": [float(v) for v in act_high],
    }


def policy_from_checkpoint(path, env=None) -> PICPolicy:
    """A PIC checkpoint (a snapshot, ``best``, ``final``, ``last`` or the shipped one) -> its actor's policy."""
    from maicbf_env.dynamics import make_model

    ckpt = load_checkpoint(path, method=METHOD)
    meta = ckpt["config"].get("actor")
    if not isinstance(meta, dict) or meta.get("arch") not in ("pic-mlp-tanh", "pic-mlp-softmax"):
        raise CheckpointError(
            f"checkpoint {path} holds no PIC actor (a 'pic-residual' checkpoint loads with "
            f"policies.load('pic-residual', path=...))"
        )
    try:
        layout = ObsLayout(**meta["layout"])
        head = meta["arch"].rsplit("-", 1)[1]
        actor = Actor(layout, make_model(meta["dynamics"]), int(meta["m"]), int(meta["hidden"]), head)
        high = np.asarray(meta["act_high"], dtype=np.float64)
    except (KeyError, TypeError, ValueError) as err:
        raise CheckpointError(f"checkpoint {path} has an unusable PIC actor description: {err}") from None
    load_state(actor, ckpt["state"].get("actor"), path, "actor")
    if env is not None:
        swarm = env.unwrapped.swarm
        check_layout(path, meta["layout"], swarm.layout)
        if not np.allclose(swarm.action_bounds()[1], high, rtol=1e-5):
            raise CheckpointError(
                f"checkpoint {path} was trained with action bounds +-{list(high)}, the env has "
                f"+-{list(map(float, swarm.action_bounds()[1]))}"
            )
    return PICPolicy(actor.eval(), layout, high, meta)


def load_policy(env=None, *, world: str = "empty", path=None, **kwargs) -> PICPolicy:
    """The shipped PIC actor for ``world`` (``maicbf_env/checkpoints/pic_<world>.pt``) or the one at ``path``."""
    if kwargs:
        raise TypeError(f"pic load_policy got unexpected options {sorted(kwargs)}")
    if path is None:
        if world not in ("empty", "maze"):
            raise ValueError(f"world must be 'empty' or 'maze', got {world!r}")
        path = CHECKPOINT_DIR / f"pic_{world}.pt"
        if not path.is_file():
            raise FileNotFoundError(
                f"no shipped pic checkpoint for the {world} world at {path}; train one with "
                f"`maicbf train pic --world {world}` and pass path="
            )
    return policy_from_checkpoint(path, env)


def load(path: str | os.PathLike, env=None) -> PICPolicy:
    """The policy in the checkpoint at ``path`` (weights only; the actor alone)."""
    return load_policy(env, path=path)


class PICRun(TrainingRun):
    """PIC's training on the shared loop.  Each round steps the ``n_envs`` scenes (one ``vector_env``
    batch per step, every scene's joint transition stored) until the next multiple of
    ``update_every`` env steps, then runs the update rounds crossed.  ``OUT/last.pt`` (networks,
    targets, Adam moments, counters, RNGs) and ``OUT/replay.npz`` are written with each evaluation."""

    def __init__(self, cfg: PICConfig, out, progress: bool = True, command: str = ""):
        from maicbf_env.dynamics import make_model
        from maicbf_env.vector_env import vector_env

        super().__init__(
            out,
            cfg.total_steps,
            cfg.eval_every or max(cfg.update_every, cfg.total_steps // 25),
            progress,
            save_every="evaluation",
        )
        self.cfg, self.command = cfg, command
        torch.manual_seed(cfg.seed)
        self.rng = np.random.default_rng(cfg.seed)
        self.E, self.n = cfg.n_envs, cfg.n_agents
        self.env = vector_env(
            cfg.n_envs,
            n_agents=cfg.n_agents,
            world=cfg.world,
            dynamics=cfg.dynamics,
            max_steps=cfg.episode_steps,
            autoreset=False,
        )
        self.reward = TaskReward(
            self.env, float(cfg.task_dist_weight), float(cfg.task_goal_reward), float(cfg.task_collision_penalty)
        )
        self.swarm = swarm = self.env.unwrapped.swarm
        self.layout, self.m = layout, m = swarm.layout, swarm.n_input
        self.act_high = swarm.action_bounds()[1].astype(np.float64)
        model = make_model(cfg.dynamics)
        self.actor, self.actor_target = (Actor(layout, model, m, cfg.hidden, cfg.head) for _ in range(2))
        self.critic = Critic(layout, model, m, cfg.hidden, cfg.pool)
        self.critic_target = Critic(layout, model, m, cfg.hidden, cfg.pool)
        self.actor_target.load_state_dict(self.actor.state_dict())
        self.critic_target.load_state_dict(self.critic.state_dict())
        self.actor_opt = torch.optim.Adam(self.actor.parameters(), lr=cfg.actor_lr)
        self.critic_opt = torch.optim.Adam(self.critic.parameters(), lr=cfg.critic_lr)
        n, d = self.n, layout.dim
        self.replay = RingBuffer(
            min(cfg.buffer_size, cfg.total_steps + cfg.n_envs), obs=(n, d), act=(n, m), rew=(1,), next_obs=(n, d)
        )
        self.episode, self.updates, self.evals = 0, 0, 0
        self.obs = None
        self.desc, self.title = f"pic {cfg.world} N={n}", f"PIC {cfg.world}, N={n} (E={cfg.n_envs})"
        self.plot_keys = ("train_return", "episode_return", "train_reach_rate", "eval_reach_rate", "q_loss", "q")
        self.recent: dict[str, list[float]] = {
            k: []
            for k in (
                "train_return",
                "episode_return",
                "train_reach_rate",
                "train_collision_rate",
                "q_loss",
                "pi_loss",
                "q",
            )
        }

    # --- collection
    def _reset(self) -> None:
        E, cfg = self.E, self.cfg
        first = int(cfg.seed * 100_003 + self.episode * E)
        obs, _ = self.env.reset(seed=[first + e for e in range(E)])
        self.obs, self.ou = obs.reshape(E * self.n, -1).astype(np.float32), np.zeros((E * self.n, self.m))
        self.reward.reset(self.obs)
        self.ep_train, self.ep_env, self.ep_col = np.zeros(E * self.n), np.zeros(E * self.n), np.zeros(E * self.n, bool)
        self.t = 0

    def _noise(self) -> np.ndarray:
        c = self.cfg
        if c.noise == "ou":  # dx = theta (0 - x) + sigma dW, per agent and input
            self.ou += -0.15 * self.ou + 0.2 * self.rng.standard_normal(self.ou.shape)
            return c.noise_scale * self.ou
        return c.noise_scale * self.rng.standard_normal(self.ou.shape)

    def _collect_step(self) -> None:
        E, n = self.E, self.n
        with torch.no_grad():
            logits = self.actor.logits(torch.from_numpy(self.obs))
            if self.cfg.head == "softmax":  # PIC's exploration: Gumbel noise on the logits
                gumbel = -np.log(-np.log(self.rng.uniform(1e-12, 1.0, logits.shape)))
                a = self.actor.squash(logits + torch.from_numpy(gumbel).float()).double().numpy()
            else:
                a = np.clip(torch.tanh(logits).double().numpy() + self._noise(), -1.0, 1.0)
        res = self.swarm.step(a * self.act_high)  # every scene in one array step
        r_train, r_env = self.reward(res)
        nxt = res.obs.astype(np.float32)
        team = r_train.reshape(E, n).mean(axis=1, keepdims=True)  # the team's reward (PIC's cooperative critic)
        self.replay.add(
            obs=self.obs.reshape(E, n, -1),
            act=a.reshape(E, n, -1).astype(np.float32),
            rew=team,
            next_obs=nxt.reshape(E, n, -1),
        )
        self.ep_train += r_train
        self.ep_env += r_env
        self.ep_col |= res.info["collision_agent"] | res.info["collision_wall"]
        self.obs, self.t, self.step = nxt, self.t + 1, self.step + E
        if res.truncated.all() or res.terminated.all() or self.t >= self.cfg.episode_steps:
            rc = self.recent
            rc["train_return"].append(float(self.ep_train.mean()))
            rc["episode_return"].append(float(self.ep_env.mean()))
            rc["train_reach_rate"].append(float(np.mean(res.info["reached"])))
            rc["train_collision_rate"].append(float(self.ep_col.mean()))
            self.episode += 1
            self._reset()

    # --- updates (PIC's ddpg_vec: the actor's, then the critic's; targets follow both)
    def set_lr(self) -> float:
        c, frac = self.cfg, 1.0
        if c.lr_decay and self.step > c.total_steps / 2:
            frac = max(0.0, 1.0 - (self.step - c.total_steps / 2) / (c.total_steps / 2))
        for opt, lr in ((self.actor_opt, c.actor_lr), (self.critic_opt, c.critic_lr)):
            for g in opt.param_groups:
                g["lr"] = lr * frac
        return frac

    def _batch(self) -> dict[str, torch.Tensor]:
        return {k: torch.from_numpy(v) for k, v in self.replay.sample(self.cfg.batch_size, self.rng).items()}

    def update_actor(self, b: dict) -> tuple[float, float]:
        c = self.cfg
        logits = self.actor.logits(b["obs"])
        q = self.critic(b["obs"], self.actor.squash(logits))  # every agent's action from the actor
        loss = -q.mean() + c.action_reg * (logits**2).mean()
        self.actor_opt.zero_grad()
        loss.backward()
        nn.utils.clip_grad_norm_(self.actor.parameters(), c.grad_clip)
        self.actor_opt.step()
        soft_update(self.actor_target, self.actor, c.tau)
        soft_update(self.critic_target, self.critic, c.tau)
        return loss.item(), q.mean().item()

    def update_critic(self, b: dict) -> float:
        c = self.cfg
        with torch.no_grad():  # episodes end by the time limit only: always bootstrap
            y = b["rew"][:, 0] + c.gamma * self.critic_target(b["next_obs"], self.actor_target(b["next_obs"]))
        loss = ((self.critic(b["obs"], b["act"]) - y) ** 2).mean()
        self.critic_opt.zero_grad()
        loss.backward()
        nn.utils.clip_grad_norm_(self.critic.parameters(), c.grad_clip)
        self.critic_opt.step()
        soft_update(self.critic_target, self.critic, c.tau)
        return loss.item()

    def iterate(self) -> dict:
        c = self.cfg
        if self.obs is None:
            self._reset()
        start = self.step
        stop = min(self.total_steps, (self.step // c.update_every + 1) * c.update_every, self.next_eval)
        while self.step < stop:
            self._collect_step()
        rounds = self.step // c.update_every - start // c.update_every
        if self.replay.size < c.batch_size:  # PIC: updates start once the buffer holds a batch
            rounds = 0
        for _ in range(rounds):
            self.set_lr()
            for _ in range(c.actor_updates):
                pl, q = self.update_actor(self._batch())
                self.recent["pi_loss"].append(pl)
                self.recent["q"].append(q)
            for _ in range(c.critic_updates):
                self.recent["q_loss"].append(self.update_critic(self._batch()))
            self.updates += c.actor_updates + c.critic_updates
        return {}

    # --- evaluation, checkpoints
    def policy(self) -> PICPolicy:
        return PICPolicy(
            self.actor, self.layout, self.act_high, _actor_meta(self.layout, self.cfg, self.m, self.act_high)
        )

    def _meta(self) -> dict:
        return {"actor": _actor_meta(self.layout, self.cfg, self.m, self.act_high), "train": asdict(self.cfg)}

    def _save_actor(self, path: Path, **extra) -> Path:
        return save_checkpoint(
            path,
            method=METHOD,
            config=self._meta(),
            state={"actor": self.actor.state_dict()},
            extra={
                "env_steps": self.step,
                "agent_steps": self.step * self.n,
                "episodes": self.episode * self.E,
                "updates": self.updates,
                "wall_s": round(self.wall, 1),
                "command": self.command,
                **extra,
            },
        )

    def evaluate(self) -> dict:
        c = self.cfg
        row = {
            "episodes": self.episode * self.E,
            "updates": self.updates,
            "lr_frac": round(self.set_lr(), 4),
            "replay": self.replay.size,
        }
        for k, v in self.recent.items():
            if v:
                row[k] = round(float(np.mean(v)), 5)
        ev = evaluate(
            self.policy(),
            {"n_agents": c.eval_agents, "world": c.world, "dynamics": c.dynamics, "max_steps": c.eval_steps},
            seeds=[10_000 + s for s in range(c.eval_seeds)],
        )
        row.update({k: round(v, 4) for k, v in ev.items()})
        row["eval_score"] = ev["eval_reach_rate"] + 0.01 * ev["eval_collision_avoidance_pct"] / 100.0
        self.evals += 1
        if c.snapshot_every and self.evals % c.snapshot_every == 0:
            self._save_actor(self.out / f"snap_{self.step:08d}.pt", eval_reach_rate=ev["eval_reach_rate"])
        self.recent = {k: [] for k in self.recent}
        return row

    def save_best(self) -> None:
        self._save_actor(self.out / "best.pt", eval_score=self.best)

    def save_last(self) -> None:
        state = {
            "actor": self.actor.state_dict(),
            "actor_target": self.actor_target.state_dict(),
            "critic": self.critic.state_dict(),
            "critic_target": self.critic_target.state_dict(),
            "actor_opt": flat_optim(self.actor_opt),
            "critic_opt": flat_optim(self.critic_opt),
            "torch_rng": {"state": torch.get_rng_state()},
        }
        save_checkpoint(
            self.out / "last.pt",
            method=METHOD,
            config=self._meta(),
            state=state,
            extra={
                "step": self.step,
                "episode": self.episode,
                "updates": self.updates,
                "evals": self.evals,
                "best": self.best,
                "wall_s": round(self.wall, 1),
                "command": self.command,
                "rng": json.dumps(self.rng.bit_generator.state),
            },
        )
        save_replay(self.replay, self.out / "replay.npz")

    def restore_last(self) -> None:
        last = self.out / "last.pt"
        if not last.is_file():
            raise FileNotFoundError(f"--resume: no {last} to continue from")
        ck = load_checkpoint(last, method=METHOD)
        saved = {"head": "tanh", **ck["config"].get("train", {})}  # runs before --head were tanh
        for key in ("n_agents", "world", "dynamics", "n_envs", "episode_steps", "hidden", "pool", "head"):
            if saved.get(key) != getattr(self.cfg, key):
                raise CheckpointError(
                    f"{last} was trained with {key}={saved.get(key)!r}, this run has {getattr(self.cfg, key)!r}"
                )
        st = ck["state"]
        for name in ("actor", "actor_target", "critic", "critic_target"):
            load_state(getattr(self, name), st.get(name), last, name)
        try:
            load_optim(self.actor_opt, st["actor_opt"])
            load_optim(self.critic_opt, st["critic_opt"])
            torch.set_rng_state(st["torch_rng"]["state"])
            ex = ck["extra"]
            self.step, self.episode, self.updates = int(ex["step"]), int(ex["episode"]), int(ex["updates"])
            self.evals, self.best, self.wall = int(ex["evals"]), float(ex["best"]), float(ex["wall_s"])
            self.rng.bit_generator.state = json.loads(ex["rng"])
        except (KeyError, ValueError, RuntimeError, TypeError) as err:
            raise CheckpointError(f"checkpoint {last} has unusable training state: {err}") from None
        if not load_replay(self.replay, self.out / "replay.npz"):
            print(
                f"pic: {self.out / 'replay.npz'} missing or unusable: the replay buffer starts empty", file=sys.stderr
            )
        self.obs = None  # a resumed run starts new episodes

    def postfix(self, row: dict) -> dict:
        ret = self.recent["train_return"][-1] if self.recent["train_return"] else row.get("train_return")
        return {} if ret is None else {"ret": f"{ret:.1f}"}


def train(
    config: PICConfig,
    out: str | Path = "runs/pic",
    resume: bool = False,
    progress: bool = True,
    command: str = "",
    ship: str | Path | None = None,
) -> Path:
    """Train PIC; returns the final actor's checkpoint (``out/final.pt``; ``out/last.pt`` resumes);
    ``ship``: also write it there."""
    run = PICRun(config, out, progress=progress, command=command)
    run.run(resume=resume)
    final = run._save_actor(run.out / "final.pt")
    if ship is not None:
        run._save_actor(Path(ship))
    return final


# --------------------------------------------------------------------------- CLI
def parser():
    p = run_parser(METHOD, "train PIC (MADDPG with a permutation-invariant critic) on maicbf_env")
    add_config_arguments(p, PICConfig)
    p.add_argument("--ship", action="store_true", help=f"also write the final actor to {CHECKPOINT_DIR}/pic_<world>.pt")
    return p


def train_cli(argv: list[str] | None = None) -> int:
    """``maicbf train pic --agents 8 --world empty --steps 250000 --envs 16 --out outputs/runs/pic_empty``"""
    from maicbf_env.learning.training import set_torch_threads

    argv = sys.argv[1:] if argv is None else list(argv)
    p = parser()
    a = p.parse_args(argv)
    set_torch_threads(a.threads)
    cfg = build_config(PICConfig, a, p)
    ship = CHECKPOINT_DIR / f"pic_{a.world}.pt" if a.ship else None
    command = "maicbf train pic " + " ".join(shlex.quote(x) for x in argv)
    try:
        path = train(cfg, a.out, resume=a.resume, progress=not a.quiet, command=command, ship=ship)
    except KeyboardInterrupt:
        return 130
    except (FileNotFoundError, CheckpointError) as err:
        print(f"maicbf train pic: {err}", file=sys.stderr)
        return 2
    print(
        json.dumps(
            {"checkpoint": str(path), "log": str(Path(a.out) / "log.csv"), "curve": str(Path(a.out) / "curve.png")}
        )
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(train_cli())
