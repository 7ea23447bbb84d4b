"""MA-ICBF's controller trained on the progress of the FILTERED action (measured, not shipped).

    maicbf train ma-icbf --objective filtered-progress --agents 64 --world maze --steps 30000 \\
        --init-certificate maicbf_env/checkpoints/ma-icbf_maze_m16.pt --out runs/fp_maze_m64

Why: in the maze at n = 256 the filter's wall rows cost k(x)
nothing and its agent-pair rows cost all of the reach (``scripts/diagnostics/diagnose_reach.py``); the loss
of eq. ``loss_h`` only ever sees the filter's one-step correction, and imitating it teaches
braking.  Here the controller is judged by what it buys through the filter over the next seconds.

The scheme is advantage-weighted regression (AWR, Peng et al. 2019) on the filtered env:

1. Collect: the current controller u = k(x) + delta(x) runs through ``ICBFSafetyWrapper`` (the
   filter in the loop, the same settings as at test time) with persistent, structured exploration
   per agent: for a random segment of 20-60 steps the agent aims ``lat`` metres to the side of its
   waypoint (across its direction of travel) and flies at ``speed`` times k(x)'s cruise speed;
   ``e = k_{speed}(x; waypoint + lat) - k(x)`` is added to the proposal.  A quarter of the
   segments carry no exploration.
2. Score every agent-step by what the agent got through the filter over the next ``horizon``
   steps: its own progress along the maze route (metres) minus ``corr_penalty`` times the filter's
   corrections to its proposals (so triggers and corrections cost).
3. Baseline V(x) (same encoder, one output) by regression on those returns; advantage A = R - V.
4. The controller regresses on the executed residual delta_old(x) + e, weighted by
   exp(A / (beta std A)) (clipped at 20): deviations that bought progress through the filter are
   kept, the others are not.  Repeat from 1 with the new controller.

``filtered_progress.paired`` (``--fp-paired``): the advantage from paired branches with common random numbers
instead of a value baseline.  The swarm (env + filter, ``copy.deepcopy``) is snapshotted; a random
``filtered_progress.probe_frac`` of the agents explore with (lat, speed) in one branch and with the mirrored
(-lat, 2 - speed) in the other, every other agent runs the controller unperturbed in both, for
``horizon`` steps; A_i = R_i(+) - R_i(-) compares the same agent in the same traffic.  Both
branches' states enter the regression, weighted exp(+-A / (beta std A)).  The main trajectory
continues from the (+) branch.  This cuts the variance that the other agents' exploration adds
to an agent's return (a first run with the value baseline learned to fly slower).

The certificate h(x, u) is not trained here: it is copied from ``--init-certificate`` (it shapes
nothing in this objective, and the filter's guarantee never rests on it).
"""

from __future__ import annotations

import math
import sys
import time
from pathlib import Path

import numpy as np
import torch

from .nets import ControllerNet, obs_scale
from .training import TrainLog, evaluate

__all__ = ["exploration_residual", "segment_noise", "horizon_returns", "awr_weights", "train_progress"]


def exploration_residual(
    model, layout, obs: np.ndarray, lat: np.ndarray, speed: np.ndarray, fade: float = 1.0
) -> np.ndarray:
    """(N, m) e = k_speed(x; waypoint shifted ``lat`` m to the right of travel) - k(x) for the
    quadrotor's saturated LQR (``model.nominal``): ``speed`` scales its saturation radius, i.e. its
    cruise speed.  On the last leg (the waypoint is the goal) the shift fades out between 2 ``fade``
    and ``fade`` metres from the goal, as ``NominalPolicy(keep_right=...)`` does."""
    if model.name != "quadrotor":
        raise ValueError(
            f"the filtered-progress objective's exploration is written for the quadrotor, not {model.name!r}"
        )
    x = layout.own_state(obs).astype(float)
    wp = layout.waypoint_rel(obs).astype(float)
    xy = wp[:, :2]
    dist = np.linalg.norm(xy, axis=1)
    goal_xy = -layout.goal_error(obs)[:, :2].astype(float)
    last = np.linalg.norm(goal_xy - xy, axis=1) < 1e-4
    scale = np.where(last, np.clip((dist - fade) / fade, 0.0, 1.0), 1.0) * lat
    unit = xy / np.maximum(dist, 1e-9)[:, None]
    wp2 = wp.copy()
    wp2[:, 0] += unit[:, 1] * scale
    wp2[:, 1] -= unit[:, 0] * scale
    k0 = model.nominal(-wp, x)
    e = -wp2[:, :2]
    n = np.linalg.norm(e, axis=1, keepdims=True)
    e = e * np.minimum(1.0, (model.e_max_xy * speed)[:, None] / np.maximum(n, 1e-12))
    K3 = model._K3
    k1 = k0.copy()
    k1[:, 0] = -(K3[0] * e[:, 0] + K3[1] * x[:, 3] + K3[2] * x[:, 6])
    k1[:, 1] = -(K3[0] * e[:, 1] + K3[1] * x[:, 4] + K3[2] * x[:, 7])
    return k1 - k0


class segment_noise:
    """Per-agent exploration parameters, piecewise constant over random segments."""

    def __init__(
        self,
        n: int,
        rng: np.random.Generator,
        lat: float,
        speed: tuple[float, float],
        seg: tuple[int, int] = (20, 60),
        quiet: float = 0.25,
    ):
        self.n, self.rng, self.lat_max, self.speed_rng, self.seg, self.quiet = n, rng, lat, speed, seg, quiet
        self.lat, self.speed = np.zeros(n), np.ones(n)
        self.left = np.zeros(n, dtype=np.int64)

    def step(self) -> tuple[np.ndarray, np.ndarray]:
        new = self.left <= 0
        k = int(new.sum())
        if k:
            quiet = self.rng.random(k) < self.quiet
            self.lat[new] = np.where(quiet, 0.0, self.rng.uniform(-self.lat_max, self.lat_max, k))
            self.speed[new] = np.where(quiet, 1.0, self.rng.uniform(*self.speed_rng, k))
            self.left[new] = self.rng.integers(self.seg[0], self.seg[1] + 1, k)
        self.left -= 1
        return self.lat, self.speed


def horizon_returns(progress: np.ndarray, correction: np.ndarray, horizon: int, corr_penalty: float) -> np.ndarray:
    """(T - horizon + 1, N) sum over the next ``horizon`` steps of progress - corr_penalty * correction
    (rows t: steps t .. t + horizon - 1)."""
    r = progress - corr_penalty * correction
    c = np.concatenate([np.zeros((1, r.shape[1])), np.cumsum(r, axis=0)], 0)
    return c[horizon:] - c[:-horizon]


def awr_weights(adv: np.ndarray, beta: float, clip: float = 20.0) -> np.ndarray:
    """exp(A / (beta std A)), clipped at ``clip``, normalised to mean 1."""
    s = float(np.std(adv)) or 1.0
    w = np.minimum(np.exp(adv / (beta * s)), clip)
    return w / w.mean()


def _fit(
    net,
    inputs: torch.Tensor,
    target: torch.Tensor,
    weight: torch.Tensor,
    steps: int,
    batch: int,
    lr: float,
    gen: torch.Generator,
    scale: torch.Tensor,
) -> float:
    opt = torch.optim.Adam(net.parameters(), lr=lr)
    n = len(inputs)
    last = float("nan")
    for _ in range(steps):
        idx = torch.randint(0, n, (min(batch, n),), generator=gen)
        pred = net(inputs[idx])
        loss = (weight[idx] * (((pred - target[idx]) / scale) ** 2).sum(-1)).mean()
        opt.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(net.parameters(), 10.0)
        opt.step()
        last = float(loss.detach())
    return last


def _branch(env, policy, model, lay, obs, lat, speed, H, stride, probe):
    """Run ``H`` steps of the controller + exploration (lat, speed) through the filter from
    ``obs``; returns (obs, the probed agents' observations / targets every ``stride`` steps,
    their summed progress and corrections, modified agent-steps)."""
    sw = env.unwrapped.swarm
    rem = sw.remaining
    prog = np.zeros(sw.n)
    corr = np.zeros(sw.n)
    X, Y = [], []
    n_mod = 0
    for k in range(H):
        with torch.no_grad():
            o = torch.as_tensor(obs, dtype=torch.float32)
            d_old = policy.controller(o).double().numpy()
            k0 = policy.nominal.from_obs(o, lay).double().numpy()
        e = exploration_residual(model, lay, obs, lat, speed)
        if k % stride == 0:
            X.append(obs[probe].astype(np.float32))
            Y.append((d_old + e)[probe].astype(np.float32))
        res = env.step_array(k0 + d_old + e)
        rem2 = sw.remaining
        prog += rem - rem2
        rem = rem2
        corr += res.info["filter_correction"]
        n_mod += int(res.info["filter_modified"].sum())
        obs = res.obs
    return obs, X, Y, prog[probe], corr[probe], n_mod


def collect_paired(env, policy, rng, cfg, T: int, carry: dict):
    """Paired-branch samples over ``T`` main-trajectory steps (module notes): (X, Y, A) for the
    (+) and (-) branches stacked, the mean branch return, the modified fraction, env steps used.
    The main trajectory carries over between calls (``carry``) and restarts when the episode
    (the env's ``max_steps``) would end within a branch: the traffic of whole episodes is seen."""
    import copy

    base = env.unwrapped
    sw = base.swarm
    model, lay = sw.model, sw.layout
    H, stride = cfg.filtered_progress.horizon, 2
    obs = carry.get("obs")
    Xs, Ys, As, rets = [], [], [], []
    n_mod, used = 0, 0
    for _ in range(max(1, T // H)):
        if obs is None or sw.t + H > sw.config.max_steps:
            o, _ = env.reset(seed=int(rng.integers(1 << 30)))
            obs = np.stack([o[a] for a in base.possible_agents])
        free = np.flatnonzero(~sw.reached_once) if hasattr(sw, "reached_once") else np.arange(sw.n)
        k = max(1, int(round(cfg.filtered_progress.probe_frac * len(free)))) if len(free) else 0
        if k == 0:
            break
        probe = np.sort(rng.choice(free, size=k, replace=False))
        lat, speed = np.zeros(sw.n), np.ones(sw.n)
        lat[probe] = rng.uniform(-cfg.filtered_progress.lat, cfg.filtered_progress.lat, k)
        speed[probe] = rng.uniform(*cfg.filtered_progress.speed, k)
        snap = copy.deepcopy(env)  # env + filter state: the (-) branch starts from the same swarm
        obs_m, Xm, Ym, pm, cm, nm = _branch(snap, policy, model, lay, obs, -lat, 2.0 - speed, H, stride, probe)
        obs, Xp, Yp, pp, cp, npl = _branch(env, policy, model, lay, obs, lat, speed, H, stride, probe)
        del snap, obs_m
        Rp, Rm = pp - cfg.filtered_progress.corr_penalty * cp, pm - cfg.filtered_progress.corr_penalty * cm
        A = Rp - Rm
        Xs += Xp + Xm
        Ys += Yp + Ym
        As += [A] * len(Xp) + [-A] * len(Xm)
        rets += [Rp.mean(), Rm.mean()]
        n_mod += nm + npl
        used += 2 * H
    carry["obs"] = obs
    return (
        np.concatenate(Xs),
        np.concatenate(Ys),
        np.concatenate(As),
        float(np.mean(rets)),
        n_mod / max(1, used * sw.n),
        used,
    )


def train_progress(cfg, out, resume: bool = False, progress: bool = True, command: str | None = None):
    """AWR on the filtered env (module notes).  ``cfg``: ``MAICBFConfig`` with objective
    "filtered-progress"; budget = ``cfg.steps`` env steps (swarm steps), in rounds of
    ``cfg.episode_steps`` steps."""
    from maicbf_env.env import parallel_env
    from maicbf_env.wrappers import FilterConfig, ICBFSafetyWrapper

    from .ma_icbf import MAICBFPolicy, _env_kwargs

    if resume:
        raise ValueError(
            "--resume is not supported with --objective filtered-progress (rounds are short: "
            "continue with --init-from OUT/last.pt)"
        )
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    torch.manual_seed(cfg.seed)
    rng = np.random.default_rng(cfg.seed)
    gen = torch.Generator().manual_seed(cfg.seed)
    env = ICBFSafetyWrapper(
        parallel_env(**_env_kwargs(cfg)), config=FilterConfig(mode=cfg.collect_safety or "mpc-icbf")
    )
    base = env.unwrapped
    sw = base.swarm
    lay, model = sw.layout, sw.model
    policy = MAICBFPolicy(lay, model, cfg, sw.config.agent_radius)
    policy.load_initial_weights(zero_last_layer=cfg.zero_init or not cfg.init_from)
    value = ControllerNet(lay, obs_scale(lay, model, cfg.pos_scale), np.ones(1), cfg.point_hidden, cfg.hidden)
    log = TrainLog(out)
    umax = torch.as_tensor(model.u_limit, dtype=torch.float32)
    H, stride = cfg.filtered_progress.horizon, 2
    eval_kwargs = _env_kwargs(cfg, max_steps=cfg.eval_steps)
    eval_seeds = [10_000 + i for i in range(cfg.eval_seeds)]
    t0 = time.perf_counter()
    step_done, rnd = 0, 0
    n_rounds = max(1, math.ceil(cfg.steps / cfg.episode_steps))

    def save(name: str):
        return policy.save(
            out / name,
            extra={
                "step": step_done,
                "wall_s": time.perf_counter() - t0,
                "command": command or "",
                "env_steps": step_done,
                "agent_samples": step_done * sw.n,
                "round": rnd,
            },
        )

    def do_eval(row):
        row.update(
            evaluate(policy, eval_kwargs, seeds=eval_seeds, safety="mpc-icbf", extra_keys=("mpc_icbf_triggers",))
        )
        log.append(**row)
        log.plot(
            [
                "ret_mean",
                "adv_weight_max",
                "loss_policy",
                "loss_value",
                "eval_reach_rate",
                "eval_mpc_icbf_triggers",
                "frac_modified",
            ],
            title=f"ma-icbf filtered-progress, {cfg.agents} agents, {cfg.world}",
        )
        save("last.pt")
        save(f"step_{step_done}.pt")

    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(
            total=cfg.steps,
            desc=f"ma-icbf fp m={cfg.agents} {cfg.world}",
            unit="step",
            file=sys.stderr,
            mininterval=2.0,
        )

    def end_round(row, head: str):
        """Evaluate every eval_every env steps (and at the end), log the round, show it."""
        if rnd % max(1, cfg.eval_every // cfg.episode_steps) == 0 or step_done >= cfg.steps:
            do_eval(row)
        else:
            log.append(**row)
        if bar is not None:
            bar.write(
                f"round {rnd}: {head} modified {row['frac_modified']:.3f} "
                f"reach {row.get('eval_reach_rate', float('nan')):.3f}"
            )

    do_eval({"step": 0, "wall_s": 0.0})
    carry: dict = {}
    for rnd in range(1, n_rounds + 1):
        T = min(cfg.episode_steps, cfg.steps - step_done)
        if T <= H:
            break
        if cfg.filtered_progress.paired:
            X, Y, A, ret, frac_mod, used = collect_paired(env, policy, rng, cfg, T // 2, carry)
            step_done += used
            if bar is not None:
                bar.update(used)
            w = awr_weights(A, cfg.filtered_progress.beta)
            lp = _fit(
                policy.controller,
                torch.from_numpy(X),
                torch.from_numpy(Y),
                torch.from_numpy(w.astype(np.float32)),
                cfg.filtered_progress.fit_steps,
                1024,
                cfg.lr,
                gen,
                umax,
            )
            row = {
                "step": step_done,
                "round": rnd,
                "wall_s": round(time.perf_counter() - t0, 1),
                "samples": len(X),
                "ret_mean": ret,
                "adv_abs_mean": float(np.abs(A).mean()),
                "adv_weight_max": float(w.max()),
                "loss_policy": lp,
                "frac_modified": frac_mod,
            }
            end_round(row, f"branch return {ret:.4f} |A| {row['adv_abs_mean']:.4f}")
            continue
        noise = segment_noise(sw.n, rng, cfg.filtered_progress.lat, cfg.filtered_progress.speed)
        o, _ = env.reset(seed=int(rng.integers(1 << 30)))
        obs = np.stack([o[a] for a in base.possible_agents])
        rem = sw.remaining
        obs_k, tgt_k, t_k = [], [], []
        prog = np.zeros((T, sw.n))
        corr = np.zeros((T, sw.n))
        reached = np.zeros((T, sw.n), dtype=bool)
        n_mod = 0
        for t in range(T):
            with torch.no_grad():
                d_old = policy.controller(torch.as_tensor(obs, dtype=torch.float32)).double().numpy()
            lat, speed = noise.step()
            e = exploration_residual(model, lay, obs, lat, speed)
            u = policy.nominal.from_obs(torch.as_tensor(obs, dtype=torch.float32), lay).double().numpy() + d_old + e
            if t % stride == 0:
                obs_k.append(obs.astype(np.float32))
                tgt_k.append((d_old + e).astype(np.float32))
                t_k.append(t)
            res = env.step_array(u)
            rem2 = sw.remaining
            prog[t] = rem - rem2
            rem = rem2
            corr[t] = res.info["filter_correction"]
            n_mod += int(res.info["filter_modified"].sum())
            reached[t] = res.info["reached"]
            obs = res.obs
            if bar is not None:
                bar.update(1)
        step_done += T
        R = horizon_returns(prog, corr, H, cfg.filtered_progress.corr_penalty)  # (T - H + 1, N)
        keep_t = [i for i, t in enumerate(t_k) if t < len(R)]
        X = np.concatenate([obs_k[i] for i in keep_t])
        Y = np.concatenate([tgt_k[i] for i in keep_t])
        Rt = np.concatenate([R[t_k[i]] for i in keep_t])
        # agents already at their goal have nothing to learn (and no progress to make)
        done = np.concatenate([reached[t_k[i]] for i in keep_t])
        X, Y, Rt = X[~done], Y[~done], Rt[~done]
        Xt = torch.from_numpy(X)
        Rtt = torch.from_numpy(Rt.astype(np.float32))[:, None]
        ones = torch.ones(len(X))
        lv = _fit(
            value,
            Xt,
            Rtt,
            ones,
            cfg.filtered_progress.fit_steps,
            1024,
            1e-3,
            gen,
            torch.ones(1) * float(Rt.std() or 1.0),
        )
        with torch.no_grad():
            V = torch.cat([value(Xt[i : i + 8192]) for i in range(0, len(Xt), 8192)]).squeeze(-1).numpy()
        adv = Rt - V
        w = awr_weights(adv, cfg.filtered_progress.beta)
        lp = _fit(
            policy.controller,
            Xt,
            torch.from_numpy(Y),
            torch.from_numpy(w.astype(np.float32)),
            cfg.filtered_progress.fit_steps,
            1024,
            cfg.lr,
            gen,
            umax,
        )
        row = {
            "step": step_done,
            "round": rnd,
            "wall_s": round(time.perf_counter() - t0, 1),
            "samples": len(X),
            "ret_mean": float(Rt.mean()),
            "ret_std": float(Rt.std()),
            "value_r2": float(1 - np.var(adv) / max(np.var(Rt), 1e-12)),
            "adv_weight_max": float(w.max()),
            "loss_value": lv,
            "loss_policy": lp,
            "frac_modified": n_mod / (T * sw.n),
        }
        end_round(row, f"return {row['ret_mean']:.4f} (V r2 {row['value_r2']:.2f})")
    if bar is not None:
        bar.close()
    env.close()
    save("final.pt")
    return policy
