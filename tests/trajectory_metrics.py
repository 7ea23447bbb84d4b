"""Test helper: the metrics of a recorded trajectory, by feeding ``EpisodeMetrics`` step by step
with flags computed here by brute force (the library has only the online accumulator)."""

from __future__ import annotations

import numpy as np

from maicbf_env.metrics import EpisodeMetrics, MetricConfig, collisions, input_violations
from maicbf_env.worlds import point_box_distance_pairs


def nearest_distance(positions: np.ndarray) -> np.ndarray:
    """(..., N, d) -> (..., N) distance to the nearest other centre (inf for one agent), O(N^2)."""
    p = np.asarray(positions, dtype=float)
    dist = np.linalg.norm(p[..., :, None, :] - p[..., None, :, :], axis=-1)
    n = p.shape[-2]
    dist[..., np.arange(n), np.arange(n)] = np.inf
    return dist.min(axis=-1) if n > 1 else np.full(p.shape[:-1], np.inf)


def wall_distance(xy: np.ndarray, walls: np.ndarray) -> np.ndarray:
    """(..., 2) points, (W, 4) boxes -> (...) distance to the nearest box (0 inside)."""
    return point_box_distance_pairs(np.asarray(xy, dtype=float)[..., None, :], np.asarray(walls, float)).min(axis=-1)


def feed_trajectory(
    positions,
    goals,
    commands,
    limits,
    agent_radius,
    *,
    walls=None,
    dt=0.05,
    reach_tolerance=None,
    config: MetricConfig = MetricConfig(),
) -> dict:
    """positions (T+1, N, d) (positions[0] the start), goals (N, d), commands (T, N, m): step t is
    positions[t-1] -> positions[t] under commands[t-1]; collisions at the start count in step 1."""
    positions = np.asarray(positions, dtype=float)
    goals = np.asarray(goals, dtype=float)
    t1, n, _ = positions.shape
    tol = 2.0 * agent_radius if reach_tolerance is None else reach_tolerance
    nn = nearest_distance(positions)
    wd = None if walls is None or len(walls) == 0 else wall_distance(positions[..., :2], walls)
    col_a, col_w = collisions(nn, np.inf if wd is None else wd, agent_radius)
    col_w = np.broadcast_to(col_w, col_a.shape).copy()
    col_a[1] |= col_a[0]
    col_w[1] |= col_w[0]
    nn[1] = np.fmin(nn[1], nn[0])
    if wd is not None:
        wd[1] = np.fmin(wd[1], wd[0])
    viol = input_violations(np.asarray(commands, float), np.asarray(limits, float), config.input_tolerance)
    reached = np.linalg.norm(positions - goals[None], axis=-1) <= tol
    speed = np.linalg.norm(np.diff(positions, axis=0), axis=-1) / dt
    acc = EpisodeMetrics(n, config)
    for t in range(1, t1):
        acc.update(
            collided_agent=col_a[t],
            collided_wall=col_w[t],
            input_violation=viol[t - 1],
            reached=reached[t],
            speed=speed[t - 1],
            min_agent_distance=nn[t],
            min_wall_distance=None if wd is None else wd[t],
        )
    return acc.summary()
