"""Ground segmentation of single scans: TRAVEL (pip ``travel-seg``) or Patchwork++ (``pypatchworkpp``).

Both take points in the sensor frame (z up, sensor above the ground) and return a per-point ground
mask. The segmenters are built once and reused for every scan (both libraries keep state that is
expensive to rebuild).
"""

from __future__ import annotations

import contextlib
import os
import sys
from collections.abc import Iterator
from typing import Any, Protocol

import numpy as np

__all__ = [
    "GROUND_METHODS",
    "GroundGrid",
    "GroundSegmenter",
    "PatchworkGround",
    "TravelGround",
    "estimate_sensor_height",
    "make_ground_segmenter",
]


class GroundSegmenter(Protocol):
    """Anything that turns a sensor-frame scan (N, 3) into a ground mask (N,) bool."""

    name: str

    def __call__(self, points: np.ndarray) -> np.ndarray: ...


@contextlib.contextmanager
def _quiet_stdout() -> Iterator[None]:
    """Silence C++ code that prints to file descriptor 1 (TRAVEL logs its parameters there)."""
    try:
        fd = sys.stdout.fileno()
    except (AttributeError, ValueError, OSError):  # captured stdout (pytest): nothing to silence
        yield
        return
    sys.stdout.flush()
    saved = os.dup(fd)
    devnull = os.open(os.devnull, os.O_WRONLY)
    try:
        os.dup2(devnull, fd)
        yield
    finally:
        os.dup2(saved, fd)
        os.close(saved)
        os.close(devnull)


def estimate_sensor_height(points: np.ndarray, min_range: float = 2.0, max_range: float = 25.0) -> float:
    """Height of the sensor above the ground: the densest z level below the sensor, negated.

    The ground is usually the most sampled horizontal surface near the sensor, so the mode of the
    z histogram of points below the sensor within a ring of ranges finds it without a fit.
    """
    p = np.asarray(points, dtype=np.float64)
    r = np.hypot(p[:, 0], p[:, 1])
    z = p[(r > min_range) & (r < max_range) & (p[:, 2] < -0.2) & (p[:, 2] > -5.0), 2]
    if len(z) < 20:
        return 1.7  # a typical vehicle or backpack mount; Patchwork++ only uses it for its seeds
    hist, edges = np.histogram(z, bins=np.arange(-5.0, -0.15, 0.05))
    i = int(np.argmax(hist))
    return float(-(edges[i] + edges[i + 1]) / 2)


class TravelGround:
    """TRAVEL traversable-ground segmentation (Oh et al. 2022), the paper's choice."""

    name = "travel"

    def __init__(self, min_range: float = 0.5, max_range: float = 120.0, **params: float) -> None:
        import travel_seg

        cfg = travel_seg.GroundSegConfig(min_range=min_range, max_range=max_range)
        for key, value in params.items():
            setattr(cfg, key, value)
        with _quiet_stdout():
            self._seg = travel_seg.TravelGroundSeg(cfg)

    def __call__(self, points: np.ndarray) -> np.ndarray:
        if len(points) == 0:
            return np.zeros(0, bool)
        with _quiet_stdout():
            mask, _ = self._seg.estimate_ground(np.ascontiguousarray(points[:, :3], dtype=np.float32))
        return np.asarray(mask, dtype=bool).reshape(-1)


class PatchworkGround:
    """Patchwork++ ground segmentation (Lee et al. 2022)."""

    name = "patchwork"

    def __init__(
        self, sensor_height: float | None = None, min_range: float = 0.5, max_range: float = 120.0
    ) -> None:
        import pypatchworkpp

        self._params = pypatchworkpp.Parameters()
        self._params.verbose = False
        self._params.enable_RNR = False  # reflected-noise removal needs intensities we may not have
        self._params.min_range = float(min_range)
        self._params.max_range = float(max_range)
        self._lib = pypatchworkpp
        self._seg: Any = None  # a pypatchworkpp.patchworkpp (the package ships no types)
        self.sensor_height = sensor_height
        if sensor_height is not None:
            self._build(sensor_height)

    def _build(self, height: float) -> None:
        self._params.sensor_height = float(height)
        with _quiet_stdout():
            self._seg = self._lib.patchworkpp(self._params)

    def __call__(self, points: np.ndarray) -> np.ndarray:
        mask = np.zeros(len(points), bool)
        if len(points) == 0:
            return mask
        pts = np.ascontiguousarray(points[:, :3], dtype=np.float32)
        if self._seg is None:
            # The mount height is unknown until the first scan: measure it there.
            self.sensor_height = estimate_sensor_height(pts)
            self._build(self.sensor_height)
        with _quiet_stdout():
            self._seg.estimateGround(pts)
        idx = np.asarray(self._seg.getGroundIndices()).reshape(-1)
        mask[idx[(idx >= 0) & (idx < len(points))]] = True
        return mask


def _cell_keys(xy: np.ndarray, cell: float, dx: int = 0, dy: int = 0) -> np.ndarray:
    from chamelion_cli.geometry.voxels import pack_keys

    c = np.floor(xy / cell).astype(np.int64)
    return pack_keys(np.column_stack([c[:, 0] + dx, c[:, 1] + dy, np.zeros(len(c), np.int64)]))


class _CellHeights:
    """A low quantile of ground z per square cell, capped at ``step`` above the lowest neighbour."""

    def __init__(self, g: np.ndarray, cell: float, quantile: float, step: float) -> None:
        self.cell = cell
        if len(g) == 0:
            self.keys, self.z = np.zeros(0, np.int64), np.zeros(0)
            return
        keys = _cell_keys(g[:, :2], cell)
        order = np.lexsort((g[:, 2], keys))
        ks = keys[order]
        starts = np.flatnonzero(np.r_[True, ks[1:] != ks[:-1]])
        counts = np.diff(np.r_[starts, len(ks)])
        self.keys = ks[starts]
        self.z = g[order[starts + (counts * quantile).astype(np.int64)], 2]
        # A cell whose only "ground" is the bottom of an object stands above its neighbours:
        # no cell may be more than `step` above the lowest of its 8 neighbours.
        xy = g[order[starts], :2]
        lowest = self.z.copy()
        for dx, dy in _NEIGHBOURS:
            lowest = np.minimum(lowest, self.lookup(_cell_keys(xy, cell, dx, dy)))
        self.z = np.minimum(self.z, lowest + step)

    def lookup(self, keys: np.ndarray) -> np.ndarray:
        if len(self.keys) == 0:
            return np.full(len(keys), np.inf)
        pos = np.minimum(np.searchsorted(self.keys, keys), len(self.keys) - 1)
        return np.where(self.keys[pos] == keys, self.z[pos], np.inf)

    def fill(self, xy: np.ndarray, z: np.ndarray) -> None:
        """Where ``z`` is unknown (inf): this level's cell, else the lowest of its 8 neighbours."""
        miss = np.flatnonzero(np.isinf(z))
        if len(miss) == 0:
            return
        own = self.lookup(_cell_keys(xy[miss], self.cell))
        z[miss] = own
        miss = miss[np.isinf(own)]
        if len(miss):
            best = np.full(len(miss), np.inf)
            for dx, dy in _NEIGHBOURS:
                best = np.minimum(best, self.lookup(_cell_keys(xy[miss], self.cell, dx, dy)))
            z[miss] = best


_NEIGHBOURS = [(dx, dy) for dx in (-1, 0, 1) for dy in (-1, 0, 1) if dx or dy]


class GroundGrid:
    """Local ground height from a scan's ground points: a low quantile of z per square cell.

    A low quantile (not the median) because segmenters take in the bottoms of objects: in a
    cell half covered by a box, its lowest 20 cm may be "ground" and would lift a median.

    ``height(points)`` is each point's height above the ground under it. A cell without ground
    points (under a car, or far out where rings are sparse) borrows from its 8 neighbours, then
    from a grid ``coarse`` times coarser; inf where none has ground.
    """

    def __init__(
        self,
        ground_points: np.ndarray,
        cell: float = 1.0,
        quantile: float = 0.1,
        step: float = 0.08,
        coarse: int = 4,
    ) -> None:
        g = np.asarray(ground_points, np.float64).reshape(-1, 3)
        self.levels = [
            _CellHeights(g, float(cell), quantile, step),
            _CellHeights(g, float(cell) * coarse, quantile, step * coarse),
        ]

    def ground_z(self, points: np.ndarray) -> np.ndarray:
        """Ground height under each point (inf where unknown)."""
        pts = np.asarray(points, np.float64).reshape(-1, 3)
        z = np.full(len(pts), np.inf)
        for level in self.levels:
            level.fill(pts[:, :2], z)
        return z

    def height(self, points: np.ndarray) -> np.ndarray:
        """Height of each point above the local ground (inf where the ground is unknown)."""
        pts = np.asarray(points, np.float64).reshape(-1, 3)
        gz = self.ground_z(pts)
        return np.where(np.isfinite(gz), pts[:, 2] - gz, np.inf)


GROUND_METHODS = {"travel": TravelGround, "patchwork": PatchworkGround}


def make_ground_segmenter(name: str, **kwargs: float) -> GroundSegmenter:
    """Build a ground segmenter by name (``travel`` or ``patchwork``)."""
    try:
        cls = GROUND_METHODS[name]
    except KeyError:
        raise ValueError(
            f"unknown ground segmentation {name!r}; choose one of {sorted(GROUND_METHODS)}"
        ) from None
    return cls(**kwargs)
