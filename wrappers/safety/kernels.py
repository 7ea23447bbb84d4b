"""The filter's compiled (numba) kernels, one import for all of them, and their warm-up.

The numpy path (``NumpyBackend``, ``solvers.py``) works on whole (S, P) arrays: a few dozen array
calls per section, each with its temporaries.  The kernels do the same arithmetic one pair (or
agent-wall pair, or triggered agent) at a time, in the same order of operations, so the rows,
barriers and commands agree with the numpy path to rounding (tests/test_kernels.py checks 1e-12;
the pruning tests are the same inequalities, evaluated on the same numbers).  ``NumbaBackend``
calls them through this module.  By what they compute:

* ``numba_support``: the numba switch (``available``, ``resolve``) and the jit;
* ``margin_kernels``: the plan margins, agent-major, on sparse plan maps (``sparse_columns``);
* ``pair_kernels``: the sorted pair search on a grid (``grid_pairs``) and the pair rows;
* ``wall_kernels``: the wall rows and the floor / ceiling rows;
* ``step_kernels``: the command box, the rows' trust scale, the trust box, the row check, the finish;
* ``sqp_kernels``: the aggregated SQP;
* here: each agent's nearest other agent (the core's kernel) and ``warm_up``.

They are compiled on first use and cached on disk, so only the first process after an install pays
the compile (a few seconds); ``warm_up()`` triggers it explicitly.
"""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np

from maicbf_env import _kernels as core_kernels

from .margin_kernels import margins, sparse_columns
from .numba_support import KERNEL_CHOICES, available, resolve
from .pair_kernels import grid_pairs, pair_rows
from .sqp_kernels import agent_major_rows, sqp_aggregated
from .step_kernels import LinearBox, filter_finish, filter_setup, rows_violated, trust_box, trust_region
from .wall_kernels import plane_rows, wall_rows

__all__ = [
    "KERNEL_CHOICES",
    "available",
    "resolve",
    "margins",
    "sparse_columns",
    "grid_pairs",
    "pair_rows",
    "wall_rows",
    "plane_rows",
    "trust_region",
    "LinearBox",
    "filter_setup",
    "trust_box",
    "rows_violated",
    "filter_finish",
    "agent_major_rows",
    "sqp_aggregated",
    "nearest_other",
    "warm_up",
]


def nearest_other(pos, query):
    """Each query agent's nearest other agent: ``maicbf_env._kernels.nearest_other`` (the core's
    kernel; the env's collision metric uses it too)."""
    return core_kernels.nearest_other(pos, query)


_WARM = False


def warm_up() -> None:
    """Compile (or load from the cache) every kernel now, on tiny inputs, so that no timed loop
    pays it; once per process.  A no-op without numba."""
    global _WARM
    if not available() or _WARM:
        return
    S, N, m, d = 2, 3, 3, 3
    pos = np.zeros((N, d * S))
    pos[1, :S] = 1.0
    z = np.zeros((N, S))
    g = np.ones((d, S, m))

    class _M:
        envelope_matrix = np.eye(2, 8)
        disp_env_gain = np.ones((d, 2))
        disp_input_gain = np.ones((d, m))

    for rw in (None, np.ones(3)):
        grid_pairs(np.array([[0.0, 0, 0], [0.1, 0, 0], [5, 5, 0]]), 0.5, rw, 0.2)
    nearest_other(np.array([[0.0, 0, 0], [0.1, 0, 0], [5, 5, 0]]), np.array([0, 2]))
    for predict in (True, False):
        pair_rows(
            np.array([0], np.int64),
            np.array([1], np.int64),
            np.zeros((N, d)),
            np.zeros((N, 8)),
            np.zeros((N, m)),
            np.ones(N),
            np.ones(N),
            _M,
            predict,
            0.1,
            0.0,
            0.0,
            pos,
            z,
            z,
            z - 1,
            np.ones(N),
            g,
            np.zeros(N, bool),
            np.zeros(N, bool),
            np.full(N, np.inf),
        )

    class _T:
        grid = np.array([[0, -1]], np.int64)
        x0 = np.array([[0.5, np.inf]])
        y0 = np.array([[0.5, np.inf]])
        x1 = np.array([[1.0, np.inf]])
        y1 = np.array([[1.0, np.inf]])

    wall_rows(
        np.zeros(N),
        np.zeros(N),
        np.zeros(N, np.int64),
        _T,
        np.ones(N),
        np.ones((N, 2)),
        True,
        0.1,
        0.0,
        0.0,
        pos,
        z,
        z,
        z - 1,
        np.ones(N),
        g,
        np.zeros(N, bool),
        np.zeros(N, bool),
        np.full(N, np.inf),
    )
    for sign in (1.0, -1.0):
        plane_rows(
            np.arange(N, dtype=np.int64),
            pos,
            2,
            1.0,
            sign,
            z,
            z,
            z - 1,
            np.ones(N),
            g,
            0.1,
            0.1,
            np.zeros(N, bool),
            np.full(N, np.inf),
        )
    trust_region(
        np.zeros(1, np.int64), np.zeros(1, np.int64), np.zeros(1), z, z, z, z, z, np.zeros(S), np.array([1.0, 0.0])
    )
    sqp_aggregated(
        np.ones((1, m)),
        np.array([-0.5]),
        np.array([0, 1], np.int64),
        -np.ones((1, m)),
        -np.ones((1, m)),
        np.ones((1, m)),
        np.zeros((1, m)),
        50.0,
        2,
    )
    crow = SimpleNamespace(agent=np.zeros(1, np.int64), normal=np.ones((1, m)), bound=np.zeros(1))
    rows_violated(crow, np.zeros((N, m)), 0.0)
    ones, zN = np.ones((N, m)), np.zeros(N)

    class _B:
        F, E, EA = np.ones((m, 8)), np.ones((2, 8)), np.ones((2, 8))
        bound, index, gain, u_limit = np.ones(2), np.zeros(2, np.int64), np.ones(2), np.ones(m)

    for icbf in (True, False):
        filter_setup(_B, np.zeros((N, 8)), ones, ones, icbf, 0.5)
    L, U, _ = trust_box(-ones, ones, np.ones(N), ones)
    filter_finish(ones, zN > 0, crow, 0.0, L, U, -ones, ones, np.ones(m), ones * 0, ones)
    agent_major_rows(crow, np.array([0], np.int64), N)
    q = 2
    margins(
        np.ones((N, 8)),
        np.ones((N, m)),
        sparse_columns(np.ones((8, d * S + S * q + q))),
        sparse_columns(np.ones((m, S * q + (S - 1) * d))),
        sparse_columns(np.ones((q, d))),
        sparse_columns(np.ones((q, (S - 1) * d))),
        np.ones(S - 1),
        np.ones(S),
        np.ones((d, q)),
        np.ones((d, m)),
        d,
        S,
        q,
    )
    _WARM = True
