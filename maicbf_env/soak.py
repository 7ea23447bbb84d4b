"""Soak of the safety claim: adversarial agent-steps through ``ICBFSafetyWrapper``, checked independently.

    nice -n 10 python benchmarks/soak.py --budget-s 2700          # runs (or resumes) the soak
    python benchmarks/soak.py --summary                            # only rewrite the summary
    python -m maicbf_env.soak --journal J --out S                  # the same, anywhere

The checker and the attack families live in the package (``maicbf_env.soak``) so that the tests run
a slice of them; ``benchmarks/soak.py`` is the command that writes the committed results.

Every step of every episode is checked by ``Checker``, which shares no code with the filter:

* its own zero-order hold: ``A_d = sum (A_c dt)^k / k!``, ``B_d = sum A_c^k B_c dt^(k+1) / (k+1)!``
  (the models are nilpotent chains of integrators, so the sums are exact), built from the model's
  continuous matrices only;
* the applied command recovered from the state, ``u = B_d^+ (x_{t+1} - A_d x_t)``, with the residual
  of ``x_{t+1} = A_d x_t + B_d u`` checked, and ``|u| <= u_limit`` componentwise;
* distances at the step and at ``substeps - 1`` instants inside it (its own ZOH over a fraction of
  dt with the recovered command): pairs from a fresh cKDTree (>= 2r), walls from the world's boxes
  by its own point-box distance (>= r), altitude within ``[r, H - r]`` (quadrotor);
* the env's flags (collisions, input violations, ``filter_assumption_violated``) must stay False;
* every backup must be reported: an agent whose applied command is the backup law's input
  (``-F x`` clipped to its envelope box or to the limits) while its (Box-clipped) proposal differs,
  and whose ``filter_backup`` is False, is an *unreported backup*.

Attack families (``families()``): omniscient rams at the nearest agent, wall seekers, bang-bang
noise, resonance oscillators, huge finite proposals (1e6 and 1.79e308, clipped by the env's Box),
altitude seekers, mixed swarms, both dynamics, the three worlds, 4 to 10,000 agents, long episodes,
the ``nn+mpc`` mode, the ICBF input mode, the numpy kernels, inner ParallelEnv wrappers composed
under the filter (an action transform that doubles the proposal, the dict API, and a second
``ICBFSafetyWrapper`` that must be refused), and many scenes of a ``vector_env`` in one filter call
(each scene checked in its own coordinates, through auto-resets).

The soak runs in chunks (one episode each) round-robin over the families, appending each finished
chunk to a JSONL journal (``benchmarks/results/soak_journal.jsonl``); a rerun skips what the journal
holds, so it resumes after an interruption.  The summary (``benchmarks/results/soak.json``) holds
what the journal holds: ``agent_steps`` is the count of checked agent-steps, never the target.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import pathlib
import platform
import sys
import time
import warnings

import numpy as np
from pettingzoo.utils.wrappers import BaseParallelWrapper
from scipy.spatial import cKDTree

import maicbf_env
from maicbf_env.wrappers import FilterConfig, ICBFSafetyWrapper

RESULTS = pathlib.Path("benchmarks") / "results"  # relative to the working directory (the checkout)
TARGET = 100_000_000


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


# --------------------------------------------------------------------------- families
def _fam(
    name,
    n,
    steps,
    episodes,
    world="empty",
    dynamics="quadrotor",
    attack="ram",
    mode="mpc-icbf",
    area=None,
    compose=False,
    scenes=0,
    **filter_kwargs,
):
    return dict(
        name=name,
        n=n,
        steps=steps,
        episodes=episodes,
        world=world,
        dynamics=dynamics,
        attack=attack,
        mode=mode,
        area=area,
        compose=compose,
        filter=filter_kwargs,
        scenes=scenes,
    )


def families(scale: str = "full") -> list[dict]:
    """The attack families; ``scale="slice"``: a few seconds of them (the default tests)."""
    if scale == "slice":
        return [
            _fam("slice_ram_quad_empty", 16, 40, 1, area=3.0),
            _fam("slice_wall_di_maze", 16, 40, 1, world="maze", dynamics="double_integrator", attack="wall"),
            _fam("slice_huge_nnmpc_paper_maze", 16, 30, 1, world="paper_maze", attack="max_float", mode="nn+mpc"),
            _fam("slice_composed_dict_api", 8, 30, 1, area=2.5, attack="random", compose=True),
            _fam("slice_vector_chase_quad_maze", 8, 30, 1, world="maze", attack="chase", scenes=4),
        ]
    fams = []
    for dyn in ("quadrotor", "double_integrator"):
        d = "quad" if dyn == "quadrotor" else "di"
        for world in ("empty", "maze", "paper_maze"):
            for attack in ("ram", "wall", "random", "goal", "mix", "huge"):
                fams.append(_fam(f"{attack}_{d}_{world}_64", 64, 300, 40, world=world, dynamics=dyn, attack=attack))
            fams.append(
                _fam(
                    f"ram_{d}_{world}_4_dense",
                    4,
                    400,
                    40,
                    world=world,
                    dynamics=dyn,
                    area=1.2 if world != "paper_maze" else None,
                )
            )
            fams.append(_fam(f"mix_{d}_{world}_1024", 1024, 300, 12, world=world, dynamics=dyn, attack="mix"))
            fams.append(
                _fam(
                    f"max_float_nnmpc_{d}_{world}_32",
                    32,
                    200,
                    10,
                    world=world,
                    dynamics=dyn,
                    attack="max_float",
                    mode="nn+mpc",
                )
            )
            fams.append(_fam(f"ram_nnmpc_{d}_{world}_256", 256, 200, 6, world=world, dynamics=dyn, mode="nn+mpc"))
            fams.append(
                _fam(
                    f"oscillate_icbf_{d}_{world}_128",
                    128,
                    300,
                    8,
                    world=world,
                    dynamics=dyn,
                    attack="oscillate",
                    input_mode="icbf",
                )
            )
            fams.append(_fam(f"long_goal_{d}_{world}_64", 64, 3000, 3, world=world, dynamics=dyn, attack="goal"))
            fams.append(
                _fam(f"composed_{d}_{world}_32", 32, 200, 10, world=world, dynamics=dyn, attack="random", compose=True)
            )
            fams.append(
                _fam(
                    f"numpy_kernels_{d}_{world}_64",
                    64,
                    200,
                    6,
                    world=world,
                    dynamics=dyn,
                    attack="ram",
                    kernels="numpy",
                )
            )
            # the bulk of the agent-steps: 10,000 agents, long episodes
            fams.append(_fam(f"mix_{d}_{world}_10000", 10000, 400, 10, world=world, dynamics=dyn, attack="mix"))
        fams.append(
            _fam(f"up_{d}_empty_256", 256, 300, 6, attack="up")
            if dyn == "quadrotor"
            else _fam(f"ram_{d}_empty_256_dense", 256, 300, 6, area=11.0, dynamics=dyn)
        )
        fams.append(
            _fam(f"down_{d}_maze_256", 256, 300, 6, world="maze", attack="down")
            if dyn == "quadrotor"
            else _fam(f"wall_{d}_maze_256", 256, 300, 6, world="maze", attack="wall", dynamics=dyn)
        )
        # many scenes in one filter call (vector_env): 64 scenes of 16, random and chasing proposals,
        # through the auto-resets (new mazes mid-run); the claim checked in each scene's coordinates
        for world in ("empty", "maze"):
            fams.append(
                _fam(
                    f"vector_chase_{d}_{world}_64x16", 16, 400, 4, world=world, dynamics=dyn, attack="chase", scenes=64
                )
            )
    return fams


class _SceneView:
    """One scene of a VectorSwarm as the checker sees a swarm: its rows of the state, its world."""

    def __init__(self, vs, k: int):
        self.vs, self.rows = vs, slice(k * vs.n, (k + 1) * vs.n)
        self.k = k
        self.model, self.config = vs.model, vs.config

    @property
    def world(self):
        return self.vs.scenes[self.k].world

    @property
    def state(self):
        return self.vs.state[self.rows]


def run_vector_chunk(fam: dict, chunk: int) -> dict:
    """A chunk of a vector family: ``scenes`` scenes of ``n`` agents, one ICBFSafetyWrapper over the
    vector_env, every scene checked on its own by its own Checker."""
    seed = 1000 * chunk + sum(map(ord, fam["name"])) % 997
    E, n = fam["scenes"], fam["n"]
    kwargs = dict(n_agents=n, world=fam["world"], dynamics=fam["dynamics"], max_steps=fam["steps"] // 2)
    venv = maicbf_env.vector_env(E, **kwargs)  # auto-reset: two episodes per chunk, new worlds between
    env = ICBFSafetyWrapper(venv, config=FilterConfig(mode=fam["mode"], **fam["filter"]))
    refused = True
    try:
        ICBFSafetyWrapper(venv, mode="off")
        refused = False
    except ValueError:
        pass
    t0 = time.perf_counter()
    obs, _ = env.reset(seed=seed)
    vs = venv.swarm
    rng = np.random.default_rng(seed)
    lo, hi = vs.action_bounds()
    views = [_SceneView(vs, k) for k in range(E)]
    checkers = [Checker(v) for v in views]
    for c in checkers:
        c._positions(c.sw.state[:, c.pos_idx], c._walls(), "reset")
    lay = vs.layout
    for t in range(fam["steps"]):
        x_prev = vs.state.copy()
        if t % 2:
            u = rng.uniform(lo, hi, (E * n, len(lo)))
        else:  # full thrust at the nearest neighbour in the observation (or the nearest wall)
            flat = obs.reshape(E * n, -1)
            rel = lay.neighbour_block(flat)[:, 0, list(vs.model.pos_idx)][:, : len(lo)].astype(float)
            u = np.clip(100.0 * rel, lo, hi)
        obs, _, _, trunc, info = env.step(u.reshape(E, n, -1))
        ended = trunc.all(axis=1)
        for k, c in enumerate(checkers):
            if ended[k]:  # this scene was reset within the step: check its last step by its final infos
                fin = info["final_info"]
                c.agent_steps += n
                for key in ("collision_agent", "collision_wall", "input_violation", "filter_assumption_violated"):
                    if key in fin and np.asarray(fin[key][k]).any():
                        c._fail(f"{fam['name']} chunk={chunk} scene={k} step={t + 1}: final info[{key!r}] set")
                c._positions(c.sw.state[:, c.pos_idx], c._walls(), "after reset")
                continue
            sub = {key: np.asarray(v)[k] for key, v in info.items() if key.startswith(("collision", "input", "filter"))}
            c.check(x_prev[views[k].rows], u[views[k].rows], sub, f"{fam['name']} chunk={chunk} scene={k} step={t + 1}")
    agg = dict(
        agent_steps=sum(c.agent_steps for c in checkers),
        violations=sum(c.violations for c in checkers),
        unreported_backups=sum(c.unreported_backups for c in checkers),
        backups_reported=sum(c.backups for c in checkers),
    )
    if not refused:
        agg["violations"] += 1
    first = next((c.first_violation for c in checkers if c.first_violation), None)
    if not refused and first is None:
        first = f"{fam['name']}: a second ICBFSafetyWrapper on the vector_env was accepted"
    return dict(
        family=fam["name"],
        chunk=chunk,
        seed=seed,
        n=E * n,
        steps=fam["steps"],
        **agg,
        filter_backup_counter=int(env.filter_counters.get("backup", 0)),
        min_pair_distance=min(c.min_pair for c in checkers),
        min_wall_distance=min(c.min_wall for c in checkers),
        min_altitude_margin=min(c.min_alt_margin for c in checkers),
        max_input_ratio=max(c.max_input_ratio for c in checkers),
        first_violation=first,
        wall_s=time.perf_counter() - t0,
    )


# --------------------------------------------------------------------------- one chunk
def run_chunk(fam: dict, chunk: int) -> dict:
    if fam.get("scenes"):
        return run_vector_chunk(fam, chunk)
    seed = 1000 * chunk + sum(map(ord, fam["name"])) % 997
    kwargs = dict(n_agents=fam["n"], world=fam["world"], dynamics=fam["dynamics"], max_steps=fam["steps"])
    if fam["area"] is not None:
        kwargs["area_size"] = fam["area"]
    base = maicbf_env.parallel_env(**kwargs)
    inner = DoubleActions(base) if fam["compose"] else base
    env = ICBFSafetyWrapper(inner, config=FilterConfig(mode=fam["mode"], **fam["filter"]))
    refused = True
    if fam["compose"]:
        try:
            ICBFSafetyWrapper(base, mode="off")
            refused = False
        except ValueError:
            pass
    t0 = time.perf_counter()
    env.reset(seed=seed)
    sw = env.swarm
    chk = Checker(sw)
    chk._positions(sw.positions, chk._walls(), "reset")
    attack = Attacker(env, fam["attack"], seed)
    names = base.possible_agents
    for t in range(fam["steps"]):
        x_prev = sw.state.copy()
        u = attack()
        where = f"{fam['name']} chunk={chunk} seed={seed} step={t + 1}"
        if fam["compose"]:
            acts = {a: u[i].astype(np.float32) for i, a in enumerate(names)}
            _, _, term, trunc, infos = env.step(acts)
            info = {
                k: np.array([infos[a][k] for a in names])
                for k in (
                    "collision_agent",
                    "collision_wall",
                    "input_violation",
                    "filter_assumption_violated",
                    "filter_backup",
                )
            }
            prop = 2.0 * u.astype(np.float32).astype(float)  # what the inner transform hands on
            done = all(trunc.values()) or all(term.values())
        else:
            res = env.step_array(u)
            info, prop = res.info, u
            done = bool(res.truncated.all() or res.terminated.all())
        chk.check(x_prev, prop, info, where)
        if done:
            break
    if not refused:
        chk._fail(f"{fam['name']}: a second ICBFSafetyWrapper was accepted")
    ctr = env.filter_counters
    return dict(
        family=fam["name"],
        chunk=chunk,
        seed=seed,
        n=fam["n"],
        steps=chk.agent_steps // max(fam["n"], 1),
        agent_steps=chk.agent_steps,
        violations=chk.violations,
        unreported_backups=chk.unreported_backups,
        backups_reported=chk.backups,
        filter_backup_counter=int(ctr.get("backup", 0)),
        min_pair_distance=chk.min_pair,
        min_wall_distance=chk.min_wall,
        min_altitude_margin=chk.min_alt_margin,
        max_input_ratio=chk.max_input_ratio,
        first_violation=chk.first_violation,
        wall_s=time.perf_counter() - t0,
    )


# --------------------------------------------------------------------------- the loop and the journal
def _read_journal(path: pathlib.Path) -> list[dict]:
    if not path.exists():
        return []
    out = []
    for line in path.read_text().splitlines():
        line = line.strip()
        if line:
            try:
                out.append(json.loads(line))
            except json.JSONDecodeError:
                pass  # a torn last line (killed mid-write): that chunk is run again
    return out


def _num(v):
    return None if v is None or (isinstance(v, float) and not math.isfinite(v)) else v


def summarize(fams: list[dict], entries: list[dict]) -> dict:
    names = {f["name"] for f in fams}
    entries = [e for e in entries if e["family"] in names]
    per = {}
    for f in fams:
        es = [e for e in entries if e["family"] == f["name"]]
        per[f["name"]] = dict(
            n_agents=f["n"],
            world=f["world"],
            dynamics=f["dynamics"],
            attack=f["attack"],
            mode=f["mode"],
            episode_steps=f["steps"],
            chunks_planned=f["episodes"],
            chunks_done=len(es),
            composed=f["compose"],
            filter=f["filter"],
            scenes=f.get("scenes", 0),
            agent_steps=sum(e["agent_steps"] for e in es),
            violations=sum(e["violations"] for e in es),
            unreported_backups=sum(e["unreported_backups"] for e in es),
            backups_reported=sum(e["backups_reported"] for e in es),
            min_pair_distance=_num(min((e["min_pair_distance"] for e in es), default=None)),
            min_wall_distance=_num(min((e["min_wall_distance"] for e in es), default=None)),
        )

    def mn(key):
        vals = [e[key] for e in entries if e[key] is not None and math.isfinite(e[key])]
        return min(vals) if vals else None

    steps = sum(e["agent_steps"] for e in entries)
    return dict(
        benchmark="soak: adversarial agent-steps through ICBFSafetyWrapper, independent checker (benchmarks/soak.py)",
        agent_steps=steps,
        target_agent_steps=TARGET,
        target_reached=steps >= TARGET,
        violations=sum(e["violations"] for e in entries),
        unreported_backups=sum(e["unreported_backups"] for e in entries),
        errors=[f"{e['family']} #{e['chunk']}: {e['error']}" for e in entries if e.get("error")],
        backups_reported=sum(e["backups_reported"] for e in entries),
        min_pair_distance=mn("min_pair_distance"),
        required_pair_distance=0.2,
        min_wall_distance=mn("min_wall_distance"),
        required_wall_distance=0.1,
        min_altitude_margin=mn("min_altitude_margin"),
        max_input_ratio=max((e["max_input_ratio"] for e in entries), default=None),
        first_violation=next((e["first_violation"] for e in entries if e["first_violation"]), None),
        chunks=len(entries),
        wall_s=sum(e["wall_s"] for e in entries),
        families_run=sum(1 for v in per.values() if v["chunks_done"]),
        families_planned=len(fams),
        checker="own ZOH (nilpotent series), command recovered from the state, distances at the step and at "
        "1/3, 2/3 of it, own point-box wall distance, backups matched against -F x clipped",
        machine=dict(python=platform.python_version(), numpy=np.__version__, cpus=os.cpu_count()),
        families=per,
    )


def run(
    fams: list[dict],
    journal: pathlib.Path,
    budget_s: float | None = None,
    out: pathlib.Path | None = None,
    verbose: bool = False,
) -> dict:
    journal = pathlib.Path(journal)
    journal.parent.mkdir(parents=True, exist_ok=True)
    done = {(e["family"], e["chunk"]) for e in _read_journal(journal)}
    t_start = time.perf_counter()
    rounds = max(f["episodes"] for f in fams)
    stop = False
    for k in range(rounds):  # round-robin: every family gets its chunk k before any gets k + 1
        for f in fams:
            if k >= f["episodes"] or (f["name"], k) in done:
                continue
            if budget_s is not None and time.perf_counter() - t_start > budget_s:
                stop = True
                break
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                try:
                    e = run_chunk(f, k)
                except Exception as err:  # recorded, never hidden: the summary counts them as errors
                    e = dict(
                        family=f["name"],
                        chunk=k,
                        seed=None,
                        n=f["n"],
                        steps=0,
                        agent_steps=0,
                        violations=0,
                        unreported_backups=0,
                        backups_reported=0,
                        filter_backup_counter=0,
                        min_pair_distance=None,
                        min_wall_distance=None,
                        min_altitude_margin=None,
                        max_input_ratio=0.0,
                        first_violation=None,
                        wall_s=0.0,
                        error=f"{type(err).__name__}: {err}",
                    )
            with open(journal, "a") as fh:
                fh.write(json.dumps(e) + "\n")
                fh.flush()
                os.fsync(fh.fileno())
            done.add((f["name"], k))
            if verbose and e.get("error"):
                print(f"{e['family']} #{k}: ERROR {e['error']}", flush=True)
            elif verbose:
                print(
                    f"{e['family']} #{k}: {e['agent_steps']} agent-steps, {e['violations']} violations, "
                    f"{e['unreported_backups']} unreported, min pair {e['min_pair_distance']:.4f}, "
                    f"{e['wall_s']:.1f} s",
                    flush=True,
                )
            if out is not None:  # the summary follows the journal chunk by chunk
                _write(out, summarize(fams, _read_journal(journal)))
        if stop:
            break
    summary = summarize(fams, _read_journal(journal))
    if out is not None:
        _write(out, summary)
    return summary


def _write(path, summary):
    tmp = pathlib.Path(str(path) + ".tmp")
    tmp.write_text(json.dumps(summary, indent=2) + "\n")
    os.replace(tmp, path)


def main(argv=None, results: pathlib.Path = RESULTS):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--budget-s", type=float, default=None, help="stop starting chunks after this many seconds")
    ap.add_argument("--journal", default=str(results / "soak_journal.jsonl"))
    ap.add_argument("--out", default=str(results / "soak.json"))
    ap.add_argument("--scale", choices=("full", "slice"), default="full")
    ap.add_argument("--summary", action="store_true", help="only rewrite the summary from the journal")
    a = ap.parse_args(argv)
    fams = families(a.scale)
    if a.summary:
        s = summarize(fams, _read_journal(pathlib.Path(a.journal)))
        _write(a.out, s)
    else:
        s = run(fams, a.journal, a.budget_s, pathlib.Path(a.out), verbose=True)
    print(json.dumps({k: v for k, v in s.items() if k != "families"}, indent=2))
    return 0 if s["violations"] == 0 and s["unreported_backups"] == 0 and not s["errors"] else 1


if __name__ == "__main__":
    sys.exit(main())
