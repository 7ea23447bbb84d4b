"""Compiled kernels of one filter step around the rows: the command box (setup), the rows' trust
scale and bounds, the trust box, the row check and the finish (``NumpyBackend``'s numpy expressions,
one agent or row at a time)."""

from __future__ import annotations

import math

import numpy as np

from maicbf_env.dynamics import LinearModel

from .numba_support import jit, lanes

__all__ = ["LinearBox", "filter_setup", "trust_region", "trust_box", "rows_violated", "filter_finish"]


@jit
def _trust_kernel(agent, sample, half, full, mz, md, gs, gd, gap_all, scales, half_max, scale_idx, bound):
    """``NumpyBackend.trust_region`` after the concatenation: per (agent, sample) the largest
    half; per agent the number of trust scales whose margins fail some of its (agent, sample)
    maxima (capped at the last scale); the rows' bounds min(half + full-scale margin, 0)."""
    N, S = full.shape
    C = len(scales)
    for r in range(len(agent)):
        k = agent[r] * S + sample[r]
        if half[r] > half_max[k]:
            half_max[k] = half[r]
    for a in range(N):
        for s in range(S):
            hm = half_max[a * S + s]
            if hm == -np.inf:
                continue
            cnt = 0
            for c in range(C):
                sc = scales[c]
                mm = mz[a, s] + md[a, s] * sc
                mm = min(mm, min(gap_all[s], gs[a, s] + gd[a, s] * sc))
                if not (hm + mm <= 0.0):
                    cnt += 1
            run = min(cnt, C - 1)
            if run > scale_idx[a]:
                scale_idx[a] = run
    for r in range(len(agent)):
        bound[r] = min(half[r] + full[agent[r], sample[r]], 0.0)


def trust_region(agent, sample, half, full, mz, md, gs, gd, gap_all, scales):
    """(bound (R,), scale index (N,)) of the rows; plan arrays agent-major (N, S)."""
    N, S = full.shape
    half_max = np.full(N * S, -np.inf)
    scale_idx = np.zeros(N, np.int64)
    bound = np.empty(len(agent))
    _trust_kernel(agent, sample, half, full, mz, md, gs, gd, gap_all, scales, half_max, scale_idx, bound)
    return bound, scale_idx


@jit
def _violated_kernel(agent, normal, bound, delta, tol, out):
    m = normal.shape[1]
    prod = np.empty(m)
    for r in range(len(agent)):
        a = agent[r]
        for c in range(m):
            prod[c] = normal[r, c] * delta[a, c]
        if lanes(prod) - bound[r] < -tol:
            out[a] = True


def rows_violated(rows, delta, tolerance):
    """``ConstraintRows.violated``: (N,) bool, agents with a row a . delta - b < -tolerance (the
    same products and sums, in the same order, as its einsum)."""
    out = np.zeros(len(delta), dtype=bool)
    _violated_kernel(
        rows.agent, rows.normal, rows.bound, np.ascontiguousarray(delta, dtype=np.float64), float(tolerance), out
    )
    return out


class LinearBox:
    """A linear model's arrays for ``filter_setup`` (``LinearModel.backup`` / ``in_envelope`` /
    ``envelope_input_box`` in one pass); ``of(model)`` is None for a model that overrides them."""

    def __init__(self, model):
        E = np.asarray(model.envelope_matrix, dtype=np.float64)
        self.F = np.ascontiguousarray(model.backup_gain, dtype=np.float64)
        self.E = np.ascontiguousarray(E)
        self.EA = np.ascontiguousarray(E @ model.A, dtype=np.float64)
        self.bound = np.ascontiguousarray(model.envelope_bound, dtype=np.float64)
        self.index = np.ascontiguousarray(model.envelope_input_index, dtype=np.int64)
        self.gain = np.ascontiguousarray(model.envelope_input_gain, dtype=np.float64)
        self.u_limit = np.ascontiguousarray(model.u_limit, dtype=np.float64)

    @classmethod
    def of(cls, model):
        if not isinstance(model, LinearModel):
            return None
        for name in ("backup", "in_envelope", "envelope_values", "envelope_input_box"):
            if getattr(type(model), name) is not getattr(LinearModel, name):
                return None
        return cls(model)


@jit
def _setup_kernel(x, u_des, u_prev, F, E, EA, ebound, eidx, egain, ulim, icbf, alpha, lo, hi, ubs, L, U, ddes, bad):
    """Per agent: u_b = -F x, the envelope-and-limits box [lo, hi] (``envelope_input_box``), outside
    the envelope (or an empty box) the whole limits, the ICBF box when ``icbf``; u_b clipped into
    it, L, U = the box minus it, delta_des = u_des minus it (``NumpyBackend.command_box``)."""
    N, n = x.shape
    m = F.shape[0]
    q = E.shape[0]
    ub = np.empty(m)
    for a in range(N):
        for c in range(m):
            lo[a, c] = -ulim[c]
            hi[a, c] = ulim[c]
            acc = 0.0
            for j in range(n):
                acc += x[a, j] * F[c, j]
            ub[c] = -acc
        inside = True
        for r in range(q):
            ex = 0.0
            ev = 0.0
            for j in range(n):
                ex += x[a, j] * EA[r, j]
                ev += x[a, j] * E[r, j]
            if not (abs(ev) / ebound[r] <= 1.0 + 1e-9):
                inside = False
            k = eidx[r]
            v = (-ebound[r] - ex) / egain[r]
            if v > lo[a, k] or v != v:
                lo[a, k] = v
            v = (ebound[r] - ex) / egain[r]
            if v < hi[a, k] or v != v:
                hi[a, k] = v
        empty = False
        for c in range(m):
            if lo[a, c] > hi[a, c] + 1e-12:
                empty = True
        b = empty or not inside
        bad[a] = b
        for c in range(m):
            lo_c = lo[a, c]
            hi_c = hi[a, c]
            if icbf:
                bnd = ulim[c] - (1.0 - alpha) * (ulim[c] - abs(u_prev[a, c]))
                lo2 = max(lo_c, -bnd)
                hi2 = min(hi_c, bnd)
                lo2 = min(lo2, max(ub[c], lo_c))
                hi2 = max(hi2, min(ub[c], hi_c))
                lo_c, hi_c = lo2, hi2
            if b:
                lo_c = -ulim[c]
                hi_c = ulim[c]
            lo[a, c] = lo_c
            hi[a, c] = hi_c
            u = min(max(ub[c], lo_c), hi_c)
            ubs[a, c] = u
            L[a, c] = lo_c - u
            U[a, c] = hi_c - u
            ddes[a, c] = u_des[a, c] - u


def filter_setup(box, x, u_des, u_prev, icbf, alpha):
    """(lo, hi, bad_env, u_b_safe, L, U, delta_des) of ``NumpyBackend.command_box`` in one pass."""
    N, m = u_des.shape
    lo, hi, ubs, L, U, dd = (np.empty((N, m)) for _ in range(6))
    bad = np.empty(N, dtype=np.bool_)
    _setup_kernel(
        np.ascontiguousarray(x, dtype=np.float64),
        np.ascontiguousarray(u_des, dtype=np.float64),
        np.ascontiguousarray(u_prev, dtype=np.float64),
        box.F,
        box.E,
        box.EA,
        box.bound,
        box.index,
        box.gain,
        box.u_limit,
        bool(icbf),
        float(alpha),
        lo,
        hi,
        ubs,
        L,
        U,
        dd,
        bad,
    )
    return lo, hi, bad, ubs, L, U, dd


@jit
def _trust_box_kernel(L, U, scale, ddes, delta):
    """The trust region |delta| <= scale max(|L|, |U|) on [L, U] (in place) and delta = clip(delta_des)."""
    N, m = L.shape
    for a in range(N):
        sc = scale[a]
        for c in range(m):
            lo_c = L[a, c]
            hi_c = U[a, c]
            du = max(abs(lo_c), abs(hi_c))
            lo_c = max(lo_c, -sc * du)
            hi_c = min(hi_c, sc * du)
            L[a, c] = lo_c
            U[a, c] = hi_c
            delta[a, c] = min(max(ddes[a, c], lo_c), hi_c)


def trust_box(L, U, scale, delta_des):
    """(L, U, delta) after the trust region (new arrays)."""
    L, U = np.array(L, dtype=np.float64), np.array(U, dtype=np.float64)
    delta = np.empty_like(L)
    _trust_box_kernel(
        L, U, np.ascontiguousarray(scale, dtype=np.float64), np.ascontiguousarray(delta_des, dtype=np.float64), delta
    )
    return L, U, delta


@jit
def _finish_kernel(delta, brake, agent, normal, bound, tol, L, U, lo, hi, ulim, ubs, u_des, u, corr, modified):
    """``NumpyBackend.finish``: braking agents get delta = 0; a non-finite delta or a row
    violated by more than tol -> brake; u = clip(clip(u_b + clip(delta, L, U), lo, hi), limits);
    the correction |u - u_des| and whether it exceeds 1e-9.  ``delta`` and ``brake`` in place."""
    N, m = delta.shape
    for a in range(N):
        if brake[a]:
            for c in range(m):
                delta[a, c] = 0.0
        else:
            for c in range(m):
                if not np.isfinite(delta[a, c]):
                    brake[a] = True
            if brake[a]:
                for c in range(m):
                    delta[a, c] = 0.0
    prod = np.empty(m)
    for r in range(len(agent)):
        a = agent[r]
        if brake[a]:
            continue
        for c in range(m):
            prod[c] = normal[r, c] * delta[a, c]
        if lanes(prod) - bound[r] < -tol:
            brake[a] = True
            for c in range(m):
                delta[a, c] = 0.0
    for a in range(N):
        ss = 0.0
        for c in range(m):
            v = min(max(ubs[a, c] + min(max(delta[a, c], L[a, c]), U[a, c]), lo[a, c]), hi[a, c])
            v = min(max(v, -ulim[c]), ulim[c])
            u[a, c] = v
            e = v - u_des[a, c]
            ss += e * e
        cr = math.sqrt(ss)
        corr[a] = cr
        modified[a] = cr > 1e-9


def filter_finish(delta, brake, rows, tol, L, U, lo, hi, u_limit, u_b_safe, u_des):
    """(u, delta, brake, correction, modified) of ``NumpyBackend.finish`` (see the kernel)."""
    delta = np.array(delta, dtype=np.float64)
    brake = np.array(brake, dtype=np.bool_)
    N, m = delta.shape
    u, corr, modified = np.empty((N, m)), np.empty(N), np.empty(N, dtype=np.bool_)
    _finish_kernel(
        delta,
        brake,
        rows.agent,
        rows.normal,
        rows.bound,
        float(tol),
        L,
        U,
        lo,
        hi,
        u_limit,
        u_b_safe,
        np.ascontiguousarray(u_des, dtype=np.float64),
        u,
        corr,
        modified,
    )
    return u, delta, brake, corr, modified
