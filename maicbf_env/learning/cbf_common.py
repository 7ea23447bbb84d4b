"""What the learned-certificate baselines (MA-CBF, GCBF) share (torch).

Both learn a decentralized barrier over an agent's *members*: the sensed neighbour agents and the
sensed wall points, each given as a relative state ``x_member - x_i`` (walls as static agents at the
agent's own height, so a wall member's relative velocity and tilt are ``-v_i, -s_i``).  The members
come straight from the observation through ``ObsLayout`` (the K nearest agents and Kw nearest wall
points the env already found with its O(N) neighbour search), so every tensor here is
``(..., N, M = K + Kw, ...)``: the sensing graph in padded adjacency form, never an N x N matrix.

    members = members_from_obs(layout, obs, radius=1.0)                 # (.., M, n) + masks
    nxt = step_members(layout, A, B, obs, members, u_i, u_nb)           # one-step prediction
    danger, safe = member_labels(members, agent=(0.2, 0.4), wall=(0.1, 0.3))
    buf = SnapshotBuffer(capacity, n_agents, obs_dim, K)   # whole-swarm snapshots in MA-ICBF's RingBuffer

The test-time refinement (``refine_sgd``, ``refine_adam``, ``refine_actions``) lives in
``cbf_refine`` and is re-exported here.

Training needs the neighbours' *actions* in the one-step prediction of the barrier (the joint
derivative condition of both papers), so the buffer stores whole-swarm snapshots with the
neighbours' global indices (``Swarm.neighbors``, the same search and order as the observation).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import numpy as np
import torch

from maicbf_env.obs import ObsLayout

from .buffer import RingBuffer
from .checkpoint import load_optimizer_state, optimizer_state
from .cbf_refine import linear_layers, mlp_backward, mlp_forward, refine_actions, refine_adam, refine_sgd

__all__ = [
    "Members",
    "members_from_obs",
    "step_members",
    "member_labels",
    "gather_neighbour_actions",
    "FlatMembers",
    "flatten_members",
    "FlatStep",
    "segment_sum",
    "segment_softmax",
    "frozen",
    "state_scale",
    "sparse_apply",
    "SnapshotBuffer",
    "neighbour_indices",
    "refine_actions",
    "reference_action",
    "optimizer_state",
    "load_optimizer_state",
    "shipped_checkpoint",
    "check_env_fits",
    "scene_neighbour_indices",
    "refine_sgd",
    "refine_adam",
    "linear_layers",
    "mlp_forward",
    "mlp_backward",
]


@dataclass
class Members:
    """The sensing graph of every agent, padded: members (..., M, n), agents first, then walls."""

    rel: torch.Tensor  # (..., M, n) x_member - x_i (zeros where absent)
    mask: torch.Tensor  # (..., M) bool: present and within the radius
    is_wall: torch.Tensor  # (M,) bool: the slot pattern (K agent slots, then Kw wall slots)
    dist: torch.Tensor  # (..., M) centre distance (agents: 3-D; walls: xy to the nearest wall point); inf where absent

    def select(self, rows: torch.Tensor) -> "Members":
        """The members of a subset of agents (rows index the leading agent dimension)."""
        return Members(rel=self.rel[rows], mask=self.mask[rows], is_wall=self.is_wall, dist=self.dist[rows])


def _dist(layout: ObsLayout, rel: torch.Tensor) -> torch.Tensor:
    return torch.linalg.vector_norm(rel[..., list(layout.pos_idx)], dim=-1)


def members_from_obs(
    layout: ObsLayout, obs: torch.Tensor, radius: float, walls: bool = True, wall_radius: float | None = None
) -> Members:
    """Members of each agent from its observation: neighbours within ``radius`` (the K nearest the
    env sensed), wall points within ``wall_radius`` (default ``radius``) as static agents."""
    s = layout.structured(obs)
    n = layout.n_state
    rel_a = s.neighbours
    d_a = _dist(layout, rel_a)
    mask_a = s.neighbour_mask & (d_a <= radius)
    parts, masks, kinds = [rel_a], [mask_a], [torch.zeros(layout.n_neighbors, dtype=torch.bool)]
    if walls and layout.n_wall_obs:
        own = s.own
        Kw = layout.n_wall_obs
        rel_w = (-own).unsqueeze(-2).expand(*own.shape[:-1], Kw, n).clone()  # -v_i, -s_i
        pi = list(layout.pos_idx)
        rel_w[..., pi] = 0.0  # walls are full height: no vertical offset (xy set next)
        rel_w[..., pi[0]] = s.walls[..., 0]
        rel_w[..., pi[1]] = s.walls[..., 1]
        d_w = torch.linalg.vector_norm(s.walls, dim=-1)
        mask_w = s.wall_mask & (d_w <= (radius if wall_radius is None else wall_radius))
        rel_w = torch.where(mask_w.unsqueeze(-1), rel_w, torch.zeros_like(rel_w))
        parts.append(rel_w)
        masks.append(mask_w)
        kinds.append(torch.ones(Kw, dtype=torch.bool))
    rel = torch.cat(parts, dim=-2)
    mask = torch.cat(masks, dim=-1)
    rel = torch.where(mask.unsqueeze(-1), rel, torch.zeros_like(rel))
    dist = torch.where(mask, _dist(layout, rel), torch.full_like(rel[..., 0], float("inf")))
    return Members(rel=rel, mask=mask, is_wall=torch.cat(kinds), dist=dist)


def step_members(
    layout: ObsLayout,
    A: torch.Tensor,
    B: torch.Tensor,
    obs: torch.Tensor,
    members: Members,
    u_i: torch.Tensor,
    u_nb: torch.Tensor | None = None,
) -> Members:
    """The members' relative states one step later, the graph's links kept (both papers do this).

    Agents: ``x_j' - x_i' = A (x_j - x_i) + B (u_j - u_i)``; ``u_nb`` (..., K, m) are the neighbours'
    inputs (None: zero, what a decentralized agent assumes at test time).  Walls: the point stays,
    the agent moves: ``w - x_i' = (w - x_i) - ((A - I) x_i + B u_i)``, vertical offset kept at 0.
    ``A`` and ``B`` are the exact discrete maps the env steps with."""
    K = layout.n_neighbors
    own = layout.own_state(obs)
    du_i = u_i @ B.T  # (..., n)
    rel_a = members.rel[..., :K, :] @ A.T - du_i.unsqueeze(-2)
    if u_nb is not None:
        rel_a = rel_a + u_nb @ B.T
    parts = [rel_a]
    if members.rel.shape[-2] > K:
        eye = torch.eye(A.shape[0], dtype=A.dtype)
        dx_i = own @ (A - eye).T + du_i  # position columns of A - I vanish: p - goal is fine here
        rel_w = members.rel[..., K:, :] - dx_i.unsqueeze(-2)
        if layout.pos_dim == 3:  # walls are full height: no vertical offset
            rel_w[..., layout.pos_idx[2]] = 0.0
        parts.append(rel_w)
    rel = torch.cat(parts, dim=-2)
    rel = torch.where(members.mask.unsqueeze(-1), rel, torch.zeros_like(rel))
    dist = torch.where(members.mask, _dist(layout, rel), torch.full_like(rel[..., 0], float("inf")))
    return Members(rel=rel, mask=members.mask, is_wall=members.is_wall, dist=dist)


@dataclass
class FlatMembers:
    """The *present* members of R agents as P flat rows (no padded slots): what the test-time
    refinement iterates on, so each of its gradient steps costs O(edges), not O(R (K + Kw))."""

    rel: torch.Tensor  # (P, n) x_member - x_owner
    dist: torch.Tensor  # (P,) centre distance
    is_wall: torch.Tensor  # (P,) bool
    owner: torch.Tensor  # (P,) long, row in [0, R)
    slot: torch.Tensor  # (P,) long, column in the padded (R, M) layout
    n_rows: int  # R

    def take(self, padded: torch.Tensor) -> torch.Tensor:
        """(R, M, ...) padded per-member values -> (P, ...) at the present members."""
        return padded[self.owner, self.slot]

    def subset(self, active: torch.Tensor) -> tuple["FlatMembers", torch.Tensor]:
        """The members of the agents with ``active`` (R,) True, their owners renumbered 0..R'-1 in
        row order; also returns the boolean selector of those members' flat rows (P,)."""
        sel = active[self.owner]
        remap = torch.cumsum(active.long(), 0) - 1
        return FlatMembers(
            rel=self.rel[sel],
            dist=self.dist[sel],
            is_wall=self.is_wall[sel],
            owner=remap[self.owner[sel]],
            slot=self.slot[sel],
            n_rows=int(active.sum()),
        ), sel


def flatten_members(m: Members) -> FlatMembers:
    """Members (R, M, ...) -> their present rows (one ``nonzero``, done once per refinement)."""
    owner, slot = torch.nonzero(m.mask, as_tuple=True)
    return FlatMembers(
        rel=m.rel[owner, slot],
        dist=m.dist[owner, slot],
        is_wall=m.is_wall[slot],
        owner=owner,
        slot=slot,
        n_rows=int(m.mask.shape[0]),
    )


class FlatStep:
    """``step_members`` on flat members as the affine map of the owner's own input it is (the
    neighbours' inputs held at zero, the decentralized refinement): ``rel' = base - (B u_i)[owner] * keep``
    with ``base`` (the prediction at u_i = 0) computed once; ``keep`` zeroes a wall member's vertical
    offset.  Equal to ``step_members(..., u_nb=None)`` at the present members."""

    def __init__(self, layout: ObsLayout, A: torch.Tensor, B: torch.Tensor, own: torch.Tensor, fm: FlatMembers):
        self.layout, self.B, self.owner = layout, B, fm.owner
        self.pos = list(layout.pos_idx)
        wall = fm.is_wall.unsqueeze(-1)
        eye = torch.eye(A.shape[0], dtype=A.dtype)
        base_a = fm.rel @ A.T
        base_w = fm.rel - own[fm.owner] @ (A - eye).T
        keep = torch.ones_like(fm.rel)
        if layout.pos_dim == 3:  # walls are full height: no vertical offset
            base_w[:, self.pos[2]] = 0.0
            keep = torch.where(wall, keep.index_fill(1, torch.tensor([self.pos[2]]), 0.0), keep)
        self.base = torch.where(wall, base_w, base_a)
        self.keep = keep

    def __call__(self, u: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        rel = self.base - (u @ self.B.T)[self.owner] * self.keep
        return rel, torch.linalg.vector_norm(rel[:, self.pos], dim=-1)


def segment_sum(x: torch.Tensor, owner: torch.Tensor, n_rows: int) -> torch.Tensor:
    """Sum of flat rows (P, ...) per owner -> (R, ...); owners without rows get 0 (differentiable)."""
    return x.new_zeros((n_rows, *x.shape[1:])).index_add(0, owner, x)


def segment_softmax(g: torch.Tensor, owner: torch.Tensor, n_rows: int) -> torch.Tensor:
    """Softmax of flat scores g (P,) over each owner's rows (the padded softmax over present slots)."""
    gmax = g.new_full((n_rows,), float("-inf")).scatter_reduce(0, owner, g.detach(), "amax", include_self=True)
    e = torch.exp(g - gmax[owner])
    return e / segment_sum(e, owner, n_rows)[owner]


class frozen:
    """Context: the module's parameters stop requiring gradients (the refinement differentiates
    with respect to the actions only: no weight gradients computed or accumulated), and
    parametrized weights (GCBF's spectral norm) are computed once for the whole block."""

    def __init__(self, module: torch.nn.Module):
        self.module = module

    def __enter__(self):
        from torch.nn.utils import parametrize

        self.flags = [(p, p.requires_grad) for p in self.module.parameters()]
        for p, _ in self.flags:
            p.requires_grad_(False)
        self.cache = parametrize.cached()
        self.cache.__enter__()
        return self.module

    def __exit__(self, *exc):
        self.cache.__exit__(*exc)
        for p, flag in self.flags:
            p.requires_grad_(flag)
        return False


def member_labels(
    members: Members, agent: tuple[float, float], wall: tuple[float, float]
) -> tuple[torch.Tensor, torch.Tensor]:
    """(danger, safe) per member from distances: danger below the first threshold of its kind,
    safe beyond the second (absent members are neither)."""
    lo = torch.where(members.is_wall, torch.tensor(wall[0]), torch.tensor(agent[0]))
    hi = torch.where(members.is_wall, torch.tensor(wall[1]), torch.tensor(agent[1]))
    danger = members.mask & (members.dist < lo)
    safe = members.mask & (members.dist > hi)
    return danger, safe


def sparse_apply(
    fn: Callable[[torch.Tensor], torch.Tensor], x: torch.Tensor, mask: torch.Tensor, out_dim: int, fill: float = 0.0
) -> torch.Tensor:
    """``fn`` on the present members only: x (..., M, d), mask (..., M) -> (..., M, out_dim), ``fill``
    at absent slots.  At constant density most of the K + Kw slots are empty (about 2 agents and 2
    wall points within 1 m in the maze), so this is the same result for ~1/3 of the work."""
    out = x.new_full((*mask.shape, out_dim), fill)
    if bool(mask.any()):
        out[mask] = fn(x[mask])
    return out


def gather_neighbour_actions(u: torch.Tensor, idx: torch.Tensor) -> torch.Tensor:
    """u (B, N, m) and neighbour indices idx (B, N, K) (-1 or >= N absent) -> (B, N, K, m), zeros
    where absent: the neighbours' current inputs for the joint one-step prediction."""
    Bsz, N, m = u.shape
    K = idx.shape[-1]
    pad = torch.cat([u, torch.zeros(Bsz, 1, m, dtype=u.dtype)], dim=1)  # row N: zero input
    safe = torch.where((idx < 0) | (idx >= N), torch.full_like(idx, N), idx)
    return torch.gather(pad, 1, safe.reshape(Bsz, N * K, 1).expand(-1, -1, m)).reshape(Bsz, N, K, m)


def state_scale(model, pos_scale: float = 1.0) -> np.ndarray:
    """Per-state divisor that makes network inputs O(1): metres / ``pos_scale`` for positions, the
    envelope bound for velocities and tilts (from the dynamics model)."""
    sc = np.asarray(model.state_bound, dtype=float).copy()
    sc[np.asarray(model.pos_idx)] = pos_scale
    sc[sc <= 0] = 1.0
    return sc


def reference_action(model, layout: ObsLayout, obs: np.ndarray) -> np.ndarray:
    """k(x): the env's saturated LQR towards the next waypoint (``model.nominal``), batched over any
    leading dims of ``obs``."""
    flat = np.asarray(obs, dtype=float).reshape(-1, obs.shape[-1])
    x = layout.own_state(flat)
    u = model.nominal(-layout.waypoint_rel(flat), x)
    return u.reshape(*obs.shape[:-1], u.shape[-1])


class SnapshotBuffer:
    """Whole-swarm snapshots (obs, neighbour indices, unsafe flag) in MA-ICBF's ``RingBuffer``.

    Whole snapshots, not single agents: the derivative condition needs every neighbour's current
    action, so a sample must hold the neighbours' observations too (one ring row = one snapshot).
    The storage is ``maicbf_env.learning.buffer.RingBuffer``; this class adds GCBF's sampling:
    ``sample(n, balanced=True)`` draws half from snapshots with an unsafe agent and half from the
    others, from the ``newest`` rows or the older ones (``skip_newest``)."""

    def __init__(self, capacity: int, n_agents: int, obs_dim: int, n_neighbors: int, seed: int = 0):
        if not isinstance(capacity, (int, np.integer)) or capacity < 1:
            raise ValueError(f"buffer capacity must be a positive integer, got {capacity!r}")
        # float32 rows: indices < 2**24 are exact, and -1 marks an absent neighbour
        self.ring = RingBuffer(int(capacity), obs=(n_agents, obs_dim), idx=(n_agents, n_neighbors), unsafe=())
        self.capacity = self.ring.capacity
        self.rng = np.random.default_rng(seed)

    @property
    def size(self) -> int:
        return self.ring.size

    def add(self, obs: np.ndarray, idx: np.ndarray, unsafe: bool) -> None:
        self.ring.add(obs=obs[None], idx=idx[None].astype(np.float32), unsafe=np.array([float(unsafe)]))

    def add_scenes(self, obs: np.ndarray, idx: np.ndarray, unsafe: np.ndarray) -> None:
        """E snapshots at once: obs (E, N, D), idx (E, N, K) (scene-local), unsafe (E,); in scene order
        (the same ring rows as E calls of ``add``)."""
        self.ring.add(obs=obs, idx=idx.astype(np.float32), unsafe=np.asarray(unsafe, dtype=float).reshape(-1))

    def _slots(self, newest: int | None, skip_newest: int) -> np.ndarray:
        """Ring slots of the ``newest`` entries (all if None), leaving out the ``skip_newest`` latest."""
        n = self.size if newest is None else min(newest, self.size)
        ages = np.arange(skip_newest, max(skip_newest, n))  # 0 = the latest
        ages = ages[ages < self.size]
        return (self.ring.pos - 1 - ages) % self.capacity

    def sample(
        self, n: int, balanced: bool = True, newest: int | None = None, skip_newest: int = 0
    ) -> dict[str, torch.Tensor]:
        """n snapshots from the ``newest`` entries (default all) minus the ``skip_newest`` latest
        (GCBF: the current data and the older memory are sampled separately)."""
        live = self._slots(newest, skip_newest)
        if len(live) == 0:
            raise ValueError("no snapshots to sample from")
        unsafe = self.ring.data["unsafe"][live] > 0.5
        uns, saf = live[unsafe], live[~unsafe]
        if balanced and len(uns) and len(saf):
            pick = np.concatenate([self.rng.choice(uns, n // 2), self.rng.choice(saf, n - n // 2)])
        else:
            pick = self.rng.choice(live, n)
        d = self.ring.data
        return {"obs": torch.from_numpy(d["obs"][pick]), "idx": torch.from_numpy(d["idx"][pick].astype(np.int64))}


def neighbour_indices(base_env) -> np.ndarray:
    """(N, K) global indices of each agent's neighbour slots in the current observation (-1 absent):
    the same search, radius and order the observation was built with."""
    swarm = base_env.swarm
    d, idx = swarm.neighbors()
    return np.where(np.isfinite(d), idx, -1).astype(np.int64)


def scene_neighbour_indices(swarm) -> np.ndarray:
    """``neighbour_indices`` for a ``VectorSwarm`` of E scenes (or a ``Swarm``): (E, N, K) indices
    local to each scene (-1 absent), the order of each scene's observation.  One scene: the Swarm's
    own search, exactly what the single-env trainers used."""
    scenes = getattr(swarm, "scenes", None)
    if scenes is None or len(scenes) == 1:
        sw = swarm if scenes is None else scenes[0]
        d, idx = sw.neighbors()
        return np.where(np.isfinite(d), idx, -1).astype(np.int64)[None]
    E, N = swarm.num_envs, swarm.n
    d, idx = swarm.neighbors()
    local = idx - np.repeat(np.arange(E) * N, N)[:, None]
    return np.where(np.isfinite(d), local, -1).astype(np.int64).reshape(E, N, -1)


def shipped_checkpoint(method: str, world: str) -> Path:
    """``maicbf_env/checkpoints/<method>_<world>.pt``; the maze one serves the empty world when no
    separate empty checkpoint is shipped (the maze policy has seen open space and walls)."""
    if world not in ("empty", "maze"):
        raise ValueError(f"world must be 'empty' or 'maze', got {world!r}")
    root = Path(__file__).resolve().parent.parent / "checkpoints"
    p = root / f"{method}_{world}.pt"
    return p if p.is_file() or world == "maze" else root / f"{method}_maze.pt"


# why a world is served by another world's checkpoint (measured: benchmarks/results/archive/baselines_record.md, "Which
# checkpoint serves the empty world")
SERVED_BY_OTHER_WORLD = {
    ("gcbf", "empty"): "no gcbf_empty.pt ships: on held-out seeds (3-5; N = 16, 64, 256; empty world) the maze "
    "checkpoint avoided collisions at least as well at every N as each GCBF trained or "
    "fine-tuned in the empty world, and better at N = 64 and 256"
}


def checkpoint_note(method: str, world: str | None, path: Path, trained_world: str) -> str:
    """One sentence naming the file a policy was loaded from, the world it was trained in and, when
    it serves another world, why.  Also logged (``logging``, INFO) by the loaders."""
    note = f"{method}: {path.name}, trained in the {trained_world} world"
    if world is not None and world != trained_world:
        why = SERVED_BY_OTHER_WORLD.get((method, world), "no checkpoint for that world ships")
        note += f", serves world={world!r}: {why}"
    return note


def check_env_fits(path, extra: dict, env, dynamics: str, dt: float) -> None:
    """The env must have the checkpoint's observation layout, dynamics and time step."""
    from .checkpoint import CheckpointError, check_layout

    swarm = getattr(getattr(env, "unwrapped", None), "swarm", None)
    if swarm is None:
        raise TypeError(f"load_policy needs a maicbf_env environment, got {type(env).__name__}")
    check_layout(path, extra["layout"], swarm.layout)
    if swarm.config.dynamics != dynamics or abs(swarm.model.dt - dt) > 1e-12:
        raise CheckpointError(
            f"checkpoint {path} was trained on {dynamics} dynamics with dt {dt}; the env has "
            f"{swarm.config.dynamics} with dt {swarm.model.dt}"
        )
