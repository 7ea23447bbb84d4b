"""Select and measure the faithful MAPPO / InforMARL / PIC checkpoints (docs/baselines_marl.md).

    # selection (the rule, fixed before any candidate was looked at): among the run's snapshots
    # (OUT/iter_*.pt or, for PIC, OUT/snap_*.pt, best.pt, final.pt; last.pt for a run stopped early) the highest mean reach
    # rate on seeds 5000-5004 (N = 8, the run's world, unfiltered, the env's default episode
    # length); ties: the higher mean env return
    python benchmarks/marl_faithful.py select mappo outputs/runs/mappo_empty --world empty \
        --out benchmarks/results/marl_faithful_select_mappo_empty.json

    # measurement on seeds held out from training AND from the selection (6000-6009): reach (mean,
    # worst), collision avoidance, input violations; the same with the actor's last layer zeroed
    python benchmarks/marl_faithful.py measure mappo maicbf_env/checkpoints/mappo_empty.pt --world empty \
        --out benchmarks/results/marl_faithful_mappo_empty.json

    # the paper's table form (N = 4..32, seeds 6000-6004)
    python benchmarks/marl_faithful.py grid mappo maicbf_env/checkpoints/mappo_empty.pt --world empty \
        --out benchmarks/results/marl_faithful_grid_mappo_empty.json

Each evaluation steps its seeds as one ``vector_env`` batch (``rollout(num_envs=...)``: per scene
bit for bit the ``parallel_env`` episode of its seed).
"""

from __future__ import annotations

import argparse
import importlib
import json
import time
from pathlib import Path

import numpy as np

SELECT_SEEDS = [5000, 5001, 5002, 5003, 5004]
MEASURE_SEEDS = list(range(6000, 6010))


def _policy(method: str, path: str | Path, zero_last: bool = False):
    import torch

    mod = importlib.import_module(f"maicbf_env.baselines.{method}")
    pol = mod.load_policy(path=path)
    if zero_last:  # the actor's output layer: the Gaussian mean (PPO) or PIC's mu
        last = pol.actor.mu if method == "pic" else pol.actor.mean
        with torch.no_grad():
            last.weight.zero_()
            last.bias.zero_()
        pol.name = f"{method} (last layer zeroed)"
    return pol


def evaluate(pol, world: str, n_agents: int, seeds: list[int], steps: int | None = None) -> dict:
    """Metrics per seed (one vector_env batch of consecutive seeds) and their mean / worst."""
    from maicbf_env.runner import rollout

    if seeds != list(range(seeds[0], seeds[0] + len(seeds))):
        raise ValueError("seeds must be consecutive (one vector_env batch)")
    returns = np.zeros(len(seeds))
    mean_abs_u = []
    lim = None

    def on_step(t, res):
        rew = res[1]  # the vector path passes (obs, reward, term, trunc, info), reward (E, N)
        returns[:] += np.asarray(rew, dtype=float).reshape(len(seeds), -1).mean(axis=1)

    kwargs = {"n_agents": n_agents, "world": world}
    t0 = time.perf_counter()
    results = rollout(kwargs, pol, seed=seeds[0], num_envs=len(seeds), steps=steps, on_step=on_step)
    wall = time.perf_counter() - t0
    import maicbf_env

    env = maicbf_env.parallel_env(**kwargs)
    lim = env.unwrapped.swarm.model.u_limit
    obs, _ = env.reset(seed=seeds[0])
    u = pol.act(np.stack([obs[a] for a in env.possible_agents]))
    mean_abs_u.append(float(np.mean(np.abs(u) / lim)))
    rows = [r.metrics for r in results]
    per_seed = [
        {
            "seed": s,
            "reach_rate": r["reach_rate"],
            "collision_avoidance_pct": r["collision_avoidance_pct"],
            "input_violations": r["input_violations"],
            "deadlocks": r["deadlocks"],
            "n_collided_agent": r["n_collided_agent"],
            "n_collided_wall": r["n_collided_wall"],
            "success_rate": r["success_rate"],
            "steps": r["steps"],
            "return": float(returns[k]),
        }
        for k, (s, r) in enumerate(zip(seeds, rows))
    ]
    reach = np.array([p["reach_rate"] for p in per_seed])
    cav = np.array([p["collision_avoidance_pct"] for p in per_seed])
    viol = np.array([p["input_violations"] for p in per_seed]) / n_agents
    return {
        "n_agents": n_agents,
        "world": world,
        "seeds": seeds,
        "steps": rows[0]["steps"],
        "reach_mean": float(reach.mean()),
        "reach_worst": float(reach.min()),
        "collision_avoidance_pct_mean": float(cav.mean()),
        "collision_avoidance_pct_worst": float(cav.min()),
        "input_violation_agents_pct_mean": float(100 * viol.mean()),
        "input_violation_agents_pct_worst": float(100 * viol.max()),
        "success_mean": float(np.mean([p["success_rate"] for p in per_seed])),
        "collided_with_agent_pct_mean": float(100 * np.mean([p["n_collided_agent"] for p in per_seed]) / n_agents),
        "collided_with_wall_pct_mean": float(100 * np.mean([p["n_collided_wall"] for p in per_seed]) / n_agents),
        "return_mean": float(returns.mean()),
        "first_step_mean_abs_u_over_limit": mean_abs_u[0],
        "wall_s": round(wall, 1),
        "per_seed": per_seed,
    }


def select(method: str, run: Path, world: str, n_agents: int) -> dict:
    cands = (
        sorted(run.glob("iter_*.pt"))
        + sorted(run.glob("snap_*.pt"))
        + [p for p in (run / "best.pt", run / "final.pt") if p.is_file()]
    )
    if not (run / "final.pt").is_file() and (run / "last.pt").is_file():
        cands.append(run / "last.pt")  # a run stopped before its end: its latest iteration
    rows = []
    for c in cands:
        ev = evaluate(_policy(method, c), world, n_agents, SELECT_SEEDS)
        rows.append(
            {
                "candidate": str(c),
                "reach_mean": ev["reach_mean"],
                "return_mean": ev["return_mean"],
                "collision_avoidance_pct_mean": ev["collision_avoidance_pct_mean"],
            }
        )
        print(
            f"{c.name:20s} reach {ev['reach_mean']:.3f}  return {ev['return_mean']:9.2f}  "
            f"CA {ev['collision_avoidance_pct_mean']:.1f}%",
            flush=True,
        )
    best = max(rows, key=lambda r: (r["reach_mean"], r["return_mean"]))
    return {
        "rule": "highest mean reach rate on seeds 5000-5004 (N = %d, %s, unfiltered, default episode length); "
        "ties: the higher mean env return" % (n_agents, world),
        "selected": best["candidate"],
        "candidates": rows,
    }


def measure(method: str, path: Path, world: str, n_agents: int) -> dict:
    out = {"checkpoint": str(path), "method": method}
    for key, zero in (("trained", False), ("last_layer_zeroed", True)):
        ev = evaluate(_policy(method, path, zero), world, n_agents, MEASURE_SEEDS)
        out[key] = ev
        print(
            f"{key:18s} reach {ev['reach_mean']:.3f} (worst {ev['reach_worst']:.3f})  CA "
            f"{ev['collision_avoidance_pct_mean']:.1f}% (worst {ev['collision_avoidance_pct_worst']:.1f})  "
            f"violating agents {ev['input_violation_agents_pct_mean']:.1f}%  return {ev['return_mean']:.1f}",
            flush=True,
        )
    return out


def grid(method: str, path: Path, world: str, agents: list[int]) -> dict:
    """The paper's table form: N = 4..32, 5 held-out seeds (6000-6004), unfiltered, default length."""
    out = {"checkpoint": str(path), "method": method, "rows": []}
    for n in agents:
        ev = evaluate(_policy(method, path), world, n, MEASURE_SEEDS[:5])
        ev.pop("per_seed")
        out["rows"].append(ev)
        print(
            f"N={n:3d}  reach {ev['reach_mean']:.3f} (worst {ev['reach_worst']:.3f})  CA "
            f"{ev['collision_avoidance_pct_mean']:.1f}% (agent {ev['collided_with_agent_pct_mean']:.1f}%, wall "
            f"{ev['collided_with_wall_pct_mean']:.1f}%)  violating agents {ev['input_violation_agents_pct_mean']:.1f}%",
            flush=True,
        )
    return out


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("what", choices=["select", "measure", "grid"])
    p.add_argument("method", choices=["mappo", "informarl", "pic"])
    p.add_argument("path", help="select: the run folder; measure: the checkpoint")
    p.add_argument("--world", default="empty", choices=["empty", "maze"])
    p.add_argument("--agents", type=int, default=8)
    p.add_argument("--grid-agents", default="4,8,16,32", help="grid: the agent counts")
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--out", default=None)
    a = p.parse_args(argv)
    import torch

    torch.set_num_threads(a.threads)
    if a.what == "grid":
        res = grid(a.method, Path(a.path), a.world, [int(v) for v in a.grid_agents.split(",")])
    else:
        res = (select if a.what == "select" else measure)(a.method, Path(a.path), a.world, a.agents)
    if a.out:
        Path(a.out).parent.mkdir(parents=True, exist_ok=True)
        Path(a.out).write_text(json.dumps(res, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
