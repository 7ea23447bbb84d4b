"""Pictures of a ``stall_timeline.py`` file: windows around a jam at chosen steps (agents as circles:
green at goal, blue moving, orange slower than 0.03 m/s, red deadlocked; arrows: direction to the next
waypoint) and the reach / slow-agent curve of the whole episode.

    python scripts/diagnostics/plot_timeline.py timeline.npz out.png --steps 3000 6000 --centre 26.9 33.1 --half 2.5
"""

from __future__ import annotations

import argparse
import json

import numpy as np


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("timeline")
    p.add_argument("out")
    p.add_argument("--steps", nargs="+", type=int, required=True)
    p.add_argument("--centre", nargs=2, type=float, required=True)
    p.add_argument("--half", type=float, default=2.5, help="half side of each window (m)")
    a = p.parse_args(argv)
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure
    from matplotlib.patches import Circle, Rectangle

    z = np.load(a.timeline)
    row = json.loads(str(z["row"]))
    ts = list(z["t"])
    cx, cy, h = a.centre[0], a.centre[1], a.half
    fig = Figure(figsize=(5.2 * (len(a.steps) + 1), 5.6), dpi=100)
    FigureCanvasAgg(fig)
    axes = fig.subplots(1, len(a.steps) + 1)
    for ax, step in zip(axes, a.steps):
        k = ts.index(step)
        pos, wp, re, dead, vel = z["pos"][k], z["wp"][k], z["reached"][k], z["dead"][k], z["vel"][k]
        for w in z["walls"]:
            ax.add_patch(Rectangle((w[0], w[1]), w[2] - w[0], w[3] - w[1], color="0.3", lw=0))
        ins = np.nonzero((abs(pos[:, 0] - cx) < h + 0.2) & (abs(pos[:, 1] - cy) < h + 0.2))[0]
        slow = np.linalg.norm(vel, axis=1) < 0.03
        for i in ins:
            col = "#66cc99" if re[i] else ("#d62728" if dead[i] else ("#ff9900" if slow[i] else "#6699cc"))
            ax.add_patch(Circle(pos[i], 0.1, color=col))
            if not re[i]:
                v = wp[i] - pos[i]
                v = v / max(np.linalg.norm(v), 1e-9) * 0.22
                ax.arrow(*pos[i], *v, width=0.008, color="k")
        ax.set_xlim(cx - h, cx + h)
        ax.set_ylim(cy - h, cy + h)
        ax.set_aspect("equal")
        ax.set_title(
            f"step {step}: reach {re.mean():.3f}, {int((~re & slow).sum())} slow, {int(dead.sum())} deadlocked",
            fontsize=10,
        )
    ax = axes[-1]
    re = z["reached"].mean(1)
    slow = ((np.linalg.norm(z["vel"], axis=2) < 0.03) & ~z["reached"]).sum(1)
    ax.plot(ts, re, "g-o", ms=3, label="reach")
    ax.set_xlabel("step")
    ax.set_ylabel("reach")
    ax.set_ylim(0, 1)
    ax2 = ax.twinx()
    ax2.plot(ts, slow, "-o", color="#ff9900", ms=3, label="agents slower than 0.03 m/s")
    ax2.set_ylabel("slow agents")
    ax.legend(loc="upper left", fontsize=8)
    ax2.legend(loc="lower right", fontsize=8)
    ax.set_title(f"whole episode: reach {row['reach']:.3f} at step {row['steps']}", fontsize=10)
    fig.tight_layout()
    fig.savefig(a.out)
    print(f"wrote {a.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
