"""``maicbf`` command line (also ``python -m maicbf_env``): the demo and the trainers.

    maicbf --version
    maicbf demo --n-agents 32 --steps 400   # the quickstart: a small swarm with and without the filter
    maicbf demo                             # 256 agents, maze, nominal controller, 2000 steps
    maicbf train ma-icbf --help             # the learned methods' trainers (need the [learn] extra)

The project's main job, the comparison of every method, is ``examples/compare_baselines.py``.

This module sits at the top of the import graph (like ``examples/``): it may import everything.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from maicbf_env.argtypes import non_negative_int, positive_int
from maicbf_env.io import atomic_write_json


def run_episode(
    n_agents: int,
    world: str,
    steps: int,
    seed: int,
    filtered: bool,
    gif: Path | None,
    frame_every: int,
    dynamics: str = "quadrotor",
    policy: str = "nominal",
    progress: bool = True,
    frames_out: list | None = None,
):
    """One episode of a named policy through ``maicbf_env.runner.rollout``; returns its metrics
    (and appends the GIF frames to ``frames_out`` when given)."""
    from maicbf_env.runner import rollout

    policy_kwargs = {"scale": 2.0} if policy == "greedy" else {}  # twice the limits: violations show
    label = f"{'filtered' if filtered else 'unfiltered':>10} N={n_agents} {world}"
    res = rollout(
        {"n_agents": n_agents, "world": world, "dynamics": dynamics, "max_steps": steps},
        policy,
        safety="mpc-icbf" if filtered else None,
        seed=seed,
        progress=progress,
        frame_every=frame_every if gif else 0,
        policy_kwargs=policy_kwargs,
        label=label,
    )
    summary = dict(res.metrics)
    summary["filtered"] = filtered
    if filtered:
        summary["filter_counters"] = res.filter_counters
    if gif and res.frames:
        from maicbf_env.render import write_gif

        write_gif(res.frames, gif, fps=10)
        summary["gif"] = str(gif)
        if frames_out is not None:
            frames_out.extend(res.frames)
    return summary


def write_side_by_side(left: list, right: list, path: Path, png: bool = False) -> Path:
    """One GIF with two runs next to each other (frame k of each), a white gutter between; with
    ``png``, its last frame also as a PNG beside it (``path`` with the suffix .png)."""
    import numpy as np

    from maicbf_env.render import write_gif

    k = min(len(left), len(right))
    gutter = np.full((left[0].shape[0], 8, 3), 255, dtype=np.uint8)
    frames = [np.concatenate([left[i], gutter, right[i]], axis=1) for i in range(k)]
    if png:
        import imageio.v3 as iio

        iio.imwrite(Path(path).with_suffix(".png"), frames[-1])
    return write_gif(frames, path, fps=10)


def cmd_demo(args) -> int:
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    results = []
    frames = {False: [], True: []}
    for filtered in (False, True):
        name = "filtered" if filtered else "unfiltered"
        gif = None if args.no_gif else out / f"demo_{args.world}_{args.n_agents}_{name}.gif"
        results.append(
            run_episode(
                args.n_agents,
                args.world,
                args.steps,
                args.seed,
                filtered,
                gif,
                args.frame_every,
                dynamics=args.dynamics,
                policy=args.policy,
                progress=not args.quiet,
                frames_out=frames[filtered],
            )
        )
    picture = None
    if frames[False] and frames[True]:
        side = write_side_by_side(
            frames[False], frames[True], out / f"demo_{args.world}_{args.n_agents}_side_by_side.gif", png=True
        )
        picture = side.with_suffix(".png")
    keys = [
        "collision_avoidance_pct",
        "n_collided",
        "input_violations",
        "deadlocks",
        "reach_rate",
        "success_rate",
        "min_agent_distance",
        "min_wall_distance",
        "controller_ms_per_step",
        "mpc_icbf_triggers",
    ]
    print(
        f"\n{args.policy} controller, N={args.n_agents}, {args.world} world, {args.dynamics}, "
        f"{args.steps} steps (dt 0.05 s), seed {args.seed}"
    )
    print(f"| metric | without filter | with ICBFSafetyWrapper |\n|---|---|---|")
    for k in keys:
        a, b = results[0][k], results[1][k]
        fmt = lambda v: f"{v:.3f}" if isinstance(v, float) else str(v)
        print(f"| {k} | {fmt(a)} | {fmt(b)} |")
    atomic_write_json(out / "demo_metrics.json", results)
    print(f"\nwrote {out / 'demo_metrics.json'}" + ("" if args.no_gif else f" and GIFs in {out}/"))
    if picture is not None:
        print(
            f"picture: {picture} (the last frame, without the filter | with it; gold rings: commands the "
            f"filter modified, magenta squares: its backup law, since the frame before)"
        )
    return 0


# `maicbf train <method> ...`: each trainer owns its options (module:function taking argv)
TRAINERS = {
    "ma-icbf": "maicbf_env.learning.ma_icbf:train_cli",
    "mappo": "maicbf_env.baselines.mappo:train_cli",
    "pic": "maicbf_env.baselines.pic:train_cli",
    "pic-residual": "maicbf_env.baselines.pic_residual:train_cli",
    "informarl": "maicbf_env.baselines.informarl:train_cli",
    "macbf": "maicbf_env.baselines.macbf:train_cli",
    "gcbf": "maicbf_env.baselines.gcbf:train_cli",
}


def cmd_train(argv: list[str]) -> int:
    import importlib

    if not argv or argv[0] in ("-h", "--help"):
        print(f"usage: maicbf train {{{','.join(TRAINERS)}}} [options]   (maicbf train METHOD --help)")
        return 0 if argv else 2
    method, rest = argv[0], argv[1:]
    if method not in TRAINERS:
        print(f"maicbf train: unknown method {method!r}; choose from {', '.join(TRAINERS)}", file=sys.stderr)
        return 2
    module, _, func = TRAINERS[method].partition(":")
    return int(getattr(importlib.import_module(module), func)(rest) or 0)


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    if argv and argv[0] == "train":  # the trainers parse their own options
        return cmd_train(argv[1:])
    if argv and argv[0] == "compare":  # = python examples/compare_baselines.py (its own options)
        from maicbf_env.compare import main as compare_main

        return compare_main(argv[1:], prog="maicbf compare")
    from maicbf_env import __version__

    parser = argparse.ArgumentParser(
        prog="maicbf",
        description="maicbf_env command line (also: python -m maicbf_env)",
        formatter_class=argparse.ArgumentDefaultsHelpFormatter,
    )
    parser.add_argument("--version", action="version", version=f"maicbf_env {__version__}")
    sub = parser.add_subparsers(dest="command", required=True)
    demo = sub.add_parser(
        "demo",
        help="a policy with and without the safety filter: metrics, GIFs and a PNG",
        formatter_class=argparse.ArgumentDefaultsHelpFormatter,
    )
    demo.add_argument("--n-agents", type=positive_int, default=256, help="swarm size")
    demo.add_argument("--world", choices=["empty", "maze", "paper_maze"], default="maze", help="floor plan")
    demo.add_argument("--dynamics", choices=["quadrotor", "double_integrator"], default="quadrotor", help="agent model")
    demo.add_argument(
        "--policy",
        choices=["nominal", "greedy", "random"],
        default="nominal",
        help="the proposal the filter checks (greedy: twice the input limits)",
    )
    demo.add_argument("--steps", type=positive_int, default=2000, help="episode length in steps (dt = 0.05 s)")
    demo.add_argument("--seed", type=non_negative_int, default=0, help="episode seed (starts, goals, maze)")
    demo.add_argument("--out", default="outputs/demo", help="folder for the GIFs and the metrics JSON")
    demo.add_argument("--frame-every", type=positive_int, default=20, help="GIF frame every k steps")
    demo.add_argument("--no-gif", action="store_true", help="metrics only (no GIFs, no PNG)")
    demo.add_argument("--quiet", action="store_true", help="no progress bars")
    demo.set_defaults(func=cmd_demo)
    sub.add_parser("train", help="train a learned method: maicbf train {" + ",".join(TRAINERS) + "} --help")
    sub.add_parser("compare", help="the comparison sweep (= examples/compare_baselines.py): maicbf compare --help")
    args = parser.parse_args(argv)
    return args.func(args)


if __name__ == "__main__":
    raise SystemExit(main())
