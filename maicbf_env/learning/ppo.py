"""PPO pieces shared by the on-policy baselines (MAPPO, InforMARL): a batched multi-env collector,
GAE with truncation bootstrapping, running normalizers (inputs and MAPPO's ValueNorm), the clipped
PPO update, and the training loop (progress bar, CSV log, PNG curve, resumable checkpoints).

The pieces are method-agnostic: a method gives an ``actor`` (``dist(obs) -> Normal`` over actions in
units of the input limits, parameter-shared, local observation only) and a ``critic`` with
``critic_input(obs, states) -> tensor`` (the centralized part: it may read every agent of its env)
and ``forward(critic_input) -> value``.  Rollouts step E scenes of N agents as one
``vector_env`` batch (scene e of iteration i is the ``parallel_env`` of its seed, bit for bit); all
agents of a scene truncate together at ``max_steps``.

    trainer = PPOTrainer(method="mappo", cfg=cfg, actor=actor, critic=critic, u_limit=model.u_limit)
    path = trainer.run(out_dir, resume=False)
"""

from __future__ import annotations

import importlib.resources
import math
import time
from dataclasses import asdict
from pathlib import Path
from typing import Any, Callable

import numpy as np
import torch
from torch import nn

from maicbf_env.obs import ObsLayout
from maicbf_env.policies import PolicyBase

from .checkpoint import (
    CheckpointError,
    check_layout,
    load_checkpoint,
    load_optimizer_state,
    load_state,
    optimizer_state,
    save_checkpoint,
)
from .ppo_config import PPOConfig
from .ppo_math import ObsScale, RunningNorm, ValueNorm, compute_gae, ppo_update
from .train_reward import TaskReward, TrainReward
from .training import TrainingRun, evaluate

__all__ = [
    "RunningNorm",
    "ObsScale",
    "ValueNorm",
    "PPOConfig",
    "compute_gae",
    "ppo_update",
    "PPOTrainer",
    "PPOPolicy",
    "load_ppo_checkpoint",
    "load_ppo_policy",
    "run_cli",
]


def reference_action(model, layout, obs: np.ndarray) -> np.ndarray:
    """k(x) in input-limit units for observations of any leading shape (..., obs_dim) -> (..., m)."""
    flat = obs.reshape(-1, obs.shape[-1]).astype(np.float64)
    u = model.nominal(-layout.waypoint_rel(flat), layout.own_state(flat)) / model.u_limit
    return u.reshape(*obs.shape[:-1], -1).astype(np.float32)


# --------------------------------------------------------------------------- evaluation policy
class PPOPolicy(PolicyBase):
    """A trained actor as a ``BatchPolicy``: the mean action (deterministic) in physical units,
    clipped to the env's action Box (+-``action_scale`` x the input limits, as SB3 clips).
    Only the actor is kept: the centralized critic is a training device and never needed here."""

    def __init__(
        self,
        actor: nn.Module,
        model,
        layout,
        name: str,
        action_scale: float = 3.0,
        deterministic: bool = True,
        residual: bool = False,
    ):
        self.actor = actor.eval()
        self.model = model
        self.residual = bool(residual)
        u_limit = model.u_limit
        self.layout = layout
        self.u_limit = np.asarray(u_limit, dtype=np.float64)
        self.action_scale = float(action_scale)
        self.name = name
        self.deterministic = deterministic
        self._gen = torch.Generator().manual_seed(0)

    def reset(self, n_agents: int, seed: int | None = None) -> None:
        self._gen.manual_seed(0 if seed is None else int(seed))

    def act(self, obs: np.ndarray) -> np.ndarray:
        obs = np.asarray(obs, dtype=np.float32)
        if obs.ndim != 2 or obs.shape[1] != self.layout.dim:
            raise ValueError(f"{self.name} expects observations of shape (N, {self.layout.dim}), got {obs.shape}")
        offset = torch.from_numpy(reference_action(self.model, self.layout, obs)) if self.residual else None
        with torch.no_grad():
            dist = self.actor.dist(torch.from_numpy(obs), offset)
            a = (
                dist.mean
                if self.deterministic
                else dist.mean + dist.stddev * torch.randn(dist.mean.shape, generator=self._gen)
            )
        a = a.double().numpy()
        return np.clip(a, -self.action_scale, self.action_scale) * self.u_limit


def load_ppo_checkpoint(
    path, method: str, build: Callable[[dict, Any], tuple[nn.Module, nn.Module]], env=None
) -> tuple[nn.Module, dict]:
    """Read a PPO checkpoint weights-only and rebuild its actor (the critic is not loaded).
    ``build(config, layout) -> (actor, critic)``; with ``env``, the layout must match the stored one."""
    ckpt = load_checkpoint(path, method=method)
    cfg, extra = ckpt["config"], ckpt["extra"]
    stored = extra.get("layout")
    if not isinstance(stored, dict):
        raise CheckpointError(f"checkpoint {path} has no observation layout")
    layout = ObsLayout(**stored)
    if env is not None:
        check_layout(path, stored, ObsLayout.of(env))
    actor, _ = build(cfg, layout)
    load_state(actor, ckpt["state"].get("actor"), path, "actor")
    return actor, ckpt


# --------------------------------------------------------------------------- trainer
class PPOTrainer(TrainingRun):
    """Collect E envs x T steps with the shared actor, update with PPO, log, evaluate, checkpoint.

    ``cfg`` is the method's config dataclass: it must carry the PPOConfig fields and ``n_agents``,
    ``world``, ``dynamics``, ``n_envs``, ``episode_steps``, ``total_steps`` (env steps: one step of one
    env of N agents), ``seed``, ``eval_every``, ``eval_agents``, ``eval_steps``, ``eval_seeds``."""

    def __init__(
        self,
        method: str,
        cfg,
        build: Callable[[dict, Any], tuple[nn.Module, nn.Module]],
        progress: bool = True,
        command: str = "",
    ):
        from maicbf_env.vector_env import vector_env

        self.method, self.cfg, self.build = method, cfg, build
        self.progress, self.command = progress, command
        if hasattr(cfg, "__post_init__"):  # the config's own checks, again: it may have been changed since
            cfg.__post_init__()
        torch.manual_seed(cfg.seed)
        # the E training scenes stepped as one batch (each scene is the parallel_env of its seed)
        self.venv = vector_env(
            cfg.n_envs,
            n_agents=cfg.n_agents,
            world=cfg.world,
            dynamics=cfg.dynamics,
            max_steps=cfg.episode_steps,
            autoreset=False,
        )
        # the training reward: the env's with the training-only changes of the config (per row)
        if getattr(cfg, "reward", "env") == "task":
            tr = cfg.task_reward
            self.train_reward = TaskReward(
                self.venv, float(tr.dist_weight), float(tr.goal_reward), float(tr.collision_penalty)
            )
        else:
            er = cfg.env_reward
            self.train_reward = TrainReward(
                self.venv, float(er.collision_penalty), bool(er.cap_progress), float(er.collision_margin)
            )
        base = self.venv.unwrapped
        self.layout = base.layout
        self.model = base.swarm.model
        self.u_limit = torch.as_tensor(self.model.u_limit, dtype=torch.float32)
        self.scale = float(base.swarm.config.action_scale)
        self.actor, self.critic = build(asdict(cfg), self.layout)
        self.value_norm = ValueNorm() if cfg.value_norm else None
        self.opt = torch.optim.Adam(
            list(self.actor.parameters()) + list(self.critic.parameters()), lr=cfg.lr, eps=cfg.adam_eps
        )
        self.rng = torch.Generator().manual_seed(cfg.seed)
        self.step = 0  # env steps so far
        self.iteration = 0
        self.episodes = 0
        self.wall = 0.0
        self.best = -math.inf

    # ---- env plumbing (numpy arrays per env, stacked (E, N, .))
    def _reset_envs(self) -> np.ndarray:
        E = self.cfg.n_envs
        first = int(self.cfg.seed * 100_003 + self.episodes * E)
        obs, _ = self.venv.reset(seed=[first + e for e in range(E)])
        self.train_reward.reset(obs.reshape(E * self.cfg.n_agents, -1))
        self.episodes += 1
        return obs.astype(np.float32)

    def _states(self) -> np.ndarray:
        return self.venv.state()

    def collect(self) -> tuple[dict, dict]:
        """One iteration: every env runs one whole episode of ``episode_steps`` steps."""
        cfg = self.cfg
        T, E, N = cfg.episode_steps, cfg.n_envs, cfg.n_agents
        obs = torch.from_numpy(self._reset_envs())
        keys = ("obs", "critic_in", "act", "logp", "values", "rewards", "next_values", "ends", "offset")
        buf: dict[str, list] = {k: [] for k in keys}
        ep_ret = torch.zeros(E, N)  # the training reward
        env_ret = torch.zeros(E, N)  # the env's own reward
        info_sums = {"collision": 0.0, "violation": 0.0}
        reached = None
        swarm = self.venv.swarm
        self.timing = {"env_s": 0.0, "net_s": 0.0}
        for t in range(T):
            t_net = time.perf_counter()
            offset = torch.from_numpy(reference_action(self.model, self.layout, obs.numpy())) if cfg.residual else None
            with torch.no_grad():
                dist = self.actor.dist(obs, offset)
                act = dist.sample()
                logp = dist.log_prob(act).sum(-1)
                cin = self.critic.critic_input(obs, torch.from_numpy(self._states()))
                v = self.critic(cin)
            u = (act.clamp(-self.scale, self.scale) * self.u_limit).double().numpy()
            t_env = time.perf_counter()
            self.timing["net_s"] += t_env - t_net
            res = swarm.step(u.reshape(E * N, -1))  # every scene in one array step
            self.timing["env_s"] += time.perf_counter() - t_env
            nobs = torch.from_numpy(res.obs.reshape(E, N, -1).astype(np.float32))
            train_rew, env_rew = self.train_reward(res)
            rew = torch.from_numpy(train_rew.reshape(E, N))
            done = bool(res.truncated.all()) or t == T - 1
            for k, x in zip(("obs", "critic_in", "act", "logp", "values", "rewards"), (obs, cin, act, logp, v, rew)):
                buf[k].append(x)
            buf["ends"].append(torch.full((E, N), float(done)))
            if offset is not None:
                buf["offset"].append(offset)
            ep_ret += rew
            env_ret += torch.from_numpy(env_rew.reshape(E, N))
            col = res.info["collision_agent"] | res.info["collision_wall"]
            info_sums["collision"] += float(col.mean())
            info_sums["violation"] += float(res.info["input_violation"].mean())
            reached = res.info["reached"].mean()
            obs = nobs
            if done:
                break
        # V(s_{t+1}) is the next step's value within the episode; at the (time-limit) end the value
        # of the final observation bootstraps the return
        with torch.no_grad():
            v_final = self.critic(self.critic.critic_input(obs, torch.from_numpy(self._states())))
        buf["next_values"] = buf["values"][1:] + [v_final]
        steps = len(buf["obs"])
        data = {k: torch.stack(v) for k, v in buf.items() if v}  # (T, E, N, ...)
        vn = self.value_norm
        den = (lambda x: vn.denormalize(x)) if vn is not None else (lambda x: x)
        with torch.no_grad():
            adv, ret = compute_gae(
                data["rewards"], den(data["values"]), den(data["next_values"]), data["ends"], cfg.gamma, cfg.gae_lambda
            )
        flat = {
            k: data[k].reshape(steps * E, *data[k].shape[2:])
            for k in ("obs", "critic_in", "act", "logp", "values", "offset")
            if k in data
        }
        flat["adv"] = adv.reshape(steps * E, N)
        flat["returns"] = ret.reshape(steps * E, N)
        self.step += steps * E
        roll = {
            "episode_return": float(env_ret.mean()),
            "train_return": float(ep_ret.mean()),
            "collision_rate": info_sums["collision"] / steps,
            "violation_rate": info_sums["violation"] / steps,
            "train_reach_rate": float(reached),
            "action_std": float(self.actor.log_std.detach().exp().mean()),
        }
        return flat, roll

    # ---- checkpoints
    def _config(self) -> dict:
        return asdict(self.cfg)

    def save(self, path: Path, **extra) -> Path:
        state = {
            "actor": self.actor.state_dict(),
            "critic": self.critic.state_dict(),
            "optimizer_state": optimizer_state(self.opt),
        }
        if self.value_norm is not None:
            state["value_norm"] = self.value_norm.state_dict()
        return save_checkpoint(
            path,
            method=self.method,
            config=self._config(),
            state=state,
            extra={
                "layout": self.layout.as_dict(),
                "env_steps": self.step,
                "agent_steps": self.step * self.cfg.n_agents,
                "iteration": self.iteration,
                "episodes": self.episodes,
                "wall_s": round(self.wall, 1),
                "rng": int(torch.randint(0, 2**31 - 1, (1,), generator=self.rng)),
                "command": self.command,
                **extra,
            },
        )

    def restore(self, path: Path) -> None:
        ckpt = load_checkpoint(path, method=self.method)
        check_layout(path, ckpt["extra"].get("layout"), self.layout)
        for k in ("n_agents", "world", "dynamics", "n_envs", "episode_steps"):
            if ckpt["config"].get(k) != getattr(self.cfg, k):
                raise CheckpointError(
                    f"cannot resume from {path}: it was trained with {k}={ckpt['config'].get(k)!r}, "
                    f"this run has {k}={getattr(self.cfg, k)!r}"
                )
        load_state(self.actor, ckpt["state"].get("actor"), path, "actor")
        load_state(self.critic, ckpt["state"].get("critic"), path, "critic")
        if self.value_norm is not None:
            load_state(self.value_norm, ckpt["state"].get("value_norm"), path, "value_norm")
        load_optimizer_state(self.opt, ckpt["state"].get("optimizer_state", {}))
        ex = ckpt["extra"]
        self.step, self.iteration = int(ex["env_steps"]), int(ex["iteration"])
        self.episodes, self.wall = int(ex["episodes"]), float(ex["wall_s"])
        self.best = float(ex.get("best_score", -math.inf))
        self.rng.manual_seed(int(ex["rng"]))
        torch.manual_seed(int(ex["rng"]))

    # ---- the loop
    def run(self, out_dir: str | Path, resume: bool = False, final_path: str | Path | None = None) -> Path:
        """Train to ``cfg.total_steps`` env steps on the shared loop (``TrainingRun``):
        ``out_dir/last.pt`` every iteration (resume point), ``out_dir/best.pt`` at the best
        evaluation, ``final_path`` (default ``out_dir/final.pt``) at the end: the last policy (the
        curve says whether it flattened)."""
        cfg = self.cfg
        self.out = Path(out_dir)
        self.out.mkdir(parents=True, exist_ok=True)
        self.total_steps = int(cfg.total_steps)
        per_iter = cfg.n_envs * cfg.episode_steps
        self.eval_every = int(cfg.eval_every or max(per_iter, cfg.total_steps // 10))
        self.save_every = "iteration"
        self.desc, self.title = (
            f"{self.method} {cfg.world} N={cfg.n_agents}",
            f"{self.method} {cfg.world} N={cfg.n_agents}",
        )
        self.plot_keys = (
            "episode_return",
            "train_return",
            "eval_return",
            "eval_reach_rate",
            "eval_collision_avoidance_pct",
            "collision_rate",
            "action_std",
        )
        TrainingRun.run(self, resume=resume)
        final = Path(final_path) if final_path else self.out / "final.pt"
        return self.save(final, best_score=self.best)

    # ---- what the shared loop (TrainingRun) asks of a method
    def iterate(self) -> dict:
        """One PPO iteration: every scene runs one whole episode, then the update."""
        cfg = self.cfg
        t0 = time.perf_counter()
        if getattr(cfg, "lr_decay", False):  # MAPPO's linear decay, by env steps done
            for g in self.opt.param_groups:
                g["lr"] = cfg.lr * max(0.0, 1.0 - self.step / cfg.total_steps)
        batch, roll = self.collect()
        t1 = time.perf_counter()
        stats = ppo_update(self.actor, self.critic, self.opt, batch, cfg, self.value_norm, self.rng)
        # input statistics move only between iterations, so the behaviour policy's log-probs
        # and values stay those of the network that is updated
        self.actor.update_norm(batch["obs"])
        self.critic.update_norm(batch["critic_in"])
        self.iteration += 1
        self._roll = roll
        return {
            "iteration": self.iteration,
            **{k: round(v, 5) for k, v in roll.items()},
            **{k: round(v, 5) for k, v in stats.items()},
            "lr": round(self.opt.param_groups[0]["lr"], 7),
            "collect_s": round(t1 - t0, 2),
            "update_s": round(time.perf_counter() - t1, 2),
            "collect_env_s": round(self.timing["env_s"], 2),
            "collect_net_s": round(self.timing["net_s"], 2),
        }

    def evaluate(self) -> dict:
        cfg = self.cfg
        ev = evaluate(
            self.policy(),
            {"n_agents": cfg.eval_agents, "world": cfg.world, "dynamics": cfg.dynamics, "max_steps": cfg.eval_steps},
            seeds=[10_000 + s for s in range(cfg.eval_seeds)],
        )
        score = ev["eval_reach_rate"] + 0.01 * ev["eval_collision_avoidance_pct"] / 100.0
        return {**{k: round(v, 4) for k, v in ev.items()}, "eval_score": score}

    def save_best(self) -> None:
        self.save(self.out / "best.pt", best_score=self.best)

    def save_last(self) -> None:
        self.save(self.out / "last.pt", best_score=self.best)
        if getattr(self.cfg, "snapshot_every", 0) and self.iteration % self.cfg.snapshot_every == 0:
            self.save(self.out / f"iter_{self.iteration:04d}.pt", best_score=self.best)

    def restore_last(self) -> None:
        last = self.out / "last.pt"
        if not last.is_file():
            raise FileNotFoundError(f"--resume: no {last} to continue from")
        self.restore(last)

    def postfix(self, row: dict) -> dict:
        return {"ret": f"{row['episode_return']:.2f}", "reach": f"{row['train_reach_rate']:.2f}"}

    def policy(self) -> PPOPolicy:
        actor, _ = self.build(self._config(), self.layout)
        actor.load_state_dict(self.actor.state_dict())
        return PPOPolicy(
            actor, self.model, self.layout, self.method, action_scale=self.scale, residual=self.cfg.residual
        )


# --------------------------------------------------------------------------- loading and CLI
def load_ppo_policy(
    method: str, build_fn, env, world: str, path, deterministic: bool = True, variant: str | None = None
) -> PPOPolicy:
    """The shipped ``<method>_<world>.pt`` (``variant="residual"``: ``<method>-residual_<world>.pt``,
    this project's k(x)-plus-residual version), or the checkpoint at ``path``, as a ``PPOPolicy``
    (actor only)."""
    if variant not in (None, "residual"):
        raise ValueError(f"{method} variant must be None or 'residual', got {variant!r}")
    if path is None:
        if world not in ("empty", "maze"):
            raise ValueError(f"world must be 'empty' or 'maze', got {world!r}")
        stem = method if variant is None else f"{method}-{variant}"
        path = Path(str(importlib.resources.files("maicbf_env") / "checkpoints")) / f"{stem}_{world}.pt"
        if not path.is_file():
            raise FileNotFoundError(
                f"no shipped {stem} checkpoint for the {world} world at {path}; "
                f"train one with `maicbf train {method} --world {world}` and pass path="
            )
    actor, ckpt = load_ppo_checkpoint(path, method, build_fn, env=env)
    from maicbf_env.dynamics import make_model

    model = make_model(ckpt["config"]["dynamics"])
    return PPOPolicy(
        actor,
        model,
        ObsLayout(**ckpt["extra"]["layout"]),
        method,
        deterministic=deterministic,
        residual=bool(ckpt["config"].get("residual", False)),
    )


# the command line lives in ppo_cli.py (re-exported here)
from .ppo_cli import run_cli  # noqa: E402
