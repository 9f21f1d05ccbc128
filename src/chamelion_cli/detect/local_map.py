"""A spatial index over the prior map so that cropping it around the sensor costs little.

The map points are bucketed once into square ``cell`` × ``cell`` columns (x, y) and stored sorted
by (cell x, cell y). Cells of one x column with consecutive y are then one contiguous slice, so a
crop of radius R gathers about 2R/cell slices (two binary searches each, no per-point search) and
filters only the points of the cells the disc touches by exact horizontal distance and height
window. Nothing is sized by the map's extent: memory is per point, whatever the coordinates.

Why not a k-d tree ball query: a 50 m ball returns ~10^5 to 10^6 indices per frame; pykdtree has no
ball query and scipy's ``query_ball_point`` builds Python lists, slower per crop, and
brute force grows with the map (docs/benchmarks.md, "Map crop").
"""

from __future__ import annotations

import numpy as np

from chamelion_cli.errors import InputError

__all__ = ["LocalMapIndex"]

# A column's key is (cell x) << 32 | (cell y), both counted from the map's lowest cell: a map may
# span up to 2^31 cells per axis (10^7 km at 5 m), far beyond any sane map.
_Y_BITS = 32
_MAX_CELLS = 1 << 31


class LocalMapIndex:
    """Column-bucketed prior map; :meth:`crop` returns the indices of the points around a position."""

    def __init__(self, points: np.ndarray, cell: float = 5.0) -> None:
        if cell <= 0:
            raise ValueError("cell size must be positive")
        pts = np.asarray(points, dtype=np.float32)
        self.cell = float(cell)
        self.num_points = int(pts.shape[0])
        if self.num_points == 0:
            self._order = np.zeros(0, dtype=np.int64)
            self._sorted = np.zeros((0, 3), dtype=np.float32)
            self._keys = np.zeros(0, dtype=np.int64)
            self._lo = np.zeros(2, dtype=np.int64)
            return
        cells = np.floor(pts[:, :2].astype(np.float64) / self.cell)
        if not np.isfinite(cells).all():
            raise InputError("the prior-map index needs finite map points")
        lo, hi = cells.min(axis=0), cells.max(axis=0)
        if np.any(hi - lo >= _MAX_CELLS):
            span = float(np.max((hi - lo + 1) * self.cell))
            raise InputError(
                f"the prior map spans {span:.3g} m, more than {_MAX_CELLS:,} cells of {cell:g} m"
            )
        ij = (cells - lo).astype(np.int64)
        self._lo = lo.astype(np.int64)
        nx, ny = (ij.max(axis=0) + 1).tolist()
        flat = (ij[:, 0] << _Y_BITS) | ij[:, 1]  # sorts like (cell x, cell y)
        self._order = np.argsort(flat, kind="stable")
        self._sorted = np.ascontiguousarray(pts[self._order])
        self._keys = flat[self._order]
        self._nx, self._ny = nx, ny
        self.bounds_min = pts.min(axis=0)
        self.bounds_max = pts.max(axis=0)

    def crop(
        self, center: np.ndarray, radius: float, z_min: float = -np.inf, z_max: float = np.inf
    ) -> np.ndarray:
        """Indices (unique, int64) of the map points within horizontal ``radius`` of ``center`` and
        with ``center.z + z_min <= z <= center.z + z_max``."""
        return self.crop_points(center, radius, z_min, z_max)[0]

    def crop_points(
        self, center: np.ndarray, radius: float, z_min: float = -np.inf, z_max: float = np.inf
    ) -> tuple[np.ndarray, np.ndarray]:
        """Like :meth:`crop`, also returning the cropped points (K, 3) float32 (saves a gather)."""
        empty = (np.zeros(0, dtype=np.int64), np.zeros((0, 3), dtype=np.float32))
        if self.num_points == 0:
            return empty
        c = np.asarray(center, dtype=np.float64)
        i0 = int(np.floor((c[0] - radius) / self.cell)) - self._lo[0]
        i1 = int(np.floor((c[0] + radius) / self.cell)) - self._lo[0]
        j0 = int(np.floor((c[1] - radius) / self.cell)) - self._lo[1]
        j1 = int(np.floor((c[1] + radius) / self.cell)) - self._lo[1]
        i0, i1 = max(i0, 0), min(i1, self._nx - 1)
        j0, j1 = max(j0, 0), min(j1, self._ny - 1)
        if i0 > i1 or j0 > j1:
            return empty
        columns = []
        for i in range(i0, i1 + 1):
            # narrow the y range of this column to the chord of the disc
            x_lo = (i + self._lo[0]) * self.cell
            dx = max(x_lo - c[0], 0.0, c[0] - (x_lo + self.cell))
            if dx > radius:
                continue
            half = np.sqrt(radius * radius - dx * dx)
            ja = max(j0, int(np.floor((c[1] - half) / self.cell)) - self._lo[1])
            jb = min(j1, int(np.floor((c[1] + half) / self.cell)) - self._lo[1])
            if ja <= jb:
                columns.append(((i << _Y_BITS) | ja, (i << _Y_BITS) | jb))
        if not columns:
            return empty
        # first sorted position of each column's first cell, and one past its last cell
        bounds = np.asarray(columns, dtype=np.int64)
        starts = np.searchsorted(self._keys, bounds[:, 0], side="left")
        ends = np.searchsorted(self._keys, bounds[:, 1], side="right")
        slices = [(int(a), int(b)) for a, b in zip(starts, ends, strict=True) if b > a]
        if not slices:
            return empty
        # contiguous copies of whole column slices (memcpy), then one exact test on the candidates
        idx = np.concatenate([self._order[a:b] for a, b in slices])
        p = np.concatenate([self._sorted[a:b] for a, b in slices])
        dx = p[:, 0] - np.float32(c[0])
        dy = p[:, 1] - np.float32(c[1])
        keep = dx * dx + dy * dy <= np.float32(radius * radius)
        if np.isfinite(z_min) or np.isfinite(z_max):
            dz = p[:, 2] - np.float32(c[2])
            keep &= (dz >= z_min) & (dz <= z_max)
        if keep.all():
            return idx, p
        return idx[keep], p[keep]
