"""The neighbour search of a swarm: each agent's k nearest agents within a radius, from Verlet lists
(built on a grid by a kernel, or with one cKDTree pair query) that are reused while the agents stay
close to where they were built; the tree of the current positions, shared with the safety filter.

``NeighbourSearch`` is a base of ``maicbf_env.swarm.Swarm``: it reads the swarm's ``positions``,
``n``, ``pos_dim`` and ``config`` (``n_neighbors``, ``sensing_radius``, ``area_size``) and keeps its
lists and its latest tree on the swarm.
"""

from __future__ import annotations

import numpy as np
from scipy.spatial import cKDTree

from . import _kernels

__all__ = ["NeighbourSearch"]


class NeighbourSearch:
    """``neighbors()``, ``position_tree()`` and ``cached_position_tree()`` over the swarm's positions."""

    def neighbors(self, k: int | None = None, radius: float | None = None) -> tuple[np.ndarray, np.ndarray]:
        """k nearest agents within radius: (distance (N, k), index (N, k)); inf / N when absent.

        Exactly ``cKDTree(positions).query(positions, k + 1, distance_upper_bound=radius)`` without
        the self column, computed from Verlet lists: each agent lists the agents within
        ``min(radius, d + skin) + skin`` of it (skin = 0.1 radius, d its (k+1)-th nearest distance,
        self included), found with one pair query of the tree, and the lists are reused while no
        agent has moved more than skin / 2 since: they then hold its k + 1 nearest within
        ``radius``.  Distances to the listed agents use cKDTree's own expression (bit for bit);
        rows whose k nearest are not unambiguous (equal distances, a distance within 1e-12 of
        ``radius``) are answered by the tree query itself, as are small swarms, large k or radius,
        and crowds (the lists would be long).
        """
        k = self.config.n_neighbors if k is None else k
        radius = self.config.sensing_radius if radius is None else radius
        pos = self.positions
        N, dpos = self.n, self.pos_dim
        kk = min(k + 1, N)
        # threads pay off only for large swarms (2 cores: ~1.4x at 10k; a loss below ~2k agents)
        workers = 1 if N < 2048 else -1
        tree = None
        skin = 0.1 * radius
        use_lists = (
            N >= 128 and 2 <= kk <= 64 and 0.0 < radius <= 0.25 * self.config.area_size and (np.abs(pos) < 1e100).all()
        )
        cache = self.__dict__.get("_verlet") if use_lists else None
        if cache is not None and cache[0] == (kk, radius) and cache[1].shape == pos.shape:
            disp = pos - cache[1]
            disp *= disp
            if not disp.sum(axis=1).max() < (0.45 * skin) ** 2:
                cache = None
        else:
            cache = None
        built = None
        if use_lists and cache is None and _kernels.enabled():
            # the lists on a grid in one kernel (the same sets as the pair query below; their order
            # within a row only breaks exact ties, and those rows take the tree query); no lists for
            # a crowd: at most 64 agents per (radius + skin)-wide square
            built, crowd = _kernels.verlet_lists(pos, radius + skin, 64)
            use_lists = not crowd
        if use_lists and cache is None and built is None:
            # no lists for a crowd: at most 64 agents per (radius + skin)-wide square
            h = radius + skin
            cid = np.clip(np.floor(pos[:, :2] / h), -1e6, 1e6).astype(np.int64)
            _, occupancy = np.unique(cid[:, 0] * 2000003 + cid[:, 1], return_counts=True)
            use_lists = occupancy.max() <= 64
        if use_lists:
            rebuilt = cache is None
            if rebuilt and built is not None:
                cache = ((kk, radius), pos.copy(), built)
            elif rebuilt:  # (re)build the lists: every pair within radius + skin, and self
                tree = cKDTree(pos)
                pairs = tree.query_pairs(radius + skin, output_type="ndarray")
                src = np.concatenate([pairs[:, 0], pairs[:, 1], np.arange(N)])
                dst = np.concatenate([pairs[:, 1], pairs[:, 0], np.arange(N)])
                order = np.argsort(src.astype(np.uint16) if N <= 65535 else src, kind="stable")
                src, dst = src[order], dst[order]
                cnt = np.bincount(src, minlength=N)
                slot = np.arange(len(src)) - (np.cumsum(cnt) - cnt)[src]
                lst = np.full((int(cnt.max()), N), N, dtype=np.intp)  # (L, N): rows of N agents
                lst[slot, src] = dst
                cache = ((kk, radius), pos.copy(), lst)
            lst = cache[2]
            L = lst.shape[0]
        if use_lists and _kernels.enabled():  # the picks below in one kernel call (same answers)
            d, idx, ok, trimmed = _kernels.neighbour_picks(pos, lst, kk, radius, rebuilt)
            if rebuilt:
                self._verlet = ((kk, radius), cache[1], trimmed)
            if not ok.all():  # ambiguous rows: the tree query itself (per-point results, same tree)
                rows = np.flatnonzero(~ok)
                if tree is None:
                    tree = cKDTree(pos)
                df, jf = tree.query(pos[rows], k=kk, distance_upper_bound=radius, workers=workers)
                d[rows], idx[rows] = df.reshape(len(rows), kk), jf.reshape(len(rows), kk)
        elif use_lists:
            # squared distances to the listed agents, summed in cKDTree's order (index N -> a point
            # 1e150 away: finite keys, so the float sort below never meets a NaN bit pattern)
            ext = np.empty((dpos, N + 1))
            ext[:, :N] = pos.T
            ext[:, N] = 1e150
            d2 = None
            for c in range(dpos):
                t = np.take(ext[c], lst)
                t -= ext[c, :N]
                t *= t
                if d2 is None:
                    d2 = t
                else:
                    d2 += t
            # the kk + 1 nearest: one key per entry, the squared distance with the list row in its
            # lowest mantissa bits (non-negative doubles order like their bit patterns), sorted as
            # doubles along contiguous rows (a full sort of short rows beats a partition)
            S = min(kk + 1, L)
            bits = max(1, (L - 1).bit_length())
            low = np.int64((1 << bits) - 1)
            key = d2.view(np.int64) & ~low
            key |= np.arange(L, dtype=np.int64)[:, None]
            key = np.ascontiguousarray(key.T).view(np.float64)
            key.sort(axis=1)
            if rebuilt:
                # While every agent stays within skin / 2 of here, distances change by < skin: an
                # agent farther than min(radius + skin, d_kk + 2 skin) now (d_kk: the kk-th
                # nearest, self included) can't be among the kk nearest within radius then.
                order = np.ascontiguousarray(key.T).view(np.int64) & low
                order *= N
                order += np.arange(N)
                d2s = np.take(d2, order)  # (L, N), each column sorted
                dkk = d2s[kk - 1] if L >= kk else np.full(N, np.inf)
                thr = np.minimum(radius + skin, np.sqrt(dkk) + 2.0 * skin) * (1.0 + 1e-9)
                keep = d2s <= thr * thr  # a prefix of each column
                width = max(1, int(keep.sum(axis=0).max()))
                trimmed = np.where(keep[:width], np.take(lst, order[:width]), N)
                self._verlet = ((kk, radius), cache[1], trimmed)
            flat = np.ascontiguousarray(key[:, :S].T).view(np.int64) & low  # (S, N) list rows of the picks
            flat *= N
            flat += np.arange(N)
            dsel = np.sqrt(np.take(d2, flat))  # cKDTree's distances of the picks, (S, N)
            isel = np.take(lst, flat)
            lo, hi = radius * (1.0 - 1e-12), radius * (1.0 + 1e-12)
            dl, dr = dsel[:-1], dsel[1:]
            ok = ((dr > dl * (1.0 + 1e-12)) | (dl > hi)).all(axis=0)
            ok &= ~((dsel >= lo) & (dsel <= hi)).any(axis=0)
            m = min(S, kk)
            within = dsel[:m] < radius
            d = np.empty((N, kk))
            idx = np.empty((N, kk), dtype=np.intp)
            np.copyto(d.T[:m], np.where(within, dsel[:m], np.inf))
            np.copyto(idx.T[:m], np.where(within, isel[:m], N))
            if m < kk:
                d[:, m:] = np.inf
                idx[:, m:] = N
            if not ok.all():  # ambiguous rows: the tree query itself (per-point results, same tree)
                rows = np.flatnonzero(~ok)
                if tree is None:
                    tree = cKDTree(pos)
                df, jf = tree.query(pos[rows], k=kk, distance_upper_bound=radius, workers=workers)
                d[rows], idx[rows] = df.reshape(len(rows), kk), jf.reshape(len(rows), kk)
        else:
            tree = cKDTree(pos)
            d, idx = tree.query(pos, k=kk, distance_upper_bound=radius, workers=workers)
            d, idx = d.reshape(self.n, kk), idx.reshape(self.n, kk)
        d, idx = d[:, 1:], idx[:, 1:]  # drop self (distance 0, always first)
        if k + 1 > kk:
            pad = k + 1 - kk
            d = np.concatenate([d, np.full((self.n, pad), np.inf)], 1)
            idx = np.concatenate([idx, np.full((self.n, pad), self.n)], 1)
        if tree is not None:  # the latest tree built (not every call builds one)
            self._kdtree = (pos, tree)
        return d, idx

    def position_tree(self) -> cKDTree:
        """A cKDTree of the current positions: the one the latest neighbour search built when the
        agents have not moved since (the safety filter's pair query then shares it), else a new one."""
        pos = self.positions
        cached = self.__dict__.get("_kdtree")
        if cached is None or cached[0].shape != pos.shape or not np.array_equal(cached[0], pos):
            cached = self._kdtree = (pos, cKDTree(pos))
        return cached[1]

    def cached_position_tree(self) -> cKDTree | None:
        """The tree of the current positions if the latest neighbour search built one (no new
        tree: for callers that can do without, like the safety filter's kernels)."""
        cached = self.__dict__.get("_kdtree")
        if cached is not None and cached[0].shape == self.positions.shape and np.array_equal(cached[0], self.positions):
            return cached[1]
        return None
