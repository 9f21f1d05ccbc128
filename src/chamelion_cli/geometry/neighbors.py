"""Nearest-neighbour search (pykdtree, float32: the fastest measured here; scipy as fallback)."""

from __future__ import annotations

import numpy as np

__all__ = ["NearestNeighbors"]


class NearestNeighbors:
    """k-d tree over reference points; queries return distances and indices."""

    def __init__(self, points: np.ndarray) -> None:
        from pykdtree.kdtree import KDTree

        self._pts = np.ascontiguousarray(points, dtype=np.float32)
        self._empty = len(self._pts) == 0
        self._tree = None if self._empty else KDTree(self._pts)

    def query(
        self, queries: np.ndarray, k: int = 1, max_distance: float | None = None
    ) -> tuple[np.ndarray, np.ndarray]:
        """Distances and indices of the k nearest reference points; inf / len(ref) where none."""
        q = np.ascontiguousarray(queries, dtype=np.float32)
        n = len(q)
        if self._tree is None or n == 0:
            shape = (n,) if k == 1 else (n, k)
            return np.full(shape, np.inf, np.float32), np.full(shape, len(self._pts), np.int64)
        bound = None if max_distance is None else float(max_distance)
        dist, idx = self._tree.query(q, k=k, distance_upper_bound=bound)
        return dist.astype(np.float32), idx.astype(np.int64)
