"""Bit-for-bit fingerprints of filtered rollouts: one SHA-256 per scenario, for before / after checks.

Each scenario wraps an env in ``ICBFSafetyWrapper``, resets it with a fixed seed and steps it with a
seeded random policy (uniform over 3x the input limits: most steps trigger the filter); the digest
covers, per step, the swarm state, the observations and every ``filter_*`` report array.  Two runs
of the same code on the same machine give the same digests; a change that moves any command by one
ulp changes them.  The digests depend on the machine's floating point (BLAS, CPU), so compare runs
made on one machine, not against stored values.

    python scripts/diagnostics/filter_hashes.py                   # every scenario, both kernel paths
    python scripts/diagnostics/filter_hashes.py --out before.json
    python scripts/diagnostics/filter_hashes.py --compare before.json
"""

from __future__ import annotations

import argparse
import hashlib
import json
import sys
import time
from pathlib import Path

import numpy as np

import maicbf_env
from maicbf_env.wrappers import FilterConfig, ICBFSafetyWrapper

BIG = 10**6  # max_steps: no episode ends inside a scenario


def _update(h, *arrays) -> None:
    for a in arrays:
        a = np.ascontiguousarray(a)
        h.update(str((a.dtype.str, a.shape)).encode())
        h.update(a.tobytes())


def _report(h, info: dict) -> None:
    for k in sorted(k for k in info if k.startswith("filter_")):
        _update(h, np.asarray(info[k]))


def parallel(n_agents: int, world: str, steps: int, seed: int, env_kw: dict, cfg_kw: dict) -> str:
    env = ICBFSafetyWrapper(
        maicbf_env.parallel_env(n_agents=n_agents, world=world, max_steps=BIG, **env_kw), config=FilterConfig(**cfg_kw)
    )
    env.reset(seed=seed)
    sw = env.swarm
    rng = np.random.default_rng(seed)
    lim = 3.0 * sw.model.u_limit
    h = hashlib.sha256()
    for _ in range(steps):
        res = env.step_array(rng.uniform(-lim, lim, (sw.n, len(lim))))
        _update(h, sw.state, res.obs)
        _report(h, res.info)
    _update(h, *(np.asarray(v) for _, v in sorted(env.filter_counters.items())))
    return h.hexdigest()


def vector(num_envs: int, n_agents: int, world: str, steps: int, seed: int, cfg_kw: dict) -> str:
    env = ICBFSafetyWrapper(
        maicbf_env.vector_env(num_envs=num_envs, n_agents=n_agents, world=world, max_steps=40),
        config=FilterConfig(**cfg_kw),
    )
    env.reset(seed=seed)  # max_steps=40: the autoreset of finished scenes is part of the run
    sw = env.swarm
    rng = np.random.default_rng(seed)
    lim = 3.0 * sw.model.u_limit
    h = hashlib.sha256()
    for _ in range(steps):
        obs, rew, term, trunc, infos = env.step(rng.uniform(-lim, lim, (num_envs, n_agents, len(lim))))
        _update(h, sw.state, obs, rew, term, trunc)
        _report(h, infos)
    return h.hexdigest()


def scenarios() -> dict:
    out = {}
    for k in ("numba", "numpy"):
        out[f"maze64_200_{k}"] = lambda k=k: parallel(64, "maze", 200, 0, {}, dict(kernels=k))
        out[f"empty1024_30_{k}"] = lambda k=k: parallel(1024, "empty", 30, 1, {}, dict(kernels=k))
        out[f"vector8x16_maze_60_{k}"] = lambda k=k: vector(8, 16, "maze", 60, 2, dict(kernels=k))
        # the other branches: the exact QP mode (DAQP: ProxQP hands agents to DAQP after a time budget,
        # so its digests depend on the timing), the input ICBF, no collision prediction, no momentum,
        # the planar double integrator (no altitude rows)
        out[f"maze32_nnmpc_icbf_60_{k}"] = lambda k=k: parallel(
            32, "maze", 60, 3, {}, dict(kernels=k, mode="nn+mpc", qp_solver="daqp", input_mode="icbf")
        )
        out[f"maze32_nopredict_nomomentum_60_{k}"] = lambda k=k: parallel(
            32, "maze", 60, 4, {}, dict(kernels=k, collision_prediction=False, deadlock_momentum=False)
        )
        out[f"maze32_double_integrator_60_{k}"] = lambda k=k: parallel(
            32, "maze", 60, 5, dict(dynamics="double_integrator"), dict(kernels=k)
        )
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--out", type=Path, help="write the digests as JSON here")
    ap.add_argument("--compare", type=Path, help="a JSON of an earlier run: exit 1 unless every digest matches")
    ap.add_argument("--only", nargs="+", help="scenario names (default: all)")
    args = ap.parse_args(argv)
    table = scenarios()
    names = args.only or list(table)
    unknown = sorted(set(names) - set(table))
    if unknown:
        ap.error(f"unknown scenarios {unknown}; known: {sorted(table)}")
    digests = {}
    for name in names:
        t = time.perf_counter()
        digests[name] = table[name]()
        print(f"{name:40s} {digests[name][:16]}  ({time.perf_counter() - t:.1f} s)", flush=True)
    if args.out:
        args.out.write_text(json.dumps(digests, indent=1) + "\n")
    if args.compare:
        ref = json.loads(args.compare.read_text())
        diff = [n for n in names if ref.get(n) != digests[n]]
        print("all digests match" if not diff else f"DIFFERENT: {diff}")
        return 1 if diff else 0
    return 0


if __name__ == "__main__":
    sys.exit(main())
