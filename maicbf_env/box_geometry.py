"""Point-box geometry in the xy plane: walls are axis-aligned boxes ``[xmin, ymin, xmax, ymax]``.

``interval_gap`` is the one expression of every point-box and cell-box distance (the worlds' wall
index, the metrics and the safety filter all go through it or ``point_box_distance_pairs``).
"""

from __future__ import annotations

import numpy as np

__all__ = ["point_box_closest", "interval_gap", "point_box_distance_pairs", "box_dist2"]


def point_box_closest(points: np.ndarray, boxes: np.ndarray) -> np.ndarray:
    """Closest point of each box to each point; points (..., 2), boxes (..., 4) broadcast."""
    return np.stack(
        (np.clip(points[..., 0], boxes[..., 0], boxes[..., 2]), np.clip(points[..., 1], boxes[..., 1], boxes[..., 3])),
        axis=-1,
    )


def interval_gap(lo, hi, box_lo, box_hi) -> np.ndarray:
    """Gap between the intervals [lo, hi] and [box_lo, box_hi] (0 where they overlap), elementwise:
    ``max(box_lo - hi, lo - box_hi, 0)``; a point is the interval lo = hi.  The one expression of
    every point-box and cell-box distance here (and in the metrics and the safety filter)."""
    gap = np.asarray(box_lo - hi)
    np.maximum(gap, lo - box_hi, out=gap)
    np.maximum(gap, 0.0, out=gap)
    return gap


def point_box_distance_pairs(points: np.ndarray, boxes: np.ndarray) -> np.ndarray:
    """Distance from points (..., 2) to boxes (..., 4), elementwise with broadcasting (0 inside)."""
    px, py = points[..., 0], points[..., 1]
    return np.hypot(
        interval_gap(px, px, boxes[..., 0], boxes[..., 2]), interval_gap(py, py, boxes[..., 1], boxes[..., 3])
    )


def box_dist2(x0, x1, y0, y1, px, py):
    """Per-axis gaps and squared distance from points (px, py) to boxes [x0, x1] x [y0, y1]."""
    dx = interval_gap(px, px, x0, x1)
    dy = interval_gap(py, py, y0, y1)
    d2 = dx * dx
    d2 += dy * dy
    return dx, dy, d2
