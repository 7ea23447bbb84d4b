"""The backup plan "apply u now, then the backup law" and the margins around its sample points.

For a linear model the plan's position at sample step tau is affine in the first-step deviation
``delta = u - u_b``:  ``p(tau) = c(tau) + G(tau) delta``, with ``c(tau) = P A_cl^tau x`` the pure
backup prediction and ``G(tau) = P A_cl^(tau-1) B``.  The plan is checked only at a few sample
steps (``default_samples``); the margins bound how far it can move between one sample and the next
(after the last one: for ever), so that the checks at the samples cover every step.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable

import numpy as np

from .numerics import group_norms, serial_matmul
from .protocols import FilterModel

__all__ = ["BackupPlan", "PlanMargins", "default_samples", "backup_horizon", "TRUST_SCALES"]

# trust-region scales tried for each agent's deviation from the backup (largest feasible wins);
# they decrease to 0 (delta = 0 is always feasible), which the scale choice in rows.py relies on
TRUST_SCALES = np.array([1.0, 0.5, 0.25, 0.125, 0.0625, 0.03125, 0.0])


def default_samples(horizon: int, dense: int = 4, growth: float = 1.5) -> np.ndarray:
    """Relative sample steps: every step for the first ``dense``, then geometric up to horizon.
    Sparse samples cost margins (motion between samples); dense ones cost time."""
    s = list(range(1, dense + 1))
    while s[-1] < horizon:
        s.append(min(horizon, int(np.ceil(s[-1] * growth))))
    return np.array(sorted(set(s)), dtype=np.int64)


def backup_horizon(model: FilterModel, tail_tolerance: float) -> int:
    """Shortest horizon (grown by 25% steps from 8) after which the backup moves < tail_tolerance."""
    H = 8
    while model.tail_bound(H) > tail_tolerance and H < 5000:
        H = int(H * 1.25) + 1
    return H


@dataclass
class PlanMargins:
    """Sample positions and margins of one swarm state, sample-major.

    ``positions``: d arrays (S, N), the backup-predicted sample points per axis;
    ``full_scale`` / ``zero_scale``: (S, N) margins for a deviation anywhere in the full box / for
    delta = 0; ``at(agents, samples)`` -> (n_scales, K) margins of those (agent, sample) pairs at
    every trust scale (only the samples with constraint rows need them)."""

    positions: list
    full_scale: np.ndarray
    zero_scale: np.ndarray
    at: Callable[[np.ndarray, np.ndarray], np.ndarray]


class BackupPlan:
    """The linear maps of the plan at its sample steps, precomputed once per model."""

    BLOCK = 256  # agents per block in ``margins`` (a block's temporaries stay in cache)

    def __init__(self, model: FilterModel, horizon: int):
        self.model = model
        self.horizon = int(horizon)
        self.samples = S = default_samples(self.horizon)
        n, d, m = model.state_dim, model.pos_dim, model.input_dim
        P = model.position_selector
        E = model.envelope_matrix
        A_cl, B = model.A_cl, model.B
        pos_maps, dev_gains, env_maps, env_dev = [], [], [], []
        for tau in S:
            Ak = np.linalg.matrix_power(A_cl, int(tau))
            Ak1 = np.linalg.matrix_power(A_cl, int(tau) - 1)
            pos_maps.append(P @ Ak)  # backup-predicted position
            dev_gains.append(P @ Ak1 @ B)  # effect of the first-step deviation
            env_maps.append(E @ Ak)
            env_dev.append(np.abs(E @ Ak1 @ B))
        pos_from_state = np.concatenate(pos_maps, axis=0).T  # (n, S*d)
        self.deviation_gain = np.stack(dev_gains)  # G: (S, d, m)
        self.env_from_state = np.concatenate(env_maps, axis=0).T  # (n, S*q)
        # |E A^(tau-1) B| as (m, S*q): times |delta| it bounds the envelope coordinates' change
        self.env_deviation_gain = np.stack(env_dev).transpose(2, 0, 1).reshape(m, -1)
        self.deviation_gain_norm = np.linalg.norm(self.deviation_gain, ord=2, axis=(1, 2))  # (S,) spectral
        # per axis, the deviation gain as (S, m) rows (the constraint normals are built from them)
        self.deviation_gain_axis = [np.ascontiguousarray(self.deviation_gain[:, k, :]) for k in range(d)]
        # sample positions regrouped axis-major (one (N, S) block per axis)
        perm = (np.arange(len(S))[None, :] * d + np.arange(d)[:, None]).ravel()
        self.pos_from_state_axis = np.ascontiguousarray(pos_from_state[:, perm])
        self.disp_env_gain_t = np.ascontiguousarray(model.disp_env_gain.T)
        # uniform bound on the motion between consecutive samples (gap - 1 steps of max_step_motion)
        self.gap_motion = (np.diff(S) - 1) * model.max_step_motion()
        self.gap_state_gain, self.gap_deviation_gain = self._gap_gains()

    def _gap_gains(self):
        """State-dependent gap bounds: within the gap after sample s the plan moves from its sample
        point by (P (A_cl^tau - A_cl^tau_s)) x + (G(tau) - G(tau_s)) delta; elementwise sups over
        the gap, in envelope coordinates for the state part.  Returns (q, (S-1)*d), (m, (S-1)*d)."""
        model, S = self.model, self.samples
        d, m = model.pos_dim, model.input_dim
        q = len(model.envelope_bound)
        P, A_cl, B = model.position_selector, model.A_cl, model.B
        env_cols, env_inv = model.envelope_state_idx, model.envelope_inverse
        state_gains, dev_gains = [], []
        for k in range(len(S) - 1):
            A_s = np.linalg.matrix_power(A_cl, int(S[k]))
            G_s = P @ np.linalg.matrix_power(A_cl, int(S[k]) - 1) @ B
            w = np.zeros((d, q))
            g = np.zeros((d, m))
            A_t = A_s.copy()
            for _ in range(int(S[k + 1] - S[k]) - 1):
                A_prev = A_t
                A_t = A_cl @ A_t
                w = np.maximum(w, np.abs(P @ (A_t - A_s)[:, env_cols] @ env_inv))
                g = np.maximum(g, np.abs(P @ A_prev @ B - G_s))
            state_gains.append(w)
            dev_gains.append(g)
        W = np.concatenate(state_gains, axis=0).T if state_gains else np.zeros((q, 0))
        G = np.concatenate(dev_gains, axis=0).T if dev_gains else np.zeros((m, 0))
        return W, G

    def margins(self, x: np.ndarray, du_full: np.ndarray) -> PlanMargins:
        """Sample positions and per-sample margins for states x (N, n) and deviation boxes du_full.

        The margin of agent i at sample s and trust scale c bounds how far its plan can move
        between sample s and the next one (after the last sample: for ever) when its deviation is
        within ``TRUST_SCALES[c] * du_full``: the tightest of the uniform speed bound x gap, the
        state-dependent gap bound and the motion bound from the state at s.  The (N, S, n_scales)
        array is never built: ``PlanMargins.at`` gives the scales for chosen (agent, sample) pairs."""
        model = self.model
        N = len(x)
        S, d = len(self.samples), model.pos_dim
        q = model.envelope_matrix.shape[0]
        E = model.envelope_matrix
        env_gain = self.disp_env_gain_t
        gap_motion = self.gap_motion
        positions = np.empty((d * S, N))  # sample positions, axis-major rows
        # motion bound after each sample at delta = 0, and the extra for a full-box deviation
        motion_zero, motion_dev = np.empty((N, S)), np.empty((N, S))
        # gap bounds, with a last column (the last sample has none) that makes gap_state + gap_dev * scale = +inf
        gap_state, gap_dev = np.full((N, S), np.inf), np.zeros((N, S))
        full_scale, zero_scale = np.empty((S, N)), np.empty((S, N))
        # Agent blocks: every quantity here is per agent, and a block's temporaries stay in cache
        # (whole-swarm temporaries are megabytes at a few thousand agents).
        for s0 in range(0, N, self.BLOCK):
            xb, db = x[s0 : s0 + self.BLOCK], du_full[s0 : s0 + self.BLOCK]
            nb, blk = len(xb), slice(s0, s0 + self.BLOCK)
            positions[:, blk] = serial_matmul(xb, self.pos_from_state_axis).T
            env_now = np.abs(serial_matmul(xb, self.env_from_state)).reshape(nb * S, q)
            env_slack = serial_matmul(db, self.env_deviation_gain).reshape(nb * S, q)  # |E A^(tau-1) B| du
            mz = motion_zero[blk] = group_norms(serial_matmul(env_now, env_gain), d).reshape(nb, S)
            md = motion_dev[blk] = group_norms(serial_matmul(env_slack, env_gain), d).reshape(nb, S)
            y = np.abs(serial_matmul(xb, E.T))
            gs = gap_state[blk, :-1] = group_norms(serial_matmul(y, self.gap_state_gain), d)  # (nb, S-1)
            gd = gap_dev[blk, :-1] = group_norms(serial_matmul(db, self.gap_deviation_gain), d)
            # scale 1 and scale 0 (motion_dev * 0 = 0): min(mz + md sc, min(gap motion, gs + gd sc))
            m1 = mz + md
            m1[:, :-1] = np.minimum(m1[:, :-1], np.minimum(gap_motion[None, :], gs + gd))
            full_scale[:, blk] = m1.T
            m0 = mz.copy()
            m0[:, :-1] = np.minimum(m0[:, :-1], np.minimum(gap_motion[None, :], gs))
            zero_scale[:, blk] = m0.T
        axis_positions = [positions[k * S : (k + 1) * S] for k in range(d)]
        gap_motion_all = np.append(gap_motion, np.inf)  # the last sample has no gap

        def at(agents, samples):
            k = agents * S + samples
            sc = TRUST_SCALES[:, None]
            mm = np.take(motion_zero, k) + np.take(motion_dev, k) * sc
            np.minimum(
                mm, np.minimum(gap_motion_all[samples], np.take(gap_state, k) + np.take(gap_dev, k) * sc), out=mm
            )
            return mm

        return PlanMargins(axis_positions, full_scale, zero_scale, at)
