"""The env kernels' lazy jit: numba is imported, and a kernel compiled (or loaded from numba's disk
cache), on the kernel's first call, not on ``import maicbf_env``."""

from __future__ import annotations

import importlib.util

__all__ = ["AVAILABLE", "lazy_jit"]

AVAILABLE = importlib.util.find_spec("numba") is not None
_compiled: dict = {}


def lazy_jit(fn):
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
