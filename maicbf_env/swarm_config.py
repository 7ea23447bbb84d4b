"""The simulator's options: ``SwarmConfig`` (every option, its derived defaults and its checks) and
the option errors shared by the env edges (an unknown name, a bad value: one line naming the option,
the value and the valid range).
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace

import numpy as np

from .dynamics import LinearModel
from .worlds import PAPER_MAZE_SIDE, PAPER_MAZE_Z_BAND, WORLDS

__all__ = [
    "SwarmConfig",
    "UnknownOptionError",
    "unknown_option_message",
    "option_names",
    "RESET_OPTIONS",
    "require_positive",
    "require_int",
    "is_real",
]


@dataclass(frozen=True)
class SwarmConfig:
    """Every option of the simulator.  ``None`` fields get a derived default (see ``resolved``)."""

    n_agents: int = 64
    world: str = "maze"
    dynamics: str = "quadrotor"
    dt: float = 0.05
    max_steps: int | None = None  # default: 4 * side / (v_max dt) steps
    area_size: float | None = (
        None  # default: 10 m up to 64 agents, then 10 * sqrt(N / 64) (paper_maze: 20 m, 20 * sqrt(N / 64))
    )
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
        unknown = [k for k in kwargs if k not in option_names(cls)]
        if unknown:
            raise UnknownOptionError(unknown_option_message(unknown, option_names(cls)))
        return super().__new__(cls)

    def resolved(self, model: LinearModel) -> "SwarmConfig":
        """Fill derived defaults and validate every option (message: option, value, valid range)."""
        require_int("n_agents", self.n_agents, 1)
        if self.world not in WORLDS:
            raise ValueError(f"unknown world {self.world!r}; expected one of {', '.join(WORLDS)}")
        if self.scenario not in ("random", "antipodal"):
            raise ValueError(f"unknown scenario {self.scenario!r}; expected 'random' or 'antipodal'")
        if self.out_of_box not in ("clip", "error"):
            raise ValueError(f"out_of_box must be 'clip' or 'error', got {self.out_of_box!r}")
        require_positive("dt", self.dt)
        require_positive("agent_radius", self.agent_radius)
        require_int("n_neighbors", self.n_neighbors, 0)
        require_int("n_wall_obs", self.n_wall_obs, 0)
        require_positive("wall_sensing_radius", self.wall_sensing_radius, allow_zero=True)
        require_positive("action_scale", self.action_scale)
        if self.action_scale < 1.0:
            raise ValueError(
                f"action_scale must be >= 1 (the action Box must hold the input limits), got {self.action_scale}"
            )
        for name in (
            "progress_weight",
            "goal_bonus",
            "collision_penalty",
            "violation_penalty",
            "out_of_bounds_penalty",
        ):
            if not is_real(getattr(self, name)) or not np.isfinite(getattr(self, name)):
                raise ValueError(f"{name} must be a finite number, got {getattr(self, name)!r}")
        require_int("deadlock_window", self.deadlock_window, 1)
        require_positive("stop_speed", self.stop_speed)
        if self.world_seed is not None:
            require_int("world_seed", self.world_seed, 0)
        try:
            band = (
                self.z_band
                if self.z_band is not None
                else (PAPER_MAZE_Z_BAND if self.world == "paper_maze" else (0.5, 1.5))
            )
            lo, hi = (float(v) for v in band)
        except (TypeError, ValueError):
            raise ValueError(f"z_band must be two numbers (low, high) in metres, got {self.z_band!r}") from None
        if not (np.isfinite(lo) and np.isfinite(hi) and 0.0 <= lo <= hi):
            raise ValueError(f"z_band must satisfy 0 <= low <= high (finite), got {self.z_band!r}")
        size = self.area_size
        if size is not None:
            require_positive("area_size", size)
        if size is None:  # constant density; the paper's maze has MA-CBF's side (20 m at 64 agents)
            side = PAPER_MAZE_SIDE if self.world == "paper_maze" else 10.0
            size = side * float(np.sqrt(max(1.0, self.n_agents / 64.0)))
        sensing = self.sensing_radius
        if sensing is None:
            need = model.required_sensing_radius(self.agent_radius)
            sensing = float(np.ceil(need * 10.0) / 10.0)
        require_positive("sensing_radius", sensing)
        steps = self.max_steps
        if steps is None:
            steps = int(np.ceil(4.0 * size / (model.v_max * self.dt)))
        require_int("max_steps", steps, 1)
        reach = self.reach_tolerance if self.reach_tolerance is not None else 2.0 * self.agent_radius
        require_positive("reach_tolerance", reach)
        height = self.arena_height if self.arena_height is not None else hi + 1.5
        require_positive("arena_height", height)
        if height < hi:
            raise ValueError(f"arena_height {height} is below the top of z_band {hi}")
        if model.pos_dim == 3 and not (self.agent_radius <= lo and hi <= height - self.agent_radius):
            # starts and goals are agent centres: the whole body must be inside [0, arena_height]
            raise ValueError(
                f"z_band must lie within [agent_radius, arena_height - agent_radius] = "
                f"[{self.agent_radius}, {height - self.agent_radius}], got {self.z_band!r}"
            )
        return replace(
            self,
            area_size=float(size),
            sensing_radius=float(sensing),
            max_steps=int(steps),
            reach_tolerance=float(reach),
            n_agents=int(self.n_agents),
            arena_height=float(height),
            z_band=(lo, hi),
        )


class UnknownOptionError(ValueError, TypeError):
    """An option name that does not exist (a ValueError like a bad value; a TypeError for code that
    catches Python's "unexpected keyword argument")."""


def option_names(cls) -> tuple[str, ...]:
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
    return f"unknown option{'s' if len(unknown) > 1 else ''} {', '.join(parts)}; valid options: {', '.join(names)}"


RESET_OPTIONS = ("starts", "goals", "scenario", "world_seed")


def is_real(v) -> bool:
    return isinstance(v, (int, float, np.integer, np.floating)) and not isinstance(v, bool)


def require_positive(name: str, value, allow_zero: bool = False) -> None:
    ok = is_real(value) and np.isfinite(value) and (value >= 0 if allow_zero else value > 0)
    if not ok:
        rng = "a finite number >= 0" if allow_zero else "a positive finite number"
        raise ValueError(f"{name} must be {rng}, got {value!r}")


def require_int(name: str, value, low: int) -> None:
    if not isinstance(value, (int, np.integer)) or isinstance(value, bool) or value < low:
        raise ValueError(f"{name} must be an integer >= {low}, got {value!r}")
