"""``maicbf train ma-icbf``: the command line of MA-ICBF's trainers, generated from ``MAICBFConfig``.

    maicbf train ma-icbf --agents 16 --world maze --steps 70000 --out runs/ma-icbf_m16
    maicbf train ma-icbf --objective es --es-sigma 0.02 --convention spread ...

Every option is a field of ``MAICBFConfig`` or of one of its groups (``ma_icbf_config.py``); a value
the config refuses is refused here with the config's own message.
"""

from __future__ import annotations

import shlex
import time
from pathlib import Path

from maicbf_env.config_cli import add_config_arguments, build_config

from .ma_icbf_config import MAICBFConfig
from .training import run_parser, set_torch_threads

__all__ = ["train_cli", "parser"]

METHOD = "ma-icbf"


def _train(cfg: MAICBFConfig, out, resume: bool, progress: bool, command: str | None):
    """Train by the config's objective: the paper's loss, filtered progress, or evolution strategies."""
    if cfg.convention.kind is not None and cfg.objective != "es":  # a config changed after construction
        raise ValueError(
            "a learned convention (--convention) is trained by --objective es only: its rule is shared "
            "by every agent, so its credit is the whole swarm's"
        )
    if cfg.objective == "es":
        from .ma_icbf_es import train_es

        return train_es(cfg, out, resume=resume, progress=progress, command=command)
    if cfg.objective == "filtered-progress":
        from .ma_icbf_progress import train_progress

        return train_progress(cfg, out, resume=resume, progress=progress, command=command)
    from .ma_icbf import train

    return train(cfg, out, resume=resume, progress=progress, command=command)


def parser():
    p = run_parser(METHOD, "train MA-ICBF (controller + neural ICBF) on maicbf_env")
    add_config_arguments(
        p, MAICBFConfig, defaults={"eval_every": None}, help_defaults={"eval_every": "a 14th of --steps"}
    )
    return p


def train_cli(argv: list[str]) -> int:
    p = parser()
    a = p.parse_args(argv)
    cfg = build_config(
        MAICBFConfig, a, p, overrides={"eval_every": max(1, a.steps // 14) if a.eval_every is None else a.eval_every}
    )
    set_torch_threads(a.threads)
    command = "maicbf train ma-icbf " + " ".join(shlex.quote(x) for x in argv)
    t0 = time.perf_counter()
    _train(cfg, a.out, resume=a.resume, progress=not a.quiet, command=command)
    print(
        f"done: {cfg.steps} env steps (this call {time.perf_counter() - t0:.0f} s); wrote {Path(a.out) / 'final.pt'}, "
        f"{Path(a.out) / 'log.csv'}, {Path(a.out) / 'curve.png'}"
    )
    return 0
