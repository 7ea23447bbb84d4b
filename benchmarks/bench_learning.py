"""MA-ICBF training throughput on this machine: env steps per second, update cost, 70,000-step wall time.

    python benchmarks/bench_learning.py                      # m = 4, 8, 16, maze, 1 torch thread
    python benchmarks/bench_learning.py --agents 16 --env-steps 1000 --updates 100

Times the two halves of ``ma_icbf.train`` separately with the default ``MAICBFConfig``: collecting
(the current controller acts on every agent's observation, the env steps, the neighbours' inputs go
into the ring buffer) and updating (one Adam step on the loss of a ``batch`` sample, with the
second-order autograd the derivative term needs).  The projection for S env steps is
S * collect + (S / update_every) * update, without the periodic evaluation episodes.  On a shared
machine the numbers move with the load: the run prints the 1-minute load average beside them.
Writes ``benchmarks/results/bench_learning.json``.
"""

from __future__ import annotations

import argparse
import os
import platform
import time
from pathlib import Path

import numpy as np
import torch

import maicbf_env
from maicbf_env.io import atomic_write_json
from maicbf_env.learning.buffer import RingBuffer
from maicbf_env.learning.losses import icbf_loss
from maicbf_env.learning.ma_icbf import MAICBFConfig, MAICBFPolicy, _neighbour_inputs


def measure(m: int, world: str, env_steps: int, updates: int, seed: int = 0) -> dict:
    cfg = MAICBFConfig(agents=m, world=world)
    env = maicbf_env.parallel_env(n_agents=m, world=world, max_steps=cfg.episode_steps)
    base, sw = env.unwrapped, env.unwrapped.swarm
    torch.manual_seed(seed)
    pol = MAICBFPolicy(sw.layout, sw.model, cfg, sw.config.agent_radius)
    opt = torch.optim.Adam(pol.parameters(), lr=cfg.lr)
    buf = RingBuffer(cfg.buffer, obs=(sw.layout.dim,), u_nb=(sw.layout.n_neighbors, sw.n_input))
    rng = np.random.default_rng(seed)
    o, _ = base.reset(seed=seed)
    obs = np.stack([o[a] for a in base.possible_agents])
    t0 = time.perf_counter()
    for _ in range(env_steps):
        u = pol.act(obs) + rng.normal(0, 1, (m, sw.n_input)) * cfg.explore_noise * sw.model.u_limit
        buf.add(obs=obs, u_nb=_neighbour_inputs(sw, u))
        obs = base.step_array(u).obs
    collect = (time.perf_counter() - t0) / env_steps
    gen = torch.Generator().manual_seed(seed)
    t0 = time.perf_counter()
    for _ in range(updates):
        b = buf.sample(cfg.batch, rng)
        loss, _ = icbf_loss(
            pol.controller,
            pol.certificate,
            pol.nominal,
            torch.from_numpy(b["obs"]),
            torch.from_numpy(b["u_nb"]),
            sw.layout,
            pol.A_c,
            pol.B_c,
            pol.agent_radius,
            cfg.loss,
            gen,
        )
        opt.zero_grad()
        loss.backward()
        opt.step()
    update = (time.perf_counter() - t0) / updates
    per_step = collect + update / cfg.update_every
    return {
        "agents": m,
        "world": world,
        "collect_ms_per_env_step": collect * 1e3,
        "update_ms": update * 1e3,
        "batch": cfg.batch,
        "update_every": cfg.update_every,
        "env_steps_per_s": 1.0 / per_step,
        "agent_samples_per_s": m / per_step,
        "projected_s_70000": 70000 * per_step,
        "params": sum(p.numel() for p in pol.parameters()),
    }


def measure_vector(m: int, world: str, envs: int, steps: int, seed: int = 0) -> dict:
    """``ma_icbf_vector.train_vector`` (E scenes per training step, filtered, one Adam step each) for
    ``steps`` training steps: its wall time per step and the 70,000-step projection."""
    import tempfile

    from maicbf_env.learning.ma_icbf_vector import train_vector

    cfg = MAICBFConfig(
        agents=m,
        world=world,
        steps=steps,
        seed=seed,
        update_every=1,
        eval_every=steps,
        collect_safety="mpc-icbf",
        zero_init=True,
    )
    import csv

    with tempfile.TemporaryDirectory() as tmp:
        train_vector(cfg, tmp, num_envs=envs, progress=False)
        with open(Path(tmp) / "log.csv") as f:  # the training loop's own clock (set-up and compile excluded)
            wall = float(list(csv.DictReader(f))[-1]["wall_s"])
    return {
        "agents": m,
        "world": world,
        "envs": envs,
        "steps": steps,
        "s_per_step": wall / steps,
        "agent_samples_per_s": steps * envs * m / wall,
        "projected_s_70000": 70000 * wall / steps,
    }


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--agents", type=int, nargs="+", default=[4, 8, 16])
    p.add_argument("--world", default="maze", choices=["maze", "empty", "paper_maze"])
    p.add_argument("--env-steps", type=int, default=600)
    p.add_argument("--updates", type=int, default=60)
    p.add_argument("--threads", type=int, default=1)
    p.add_argument(
        "--vector-envs",
        type=int,
        default=0,
        help="time the vector_env trainer instead (E scenes per training step, --env-steps steps)",
    )
    p.add_argument("--out", default=str(Path(__file__).parent / "results" / "bench_learning.json"))
    a = p.parse_args(argv)
    torch.set_num_threads(a.threads)
    if a.vector_envs:
        rows = []
        print(f"\nMA-ICBF vector_env training throughput, {a.world}, {a.threads} torch thread(s)\n")
        print("| m | scenes | training steps | s / step | agent samples/s | 70,000 steps | load avg |")
        print("|---:|---:|---:|---:|---:|---:|---:|")
        for m in a.agents:
            load = os.getloadavg()[0]
            r = measure_vector(m, a.world, a.vector_envs, a.env_steps)
            r["load_avg_1min"] = load
            rows.append(r)
            print(
                f"| {m} | {a.vector_envs} | {a.env_steps} | {r['s_per_step']:.4f} | {r['agent_samples_per_s']:.0f} | "
                f"{r['projected_s_70000'] / 60:.1f} min | {load:.1f} |"
            )
        atomic_write_json(a.out, {"config": vars(a), "machine": platform.platform(), "vector_rows": rows})
        print(f"wrote {a.out}")
        return 0
    rows = []
    for m in a.agents:
        load = os.getloadavg()[0]
        r = measure(m, a.world, a.env_steps, a.updates)
        r["load_avg_1min"] = load
        rows.append(r)
    print(f"\nMA-ICBF training throughput, {a.world}, {a.threads} torch thread(s), {os.cpu_count()} CPUs\n")
    print("| m | collect ms/env step | update ms (batch) | env steps/s | agent samples/s | 70,000 steps | load avg |")
    print("|---:|---:|---:|---:|---:|---:|---:|")
    for r in rows:
        print(
            f"| {r['agents']} | {r['collect_ms_per_env_step']:.2f} | {r['update_ms']:.1f} ({r['batch']}) | "
            f"{r['env_steps_per_s']:.1f} | {r['agent_samples_per_s']:.0f} | {r['projected_s_70000'] / 60:.1f} min | "
            f"{r['load_avg_1min']:.1f} |"
        )
    atomic_write_json(a.out, {"config": vars(a), "machine": platform.platform(), "rows": rows})
    print(f"wrote {a.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
