"""MA-ICBF's results tables: generalization, the point of learning, and the certificate's quality.

    python benchmarks/bench_generalization.py                       # every part, 2 seeds, 600 steps
    python benchmarks/bench_generalization.py --parts gen --seeds 0 1 2 --steps 800

Parts (all episodes through ``maicbf_env.runner.rollout``; the policies are the shipped checkpoints):

gen      trained with m = 4, 8, 16 agents (maze), tested with n = 256, 512, 1024 in the maze, for
         MA-ICBF (the learned controller + ``ICBFSafetyWrapper`` in "mpc-icbf" mode) and for the learned
         controller alone: MPC-ICBF triggers, deadlocks, collision avoidance %, input violations,
         reach and success rate (mean and worst over seeds).  Two trigger counts: ours
         (``mpc_icbf_triggers``, agent-steps whose proposal violated a certified constraint row) and
         the paper's (``paper_triggers``, agent-steps whose 60-step policy rollout predicts a
         collision with a neighbour; ``learning/paper_pipeline.py``).
nominal  MA-ICBF (m = 16) against the nominal k(x) + the same wrapper, n = 256 and 1024, maze and empty.
momentum MA-ICBF (m = 16) with the filter's deadlock momentum as the paper writes it
         (``FilterConfig(momentum="paper")``: w_t = gamma w_{t-1} + eta grad_x c, c = ||u(x; theta_c) -
         k(x)||^2 from the learned controller) against the geometric momentum, n = 256 and 1024, maze.
cert     the learned h on held-out rollouts (unfiltered, seeds 100+): of the state-input pairs
         (x, pi(x)) with h >= 0, the fraction that are truly safe; of the truly unsafe pairs (real
         states in collision, and the same states with an input pushed beyond its limit), the
         fraction with h < 0.

Prints markdown tables and writes everything to ``benchmarks/results/bench_generalization.json``.
"""

from __future__ import annotations

import argparse
import platform
import sys
import time
from pathlib import Path

import numpy as np
import torch

from maicbf_env.io import atomic_write_json
from maicbf_env.learning.losses import state_labels, unsafe_inputs
from maicbf_env.learning.ma_icbf import load_policy
from maicbf_env.runner import rollout
from maicbf_env.learning.paper_pipeline import PaperTriggerCounter
from maicbf_env.scenarios import filter_episode as _filter_episode

PAPER_HORIZON = 60  # steps (3 s): the paper trigger's look-ahead (maicbf_env/learning/paper_pipeline.py)


def filter_episode(n, world, policy, safety, seed, steps):
    """``scenarios.filter_episode`` with the paper's trigger counted beside ours (``paper_triggers``:
    agent-steps whose 60-step policy rollout predicts a collision with a neighbour)."""
    counter = PaperTriggerCounter(policy, horizon=PAPER_HORIZON)
    row = _filter_episode(n, world, counter, safety, seed, steps)
    row["paper_triggers"] = counter.triggers
    return row


KEYS = [
    "mpc_icbf_triggers",
    "paper_triggers",
    "deadlocks",
    "collision_avoidance_pct",
    "input_violations",
    "reach_rate",
    "success_rate",
]
WORST = {
    "mpc_icbf_triggers": max,
    "paper_triggers": max,
    "deadlocks": max,
    "collision_avoidance_pct": min,
    "input_violations": max,
    "reach_rate": min,
    "success_rate": min,
}


def _agg(rows, key):
    vals = [r[key] for r in rows if r.get(key) is not None]  # (rows of earlier runs lack paper_triggers)
    if not vals:
        return float("nan"), float("nan")
    return float(np.mean(vals)), float(WORST[key](vals))


def _fmt(mean, worst, key):
    if key in ("collision_avoidance_pct",):
        return f"{mean:.2f} ({worst:.2f})"
    if key in ("reach_rate", "success_rate"):
        return f"{mean:.3f} ({worst:.3f})"
    return f"{mean:.1f} ({worst:g})"


def part_gen(args, out):
    rows = []
    for world in args.gen_worlds:
        for m in args.train_m:
            pol = load_policy(m=m)  # the maze checkpoints (the paper's table is a maze table)
            for n in args.n:
                for safety in ("mpc-icbf", None):
                    for s in args.seeds:
                        t0 = time.perf_counter()
                        r = filter_episode(n, world, pol, safety, s, args.steps)
                        r.update(train_m=m, world=world, method="MA-ICBF" if safety else "learned alone")
                        rows.append(r)
                        print(
                            f"  {world} m={m} n={n} {r['method']:<13} seed {s}: {time.perf_counter() - t0:.1f} s",
                            file=sys.stderr,
                        )
    # rows of other (world, m) from an earlier run with the same protocol are kept
    prev = [
        r
        for r in out.get("gen", [])
        if (r.get("world", "maze"), r["train_m"]) not in {(w, m) for w in args.gen_worlds for m in args.train_m}
        and r["steps"] == args.steps
        and r["seed"] in args.seeds
    ]
    rows = prev + rows
    out["gen"] = rows
    for world in sorted({r.get("world", "maze") for r in rows}):
        wrows = [r for r in rows if r.get("world", "maze") == world]
        ms = sorted({r["train_m"] for r in wrows})
        print(f"\n### Generalization ({world}, {args.steps} steps, seeds {args.seeds}): mean (worst)\n")
        print("| trained m | method | metric | " + " | ".join(f"n={n}" for n in args.n) + " |")
        print("|---|---|---|" + "---|" * len(args.n))
        for m in ms:
            for method in ("MA-ICBF", "learned alone"):
                for key in KEYS:
                    if method == "learned alone" and key == "mpc_icbf_triggers":
                        continue
                    cells = [
                        _fmt(
                            *_agg(
                                [
                                    r
                                    for r in wrows
                                    if r["train_m"] == m and r["method"] == method and r["n_agents"] == n
                                ],
                                key,
                            ),
                            key,
                        )
                        for n in args.n
                    ]
                    print(f"| {m} | {method} | {key} | " + " | ".join(cells) + " |")


def part_nominal(args, out):
    rows = []
    names = (
        ["MA-ICBF (m=16)"] + ([f"MA-ICBF ({Path(args.path).parent.name})"] if args.path else []) + ["nominal + wrapper"]
    )
    for world in ("maze", "empty"):
        # the shipped m = 16 checkpoint for this world (load_policy falls back to the maze one)
        pols = [(names[0], load_policy(m=16, world=world))]
        if args.path:  # another checkpoint beside the shipped one (an experiment)
            pols.append((names[1], load_policy(path=args.path)))
        pols.append(("nominal + wrapper", "nominal"))
        for n in args.n_nominal:
            for name, p in pols:
                for s in args.seeds:
                    r = filter_episode(n, world, p, "mpc-icbf", s, args.steps)
                    r.update(world=world, method=name)
                    rows.append(r)
                    print(f"  {world} n={n} {name} seed {s}", file=sys.stderr)
    out["nominal"] = rows
    keys = KEYS + ["filter_modified", "filter_correction_sum"]
    print(f"\n### MA-ICBF vs nominal + wrapper ({args.steps} steps, seeds {args.seeds}): mean (worst)\n")
    print("| world | n | method | " + " | ".join(keys) + " |")
    print("|---|---|---|" + "---|" * len(keys))
    for world in ("maze", "empty"):
        for n in args.n_nominal:
            for name in names:
                sel = [r for r in rows if r["world"] == world and r["n_agents"] == n and r["method"] == name]
                cells = []
                for k in keys:
                    vals = [r[k] for r in sel]
                    if k == "filter_modified":
                        cells.append(f"{np.mean(vals):.0f}")
                    elif k == "filter_correction_sum":
                        cells.append(f"{np.mean(vals):.2f}")
                    else:
                        cells.append(_fmt(*_agg(sel, k), k))
                print(f"| {world} | {n} | {name} | " + " | ".join(cells) + " |")


def part_momentum(args, out):
    rows = []
    pol = load_policy(m=16)
    for n in args.n_nominal:
        for kind in ("geometric", "paper"):
            for s in args.seeds:
                r = filter_episode(n, "maze", pol, {"mode": "mpc-icbf", "momentum": kind}, s, args.steps)
                r.update(momentum=kind)
                rows.append(r)
                print(f"  n={n} momentum={kind} seed {s}", file=sys.stderr)
    out["momentum"] = rows
    keys = KEYS + ["filter_modified"]
    print(f"\n### Deadlock momentum, MA-ICBF m=16, maze ({args.steps} steps, seeds {args.seeds}): mean (worst)\n")
    print("| n | momentum | " + " | ".join(keys) + " |")
    print("|---|---|" + "---|" * len(keys))
    for n in args.n_nominal:
        for kind in ("geometric", "paper"):
            sel = [r for r in rows if r["n_agents"] == n and r["momentum"] == kind]
            cells = [
                f"{np.mean([r[k] for r in sel]):.0f}" if k == "filter_modified" else _fmt(*_agg(sel, k), k)
                for k in keys
            ]
            print(f"| {n} | {kind} | " + " | ".join(cells) + " |")


def part_cert(args, out):
    res = {str(k): v for k, v in out.get("cert", {}).items() if int(k) not in args.train_m}  # other m kept
    gen = torch.Generator().manual_seed(0)
    print(
        f"\n### Certificate quality on held-out rollouts (maze, n={args.cert_n}, unfiltered, "
        f"{args.steps} steps, seeds {[100 + s for s in args.seeds]}, every 5th step)\n"
    )
    print(
        "| trained m | pairs | h>=0 pairs truly safe | real unsafe states | of them h<0 | "
        "beyond-limit inputs with h<0 |"
    )
    print("|---|---|---|---|---|---|")
    for m in args.train_m:
        pol = load_policy(m=m)
        lay = pol.layout
        kept = []

        def grab(t, res_, kept=kept):
            if t % 5 == 0:
                kept.append(res_.obs.copy())

        for s in args.seeds:
            rollout(
                {"n_agents": args.cert_n, "world": "maze", "max_steps": args.steps}, pol, seed=100 + s, on_step=grab
            )
        obs = torch.from_numpy(np.concatenate(kept))
        with torch.no_grad():
            u = pol.control(obs)
            h = pol.certificate(obs, u)
            unsafe, _, _ = state_labels(obs, lay, pol.agent_radius)
            lim = torch.as_tensor(pol.u_limit, dtype=torch.float32)
            inadmissible = (u.abs() > lim).any(-1)
            truly_safe = ~unsafe & ~inadmissible
            h_bad_u = pol.certificate(obs, unsafe_inputs(u, lim, gen))
        pos = h >= 0
        r = {
            "pairs": int(len(h)),
            "h_nonneg": int(pos.sum()),
            "h_nonneg_truly_safe": float(truly_safe[pos].float().mean()) if pos.any() else float("nan"),
            "real_unsafe": int((unsafe | inadmissible).sum()),
            "real_unsafe_h_neg": float((h[unsafe | inadmissible] < 0).float().mean())
            if (unsafe | inadmissible).any()
            else float("nan"),
            "bad_input_h_neg": float((h_bad_u < 0).float().mean()),
        }
        res[str(m)] = r
        print(
            f"| {m} | {r['pairs']} | {r['h_nonneg_truly_safe']:.4f} | {r['real_unsafe']} | "
            f"{r['real_unsafe_h_neg']:.3f} | {r['bad_input_h_neg']:.4f} |"
        )
    out["cert"] = res


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument(
        "--parts",
        nargs="+",
        choices=["gen", "nominal", "momentum", "cert"],
        default=["gen", "nominal", "momentum", "cert"],
    )
    p.add_argument("--train-m", type=int, nargs="+", default=[4, 8, 16])
    p.add_argument("--n", type=int, nargs="+", default=[256, 512, 1024])
    p.add_argument("--n-nominal", type=int, nargs="+", default=[256, 1024])
    p.add_argument(
        "--gen-worlds",
        nargs="+",
        choices=["maze", "paper_maze"],
        default=["maze"],
        help="worlds of the generalization table",
    )
    p.add_argument("--cert-n", type=int, default=256)
    p.add_argument("--path", default=None, help="nominal part: also run this ma-icbf checkpoint")
    p.add_argument("--seeds", type=int, nargs="+", default=[0, 1])
    p.add_argument("--steps", type=int, default=600, help="episode length (steps of 0.05 s)")
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--out", default=str(Path(__file__).parent / "results" / "bench_generalization.json"))
    a = p.parse_args(argv)
    torch.set_num_threads(a.threads)
    out = {"config": vars(a), "machine": platform.platform(), "started": time.strftime("%Y-%m-%d %H:%M:%S")}
    path = Path(a.out)
    if path.is_file():  # keep the other parts of an earlier run
        import json

        prev = json.loads(path.read_text())
        kept = {k: v for k, v in prev.items() if k.removeprefix("config_") in ("gen", "nominal", "momentum", "cert")}
        out = {**kept, **out}  # each part with the options it ran with (config_<part>)
    t0 = time.perf_counter()
    for part in a.parts:
        {"gen": part_gen, "nominal": part_nominal, "momentum": part_momentum, "cert": part_cert}[part](a, out)
        out[f"config_{part}"] = vars(a)
        atomic_write_json(path, out)
    print(f"\nwall {time.perf_counter() - t0:.0f} s; wrote {path}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
