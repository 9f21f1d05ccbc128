"""The ground height of the prior map on a 2D grid, cached once per run by the classical detectors.

A prior map built from a few passes of a 16/32-beam sensor holds the far ground only as sparse
rings; a later scan's rings land between them, so per-point geometry (nearest-neighbour distance,
voxel occupancy, z-buffers) calls that ground "new". Ground does not move, so the detectors treat a
scan point within ``clearance`` of the map's ground height in its cell as explained by the map.

The height per ``cell`` × ``cell`` column is a low percentile of the map points' z (robust to a
few points below the surface); columns with no map point take the lowest of their 8 neighbours'
heights, once, so a gap between rings is bridged; columns still empty have no ground (NaN).
"""

from __future__ import annotations

import numpy as np

__all__ = ["MapGround"]


class MapGround:
    """Per-column ground height of a point map."""

    def __init__(self, points: np.ndarray, cell: float = 1.0, percentile: float = 10.0) -> None:
        self.cell = float(cell)
        pts = np.asarray(points, dtype=np.float64)
        pts = pts[np.isfinite(pts).all(axis=1)]
        if len(pts) == 0:
            self._lo = np.zeros(2, dtype=np.int64)
            self.height = np.full((1, 1), np.nan, dtype=np.float32)
            return
        ij = np.floor(pts[:, :2] / self.cell).astype(np.int64)
        self._lo = ij.min(axis=0) - 1
        ij -= self._lo
        nx, ny = (ij.max(axis=0) + 2).tolist()
        flat = ij[:, 0] * ny + ij[:, 1]
        order = np.lexsort((pts[:, 2], flat))
        f_sorted = flat[order]
        z_sorted = pts[order, 2]
        starts = np.flatnonzero(np.r_[True, f_sorted[1:] != f_sorted[:-1]])
        counts = np.diff(np.r_[starts, len(f_sorted)])
        pick = starts + np.floor((counts - 1) * percentile / 100.0).astype(np.int64)
        h = np.full(nx * ny, np.nan)
        h[f_sorted[starts]] = z_sorted[pick]
        h = h.reshape(nx, ny)
        # bridge one-column gaps with the lowest neighbour
        pad = np.pad(h, 1, constant_values=np.nan)
        neigh = np.stack(
            [pad[1 + di : 1 + di + nx, 1 + dj : 1 + dj + ny] for di in (-1, 0, 1) for dj in (-1, 0, 1)]
        )
        with np.errstate(all="ignore"):
            import warnings

            with warnings.catch_warnings():
                warnings.simplefilter("ignore", RuntimeWarning)  # all-NaN neighbourhoods stay NaN
                fill = np.nanmin(neigh, axis=0)
        self.height = np.where(np.isnan(h), fill, h).astype(np.float32)

    def at(self, xy: np.ndarray) -> np.ndarray:
        """Ground height under each (x, y) (NaN where the map has no ground there)."""
        ij = np.floor(np.asarray(xy, dtype=np.float64)[:, :2] / self.cell).astype(np.int64) - self._lo
        nx, ny = self.height.shape
        inside = (ij[:, 0] >= 0) & (ij[:, 0] < nx) & (ij[:, 1] >= 0) & (ij[:, 1] < ny)
        out = np.full(len(ij), np.nan, dtype=np.float32)
        out[inside] = self.height[ij[inside, 0], ij[inside, 1]]
        return out

    def near_ground(self, points: np.ndarray, clearance: float) -> np.ndarray:
        """Points (map frame) from 1 m below to ``clearance`` above the ground height of their column."""
        g = self.at(points)
        with np.errstate(invalid="ignore"):
            dz = np.asarray(points)[:, 2] - g
            return np.isfinite(g) & (dz <= clearance) & (dz >= -1.0)
