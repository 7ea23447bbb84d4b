"""Where a step's time goes: cProfile of the env's batch step, dict step and the safety filter.

Runs one maze episode of N agents under the nominal controller (env) or the greedy policy through
``ICBFSafetyWrapper`` (filter) for ``--warmup`` steps (cruise speed), then profiles ``--steps``
steps of each and prints, per target, the functions with the largest own time (``tottime``) and
the per-call milliseconds.  Used for the breakdown in docs/performance.md; profiles are slower
than plain runs (the profiler's hooks), so read them for shares, and bench_*.py for timings.

    python benchmarks/profile_step.py --agents 1024
    MAICBF_KERNELS=numpy python benchmarks/profile_step.py --agents 1024 --only filter
"""

from __future__ import annotations

import argparse
import cProfile
import io
import os
import pstats

import numpy as np

import maicbf_env
from maicbf_env.baselines.simple_policies import GoalGreedyPolicy
from maicbf_env.wrappers import ICBFSafetyWrapper


def _top(prof: cProfile.Profile, steps: int, n: int) -> str:
    s = io.StringIO()
    st = pstats.Stats(prof, stream=s)
    rows = []
    for (file, line, fn), (cc, nc, tt, ct, _) in st.stats.items():
        rows.append((tt, ct, nc, f"{os.path.basename(file)}:{line}({fn})" if line else fn))
    rows.sort(reverse=True)
    total = sum(r[0] for r in rows)
    out = [f"  {'own ms/step':>11} {'share':>6} {'cum ms/step':>11} {'calls/step':>10}  function"]
    for tt, ct, nc, name in rows[:n]:
        out.append(f"  {tt / steps * 1e3:11.3f} {tt / total:6.1%} {ct / steps * 1e3:11.3f} {nc / steps:10.1f}  {name}")
    out.append(f"  total own time {total / steps * 1e3:.3f} ms/step (under the profiler)")
    return "\n".join(out)


def profile_env(n: int, warmup: int, steps: int, top: int) -> None:
    env = maicbf_env.parallel_env(n_agents=n, world="maze", max_steps=10**6)
    sw = env.unwrapped.swarm
    names = env.possible_agents
    obs_d, _ = env.reset(seed=0)
    obs = np.stack([obs_d[a] for a in names])

    def nominal(obs):
        return np.ascontiguousarray(sw.model.nominal(-sw.layout.waypoint_rel(obs).astype(float), sw.state))

    for _ in range(warmup):
        obs = sw.step(nominal(obs)).obs
    for api in ("batch", "dict"):
        prof = cProfile.Profile()
        for _ in range(steps):
            u = nominal(obs)
            act = dict(zip(names, u))
            prof.enable()
            if api == "batch":
                obs = sw.step(u).obs
            else:
                obs_d = env.step(act)[0]
            prof.disable()
            if api == "dict":
                obs = np.stack([obs_d[a] for a in names])
        print(f"\nenv {api} step, N={n}, {steps} steps at cruise speed:")
        print(_top(prof, steps, top))


def profile_filter(n: int, warmup: int, steps: int, top: int) -> None:
    env = ICBFSafetyWrapper(maicbf_env.parallel_env(n_agents=n, world="maze", max_steps=10**6))
    obs_d, _ = env.reset(seed=0)
    obs = np.stack([obs_d[a] for a in env.unwrapped.possible_agents])
    pol = GoalGreedyPolicy(env)
    sw = env.swarm
    f = env.safety_filter
    for _ in range(warmup):
        obs = env.step_array(np.asarray(pol(obs), dtype=float)).obs
    prof = cProfile.Profile()
    sections = []
    for _ in range(steps):
        u = np.asarray(pol(obs), dtype=float)
        prof.enable()
        # as the wrapper calls it (the kernels need no tree; the numpy path shares the env's)
        f.filter(sw.state, u, goals=sw.goals, tree=sw.cached_position_tree() if f.use_kernels else sw.position_tree())
        prof.disable()
        sections.append(dict(f.last_timing))
        obs = env.step_array(u).obs
    print(
        f"\nsafety filter (mpc-icbf, kernels={'numba' if f.use_kernels else 'numpy'}), N={n}, greedy proposals, "
        f"{steps} steps at cruise speed:"
    )
    print(
        "  sections, median ms under the profiler: "
        + ", ".join(f"{k} {np.median([s[k] for s in sections]) * 1e3:.2f}" for k in sections[0])
    )
    print(_top(prof, steps, top))


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--agents", type=int, default=1024)
    ap.add_argument("--warmup", type=int, default=100)
    ap.add_argument("--steps", type=int, default=20)
    ap.add_argument("--top", type=int, default=15)
    ap.add_argument("--only", choices=["env", "filter"])
    args = ap.parse_args(argv)
    print(f"1-min load average {os.getloadavg()[0]:.2f} on {os.cpu_count()} CPUs")
    if args.only in (None, "env"):
        profile_env(args.agents, args.warmup, args.steps, args.top)
    if args.only in (None, "filter"):
        profile_filter(args.agents, args.warmup, args.steps, args.top)


if __name__ == "__main__":
    main()
