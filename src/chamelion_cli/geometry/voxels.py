"""Voxel grids on point arrays: integer voxel coordinates, packed int64 keys, per-voxel reductions."""

from __future__ import annotations

import numpy as np

__all__ = ["VoxelGrid", "pack_keys", "unpack_keys", "voxel_coords", "voxelize"]

# 21 bits per axis: +-1,048,575 voxels, i.e. +-104 km at 0.1 m. Packed keys sort like (x, y, z).
_BITS = 21
_OFFSET = 1 << (_BITS - 1)
_MASK = (1 << _BITS) - 1


def voxel_coords(points: np.ndarray, voxel: float) -> np.ndarray:
    """Integer voxel coordinates (N, 3) int64 of points (floor division by the voxel size)."""
    return np.floor(np.asarray(points, dtype=np.float64) / voxel).astype(np.int64)


def pack_keys(coords: np.ndarray) -> np.ndarray:
    """Pack (N, 3) int64 voxel coordinates into one int64 key each; raises if out of range."""
    c = np.asarray(coords, dtype=np.int64) + _OFFSET
    if c.size and (c.min() < 0 or c.max() > _MASK):
        raise ValueError("voxel coordinates exceed the packable range (+-2^20 voxels per axis)")
    return (c[:, 0] << (2 * _BITS)) | (c[:, 1] << _BITS) | c[:, 2]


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
