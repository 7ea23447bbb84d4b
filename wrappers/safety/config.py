"""Options of the safety filter and the keys of its per-agent report."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = ["FilterConfig", "REPORT_KEYS"]

REPORT_KEYS = (
    "modified",
    "triggered",
    "momentum_active",
    "exact_qp",
    "backup",
    "assumption_violated",
    "min_barrier",
    "correction",
    "n_constraints",
)


@dataclass(frozen=True)
class FilterConfig:
    """Options of the safety filter.  Defaults follow the MA-ICBF paper where it gives values."""

    mode: str = "mpc-icbf"  # "mpc-icbf" | "nn+mpc" | "off"
    beta: float = 50.0  # log-sum-exp sharpness (paper: 50)
    sqp_iterations: int = 5  # linearisations of the aggregated constraint
    collision_prediction: bool = True  # prune pairs that cannot interact (paper's trigger)
    input_mode: str = "box"  # "box": project onto limits; "icbf": discrete integral CBF on the command
    icbf_alpha: float = 0.5  # "icbf": |u_t| <= u_max - (1 - alpha)(u_max - |u_{t-1}|)
    deadlock_momentum: bool = True
    momentum_gamma: float = 0.99  # paper
    momentum_eta: float = 0.01  # paper
    # The paper's threshold is 0.01 on ||u*||; here it is on the agent's speed (m/s).  Measured on
    # the 16-agent antipodal swap (docs/safety.md): 0.01 m/s and a 20-step window left 0% reached,
    # 0.03 m/s and 5 steps reached 100% with no collision.
    momentum_eps: float = 0.03
    momentum_window: int = 5  # steps an agent must be slow and modified before momentum starts
    # "modified" within the last this many steps counts (0: this step only).  An agent that creeps
    # at a parked blocker passes the filter for ~6 steps and is braked on the 7th: it is never
    # modified 5 steps running, so with 0 its momentum never starts (docs/deadlocks.md)
    momentum_memory: int = 0
    # "geometric": grad_x c from the blocking geometry (goal direction tangent to the blockage);
    # "paper": grad_x c(x; theta), c = ||u(x; theta_c) - k(x)||^2, from the learned controller
    # through a hook (ICBFSafetyWrapper.set_momentum_gradient; rollout sets it from the policy)
    momentum: str = "geometric"
    # "geometric" momentum steers along the agent's maze route (its next waypoint) instead of the
    # straight line to the goal (docs/deadlocks.md); False: the straight line, as before
    momentum_route: bool = True
    # the +90 degree turn also about a blocker parked at its goal (False: only about agents on
    # their way; about a parked one the agent slides along the tangent, docs/deadlocks.md)
    momentum_parked_turn: bool = True
    horizon: int | None = None  # backup horizon (steps); default: until the tail bound < tail_tolerance
    tail_tolerance: float = 0.01  # metres
    qp_solver: str = "proxqp"  # qpsolvers name of proxsuite's ProxQP; used by "nn+mpc"
    fallback_qp_solver: str = "daqp"  # "mpc-icbf"'s exact fallback (3 variables: an active-set solver is ~40x faster)
    # rows are accepted when violated by at most this (metres of clearance); the requirement of every
    # row is raised by the same amount, so accepting it costs no clearance (docs/safety.md)
    feasibility_tolerance: float = 1e-9
    allow_short_sensing: bool = False  # accept a sensing radius below what the argument needs (warns)
    # per-sample pair / wall loops and the SQP: "numba" compiled kernels, "numpy" whole-array code
    # (the same answers to rounding, tests/test_kernels.py), "auto": numba unless it is missing or
    # the environment variable MAICBF_KERNELS=numpy (docs/performance.md)
    kernels: str = "auto"

    @property
    def needs_momentum_gradient(self) -> bool:
        """True when the filter will call the momentum gradient hook (``momentum="paper"``, on)."""
        return self.mode != "off" and self.deadlock_momentum and self.momentum == "paper"

    def __post_init__(self):
        if self.mode not in ("mpc-icbf", "nn+mpc", "off"):
            raise ValueError(f"mode must be 'mpc-icbf', 'nn+mpc' or 'off', got {self.mode!r}")
        if self.momentum not in ("geometric", "paper"):
            raise ValueError(f"momentum must be 'geometric' or 'paper', got {self.momentum!r}")
        if self.kernels not in ("auto", "numba", "numpy"):
            raise ValueError(f"kernels must be 'auto', 'numba' or 'numpy', got {self.kernels!r}")
        if self.input_mode not in ("box", "icbf"):
            raise ValueError(f"input_mode must be 'box' or 'icbf', got {self.input_mode!r}")
        for name in (
            "collision_prediction",
            "deadlock_momentum",
            "momentum_route",
            "momentum_parked_turn",
            "allow_short_sensing",
        ):
            if not isinstance(getattr(self, name), (bool, np.bool_)):
                raise ValueError(f"{name} must be True or False, got {getattr(self, name)!r}")
        # (name, low, high, low inclusive, high inclusive): the valid range of each number
        _number("icbf_alpha", self.icbf_alpha, 0.0, 1.0, False, True)
        _number("beta", self.beta, 0.0, MAX_BETA, False, True)
        _number("momentum_gamma", self.momentum_gamma, 0.0, 1.0, True, True)
        _number("momentum_eta", self.momentum_eta, 0.0, 1.0, True, True)
        _number("momentum_eps", self.momentum_eps, 0.0, 1.0, True, True)
        _number("tail_tolerance", self.tail_tolerance, 0.0, 1.0, False, True)
        _number("feasibility_tolerance", self.feasibility_tolerance, 0.0, MAX_FEASIBILITY_TOLERANCE, True, True)
        _integer("sqp_iterations", self.sqp_iterations, 1, 1000)
        _integer("momentum_window", self.momentum_window, 1, 10**6)
        _integer("momentum_memory", self.momentum_memory, 0, 10**6)
        if self.horizon is not None:
            _integer("horizon", self.horizon, 1, MAX_HORIZON)
        import qpsolvers

        for opt in ("qp_solver", "fallback_qp_solver"):
            name = getattr(self, opt)
            if name not in qpsolvers.available_solvers:
                raise ValueError(
                    f"{opt}: QP solver {name!r} is not available; installed: {qpsolvers.available_solvers}"
                )


MAX_BETA = 1e6  # beyond this exp(-beta g) underflows for every row but the smallest: no aggregate left
MAX_HORIZON = 20000
# Sound for any value (it is added to every requirement); beyond 1 cm it only makes the filter brake
# agents that are comfortably apart.
MAX_FEASIBILITY_TOLERANCE = 0.01


def _is_real(v) -> bool:
    return isinstance(v, (int, float, np.integer, np.floating)) and not isinstance(v, (bool, np.bool_))


def _number(name, value, low, high, low_incl, high_incl):
    ok = _is_real(value) and np.isfinite(value)
    if ok:
        ok = (value >= low if low_incl else value > low) and (value <= high if high_incl else value < high)
    if not ok:
        rng = f"{'[' if low_incl else '('}{low:g}, {high:g}{']' if high_incl else ')'}"
        raise ValueError(f"FilterConfig.{name} must be a finite number in {rng}, got {value!r}")


def _integer(name, value, low, high):
    if not isinstance(value, (int, np.integer)) or isinstance(value, (bool, np.bool_)) or not low <= value <= high:
        raise ValueError(f"FilterConfig.{name} must be an integer in [{low}, {high}], got {value!r}")
