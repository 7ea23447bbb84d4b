"""The per-row rules of a step, one implementation shared by ``Swarm``, ``VectorSwarm`` and the
filter wrappers: the action Box rule, the arena clamp, each agent's goal distance and speed, and the
first bad row of a malformed action batch (for its error message).
"""

from __future__ import annotations

import numpy as np

__all__ = ["box_rule", "contain", "goal_distance_and_speed", "first_bad_row"]


def first_bad_row(actions, m: int):
    """Index of the first row that is not a numeric length-m vector (for error messages)."""
    try:
        for i, row in enumerate(actions):
            try:
                if np.asarray(row, dtype=float).shape != (m,):
                    return i
            except (ValueError, TypeError):
                return i
    except TypeError:
        return None
    return None


def box_rule(u: np.ndarray, lo: np.ndarray, hi: np.ndarray, out_of_box: str, who=None):
    """The env's action Box rule on (rows, m) commands: (the commands clipped to the Box, the rows
    that were outside it).  Judged against the Box's own float32 bounds, so a command exactly at the
    Box edge (where SB3 clips to) is inside; the applied command is clipped to the exact float64
    bounds.  ``out_of_box="error"`` refuses a command outside, naming its row (``who(i)``)."""
    clipped = ((u < lo.astype(np.float32)) | (u > hi.astype(np.float32))).any(axis=1)
    if clipped.any() and out_of_box == "error":
        i = int(np.argmax(clipped))
        name = who(i) if who is not None else f"agent_{i}"
        raise ValueError(
            f"action for {name} {u[i]} is outside the action space [{lo}, {hi}] "
            f"(out_of_box='error'; 'clip' clips to the Box)"
        )
    return np.clip(u, lo, hi), clipped


def contain(state: np.ndarray, model, lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    """Flag the rows of ``state`` outside the arena [lo, hi] and put them back on its boundary with
    the outward velocity zeroed (in place).  The clamp cannot touch the safety argument: in xy,
    reaching it means crossing a boundary wall first, and the safety filter keeps every agent centre
    within [r, arena_height - r] in altitude (floor and ceiling rows), so a filtered agent is never
    clamped; it stops unfiltered agents from leaving the arena."""
    pos = state[:, model.pos_idx]
    below, above = pos < lo, pos > hi
    outside = (below | above).any(axis=1)
    if outside.any():
        pi, vi = model.pos_idx, model.vel_idx
        rows = np.flatnonzero(outside)
        sub = state[rows]
        vel = sub[:, vi]
        vel[(below[rows] & (vel < 0)) | (above[rows] & (vel > 0))] = 0.0
        sub[:, vi] = vel
        sub[:, pi] = np.clip(sub[:, pi], lo, hi)
        state[rows] = sub
    return outside


def goal_distance_and_speed(state: np.ndarray, goals: np.ndarray, model) -> tuple[np.ndarray, np.ndarray]:
    """Each row's distance to its goal and its speed; == np.linalg.norm(axis=1) bit for bit (numpy
    sums 2 or 3 squares in order)."""
    pi, vi = model.pos_idx, model.vel_idx
    if len(pi) > 3:
        return np.linalg.norm(state[:, pi] - goals, axis=1), np.linalg.norm(state[:, vi], axis=1)
    e = state[:, pi[0]] - goals[:, 0]
    acc = e * e
    v = state[:, vi[0]]
    sp = v * v
    for j in range(1, len(pi)):
        e = state[:, pi[j]] - goals[:, j]
        acc += e * e
        v = state[:, vi[j]]
        sp += v * v
    return np.sqrt(acc), np.sqrt(sp)
