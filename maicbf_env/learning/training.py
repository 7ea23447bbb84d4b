"""What every trainer of the project shares: the CSV log and PNG learning curve, periodic evaluation
through ``rollout``, a common command-line frame, and torch's thread setting for 2-core machines.

    log = TrainLog(out_dir)                          # out_dir/log.csv, out_dir/curve.png
    log.append(step=1000, loss=0.3, reach_rate=0.5)  # one row; the CSV is rewritten atomically
    log.plot(["loss", "reach_rate"])
    stats = evaluate(policy, {"n_agents": 16, "world": "maze", "max_steps": 400}, seeds=[0, 1])
"""

from __future__ import annotations

import argparse
import csv
import io
import math
from pathlib import Path
from typing import Any

import numpy as np

from maicbf_env.runner import rollout

from maicbf_env.argtypes import positive_float, positive_int  # noqa: F401 (re-exported for the trainers)
from maicbf_env.io import atomic_write_bytes, atomic_write_text

__all__ = ["TrainLog", "evaluate", "base_parser", "positive_int", "positive_float", "set_torch_threads"]

EVAL_KEYS = ("collision_avoidance_pct", "reach_rate", "success_rate", "deadlocks", "input_violations",
             "min_agent_distance")


class TrainLog:
    """Rows of training metrics kept in memory and written as CSV (atomically) after each append."""

    def __init__(self, out_dir: str | Path, resume: bool = False):
        self.dir = Path(out_dir)
        self.dir.mkdir(parents=True, exist_ok=True)
        self.csv_path = self.dir / "log.csv"
        self.rows: list[dict[str, Any]] = []
        if resume and self.csv_path.is_file():
            with open(self.csv_path, newline="") as f:
                self.rows = [{k: _num(v) for k, v in r.items()} for r in csv.DictReader(f)]

    def append(self, **row: Any) -> None:
        self.rows.append(row)
        keys: list[str] = []
        for r in self.rows:
            keys += [k for k in r if k not in keys]
        buf = io.StringIO()
        w = csv.DictWriter(buf, fieldnames=keys)
        w.writeheader()
        w.writerows(self.rows)
        atomic_write_text(self.csv_path, buf.getvalue())

    def plot(self, keys: list[str], x: str = "step", title: str = "", path: str | Path | None = None) -> Path:
        """One panel per key against ``x``; written atomically as PNG."""
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt

        keys = [k for k in keys if any(k in r and r[k] not in ("", None) for r in self.rows)]
        fig, axes = plt.subplots(1, max(1, len(keys)), figsize=(4 * max(1, len(keys)), 3.2), squeeze=False)
        for ax, k in zip(axes[0], keys):
            pts = [(r[x], r[k]) for r in self.rows if r.get(k) not in ("", None) and _finite(r[k])]
            if pts:
                xs, ys = zip(*pts)
                ax.plot(xs, ys, marker="." if len(pts) < 40 else None)
            ax.set_xlabel(x)
            ax.set_title(k)
            ax.grid(alpha=0.3)
        if title:
            fig.suptitle(title)
        fig.tight_layout()
        buf = io.BytesIO()
        fig.savefig(buf, format="png", dpi=110)
        plt.close(fig)
        return atomic_write_bytes(path or self.dir / "curve.png", buf.getvalue())


def _num(v: str):
    try:
        f = float(v)
    except (TypeError, ValueError):
        return v
    return int(f) if f.is_integer() and "." not in v and "e" not in v.lower() else f


def _finite(v) -> bool:
    try:
        return math.isfinite(float(v))
    except (TypeError, ValueError):
        return False


def evaluate(policy, env_kwargs: dict, seeds=(0,), safety=None, steps: int | None = None,
             extra_keys: tuple = ()) -> dict[str, float]:
    """Mean (and worst) of the experiments' metrics over seeds, through ``rollout``; ``eval_return``
    is the episode return per agent (the env's reward summed over steps, averaged over agents).
    ``extra_keys``: more metrics to average (e.g. ``mpc_icbf_triggers`` under a filter)."""
    rows, returns = [], []
    for s in seeds:
        ret = [0.0]
        rows.append(rollout(env_kwargs, policy, safety=safety, seed=int(s), steps=steps,
                            on_step=lambda t, res: ret.__setitem__(0, ret[0] + float(np.mean(res.reward)))).metrics)
        returns.append(ret[0])
    out: dict[str, float] = {}
    for k in (*EVAL_KEYS, *extra_keys):
        vals = np.array([r[k] for r in rows], dtype=float)
        out[f"eval_{k}"] = float(vals.mean())
    out["eval_worst_reach_rate"] = float(min(r["reach_rate"] for r in rows))
    out["eval_return"] = float(np.mean(returns))
    return out


def base_parser(method: str, default_steps: int, default_agents: int = 8) -> argparse.ArgumentParser:
    """The options every ``maicbf train <method>`` shares (each trainer adds its own)."""
    p = argparse.ArgumentParser(prog=f"maicbf train {method}", description=f"train {method} on maicbf_env")
    p.add_argument("--agents", type=positive_int, default=default_agents, help="agents in the training env")
    p.add_argument("--world", choices=["empty", "maze", "paper_maze"], default="maze")
    p.add_argument("--dynamics", choices=["quadrotor", "double_integrator"], default="quadrotor")
    p.add_argument("--steps", type=positive_int, default=default_steps, help="training env steps")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", default=f"runs/{method}", help="folder for checkpoints, log.csv and curve.png")
    p.add_argument("--eval-every", type=positive_int, default=None, help="env steps between evaluations")
    p.add_argument("--resume", action="store_true", help="continue from OUT/last.pt")
    p.add_argument("--threads", type=positive_int, default=1, help="torch CPU threads")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    return p


def set_torch_threads(n: int) -> None:
    import torch

    torch.set_num_threads(int(n))
