"""Many scenes in one batched step against a Python loop over small envs (ratios side by side).

    python benchmarks/bench_vector.py [--scenes 256] [--agents 8] [--world maze] [--repeats 5]

Prints the median step time of: the loop over E ``parallel_env(n_agents=N)`` batch steps; one
``vector_env(E, N)`` step; the same through ``ICBFSafetyWrapper`` (both); and E = 1 x N = 1024 against
``parallel_env(n_agents=1024)``; and one MAPPO iteration on E x N split into env, network and update
time.  Agent-steps/s = E N / median step time.
"""

from __future__ import annotations

import argparse
import time

import numpy as np

import maicbf_env
from maicbf_env.wrappers import ICBFSafetyWrapper


def median_step(step, actions, steps: int) -> float:
    times = []
    for t in range(steps):
        t0 = time.perf_counter()
        step(actions[t % len(actions)])
        times.append(time.perf_counter() - t0)
    return float(np.median(times))


def nominal_like(rng, shape, limit):
    return rng.uniform(-0.5, 0.5, shape) * limit


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--scenes", type=int, default=256)
    p.add_argument("--agents", type=int, default=8)
    p.add_argument("--world", default="maze")
    p.add_argument("--steps", type=int, default=60, help="timed steps per measurement")
    p.add_argument("--big", type=int, default=1024, help="N of the E = 1 comparison")
    p.add_argument("--mappo-steps", type=int, default=50, help="episode steps of the MAPPO split (0: skip it)")
    a = p.parse_args(argv)
    E, N = a.scenes, a.agents
    rng = np.random.default_rng(0)
    opts = dict(world=a.world, max_steps=100000)
    rows = []

    loop = [maicbf_env.parallel_env(n_agents=N, **opts) for _ in range(E)]
    for k, e in enumerate(loop):
        e.reset(seed=k)
    lim = loop[0].swarm.model.u_limit
    acts = [nominal_like(rng, (E, N, len(lim)), lim) for _ in range(8)]

    def loop_step(u):
        for k, e in enumerate(loop):
            e.step_array(u[k])

    names = loop[0].possible_agents

    def dict_loop_step(u):
        for k, e in enumerate(loop):
            e.step(dict(zip(names, u[k])))

    t_dict = median_step(dict_loop_step, acts, 5)
    venv = maicbf_env.vector_env(E, n_agents=N, **opts)
    venv.reset(seed=0)
    t_loop = median_step(loop_step, acts, max(5, a.steps // 6))
    t_vec = median_step(venv.step, acts, a.steps)
    rows.append(("env only", t_loop, t_vec))
    rows.append(("env only, dict loop", t_dict, t_vec))

    floop = [ICBFSafetyWrapper(maicbf_env.parallel_env(n_agents=N, **opts)) for _ in range(E)]
    for k, e in enumerate(floop):
        e.reset(seed=k)

    def floop_step(u):
        for k, e in enumerate(floop):
            e.step_array(u[k])

    fvec = ICBFSafetyWrapper(maicbf_env.vector_env(E, n_agents=N, **opts))
    fvec.reset(seed=0)
    t_floop = median_step(floop_step, acts, max(5, a.steps // 6))
    t_fvec = median_step(fvec.step, acts, a.steps)
    rows.append(("through the filter", t_floop, t_fvec))

    print(f"E = {E} scenes x N = {N} agents, {a.world}: median step time (ms), agent-steps/s")
    print(f"{'':<20} {'loop of parallel_env':>22} {'vector_env':>12} {'ratio':>7} {'vector agent-steps/s':>22}")
    for name, tl, tv in rows:
        print(f"{name:<20} {tl * 1e3:>22.2f} {tv * 1e3:>12.2f} {tl / tv:>6.1f}x {E * N / tv:>22,.0f}")

    big_opts = dict(world=a.world, max_steps=100000)
    pe = maicbf_env.parallel_env(n_agents=a.big, **big_opts)
    pe.reset(seed=0)
    ve = maicbf_env.vector_env(1, n_agents=a.big, **big_opts)
    ve.reset(seed=0)
    bacts = [nominal_like(rng, (1, a.big, len(lim)), lim) for _ in range(8)]
    t_p, t_v = [], []
    for t in range(2 * a.steps):  # interleaved step by step: the machine's noise hits both alike
        u = bacts[t % len(bacts)]
        t0 = time.perf_counter()
        pe.step_array(u[0])
        t_p.append(time.perf_counter() - t0)
        t0 = time.perf_counter()
        ve.step(u)
        t_v.append(time.perf_counter() - t0)
    tp, tv = float(np.median(t_p)), float(np.median(t_v))
    print(f"E = 1 x N = {a.big}: parallel_env {tp * 1e3:.2f} ms, vector_env {tv * 1e3:.2f} ms, ratio {tv / tp:.3f}")
    if a.mappo_steps:
        mappo_split(E, N, a.world, a.mappo_steps)


def mappo_split(E: int, N: int, world: str, steps: int) -> None:
    """One MAPPO iteration on E x N: where the time goes (env step vs networks vs PPO update)."""
    import tempfile

    from maicbf_env.baselines import mappo
    from maicbf_env.learning.ppo import PPOTrainer
    from maicbf_env.learning.training import set_torch_threads

    set_torch_threads(2)
    cfg = mappo.MAPPOConfig(
        n_agents=N,
        n_envs=E,
        world=world,
        episode_steps=steps,
        total_steps=E * steps,
        eval_every=10**12,
        eval_agents=N,
        eval_steps=10,
        eval_seeds=1,
    )
    trainer = PPOTrainer("mappo", cfg, mappo.build, progress=False)
    with tempfile.TemporaryDirectory() as out:
        trainer.run(out)
        import csv

        row = next(csv.DictReader(open(f"{out}/log.csv")))
    env_s, net_s = float(row["collect_env_s"]), float(row["collect_net_s"])
    upd_s = float(row["update_s"])
    total = float(row["collect_s"]) + upd_s
    print(
        f"MAPPO, one iteration of E = {E} x N = {N} x {steps} steps ({E * N * steps:,} agent-steps): "
        f"env {env_s:.2f} s, networks in collection {net_s:.2f} s, PPO update {upd_s:.2f} s; "
        f"networks {100 * (net_s + upd_s) / total:.0f} % of {total:.2f} s"
    )


if __name__ == "__main__":
    main()
