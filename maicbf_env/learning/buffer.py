"""A ring buffer of the most recent per-agent samples (numpy), for online training.

    buf = RingBuffer(capacity=20000, obs=(95,), u_nb=(8, 3))
    buf.add(obs=obs_batch, u_nb=u_nb_batch)           # (N, ...) rows of one env step
    batch = buf.sample(512, rng)                      # dict of (512, ...) arrays, uniform over the kept rows

Old rows are overwritten first, so the buffer holds what the current (recent) controller did, as the
paper's online training keeps "temporarily stored" state-input pairs.  Shared by any learner here.
"""

from __future__ import annotations

import numpy as np

__all__ = ["RingBuffer"]


class RingBuffer:
    def __init__(self, capacity: int, dtype=np.float32, **shapes: tuple[int, ...]):
        if not isinstance(capacity, (int, np.integer)) or capacity < 1:
            raise ValueError(f"capacity must be a positive integer, got {capacity!r}")
        if not shapes:
            raise ValueError("RingBuffer needs at least one named field, e.g. obs=(95,)")
        self.capacity = int(capacity)
        self.data = {k: np.zeros((self.capacity, *s), dtype=dtype) for k, s in shapes.items()}
        self.size = 0
        self.pos = 0

    def __len__(self) -> int:
        return self.size

    def add(self, **rows: np.ndarray) -> None:
        if set(rows) != set(self.data):
            raise ValueError(f"RingBuffer.add needs fields {sorted(self.data)}, got {sorted(rows)}")
        n = {len(v) for v in rows.values()}
        if len(n) != 1:
            raise ValueError(f"RingBuffer.add fields have different lengths: {n}")
        n = n.pop()
        if n > self.capacity:  # keep the newest
            rows = {k: v[-self.capacity :] for k, v in rows.items()}
            n = self.capacity
        idx = (self.pos + np.arange(n)) % self.capacity
        for k, v in rows.items():
            if v.shape[1:] != self.data[k].shape[1:]:
                raise ValueError(
                    f"RingBuffer field {k!r} rows have shape {v.shape[1:]}, expected {self.data[k].shape[1:]}"
                )
            self.data[k][idx] = v
        self.pos = int((self.pos + n) % self.capacity)
        self.size = min(self.capacity, self.size + n)

    def sample(self, batch: int, rng: np.random.Generator) -> dict[str, np.ndarray]:
        if self.size == 0:
            raise ValueError("RingBuffer.sample on an empty buffer")
        idx = rng.integers(0, self.size, batch)
        return {k: v[idx] for k, v in self.data.items()}
