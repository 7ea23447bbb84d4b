"""Unfiltered rows (the controller alone, no wrapper): k(x) or ma-icbf checkpoints, as ``screen_ma_icbf.py``
runs them with the wrapper .

    python benchmarks/screen_unfiltered.py --world empty --n 256 --seeds 0 1 2 --paths nominal maicbf_env/checkpoints/ma-icbf_maze_m64.pt
"""

import argparse

from maicbf_env.learning.ma_icbf import load_policy
from maicbf_env.scenarios import filter_episode

p = argparse.ArgumentParser()
p.add_argument("--world", default="empty")
p.add_argument("--n", type=int, default=256)
p.add_argument("--steps", type=int, default=2000)
p.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
p.add_argument("--paths", nargs="+", required=True)
a = p.parse_args()
for c in a.paths:
    pol = "nominal" if c == "nominal" else load_policy(path=c)
    for s in a.seeds:
        r = filter_episode(a.n, a.world, pol, None, s, a.steps)
        print(
            f"{a.world} n={a.n} {c[-40:]:>40} s{s} unfiltered: ca {r['collision_avoidance_pct']:.2f} "
            f"reach {r['reach_rate']:.3f} dl {r['deadlocks']} iv {r['input_violations']}",
            flush=True,
        )
