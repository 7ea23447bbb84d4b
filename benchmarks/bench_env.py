"""Step-time benchmark of the batched core and the PettingZoo dict API.

For each swarm size N this builds ``maicbf_env.parallel_env(n_agents=N, ...)`` and times, side by
side in the same run, the MEDIAN wall time (``time.perf_counter``) of

* the batch API ``env.unwrapped.swarm.step(actions)`` with an (N, m) array,
* the dict API ``env.step(actions_dict)``, and
* ``dict_before``: a per-agent reference implementation of the dict API (``LegacyDictEnv`` below:
  per-agent action conversion and per-agent info comprehension, without the whole-swarm fast
  paths), on the same core, so that the fast paths' gain is measured side by side in the same run.

Each API steps its own environment; per repeat the three are reset with the same seed (so they
follow the same trajectory), stepped ``--warmup`` untimed steps and then ``--steps`` timed ones,
interleaved in chunks of 5 steps with the order rotating, so that a change of the machine's load
(it is shared) hits the three alike.  Actions come from the
nominal (saturated LQR) controller towards each agent's waypoint,
``swarm.model.nominal(-layout.waypoint_rel(obs), swarm.state)``, recomputed before every step OUTSIDE the
timed region, so only the environment step is timed.  Agents start at rest and reach cruise speed
after ~100 steps; ``--warmup 100`` (the default) times that steady state (the simulator keeps per-agent caches
that are refreshed as agents move, so its cost depends a little on how fast they move).

    python benchmarks/bench_env.py                          # maze, quadrotor, N = 64 ... 10000
    python benchmarks/bench_env.py --sizes 1024 10000 --steps 100 --repeats 3
    python benchmarks/bench_env.py --sizes 1024 10000 --warmup 0     # agents from rest

Prints a markdown table and writes it as JSON to ``benchmarks/results/bench_env.json``.  The
machine's load average is recorded too: timings on a shared machine are only as quiet as it is.
"""

from __future__ import annotations

import argparse
import gc
import os
import platform
import time
from pathlib import Path

import numpy as np

from maicbf_env.io import atomic_write_json

import maicbf_env

try:  # progress over sizes, only if tqdm is installed
    from tqdm import tqdm
except ImportError:  # pragma: no cover

    def tqdm(it, **_):
        return it


class LegacyDictEnv(maicbf_env.MAICBFParallelEnv):
    """The dict API without its whole-swarm fast paths (per-agent ``actions_to_array`` and
    ``_dicts``, as in commit 83bb8bf): the benchmark's per-agent reference, ``dict_before``."""

    def actions_to_array(self, actions: dict) -> np.ndarray:
        unknown = [a for a in actions if a not in self._agent_index]
        if unknown:
            raise ValueError(f"unknown agent(s) in actions: {unknown[:5]}")
        missing = [a for a in self.agents if a not in actions]
        if missing:
            raise ValueError(f"missing action(s) for agent(s): {missing[:5]}")
        m = self.swarm.n_input
        arr = np.empty((self.swarm.n, m))
        for a, v in actions.items():
            v = np.asarray(v, dtype=float)
            if v.shape != (m,):
                raise ValueError(f"action for {a} must have shape ({m},), got {v.shape}")
            if not np.all(np.isfinite(v)):
                raise ValueError(f"action for {a} is not finite: {v}")
            arr[self._agent_index[a]] = v
        return arr

    def _dicts(self, obs: np.ndarray, info: dict):
        names = self.possible_agents
        obs_d = dict(zip(names, obs))
        cols = {k: v.tolist() for k, v in info.items()}
        infos = {a: {k: cols[k][i] for k in cols} for i, a in enumerate(names)}
        return obs_d, infos


def nominal_actions(swarm, obs: np.ndarray) -> np.ndarray:
    """Nominal controller towards the waypoint block of the observation: a fixed (N, m) array."""
    return np.ascontiguousarray(swarm.model.nominal(-swarm.layout.waypoint_rel(obs).astype(float), swarm.state))


def bench_size(
    n_agents: int, world: str, dynamics: str, steps: int, warmup: int, repeats: int, seed: int, chunk: int = 5
) -> dict:
    """Median step times of the three APIs, each on its own environment (the same seed, so the same
    trajectory), timed interleaved in chunks of ``chunk`` steps (the order rotating every chunk), so
    that a change of the machine's load hits the three alike."""
    kw = dict(n_agents=n_agents, world=world, dynamics=dynamics, max_steps=10**6)
    apis = ("batch", "dict", "dict_before")
    envs = {
        "batch": maicbf_env.parallel_env(**kw),
        "dict": maicbf_env.parallel_env(**kw),
        "dict_before": LegacyDictEnv(**kw),
    }
    names = envs["batch"].possible_agents
    times = {a: [] for a in apis}

    def step(api, obs, timed):
        env = envs[api]
        swarm = env.unwrapped.swarm
        u = nominal_actions(swarm, obs)  # outside the timed region
        if api == "batch":
            t0 = time.perf_counter()
            obs = swarm.step(u).obs
            t1 = time.perf_counter()
        else:
            act = dict(zip(names, u))
            t0 = time.perf_counter()
            obs_d = env.step(act)[0]
            t1 = time.perf_counter()
            obs = np.stack([obs_d[a] for a in names])
        if timed:
            times[api].append(t1 - t0)
        return obs

    for rep in range(repeats):
        obs = {}
        for api in apis:
            obs_d, _ = envs[api].reset(seed=seed + rep)
            obs[api] = np.stack([obs_d[a] for a in names])
            for _ in range(warmup):
                obs[api] = step(api, obs[api], False)
        gc.collect()
        for c, k0 in enumerate(range(0, steps, chunk)):
            for api in apis[c % 3 :] + apis[: c % 3]:
                for _ in range(min(chunk, steps - k0)):
                    obs[api] = step(api, obs[api], True)
    for e in envs.values():
        e.close()
    b = float(np.median(times["batch"])) * 1e3
    dct = float(np.median(times["dict"])) * 1e3
    old = float(np.median(times["dict_before"])) * 1e3
    return {
        "dict_before_ms": old,
        "dict_before_over_batch": old / b,
        "n_agents": n_agents,
        "batch_ms": b,
        "batch_us_per_agent": b * 1e3 / n_agents,
        "dict_ms": dct,
        "dict_over_batch": dct / b,
        "batch_ms_mean": float(np.mean(times["batch"])) * 1e3,
        "batch_ms_min": float(np.min(times["batch"])) * 1e3,
        "dict_ms_min": float(np.min(times["dict"])) * 1e3,
        "dict_before_ms_min": float(np.min(times["dict_before"])) * 1e3,
        "samples": len(times["batch"]),
    }


def main(argv=None) -> dict:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--sizes", type=int, nargs="+", default=[64, 256, 1024, 4096, 10000])
    p.add_argument("--world", default="maze", choices=["maze", "empty", "paper_maze"])
    p.add_argument("--dynamics", default="quadrotor", choices=["quadrotor", "double_integrator"])
    p.add_argument("--steps", type=int, default=50, help="timed steps per repeat and API")
    p.add_argument(
        "--warmup", type=int, default=100, help="untimed steps before timing (per repeat); 100: agents at cruise speed"
    )
    p.add_argument("--repeats", type=int, default=1, help="episodes (resets) per size; medians pool all")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", default=str(Path(__file__).resolve().parent / "results" / "bench_env.json"))
    args = p.parse_args(argv)

    load_before = os.getloadavg()
    rows = [
        bench_size(n, args.world, args.dynamics, args.steps, args.warmup, args.repeats, args.seed)
        for n in tqdm(args.sizes, desc="sizes", leave=False)
    ]
    load_after = os.getloadavg()

    print(
        f"\nworld={args.world} dynamics={args.dynamics} steps={args.steps} warmup={args.warmup} "
        f"repeats={args.repeats} (load average {load_before[0]:.2f} -> {load_after[0]:.2f}, "
        f"{os.cpu_count()} CPUs)\n"
    )
    print(
        "| N | batch step ms (median) | batch us per agent | dict step ms, before | dict/batch, before "
        "| dict step ms, after | dict/batch, after |"
    )
    print("|---:|---:|---:|---:|---:|---:|---:|")
    for r in rows:
        print(
            f"| {r['n_agents']} | {r['batch_ms']:.3f} | {r['batch_us_per_agent']:.3f} | {r['dict_before_ms']:.3f} "
            f"| {r['dict_before_over_batch']:.2f} | {r['dict_ms']:.3f} | {r['dict_over_batch']:.2f} |"
        )
    # on a loaded machine the median includes waits for a core; the fastest step is the least disturbed
    print("\nFastest step of each (ms):\n")
    print("| N | batch | dict before | dict after | dict/batch before | dict/batch after |")
    print("|---:|---:|---:|---:|---:|---:|")
    for r in rows:
        print(
            f"| {r['n_agents']} | {r['batch_ms_min']:.3f} | {r['dict_before_ms_min']:.3f} | {r['dict_ms_min']:.3f} "
            f"| {r['dict_before_ms_min'] / r['batch_ms_min']:.2f} | {r['dict_ms_min'] / r['batch_ms_min']:.2f} |"
        )
    by_n = {r["n_agents"]: r for r in rows}
    ratio = None
    if 10000 in by_n and 1024 in by_n:
        ratio = by_n[10000]["batch_us_per_agent"] / by_n[1024]["batch_us_per_agent"]
        print(f"\nper-agent cost ratio, batch, N=10000 vs N=1024: {ratio:.3f}")
    result = {
        "world": args.world,
        "dynamics": args.dynamics,
        "steps": args.steps,
        "warmup": args.warmup,
        "repeats": args.repeats,
        "seed": args.seed,
        "rows": rows,
        "per_agent_ratio_10000_vs_1024": ratio,
        "machine": {
            "python": platform.python_version(),
            "numpy": np.__version__,
            "processor": platform.processor() or platform.machine(),
            "cpus": os.cpu_count(),
            "load_average_before": load_before,
            "load_average_after": load_after,
        },
    }
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    atomic_write_json(out, result)
    print(f"wrote {out}")
    return result


if __name__ == "__main__":
    main()
