"""The main job: 256 quadrotors in the maze under the nominal controller, with and without
ICBFSafetyWrapper; prints the episode metrics side by side and writes a GIF of each.

    python examples/demo.py                      # defaults: N=256, maze, 2000 steps
    python examples/demo.py --n-agents 64 --world empty --steps 1500
"""

from maicbf_env.cli import main

if __name__ == "__main__":
    raise SystemExit(main(["demo", *__import__("sys").argv[1:]]))
