"""Spherical range images: project points seen from a sensor onto an (elevation, azimuth) grid.

A :class:`RangeImage` is a min-range z-buffer: each pixel keeps the nearest return that falls in
it (and that point's index), empty pixels hold ``inf``. It is what the visibility and occupancy
detectors compare along rays, and what occlusion-aware augmentation uses to decide what a sensor
would have seen.

Conventions: points are in the sensor frame; azimuth ``atan2(y, x)`` in [-180°, 180°) maps to
columns left to right (column 0 at -180°, wrapping), elevation ``atan2(z, hypot(x, y))`` maps to
rows top to bottom (row 0 at ``v_max_deg``).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = ["MAX_PIXELS", "RangeImage", "RangeImageSpec", "project", "spherical"]

# Pixels a range image may have: 0.05 degrees (finer than any spinning LiDAR's beam spacing) over
# the whole sphere is 2.6e7; a finer grid would cost gigabytes per scan, so it is refused.
MAX_PIXELS = 1 << 25


@dataclass(frozen=True)
class RangeImageSpec:
    """Grid of a range image: angular resolution, vertical field of view and usable range."""

    h_res_deg: float = 0.4
    v_res_deg: float = 0.4
    v_min_deg: float = -30.0
    v_max_deg: float = 30.0
    min_range: float = 0.0
    max_range: float = float("inf")

    def __post_init__(self) -> None:
        if not (self.h_res_deg > 0 and self.v_res_deg > 0):
            raise ValueError("range image resolutions must be positive")
        if not self.v_max_deg > self.v_min_deg:
            raise ValueError("v_max_deg must be above v_min_deg")
        pixels = float(np.ceil(360.0 / self.h_res_deg)) * float(
            np.ceil((self.v_max_deg - self.v_min_deg) / self.v_res_deg)
        )
        if not pixels <= MAX_PIXELS:  # also catches an infinite field of view
            raise ValueError(
                f"a range image of {self.h_res_deg:g} x {self.v_res_deg:g} degrees over "
                f"{self.v_min_deg:g}..{self.v_max_deg:g} degrees has {pixels:.3g} pixels, more than "
                f"{MAX_PIXELS:,} (use coarser resolutions)"
            )

    @property
    def width(self) -> int:
        """Number of columns (covers the full 360° of azimuth)."""
        return int(np.ceil(360.0 / self.h_res_deg))

    @property
    def height(self) -> int:
        """Number of rows (covers [v_min_deg, v_max_deg])."""
        return int(np.ceil((self.v_max_deg - self.v_min_deg) / self.v_res_deg))

    @classmethod
    def fit(
        cls,
        points: np.ndarray,
        h_res_deg: float = 0.4,
        v_res_deg: float = 0.4,
        margin_deg: float = 0.5,
        min_range: float = 0.0,
        max_range: float = float("inf"),
    ) -> RangeImageSpec:
        """A spec whose vertical field of view spans the elevations of ``points`` (sensor frame)."""
        pts = np.asarray(points, dtype=np.float64)
        pts = pts[np.isfinite(pts).all(axis=1)]
        if len(pts) == 0:
            return cls(h_res_deg, v_res_deg, min_range=min_range, max_range=max_range)
        _, _, el = spherical(pts)
        lo = float(np.degrees(el.min())) - margin_deg
        hi = float(np.degrees(el.max())) + margin_deg
        return cls(h_res_deg, v_res_deg, max(lo, -90.0), min(hi, 90.0), min_range, max_range)


def spherical(points: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Range, azimuth (rad) and elevation (rad) of sensor-frame points."""
    p = np.asarray(points)
    x, y, z = p[:, 0], p[:, 1], p[:, 2]
    horiz = np.hypot(x, y)
    rng = np.hypot(horiz, z)
    return rng, np.arctan2(y, x), np.arctan2(z, horiz)


def project(
    points: np.ndarray, spec: RangeImageSpec
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Pixel (row, col), range and an ``inside`` mask for each sensor-frame point.

    ``inside`` is false for non-finite points, points outside the vertical field of view and points
    outside [min_range, max_range]; their row/col are clipped into the image and must be ignored.
    """
    rng, az, el = spherical(points)
    az = np.nan_to_num(az, nan=0.0)
    col = np.floor((np.degrees(az) + 180.0) / spec.h_res_deg).astype(np.int64)
    col %= spec.width  # azimuth wraps; also folds +180° exactly onto column 0
    rowf = np.floor((spec.v_max_deg - np.degrees(el)) / spec.v_res_deg)
    with np.errstate(invalid="ignore"):
        inside = (
            np.isfinite(rng)
            & (rowf >= 0)
            & (rowf < spec.height)
            & (rng >= spec.min_range)
            & (rng <= spec.max_range)
        )
    row = np.clip(np.nan_to_num(rowf, nan=0.0), 0, spec.height - 1).astype(np.int64)
    col = np.where(inside, col, 0)
    return row, col, rng, inside


class RangeImage:
    """Min-range z-buffer of a point set: ``ranges`` (H, W) float32 with ``inf`` where empty,
    ``index`` (H, W) int64 of the nearest point per pixel (-1 where empty)."""

    def __init__(self, spec: RangeImageSpec, ranges: np.ndarray, index: np.ndarray) -> None:
        self.spec = spec
        self.ranges = ranges
        self.index = index

    @classmethod
    def from_points(
        cls,
        points: np.ndarray,
        spec: RangeImageSpec,
        valid: np.ndarray | None = None,
        projection: tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray] | None = None,
    ) -> RangeImage:
        """Build the z-buffer of sensor-frame ``points`` (only ``valid`` ones, if given).

        ``projection``: the result of :func:`project` for these points and this spec, if the caller
        already has it (saves the trigonometry).
        """
        row, col, rng, inside = projection if projection is not None else project(points, spec)
        if valid is not None:
            inside = inside & np.asarray(valid, dtype=bool)
        sel = np.flatnonzero(inside)
        flat = row[sel] * spec.width + col[sel]
        r = rng[sel].astype(np.float32)
        ranges = np.full(spec.height * spec.width, np.inf, dtype=np.float32)
        index = np.full(spec.height * spec.width, -1, dtype=np.int64)
        if sel.size:
            # unbuffered min per pixel (fast in numpy >= 1.25), then any point at that range wins
            np.minimum.at(ranges, flat, r)
            win = r == ranges[flat]
            index[flat[win]] = sel[win]
        shape = (spec.height, spec.width)
        return cls(spec, ranges.reshape(shape), index.reshape(shape))

    @classmethod
    def from_flat(cls, spec: RangeImageSpec, flat: np.ndarray, ranges: np.ndarray) -> RangeImage:
        """Z-buffer from flat pixel indices (``row * width + col``; negative = outside) and ranges.

        ``index`` then holds the position in ``flat`` of the nearest point per pixel.
        """
        sel = np.flatnonzero(np.asarray(flat) >= 0)
        f = np.asarray(flat)[sel]
        r = np.asarray(ranges, dtype=np.float32)[sel]
        img = np.full(spec.height * spec.width, np.inf, dtype=np.float32)
        index = np.full(spec.height * spec.width, -1, dtype=np.int64)
        if sel.size:
            np.minimum.at(img, f, r)
            win = r == img[f]
            index[f[win]] = sel[win]
        shape = (spec.height, spec.width)
        return cls(spec, img.reshape(shape), index.reshape(shape))

    @property
    def occupied(self) -> np.ndarray:
        """Boolean (H, W): pixels holding a return."""
        return np.isfinite(self.ranges)

    def window_size(self, h_deg: float, v_deg: float) -> tuple[int, int]:
        """Odd window size (rows, cols) covering ±v_deg × ±h_deg around a pixel."""
        rows = 2 * int(np.ceil(v_deg / self.spec.v_res_deg)) + 1 if v_deg > 0 else 1
        cols = 2 * int(np.ceil(h_deg / self.spec.h_res_deg)) + 1 if h_deg > 0 else 1
        return rows, cols

    def min_filter(self, h_deg: float, v_deg: float) -> np.ndarray:
        """Per pixel, the nearest return within ±v_deg × ±h_deg (``inf`` where the window is empty)."""
        from scipy.ndimage import minimum_filter

        size = self.window_size(h_deg, v_deg)
        if size == (1, 1):
            return self.ranges.copy()
        # azimuth wraps around; rows beyond the field of view count as empty (inf).
        return minimum_filter(self.ranges, size=size, mode=("constant", "wrap"), cval=np.inf)

    def max_filter(self, h_deg: float, v_deg: float) -> np.ndarray:
        """Per pixel, the farthest return within the window, ignoring empty pixels (``-inf`` if none)."""
        from scipy.ndimage import maximum_filter

        img = np.where(self.occupied, self.ranges, -np.inf).astype(np.float32)
        size = self.window_size(h_deg, v_deg)
        if size == (1, 1):
            return img
        return maximum_filter(img, size=size, mode=("constant", "wrap"), cval=-np.inf)

    def count_filter(self, h_deg: float, v_deg: float) -> np.ndarray:
        """Per pixel, the number of occupied pixels within the window."""
        from scipy.ndimage import uniform_filter

        size = self.window_size(h_deg, v_deg)
        occ = self.occupied.astype(np.float32)
        if size == (1, 1):
            return occ.astype(np.int32)
        mean = uniform_filter(occ, size=size, mode=("constant", "wrap"), cval=0.0)
        return np.rint(mean * size[0] * size[1]).astype(np.int32)

    def lookup(self, points: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Project other sensor-frame points onto this grid: (row, col, range, inside)."""
        return project(points, self.spec)
