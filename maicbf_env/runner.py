"""``rollout``: the one episode loop of the project (CLI, benchmarks, examples, tests, comparison).

    from maicbf_env.runner import rollout
    res = rollout({"n_agents": 256, "world": "maze"}, "nominal", safety="mpc-icbf", seed=0)
    res.metrics["collision_avoidance_pct"], res.controller_ms_per_step, res.filter_counters

It runs the batch API inside (no dicts per step), is deterministic per seed (the env and the policy
are both reset with it), and measures the policy and the filter separately.
"""

from __future__ import annotations

import os
import sys
import time
from dataclasses import dataclass, field
from typing import Any, Callable

import numpy as np

from .policies import BatchPolicy, as_policy, make

__all__ = ["EpisodeResult", "rollout", "make_env", "safety_config"]


@dataclass
class EpisodeResult:
    """What one episode gave: the experiments' metrics, timings, filter counters, optional frames."""

    metrics: dict[str, Any]  # EpisodeMetrics.summary() (maicbf_env.metrics holds the definitions)
    steps: int
    n_agents: int
    seed: int | None
    policy: str
    safety: str  # "off" or the filter mode
    policy_ms_per_step: float  # medians over steps
    filter_ms_per_step: float
    controller_ms_per_step: float  # policy + filter
    filter_counters: dict[str, int] = field(default_factory=dict)
    frames: list[np.ndarray] | None = None
    wall_s: float = float("nan")

    @property
    def controller_us_per_agent(self) -> float:
        return 1e3 * self.controller_ms_per_step / self.n_agents

    def row(self) -> dict[str, Any]:
        """A flat dict for CSV / JSON tables: metrics, timings and counters side by side."""
        out: dict[str, Any] = {
            "policy": self.policy,
            "safety": self.safety,
            "n_agents": self.n_agents,
            "seed": self.seed,
            "steps": self.steps,
        }
        out.update({k: v for k, v in self.metrics.items() if np.isscalar(v) or v is None})
        out.update(
            policy_ms_per_step=self.policy_ms_per_step,
            filter_ms_per_step=self.filter_ms_per_step,
            controller_ms_per_step=self.controller_ms_per_step,
            controller_us_per_agent=self.controller_us_per_agent,
            wall_s=self.wall_s,
        )
        out.update({f"filter_{k}": v for k, v in self.filter_counters.items()})
        return out


def safety_config(safety):
    """None | mode string | FilterConfig | dict of FilterConfig options -> FilterConfig or None."""
    if safety is None or safety is False or safety == "off":
        return None
    if isinstance(safety, str) and safety in ("paper", "paper+backstop"):
        from .learning.paper_pipeline import PaperConfig  # the paper's own pipeline (not the sound filter)

        return PaperConfig(mode=safety)
    if type(safety).__name__ == "PaperConfig":
        return safety
    from .wrappers import FilterConfig  # the filter is optional to a rollout: import it only when asked

    if isinstance(safety, FilterConfig):
        return safety
    if isinstance(safety, str):
        return FilterConfig(mode=safety)
    if isinstance(safety, dict):
        return FilterConfig(**safety)
    if safety is True:
        return FilterConfig()
    raise TypeError(
        f"safety must be None, 'mpc-icbf', 'nn+mpc', a FilterConfig or a dict of its options, "
        f"got {type(safety).__name__}"
    )


PROGRESS_DELAY_S = 3.0  # progress=None: the bar appears once an episode has run this long


def _progress_mode(progress) -> tuple[bool, float]:
    """(show a bar, its tqdm delay in seconds) for rollout's ``progress`` argument."""
    if progress is None:
        env = os.environ.get("MAICBF_PROGRESS", "").strip().lower()
        if env in ("0", "false", "no", "off"):
            return False, 0.0
        if env in ("1", "true", "yes", "on"):
            return True, 0.0
        return _interactive(), PROGRESS_DELAY_S
    if not isinstance(progress, (bool, np.bool_)):
        raise TypeError(f"progress must be True, False or None (auto), got {progress!r}")
    return bool(progress), 0.0


def _interactive() -> bool:
    """Someone is watching: stderr is a terminal (or a Jupyter kernel's), and this is not a pool
    worker (the comparison's workers: their bars would interleave). Log files, pytest's capture and
    Ray workers (stderr redirected) get no bar unless asked."""
    import multiprocessing

    if multiprocessing.parent_process() is not None:
        return False
    if "ipykernel" in sys.modules:
        return True
    try:
        return bool(sys.stderr.isatty())
    except (AttributeError, ValueError):  # replaced or closed stderr
        return False


def make_env(env_or_kwargs, safety=None, render: bool = False):
    """The env a rollout runs: a maicbf_env env (optionally wrapped) or one built from kwargs.
    Returns (env, built): ``built`` says whether this call made it (and so closes it)."""
    from .env import parallel_env

    built = isinstance(env_or_kwargs, dict)
    env = parallel_env(**env_or_kwargs, render_mode="rgb_array" if render else None) if built else env_or_kwargs
    if not hasattr(env.unwrapped, "swarm"):
        raise TypeError(f"rollout needs a maicbf_env environment or its kwargs, got {type(env).__name__}")
    return _with_filter(env, safety_config(safety)), built


def _with_filter(env, config):
    """``env`` wrapped in the filter ``config`` asks for (None: as it is); a ParallelEnv or a vector_env."""
    if config is None:
        return env
    from .wrappers import ICBFSafetyWrapper

    if isinstance(env, ICBFSafetyWrapper) or hasattr(env, "filter_actions"):
        raise ValueError("the env is already wrapped in a safety filter: pass safety=None")
    if type(config).__name__ == "PaperConfig":
        from .learning.paper_pipeline import PaperSafetyWrapper

        return PaperSafetyWrapper(env, config)
    # momentum="paper" is refused without its hook: rollout sets the policy's right after
    hook = _hook_set_by_rollout if (config.momentum == "paper" and config.deadlock_momentum) else None
    return ICBFSafetyWrapper(env, config=config, momentum_gradient=hook)


def _bind_momentum(env, pol, filtered: bool) -> None:
    """``FilterConfig(momentum="paper")``: the filter's gradient hook is the policy's own;
    ``PaperConfig(constraints="learned")``: the paper pipeline's constraint is the policy's certificate."""
    if filtered and getattr(env.filter_config, "constraints", "analytic") == "learned":
        env.set_certificate(pol)
    if filtered and getattr(env.filter_config, "momentum", "geometric") == "paper":
        grad = getattr(pol, "momentum_gradient", None)
        if grad is None:
            raise ValueError(
                f"FilterConfig(momentum='paper') needs a policy with momentum_gradient() "
                f"(grad_x c of its learned controller); {pol.name!r} has none"
            )
        env.set_momentum_gradient(grad)


def _hook_set_by_rollout():
    raise RuntimeError("rollout sets the momentum gradient hook from its policy before the first step")


def rollout(
    env_or_kwargs,
    policy,
    safety=None,
    steps: int | None = None,
    seed: int | None = 0,
    options: dict | None = None,
    progress: bool | None = None,
    frame_every: int = 0,
    policy_kwargs: dict | None = None,
    label: str | None = None,
    on_step: Callable[[int, Any], None] | None = None,
    num_envs: int | None = None,
    until_arrived: bool = False,
) -> EpisodeResult | list[EpisodeResult]:
    """Run one episode and return its metrics (``num_envs=E``: E scenes in one batch, a list back).

    env_or_kwargs: a maicbf_env ParallelEnv (wrapped in ``ICBFSafetyWrapper`` or not) or a dict of
        ``parallel_env`` options.
    policy: a ``BatchPolicy``, a registered name (``"nominal"``...), an SB3 model, a torch module or
        a callable on arrays or dicts (``maicbf_env.policies.as_policy``).
    safety: None (the env as given), ``"mpc-icbf"``, ``"nn+mpc"``, a ``FilterConfig`` or a dict of its
        options: wraps the env in ``ICBFSafetyWrapper``.  ``"paper"`` / ``"paper+backstop"`` (or a
        ``learning.paper_pipeline.PaperConfig``): the paper's own pipeline (the NN alone until its
        rollout predicts a collision, then the paper's MPC-ICBF; not the sound filter), without or
        with the sound filter after it; its triggers are ``filter_counters["paper_triggers"]``.
    steps: at most this many steps (default: until the env truncates, at its ``max_steps``).
    progress: a progress bar with an ETA on stderr. None (default): shown once the episode has run
        for ``PROGRESS_DELAY_S`` seconds (short episodes print nothing) when stderr is a terminal or
        a Jupyter kernel, not in pool workers; True: from the first step; False: never.
        ``MAICBF_PROGRESS=0`` / ``=1`` in the environment overrides the default (None) everywhere.
    frame_every: keep an RGB frame every k steps (k >= 1; needs an env built here or with
        ``render_mode="rgb_array"``).
    on_step: called as ``on_step(t, step_result)`` after every step (checks, logging), with the
        core's ``StepResult`` (arrays; the filter's report under ``filter_*`` info keys).
    until_arrived: end the episode at the first step on which every agent is at its goal (the
        paper's protocol: a cell stops early once all have arrived); ``steps`` in the result says
        where it ended.
    num_envs: evaluate E seeds (``seed``, ``seed + 1``, ...) as E scenes of one ``vector_env`` batch
        (``env_or_kwargs`` a dict of options or a ``vector_env``); returns one ``EpisodeResult`` per
        scene.  Unfiltered, each scene's metrics are bit for bit those of its own ``parallel_env``
        episode (for a policy that acts on each agent's observation alone); filtered, the filter
        sees the scenes side by side, so distances may differ from the single-scene run in the
        last bits (the tile offsets' rounding, ~1e-15 m).  Timings are the batch's per-scene
        share (batch time / E).
    """
    if num_envs is not None or getattr(getattr(env_or_kwargs, "unwrapped", None), "is_vector_swarm", False):
        if frame_every:
            raise ValueError("frame_every is not available with num_envs (no renderer for a batch of scenes)")
        return _rollout_scenes(
            env_or_kwargs,
            policy,
            safety,
            steps,
            seed,
            options,
            progress,
            policy_kwargs,
            label,
            on_step,
            num_envs,
            until_arrived,
        )
    if steps is not None and (not isinstance(steps, (int, np.integer)) or steps < 1):
        raise ValueError(f"steps must be a positive integer, got {steps!r}")
    if not isinstance(frame_every, (int, np.integer)) or frame_every < 0:
        raise ValueError(f"frame_every must be a non-negative integer, got {frame_every!r}")
    env, built = make_env(env_or_kwargs, safety, render=frame_every > 0)
    base = env.unwrapped
    swarm = base.swarm
    if frame_every and base.render_mode != "rgb_array":
        raise ValueError("frame_every needs an env with render_mode='rgb_array'")
    filtered = hasattr(env, "filter_actions")
    pol: BatchPolicy = make(policy, env, **(policy_kwargs or {})) if isinstance(policy, str) else as_policy(policy, env)
    _bind_momentum(env, pol, filtered)
    try:
        obs_d, _ = env.reset(seed=seed, options=options)
        obs = np.stack([obs_d[a] for a in base.possible_agents])
        pol.reset(swarm.n, seed)
        n_steps = swarm.config.max_steps if steps is None else min(int(steps), swarm.config.max_steps)
        policy_t = np.zeros(n_steps)
        filter_t = np.zeros(n_steps)
        frames = [] if frame_every else None
        iterator = range(n_steps)
        show, delay = _progress_mode(progress)
        if show:
            from tqdm import tqdm

            desc = label or f"{pol.name} {'filtered' if filtered else 'unfiltered'} N={swarm.n}"
            iterator = tqdm(
                iterator, desc=desc, unit="step", file=sys.stderr, leave=False, delay=delay, mininterval=0.5
            )
        t_start = time.perf_counter()
        done = 0
        for t in iterator:
            t0 = time.perf_counter()
            u = pol.act(obs)
            policy_t[t] = time.perf_counter() - t0
            if filtered:
                res = env.step_array(u)
                filter_t[t] = env.last_filter_time
            else:
                res = base.step_array(u)
            swarm.record_controller_time(policy_t[t] + filter_t[t])
            obs = res.obs
            done = t + 1
            if on_step is not None:
                on_step(t, res)
            if frames is not None and t % frame_every == 0:
                frames.append(base.render())
            if res.truncated.all() or res.terminated.all() or (until_arrived and res.info["reached"].all()):
                break
        wall = time.perf_counter() - t_start
        policy_t, filter_t = policy_t[:done], filter_t[:done]
        med = lambda a: float(np.median(a)) * 1e3 if len(a) else float("nan")
        return EpisodeResult(
            metrics=env.episode_metrics(),
            steps=done,
            n_agents=swarm.n,
            seed=seed,
            policy=pol.name,
            safety=env.filter_config.mode if filtered else "off",
            policy_ms_per_step=med(policy_t),
            filter_ms_per_step=med(filter_t) if filtered else 0.0,
            controller_ms_per_step=med(policy_t + filter_t),
            filter_counters=dict(env.filter_counters) if filtered else {},
            frames=frames,
            wall_s=wall,
        )
    finally:
        if built:
            env.close()
        elif env is not env_or_kwargs:
            env.detach()  # the filter this call put on the caller's env: its command slot is free again


def _rollout_scenes(
    env_or_kwargs,
    policy,
    safety,
    steps,
    seed,
    options,
    progress,
    policy_kwargs,
    label,
    on_step,
    num_envs,
    until_arrived=False,
) -> list[EpisodeResult]:
    """``rollout`` over the E scenes of one ``vector_env`` (auto-reset off: one episode each).  With
    ``until_arrived`` a scene's result is taken at its first all-arrived step (as its own rollout
    would end there) and the batch ends when every scene has arrived."""
    from .vector_env import vector_env

    if isinstance(env_or_kwargs, dict):
        if num_envs is None:
            raise ValueError("num_envs is needed to build a vector_env from options")
        env, built = vector_env(num_envs, autoreset=False, **env_or_kwargs), True
    else:
        env, built = env_or_kwargs, False
        if num_envs is not None and num_envs != env.unwrapped.num_envs:
            raise ValueError(f"num_envs={num_envs} but the vector_env given has {env.unwrapped.num_envs} scenes")
        if env.unwrapped.autoreset:
            raise ValueError("rollout needs a vector_env built with autoreset=False (one episode per scene)")
    config = safety_config(safety)
    if type(config).__name__ == "PaperConfig":
        raise ValueError("safety='paper' runs one scene at a time (num_envs=None)")
    env = _with_filter(env, config)
    base = env.unwrapped
    swarm = base.swarm
    E, N = swarm.num_envs, swarm.n
    filtered = hasattr(env, "filter_actions")
    pol: BatchPolicy = make(policy, env, **(policy_kwargs or {})) if isinstance(policy, str) else as_policy(policy, env)
    _bind_momentum(env, pol, filtered)
    obs, _ = env.reset(seed=seed, options=options)
    obs = obs.reshape(E * N, -1)
    pol.reset(E * N, seed)
    n_steps = swarm.config.max_steps if steps is None else min(int(steps), swarm.config.max_steps)
    policy_t, filter_t = np.zeros(n_steps), np.zeros(n_steps)
    iterator = range(n_steps)
    show, delay = _progress_mode(progress)
    if show:
        from tqdm import tqdm

        desc = label or f"{pol.name} {'filtered' if filtered else 'unfiltered'} {E} x N={N}"
        iterator = tqdm(iterator, desc=desc, unit="step", file=sys.stderr, leave=False, delay=delay, mininterval=0.5)
    t_start = time.perf_counter()
    done = 0
    ended_at = np.full(E, -1, dtype=np.int64)  # until_arrived: each scene's all-arrived step
    frozen: dict[int, dict] = {}
    for t in iterator:
        t0 = time.perf_counter()
        u = pol.act(obs)
        policy_t[t] = time.perf_counter() - t0
        obs, rew, term, trunc, info = env.step(np.asarray(u).reshape(E, N, -1))
        filter_t[t] = env.last_filter_time if filtered else 0.0
        swarm.record_controller_time(policy_t[t] + filter_t[t])
        obs = obs.reshape(E * N, -1)
        done = t + 1
        if on_step is not None:
            on_step(t, (obs, rew, term, trunc, info))
        if until_arrived:
            for k in np.flatnonzero(info["reached"].all(axis=1) & (ended_at < 0)):
                ended_at[k] = done
                frozen[k] = env.episode_metrics(int(k))
            if (ended_at > 0).all():
                break
        if trunc.all() or term.all():
            break
    wall = time.perf_counter() - t_start
    policy_t, filter_t = policy_t[:done] / E, filter_t[:done] / E
    med = lambda a: float(np.median(a)) * 1e3 if len(a) else float("nan")
    mode = env.filter_config.mode if filtered else "off"
    results = []
    for k in range(E):
        m = frozen.get(k) or env.episode_metrics(k)
        results.append(
            EpisodeResult(
                metrics=m,
                steps=int(ended_at[k]) if ended_at[k] > 0 else done,
                n_agents=N,
                seed=None if seed is None else seed + k,
                policy=pol.name,
                safety=mode,
                policy_ms_per_step=med(policy_t),
                filter_ms_per_step=med(filter_t) if filtered else 0.0,
                controller_ms_per_step=med(policy_t + filter_t),
                filter_counters={"mpc_icbf_triggers": m["mpc_icbf_triggers"]} if filtered else {},
                wall_s=wall / E,
            )
        )
    if built:
        env.close()
    elif env is not env_or_kwargs:
        env.detach()  # the filter this call put on the caller's env: its command slot is free again
    return results
