"""The soak's independent checker (its own discrete model, distances and limits, not the filter's
code) and its omniscient attackers."""

from __future__ import annotations

import math

import numpy as np
from pettingzoo.utils.wrappers import BaseParallelWrapper
from scipy.spatial import cKDTree


# --------------------------------------------------------------------------- the independent checker
def _zoh(A_c: np.ndarray, B_c: np.ndarray, dt: float) -> tuple[np.ndarray, np.ndarray]:
    n = A_c.shape[0]
    A = np.eye(n)
    B = B_c * dt
    term = np.eye(n)
    for k in range(1, n + 1):
        term = term @ A_c * (dt / k)  # (A_c dt)^k / k!
        A = A + term
        B = B + term @ B_c * (dt / (k + 1))
    if np.any(np.linalg.matrix_power(A_c, n)):
        raise ValueError("the checker's ZOH series is exact only for nilpotent A_c")
    return A, B


def _box_distance(p: np.ndarray, boxes: np.ndarray) -> np.ndarray:
    """(P, 2) points, (W, 4) boxes [xmin, ymin, xmax, ymax] -> (P, W) Euclidean distances."""
    dx = np.maximum(np.maximum(boxes[None, :, 0] - p[:, None, 0], p[:, None, 0] - boxes[None, :, 2]), 0.0)
    dy = np.maximum(np.maximum(boxes[None, :, 1] - p[:, None, 1], p[:, None, 1] - boxes[None, :, 3]), 0.0)
    return np.hypot(dx, dy)


class Checker:
    """Independent per-step check of the claim; counts violations instead of stopping."""

    NEAR = 0.6  # walls farther than this from every point of a step cannot matter (r = 0.1)

    def __init__(self, swarm, substeps: int = 3):
        m = swarm.model
        c = swarm.config
        self.sw = swarm
        self.r = float(c.agent_radius)
        self.dt = float(c.dt)
        self.A, self.B = _zoh(m.A_c, m.B_c, self.dt)
        self.sub = [_zoh(m.A_c, m.B_c, self.dt * j / substeps) for j in range(1, substeps)]
        self.Bpinv = np.linalg.pinv(self.B)
        self.u_limit = np.asarray(m.u_limit, dtype=float)
        self.pos_idx = np.asarray(m.pos_idx)
        self.box = np.asarray(c.action_scale * m.u_limit, dtype=float)
        self.H = c.arena_height if len(self.pos_idx) == 3 else None
        self.agent_steps = 0
        self.violations = 0
        self.unreported_backups = 0
        self.backups = 0
        self.min_pair = math.inf
        self.min_wall = math.inf
        self.min_alt_margin = math.inf
        self.max_input_ratio = 0.0
        self.first_violation = None

    def _walls(self):
        w = self.sw.world
        return np.asarray(w.walls, dtype=float).reshape(-1, 4)

    def _fail(self, what):
        self.violations += 1
        if self.first_violation is None:
            self.first_violation = what

    def _positions(self, pos: np.ndarray, walls: np.ndarray, where: str):
        r = self.r
        if len(pos) > 1:
            d = cKDTree(pos).query(pos, k=2)[0][:, 1]
            self.min_pair = min(self.min_pair, float(d.min()))
            bad = int((d < 2 * r - 1e-9).sum())
            if bad:
                for _ in range(bad):
                    self._fail(f"{where}: pair distance {float(d.min()):.6f} < 2r")
        if len(walls):
            # candidate (point, wall) pairs: points within NEAR of the wall's bounding circle
            xy = pos[:, :2]
            centre = (walls[:, :2] + walls[:, 2:]) / 2
            half = np.hypot(walls[:, 2] - walls[:, 0], walls[:, 3] - walls[:, 1]) / 2
            big = half > 1.0  # long walls (the boundary): every point against them
            small = np.flatnonzero(~big)
            lists = cKDTree(xy).query_ball_point(centre[small], half[small] + self.NEAR, return_sorted=False)
            lens = np.fromiter(map(len, lists), dtype=np.int64, count=len(lists))
            nb = int(big.sum())
            wi = np.concatenate([np.repeat(small, lens), np.repeat(np.flatnonzero(big), len(xy))])
            pi = np.concatenate(
                [
                    np.fromiter((i for lst in lists for i in lst), dtype=np.int64, count=int(lens.sum())),
                    np.tile(np.arange(len(xy)), nb),
                ]
            )
            if len(pi):
                b, p = walls[wi], xy[pi]
                dx = np.maximum(np.maximum(b[:, 0] - p[:, 0], p[:, 0] - b[:, 2]), 0.0)
                dy = np.maximum(np.maximum(b[:, 1] - p[:, 1], p[:, 1] - b[:, 3]), 0.0)
                dist = np.hypot(dx, dy)
                self.min_wall = min(self.min_wall, float(dist.min()))
                bad = np.unique(pi[dist < r - 1e-9])
                for _ in range(len(bad)):
                    self._fail(f"{where}: wall distance {float(dist.min()):.6f} < r")
        if self.H is not None:
            z = pos[:, 2]
            margin = float(min(z.min() - r, self.H - r - z.max()))
            self.min_alt_margin = min(self.min_alt_margin, margin)
            nbad = int(((z < r - 1e-9) | (z > self.H - r + 1e-9)).sum())
            for _ in range(nbad):
                self._fail(f"{where}: altitude outside [r, H - r] (margin {margin:.6f})")

    def check(self, x_prev: np.ndarray, proposal: np.ndarray, info: dict, where: str = ""):
        """x_prev: the state before the step; proposal: what the policy proposed (before the Box);
        info: the step's info arrays (with the filter's ``filter_*`` keys)."""
        sw = self.sw
        x = sw.state
        N = len(x)
        u = (x - x_prev @ self.A.T) @ self.Bpinv.T
        resid = float(np.abs(x_prev @ self.A.T + u @ self.B.T - x).max())
        if resid > 1e-9:
            self._fail(f"{where}: state does not follow the ZOH model (residual {resid:.2e})")
        ratio = float((np.abs(u) / self.u_limit).max())
        self.max_input_ratio = max(self.max_input_ratio, ratio)
        over = int((np.abs(u) > self.u_limit * (1 + 1e-9) + 1e-12).any(axis=1).sum())
        for _ in range(over):
            self._fail(f"{where}: applied command beyond the limits (ratio {ratio:.6f})")
        for key in ("collision_agent", "collision_wall", "input_violation", "filter_assumption_violated"):
            if key in info:
                n = int(np.asarray(info[key]).sum())
                for _ in range(n):
                    self._fail(f"{where}: info[{key!r}] set")
        walls = self._walls()
        self._positions(x[:, self.pos_idx], walls, where)
        for A_s, B_s in self.sub:
            self._positions((x_prev @ A_s.T + u @ B_s.T)[:, self.pos_idx], walls, f"{where} (inside the step)")
        # every backup reported
        m = sw.model
        ub = x_prev @ -m.backup_gain.T
        lo, hi = m.envelope_input_box(x_prev)
        cands = (np.clip(ub, lo, hi), np.clip(ub, -self.u_limit, self.u_limit))
        scale = self.u_limit
        is_backup = np.zeros(N, dtype=bool)
        for c in cands:
            is_backup |= (np.abs(u - c) <= 1e-10 * scale).all(axis=1)
        prop = np.clip(np.asarray(proposal, dtype=float), -self.box, self.box)
        changed = (np.abs(prop - u) > 1e-7 * scale).any(axis=1)
        reported = np.asarray(info.get("filter_backup", np.zeros(N, dtype=bool)), dtype=bool)
        self.backups += int(reported.sum())
        self.unreported_backups += int((is_backup & changed & ~reported).sum())
        self.agent_steps += N


# --------------------------------------------------------------------------- attackers (omniscient)
class Attacker:
    """Proposals from the true state (no observation needed); ``kind`` picks the attack."""

    def __init__(self, env, kind: str, seed: int, scale: float = 3.0):
        self.env, self.kind, self.scale = env, kind, scale
        self.sw = env.unwrapped.swarm
        self.rng = np.random.default_rng(seed)
        self.t = 0
        self.signs = None
        self.assign = None

    def _bang(self, err):
        sw = self.sw
        u = sw.model.nominal(err * 100.0, sw.state)
        return np.sign(u) * sw.model.u_limit * self.scale

    def _ram(self):
        pos = self.sw.positions
        j = cKDTree(pos).query(pos, k=2)[1][:, 1]
        return self._bang(pos[j] - pos)

    def _wall(self):
        sw = self.sw
        pos = sw.positions
        walls = np.asarray(sw.world.walls, dtype=float).reshape(-1, 4)
        target = pos.copy()
        for s in range(0, len(pos), 1024):
            p = pos[s : s + 1024, :2]
            k = _box_distance(p, walls).argmin(axis=1)
            b = walls[k]
            target[s : s + 1024, 0] = np.clip(p[:, 0], b[:, 0], b[:, 2])
            target[s : s + 1024, 1] = np.clip(p[:, 1], b[:, 1], b[:, 3])
        return self._bang(target - pos)

    def _goal(self):
        sw = self.sw
        return self._bang(sw.goals - sw.positions)

    def _random(self, period=7):
        sw = self.sw
        if self.signs is None or self.t % period == 0:
            self.signs = self.rng.choice([-1.0, 1.0], (sw.n, sw.n_input))
        return self.signs * sw.model.u_limit * self.scale

    def __call__(self):
        sw, kind = self.sw, self.kind
        self.t += 1
        if kind == "ram":
            return self._ram()
        if kind == "wall":
            return self._wall()
        if kind == "goal":
            return self._goal()
        if kind == "random":
            return self._random()
        if kind == "oscillate":
            return self._random(period=60)
        if kind in ("huge", "max_float"):
            mag = 1e6 if kind == "huge" else 1.79e308
            return self.rng.choice([-1.0, 1.0], (sw.n, sw.n_input)) * mag
        if kind in ("up", "down"):
            u = self._goal()
            u[:, 2] = (1.0 if kind == "up" else -1.0) * sw.model.u_limit[2] * self.scale
            return u
        if kind == "mix":
            if self.assign is None:
                self.assign = self.rng.integers(0, 3, sw.n)
            u = np.where((self.assign == 0)[:, None], self._ram(), self._goal())
            return np.where((self.assign == 2)[:, None], self._random(), u)
        raise ValueError(f"unknown attack {kind!r}")


class DoubleActions(BaseParallelWrapper):
    """An inner action transform (x2: most proposals leave the Box) composed under the filter."""

    def step(self, actions):
        return self.env.step({a: 2.0 * np.asarray(v) for a, v in actions.items()})
