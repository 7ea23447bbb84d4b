"""Step time on hostile proposals against the median normal step.

    python benchmarks/bench_hostile_step.py            # writes benchmarks/results/bench_hostile_step.json

For each mode (``nn+mpc``, ``mpc-icbf``) and swarm size, a dense scene is run twice from the same
reset: once with the nominal policy (the normal step), once with hostile proposals.  Hostile
proposals: rams at the nearest agent at 1e6 x the limits, random signs at +-1.79e308 (finite, the
largest float), and bang-bang at exactly the Box edge.  Through the wrapper (the env's Box rule
clips them first, ``action_clipped`` set) and, for the first two, straight into
``SafetyFilter.filter`` (no Box in front: the exact QP's iteration cap, time budget and DAQP hand-off
bound it).  The figure of merit: worst hostile filter call / median normal filter call, in wall
time and in thread CPU time (on a shared machine the wall-time worst case includes preemption).
"""

from __future__ import annotations

import argparse
import json
import os
import pathlib
import platform
import time
import warnings

import numpy as np
from scipy.spatial import cKDTree

import maicbf_env
from maicbf_env.baselines.simple_policies import NominalPolicy
from maicbf_env.wrappers import FilterConfig, ICBFSafetyWrapper, SafetyFilter

RESULTS = pathlib.Path(__file__).resolve().parent / "results"


def _scene(mode, n, steps):
    area = float(np.sqrt(n / 2.0))  # 2 agents per m^2: every agent has close neighbours
    env = ICBFSafetyWrapper(
        maicbf_env.parallel_env(n_agents=n, world="empty", area_size=area, max_steps=steps + 5), mode=mode
    )
    return env


def _hostile(kind, sw, rng):
    lim = sw.model.u_limit
    if kind == "ram_1e6":
        pos = sw.positions
        j = cKDTree(pos).query(pos, k=2)[1][:, 1]
        return np.sign(sw.model.nominal((pos[j] - pos) * 100.0, sw.state)) * lim * 1e6
    if kind == "max_float":
        return rng.choice([-1.0, 1.0], (sw.n, sw.n_input)) * 1.79e308
    if kind == "box_edge":
        return rng.choice([-1.0, 1.0], (sw.n, sw.n_input)) * lim * sw.config.action_scale
    raise ValueError(kind)


def run_case(mode, n, steps, kind, path):
    """Per-step filter times (s) of ``steps`` steps; path 'wrapper' or 'raw' (SafetyFilter.filter)."""
    env = _scene(mode, n, steps)
    env.reset(seed=0)
    sw = env.swarm
    rng = np.random.default_rng(0)
    raw = None
    if path == "raw":
        c = sw.config
        raw = SafetyFilter(sw.model, sw.world, c.agent_radius, c.sensing_radius, FilterConfig(mode=mode))
        raw.reset(sw.world, sw.n)
    nominal = NominalPolicy(env)
    times, cpu, triggered, clipped = [], [], 0, 0
    inner = (raw or env.safety_filter).filter

    def timed(*args, **kw):  # wall and thread CPU time of each filter call (CPU: no preemption by others)
        c0, t0 = time.thread_time(), time.perf_counter()
        out = inner(*args, **kw)
        times.append(time.perf_counter() - t0)
        cpu.append(time.thread_time() - c0)
        return out

    (raw or env.safety_filter).filter = timed
    for _ in range(steps):
        u = nominal(sw._observe()[0]) if kind == "normal" else _hostile(kind, sw, rng)
        if raw is None:
            env.step_array(u)
            info = env.unwrapped._last_info
            triggered += int(np.sum(info["filter_triggered"]))
            clipped += int(np.sum(info["action_clipped"]))
        else:
            safe, rep = raw.filter(sw.state, u, goals=sw.goals)
            triggered += int(rep["triggered"].sum())
            sw.step(safe)
        assert np.all(np.abs(sw.velocities) < 1.0)
    return np.array(times), np.array(cpu), triggered, clipped


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sizes", default="32,256")
    ap.add_argument("--steps", type=int, default=60)
    ap.add_argument("--out", default=str(RESULTS / "bench_hostile_step.json"))
    a = ap.parse_args(argv)
    warnings.simplefilter("ignore")
    rows = []
    for mode in ("nn+mpc", "mpc-icbf"):
        for n in map(int, a.sizes.split(",")):
            normal, normal_cpu, trig_n, _ = run_case(mode, n, a.steps, "normal", "wrapper")
            med, med_cpu = float(np.median(normal)), float(np.median(normal_cpu))
            row = dict(
                mode=mode,
                n_agents=n,
                steps=a.steps,
                normal_median_ms=1e3 * med,
                normal_max_ms=1e3 * float(normal.max()),
                normal_median_cpu_ms=1e3 * med_cpu,
                normal_triggered=trig_n,
                hostile={},
            )
            worst = worst_cpu = 0.0
            for kind, path in (
                ("ram_1e6", "wrapper"),
                ("max_float", "wrapper"),
                ("box_edge", "wrapper"),
                ("ram_1e6", "raw"),
                ("max_float", "raw"),
            ):
                t, c, trig, clipped = run_case(mode, n, a.steps, kind, path)
                row["hostile"][f"{kind} ({path})"] = dict(
                    median_ms=1e3 * float(np.median(t)),
                    worst_ms=1e3 * float(t.max()),
                    worst_over_normal_median=float(t.max() / med),
                    worst_cpu_ms=1e3 * float(c.max()),
                    worst_cpu_over_normal_median_cpu=float(c.max() / med_cpu),
                    triggered=trig,
                    action_clipped=clipped,
                )
                worst, worst_cpu = max(worst, float(t.max())), max(worst_cpu, float(c.max()))
            row["worst_hostile_ms"] = 1e3 * worst
            row["worst_hostile_over_normal_median"] = worst / med
            row["worst_hostile_cpu_ms"] = 1e3 * worst_cpu
            row["worst_hostile_cpu_over_normal_median_cpu"] = worst_cpu / med_cpu
            rows.append(row)
            print(
                f"{mode} N={n}: normal median {1e3 * med:.2f} ms (cpu {1e3 * med_cpu:.2f}), worst hostile "
                f"{1e3 * worst:.2f} ms ({worst / med:.1f}x), cpu {1e3 * worst_cpu:.2f} ms "
                f"({worst_cpu / med_cpu:.1f}x)",
                flush=True,
            )
    out = dict(
        benchmark=__doc__.splitlines()[0],
        timer="per filter call: wall time (time.perf_counter) and thread CPU time (time.thread_time; "
        "not inflated by other processes on a shared machine)",
        machine=dict(
            python=platform.python_version(), numpy=np.__version__, cpus=os.cpu_count(), load_average=os.getloadavg()
        ),
        results=rows,
    )
    pathlib.Path(a.out).write_text(json.dumps(out, indent=2) + "\n")


if __name__ == "__main__":
    main()
