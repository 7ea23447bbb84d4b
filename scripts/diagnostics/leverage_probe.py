"""How much progress can ONE agent buy through the filter by changing its own proposal?

    python scripts/diagnostics/leverage_probe.py --horizon 60 --calls 3 --out outputs/leverage_probe_h60.json

k(x) + ``ICBFSafetyWrapper`` in the perfect maze (n = 256, 2,000-step episodes).  Every ``horizon``
steps the swarm (env + filter) is snapshotted (``copy.deepcopy``) and run twice from the same state
(``ma_icbf_progress.collect_paired``): 15% of the agents, drawn at random, fly with an exploration
(lat, speed) in one branch and with the mirrored (-lat, 2 - speed) in the other; everyone else flies
k(x) in both.  For each probed agent: dP = its route progress in branch (+) minus branch (-),
dC = the same for the filter's corrections to its proposals.  Least squares of dP and dC on
[1, speed - 1, |lat|] tells how much of the difference the agent's own choice explains (R^2) and
what a cruise-speed change buys through the filter, against the 2 (speed - 1) x 0.18 m/s x horizon
it would buy in free flight (k(x) cruises at 0.18 m/s).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np
import torch

import maicbf_env
from maicbf_env.learning import ma_icbf_progress as mp
from maicbf_env.learning.ma_icbf import FilteredProgressConfig, MAICBFConfig, MAICBFPolicy
from maicbf_env.wrappers import FilterConfig, ICBFSafetyWrapper


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--horizon", type=int, default=60)
    p.add_argument("--calls", type=int, default=3, help="collect_paired calls of 1,000 main steps each")
    p.add_argument("--n", type=int, default=256)
    p.add_argument("--seed", type=int, default=5)
    p.add_argument("--out", default=None)
    a = p.parse_args(argv)
    torch.set_num_threads(1)
    cfg = MAICBFConfig(
        agents=a.n,
        world="maze",
        objective="filtered-progress",
        filtered_progress=FilteredProgressConfig(paired=True, horizon=a.horizon, probe_frac=0.15),
        episode_steps=2000,
    )
    env = ICBFSafetyWrapper(maicbf_env.parallel_env(n_agents=a.n, world="maze", max_steps=2000), config=FilterConfig())
    sw = env.unwrapped.swarm
    pol = MAICBFPolicy(sw.layout, sw.model, cfg, sw.config.agent_radius)
    with torch.no_grad():  # delta = 0: the controller is k(x)
        pol.controller.head[-1].weight.zero_()
        pol.controller.head[-1].bias.zero_()
    rec = []
    orig = mp._branch

    def branch(env_, policy, model, lay, obs, lat, speed, H, stride, probe):
        out = orig(env_, policy, model, lay, obs, lat, speed, H, stride, probe)
        rec.append((lat[probe].copy(), speed[probe].copy(), out[3], out[4]))
        return out

    mp._branch = branch
    rng = np.random.default_rng(a.seed)
    carry: dict = {}
    for _ in range(a.calls):
        mp.collect_paired(env, pol, rng, cfg, 1000, carry)
    mp._branch = orig
    # collect_paired runs the (-) branch first, then the (+) branch
    minus, plus = rec[0::2], rec[1::2]
    lat = np.concatenate([r[0] for r in plus])
    spd = np.concatenate([r[1] for r in plus])
    dP = np.concatenate([q[2] - m[2] for q, m in zip(plus, minus)])
    dC = np.concatenate([q[3] - m[3] for q, m in zip(plus, minus)])
    P = np.concatenate([q[2] for q in plus])
    X = np.stack([np.ones_like(lat), spd - 1, np.abs(lat)], 1)
    out = {
        "n": a.n,
        "horizon_steps": a.horizon,
        "pairs": int(len(dP)),
        "mean_branch_progress_m": float(P.mean()),
        "free_flight_progress_per_unit_speed_m": 2 * 0.18 * a.horizon * sw.model.dt,
    }
    for name, y in (("dprogress_m", dP), ("dcorrection", dC)):
        coef, *_ = np.linalg.lstsq(X, y, rcond=None)
        out[name] = {
            "mean_abs": float(np.abs(y).mean()),
            "coef_const": float(coef[0]),
            "coef_speed": float(coef[1]),
            "coef_abs_lat": float(coef[2]),
            "r2": float(1 - np.var(y - X @ coef) / np.var(y)),
        }
    print(json.dumps(out, indent=1))
    if a.out:
        Path(a.out).write_text(json.dumps(out, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
