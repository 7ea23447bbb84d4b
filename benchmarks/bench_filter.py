"""Per-step cost of the safety filter: ``mpc-icbf`` against ``nn+mpc`` on the same inputs.

For each swarm size N this builds ``ICBFSafetyWrapper(maicbf_env.parallel_env(n_agents=N, ...))``,
resets it with ``--seed`` and runs the policy through the wrapper for ``--warmup`` steps, so that
agents are moving and interacting.  It then records ``--steps`` consecutive (state, proposed
actions, goals) snapshots, together with the wrapper filter's per-agent internal state (previous
command, deadlock momentum), while the run goes on.  Two filters on the same model and world,
``FilterConfig(mode="mpc-icbf")`` and ``FilterConfig(mode="nn+mpc")``, are then timed side by side
on the SAME snapshots: before every call the filter's internal state is set to the one recorded,
and the modes alternate, ``--repeats`` calls each per snapshot.  Reported: the MEDIAN wall
time of ``SafetyFilter.filter`` (and the median thread CPU time, which other processes on the
machine disturb less), the median number of triggered agents and of agents that needed the exact
QP (``mpc-icbf``'s fallback; in ``nn+mpc`` every triggered agent gets one).

``nn+mpc`` (one QP per triggered agent) is timed twice: with DAQP called directly (the fastest exact
per-agent QP found here: the honest reference, and the ratio the table puts first) and with ProxQP
(the filter's default exact solver, through qpsolvers), each only where the estimated total, from
one call, stays under ``--nn-budget`` seconds; larger sizes print 'skipped' with the reason.  A
second table says what a 20x ratio against the honest reference would need: both modes pay the
same row building, and only the solve differs.

    python benchmarks/bench_filter.py                        # maze, quadrotor, N = 256 ... 10000
    python benchmarks/bench_filter.py --sizes 1024 --policy nominal --steps 50

Each call follows a call of another mode, so none finds its data in the caches from a previous
identical call, as in a real step loop.  All sizes are recorded first and then timed interleaved,
snapshot by snapshot, so that a change in the machine's load does not bias one size against
another.  On a machine shared with other
processes, compare the CPU-time column of the JSON, or runs made at the same time.

Before / after: ``mpc-icbf`` runs twice, with the compiled kernels (``FilterConfig(kernels="numba")``,
the default) and with the pure-numpy path (``kernels="numpy"``, the code before the kernels, kept
selectable and tested to give the same answers), side by side on the same snapshots.  ``nn+mpc``
(the honest per-row QP reference: the same rows, built by the same compiled code, one exact QP per
triggered agent) is timed with the kernels too, so its ratio to ``mpc-icbf`` measures the solver.
The wrapper's whole step (env + filter, what a user's loop pays) is timed while recording.
The kernels' compile time (cold cache) and load time (warm cache) are measured in subprocesses.

Prints a markdown table, the per-agent cost ratios (10000 vs 1024 agents) and writes everything
as JSON to ``benchmarks/results/bench_filter.json`` (``--out`` to change), with the load average.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

import maicbf_env
from maicbf_env.baselines.simple_policies import GoalGreedyPolicy
from maicbf_env.controllers import NominalPolicy
from maicbf_env.wrappers import FilterConfig, ICBFSafetyWrapper, SafetyFilter

POLICIES = {"greedy": GoalGreedyPolicy, "nominal": NominalPolicy}


def record(n_agents: int, world: str, dynamics: str, policy: str, warmup: int, steps: int, seed: int):
    """Run the policy through the wrapper; return the env and `steps` snapshots after `warmup`."""
    env = ICBFSafetyWrapper(maicbf_env.parallel_env(n_agents=n_agents, world=world, dynamics=dynamics, max_steps=10**6))
    obs_d, _ = env.reset(seed=seed)
    names = env.unwrapped.possible_agents
    obs = np.stack([obs_d[a] for a in names])
    pol = POLICIES[policy](env)
    sw = env.swarm
    snaps, step_s = [], []
    for k in range(warmup + steps):
        u = np.asarray(pol(obs), dtype=float)
        if k >= warmup:
            snaps.append(
                dict(
                    state=sw.state.copy(),
                    u_des=u.copy(),
                    goals=sw.goals.copy(),
                    internal=env.safety_filter.agent_state(),
                )
            )
        t0 = time.perf_counter()
        obs = env.step_array(u).obs  # env + filter (default kernels), as a user's loop runs it
        if k >= warmup:
            step_s.append(time.perf_counter() - t0)
    return env, snaps, step_s


def time_call(filt: SafetyFilter, snap: dict):
    filt.reset(None, len(snap["state"]))
    filt.set_agent_state(snap["internal"])
    c0, t0 = time.thread_time(), time.perf_counter()
    _, rep = filt.filter(snap["state"], snap["u_des"], goals=snap["goals"])
    t1, c1 = time.perf_counter(), time.thread_time()
    sec = dict(filt.last_timing)
    if "margins" in sec:  # what the named sections leave: the pair tree, the trust box; momentum, report
        sec["tree_trust"] = sec["constraints"] - sum(sec[k] for k in ("margins", "pairs", "walls", "rows"))
        sec["after"] = sec["total"] - sec["setup"] - sec["constraints"] - sec["solve"]
    return t1 - t0, c1 - c0, rep, sec


def prepare(n_agents: int, args) -> dict:
    """Record the snapshots of one swarm size and build its filters (nothing timed but the recording)."""
    t_rec = time.perf_counter()
    env, snaps, step_s = record(n_agents, args.world, args.dynamics, args.policy, args.warmup, args.steps, args.seed)
    t_rec = time.perf_counter() - t_rec
    sw = env.swarm
    c = sw.config

    def make(mode, kernels="numba", **kw):
        return SafetyFilter(
            sw.model,
            sw.world,
            c.agent_radius,
            c.sensing_radius,
            FilterConfig(mode=mode, kernels=kernels, **kw),
            reach_tolerance=c.reach_tolerance,
        )

    # nn+mpc: the filter's default exact QP (ProxQP through qpsolvers, tight tolerances, DAQP backup),
    # and the fastest exact per-agent QP found here (DAQP called directly, batched bounds)
    filters = {
        "mpc-icbf": make("mpc-icbf"),
        "mpc-icbf numpy": make("mpc-icbf", "numpy"),
        "nn+mpc": make("nn+mpc"),
        "nn+mpc daqp": make("nn+mpc", qp_solver="daqp"),
    }
    for f in filters.values():  # first calls (imports, caches) untimed
        time_call(f, snaps[0])
    modes = ["mpc-icbf", "mpc-icbf numpy"]
    skipped = None
    for nn in ("nn+mpc", "nn+mpc daqp"):  # budget: estimate the total from one call
        w, _, _, _ = time_call(filters[nn], snaps[0])
        est = w * len(snaps) * args.repeats
        if est <= args.nn_budget:
            modes.append(nn)
        elif nn == "nn+mpc":
            skipped = (
                f"one nn+mpc call took {w:.2f} s: {len(snaps)} steps x {args.repeats} repeats would take "
                f"~{est:.0f} s > --nn-budget {args.nn_budget:g} s"
            )
    env.close()
    res = {m: {"wall": [], "cpu": [], "triggered": [], "exact_qp": [], "rows": [], "sections": []} for m in modes}
    return dict(
        n_agents=n_agents,
        snaps=snaps,
        filters=filters,
        modes=modes,
        res=res,
        skipped=skipped,
        t_rec=t_rec,
        step_s=step_s,
    )


def time_snapshot(prep: dict, k: int, repeats: int) -> None:
    """Time every mode on snapshot k of one size (modes alternate)."""
    for _ in range(repeats):
        for m in prep["modes"]:
            wt, ct, rep, sec = time_call(prep["filters"][m], prep["snaps"][k])
            r = prep["res"][m]
            r["wall"].append(wt)
            r["cpu"].append(ct)
            r["triggered"].append(int(rep["triggered"].sum()))
            r["exact_qp"].append(int(rep["exact_qp"].sum()))
            r["rows"].append(int(rep["n_constraints"].sum()))
            r["sections"].append(sec)


def summarize(prep: dict, args) -> dict:
    n_agents, res, modes, skipped = prep["n_agents"], prep["res"], prep["modes"], prep["skipped"]
    out = {
        "n_agents": n_agents,
        "record_s": prep["t_rec"],
        "snapshots": len(prep["snaps"]),
        "repeats": args.repeats,
        "nn_mpc_skipped": skipped,
        "wrapper_step_ms": float(np.median(prep["step_s"])) * 1e3,
    }
    for m in modes:
        r = res[m]
        ms = float(np.median(r["wall"])) * 1e3
        keys = r["sections"][0].keys() if r["sections"] else []
        out[m] = {
            "ms": ms,
            "us_per_agent": ms * 1e3 / n_agents,
            "cpu_ms": float(np.median(r["cpu"])) * 1e3,
            "p90_ms": float(np.quantile(r["wall"], 0.9)) * 1e3,
            "triggered": float(np.median(r["triggered"])),
            "exact_qp": float(np.median(r["exact_qp"])),
            "rows": float(np.median(r["rows"])),
            "sections_ms": {k: float(np.median([s.get(k, np.nan) for s in r["sections"]])) * 1e3 for k in keys},
        }
    out["kernel_speedup"] = out["mpc-icbf numpy"]["ms"] / out["mpc-icbf"]["ms"]
    out["kernel_speedup_cpu"] = out["mpc-icbf numpy"]["cpu_ms"] / out["mpc-icbf"]["cpu_ms"]
    if "nn+mpc" in out:
        out["speedup"] = out["nn+mpc"]["ms"] / out["mpc-icbf"]["ms"]
        out["speedup_vs_numpy_path"] = out["nn+mpc"]["ms"] / out["mpc-icbf numpy"]["ms"]
    if "nn+mpc daqp" in out:
        # the headline ratio: against the best honest per-row QP (DAQP called directly, same rows)
        out["speedup_daqp"] = out["nn+mpc daqp"]["ms"] / out["mpc-icbf"]["ms"]
        a, q = out["mpc-icbf"], out["nn+mpc daqp"]
        solve_a, solve_q = a["sections_ms"].get("solve"), q["sections_ms"].get("solve")
        if solve_a is not None and solve_q is not None:
            # What 20x would take.  Both modes pay the same row building (setup, margins, pairs,
            # walls, trust region, momentum: everything but the solve); only the solve differs.  Even
            # a free mpc-icbf solve leaves the ratio at nn+mpc / shared.
            shared = a["sections_ms"]["total"] - solve_a
            out["twenty_x"] = {
                "shared_ms": shared,
                "solve_mpc_icbf_ms": solve_a,
                "solve_nn_mpc_daqp_ms": solve_q,
                "solve_ratio": solve_q / solve_a if solve_a > 0 else float("nan"),
                "ceiling_if_solve_free": q["sections_ms"]["total"] / shared if shared > 0 else float("nan"),
                "mpc_icbf_needed_ms": q["sections_ms"]["total"] / 20.0,
                "mpc_icbf_ms": a["sections_ms"]["total"],
            }
    return out


def jit_times() -> dict:
    """Seconds to import the filter and get every kernel ready in a fresh process: with an empty
    numba cache (the compile, once per install) and again with that cache (every later process)."""
    code = (
        "import time; t = time.perf_counter(); from maicbf_env.wrappers.safety import kernels; "
        "kernels.warm_up(); print(time.perf_counter() - t)"
    )
    out = {}
    with tempfile.TemporaryDirectory() as cache:
        env = dict(os.environ, NUMBA_CACHE_DIR=cache)
        for key in ("cold_cache_s", "warm_cache_s"):
            res = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, check=True)
            out[key] = float(res.stdout.strip().splitlines()[-1])
    return out


def markdown(rows: list[dict]) -> str:
    lines = [
        "| N | before: numpy path ms (CPU ms) | after: kernels ms (CPU ms) | speed-up wall (CPU) "
        "| after us/agent | nn+mpc, best per-row QP (DAQP direct) ms | **nn+mpc / mpc-icbf** "
        "| nn+mpc, ProxQP (default exact QP) ms | its ratio "
        "| env + filter step ms | triggered agents | exact-QP agents |",
        "|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|",
    ]
    for r in rows:
        a, b = r["mpc-icbf"], r["mpc-icbf numpy"]
        nn = f"{r['nn+mpc daqp']['ms']:.1f} | **{r['speedup_daqp']:.2f}x**" if "nn+mpc daqp" in r else "skipped | -"
        nn += f" | {r['nn+mpc']['ms']:.1f} | {r['speedup']:.1f}x" if "nn+mpc" in r else " | skipped | -"
        lines.append(
            f"| {r['n_agents']} | {b['ms']:.2f} ({b['cpu_ms']:.2f}) | {a['ms']:.2f} ({a['cpu_ms']:.2f}) "
            f"| {r['kernel_speedup']:.2f}x ({r['kernel_speedup_cpu']:.2f}x) | {a['us_per_agent']:.2f} | {nn} "
            f"| {r['wrapper_step_ms']:.1f} | {a['triggered']:.0f} | {a['exact_qp']:.0f} |"
        )
    return "\n".join(lines)


def twenty_x_table(rows: list[dict]) -> str:
    """Why >= 20x over the best per-row QP is or is not reachable: the sections both modes share."""
    lines = [
        "| N | shared sections ms (both modes) | mpc-icbf solve ms | nn+mpc (DAQP) solve ms | solve ratio "
        "| ratio if the mpc-icbf solve cost 0 | mpc-icbf ms that 20x needs | mpc-icbf ms now (same clock) |",
        "|---:|---:|---:|---:|---:|---:|---:|---:|",
    ]
    for r in rows:
        t = r.get("twenty_x")
        if t:
            lines.append(
                f"| {r['n_agents']} | {t['shared_ms']:.2f} | {t['solve_mpc_icbf_ms']:.2f} "
                f"| {t['solve_nn_mpc_daqp_ms']:.2f} | {t['solve_ratio']:.2f}x | {t['ceiling_if_solve_free']:.2f}x "
                f"| {t['mpc_icbf_needed_ms']:.2f} | {t['mpc_icbf_ms']:.2f} |"
            )
    return "\n".join(lines)


def sections_table(rows: list[dict]) -> str:
    keys = ["setup", "margins", "pairs", "walls", "rows", "tree_trust", "solve", "after", "total"]
    lines = ["| N | path | " + " | ".join(keys) + " |", "|---:|---|" + "---:|" * len(keys)]
    for r in rows:
        for m in ("mpc-icbf numpy", "mpc-icbf"):
            sec = r[m]["sections_ms"]
            lines.append(
                f"| {r['n_agents']} | {'numpy' if 'numpy' in m else 'kernels'} | "
                + " | ".join(f"{sec.get(k, float('nan')):.2f}" for k in keys)
                + " |"
            )
    return "\n".join(lines)


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--sizes", type=int, nargs="+", default=[256, 1024, 4096, 10000])
    ap.add_argument("--steps", type=int, default=20, help="snapshots timed per size")
    ap.add_argument("--warmup", type=int, default=100, help="policy steps through the wrapper before recording")
    ap.add_argument("--repeats", type=int, default=3, help="timed calls per snapshot and mode")
    ap.add_argument("--world", default="maze", choices=["maze", "empty", "paper_maze"])
    ap.add_argument("--dynamics", default="quadrotor", choices=["quadrotor", "double_integrator"])
    ap.add_argument("--policy", default="greedy", choices=sorted(POLICIES))
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument(
        "--nn-budget",
        type=float,
        default=20.0,
        help="seconds: time nn+mpc only where steps x repeats calls are estimated to fit",
    )
    ap.add_argument("--no-jit-times", action="store_true", help="skip the compile-time subprocesses")
    ap.add_argument(
        "--section-clock",
        choices=["cpu", "wall"],
        default="cpu",
        help="clock of the per-section times: the thread's CPU time (default: what the sections "
        "cost, without the time the process waited for a core) or wall time",
    )
    ap.add_argument("--out", type=Path, default=Path(__file__).resolve().parent / "results" / "bench_filter.json")
    args = ap.parse_args(argv)
    if args.steps < 1 or args.repeats < 1 or args.warmup < 0:
        ap.error("--steps and --repeats must be >= 1 and --warmup >= 0")

    if args.section_clock == "cpu":
        # the filter's section timer (filter.py, rows.py read time.perf_counter) reads the thread's CPU
        # clock instead; the benchmark's own wall and CPU totals are unaffected
        import types

        from maicbf_env.wrappers.safety import filter as filter_module, rows as rows_module

        filter_module.time = rows_module.time = types.SimpleNamespace(perf_counter=time.thread_time)
    load_before = os.getloadavg()
    jit = None if args.no_jit_times else jit_times()
    preps = [prepare(n, args) for n in args.sizes]
    # sizes interleaved snapshot by snapshot: every size is timed under the same machine load, so
    # that the per-agent ratios between sizes are not a load change between their turns
    for k in range(args.steps):
        for prep in preps:
            time_snapshot(prep, k, args.repeats)
    rows = []
    for prep in preps:
        r = summarize(prep, args)
        n = r["n_agents"]
        rows.append(r)
        a = r["mpc-icbf"]
        msg = f"N={n}: mpc-icbf {a['ms']:.2f} ms (numpy path {r['mpc-icbf numpy']['ms']:.2f} ms)"
        if "nn+mpc daqp" in r:
            msg += f", nn+mpc (DAQP direct) {r['nn+mpc daqp']['ms']:.2f} ms = {r['speedup_daqp']:.2f}x"
        msg += (
            f", nn+mpc (ProxQP) {r['nn+mpc']['ms']:.2f} ms"
            if "nn+mpc" in r
            else f", nn+mpc (ProxQP) skipped ({r['nn_mpc_skipped']})"
        )
        print(msg, flush=True)
    load_after = os.getloadavg()
    table = markdown(rows)
    print()
    print(
        f"Safety filter per step, {args.world} world, {args.dynamics}, {args.policy} policy, "
        f"{args.steps} snapshots after {args.warmup} warm-up steps, {args.repeats} calls each (median wall "
        f"time; 1-min load average {load_before[0]:.2f} -> {load_after[0]:.2f} on {os.cpu_count()} CPUs):"
    )
    print()
    print(table)
    print(
        f"\nSections ({args.section_clock} time, median ms; setup = the command box; rows = the trust region and "
        "row bounds; tree_trust = "
        "the pair tree and the trust box; solve = triggers + SQP + exact QPs + final check; after = momentum "
        "update + report):\n"
    )
    print(sections_table(rows))
    print(
        f"\nnn+mpc's honest reference is the best per-row QP found (DAQP called directly, the same rows built by "
        f"the same kernels); 20x against it (sections in {args.section_clock} time, medians):\n"
    )
    print(twenty_x_table(rows))
    if jit:
        print(
            f"\nkernels ready in a fresh process: {jit['cold_cache_s']:.1f} s with an empty numba cache "
            f"(compile), {jit['warm_cache_s']:.2f} s from the cache"
        )
    for r in rows:
        if r["nn_mpc_skipped"]:
            print(f"\nN={r['n_agents']}: nn+mpc skipped: {r['nn_mpc_skipped']}")
    by_n = {r["n_agents"]: r for r in rows}
    ratio = {}
    for big, small in ((10000, 1024), (4096, 1024)):
        if big in by_n and small in by_n:
            for m in ("mpc-icbf", "mpc-icbf numpy"):
                v = by_n[big][m]["us_per_agent"] / by_n[small][m]["us_per_agent"]
                ratio[f"{m} {big} vs {small}"] = v
                print(f"{m} per-agent cost, {big} vs {small} agents: {v:.2f}x")
    result = {
        "benchmark": "safety filter per step (SafetyFilter.filter), mpc-icbf vs nn+mpc on the same snapshots",
        "world": args.world,
        "dynamics": args.dynamics,
        "policy": args.policy,
        "seed": args.seed,
        "steps": args.steps,
        "warmup": args.warmup,
        "repeats": args.repeats,
        "nn_budget_s": args.nn_budget,
        "section_clock": args.section_clock,
        "timer": "median wall time (time.perf_counter) per call; cpu_ms = median thread CPU time",
        "machine": {
            "python": platform.python_version(),
            "numpy": np.__version__,
            "platform": platform.platform(),
            "processor": platform.processor() or platform.machine(),
        },
        "per_agent_ratios": ratio,
        "load_average_before": load_before,
        "load_average_after": load_after,
        "cpus": os.cpu_count(),
        "jit": jit,
        "results": rows,
        "table": table,
    }
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(result, indent=2))
    print(f"\nwrote {args.out}")
    return result


if __name__ == "__main__":
    main()
