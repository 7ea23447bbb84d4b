"""Scenarios and episode helpers that the tests and the benchmarks share: the antipodal swap, the
dense T-junction of the perfect maze, the liveness episode (the authors' deadlock count beside ours,
an early stop once every agent arrived) and the filtered episode of the screening tables.

Every episode runs through ``maicbf_env.runner.rollout``; nothing here imports torch.
"""

from __future__ import annotations

import json
import time

import numpy as np

from .env import parallel_env
from .runner import make_env, rollout

__all__ = [
    "AUTHORS_U_EPS",
    "AUTHORS_WINDOW",
    "AllReached",
    "LivenessProbe",
    "antipodal_kwargs",
    "scenario_env_kwargs",
    "liveness_episode",
    "junction_case",
    "filter_episode",
    "screen_line",
    "parse_kv",
]

AUTHORS_U_EPS = 0.01  # ||u_xy|| threshold of the authors' code
AUTHORS_WINDOW = 6  # consecutive steps


class AllReached(Exception):
    """Raised by ``LivenessProbe`` (early stop) once every agent is at its goal."""


def antipodal_kwargs(n: int) -> dict:
    """The swap on a circle whose circumference gives each agent 0.5 m (at least a 10 m square)."""
    side = max(10.0, 2 * (n * 0.5 / (2 * np.pi)) + 2.0)
    return dict(n_agents=n, world="empty", scenario="antipodal", area_size=side)


def scenario_env_kwargs(kind: str, n: int, steps: int | None) -> dict:
    """``parallel_env`` options of a liveness scenario: ``antipodal`` or a world name."""
    kw = antipodal_kwargs(n) if kind == "antipodal" else dict(n_agents=n, world=kind)
    if steps is not None:
        kw["max_steps"] = steps
    return kw


class LivenessProbe:
    """on_step hook: the authors' deadlock count (applied ||u_xy|| < 0.01 for 6 steps away from the
    goal) and the early stop once every agent is at its goal."""

    def __init__(self, env, early_stop: bool):
        self.env, self.early_stop = env, early_stop
        n = env.unwrapped.swarm.n
        self.low_u = np.zeros(n, dtype=np.int64)
        self.ever = np.zeros(n, dtype=bool)
        self.now = np.zeros(n, dtype=bool)
        self.first_all_reached = None

    def __call__(self, t, res):
        u = self.env.safety_filter.agent_state()["u_prev"]  # the command the filter applied
        reached = np.asarray(res.info["reached"], dtype=bool)
        low = np.linalg.norm(u[:, :2], axis=1) < AUTHORS_U_EPS
        self.low_u = np.where(low, self.low_u + 1, 0)
        self.now = ~reached & (self.low_u >= AUTHORS_WINDOW)
        self.ever |= self.now
        if reached.all():
            self.first_all_reached = t + 1
            if self.early_stop:
                raise AllReached


def liveness_episode(
    kind: str,
    n: int,
    momentum: bool,
    seed: int,
    steps: int | None = None,
    early_stop: bool = True,
    policy: str = "nominal",
    policy_kwargs: dict | None = None,
    filter_kwargs: dict | None = None,
    progress: bool = True,
    keep_state: bool = False,
    env_overrides: dict | None = None,
    options: dict | None = None,
    snapshot: str | None = None,
    snapshot_every: int = 1000,
) -> dict:
    """One episode of the liveness table (``benchmarks/bench_deadlock.py``); returns its row (and the final swarm state if ``keep_state``).
    ``env_overrides``: more ``parallel_env`` options; ``options``: reset options (starts, goals...);
    ``snapshot``: an .npz path for snapshots every ``snapshot_every`` steps in ``scripts/diagnostics/
    stall_timeline.py``'s format (``plot_timeline.py`` there draws them)."""
    safety = {"deadlock_momentum": momentum, **(filter_kwargs or {})}
    env, _ = make_env({**scenario_env_kwargs(kind, n, steps), **(env_overrides or {})}, safety)
    probe = LivenessProbe(env, early_stop)
    snaps = {k: [] for k in ("t", "pos", "vel", "wp", "reached", "dead", "dead_authors")}
    on_step = probe
    if snapshot:
        sw0 = env.unwrapped.swarm

        def on_step(t, res):
            if (t + 1) % snapshot_every == 0:
                wp, _ = sw0.world.next_waypoint(np.ascontiguousarray(sw0.positions[:, :2]), sw0.goals[:, :2])
                for k, v in (
                    ("t", t + 1),
                    ("pos", sw0.positions[:, :2].astype(np.float32)),
                    ("vel", sw0.state[:, 3:5].astype(np.float32)),
                    ("wp", wp.astype(np.float32)),
                    ("reached", np.asarray(res.info["reached"], bool)),
                    ("dead", np.asarray(sw0.metrics.deadlocked, bool).copy()),
                    ("dead_authors", probe.now.copy()),
                ):
                    snaps[k].append(v)
            probe(t, res)

    t0 = time.perf_counter()
    try:
        try:
            res = rollout(
                env,
                policy,
                seed=seed,
                progress=progress,
                on_step=on_step,
                policy_kwargs=policy_kwargs,
                options=options,
                label=f"{kind} N={n} momentum={'on' if momentum else 'off'} seed={seed}",
            )
            m, n_steps = res.metrics, res.steps
        except AllReached:
            m = env.episode_metrics()
            n_steps = m["steps"]
        wall = time.perf_counter() - t0
        sw = env.unwrapped.swarm
        row = {
            "scenario": kind,
            "n_agents": n,
            "momentum": momentum,
            "seed": seed,
            "policy": policy,
            "policy_kwargs": policy_kwargs or {},
            "filter_kwargs": filter_kwargs or {},
            "max_steps": sw.config.max_steps,
            "steps": n_steps,
            "all_reached_at": probe.first_all_reached,
            "reach_rate": m["reach_rate"],
            "deadlocks": m["deadlocks"],
            "ever_deadlocked": m["ever_deadlocked"],
            "deadlocks_authors": int(probe.now.sum()),
            "ever_deadlocked_authors": int(probe.ever.sum()),
            "n_collided": m["n_collided"],
            "collision_avoidance_pct": m["collision_avoidance_pct"],
            "input_violations": m["input_violations"],
            "min_agent_distance": m["min_agent_distance"],
            "min_wall_distance": m["min_wall_distance"],
            "mpc_icbf_triggers": env.filter_counters["mpc_icbf_triggers"],
            "backup_agent_steps": env.filter_counters["backup"],
            "momentum_agent_steps": env.filter_counters["momentum"],
            "wall_s": wall,
            # numba kernels or the numpy code: the same answers to rounding, but a 1024-agent episode
            # amplifies rounding into different outcomes (docs/deadlocks.md)
            "kernels": "numba" if env.safety_filter.use_kernels else "numpy",
        }
        if snapshot:
            np.savez_compressed(
                snapshot,
                **{k: np.array(v) for k, v in snaps.items()},
                goals=sw.goals[:, :2].copy(),
                walls=sw.world.walls.copy(),
                size=sw.world.size,
                row=json.dumps(dict(reach=row["reach_rate"], deadlocks=row["deadlocks"], steps=n_steps)),
            )
        if keep_state:
            wp, _ = sw.world.next_waypoint(np.ascontiguousarray(sw.positions[:, :2]), sw.goals[:, :2])
            row["_state"] = dict(
                state=sw.state.copy(),
                goals=sw.goals.copy(),
                walls=sw.world.walls.copy(),
                waypoints=wp,
                size=sw.world.size,
                deadlocked=np.asarray(sw.metrics.deadlocked),
                deadlocked_authors=probe.now.copy(),
            )
        return row
    finally:
        env.close()


def junction_case(world_seed: int = 0, depth: int = 2):
    """24 agents at a T-junction of an 8 x 8-cell perfect maze: the first cell with three open sides
    whose three arms each continue for ``depth`` cells of 4 slots; 8 agents start on the slots of
    each arm, 4 of them with goals on the next arm's slots and 4 on the one after (every turning
    flow through the junction at once, goals filling the cells the others pass through)."""
    env = parallel_env(n_agents=24, world="maze", world_seed=world_seed)
    sw = env.unwrapped.swarm
    world = sw.build_world(world_seed)
    slots, _ = world.slots(sw.config.agent_radius)
    cell = world.cell_of(slots)
    G = world.n_cells_side**2
    dist = np.array([[world.tree_distance(np.array([a]), np.array([b]))[0] for b in range(G)] for a in range(G)])
    env.close()
    for j in range(G):
        nb = np.flatnonzero(dist[j] == 1)
        if len(nb) != 3:
            continue
        arms = []
        for c in nb:
            chain = [c]
            while len(chain) < depth:
                nxt = [d for d in np.flatnonzero(dist[chain[-1]] == 1) if dist[j, d] == len(chain) + 1]
                if not nxt:
                    break
                chain.append(nxt[0])
            if len(chain) == depth and all((cell == k).sum() == 4 for k in chain):
                arms.append(np.concatenate([slots[cell == k] for k in chain]))
        if len(arms) == 3:
            xy_s = np.concatenate(arms)
            xy_g = np.concatenate([np.concatenate([arms[(k + 1) % 3][:4], arms[(k + 2) % 3][4:]]) for k in range(3)])
            z = np.full((len(xy_s), 1), 1.0)
            return np.concatenate([xy_s, z], 1), np.concatenate([xy_g, z], 1)
    raise AssertionError("no junction found")


def filter_episode(n, world, policy, safety, seed, steps, policy_kwargs=None) -> dict:
    """One episode through ``rollout``: its row, plus the agent-steps the filter modified and the sum of
    its corrections (``None`` without a filter)."""
    acc = {"modified": 0, "correction": 0.0}

    def count(t, res):  # agent-steps the filter changed the proposal, and by how much in total
        if "filter_modified" in res.info:
            acc["modified"] += int(np.count_nonzero(res.info["filter_modified"]))
            acc["correction"] += float(np.sum(res.info["filter_correction"]))

    res = rollout(
        {"n_agents": n, "world": world, "max_steps": steps},
        policy,
        safety=safety,
        seed=seed,
        on_step=count,
        policy_kwargs=policy_kwargs,
    )
    row = res.row()
    row["filter_modified"] = acc["modified"] if safety else None
    row["filter_correction_sum"] = acc["correction"] if safety else None
    return row


def screen_line(world: str, n: int, label: str, seed: int, r: dict, seconds: float, width: int = 40) -> str:
    """One screening line (the format of the screening files under ``benchmarks/results/``)."""
    return (
        f"{world} n={n} {label:>{width}} s{seed}: trig {r['mpc_icbf_triggers']:6d} "
        f"mod {r['filter_modified']:6d} corr {r['filter_correction_sum']:8.1f} "
        f"reach {r['reach_rate']:.3f} dl {r['deadlocks']} ca {r['collision_avoidance_pct']:.2f} "
        f"iv {r['input_violations']} ({seconds:.0f}s)"
    )


def parse_kv(items: list[str]) -> dict:
    """``key=json-value`` command-line items as a dict (``geometric`` and ``paper`` stay strings)."""
    out = {}
    for it in items or []:
        k, _, v = it.partition("=")
        if not _:
            raise SystemExit(f"expected key=value, got {it!r}")
        out[k] = json.loads(v) if v not in ("geometric", "paper") else v
    return out
