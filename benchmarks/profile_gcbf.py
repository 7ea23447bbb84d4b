"""Where GCBF's acting time goes at N agents: cProfile of ``GcbfPolicy.act`` by phase.

Runs the shipped GCBF unfiltered from seed 0 for ``--steps`` steps (keeping each observation), then
profiles ``act`` on those observations and prints each phase's milliseconds per ``act`` call
(cumulative time: a phase includes what it calls).  Profiles are slower than plain runs (the
profiler's hooks): read them for shares, and ``bench_cbf_speed.py`` for timings.  The breakdown in
docs/baselines_cbf.md, section 1.

    python benchmarks/profile_gcbf.py --agents 1024 --world empty --steps 150
"""

from __future__ import annotations

import argparse
import cProfile
import pstats

import numpy as np

# (label, file suffix, function name) of the phases of GcbfPolicy.act
PHASES = (
    ("act, whole", "gcbf_policy.py", "act"),
    ("sensing graph", "gcbf_model.py", "graph"),
    ("CBF on all agents", "gcbf_model.py", "barrier_flat"),
    ("objective set-up", "gcbf_policy.py", "__init__"),
    ("nominal check (CBF at the next state, all agents)", "gcbf_policy.py", "value"),
    ("controller for the refining agents", "gcbf_model.py", "residual_flat"),
    ("refinement steps", "cbf_refine.py", "refine_adam"),
)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--agents", type=int, default=1024)
    p.add_argument("--world", default="empty", choices=["empty", "maze"])
    p.add_argument("--steps", type=int, default=150)
    a = p.parse_args(argv)
    import torch

    torch.set_num_threads(1)
    import maicbf_env
    from maicbf_env.policies import load

    env = maicbf_env.parallel_env(n_agents=a.agents, world=a.world, max_steps=a.steps + 1)
    pol = load("gcbf", world=a.world)
    od, _ = env.reset(seed=0)
    obs = np.stack([od[x] for x in env.unwrapped.possible_agents])
    pol.reset(a.agents, 0)
    states = []
    for _ in range(a.steps):
        states.append(obs.copy())
        obs = env.unwrapped.step_array(pol.act(obs)).obs
    prof = cProfile.Profile()
    prof.enable()
    for s in states:
        pol.act(s)
    prof.disable()
    stats = pstats.Stats(prof).stats
    print(f"GCBF act, N = {a.agents}, {a.world}, {len(states)} calls (cProfile, ms per act call):")
    for label, suffix, name in PHASES:
        cum = sum(v[3] for (f, _, fn), v in stats.items() if f.endswith(suffix) and fn == name)
        print(f"  {label:52s} {1e3 * cum / len(states):6.2f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
