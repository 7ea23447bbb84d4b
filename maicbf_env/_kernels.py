"""Compiled (numba) kernels for the env's step: the observation assembly and the neighbour picks.

The numpy code in ``swarm.py`` stays the reference (and runs where numba is missing or
``MAICBF_KERNELS=numpy``); the kernel writes the same float32 values bit for bit (each entry is the
same float64 expression rounded once, absent entries the same signed zeros), which
tests/test_env_kernels.py checks.  Serial, on the calling thread, cached on disk.
"""

from __future__ import annotations

import importlib.util
import os

import numpy as np

# numba is imported (and the kernels compiled or loaded from its cache) on the first step that
# uses them, not on ``import maicbf_env``
_AVAILABLE = importlib.util.find_spec("numba") is not None
_compiled: dict = {}


def available() -> bool:
    return _AVAILABLE


def enabled() -> bool:
    return _AVAILABLE and os.environ.get("MAICBF_KERNELS", "").strip().lower() != "numpy"


def _jit(fn):
    """A stand-in that compiles ``fn`` with numba on its first call (cached on disk)."""
    def call(*args):
        f = _compiled.get(fn.__name__)
        if f is None:
            import numba

            f = _compiled[fn.__name__] = numba.njit(cache=True, nogil=True, error_model="numpy")(fn)
        return f(*args)

    call.__name__ = call.__qualname__ = fn.__name__ + "_lazy"
    call.py_func = fn
    return call


@_jit
def _obs_kernel(state, goals, pos_idx, wp_rel, d, idx, wd, wpts, xy, o_wp, o_nb, o_w, obs):
    """Per agent: own state (position minus goal), waypoint, the K neighbours' x_j - x_i and mask
    ((x_0 - x_i) * 0 where absent), the Kw wall points minus own xy and mask ((pad - x) * 0 where
    absent); float64 expressions rounded once into the float32 obs."""
    N, n = state.shape
    dp = len(pos_idx)
    K = d.shape[1]
    Kw = wd.shape[1]
    for i in range(N):
        for c in range(n):
            obs[i, c] = state[i, c]
        for k in range(dp):
            obs[i, pos_idx[k]] = state[i, pos_idx[k]] - goals[i, k]
            obs[i, o_wp + k] = wp_rel[i, k]
        for kk in range(K):
            base = o_nb + kk * (n + 1)
            if np.isfinite(d[i, kk]):
                j = idx[i, kk]
                for c in range(n):
                    obs[i, base + c] = state[j, c] - state[i, c]
                obs[i, base + n] = 1.0
            else:
                for c in range(n):
                    obs[i, base + c] = (state[0, c] - state[i, c]) * 0.0
                obs[i, base + n] = 0.0
        for kk in range(Kw):
            base = o_w + kk * 3
            ex = wpts[i, kk, 0] - xy[i, 0]
            ey = wpts[i, kk, 1] - xy[i, 1]
            if np.isfinite(wd[i, kk]):
                obs[i, base] = ex
                obs[i, base + 1] = ey
                obs[i, base + 2] = 1.0
            else:
                obs[i, base] = ex * 0.0
                obs[i, base + 1] = ey * 0.0
                obs[i, base + 2] = 0.0


def assemble_obs(layout, state, goals, pos_idx, wp_rel, d, idx, wd, wpts, xy):
    """The (N, obs_dim) float32 observation (``Swarm._observe``'s blocks) in one pass."""
    N = state.shape[0]
    obs = np.empty((N, layout.dim), dtype=np.float32)
    K, Kw = d.shape[1], wd.shape[1]
    _obs_kernel(np.ascontiguousarray(state, dtype=np.float64), np.ascontiguousarray(goals, dtype=np.float64),
                np.ascontiguousarray(pos_idx, dtype=np.int64), np.ascontiguousarray(wp_rel, dtype=np.float64),
                np.ascontiguousarray(d, dtype=np.float64), np.ascontiguousarray(idx, dtype=np.int64),
                np.ascontiguousarray(wd, dtype=np.float64), np.ascontiguousarray(wpts, dtype=np.float64),
                np.ascontiguousarray(xy, dtype=np.float64), layout.waypoint.start,
                layout.neighbours.start if K else 0, layout.walls.start if Kw else 0, obs)
    return obs


@_jit
def _picks_kernel(pos, lst, kk, S, bits, radius, rebuilt, d, idx, ok, order_out, keep_cnt):
    """``Swarm.neighbors``' picks from the Verlet lists lst (L, N) (index N: no agent): per agent
    the squared distances to its listed agents (summed over the axes in order, cKDTree's
    expression), the S smallest keys (the squared distance with the list row in its lowest
    ``bits`` bits, as the numpy code sorts them), the ambiguity test, and the kk nearest within
    radius (d, idx; inf / N beyond).  ``rebuilt``: also every row's full order (order_out (L, N))
    and how many entries lie within the lists' next threshold (keep_cnt), for the trimmed lists."""
    L, N = lst.shape
    dp = pos.shape[1]
    low = (np.int64(1) << bits) - 1
    d2 = np.empty(L)
    keys = np.empty(L, dtype=np.int64)
    d2bits = d2.view(np.int64)
    lo, hi = radius * (1.0 - 1e-12), radius * (1.0 + 1e-12)
    skin = 0.1 * radius
    m = min(S, kk)
    for i in range(N):
        for l in range(L):
            j = lst[l, i]
            acc = 0.0
            for c in range(dp):
                pj = pos[j, c] if j < N else 1e150
                t = pj - pos[i, c]
                acc += t * t
            d2[l] = acc
            keys[l] = (d2bits[l] & ~low) | l
        n_sorted = L if rebuilt else S
        # partial (or, on a rebuild, full) insertion sort of the keys: the n_sorted smallest first
        for u in range(1, L):
            v = keys[u]
            if u >= n_sorted and v >= keys[n_sorted - 1]:
                continue
            w = min(u, n_sorted) - 1
            if u >= n_sorted:
                keys[u] = keys[n_sorted - 1]
            while w >= 0 and keys[w] > v:
                if w + 1 < n_sorted:
                    keys[w + 1] = keys[w]
                w -= 1
            keys[w + 1] = v
        good = True
        prev = 0.0
        for s in range(S):
            r = keys[s] & low
            ds = np.sqrt(d2[r])
            if s > 0 and not (ds > prev * (1.0 + 1e-12) or prev > hi):
                good = False
            if ds >= lo and ds <= hi:
                good = False
            prev = ds
            if s < m:
                if ds < radius:
                    d[i, s] = ds
                    idx[i, s] = lst[r, i]
                else:
                    d[i, s] = np.inf
                    idx[i, s] = N
        for s in range(m, kk):
            d[i, s] = np.inf
            idx[i, s] = N
        ok[i] = good
        if rebuilt:
            dkk = d2[keys[kk - 1] & low] if L >= kk else np.inf
            thr = min(radius + skin, np.sqrt(dkk) + 2.0 * skin) * (1.0 + 1e-9)
            cnt = 0
            for l in range(L):  # the row in sorted order, negative (-1 - row) where not kept
                r = keys[l] & low
                if d2[r] <= thr * thr:
                    order_out[l, i] = r
                    cnt += 1
                else:
                    order_out[l, i] = -1 - r
            keep_cnt[i] = cnt


def neighbour_picks(pos, lst, kk, radius, rebuilt):
    """(d (N, kk), idx (N, kk), ok (N,), trimmed lists or None) from the Verlet lists (see the kernel)."""
    L, N = lst.shape
    S = min(kk + 1, L)
    bits = max(1, (L - 1).bit_length())
    d = np.empty((N, kk))
    idx = np.empty((N, kk), dtype=np.intp)
    ok = np.empty(N, dtype=np.bool_)
    order = np.empty((L, N) if rebuilt else (1, 1), dtype=np.int64)
    keep = np.empty(N if rebuilt else 1, dtype=np.int64)
    _picks_kernel(np.ascontiguousarray(pos, dtype=np.float64), np.ascontiguousarray(lst, dtype=np.int64), kk, S,
                  bits, float(radius), bool(rebuilt), d, idx, ok, order, keep)
    trimmed = None
    if rebuilt:
        width = max(1, int(keep.max(initial=0)))
        o = order[:width]
        kept = o >= 0
        sel = np.take_along_axis(lst, np.where(kept, o, -1 - o), axis=0)
        trimmed = np.where(kept, sel, N)
    return d, idx, ok, trimmed
