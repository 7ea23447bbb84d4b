"""The batched simulator core: arrays in, arrays out.

``Swarm`` holds every agent's state, goal and bookkeeping as arrays and steps them all at once.
The PettingZoo adapter (``env.py``), the safety filter and fast policies all talk to it in arrays;
dicts exist only at the PettingZoo edge.  The observation is written through ``ObsLayout``
(``maicbf_env.obs``), the one place that knows its slices.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace

import numpy as np
from scipy.spatial import cKDTree

from . import _kernels
from .dynamics import LinearModel, make_model
from .metrics import EpisodeMetrics, MetricConfig, collisions, input_violations
from .obs import ObsLayout
from .worlds import PAPER_MAZE_SIDE, PAPER_MAZE_Z_BAND, World, make_world

__all__ = ["SwarmConfig", "Swarm", "StepResult", "UnknownOptionError"]


@dataclass(frozen=True)
class SwarmConfig:
    """Every option of the simulator.  ``None`` fields get a derived default (see ``resolved``)."""

    n_agents: int = 64
    world: str = "maze"
    dynamics: str = "quadrotor"
    dt: float = 0.05
    max_steps: int | None = None  # default: 4 * side / (v_max dt) steps
    area_size: float | None = None  # default: 10 m up to 64 agents, then 10 * sqrt(N / 64) (paper_maze: 20 m, 20 * sqrt(N / 64))
    agent_radius: float = 0.1
    sensing_radius: float | None = None  # default: what the safety filter's argument needs
    n_neighbors: int = 8
    n_wall_obs: int = 4
    wall_sensing_radius: float = 1.5
    clip_actions: bool = False
    scenario: str = "random"  # "random" | "antipodal"
    # quadrotors: starts and goals are sampled in this height band; default (0.5, 1.5) m, and in the
    # paper's maze the anchors' band, (1, 6) m (MA-CBF's goal heights, below its 6 m blocks)
    z_band: tuple[float, float] | None = None
    reach_tolerance: float | None = None  # default 2r
    action_scale: float = 3.0  # action Box = +- action_scale * input limits
    # rewards
    progress_weight: float = 10.0
    goal_bonus: float = 1.0
    collision_penalty: float = 1.0
    violation_penalty: float = 0.1
    deadlock_window: int = 40
    stop_speed: float = 0.01
    # the arena: agents outside [0, side]^2 x [0, arena_height] are flagged ``out_of_bounds`` (in
    # ``cost``, penalised) and put back on its boundary (outward velocity zeroed): that needs crossing
    # a boundary wall, the floor or the ceiling first, which a filtered agent never does
    arena_height: float | None = None  # quadrotors; default: top of z_band + 1.5 m
    out_of_bounds_penalty: float = 1.0
    # commands outside the action Box (+- action_scale x the limits): "clip" to the Box (reported
    # as ``action_clipped``) or "error"; commands beyond the limits but inside the Box are applied
    # and counted as input violations
    out_of_box: str = "clip"
    world_seed: int | None = None  # fixes the floor plan (maze walls) across resets
    model_kwargs: dict = field(default_factory=dict)

    def __new__(cls, *args, **kwargs):
        # an unknown keyword gets the one-line ValueError of a bad value, listing the valid options
        # (the dataclass __init__ would raise TypeError "unexpected keyword argument" without them)
        unknown = [k for k in kwargs if k not in _option_names(cls)]
        if unknown:
            raise UnknownOptionError(unknown_option_message(unknown, _option_names(cls)))
        return super().__new__(cls)

    def resolved(self, model: LinearModel) -> "SwarmConfig":
        """Fill derived defaults and validate every option (message: option, value, valid range)."""
        _int_option("n_agents", self.n_agents, 1)
        if self.world not in WORLDS:
            raise ValueError(f"unknown world {self.world!r}; expected one of {', '.join(WORLDS)}")
        if self.scenario not in ("random", "antipodal"):
            raise ValueError(f"unknown scenario {self.scenario!r}; expected 'random' or 'antipodal'")
        if self.out_of_box not in ("clip", "error"):
            raise ValueError(f"out_of_box must be 'clip' or 'error', got {self.out_of_box!r}")
        _positive("dt", self.dt)
        _positive("agent_radius", self.agent_radius)
        _int_option("n_neighbors", self.n_neighbors, 0)
        _int_option("n_wall_obs", self.n_wall_obs, 0)
        _positive("wall_sensing_radius", self.wall_sensing_radius, allow_zero=True)
        _positive("action_scale", self.action_scale)
        if self.action_scale < 1.0:
            raise ValueError(f"action_scale must be >= 1 (the action Box must hold the input limits), "
                             f"got {self.action_scale}")
        for name in ("progress_weight", "goal_bonus", "collision_penalty", "violation_penalty",
                     "out_of_bounds_penalty"):
            if not _is_real(getattr(self, name)) or not np.isfinite(getattr(self, name)):
                raise ValueError(f"{name} must be a finite number, got {getattr(self, name)!r}")
        _int_option("deadlock_window", self.deadlock_window, 1)
        _positive("stop_speed", self.stop_speed)
        if self.world_seed is not None:
            _int_option("world_seed", self.world_seed, 0)
        try:
            band = self.z_band if self.z_band is not None else (
                PAPER_MAZE_Z_BAND if self.world == "paper_maze" else (0.5, 1.5))
            lo, hi = (float(v) for v in band)
        except (TypeError, ValueError):
            raise ValueError(f"z_band must be two numbers (low, high) in metres, got {self.z_band!r}") from None
        if not (np.isfinite(lo) and np.isfinite(hi) and 0.0 <= lo <= hi):
            raise ValueError(f"z_band must satisfy 0 <= low <= high (finite), got {self.z_band!r}")
        size = self.area_size
        if size is not None:
            _positive("area_size", size)
        if size is None:  # constant density; the paper's maze has MA-CBF's side (20 m at 64 agents)
            side = PAPER_MAZE_SIDE if self.world == "paper_maze" else 10.0
            size = side * float(np.sqrt(max(1.0, self.n_agents / 64.0)))
        sensing = self.sensing_radius
        if sensing is None:
            need = model.required_sensing_radius(self.agent_radius)
            sensing = float(np.ceil(need * 10.0) / 10.0)
        _positive("sensing_radius", sensing)
        steps = self.max_steps
        if steps is None:
            steps = int(np.ceil(4.0 * size / (model.v_max * self.dt)))
        _int_option("max_steps", steps, 1)
        reach = self.reach_tolerance if self.reach_tolerance is not None else 2.0 * self.agent_radius
        _positive("reach_tolerance", reach)
        height = self.arena_height if self.arena_height is not None else hi + 1.5
        _positive("arena_height", height)
        if height < hi:
            raise ValueError(f"arena_height {height} is below the top of z_band {hi}")
        if model.pos_dim == 3 and not (self.agent_radius <= lo and hi <= height - self.agent_radius):
            # starts and goals are agent centres: the whole body must be inside [0, arena_height]
            raise ValueError(f"z_band must lie within [agent_radius, arena_height - agent_radius] = "
                             f"[{self.agent_radius}, {height - self.agent_radius}], got {self.z_band!r}")
        return replace(self, area_size=float(size), sensing_radius=float(sensing), max_steps=int(steps),
                       reach_tolerance=float(reach), n_agents=int(self.n_agents), arena_height=float(height),
                       z_band=(lo, hi))


class UnknownOptionError(ValueError, TypeError):
    """An option name that does not exist (a ValueError like a bad value; a TypeError for code that
    catches Python's "unexpected keyword argument")."""


def _option_names(cls) -> tuple[str, ...]:
    import dataclasses

    return tuple(f.name for f in dataclasses.fields(cls) if f.init)


def unknown_option_message(unknown, valid, extra=("render_mode",)) -> str:
    """``unknown option 'nagents' (did you mean 'n_agents'?); valid options: ...`` on one line."""
    import difflib

    names = list(valid) + [e for e in extra if e not in valid]
    parts = []
    for k in unknown:
        close = difflib.get_close_matches(str(k), names, n=1)
        parts.append(f"{k!r}" + (f" (did you mean {close[0]!r}?)" if close else ""))
    return (f"unknown option{'s' if len(unknown) > 1 else ''} {', '.join(parts)}; "
            f"valid options: {', '.join(names)}")


WORLDS = ("empty", "maze", "paper_maze")
RESET_OPTIONS = ("starts", "goals", "scenario", "world_seed")


def _is_real(v) -> bool:
    return isinstance(v, (int, float, np.integer, np.floating)) and not isinstance(v, bool)


def _positive(name: str, value, allow_zero: bool = False) -> None:
    ok = _is_real(value) and np.isfinite(value) and (value >= 0 if allow_zero else value > 0)
    if not ok:
        rng = "a finite number >= 0" if allow_zero else "a positive finite number"
        raise ValueError(f"{name} must be {rng}, got {value!r}")


def _int_option(name: str, value, low: int) -> None:
    if not isinstance(value, (int, np.integer)) or isinstance(value, bool) or value < low:
        raise ValueError(f"{name} must be an integer >= {low}, got {value!r}")


@dataclass
class StepResult:
    """What ``Swarm.step`` returns: arrays over agents."""

    obs: np.ndarray
    reward: np.ndarray
    terminated: np.ndarray
    truncated: np.ndarray
    info: dict[str, np.ndarray]


def _first_bad_row(actions, m: int):
    """Index of the first row that is not a numeric length-m vector (for error messages)."""
    try:
        for i, row in enumerate(actions):
            try:
                if np.asarray(row, dtype=float).shape != (m,):
                    return i
            except (ValueError, TypeError):
                return i
    except TypeError:
        return None
    return None


def box_rule(u: np.ndarray, lo: np.ndarray, hi: np.ndarray, out_of_box: str, who=None):
    """The env's action Box rule on (rows, m) commands: (the commands clipped to the Box, the rows
    that were outside it).  Judged against the Box's own float32 bounds, so a command exactly at the
    Box edge (where SB3 clips to) is inside; the applied command is clipped to the exact float64
    bounds.  ``out_of_box="error"`` refuses a command outside, naming its row (``who(i)``)."""
    clipped = ((u < lo.astype(np.float32)) | (u > hi.astype(np.float32))).any(axis=1)
    if clipped.any() and out_of_box == "error":
        i = int(np.argmax(clipped))
        name = who(i) if who is not None else f"agent_{i}"
        raise ValueError(f"action for {name} {u[i]} is outside the action space [{lo}, {hi}] "
                         f"(out_of_box='error'; 'clip' clips to the Box)")
    return np.clip(u, lo, hi), clipped


def contain(state: np.ndarray, model, lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    """Flag the rows of ``state`` outside the arena [lo, hi] and put them back on its boundary with
    the outward velocity zeroed (in place).  The clamp cannot touch the safety argument: in xy,
    reaching it means crossing a boundary wall first, and the safety filter keeps every agent centre
    within [r, arena_height - r] in altitude (floor and ceiling rows), so a filtered agent is never
    clamped; it stops unfiltered agents from leaving the arena."""
    pos = state[:, model.pos_idx]
    below, above = pos < lo, pos > hi
    outside = (below | above).any(axis=1)
    if outside.any():
        pi, vi = model.pos_idx, model.vel_idx
        rows = np.flatnonzero(outside)
        sub = state[rows]
        vel = sub[:, vi]
        vel[(below[rows] & (vel < 0)) | (above[rows] & (vel > 0))] = 0.0
        sub[:, vi] = vel
        sub[:, pi] = np.clip(sub[:, pi], lo, hi)
        state[rows] = sub
    return outside


def goal_distance_and_speed(state: np.ndarray, goals: np.ndarray, model) -> tuple[np.ndarray, np.ndarray]:
    """Each row's distance to its goal and its speed; == np.linalg.norm(axis=1) bit for bit (numpy
    sums 2 or 3 squares in order)."""
    pi, vi = model.pos_idx, model.vel_idx
    if len(pi) > 3:
        return np.linalg.norm(state[:, pi] - goals, axis=1), np.linalg.norm(state[:, vi], axis=1)
    e = state[:, pi[0]] - goals[:, 0]
    acc = e * e
    v = state[:, vi[0]]
    sp = v * v
    for j in range(1, len(pi)):
        e = state[:, pi[j]] - goals[:, j]
        acc += e * e
        v = state[:, vi[j]]
        sp += v * v
    return np.sqrt(acc), np.sqrt(sp)


class Swarm:
    """Batched multi-agent simulator over a world and a dynamics model."""

    def __init__(self, config: SwarmConfig | None = None, **kwargs):
        config = config if config is not None else SwarmConfig(**kwargs)
        _positive("dt", config.dt)  # before the model: its exact discretisation divides by nothing else
        self.model: LinearModel = make_model(config.dynamics, dt=config.dt, **config.model_kwargs)
        self.config = config.resolved(self.model)
        c = self.config
        self.n = c.n_agents
        self.n_state = self.model.state_dim
        self.n_input = self.model.input_dim
        self.pos_dim = self.model.pos_dim
        self.layout = ObsLayout(self.n_state, self.pos_dim, c.n_neighbors, c.n_wall_obs,
                                tuple(int(i) for i in self.model.pos_idx))
        self.obs_dim = self.layout.dim
        self.metrics = EpisodeMetrics(self.n, MetricConfig(stop_speed=c.stop_speed, deadlock_window=c.deadlock_window))
        self.world: World | None = None
        self.state = np.zeros((self.n, self.n_state))
        self.goals = np.zeros((self.n, self.pos_dim))
        self.t = 0
        self._rng = np.random.default_rng()
        self._initial = None
        # bumped by every reset (a new world and new agents): whoever caches per-episode data (the
        # safety filter's wall tables and momentum) compares it to know that data is stale
        self.episode = 0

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
            _int_option("world_seed", seed, 0)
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
        self._reached_once = np.zeros(self.n, dtype=bool)
        obs, geo = self._observe()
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
                f"fit in a world of side {size:.2f} m (set area_size >= {2 * radius + 4 * c.agent_radius:.2f})")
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
            raise ValueError(f"reset option {name!r} must be a numeric {shapes} "
                             f"array of positions in metres: {err}") from None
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
                raise ValueError(f"{name}[{i}] (agent_{i}) at altitude {z[i]} is outside [r, arena_height - r] = "
                                 f"[{c.agent_radius}, {c.arena_height - c.agent_radius}]")
        xy = pts[:, :2]
        outside = ~self.world.inside_area(xy)
        if outside.any():
            i = int(np.argmax(outside))
            raise ValueError(f"{name}[{i}] (agent_{i}) at {xy[i]} is outside the world [0, {c.area_size:.2f}]^2")
        wd = self.world.wall_distance(xy)
        inwall = wd < c.agent_radius
        if inwall.any():
            i = int(np.argmax(inwall))
            raise ValueError(f"{name}[{i}] (agent_{i}) at {xy[i]} is within the agent radius of a wall "
                             f"(distance {wd[i]:.3f} < r = {c.agent_radius})")
        # separated means >= 2r (docs/safety.md): query_pairs includes pairs at exactly 2r, drop them
        pairs = cKDTree(pts).query_pairs(2 * c.agent_radius, output_type="ndarray")
        pairs = pairs[np.linalg.norm(pts[pairs[:, 0]] - pts[pairs[:, 1]], axis=1) < 2 * c.agent_radius]
        if len(pairs):
            i, j = pairs[0]
            raise ValueError(f"{name}: agents agent_{i} and agent_{j} overlap (distance "
                             f"{np.linalg.norm(pts[i] - pts[j]):.3f} < 2r = {2 * c.agent_radius})")
        return pts

    # ------------------------------------------------------------------ step
    def validate_actions(self, actions) -> np.ndarray:
        """(N, m) finite float array or ValueError naming the first bad agent; never mutates state."""
        if isinstance(actions, dict):
            raise ValueError("the batch API takes an (N, m) array; use the env's dict API for dicts")
        try:
            a = np.asarray(actions, dtype=float)
        except (ValueError, TypeError) as err:
            bad = _first_bad_row(actions, self.n_input)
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
        obs, geo = self._observe()
        progress = self._remaining - geo["remaining"]
        self._remaining = geo["remaining"]
        info = self._info(geo, violation, out_of_bounds=out_of_bounds, clipped=clipped)
        reached = info["reached"]
        arrived = reached & ~self._reached_once
        self._reached_once |= reached
        collided = info["collision_agent"] | info["collision_wall"]
        reward = (c.progress_weight * progress + c.goal_bonus * arrived
                  - c.collision_penalty * collided - c.violation_penalty * violation
                  - c.out_of_bounds_penalty * out_of_bounds)
        truncated = np.full(self.n, self.t >= c.max_steps)
        terminated = np.zeros(self.n, dtype=bool)
        return StepResult(obs, reward.astype(np.float32), terminated, truncated, info)

    def box_rule(self, u: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(N, m) commands through the env's action Box rule (``box_rule``)."""
        return box_rule(u, *self.action_bounds(), self.config.out_of_box)

    def _contain(self) -> np.ndarray:
        """Agents outside the arena [0, side]^2 (x [0, arena_height]) put back on it (``contain``)."""
        return contain(self.state, self.model, *self.arena_bounds())

    def _info(self, geo: dict, violation: np.ndarray, first: bool = False, out_of_bounds: np.ndarray | None = None,
              clipped: np.ndarray | None = None) -> dict[str, np.ndarray]:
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
            deadlocked = self.metrics.update(collided_agent=col_a_m, collided_wall=col_w_m, input_violation=violation,
                                             reached=reached, speed=speed, min_agent_distance=nn_m,
                                             min_wall_distance=wd_m)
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

    # ------------------------------------------------------------------ sensing
    def neighbors(self, k: int | None = None, radius: float | None = None) -> tuple[np.ndarray, np.ndarray]:
        """k nearest agents within radius: (distance (N, k), index (N, k)); inf / N when absent.

        Exactly ``cKDTree(positions).query(positions, k + 1, distance_upper_bound=radius)`` without
        the self column, computed from Verlet lists: each agent lists the agents within
        ``min(radius, d + skin) + skin`` of it (skin = 0.1 radius, d its (k+1)-th nearest distance,
        self included), found with one pair query of the tree, and the lists are reused while no
        agent has moved more than skin / 2 since: they then hold its k + 1 nearest within
        ``radius``.  Distances to the listed agents use cKDTree's own expression (bit for bit);
        rows whose k nearest are not unambiguous (equal distances, a distance within 1e-12 of
        ``radius``) are answered by the tree query itself, as are small swarms, large k or radius,
        and crowds (the lists would be long).
        """
        k = self.config.n_neighbors if k is None else k
        radius = self.config.sensing_radius if radius is None else radius
        pos = self.positions
        N, dpos = self.n, self.pos_dim
        kk = min(k + 1, N)
        # threads pay off only for large swarms (2 cores: ~1.4x at 10k; a loss below ~2k agents)
        workers = 1 if N < 2048 else -1
        tree = None
        skin = 0.1 * radius
        use_lists = (N >= 128 and 2 <= kk <= 64 and 0.0 < radius <= 0.25 * self.config.area_size
                     and (np.abs(pos) < 1e100).all())
        cache = self.__dict__.get("_verlet") if use_lists else None
        if cache is not None and cache[0] == (kk, radius) and cache[1].shape == pos.shape:
            disp = pos - cache[1]
            disp *= disp
            if not disp.sum(axis=1).max() < (0.45 * skin) ** 2:
                cache = None
        else:
            cache = None
        built = None
        if use_lists and cache is None and _kernels.enabled():
            # the lists on a grid in one kernel (the same sets as the pair query below; their order
            # within a row only breaks exact ties, and those rows take the tree query); no lists for
            # a crowd: at most 64 agents per (radius + skin)-wide square
            built, crowd = _kernels.verlet_lists(pos, radius + skin, 64)
            use_lists = not crowd
        if use_lists and cache is None and built is None:
            # no lists for a crowd: at most 64 agents per (radius + skin)-wide square
            h = radius + skin
            cid = np.clip(np.floor(pos[:, :2] / h), -1e6, 1e6).astype(np.int64)
            _, occupancy = np.unique(cid[:, 0] * 2000003 + cid[:, 1], return_counts=True)
            use_lists = occupancy.max() <= 64
        if use_lists:
            rebuilt = cache is None
            if rebuilt and built is not None:
                cache = ((kk, radius), pos.copy(), built)
            elif rebuilt:  # (re)build the lists: every pair within radius + skin, and self
                tree = cKDTree(pos)
                pairs = tree.query_pairs(radius + skin, output_type="ndarray")
                src = np.concatenate([pairs[:, 0], pairs[:, 1], np.arange(N)])
                dst = np.concatenate([pairs[:, 1], pairs[:, 0], np.arange(N)])
                order = np.argsort(src.astype(np.uint16) if N <= 65535 else src, kind="stable")
                src, dst = src[order], dst[order]
                cnt = np.bincount(src, minlength=N)
                slot = np.arange(len(src)) - (np.cumsum(cnt) - cnt)[src]
                lst = np.full((int(cnt.max()), N), N, dtype=np.intp)  # (L, N): rows of N agents
                lst[slot, src] = dst
                cache = ((kk, radius), pos.copy(), lst)
            lst = cache[2]
            L = lst.shape[0]
        if use_lists and _kernels.enabled():  # the picks below in one kernel pass (same answers)
            d, idx, ok, trimmed = _kernels.neighbour_picks(pos, lst, kk, radius, rebuilt)
            if rebuilt:
                self._verlet = ((kk, radius), cache[1], trimmed)
            if not ok.all():  # ambiguous rows: the tree query itself (per-point results, same tree)
                rows = np.flatnonzero(~ok)
                if tree is None:
                    tree = cKDTree(pos)
                df, jf = tree.query(pos[rows], k=kk, distance_upper_bound=radius, workers=workers)
                d[rows], idx[rows] = df.reshape(len(rows), kk), jf.reshape(len(rows), kk)
        elif use_lists:
            # squared distances to the listed agents, summed in cKDTree's order (index N -> a point
            # 1e150 away: finite keys, so the float sort below never meets a NaN bit pattern)
            ext = np.empty((dpos, N + 1))
            ext[:, :N] = pos.T
            ext[:, N] = 1e150
            d2 = None
            for c in range(dpos):
                t = np.take(ext[c], lst)
                t -= ext[c, :N]
                t *= t
                if d2 is None:
                    d2 = t
                else:
                    d2 += t
            # the kk + 1 nearest: one key per entry, the squared distance with the list row in its
            # lowest mantissa bits (non-negative doubles order like their bit patterns), sorted as
            # doubles along contiguous rows (a full sort of short rows beats a partition)
            S = min(kk + 1, L)
            bits = max(1, (L - 1).bit_length())
            low = np.int64((1 << bits) - 1)
            key = d2.view(np.int64) & ~low
            key |= np.arange(L, dtype=np.int64)[:, None]
            key = np.ascontiguousarray(key.T).view(np.float64)
            key.sort(axis=1)
            if rebuilt:
                # While every agent stays within skin / 2 of here, distances change by < skin: an
                # agent farther than min(radius + skin, d_kk + 2 skin) now (d_kk: the kk-th
                # nearest, self included) can't be among the kk nearest within radius then.
                order = np.ascontiguousarray(key.T).view(np.int64) & low
                order *= N
                order += np.arange(N)
                d2s = np.take(d2, order)  # (L, N), each column sorted
                dkk = d2s[kk - 1] if L >= kk else np.full(N, np.inf)
                thr = np.minimum(radius + skin, np.sqrt(dkk) + 2.0 * skin) * (1.0 + 1e-9)
                keep = d2s <= thr * thr  # a prefix of each column
                width = max(1, int(keep.sum(axis=0).max()))
                trimmed = np.where(keep[:width], np.take(lst, order[:width]), N)
                self._verlet = ((kk, radius), cache[1], trimmed)
            flat = np.ascontiguousarray(key[:, :S].T).view(np.int64) & low  # (S, N) list rows of the picks
            flat *= N
            flat += np.arange(N)
            dsel = np.sqrt(np.take(d2, flat))  # cKDTree's distances of the picks, (S, N)
            isel = np.take(lst, flat)
            lo, hi = radius * (1.0 - 1e-12), radius * (1.0 + 1e-12)
            dl, dr = dsel[:-1], dsel[1:]
            ok = ((dr > dl * (1.0 + 1e-12)) | (dl > hi)).all(axis=0)
            ok &= ~((dsel >= lo) & (dsel <= hi)).any(axis=0)
            m = min(S, kk)
            within = dsel[:m] < radius
            d = np.empty((N, kk))
            idx = np.empty((N, kk), dtype=np.intp)
            np.copyto(d.T[:m], np.where(within, dsel[:m], np.inf))
            np.copyto(idx.T[:m], np.where(within, isel[:m], N))
            if m < kk:
                d[:, m:] = np.inf
                idx[:, m:] = N
            if not ok.all():  # ambiguous rows: the tree query itself (per-point results, same tree)
                rows = np.flatnonzero(~ok)
                if tree is None:
                    tree = cKDTree(pos)
                df, jf = tree.query(pos[rows], k=kk, distance_upper_bound=radius, workers=workers)
                d[rows], idx[rows] = df.reshape(len(rows), kk), jf.reshape(len(rows), kk)
        else:
            tree = cKDTree(pos)
            d, idx = tree.query(pos, k=kk, distance_upper_bound=radius, workers=workers)
            d, idx = d.reshape(self.n, kk), idx.reshape(self.n, kk)
        d, idx = d[:, 1:], idx[:, 1:]  # drop self (distance 0, always first)
        if k + 1 > kk:
            pad = k + 1 - kk
            d = np.concatenate([d, np.full((self.n, pad), np.inf)], 1)
            idx = np.concatenate([idx, np.full((self.n, pad), self.n)], 1)
        if tree is not None:  # the latest tree built (not every call builds one)
            self._kdtree = (pos, tree)
        return d, idx

    def position_tree(self) -> cKDTree:
        """A cKDTree of the current positions: the one the latest neighbour search built when the
        agents have not moved since (the safety filter's pair query then shares it), else a new one."""
        pos = self.positions
        cached = self.__dict__.get("_kdtree")
        if cached is None or cached[0].shape != pos.shape or not np.array_equal(cached[0], pos):
            cached = self._kdtree = (pos, cKDTree(pos))
        return cached[1]

    def cached_position_tree(self) -> cKDTree | None:
        """The tree of the current positions if the latest neighbour search built one (no new
        tree: for callers that can do without, like the safety filter's kernels)."""
        cached = self.__dict__.get("_kdtree")
        if cached is not None and cached[0].shape == self.positions.shape and np.array_equal(cached[0], self.positions):
            return cached[1]
        return None

    def route_waypoints(self) -> np.ndarray:
        """(N, 2) each agent's next waypoint on its route (``world.next_waypoint``) at the current
        positions: the one the latest observation holds while the agents, goals and world are the
        same (the safety filter's momentum asks for it on the state the env just observed)."""
        pos = self.positions
        cached = self.__dict__.get("_waypoints")
        if (cached is not None and cached[0] is self.world and cached[1].shape == pos.shape
                and np.array_equal(cached[1], pos) and np.array_equal(cached[2], self.goals)):
            return cached[3].copy()
        return self.world.next_waypoint(np.ascontiguousarray(pos[:, :2]), self.goals[:, :2])[0]

    def _observe(self) -> tuple[np.ndarray, dict]:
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
        if fused:  # one kernel pass writes every block (the same values as the numpy code below)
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
                np.subtract(np.take(state, safe[r0:r1], axis=0), state[r0:r1, None, :], out=nb[r0:r1, :, :n],
                            casting="unsafe")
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
        nn = d[:, 0] if K > 0 and c.sensing_radius >= reach else self.neighbors(1, max(reach, c.sensing_radius))[0][:, 0]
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
        out[:, self.n_state:] = self.goals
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

    # ------------------------------------------------------------------ rendering support
    def render_data(self) -> dict:
        return {"positions": self.positions, "goals": self.goals, "walls": self.world.walls,
                "area": (0.0, 0.0, self.config.area_size, self.config.area_size)}
