"""Compiled kernels of the aggregated SQP (``solvers.solve_aggregated``): the agent-major row gather,
the per-agent log-sum-exp linearisations and the closed-form projection."""

from __future__ import annotations

import math

import numpy as np

from .numba_support import jit, lanes

__all__ = ["agent_major_rows", "sqp_aggregated"]


@jit
def _project(dv, lo, hi, a, b, out, prod, kinks, phis):
    """min ||x - dv||^2 s.t. a.x >= b, lo <= x <= hi, into ``out`` (``_ComponentBox.project`` for
    one agent: phi at every kink, the crossing segment, linear interpolation).  Returns feasible."""
    m = len(dv)
    for c in range(m):
        out[c] = min(max(dv[c], lo[c]), hi[c])
        prod[c] = a[c] * out[c]
    phi0 = lanes(prod)
    if phi0 >= b:
        return True
    last = 0.0
    first = True
    for q in range(2 * m):
        c = q % m
        num = (lo[c] - dv[c]) if q < m else (hi[c] - dv[c])
        kk = num / a[c]
        if np.isfinite(kk) and kk > 0:
            kinks[q] = kk
            if first or kk > last:
                last = kk
                first = False
        else:
            kinks[q] = np.nan
    feasible = False
    l1 = np.inf
    p1 = np.inf
    l0 = -np.inf
    p0 = -np.inf
    for q in range(2 * m):
        kk = kinks[q]
        if not (kk == kk):  # invalid kink: the largest valid one (or 0)
            kk = last
            kinks[q] = kk
        for c in range(m):
            xc = kk * a[c] + dv[c]
            xc = min(max(xc, lo[c]), hi[c])
            prod[c] = xc * a[c]
        ph = lanes(prod)
        phis[q] = ph
        if ph >= b:
            feasible = True
            if kk < l1:
                l1 = kk
            if ph < p1:
                p1 = ph
        else:
            if kk > l0:
                l0 = kk
            if ph > p0:
                p0 = ph
    if not feasible:
        for c in range(m):
            if a[c] > 0:
                out[c] = hi[c]
            elif a[c] < 0:
                out[c] = lo[c]
        return False
    l0 = max(l0, 0.0)
    p0 = max(p0, phi0)
    t = (b - p0) / (p1 - p0) if p1 > p0 else 1.0
    lam = l0 + min(max(t, 0.0), 1.0) * (l1 - l0)
    for c in range(m):
        out[c] = min(max(dv[c] + lam * a[c], lo[c]), hi[c])
    return True


@jit
def _sqp_kernel(normal, bound, starts, dd, lo, hi, x, beta, iterations, gfin):
    """The log-sum-exp SQP of ``solvers.solve_aggregated`` for each agent t (rows starts[t] ..
    starts[t+1], agent-major); x (T, m) is the start point and is overwritten with the answer;
    gfin[t] = the smallest row value a.x - b at the answer."""
    T, m = x.shape
    prod = np.empty(m)
    grad = np.empty(m)
    xn = np.empty(m)
    kinks = np.empty(2 * m)
    phis = np.empty(2 * m)
    nmax = 0
    for t in range(T):
        nmax = max(nmax, starts[t + 1] - starts[t])
    g = np.empty(nmax)
    e = np.empty(nmax)
    for t in range(T):
        s0 = starts[t]
        n = starts[t + 1] - s0
        xt = x[t]
        for _ in range(max(1, iterations)):
            gmin = np.inf
            for k in range(n):
                for c in range(m):
                    prod[c] = normal[s0 + k, c] * xt[c]
                gk = lanes(prod) - bound[s0 + k]
                g[k] = gk
                if gk < gmin:
                    gmin = gk
            ssum = 0.0
            for k in range(n):
                e[k] = math.exp(-beta * (g[k] - gmin))
                ssum += e[k]
            soft = gmin - math.log(ssum) / beta
            for c in range(m):
                grad[c] = 0.0
            for k in range(n):
                w = e[k] / ssum
                for c in range(m):
                    grad[c] += normal[s0 + k, c] * w
            for c in range(m):
                prod[c] = grad[c] * xt[c]
            rhs = lanes(prod) - soft
            _project(dd[t], lo[t], hi[t], grad, rhs, xn, prod, kinks, phis)
            same = True
            for c in range(m):
                same = same and xt[c] == xn[c]
                xt[c] = xn[c]
            if same:  # a fixed point, bit for bit: the remaining iterations would repeat it
                break
        gmin = np.inf
        for k in range(n):
            for c in range(m):
                prod[c] = normal[s0 + k, c] * xt[c]
            gk = lanes(prod) - bound[s0 + k]
            if gk < gmin:
                gmin = gk
        gfin[t] = gmin


@jit
def _gather_kernel(agent, normal, bound, local, T, starts, nout, bout):
    """Counting sort of the rows of the agents with local[agent] >= 0 into agent-major order
    (rows keep their order within an agent, as a stable argsort would)."""
    m = normal.shape[1]
    for t in range(T + 1):
        starts[t] = 0
    for r in range(len(agent)):
        li = local[agent[r]]
        if li >= 0:
            starts[li + 1] += 1
    for t in range(T):
        starts[t + 1] += starts[t]
    fill = starts[:T].copy()
    for r in range(len(agent)):
        li = local[agent[r]]
        if li >= 0:
            k = fill[li]
            for c in range(m):
                nout[k, c] = normal[r, c]
            bout[k] = bound[r]
            fill[li] = k + 1


def agent_major_rows(rows, agents, n_total):
    """(normal, bound, starts) of the rows of ``agents``, agent-major (``solvers._AgentMajorRows``)."""
    local = np.full(n_total, -1, dtype=np.int64)
    local[agents] = np.arange(len(agents))
    counts = np.bincount(rows.agent, minlength=n_total)[agents]
    R = int(counts.sum())
    nout, bout = np.empty((R, rows.normal.shape[1])), np.empty(R)
    starts = np.empty(len(agents) + 1, dtype=np.int64)
    _gather_kernel(rows.agent, rows.normal, rows.bound, local, len(agents), starts, nout, bout)
    return nout, bout, starts


def sqp_aggregated(normal, bound, starts, dd, lo, hi, x0, beta, iterations):
    """(x (T, m), smallest row value per agent) of the aggregated SQP; inputs agent-major."""
    x = np.array(x0, dtype=float, order="C")
    gfin = np.empty(len(x))
    _sqp_kernel(
        np.ascontiguousarray(normal, dtype=float),
        np.ascontiguousarray(bound, dtype=float),
        np.ascontiguousarray(starts, dtype=np.int64),
        np.ascontiguousarray(dd, dtype=float),
        np.ascontiguousarray(lo, dtype=float),
        np.ascontiguousarray(hi, dtype=float),
        x,
        float(beta),
        int(iterations),
        gfin,
    )
    return x, gfin
