"""Collision avoidance measured two ways over one long episode, read off at several lengths.

Our metric (``collision_avoidance_pct``, `maicbf_env.metrics`): 100 x the share of agents that
NEVER collided (agent-agent < 2r or agent-wall < r) from the start to step t.  MA-CBF's public
evaluation (MIT-REALM/macbf ``drones/evaluate.py``) prints instead a "Mean Safety Ratio": the share
of agents not within the collision distance of another agent AT each step, averaged over the
steps, so an agent that collides once and flies on counts as safe on all its other steps.  One
episode gives both, at every prefix length, with the input-violating agents as well:

    python benchmarks/cbf_step_safety.py --methods nominal,macbf,gcbf --world empty --agents 1024 \
        --steps 2000 --at 150,300,480,1000,2000 --out benchmarks/results/cbf_compare/step_safety_1024.jsonl

Each (method, seed) is one `maicbf_env.runner.rollout`; per step the `on_step` hook reads the env's
own ``collision_agent`` / ``collision_wall`` / ``input_violation`` flags (no second collision check).
A method is a registered policy name, ``name[world=maze]`` or ``name[path=FILE]``.
"""

from __future__ import annotations

import argparse
import json
import re
import sys
import time
from pathlib import Path

import numpy as np

import maicbf_env
from maicbf_env.runner import rollout


def _policy(spec: str, world: str):
    name, _, rest = spec.partition("[")
    kw = {"world": world} if name in ("macbf", "gcbf", "ma-icbf", "mappo", "pic", "informarl") else {}
    for item in filter(None, rest.rstrip("]").split(",")):
        k, _, v = item.partition("=")
        kw[k.strip()] = v.strip()
    return name, kw


def run(spec: str, world: str, n: int, steps: int, seed: int, at: list[int], safety) -> dict:
    name, kw = _policy(spec, world)
    env = maicbf_env.parallel_env(n_agents=n, world=world, max_steps=steps)
    pol = maicbf_env.policies.load(name, env, **kw) if kw else maicbf_env.policies.make(name, env)
    ever = np.zeros(n, bool)
    ever_agent = np.zeros(n, bool)
    ever_viol = np.zeros(n, bool)
    safe_step_agent = []  # per step: share of agents with no other agent within 2r (MA-CBF's check)
    safe_step_all = []  # per step: share with no agent or wall collision
    marks = {}
    series = []  # every `every` steps: [t, CA never-collided %, MA-CBF mean safety ratio %, violators]
    every = max(1, steps // 200)

    def on_step(t, res):
        ca, cw = np.asarray(res.info["collision_agent"], bool), np.asarray(res.info["collision_wall"], bool)
        ever_agent[:] |= ca
        ever[:] |= ca | cw
        ever_viol[:] |= np.asarray(res.info["input_violation"], bool)
        safe_step_agent.append(1.0 - ca.mean())
        safe_step_all.append(1.0 - (ca | cw).mean())
        if (t + 1) % every == 0:
            series.append(
                [t + 1, 100.0 * (1.0 - ever.mean()), 100.0 * float(np.mean(safe_step_agent)), int(ever_viol.sum())]
            )
        if t + 1 in at:
            marks[t + 1] = {
                "steps": t + 1,
                "ca_never_collided_pct": 100.0 * (1.0 - ever.mean()),
                "ca_never_collided_agent_only_pct": 100.0 * (1.0 - ever_agent.mean()),
                "macbf_mean_safety_ratio_pct": 100.0 * float(np.mean(safe_step_agent)),
                "mean_step_safe_incl_walls_pct": 100.0 * float(np.mean(safe_step_all)),
                "input_violators": int(ever_viol.sum()),
            }

    t0 = time.perf_counter()
    res = rollout(
        env,
        pol,
        safety=safety,
        steps=steps,
        seed=seed,
        on_step=on_step,
        progress=True,
        label=f"{spec} {world} N={n} seed {seed}",
    )
    m = res.metrics
    # the hook and the episode metrics must agree on the full length (same flags, no second check)
    assert abs(m["collision_avoidance_pct"] - 100.0 * (1.0 - ever.mean())) < 1e-9
    return {
        "method": spec,
        "world": world,
        "n_agents": n,
        "seed": seed,
        "filter": "on" if safety else "off",
        "episode_steps": res.steps,
        "wall_s": time.perf_counter() - t0,
        "controller_ms_per_step": res.controller_ms_per_step,
        "controller_us_per_agent_step": 1e3 * res.controller_ms_per_step / n,
        "reach_rate": m["reach_rate"],
        "success_rate": m["success_rate"],
        "deadlocks": m["deadlocks"],
        "at": [marks[k] for k in sorted(marks)],
        "series": series,
    }


def plot(jsonl: Path, png: Path) -> None:
    """CA (never collided) and MA-CBF's mean safety ratio against time, one line per method."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rows = [json.loads(x) for x in jsonl.read_text().splitlines() if x.strip()]
    fig, ax = plt.subplots(1, 2, figsize=(11, 4))
    for r in rows:
        s = np.asarray(r["series"], float)
        lab = f"{r['method']} (seed {r['seed']})"
        ax[0].plot(s[:, 0] * 0.05, s[:, 1], label=lab)
        ax[1].plot(s[:, 0] * 0.05, s[:, 2], label=lab)
    ax[0].set_title("agents never collided so far (our CA %)")
    ax[1].set_title("mean over steps of agents not in collision (MA-CBF's ratio)")
    for a in ax:
        a.set_xlabel("episode time (s)")
        a.set_ylabel("%")
        a.grid(alpha=0.3)
    r0 = rows[0]
    fig.suptitle(f"{r0['world']} world, N = {r0['n_agents']}, filter {r0['filter']}")
    ax[0].legend(fontsize=8)
    fig.tight_layout()
    png.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(png, dpi=110)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--methods", default="nominal,macbf,gcbf")
    p.add_argument("--world", choices=("empty", "maze"), default="empty")
    p.add_argument("--agents", type=int, default=1024)
    p.add_argument("--steps", type=int, default=2000)
    p.add_argument("--seeds", default="0", help="comma-separated seeds")
    p.add_argument("--at", default="150,300,480,1000,2000", help="prefix lengths to report")
    p.add_argument("--filter", choices=("on", "off"), default="off")
    p.add_argument("--out", type=Path, required=True, help="JSONL, one line per (method, seed), appended")
    p.add_argument("--plot", type=Path, default=None, help="only plot OUT's series to this PNG (no runs)")
    a = p.parse_args(argv)
    if a.plot is not None:
        plot(a.out, a.plot)
        return 0
    try:
        import torch

        torch.set_num_threads(1)  # shared 2-core machine
    except ImportError:
        pass
    at = sorted({int(x) for x in a.at.split(",") if int(x) <= a.steps} | {a.steps})
    a.out.parent.mkdir(parents=True, exist_ok=True)
    specs = [s.strip(",") for s in re.findall(r"[^,\[]+(?:\[[^\]]*\])?", a.methods)]  # commas inside [...] kept
    for spec in specs:
        for seed in [int(s) for s in a.seeds.split(",")]:
            row = run(spec, a.world, a.agents, a.steps, seed, at, "mpc-icbf" if a.filter == "on" else None)
            with a.out.open("a") as f:
                f.write(json.dumps(row) + "\n")
            for mk in row["at"]:
                print(
                    f"{spec:>24} seed {seed} t={mk['steps']:>5}: CA(never) {mk['ca_never_collided_pct']:6.2f} %  "
                    f"MA-CBF safety ratio {mk['macbf_mean_safety_ratio_pct']:6.2f} %  "
                    f"violators {mk['input_violators']}",
                    flush=True,
                )
            print(
                f"{spec} seed {seed}: {row['wall_s']:.0f} s wall, {row['controller_ms_per_step']:.1f} ms/step",
                file=sys.stderr,
                flush=True,
            )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
