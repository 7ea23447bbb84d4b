"""One cell of the sweep: one episode through ``maicbf_env.runner.rollout``, returned as a record
(never raises for the method's own failures)."""

from __future__ import annotations

import hashlib
import json
import sys
import time
import traceback
from pathlib import Path
from typing import Any

import numpy as np

from .grid import CHECKPOINT_WORLD, Cell


# --------------------------------------------------------------------------- one cell
ID_COLS = ["method", "world", "n_agents", "seed", "filter", "safety", "episode_steps", "status", "error"]
METRIC_COLS = [
    "collision_avoidance_pct",
    "deadlocks",
    "input_violations",
    "reach_rate",
    "success_rate",
    "mpc_icbf_triggers",
    "controller_ms_per_step",
    "controller_ms_per_agent",
    "policy_ms_per_step",
    "filter_ms_per_step",
    "step_ms_p95",
    "step_ms_max",
    "n_collided",
    "n_collided_agent",
    "n_collided_wall",
    "ever_deadlocked",
    "n_reached",
    "min_agent_distance",
    "min_wall_distance",
    "steps",
]
# columns that are wall-clock measurements: everything else is deterministic per cell
TIMING_COLS = {
    "controller_ms_per_step",
    "controller_ms_per_agent",
    "controller_us_per_agent",
    "controller_ms_per_agent_step",
    "policy_ms_per_step",
    "filter_ms_per_step",
    "step_ms_p95",
    "step_ms_max",
    "wall_s",
    "cell_wall_s",
}


class _TimedPolicy:
    """Forwards to a BatchPolicy and keeps the wall time of every ``act`` call (seconds)."""

    def __init__(self, policy):
        self.policy = policy
        self.name = policy.name
        self.times: list[float] = []

    def reset(self, n_agents, seed=None):
        self.times.clear()
        self.policy.reset(n_agents, seed)

    def act(self, obs):
        t0 = time.perf_counter()
        out = self.policy.act(obs)
        self.times.append(time.perf_counter() - t0)
        return out


CHECKPOINTS = Path(__file__).resolve().parent.parent / "checkpoints"


def checkpoint_sha256(cell: Cell) -> str:
    """A fingerprint (16 hex digits of SHA-256) of the checkpoint files a learned cell can load: the
    file of a ``path=`` option, else the shipped ``<policy>_<world>*.pt`` of the world it loads
    (``ma-icbf_maze*.pt`` covers every m), "" where there is none.  The sweep reruns a journal's
    cell whose fingerprint is no longer the current one (a checkpoint was retrained or added)."""
    if not cell.learned:
        return ""
    kwargs = dict(cell.policy_kwargs)
    world = kwargs.get("world", CHECKPOINT_WORLD.get(cell.world, cell.world))
    files = [Path(kwargs["path"])] if "path" in kwargs else sorted(CHECKPOINTS.glob(f"{cell.policy}_{world}*.pt"))
    h = hashlib.sha256()
    for f in files:
        if f.is_file():
            h.update(f.name.encode() + b"\0" + f.read_bytes())
    return h.hexdigest()[:16] if files else ""


def _make_policy(cell: Cell, env, kwargs: dict):
    """The cell's policy, and the world its checkpoint was trained in.  A learned method with no
    checkpoint for this world (MAPPO and InforMARL as published ship the empty world's only) runs
    its empty-world checkpoint, and the row says so (``checkpoint_world``)."""
    from ..policies import make

    try:
        return make(cell.policy, env, **kwargs), kwargs.get("world", "")
    except FileNotFoundError:
        if not cell.learned or kwargs.get("world") in (None, "empty"):
            raise
        return make(cell.policy, env, **{**kwargs, "world": "empty"}), "empty"


def _env_kwargs(cell: Cell) -> dict:
    kw = dict(n_agents=cell.n_agents, world=cell.world)
    if cell.steps is not None:
        kw["max_steps"] = int(cell.steps)
    return kw


def _single_thread() -> None:
    """One thread per worker: cells run side by side, and results do not depend on thread counts."""
    torch = sys.modules.get("torch")
    if torch is not None and torch.get_num_threads() != 1:
        torch.set_num_threads(1)


def run_cell(cell: Cell | dict, frame_every: int = 0) -> dict:
    """Run one cell; never raises for the method's failures: returns a record
    ``{"key", "cell", "row", "step_ms"}`` (``row["status"]`` is "ok" or "error" with ``row["error"]``).
    ``frame_every`` > 0 also returns ``"frames"`` (for a GIF)."""
    from ..runner import make_env, rollout

    if isinstance(cell, dict):
        cell = Cell.from_dict(cell)
    t_start = time.perf_counter()
    safety = cell.filter_mode if cell.filter == "on" else "off"
    row: dict[str, Any] = dict(
        method=cell.method,
        world=cell.world,
        n_agents=cell.n_agents,
        seed=cell.seed,
        filter=cell.filter,
        safety=safety,
        episode_steps=cell.steps if cell.steps is not None else "default",
        status="ok",
        error="",
    )
    kwargs = dict(cell.policy_kwargs)
    if cell.learned:
        kwargs.setdefault("world", CHECKPOINT_WORLD.get(cell.world, cell.world))
    if kwargs:
        row["policy_kwargs"] = json.dumps(kwargs, sort_keys=True)
    record: dict[str, Any] = {"key": cell.key, "cell": cell.as_dict(), "row": row, "step_ms": None}
    env = None
    try:
        _single_thread()
        env, _ = make_env(_env_kwargs(cell), None if safety == "off" else safety, render=frame_every > 0)
        pol, ckpt_world = _make_policy(cell, env, kwargs)
        policy = _TimedPolicy(pol)
        if cell.learned:
            row["checkpoint_world"] = ckpt_world
            row["checkpoint_sha256"] = checkpoint_sha256(cell)
        _single_thread()  # a learned method may have just imported torch
        filter_s: list[float] = []
        on_step = (lambda t, res: filter_s.append(env.last_filter_time)) if safety != "off" else None
        res = rollout(
            env, policy, seed=cell.seed, on_step=on_step, frame_every=frame_every, until_arrived=cell.until_arrived
        )
        step_ms = 1e3 * np.asarray(policy.times[: res.steps], dtype=float)
        if filter_s:
            step_ms = step_ms + 1e3 * np.asarray(filter_s[: res.steps], dtype=float)
        out = res.row()
        out["policy_name"] = out.pop("policy")
        out.pop("safety", None)
        out.pop("n_agents", None)
        out.pop("seed", None)
        row.update(out)
        row["controller_ms_per_agent"] = res.controller_ms_per_step / cell.n_agents
        row["step_ms_p95"] = float(np.percentile(step_ms, 95)) if len(step_ms) else float("nan")
        row["step_ms_max"] = float(step_ms.max()) if len(step_ms) else float("nan")
        record["step_ms"] = [round(float(v), 4) for v in step_ms]
        if frame_every:
            record["frames"] = res.frames
    except Exception as err:  # the method's failure is data: record it, the sweep goes on
        row["status"] = "error"
        row["error"] = f"{type(err).__name__}: {err}".replace("\n", " ")[:500]
        record["traceback"] = traceback.format_exc(limit=6)
    finally:
        if env is not None:
            try:
                env.close()
            except Exception:
                pass
    row["cell_wall_s"] = time.perf_counter() - t_start
    return record


def batch_key(cell: Cell) -> tuple:
    """Cells with the same key (all but the seed) can run as the scenes of one vector_env."""
    return (
        cell.method,
        cell.world,
        cell.n_agents,
        cell.filter,
        cell.filter_mode,
        cell.steps,
        cell.policy,
        cell.policy_kwargs,
        cell.learned,
        cell.until_arrived,
    )


def group_cells(cells: list[Cell], max_agents: int) -> list[list[Cell]]:
    """The cells as jobs: runs of consecutive seeds of one batch key with N <= max_agents become one
    job (one vector_env batch; its scenes are seeded seed, seed + 1, ... exactly as single cells
    are), every other cell a job of its own.  The order of first appearance is kept."""
    jobs: list[list[Cell]] = []
    open_jobs: dict = {}
    for c in cells:
        if c.n_agents > max_agents or (c.filter == "on" and c.filter_mode.startswith("paper")):  # paper: one scene
            jobs.append([c])
            continue
        k = batch_key(c)
        job = open_jobs.get(k)
        if job is not None and job[-1].seed + 1 == c.seed:
            job.append(c)
        else:
            job = [c]
            open_jobs[k] = job
            jobs.append(job)
    return jobs


def run_cells(cells: list[Cell | dict]) -> list[dict]:
    """Run a job of cells: one cell alone, or cells differing only in consecutive seeds as the scenes
    of one ``vector_env`` (``rollout(..., num_envs=E)``).  Per scene the env is its own cell's
    (unfiltered: bit for bit; filtered: the filter sees the scenes side by side, distances may differ
    in the last bits), and the policy acts on all E N rows at once (a learned network's outputs
    may then differ in the last bits from a single cell's; a random policy draws one stream for the
    batch).  Timings are each scene's share of the batch.  Never raises: on a failure of the batch
    every cell is run alone."""
    from ..runner import rollout
    from ..vector_env import vector_env

    cells = [Cell.from_dict(c) if isinstance(c, dict) else c for c in cells]
    if len(cells) == 1:
        return [run_cell(cells[0])]
    t_start = time.perf_counter()
    first = cells[0]
    safety = first.filter_mode if first.filter == "on" else "off"
    kwargs = dict(first.policy_kwargs)
    if first.learned:
        kwargs.setdefault("world", CHECKPOINT_WORLD.get(first.world, first.world))
    try:
        _single_thread()
        env = vector_env(len(cells), autoreset=False, **_env_kwargs(first))
        if safety != "off":
            from ..runner import make_env  # noqa: F401  (the wrapper's import path)
            from ..wrappers import ICBFSafetyWrapper

            env = ICBFSafetyWrapper(env, mode=safety)
        pol, ckpt_world = _make_policy(first, env, kwargs)
        policy = _TimedPolicy(pol)
        _single_thread()
        filter_s: list[float] = []
        on_step = (lambda t, res: filter_s.append(env.last_filter_time)) if safety != "off" else None
        results = rollout(env, policy, seed=first.seed, on_step=on_step, until_arrived=first.until_arrived)
    except Exception:  # the batch failed: each cell alone records its own outcome
        return [run_cell(c) for c in cells]
    E = len(cells)
    step_ms = 1e3 * np.asarray(policy.times, dtype=float) / E  # the batch's steps, each scene's share
    if filter_s:
        step_ms = step_ms + 1e3 * np.asarray(filter_s[: len(step_ms)], dtype=float) / E
    wall = (time.perf_counter() - t_start) / E
    records = []
    for cell, res in zip(cells, results):
        row: dict[str, Any] = dict(
            method=cell.method,
            world=cell.world,
            n_agents=cell.n_agents,
            seed=cell.seed,
            filter=cell.filter,
            safety=safety,
            episode_steps=cell.steps if cell.steps is not None else "default",
            status="ok",
            error="",
        )
        if kwargs:
            row["policy_kwargs"] = json.dumps(kwargs, sort_keys=True)
        out = res.row()
        out["policy_name"] = out.pop("policy")
        for k in ("safety", "n_agents", "seed"):
            out.pop(k, None)
        row.update(out)
        row["controller_ms_per_agent"] = res.controller_ms_per_step / cell.n_agents
        row["step_ms_p95"] = float(np.percentile(step_ms, 95)) if len(step_ms) else float("nan")
        row["step_ms_max"] = float(step_ms.max()) if len(step_ms) else float("nan")
        row["batched_scenes"] = E
        if cell.learned:
            row["checkpoint_world"] = ckpt_world
            row["checkpoint_sha256"] = checkpoint_sha256(cell)
        row["cell_wall_s"] = wall
        records.append(
            {"key": cell.key, "cell": cell.as_dict(), "row": row, "step_ms": [round(float(v), 4) for v in step_ms]}
        )
    return records


def crash_record(cell: Cell, err: BaseException) -> dict:
    row = dict(
        method=cell.method,
        world=cell.world,
        n_agents=cell.n_agents,
        seed=cell.seed,
        filter=cell.filter,
        safety=cell.filter_mode if cell.filter == "on" else "off",
        episode_steps=cell.steps if cell.steps is not None else "default",
        status="error",
        error=f"worker failed: {type(err).__name__}: {err}".replace("\n", " ")[:500],
    )
    return {"key": cell.key, "cell": cell.as_dict(), "row": row, "step_ms": None}
