"""The filter's backends: what computes each section of a step, chosen once per filter.

``make_backend(FilterConfig.kernels, model, plan)`` gives ``NumbaBackend`` (the compiled kernels) or
``NumpyBackend`` (whole-array numpy); both have the methods of ``FilterBackend`` and give the same
answers to rounding (tests/test_kernels.py).  ``SafetyFilter.filter`` and ``ConstraintBuilder.build``
call them in the algorithm's order and hold no per-path code.
"""

from __future__ import annotations

from typing import Protocol

import numpy as np

from .numba_backend import NumbaBackend
from .numba_support import resolve
from .numpy_backend import NumpyBackend
from .plan import BackupPlan
from .protocols import FilterModel

__all__ = ["FilterBackend", "NumbaBackend", "NumpyBackend", "make_backend"]


class FilterBackend(Protocol):
    """The sections of one filter step (``NumpyBackend`` documents each)."""

    name: str  # "numba" | "numpy"
    compiled: bool  # the compiled kernels

    def command_box(self, x, u_des, u_prev, icbf: bool, alpha: float) -> tuple: ...

    def position_tree(self, x, tree, momentum: bool): ...

    def trust_box(self, L, U, scale, delta_des) -> tuple: ...

    def violated(self, rows, delta, tolerance: float) -> np.ndarray: ...

    def aggregated_sqp(self, rows, agents, n_total, delta_des, L, U, delta, beta, iterations) -> tuple: ...

    def finish(self, delta, brake, rows, tolerance, L, U, lo, hi, u_b_safe, u_des) -> tuple: ...

    def margins(self, x, du_full): ...

    def pair_rows(self, builder, x, pos, du_full, reach, mg, tree, out) -> list: ...

    def wall_rows(self, builder, pos, reach, mg, out) -> list: ...

    def altitude_rows(self, builder, pos, reach, mg, out) -> list: ...

    def trust_region(self, parts: list, mg, N: int) -> tuple: ...


def make_backend(kernels: str, model: FilterModel, plan: BackupPlan) -> FilterBackend:
    """The backend for ``FilterConfig.kernels`` ("auto": numba unless it is missing or
    ``MAICBF_KERNELS=numpy``; "numba" without numba raises ``ValueError``)."""
    return NumbaBackend(model, plan) if resolve(kernels) else NumpyBackend(model, plan)
