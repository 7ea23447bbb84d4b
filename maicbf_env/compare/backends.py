"""Where the cells run: ``local`` (in this process or spawned worker processes) or ``ray`` (Ray
tasks), each calling ``on_done(cell, record)`` as cells finish; and the progress bar."""

from __future__ import annotations

import sys
from typing import Callable

from . import cell as _cell
from .cell import crash_record
from .grid import Cell


# --------------------------------------------------------------------------- backends
class Progress:
    """A tqdm bar over the grid weighted by cell cost (so its ETA means something)."""

    def __init__(self, cells: list[Cell], enabled: bool, n_done: int, n_total: int):
        self.total_cells, self.done_cells = n_total, n_done
        self.bar = None
        if enabled and cells:
            from tqdm import tqdm

            # the bar counts estimated work (cells differ 100-fold in cost), so its ETA means something
            self.bar = tqdm(
                total=sum(c.cost for c in cells),
                file=sys.stderr,
                dynamic_ncols=True,
                smoothing=0.05,
                bar_format="{desc} {percentage:3.0f}%|{bar}| [{elapsed}<{remaining}]{postfix}",
            )
            self._desc()

    def _desc(self):
        if self.bar is not None:
            self.bar.set_description_str(f"cells {self.done_cells}/{self.total_cells}")

    def update(self, cell: Cell, row: dict):
        self.done_cells += 1
        if self.bar is not None:
            self.bar.update(cell.cost)
            self._desc()
            tag = (
                "ERROR"
                if row.get("status") == "error"
                else f"{row.get('collision_avoidance_pct', float('nan')):.0f}% safe"
            )
            self.bar.set_postfix_str(
                f"{cell.method} {cell.world} N={cell.n_agents} s{cell.seed} {cell.filter}: {tag}", refresh=True
            )

    def close(self):
        if self.bar is not None:
            self.bar.close()


def run_local(cells: list[Cell], workers: int, on_done: Callable[[Cell, dict], None], batch_agents: int = 0) -> None:
    """``batch_agents`` > 0: cells of at most that many agents that differ only in consecutive seeds
    run as one ``vector_env`` batch (``cell.run_cells``)."""
    if batch_agents > 0:
        jobs = _cell.group_cells(cells, batch_agents)
        if workers <= 1 or len(jobs) <= 1:
            for job in jobs:
                for c, rec in zip(job, _cell.run_cells(job)):
                    on_done(c, rec)
            return
        return _run_pool(jobs, workers, on_done)
    if workers <= 1 or len(cells) <= 1:
        for c in cells:
            on_done(c, _cell.run_cell(c))
        return
    return _run_pool([[c] for c in cells], workers, on_done)


def _run_pool(jobs: list[list[Cell]], workers: int, on_done: Callable[[Cell, dict], None]) -> None:
    import multiprocessing as mp
    from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait

    # spawn: a clean interpreter per worker (no forked torch / BLAS thread state)
    pool = ProcessPoolExecutor(max_workers=workers, mp_context=mp.get_context("spawn"))
    try:
        # a bounded window of submissions, in the grid's order, so that cheap cells finish first
        queue = list(jobs)
        running = {}
        while queue or running:
            while queue and len(running) < 2 * workers:
                job = queue.pop(0)
                if len(job) == 1:
                    running[pool.submit(_cell.run_cell, job[0].as_dict())] = job
                else:
                    running[pool.submit(_cell.run_cells, [c.as_dict() for c in job])] = job
            finished, _ = wait(running, return_when=FIRST_COMPLETED)
            for fut in finished:
                job = running.pop(fut)
                try:
                    recs = fut.result()
                    recs = [recs] if isinstance(recs, dict) else recs
                except Exception as err:  # the worker itself died (out of memory, killed)
                    recs = [crash_record(c, err) for c in job]
                for c, rec in zip(job, recs):
                    on_done(c, rec)
    except BaseException:
        pool.shutdown(wait=False, cancel_futures=True)
        raise
    pool.shutdown(wait=True)


def run_ray(
    cells: list[Cell],
    workers: int,
    address: str | None,
    runtime_env: dict | None,
    on_done: Callable[[Cell, dict], None],
) -> None:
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
        task = ray.remote(num_cpus=1, max_retries=1)(_cell.run_cell)
        refs = {task.remote(c.as_dict()): c for c in cells}
        while refs:
            ready, _ = ray.wait(list(refs), num_returns=1)
            for ref in ready:
                c = refs.pop(ref)
                try:
                    rec = ray.get(ref)
                except Exception as err:  # worker crash, node lost
                    rec = crash_record(c, err)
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
