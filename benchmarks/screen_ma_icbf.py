"""Quick screening of MA-ICBF training variants: checkpoints vs the nominal k(x), both under the wrapper.

    python benchmarks/screen_ma_icbf.py --n 256 --steps 600 --seeds 0 --worlds maze empty \\
        --paths nominal runs/expH/final.pt

One line per (world, checkpoint, seed), through ``rollout`` (``maicbf_env.scenarios.filter_episode``):
MPC-ICBF triggers, agent-steps the filter modified, the sum of its corrections, reach rate,
deadlocks, collision avoidance %, input violations.  ``nominal`` stands for k(x), ``nominal+layers``
for k(x) with the altitude layers by heading (``altitude_layers=True, layer_until=2.0``: in the
empty world too).  Used to pick
a training scheme at small scale before the long runs (docs/learning.md, "Making the learned
controller beat k(x)") and to select among a run's evaluated checkpoints on held-out seeds.
"""

from __future__ import annotations

import argparse
import time

import torch

from maicbf_env.learning.ma_icbf import load_policy
from maicbf_env.scenarios import filter_episode, screen_line


LAYERS = {"altitude_layers": True, "layer_until": 2.0}


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--paths", nargs="+", required=True, help="ma-icbf checkpoints, 'nominal' or 'nominal+layers'")
    p.add_argument("--n", type=int, default=256)
    p.add_argument("--steps", type=int, default=600)
    p.add_argument("--seeds", type=int, nargs="+", default=[0])
    p.add_argument("--worlds", nargs="+", choices=["maze", "empty", "paper_maze"], default=["maze", "empty"])
    p.add_argument(
        "--momentum-memory",
        type=int,
        default=0,
        help="the filter's momentum_memory (0, the default: a modification counts on its own step only)",
    )
    a = p.parse_args(argv)
    safety = "mpc-icbf" if a.momentum_memory == 0 else {"mode": "mpc-icbf", "momentum_memory": a.momentum_memory}
    torch.set_num_threads(1)
    for world in a.worlds:
        for c in a.paths:
            kw = LAYERS if c == "nominal+layers" else None
            pol = "nominal" if c in ("nominal", "nominal+layers") else load_policy(path=c)
            for s in a.seeds:
                t0 = time.perf_counter()
                r = filter_episode(a.n, world, pol, safety, s, a.steps, policy_kwargs=kw)
                print(screen_line(world, a.n, c[-40:], s, r, time.perf_counter() - t0), flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
