"""Compiled (numba) kernels for the env's step: the observation assembly.

The numpy code in ``swarm.py`` stays the reference (and runs where numba is missing or
``MAICBF_KERNELS=numpy``); the kernel writes the same float32 values bit for bit (each entry is the
same float64 expression rounded once, absent entries the same signed zeros), which
tests/test_env_kernels.py checks.  Serial, on the calling thread, cached on disk.
"""

from __future__ import annotations

import os

import numpy as np

try:
    import numba as _nb
except ImportError:  # pragma: no cover - exercised only where numba is missing
    _nb = None


def enabled() -> bool:
    return _nb is not None and os.environ.get("MAICBF_KERNELS", "").strip().lower() != "numpy"


def _jit(fn):
    if _nb is None:
        return fn
    return _nb.njit(cache=True, nogil=True, error_model="numpy")(fn)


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
