"""How well a session's first scans fit the prior map at given poses (detect's alignment check).

:func:`pose_fit` merges the first scans into one submap with the given poses, counts how much of
it lands on the map, and runs one point-to-plane ICP from the given pose: the correction ICP
applies is an estimate of the pose error itself (the poses are off by that much), which the share
of points on the map cannot resolve at the sizes that matter (a 0.5° error moves a point 20 m
away by 17 cm, less than a scene's changes and map sampling move the share). The check costs one
map index (the aligner then reuses it) and one ICP of a 10 000-point submap.

:func:`judge_fit` turns a :class:`PoseFit` into the decision (fits, or why not): the poses fit when
ICP finds the submap on the map (its structure fitness reaches the aligner's own acceptance bar)
and its correction is within :attr:`~chamelion_cli.align.pipeline.AlignConfig.fit_max_m` and
:attr:`~chamelion_cli.align.pipeline.AlignConfig.fit_max_deg`.
"""

from __future__ import annotations

import math
import time
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from chamelion_cli.align.cloud import MapIndex, cap_points, estimate_normals, range_filter, subsample
from chamelion_cli.align.icp import FINE_SCHEDULE, icp
from chamelion_cli.align.pipeline import AlignConfig
from chamelion_cli.geometry.transforms import invert, rotation_angle_deg
from chamelion_cli.types import Scan

__all__ = ["MIN_FIT_POINTS", "PoseFit", "fit_points", "judge_fit", "pose_fit"]

# Fewer submap points than this and ICP has too few correspondences to pin six degrees of freedom
# (the initial alignment refuses such a submap as well): the fit is not measured.
MIN_FIT_POINTS = 50


@dataclass(frozen=True)
class PoseFit:
    """The fit of the first scans at their poses.

    ``on_map``: share of the submap's structure points (walls, objects; all points when there are
    few) within ``AlignConfig.fitness_distance`` of the map at the given poses. ``icp_fitness``:
    the same share after ICP from the given pose. ``correction_m`` / ``correction_deg``: the ICP
    correction of the first given pose (its estimated error; NaN, null in run.json, when ``points``
    is below :data:`MIN_FIT_POINTS`). ``scans``, ``points``: what was measured; ``seconds``: the cost.
    """

    scans: int
    points: int
    on_map: float
    icp_fitness: float
    correction_m: float
    correction_deg: float
    seconds: float

    def to_dict(self) -> dict[str, Any]:
        """The fit as run.json records it (rounded)."""
        return {
            "scans": self.scans,
            "points": self.points,
            "on_map": round(self.on_map, 4),
            "icp_fitness": round(self.icp_fitness, 4),
            "correction_m": _rounded(self.correction_m),
            "correction_deg": _rounded(self.correction_deg),
            "seconds": round(self.seconds, 3),
        }


def _rounded(value: float) -> float | None:
    return round(value, 4) if math.isfinite(value) else None


def fit_points(scan: Scan, config: AlignConfig) -> np.ndarray:
    """The points of ``scan`` the fit uses (range-filtered, subsampled at the submap voxel)."""
    return subsample(
        range_filter(scan.points, scan.valid, config.min_range, config.max_range), config.submap_voxel
    )


def pose_fit(
    clouds: Sequence[tuple[np.ndarray, np.ndarray]], index: MapIndex, config: AlignConfig | None = None
) -> PoseFit | None:
    """The fit of ``clouds`` (``(points in the sensor frame, pose sensor -> map)`` of the first
    scans, from :func:`fit_points`) to the map ``index``; None when there are none."""
    cfg = config or AlignConfig()
    if not clouds:
        return None
    t0 = time.perf_counter()
    first = np.asarray(clouds[0][1], dtype=np.float64)
    to_first = invert(first)
    parts = []
    for pts, pose in clouds:
        rel = to_first @ np.asarray(pose, dtype=np.float64)
        parts.append(pts @ rel[:3, :3].T + rel[:3, 3])
    submap = cap_points(subsample(np.concatenate(parts), cfg.submap_voxel), cfg.max_submap_points)
    if len(submap) < MIN_FIT_POINTS:  # too little to register: nothing is known about the fit
        nan = float("nan")
        return PoseFit(len(clouds), len(submap), 0.0, 0.0, nan, nan, time.perf_counter() - t0)
    structure = np.abs(estimate_normals(submap, k=12)[:, 2]) < 0.7
    use = structure if int(structure.sum()) >= 50 else np.ones(len(submap), dtype=bool)
    on_map = index.overlap(submap[use] @ first[:3, :3].T + first[:3, 3], cfg.fitness_distance)
    res = icp(submap, index, first, FINE_SCHEDULE, cfg.fitness_distance)
    moved = submap[use] @ res.transform[:3, :3].T + res.transform[:3, 3]
    corr = to_first @ res.transform
    return PoseFit(
        scans=len(clouds),
        points=len(submap),
        on_map=float(on_map),
        icp_fitness=float(index.overlap(moved, cfg.fitness_distance)),
        correction_m=float(np.linalg.norm(corr[:3, 3])),
        correction_deg=float(rotation_angle_deg(corr)),
        seconds=time.perf_counter() - t0,
    )


def judge_fit(fit: PoseFit, config: AlignConfig | None = None) -> str | None:
    """Why the poses do not fit the map (a phrase for the notice), or None when they do (or when the
    first scans hold too few points to tell: fewer than :data:`MIN_FIT_POINTS`)."""
    cfg = config or AlignConfig()
    if fit.points < MIN_FIT_POINTS:
        return None  # not measurable; the aligner could not place so few points either
    if fit.icp_fitness < cfg.min_initial_fitness:
        # ICP did not find the submap on the map near the given poses: they are far off (another
        # frame), or the session is elsewhere; either way only the aligner can tell.
        return (
            f"the first {fit.scans} scans do not land on the map at the session's poses "
            f"({fit.on_map:.0%} of their structure points within {cfg.fitness_distance:g} m; "
            "not in the map frame?)"
        )
    if fit.correction_m > cfg.fit_max_m or fit.correction_deg > cfg.fit_max_deg:
        return (
            f"the session's poses are {fit.correction_m:.3f} m / {fit.correction_deg:.2f}° off the map at "
            f"the first {fit.scans} scans (tolerated: {cfg.fit_max_m:g} m / {cfg.fit_max_deg:g}°)"
        )
    return None
