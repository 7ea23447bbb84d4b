"""Diagnose a PIC training run from its OUT/last.pt + OUT/replay.npz (the critic is in last.pt):
the per-decision rewards, realised discounted returns against the critic's Q of the buffer's and the
actor's actions, and the actor's residual (saturation; its mean and spread over agents: an
agent-constant drift has a large mean and a small spread).

    python scripts/diagnostics/pic_diagnose.py outputs/runs3/diag_pic_maze_vres
"""

import sys

import numpy as np
import torch

import maicbf_env
from maicbf_env.baselines import pic_residual as pic
from maicbf_env.learning.checkpoint import load_checkpoint

torch.set_num_threads(1)
run = sys.argv[1]
ck = load_checkpoint(f"{run}/last.pt", method="pic-residual")
tc = dict(ck["config"]["train"])
tc["eval_seeds"] = tuple(tc["eval_seeds"])
cfg = pic.PICConfig(**tc)
env = maicbf_env.parallel_env(**cfg.env_kwargs())
sw = env.unwrapped.swarm
L = pic.PICLearner(cfg, sw.layout, sw.config, sw.n_input, sw.action_bounds()[1], model=sw.model)
L.load(ck["state"], run)
z = np.load(f"{run}/replay.npz")
size = int(z["size"])
b = {k: torch.from_numpy(z[k][:size]) for k in pic.Replay.KEYS}
r = b["rew"].numpy()
per_ep = cfg.max_steps // cfg.action_repeat
E = size // per_ep
R = r[: E * per_ep].reshape(E, per_ep, -1)
# discounted realised return to the end of each episode (no bootstrap: a lower bound on the horizon)
G = np.zeros_like(R)
acc = np.zeros_like(R[:, 0])
for t in range(per_ep - 1, -1, -1):
    acc = R[:, t] + cfg.gamma * acc
    G[:, t] = acc
with torch.no_grad():
    q = L.critic(L.nodes(L.actor, b["obs"], b["state"], b["act"])).squeeze(-1).numpy()
    a_pi = L.critic_action(L.actor(b["obs"]), b["nom"])
    q_pi = L.critic(L.nodes(L.actor, b["obs"], b["state"], a_pi)).squeeze(-1).numpy()
    res = L.actor(b["obs"]).numpy()
Q = q[: E * per_ep].reshape(E, per_ep, -1)
Qpi = q_pi[: E * per_ep].reshape(E, per_ep, -1)
print(
    f"decisions {size}, episodes {E}; reward/decision mean {r.mean():.2f} min {r.min():.1f} max {r.max():.2f}; "
    f"share < -1: {(r < -1).mean():.3f}"
)
for lo in range(0, E, max(1, E // 6)):
    sl = slice(lo, min(E, lo + max(1, E // 6)))
    t = slice(0, per_ep // 2)  # first half of each episode: the truncated return is close to the full one
    print(
        f"episodes {sl.start:3d}-{sl.stop - 1:3d}: realised G {G[sl, t].mean():7.2f}  Q(s,a_buffer) {Q[sl, t].mean():7.2f}  "
        f"Q(s,pi(s)) {Qpi[sl, t].mean():7.2f}  collided share {(R[sl] < -1).mean():.3f}"
    )
print(
    "actor residual on the last 1000 decisions: |res| mean",
    np.abs(res[-1000:]).mean((0, 1)).round(3),
    "saturated (>0.95) share",
    (np.abs(res[-1000:]) > 0.95).mean().round(3),
    "std over agents",
    res[-1000:].std(1).mean(0).round(3),
    "mean",
    res[-1000:].mean((0, 1)).round(3),
)
