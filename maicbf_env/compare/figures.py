"""The paper's figures: each metric vs N (a panel per world, a line per method) and the MPC-ICBF
vs NN+MPC controller-time histogram."""

from __future__ import annotations

import dataclasses
import io
from pathlib import Path

import numpy as np

from ..io import atomic_write_bytes
from .grid import Cell, Grid
from .paper import PAPER, PAPER_TIME_BARS
from .report import _groups, _num


FIGURES = {
    "collision_avoidance_pct": ("collision avoidance %", "linear"),
    "deadlocks": ("deadlocks at the end", "symlog"),
    "input_violations": ("input-constraint violations (agents)", "symlog"),
    "controller_ms_per_agent": ("controller time per agent (ms / step)", "log"),
    "reach_rate": ("reach rate", "linear"),
}
# one marker per method, filled with the filter on, hollow without it
MARKERS = ("o", "s", "^", "D", "v", "P", "X", "*", "<", ">", "h", "p")
SPREAD_OCTAVES = 0.5  # the methods' lines sit side by side within this width around each N (log2 axis)


def x_offsets(methods: list[str]) -> dict[tuple[str, str], float]:
    """A factor on N per (method, filter), so that lines with equal values (every filtered method at
    100 % avoidance, 0 deadlocks, 0 violations) are drawn side by side instead of on top of each other:
    the methods a step apart, a method's filter-off line half a step right of its filter-on line."""
    k = len(methods)
    step = min(0.08, SPREAD_OCTAVES / max(1, k - 1))
    out = {}
    for i, m in enumerate(methods):
        centre = (i - (k - 1) / 2) * step
        out[(m, "on")] = float(2.0 ** (centre - step / 4))
        out[(m, "off")] = float(2.0 ** (centre + step / 4))
    return out


def write_figures(out: Path, rows: list[dict], grid: Grid) -> list[Path]:
    """The paper's figures: each metric vs N, a panel per world, a line per method (filter on solid with
    filled markers, off dashed with hollow ones; a marker shape and a small offset in N per method, so
    that lines with equal values all stay visible; the band is the range over seeds); and the MA-ICBF
    vs NN+MPC time histogram."""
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
    markers = {m: MARKERS[i % len(MARKERS)] for i, m in enumerate(methods)}
    shift = x_offsets(methods)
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
                style = dict(
                    color=colours[m],
                    marker=markers[m],
                    ms=5,
                    ls="-" if f == "on" else "--",
                    lw=1.5,
                    mfc=colours[m] if f == "on" else "none",
                )
                xs = np.asarray(ns, dtype=float) * shift[(m, f)]
                ax.plot(xs, mean, label=f"{m} ({'filter ' + s if f == 'on' else 'no filter'})", **style)
                ax.fill_between(xs, lo, hi, color=colours[m], alpha=0.12, lw=0)
            ours = [n for k, v in groups.items() if k[0] == world for n in v]
            for m, by_n in PAPER.get((world, metric), {}).items():  # the paper's numbers, within our range of N
                pn = sorted(n for n in by_n if min(ours) <= n <= max(ours))
                if m in colours and pn:
                    ax.plot(
                        np.asarray(pn, dtype=float) * shift[(m, "on")],
                        [by_n[n] for n in pn],
                        color=colours[m],
                        marker="x",
                        ms=4,
                        ls=":",
                        lw=1.0,
                        alpha=0.8,
                        label=f"paper: {m}",
                    )
            ax.set_xscale("log", base=2)
            ax.set_xticks(sorted({n for k, v in groups.items() if k[0] == world for n in v}))
            ax.xaxis.set_major_formatter(matplotlib.ticker.ScalarFormatter())
            ax.xaxis.set_minor_locator(matplotlib.ticker.NullLocator())
            ax.set_title(world)
            ax.set_xlabel("agents N")
            ax.grid(alpha=0.3)
            if yscale == "symlog":  # counts: 0 stays visible, large counts compress
                ax.set_yscale("symlog", linthresh=1)
            elif yscale == "log":
                ax.set_yscale("log")
        # the shared y range once every panel is drawn (a limit set earlier would freeze it at the first panel's data)
        if yscale == "symlog":
            axes[0][0].set_ylim(bottom=-0.1, top=max(1.0, axes[0][0].get_ylim()[1]))
        if metric == "collision_avoidance_pct":  # the 100 % line inside the frame, not on it
            axes[0][0].set_ylim(top=101.5)
        axes[0][0].set_ylabel(label)
        legend = {}  # every panel's lines, once each (a method may run in one world only)
        for ax in axes[0]:
            for h, lab in zip(*ax.get_legend_handles_labels()):
                legend.setdefault(lab, h)
        handles, labels = list(legend.values()), list(legend)
        fig.legend(handles, labels, loc="lower center", ncol=min(4, max(1, len(labels))), fontsize=8, frameon=False)
        paper = any(m in colours for w in worlds for m in PAPER.get((w, metric), {}))
        fig.suptitle(
            f"{label} vs N (mean over {n_seeds} seed{'s' if n_seeds != 1 else ''}; band: range; "
            f"methods offset in N)"
            + ("\ndotted: the paper's reported numbers (its empty world, its maze = our paper_maze)" if paper else ""),
            fontsize=9,
        )
        legend_rows = -(-len(labels) // min(4, max(1, len(labels))))  # the legend's rows, below the panels
        legend_h = 0.2 + 0.17 * legend_rows  # inches
        fig.set_size_inches(fig.get_size_inches()[0], 3.4 + legend_h)
        fig.tight_layout(rect=(0, legend_h / (3.4 + legend_h), 1, 1))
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
                by_policy.setdefault((r.get("policy_name"), r.get("policy_kwargs", "")), {}).setdefault(
                    r["safety"], []
                ).append(r)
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
            ms = [np.load(p) for p in (_step_ms_file(out, r) for r in rs) if p is not None]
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
            ax.hist(
                v,
                bins=bins,
                alpha=0.6,
                color=colour,
                label=f"{r0['method']} ({r0['safety']}): median {np.median(v):.3g} ms, {len(v)} steps",
            )
        ax.set_xscale("log")
        if len(allv) and allv.max() > 10 * allv.min():  # more than a decade: label the decades only
            ax.xaxis.set_minor_formatter(matplotlib.ticker.NullFormatter())
        ax.set_xlabel("controller time per agent per step (ms)")
        ax.set_ylabel("steps")
        bars = PAPER_TIME_BARS.get(n)
        ax.set_title(
            f"{world}, N={n}"
            + ("" if bars is None else f" (paper, its maze: MA-ICBF {bars[0]:g}, NN+MPC {bars[1]:g} ms/agent)"),
            fontsize=9,
        )
        ax.legend(fontsize=7)
    fig.suptitle("MPC-ICBF vs NN+MPC filter: controller time per step", fontsize=10)
    fig.tight_layout()
    path = out / "compare_time_hist.png"
    _save_fig(fig, path)
    plt.close(fig)
    return path


def _step_ms_file(out: Path, r: dict) -> Path | None:
    """The row's per-step times on disk: its cell's slug, with or without the until-arrived mark (the
    row does not record it; the protocol's cells have it)."""
    cell = _cell_of_row(r)
    for until in (False, True):
        p = out / "step_ms" / f"{dataclasses.replace(cell, until_arrived=until).slug}.npy"
        if p.exists():
            return p
    return None


def _cell_of_row(r: dict) -> Cell:
    steps = r.get("episode_steps")
    steps = None if steps in (None, "", "default") else int(steps)
    return Cell(r["method"], r["world"], int(r["n_agents"]), int(r["seed"]), r["filter"], steps)
