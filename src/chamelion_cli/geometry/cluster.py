"""Euclidean-style clustering of (non-ground) points by connected components of occupied voxels.

Points are binned into (possibly anisotropic) cells; two occupied cells are connected when they
touch (26-neighbourhood), and each connected component is one cluster. Written here rather than
taken from ``travel_seg.ObjectCluster`` because that range-image clusterer needs the sensor's ring
count, horizontal resolution and vertical field of view, which arbitrary input does not tell us;
voxel components need none and cost a few milliseconds per scan.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from chamelion_cli.geometry.voxels import pack_keys

__all__ = ["Cluster", "cluster_points", "describe_clusters"]

# The 13 "forward" neighbour offsets of the 26-neighbourhood: each pair is found once.
_HALF_OFFSETS = np.array(
    [(dx, dy, dz) for dx in (-1, 0, 1) for dy in (-1, 0, 1) for dz in (-1, 0, 1) if (dx, dy, dz) > (0, 0, 0)],
    dtype=np.int64,
)


def cluster_points(
    points: np.ndarray,
    cell: float | tuple[float, float, float] = (0.3, 0.3, 0.5),
    min_points: int = 1,
) -> np.ndarray:
    """Cluster id per point (0..K-1, dense, ordered by first point), -1 for clusters under ``min_points``.

    ``cell`` is the bin size (one value or per axis); points in touching occupied cells share a
    cluster, so the gap that splits two objects is between one and two cells.
    """
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components

    pts = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    n = len(pts)
    if n == 0:
        return np.zeros(0, np.int64)
    size = np.broadcast_to(np.asarray(cell, dtype=np.float64), (3,))
    coords = np.floor(pts / size).astype(np.int64)
    coords -= coords.min(axis=0)  # keep within the packable range whatever the map origin
    keys, inverse = np.unique(pack_keys(coords), return_inverse=True)
    inverse = inverse.reshape(-1)
    cells = coords[np.unique(inverse, return_index=True)[1]]  # coords of each unique key, key order
    v = len(keys)
    rows, cols = [], []
    for off in _HALF_OFFSETS:
        nk = pack_keys(cells + off)
        pos = np.minimum(np.searchsorted(keys, nk), v - 1)
        hit = keys[pos] == nk
        rows.append(np.flatnonzero(hit))
        cols.append(pos[hit])
    r = np.concatenate(rows)
    c = np.concatenate(cols)
    graph = coo_matrix((np.ones(len(r), np.int8), (r, c)), shape=(v, v))
    _, comp = connected_components(graph, directed=False)
    labels = comp[inverse]
    # Dense ids in order of first appearance, and small clusters dropped.
    uniq, first, counts = np.unique(labels, return_index=True, return_counts=True)
    order = np.argsort(first)
    remap = np.full(len(uniq), -1, np.int64)
    big = counts[order] >= min_points
    remap[order[big]] = np.arange(int(big.sum()))
    return remap[np.searchsorted(uniq, labels)]


@dataclass
class Cluster:
    """One cluster of a scan: the indices of its points and its axis-aligned box."""

    indices: np.ndarray
    lo: np.ndarray
    hi: np.ndarray

    @property
    def centre(self) -> np.ndarray:
        """Box centre."""
        return (self.lo + self.hi) / 2

    @property
    def size(self) -> np.ndarray:
        """Box sides (3,)."""
        return self.hi - self.lo


def describe_clusters(points: np.ndarray, labels: np.ndarray) -> list[Cluster]:
    """One :class:`Cluster` per id >= 0 in ``labels``, in id order."""
    pts = np.asarray(points, dtype=np.float64)
    valid = np.flatnonzero(labels >= 0)
    if len(valid) == 0:
        return []
    order = valid[np.argsort(labels[valid], kind="stable")]
    ids = labels[order]
    starts = np.flatnonzero(np.r_[True, ids[1:] != ids[:-1]])
    ends = np.r_[starts[1:], len(order)]
    lo = np.minimum.reduceat(pts[order], starts, axis=0)
    hi = np.maximum.reduceat(pts[order], starts, axis=0)
    return [Cluster(order[s:e], lo[i], hi[i]) for i, (s, e) in enumerate(zip(starts, ends, strict=True))]
