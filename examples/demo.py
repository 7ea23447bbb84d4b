"""The demo (the same as ``maicbf demo``): a swarm under the nominal controller, without and with
ICBFSafetyWrapper; prints the episode metrics side by side and writes a GIF of each run, a
side-by-side GIF and its last frame as a PNG. The frames mark the agents whose command the filter
modified (gold ring) or replaced by its backup law (magenta square) and count both as it plays;
the title and the counters sit in a header above the map.

    python examples/demo.py --n-agents 32 --steps 400     # the README's quickstart, seconds
    python examples/demo.py                               # defaults: N=256, maze, 2000 steps (minutes)
    python examples/demo.py --n-agents 64 --world empty --steps 1500

The project's main job, every method compared, is ``examples/compare_baselines.py``.
"""

import sys

from maicbf_env.cli import main

if __name__ == "__main__":
    raise SystemExit(main(["demo", *sys.argv[1:]]))
