"""What a MARL checkpoint adds to k(x), and which of a run's checkpoints to ship: held-out seeds.

MAPPO, PIC and InforMARL here are residuals on the env's reference controller k(x) (the saturated
LQR to the next waypoint).  This script measures, for each candidate checkpoint and for k(x)
itself, UNFILTERED episodes on held-out seeds (disjoint from the training episodes, the training
evaluation and the comparison grid): the env's own return per agent (the reward the methods are
evaluated on), collision avoidance %, reach, input violations, deadlocks, and the residual
itself: |u - k(x)| per input, in units of the input limit, on the states the policy visits
(mean over agent-steps and inputs, its 95th percentile, and the share of agent-steps where some
input differs from k(x) by more than 5 % of its limit).

    # choose PIC's empty-world checkpoint among a run's snapshots (maicbf train pic ... --snapshots)
    python benchmarks/marl_contribution.py --method pic --world empty \
        --candidates outputs/runs4/pic_empty/snapshots/*.pt --out benchmarks/results/marl_select_pic_empty.json
    # the shipped checkpoints of all three against k(x)
    python benchmarks/marl_contribution.py --method mappo,pic,informarl --world empty,maze

Selection rule (fixed before looking): the candidate with the highest held-out env return per
agent, averaged over the agent counts and seeds, among those trained for at least ``--min-step``
env steps (PIC's actor is not updated before ``--actor-delay``: a snapshot from then is the
untrained network, measured as a reference but not shipped); the table prints every candidate so the choice
can be checked.  Prints a markdown table (mean (worst) over seeds) and writes every episode's row
and the summary as JSON.
"""

from __future__ import annotations

import argparse
import json
import platform
import sys
import time
from pathlib import Path

import numpy as np

import maicbf_env
from maicbf_env.learning.checkpoint import atomic_write_text
from maicbf_env.policies import PolicyBase, load
from maicbf_env.runner import rollout


HELD_OUT = (5000, 5001, 5002, 5003, 5004)  # not a training-episode, training-evaluation or grid seed
METRICS = (
    "env_return",
    "collision_avoidance_pct",
    "reach_rate",
    "input_violations",
    "deadlocks",
    "residual_mean",
    "residual_p95",
    "residual_share",
)
LOWER_IS_WORSE = {"env_return", "collision_avoidance_pct", "reach_rate"}  # the worst seed: min; else max


class ResidualProbe(PolicyBase):
    """Acts as ``inner`` and records |inner(obs) - k(obs)| / u_limit on every call."""

    def __init__(self, inner, env):
        self.inner = inner
        self.name = getattr(inner, "name", "policy")
        self.k = load("nominal", env)
        self.u_limit = np.asarray(env.unwrapped.swarm.model.u_limit, dtype=float)
        self.dev: list[np.ndarray] = []

    def reset(self, n_agents, seed=None):
        self.inner.reset(n_agents, seed)
        self.k.reset(n_agents, seed)
        self.dev = []

    def act(self, obs):
        u = np.asarray(self.inner.act(obs), dtype=float)
        self.dev.append(np.abs(u - self.k.act(obs)) / self.u_limit)
        return u


def episode(policy, world: str, n: int, seed: int, steps: int) -> dict:
    env = maicbf_env.parallel_env(n_agents=n, world=world)
    probe = ResidualProbe(policy, env)
    ret = [0.0]
    res = rollout(
        env, probe, seed=seed, steps=steps, on_step=lambda t, r: ret.__setitem__(0, ret[0] + float(np.mean(r.reward)))
    )
    env.close()
    dev = np.concatenate(probe.dev)  # (steps * n, m)
    m = res.metrics
    return {
        "env_return": ret[0],
        "collision_avoidance_pct": float(m["collision_avoidance_pct"]),
        "reach_rate": float(m["reach_rate"]),
        "input_violations": float(m["input_violations"]),
        "deadlocks": float(m["deadlocks"]),
        "residual_mean": float(dev.mean()),
        "residual_p95": float(np.percentile(dev, 95)),
        "residual_share": float((dev.max(axis=1) > 0.05).mean()),
    }


def summarize(rows: list[dict]) -> dict:
    out = {"seeds": len(rows)}
    for k in METRICS:
        v = np.array([r[k] for r in rows], dtype=float)
        out[k] = float(v.mean())
        out[f"worst_{k}"] = float(v.min() if k in LOWER_IS_WORSE else v.max())
    return out


def candidates_for(method: str, world: str, paths: list[str]) -> list[tuple[str, str | None]]:
    """(label, path or None for the shipped one)."""
    if not paths:
        return [(f"{method} (shipped)", None)]
    return [(f"{method} {Path(p).stem}", p) for p in paths]


def _step(cell: dict) -> int:
    """The training env step of a candidate's actor (its checkpoint JSON), -1 if unknown."""
    if not cell["path"]:
        return -1
    extra = json.loads(Path(cell["path"]).with_suffix(".json").read_text()).get("extra", {})
    return int(extra.get("actor_from_step", extra.get("env_steps", -1)) or -1)


def plot(result: dict, path: str) -> None:
    """Held-out return and collision avoidance of each candidate against its training step (read
    from the checkpoint's JSON), k(x) as a line: the selection among a run's snapshots, drawn."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(10, 3.6))
    for world in sorted({c["world"] for c in result["cells"]}):
        cands = [c for c in result["cells"] if c["world"] == world and c["path"]]
        steps = [
            json.loads(Path(c["path"]).with_suffix(".json").read_text())["extra"].get("actor_from_step", 0)
            for c in cands
        ]
        order = np.argsort(steps)
        nom = [c for c in result["cells"] if c["world"] == world and c["method"] == "nominal"]
        for ax, key, title in (
            (axes[0], "env_return", "held-out env return / agent"),
            (axes[1], "collision_avoidance_pct", "held-out collision avoidance %"),
        ):
            for n in result["agents"]:
                ys = [cands[i]["per_n"][str(n)]["summary"][key] for i in order]
                (line,) = ax.plot(np.array(steps)[order], ys, "o-", label=f"{world} N={n}")
                if nom:
                    ax.axhline(nom[0]["per_n"][str(n)]["summary"][key], color=line.get_color(), ls="--", lw=1)
            ax.set_xlabel("training env steps of the snapshot")
            ax.set_title(title + " (dashed: k(x))", fontsize=9)
    axes[0].legend(fontsize=7)
    fig.suptitle(f"{len(result['seeds'])} held-out seeds, {result['steps']} steps, unfiltered", fontsize=9)
    fig.tight_layout()
    fig.savefig(path, dpi=110)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--method", default="mappo,pic,informarl", help="comma list (one method with --candidates)")
    p.add_argument("--world", default="empty,maze", help="comma list")
    p.add_argument("--candidates", nargs="*", default=[], help="checkpoint files (default: the shipped one)")
    p.add_argument("--agents", type=int, nargs="+", default=[8, 32, 64])
    p.add_argument("--seeds", type=int, nargs="+", default=list(HELD_OUT))
    p.add_argument("--steps", type=int, default=600)
    p.add_argument(
        "--min-step",
        type=int,
        default=-1,
        help="candidates trained for fewer env steps are measured but not selected (e.g. PIC's "
        "actor before its first update)",
    )
    p.add_argument("--no-nominal", action="store_true", help="skip the k(x) reference rows")
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--out", default="benchmarks/results/marl_contribution.json")
    p.add_argument("--plot", default=None, help="also draw the candidates' held-out metrics against their step (PNG)")
    p.add_argument("--from-json", default=None, help="no episodes: redraw --plot from an earlier run's JSON")
    a = p.parse_args(argv)
    if a.from_json:
        if not a.plot:
            p.error("--from-json needs --plot")
        plot(json.loads(Path(a.from_json).read_text()), a.plot)
        return 0
    methods, worlds = a.method.split(","), a.world.split(",")
    if a.candidates and len(methods) != 1:
        p.error("--candidates needs exactly one --method")
    if len(a.seeds) < 3:
        p.error("use at least 3 held-out seeds")
    import torch

    torch.set_num_threads(a.threads)
    t_start = time.perf_counter()
    result = {
        "command": "python benchmarks/marl_contribution.py " + " ".join(sys.argv[1:] if argv is None else argv),
        "agents": a.agents,
        "seeds": a.seeds,
        "steps": a.steps,
        "machine": platform.node(),
        "cells": [],
    }
    for world in worlds:
        rows_md = []
        entries = [] if a.no_nominal else [("k(x) (nominal)", "nominal", None)]
        for method in methods:
            entries += [(label, method, path) for label, path in candidates_for(method, world, a.candidates)]
        for label, method, path in entries:
            if method == "nominal":
                pol = "nominal"
            elif path is None:
                pol = load(method, world=world)
            else:
                pol = load(method, world=world, path=path)
            per_n = {}
            for n in a.agents:
                if isinstance(pol, str):
                    env = maicbf_env.parallel_env(n_agents=n, world=world)
                    policy = load("nominal", env)
                    env.close()
                else:
                    policy = pol
                eps = [episode(policy, world, n, s, a.steps) for s in a.seeds]
                per_n[n] = {"summary": summarize(eps), "episodes": eps}
            overall = float(np.mean([per_n[n]["summary"]["env_return"] for n in a.agents]))
            result["cells"].append(
                {
                    "world": world,
                    "label": label,
                    "method": method,
                    "path": path,
                    "mean_env_return": overall,
                    "per_n": {str(k): v for k, v in per_n.items()},
                }
            )
            for n in a.agents:
                s = per_n[n]["summary"]
                rows_md.append(
                    f"| {label} | {n} | {s['env_return']:.1f} ({s['worst_env_return']:.1f}) | "
                    f"{s['collision_avoidance_pct']:.1f} ({s['worst_collision_avoidance_pct']:.1f}) | "
                    f"{s['reach_rate']:.3f} ({s['worst_reach_rate']:.3f}) | "
                    f"{s['input_violations']:.1f} ({s['worst_input_violations']:.0f}) | "
                    f"{s['deadlocks']:.1f} ({s['worst_deadlocks']:.0f}) | "
                    f"{s['residual_mean']:.4f} | {s['residual_p95']:.4f} | {100 * s['residual_share']:.1f} |"
                )
            print(f"{world} {label}: mean held-out env return {overall:.2f}", file=sys.stderr, flush=True)
        cands = [c for c in result["cells"] if c["world"] == world and c["method"] != "nominal"]
        eligible = [c for c in cands if _step(c) >= a.min_step]
        if len(methods) == 1 and eligible:  # a choice among one method's checkpoints
            best = max(eligible, key=lambda c: c["mean_env_return"])
            result.setdefault("selected", {})[world] = {
                "label": best["label"],
                "path": best["path"],
                "mean_env_return": best["mean_env_return"],
            }
        print(f"\n#### {world}: {a.steps} steps, unfiltered, held-out seeds {a.seeds} (mean (worst) over seeds)\n")
        print(
            "| policy | N | env return / agent | collision avoidance % | reach | input violations | deadlocks "
            "| mean abs(u - k(x)) / limit | p95 | agent-steps > 5 % off k(x) (%) |"
        )
        print("|---|---|---|---|---|---|---|---|---|---|")
        print("\n".join(rows_md))
        if len(methods) == 1 and eligible:
            print(f"\nselected (highest mean held-out env return): {result['selected'][world]}")
    result["wall_s"] = round(time.perf_counter() - t_start, 1)
    atomic_write_text(a.out, json.dumps(result, indent=1))
    if a.plot:
        plot(result, a.plot)
    print(f"\nwall {result['wall_s']} s; wrote {a.out}", file=sys.stderr)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
