"""``maicbf compare`` / ``python examples/compare_baselines.py``: the options of a sweep."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Iterable

from ..argtypes import non_negative_int, positive_int
from .grid import (
    _IMPORT_PATH_RE,
    DEFAULT_AGENTS,
    DEFAULT_METHODS,
    DEFAULT_WORLDS,
    PROTOCOL_METHODS,
    Cell,
    Grid,
    parse_method,
)
from .sweep import run_sweep, write_gif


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
        raise argparse.ArgumentTypeError(
            f"unknown world {', '.join(bad) or repr(text)}; choose from {','.join(DEFAULT_WORLDS)}"
        )
    return out


def _filter_list(text: str) -> tuple:
    out = tuple(dict.fromkeys(_split_top(text)))
    if not out or any(f not in ("on", "off") for f in out):
        raise argparse.ArgumentTypeError(f"--filter takes on, off or on,off; got {text!r}")
    return out


def _gif_cell(text: str) -> tuple:
    parts = text.split("/")
    if len(parts) != 5:
        raise argparse.ArgumentTypeError(
            f"--gif takes METHOD/WORLD/N/SEED/on|off (e.g. nominal/maze/64/0/on), got {text!r}"
        )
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
# --protocol paper: the paper's evaluation: every method x world x N = 4..1024 x 5 seeds x filter on
# and off, at the env's default episode length, each cell ending once all its agents have arrived
PROTOCOL_OUT = Path("benchmarks/results/paper_protocol")
PROTOCOL_PAGE = Path("docs/results.md")  # the protocol's results page (and README.md's results block)


def build_parser(prog: str = "compare_baselines.py") -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog=prog,
        description="Every method x world x agent count x seed x safety filter on/off, from the shipped "
        "checkpoints; tidy CSV/JSON, the paper's figures, a Markdown summary. Resumable.",
    )
    p.add_argument(
        "--methods",
        type=_split_top,
        default=None,
        help=f"comma list (default: {','.join(DEFAULT_METHODS)}); NAME[key=value,...] passes options "
        "(ma-icbf[m=4]; safety=nn+mpc, paper or paper+backstop picks the filter mode); a registered name or package.module:factory",
    )
    p.add_argument("--worlds", type=_world_list, default=None, help=f"comma list (default: {','.join(DEFAULT_WORLDS)})")
    p.add_argument(
        "--agents",
        type=_agent_list,
        default=None,
        help="agent counts: 4,16,64 or 4..1024 (powers of two; default 4..1024)",
    )
    p.add_argument("--seeds", type=positive_int, default=None, help="number of seeds per cell (default 5)")
    p.add_argument("--first-seed", type=non_negative_int, default=0, help="seeds are first-seed .. first-seed+seeds-1")
    p.add_argument("--filter", type=_filter_list, default=None, help="on, off or on,off (default on,off)")
    p.add_argument(
        "--episode-steps",
        type=positive_int,
        default=None,
        help="steps per episode (default: the env's max_steps, 4 x side / (v_max dt))",
    )
    p.add_argument(
        "--quick",
        action="store_true",
        help=f"a small grid (~5 min on 2 cores): every method and world, N={','.join(map(str, QUICK['agents']))}, "
        f"{QUICK['seeds']} seeds, {QUICK['steps']} steps, filter on,off, 2 workers; options given override it",
    )
    p.add_argument(
        "--protocol",
        choices=["paper"],
        default=None,
        help="the paper's protocol: every method (the defaults and ma-icbf[safety=paper], the paper's own "
        "pipeline) x world x N=4..1024 x 5 seeds x filter on,off at the "
        f"default episode length, cells ending once all agents arrived, into {PROTOCOL_OUT} "
        "(resumable: run it again to continue); options given override it",
    )
    p.add_argument(
        "--until-arrived",
        action="store_true",
        help="end each cell at the first step on which every agent is at its goal",
    )
    p.add_argument(
        "--out",
        type=Path,
        default=None,
        help="output folder (resumes from its cells.jsonl; default compare_out, or the protocol's folder)",
    )
    p.add_argument("--workers", type=positive_int, default=None, help="parallel cells (default 1; --quick: 2)")
    p.add_argument("--backend", choices=["local", "ray"], default="local", help="local processes or Ray tasks")
    p.add_argument(
        "--address",
        default=None,
        help="Ray cluster: 'auto' (the cluster of this node) or ray://HOST:10001; default: a local Ray instance",
    )
    p.add_argument(
        "--ray-runtime-env",
        type=_runtime_env,
        default=None,
        help='Ray runtime_env JSON for the workers, e.g. \'{"pip": ["maicbf_env[learn] @ file:///shared/x.whl"]}\'',
    )
    p.add_argument(
        "--register",
        type=_register_pair,
        action="append",
        default=[],
        help="NAME=package.module:factory: a method by name (repeatable)",
    )
    p.add_argument(
        "--gif", type=_gif_cell, default=None, help="also write a GIF of one cell: METHOD/WORLD/N/SEED/on|off"
    )
    p.add_argument(
        "--generalization",
        default="auto",
        help="ma-icbf trained-with-m checkpoints for the generalization table (maze, filter on, N >= 256): "
        "auto (4,8,16 where they load), off, or a list such as 4,8,16",
    )
    p.add_argument("--keep-errors", action="store_true", help="do not retry cells that failed in an earlier run")
    p.add_argument("--no-figures", action="store_true")
    p.add_argument("--no-progress", action="store_true")
    p.add_argument(
        "--batch-agents",
        type=non_negative_int,
        default=32,
        help="cells of at most this many agents that differ only in their seed run as the scenes of one "
        "vector_env batch (local backend; 0: every cell alone; default 32)",
    )
    p.add_argument("--dry-run", action="store_true", help="list the cells and exit")
    p.add_argument(
        "--report",
        action="store_true",
        help="run no cell: rewrite --out's results.csv/.json, summary.md and figures from its journal "
        "(or its results.csv alone), and the results page / README block if asked for "
        f"(--protocol paper --report: {PROTOCOL_OUT} -> {PROTOCOL_PAGE})",
    )
    p.add_argument(
        "--results-page",
        type=Path,
        default=None,
        help="also write the results page (Markdown: provenance, headline table, figures, every table) "
        f"here; default with --protocol paper: {PROTOCOL_PAGE} when that folder exists",
    )
    p.add_argument(
        "--readme",
        type=Path,
        default=None,
        help="also rewrite the results block of this README (between its results-block markers); "
        "default with --protocol paper: README.md when it has the markers",
    )
    return p


def grid_from_args(args) -> Grid:
    quick = args.quick
    protocol = getattr(args, "protocol", None) == "paper"
    methods = tuple(args.methods) if args.methods else (PROTOCOL_METHODS if protocol else DEFAULT_METHODS)
    worlds = args.worlds or DEFAULT_WORLDS
    agents = args.agents or (QUICK["agents"] if quick else DEFAULT_AGENTS)
    n_seeds = args.seeds or (QUICK["seeds"] if quick else 5)
    steps = args.episode_steps or (QUICK["steps"] if quick else None)
    if quick and protocol:
        raise ValueError("--quick and --protocol paper are two different grids: pick one")
    grid = Grid(
        methods=methods,
        worlds=tuple(worlds),
        agents=tuple(agents),
        seeds=tuple(range(args.first_seed, args.first_seed + n_seeds)),
        filters=tuple(args.filter or ("on", "off")),
        steps=steps,
        registered=dict(args.register),
        until_arrived=bool(getattr(args, "until_arrived", False) or protocol),
    )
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
    from ..policies import make

    found, errors = [], []
    for m in ms:
        try:
            make("ma-icbf", None, world="maze", m=int(m))
            found.append(int(m))
        except Exception as err:
            errors.append(f"m={m}: {type(err).__name__}: {err}")
    why = "" if not errors else ("not run for " + "; ".join(e[:200] for e in errors))
    return found, why


def main(argv: list[str] | None = None, prog: str = "compare_baselines.py") -> int:
    """The sweep from the command line; ``prog`` names the command in ``--help`` and in the command
    recorded in ``config.json`` / ``summary.md`` (``maicbf compare`` passes its own)."""
    parser = build_parser(prog)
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
    if args.out is None:
        args.out = PROTOCOL_OUT if args.protocol == "paper" else Path("compare_out")
    _page_defaults(args)
    if args.report:
        return _report(args, parser, prog)
    try:
        grid = grid_from_args(args)
    except ValueError as err:
        parser.error(str(err))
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
    launcher = "maicbf compare" if prog == "maicbf compare" else "python examples/compare_baselines.py"
    command = launcher + " " + " ".join(sys.argv[1:] if argv is None else argv)
    rows = run_sweep(
        grid,
        args.out,
        backend=args.backend,
        workers=workers,
        address=args.address,
        runtime_env=args.ray_runtime_env,
        progress=not args.no_progress,
        retry_errors=not args.keep_errors,
        command=command.strip(),
        figures=not args.no_figures,
        batch_agents=args.batch_agents if args.backend == "local" else 0,
    )
    if args.gif:
        method, world, n, seed, f = args.gif
        spec = parse_method(method, grid.registered)
        write_gif(
            args.out,
            Cell(
                spec.label,
                world,
                n,
                seed,
                f,
                grid.steps,
                spec.policy,
                spec.filter_mode,
                tuple(sorted(spec.kwargs.items())),
                spec.learned,
            ),
        )
    if args.results_page or args.readme:
        from .page import write_report

        write_report(
            args.out, page=args.results_page, readme=args.readme, figures=False, command=_report_command(args, prog)
        )
    n_err = sum(r.get("status") != "ok" for r in rows)
    return 0 if rows and n_err < len(rows) else 1


def _page_defaults(args) -> None:
    """--protocol paper writes docs/results.md (where docs/ exists) and README.md's results block
    (where the README has one)."""
    if args.protocol != "paper":
        return
    if args.results_page is None and PROTOCOL_PAGE.parent.is_dir():
        args.results_page = PROTOCOL_PAGE
    if args.readme is None and Path("README.md").is_file():
        from .page import README_END

        if README_END in Path("README.md").read_text():
            args.readme = Path("README.md")


def _report_command(args, prog: str) -> str:
    """The command that writes the page, as the page names it (the same folder gives the same text)."""
    launcher = "maicbf compare" if prog == "maicbf compare" else "python examples/compare_baselines.py"
    if args.protocol == "paper" and args.out == PROTOCOL_OUT and args.results_page in (None, PROTOCOL_PAGE):
        return f"{launcher} --protocol paper --report"
    cmd = f"{launcher} --report --out {args.out.as_posix()}"
    if args.results_page:
        cmd += f" --results-page {args.results_page.as_posix()}"
    if args.readme:
        cmd += f" --readme {args.readme.as_posix()}"
    return cmd


def _report(args, parser, prog: str) -> int:
    from .page import write_report

    if args.dry_run:
        parser.error("--report runs no cell: --dry-run has nothing to list")
    try:
        write_report(
            args.out,
            page=args.results_page,
            readme=args.readme,
            figures=not args.no_figures,
            command=_report_command(args, prog),
        )
    except FileNotFoundError as err:
        what = "maicbf compare --protocol paper" if args.protocol == "paper" else "the sweep"
        parser.error(f"--report: {err} ({what} writes it)")
    except ValueError as err:
        parser.error(f"--report: {err}")
    return 0
