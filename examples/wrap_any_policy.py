"""The same policy with and without ICBFSafetyWrapper: collisions and input violations, and a GIF of each.

    python examples/wrap_any_policy.py                         # goal-greedy policy, 64 agents, empty world
    python examples/wrap_any_policy.py --policy random --world maze --n-agents 128

Any callable that maps the (N, obs_dim) batch of observations to (N, m) actions works in place of the
built-in policies, e.g. a trained SB3 policy: ``lambda obs: model.predict(obs, deterministic=True)[0]``.
"""

from __future__ import annotations

import argparse
from pathlib import Path

from maicbf_env.cli import run_episode


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--policy", choices=["greedy", "random", "nominal"], default="greedy")
    p.add_argument("--n-agents", type=int, default=64)
    p.add_argument("--world", choices=["empty", "maze", "paper_maze"], default="empty")
    p.add_argument("--steps", type=int, default=600)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", default="outputs/wrap_any_policy")
    args = p.parse_args()
    out = Path(args.out)
    rows = []
    for filtered in (False, True):
        tag = "filtered" if filtered else "unfiltered"
        m = run_episode(
            args.n_agents,
            args.world,
            args.steps,
            args.seed,
            filtered,
            out / f"{args.policy}_{args.world}_{tag}.gif",
            frame_every=10,
            policy=args.policy,
        )
        rows.append((tag, m))
    print(f"\n{args.policy} policy, N={args.n_agents}, {args.world}, {args.steps} steps")
    print("| run | agents in collision | input-constraint violations | min distance (m) | reach rate |")
    print("|---|---|---|---|---|")
    for tag, m in rows:
        print(
            f"| {tag} | {m['n_collided']} | {m['input_violations']} | {m['min_agent_distance']:.3f} | {m['reach_rate']:.3f} |"
        )
    print(f"GIFs in {out}/")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
