"""Quick probe of a learned-certificate checkpoint in a dense scene (the encounters the barrier
must learn from): collision avoidance, input-violating agents, reach and controller time over
three seeds (101, 102, 103), with and without the method's test-time refinement, or k(x) alone.

    python scripts/diagnostics/cbf_dense_probe.py macbf maicbf_env/checkpoints/macbf_maze.pt maze          # 16 agents, 3 m, 400 steps
    python scripts/diagnostics/cbf_dense_probe.py gcbf maicbf_env/checkpoints/gcbf_maze.pt maze 16 4       # 16 agents, 4 m
    python scripts/diagnostics/cbf_dense_probe.py nominal - maze 16 3                                       # k(x) alone
    python scripts/diagnostics/cbf_dense_probe.py macbf PATH maze --diagnose   # only: residual size, per-term actor gradients

Every episode goes through ``rollout``; the numbers in the archived baselines record (benchmarks/results/archive/) come from it.
"""

from __future__ import annotations

import sys

import numpy as np
import torch

from maicbf_env.policies import load
from maicbf_env.runner import rollout

SEEDS = [101, 102, 103]


def run(pol, tag, n, world, area, steps):
    ca, iv, rr, t = [], [], [], []
    for s in SEEDS:
        r = rollout({"n_agents": n, "world": world, "area_size": area, "max_steps": steps}, pol, seed=s)
        m = r.metrics
        ca.append(m["collision_avoidance_pct"])
        iv.append(m["input_violations"])
        rr.append(m["reach_rate"])
        t.append(r.controller_ms_per_step)
    print(
        f"{tag:14s} CA {np.mean(ca):6.2f} (worst {min(ca):6.2f})  inviol {np.mean(iv):5.1f}  "
        f"reach {np.mean(rr):.3f}  ms {np.mean(t):.1f}",
        flush=True,
    )


def diagnose(path, world, n, area):
    """MA-CBF only: on 300 steps of its own controller, the residual |u - k(x)| / u_limit near
    others and far, the derivative condition per member class, and the actor's gradient norm from
    the derivative hinges vs the action hinge."""
    from maicbf_env.baselines import macbf as M
    from maicbf_env.env import parallel_env
    from maicbf_env.learning.cbf_common import gather_neighbour_actions, neighbour_indices, reference_action

    net, _ = M._load_net(path)
    env = parallel_env(n_agents=n, world=world, area_size=area, max_steps=400)
    sw = env.unwrapped.swarm
    obs, _ = sw.reset(seed=123)
    O, I, R = [], [], []
    for _ in range(300):
        idx = neighbour_indices(env.unwrapped)
        ur = reference_action(net.model, net.layout, obs).astype(np.float32)
        with torch.no_grad():
            o = torch.from_numpy(obs)
            u = net.action(o, net.members(o), torch.from_numpy(ur))
        O.append(obs)
        I.append(idx)
        R.append(ur)
        obs = sw.step(u.double().numpy()).obs
    O, I, R = (torch.from_numpy(np.stack(x)) for x in (O, I, R))
    with torch.no_grad():
        m = net.members(O)
        h = net.barrier(m)
        u = net.action(O, m, R)
        du = ((u - R) / net.u_limit).abs()
        danger, safe = net.labels(m)
        near = ~(~m.mask | safe).all(-1)
        deriv, _ = net.derivative(O, m, h, u, gather_neighbour_actions(u, I))
        medium = m.mask & ~danger & ~safe
    print(
        f"residual |u-k|/u_limit near {float(du[near].mean()):.4f} far {float(du[~near].mean()):.4f}; "
        f"derivative condition met: dangerous {float((deriv[danger] >= 0).float().mean()):.3f} medium "
        f"{float((deriv[medium] >= 0).float().mean()):.3f} safe {float((deriv[safe] >= 0).float().mean()):.3f}"
    )
    cfg = net.cfg
    norms = {}
    for name, keep in (("derivative hinges", (2, 3, 4)), ("action hinge", (5,))):
        net.cfg = M.MacbfConfig.from_dict(
            {**M.asdict(cfg), "weights": tuple(w if i in keep else 0.0 for i, w in enumerate(cfg.weights))}
        )
        net.zero_grad()
        loss, _ = M.macbf_loss(net, O, I, R)
        loss.backward()
        norms[name] = round(
            float(torch.sqrt(sum((p.grad**2).sum() for p in net.actor.parameters() if p.grad is not None))), 4
        )
    net.cfg = cfg
    print("actor gradient norm per term:", norms)


def main(argv: list[str]) -> int:
    torch.set_num_threads(1)
    flags = [a for a in argv if a.startswith("--")]
    args = [a for a in argv if not a.startswith("--")]
    if len(args) < 3:
        print(__doc__)
        return 2
    method, path, world = args[:3]
    n = int(args[3]) if len(args) > 3 else 16
    area = float(args[4]) if len(args) > 4 else 3.0
    steps = int(args[5]) if len(args) > 5 else 400
    if method == "nominal":
        run("nominal", "nominal", n, world, area, steps)
        return 0
    if "--diagnose" in flags:
        diagnose(path, world, n, area)
        return 0
    run(load(method, path=path, refine=False), f"{method} noref", n, world, area, steps)
    run(load(method, path=path), f"{method} refine", n, world, area, steps)
    return 0


if __name__ == "__main__":
    raise SystemExit(main(sys.argv[1:]))
