"""The paper's pipeline, the paper's trigger count, the network's ablation and the paper's momentum.

    python benchmarks/bench_paper.py --parts paper ablation momentum --n 256 --steps 300 --seeds 0 1 2 3 4

Parts (every episode through ``maicbf_env.runner.rollout``; seeds 0.. are evaluation seeds):

paper     ``safety="paper"`` (the NN alone until its rollout predicts a collision, then the paper's
          MPC-ICBF: ``maicbf_env/learning/paper_pipeline.py``), ``"paper+backstop"`` (then the sound
          filter) and ``"mpc-icbf"`` (the sound filter alone), for MA-ICBF m = 16, in the maze and the
          empty world: collision avoidance %, agents collided, input violations, both trigger counts
          (ours: a certified row violated; the paper's: the 60-step rollout predicts a collision),
          reach, deadlocks and the controller time per agent.
ablation  MA-ICBF m = 16 against the same controller with its network's output layer zeroed
          (u = k(x)) and plain k(x), all through the sound filter: both trigger counts, the filter's
          modified agent-steps and summed correction, reach.
momentum  ``FilterConfig(momentum="paper")`` (grad_x c(x; theta), c = ||u(x; theta_c) - k(x)||^2 from
          the m = 16 network) against the geometric momentum and no momentum, on antipodal swaps (empty world) and
          the maze: agent-steps the momentum was active, the size of eta * grad_x c where it was,
          deadlocks and reach.

Means and worst over the seeds; everything to ``benchmarks/results/bench_paper.json``.
"""

from __future__ import annotations

import argparse
import copy
import platform
import sys
import time
from pathlib import Path

import numpy as np
import torch

from maicbf_env.io import atomic_write_json
from maicbf_env.learning.ma_icbf import load_policy
from maicbf_env.learning.paper_pipeline import PaperConfig, PaperTriggerCounter
from maicbf_env.runner import rollout

HORIZON = 60
PAPER_KEYS = [
    "collision_avoidance_pct",
    "n_collided_agent",
    "n_collided_wall",
    "input_violations",
    "paper_triggers",
    "ours_triggers",
    "reach_rate",
    "deadlocks",
    "controller_us_per_agent",
]
ABLATION_KEYS = [
    "ours_triggers",
    "paper_triggers",
    "filter_modified",
    "filter_correction_sum",
    "reach_rate",
    "deadlocks",
    "collision_avoidance_pct",
    "input_violations",
]
MOMENTUM_KEYS = [
    "momentum_active",
    "eta_grad_median",
    "eta_grad_max",
    "deadlocks",
    "reach_rate",
    "collision_avoidance_pct",
]


def episode(n, world, policy, safety, seed, steps, options=None, env_extra=None):
    """One episode: its row with both trigger counts, the filter's modified steps and correction."""
    acc = {"modified": 0, "correction": 0.0, "momentum": 0, "grad": []}
    counter = PaperTriggerCounter(policy, horizon=HORIZON)
    hook = {}

    def count(t, res):
        info = res.info
        if "filter_modified" in info:
            acc["modified"] += int(np.count_nonzero(info["filter_modified"]))
            acc["correction"] += float(np.sum(info["filter_correction"]))
        if "filter_momentum_active" in info:
            act = np.asarray(info["filter_momentum_active"])
            acc["momentum"] += int(act.sum())
            g = hook.get("g")
            if g is not None and act.any():
                acc["grad"].extend((0.01 * np.linalg.norm(g[act], axis=1)).tolist())
            hook["g"] = None

    paper_mode = (isinstance(safety, str) and safety.startswith("paper")) or isinstance(safety, PaperConfig)
    pol = policy if paper_mode else counter  # (the paper's pipeline counts its own triggers)
    grad_fn = getattr(policy, "momentum_gradient", None)
    if isinstance(safety, dict) and safety.get("momentum") == "paper" and grad_fn is not None:

        def momentum_gradient(obs=None):
            g = grad_fn(obs)
            hook["g"] = g
            return g

        counter.momentum_gradient = momentum_gradient  # found before __getattr__
    kw = {"n_agents": n, "world": world, "max_steps": steps, **(env_extra or {})}
    t0 = time.perf_counter()
    res = rollout(kw, pol, safety=safety, seed=seed, on_step=count, options=options)
    row = res.row()
    row.update(
        paper_triggers=res.filter_counters.get("paper_triggers") if paper_mode else counter.triggers,
        filter_modified=acc["modified"],
        filter_correction_sum=acc["correction"],
        momentum_active=acc["momentum"],
        wall=time.perf_counter() - t0,
        eta_grad_median=float(np.median(acc["grad"])) if acc["grad"] else None,
        eta_grad_max=float(np.max(acc["grad"])) if acc["grad"] else None,
        ours_triggers=row.get("mpc_icbf_triggers"),
    )
    return row


WORST = {"collision_avoidance_pct": min, "reach_rate": min, "success_rate": min}


def agg(rows, key):
    vals = [r[key] for r in rows if r.get(key) is not None]
    if not vals:
        return "-"
    w = WORST.get(key, max)(vals)
    m = float(np.mean(vals))
    if key in ("reach_rate", "success_rate"):
        return f"{m:.3f} ({w:.3f})"
    if key in ("collision_avoidance_pct",):
        return f"{m:.2f} ({w:.2f})"
    if key.startswith("eta_grad"):
        return f"{m:.2e} ({w:.2e})"
    if key in ("controller_us_per_agent", "filter_correction_sum"):
        return f"{m:.1f} ({w:.1f})"
    return f"{m:.1f} ({w:g})"


def table(rows, group, keys, title):
    print(f"\n### {title}: mean (worst)\n")
    print("| " + " | ".join(group + keys) + " |")
    print("|" + "---|" * (len(group) + len(keys)))
    seen = []
    for r in rows:
        g = tuple(r[k] for k in group)
        if g not in seen:
            seen.append(g)
    for g in seen:
        sel = [r for r in rows if tuple(r[k] for k in group) == g]
        print("| " + " | ".join(str(v) for v in g) + " | " + " | ".join(agg(sel, k) for k in keys) + " |")
    sys.stdout.flush()


def controller(a, world):
    """The MA-ICBF controller measured: ``--checkpoint`` (every world) or the shipped m = 16 one."""
    return load_policy(path=a.checkpoint) if a.checkpoint else load_policy(m=16, world=world)


def zeroed(pol):
    z = copy.deepcopy(pol)
    with torch.no_grad():
        z.controller.head[-1].weight.zero_()
        z.controller.head[-1].bias.zero_()
    z.name = "ma-icbf m=16, output zeroed"
    return z


# "paper[learned]": the paper's pipeline with the learned certificate as the MPC's constraint
SAFETY = {"paper[learned]": PaperConfig(constraints="learned")}


def part_paper(a, out):
    rows = out.setdefault("paper", [])
    for world in a.worlds:
        pol = controller(a, world)
        for n in a.n:
            for safety in a.modes:
                for s in a.seeds if n <= 256 else a.seeds[: a.big_seeds]:
                    r = episode(n, world, pol, SAFETY.get(safety, safety), s, a.steps if n <= 256 else a.big_steps)
                    r.update(world=world, mode=safety)
                    rows.append(r)
                    atomic_write_json(Path(a.out), out)
                    print(f"  paper {world} n={n} {safety} s{s}: {r['wall']:.0f} s", file=sys.stderr, flush=True)
    table(
        rows,
        ["world", "n_agents", "mode", "steps"],
        PAPER_KEYS,
        f"The paper's pipeline, MA-ICBF m=16 (paper trigger horizon {HORIZON} steps = 3 s)",
    )


def part_ablation(a, out):
    rows = out.setdefault("ablation", [])
    for world in a.worlds:
        pol = controller(a, world)
        for name, p in (("ma-icbf m=16", pol), ("output zeroed", zeroed(pol)), ("k(x)", "nominal")):
            for n in a.n[:1]:
                for s in a.seeds:
                    same = [
                        q
                        for q in out.get("paper", [])
                        if name == "ma-icbf m=16"
                        and q["world"] == world
                        and q["n_agents"] == n
                        and q["seed"] == s
                        and q["steps"] == a.steps
                        and q["mode"] == "mpc-icbf"
                    ]
                    r = dict(same[0]) if same else episode(n, world, p, "mpc-icbf", s, a.steps)  # the paper part's run
                    r.update(world=world, method=name)
                    rows.append(r)
                    atomic_write_json(Path(a.out), out)
                    print(f"  ablation {world} n={n} {name} s{s}: {r['wall']:.0f} s", file=sys.stderr, flush=True)
    table(
        rows,
        ["world", "n_agents", "method", "steps"],
        ABLATION_KEYS,
        "The network's work: ablation through the sound filter",
    )


def part_momentum(a, out):
    rows = out.setdefault("momentum", [])
    pol = controller(a, "maze")
    cases = [
        ("swap", "empty", a.swap_n, {"scenario": "antipodal"}, a.swap_steps),
        ("maze", "maze", a.n[0], None, a.steps),
    ]
    for label, world, n, opts, steps in cases:
        for kind in ("paper", "geometric", "off"):  # off: no momentum, what the others are measured against
            safety = {"mode": "mpc-icbf", **({"deadlock_momentum": False} if kind == "off" else {"momentum": kind})}
            for s in a.seeds[: a.momentum_seeds]:
                r = episode(n, world, pol, safety, s, steps, options=opts)
                r.update(case=label, momentum=kind)
                rows.append(r)
                atomic_write_json(Path(a.out), out)
                print(f"  momentum {label} n={n} {kind} s{s}: {r['wall']:.0f} s", file=sys.stderr, flush=True)
    table(
        rows,
        ["case", "n_agents", "momentum", "steps"],
        MOMENTUM_KEYS,
        "Deadlock momentum: the paper's grad_x c(x; theta) from the m=16 network vs the geometric one",
    )


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument(
        "--parts", nargs="+", choices=["paper", "ablation", "momentum"], default=["paper", "ablation", "momentum"]
    )
    p.add_argument("--worlds", nargs="+", default=["maze", "empty"])
    p.add_argument("--checkpoint", default=None, help="an ma-icbf checkpoint to measure (default: the shipped m=16)")
    p.add_argument(
        "--modes",
        nargs="+",
        choices=["paper", "paper[learned]", "paper+backstop", "mpc-icbf"],
        default=["paper", "paper+backstop", "mpc-icbf"],
        help="the paper part's safety layers",
    )
    p.add_argument("--n", type=int, nargs="+", default=[256, 1024])
    p.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2, 3, 4])
    p.add_argument("--steps", type=int, default=300)
    p.add_argument("--big-steps", type=int, default=200, help="episode length for n > 256")
    p.add_argument("--big-seeds", type=int, default=1, help="seeds for n > 256")
    p.add_argument("--swap-n", type=int, default=16)
    p.add_argument("--swap-steps", type=int, default=1500)
    p.add_argument("--momentum-seeds", type=int, default=3)
    p.add_argument("--out", default=str(Path(__file__).parent / "results" / "bench_paper.json"))
    p.add_argument("--tables", nargs="+", default=None, help="print the tables of these result files and exit")
    a = p.parse_args(argv)
    if a.tables:
        import json

        rows = {"paper": [], "ablation": [], "momentum": []}
        for f in a.tables:
            d = json.loads(Path(f).read_text())
            for k in rows:
                rows[k] += d.get(k, [])
        if rows["paper"]:
            table(
                rows["paper"], ["world", "n_agents", "mode", "steps"], PAPER_KEYS, "The paper's pipeline, MA-ICBF m=16"
            )
        if rows["ablation"]:
            table(rows["ablation"], ["world", "n_agents", "method", "steps"], ABLATION_KEYS, "Ablation")
        if rows["momentum"]:
            table(rows["momentum"], ["case", "n_agents", "momentum", "steps"], MOMENTUM_KEYS, "Deadlock momentum")
        return 0
    torch.set_num_threads(1)
    out = {"config": vars(a), "machine": platform.platform(), "started": time.strftime("%Y-%m-%d %H:%M:%S")}
    t0 = time.perf_counter()
    for part in a.parts:
        {"paper": part_paper, "ablation": part_ablation, "momentum": part_momentum}[part](a, out)
        atomic_write_json(Path(a.out), out)
    print(f"\nwall {time.perf_counter() - t0:.0f} s; wrote {a.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
