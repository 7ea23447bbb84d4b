"""MA-ICBF's joint training (controller + neural ICBF, the loss of ``losses.icbf_loss`` term by term)
on ``maicbf_env.vector_env``: E scenes of m agents stepped as one array, filtered in one call.

    python -m maicbf_env.learning.ma_icbf_vector --agents 16 --envs 8 --steps 70000 --out runs/mav_m16

One training step = one batch step of the E scenes (E m agent samples into the ring buffer), then
(every ``update_every`` steps) one Adam step on a batch of buffer samples: the paper's "training
steps", each a batch of scenes.  The data are online, from the swarm the current controller drives
through the sound filter (``ICBFSafetyWrapper(vector_env(...))``); the buffer keeps the applied
(filtered) action and whether the filter changed the proposal, for the loss's filter term.  The
scenes auto-reset (a fresh start / goal draw each) when their episode ends.  Every ``eval_every``
steps a row of training statistics goes to ``log.csv`` (loss terms, the filter's modified and
triggered fractions, collisions) and ``last.pt`` is written; the end writes ``final.pt``, a normal
``ma-icbf`` checkpoint (``load_policy(path=...)``).

Measured budget: see docs/learning.md ("Training").  This module has no per-evaluation rollouts of
its own (``benchmarks/bench_paper.py`` evaluates a checkpoint, with the ablation beside it).
"""

from __future__ import annotations

import argparse
import math
import sys
import time
from pathlib import Path

import numpy as np
import torch

from maicbf_env.argtypes import positive_int
from maicbf_env.config_cli import add_config_arguments, build_config

from .buffer import RingBuffer
from .losses import icbf_loss
from .ma_icbf import MAICBFConfig, MAICBFPolicy
from .training import TrainLog

__all__ = ["train_vector", "main"]


class _Capture:
    """Sits in the vector env's command slot in front of the filter's hook, keeping the applied action."""

    def __init__(self, inner):
        self.inner, self.u, self.modified = inner, None, None
        self.wrapper = getattr(inner, "wrapper", inner)

    def __call__(self, u):
        safe, extra = self.inner(u)
        self.u = np.asarray(safe, dtype=float)
        m = np.asarray(extra.get("filter_modified", np.zeros(len(self.u), bool)), dtype=bool)
        b = np.asarray(extra.get("filter_backup", np.zeros(len(self.u), bool)), dtype=bool)
        self.modified = m.reshape(-1) & ~b.reshape(-1)  # braking-backup rows: no action to imitate
        return safe, extra

    def __getattr__(self, name):
        return getattr(self.inner, name)


def _neighbour_inputs(rows: int, u: np.ndarray, idx: np.ndarray) -> np.ndarray:
    """(R, K, m) the applied inputs of each row's sensed neighbours (index R where absent -> zeros)."""
    upad = np.concatenate([u, np.zeros((1, u.shape[1]))], 0)
    return upad[np.minimum(idx, rows)].astype(np.float32)


# the panels of out/curve.png
CURVE_KEYS = ["frac_filter_triggered", "frac_filter_modified", "loss_filter", "delta_weight_norm", "head_units_alive"]


def _alive_fraction(controller, obs: np.ndarray) -> float:
    """Fraction of the controller head's last hidden units that respond (nonzero and varying) on
    these observations: a dead layer (0) leaves only the output bias to learn."""
    seen = {}
    hook = controller.head[-2].register_forward_hook(lambda m, i, o: seen.__setitem__("h", o))
    with torch.no_grad():
        controller(torch.as_tensor(np.asarray(obs, dtype=np.float32)))
    hook.remove()
    h = seen["h"]
    return float(((h != 0).any(0) & (h.std(0) > 1e-6)).float().mean())


def train_vector(cfg: MAICBFConfig, out, num_envs: int = 8, progress: bool = True, command: str = "") -> MAICBFPolicy:
    from maicbf_env.vector_env import vector_env
    from maicbf_env.wrappers import FilterConfig, ICBFSafetyWrapper

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    torch.manual_seed(cfg.seed)
    kw = {"n_agents": cfg.agents, "world": cfg.world, "dynamics": cfg.dynamics, "max_steps": cfg.episode_steps}
    if cfg.area_size is not None:
        kw["area_size"] = cfg.area_size
    venv = ICBFSafetyWrapper(vector_env(num_envs, **kw), config=FilterConfig(mode=cfg.collect_safety or "mpc-icbf"))
    base = venv.unwrapped
    sw = base.swarm
    R = sw.rows
    policy = MAICBFPolicy(sw.layout, sw.model, cfg, sw.config.agent_radius)
    policy.load_initial_weights(zero_last_layer=cfg.zero_init and not cfg.init_from)
    opt = torch.optim.Adam(policy.parameters(), lr=cfg.lr)
    cap = _Capture(base.command_filter)
    base.command_filter = cap
    lay = sw.layout
    buf = RingBuffer(cfg.buffer, obs=(lay.dim,), u_nb=(lay.n_neighbors, sw.n_input), u_f=(sw.n_input,), modified=())
    rng = np.random.default_rng(cfg.seed)
    gen = torch.Generator().manual_seed(cfg.seed)
    obs, _ = venv.reset(seed=[int(s) for s in rng.integers(1 << 30, size=num_envs)])
    obs = np.asarray(obs).reshape(R, -1)
    noise = cfg.explore_noise * sw.model.u_limit
    log = TrainLog(out, resume=False)
    stats: dict[str, list[float]] = {}
    t0 = time.perf_counter()
    bar = None
    it = range(cfg.steps)
    if progress:
        from tqdm import tqdm

        bar = it = tqdm(
            it,
            desc=f"ma-icbf vector {num_envs} x {cfg.agents} {cfg.world}",
            unit="step",
            file=sys.stderr,
            mininterval=2.0,
        )

    def save(name, step):
        extra = {
            "step": step,
            "wall_s": time.perf_counter() - t0,
            "command": command,
            "env_steps": step,
            "scenes": num_envs,
            "agent_samples": step * R,
        }
        policy.save(out / name, extra=extra)

    for step in it:
        u = policy.act(obs) + rng.normal(0.0, 1.0, (R, sw.n_input)) * noise
        nb_idx = sw.neighbors()[1]  # the neighbours the observation was written from
        o_prev = obs
        obs, rew, term, trunc, info = venv.step(u.reshape(num_envs, cfg.agents, -1))
        obs = np.asarray(obs).reshape(R, -1)
        buf.add(
            obs=o_prev,
            u_nb=_neighbour_inputs(R, cap.u, nb_idx),
            u_f=cap.u.astype(np.float32),
            modified=cap.modified.astype(np.float32),
        )
        trig = info.get("filter_triggered")
        if trig is not None:
            stats.setdefault("frac_filter_triggered", []).append(float(np.mean(trig)))
        stats.setdefault("frac_filter_modified", []).append(float(cap.modified.mean()))
        coll = info.get("collision_agent")
        if coll is not None:
            stats.setdefault("frac_collided", []).append(float(np.mean(coll)))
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
                u_filtered=torch.from_numpy(b["u_f"]),
                modified=torch.from_numpy(b["modified"]) > 0.5,
                progress_gain=policy.progress_gain,
                progress_speed=policy.progress_speed,
            )
            opt.zero_grad(set_to_none=True)
            loss.backward()
            torch.nn.utils.clip_grad_norm_(policy.parameters(), cfg.grad_clip)
            opt.step()
            for k, v in st.items():
                if math.isfinite(v):
                    stats.setdefault(k, []).append(v)
        done = step + 1
        if done % cfg.eval_every == 0 or done == cfg.steps:
            row = {"step": done, "wall_s": round(time.perf_counter() - t0, 1), "agent_samples": done * R}
            row.update({k: float(np.mean(v)) for k, v in stats.items()})
            stats.clear()
            last = policy.controller.head[-1]
            row["delta_weight_norm"] = float(last.weight.detach().norm())
            row["head_units_alive"] = _alive_fraction(policy.controller, obs)
            log.append(**row)
            save("last.pt", done)
            if bar is not None:
                bar.write(f"step {done}: loss {row.get('loss', float('nan')):.4f}")
    save("final.pt", cfg.steps)
    if log.rows:
        log.plot(CURVE_KEYS, title=f"ma-icbf on vector_env: {num_envs} x {cfg.agents} agents, {cfg.world}")
    return policy


# the options of MAICBFConfig this trainer reads, and its own defaults (filter in the loop, the
# filter term on, an update every batch step)
OPTIONS_USED = (
    "agents",
    "world",
    "dynamics",
    "steps",
    "seed",
    "lr",
    "batch",
    "buffer",
    "update_every",
    "episode_steps",
    "explore_noise",
    "eval_every",
    "grad_clip",
    "point_hidden",
    "hidden",
    "activation",
    "pos_scale",
    "area_size",
    "collect_safety",
    "zero_init",
    "init_certificate",
    "init_from",
    "loss",
)
DEFAULTS = {
    "update_every": 1,
    "buffer": 50_000,
    "eval_every": 1000,
    "explore_noise": 0.0,
    "collect_safety": "mpc-icbf",
    "loss.w_filter": 1.0,
    "loss.w_goal_free": 1.0,
}


def parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="python -m maicbf_env.learning.ma_icbf_vector", description=__doc__.split("\n\n")[0]
    )
    p.add_argument("--envs", type=positive_int, default=8, help="scenes per batch step")
    p.add_argument("--threads", type=positive_int, default=1, help="torch CPU threads")
    p.add_argument("--out", required=True, help="folder for the checkpoints and log.csv")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    add_config_arguments(p, MAICBFConfig, include=OPTIONS_USED, defaults=DEFAULTS)
    return p


def main(argv=None) -> int:
    p = parser()
    a = p.parse_args(argv)
    cfg = build_config(MAICBFConfig, a, p)
    torch.set_num_threads(a.threads)
    command = "python -m maicbf_env.learning.ma_icbf_vector " + " ".join(argv if argv is not None else sys.argv[1:])
    train_vector(cfg, a.out, a.envs, progress=not a.quiet, command=command)
    print(f"wrote {Path(a.out) / 'final.pt'}, {Path(a.out) / 'log.csv'}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
