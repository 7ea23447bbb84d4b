"""The batched core of many scenes: ``VectorSwarm``, E scenes x N agents as (E N, ...) arrays.

Rows are agents in scene-major order (scene k holds rows k N .. k N + N - 1); every scene keeps its
own coordinates.  One ``Swarm`` per scene draws that scene's resets (worlds, starts, goals: the
seeding of ``parallel_env`` exactly); the step is batched: one dynamics map, one neighbour search
that never crosses scenes, one wall and route query (``scene_worlds``), ``SceneMetrics``.  With
E = 1 the scene's own ``Swarm.step`` runs (its Verlet lists and caches).  The Gymnasium-style edge
is ``maicbf_env.vector_env``.
"""

from __future__ import annotations

import numpy as np
from scipy.spatial import cKDTree

from . import _kernels
from .metrics import MetricConfig, SceneMetrics, collisions, input_violations
from .scene_worlds import SceneWorlds, scene_worlds
from .step_rules import box_rule, contain, goal_distance_and_speed
from .swarm import StepResult, Swarm
from .swarm_config import RESET_OPTIONS, SwarmConfig, require_int

__all__ = ["VectorSwarm", "swarm_config"]

# dense per-scene neighbour search up to this many agents per scene (an (E, N, N) table), else one
# tree over (position, scene * _SCENE_GAP): other scenes lie _SCENE_GAP away on the extra axis
_DENSE_MAX = 64
_SCENE_GAP = 1.0e6


def swarm_config(**kwargs) -> SwarmConfig:
    """``SwarmConfig(**kwargs)``: an unknown option gets its one-line error listing the valid ones."""
    return SwarmConfig(**kwargs)


class VectorSwarm:
    """E scenes x N agents stepped as one array step; every array is (E N, ...) scene-major."""

    def __init__(self, num_envs: int, config: SwarmConfig | None = None, **kwargs):
        require_int("num_envs", num_envs, 1)
        proto = Swarm(config if config is not None else swarm_config(**kwargs))
        self.num_envs = E = int(num_envs)
        self.config = c = proto.config
        self.model = proto.model
        self.layout = proto.layout
        self.n = N = proto.n
        self.n_state, self.n_input, self.pos_dim, self.obs_dim = (
            proto.n_state,
            proto.n_input,
            proto.pos_dim,
            proto.obs_dim,
        )
        # one Swarm per scene draws that scene's worlds, starts and goals at reset (and so keeps the
        # seeding of parallel_env exactly); the steps are batched here
        self.scenes = [proto] + [proto.spawn() for _ in range(E - 1)]
        self.rows = E * N
        self.scene_of_row = np.repeat(np.arange(E), N)
        self.metrics = SceneMetrics(E, N, MetricConfig(stop_speed=c.stop_speed, deadlock_window=c.deadlock_window))
        self.state = np.zeros((E * N, self.n_state))
        self.goals = np.zeros((E * N, self.pos_dim))
        self.t = np.zeros(E, dtype=np.int64)
        self.worlds: SceneWorlds | None = None
        self.episode = 0  # bumped by every reset of any scene (the safety filter re-binds on it)
        self.scene_episode = np.zeros(E, dtype=np.int64)
        # which agents have reached their goal this scene episode (the goal bonus is paid once)
        self.reached_once = np.zeros(E * N, dtype=bool)
        self._remaining = np.zeros(E * N)
        self._pending = np.zeros(E, dtype=bool)  # scenes whose start-state report folds into their next step
        self._initial = (np.zeros(E * N, bool), np.zeros(E * N, bool), np.full(E * N, np.inf), np.full(E * N, np.inf))
        self._waypoints = None

    # ------------------------------------------------------------------ properties
    @property
    def positions(self) -> np.ndarray:
        return self.state[:, self.model.pos_idx]

    @property
    def velocities(self) -> np.ndarray:
        return self.state[:, self.model.vel_idx]

    def action_bounds(self):
        return self.scenes[0].action_bounds()

    def arena_bounds(self):
        return self.scenes[0].arena_bounds()

    @property
    def remaining(self) -> np.ndarray:
        """(E N,) each agent's distance to its goal along its route at the current state, a copy."""
        return self._remaining.copy()

    @property
    def _reached_once(self) -> np.ndarray:  # the older private name (maicbf_env.learning reads it)
        return self.reached_once

    @property
    def world_list(self):
        return [sw.world for sw in self.scenes]

    # ------------------------------------------------------------------ reset
    def reset(self, seed=None, options: dict | None = None, scenes=None):
        """(Re)start the scenes given (all when None): (obs (E N, obs_dim), info arrays (E N,)) of the
        whole batch.  ``seed``: int s (scene k gets s + k), a sequence of E seeds, or None.
        ``options``: those of ``Swarm.reset``; ``starts`` / ``goals`` per scene, (E, N, d) or (E, N, 2)."""
        E, N = self.num_envs, self.n
        ks = np.arange(E) if scenes is None else np.asarray(scenes, dtype=np.int64).reshape(-1)
        seeds = _scene_seeds(seed, E)
        if options is not None and not isinstance(options, dict):
            raise ValueError(f"reset options must be a dict, got {type(options).__name__}")
        options = dict(options or {})
        options.pop("options", None)
        unknown = sorted(set(options) - set(RESET_OPTIONS))
        if unknown:
            raise ValueError(f"unknown reset option(s) {unknown}; valid: {', '.join(RESET_OPTIONS)}")
        per_scene = {}
        for name in ("starts", "goals"):
            if name in options:
                per_scene[name] = _per_scene_points(options.pop(name), name, E, N, self.pos_dim)
        # every scene is checked (and reset into a scratch copy) before any is replaced: nothing half-reset
        fresh = []
        for k in ks:
            old = self.scenes[k]
            sw = old.spawn(keep_generator=True)  # a reset without a seed continues the scene's generator
            opts = dict(options)
            for name, pts in per_scene.items():
                opts[name] = pts[k]
            try:
                obs_k, info_k = sw.reset(seed=None if seeds is None else seeds[k], options=opts)
            except ValueError as err:
                raise ValueError(f"scene {k}: {err}") from None
            fresh.append((k, sw, obs_k, info_k))
        obs = getattr(self, "_obs", None)
        if obs is None:
            obs = np.zeros((E * N, self.obs_dim), dtype=np.float32)
        info = getattr(self, "_last_info", None)
        keys = list(fresh[0][3])
        if info is not None and all(key in info for key in keys):
            info = {key: info[key].copy() for key in keys}  # the core's keys (a wrapper may have added its own)
        else:
            info = None
        for k, sw, obs_k, info_k in fresh:
            self.scenes[k] = sw
            r = slice(k * N, (k + 1) * N)
            self.state[r] = sw.state
            self.goals[r] = sw.goals
            self.reached_once[r] = False
            self._remaining[r] = sw.remaining
            for arr, key in zip(
                self._initial, ("collision_agent", "collision_wall", "min_distance", "min_wall_distance")
            ):
                arr[r] = info_k[key]
            obs[r] = obs_k
            if info is not None:
                for key in info:
                    info[key][r] = info_k[key]
        if info is None:
            info = {key: np.empty((E * N,), dtype=np.asarray(v).dtype) for key, v in fresh[0][3].items()}
            for k, sw, obs_k, info_k in fresh:
                for key in info:
                    info[key][k * N : (k + 1) * N] = info_k[key]
        self.t[ks] = 0
        self._pending[ks] = True
        self.scene_episode[ks] += 1
        self.metrics.reset(ks)
        self.episode += 1
        self.worlds = scene_worlds(self.world_list, N)
        self._waypoints = None
        if E == 1:
            self.state, self.goals = self.scenes[0].state, self.scenes[0].goals
        self._obs, self._last_info = obs, info
        return obs.copy(), {k: v.copy() for k, v in info.items()}

    # ------------------------------------------------------------------ step
    def validate_actions(self, actions) -> np.ndarray:
        """(E N, m) finite float array from (E, N, m) or (E N, m) actions, or a one-line ValueError."""
        E, N, m = self.num_envs, self.n, self.n_input
        if isinstance(actions, dict):
            raise ValueError("vector_env takes an (E, N, m) array of actions, not a dict")
        try:
            a = np.asarray(actions, dtype=float)
        except (ValueError, TypeError) as err:
            raise ValueError(f"actions must be a numeric ({E}, {N}, {m}) array: {err}") from None
        if a.shape == (E, N, m):
            a = a.reshape(E * N, m)
        elif a.shape != (E * N, m):
            raise ValueError(f"actions must have shape ({E}, {N}, {m}) (num_envs, n_agents, input dim), got {a.shape}")
        finite = np.isfinite(a).all(axis=1)
        if not finite.all():
            i = int(np.argmin(finite))
            raise ValueError(f"action for scene {i // N}, agent_{i % N} is not finite: {a[i]}")
        return a

    def step(self, actions) -> StepResult:
        """Apply (E, N, m) commands to every scene at once; arrays (E N, ...) back."""
        if self.worlds is None:
            raise RuntimeError("call reset() before step()")
        if self.num_envs == 1:  # one scene: the Swarm's own step (its Verlet lists and caches; it validates)
            sw = self.scenes[0]
            a = actions
            if isinstance(a, np.ndarray) and a.shape == (1, self.n, self.n_input):
                a = a[0]
            res = sw.step(a)
            self.state, self.goals, self.t[0] = sw.state, sw.goals, sw.t
            self._obs, self._last_info = res.obs, res.info
            return res
        u = self.validate_actions(actions)
        c, N = self.config, self.n
        u, clipped = self.box_rule(u)
        if c.clip_actions:
            u = np.clip(u, -self.model.u_limit, self.model.u_limit)
        violation = input_violations(u, self.model.u_limit, self.metrics.config.input_tolerance)
        self.state = self.model.step(self.state, u)
        out_of_bounds = self._contain()
        self.t += 1
        obs, geo = self.observe()
        progress = self._remaining - geo["remaining"]
        self._remaining = geo["remaining"]
        info = self._info(geo, violation, out_of_bounds, clipped)
        reached = info["reached"]
        arrived = reached & ~self.reached_once
        self.reached_once |= reached
        collided = info["collision_agent"] | info["collision_wall"]
        reward = (
            c.progress_weight * progress
            + c.goal_bonus * arrived
            - c.collision_penalty * collided
            - c.violation_penalty * violation
            - c.out_of_bounds_penalty * out_of_bounds
        )
        truncated = np.repeat(self.t >= c.max_steps, N)
        terminated = np.zeros(self.rows, dtype=bool)
        self._obs, self._last_info = obs, info
        return StepResult(obs, reward.astype(np.float32), terminated, truncated, info)

    def box_rule(self, u: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(E N, m) commands through the env's action Box rule (``step_rules.box_rule``), rows named by scene."""
        N = self.n
        return box_rule(
            u, *self.action_bounds(), self.config.out_of_box, who=lambda i: f"scene {i // N}, agent_{i % N}"
        )

    def _contain(self) -> np.ndarray:
        """``step_rules.contain`` on every row (the arena is the same square in every scene)."""
        return contain(self.state, self.model, *self.arena_bounds())

    def _info(self, geo, violation, out_of_bounds, clipped) -> dict[str, np.ndarray]:
        c, E, N = self.config, self.num_envs, self.n
        nn, wd = geo["nn_dist"], geo["wall_dist"]
        col_a, col_w = collisions(nn, wd, c.agent_radius)
        dist_goal, speed = goal_distance_and_speed(self.state, self.goals, self.model)
        reached = dist_goal <= c.reach_tolerance
        col_a_m, col_w_m, nn_m, wd_m = col_a, col_w, nn, wd
        if self._pending.any():  # a scene's start state folds into its first step (as Swarm does)
            rows = np.repeat(self._pending, N)
            ia, iw, inn, iwd = self._initial
            col_a_m, col_w_m = col_a | (ia & rows), col_w | (iw & rows)
            nn_m = np.where(rows, np.minimum(nn, inn), nn)
            wd_m = np.where(rows, np.minimum(wd, iwd), wd)
            self._pending[:] = False
        shape = (E, N)
        deadlocked = self.metrics.update(
            collided_agent=col_a_m.reshape(shape),
            collided_wall=col_w_m.reshape(shape),
            input_violation=violation.reshape(shape),
            reached=reached.reshape(shape),
            speed=speed.reshape(shape),
            min_agent_distance=nn_m.reshape(shape),
            min_wall_distance=wd_m.reshape(shape),
        ).reshape(-1)
        return {
            "cost": (col_a | col_w | out_of_bounds).astype(np.float64),
            "cost_input": violation.astype(np.float64),
            "collision_agent": col_a,
            "collision_wall": col_w,
            "input_violation": violation,
            "reached": reached,
            "deadlocked": deadlocked,
            "min_distance": nn,
            "min_wall_distance": wd,
            "out_of_bounds": out_of_bounds,
            "action_clipped": clipped,
        }

    # ------------------------------------------------------------------ sensing
    def neighbors(self, k: int | None = None, radius: float | None = None) -> tuple[np.ndarray, np.ndarray]:
        """Each agent's k nearest agents of its own scene within radius: (distance (E N, k), row index
        (E N, k)), inf / E N when absent.  Per scene it is ``Swarm.neighbors`` (cKDTree's query)."""
        k = self.config.n_neighbors if k is None else k
        radius = self.config.sensing_radius if radius is None else radius
        E, N, R = self.num_envs, self.n, self.rows
        kk = min(k + 1, N)
        pos = self.positions
        if N <= _DENSE_MAX:
            d2 = self._scene_d2(pos)
            diag = np.arange(N)
            d2[:, diag, diag] = -1.0  # self first, as the tree's query puts it
            order = np.argsort(d2, axis=2, kind="stable")[:, :, :kk]
            d2k = np.take_along_axis(d2, order, 2).reshape(R, kk)
            d2k[:, 0] = 0.0
            within = d2k < radius * radius  # cKDTree compares squared distances with the bound squared
            d = np.where(within, np.sqrt(np.maximum(d2k, 0.0)), np.inf)
            idx = np.where(within, (order + (np.arange(E) * N)[:, None, None]).reshape(R, kk), R)
        else:
            tree = self._scene_tree(pos)
            d, idx = tree.query(tree.data, k=kk, distance_upper_bound=radius, workers=1 if R < 2048 else -1)
            d, idx = d.reshape(R, kk), idx.reshape(R, kk)
        d, idx = d[:, 1:], idx[:, 1:]
        if k + 1 > kk:
            pad = k + 1 - kk
            d = np.concatenate([d, np.full((R, pad), np.inf)], 1)
            idx = np.concatenate([idx, np.full((R, pad), R)], 1)
        return d, idx

    def _scene_d2(self, pos):
        E, N, dp = self.num_envs, self.n, self.pos_dim
        P = pos.reshape(E, N, dp)
        d2 = None
        for ch in range(dp):  # summed over the axes in order: cKDTree's expression, bit for bit
            t = P[:, None, :, ch] - P[:, :, None, ch]
            t *= t
            if d2 is None:
                d2 = t
            else:
                d2 += t
        return d2

    def _scene_tree(self, pos) -> cKDTree:
        aug = np.empty((self.rows, self.pos_dim + 1))
        aug[:, : self.pos_dim] = pos
        aug[:, self.pos_dim] = self.scene_of_row * _SCENE_GAP  # adds exactly 0 within a scene
        return cKDTree(aug)

    def _nearest_other(self, pos, rows) -> np.ndarray:
        """Distance from each agent in ``rows`` to the nearest other agent of its scene (inf: alone)."""
        N = self.n
        if N < 2:
            return np.full(len(rows), np.inf)
        if N <= _DENSE_MAX:
            d2 = self._scene_d2(pos)
            diag = np.arange(N)
            d2[:, diag, diag] = np.inf
            return np.sqrt(d2.reshape(self.rows, N)[rows].min(axis=1))
        tree = self._scene_tree(pos)
        return tree.query(tree.data[rows], k=2)[0][:, 1]

    def route_waypoints(self) -> np.ndarray:
        """(E N, 2) each agent's next waypoint on its route at the current positions."""
        if self.num_envs == 1:
            return self.scenes[0].route_waypoints()
        pos = self.positions
        if self._waypoints is not None and np.array_equal(self._waypoints[0], pos):
            return self._waypoints[1].copy()
        return self.worlds.next_waypoint(np.ascontiguousarray(pos[:, :2]), self.goals[:, :2])[0]

    def observe(self):
        """``Swarm.observe`` of every scene: (obs (E N, obs_dim), geometry arrays (E N,))."""
        # Swarm.observe on every row (the same blocks, expressions and rounding), with the
        # neighbour, wall and route queries batched over scenes
        c = self.config
        R, n, dpos = self.rows, self.n_state, self.pos_dim
        state, goals, worlds = self.state, self.goals, self.worlds
        pos = self.positions
        xy = pos[:, :2]
        d, idx = self.neighbors()
        K, Kw = c.n_neighbors, c.n_wall_obs
        layout = self.layout
        wp, rem = worlds.next_waypoint(xy, goals[:, :2])
        self._waypoints = (pos, wp)
        if dpos == 3:
            dz = goals[:, 2] - pos[:, 2]
            wp_rel = np.empty((R, 3))
            np.subtract(wp, xy, out=wp_rel[:, :2])
            wp_rel[:, 2] = dz
            rem = rem + np.abs(dz)
        else:
            wp_rel = wp - pos
        fused = _kernels.enabled() and K > 0 and Kw > 0
        if fused:
            wd, wpts, _ = worlds.nearest_walls(xy, Kw, c.wall_sensing_radius)
            obs = _kernels.assemble_obs(layout, state, goals, self.model.pos_idx, wp_rel, d, idx, wd, wpts, xy)
        else:
            obs = np.empty((R, layout.dim), dtype=np.float32)
            obs[:, layout.own] = state
            obs[:, self.model.pos_idx] = pos - goals
            obs[:, layout.waypoint] = wp_rel
            if K > 0:
                mask = np.isfinite(d)
                safe = np.where(mask, idx, 0)
                nb = layout.neighbour_block(obs)
                np.subtract(np.take(state, safe, axis=0), state[:, None, :], out=nb[:, :, :n], casting="unsafe")
                nb[:, :, n] = mask
                nb[:, :, :n][~mask] = 0.0
            if Kw > 0:
                wd, wpts, _ = worlds.nearest_walls(xy, Kw, c.wall_sensing_radius)
                wmask = np.isfinite(wd)
                wv = layout.wall_block(obs)
                np.subtract(wpts, xy[:, None, :], out=wv[:, :, :2], casting="unsafe")
                wv[:, :, 2] = wmask
                wv[:, :, :2][~wmask] = 0.0
        if Kw > 0:
            wall = wd[:, 0].copy()
            far = ~np.isfinite(wall)
            if far.any():
                rows = np.flatnonzero(far)
                wall[rows] = worlds.wall_distance(xy[rows], rows)
        else:
            wall = worlds.wall_distance(xy, np.arange(R))
        reach = 2.0 * c.agent_radius
        nn = (
            d[:, 0] if K > 0 and c.sensing_radius >= reach else self.neighbors(1, max(reach, c.sensing_radius))[0][:, 0]
        )
        far = ~np.isfinite(nn)
        if far.any() and self.n > 1:
            nn = nn.copy()
            rows = np.flatnonzero(far)
            nn[rows] = self._nearest_other(pos, rows)
        return obs, {"nn_dist": nn, "wall_dist": wall, "remaining": rem, "waypoint_rel": wp_rel}

    # ------------------------------------------------------------------ global state, metrics
    @property
    def state_dim_global(self) -> int:
        return self.n * (self.n_state + self.pos_dim)

    def global_state(self) -> np.ndarray:
        """(E, N (n + d)) float32: per scene ``Swarm.global_state()`` (states then goals, agent by agent)."""
        out = np.empty((self.rows, self.n_state + self.pos_dim), dtype=np.float32)
        out[:, : self.n_state] = self.state
        out[:, self.n_state :] = self.goals
        return out.reshape(self.num_envs, -1)

    def episode_metrics(self, k: int | None = None):
        """Scene k's metric summary, or the list of every scene's when k is None."""
        if self.num_envs == 1:  # the one scene's own Swarm keeps them (see step)
            summaries = [self.scenes[0].episode_metrics()]
        else:
            summaries = None
        if k is None:
            return summaries or [self.metrics.summary(j) for j in range(self.num_envs)]
        if not (isinstance(k, (int, np.integer)) and 0 <= k < self.num_envs):
            raise ValueError(f"scene index must be an integer in [0, {self.num_envs - 1}], got {k!r}")
        return summaries[0] if summaries else self.metrics.summary(k)

    def record_filter_report(self, triggered: np.ndarray) -> None:
        if self.num_envs == 1:
            self.scenes[0].record_filter_report(np.asarray(triggered).reshape(-1))
        else:
            self.metrics.record_filter_report(np.asarray(triggered).reshape(self.num_envs, self.n))

    def record_controller_time(self, seconds: float) -> None:
        if self.num_envs == 1:
            self.scenes[0].record_controller_time(seconds)
        else:
            self.metrics.record_controller_time(seconds)


def _scene_seeds(seed, E: int):
    if seed is None:
        return None
    if isinstance(seed, (int, np.integer)) and not isinstance(seed, bool):
        if seed < 0:
            raise ValueError(f"seed must be an integer >= 0, got {seed!r}")
        return [int(seed) + k for k in range(E)]
    try:
        seeds = [int(s) for s in seed]
    except (TypeError, ValueError):
        raise ValueError(f"seed must be None, an integer >= 0 or a sequence of {E} integers, got {seed!r}") from None
    if len(seeds) != E or any(s < 0 for s in seeds):
        raise ValueError(f"seed as a sequence must hold {E} integers >= 0 (one per scene), got {seed!r}")
    return seeds


def _per_scene_points(pts, name: str, E: int, N: int, d: int) -> np.ndarray:
    try:
        arr = np.asarray(pts, dtype=float)
    except (TypeError, ValueError) as err:
        raise ValueError(
            f"reset option {name!r} must be a numeric ({E}, {N}, {d}) or ({E}, {N}, 2) array: {err}"
        ) from None
    shapes = {(E, N, d), (E, N, 2)}
    if arr.shape not in shapes:
        raise ValueError(
            f"reset option {name!r} must have shape ({E}, {N}, {d}) or ({E}, {N}, 2) "
            f"(num_envs, n_agents, coordinates), got {arr.shape}"
        )
    return arr
