"""The paper's evaluation as one sweep: methods x worlds x agent counts x seeds x safety filter on/off.

    python examples/compare_baselines.py --quick                     # the small grid, ~5 min
    python examples/compare_baselines.py --methods nominal,ma-icbf --worlds paper_maze --agents 4..1024

Every cell is one episode run by ``maicbf_env.runner.rollout`` (the project's one episode loop) from
the shipped checkpoints.  A cell is identified by (method, world, N, seed, filter, episode steps);
the same cell gives the same row, timings aside (the env and the policy are reset with the seed,
workers run single-threaded).  Each finished cell is appended to ``OUT/cells.jsonl`` and fsynced,
and that journal is read on start, so an interrupted sweep continues where it stopped and never
recomputes a finished cell; a cell that raises is recorded with its error (and tried again on the
next start unless ``--keep-errors``) and the sweep goes on.

Backends: ``local`` (``--workers`` processes, 1 = in this process) or ``ray`` (Ray tasks on a cluster
at ``--address`` or on a local Ray instance; ``pip install -e ".[ray]"``).  Outputs in ``--out``:
``results.csv`` / ``results.json`` (tidy, a row per cell), ``compare_*.png`` (the paper's figures),
``summary.md``, ``step_ms/`` (per-step controller times, for the time histogram), ``config.json``,
and ``gif_*.gif`` for ``--gif``.  Nothing here imports torch unless a learned method is asked for.
"""

from __future__ import annotations

import argparse
import csv
import io
import json
import math
import os
import platform
import re
import sys
import time
import traceback
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Callable, Iterable

import numpy as np

from .argtypes import non_negative_int, positive_int
from .io import atomic_write_bytes, atomic_write_text

__all__ = ["METHODS", "DEFAULT_METHODS", "DEFAULT_WORLDS", "DEFAULT_AGENTS", "MethodSpec", "Cell", "Grid",
           "parse_method", "run_cell", "run_sweep", "read_journal", "write_outputs", "build_parser", "main"]

# --------------------------------------------------------------------------- methods
LEARNED = ("ma-icbf", "macbf", "gcbf", "informarl", "mappo", "pic")  # load_policy(env, world=...) factories


@dataclass(frozen=True)
class MethodSpec:
    """How a method label becomes a policy and a filter mode.

    policy: a registered name or a ``package.module:factory`` path (resolved in the worker).
    filter_mode: the safety filter mode used in the method's ``filter=on`` cells.
    kwargs: passed to the policy factory (``ma-icbf[m=4]`` -> ``m=4``).
    off_duplicate_of: the method whose ``filter=off`` cells are this method's (they are skipped).
    """

    label: str
    policy: str
    filter_mode: str = "mpc-icbf"
    kwargs: dict = field(default_factory=dict)
    learned: bool = False
    off_duplicate_of: str | None = None


METHODS: dict[str, MethodSpec] = {
    "ma-icbf": MethodSpec("ma-icbf", "ma-icbf", learned=True),
    # the same learned controller under the baseline filter (an exact QP with all N-1 constraints);
    # unfiltered it IS ma-icbf, so its filter-off cells are ma-icbf's and are not run twice
    "nn+mpc": MethodSpec("nn+mpc", "ma-icbf", filter_mode="nn+mpc", learned=True, off_duplicate_of="ma-icbf"),
    "macbf": MethodSpec("macbf", "macbf", learned=True),
    "gcbf": MethodSpec("gcbf", "gcbf", learned=True),
    "informarl": MethodSpec("informarl", "informarl", learned=True),
    "mappo": MethodSpec("mappo", "mappo", learned=True),
    "pic": MethodSpec("pic", "pic", learned=True),
    "nominal": MethodSpec("nominal", "nominal"),
}
DEFAULT_METHODS = ("ma-icbf", "nn+mpc", "macbf", "gcbf", "informarl", "mappo", "pic", "nominal")
DEFAULT_WORLDS = ("empty", "maze", "paper_maze")
DEFAULT_AGENTS = (4, 8, 16, 32, 64, 128, 256, 512, 1024)
FILTER_MODES = ("mpc-icbf", "nn+mpc")
# the learned methods ship checkpoints per world ('empty', 'maze'); the paper's maze uses the maze one
CHECKPOINT_WORLD = {"empty": "empty", "maze": "maze", "paper_maze": "maze"}

_LABEL_RE = re.compile(r"^(?P<name>[^\[\]]+?)(?:\[(?P<kw>[^\[\]]*)\])?$")


def _parse_value(text: str):
    """A bracket option's value: JSON (numbers, true/false, quoted strings) or a bare string."""
    try:
        return json.loads(text)
    except ValueError:
        return text


_IMPORT_PATH_RE = re.compile(r"^[A-Za-z_][\w.]*:[A-Za-z_][\w.]*$")


def _import_path_of(name: str) -> str:
    """The registered factory of ``name`` as an import path (worker processes import it)."""
    from . import policies

    factory = policies._REGISTRY[name]
    if isinstance(factory, str):
        return factory
    module, qual = getattr(factory, "__module__", None), getattr(factory, "__qualname__", "")
    if module and module != "__main__" and "<" not in qual:
        return f"{module}:{qual}"
    return name  # defined in a script or a closure: only the in-process backend (1 worker) sees it


def parse_method(label: str, registered: dict[str, str] | None = None) -> MethodSpec:
    """``name`` or ``name[key=value,...]``: a method of ``METHODS``, a policy registered by name (in
    ``maicbf_env.policies`` or ``registered``) or a ``package.module:factory`` import path.  The
    option ``safety=nn+mpc|mpc-icbf`` picks the filter mode of the method's filtered cells; the
    others go to the policy factory (``ma-icbf[m=4]`` loads the checkpoint trained with 4 agents)."""
    from .policies import available

    if not isinstance(label, str) or not label.strip():
        raise ValueError("a method must be a non-empty name")
    m = _LABEL_RE.match(label.strip())
    if m is None:
        raise ValueError(f"cannot read method {label!r}: expected NAME or NAME[key=value,...]")
    name, kwtext = m.group("name").strip(), m.group("kw")
    kwargs: dict[str, Any] = {}
    if kwtext:
        for part in kwtext.split(","):
            key, eq, value = part.partition("=")
            if not eq or not key.strip():
                raise ValueError(f"method {label!r}: option {part!r} is not key=value")
            kwargs[key.strip()] = _parse_value(value.strip())
    mode = kwargs.pop("safety", None)
    if mode is not None and mode not in FILTER_MODES:
        raise ValueError(f"method {label!r}: safety must be one of {', '.join(FILTER_MODES)}, got {mode!r}")
    registered = registered or {}
    # a method that differs from another only in its filter mode is that method when unfiltered:
    # its filter-off cells are the other's (not run twice)
    rest = ",".join(f"{k}={v if isinstance(v, str) else json.dumps(v)}" for k, v in kwargs.items())
    with_rest = (lambda base_name: f"{base_name}[{rest}]" if rest else base_name)
    dup = with_rest(name) if mode is not None and mode != METHODS.get(name, MethodSpec("", "")).filter_mode else None
    if name in METHODS:
        base = METHODS[name]
        if base.off_duplicate_of:
            dup = with_rest(base.off_duplicate_of)
        spec = MethodSpec(label.strip(), base.policy, mode or base.filter_mode, {**base.kwargs, **kwargs},
                          base.learned, dup)
    elif name in registered:
        spec = MethodSpec(label.strip(), registered[name], mode or "mpc-icbf", kwargs, off_duplicate_of=dup)
    elif name in available():
        # a worker process does not see this process's policies.register(): pass an import path
        spec = MethodSpec(label.strip(), _import_path_of(name), mode or "mpc-icbf", kwargs, off_duplicate_of=dup)
    elif _IMPORT_PATH_RE.match(name):
        spec = MethodSpec(label.strip(), name, mode or "mpc-icbf", kwargs, off_duplicate_of=dup)
    else:
        known = sorted(set(METHODS) | set(available()) | set(registered))
        raise ValueError(f"unknown method {name!r}; known: {', '.join(known)} "
                         f"(or a 'package.module:factory' import path, or register one with --register NAME=PATH)")
    return spec


# --------------------------------------------------------------------------- the grid
@dataclass(frozen=True)
class Cell:
    """One episode of the sweep."""

    method: str  # the method label (``ma-icbf``, ``ma-icbf[m=4]``, ``mypkg.mod:factory``)
    world: str
    n_agents: int
    seed: int
    filter: str  # "on" | "off"
    steps: int | None  # episode length (None: the env's default max_steps)
    policy: str = ""  # resolved policy name / import path (filled by Grid)
    filter_mode: str = "mpc-icbf"
    policy_kwargs: tuple = ()  # sorted (key, value) pairs
    learned: bool = False

    @property
    def key(self) -> str:
        steps = "default" if self.steps is None else str(self.steps)
        return f"{self.method}|{self.world}|{self.n_agents}|{self.seed}|{self.filter}|{steps}"

    @property
    def slug(self) -> str:
        """A file-name-safe form of the key."""
        return re.sub(r"[^A-Za-z0-9_.=+-]+", "_", self.key.replace("|", "__"))

    @property
    def cost(self) -> float:
        """Rough seconds on an idle core, for the progress bar's ETA: set-up, then per step a fixed
        part and a part per agent (about 6x more with the filter; measured on the 2-core machine)."""
        steps = self.steps if self.steps is not None else _default_steps(self.world, self.n_agents)
        on = self.filter == "on"
        return 1.0 + (1.5 if on else 0.0) + steps * (5e-4 + self.n_agents * (15e-6 if on else 2.5e-6))

    def as_dict(self) -> dict:
        d = asdict(self)
        d["policy_kwargs"] = [list(kv) for kv in self.policy_kwargs]
        return d

    @classmethod
    def from_dict(cls, d: dict) -> "Cell":
        d = dict(d)
        d["policy_kwargs"] = tuple(tuple(kv) for kv in d.get("policy_kwargs", ()))
        return cls(**d)


def _default_steps(world: str, n: int) -> int:
    """The env's default episode length (4 x side / (v_max dt)) without building an env."""
    side = (20.0 if world == "paper_maze" else 10.0) * math.sqrt(max(1.0, n / 64.0))
    return int(math.ceil(4.0 * side / (0.2 * 0.05)))


@dataclass
class Grid:
    """methods x worlds x agents x seeds x filters; ``cells()`` in a cheap-first order."""

    methods: tuple = DEFAULT_METHODS
    worlds: tuple = DEFAULT_WORLDS
    agents: tuple = DEFAULT_AGENTS
    seeds: tuple = tuple(range(5))
    filters: tuple = ("on", "off")
    steps: int | None = None
    registered: dict = field(default_factory=dict)  # extra names -> import paths
    # the paper's generalization table: ma-icbf[m=M] (trained with M agents), maze, filter on, N >= 256
    generalization: tuple = ()
    notes: tuple = ()  # said in the summary (e.g. why the generalization table is absent)

    def specs(self) -> list[MethodSpec]:
        return [parse_method(m, self.registered) for m in self.methods]

    def skipped(self) -> list[str]:
        """Why some cells of the product are not run (said in the summary)."""
        out = []
        labels = set(self.methods)
        for s in self.specs():
            if s.off_duplicate_of and "off" in self.filters:
                out.append(f"`{s.label}` with the filter off is the bare `{s.off_duplicate_of}` controller: its "
                           f"filter-off cells are `{s.off_duplicate_of}`'s"
                           + ("" if s.off_duplicate_of in labels else f" (not in this grid)") + " and are not run twice.")
        return out

    def cells(self) -> list[Cell]:
        out = []
        for spec in self.specs():
            kw = tuple(sorted(spec.kwargs.items()))
            for world in self.worlds:
                for n in self.agents:
                    for seed in self.seeds:
                        for f in self.filters:
                            if f == "off" and spec.off_duplicate_of:
                                continue
                            out.append(Cell(spec.label, world, int(n), int(seed), f, self.steps, spec.policy,
                                            spec.filter_mode, kw, spec.learned))
        if self.generalization and "maze" in self.worlds and "on" in self.filters:
            for m in self.generalization:
                spec = parse_method(f"ma-icbf[m={int(m)}]")
                kw = tuple(sorted(spec.kwargs.items()))
                for n in self.agents:
                    if n >= 256:
                        out.extend(Cell(spec.label, "maze", int(n), int(seed), "on", self.steps, spec.policy,
                                        spec.filter_mode, kw, True) for seed in self.seeds)
        out = list({c.key: c for c in out}.values())  # a generalization cell may also be in --methods
        order = {m: i for i, m in enumerate(self.methods)}
        out.sort(key=lambda c: (c.n_agents, c.world, order.get(c.method, 0), c.filter, c.seed))
        return out


# --------------------------------------------------------------------------- one cell
ID_COLS = ["method", "world", "n_agents", "seed", "filter", "safety", "episode_steps", "status", "error"]
METRIC_COLS = ["collision_avoidance_pct", "deadlocks", "input_violations", "reach_rate", "success_rate",
               "mpc_icbf_triggers", "controller_ms_per_step", "controller_ms_per_agent",
               "policy_ms_per_step", "filter_ms_per_step", "step_ms_p95", "step_ms_max",
               "n_collided", "n_collided_agent", "n_collided_wall", "ever_deadlocked", "n_reached",
               "min_agent_distance", "min_wall_distance", "steps"]
# columns that are wall-clock measurements: everything else is deterministic per cell
TIMING_COLS = {"controller_ms_per_step", "controller_ms_per_agent", "controller_us_per_agent",
               "controller_ms_per_agent_step", "policy_ms_per_step", "filter_ms_per_step", "step_ms_p95",
               "step_ms_max", "wall_s", "cell_wall_s"}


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
    from .policies import make
    from .runner import make_env, rollout

    if isinstance(cell, dict):
        cell = Cell.from_dict(cell)
    t_start = time.perf_counter()
    safety = cell.filter_mode if cell.filter == "on" else "off"
    row: dict[str, Any] = dict(method=cell.method, world=cell.world, n_agents=cell.n_agents, seed=cell.seed,
                               filter=cell.filter, safety=safety,
                               episode_steps=cell.steps if cell.steps is not None else "default",
                               status="ok", error="")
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
        policy = _TimedPolicy(make(cell.policy, env, **kwargs))
        _single_thread()  # a learned method may have just imported torch
        filter_s: list[float] = []
        on_step = (lambda t, res: filter_s.append(env.last_filter_time)) if safety != "off" else None
        res = rollout(env, policy, seed=cell.seed, on_step=on_step, frame_every=frame_every)
        step_ms = 1e3 * np.asarray(policy.times[:res.steps], dtype=float)
        if filter_s:
            step_ms = step_ms + 1e3 * np.asarray(filter_s[:res.steps], dtype=float)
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


# --------------------------------------------------------------------------- journal
def read_journal(path: Path) -> dict[str, dict]:
    """key -> last record of ``cells.jsonl``; a torn last line (a kill mid-write) is skipped."""
    done: dict[str, dict] = {}
    if not path.exists():
        return done
    with open(path, "rb") as f:
        for raw in f:
            try:
                rec = json.loads(raw.decode("utf-8"))
            except (ValueError, UnicodeDecodeError):
                continue
            if isinstance(rec, dict) and "key" in rec and "row" in rec:
                done[rec["key"]] = rec
    return done


def append_line(path: Path, line: str) -> None:
    """Append one line to the journal and fsync before returning: a kill loses at most that line."""
    if "\n" in line:
        raise ValueError("append_line takes a single line")
    path.parent.mkdir(parents=True, exist_ok=True)
    with open(path, "ab") as f:
        f.write(line.encode("utf-8") + b"\n")
        f.flush()
        os.fsync(f.fileno())


def _end_torn_line(path: Path) -> None:
    """A kill mid-append leaves a line without its newline: end it, so the next record starts clean."""
    if path.exists() and path.stat().st_size:
        with open(path, "rb") as f:
            f.seek(-1, os.SEEK_END)
            torn = f.read(1) != b"\n"
        if torn:
            with open(path, "ab") as f:
                f.write(b"\n")
                f.flush()
                os.fsync(f.fileno())


def _json_default(o):
    if isinstance(o, (np.integer,)):
        return int(o)
    if isinstance(o, (np.floating,)):
        return float(o)
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, np.bool_):
        return bool(o)
    raise TypeError(f"not JSON serialisable: {type(o).__name__}")


def _clean(v):
    """JSON has no inf/nan: write them as null-free strings the CSV also uses."""
    if isinstance(v, float) and not math.isfinite(v):
        return "inf" if v > 0 else ("-inf" if v < 0 else "nan")
    return v


def _record_line(rec: dict) -> str:
    slim = {k: v for k, v in rec.items() if k not in ("frames", "step_ms")}
    slim["row"] = {k: _clean(v) for k, v in rec["row"].items()}
    return json.dumps(slim, default=_json_default, sort_keys=True, allow_nan=False)


# --------------------------------------------------------------------------- backends
class _Progress:
    """A tqdm bar over the grid weighted by cell cost (so its ETA means something)."""

    def __init__(self, cells: list[Cell], enabled: bool, n_done: int, n_total: int):
        self.total_cells, self.done_cells = n_total, n_done
        self.bar = None
        if enabled and cells:
            from tqdm import tqdm

            # the bar counts estimated work (cells differ 100-fold in cost), so its ETA means something
            self.bar = tqdm(total=sum(c.cost for c in cells), file=sys.stderr, dynamic_ncols=True, smoothing=0.05,
                            bar_format="{desc} {percentage:3.0f}%|{bar}| [{elapsed}<{remaining}]{postfix}")
            self._desc()

    def _desc(self):
        if self.bar is not None:
            self.bar.set_description_str(f"cells {self.done_cells}/{self.total_cells}")

    def update(self, cell: Cell, row: dict):
        self.done_cells += 1
        if self.bar is not None:
            self.bar.update(cell.cost)
            self._desc()
            tag = "ERROR" if row.get("status") == "error" else f"{row.get('collision_avoidance_pct', float('nan')):.0f}% safe"
            self.bar.set_postfix_str(f"{cell.method} {cell.world} N={cell.n_agents} s{cell.seed} {cell.filter}: {tag}",
                                     refresh=True)

    def close(self):
        if self.bar is not None:
            self.bar.close()


def _run_local(cells: list[Cell], workers: int, on_done: Callable[[Cell, dict], None]) -> None:
    if workers <= 1 or len(cells) <= 1:
        for c in cells:
            on_done(c, run_cell(c))
        return
    import multiprocessing as mp
    from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait

    # spawn: a clean interpreter per worker (no forked torch / BLAS thread state)
    pool = ProcessPoolExecutor(max_workers=workers, mp_context=mp.get_context("spawn"))
    try:
        # a bounded window of submissions, in the grid's order, so that cheap cells finish first
        queue = list(cells)
        running = {}
        while queue or running:
            while queue and len(running) < 2 * workers:
                c = queue.pop(0)
                running[pool.submit(run_cell, c.as_dict())] = c
            finished, _ = wait(running, return_when=FIRST_COMPLETED)
            for fut in finished:
                c = running.pop(fut)
                try:
                    rec = fut.result()
                except Exception as err:  # the worker itself died (out of memory, killed)
                    rec = _crash_record(c, err)
                on_done(c, rec)
    except BaseException:
        pool.shutdown(wait=False, cancel_futures=True)
        raise
    pool.shutdown(wait=True)


def _crash_record(cell: Cell, err: BaseException) -> dict:
    row = dict(method=cell.method, world=cell.world, n_agents=cell.n_agents, seed=cell.seed, filter=cell.filter,
               safety=cell.filter_mode if cell.filter == "on" else "off",
               episode_steps=cell.steps if cell.steps is not None else "default", status="error",
               error=f"worker failed: {type(err).__name__}: {err}".replace("\n", " ")[:500])
    return {"key": cell.key, "cell": cell.as_dict(), "row": row, "step_ms": None}


def _run_ray(cells: list[Cell], workers: int, address: str | None, runtime_env: dict | None,
             on_done: Callable[[Cell, dict], None]) -> None:
    try:
        import ray
    except ImportError:
        raise SystemExit('the ray backend needs Ray: pip install -e ".[ray]" (or pip install "ray>=2.9")') from None
    started_here = not ray.is_initialized()
    if started_here:
        init = dict(ignore_reinit_error=True, log_to_driver=False, runtime_env=runtime_env or None)
        if address:
            init["address"] = address  # "auto": the cluster this node belongs to; "ray://host:10001": Ray Client
        else:
            init.update(num_cpus=workers, include_dashboard=False)  # a local instance of `workers` CPUs
        ray.init(**init)
    refs: dict = {}
    try:
        task = ray.remote(num_cpus=1, max_retries=1)(run_cell)
        refs = {task.remote(c.as_dict()): c for c in cells}
        while refs:
            ready, _ = ray.wait(list(refs), num_returns=1)
            for ref in ready:
                c = refs.pop(ref)
                try:
                    rec = ray.get(ref)
                except Exception as err:  # worker crash, node lost
                    rec = _crash_record(c, err)
                on_done(c, rec)
    except BaseException:  # Ctrl-C: cancel what is still queued or running (finished cells are kept)
        for ref in list(refs):
            try:
                ray.cancel(ref, force=True)
            except Exception:
                pass
        raise
    finally:
        if started_here:
            ray.shutdown()


# --------------------------------------------------------------------------- the sweep
def _versions() -> dict:
    out = {"python": platform.python_version(), "platform": platform.platform(), "machine": platform.machine(),
           "cpus": os.cpu_count()}
    for mod in ("numpy", "scipy", "gymnasium", "pettingzoo", "torch", "ray"):
        m = sys.modules.get(mod)
        if m is not None:
            out[mod] = getattr(m, "__version__", "?")
    try:
        import subprocess

        out["git_commit"] = subprocess.run(["git", "rev-parse", "HEAD"], capture_output=True, text=True,
                                           cwd=Path(__file__).resolve().parent, timeout=5).stdout.strip() or None
    except Exception:
        out["git_commit"] = None
    return out


def _save_step_ms(out: Path, cell: Cell, step_ms) -> None:
    if step_ms:
        atomic_write_bytes(out / "step_ms" / f"{cell.slug}.npy", _npy_bytes(np.asarray(step_ms, dtype=np.float32)))


def _npy_bytes(a: np.ndarray) -> bytes:
    buf = io.BytesIO()
    np.save(buf, a)
    return buf.getvalue()


def run_sweep(grid: Grid, out: str | os.PathLike, *, backend: str = "local", workers: int = 1,
              address: str | None = None, runtime_env: dict | None = None, progress: bool = True,
              retry_errors: bool = True, command: str | None = None, figures: bool = True,
              log: Callable[[str], None] = print) -> list[dict]:
    """Run the grid's unfinished cells and write every output; returns the rows (grid order)."""
    if backend not in ("local", "ray"):
        raise ValueError(f"backend must be 'local' or 'ray', got {backend!r}")
    if not isinstance(workers, int) or workers < 1:
        raise ValueError(f"workers must be a positive integer, got {workers!r}")
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    for var in ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS"):
        os.environ.setdefault(var, "1")  # inherited by the workers (spawned after this)
    cells = grid.cells()
    journal = out / "cells.jsonl"
    done = read_journal(journal)
    _end_torn_line(journal)
    keys = {c.key for c in cells}
    finished = {k for k, r in done.items() if k in keys and (r["row"].get("status") == "ok" or not retry_errors)}
    pending = [c for c in cells if c.key not in finished]
    log(f"{len(cells)} cells: {len(finished)} finished in {journal}, {len(pending)} to run "
        f"({backend} backend, {workers} worker{'s' if workers != 1 else ''})")
    # provenance: every run into this folder (a resumed sweep's rows may come from several commits)
    runs = []
    try:
        runs = list(json.loads((out / "config.json").read_text()).get("runs", []))
    except (OSError, ValueError, AttributeError):
        pass
    runs.append(dict(started=time.strftime("%Y-%m-%d %H:%M:%S %Z"), command=command, backend=backend,
                     workers=workers, address=address, cells_to_run=len(pending), versions=_versions()))
    config = dict(grid={k: (list(v) if isinstance(v, tuple) else v) for k, v in asdict(grid).items()},
                  skipped=grid.skipped(), runs=runs)
    atomic_write_text(out / "config.json", json.dumps(config, indent=2, default=_json_default) + "\n")
    bar = _Progress(pending, progress, len(finished), len(cells))
    failed_methods: set = set()
    t0 = time.perf_counter()

    def on_done(cell: Cell, rec: dict) -> None:
        _save_step_ms(out, cell, rec.get("step_ms"))
        append_line(journal, _record_line(rec))
        done[cell.key] = json.loads(_record_line(rec))
        bar.update(cell, rec["row"])
        if rec["row"].get("status") == "error" and cell.method not in failed_methods:
            failed_methods.add(cell.method)  # once per method: the summary lists them all
            (bar.bar.write if bar.bar is not None else log)(
                f"cell {cell.key} failed: {rec['row']['error']} (further failures of {cell.method}: see the summary)")

    try:
        if backend == "local":
            _run_local(pending, workers, on_done)
        else:
            _run_ray(pending, workers, address, runtime_env, on_done)
    finally:
        bar.close()
    wall = time.perf_counter() - t0
    rows = [done[c.key]["row"] for c in cells if c.key in done]
    write_outputs(out, rows, grid, wall_s=wall, figures=figures, command=command, log=log)
    return rows


# --------------------------------------------------------------------------- outputs
def _columns(rows: list[dict]) -> list[str]:
    seen = []
    for r in rows:
        for k in r:
            if k not in seen:
                seen.append(k)
    head = [c for c in ID_COLS + METRIC_COLS if c in seen or c in ID_COLS]
    return head + sorted(c for c in seen if c not in head)


def rows_to_csv(rows: list[dict]) -> str:
    cols = _columns(rows)
    buf = io.StringIO()
    w = csv.DictWriter(buf, fieldnames=cols, extrasaction="ignore", lineterminator="\n")
    w.writeheader()
    for r in rows:
        w.writerow({c: _fmt_csv(r.get(c, "")) for c in cols})
    return buf.getvalue()


def _fmt_csv(v):
    if isinstance(v, float):
        return repr(v) if math.isfinite(v) else ("inf" if v > 0 else ("-inf" if v < 0 else "nan"))
    return v


def _num(v) -> float:
    try:
        return float(v)
    except (TypeError, ValueError):
        return float("nan")


# metric -> (title, "worst" is the min or the max over seeds, format)
TABLE_METRICS = {
    "collision_avoidance_pct": ("Collision avoidance % (agents that never collided)", min, "{:.1f}"),
    "deadlocks": ("Deadlocks at the end (agents)", max, "{:.0f}"),
    "input_violations": ("Input-constraint violations (agents)", max, "{:.0f}"),
    "reach_rate": ("Reach rate (at the goal at the end)", min, "{:.2f}"),
    "controller_ms_per_agent": ("Controller time per agent per step (ms; policy + filter, median over steps)", max, "{:.3g}"),
    "mpc_icbf_triggers": ("MPC-ICBF triggers (agent-steps)", max, "{:.0f}"),
}


# The paper's reported numbers (ma-icbf-paper.tex, "Evaluation and Discussion"; collected in the
# design notes' experiments.md), shown as reference rows under our tables: its empty world beside
# ours, its maze (MA-CBF's layout) beside `paper_maze`.  N -> value; absent: not reported.
_N = (4, 8, 16, 32, 64, 128, 256, 512, 1024)
PAPER = {
    ("empty", "collision_avoidance_pct"): {
        "ma-icbf": dict(zip(_N, [100] * 9)),
        "macbf": dict(zip(_N, [100, 100, 98.66, 98.03, 96.68, 96, 91, 96, 94])),
        "gcbf": dict(zip(_N, [100, 100, 100, 81.25, 67, 51, 40.75])),
        "informarl": dict(zip(_N, [98, 98, 97, 94])), "mappo": dict(zip(_N, [97, 99, 98, 96])),
        "pic": dict(zip(_N[1:], [75, 68, 53]))},  # the paper's first PIC entry is at N = 6
    ("paper_maze", "collision_avoidance_pct"): {
        "ma-icbf": dict(zip(_N, [100] * 9)),
        "macbf": dict(zip(_N, [100, 100, 100, 100, 100, 97, 97, 96, 94])),
        "gcbf": dict(zip(_N, [100, 75, 62.5, 66, 66, 41, 25.75])),
        "informarl": dict(zip(_N, [38, 69, 50, 59])), "mappo": dict(zip(_N, [34, 68, 56, 50])),
        "pic": dict(zip(_N, [75, 62, 56, 40]))},
    ("empty", "deadlocks"): {
        "ma-icbf": dict(zip(_N[1:], [0, 3, 3, 8, 16, 9, 20, 22])),
        "macbf": dict(zip(_N[1:], [3, 10, 17, 47, 69, 82, 139, 359])),
        "gcbf": dict(zip(_N[1:], [6, 14, 28, 52, 113, 243]))},
    ("paper_maze", "deadlocks"): {
        "ma-icbf": dict(zip(_N[1:], [0, 2, 3, 9, 10, 6, 15, 7])),
        "macbf": dict(zip(_N[1:], [2, 5, 21, 39, 72, 97, 113, 84])),
        "gcbf": dict(zip(_N[1:], [3, 16, 26, 52, 99, 201]))},
    ("empty", "input_violations"): {
        "ma-icbf": dict(zip(_N[1:], [0] * 8)),
        "macbf": dict(zip(_N[1:], [2, 7, 21, 49, 102, 214, 457, 948])),
        "gcbf": dict(zip(_N[1:], [0, 1, 5, 9, 17, 25]))},
}
PAPER_NOTE = ("Rows `paper: X` are the paper's reported averages over its 5 trials (its empty world beside "
              "`empty`, its maze, MA-CBF's layout, beside `paper_maze`; deadlocks counted with the authors' "
              "6-step window, ours with 40 steps, see maicbf_env/metrics.py); not measured here.")


def _groups(rows: list[dict]):
    """(world, method, filter, safety) -> {N: [ok rows]}."""
    g: dict = {}
    for r in rows:
        if r.get("status") != "ok":
            continue
        g.setdefault((r["world"], r["method"], r["filter"], r["safety"]), {}).setdefault(int(r["n_agents"]), []).append(r)
    return g


def summary_markdown(rows: list[dict], grid: Grid, wall_s: float | None = None, command: str | None = None) -> str:
    ok = [r for r in rows if r.get("status") == "ok"]
    errors = [r for r in rows if r.get("status") != "ok"]
    seeds = sorted({int(r["seed"]) for r in ok})
    lines = ["# Comparison of methods", ""]
    if command:
        lines += [f"Command: `{command}`", ""]
    steps = "the env's default (4 x side / (v_max dt))" if grid.steps is None else f"{grid.steps}"
    lines += [f"{len(rows)} cells ({len(ok)} ok, {len(errors)} failed); episode steps: {steps}; "
              f"entries are **mean (worst)** over the seeds {seeds} ({len(seeds)} seed{'s' if len(seeds) != 1 else ''}; "
              f"fewer where a cell failed, n given as `/k`)." + (f" Sweep wall time: {wall_s:.0f} s." if wall_s else ""),
              "Filter `on` = the method's actions through `ICBFSafetyWrapper` (mode in the `safety` column), "
              "`off` = the bare method.", ""]
    for s in list(grid.skipped()) + list(grid.notes):
        lines += [f"- {s}"]
    if grid.skipped() or grid.notes:
        lines.append("")
    groups = _groups(rows)
    ns = sorted({int(r["n_agents"]) for r in rows})
    paper_rows_shown = False
    for world in grid.worlds:
        keys = [k for k in groups if k[0] == world]
        if not keys:
            continue
        order = {m: i for i, m in enumerate(grid.methods)}
        keys.sort(key=lambda k: (order.get(k[1], 99), k[2] != "on"))
        lines += [f"## World `{world}`", ""]
        for metric, (title, worst, fmt) in TABLE_METRICS.items():
            lines += [f"### {title}", "", "| method | filter | " + " | ".join(f"N={n}" for n in ns) + " |",
                      "|---|---|" + "---|" * len(ns)]
            for k in keys:
                cells = []
                for n in ns:
                    vals = [_num(r.get(metric)) for r in groups[k].get(n, [])]
                    vals = [v for v in vals if not math.isnan(v)]
                    if not vals:
                        cells.append("-")
                        continue
                    txt = f"{fmt.format(np.mean(vals))} ({fmt.format(worst(vals))})"
                    if len(vals) != len(seeds):
                        txt += f" /{len(vals)}"
                    cells.append(txt)
                filt = k[2] if k[2] == "off" else f"on ({k[3]})"
                lines.append(f"| {k[1]} | {filt} | " + " | ".join(cells) + " |")
            for m, by_n in PAPER.get((world, metric), {}).items():
                if m in grid.methods and any(n in by_n for n in ns):
                    vals = ["-" if n not in by_n else f"{by_n[n]:g}" for n in ns]
                    lines.append(f"| paper: {m} | (paper) | " + " | ".join(vals) + " |")
                    paper_rows_shown = True
            lines.append("")
    if paper_rows_shown:
        lines += [PAPER_NOTE, ""]
    gen = generalization_markdown(rows)
    if gen:
        lines += gen
    if errors:
        lines += ["## Failed cells", "", "| method | cells | error (first) |", "|---|---|---|"]
        by: dict = {}
        for r in errors:
            by.setdefault(r["method"], []).append(r)
        for m, rs in by.items():
            lines.append(f"| {m} | {len(rs)} | {str(rs[0].get('error', ''))[:160].replace('|', '/')} |")
        lines.append("")
    return "\n".join(lines)


def generalization_markdown(rows: list[dict]) -> list[str]:
    """The paper's generalization table: ma-icbf trained with m agents (``ma-icbf[m=M]``), tested
    with n, maze, filter on: MPC-ICBF triggers / deadlocks, mean over seeds."""
    pat = re.compile(r"^ma-icbf\[(?:.*,)?m=(\d+)(?:,.*)?\]$")
    sel = [r for r in rows if r.get("status") == "ok" and r.get("filter") == "on" and pat.match(str(r["method"]))]
    if not sel:
        return []
    lines = []
    for world in sorted({r["world"] for r in sel}):
        rs = [r for r in sel if r["world"] == world]
        ms = sorted({int(pat.match(r["method"]).group(1)) for r in rs})
        ns = sorted({int(r["n_agents"]) for r in rs})
        lines += [f"## Generalization (`{world}`, trained with m agents, tested with n): MPC-ICBF triggers / deadlocks, "
                  f"mean over seeds", "", "| m | " + " | ".join(f"n={n}" for n in ns) + " |", "|---|" + "---|" * len(ns)]
        for m in ms:
            cells = []
            for n in ns:
                v = [r for r in rs if int(pat.match(r["method"]).group(1)) == m and int(r["n_agents"]) == n]
                cells.append("-" if not v else f"{np.mean([_num(r['mpc_icbf_triggers']) for r in v]):.0f} / "
                                               f"{np.mean([_num(r['deadlocks']) for r in v]):.1f}")
            lines.append(f"| {m} | " + " | ".join(cells) + " |")
        lines.append("")
    return lines


FIGURES = {
    "collision_avoidance_pct": ("collision avoidance %", "linear"),
    "deadlocks": ("deadlocks at the end", "symlog"),
    "input_violations": ("input-constraint violations (agents)", "symlog"),
    "controller_ms_per_agent": ("controller time per agent (ms / step)", "log"),
    "reach_rate": ("reach rate", "linear"),
}


def write_figures(out: Path, rows: list[dict], grid: Grid) -> list[Path]:
    """The paper's figures: each metric vs N, a panel per world, a line per method (filter on solid,
    off dashed; the band is the range over seeds); and the MA-ICBF vs NN+MPC time histogram."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.ticker
    import matplotlib.pyplot as plt

    groups = _groups(rows)
    worlds = [w for w in grid.worlds if any(k[0] == w for k in groups)]
    written = []
    if not worlds:
        return written
    labels = {k[1] for k in groups}  # the grid's methods, then extra cells' (ma-icbf[m=M] for generalization)
    methods = [m for m in grid.methods if m in labels] + sorted(labels - set(grid.methods))
    colours = {m: plt.get_cmap("tab10")(i % 10) for i, m in enumerate(methods)}
    n_seeds = len({int(r["seed"]) for r in rows if r.get("status") == "ok"})
    for metric, (label, yscale) in FIGURES.items():
        fig, axes = plt.subplots(1, len(worlds), figsize=(4.6 * len(worlds), 3.8), squeeze=False, sharey=True)
        for ax, world in zip(axes[0], worlds):
            for (w, m, f, s), by_n in sorted(groups.items(), key=lambda kv: (methods.index(kv[0][1]), kv[0][2])):
                if w != world:
                    continue
                ns = sorted(by_n)
                vals = [[_num(r.get(metric)) for r in by_n[n]] for n in ns]
                mean = np.array([np.nanmean(v) if np.isfinite(v).any() else np.nan for v in vals])
                lo = np.array([np.nanmin(v) if np.isfinite(v).any() else np.nan for v in vals])
                hi = np.array([np.nanmax(v) if np.isfinite(v).any() else np.nan for v in vals])
                style = dict(color=colours[m], marker="o" if f == "on" else "x", ls="-" if f == "on" else "--", lw=1.5)
                ax.plot(ns, mean, label=f"{m} ({'filter ' + s if f == 'on' else 'no filter'})", **style)
                ax.fill_between(ns, lo, hi, color=colours[m], alpha=0.12, lw=0)
            ax.set_xscale("log", base=2)
            ax.set_xticks(sorted({n for k, v in groups.items() if k[0] == world for n in v}))
            ax.xaxis.set_major_formatter(matplotlib.ticker.ScalarFormatter())
            ax.xaxis.set_minor_locator(matplotlib.ticker.NullLocator())
            ax.set_title(world)
            ax.set_xlabel("agents N")
            ax.grid(alpha=0.3)
            if yscale == "symlog":  # counts: 0 stays visible, large counts compress
                ax.set_yscale("symlog", linthresh=1)
                ax.set_ylim(bottom=-0.1, top=max(1.0, ax.get_ylim()[1]))
            elif yscale == "log":
                ax.set_yscale("log")
        axes[0][0].set_ylabel(label)
        legend = {}  # every panel's lines, once each (a method may run in one world only)
        for ax in axes[0]:
            for h, lab in zip(*ax.get_legend_handles_labels()):
                legend.setdefault(lab, h)
        handles, labels = list(legend.values()), list(legend)
        fig.legend(handles, labels, loc="lower center", ncol=min(4, max(1, len(labels))), fontsize=8, frameon=False)
        fig.suptitle(f"{label} vs N (mean over {n_seeds} seed{'s' if n_seeds != 1 else ''}; band: range)", fontsize=10)
        fig.tight_layout(rect=(0, 0.06 + 0.035 * ((len(labels) - 1) // 4), 1, 1))
        path = out / f"compare_{metric}.png"
        _save_fig(fig, path)
        plt.close(fig)
        written.append(path)
    hist = _time_histogram(out, rows, plt, matplotlib)
    if hist is not None:
        written.append(hist)
    return written


def _save_fig(fig, path: Path) -> None:
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=110)
    atomic_write_bytes(path, buf.getvalue())


def _time_histogram(out: Path, rows: list[dict], plt, matplotlib):
    """Per-step controller time, MPC-ICBF filter vs the NN+MPC baseline filter, on the same base
    policy (``ma-icbf`` vs ``nn+mpc``; otherwise any base policy run in both modes), at the largest
    N both have, each world: the paper's MA-ICBF vs NN+MPC comparison."""
    ok = [r for r in rows if r.get("status") == "ok" and r.get("filter") == "on"]
    pairs = []  # (world, n, label_a, rows_a, label_b, rows_b)
    for world in sorted({r["world"] for r in ok}):
        rs = [r for r in ok if r["world"] == world]
        a = [r for r in rs if r["method"] == "ma-icbf" and r["safety"] == "mpc-icbf"]
        b = [r for r in rs if r["method"] == "nn+mpc" and r["safety"] == "nn+mpc"]
        if not (a and b):  # the same policy under both filter modes (e.g. nominal and nominal[safety=nn+mpc])
            by_policy: dict = {}
            for r in rs:
                by_policy.setdefault((r.get("policy_name"), r.get("policy_kwargs", "")), {}).setdefault(r["safety"], []).append(r)
            for modes in by_policy.values():
                if "mpc-icbf" in modes and "nn+mpc" in modes:
                    a, b = modes["mpc-icbf"], modes["nn+mpc"]
                    break
        if not (a and b):
            continue
        common = sorted({int(r["n_agents"]) for r in a} & {int(r["n_agents"]) for r in b})
        if not common:
            continue
        n = common[-1]
        pairs.append((world, n, [r for r in a if int(r["n_agents"]) == n], [r for r in b if int(r["n_agents"]) == n]))
    panels = []  # only the pairs whose per-step times are on disk (a journal copied without step_ms/ has none)
    for world, n, ra, rb in pairs:
        series = []
        for rs, colour in ((ra, "tab:blue"), (rb, "tab:orange")):
            ms = [np.load(p) for p in (out / "step_ms" / f"{_cell_of_row(r).slug}.npy" for r in rs) if p.exists()]
            if ms:
                series.append((rs[0], np.concatenate(ms) / n, colour))
        if series:
            panels.append((world, n, series))
    if not panels:
        return None
    fig, axes = plt.subplots(1, len(panels), figsize=(4.6 * len(panels), 3.6), squeeze=False)
    for ax, (world, n, series) in zip(axes[0], panels):
        allv = np.concatenate([v for _, v, _ in series])
        allv = allv[allv > 0]
        bins = np.logspace(np.log10(allv.min()), np.log10(allv.max() * 1.0001), 40) if len(allv) else 40
        for r0, v, colour in series:
            ax.hist(v, bins=bins, alpha=0.6, color=colour,
                    label=f"{r0['method']} ({r0['safety']}): median {np.median(v):.3g} ms, {len(v)} steps")
        ax.set_xscale("log")
        ax.xaxis.set_minor_formatter(matplotlib.ticker.NullFormatter())
        ax.set_xlabel("controller time per agent per step (ms)")
        ax.set_ylabel("steps")
        ax.set_title(f"{world}, N={n}")
        ax.legend(fontsize=7)
    fig.suptitle("MPC-ICBF vs NN+MPC filter: controller time per step", fontsize=10)
    fig.tight_layout()
    path = out / "compare_time_hist.png"
    _save_fig(fig, path)
    plt.close(fig)
    return path


def _cell_of_row(r: dict) -> Cell:
    steps = r.get("episode_steps")
    steps = None if steps in (None, "", "default") else int(steps)
    return Cell(r["method"], r["world"], int(r["n_agents"]), int(r["seed"]), r["filter"], steps)


def write_outputs(out: Path, rows: list[dict], grid: Grid, *, wall_s: float | None = None, figures: bool = True,
                  command: str | None = None, log: Callable[[str], None] = print) -> None:
    out = Path(out)
    atomic_write_text(out / "results.csv", rows_to_csv(rows))
    atomic_write_text(out / "results.json",
                      json.dumps([{k: _clean(v) for k, v in r.items()} for r in rows], indent=1,
                                 default=_json_default, allow_nan=False) + "\n")
    md = summary_markdown(rows, grid, wall_s, command)
    atomic_write_text(out / "summary.md", md + "\n")
    written = write_figures(out, rows, grid) if figures else []
    log(md)
    log(f"\nwrote {out / 'results.csv'}, {out / 'results.json'}, {out / 'summary.md'}"
        + (f" and {len(written)} figures ({', '.join(p.name for p in written)})" if written else ""))


def write_gif(out: Path, cell: Cell, max_frames: int = 200, log: Callable[[str], None] = print) -> Path | None:
    """Re-run one cell with frames (the same episode: same seed) and write ``OUT/gif_<cell>.gif``."""
    from .render import write_gif as _write_gif

    steps = cell.steps if cell.steps is not None else _default_steps(cell.world, cell.n_agents)
    rec = run_cell(cell, frame_every=max(1, steps // max_frames))
    if rec["row"]["status"] != "ok":
        log(f"GIF cell {cell.key} failed: {rec['row']['error']}")
        return None
    path = out / f"gif_{cell.slug}.gif"
    tmp = out / f".gif_{cell.slug}.tmp.gif"
    _write_gif(rec["frames"], tmp, fps=10)
    os.replace(tmp, path)
    log(f"wrote {path} ({len(rec['frames'])} frames)")
    return path


# --------------------------------------------------------------------------- CLI
def _agent_list(text: str) -> tuple:
    """'4,16,64' or '4..1024' (powers of two from 4 to 1024) or a mix: '4..64,100'."""
    out = []
    for part in text.split(","):
        part = part.strip()
        if not part:
            continue
        if ".." in part:
            a, _, b = part.partition("..")
            lo, hi = positive_int(a), positive_int(b)
            if hi < lo:
                raise argparse.ArgumentTypeError(f"range {part!r} runs backwards")
            v = lo
            while v <= hi:
                out.append(v)
                v *= 2
        else:
            out.append(positive_int(part))
    if not out:
        raise argparse.ArgumentTypeError("expected agent counts such as 4,16,64 or 4..1024")
    return tuple(dict.fromkeys(out))


def _agent_list_plain(text: str) -> tuple:
    out = tuple(positive_int(t.strip()) for t in text.split(",") if t.strip())
    if not out:
        raise argparse.ArgumentTypeError("expected auto, off or a list of positive integers such as 4,8,16")
    return out


def _split_top(text: str) -> list[str]:
    """Split on commas outside [...] (method options hold commas)."""
    parts, depth, cur = [], 0, ""
    for ch in text:
        if ch == "[":
            depth += 1
        elif ch == "]":
            depth -= 1
        if ch == "," and depth == 0:
            parts.append(cur)
            cur = ""
        else:
            cur += ch
    parts.append(cur)
    return [p.strip() for p in parts if p.strip()]


def _world_list(text: str) -> tuple:
    out = tuple(dict.fromkeys(_split_top(text)))
    bad = [w for w in out if w not in DEFAULT_WORLDS]
    if bad or not out:
        raise argparse.ArgumentTypeError(f"unknown world {', '.join(bad) or repr(text)}; choose from {','.join(DEFAULT_WORLDS)}")
    return out


def _filter_list(text: str) -> tuple:
    out = tuple(dict.fromkeys(_split_top(text)))
    if not out or any(f not in ("on", "off") for f in out):
        raise argparse.ArgumentTypeError(f"--filter takes on, off or on,off; got {text!r}")
    return out


def _gif_cell(text: str) -> tuple:
    parts = text.split("/")
    if len(parts) != 5:
        raise argparse.ArgumentTypeError(f"--gif takes METHOD/WORLD/N/SEED/on|off (e.g. nominal/maze/64/0/on), got {text!r}")
    method, world, n, seed, f = parts
    if world not in DEFAULT_WORLDS:
        raise argparse.ArgumentTypeError(f"--gif: unknown world {world!r}; choose from {','.join(DEFAULT_WORLDS)}")
    if f not in ("on", "off"):
        raise argparse.ArgumentTypeError(f"--gif: the filter is on or off, got {f!r}")
    return method, world, positive_int(n), non_negative_int(seed), f


def _register_pair(text: str) -> tuple:
    name, eq, path = text.partition("=")
    if not eq or not name.strip() or not _IMPORT_PATH_RE.match(path.strip()):
        raise argparse.ArgumentTypeError(f"--register takes NAME=package.module:factory, got {text!r}")
    return name.strip(), path.strip()


def _runtime_env(text: str) -> dict:
    try:
        v = json.loads(text)
    except ValueError as err:
        raise argparse.ArgumentTypeError(f"--ray-runtime-env must be a JSON object: {err}") from None
    if not isinstance(v, dict):
        raise argparse.ArgumentTypeError("--ray-runtime-env must be a JSON object")
    return v


# the --quick grid: every method, every world, a small and a middle size, 2 seeds, both filter
# settings, short episodes (collision and constraint figures are meaningful; reach is not)
QUICK = dict(agents=(8, 32), seeds=2, steps=300)


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="compare_baselines.py",
        description="Every method x world x agent count x seed x safety filter on/off, from the shipped "
                    "checkpoints; tidy CSV/JSON, the paper's figures, a Markdown summary. Resumable.")
    p.add_argument("--methods", type=_split_top, default=None,
                   help=f"comma list (default: {','.join(DEFAULT_METHODS)}); NAME[key=value,...] passes options "
                        "(ma-icbf[m=4]; safety=nn+mpc picks the filter mode); a registered name or package.module:factory")
    p.add_argument("--worlds", type=_world_list, default=None, help=f"comma list (default: {','.join(DEFAULT_WORLDS)})")
    p.add_argument("--agents", type=_agent_list, default=None, help="agent counts: 4,16,64 or 4..1024 (powers of two; default 4..1024)")
    p.add_argument("--seeds", type=positive_int, default=None, help="number of seeds per cell (default 5)")
    p.add_argument("--first-seed", type=non_negative_int, default=0, help="seeds are first-seed .. first-seed+seeds-1")
    p.add_argument("--filter", type=_filter_list, default=None, help="on, off or on,off (default on,off)")
    p.add_argument("--episode-steps", type=positive_int, default=None,
                   help="steps per episode (default: the env's max_steps, 4 x side / (v_max dt))")
    p.add_argument("--quick", action="store_true",
                   help=f"a small grid (~5 min on 2 cores): every method and world, N={','.join(map(str, QUICK['agents']))}, "
                        f"{QUICK['seeds']} seeds, {QUICK['steps']} steps, filter on,off, 2 workers; options given override it")
    p.add_argument("--out", type=Path, default=Path("compare_out"), help="output folder (resumes from its cells.jsonl)")
    p.add_argument("--workers", type=positive_int, default=None, help="parallel cells (default 1; --quick: 2)")
    p.add_argument("--backend", choices=["local", "ray"], default="local", help="local processes or Ray tasks")
    p.add_argument("--address", default=None,
                   help="Ray cluster: 'auto' (the cluster of this node) or ray://HOST:10001; default: a local Ray instance")
    p.add_argument("--ray-runtime-env", type=_runtime_env, default=None,
                   help='Ray runtime_env JSON for the workers, e.g. \'{"pip": ["maicbf_env[learn] @ file:///shared/x.whl"]}\'')
    p.add_argument("--register", type=_register_pair, action="append", default=[],
                   help="NAME=package.module:factory: a method by name (repeatable)")
    p.add_argument("--gif", type=_gif_cell, default=None, help="also write a GIF of one cell: METHOD/WORLD/N/SEED/on|off")
    p.add_argument("--generalization", default="auto",
                   help="ma-icbf trained-with-m checkpoints for the generalization table (maze, filter on, N >= 256): "
                        "auto (4,8,16 where they load), off, or a list such as 4,8,16")
    p.add_argument("--keep-errors", action="store_true", help="do not retry cells that failed in an earlier run")
    p.add_argument("--no-figures", action="store_true")
    p.add_argument("--no-progress", action="store_true")
    p.add_argument("--dry-run", action="store_true", help="list the cells and exit")
    return p


def grid_from_args(args) -> Grid:
    quick = args.quick
    methods = tuple(args.methods) if args.methods else DEFAULT_METHODS
    worlds = args.worlds or DEFAULT_WORLDS
    agents = args.agents or (QUICK["agents"] if quick else DEFAULT_AGENTS)
    n_seeds = args.seeds or (QUICK["seeds"] if quick else 5)
    steps = args.episode_steps or (QUICK["steps"] if quick else None)
    grid = Grid(methods=methods, worlds=tuple(worlds), agents=tuple(agents),
                seeds=tuple(range(args.first_seed, args.first_seed + n_seeds)), filters=tuple(args.filter or ("on", "off")),
                steps=steps, registered=dict(args.register))
    gen = args.generalization
    wanted = "ma-icbf" in methods and "maze" in grid.worlds and "on" in grid.filters and max(grid.agents) >= 256
    if gen == "off" or not wanted:
        return grid
    if gen == "auto":
        found, why = probe_generalization((4, 8, 16))
        grid.generalization = tuple(found)
        if why:
            grid.notes = (f"Generalization table: {why}",)
    else:
        grid.generalization = gen
    return grid


def probe_generalization(ms: Iterable[int]) -> tuple[list[int], str]:
    """Which ``ma-icbf[m=M]`` checkpoints load here (imports torch: only when ma-icbf is asked for)."""
    from .policies import make

    found, errors = [], []
    for m in ms:
        try:
            make("ma-icbf", None, world="maze", m=int(m))
            found.append(int(m))
        except Exception as err:
            errors.append(f"m={m}: {type(err).__name__}: {err}")
    why = "" if not errors else ("not run for " + "; ".join(e[:200] for e in errors))
    return found, why


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if args.address and args.backend != "ray":
        parser.error("--address needs --backend ray")
    if args.ray_runtime_env and args.backend != "ray":
        parser.error("--ray-runtime-env needs --backend ray")
    if args.generalization not in ("auto", "off"):
        try:
            args.generalization = _agent_list_plain(args.generalization)
        except argparse.ArgumentTypeError as err:
            parser.error(f"argument --generalization: {err}")
    grid = grid_from_args(args)
    try:
        specs = grid.specs()
    except ValueError as err:
        parser.error(str(err))
    if len({s.label for s in specs}) != len(specs):
        parser.error("--methods lists a method twice")
    workers = args.workers or (2 if args.quick else 1)
    cells = grid.cells()
    if args.dry_run:
        for c in cells:
            print(c.key)
        print(f"{len(cells)} cells")
        return 0
    command = "python examples/compare_baselines.py " + " ".join(sys.argv[1:] if argv is None else argv)
    rows = run_sweep(grid, args.out, backend=args.backend, workers=workers, address=args.address,
                     runtime_env=args.ray_runtime_env, progress=not args.no_progress,
                     retry_errors=not args.keep_errors, command=command.strip(), figures=not args.no_figures)
    if args.gif:
        method, world, n, seed, f = args.gif
        spec = parse_method(method, grid.registered)
        write_gif(args.out, Cell(spec.label, world, n, seed, f, grid.steps, spec.policy, spec.filter_mode,
                                 tuple(sorted(spec.kwargs.items())), spec.learned))
    n_err = sum(r.get("status") != "ok" for r in rows)
    return 0 if rows and n_err < len(rows) else 1
