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

__all__ = [
    "TrainLog",
    "TrainingRun",
    "evaluate",
    "base_parser",
    "run_parser",
    "positive_int",
    "positive_float",
    "set_torch_threads",
]

EVAL_KEYS = (
    "collision_avoidance_pct",
    "reach_rate",
    "success_rate",
    "deadlocks",
    "input_violations",
    "min_agent_distance",
)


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


class TrainingRun:
    """The loop every trainer shares: rounds of collection (from ``maicbf_env.vector_env``) and the
    method's update until ``total_steps`` env steps, an evaluation every ``eval_every`` env steps, the
    CSV log and PNG curve, checkpoints (``last`` to resume from, ``best`` by the method's score) and
    a progress bar with an ETA.  A method subclasses it and fills in:

    - ``iterate() -> dict``: one round (collect, update), advancing ``self.step`` (env steps: one
      step of one scene; a round may stop at ``self.next_eval``, the step of the next evaluation);
      returns the row's training numbers;
    - ``evaluate() -> dict``: the evaluation numbers, with ``eval_score`` (higher is better);
    - ``save_last()`` / ``restore_last()``: the resumable state (networks, optimizers, counters,
      RNGs, buffers); ``save_best()``: the policy at a new best score;
    - ``desc`` (the bar's label), ``plot_keys`` and ``title`` (the curve), ``postfix(row)``.

    ``save_every``: "iteration" writes ``last`` after every round, "evaluation" only with each
    evaluation (for a method whose resumable state is large, such as a replay buffer).
    """

    desc = "train"
    title = ""
    plot_keys: tuple = ()

    def __init__(
        self, out: str | Path, total_steps: int, eval_every: int, progress: bool = True, save_every: str = "iteration"
    ):
        if save_every not in ("iteration", "evaluation"):
            raise ValueError(f"save_every must be 'iteration' or 'evaluation', got {save_every!r}")
        self.out = Path(out)
        self.out.mkdir(parents=True, exist_ok=True)
        self.total_steps, self.eval_every = int(total_steps), max(1, int(eval_every))
        self.progress, self.save_every = progress, save_every
        self.step = 0
        self.best = -math.inf
        self.wall = 0.0
        self.log: TrainLog | None = None

    # --- what a method fills in
    def iterate(self) -> dict:
        raise NotImplementedError

    def evaluate(self) -> dict:
        raise NotImplementedError

    def save_last(self) -> None:
        raise NotImplementedError

    def restore_last(self) -> None:
        raise NotImplementedError

    def save_best(self) -> None:
        raise NotImplementedError

    def postfix(self, row: dict) -> dict:
        return {}

    # --- the loop
    def run(self, resume: bool = False) -> None:
        import sys
        import time

        self.log = TrainLog(self.out, resume=resume)
        if resume:
            self.restore_last()
            self.log.rows = [r for r in self.log.rows if r.get("step", 0) <= self.step]
        bar = None
        if self.progress:
            from tqdm import tqdm

            bar = tqdm(
                total=self.total_steps,
                initial=min(self.step, self.total_steps),
                unit="step",
                desc=self.desc,
                file=sys.stderr,
                dynamic_ncols=True,
                smoothing=0.05,
            )
        self.next_eval = next_eval = (self.step // self.eval_every + 1) * self.eval_every
        try:
            while self.step < self.total_steps:
                t0, before = time.perf_counter(), self.step
                row = {"step": None, **self.iterate()}
                row["step"] = self.step
                evaluated = self.step >= next_eval or self.step >= self.total_steps
                self.wall += time.perf_counter() - t0
                if evaluated:
                    self.next_eval = next_eval = (self.step // self.eval_every + 1) * self.eval_every
                    te = time.perf_counter()
                    ev = self.evaluate()
                    row.update(ev)
                    row["eval_s"] = round(time.perf_counter() - te, 1)
                    self.wall += time.perf_counter() - te
                    if ev["eval_score"] > self.best:
                        self.best = ev["eval_score"]
                        self.save_best()
                row["wall_s"] = round(self.wall, 1)
                if evaluated or self.save_every == "iteration":
                    self.log.append(**row)
                    self.save_last()
                if evaluated:
                    self.log.plot(list(self.plot_keys), title=self.title)
                if bar is not None:
                    bar.update(min(self.step, self.total_steps) - min(before, self.total_steps))
                    post = self.postfix(row)
                    if post:
                        bar.set_postfix(**post)
        except KeyboardInterrupt:
            print(
                f"\n{self.desc}: interrupted at step {self.step}; saving {self.out / 'last.pt'} (resume with --resume)",
                file=sys.stderr,
            )
            self.save_last()
            raise
        finally:
            if bar is not None:
                bar.close()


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


def evaluate(
    policy, env_kwargs: dict, seeds=(0,), safety=None, steps: int | None = None, extra_keys: tuple = ()
) -> dict[str, float]:
    """Mean (and worst) of the experiments' metrics over seeds, through ``rollout``; ``eval_return``
    is the episode return per agent (the env's reward summed over steps, averaged over agents).
    ``extra_keys``: more metrics to average (e.g. ``mpc_icbf_triggers`` under a filter)."""
    rows, returns = [], []
    for s in seeds:
        ret = [0.0]
        rows.append(
            rollout(
                env_kwargs,
                policy,
                safety=safety,
                seed=int(s),
                steps=steps,
                on_step=lambda t, res: ret.__setitem__(0, ret[0] + float(np.mean(res.reward))),
            ).metrics
        )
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


def run_parser(method: str, description: str | None = None) -> argparse.ArgumentParser:
    """The options of a training run that are not the method's config: where it writes, whether it
    resumes, threads and the progress bar (``config_cli.add_config_arguments`` adds the config's)."""
    p = argparse.ArgumentParser(
        prog=f"maicbf train {method}", description=description or f"train {method} on maicbf_env"
    )
    p.add_argument("--out", default=f"runs/{method}", help="folder for checkpoints, log.csv and curve.png")
    p.add_argument("--resume", action="store_true", help="continue from OUT/last.pt")
    p.add_argument("--threads", type=positive_int, default=1, help="torch CPU threads")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    return p


def set_torch_threads(n: int) -> None:
    import torch

    torch.set_num_threads(int(n))
