"""The sweep: run a grid's unfinished cells on a backend, journal each, write every output."""

from __future__ import annotations

import io
import json
import os
import platform
import sys
import time
from dataclasses import asdict
from pathlib import Path
from typing import Callable

import numpy as np

from ..io import atomic_write_bytes, atomic_write_text
from . import cell as _cell
from .backends import Progress, run_local, run_ray
from .figures import write_figures
from .grid import Cell, Grid, _default_steps
from .journal import _clean, _end_torn_line, _json_default, _record_line, append_line, read_journal
from .report import rows_to_csv, summary_markdown


def _versions() -> dict:
    out = {
        "python": platform.python_version(),
        "platform": platform.platform(),
        "machine": platform.machine(),
        "cpus": os.cpu_count(),
    }
    for mod in ("numpy", "scipy", "gymnasium", "pettingzoo", "torch", "ray"):
        m = sys.modules.get(mod)
        if m is not None:
            out[mod] = getattr(m, "__version__", "?")
    try:
        import subprocess

        out["git_commit"] = (
            subprocess.run(
                ["git", "rev-parse", "HEAD"],
                capture_output=True,
                text=True,
                cwd=Path(__file__).resolve().parent,
                timeout=5,
            ).stdout.strip()
            or None
        )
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


def _stale_checkpoints(cells: list, done: dict, finished: set) -> set:
    """Keys of finished learned cells whose checkpoint fingerprint (``cell.checkpoint_sha256``) is not
    the current one, a record without one included."""
    from .cell import checkpoint_sha256

    current: dict = {}
    stale = set()
    for c in cells:
        if c.learned and c.key in finished:
            ident = (c.policy, c.world, c.policy_kwargs)
            if ident not in current:
                current[ident] = checkpoint_sha256(c)
            if done[c.key]["row"].get("checkpoint_sha256") != current[ident]:
                stale.add(c.key)
    return stale


def run_sweep(
    grid: Grid,
    out: str | os.PathLike,
    *,
    backend: str = "local",
    workers: int = 1,
    address: str | None = None,
    runtime_env: dict | None = None,
    progress: bool = True,
    retry_errors: bool = True,
    command: str | None = None,
    figures: bool = True,
    log: Callable[[str], None] = print,
    batch_agents: int = 0,
) -> list[dict]:
    """Run the grid's unfinished cells and write every output; returns the rows (grid order).
    ``batch_agents`` > 0 (local backend): cells of at most that many agents that differ only in
    consecutive seeds run as the scenes of one ``vector_env`` batch."""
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
    stale = _stale_checkpoints(cells, done, finished)
    finished -= stale
    pending = [c for c in cells if c.key not in finished]
    if stale:
        log(f"{len(stale)} finished cells ran with checkpoints that have changed since: they run again")
    log(
        f"{len(cells)} cells: {len(finished)} finished in {journal}, {len(pending)} to run "
        f"({backend} backend, {workers} worker{'s' if workers != 1 else ''})"
    )
    # provenance: every run into this folder (a resumed sweep's rows may come from several commits)
    runs = []
    try:
        runs = list(json.loads((out / "config.json").read_text()).get("runs", []))
    except (OSError, ValueError, AttributeError):
        pass
    runs.append(
        dict(
            started=time.strftime("%Y-%m-%d %H:%M:%S %Z"),
            command=command,
            backend=backend,
            workers=workers,
            address=address,
            cells_to_run=len(pending),
            versions=_versions(),
        )
    )
    config = dict(
        grid={k: (list(v) if isinstance(v, tuple) else v) for k, v in asdict(grid).items()},
        skipped=grid.skipped(),
        runs=runs,
    )
    atomic_write_text(out / "config.json", json.dumps(config, indent=2, default=_json_default) + "\n")
    bar = Progress(pending, progress, len(finished), len(cells))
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
                f"cell {cell.key} failed: {rec['row']['error']} (further failures of {cell.method}: see the summary)"
            )

    try:
        if backend == "local":
            run_local(pending, workers, on_done, batch_agents=batch_agents)
        else:
            run_ray(pending, workers, address, runtime_env, on_done)
    finally:
        bar.close()
    wall = time.perf_counter() - t0
    runs[-1].update(wall_s=round(wall, 1), cells_run=len(pending))  # the report's compute time
    atomic_write_text(out / "config.json", json.dumps(config, indent=2, default=_json_default) + "\n")
    rows = [done[c.key]["row"] for c in cells if c.key in done]
    write_outputs(out, rows, grid, wall_s=wall, figures=figures, command=command, log=log)
    return rows


def write_outputs(
    out: Path,
    rows: list[dict],
    grid: Grid,
    *,
    wall_s: float | None = None,
    figures: bool = True,
    command: str | None = None,
    log: Callable[[str], None] = print,
) -> None:
    out = Path(out)
    atomic_write_text(out / "results.csv", rows_to_csv(rows))
    atomic_write_text(
        out / "results.json",
        json.dumps(
            [{k: _clean(v) for k, v in r.items()} for r in rows], indent=1, default=_json_default, allow_nan=False
        )
        + "\n",
    )
    md = summary_markdown(rows, grid, wall_s, command)
    atomic_write_text(out / "summary.md", md + "\n")
    written = write_figures(out, rows, grid) if figures else []
    log(md)
    log(
        f"\nwrote {out / 'results.csv'}, {out / 'results.json'}, {out / 'summary.md'}"
        + (f" and {len(written)} figures ({', '.join(p.name for p in written)})" if written else "")
    )


def write_gif(out: Path, cell: Cell, max_frames: int = 200, log: Callable[[str], None] = print) -> Path | None:
    """Re-run one cell with frames (the same episode: same seed) and write ``OUT/gif_<cell>.gif``."""
    from ..render import write_gif as _write_gif

    steps = cell.steps if cell.steps is not None else _default_steps(cell.world, cell.n_agents)
    rec = _cell.run_cell(cell, frame_every=max(1, steps // max_frames))
    if rec["row"]["status"] != "ok":
        log(f"GIF cell {cell.key} failed: {rec['row']['error']}")
        return None
    path = out / f"gif_{cell.slug}.gif"
    tmp = out / f".gif_{cell.slug}.tmp.gif"
    _write_gif(rec["frames"], tmp, fps=10)
    os.replace(tmp, path)
    log(f"wrote {path} ({len(rec['frames'])} frames)")
    return path
