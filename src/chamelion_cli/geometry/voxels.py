"""Voxel grids on point arrays: integer voxel coordinates, packed int64 keys, per-voxel reductions."""

from __future__ import annotations

import numpy as np

__all__ = [
    "KeyRangeError",
    "VoxelGrid",
    "VoxelIndex",
    "lookup_keys",
    "pack_keys",
    "packable",
    "packable_extent",
    "unpack_keys",
    "voxel_coords",
    "voxelize",
]

# 21 bits per axis: +-1,048,575 voxels, i.e. +-104 km at 0.1 m. Packed keys sort like (x, y, z).
_BITS = 21
_OFFSET = 1 << (_BITS - 1)
_MASK = (1 << _BITS) - 1


class KeyRangeError(ValueError):
    """Voxel coordinates beyond what :func:`pack_keys` packs (callers say which input was too wide)."""


def packable_extent(voxel: float) -> float:
    """How far from 0 (per axis, metres) points of voxels of edge ``voxel`` still pack."""
    return (_OFFSET - 1) * float(voxel)


def voxel_coords(points: np.ndarray, voxel: float) -> np.ndarray:
    """Integer voxel coordinates (N, 3) int64 of points (floor division by the voxel size)."""
    return np.floor(np.asarray(points, dtype=np.float64) / voxel).astype(np.int64)


def pack_keys(coords: np.ndarray) -> np.ndarray:
    """Pack (N, 3) int64 voxel coordinates into one int64 key each; raises if out of range."""
    c = np.asarray(coords, dtype=np.int64) + _OFFSET
    if c.size and (c.min() < 0 or c.max() > _MASK):
        raise KeyRangeError("voxel coordinates exceed the packable range (+-2^20 voxels per axis)")
    return (c[:, 0] << (2 * _BITS)) | (c[:, 1] << _BITS) | c[:, 2]


def packable(coords: np.ndarray) -> np.ndarray:
    """(N,) bool: which rows of (N, 3) voxel coordinates :func:`pack_keys` can pack."""
    c = np.asarray(coords, dtype=np.int64) + _OFFSET
    return np.all((c >= 0) & (c <= _MASK), axis=1)


def lookup_keys(sorted_keys: np.ndarray, keys: np.ndarray) -> np.ndarray:
    """Index of each of ``keys`` in the sorted unique ``sorted_keys`` (-1 where absent)."""
    if sorted_keys.size == 0:
        return np.full(np.shape(keys), -1, dtype=np.int64)
    pos = np.minimum(np.searchsorted(sorted_keys, keys), sorted_keys.size - 1)
    return np.where(sorted_keys[pos] == keys, pos, -1)


def unpack_keys(keys: np.ndarray) -> np.ndarray:
    """Inverse of :func:`pack_keys`."""
    k = np.asarray(keys, dtype=np.int64)
    out = np.empty((k.shape[0], 3), dtype=np.int64)
    out[:, 0] = (k >> (2 * _BITS)) & _MASK
    out[:, 1] = (k >> _BITS) & _MASK
    out[:, 2] = k & _MASK
    return out - _OFFSET


class VoxelGrid:
    """The occupied voxels of a point set and the point -> voxel index.

    ``keys`` are sorted unique packed keys; ``inverse[i]`` is the voxel of point ``i``;
    ``counts`` the points per voxel.
    """

    def __init__(self, points: np.ndarray, voxel: float) -> None:
        self.voxel = float(voxel)
        keys = pack_keys(voxel_coords(points, voxel))
        self.keys, self.inverse, self.counts = np.unique(keys, return_inverse=True, return_counts=True)
        self.inverse = self.inverse.reshape(-1)

    def __len__(self) -> int:
        return int(self.keys.shape[0])

    def coords(self) -> np.ndarray:
        """Integer coordinates (V, 3) of the occupied voxels."""
        return unpack_keys(self.keys)

    def centroids(self, points: np.ndarray) -> np.ndarray:
        """Mean of the points in each voxel, (V, 3) float64."""
        out = np.zeros((len(self), 3))
        for axis in range(3):
            out[:, axis] = np.bincount(self.inverse, weights=points[:, axis], minlength=len(self))
        return out / self.counts[:, None]

    def lookup(self, keys: np.ndarray) -> np.ndarray:
        """Index of each query key in this grid, -1 where the voxel is empty."""
        pos = np.searchsorted(self.keys, keys)
        pos = np.minimum(pos, max(len(self) - 1, 0))
        hit = (self.keys[pos] == keys) if len(self) else np.zeros(len(keys), bool)
        return np.where(hit, pos, -1)


def voxelize(points: np.ndarray, voxel: float) -> tuple[np.ndarray, np.ndarray]:
    """Centroid per occupied voxel and the point count per voxel (one point per voxel)."""
    grid = VoxelGrid(points, voxel)
    return grid.centroids(points), grid.counts


class VoxelIndex:
    """A growable map from packed voxel keys to dense ids ``0..n-1`` that never change.

    Each :meth:`insert` gives its new keys the next ids, in key order.

    For streaming accumulation: per-voxel data lives in append-only arrays indexed by id, and only
    this index is sorted. New keys go to a small sorted "delta" index that is merged into the main
    one when it grows past a fraction of it, so a scan costs O(n log V) plus amortised O(n) moves
    instead of re-sorting the whole map every scan.
    """

    def __init__(self) -> None:
        self._keys = np.zeros(0, np.int64)  # main index: sorted keys and their ids
        self._ids = np.zeros(0, np.int64)
        self._dkeys = np.zeros(0, np.int64)  # delta index: sorted, disjoint from the main one
        self._dids = np.zeros(0, np.int64)
        self.size = 0

    def __len__(self) -> int:
        return self.size

    @staticmethod
    def _find(keys: np.ndarray, ids: np.ndarray, query: np.ndarray) -> np.ndarray:
        if len(keys) == 0:
            return np.full(len(query), -1, np.int64)
        pos = np.minimum(np.searchsorted(keys, query), len(keys) - 1)
        return np.where(keys[pos] == query, ids[pos], -1)

    def lookup(self, keys: np.ndarray) -> np.ndarray:
        """Id of each key, -1 where the key was never inserted."""
        q = np.asarray(keys, dtype=np.int64)
        out = self._find(self._keys, self._ids, q)
        miss = out < 0
        if miss.any() and len(self._dkeys):
            out[miss] = self._find(self._dkeys, self._dids, q[miss])
        return out

    def insert(self, keys: np.ndarray) -> np.ndarray:
        """Id of each key (duplicates allowed), giving fresh ids to keys not seen before."""
        q = np.asarray(keys, dtype=np.int64)
        uniq, inverse = np.unique(q, return_inverse=True)
        ids = self.lookup(uniq)
        new = ids < 0
        n_new = int(new.sum())
        if n_new:
            fresh = np.arange(self.size, self.size + n_new, dtype=np.int64)
            ids[new] = fresh
            self.size += n_new
            new_keys = uniq[new]  # sorted, since uniq is
            pos = np.searchsorted(self._dkeys, new_keys)
            self._dkeys = np.insert(self._dkeys, pos, new_keys)
            self._dids = np.insert(self._dids, pos, fresh)
            if len(self._dkeys) > max(65536, len(self._keys) // 8):
                self._merge()
        return ids[inverse.reshape(-1)]

    def _merge(self) -> None:
        pos = np.searchsorted(self._keys, self._dkeys)
        self._keys = np.insert(self._keys, pos, self._dkeys)
        self._ids = np.insert(self._ids, pos, self._dids)
        self._dkeys = np.zeros(0, np.int64)
        self._dids = np.zeros(0, np.int64)

    def keys_by_id(self) -> np.ndarray:
        """The key of every id, (size,) int64."""
        out = np.empty(self.size, np.int64)
        out[self._ids] = self._keys
        out[self._dids] = self._dkeys
        return out
