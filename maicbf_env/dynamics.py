"""Batched linear dynamics models: exact discretisation, input limits, envelope and backup law.

Every function here acts on a batch: states are ``(N, n)`` arrays, inputs ``(N, m)`` arrays.

Two models:

* ``QuadrotorModel`` — the MA-CBF drone model the MA-ICBF paper uses. State
  ``[x, y, z, vx, vy, vz, s6, s7]``, input ``[u0, u1, u2]``::

      p_dot = v,  vx_dot = s6,  vy_dot = s7,  vz_dot = u2,  s6_dot = u0,  s7_dot = u1

  ``s6, s7`` are the tilt states (horizontal accelerations, m/s^2 under the small-angle model) and
  ``u0, u1`` the tilt rates (we keep the paper's limit of 12 deg/s = 0.2094 rad/s as the bound on
  them, in m/s^3), ``u2`` the vertical acceleration (limit 0.2 m/s^2).
* ``DoubleIntegratorModel`` — planar ``[x, y, vx, vy]`` with acceleration input.

Both are linear, ``x_dot = A_c x + B_c u``, and are stepped with the EXACT zero-order-hold map
``x+ = A x + B u`` (matrix exponential), not forward Euler.

Backup law and envelope (used by the safety filter, see ``docs/safety.md``).  For each horizontal
axis of the quadrotor, (v, s) is a double integrator driven by u.  With ``z = s + lam * v`` the
backup law is the linear feedback that makes ``z`` contract exactly in discrete time,
``z+ = rho * z``; ``v`` then decays towards ``z / lam``.  The box ``|v| <= V, |z| <= Z`` is
therefore invariant under the backup (checked exactly on its vertices at construction) and the
backup's own input stays within the limit inside it.  This is the *envelope*: the speed limit of
the paper (+-0.2 m/s per axis) plus a bound on the tilt.  The vertical axis and the double
integrator use ``u = -k v`` with the box ``|v| <= V``.  The envelope is written ``|E x| <= e_max``.
"""

from __future__ import annotations

from dataclasses import dataclass, field, fields

import numpy as np
import scipy.linalg

__all__ = ["LinearModel", "QuadrotorModel", "DoubleIntegratorModel", "make_model"]


def exact_zoh(A_c: np.ndarray, B_c: np.ndarray, dt: float) -> tuple[np.ndarray, np.ndarray]:
    """Exact zero-order-hold discretisation via the matrix exponential of [[A, B], [0, 0]] dt."""
    n, m = B_c.shape
    aug = np.zeros((n + m, n + m))
    aug[:n, :n] = A_c
    aug[:n, n:] = B_c
    expm = scipy.linalg.expm(aug * dt)
    return expm[:n, :n].copy(), expm[:n, n:].copy()


def _check_number(model: str, name: str, value, low: float, high: float, low_open: bool = True) -> None:
    """Raise ValueError naming the option, its value and the valid range unless low < value <= high
    (low <= value with low_open=False), finite."""
    ok = isinstance(value, (int, float, np.integer, np.floating)) and not isinstance(value, (bool, np.bool_))
    ok = ok and bool(np.isfinite(value)) and (value > low if low_open else value >= low) and value <= high
    if not ok:
        rng = f"{'(' if low_open else '['}{low:g}, {high:g}]"
        raise ValueError(f"{model}.{name} must be a finite number in {rng}, got {value!r}")


# dt above this: the backup's discrete gains are far from their continuous-time rates (the vertical
# backup vz+ = (1 - k dt) vz stops contracting at k dt = 2) and the envelope construction breaks down
MAX_DT = 0.5
SETTLE_SECONDS = 600.0


@dataclass
class LinearModel:
    """A batched linear model with box input limits, an invariant envelope and a linear backup law.

    Subclasses fill in the matrices in ``__post_init__`` through ``_finish``.
    """

    dt: float = 0.05
    name: str = field(init=False, default="linear")
    # set by subclasses
    A_c: np.ndarray = field(init=False, repr=False)
    B_c: np.ndarray = field(init=False, repr=False)
    u_limit: np.ndarray = field(init=False)
    pos_idx: np.ndarray = field(init=False, repr=False)
    vel_idx: np.ndarray = field(init=False, repr=False)
    backup_gain: np.ndarray = field(init=False, repr=False)  # F: u_b = -F x
    envelope_matrix: np.ndarray = field(init=False, repr=False)  # E
    envelope_bound: np.ndarray = field(init=False, repr=False)  # e_max
    nominal_gain: np.ndarray = field(init=False, repr=False)  # LQR gain on [e_sat, non-position states]

    # ------------------------------------------------------------------ construction helpers
    def _finish(self) -> None:
        self.A, self.B = exact_zoh(self.A_c, self.B_c, self.dt)
        self.A_cl = self.A - self.B @ self.backup_gain
        self._check_envelope()
        self._motion_bounds()

    def _options(self) -> str:
        return ", ".join(f"{f.name}={getattr(self, f.name)!r}" for f in fields(self) if f.init)

    @property
    def state_dim(self) -> int:
        return self.A_c.shape[0]

    @property
    def input_dim(self) -> int:
        return self.B_c.shape[1]

    @property
    def pos_dim(self) -> int:
        return len(self.pos_idx)

    @property
    def envelope_input_index(self) -> np.ndarray:
        """(q,) the one input component each envelope row of E B depends on."""
        return self._env_input_index

    @property
    def envelope_input_gain(self) -> np.ndarray:
        """(q,) that row's gain |(E B)[row, index]| (> 0): the next state's envelope value moves by
        gain * u_index."""
        return self._env_input_gain

    @property
    def v_max(self) -> float:
        return float(self._v_max)

    # ------------------------------------------------------------------ batched maps
    def f(self, x: np.ndarray, u: np.ndarray) -> np.ndarray:
        """Continuous-time vector field x_dot = A_c x + B_c u, batched."""
        return x @ self.A_c.T + u @ self.B_c.T

    def step(self, x: np.ndarray, u: np.ndarray) -> np.ndarray:
        """Exact one-step (zero-order hold) map x+ = A x + B u, batched."""
        if x.ndim == 2 and u.ndim == 2:
            return serial_matmul(x, self.A.T) + serial_matmul(u, self.B.T)
        return x @ self.A.T + u @ self.B.T

    def position(self, x: np.ndarray) -> np.ndarray:
        return x[..., self.pos_idx]

    def velocity(self, x: np.ndarray) -> np.ndarray:
        return x[..., self.vel_idx]

    def backup(self, x: np.ndarray) -> np.ndarray:
        """The level-out-and-brake backup law u_b = -F x (within the limits inside the envelope)."""
        return -x @ self.backup_gain.T

    def envelope_values(self, x: np.ndarray) -> np.ndarray:
        """|E x| / e_max per envelope row: <= 1 inside the envelope."""
        return np.abs(x @ self.envelope_matrix.T) / self.envelope_bound

    def in_envelope(self, x: np.ndarray, tol: float = 1e-9) -> np.ndarray:
        return np.all(self.envelope_values(x) <= 1.0 + tol, axis=-1)

    def envelope_input_box(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Box [lo, hi] of inputs that keep the next state in the envelope AND within the limits.

        For both models every envelope row of E B has a single non-zero (axes are decoupled), so
        the envelope constraint on the next state is an interval on one input component and the
        admissible set is a box.  Contains the backup input whenever x is in the envelope.
        """
        ex = x @ (self.envelope_matrix @ self.A).T  # (N, q)
        lo = np.broadcast_to(-self.u_limit, (x.shape[0], self.input_dim)).copy()
        hi = np.broadcast_to(self.u_limit, (x.shape[0], self.input_dim)).copy()
        for row, (k, g) in enumerate(zip(self._env_input_index, self._env_input_gain)):
            # |ex + g u_k| <= e_max  ->  u_k in [(-e_max - ex)/g, (e_max - ex)/g]  (g > 0)
            a = (-self.envelope_bound[row] - ex[:, row]) / g
            b = (self.envelope_bound[row] - ex[:, row]) / g
            np.maximum(lo[:, k], a, out=lo[:, k])
            np.minimum(hi[:, k], b, out=hi[:, k])
        return lo, hi

    # ------------------------------------------------------------------ checks and bounds
    def _check_envelope(self) -> None:
        E, e = self.envelope_matrix, self.envelope_bound
        EB = E @ self.B
        nz = np.abs(EB) > 1e-14
        if np.any(nz.sum(axis=1) != 1):
            raise ValueError("envelope rows must each depend on exactly one input component")
        self._env_input_index = np.argmax(nz, axis=1)
        gain = EB[np.arange(len(e)), self._env_input_index]
        sign = np.sign(gain)
        # flip rows so that the input gain is positive (|.| is symmetric)
        self.envelope_matrix = E * sign[:, None]
        self._env_input_gain = np.abs(gain)
        # Vertices of the envelope box in envelope coordinates y = E x: E must be invertible on the
        # non-position states; map vertices back and check invariance and backup input bounds.
        nonpos = np.setdiff1d(np.arange(self.state_dim), self.pos_idx)
        Ered = self.envelope_matrix[:, nonpos]
        if Ered.shape[0] != Ered.shape[1]:
            raise ValueError("envelope must have one row per non-position state")
        Tinv = np.linalg.inv(Ered)
        corners = np.array(np.meshgrid(*[[-1.0, 1.0]] * len(e), indexing="ij")).reshape(len(e), -1).T
        xs = np.zeros((corners.shape[0], self.state_dim))
        xs[:, nonpos] = (corners * e) @ Tinv.T
        nxt = xs @ self.A_cl.T
        if np.any(self.envelope_values(nxt) > 1.0 + 1e-12):
            raise ValueError(
                f"{type(self).__name__}: the envelope is not invariant under the backup law at dt={self.dt} "
                f"with these limits and rates ({self._options()}); lower dt or the backup rates"
            )
        if np.any(np.abs(self.backup(xs)) > self.u_limit * (1 + 1e-12)):
            raise ValueError(
                f"{type(self).__name__}: the backup law leaves the input limits inside the envelope "
                f"({self._options()}); lower the backup rates or speed_limit"
            )
        # envelope coordinates y = E x are invertible on these states: x[envelope_state_idx] = inv @ y
        self.envelope_state_idx, self.envelope_inverse = nonpos, Tinv
        # Per-state magnitude bound inside the envelope
        self.state_bound = np.zeros(self.state_dim)
        self.state_bound[nonpos] = np.abs(Tinv) @ e

    def _settle_steps(self) -> int:
        """Steps the loops over the backup's future may take: 600 s of model time (the backup's
        speed decays below 1e-13 well within that for rates >= 0.05 /s), at least 20000."""
        return int(max(20000, np.ceil(SETTLE_SECONDS / self.dt)))

    def _motion_bounds(self, max_steps: int | None = None) -> None:
        """Bounds on the backup's motion, used for the sensing radius and the filter's pruning.

        With y = E x the envelope coordinates (|y| <= e_max inside the envelope): for ANY later step
        tau >= 1 of "apply u now, then the backup", |p_a(tau) - p_a(0)| <= disp_env_gain[a] @ |E x|
        + disp_input_gain[a] @ |u - u_b|.  Exact sup over tau of the linear maps' absolute entries.
        """
        max_steps = self._settle_steps() if max_steps is None else max_steps
        P = np.zeros((self.pos_dim, self.state_dim))
        P[np.arange(self.pos_dim), self.pos_idx] = 1.0
        n = self.state_dim
        Acl_pow = np.eye(n)
        Wmax = np.zeros((self.pos_dim, len(self.envelope_bound)))
        Gmax = np.zeros((self.pos_dim, self.input_dim))
        for tau in range(1, max_steps + 1):
            G = P @ Acl_pow @ self.B  # effect of the first-step deviation at step tau
            Acl_pow = self.A_cl @ Acl_pow
            W = P @ (Acl_pow - np.eye(n))[:, self.envelope_state_idx] @ self.envelope_inverse
            np.maximum(Wmax, np.abs(W), out=Wmax)
            np.maximum(Gmax, np.abs(G), out=Gmax)
            if tau > 50 and np.abs(Acl_pow[np.ix_(self.vel_idx, self.vel_idx)]).max() < 1e-13:
                break
        else:
            # the bounds are sups over every future step: truncating them would be unsound
            raise ValueError(
                f"{type(self).__name__}: the backup does not settle within {max_steps} steps "
                f"({self._options()}); raise dt or the backup rates"
            )
        self.disp_env_gain = Wmax
        self.disp_input_gain = Gmax
        self.position_selector = P  # p = P x

    def displacement_bound(self, x: np.ndarray, du_max: np.ndarray) -> np.ndarray:
        """(N,) bound on how far each agent can move, at any future step, under 'u now, then backup'
        for any |u - u_b| <= du_max (N, m) componentwise.  Sound for every step, not just samples."""
        y = np.abs(x @ self.envelope_matrix.T)
        per_axis = y @ self.disp_env_gain.T + du_max @ self.disp_input_gain.T
        return np.sqrt(np.einsum("ij,ij->i", per_axis, per_axis))

    def tail_bound(self, horizon: int) -> float:
        """Max displacement of the backup after ``horizon`` steps, from any envelope state."""
        A_h = np.linalg.matrix_power(self.A_cl, horizon)
        Acl_pow = A_h.copy()
        worst = np.zeros(self.pos_dim)
        for _ in range(self._settle_steps()):
            Acl_pow = self.A_cl @ Acl_pow
            D = self.position_selector @ (Acl_pow - A_h)[:, self.envelope_state_idx] @ self.envelope_inverse
            worst = np.maximum(worst, np.abs(D) @ self.envelope_bound)
            if np.abs(Acl_pow[np.ix_(self.vel_idx, self.vel_idx)]).max() < 1e-14:
                break
        else:
            raise ValueError(
                f"{type(self).__name__}: the backup does not settle within {self._settle_steps()} steps "
                f"after step {horizon} ({self._options()}); raise dt or the backup rates"
            )
        return float(np.linalg.norm(worst))

    def max_step_motion(self) -> float:
        """Bound on one agent's displacement in one step (and within a step) inside the envelope.

        Per axis |dp| <= dt*V + dt^2/2*|a| + dt^3/6*|u|; used for the margin that covers the
        continuous motion between simulation steps.
        """
        P = self.position_selector
        dA = np.abs(P @ (self.A - np.eye(self.state_dim)))
        dB = np.abs(P @ self.B)
        per_axis = dA @ self.state_bound + dB @ self.u_limit
        return float(np.linalg.norm(per_axis))

    def max_plan_displacement(self) -> float:
        """Largest distance an agent can travel, at any future step, under 'any command in the
        limits now, then the backup', from any envelope state."""
        return float(
            np.linalg.norm(self.disp_env_gain @ self.envelope_bound + self.disp_input_gain @ (2 * self.u_limit))
        )

    def required_sensing_radius(self, agent_radius: float) -> float:
        """Sensing radius the safety filter's argument needs (docs/safety.md): two agents farther
        apart than this can't come within 2r (+ the per-step margins) under their plans."""
        step = self.max_step_motion()
        return 2.0 * self.max_plan_displacement() + 2.0 * agent_radius + 4.0 * step

    def wall_reach(self, agent_radius: float) -> float:
        """How far the world's wall index must reach for the safety filter: the plan's largest
        displacement, the agent radius and the motion within a step (what the filter's wall rows
        look at), plus one more step of motion to spare.  The swarm sizes its world with it and
        the filter checks it."""
        return self.max_plan_displacement() + agent_radius + 2.0 * self.max_step_motion()

    # ------------------------------------------------------------------ nominal (LQR) controller
    def nominal(self, err: np.ndarray, x: np.ndarray) -> np.ndarray:
        """LQR reference control k(x) towards a target at position error ``err`` = p - p_target.

        The position error is saturated (norm-wise per horizontal plane) so that the commanded
        cruise speed stays below the envelope speed: this is the 'saturated LQR' of MA-CBF's
        reference gain, with gains from a discrete LQR on each axis.
        """
        raise NotImplementedError

    def velocity_command(self, v_ref: np.ndarray, x: np.ndarray) -> np.ndarray:
        """Inputs that track the velocities v_ref (N, d) (used by deadlock momentum and policies)."""
        raise NotImplementedError


# OpenBLAS threads a product above ~2^18 multiply-adds (10^4 agents x 8 x 8); on shared cores every
# threaded call then waits for the other thread's time slice (a 0.5 ms step took 20 ms at a load
# of 4 on 2 cores).  Row blocks below that size run on the calling thread; each row's result is
# the same as in one call (the k-sum of a row does not depend on how the rows are split).  The one
# implementation: the safety filter's thin products use it too (wrappers/safety/numerics.py).
_SERIAL_BLAS_WORK = 1 << 17


def serial_matmul(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """a @ b for 2-D a (n, k) and b (k, c), in row blocks that OpenBLAS runs on the calling thread."""
    n, k = a.shape
    c = b.shape[1]
    rows = max(1, _SERIAL_BLAS_WORK // max(1, k * c))
    if n <= rows:
        return a @ b
    out = np.empty((n, c), dtype=np.result_type(a, b))
    for s in range(0, n, rows):
        np.matmul(a[s : s + rows], b, out=out[s : s + rows])
    return out


def _dlqr(A: np.ndarray, B: np.ndarray, Q: np.ndarray, R: np.ndarray) -> np.ndarray:
    P = scipy.linalg.solve_discrete_are(A, B, Q, R)
    return np.linalg.solve(R + B.T @ P @ B, B.T @ P @ A)


@dataclass
class QuadrotorModel(LinearModel):
    """MA-CBF quadrotor (8 states, 3 inputs), exact ZOH, paper input limits."""

    tilt_rate_limit: float = float(np.deg2rad(12.0))  # u0, u1 (paper: +-12 deg/s)
    vertical_limit: float = 0.2  # u2 (paper: +-0.2)
    speed_limit: float = 0.2  # per-axis speed envelope (paper: +-0.2 m/s)
    backup_rate: float = 0.55  # lam: decay rate of v under the backup (1/s)
    backup_z_rate: float = 0.55  # mu: decay rate of z = s + lam v (1/s)
    nominal_speed: float = 0.9  # cruise speed of the nominal controller, fraction of the envelope

    def __post_init__(self) -> None:
        self.name = "quadrotor"
        for opt, low, high in (
            ("dt", 0.0, MAX_DT),
            ("tilt_rate_limit", 0.0, 100.0),
            ("vertical_limit", 0.0, 100.0),
            ("speed_limit", 0.0, 100.0),
            ("backup_rate", 0.0, 100.0),
            ("backup_z_rate", 0.0, 100.0),
            ("nominal_speed", 0.0, 1.0),
        ):
            _check_number("QuadrotorModel", opt, getattr(self, opt), low, high)
        A = np.zeros((8, 8))
        A[0, 3] = A[1, 4] = A[2, 5] = 1.0
        A[3, 6] = A[4, 7] = 1.0
        B = np.zeros((8, 3))
        B[6, 0] = B[7, 1] = 1.0
        B[5, 2] = 1.0
        self.A_c, self.B_c = A, B
        self.u_limit = np.array([self.tilt_rate_limit, self.tilt_rate_limit, self.vertical_limit])
        self.pos_idx = np.array([0, 1, 2])
        self.vel_idx = np.array([3, 4, 5])
        self._v_max = self.speed_limit
        dt, lam = self.dt, self.backup_rate
        rho = float(np.exp(-self.backup_z_rate * dt))
        # z+ = rho z exactly:  u = [(rho - 1 - lam dt) s + (rho - 1) lam v] / (dt + lam dt^2 / 2)
        den = dt + lam * dt * dt / 2.0
        k_s = (rho - 1.0 - lam * dt) / den
        k_v = (rho - 1.0) * lam / den
        # vertical: vz+ = (1 - kz dt) vz with kz = u2_max / V (largest gain within the limit)
        k_z = self.vertical_limit / self.speed_limit
        F = np.zeros((3, 8))
        F[0, 3], F[0, 6] = -k_v, -k_s
        F[1, 4], F[1, 7] = -k_v, -k_s
        F[2, 5] = k_z
        self.backup_gain = F
        self.A, self.B = exact_zoh(self.A_c, self.B_c, self.dt)
        # v+ = alpha v + beta z in (v, z) coordinates under the backup; Z from invariance and limits
        Acl = self.A - self.B @ F
        T = np.array([[1.0, 0.0], [lam, 1.0]])  # (v, s) -> (v, z)
        M = T @ Acl[np.ix_([3, 6], [3, 6])] @ np.linalg.inv(T)
        alpha, beta = M[0, 0], M[0, 1]
        V = self.speed_limit
        z_inv = V * (1.0 - abs(alpha)) / abs(beta)
        # backup input in (v, z): u = k_v v + k_s (z - lam v)
        cu_v, cu_z = k_v - k_s * lam, k_s
        z_lim = (self.tilt_rate_limit - abs(cu_v) * V) / abs(cu_z)
        if z_lim <= 0:
            raise ValueError(
                f"QuadrotorModel: backup_rate {lam} / backup_z_rate {self.backup_z_rate} are too high for "
                f"tilt_rate_limit {self.tilt_rate_limit} at speed_limit {V} (the backup needs more "
                f"than the limit to brake at full speed); lower the rates or raise the limit"
            )
        Z = 0.999 * min(z_inv, z_lim)
        E = np.zeros((5, 8))
        E[0, 3] = 1.0  # vx
        E[1, 4] = 1.0  # vy
        E[2, 5] = 1.0  # vz
        E[3, 6], E[3, 3] = 1.0, lam  # z_x = s6 + lam vx
        E[4, 7], E[4, 4] = 1.0, lam  # z_y = s7 + lam vy
        self.envelope_matrix = E
        self.envelope_bound = np.array([V, V, V, Z, Z])
        self._finish()
        # Nominal: discrete LQR per horizontal axis on (p, v, s), vertical on (p, v)
        A3, B3 = exact_zoh(np.array([[0, 1, 0], [0, 0, 1], [0, 0, 0.0]]), np.array([[0], [0], [1.0]]), dt)
        self._K3 = _dlqr(A3, B3, np.diag([1.0, 4.0, 2.0]), np.array([[400.0]]))[0]
        A2, B2 = exact_zoh(np.array([[0, 1], [0, 0.0]]), np.array([[0], [1.0]]), dt)
        self._K2 = _dlqr(A2, B2, np.diag([1.0, 2.0]), np.array([[20.0]]))[0]
        v_nom = self.nominal_speed * V
        self._e_max_xy = v_nom * self._K3[1] / self._K3[0]
        self._e_max_z = v_nom * self._K2[1] / self._K2[0]

    @property
    def e_max_xy(self) -> float:
        """The nominal controller's horizontal position-error saturation (m): larger errors are scaled
        down to it, the error whose LQR equilibrium speed is the nominal cruise speed."""
        return self._e_max_xy

    @property
    def e_max_z(self) -> float:
        """The same saturation for the vertical axis (m)."""
        return self._e_max_z

    def nominal(self, err: np.ndarray, x: np.ndarray) -> np.ndarray:
        e_xy = err[:, :2]
        n = np.linalg.norm(e_xy, axis=1, keepdims=True)
        e_xy = e_xy * np.minimum(1.0, self._e_max_xy / np.maximum(n, 1e-12))
        e_z = np.clip(err[:, 2], -self._e_max_z, self._e_max_z)
        K3, K2 = self._K3, self._K2
        u = np.empty((x.shape[0], 3))
        u[:, 0] = -(K3[0] * e_xy[:, 0] + K3[1] * x[:, 3] + K3[2] * x[:, 6])
        u[:, 1] = -(K3[0] * e_xy[:, 1] + K3[1] * x[:, 4] + K3[2] * x[:, 7])
        u[:, 2] = -(K2[0] * e_z + K2[1] * x[:, 5])
        return u

    def velocity_command(self, v_ref: np.ndarray, x: np.ndarray) -> np.ndarray:
        """Inputs that track a desired velocity (used by deadlock momentum and simple policies)."""
        K3, K2 = self._K3, self._K2
        u = np.empty((x.shape[0], 3))
        u[:, 0] = -(K3[1] * (x[:, 3] - v_ref[:, 0]) + K3[2] * x[:, 6])
        u[:, 1] = -(K3[1] * (x[:, 4] - v_ref[:, 1]) + K3[2] * x[:, 7])
        u[:, 2] = -K2[1] * (x[:, 5] - v_ref[:, 2])
        return u


@dataclass
class DoubleIntegratorModel(LinearModel):
    """Planar double integrator [x, y, vx, vy], acceleration input, exact ZOH."""

    accel_limit: float = 0.2
    speed_limit: float = 0.2
    nominal_speed: float = 0.9

    def __post_init__(self) -> None:
        self.name = "double_integrator"
        for opt, low, high in (
            ("dt", 0.0, MAX_DT),
            ("accel_limit", 0.0, 100.0),
            ("speed_limit", 0.0, 100.0),
            ("nominal_speed", 0.0, 1.0),
        ):
            _check_number("DoubleIntegratorModel", opt, getattr(self, opt), low, high)
        A = np.zeros((4, 4))
        A[0, 2] = A[1, 3] = 1.0
        B = np.zeros((4, 2))
        B[2, 0] = B[3, 1] = 1.0
        self.A_c, self.B_c = A, B
        self.u_limit = np.array([self.accel_limit, self.accel_limit])
        self.pos_idx = np.array([0, 1])
        self.vel_idx = np.array([2, 3])
        self._v_max = self.speed_limit
        k = self.accel_limit / self.speed_limit
        F = np.zeros((2, 4))
        F[0, 2] = F[1, 3] = k
        self.backup_gain = F
        E = np.zeros((2, 4))
        E[0, 2] = E[1, 3] = 1.0
        self.envelope_matrix = E
        self.envelope_bound = np.array([self.speed_limit, self.speed_limit])
        self._finish()
        A2, B2 = exact_zoh(np.array([[0, 1], [0, 0.0]]), np.array([[0], [1.0]]), self.dt)
        self._K2 = _dlqr(A2, B2, np.diag([1.0, 2.0]), np.array([[20.0]]))[0]
        self._e_max = self.nominal_speed * self.speed_limit * self._K2[1] / self._K2[0]

    @property
    def e_max(self) -> float:
        """The nominal controller's position-error saturation (m), as ``QuadrotorModel.e_max_xy``."""
        return self._e_max

    def nominal(self, err: np.ndarray, x: np.ndarray) -> np.ndarray:
        n = np.linalg.norm(err, axis=1, keepdims=True)
        e = err * np.minimum(1.0, self._e_max / np.maximum(n, 1e-12))
        return -(self._K2[0] * e + self._K2[1] * x[:, 2:4])

    def velocity_command(self, v_ref: np.ndarray, x: np.ndarray) -> np.ndarray:
        return -self._K2[1] * (x[:, 2:4] - v_ref[:, :2])


def make_model(name: str, dt: float = 0.05, **kwargs) -> LinearModel:
    """Build a dynamics model by name ('quadrotor' or 'double_integrator')."""
    classes = {"quadrotor": QuadrotorModel, "double_integrator": DoubleIntegratorModel}
    if name in classes:
        cls = classes[name]
        valid = sorted(f.name for f in fields(cls) if f.init and f.name != "dt")
        unknown = sorted(set(kwargs) - set(valid))
        if unknown:
            raise ValueError(f"unknown {name} model option(s) {unknown}; valid: {', '.join(valid)}")
        return cls(dt=dt, **kwargs)
    raise ValueError(f"unknown dynamics {name!r}; expected 'quadrotor' or 'double_integrator'")
