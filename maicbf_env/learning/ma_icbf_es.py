"""MA-ICBF's controller tuned by evolution strategies on the SWARM's progress through the filter.

    maicbf train ma-icbf --objective es --agents 64 --world maze --steps 400000 \\
        --init-from maicbf_env/checkpoints/ma-icbf_maze_m16.pt --zero-init --out runs/es_maze

Why: one agent's own choice explains R^2 = 0.03 of its progress through the filter
(``scripts/diagnostics/leverage_probe.py``), so every per-agent credit (the loss of eq. ``loss_h``,
its filter terms, advantage-weighted regression) is noise.  The hand altitude layers show that the
gain lies in a rule EVERY agent shares.  Evolution strategies score exactly that: one perturbation of the shared controller is
applied to every agent at once, and it is judged by the whole swarm's outcome.

The scheme is OpenAI-ES (Salimans et al. 2017) with antithetic pairs and common random numbers:

1. theta = the chosen parameters of the controller (``es.params``: its last layer, the whole
   head MLP, or every parameter), flattened.
2. Each generation draws ``es.pairs`` directions eps_i ~ N(0, I) and ``es.seeds`` env seeds; each
   candidate theta +- sigma eps_i runs the filtered closed loop (``ICBFSafetyWrapper``, the test
   settings) for ``es.horizon`` steps from each seed, every candidate from the same starts.
3. Fitness of a candidate = the swarm's mean route progress per agent-second, as a fraction of the
   envelope speed, minus ``es.w_trigger`` times the fraction of agent-steps the filter triggered and
   ``es.w_modified`` times the fraction whose proposal it changed, averaged over the seeds (a first
   run without the modified cost learned to fly faster against the speed envelope and let the
   filter trim it: 9% more reach, 3.7x the modified agent-steps).  ``es.reference="nominal"``: k(x)
   runs the same starts each generation and the costs apply only to the rates above k(x)'s
   (hinges), so the fitness asks for the most progress with no more filter work than k(x).  Route
   progress (``Swarm.remaining``, the maze route distance) is the smooth form of the reach rate: an
   agent that reaches its goal has made all of its progress.
4. Centred ranks over the 2 x ``es.pairs`` fitnesses; gradient
   g = sum_i (rank_i^+ - rank_i^-) eps_i / (2 es.pairs sigma); Adam ascent on theta.

``--zero-init`` with ``--init-from``: load both networks (the features of a controller trained by
the paper's loss) and zero the controller's last layer, so generation 0 is exactly k(x), the
baseline to beat.  The certificate is copied and not trained here (it shapes nothing in this
objective; the filter's guarantee never rests on it).  The budget ``cfg.steps`` counts every env
step of every candidate's episodes.

Measured (benchmarks/results/archive/learning_record.md): on the output layer, ES moves the swarm's
outcome along a trade-off between reach and filter work, and no run passed k(x) + the wrapper on
every count.  On the altitude convention (``convention.py``, ``--es-params convention``) it fits
the 10 numbers of ``nominal[rule=fitted-spread]``: a hand rule, not a learned MA-ICBF.
"""

from __future__ import annotations

import math
import sys
import time
from pathlib import Path

import numpy as np
import torch
from torch.nn.utils import parameters_to_vector, vector_to_parameters

from .training import TrainLog, evaluate

__all__ = ["es_parameters", "centred_ranks", "es_gradient", "swarm_fitness", "train_es"]

ES_PARAMS = ("last", "head", "all", "convention", "convention+last")


def es_parameters(controller, which: str, convention=None) -> list[torch.nn.Parameter]:
    """The parameters ES perturbs: the controller's ``last`` (output layer), ``head`` (the MLP after
    the PointNet encoders) or ``all``; ``convention`` (the learned altitude convention's) or
    ``convention+last``."""
    if which in ("convention", "convention+last"):
        if convention is None:
            raise ValueError(f"es_params {which!r} needs a controller with a learned convention (--convention)")
        extra = list(controller.head[-1].parameters()) if which == "convention+last" else []
        return list(convention.parameters()) + extra
    if which == "last":
        return list(controller.head[-1].parameters())
    if which == "head":
        return list(controller.head.parameters())
    if which == "all":
        return list(controller.parameters())
    raise ValueError(f"es_params must be one of {ES_PARAMS}, got {which!r}")


def centred_ranks(x: np.ndarray) -> np.ndarray:
    """Ranks scaled to [-0.5, 0.5] (ties broken by order): ES's fitness shaping, invariant to the
    fitness's scale and robust to one outlying episode."""
    x = np.asarray(x, dtype=float).ravel()
    if x.size < 2:
        return np.zeros_like(x)
    r = np.empty(x.size)
    r[np.argsort(x, kind="stable")] = np.arange(x.size)
    return r / (x.size - 1) - 0.5


def es_gradient(eps: np.ndarray, f_plus: np.ndarray, f_minus: np.ndarray, sigma: float) -> np.ndarray:
    """Antithetic ES estimate of grad E[F(theta + sigma eps)] from centred ranks: (P, D) directions,
    (P,) fitnesses of theta + sigma eps_i and theta - sigma eps_i."""
    P = len(eps)
    r = centred_ranks(np.concatenate([f_plus, f_minus]))
    return (r[:P] - r[P:]) @ eps / (2 * P * sigma)


def _remaining(sw, progress: str) -> np.ndarray:
    """Each agent's remaining distance: along its route (``Swarm.remaining``: horizontal route + |dz|)
    or its horizontal part only."""
    if progress == "route":
        return sw.remaining
    if progress == "horizontal":
        if sw.pos_dim != 3:
            return sw.remaining
        return sw.remaining - np.abs(sw.goals[:, 2] - sw.positions[:, 2])
    raise ValueError(f"es_progress must be 'route' or 'horizontal', got {progress!r}")


def swarm_fitness(
    env,
    policy,
    seeds,
    horizon: int,
    w_trigger: float,
    w_modified: float = 0.0,
    reference: dict | None = None,
    progress: str = "route",
    w_correction: float = 0.0,
) -> dict[str, float]:
    """Run ``policy`` through the wrapped ``env`` for ``horizon`` steps from each seed; the swarm's
    progress (fraction of the envelope speed, per agent-second), trigger rate, modified rate (the
    fraction of agent-steps whose proposal the filter changed) and fitness = progress - w_trigger
    trigger rate - w_modified modified rate, means over the seeds.  With ``reference`` (this
    function's result for another policy on the same seeds, e.g. k(x)), the costs apply only to
    the excess over the reference's rates: max(0, rate - rate_ref), a penalty form of "no more
    filter work than the reference".  ``progress``: "route" (3-D route distance, ``Swarm.remaining``)
    or "horizontal" (its horizontal part).  ``w_correction``: cost of the filter's mean correction per
    agent-step (``filter_correction``, the size of the change it made), hinged like the rates."""
    base = env.unwrapped
    sw = base.swarm
    dt, v = sw.config.dt, float(sw.model.v_max)
    prog, trig, mod, reach, corr = [], [], [], [], []
    for s in seeds:
        o, _ = env.reset(seed=int(s))
        obs = np.stack([o[a] for a in base.possible_agents])
        rem0 = _remaining(sw, progress)
        n_trig = n_mod = 0
        c_sum = 0.0
        reached = np.zeros(sw.n, dtype=bool)
        for _ in range(horizon):
            res = env.step_array(policy.act(obs))
            n_trig += int(np.count_nonzero(res.info["filter_triggered"]))
            n_mod += int(np.count_nonzero(res.info["filter_modified"]))
            c_sum += float(np.sum(res.info["filter_correction"]))
            reached |= res.info["reached"]
            obs = res.obs
            if res.truncated.any() or res.terminated.all():
                break
        prog.append(float(np.mean(rem0 - _remaining(sw, progress))) / (horizon * dt * v))
        trig.append(n_trig / (horizon * sw.n))
        mod.append(n_mod / (horizon * sw.n))
        corr.append(c_sum / (horizon * sw.n))
        reach.append(float(reached.mean()))
    p, t, m, c = float(np.mean(prog)), float(np.mean(trig)), float(np.mean(mod)), float(np.mean(corr))
    ct, cm, cc = t, m, c
    if reference is not None:
        ct, cm = max(0.0, t - reference["trigger_rate"]), max(0.0, m - reference["modified_rate"])
        cc = max(0.0, c - reference["correction_rate"])
    return {
        "progress": p,
        "trigger_rate": t,
        "modified_rate": m,
        "correction_rate": c,
        "reach": float(np.mean(reach)),
        "fitness": p - w_trigger * ct - w_modified * cm - w_correction * cc,
    }


def train_es(cfg, out, resume: bool = False, progress: bool = True, command: str | None = None):
    """OpenAI-ES on the filtered swarm (module notes).  ``cfg``: ``MAICBFConfig`` with objective "es";
    budget = ``cfg.steps`` env steps over all candidates' episodes."""
    from maicbf_env.env import parallel_env
    from maicbf_env.wrappers import FilterConfig, ICBFSafetyWrapper

    from .ma_icbf import MAICBFPolicy, _env_kwargs

    if resume:
        raise ValueError("--resume is not supported with --objective es (continue with --init-from OUT/last.pt)")
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    torch.manual_seed(cfg.seed)
    rng = np.random.default_rng(cfg.seed)
    env = ICBFSafetyWrapper(
        parallel_env(**_env_kwargs(cfg, max_steps=cfg.es.horizon + 1)),
        config=FilterConfig(mode=cfg.collect_safety or "mpc-icbf"),
    )
    sw = env.unwrapped.swarm
    lay, model = sw.layout, sw.model
    if cfg.convention.kind is not None and cfg.convention.bounds is None:
        from .ma_icbf import convention_limits

        c = sw.config
        cfg.convention.bounds = convention_limits(cfg.convention.kind, c.z_band, c.arena_height, c.agent_radius)
    if cfg.convention.kind == "spread" and cfg.convention.band is None:
        cfg.convention.band = tuple(float(v) for v in sw.config.z_band)
    policy = MAICBFPolicy(lay, model, cfg, sw.config.agent_radius)
    policy.load_initial_weights(zero_last_layer=cfg.zero_init or not cfg.init_from)  # generation 0 = k(x)
    policy.bind(env)
    nominal = None
    if cfg.es.reference == "nominal":
        from maicbf_env.policies import make

        nominal = make("nominal", env)
    elif cfg.es.reference is not None:
        raise ValueError(f"es.reference must be None or 'nominal', got {cfg.es.reference!r}")
    params = es_parameters(policy.controller, cfg.es.params, policy.convention)
    theta = parameters_to_vector(params).detach().double().numpy().copy()
    D, P = theta.size, cfg.es.pairs
    adam_m, adam_v = np.zeros(D), np.zeros(D)
    b1, b2 = 0.9, 0.999

    def set_theta(x: np.ndarray) -> None:
        with torch.no_grad():
            vector_to_parameters(torch.as_tensor(x, dtype=torch.float32), params)

    log = TrainLog(out)
    eval_kwargs = _env_kwargs(cfg, max_steps=cfg.eval_steps)
    eval_seeds = [10_000 + i for i in range(cfg.eval_seeds)]
    per_gen = (2 * P + (nominal is not None)) * cfg.es.seeds * cfg.es.horizon
    n_gen = max(1, cfg.steps // per_gen)
    t0 = time.perf_counter()
    step_done, gen = 0, 0

    def save(name: str):
        return policy.save(
            out / name,
            extra={
                "step": step_done,
                "wall_s": time.perf_counter() - t0,
                "command": command or "",
                "env_steps": step_done,
                "agent_samples": step_done * sw.n,
                "generation": gen,
            },
        )

    def do_eval(row):
        set_theta(theta)
        row.update(
            evaluate(policy, eval_kwargs, seeds=eval_seeds, safety="mpc-icbf", extra_keys=("mpc_icbf_triggers",))
        )
        policy.bind(env)  # rollout bound it to the evaluation env: back to the training swarm
        log.append(**row)
        log.plot(
            [
                "fitness_mean",
                "fitness_best",
                "progress_mean",
                "trigger_rate_mean",
                "eval_reach_rate",
                "eval_mpc_icbf_triggers",
            ],
            title=f"ma-icbf es, {cfg.agents} agents, {cfg.world}",
        )
        save("last.pt")
        save(f"step_{step_done}.pt")

    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(
            total=n_gen * per_gen,
            desc=f"ma-icbf es m={cfg.agents} {cfg.world}",
            unit="step",
            file=sys.stderr,
            mininterval=2.0,
        )
    eval_every_gen = max(1, math.ceil(cfg.eval_every / per_gen))
    do_eval({"step": 0, "generation": 0, "wall_s": 0.0})
    for gen in range(1, n_gen + 1):
        seeds = rng.integers(1 << 30, size=cfg.es.seeds)
        eps = rng.standard_normal((P, D))
        fits = {+1: [], -1: []}
        stats = []
        ref = None
        if nominal is not None:  # k(x) on the same starts: the rates not to exceed, and a progress yardstick
            ref = swarm_fitness(env, nominal, seeds, cfg.es.horizon, 0.0, progress=cfg.es.progress)
            step_done += cfg.es.seeds * cfg.es.horizon
            if bar is not None:
                bar.update(cfg.es.seeds * cfg.es.horizon)
        for i in range(P):
            for sign in (+1, -1):
                set_theta(theta + sign * cfg.es.sigma * eps[i])
                f = swarm_fitness(
                    env,
                    policy,
                    seeds,
                    cfg.es.horizon,
                    cfg.es.w_trigger,
                    cfg.es.w_modified,
                    ref,
                    progress=cfg.es.progress,
                    w_correction=cfg.es.w_correction,
                )
                fits[sign].append(f["fitness"])
                stats.append(f)
                step_done += cfg.es.seeds * cfg.es.horizon
                if bar is not None:
                    bar.update(cfg.es.seeds * cfg.es.horizon)
        fp, fm = np.array(fits[+1]), np.array(fits[-1])
        g = es_gradient(eps, fp, fm, cfg.es.sigma) - cfg.es.weight_decay * theta
        adam_m = b1 * adam_m + (1 - b1) * g
        adam_v = b2 * adam_v + (1 - b2) * g * g
        theta = theta + cfg.es.lr * (adam_m / (1 - b1**gen)) / (np.sqrt(adam_v / (1 - b2**gen)) + 1e-8)
        set_theta(theta)
        allf = np.concatenate([fp, fm])
        row = {
            "step": step_done,
            "generation": gen,
            "wall_s": round(time.perf_counter() - t0, 1),
            "fitness_mean": float(allf.mean()),
            "fitness_best": float(allf.max()),
            "fitness_spread": float(np.mean(np.abs(fp - fm))),
            "progress_mean": float(np.mean([s["progress"] for s in stats])),
            "trigger_rate_mean": float(np.mean([s["trigger_rate"] for s in stats])),
            "modified_rate_mean": float(np.mean([s["modified_rate"] for s in stats])),
            "correction_rate_mean": float(np.mean([s["correction_rate"] for s in stats])),
            "reach_mean": float(np.mean([s["reach"] for s in stats])),
            "theta_norm": float(np.linalg.norm(theta)),
            "grad_norm": float(np.linalg.norm(g)),
        }
        if ref is not None:  # comparable across generations: the candidates against k(x) on the same starts
            row.update(
                ref_progress=ref["progress"],
                ref_trigger_rate=ref["trigger_rate"],
                ref_modified_rate=ref["modified_rate"],
                progress_gain=row["progress_mean"] - ref["progress"],
                trigger_excess=row["trigger_rate_mean"] - ref["trigger_rate"],
                modified_excess=row["modified_rate_mean"] - ref["modified_rate"],
            )
        if policy.convention is not None:  # the learned rule in words: cruise altitude by heading
            row["convention"] = policy.convention.describe()
        if gen % eval_every_gen == 0 or gen == n_gen:
            do_eval(row)
        else:
            log.append(**row)
        if bar is not None:
            bar.write(
                f"gen {gen}: fitness {row['fitness_mean']:.4f} (best {row['fitness_best']:.4f}) "
                f"progress {row['progress_mean']:.4f} trig {row['trigger_rate_mean']:.4f} "
                f"mod {row['modified_rate_mean']:.4f} "
                f"|theta| {row['theta_norm']:.3f} eval reach {row.get('eval_reach_rate', float('nan')):.3f}"
            )
    if bar is not None:
        bar.close()
    env.close()
    save("final.pt")
    return policy
