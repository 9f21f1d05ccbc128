"""The ground height of the prior map on a 2D grid, cached once per run by the classical detectors.

A prior map built from a few passes of a 16/32-beam sensor holds the far ground only as sparse
rings; a later scan's rings land between them, so per-point geometry (nearest-neighbour distance,
voxel occupancy, z-buffers) calls that ground "new". Ground does not move, so the detectors treat a
scan point within ``clearance`` of the map's ground height in its cell as explained by the map.

The height per ``cell`` × ``cell`` column is a low percentile of the map points' z (robust to a
few points below the surface); columns with no map point take the lowest of their 8 neighbours'
heights, once, so a gap between rings is bridged; columns still empty have no ground (NaN).

Only the columns that have a height are stored (sorted column keys), so memory follows the map's
points, not its extent; a map whose columns fit a small dense grid also gets that grid, for
lookups by index.
"""

from __future__ import annotations

import numpy as np

from chamelion_cli.errors import InputError

__all__ = ["MapGround"]

# A column's key is (column x) << 32 | (column y), both counted from below the map's lowest column.
_Y_BITS = 32
_MAX_COLUMNS = 1 << 31
# Up to this many columns in the map's bounding box, heights are also kept as a dense grid
# (float32: 16 MiB at the limit, a 2 km square at 1 m).
_DENSE_COLUMNS = 1 << 22
_NEIGHBOURS = [(di, dj) for di in (-1, 0, 1) for dj in (-1, 0, 1) if (di, dj) != (0, 0)]


class MapGround:
    """Per-column ground height of a point map."""

    def __init__(self, points: np.ndarray, cell: float = 1.0, percentile: float = 10.0) -> None:
        self.cell = float(cell)
        pts = np.asarray(points, dtype=np.float64)
        pts = pts[np.isfinite(pts).all(axis=1)]
        self._keys = np.zeros(0, dtype=np.int64)
        self._heights = np.zeros(0, dtype=np.float32)
        self._lo = np.zeros(2, dtype=np.int64)
        self._shape = (0, 0)
        self.height: np.ndarray | None = None  # the dense grid, where the map is small enough
        if len(pts) == 0:
            return
        cells = np.floor(pts[:, :2] / self.cell)
        lo, hi = cells.min(axis=0) - 1, cells.max(axis=0) + 1  # one empty column around the map
        if np.any(hi - lo >= _MAX_COLUMNS):
            span = float(np.max((hi - lo - 1) * self.cell))
            raise InputError(f"the prior map spans {span:.3g} m, more than {_MAX_COLUMNS:,} ground cells")
        self._lo = lo.astype(np.int64)
        ij = (cells - lo).astype(np.int64)
        flat = (ij[:, 0] << _Y_BITS) | ij[:, 1]
        order = np.lexsort((pts[:, 2], flat))
        f_sorted = flat[order]
        z_sorted = pts[order, 2]
        starts = np.flatnonzero(np.r_[True, f_sorted[1:] != f_sorted[:-1]])
        counts = np.diff(np.r_[starts, len(f_sorted)])
        pick = starts + np.floor((counts - 1) * percentile / 100.0).astype(np.int64)
        own_keys, own_z = f_sorted[starts], z_sorted[pick]
        # bridge one-column gaps: an empty column next to columns with a height takes the lowest
        own_ij = np.c_[own_keys >> _Y_BITS, own_keys & ((1 << _Y_BITS) - 1)]
        near = np.concatenate(
            [((own_ij[:, 0] + di) << _Y_BITS) | (own_ij[:, 1] + dj) for di, dj in _NEIGHBOURS]
        )
        near_z = np.tile(own_z, len(_NEIGHBOURS))
        empty = np.searchsorted(own_keys, near)
        empty = own_keys[np.minimum(empty, len(own_keys) - 1)] != near
        near, near_z = near[empty], near_z[empty]
        order = np.lexsort((near_z, near))
        near, near_z = near[order], near_z[order]
        first = np.r_[True, near[1:] != near[:-1]]
        keys = np.concatenate([own_keys, near[first]])
        heights = np.concatenate([own_z, near_z[first]])
        order = np.argsort(keys)
        self._keys = keys[order]
        self._heights = heights[order].astype(np.float32)
        self._shape = (int(hi[0] - lo[0]) + 1, int(hi[1] - lo[1]) + 1)
        nx, ny = self._shape
        if nx * ny <= _DENSE_COLUMNS:
            grid = np.full((nx, ny), np.nan, dtype=np.float32)
            grid[self._keys >> _Y_BITS, self._keys & ((1 << _Y_BITS) - 1)] = self._heights
            self.height = grid

    def at(self, xy: np.ndarray) -> np.ndarray:
        """Ground height under each (x, y) (NaN where the map has no ground there)."""
        with np.errstate(invalid="ignore"):
            cells = np.floor(np.asarray(xy, dtype=np.float64)[:, :2] / self.cell) - self._lo
        nx, ny = self._shape
        inside = (cells[:, 0] >= 0) & (cells[:, 0] < nx) & (cells[:, 1] >= 0) & (cells[:, 1] < ny)
        out = np.full(len(cells), np.nan, dtype=np.float32)
        ij = cells[inside].astype(np.int64)
        if self.height is not None:
            out[inside] = self.height[ij[:, 0], ij[:, 1]]
        elif len(self._keys):
            keys = (ij[:, 0] << _Y_BITS) | ij[:, 1]
            pos = np.minimum(np.searchsorted(self._keys, keys), len(self._keys) - 1)
            out[inside] = np.where(self._keys[pos] == keys, self._heights[pos], np.float32(np.nan))
        return out

    def near_ground(self, points: np.ndarray, clearance: float) -> np.ndarray:
        """Points (map frame) from 1 m below to ``clearance`` above the ground height of their column."""
        g = self.at(points)
        with np.errstate(invalid="ignore"):
            dz = np.asarray(points)[:, 2] - g
            return np.isfinite(g) & (dz <= clearance) & (dz >= -1.0)
