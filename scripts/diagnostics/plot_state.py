"""Pictures of final swarm states saved by ``maicbf_env.scenarios.liveness_episode(..., keep_state=True)`` (``np.savez(path, **state)``),
side by side: agents as circles with their index (green at goal, red deadlocked, blue on the way), a
dotted line to the goal and an arrow towards the next waypoint; grey crosses: goals.

    python scripts/diagnostics/plot_state.py out.png --centre 1.9 3.8 --half 2.4 a.npz "title a" b.npz "title b"
"""

from __future__ import annotations

import argparse

import numpy as np


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("out")
    p.add_argument("pairs", nargs="+", help="state.npz title [state.npz title ...]")
    p.add_argument("--centre", nargs=2, type=float, required=True)
    p.add_argument("--half", type=float, default=2.5)
    p.add_argument("--reach", type=float, default=0.2, help="reach tolerance (m)")
    a = p.parse_args(argv)
    if len(a.pairs) % 2:
        raise SystemExit("expected pairs of state.npz and title")
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure
    from matplotlib.patches import Circle, Rectangle

    k = len(a.pairs) // 2
    fig = Figure(figsize=(5.2 * k, 5.4), dpi=100)
    FigureCanvasAgg(fig)
    axes = np.atleast_1d(fig.subplots(1, k))
    cx, cy, h = a.centre[0], a.centre[1], a.half
    for ax, path, title in zip(axes, a.pairs[::2], a.pairs[1::2]):
        z = np.load(path)
        for w in z["walls"]:
            ax.add_patch(Rectangle((w[0], w[1]), w[2] - w[0], w[3] - w[1], color="0.3", lw=0))
        st, g, wp = z["state"], z["goals"], z["waypoints"]
        for i in range(len(st)):
            re = np.linalg.norm(st[i, :3] - g[i, :3]) <= a.reach
            col = "#66cc99" if re else ("#d62728" if z["deadlocked"][i] else "#6699cc")
            ax.add_patch(Circle(st[i, :2], 0.1, color=col, alpha=0.85))
            ax.text(st[i, 0], st[i, 1], str(i), fontsize=6, ha="center", va="center")
            ax.plot(*g[i, :2], "x", color="0.5", ms=3)
            if not re:
                ax.plot([st[i, 0], g[i, 0]], [st[i, 1], g[i, 1]], ":", color=col, lw=0.8)
                v = wp[i] - st[i, :2]
                v = v / max(np.linalg.norm(v), 1e-9) * 0.2
                ax.arrow(*st[i, :2], *v, width=0.006, color="k")
        ax.set_xlim(cx - h, cx + h)
        ax.set_ylim(cy - h, cy + h)
        ax.set_aspect("equal")
        ax.set_title(title, fontsize=9)
    fig.tight_layout()
    fig.savefig(a.out)
    print(f"wrote {a.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
