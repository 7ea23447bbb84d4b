"""The switch between the filter's compiled (numba) kernels and its numpy code, and the kernels' jit.

``FilterConfig(kernels="auto" | "numba" | "numpy")``; "auto" uses numba when it imports and the
environment variable ``MAICBF_KERNELS`` is not ``numpy``.  The kernels run on the calling thread (no
``parallel=True``: the machine's cores are shared, and a serial loop is deterministic).  They are
compiled on first use and cached on disk (``cache=True``), so only the first process after an
install pays the compile (a few seconds).
"""

from __future__ import annotations

import os

try:  # numba is a core dependency, but the numpy path must work (and be testable) without it
    import numba as _nb
except ImportError:  # pragma: no cover - exercised only where numba is missing
    _nb = None

__all__ = ["KERNEL_CHOICES", "available", "resolve", "jit", "lanes"]

KERNEL_CHOICES = ("auto", "numba", "numpy")


def available() -> bool:
    return _nb is not None


def resolve(choice: str) -> bool:
    """True when the compiled kernels are to be used for ``FilterConfig.kernels == choice``."""
    if choice == "numpy":
        return False
    if choice == "numba":
        if _nb is None:
            raise ValueError("FilterConfig(kernels='numba'): numba is not installed (pip install numba)")
        return True
    return _nb is not None and os.environ.get("MAICBF_KERNELS", "").strip().lower() != "numpy"


def jit(fn):
    """``fn`` compiled by numba (cached on disk); ``fn`` itself without numba."""
    if _nb is None:
        return fn
    # error_model="numpy": x / 0 gives inf/nan as in numpy (the projection relies on it), no exception
    return _nb.njit(cache=True, nogil=True, error_model="numpy")(fn)


@jit
def lanes(v):
    """Sum of v's entries in two lanes (even and odd terms, added last): ``numerics.sum_lanes``."""
    ev = v[0]
    for k in range(2, len(v), 2):
        ev = ev + v[k]
    if len(v) == 1:
        return ev
    od = v[1]
    for k in range(3, len(v), 2):
        od = od + v[k]
    return ev + od
