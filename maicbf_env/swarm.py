"""The batched simulator core: arrays in, arrays out.

``Swarm`` holds every agent's state, goal and bookkeeping as arrays and steps them all at once.
The PettingZoo adapter (``env.py``), the safety filter and fast policies all talk to it in arrays;
dicts exist only at the PettingZoo edge.  The observation is written through ``ObsLayout``
(``maicbf_env.obs``), the one place that knows its slices.  Its options are ``SwarmConfig``
(``maicbf_env.swarm_config``), the per-row rules of a step live in ``maicbf_env.step_rules`` and the
neighbour search in ``maicbf_env.neighbours``; their public names import from here too.
"""

from __future__ import annotations

import copy
from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree

from . import _kernels
from .dynamics import LinearModel, make_model
from .metrics import EpisodeMetrics, MetricConfig, collisions, input_violations
from .neighbours import NeighbourSearch
from .obs import ObsLayout
from .step_rules import box_rule, contain, first_bad_row, goal_distance_and_speed
from .swarm_config import (
    RESET_OPTIONS,
    SwarmConfig,
    UnknownOptionError,
    require_int,
    require_positive,
    unknown_option_message,
)
from .worlds import WORLDS, World, make_world

__all__ = [
    "SwarmConfig",
    "Swarm",
    "StepResult",
    "UnknownOptionError",
    "unknown_option_message",
    "RESET_OPTIONS",
    "WORLDS",
    "box_rule",
    "contain",
    "goal_distance_and_speed",
]


@dataclass
class StepResult:
    """What ``Swarm.step`` returns: arrays over agents."""

    obs: np.ndarray
    reward: np.ndarray
    terminated: np.ndarray
    truncated: np.ndarray
    info: dict[str, np.ndarray]


class Swarm(NeighbourSearch):
    """Batched multi-agent simulator over a world and a dynamics model."""

    def __init__(self, config: SwarmConfig | None = None, **kwargs):
        config = config if config is not None else SwarmConfig(**kwargs)
        require_positive("dt", config.dt)  # before the model: its exact discretisation divides by nothing else
        self.model: LinearModel = make_model(config.dynamics, dt=config.dt, **config.model_kwargs)
        self.config = config.resolved(self.model)
        c = self.config
        self.n = c.n_agents
        self.n_state = self.model.state_dim
        self.n_input = self.model.input_dim
        self.pos_dim = self.model.pos_dim
        self.layout = ObsLayout(
            self.n_state, self.pos_dim, c.n_neighbors, c.n_wall_obs, tuple(int(i) for i in self.model.pos_idx)
        )
        self.obs_dim = self.layout.dim
        self.metrics = EpisodeMetrics(self.n, MetricConfig(stop_speed=c.stop_speed, deadlock_window=c.deadlock_window))
        self.world: World | None = None
        self.state = np.zeros((self.n, self.n_state))
        self.goals = np.zeros((self.n, self.pos_dim))
        self.t = 0
        self._rng = np.random.default_rng()
        self._initial = None
        # which agents have reached their goal this episode (the goal bonus is paid on the first arrival)
        self.reached_once = np.zeros(self.n, dtype=bool)
        # bumped by every reset (a new world and new agents): whoever caches per-episode data (the
        # safety filter's wall tables and momentum) compares it to know that data is stale
        self.episode = 0

    def spawn(self, keep_generator: bool = False) -> "Swarm":
        """A Swarm for another scene of the same options: this one's model, config and layout
        (immutable: shared) and episode stamp, and its own episode state: no world until its
        ``reset``, fresh metrics, none of this one's caches.  Its generator is a copy of this one's
        (``keep_generator``: a reset without a seed continues this scene's draws) or a fresh one."""
        sw = copy.copy(self)
        sw.__dict__ = {k: v for k, v in self.__dict__.items() if not k.startswith("_")}
        sw.metrics = EpisodeMetrics(self.n, self.metrics.config)
        sw._rng = copy.deepcopy(self._rng) if keep_generator else np.random.default_rng()
        sw._initial = None
        sw.world = None
        sw.reached_once = np.zeros(self.n, dtype=bool)
        return sw

    # ------------------------------------------------------------------ properties
    @property
    def positions(self) -> np.ndarray:
        return self.state[:, self.model.pos_idx]

    @property
    def velocities(self) -> np.ndarray:
        return self.state[:, self.model.vel_idx]

    @property
    def remaining(self) -> np.ndarray:
        """(N,) each agent's distance to its goal along its route at the current state, a copy (the
        reward's progress term is its decrease over a step)."""
        return self._remaining.copy()

    def action_bounds(self) -> tuple[np.ndarray, np.ndarray]:
        lim = self.model.u_limit * self.config.action_scale
        return -lim, lim

    def arena_bounds(self) -> tuple[np.ndarray, np.ndarray]:
        """(low, high) per position axis: [0, side]^2 (x [0, arena_height] for quadrotors)."""
        c = self.config
        hi = np.full(self.pos_dim, c.area_size)
        if self.pos_dim == 3:
            hi[2] = c.arena_height
        return np.zeros(self.pos_dim), hi

    def build_world(self, world_seed: int | None = None, rng: np.random.Generator | None = None) -> World:
        """The floor plan a reset would use: with a ``world_seed`` (or the config's) always the same
        walls, so starts can be placed against walls known in advance; else drawn from ``rng``."""
        c = self.config
        seed = c.world_seed if world_seed is None else world_seed
        if seed is not None:
            require_int("world_seed", seed, 0)
            rng = np.random.default_rng(seed)
        elif rng is None:
            rng = self._rng
        # the wall index must reach every wall the safety filter may need
        reach = max(c.wall_sensing_radius, self.model.wall_reach(c.agent_radius), 1.5)
        # 3-D agents: the world carries the arena height (the filter keeps them below it)
        height = c.arena_height if self.pos_dim == 3 else None
        return make_world(c.world, c.area_size, rng, query_radius=reach, height=height)

    # ------------------------------------------------------------------ reset
    def reset(self, seed: int | None = None, options: dict | None = None) -> tuple[np.ndarray, dict[str, np.ndarray]]:
        """Start a new episode; returns (obs, info arrays).  ``options`` may hold ``starts`` and
        ``goals`` arrays (N, d) or (N, 2), and ``scenario`` ('random' | 'antipodal')."""
        c = self.config
        if options is not None and not isinstance(options, dict):
            raise ValueError(f"reset options must be a dict, got {type(options).__name__}")
        options = dict(options or {})
        # PettingZoo's own parallel_api_test calls reset(options={"options": 1}): that key alone is ignored
        options.pop("options", None)
        unknown = sorted(set(options) - set(RESET_OPTIONS))
        if unknown:
            raise ValueError(f"unknown reset option(s) {unknown}; valid: {', '.join(RESET_OPTIONS)}")
        if seed is not None:
            self._rng = np.random.default_rng(seed)
        rng = self._rng
        self.world = self.build_world(options.get("world_seed"), rng)
        scenario = options.get("scenario", c.scenario)
        if ("starts" in options) != ("goals" in options):
            raise ValueError("reset options 'starts' and 'goals' must be given together")
        if "starts" in options:
            starts = self._validate_points(options["starts"], "starts")
            goals = self._validate_points(options["goals"], "goals")
        elif scenario == "antipodal":
            starts, goals = self._antipodal()
        elif scenario == "random":
            s_xy, g_xy = self.world.sample_starts_goals(self.n, c.agent_radius, rng)
            starts, goals = self._lift(s_xy, rng), self._lift(g_xy, rng)
        else:
            raise ValueError(f"unknown scenario {scenario!r}; expected 'random' or 'antipodal'")
        self.episode += 1
        self.state = np.zeros((self.n, self.n_state))
        self.state[:, self.model.pos_idx] = starts
        self.goals = goals.astype(float).copy()
        self.t = 0
        self.metrics.reset()
        self.reached_once = np.zeros(self.n, dtype=bool)
        obs, geo = self.observe()
        self._remaining = geo["remaining"]
        info = self._info(geo, np.zeros(self.n, dtype=bool), first=True)
        return obs, info

    def _lift(self, xy: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        if self.pos_dim == 2:
            return xy
        lo, hi = self.config.z_band
        return np.concatenate([xy, rng.uniform(lo, hi, (len(xy), 1))], axis=1)

    def _antipodal(self) -> tuple[np.ndarray, np.ndarray]:
        c = self.config
        if c.world != "empty":
            raise ValueError("the antipodal-swap scenario needs world='empty' (a circle crosses maze walls)")
        size = c.area_size
        spacing = 4.0 * c.agent_radius + 0.1
        radius = max(0.4 * size, self.n * spacing / (2 * np.pi))
        if radius > 0.5 * size - 2 * c.agent_radius:
            raise ValueError(
                f"antipodal swap of {self.n} agents needs a circle of radius {radius:.2f} m, which does not "
                f"fit in a world of side {size:.2f} m (set area_size >= {2 * radius + 4 * c.agent_radius:.2f})"
            )
        ang = 2 * np.pi * np.arange(self.n) / self.n
        centre = np.array([size / 2, size / 2])
        s = centre + radius * np.stack([np.cos(ang), np.sin(ang)], 1)
        g = centre - (s - centre)
        if self.pos_dim == 3:
            z = np.full((self.n, 1), float(np.mean(c.z_band)))
            s, g = np.concatenate([s, z], 1), np.concatenate([g, z], 1)
        return s, g

    def _validate_points(self, pts, name: str) -> np.ndarray:
        c = self.config
        shapes = f"({self.n}, {self.pos_dim})" + (f" or ({self.n}, 2)" if self.pos_dim != 2 else "")
        try:
            pts = np.asarray(pts, dtype=float)
        except (TypeError, ValueError) as err:
            raise ValueError(
                f"reset option {name!r} must be a numeric {shapes} array of positions in metres: {err}"
            ) from None
        if pts.ndim != 2 or pts.shape[0] != self.n or pts.shape[1] not in (2, self.pos_dim):
            raise ValueError(f"{name} must have shape {shapes}, got {pts.shape}")
        if not np.all(np.isfinite(pts)):
            bad = int(np.argwhere(~np.isfinite(pts))[0, 0])
            raise ValueError(f"{name}[{bad}] (agent_{bad}) is not finite: {pts[bad]}")
        if pts.shape[1] == 2 and self.pos_dim == 3:
            pts = np.concatenate([pts, np.full((self.n, 1), float(np.mean(c.z_band)))], 1)
        if self.pos_dim == 3:
            z = pts[:, 2]
            bad = (z < c.agent_radius) | (z > c.arena_height - c.agent_radius)
            if bad.any():
                i = int(np.argmax(bad))
                raise ValueError(
                    f"{name}[{i}] (agent_{i}) at altitude {z[i]} is outside [r, arena_height - r] = "
                    f"[{c.agent_radius}, {c.arena_height - c.agent_radius}]"
                )
        xy = pts[:, :2]
        outside = ~self.world.inside_area(xy)
        if outside.any():
            i = int(np.argmax(outside))
            raise ValueError(f"{name}[{i}] (agent_{i}) at {xy[i]} is outside the world [0, {c.area_size:.2f}]^2")
        wd = self.world.wall_distance(xy)
        inwall = wd < c.agent_radius
        if inwall.any():
            i = int(np.argmax(inwall))
            raise ValueError(
                f"{name}[{i}] (agent_{i}) at {xy[i]} is within the agent radius of a wall "
                f"(distance {wd[i]:.3f} < r = {c.agent_radius})"
            )
        # separated means >= 2r (docs/safety.md): query_pairs includes pairs at exactly 2r, drop them
        pairs = cKDTree(pts).query_pairs(2 * c.agent_radius, output_type="ndarray")
        pairs = pairs[np.linalg.norm(pts[pairs[:, 0]] - pts[pairs[:, 1]], axis=1) < 2 * c.agent_radius]
        if len(pairs):
            i, j = pairs[0]
            raise ValueError(
                f"{name}: agents agent_{i} and agent_{j} overlap (distance "
                f"{np.linalg.norm(pts[i] - pts[j]):.3f} < 2r = {2 * c.agent_radius})"
            )
        return pts

    # ------------------------------------------------------------------ step
    def validate_actions(self, actions) -> np.ndarray:
        """(N, m) finite float array or ValueError naming the first bad agent; never mutates state."""
        if isinstance(actions, dict):
            raise ValueError("the batch API takes an (N, m) array; use the env's dict API for dicts")
        try:
            a = np.asarray(actions, dtype=float)
        except (ValueError, TypeError) as err:
            bad = first_bad_row(actions, self.n_input)
            where = f" (first bad row: agent_{bad})" if bad is not None else ""
            raise ValueError(f"actions must be a numeric ({self.n}, {self.n_input}) array{where}: {err}") from None
        if a.shape != (self.n, self.n_input):
            raise ValueError(f"actions must have shape ({self.n}, {self.n_input}), got {a.shape}")
        finite = np.isfinite(a).all(axis=1)
        if not finite.all():
            i = int(np.argmin(finite))
            raise ValueError(f"action for agent_{i} is not finite: {a[i]}")
        return a

    def step(self, actions) -> StepResult:
        """Apply (N, m) commands to every agent at once with the exact discrete map."""
        if self.world is None:
            raise RuntimeError("call reset() before step()")
        u = self.validate_actions(actions)
        c = self.config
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
        info = self._info(geo, violation, out_of_bounds=out_of_bounds, clipped=clipped)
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
        truncated = np.full(self.n, self.t >= c.max_steps)
        terminated = np.zeros(self.n, dtype=bool)
        return StepResult(obs, reward.astype(np.float32), terminated, truncated, info)

    def box_rule(self, u: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(N, m) commands through the env's action Box rule (``box_rule``)."""
        return box_rule(u, *self.action_bounds(), self.config.out_of_box)

    def _contain(self) -> np.ndarray:
        """Agents outside the arena [0, side]^2 (x [0, arena_height]) put back on it (``contain``)."""
        return contain(self.state, self.model, *self.arena_bounds())

    def _info(
        self,
        geo: dict,
        violation: np.ndarray,
        first: bool = False,
        out_of_bounds: np.ndarray | None = None,
        clipped: np.ndarray | None = None,
    ) -> dict[str, np.ndarray]:
        c = self.config
        nn = geo["nn_dist"]
        wd = geo["wall_dist"]
        col_a, col_w = collisions(nn, wd, c.agent_radius)
        dist_goal, speed = goal_distance_and_speed(self.state, self.goals, self.model)
        reached = dist_goal <= c.reach_tolerance
        if first:
            # the start state is not a step: its collisions and distances are folded into step 1
            # so that step counts and deadlock windows agree with the steps taken
            self._initial = (col_a, col_w, nn, wd)
            deadlocked = np.zeros(self.n, dtype=bool)
        else:
            if self._initial is not None:
                ia, iw, inn, iwd = self._initial
                self._initial = None
                col_a_m, col_w_m = col_a | ia, col_w | iw
                nn_m, wd_m = np.minimum(nn, inn), np.minimum(wd, iwd)
            else:
                col_a_m, col_w_m, nn_m, wd_m = col_a, col_w, nn, wd
            deadlocked = self.metrics.update(
                collided_agent=col_a_m,
                collided_wall=col_w_m,
                input_violation=violation,
                reached=reached,
                speed=speed,
                min_agent_distance=nn_m,
                min_wall_distance=wd_m,
            )
        oob = np.zeros(self.n, dtype=bool) if out_of_bounds is None else out_of_bounds
        return {
            # safety cost (Safe-RL constraints): a collision or leaving the arena; inputs separately
            "cost": (col_a | col_w | oob).astype(np.float64),
            "cost_input": violation.astype(np.float64),
            "collision_agent": col_a,
            "collision_wall": col_w,
            "input_violation": violation,
            "reached": reached,
            "deadlocked": deadlocked,
            "min_distance": nn,
            "min_wall_distance": wd,
            "out_of_bounds": oob,
            "action_clipped": np.zeros(self.n, dtype=bool) if clipped is None else clipped,
        }

    def route_waypoints(self) -> np.ndarray:
        """(N, 2) each agent's next waypoint on its route (``world.next_waypoint``) at the current
        positions: the one the latest observation holds while the agents, goals and world are the
        same (the safety filter's momentum asks for it on the state the env just observed)."""
        pos = self.positions
        cached = self.__dict__.get("_waypoints")
        if (
            cached is not None
            and cached[0] is self.world
            and cached[1].shape == pos.shape
            and np.array_equal(cached[1], pos)
            and np.array_equal(cached[2], self.goals)
        ):
            return cached[3].copy()
        return self.world.next_waypoint(np.ascontiguousarray(pos[:, :2]), self.goals[:, :2])[0]

    def observe(self) -> tuple[np.ndarray, dict]:
        """The observation of the current state, (N, obs_dim) float32, and its geometry: each agent's
        nearest-agent and nearest-wall distance, remaining route length and waypoint offset (what
        ``step`` and ``reset`` build their info and reward from).  Reads the state only (the
        neighbour lists and route caches it keeps give the same answers)."""
        # Every block is computed in float64 and rounded once into the float32 obs (the values of
        # the straightforward concatenation, bit for bit); the neighbour and wall blocks are
        # written through (N, K, n + 1) / (N, Kw, 3) views of obs, in row blocks that keep the
        # (rows, K, n) temporaries in cache, and absent entries are patched afterwards.
        c = self.config
        N, n, dpos = self.n, self.n_state, self.pos_dim
        state, goals, world = self.state, self.goals, self.world
        pos = self.positions
        xy = pos[:, :2]
        d, idx = self.neighbors()
        K, Kw = c.n_neighbors, c.n_wall_obs
        layout = self.layout
        wp, rem = world.next_waypoint(xy, goals[:, :2])
        # kept for route_waypoints() while the agents stay where they are (pos: a fresh gather, the
        # model's pos_idx is an index array)
        self._waypoints = (world, pos, goals.copy(), wp)
        if dpos == 3:
            dz = goals[:, 2] - pos[:, 2]
            wp_rel = np.empty((N, 3))
            np.subtract(wp, xy, out=wp_rel[:, :2])
            wp_rel[:, 2] = dz
            rem = rem + np.abs(dz)
        else:
            wp_rel = wp - pos
        fused = _kernels.enabled() and K > 0 and Kw > 0
        if fused:  # one kernel call writes every block (the same values as the numpy code below)
            wd, wpts, _ = world.nearest_walls(xy, Kw, c.wall_sensing_radius)
            obs = _kernels.assemble_obs(layout, state, goals, self.model.pos_idx, wp_rel, d, idx, wd, wpts, xy)
        else:
            obs = np.empty((N, layout.dim), dtype=np.float32)  # every column is written below
            obs[:, layout.own] = state
            obs[:, self.model.pos_idx] = pos - goals
            obs[:, layout.waypoint] = wp_rel
        if K > 0 and not fused:
            mask = np.isfinite(d)
            safe = np.where(mask, idx, 0)
            nb = layout.neighbour_block(obs)  # a view (splits the last axis)
            rows = 1024
            for r0 in range(0, N, rows):
                r1 = min(N, r0 + rows)
                # x_j - x_i in float64, rounded once into obs (the float32 cast of the float64 block)
                np.subtract(
                    np.take(state, safe[r0:r1], axis=0), state[r0:r1, None, :], out=nb[r0:r1, :, :n], casting="unsafe"
                )
            nb[:, :, n] = mask
            rows = np.flatnonzero(~mask[:, -1])  # nearest first: a row with an absent one ends with it
            if len(rows):  # absent neighbours: (x_0 - x_i) * 0, zeros with those signs
                ai, aj = np.nonzero(~mask[rows])
                ai = rows[ai]
                nb[ai, aj, :n] = (state[0] - state[ai]) * 0.0
        if Kw > 0:
            if not fused:
                wd, wpts, _ = world.nearest_walls(xy, Kw, c.wall_sensing_radius)
                self._wall_block(obs, wd, wpts, xy)
            # collisions need the nearest wall even beyond the sensing radius of the observation
            wall = wd[:, 0].copy()
            far = ~np.isfinite(wall)
            if far.any():
                wall[far] = world.wall_distance(xy[far])
        else:
            wall = world.wall_distance(xy)
        # collisions must not depend on the sensing radius: below 2r, look as far as 2r for them
        reach = 2.0 * c.agent_radius
        nn = (
            d[:, 0] if K > 0 and c.sensing_radius >= reach else self.neighbors(1, max(reach, c.sensing_radius))[0][:, 0]
        )
        far = ~np.isfinite(nn)
        if far.any() and N > 1:
            # the metrics' nearest distance must not depend on the sensing radius either: agents with
            # no neighbour in range get their true nearest (rare in a dense swarm)
            nn = nn.copy()
            # the compiled search gives the tree's distance bit for bit (ties and coincident agents
            # change which agent, not the distance) without building a tree of every agent
            near = _kernels.nearest_other(pos, np.flatnonzero(far)) if _kernels.enabled() else None
            nn[far] = near[0] if near is not None else self.position_tree().query(pos[far], k=2)[0][:, 1]
        return obs, {"nn_dist": nn, "wall_dist": wall, "remaining": rem, "waypoint_rel": wp_rel}

    def _wall_block(self, obs, wd, wpts, xy) -> None:
        """The numpy code of the wall block (nearest wall points minus own xy, and the mask)."""
        wmask = np.isfinite(wd)
        wv = self.layout.wall_block(obs)
        np.subtract(wpts, xy[:, None, :], out=wv[:, :, :2], casting="unsafe")
        wv[:, :, 2] = wmask
        rows = np.flatnonzero(~wmask[:, -1])  # nearest first
        if len(rows):  # no wall in range: (pad point - x) * 0
            ai, aj = np.nonzero(~wmask[rows])
            ai = rows[ai]
            wv[ai, aj, :2] = (wpts[ai, aj] - xy[ai]) * 0.0

    @property
    def state_dim_global(self) -> int:
        """Length of ``global_state()``: N x (n + d)."""
        return self.n * (self.n_state + self.pos_dim)

    def global_state(self) -> np.ndarray:
        """PettingZoo's global state: every agent's state then its goal, agent by agent, flat float32
        (``[x_0, goal_0, x_1, goal_1, ...]``, length N (n + d)); for centralized critics."""
        out = np.empty((self.n, self.n_state + self.pos_dim), dtype=np.float32)
        out[:, : self.n_state] = self.state
        out[:, self.n_state :] = self.goals
        return out.reshape(-1)

    def episode_metrics(self) -> dict:
        """The metric summary of the episode so far (definitions in ``maicbf_env.metrics``)."""
        return self.metrics.summary()

    def record_filter_report(self, triggered: np.ndarray) -> None:
        """Count this step's MPC-ICBF triggers (bool (N,)) in the episode metrics."""
        self.metrics.record_filter_report(triggered)

    def record_controller_time(self, seconds: float) -> None:
        """Record the policy + filter wall time of this step in the episode metrics."""
        self.metrics.record_controller_time(seconds)

    # older private names of ``observe`` and ``reached_once`` (maicbf_env.learning and some tests read them)
    _observe = observe

    @property
    def _reached_once(self) -> np.ndarray:
        return self.reached_once

    # ------------------------------------------------------------------ rendering support
    def render_data(self) -> dict:
        return {
            "positions": self.positions,
            "goals": self.goals,
            "walls": self.world.walls,
            "area": (0.0, 0.0, self.config.area_size, self.config.area_size),
        }
