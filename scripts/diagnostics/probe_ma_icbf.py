"""Where MA-ICBF's reach goes: controllers without the filter, and the size of the learned part.

    python scripts/diagnostics/probe_ma_icbf.py alone --seeds 7 8 --paths nominal runs/x/final.pt
    python scripts/diagnostics/probe_ma_icbf.py delta --paths runs/x/final.pt runs/y/final.pt
    python scripts/diagnostics/probe_ma_icbf.py work --world empty --steps 600 --seeds 0 --paths nominal runs/x/final.pt

``alone``: maze episodes (n agents, ``--steps``) through ``rollout`` with ``safety=None`` (agents pass
through each other: a reach ceiling, not a method).  ``delta``: on the states of one k(x) + filter
episode (n = 256, seed 7, every 10th of 400 steps), the mean |delta| / u_max of each checkpoint's
learned part, its 99th percentile, and the along-route velocity change it adds over k(x) after
1 s of constant input, in units of the speed envelope V (negative = it slows the agent).
``work``: what the filter does with each controller's proposals under ``ICBFSafetyWrapper`` (n
agents, ``--world``): agent-steps whose proposal lies outside the input limits, that the filter
modified, that triggered the MPC-ICBF (a certified row violated), modified without a trigger (the
envelope box or the trust region clipped it), and the mean over steps of the agents' mean
largest per-axis speed.  the archived MA-ICBF record (benchmarks/results/archive/) has the results.
"""

from __future__ import annotations

import argparse
import time

import numpy as np
import torch

from maicbf_env.learning.ma_icbf import load_policy
from maicbf_env.runner import rollout
from maicbf_env.scenarios import filter_episode


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("what", choices=["alone", "delta", "work"])
    p.add_argument("--world", choices=["maze", "empty"], default="maze", help="work only")
    p.add_argument("--paths", nargs="+", required=True, help="ma-icbf checkpoints, or 'nominal' (alone only)")
    p.add_argument("--n", type=int, default=256)
    p.add_argument("--steps", type=int, default=2000)
    p.add_argument("--seeds", type=int, nargs="+", default=[7, 8])
    a = p.parse_args(argv)
    torch.set_num_threads(1)
    if a.what == "alone":
        for c in a.paths:
            pol = "nominal" if c == "nominal" else load_policy(path=c)
            for s in a.seeds:
                t0 = time.perf_counter()
                r = filter_episode(a.n, "maze", pol, None, s, a.steps)
                print(
                    f"{c[-40:]:>40} alone s{s}: reach {r['reach_rate']:.3f} ca {r['collision_avoidance_pct']:.2f} "
                    f"collided {r['n_collided']} dl {r['deadlocks']} ({time.perf_counter() - t0:.0f}s)",
                    flush=True,
                )
        return 0
    if a.what == "work":
        return _work(a)
    if "nominal" in a.paths:
        p.error("delta: 'nominal' has no learned part")
    kept = []
    rollout(
        {"n_agents": 256, "world": "maze", "max_steps": 400},
        "nominal",
        safety="mpc-icbf",
        seed=7,
        on_step=lambda t, r: kept.append(r.obs.copy()) if t % 10 == 0 else None,
    )
    obs = torch.from_numpy(np.concatenate(kept))
    for c in a.paths:
        pol = load_policy(path=c)
        with torch.no_grad():
            delta = pol.controller(obs)
            d = (delta / torch.as_tensor(pol.u_limit, dtype=torch.float32)).abs()
            w = obs[:, pol.layout.waypoint]
            w = w / w.norm(dim=-1, keepdim=True).clamp(min=1e-6)
            dv = ((delta @ pol.progress_gain.T) / pol.progress_speed * w).sum(-1)
        print(
            f"{c}: mean |delta|/u_max {d.mean():.4f}, 99th pct {d.max(-1).values.quantile(0.99):.4f}, "
            f"along-route dv/V after 1 s: mean {dv.mean():+.4f}, 1st pct {dv.quantile(0.01):+.4f} ({len(obs)} states)"
        )
    return 0


def _work(a) -> int:
    import maicbf_env
    from maicbf_env.policies import make
    from maicbf_env.wrappers import ICBFSafetyWrapper

    for c in a.paths:
        for s in a.seeds:
            env = ICBFSafetyWrapper(maicbf_env.parallel_env(n_agents=a.n, world=a.world, max_steps=a.steps))
            base = env.unwrapped
            sw = base.swarm
            pol = make("nominal", env) if c == "nominal" else load_policy(path=c)
            o, _ = env.reset(seed=s)
            obs = np.stack([o[k] for k in base.possible_agents])
            ul = np.asarray(sw.model.u_limit)
            vel = list(sw.model.vel_idx)
            n = {"outside_limits": 0, "modified": 0, "triggered": 0, "modified_untriggered": 0}
            speed = []
            for _ in range(a.steps):
                u = pol.act(obs)
                res = env.step_array(u)
                mod, trig = res.info["filter_modified"], res.info["filter_triggered"]
                n["outside_limits"] += int((np.abs(u) > ul + 1e-9).any(axis=1).sum())
                n["modified"] += int(mod.sum())
                n["triggered"] += int(trig.sum())
                n["modified_untriggered"] += int((mod & ~trig).sum())
                speed.append(float(np.abs(sw.state[:, vel]).max(axis=1).mean()))
                obs = res.obs
                if res.truncated.any():
                    break
            print(
                f"{a.world} n={a.n} {c[-40:]:>40} s{s}: "
                + " ".join(f"{k} {v}" for k, v in n.items())
                + f" mean max-axis speed {np.mean(speed):.4f} m/s",
                flush=True,
            )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
