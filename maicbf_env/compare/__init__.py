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

The modules: ``grid`` (method specs, cells, the grid), ``cell`` (``run_cell``), ``journal``,
``backends`` (local, ray), ``sweep`` (``run_sweep``, ``write_outputs``), ``report`` (CSV, Markdown,
the headline table), ``paper`` (the paper's reported numbers), ``figures``, ``page`` (the results page
and the README's results block, from a sweep's folder: ``--report``) and ``cli`` (``maicbf compare``
and the example script).  The
backends call ``maicbf_env.compare.cell.run_cell`` when each cell runs (patch it there in a test).
"""

from .cell import ID_COLS, METRIC_COLS, TIMING_COLS, run_cell
from .cli import QUICK, build_parser, grid_from_args, main, probe_generalization
from .figures import FIGURES, write_figures
from .grid import (
    CHECKPOINT_WORLD,
    DEFAULT_AGENTS,
    DEFAULT_METHODS,
    DEFAULT_WORLDS,
    FILTER_MODES,
    LEARNED,
    METHODS,
    Cell,
    Grid,
    MethodSpec,
    parse_method,
)
from .journal import append_line, read_journal
from .page import load_run, results_page, write_report
from .paper import PAPER, PAPER_GENERALIZATION, PAPER_NOTE, PAPER_TIME_BARS
from .report import (
    HEADLINE,
    TABLE_METRICS,
    generalization_markdown,
    grid_of_rows,
    headline_markdown,
    headline_values,
    rows_from_csv,
    rows_to_csv,
    summary_markdown,
)
from .sweep import run_sweep, write_gif, write_outputs

__all__ = [
    "METHODS",
    "DEFAULT_METHODS",
    "DEFAULT_WORLDS",
    "DEFAULT_AGENTS",
    "FILTER_MODES",
    "LEARNED",
    "CHECKPOINT_WORLD",
    "MethodSpec",
    "Cell",
    "Grid",
    "parse_method",
    "run_cell",
    "ID_COLS",
    "METRIC_COLS",
    "TIMING_COLS",
    "run_sweep",
    "read_journal",
    "append_line",
    "write_outputs",
    "write_gif",
    "rows_to_csv",
    "summary_markdown",
    "generalization_markdown",
    "TABLE_METRICS",
    "PAPER",
    "PAPER_NOTE",
    "FIGURES",
    "PAPER_GENERALIZATION",
    "PAPER_TIME_BARS",
    "HEADLINE",
    "headline_values",
    "headline_markdown",
    "rows_from_csv",
    "grid_of_rows",
    "load_run",
    "results_page",
    "write_report",
    "write_figures",
    "QUICK",
    "build_parser",
    "grid_from_args",
    "probe_generalization",
    "main",
]
