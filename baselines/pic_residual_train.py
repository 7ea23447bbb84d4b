"""``pic-residual``'s MADDPG training: the replay buffer, the learner (actor, critic and their
targets), the training run and the export of a run's actor (``baselines/pic_residual.py`` has the
config and the command line)."""

from __future__ import annotations

import os
import sys
import tempfile
from pathlib import Path

import numpy as np
import torch
from torch import nn

from maicbf_env.learning.checkpoint import (
    CheckpointError,
    load_checkpoint,
    load_optimizer_state,
    load_state,
    optimizer_state,
    save_checkpoint,
)
from maicbf_env.learning.training import TrainingRun, evaluate
from maicbf_env.learning.train_reward import TrainReward
from maicbf_env.obs import ObsLayout

from .pic_residual import METHOD, RESIDUAL_MODES, VELOCITY_MODES, PICConfig, PICPolicy, _cfg_dict
from .pic_parts import soft_update
from .pic_residual_nets import ObsFeatures, PICActor, PICCritic, critic_nodes

__all__ = ["Replay", "PICLearner", "PICRun", "train", "export"]


class Replay:
    """Preallocated ring buffer of joint transitions (one row = one env step of all N agents)."""

    KEYS = ("obs", "state", "act", "rew", "next_obs", "next_state", "nom", "next_nom")

    def __init__(self, capacity: int, n: int, obs_dim: int, state_dim: int, m: int):
        self.capacity, self.size, self.ptr = int(capacity), 0, 0
        self.data = {
            "obs": np.zeros((capacity, n, obs_dim), np.float32),
            "state": np.zeros((capacity, n, state_dim), np.float32),
            "act": np.zeros((capacity, n, m), np.float32),
            "rew": np.zeros((capacity, n), np.float32),
            "next_obs": np.zeros((capacity, n, obs_dim), np.float32),
            "next_state": np.zeros((capacity, n, state_dim), np.float32),
            # k(x) in critic units at obs and next_obs (zeros but for the residual modes)
            "nom": np.zeros((capacity, n, m), np.float32),
            "next_nom": np.zeros((capacity, n, m), np.float32),
        }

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


class PICLearner:
    """Networks, targets, optimizers and the updates; everything a resume needs is in ``state()``."""

    def __init__(self, cfg: PICConfig, layout: ObsLayout, swarm_config, m: int, act_high: np.ndarray, model=None):
        self.cfg = cfg
        self.model = model
        self.layout = layout
        self.act_high = np.asarray(act_high, dtype=float)
        self.area = float(swarm_config.area_size)

        def feats():
            return ObsFeatures(layout, cfg.goal_clip, swarm_config.sensing_radius, swarm_config.wall_sensing_radius)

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
        return critic_nodes(
            actor.features(obs),
            state,
            action,
            self.area,
            list(self.layout.pos_idx),
            self.layout.n_state,
            aligned=self.aligned,
        )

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
        soft_update(self.critic_target, self.critic, c.tau)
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
        loss = -q_term + c.action_reg * (logits**2).mean()
        self.actor_opt.zero_grad()
        loss.backward()
        nn.utils.clip_grad_norm_(self.actor.parameters(), c.grad_clip)
        self.actor_opt.step()
        soft_update(self.actor_target, self.actor, c.tau)
        soft_update(self.critic_target, self.critic, c.tau)
        return loss.item(), q.mean().item()

    def critic_action(self, a: torch.Tensor, nom: torch.Tensor) -> torch.Tensor:
        if self.cfg.action in RESIDUAL_MODES:  # the critic judges the total: k(x) + residual
            return torch.clamp(nom + self.cfg.residual_scale * a, -1.0, 1.0)
        return a

    def policy(self) -> PICPolicy:
        v_max = self.cfg.v_scale * float(getattr(self.model, "speed_limit", 0.0) or 0.0)
        return PICPolicy(
            self.actor,
            self.act_high,
            mode=self.cfg.action,
            model=None if self.cfg.action == "direct" else self.model,
            residual_scale=self.cfg.residual_scale,
            v_max=v_max,
            repeat=self.cfg.action_repeat,
        )

    def state(self) -> dict[str, dict]:
        return {
            "actor": self.actor.state_dict(),
            "actor_target": self.actor_target.state_dict(),
            "critic": self.critic.state_dict(),
            "critic_target": self.critic_target.state_dict(),
            "actor_opt": optimizer_state(self.actor_opt),
            "critic_opt": optimizer_state(self.critic_opt),
        }

    def load(self, state: dict, path) -> None:
        for name in ("actor", "actor_target", "critic", "critic_target"):
            load_state(getattr(self, name), state.get(name), path, name)
        try:
            load_optimizer_state(self.actor_opt, state["actor_opt"])
            load_optimizer_state(self.critic_opt, state["critic_opt"])
        except (KeyError, ValueError, RuntimeError) as err:
            raise CheckpointError(f"checkpoint {path} has unusable optimizer state: {err}") from None


def _rng_state(rng: np.random.Generator) -> dict:
    s = rng.bit_generator.state
    return {
        "bit_generator": s["bit_generator"],
        "state": str(s["state"]["state"]),
        "inc": str(s["state"]["inc"]),
        "has_uint32": int(s["has_uint32"]),
        "uinteger": int(s["uinteger"]),
    }


def _set_rng_state(rng: np.random.Generator, d: dict) -> None:
    rng.bit_generator.state = {
        "bit_generator": d["bit_generator"],
        "state": {"state": int(d["state"]), "inc": int(d["inc"])},
        "has_uint32": int(d["has_uint32"]),
        "uinteger": int(d["uinteger"]),
    }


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
        self.train_reward = TrainReward(
            self.env, float(cfg.train_collision_penalty), bool(cfg.cap_progress), float(cfg.collision_margin)
        )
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
        self.plot_keys = (
            "train_return",
            "eval_return",
            "q_loss",
            "eval_reach_rate",
            "eval_collision_avoidance_pct",
            "eval_input_violations",
        )
        self.recent: dict[str, list[float]] = {
            k: [] for k in ("return", "q_loss", "pi_loss", "q", "collided", "violated")
        }
        self.obs = None

    # --- checkpoints
    def _meta(self) -> dict:
        return {"actor": self.behaviour.meta(), "train": _cfg_dict(self.cfg)}

    def save_last(self) -> None:
        st = self.learner.state()
        st["torch_rng"] = {"state": torch.get_rng_state()}
        save_checkpoint(
            self.out / "last.pt",
            method=METHOD,
            config=self._meta(),
            state=st,
            extra={
                "step": self.step,
                "episode": self.episode,
                "updates": self.updates,
                "rng": _rng_state(self.rng),
                "best_return": self.best,
                "best_step": self.best_step,
                "wall_s": round(self.wall, 1),
                "command": self.command,
            },
        )
        self.replay.save(self.out / "replay.npz")

    def restore_last(self) -> None:
        last = self.out / "last.pt"
        if not last.is_file():
            raise FileNotFoundError(f"--resume: no {last} to continue from")
        ck = load_checkpoint(last, method=METHOD)
        saved = ck["config"].get("train", {})
        for key in (
            "n_agents",
            "world",
            "dynamics",
            "max_steps",
            "hidden",
            "pool",
            "action",
            "residual_scale",
            "v_scale",
            "action_repeat",
            "critic_readout",
        ):
            if saved.get(key) != getattr(self.cfg, key):
                raise CheckpointError(
                    f"{last} was trained with {key}={saved.get(key)!r}, this run has {getattr(self.cfg, key)!r}"
                )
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
        save_checkpoint(
            self.out / "best.pt",
            method=METHOD,
            config=self._meta(),
            state={"actor": self.learner.actor.state_dict()},
            extra={"step": self.step, "return": self.best, "step_best": self.step},
        )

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
            self.replay.add(
                obs=obs[e],
                state=d["state"][e],
                act=act[e],
                rew=rew[e],
                nom=nom[e],
                next_obs=nxt[e],
                next_state=self.state[e],
                next_nom=next_nom[e],
            )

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
                self.pending = {
                    "obs": self.obs,
                    "state": self.state,
                    "act": a,
                    "rew": np.zeros(E * n),
                    "nom": beh.nominal(self.obs),
                }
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
            save_checkpoint(
                self.out / "snapshots" / f"pic-residual_{self.cfg.world}_{self.step:07d}.pt",
                method=METHOD,
                config=self._meta(),
                state={"actor": self.learner.actor.state_dict()},
                extra={
                    "env_steps": self.step,
                    "episodes": self.episode,
                    "updates": self.updates,
                    "actor_from_step": self.step,
                    "eval_return": row["eval_return"],
                    "command": self.command,
                },
            )
        self.recent = {k: [] for k in self.recent}
        return row

    def postfix(self, row: dict) -> dict:
        if not self.recent["return"] and "train_return" not in row:
            return {}
        ret = row.get("train_return", self.recent["return"][-1] if self.recent["return"] else float("nan"))
        return {"ret": f"{ret:.2f}"}


def train(config: PICConfig, *, resume: bool = False, progress: bool = True, save_to=None, command: str = "") -> Path:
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
    extra = {
        "env_steps": run.step,
        "episodes": run.episode,
        "updates": run.updates,
        "actor_from_step": chosen,
        "best_eval_return": run.best,
        "wall_s": round(run.wall, 1),
        "command": command,
    }
    final = save_checkpoint(
        out / f"pic-residual_{cfg.world}.pt", method=METHOD, config=meta, state={"actor": actor_state}, extra=extra
    )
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
    extra = {
        "env_steps": ex.get("step"),
        "episodes": ex.get("episode"),
        "updates": ex.get("updates"),
        "actor_from_step": ex.get("step"),
        "exported_from": Path(src).name,
        "command": command,
    }
    return save_checkpoint(dest, method=METHOD, config=ck["config"], state={"actor": actor}, extra=extra)
