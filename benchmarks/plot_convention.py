"""The learned altitude conventions of MA-ICBF checkpoints against the hand-made layers by heading.

    python benchmarks/plot_convention.py --paths benchmarks/results/archive/pass6/cv2_empty_m64.pt \\
        --out docs/img/ma-icbf_convention.png
    python benchmarks/plot_convention.py --paths maicbf_env/checkpoints/ma-icbf_empty_m64.pt \\
        maicbf_env/checkpoints/ma-icbf_maze_m64.pt --out docs/img/ma-icbf_spread_convention.png

Prints each checkpoint's cruise altitude at 8 headings and plots z_c(phi) over the heading, with
the four layers of ``NominalPolicy(altitude_layers=True)`` (the semicircular rule, dominant axis)
and the band of starts and goals for reference .  A spread
convention is drawn as the band of its cruise altitudes from the lowest goal to the
highest, with the middle goal's line.
"""

from __future__ import annotations

import argparse
import math
from pathlib import Path

import numpy as np
import torch

import maicbf_env
from maicbf_env.controllers import heading_layer
from maicbf_env.learning.ma_icbf import load_policy
from maicbf_env.policies import make


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--paths", nargs="+", required=True, help="ma-icbf checkpoints with a learned convention")
    p.add_argument("--out", default="convention.png", help="PNG to write")
    a = p.parse_args(argv)
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    phi = np.linspace(-math.pi, math.pi, 721)
    fig, ax = plt.subplots(figsize=(7, 3.6))
    env = maicbf_env.parallel_env(n_agents=4, world="empty")
    hand = make("nominal", env, altitude_layers=True, layer_until=2.0)
    k = heading_layer(np.cos(phi), np.sin(phi))
    ax.plot(np.degrees(phi), hand.layers[k], "k--", lw=1, label="hand layers")
    band = env.unwrapped.swarm.config.z_band
    ax.axhspan(band[0], band[1], color="0.9", label="starts and goals")
    for path in a.paths:
        pol = load_policy(path=path)
        if pol.convention is None:
            raise SystemExit(f"{path} has no learned convention")
        print(f"{path}: {pol.convention.describe()}")
        ph = torch.as_tensor(phi, dtype=torch.float32)
        with torch.no_grad():
            if pol.convention.spread:  # the cruise altitude of the lowest, the middle and the highest goal
                zs = [
                    pol.convention.cruise_altitude(ph, goal_z=torch.full_like(ph, float(g))).numpy()
                    for g in (band[0], 0.5 * (band[0] + band[1]), band[1])
                ]
                (line,) = ax.plot(
                    np.degrees(phi), zs[1], lw=2, label=f"{Path(path).stem} ({pol.cfg.world}), middle goal"
                )
                ax.fill_between(
                    np.degrees(phi),
                    zs[0],
                    zs[2],
                    color=line.get_color(),
                    alpha=0.2,
                    label=f"{Path(path).stem}: lowest to highest goal",
                )
                continue
            z = pol.convention.cruise_altitude(ph).numpy()
        ax.plot(np.degrees(phi), z, lw=2, label=f"{Path(path).stem} ({pol.cfg.world})")
    ax.set_xlabel("heading of the aim (deg; 0 = +x, 90 = +y)")
    ax.set_ylabel("cruise altitude (m)")
    ax.set_xticks(range(-180, 181, 45))
    ax.legend(fontsize=8, loc="lower right")
    fig.tight_layout()
    fig.savefig(a.out, dpi=110)
    print(f"wrote {a.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
