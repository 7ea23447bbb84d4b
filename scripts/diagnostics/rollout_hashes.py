"""Hashes of env rollouts: the same numbers before and after a change to the code, bit for bit?

Each case runs a seeded episode of random commands (uniform in 1.2 x the input limits, so some fall
outside them: input violations, and beyond the Box with ``out_of_box="clip"``) and hashes everything
the env hands back on every step: observations, rewards, terminations, truncations, every info array,
and at the end the episode metrics (without wall times).  Cases: ``parallel_env`` (the dict API),
``parallel_env`` with the MPC-ICBF filter, ``vector_env`` (E = 3 with auto-resets, with and without the
filter, and E = 1), over the
empty, maze and paper_maze worlds and a few seeds, plus one 160-agent maze (the Verlet-list neighbour
search).  Run it on two checkouts and compare the lines (or ``--save before.json`` then
``--compare before.json``):

    python scripts/diagnostics/rollout_hashes.py --save /tmp/before.json
    python scripts/diagnostics/rollout_hashes.py --compare /tmp/before.json

``MAICBF_KERNELS=numpy`` runs the numpy paths instead of the compiled kernels.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import sys

import numpy as np

import maicbf_env

WORLDS = ("empty", "maze", "paper_maze")
TIMING_KEYS = ("controller", "_ms", "_us", "time")  # metric names holding wall times (not reproducible)


def _feed(h, value) -> None:
    """Hash a value exactly: arrays by dtype, shape and bytes; dicts by sorted key; lists in order."""
    if isinstance(value, dict):
        for k in sorted(value, key=str):
            h.update(repr(k).encode())
            _feed(h, value[k])
    elif isinstance(value, (list, tuple)):
        h.update(f"seq{len(value)}".encode())
        for v in value:
            _feed(h, v)
    elif value is None or isinstance(value, str):
        h.update(repr(value).encode())
    else:
        a = np.ascontiguousarray(np.asarray(value))
        h.update(f"{a.dtype.str}{a.shape}".encode())
        h.update(a.tobytes())


def _metrics(m: dict) -> dict:
    return {k: v for k, v in m.items() if not any(t in k for t in TIMING_KEYS)}


def parallel_case(world: str, seed: int, steps: int, n_agents: int, safety: str | None) -> str:
    env = maicbf_env.parallel_env(n_agents=n_agents, world=world)
    if safety is not None:
        from maicbf_env.wrappers import FilterConfig, ICBFSafetyWrapper

        env = ICBFSafetyWrapper(env, config=FilterConfig(mode=safety))
    h = hashlib.sha256()
    obs, infos = env.reset(seed=seed)
    _feed(h, obs)
    _feed(h, infos)
    sw = env.unwrapped.swarm
    lim = sw.model.u_limit
    rng = np.random.default_rng(1000 + seed)
    names = env.unwrapped.possible_agents
    for _ in range(steps):
        u = rng.uniform(-1.2, 1.2, (sw.n, sw.n_input)) * lim
        obs, rew, term, trunc, infos = env.step(dict(zip(names, u)))
        for part in (obs, rew, term, trunc, infos):
            _feed(h, part)
        if not env.unwrapped.agents:
            break
    _feed(h, sw.state)
    _feed(h, _metrics(env.unwrapped.episode_metrics()))
    return h.hexdigest()


def vector_case(world: str, seed: int, steps: int, n_agents: int, num_envs: int, safety: str | None = None) -> str:
    # max_steps below the rollout length: the scenes auto-reset during it (E = 3)
    venv = maicbf_env.vector_env(num_envs, n_agents=n_agents, world=world, max_steps=80 if num_envs > 1 else None)
    if safety is not None:
        from maicbf_env.wrappers import FilterConfig, ICBFSafetyWrapper

        venv = ICBFSafetyWrapper(venv, config=FilterConfig(mode=safety))
    h = hashlib.sha256()
    obs, info = venv.reset(seed=seed)
    _feed(h, obs)
    _feed(h, info)
    sw = venv.unwrapped.swarm
    lim = sw.model.u_limit
    rng = np.random.default_rng(2000 + seed)
    for _ in range(steps):
        u = rng.uniform(-1.2, 1.2, (num_envs, n_agents, sw.n_input)) * lim
        obs, rew, term, trunc, info = venv.step(u)
        info = dict(info)
        final = info.pop("final_metrics", None)
        for part in (obs, rew, term, trunc, info):
            _feed(h, part)
        if final is not None:
            _feed(h, [None if m is None else _metrics(m) for m in final])
    _feed(h, sw.state)
    _feed(h, [_metrics(m) for m in venv.episode_metrics()])
    return h.hexdigest()


def cases(steps: int, seeds) -> dict[str, str]:
    out = {}
    for world in WORLDS:
        for seed in seeds:
            out[f"parallel_env {world} seed={seed} N=16"] = parallel_case(world, seed, steps, 16, None)
            out[f"vector_env E=3 {world} seed={seed} N=8"] = vector_case(world, seed, steps, 8, 3)
        out[f"parallel_env+mpc-icbf {world} seed={seeds[0]} N=16"] = parallel_case(
            world, seeds[0], steps, 16, "mpc-icbf"
        )
        out[f"vector_env E=1 {world} seed={seeds[0]} N=16"] = vector_case(world, seeds[0], steps, 16, 1)
        out[f"vector_env+mpc-icbf E=3 {world} seed={seeds[0]} N=8"] = vector_case(
            world, seeds[0], steps, 8, 3, "mpc-icbf"
        )
    out[f"parallel_env maze seed={seeds[0]} N=160"] = parallel_case("maze", seeds[0], steps, 160, None)
    return out


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--steps", type=int, default=200, help="steps per rollout (default 200)")
    p.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2], help="reset seeds (default 0 1 2)")
    p.add_argument("--save", help="write the hashes to this JSON file")
    p.add_argument("--compare", help="compare with the hashes in this JSON file (exit 1 on any difference)")
    args = p.parse_args(argv)
    if args.steps < 1:
        p.error(f"--steps must be >= 1, got {args.steps}")
    got = cases(args.steps, args.seeds)
    for name, digest in got.items():
        print(f"{digest[:16]}  {name}")
    total = hashlib.sha256("".join(got.values()).encode()).hexdigest()
    print(f"{total[:16]}  all {len(got)} cases")
    if args.save:
        with open(args.save, "w") as f:
            json.dump(got, f, indent=1)
    if args.compare:
        with open(args.compare) as f:
            ref = json.load(f)
        diff = [k for k in sorted(set(ref) | set(got)) if ref.get(k) != got.get(k)]
        for k in diff:
            print(f"DIFFERENT: {k}")
        print("identical" if not diff else f"{len(diff)} of {len(got)} cases differ")
        return 1 if diff else 0
    return 0


if __name__ == "__main__":
    sys.exit(main())
