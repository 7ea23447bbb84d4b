"""GCBF (Zhang, Garg, Fan, CoRL 2023): a graph control barrier function over the sensing graph,
learned with a distributed controller, as the public code (MIT-REALM/gcbf-pytorch) does it.

* The sensing graph: each agent's in-edges come from the agents and wall points within the sensing
  radius (1.0 m = 10 r, GCBF's ``comm_radius`` / ``drone_radius`` ratio; at most the K = 8 nearest
  agents and Kw = 4 wall points the env senses, GCBF's ``max_neighbors`` option).  Node features
  are the node kind (agent 0, wall point 1), edge features the relative state ``x_j - x_i``.  The
  graph is read from the observation's neighbour and wall blocks (``ObsLayout``), built in O(N)
  per step by the env's neighbour search, and kept padded as (N, K + Kw): never N x N.
* CBF: one GNN layer, message ``phi([x_i, x_j, e_ij])`` (spectral-normalised MLP), attention
  aggregation (a gate MLP, softmax over the in-edges), update ``gamma([aggr, x_i])``, then an MLP
  with tanh to one value ``h_i`` per agent.
* Controller: the same kind of layer (no spectral norm), its features with the reference control
  ``k(x)`` to an MLP that outputs a *residual*: ``u = clip(k(x) + residual)`` within the input
  limits (GCBF's env clamps its actions to their limits; here the limits are the paper's).
* Labels from distances: an agent is unsafe when a member is in collision (agents < 2r, walls < r)
  or within the warning zone (4r / 3r) with its velocity inside the collision cone of that member;
  safe when every member is beyond the warning zone.
* Loss: ``relu(h + eps)`` on unsafe agents, ``relu(-h + eps)`` on safe ones, ``relu(-h_dot - alpha h
  + eps)`` on all (``h_dot = (h(x') - h(x)) / dt`` with the links kept, every agent under its
  current action), and ``||residual||^2``; weights 1, 1, 0.5, 0.05 (SimpleDrone), alpha 1, eps 0.02.
  Both nets are updated together (Adam, gradient norm clipped to 1e-3), 10 inner iterations on
  balanced samples from the current and the older data.
  Exploration: the residual is zeroed (the nominal acts) with a probability that decays from 1 to 0.
* Test time: agents whose condition holds under the nominal input keep it; the others refine their
  residual with Adam (lr 0.1, at most 30 iterations, GCBF's random gradient noise x 30) on
  ``relu(-h_dot - alpha h)``.

What differs from the public code, and why:
* Widths are 1/32 of the public ones (2048 -> 64 hidden, 1024 -> 64 features): the public networks
  are 24 M parameters, neither trainable on this 2-core machine in minutes, nor shippable under
  1 MB, nor runnable at 1024 agents in milliseconds per step (19-43 s with random weights,
  ``benchmarks/bench_cbf_speed.py --public-widths``); 64 snapshots per inner
  iteration instead of ~300 graphs, for the same reason.
* The new-link correction of ``h_dot`` (a detached residue from re-linking the predicted graph) is
  left out: with K = 8 neighbours sensed to 1 m, links appear at the edge of the radius where they
  hardly move h.
* The refinement is decentralized (neighbours' inputs held at zero; the public ``apply`` steps the
  whole swarm's graph jointly) and each agent keeps the best residual it has seen, so refinement
  never increases its violation.
* The one-step prediction uses the env's exact discrete map; network inputs are scaled as MA-CBF's.
* Schedule for the budget: updates every 100 env steps (public 500), CBF learning rate 1e-3
  (public 3e-4; the actor's 1e-3 kept), 400-step scenes of 16 agents in a 4 m arena (SimpleDrone's
  2 m at half our agent radius); the residual penalty on the residual in units of the input limits.

    maicbf train gcbf --world maze --steps 24000 --out runs/gcbf_maze
    policy = maicbf_env.policies.load("gcbf", world="maze")
"""

from __future__ import annotations

import logging
import math
import sys
import time
from dataclasses import asdict
from pathlib import Path

import numpy as np
import torch

from maicbf_env.config_cli import add_config_arguments, build_config
from maicbf_env.dynamics import make_model
from maicbf_env.learning.cbf_common import (
    SnapshotBuffer,
    check_env_fits,
    checkpoint_note,
    load_optimizer_state,
    optimizer_state,
    reference_action,
    scene_neighbour_indices,
    shipped_checkpoint,
)
from maicbf_env.learning.checkpoint import CheckpointError, load_checkpoint, load_state, save_checkpoint
from maicbf_env.learning.training import TrainLog, evaluate, run_parser
from maicbf_env.obs import ObsLayout

from .gcbf_model import GcbfConfig, GcbfModel, GraphLayer, gcbf_loss, sensing_graph
from .gcbf_policy import GcbfObjective, GcbfPolicy

__all__ = [
    "GcbfConfig",
    "GraphLayer",
    "GcbfModel",
    "GcbfPolicy",
    "GcbfObjective",
    "gcbf_loss",
    "sensing_graph",
    "train",
    "load_policy",
    "train_cli",
]

METHOD = "gcbf"


# --------------------------------------------------------------------------- checkpoints
def _build(cfg: GcbfConfig, layout: ObsLayout, agent_radius: float, dt: float) -> GcbfModel:
    return GcbfModel(layout, make_model(cfg.dynamics, dt=dt), cfg, agent_radius)


def _weights(net: GcbfModel) -> dict:
    return {
        "cbf": {
            **{f"layer.{k}": v for k, v in net.cbf_layer.state_dict().items()},
            **{f"head.{k}": v for k, v in net.cbf_head.state_dict().items()},
        },
        "actor": {
            **{f"layer.{k}": v for k, v in net.actor_layer.state_dict().items()},
            **{f"head.{k}": v for k, v in net.actor_head.state_dict().items()},
        },
    }


def _load_weights(net: GcbfModel, state: dict, path) -> None:
    for part, layer, head in (("cbf", net.cbf_layer, net.cbf_head), ("actor", net.actor_layer, net.actor_head)):
        sd = state.get(part)
        if sd is None:
            raise CheckpointError(f"checkpoint {path} has no weights for {part!r}")
        load_state(layer, {k[6:]: v for k, v in sd.items() if k.startswith("layer.")}, path, f"{part} layer")
        load_state(head, {k[5:]: v for k, v in sd.items() if k.startswith("head.")}, path, f"{part} head")


def _save(path, net: GcbfModel, extra: dict, optim: dict | None = None) -> Path:
    state = _weights(net)
    if optim:
        state.update(optim)
    return save_checkpoint(
        path,
        method=METHOD,
        config=asdict(net.cfg),
        state=state,
        extra={"layout": net.layout.as_dict(), "agent_radius": net.agent_radius, "dt": net.model.dt, **extra},
    )


def _load_net(path) -> tuple[GcbfModel, dict]:
    ckpt = load_checkpoint(path, method=METHOD)
    extra = ckpt["extra"]
    try:
        cfg = GcbfConfig.from_dict(ckpt["config"]).validate()
        net = _build(cfg, ObsLayout(**extra["layout"]), float(extra["agent_radius"]), float(extra["dt"]))
    except (KeyError, TypeError, ValueError) as err:
        raise CheckpointError(f"checkpoint {path} has an unusable config: {err}") from None
    _load_weights(net, ckpt["state"], path)
    return net, ckpt


def load_policy(
    env=None, *, world: str = "maze", path=None, refine: bool = True, refine_iters: int | None = None, seed: int = 0
) -> GcbfPolicy:
    """The shipped GCBF policy for ``world`` (or the checkpoint at ``path``); ``env`` is checked
    to have the observation layout, dynamics and time step the checkpoint was trained on."""
    shipped = path is None
    path = Path(path) if path is not None else shipped_checkpoint(METHOD, world)
    net, ckpt = _load_net(path)
    if env is not None:
        check_env_fits(path, ckpt["extra"], env, net.cfg.dynamics, net.model.dt)
    pol = GcbfPolicy(net, refine=refine, refine_iters=refine_iters, seed=seed)
    # which file serves this world, and why (the maze checkpoint may serve the empty world)
    pol.checkpoint = path
    pol.checkpoint_note = checkpoint_note(METHOD, world if shipped else None, path, net.cfg.world)
    logging.getLogger(__name__).info(pol.checkpoint_note)
    return pol


# --------------------------------------------------------------------------- training
def train(
    config: GcbfConfig,
    out: str | Path = "runs/gcbf",
    resume: bool = False,
    progress: bool = True,
    threads: int = 1,
    command: str | None = None,
) -> Path:
    """Train GCBF off-policy from a replay buffer of whole-scene snapshots, collected from the
    ``n_envs`` scenes of one ``vector_env`` (``steps`` and ``update_every`` count scene steps: one
    array step = n_envs of them, each one snapshot; exploration is drawn per scene); writes OUT/last.pt
    (resumable; the buffer is not saved, it refills), OUT/final.pt (weights only), OUT/log.csv,
    OUT/curve.png.  Returns the path of final.pt."""
    cfg = config.validate()
    torch.set_num_threads(int(threads))
    torch.manual_seed(cfg.seed)
    rng = np.random.default_rng(cfg.seed)
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    from maicbf_env.vector_env import vector_env

    E, N = cfg.n_envs, cfg.n_agents
    env = vector_env(
        E,
        n_agents=N,
        world=cfg.world,
        dynamics=cfg.dynamics,
        area_size=cfg.area_size,
        max_steps=cfg.episode_steps,
        autoreset=False,
    )
    swarm = env.unwrapped.swarm  # VectorSwarm: (E N, ...) rows; E = 1 steps the Swarm itself
    net = _build(cfg, swarm.layout, swarm.config.agent_radius, swarm.model.dt).eval()  # train() only in updates
    cbf_params = list(net.cbf_layer.parameters()) + list(net.cbf_head.parameters())
    actor_params = list(net.actor_layer.parameters()) + list(net.actor_head.parameters())
    opt_c = torch.optim.Adam(cbf_params, lr=cfg.lr_cbf)
    opt_a = torch.optim.Adam(actor_params, lr=cfg.lr_actor)
    step, episode = 0, 0
    log = TrainLog(out, resume=resume)
    if cfg.init_from and not (resume and (out / "last.pt").is_file()):
        src, ck = _load_net(cfg.init_from)
        if src.layout.as_dict() != swarm.layout.as_dict():
            raise CheckpointError(f"--init-from {cfg.init_from}: its observation layout differs from this env's")
        _load_weights(net, ck["state"], cfg.init_from)  # a width mismatch fails here, naming the file
    if resume and (out / "last.pt").is_file():
        ck = load_checkpoint(out / "last.pt", method=METHOD)
        _load_weights(net, ck["state"], out / "last.pt")
        load_optimizer_state(opt_c, ck["state"].get("opt_cbf", {}))
        load_optimizer_state(opt_a, ck["state"].get("opt_actor", {}))
        step, episode = int(ck["extra"]["step"]), int(ck["extra"]["episode"])
    buf = SnapshotBuffer(cfg.buffer_size, cfg.n_agents, swarm.layout.dim, swarm.layout.n_neighbors, seed=cfg.seed)

    def reset_scenes():  # scene k of this batch of episodes: the (episode + k)-th training seed
        return swarm.reset(seed=[cfg.seed * 100_003 + episode + k for k in range(E)])[0]

    obs = reset_scenes()
    ep_t = 0
    collided = np.zeros(E * N, bool)
    window: dict[str, list[float]] = {}
    t0 = time.perf_counter()
    wall_before = float(log.rows[-1]["wall_s"]) if log.rows and "wall_s" in log.rows[-1] else 0.0
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=cfg.steps, initial=step, desc="gcbf", unit="step", file=sys.stderr, smoothing=0.05)
    next_log = (step // cfg.log_every + 1) * cfg.log_every
    next_eval = (step // cfg.eval_every + 1) * cfg.eval_every if cfg.eval_every else None
    since_update = 0
    while step < cfg.steps:
        idx = scene_neighbour_indices(swarm)  # (E, N, K), scene-local
        u_ref = reference_action(net.model, net.layout, obs).astype(np.float32)
        with torch.no_grad():
            o_t, ur_t = torch.from_numpy(obs), torch.from_numpy(u_ref)
            g = net.graph(o_t)
            res = net.residual(g, ur_t)
            # exploration (Trainer.train): the nominal acts with probability 1 - step / steps, per scene
            nominal = rng.random(E) < cfg.explore_start * (1.0 - step / cfg.steps)
            res = torch.where(torch.from_numpy(np.repeat(nominal, N)).unsqueeze(-1), torch.zeros_like(res), res)
            u = net.action(ur_t, res)
            unsafe, _ = net.labels(o_t, g)
        buf.add_scenes(obs.reshape(E, N, -1), idx, unsafe.reshape(E, N).any(-1).numpy())
        r = swarm.step(u.double().numpy())
        collided |= r.info["collision_agent"] | r.info["collision_wall"]
        obs = r.obs
        step += E
        ep_t += 1
        since_update += E
        if ep_t >= cfg.episode_steps:
            window.setdefault("episode_safe_rate", []).append(1.0 - collided.mean())
            window.setdefault("episode_reach_rate", []).append(float(r.info["reached"].mean()))
            episode += E
            obs = reset_scenes()
            collided[:] = False
            ep_t = 0
        if since_update >= cfg.update_every:
            net.train()
            for _ in range(cfg.inner_iter):
                # half from the data since the last update, half from the older memory (when there is any)
                older = buf.size > since_update
                n_cur = cfg.batch_snapshots // 2 if older else cfg.batch_snapshots
                parts = [buf.sample(n_cur, balanced=True, newest=since_update)]
                if older:
                    parts.append(buf.sample(cfg.batch_snapshots - n_cur, balanced=True, skip_newest=since_update))
                batch = {k: torch.cat([p[k] for p in parts]) for k in parts[0]}
                ur_b = reference_action(net.model, net.layout, batch["obs"].numpy()).astype(np.float32)
                ur_b = torch.from_numpy(ur_b)
                loss, stats = gcbf_loss(net, batch["obs"], batch["idx"], ur_b)
                opt_c.zero_grad(set_to_none=True)
                opt_a.zero_grad(set_to_none=True)
                loss.backward()
                torch.nn.utils.clip_grad_norm_(cbf_params, cfg.grad_clip)
                torch.nn.utils.clip_grad_norm_(actor_params, cfg.grad_clip)
                opt_c.step()
                opt_a.step()
                for k, v in stats.items():
                    if not math.isnan(v):
                        window.setdefault(k, []).append(v)
            net.eval()
            since_update = 0
        if bar is not None:
            bar.update(E)
        if step >= next_log or step >= cfg.steps:
            row = {"step": step, "episode": episode, "wall_s": round(wall_before + time.perf_counter() - t0, 1)}
            row.update({k: float(np.mean(v)) for k, v in window.items()})
            if next_eval is not None and step >= next_eval:
                eval_env = {
                    "n_agents": cfg.eval_agents,
                    "world": cfg.world,
                    "dynamics": cfg.dynamics,
                    "max_steps": cfg.eval_steps,
                }
                row.update(evaluate(GcbfPolicy(net, refine=True), eval_env, seeds=[10_000]))
                next_eval += cfg.eval_every
            log.append(**row)
            log.plot(
                [
                    "loss",
                    "acc_unsafe",
                    "acc_safe",
                    "acc_h_dot",
                    "l_action",
                    "eval_collision_avoidance_pct",
                    "eval_reach_rate",
                ],
                title="GCBF training",
            )
            window = {}
            next_log += cfg.log_every
            _save(
                out / "last.pt",
                net,
                extra={"step": step, "episode": episode},
                optim={"opt_cbf": optimizer_state(opt_c), "opt_actor": optimizer_state(opt_a)},
            )
            if bar is not None:
                bar.set_postfix(loss=f"{row.get('loss', float('nan')):.3f}")
    if bar is not None:
        bar.close()
    env.close()
    return _save(
        out / "final.pt",
        net,
        extra={
            "command": command or "",
            "step": step,
            "episode": episode,
            "wall_s": round(wall_before + time.perf_counter() - t0, 1),
        },
    )


def parser():
    p = run_parser(METHOD, "train GCBF on maicbf_env")
    add_config_arguments(p, GcbfConfig)
    return p


def train_cli(argv: list[str] | None = None) -> int:
    """``maicbf train gcbf ...``: every option a field of ``GcbfConfig``."""
    argv = sys.argv[1:] if argv is None else list(argv)
    p = parser()
    a = p.parse_args(argv)
    cfg = build_config(GcbfConfig, a, p)
    if cfg.init_from is not None and not Path(cfg.init_from).is_file():
        p.error(f"--init-from: no checkpoint at {cfg.init_from!r}")
    path = train(
        cfg,
        out=a.out,
        resume=a.resume,
        progress=not a.quiet,
        threads=a.threads,
        command=" ".join(["maicbf", "train", METHOD, *argv]),
    )
    print(f"gcbf: wrote {path} (log {Path(a.out) / 'log.csv'}, curve {Path(a.out) / 'curve.png'})")
    return 0


if __name__ == "__main__":
    raise SystemExit(train_cli(sys.argv[1:]))
