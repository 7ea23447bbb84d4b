"""The dense T-junction case (``junction_case``, used by ``tests/test_liveness.py``) under each set of
junction rules: one episode per (rules, world seed), momentum on, 4,000 steps (docs/deadlocks.md).

    python benchmarks/junction_rules.py [--world-seeds 0 1 2] [--rules lanes layers ...]
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).parent))
from bench_deadlock import run_cell  # noqa: E402

import maicbf_env  # noqa: E402

# name: (nominal options, filter options)
RULES = {
    "lanes": ({"keep_right": 0.15}, None),
    "lanes+slide": ({"keep_right": 0.15}, {"momentum_parked_turn": False}),
    "lanes+park": ({"keep_right": 0.15, "park_aside": 0.12}, None),
    "lanes+park+slide": ({"keep_right": 0.15, "park_aside": 0.12}, {"momentum_parked_turn": False}),
    "lanes+layers": ({"keep_right": 0.15, "altitude_layers": True}, None),
    "layers": ({"altitude_layers": True}, None),
}


def junction_case(world_seed: int = 0, depth: int = 2):
    """24 agents at a T-junction of an 8 x 8-cell perfect maze: the first cell with three open sides
    whose three arms each continue for ``depth`` cells of 4 slots; 8 agents start on the slots of
    each arm, 4 of them with goals on the next arm's slots and 4 on the one after (every turning
    flow through the junction at once, goals filling the cells the others pass through)."""
    env = maicbf_env.parallel_env(n_agents=24, world="maze", world_seed=world_seed)
    sw = env.unwrapped.swarm
    world = sw.build_world(world_seed)
    slots, _ = world.slots(sw.config.agent_radius)
    cell = world.cell_of(slots)
    G = world.n_cells_side ** 2
    dist = np.array([[world._tree_distance(np.array([a]), np.array([b]))[0] for b in range(G)] for a in range(G)])
    env.close()
    for j in range(G):
        nb = np.flatnonzero(dist[j] == 1)
        if len(nb) != 3:
            continue
        arms = []
        for c in nb:
            chain = [c]
            while len(chain) < depth:
                nxt = [d for d in np.flatnonzero(dist[chain[-1]] == 1) if dist[j, d] == len(chain) + 1]
                if not nxt:
                    break
                chain.append(nxt[0])
            if len(chain) == depth and all((cell == k).sum() == 4 for k in chain):
                arms.append(np.concatenate([slots[cell == k] for k in chain]))
        if len(arms) == 3:
            xy_s = np.concatenate(arms)
            xy_g = np.concatenate([np.concatenate([arms[(k + 1) % 3][:4], arms[(k + 2) % 3][4:]]) for k in range(3)])
            z = np.full((len(xy_s), 1), 1.0)
            return np.concatenate([xy_s, z], 1), np.concatenate([xy_g, z], 1)
    raise AssertionError("no junction found")


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--world-seeds", nargs="+", type=int, default=[0, 1, 2])
    p.add_argument("--rules", nargs="+", choices=list(RULES), default=list(RULES))
    p.add_argument("--steps", type=int, default=4000)
    a = p.parse_args(argv)
    for name in a.rules:
        pk, fk = RULES[name]
        for ws in a.world_seeds:
            starts, goals = junction_case(ws)
            r = run_cell("maze", len(starts), True, seed=0, steps=a.steps, policy_kwargs=pk, filter_kwargs=fk,
                         progress=False, env_overrides={"world_seed": ws}, options={"starts": starts, "goals": goals})
            print(f"{name:18s} world_seed={ws} reached {round(r['reach_rate'] * len(starts))}/{len(starts)} "
                  f"deadlocks {r['deadlocks']} all at {r['all_reached_at']} collided {r['n_collided']} "
                  f"violations {r['input_violations']} min dist {r['min_agent_distance']:.3f} ({r['wall_s']:.0f} s)",
                  flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
