"""The reference controller ``k(x)`` and its named hand rules.

``NominalPolicy`` is the paper's nominal controller: a saturated LQR towards the next maze waypoint
(the goal in the empty world) that ignores other agents.  Every method rests on it: the learned
controller adds to it, the filter's momentum and liveness results are measured on it, the
comparison runs it as ``nominal``.  Its hand rules (keep-right lanes, altitude layers by heading,
parking aside, the climb rules) are options of the one class; ``cruise_band``, ``in_transit`` and
``heading_layer`` are the pieces the learned altitude convention shares with them.

It is a ``maicbf_env.policies.BatchPolicy`` (build it by name with
``maicbf_env.policies.make("nominal", env)``); numpy only.
"""

from __future__ import annotations

import numpy as np

from .policies import EnvPolicy

__all__ = [
    "NominalPolicy",
    "cruise_band",
    "heading_layer",
    "in_transit",
    "air_band",
    "fitted_spread_coefficients",
    "ALTITUDE_RULES",
]

# the named altitude rules of k(x) (``make("nominal[rule=spread]", env)``); all written by hand, the
# last one with 10 numbers fitted by evolution strategies (docs/learning.md, "What is written by hand")
ALTITUDE_RULES = ("layers", "spread", "fitted-spread")


def air_band(arena_height: float, agent_radius: float) -> tuple[float, float]:
    """(lo, hi) of the whole free air the spread rules use: r + 0.2 m above the floor, r + 0.12 m below
    the ceiling (0.3 - 2.78 m in the default 3 m arena)."""
    lo, hi = float(agent_radius) + 0.2, float(arena_height) - float(agent_radius) - 0.12
    if not hi > lo:
        raise ValueError(f"spread rule: no free air below the ceiling {arena_height} (raise arena_height)")
    return lo, hi


def _sigmoid(v):
    return 1.0 / (1.0 + np.exp(-v))


def fitted_spread_coefficients(world: str = "maze") -> np.ndarray:
    """The 10 numbers of the ES-fitted spread rule (a_0, a_1, b_1, ..., a_4, b_4, beta), read from the
    shipped checkpoint ``ma-icbf_{world}_m64.pt`` where they were stored (torch needed to read it).
    That checkpoint's network adds exactly zero: it is k(x) plus this rule, not a learned MA-ICBF."""
    if world not in ("maze", "empty"):
        raise ValueError(f"fitted-spread: world must be 'maze' or 'empty', got {world!r}")
    from pathlib import Path

    from .learning.checkpoint import load_checkpoint

    path = Path(__file__).resolve().parent / "checkpoints" / f"ma-icbf_{world}_m64.pt"
    ck = load_checkpoint(path, method="ma-icbf")
    coef = np.asarray(ck["state"]["convention"]["coef"].double().numpy(), dtype=float)
    if coef.shape != (10,):
        raise ValueError(f"{path}: expected the 10 coefficients of the spread rule, got shape {coef.shape}")
    return coef


def cruise_band(z_band, arena_height: float, agent_radius: float) -> tuple[float, float]:
    """(lo, hi) of the transit altitudes: a body's clearance (2r + 5 cm) above the top of the band of
    starts and goals, r + 12 cm below the ceiling (the altitude layers' and the learned convention's)."""
    return float(z_band[1]) + 2 * agent_radius + 0.05, float(arena_height) - agent_radius - 0.12


def in_transit(waypoint_rel, goal_error, until: float = 0.0) -> np.ndarray:
    """(N,) bool: the agent's waypoint is not its goal, or (``until`` > 0) its goal is at least
    ``until`` metres away horizontally.  ``waypoint_rel`` = waypoint - p, ``goal_error`` = p - goal."""
    wp, ge = np.asarray(waypoint_rel, dtype=float), np.asarray(goal_error, dtype=float)
    transit = np.linalg.norm(wp[:, :2] + ge[:, :2], axis=1) >= 1e-4
    if until > 0:
        transit |= np.linalg.norm(ge[:, :2], axis=1) >= until
    return transit


def heading_layer(hx, hy) -> np.ndarray:
    """Layer index of a heading (dominant axis): +x 0, +y 1, -x 2, -y 3."""
    hx, hy = np.asarray(hx), np.asarray(hy)
    return np.where(np.abs(hx) >= np.abs(hy), np.where(hx >= 0, 0, 2), np.where(hy >= 0, 1, 3))


class NominalPolicy(EnvPolicy):
    """k(x): saturated LQR to the next waypoint; batched; ignores everyone else.

    ``keep_right`` (metres, default 0: the plain waypoint): aim that far to the right of the
    waypoint, across the direction of travel, so that opposite flows in a corridor use two lanes
    and head-on pairs pass right-to-right instead of meeting nose to nose (docs/deadlocks.md).  On the
    last leg (the waypoint is the goal) the offset fades out between 2 ``fade`` and ``fade`` metres
    from the goal: near its goal an agent aims at the goal itself (an offset there steers it into
    agents parked at their goals beside it).

    ``park_aside`` (metres, default 0: hold the goal itself): within ``park_range`` of its goal an
    agent aims that far from the goal towards its nearest sensed wall point (never closer to that
    point than ``park_clear``), i.e. it parks at the kerb, inside its reach disc (the shift must be
    below the env's reach tolerance, 2r = 0.2 m).  Goal slots sit 0.3125 m off a maze cell's centre
    line, so an agent parked on one leaves a passing agent too little room beside it for the two
    lanes (the certified pair distance is 0.236 m): every cell with a parked agent becomes a
    one-lane corridor for both flows (docs/deadlocks.md).

    ``altitude_layers`` (default False; quadrotors): the semicircular rule of air traffic, by
    heading.  While its waypoint is not its goal, an agent flies at the altitude of its heading's
    layer: four layers (heading +x, +y, -x, -y, dominant axis of the direction to its waypoint)
    evenly spaced between 2r + 5 cm above the top of the env's ``z_band`` (where goals and starts
    are) and r + 12 cm below the arena's ceiling.  Opposite flows in a corridor and crossing flows
    at a junction then pass above one another instead of meeting, and transit traffic passes over
    the agents parked on their goals; on its last leg an agent aims at its goal's altitude.  An
    agent's own altitude is its goal's altitude (which it knows) plus its goal error (the
    observation holds positions relative to the goal).  ``layer_until`` (metres, default 0): also
    keep the layer on the last leg while the goal is at least this far away horizontally (the
    empty world has no waypoints, so its whole trip is the last leg: there the layers need it;
    2 m measured best: docs/learning.md, the altitude layers by heading).

    ``rule`` (default None): a named altitude rule while in transit (the goal at least ``until`` = 2 m
    away horizontally, or the waypoint not the goal), every one of them written by hand:

    * ``"layers"``: the altitude layers by heading above (``altitude_layers=True, layer_until=until``);
    * ``"spread"``: every agent cruises at its own place s in the band of goal altitudes stretched over
      the whole free air, z = lo + s (hi - lo) (``air_band``), whatever its heading;
    * ``"fitted-spread"``: the same form mixed with a heading term, 10 numbers fitted by evolution
      strategies with 64 agents (``world`` picks the maze's or the empty world's fit):
      z = lo + (hi - lo) ((1 - w) sigmoid(10 (a_0 + sum_k a_k cos k phi + b_k sin k phi)) + w s),
      w = sigmoid(10 beta), phi the heading of the aim.  Its numbers are read from
      ``checkpoints/ma-icbf_*_m64.pt`` (whose network's output layer is all zero); it measures within
      1-3 % of ``"spread"``.

    Only the proposal changes: the safety filter's claim holds for any proposal.
    """

    name = "nominal"

    def __init__(
        self,
        env,
        keep_right: float = 0.0,
        fade: float = 1.0,
        park_aside: float = 0.0,
        park_clear: float = 0.15,
        park_range: float = 0.6,
        altitude_layers: bool = False,
        layer_until: float = 0.0,
        rule: str | None = None,
        until: float = 2.0,
        world: str = "maze",
    ):
        super().__init__(env)
        if rule is not None and rule not in ALTITUDE_RULES:
            raise ValueError(f"rule must be None or one of {ALTITUDE_RULES}, got {rule!r}")
        if not (np.isfinite(until) and until > 0):
            raise ValueError(f"until must be a positive distance (metres), got {until!r}")
        self.rule, self.until = rule, float(until)
        if rule == "layers":
            altitude_layers, layer_until = True, (layer_until or float(until))
        elif rule is not None:
            if altitude_layers:
                raise ValueError(f"rule={rule!r} and altitude_layers=True exclude each other")
            sw = env.unwrapped.swarm
            if sw.pos_dim != 3:
                raise ValueError(f"rule={rule!r} needs 3-D agents (quadrotor dynamics)")
            self._swarm = sw
            self._coef = fitted_spread_coefficients(world) if rule == "fitted-spread" else None
            self.name = f"nominal[rule={rule}" + (f",world={world}]" if rule == "fitted-spread" else "]")
        if rule == "layers":
            self.name = "nominal[rule=layers]"
        if not (np.isfinite(keep_right) and keep_right >= 0):
            raise ValueError(f"keep_right must be a finite number >= 0 (metres), got {keep_right!r}")
        if not (np.isfinite(fade) and fade > 0):
            raise ValueError(f"fade must be a positive number (metres), got {fade!r}")
        tol = env.unwrapped.swarm.config.reach_tolerance
        if not (np.isfinite(park_aside) and 0 <= park_aside < tol):
            raise ValueError(
                f"park_aside must be in [0, reach_tolerance = {tol}) metres (a parked agent must "
                f"stay at its goal), got {park_aside!r}"
            )
        for k, v in (("park_clear", park_clear), ("park_range", park_range)):
            if not (np.isfinite(v) and v > 0):
                raise ValueError(f"{k} must be a positive number (metres), got {v!r}")
        self.keep_right, self.fade = float(keep_right), float(fade)
        self.park_aside, self.park_clear, self.park_range = float(park_aside), float(park_clear), float(park_range)
        if not (np.isfinite(layer_until) and layer_until >= 0):
            raise ValueError(f"layer_until must be a finite number >= 0 (metres), got {layer_until!r}")
        if layer_until > 0 and not altitude_layers:
            raise ValueError("layer_until needs altitude_layers=True")
        self.layer_until = float(layer_until)
        self.layers = None
        if altitude_layers:
            sw = env.unwrapped.swarm
            c = sw.config
            if sw.pos_dim != 3:
                raise ValueError("altitude_layers needs 3-D agents (quadrotor dynamics)")
            lo, hi = cruise_band(c.z_band, c.arena_height, c.agent_radius)
            if hi - lo < 3 * (2 * c.agent_radius + 0.05):
                raise ValueError(
                    f"altitude_layers: no room for 4 layers between {lo:.2f} and {hi:.2f} m "
                    f"(raise arena_height above the z_band)"
                )
            self.layers = np.linspace(lo, hi, 4)
            self._swarm = sw  # each agent's own goal altitude

    def act(self, obs):
        x = self.layout.own_state(obs).astype(float)
        wp = self.layout.waypoint_rel(obs).astype(float)
        if self.layers is not None:
            wp = self._layer(obs, wp)
        elif self.rule is not None:
            wp = self._spread(obs, wp)
        if self.keep_right > 0:
            wp = wp.copy()
            xy = wp[:, :2]
            dist = np.linalg.norm(xy, axis=1)
            goal_xy = -self.layout.goal_error(obs)[:, :2].astype(float)
            # the waypoint is the goal (last leg): fade the offset out towards it
            last = np.linalg.norm(goal_xy - xy, axis=1) < 1e-4
            scale = np.where(last, np.clip((dist - self.fade) / self.fade, 0.0, 1.0), 1.0) * self.keep_right
            unit = xy / np.maximum(dist, 1e-9)[:, None]
            wp[:, 0] += unit[:, 1] * scale  # right of the travel direction: (u_y, -u_x)
            wp[:, 1] -= unit[:, 0] * scale
        if self.park_aside > 0:
            wp = self._park(obs, wp)
        return self.model.nominal(-wp, x)

    def _layer(self, obs, wp):
        """Aim at the altitude of the heading's layer while the waypoint is not the goal."""
        goals_z = self._swarm.goals[:, 2]
        if len(goals_z) != len(obs):
            raise ValueError(f"altitude_layers: {len(obs)} observations for an env of {len(goals_z)} agents")
        goal_err = self.layout.goal_error(obs).astype(float)
        transit = in_transit(wp, goal_err, self.layer_until)  # waypoint != goal, or the goal still far
        k = heading_layer(wp[:, 0], wp[:, 1])
        own_z = goals_z + goal_err[:, 2]
        wp = wp.copy()
        wp[:, 2] = np.where(transit, self.layers[k] - own_z, wp[:, 2])
        return wp

    def _spread(self, obs, wp):
        """Aim at the spread rule's altitude (hand, or its ES-fitted variant) while in transit."""
        sw = self._swarm
        c = sw.config
        goals_z = sw.goals[:, 2]
        if len(goals_z) != len(obs):
            raise ValueError(f"rule={self.rule}: {len(obs)} observations for an env of {len(goals_z)} agents")
        lo, hi = air_band(c.arena_height, c.agent_radius)
        b_lo, b_hi = float(c.z_band[0]), float(c.z_band[1])
        s = np.clip((goals_z - b_lo) / max(b_hi - b_lo, 1e-12), 0.0, 1.0)
        if self._coef is None:
            frac = s
        else:
            a = self._coef
            phi = np.arctan2(wp[:, 1], wp[:, 0])
            k = np.arange(1, 5)
            kp = phi[:, None] * k
            f = np.concatenate(
                [np.ones((len(phi), 1)), np.stack([np.cos(kp), np.sin(kp)], -1).reshape(len(phi), -1)], 1
            )
            w = _sigmoid(10.0 * a[-1])
            frac = (1 - w) * _sigmoid(10.0 * (f @ a[:-1])) + w * s
        goal_err = self.layout.goal_error(obs).astype(float)
        transit = in_transit(wp, goal_err, self.until)
        own_z = goals_z + goal_err[:, 2]
        wp = wp.copy()
        wp[:, 2] = np.where(transit, lo + (hi - lo) * frac - own_z, wp[:, 2])
        return wp

    def _park(self, obs, wp):
        """Aim near the goal at the point ``park_aside`` towards the nearest sensed wall point."""
        s = self.layout.structured(obs)
        goal_err = self.layout.goal_error(obs).astype(float)  # p - goal
        walls = np.asarray(s.walls, dtype=float)  # (N, Kw, 2) relative to the agent
        d2 = np.where(np.asarray(s.wall_mask), (walls * walls).sum(-1), np.inf)
        k = np.argmin(d2, axis=1)
        rows = np.arange(len(obs))
        w_goal = walls[rows, k] + goal_err[:, :2]  # nearest wall point relative to the goal
        dw = np.linalg.norm(w_goal, axis=1)
        near = (np.linalg.norm(goal_err[:, :2], axis=1) < self.park_range) & np.isfinite(d2[rows, k])
        shift = np.where(near, np.clip(dw - self.park_clear, 0.0, self.park_aside), 0.0)
        n = w_goal / np.maximum(dw, 1e-9)[:, None]
        wp = wp.copy()
        # the aim is the goal (minus own position) plus the shift; the last-leg waypoint is the goal
        wp[:, :2] = np.where(near[:, None], -goal_err[:, :2] + n * shift[:, None], wp[:, :2])
        return wp
