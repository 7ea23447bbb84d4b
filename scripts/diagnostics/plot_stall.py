"""Picture of a stalled cluster from a ``stall_snapshot.py`` file: the whole world (left) and a zoom
on the densest group of deadlocked agents (right), with each agent's next waypoint direction.

    python scripts/diagnostics/plot_stall.py snapshot.npz docs/img/stall.png [--title TEXT]
"""

from __future__ import annotations

import argparse
import json

import numpy as np


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("snapshot")
    p.add_argument("out")
    p.add_argument("--title", default="")
    p.add_argument("--zoom", type=float, default=6.0, help="side of the zoomed window (m)")
    a = p.parse_args(argv)
    z = np.load(a.snapshot)
    row = json.loads(str(z["row"]))
    st, goals, walls, size = z["state"], z["goals"], z["walls"], float(z["size"])
    dead = z["deadlocked"].astype(bool)
    pos = st[:, :2]
    reached = np.linalg.norm(st[:, :3] - goals, axis=1) <= 0.2
    from maicbf_env.worlds import make_world
    from matplotlib.figure import Figure
    from matplotlib.patches import Rectangle
    from matplotlib.backends.backend_agg import FigureCanvasAgg

    # only for snapshots without waypoints, and exact only where the world has no random part
    world = make_world("paper_maze" if row["scenario"] == "paper_maze" else "empty", size, np.random.default_rng(0))
    fig = Figure(figsize=(13, 6.4), dpi=110)
    FigureCanvasAgg(fig)
    axes = fig.subplots(1, 2)
    focus = dead if dead.any() else ~reached
    if focus.any():
        # centre of the zoom: the deadlocked (else not arrived) agent with the most such agents within zoom/2
        d = np.linalg.norm(pos[focus][:, None] - pos[focus][None], axis=-1)
        c = pos[focus][np.argmax((d < a.zoom / 2).sum(1))]
    else:
        c = np.array([size / 2, size / 2])
    for ax, (lo, hi) in zip(axes, [((0, 0), (size, size)), (c - a.zoom / 2, c + a.zoom / 2)]):
        for w in walls:
            ax.add_patch(Rectangle((w[0], w[1]), w[2] - w[0], w[3] - w[1], color="0.3", lw=0))
        moving = ~dead & ~reached
        s = 4 if ax is axes[0] else 60
        ax.scatter(*pos[moving].T, s=s, c="#6699cc", label="moving / queued")
        ax.scatter(*pos[reached].T, s=s, c="#66cc99", label="at goal")
        ax.scatter(*pos[dead].T, s=s, c="#d62728", label="deadlocked (40-step count)")
        if ax is axes[1]:
            inside = np.all((pos >= lo) & (pos <= hi), axis=1) & ~reached
            wp = z["waypoints"][inside] if "waypoints" in z else world.next_waypoint(pos[inside], goals[inside, :2])[0]
            v = wp - pos[inside]
            v = v / np.maximum(np.linalg.norm(v, axis=1, keepdims=True), 1e-9) * 0.35
            ax.quiver(
                *pos[inside].T,
                *v.T,
                angles="xy",
                scale_units="xy",
                scale=1,
                width=0.004,
                color="k",
                label="direction to next waypoint",
            )
            for q in pos[inside]:
                ax.add_patch(plt_circle(q, 0.1))
        ax.set_xlim(lo[0], hi[0])
        ax.set_ylim(lo[1], hi[1])
        ax.set_aspect("equal")
    axes[0].add_patch(Rectangle(c - a.zoom / 2, a.zoom, a.zoom, fill=False, ec="r", lw=1.5))
    axes[1].legend(loc="upper right", fontsize=8, framealpha=0.9)
    fig.suptitle(
        a.title
        or (
            f"{row['scenario']} N={row['n_agents']} seed {row['seed']} momentum "
            f"{'on' if row['momentum'] else 'off'}: step {row['steps']}, reach {row['reach_rate']:.3f}, "
            f"{row['deadlocks']} deadlocked"
        ),
        fontsize=11,
    )
    fig.tight_layout()
    fig.savefig(a.out)
    print(f"wrote {a.out}")
    return 0


def plt_circle(q, r):
    from matplotlib.patches import Circle

    return Circle(q, r, fill=False, ec="0.2", lw=0.6)


if __name__ == "__main__":
    raise SystemExit(main())
