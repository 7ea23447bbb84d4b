"""A fitted traffic convention for MA-ICBF's controller: the cruise altitude as a function of heading.

It is a hand-designed rule with a few fitted numbers, not a learned network (docs/learning.md;
``nominal[rule=fitted-spread]`` runs the fitted one).  Why such a rule: the gain past k(x) + the
filter is collective (a rule every agent follows at once), and the hand-made altitude layers by
heading (``NominalPolicy(altitude_layers=True)``) are one such rule.  The controller's network cannot express it: its observation holds
p - goal, never the altitude itself.  This module gives the controller its own goal's altitude (which
an agent knows: it is its task) and a learned map from heading to cruise altitude:

    phi  = heading of the horizontal aim (the waypoint minus own position)
    z_c(phi) = lo + (hi - lo) * sigmoid(gain * (a_0 + sum_{k=1..K} a_k cos k phi + b_k sin k phi))

(``goal_heading=True``: plus the same series on psi, the heading of the goal itself, which in the
maze does not turn at every corner as the waypoint's does.)

While the agent is in transit (its waypoint is not its goal, or its goal is at least D = ``until``
metres away horizontally: 2 m, the hand rule's measured best, fixed so that the descent to the goal
always has the last 2 m of horizontal travel to happen in) k(x) aims at altitude z_c(phi) instead
of the waypoint's; on the last leg it aims at the goal.  [lo, hi] is the free air above the band
where starts and goals lie (``band_limits``), so a cruising agent never sits among parked ones.

The 2K + 1 coefficients are trained by evolution strategies on the whole swarm's outcome through
the filter (``ma_icbf_es.py``, ``--es-params convention``, with ``--es-progress horizontal``: the
climb to the cruise altitude runs beside the horizontal travel, so it is not lost progress): the
rule is shared, so its credit is collective.  ``gain`` puts the coefficients on the scale of ES's
other parameters (a step of 0.02 moves a logit by 0.2).  All coefficients zero is ONE cruise altitude for everyone,
the worst convention (every flow on one plane), so the search starts from a small random
asymmetry; nothing about the hand rule (four layers, dominant axis) is given to it.

The spread convention (``spread_band`` = the band of goal altitudes; ``--convention spread``): the
altitude form flattens every heading's flow onto one plane, where k(x) keeps each agent at its own
(goal) altitude, and in the maze that costs filter work at 1,024 agents.  So [lo, hi] becomes the
whole air (``air_limits``) and

    z_c = lo + (hi - lo) ((1 - w) c(phi) + w s),   w = sigmoid(gain * beta),

with c(phi) the sigmoid of the series above, s in [0, 1] the agent's own place in the band of goals
and beta one more learned coefficient (the last): w = 0 is the layer by heading alone, w = 1 each
agent at its own place stretched over the air.  ES took w from 0.5 to 0.98 in both worlds.
"""

from __future__ import annotations

import math

import numpy as np
import torch
from torch import nn

from maicbf_env.controllers import cruise_band

__all__ = ["AltitudeConvention", "band_limits", "air_limits"]


def band_limits(z_band: tuple[float, float], arena_height: float, agent_radius: float) -> tuple[float, float]:
    """(lo, hi) of the cruise altitudes: the hand layers' band (``cruise_band``), checked non-empty."""
    lo, hi = cruise_band(z_band, arena_height, agent_radius)
    if not hi > lo:
        raise ValueError(
            f"altitude convention: no free air between the top of z_band {z_band[1]} and the "
            f"ceiling {arena_height} (raise arena_height)"
        )
    return lo, hi


def air_limits(arena_height: float, agent_radius: float) -> tuple[float, float]:
    """(lo, hi) of the whole free air, for the spread convention (``spread_band`` given): r + 0.2 m above the
    floor, r + 0.12 m below the ceiling (the top of ``cruise_band``)."""
    lo, hi = float(agent_radius) + 0.2, float(arena_height) - float(agent_radius) - 0.12
    if not hi > lo:
        raise ValueError(f"spread convention: no free air below the ceiling {arena_height} (raise arena_height)")
    return lo, hi


class AltitudeConvention(nn.Module):
    """z_c(phi), the learned cruise altitude by heading (with ``spread_band``: mixed with each agent's
    own place in that band of goal altitudes), and the aim it gives k(x) (module notes)."""

    def __init__(
        self,
        lo: float,
        hi: float,
        harmonics: int = 4,
        until: float = 2.0,
        gain: float = 10.0,
        init_std: float = 0.0,
        seed: int = 0,
        goal_heading: bool = False,
        spread_band: tuple[float, float] | None = None,
    ):
        super().__init__()
        if not (np.isfinite(lo) and np.isfinite(hi) and hi > lo):
            raise ValueError(f"AltitudeConvention needs finite lo < hi, got {lo}, {hi}")
        if not (isinstance(harmonics, int) and harmonics >= 1):
            raise ValueError(f"harmonics must be an integer >= 1, got {harmonics!r}")
        if not (np.isfinite(until) and until > 0):
            raise ValueError(f"until must be a positive distance (metres), got {until!r}")
        self.harmonics, self.goal_heading = harmonics, bool(goal_heading)
        self.spread = spread_band is not None
        if self.spread and not (np.all(np.isfinite(spread_band)) and spread_band[1] > spread_band[0]):
            raise ValueError(f"spread_band must be a finite (lo, hi) with lo < hi, got {spread_band!r}")
        # the band of goal altitudes an agent's place s in [0, 1] is read from (spread convention)
        self.register_buffer(
            "band", torch.tensor(spread_band if self.spread else (0.0, 1.0), dtype=torch.float32), persistent=False
        )  # from the config (altitude-form checkpoints have none)
        self.register_buffer("bounds", torch.tensor([lo, hi], dtype=torch.float32))
        self.register_buffer("gains", torch.tensor([gain, until], dtype=torch.float32))
        g = torch.Generator().manual_seed(int(seed))
        # a_0, a_1, b_1, ..., a_K, b_K (in units of 1 / gain logits); with goal_heading, 2K more on the
        # heading of the goal itself (the maze's waypoint heading turns at every corner, the goal's does not)
        # spread: one more, the logit of the spread weight w (last)
        size = 2 * harmonics + 1 + (2 * harmonics if goal_heading else 0) + (1 if self.spread else 0)
        self.coef = nn.Parameter(torch.randn(size, generator=g) * float(init_std))

    def features(self, phi: torch.Tensor) -> torch.Tensor:
        k = torch.arange(1, self.harmonics + 1, dtype=phi.dtype)
        kp = phi[..., None] * k
        cs = torch.stack([torch.cos(kp), torch.sin(kp)], dim=-1).flatten(-2)  # cos 1, sin 1, cos 2, ...
        return torch.cat([torch.ones_like(phi)[..., None], cs], dim=-1)

    def spread_weight(self) -> torch.Tensor:
        """w in [0, 1]: the share of the air spread by the agents' own goal altitudes (spread convention)."""
        return torch.sigmoid(self.gains[0] * self.coef[-1]) if self.spread else torch.zeros(())

    def cruise_altitude(
        self, phi: torch.Tensor, phi_goal: torch.Tensor | None = None, goal_z: torch.Tensor | None = None
    ) -> torch.Tensor:
        """z_c at waypoint heading ``phi`` (and goal heading ``phi_goal``: default the same, as in the
        empty world, where the waypoint is the goal).  Spread convention: ``goal_z`` (each agent's own
        goal altitude; default the middle of the band) places the agent inside its heading's layer."""
        lo, hi = self.bounds[0], self.bounds[1]
        f = self.features(phi)
        if self.goal_heading:
            f = torch.cat([f, self.features(phi if phi_goal is None else phi_goal)[..., 1:]], dim=-1)
        coef = self.coef[:-1] if self.spread else self.coef
        c = torch.sigmoid(self.gains[0] * (f @ coef))  # the heading's layer, 0..1 of [lo, hi]
        if self.spread:
            b_lo, b_hi = self.band[0], self.band[1]
            s = 0.5 if goal_z is None else torch.clamp((goal_z - b_lo) / (b_hi - b_lo), 0.0, 1.0)
            w = self.spread_weight()
            c = (1 - w) * c + w * s
        return lo + (hi - lo) * c

    def transit_distance(self) -> torch.Tensor:
        return self.gains[1]

    def aim(self, waypoint_rel: torch.Tensor, goal_error: torch.Tensor, goal_z: torch.Tensor) -> torch.Tensor:
        """The waypoint k(x) tracks, relative to the agent: (N, 3) ``waypoint_rel`` with its altitude
        replaced by z_c(phi) - own z while in transit.  ``goal_error`` = p - goal (N, 3); ``goal_z``
        (N,) each agent's goal altitude."""
        if waypoint_rel.shape[-1] != 3:
            raise ValueError("the altitude convention needs 3-D agents (quadrotor dynamics)")
        last_leg = torch.linalg.norm(waypoint_rel[..., :2] + goal_error[..., :2], dim=-1) < 1e-4
        far = torch.linalg.norm(goal_error[..., :2], dim=-1) >= self.transit_distance()
        transit = ~last_leg | far
        phi = torch.atan2(waypoint_rel[..., 1], waypoint_rel[..., 0])
        phi_goal = torch.atan2(-goal_error[..., 1], -goal_error[..., 0])
        own_z = goal_z + goal_error[..., 2]
        z = torch.where(transit, self.cruise_altitude(phi, phi_goal, goal_z) - own_z, waypoint_rel[..., 2])
        return torch.cat([waypoint_rel[..., :2], z[..., None]], dim=-1)

    def describe(self, n: int = 8) -> str:
        """The cruise altitude at n evenly spaced headings (for logs and docs)."""
        with torch.no_grad():
            phi = torch.arange(n, dtype=torch.float32) * (2 * math.pi / n)
            z = self.cruise_altitude(phi)
            text = ", ".join(f"{math.degrees(p):.0f} deg: {v:.2f} m" for p, v in zip(phi.tolist(), z.tolist()))
            if self.spread:
                text = f"spread weight w {float(self.spread_weight()):.3f}; at the middle of the band of goals: " + text
            return text + f"; transit while the goal is >= {float(self.transit_distance()):.2f} m away"
