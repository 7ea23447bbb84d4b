"""Run one liveness episode and keep its final state (for the stall analysis in docs/deadlocks.md).

python scripts/diagnostics/stall_snapshot.py maze 256 0 out.npz [--policy-kw key=value ...] [--momentum off]
"""

from __future__ import annotations

import argparse
import json

import numpy as np

from maicbf_env.scenarios import liveness_episode, parse_kv


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("world")
    p.add_argument("agents", type=int)
    p.add_argument("seed", type=int)
    p.add_argument("out")
    p.add_argument("--steps", type=int, default=None)
    p.add_argument("--momentum", choices=["on", "off"], default="on")
    p.add_argument("--policy-kw", nargs="*", default=[])
    p.add_argument("--filter-kw", nargs="*", default=[])
    a = p.parse_args(argv)
    row = liveness_episode(
        a.world,
        a.agents,
        a.momentum == "on",
        a.seed,
        steps=a.steps,
        policy_kwargs=parse_kv(a.policy_kw) or None,
        filter_kwargs=parse_kv(a.filter_kw) or None,
        keep_state=True,
    )
    st = row.pop("_state")
    np.savez_compressed(a.out, **{k: v for k, v in st.items() if v is not None}, row=json.dumps(row))
    print(json.dumps(row))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
