"""Compiled kernel of the plan margins (``BackupPlan.margins``, agent-major) on sparse plan maps."""

from __future__ import annotations

import math

import numpy as np

from .numba_support import jit

__all__ = ["sparse_columns", "margins"]


def sparse_columns(M):
    """(ptr, rows, vals) of the exact non-zeros of each column of M (k, c): column c's entries are
    rows[ptr[c]:ptr[c+1]] (ascending), vals likewise.  The plan maps of decoupled per-axis dynamics
    are mostly zeros (2/3 to 3/4 of the entries); skipping exact zeros changes no sum."""
    M = np.asarray(M, dtype=np.float64)
    nz = M != 0.0
    ptr = np.zeros(M.shape[1] + 1, dtype=np.int64)
    np.cumsum(nz.sum(axis=0), out=ptr[1:])
    cols, rows = np.nonzero(nz.T)  # column-major order, rows ascending within a column
    return ptr, rows.astype(np.int64), np.ascontiguousarray(M[rows, cols])


_MARGIN_BLOCK = 64  # agents per block: the block's (columns, agents) temporaries stay in L1/L2


@jit
def _spcols(vT, ptr, rows, vals, c0, c1, out, nb):
    """out[c - c0, :nb] = sum over column c's non-zeros of vT[row, :nb] * val, for c in [c0, c1)
    (agents innermost: contiguous, vectorised loops)."""
    for c in range(c0, c1):
        o = out[c - c0]
        for b in range(nb):
            o[b] = 0.0
        for t in range(ptr[c], ptr[c + 1]):
            r = vT[rows[t]]
            v = vals[t]
            for b in range(nb):
                o[b] += r[b] * v


@jit
def _margins_kernel(
    x,
    du,
    xp,
    xr,
    xv,
    dp,
    dr,
    dv,
    ep,
    er,
    ev,
    gp,
    gr,
    gv,
    gap_motion,
    gain_norm,
    W,
    G,
    d,
    S,
    q,
    pos,
    full,
    zero,
    mz_out,
    md_out,
    gs_out,
    gd_out,
    widest,
    neg_reach,
    row_slack,
    reach,
):
    """The margins of ``BackupPlan.margins`` straight from x (N, n) and du (N, m), a block of agents
    at a time: the columns of x [P_axis | E_env | E^T] and du [|E A^(tau-1) B| | gap deviation gain]
    (sparse, ``sparse_columns``; no (N, 117) product is written and read back), per sample the
    motion bound after it at delta = 0 (|E A^tau x| through the displacement gains, sparse too) and
    its full-box extra, the gap bounds, and their combinations at scale 1 and 0; outputs agent-major.
    Also per agent: the widest full-scale margin, -|G(s)| |du| per sample (neg_reach), the most a
    row's requirement can exceed its half (row_slack = max_s full - neg_reach), and when W is not
    empty the displacement bound |(|E x| W^T + du G^T)| (``LinearModel.displacement_bound``).
    Every sum runs over a column's non-zeros in order, agents innermost (vectorised)."""
    N, n = x.shape
    m = du.shape[1]
    B = _MARGIN_BLOCK
    dS = d * S
    Sq = S * q
    nX = dS + Sq + q
    nD = Sq + (S - 1) * d
    xT = np.empty((n, B))
    dT = np.empty((m, B))
    XA = np.empty((nX, B))
    DA = np.empty((nD, B))
    env = np.empty((q, B))
    slack = np.empty((q, B))
    y = np.empty((q, B))
    v = np.empty((1, B))
    w = np.empty((1, B))
    ss = np.empty(B)
    tt = np.empty(B)
    # the block's outputs sample-major (S, B), written out agent-major (contiguous rows) at the end
    o_full = np.empty((S, B))
    o_zero = np.empty((S, B))
    o_mz = np.empty((S, B))
    o_md = np.empty((S, B))
    o_gs = np.empty((S, B))
    o_gd = np.empty((S, B))
    for a0 in range(0, N, B):
        nb = min(B, N - a0)
        for b in range(nb):
            for j in range(n):
                xT[j, b] = x[a0 + b, j]
            for j in range(m):
                dT[j, b] = du[a0 + b, j]
        _spcols(xT, xp, xr, xv, 0, nX, XA, nb)
        _spcols(dT, dp, dr, dv, 0, nD, DA, nb)
        for e in range(q):
            for b in range(nb):
                y[e, b] = abs(XA[dS + Sq + e, b])
        for s in range(S):
            for e in range(q):
                for b in range(nb):
                    env[e, b] = abs(XA[dS + s * q + e, b])
                    slack[e, b] = DA[s * q + e, b]
            for b in range(nb):
                ss[b] = 0.0
                tt[b] = 0.0
            for k in range(d):
                _spcols(env, ep, er, ev, k, k + 1, v, nb)
                _spcols(slack, ep, er, ev, k, k + 1, w, nb)
                for b in range(nb):
                    ss[b] += v[0, b] * v[0, b]
                    tt[b] += w[0, b] * w[0, b]
            last = s == S - 1
            if not last:
                gm = gap_motion[s]
                for b in range(nb):
                    mz = math.sqrt(ss[b])
                    md = math.sqrt(tt[b])
                    o_mz[s, b] = mz
                    o_md[s, b] = md
                    ss[b] = mz
                    tt[b] = md
                for b in range(nb):
                    v[0, b] = 0.0
                mzv = ss.copy()
                mdv = tt.copy()
                for b in range(nb):
                    ss[b] = 0.0
                    tt[b] = 0.0
                for k in range(d):
                    _spcols(y, gp, gr, gv, s * d + k, s * d + k + 1, v, nb)
                    for b in range(nb):
                        ss[b] += v[0, b] * v[0, b]
                        g = DA[Sq + s * d + k, b]
                        tt[b] += g * g
                for b in range(nb):
                    gs = math.sqrt(ss[b])
                    gd = math.sqrt(tt[b])
                    o_gs[s, b] = gs
                    o_gd[s, b] = gd
                    o_full[s, b] = min(mzv[b] + mdv[b], min(gm, gs + gd))
                    o_zero[s, b] = min(mzv[b], min(gm, gs))
            else:
                for b in range(nb):
                    mz = math.sqrt(ss[b])
                    md = math.sqrt(tt[b])
                    o_mz[s, b] = mz
                    o_md[s, b] = md
                    o_gs[s, b] = np.inf
                    o_gd[s, b] = 0.0
                    o_full[s, b] = mz + md
                    o_zero[s, b] = mz
        for b in range(nb):
            a = a0 + b
            for c in range(dS):
                pos[a, c] = XA[c, b]
            dn = 0.0
            for c in range(m):
                dn += dT[c, b] * dT[c, b]
            dn = math.sqrt(dn)
            wm = -np.inf
            rs = -np.inf
            for s in range(S):
                f = o_full[s, b]
                nr = -(dn * gain_norm[s])
                neg_reach[a, s] = nr
                if f > wm or f != f:
                    wm = f
                if f - nr > rs or f - nr != f - nr:
                    rs = f - nr
            widest[a] = wm
            row_slack[a] = rs
            if W.shape[1] > 0:
                tot = 0.0
                for k in range(d):
                    acc = 0.0
                    for e in range(q):
                        acc += y[e, b] * W[k, e]
                    acc2 = 0.0
                    for c in range(m):
                        acc2 += dT[c, b] * G[k, c]
                    pa = acc + acc2
                    tot += pa * pa
                reach[a] = math.sqrt(tot)
            for s in range(S):
                full[a, s] = o_full[s, b]
                zero[a, s] = o_zero[s, b]
                mz_out[a, s] = o_mz[s, b]
                md_out[a, s] = o_md[s, b]
                gs_out[a, s] = o_gs[s, b]
                gd_out[a, s] = o_gd[s, b]


def margins(x, du, Mx, Md, EG, GSG, gap_motion, gain_norm, W, G, d, S, q, out=None):
    """(pos (N, d S), full, zero, mz, md, gs, gd (N, S) each, widest (N,), neg_reach (N, S),
    row_slack (N,), reach (N,)) for states x (N, n) and deviation boxes du (N, m); Mx, Md, EG, GSG:
    the maps as ``sparse_columns`` triples; W, G: the displacement gains (d, q), (d, m), or W with
    no columns to leave reach unset (see the kernel).  ``out``: the arrays of an earlier call with
    the same N, overwritten (at 10^4 agents they are 10 MB: fresh ones cost a page fault per 4 kB,
    as much as the kernel itself)."""
    N = x.shape[0]
    if out is None or out[0].shape != (N, d * S):
        out = (
            [np.empty((N, d * S))]
            + [np.empty((N, S)) for _ in range(6)]
            + [np.empty(N), np.empty((N, S)), np.empty(N), np.empty(N)]
        )
    _margins_kernel(
        np.ascontiguousarray(x, dtype=np.float64),
        np.ascontiguousarray(du, dtype=np.float64),
        *Mx,
        *Md,
        *EG,
        *GSG,
        gap_motion,
        gain_norm,
        W,
        G,
        d,
        S,
        q,
        *out,
    )
    return tuple(out)
