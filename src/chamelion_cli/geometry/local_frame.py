"""A local frame for georeferenced coordinates: a per-run origin, and the bounds of what is sane.

Prior maps and poses are often in UTM or another projected frame, with offsets of 10^5 to 10^7 m.
float32 spaces such numbers 0.5 m apart at 5·10^6 m, and integer voxel keys pack only ±2^20 voxels
per axis. The stages that compute in float32 or pack voxel keys (``detect``, ``build-map``) first
subtract an origin in float64 (:func:`choose_origin`) and add it back when they write. A map that
is already local keeps the origin 0, so its float32 coordinates and every result stay bit for bit
what they were.

Bounds (each with its physical reason beside it): :data:`MAX_EXTENT` for coordinates relative to
the origin, :data:`MAX_SENSOR_RANGE` for a scan point's range; :func:`within_extent` says which
points respect the first.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike

__all__ = [
    "LOCAL_ENOUGH",
    "MAX_EXTENT",
    "MAX_SENSOR_RANGE",
    "ORIGIN_STEP",
    "choose_origin",
    "is_zero",
    "within_extent",
]

# Coordinates whose centre lies within this of 0 (per axis) are already local: float32 spaces
# numbers below 16384 m at most 2^-10 m (1 mm) apart, a hundredth of the finest voxel used.
LOCAL_ENOUGH = 10_000.0
# Origins are whole multiples of this: readable in run.json, exact in float64 (so subtracting one
# origin and adding another is exact), and two runs over the same area pick the same one.
ORIGIN_STEP = 100.0
# Coordinates farther than this from the origin (per axis) are absurd for one map: float32 spaces
# numbers below 131072 m 2^-7 m (8 mm) apart, and 0.1 m voxel keys (21 bits) reach only ±104 km.
MAX_EXTENT = 100_000.0
# No LiDAR return is farther than this from its sensor: the longest-range automotive and mapping
# sensors reach a few hundred metres; a point beyond is a corrupt value, not a measurement.
MAX_SENSOR_RANGE = 2_000.0

# The median of this many points (a regular subsample) places the origin: exact enough for a
# rounded origin and independent of the map's size.
_MEDIAN_SAMPLE = 1 << 17


def choose_origin(points: np.ndarray) -> np.ndarray:
    """The origin (3,) float64 of a local frame for ``points`` (N, 3), any float type.

    The per-axis median of the finite points (robust to a few absurd ones), rounded to
    :data:`ORIGIN_STEP`; exactly 0 when that median lies within :data:`LOCAL_ENOUGH` of 0 on every
    axis, or when no point is finite.
    """
    pts = np.asarray(points).reshape(-1, 3)
    step = max(1, len(pts) // _MEDIAN_SAMPLE)
    sample = np.asarray(pts[::step], dtype=np.float64)
    sample = sample[np.isfinite(sample).all(axis=1)]
    if len(sample) == 0:
        return np.zeros(3)
    centre = np.median(sample, axis=0)
    if np.all(np.abs(centre) <= LOCAL_ENOUGH):
        return np.zeros(3)
    return np.round(centre / ORIGIN_STEP) * ORIGIN_STEP + 0.0  # + 0.0: no negative zeros


def is_zero(origin: ArrayLike | None) -> bool:
    """Whether ``origin`` is None or (0, 0, 0): then nothing needs shifting."""
    return origin is None or not np.any(np.asarray(origin, dtype=np.float64))


def within_extent(points: np.ndarray, origin: np.ndarray, extent: float = MAX_EXTENT) -> np.ndarray:
    """(N,) bool: the finite points no farther than ``extent`` from ``origin`` on any axis."""
    pts = np.asarray(points).reshape(-1, 3)
    with np.errstate(invalid="ignore", over="ignore"):
        rel = pts.astype(np.float64, copy=False) - np.asarray(origin, dtype=np.float64)
        return np.all(np.abs(rel) <= extent, axis=1)  # NaN compares false: non-finite rows too
