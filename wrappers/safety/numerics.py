"""Small dense kernels shared by the filter's modules (same values as the plain numpy expressions)."""

from __future__ import annotations

import numpy as np

# serial_matmul (a @ b in row blocks that OpenBLAS runs on the calling thread): one implementation,
# in the core, since the simulator's dynamics step uses it as well.  The filter's products are thin
# (N x 8 times 8 x 70 and the like): threads gain little, and on shared cores every threaded call
# waits for the other threads' time slices (milliseconds).
from maicbf_env.dynamics import serial_matmul

__all__ = ["serial_matmul", "group_norms", "sum_lanes"]


def group_norms(Z: np.ndarray, d: int) -> np.ndarray:
    """Euclidean norms of consecutive groups of d columns: (M, G*d) -> (M, G); the same sums, in the
    same order, as ``np.sqrt((Z.reshape(M, G, d) ** 2).sum(axis=2))`` without a short-axis reduce."""
    Z2 = Z * Z
    ss = Z2[:, 0::d] + Z2[:, 1::d] if d > 1 else Z2.copy()
    for k in range(2, d):
        ss += Z2[:, k::d]
    return np.sqrt(ss)


def sum_lanes(products: list) -> np.ndarray:
    """Sum of the m arrays ``products`` in two lanes (even and odd terms, added last): the order
    np.einsum uses for a short contraction, so that the solvers' row values agree with the
    filter's einsum check of the same rows."""
    even = products[0]
    for p in products[2::2]:
        even = even + p
    if len(products) == 1:
        return even
    odd = products[1]
    for p in products[3::2]:
        odd = odd + p
    return even + odd
