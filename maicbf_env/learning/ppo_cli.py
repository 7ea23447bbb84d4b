"""``maicbf train mappo|informarl``: the PPO baselines' command line, generated from the method's
config dataclass (``PPOConfig`` and the method's fields; ``maicbf_env/config_cli.py``)."""

from __future__ import annotations

import shlex
import shutil
from pathlib import Path

from maicbf_env.config_cli import add_config_arguments, build_config

from .training import run_parser, set_torch_threads

__all__ = ["run_cli", "parser"]


def parser(method: str, cls, default_steps: int | None = None):
    p = run_parser(method)
    p.add_argument("--ship", default=None, help="also copy the final checkpoint (+ .json) to this path")
    defaults = {"eval_agents": None}
    if default_steps is not None:
        defaults["total_steps"] = int(default_steps)
    add_config_arguments(p, cls, defaults=defaults, help_defaults={"eval_agents": "--agents"})
    return p


def run_cli(method: str, cls, train_fn, argv: list[str], default_steps: int | None = None) -> int:
    """Parse ``argv`` into a ``cls`` config, train it with ``train_fn(cfg, out=, resume=, progress=,
    command=)`` and optionally ship the final checkpoint."""
    p = parser(method, cls, default_steps)
    args = p.parse_args(argv)
    eval_agents = args.n_agents if args.eval_agents is None else args.eval_agents
    cfg = build_config(cls, args, p, overrides={"eval_agents": eval_agents})
    set_torch_threads(args.threads)
    command = f"maicbf train {method} " + " ".join(shlex.quote(a) for a in argv)
    path = train_fn(cfg, out=args.out, resume=args.resume, progress=not args.quiet, command=command)
    if args.ship:
        dest = Path(args.ship)
        dest.parent.mkdir(parents=True, exist_ok=True)
        shutil.copyfile(path, dest)
        shutil.copyfile(path.with_suffix(".json"), dest.with_suffix(".json"))
        path = dest
    print(f"{method}: checkpoint {path}  (log {Path(args.out) / 'log.csv'}, curve {Path(args.out) / 'curve.png'})")
    return 0
