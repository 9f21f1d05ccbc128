"""Scan-to-scan odometry for sessions that come without poses, and pairwise scan registration.

The default is KISS-ICP (the ``kiss-icp`` package): point-to-point ICP against a local voxel map
with an adaptive threshold and a robust kernel, in C++. It was chosen over open3d's scan-to-scan
GICP by measurement (``bench/align.py``, docs/benchmarks.md): similar or better accuracy at
several times the speed, and it registers against a local map of past scans rather than one
previous scan, so it drifts less. ``Open3dOdometry`` is kept for the comparison.
"""

from __future__ import annotations

from typing import Any, Protocol

import numpy as np

from chamelion_cli.align.cloud import range_filter, subsample_indices

__all__ = ["KissOdometry", "Odometry", "Open3dOdometry", "make_odometry", "register_pair"]


class Odometry(Protocol):
    """Incremental odometry: feed scans in order, get each scan's pose in the odometry frame."""

    name: str

    def update(self, points: np.ndarray) -> np.ndarray:
        """Register the next scan (finite sensor-frame points, float64) and return its 4x4 pose."""
        ...


def _auto_voxel(points: np.ndarray) -> float:
    # KISS-ICP's own rule is max_range / 100 (1 m for a 100 m sensor). Coarse voxels are fine
    # here: the odometry only seeds the scan-to-map refinement, which has a 1 m gate. Measured on
    # the simulated site (VLP-32): 1.0 m -> 34 ms a scan, 3.5 cm step error; 0.5 m -> 120 ms,
    # 2.4 cm. Indoors (p99 range ~20 m) 1 m voxels get coarse, so scale down to 0.5 m there.
    rng = np.linalg.norm(points, axis=1)
    far = float(np.percentile(rng, 99)) if len(rng) else 50.0
    return float(np.clip(far / 40.0, 0.5, 1.0))


class KissOdometry:
    """KISS-ICP odometry (deskew off: scans are used as recorded, like the rest of the pipeline)."""

    name = "kiss-icp"

    def __init__(
        self, voxel_size: float | None = None, min_range: float = 0.5, max_range: float = 100.0
    ) -> None:
        self.voxel_size = voxel_size
        self.min_range = min_range
        self.max_range = max_range
        self._kiss: Any = None  # a kiss_icp.KissICP (the package ships no types)

    def _start(self, points: np.ndarray) -> None:
        from kiss_icp.config.parser import load_config
        from kiss_icp.kiss_icp import KissICP

        cfg = load_config(None)
        cfg.data.deskew = False
        cfg.data.min_range = self.min_range
        cfg.data.max_range = self.max_range
        cfg.mapping.voxel_size = self.voxel_size or _auto_voxel(points)
        self.voxel_size = cfg.mapping.voxel_size
        self._kiss = KissICP(cfg)

    def update(self, points: np.ndarray) -> np.ndarray:
        """Register the next scan and return its pose in the odometry frame (first scan = identity)."""
        pts = np.ascontiguousarray(points, dtype=np.float64)
        if self._kiss is None:
            self._start(pts)
        self._kiss.register_frame(pts, np.empty(0))
        return np.array(self._kiss.last_pose, dtype=np.float64)


class Open3dOdometry:
    """Scan-to-previous-scan GICP with a constant-velocity prediction (open3d); for comparison."""

    name = "open3d-gicp"

    def __init__(self, voxel_size: float = 0.3, max_distance: float = 1.0) -> None:
        self.voxel_size = voxel_size
        self.max_distance = max_distance
        self._prev: np.ndarray | None = None
        self._pose = np.eye(4)
        self._delta = np.eye(4)

    def update(self, points: np.ndarray) -> np.ndarray:
        """Register the next scan to the previous one and return its pose (first scan = identity)."""
        if self._prev is None:
            self._prev = points
            return self._pose.copy()
        rel = register_pair(points, self._prev, self._delta, self.voxel_size, self.max_distance)
        self._delta = rel
        self._pose = self._pose @ rel
        self._prev = points
        return self._pose.copy()


def make_odometry(method: str = "kiss-icp", **kwargs: float) -> Odometry:
    """The odometry by name: ``kiss-icp`` (default) or ``open3d-gicp``."""
    if method == "kiss-icp":
        return KissOdometry(**kwargs)
    if method == "open3d-gicp":
        return Open3dOdometry(**kwargs)
    raise ValueError(f"unknown odometry method {method!r} (use kiss-icp or open3d-gicp)")


def _regularized_covariances(points: np.ndarray, k: int = 20, eps: float = 1e-3) -> np.ndarray:
    """Per-point covariances from k neighbours, flattened to plane-like (eps, 1, 1) as in GICP."""
    import open3d as o3d

    cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points))
    cloud.estimate_covariances(o3d.geometry.KDTreeSearchParamKNN(knn=k))
    cov = np.asarray(cloud.covariances)
    # Raw covariances of duplicate or collinear points are singular (open3d then returns NaN);
    # GICP's regularisation keeps only the eigenvectors.
    _, vec = np.linalg.eigh(cov)
    return (vec * np.array([eps, 1.0, 1.0])) @ vec.transpose(0, 2, 1)


def register_pair(
    source: np.ndarray,
    target: np.ndarray,
    initial: np.ndarray | None = None,
    voxel_size: float = 0.1,
    max_distance: float = 1.0,
    min_range: float = 1.0,
    max_range: float = 200.0,
) -> np.ndarray:
    """Relative transform T (source sensor -> target sensor) of two scans by open3d GICP.

    Covariances are computed on the full-resolution clouds and only then is the source
    subsampled to ``voxel_size``: covariances of an already thinned Velodyne scan are poor
    (measured on the fast_gicp pair, see docs/benchmarks.md).
    """
    import open3d as o3d

    reg = o3d.pipelines.registration
    src_all = range_filter(source, min_range=min_range, max_range=max_range)
    tgt = range_filter(target, min_range=min_range, max_range=max_range)
    src_cov = _regularized_covariances(src_all)
    keep = subsample_indices(src_all, voxel_size)
    src = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(src_all[keep]))
    src.covariances = o3d.utility.Matrix3dVector(src_cov[keep])
    dst = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(tgt))
    dst.covariances = o3d.utility.Matrix3dVector(_regularized_covariances(tgt))
    result = reg.registration_generalized_icp(
        src,
        dst,
        max_distance,
        np.eye(4) if initial is None else np.asarray(initial, dtype=np.float64),
        reg.TransformationEstimationForGeneralizedICP(),
        reg.ICPConvergenceCriteria(relative_fitness=1e-7, relative_rmse=1e-7, max_iteration=60),
    )
    return np.array(result.transformation, dtype=np.float64)
