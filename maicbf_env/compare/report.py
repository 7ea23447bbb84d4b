"""The tidy outputs of a sweep: the CSV, and the Markdown summary with the paper's reported numbers
beside ours (``PAPER``) and the generalization table."""

from __future__ import annotations

import csv
import io
import math
import re

import numpy as np

from .cell import ID_COLS, METRIC_COLS
from .grid import Grid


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
