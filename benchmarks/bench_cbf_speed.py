"""Time per step of MA-CBF and GCBF acting beside the safety filter's, at N = 256 and 1024 in both
worlds, interleaved in one process.

Per (world, N) three lanes step in lockstep from the same seed (one step of each in turn, so load
changes hit all three): the filter (``ICBFSafetyWrapper``, default config, around the nominal
policy k(x): policy + filter time), MA-CBF and GCBF unfiltered (their acting path with the test-time
refinement, from the shipped checkpoints).  Per lane: the median wall time per step and the median
CPU time of the acting thread (``time.thread_time``: what preemption on a shared machine does not
inflate), and each method's medians over the filter's.

    python benchmarks/bench_cbf_speed.py                              # N = 256, 1024; both worlds
    python benchmarks/bench_cbf_speed.py --agents 1024 --worlds maze --steps 100
    python benchmarks/bench_cbf_speed.py --public-widths --agents 1024 # + GCBF at the public widths

``--public-widths``: GCBF's acting time with networks of MIT-REALM/gcbf-pytorch's widths (phi and
gamma 2048-2048, messages 256, features 1024, gate 128-128, head 512-128-32), randomly initialised
(no such checkpoint is trained), on the GCBF lane's first ``--public-steps`` states.
Written to ``benchmarks/results/bench_cbf_speed.json``.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

import numpy as np

from maicbf_env.io import atomic_write_text

OUT = Path(__file__).parent / "results" / "bench_cbf_speed.json"
PUBLIC_WIDTHS = {
    "phi_hidden": (2048, 2048),
    "phi_dim": 256,
    "gate_hidden": (128, 128),
    "gamma_hidden": (2048, 2048),
    "feat_dim": 1024,
    "head_hidden": (512, 128, 32),
}


def _timed_filter(fenv, sink: dict):
    """Record the CPU time of each ``filter`` call of the wrapper's safety filter (its wall time is
    the wrapper's ``last_filter_time``)."""
    f = fenv.safety_filter
    inner = f.filter

    def filter_(*a, **kw):
        t0 = time.thread_time()
        out = inner(*a, **kw)
        sink["cpu"] = time.thread_time() - t0
        return out

    f.filter = filter_


def lanes_run(n: int, world: str, steps: int, seed: int) -> tuple[dict, dict]:
    import maicbf_env
    from maicbf_env.policies import load, make
    from maicbf_env.wrappers import ICBFSafetyWrapper

    kw = {"n_agents": n, "world": world, "max_steps": max(steps, 1)}
    fenv = ICBFSafetyWrapper(maicbf_env.parallel_env(**kw))
    sink: dict = {}
    _timed_filter(fenv, sink)
    lanes = {"filter": (fenv, make("nominal", fenv), True)}
    for m in ("macbf", "gcbf"):
        lanes[m] = (maicbf_env.parallel_env(**kw), load(m, world=world), False)
    obs, wall, cpu, refined, states = {}, {k: [] for k in lanes}, {k: [] for k in lanes}, {k: [] for k in lanes}, []
    for k, (env, pol, _) in lanes.items():
        od, _ = env.reset(seed=seed)
        obs[k] = np.stack([od[a] for a in env.unwrapped.possible_agents])
        pol.reset(n, seed)
    for _ in range(steps):
        for k, (env, pol, filtered) in lanes.items():
            if k == "gcbf" and len(states) < 8:
                states.append(obs[k].copy())
            t0, c0 = time.perf_counter(), time.thread_time()
            u = pol.act(obs[k])
            w, c = time.perf_counter() - t0, time.thread_time() - c0
            if filtered:
                r = env.step_array(u)
                w, c = w + env.last_filter_time, c + sink["cpu"]
            else:
                r = env.unwrapped.step_array(u)
            wall[k].append(w)
            cpu[k].append(c)
            refined[k].append(getattr(pol, "last_info", {}).get("refined_agents", 0))
            obs[k] = r.obs
    for env, _, _ in lanes.values():
        env.close()
    row = {"n_agents": n, "world": world, "steps": steps, "seed": seed}
    fw, fc = float(np.median(wall["filter"])), float(np.median(cpu["filter"]))
    for k in lanes:
        w, c = np.asarray(wall[k]) * 1e3, np.asarray(cpu[k]) * 1e3
        row[k] = {
            "median_ms": float(np.median(w)),
            "p90_ms": float(np.percentile(w, 90)),
            "median_cpu_ms": float(np.median(c)),
            "ratio_to_filter": float(np.median(w)) / (fw * 1e3),
            "cpu_ratio_to_filter": float(np.median(c)) / (fc * 1e3),
            "median_refined_agents": float(np.median(refined[k])),
        }
    return row, {"states": states}


def public_widths(n: int, world: str, states: list, seed: int) -> dict:
    """GCBF acting at the public widths (random weights) on the given states: wall and CPU ms per call."""
    import maicbf_env
    from maicbf_env.baselines import gcbf

    env = maicbf_env.parallel_env(n_agents=n, world=world, max_steps=3)
    sw = env.unwrapped.swarm
    import torch

    torch.manual_seed(seed)
    net = gcbf._build(gcbf.GcbfConfig(**PUBLIC_WIDTHS), sw.layout, sw.config.agent_radius, sw.model.dt)
    pol = gcbf.GcbfPolicy(net, seed=seed)
    n_params = sum(p.numel() for p in net.parameters())
    wall, cpu, info = [], [], []
    for s in states:
        t0, c0 = time.perf_counter(), time.thread_time()
        pol.act(s)
        wall.append(time.perf_counter() - t0)
        cpu.append(time.thread_time() - c0)
        info.append(dict(pol.last_info))
    env.close()
    return {
        "n_agents": n,
        "world": world,
        "parameters": n_params,
        "widths": PUBLIC_WIDTHS,
        "calls": len(states),
        "median_ms": 1e3 * float(np.median(wall)),
        "median_cpu_ms": 1e3 * float(np.median(cpu)),
        "refined_agents": [i.get("refined_agents", 0) for i in info],
        "iterations": [i.get("iterations", 0) for i in info],
    }


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--agents", nargs="+", type=int, default=[256, 1024])
    p.add_argument("--worlds", nargs="+", default=["empty", "maze"], choices=["empty", "maze"])
    p.add_argument("--steps", type=int, default=300, help="lockstep env steps per (world, N)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--threads", type=int, default=1, help="torch threads (the acting paths are single-threaded)")
    p.add_argument("--public-widths", action="store_true", help="also time GCBF at the public widths (random weights)")
    p.add_argument("--public-steps", type=int, default=3, help="states for --public-widths")
    p.add_argument("--out", default=str(OUT))
    a = p.parse_args(argv)
    if a.steps < 1 or any(n < 1 for n in a.agents):
        p.error("--steps and --agents must be positive")
    import torch

    torch.set_num_threads(a.threads)
    rows, public = [], []
    out = {
        "command": " ".join(["python", "benchmarks/bench_cbf_speed.py", *(argv if argv is not None else sys.argv[1:])]),
        "threads": a.threads,
        "rows": rows,
        "public_widths": public,
    }
    for n in a.agents:
        for world in a.worlds:
            row, extra = lanes_run(n, world, a.steps, a.seed)
            row["load_avg_1min"] = os.getloadavg()[0]
            rows.append(row)
            if a.public_widths:
                public.append(public_widths(n, world, extra["states"][: a.public_steps], a.seed))
            atomic_write_text(Path(a.out), json.dumps(out, indent=1))
    print(
        "| N | world | filter ms (wall / CPU) | MA-CBF ms (wall / CPU) | x filter (wall / CPU) | GCBF ms (wall / CPU) "
        "| x filter (wall / CPU) | median refining agents (MA-CBF / GCBF) | load |"
    )
    print("|---|---|---|---|---|---|---|---|---|")
    for r in rows:
        f, m, g = r["filter"], r["macbf"], r["gcbf"]
        print(
            f"| {r['n_agents']} | {r['world']} | {f['median_ms']:.1f} / {f['median_cpu_ms']:.1f} "
            f"| {m['median_ms']:.1f} / {m['median_cpu_ms']:.1f} | {m['ratio_to_filter']:.1f} / {m['cpu_ratio_to_filter']:.1f} "
            f"| {g['median_ms']:.1f} / {g['median_cpu_ms']:.1f} | {g['ratio_to_filter']:.1f} / {g['cpu_ratio_to_filter']:.1f} "
            f"| {m['median_refined_agents']:g} / {g['median_refined_agents']:g} | {r['load_avg_1min']:.1f} |"
        )
    for q in public:
        print(
            f"GCBF at the public widths ({q['parameters']:,} parameters), N = {q['n_agents']} {q['world']}: "
            f"{q['median_ms']:.0f} ms wall / {q['median_cpu_ms']:.0f} ms CPU per step (median of {q['calls']}; "
            f"refining agents {q['refined_agents']})"
        )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
