"""What the filter does to the agents of a stalled cluster: rebuild the episode's world, put the
swarm in a snapshot's state and run one filter step on the nominal proposals.

    python scripts/diagnostics/stall_diagnose.py snapshot.npz [--policy-kw keep_right=0.25]
"""

from __future__ import annotations

import argparse
import json

import numpy as np

from maicbf_env.scenarios import parse_kv, scenario_env_kwargs


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("snapshot")
    p.add_argument("--policy-kw", nargs="*", default=[])
    a = p.parse_args(argv)
    z = np.load(a.snapshot)
    row = json.loads(str(z["row"]))
    from maicbf_env.policies import make
    from maicbf_env.runner import make_env
    from maicbf_env.wrappers.safety.plan import TRUST_SCALES

    env, _ = make_env(
        scenario_env_kwargs(row["scenario"], row["n_agents"], row["max_steps"]), {"deadlock_momentum": row["momentum"]}
    )
    env.reset(seed=row["seed"])
    sw = env.unwrapped.swarm
    assert np.allclose(sw.world.walls, z["walls"]), "not the snapshot's world"
    sw.state[:] = z["state"]
    obs, _ = sw.observe()
    pol = make("nominal", env, **parse_kv(a.policy_kw))
    u_nom = pol.act(obs)
    filt = env.safety_filter
    x = sw.state
    lo, hi = sw.model.envelope_input_box(x)
    u_b = sw.model.backup(x)
    L, U = lo - np.clip(u_b, lo, hi), hi - np.clip(u_b, lo, hi)
    con = filt.constraints(x, L, U)
    u, rep = filt.filter(x, u_nom, goals=sw.goals)
    dead = z["deadlocked"].astype(bool)
    reached = np.linalg.norm(x[:, :3] - sw.goals, axis=1) <= sw.config.reach_tolerance
    queued = ~dead & ~reached & (np.linalg.norm(x[:, 3:5], axis=1) < 0.05)
    out = {}
    for name, sel in (("deadlocked", dead), ("slow, not deadlocked, away from goal", queued)):
        if not sel.any():
            continue
        scale = con.scale[sel]
        nominal_norm = np.linalg.norm(u_nom[sel, :2], axis=1)
        out[name] = {
            "agents": int(sel.sum()),
            "backup (both-brake rule / uncertified pair)": int(rep["backup"][sel].sum()),
            "trust scale histogram": {f"{s:g}": int((scale == s).sum()) for s in TRUST_SCALES},
            "filter modified": int(rep["modified"][sel].sum()),
            "median rows per agent": float(np.median(rep["n_constraints"][sel])),
            "median ||u_nom_xy||": float(np.median(nominal_norm)),
            "median correction": float(np.median(rep["correction"][sel])),
            "median applied ||u_xy||": float(np.median(np.linalg.norm(u[sel, :2], axis=1))),
            "median nearest-agent distance (m)": float(np.median(sw.neighbors(1)[0][sel, 0])),
        }
    print(json.dumps(out, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
