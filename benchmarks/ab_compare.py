"""Before / after, side by side: the same benchmarks on two versions of the package, alternating.

Two worker processes, one per version (``--base-rev``, default ``main``, taken with ``git archive``;
and the working tree), each importing its own copy of the package.  The parent makes them take
turns call by call in ABBA order (base, new, new, base, ...), so that a change of the machine's
load hits both alike; on a machine shared with other jobs this is the only timing whose ratio
means something.  Measured per swarm size:

* ``filter``: ``SafetyFilter.filter`` (mpc-icbf, greedy proposals, maze, quadrotor) on the SAME
  snapshots (recorded once after ``--warmup`` steps through the wrapper, at cruise speed, saved to
  a file both workers load), every call starting from the recorded internal state; per-section CPU
  times too.
* ``env``: the batch step ``swarm.step`` (nominal controller, after ``--warmup`` steps), each
  worker on its own env with the same seed (the same trajectory).
* ``wrapper``: ``ICBFSafetyWrapper.step_array`` (env + filter, greedy policy), likewise.

    python benchmarks/ab_compare.py --sizes 1024 10000
    python benchmarks/ab_compare.py --base-rev b7924ac --only filter

Prints medians of wall and thread-CPU time, and the base / new ratio of the medians, with the
1-minute load average before and after; JSON to ``benchmarks/results/ab_compare.json``.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
SECTIONS = ("setup", "margins", "pairs", "walls", "rows", "tree_trust", "solve", "after", "total")


# ------------------------------------------------------------------ the two versions
def _shim(src: Path, dst: Path) -> None:
    """An importable ``maicbf_env`` laid out as installed (wrappers/ and baselines/ inside it)."""
    shutil.copytree(src / "maicbf_env", dst / "maicbf_env", ignore=shutil.ignore_patterns("__pycache__"))
    for sub in ("wrappers", "baselines"):
        shutil.copytree(src / sub, dst / "maicbf_env" / sub, ignore=shutil.ignore_patterns("__pycache__"))


def make_trees(base_rev: str, tmp: Path) -> dict:
    src = tmp / "base_src"
    src.mkdir()
    arch = subprocess.run(["git", "-C", str(ROOT), "archive", base_rev], capture_output=True, check=True).stdout
    subprocess.run(["tar", "-x", "-C", str(src)], input=arch, check=True)
    trees = {"base": tmp / "base", "new": tmp / "new"}
    _shim(src, trees["base"])
    _shim(ROOT, trees["new"])
    return trees


class Worker:
    def __init__(self, name: str, tree: Path, tmp: Path):
        env = dict(
            os.environ, PYTHONPATH=str(tree), NUMBA_CACHE_DIR=str(tmp / f"numba_{name}"), PYTHONDONTWRITEBYTECODE="1"
        )
        env.pop("MAICBF_KERNELS", None)
        # cwd outside any checkout: the package comes from PYTHONPATH, not an editable install
        self.p = subprocess.Popen(
            [sys.executable, str(Path(__file__).resolve()), "--worker"],
            cwd=str(tmp),
            env=env,
            stdin=subprocess.PIPE,
            stdout=subprocess.PIPE,
            text=True,
            bufsize=1,
        )
        self.name = name

    def __call__(self, **cmd):
        self.p.stdin.write(json.dumps(cmd) + "\n")
        line = self.p.stdout.readline()
        if not line:
            raise RuntimeError(f"worker {self.name} died")
        out = json.loads(line)
        if "error" in out:
            raise RuntimeError(f"worker {self.name}: {out['error']}")
        return out

    def close(self):
        self.p.stdin.close()
        self.p.wait()


# ------------------------------------------------------------------ worker side
def worker_main() -> None:
    import traceback

    import maicbf_env
    from maicbf_env.baselines.simple_policies import GoalGreedyPolicy
    from maicbf_env.wrappers import FilterConfig, ICBFSafetyWrapper, SafetyFilter

    st = {}

    def nominal(sw, obs):
        return np.ascontiguousarray(sw.model.nominal(-sw.layout.waypoint_rel(obs).astype(float), sw.state))

    def wrapped(n, seed):
        env = ICBFSafetyWrapper(maicbf_env.parallel_env(n_agents=n, world="maze", max_steps=10**6))
        obs_d, _ = env.reset(seed=seed)
        return env, np.stack([obs_d[a] for a in env.unwrapped.possible_agents])

    def handle(c):
        k = c["cmd"]
        if k == "where":
            return {"file": maicbf_env.__file__}
        if k == "record":  # snapshots for the filter (run by one worker; both load the file)
            env, obs = wrapped(c["n"], c["seed"])
            pol, sw, snaps = GoalGreedyPolicy(env), env.swarm, []
            for t in range(c["warmup"] + c["steps"]):
                u = np.asarray(pol(obs), dtype=float)
                if t >= c["warmup"]:
                    snaps.append(
                        dict(
                            state=sw.state.copy(),
                            u_des=u.copy(),
                            goals=sw.goals.copy(),
                            **env.safety_filter.agent_state(),
                        )
                    )
                obs = env.step_array(u).obs
            np.savez(c["path"], **{f"{i}_{key}": v for i, s in enumerate(snaps) for key, v in s.items()})
            return {"snapshots": len(snaps)}
        if k == "filter_setup":
            env, _ = wrapped(c["n"], c["seed"])
            sw, cfg = env.swarm, env.swarm.config
            f = SafetyFilter(
                sw.model,
                sw.world,
                cfg.agent_radius,
                cfg.sensing_radius,
                FilterConfig(),
                reach_tolerance=cfg.reach_tolerance,
            )
            z = np.load(c["path"])
            snaps = [
                {key: z[f"{i}_{key}"] for key in ("state", "u_des", "goals", "u_prev", "momentum", "stuck_steps")}
                for i in range(c["snapshots"])
            ]
            st[("filter", c["n"])] = (f, snaps)
            return {}
        if k == "filter":
            import maicbf_env.wrappers.safety.filter as fm
            import maicbf_env.wrappers.safety.rows as rm
            import types

            f, snaps = st[("filter", c["n"])]
            s = snaps[c["k"]]
            f.reset(None, len(s["state"]))
            f.set_agent_state(s)
            # sections on the thread's CPU clock (the wall clock counts the other jobs' slices)
            fm.time = rm.time = types.SimpleNamespace(perf_counter=time.thread_time)
            c0, t0 = time.thread_time(), time.perf_counter()
            f.filter(s["state"], s["u_des"], goals=s["goals"])
            t1, c1 = time.perf_counter(), time.thread_time()
            sec = dict(f.last_timing)
            sec["tree_trust"] = sec["constraints"] - sum(sec[q] for q in ("margins", "pairs", "walls", "rows"))
            sec["after"] = sec["total"] - sec["setup"] - sec["constraints"] - sec["solve"]
            return {"wall": t1 - t0, "cpu": c1 - c0, "sections": sec}
        if k == "env_setup":
            env = maicbf_env.parallel_env(n_agents=c["n"], world="maze", max_steps=10**6)
            obs_d, _ = env.reset(seed=c["seed"])
            sw = env.unwrapped.swarm
            obs = np.stack([obs_d[a] for a in env.possible_agents])
            for _ in range(c["warmup"]):
                obs = sw.step(nominal(sw, obs)).obs
            st[("env", c["n"])] = [sw, obs]
            return {}
        if k == "env":
            box = st[("env", c["n"])]
            sw, obs = box
            wall, cpu = [], []
            for _ in range(c["steps"]):
                u = nominal(sw, obs)
                c0, t0 = time.thread_time(), time.perf_counter()
                obs = sw.step(u).obs
                wall.append(time.perf_counter() - t0)
                cpu.append(time.thread_time() - c0)
            box[1] = obs
            return {"wall": wall, "cpu": cpu}
        if k == "wrapper_setup":
            env, obs = wrapped(c["n"], c["seed"])
            pol = GoalGreedyPolicy(env)
            for _ in range(c["warmup"]):
                obs = env.step_array(np.asarray(pol(obs), dtype=float)).obs
            st[("wrapper", c["n"])] = [env, pol, obs]
            return {}
        if k == "wrapper":
            box = st[("wrapper", c["n"])]
            env, pol, obs = box
            wall, cpu = [], []
            for _ in range(c["steps"]):
                u = np.asarray(pol(obs), dtype=float)
                c0, t0 = time.thread_time(), time.perf_counter()
                obs = env.step_array(u).obs
                wall.append(time.perf_counter() - t0)
                cpu.append(time.thread_time() - c0)
            box[2] = obs
            return {"wall": wall, "cpu": cpu}
        raise ValueError(f"unknown command {k}")

    for line in sys.stdin:
        try:
            out = handle(json.loads(line))
        except Exception:  # reported to the parent, which raises
            out = {"error": traceback.format_exc()}
        sys.stdout.write(json.dumps(out) + "\n")
        sys.stdout.flush()


# ------------------------------------------------------------------ parent side
def _abba(workers, fn, rounds):
    """fn(worker) -> result, in ABBA order for ``rounds`` rounds; results per worker name."""
    out = {w.name: [] for w in workers}
    a, b = workers
    for r in range(rounds):
        for w in (a, b) if r % 2 == 0 else (b, a):
            out[w.name].append(fn(w))
    return out


def _summary(base, new):
    mb, mn = float(np.median(base)) * 1e3, float(np.median(new)) * 1e3
    return {"base_ms": mb, "new_ms": mn, "ratio": mb / mn}


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--worker", action="store_true", help=argparse.SUPPRESS)
    ap.add_argument("--base-rev", default="main", help="git revision of the 'before' version (default main)")
    ap.add_argument("--sizes", type=int, nargs="+", default=[1024, 10000])
    ap.add_argument("--only", nargs="+", choices=["filter", "env", "wrapper"], default=["filter", "env", "wrapper"])
    ap.add_argument("--warmup", type=int, default=100, help="steps before timing (cruise speed)")
    ap.add_argument("--snapshots", type=int, default=10, help="filter snapshots")
    ap.add_argument("--repeats", type=int, default=4, help="filter calls per snapshot and version")
    ap.add_argument("--env-steps", type=int, default=60, help="timed env / wrapper steps per version")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", type=Path, default=ROOT / "benchmarks" / "results" / "ab_compare.json")
    args = ap.parse_args(argv)
    if args.worker:
        worker_main()
        return {}
    rev = subprocess.run(
        ["git", "-C", str(ROOT), "rev-parse", "--short", args.base_rev], capture_output=True, text=True, check=True
    ).stdout.strip()
    head = subprocess.run(
        ["git", "-C", str(ROOT), "rev-parse", "--short", "HEAD"], capture_output=True, text=True, check=True
    ).stdout.strip()
    dirty = bool(
        subprocess.run(
            ["git", "-C", str(ROOT), "status", "--porcelain", "--untracked-files=no"], capture_output=True, text=True
        ).stdout.strip()
    )
    load0 = os.getloadavg()
    res = {
        "base_rev": rev,
        "new": head + (" + uncommitted changes" if dirty else ""),
        "load_before": load0,
        "cpus": os.cpu_count(),
        "sizes": {},
    }
    with tempfile.TemporaryDirectory() as td:
        tmp = Path(td)
        trees = make_trees(args.base_rev, tmp)
        ws = [Worker("base", trees["base"], tmp), Worker("new", trees["new"], tmp)]
        try:
            for w in ws:
                print(f"{w.name}: {w(cmd='where')['file']}", flush=True)
            for n in args.sizes:
                r = res["sizes"][str(n)] = {}
                if "filter" in args.only:
                    path = str(tmp / f"snaps_{n}.npz")
                    ws[1](cmd="record", n=n, seed=args.seed, warmup=args.warmup, steps=args.snapshots, path=path)
                    for w in ws:
                        w(cmd="filter_setup", n=n, seed=args.seed, path=path, snapshots=args.snapshots)
                        w(cmd="filter", n=n, k=0)  # first call untimed
                    calls = {w.name: [] for w in ws}
                    for k in range(args.snapshots):
                        got = _abba(ws, lambda w: w(cmd="filter", n=n, k=k), args.repeats)
                        for name, v in got.items():
                            calls[name] += v
                    r["filter"] = {
                        clk: _summary([c[clk] for c in calls["base"]], [c[clk] for c in calls["new"]])
                        for clk in ("wall", "cpu")
                    }
                    r["filter"]["sections_cpu"] = {
                        s: _summary([c["sections"][s] for c in calls["base"]], [c["sections"][s] for c in calls["new"]])
                        for s in SECTIONS
                    }
                for kind in ("env", "wrapper"):
                    if kind not in args.only:
                        continue
                    for w in ws:
                        w(cmd=f"{kind}_setup", n=n, seed=args.seed, warmup=args.warmup)
                    chunk = 5
                    got = _abba(ws, lambda w: w(cmd=kind, n=n, steps=chunk), max(2, args.env_steps // chunk))
                    r[kind] = {
                        clk: _summary(sum((g[clk] for g in got["base"]), []), sum((g[clk] for g in got["new"]), []))
                        for clk in ("wall", "cpu")
                    }
                    r[kind]["fastest"] = {
                        "base_ms": 1e3 * min(sum((g["wall"] for g in got["base"]), [])),
                        "new_ms": 1e3 * min(sum((g["wall"] for g in got["new"]), [])),
                    }
                print(
                    f"N={n}: "
                    + json.dumps({k: {c: round(v[c]["ratio"], 3) for c in ("wall", "cpu")} for k, v in r.items()}),
                    flush=True,
                )
        finally:
            for w in ws:
                w.close()
    res["load_after"] = os.getloadavg()
    print(
        f"\nbase = {rev}, new = {res['new']}; 1-min load average {load0[0]:.2f} -> {res['load_after'][0]:.2f} "
        f"on {os.cpu_count()} CPUs; medians, ms (base / new = the speed-up)\n"
    )
    print("| N | what | base wall | new wall | speed-up wall | base CPU | new CPU | speed-up CPU |")
    print("|---:|---|---:|---:|---:|---:|---:|---:|")
    for n, r in res["sizes"].items():
        for kind, v in r.items():
            w, c = v["wall"], v["cpu"]
            print(
                f"| {n} | {kind} | {w['base_ms']:.2f} | {w['new_ms']:.2f} | {w['ratio']:.2f}x | {c['base_ms']:.2f} "
                f"| {c['new_ms']:.2f} | {c['ratio']:.2f}x |"
            )
    if any("filter" in r for r in res["sizes"].values()):
        print("\nfilter sections, thread CPU ms, base -> new:\n")
        print("| N | " + " | ".join(SECTIONS) + " |")
        print("|---:|" + "---|" * len(SECTIONS))
        for n, r in res["sizes"].items():
            if "filter" in r:
                sc = r["filter"]["sections_cpu"]
                print(
                    f"| {n} | "
                    + " | ".join(f"{sc[s]['base_ms']:.2f} -> {sc[s]['new_ms']:.2f}" for s in SECTIONS)
                    + " |"
                )
    for n, r in res["sizes"].items():
        for kind in ("env", "wrapper"):
            if kind in r:
                f = r[kind]["fastest"]
                print(f"N={n} {kind}: fastest step base {f['base_ms']:.2f} ms, new {f['new_ms']:.2f} ms")
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(res, indent=2))
    print(f"\nwrote {args.out}")
    return res


if __name__ == "__main__":
    main()
