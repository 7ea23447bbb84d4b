"""Learning curves of the MARL baselines' training runs for benchmarks/results/archive/baselines_record.md.

Each training iteration's return is the mean over only a few episodes with fresh random starts and
goals, so the raw per-iteration curve is noisy; this plots it (faint) with a moving average over
``--window`` log rows (bold), the periodic evaluation return (8 agents, 600 steps, 2 seeds, the
env's own reward), the evaluation's collision avoidance %, and the training collision rate, and
prints the mean return over each third of the run (the flattening check quoted in the doc).

    python benchmarks/plot_marl_curves.py outputs/runs/mappo_maze --out docs/img/mappo_maze_curve.png
"""

from __future__ import annotations

import argparse
import csv
import io
from pathlib import Path

import numpy as np


def _col(rows, key):
    pts = [(float(r["step"]), float(r[key])) for r in rows if r.get(key) not in (None, "")]
    return (np.array([p[0] for p in pts]), np.array([p[1] for p in pts])) if pts else (np.array([]), np.array([]))


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("run", help="a training run folder holding log.csv")
    p.add_argument("--out", required=True, help="PNG to write")
    p.add_argument("--window", type=int, default=8, help="moving-average window, in log rows")
    p.add_argument("--title", default=None)
    p.add_argument("--eval-steps", type=int, default=600, help="the evaluation episodes' length (legend)")
    a = p.parse_args(argv)
    rows = list(csv.DictReader(open(Path(a.run) / "log.csv")))
    if not rows:
        raise SystemExit(f"{a.run}/log.csv has no rows")
    ret_key = "episode_return" if "episode_return" in rows[0] else "train_return"
    col_key = "collision_rate" if "collision_rate" in rows[0] else "train_collided"
    x, y = _col(rows, ret_key)
    thirds = [float(np.mean(c)) for c in np.array_split(y, 3)]
    print(
        f"{a.run}: {len(y)} rows, {int(x[-1])} env steps; mean {ret_key} over thirds: "
        + " -> ".join(f"{t:.1f}" for t in thirds)
    )
    ex, ey = _col(rows, "eval_return")
    if len(ey):
        print("eval_return: " + ", ".join(f"{int(s)}: {v:.1f}" for s, v in zip(ex, ey)))
    cx, cy = _col(rows, "eval_collision_avoidance_pct")
    if len(cy):
        print("eval collision avoidance %: " + ", ".join(f"{int(s)}: {v:.1f}" for s, v in zip(cx, cy)))
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(1, 3, figsize=(13, 3.4))
    w = max(1, min(a.window, len(y)))
    ma = np.convolve(y, np.ones(w) / w, mode="valid")
    ax[0].plot(x, y, alpha=0.3, label=f"{ret_key} (per log row)")
    ax[0].plot(x[w - 1 :], ma, lw=2, label=f"moving average ({w})")
    if len(ey):
        ax[0].plot(ex, ey, "o-", label=f"eval_return ({a.eval_steps} steps)")
    ax[0].set_title("return per agent (env reward)")
    ax[0].legend(fontsize=7)
    if len(cy):
        ax[1].plot(cx, cy, "o-")
    ax[1].set_ylim(-5, 105)
    ax[1].set_title("eval collision avoidance %")
    kx, ky = _col(rows, col_key)
    ax[2].plot(kx, ky, alpha=0.3)
    if len(ky) >= w:
        ax[2].plot(kx[w - 1 :], np.convolve(ky, np.ones(w) / w, mode="valid"), lw=2)
    ax[2].set_title(f"training {col_key}")
    for axis in ax:
        axis.set_xlabel("env steps")
        axis.grid(alpha=0.3)
    fig.suptitle(a.title or str(a.run))
    fig.tight_layout()
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=100)
    plt.close(fig)
    from maicbf_env.learning.checkpoint import atomic_write_bytes

    atomic_write_bytes(Path(a.out), buf.getvalue())
    print(f"wrote {a.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
