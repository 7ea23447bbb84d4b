"""The tidy outputs of a sweep: the CSV (and the rows read back from it), and the Markdown summary:
the headline table, a table per world and metric with the paper's reported numbers beside ours
(``paper.PAPER``), and the generalization table."""

from __future__ import annotations

import csv
import io
import math
import re

import numpy as np

from .cell import ID_COLS, METRIC_COLS
from .grid import DEFAULT_WORLDS, Grid
from .paper import PAPER, PAPER_GENERALIZATION, PAPER_NOTE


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
    "controller_ms_per_agent": (
        "Controller time per agent per step (ms; policy + filter, median over steps)",
        max,
        "{:.3g}",
    ),
    "mpc_icbf_triggers": ("MPC-ICBF triggers (agent-steps)", max, "{:.0f}"),
}


def _groups(rows: list[dict]):
    """(world, method, filter, safety) -> {N: [ok rows]}."""
    g: dict = {}
    for r in rows:
        if r.get("status") != "ok":
            continue
        g.setdefault((r["world"], r["method"], r["filter"], r["safety"]), {}).setdefault(int(r["n_agents"]), []).append(
            r
        )
    return g


def _skipped(grid: Grid) -> list[str]:
    """``grid.skipped()``, or nothing when a method's name does not resolve here (a grid read back
    from a CSV may name a policy registered only in the run that wrote it)."""
    try:
        return list(grid.skipped())
    except ValueError:
        return []


def summary_markdown(rows: list[dict], grid: Grid, wall_s: float | None = None, command: str | None = None) -> str:
    ok = [r for r in rows if r.get("status") == "ok"]
    errors = [r for r in rows if r.get("status") != "ok"]
    seeds = sorted({int(r["seed"]) for r in ok})
    lines = ["# Comparison of methods", ""]
    if command:
        lines += [f"Command: `{command}`", ""]
    steps = "the env's default (4 x side / (v_max dt))" if grid.steps is None else f"{grid.steps}"
    if grid.until_arrived:
        steps += ", each cell ending once every agent has arrived"
    lines += [
        f"{len(rows)} cells ({len(ok)} ok, {len(errors)} failed); episode steps: {steps}; "
        f"entries are **mean (worst)** over the seeds {seeds} ({len(seeds)} seed{'s' if len(seeds) != 1 else ''}; "
        f"fewer where a cell failed, n given as `/k`)." + (f" Sweep wall time: {wall_s:.0f} s." if wall_s else ""),
        "Filter `on` = the method's actions through `ICBFSafetyWrapper` (mode in the `safety` column), "
        "`off` = the bare method.",
        "",
    ]
    skipped = _skipped(grid)
    for s in skipped + list(grid.notes):
        lines += [f"- {s}"]
    if skipped or grid.notes:
        lines.append("")
    head = headline_markdown(rows, grid)
    if head:
        lines += [
            "## Headline: every world and N",
            "",
            "Per method, filter on | off: **mean (worst)** over every cell (every world, N and seed).",
            "",
        ]
        lines += head + [""]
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
            lines += [
                f"### {title}",
                "",
                "| method | filter | " + " | ".join(f"N={n}" for n in ns) + " |",
                "|---|---|" + "---|" * len(ns),
            ]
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
    """The paper's generalization table: ma-icbf trained with m agents (``ma-icbf[m=M]``), tested with
    n, filter on, mean over seeds; a row per m and pipeline: the MPC-ICBF filter's triggers and the
    deadlocks; where ``ma-icbf[m=M,safety=paper+backstop]`` ran, the paper's own trigger (a collision
    anticipated by rolling the network forward), the sound filter's triggers behind it and the
    deadlocks; and the paper's reported triggers / deadlocks (maze)."""
    pat = re.compile(r"^ma-icbf\[(?:.*,)?m=(\d+)(?:,.*)?\]$")
    sel = [r for r in rows if r.get("status") == "ok" and r.get("filter") == "on" and pat.match(str(r["method"]))]
    if not sel:
        return []
    kinds = (
        ("mpc-icbf", "MA-ICBF + MPC-ICBF filter: triggers / deadlocks", ("mpc_icbf_triggers", "deadlocks")),
        (
            "paper+backstop",
            "the paper's pipeline + the filter: paper triggers / filter triggers / deadlocks",
            ("filter_paper_triggers", "mpc_icbf_triggers", "deadlocks"),
        ),
    )
    lines = []
    for world in sorted({r["world"] for r in sel}):
        rs = [r for r in sel if r["world"] == world]
        ms = sorted({int(pat.match(r["method"]).group(1)) for r in rs})
        ns = sorted({int(r["n_agents"]) for r in rs})
        lines += [
            f"## Generalization (`{world}`, trained with m agents, tested with n), mean over seeds",
            "",
            "| m | pipeline | " + " | ".join(f"n={n}" for n in ns) + " |",
            "|---|---|" + "---|" * len(ns),
        ]
        for m in ms:
            for safety, title, cols in kinds:
                cells, any_run = [], False
                for n in ns:
                    v = [
                        r
                        for r in rs
                        if int(pat.match(r["method"]).group(1)) == m
                        and int(r["n_agents"]) == n
                        and r.get("safety") == safety
                    ]
                    any_run = any_run or bool(v)
                    cells.append(
                        "-"
                        if not v
                        else " / ".join(
                            (
                                f"{np.mean([_num(r.get(c)) for r in v]):.1f}"
                                if c == "deadlocks"
                                else f"{np.mean([_num(r.get(c)) for r in v]):.0f}"
                            )
                            for c in cols
                        )
                    )
                if any_run:
                    lines.append(f"| {m} | {title} | " + " | ".join(cells) + " |")
            reported = PAPER_GENERALIZATION.get(m, {}) if world == "maze" else {}
            if any(n in reported for n in ns):
                lines.append(
                    f"| {m} | paper (reported): triggers / deadlocks | "
                    + " | ".join("-" if n not in reported else "{} / {}".format(*reported[n]) for n in ns)
                    + " |"
                )
        lines.append("")
    return lines


# --------------------------------------------------------------------------- the headline table
# metric -> (column title, worst over cells, format of the mean, format of the worst)
HEADLINE = {
    "collision_avoidance_pct": ("collision-free %", min, "{:.1f}", "{:.1f}"),
    "input_violations": ("input violations", max, "{:.1f}", "{:.0f}"),
    "deadlocks": ("deadlocks", max, "{:.1f}", "{:.0f}"),
    "reach_rate": ("reach rate", min, "{:.2f}", "{:.2f}"),
}


def headline_values(rows: list[dict]) -> dict:
    """(method, "on" | "off") -> {"cells": k, metric: (mean, worst)} over the ok cells of every world
    and N (the numbers of the headline table)."""
    out: dict = {}
    for r in rows:
        if r.get("status") == "ok":
            out.setdefault((r["method"], r["filter"]), []).append(r)
    table = {}
    for key, rs in out.items():
        entry: dict = {"cells": len(rs)}
        for metric, (_, worst, _, _) in HEADLINE.items():
            vals = [v for v in (_num(r.get(metric)) for r in rs) if not math.isnan(v)]
            entry[metric] = (float(np.mean(vals)), float(worst(vals))) if vals else None
        table[key] = entry
    return table


def headline_markdown(rows: list[dict], grid: Grid) -> list[str]:
    """A row per method, filter on | off side by side: **mean (worst)** over every cell of the grid
    (every world and N, every seed)."""
    table = headline_values(rows)
    if not table:
        return []
    labels = [m for m in grid.methods if any(k[0] == m for k in table)]
    labels += sorted({k[0] for k in table} - set(labels))
    head = "| method | cells on / off | " + " | ".join(f"{t}, on | off" for t, *_ in HEADLINE.values()) + " |"
    lines = [head, "|---|---|" + "---|---|" * len(HEADLINE)]
    for m in labels:
        on, off = table.get((m, "on")), table.get((m, "off"))
        cells = [f"{on['cells'] if on else 0} / {off['cells'] if off else 0}"]
        for metric, (_, _, fmt_mean, fmt_worst) in HEADLINE.items():
            for e in (on, off):
                v = None if e is None else e[metric]
                cells.append("-" if v is None else f"{fmt_mean.format(v[0])} ({fmt_worst.format(v[1])})")
        lines.append(f"| {m} | " + " | ".join(cells) + " |")
    return lines


# --------------------------------------------------------------------------- rows and grid from a CSV
def rows_from_csv(text: str) -> list[dict]:
    """The rows of ``results.csv`` (strings; the tables read them with ``float``).  Empty cells of
    columns a row does not have are dropped, as if the row never had them."""
    return [
        {k: v for k, v in r.items() if v != ""} | {"error": r.get("error", "")}
        for r in csv.DictReader(io.StringIO(text))
    ]


def grid_of_rows(rows: list[dict]) -> Grid:
    """The grid a CSV was written by, as far as the rows say (methods in the order they first
    appear; ``ma-icbf[m=M...]`` labels only in filtered maze cells of N >= 256 are the
    generalization's)."""
    pat = re.compile(r"^ma-icbf\[(?:.*,)?m=(\d+)(?:,.*)?\]$")
    labels = list(dict.fromkeys(r["method"] for r in rows))
    gen = [
        m
        for m in labels
        if pat.match(m)
        and all(
            r["world"] == "maze" and r["filter"] == "on" and int(r["n_agents"]) >= 256 for r in rows if r["method"] == m
        )
    ]
    worlds = {r["world"] for r in rows}
    steps = {str(r.get("episode_steps", "default")) for r in rows}
    return Grid(
        methods=tuple(m for m in labels if m not in gen),
        worlds=tuple(w for w in DEFAULT_WORLDS if w in worlds) + tuple(sorted(worlds - set(DEFAULT_WORLDS))),
        agents=tuple(sorted({int(r["n_agents"]) for r in rows})),
        seeds=tuple(sorted({int(r["seed"]) for r in rows})),
        filters=tuple(f for f in ("on", "off") if any(r["filter"] == f for r in rows)),
        steps=int(next(iter(steps))) if len(steps) == 1 and steps != {"default"} else None,
        generalization=tuple(sorted({int(pat.match(m).group(1)) for m in gen})),
    )
