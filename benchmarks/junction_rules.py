"""The dense T-junction case (``maicbf_env.scenarios.junction_case``, also in ``tests/test_liveness.py``) under each set of
junction rules: one episode per (rules, world seed), momentum on, 4,000 steps (docs/deadlocks.md).

    python benchmarks/junction_rules.py [--world-seeds 0 1 2] [--rules lanes layers ...]
"""

from __future__ import annotations

import argparse

from maicbf_env.scenarios import junction_case, liveness_episode

# name: (nominal options, filter options)
RULES = {
    "lanes": ({"keep_right": 0.15}, None),
    "lanes+slide": ({"keep_right": 0.15}, {"momentum_parked_turn": False}),
    "lanes+park": ({"keep_right": 0.15, "park_aside": 0.12}, None),
    "lanes+park+slide": ({"keep_right": 0.15, "park_aside": 0.12}, {"momentum_parked_turn": False}),
    "lanes+layers": ({"keep_right": 0.15, "altitude_layers": True}, None),
    "layers": ({"altitude_layers": True}, None),
}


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
            r = liveness_episode(
                "maze",
                len(starts),
                True,
                seed=0,
                steps=a.steps,
                policy_kwargs=pk,
                filter_kwargs=fk,
                progress=False,
                env_overrides={"world_seed": ws},
                options={"starts": starts, "goals": goals},
            )
            print(
                f"{name:18s} world_seed={ws} reached {round(r['reach_rate'] * len(starts))}/{len(starts)} "
                f"deadlocks {r['deadlocks']} all at {r['all_reached_at']} collided {r['n_collided']} "
                f"violations {r['input_violations']} min dist {r['min_agent_distance']:.3f} ({r['wall_s']:.0f} s)",
                flush=True,
            )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
