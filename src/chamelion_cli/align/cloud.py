"""Point preparation for registration: range filtering, voxel subsampling, and the prior-map index."""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np

from chamelion_cli.geometry.neighbors import NearestNeighbors
from chamelion_cli.geometry.voxels import pack_keys, voxel_coords, voxelize

if TYPE_CHECKING:
    import open3d as o3d

__all__ = ["MapIndex", "cap_points", "estimate_normals", "range_filter", "subsample", "subsample_indices"]


def range_filter(
    points: np.ndarray, valid: np.ndarray | None = None, min_range: float = 0.5, max_range: float = 100.0
) -> np.ndarray:
    """The finite points (float64) whose distance from the sensor lies in [min_range, max_range]."""
    pts = np.asarray(points)
    keep = np.isfinite(pts).all(axis=1) if valid is None else np.asarray(valid, bool).copy()
    rng = np.linalg.norm(np.where(keep[:, None], pts, 0.0), axis=1)
    keep &= (rng >= min_range) & (rng <= max_range)
    return pts[keep].astype(np.float64)


def subsample_indices(points: np.ndarray, voxel: float) -> np.ndarray:
    """Indices of one real input point per occupied voxel (the first in input order), sorted."""
    if voxel <= 0 or len(points) == 0:
        return np.arange(len(points))
    _, first = np.unique(pack_keys(voxel_coords(points, voxel)), return_index=True)
    return np.sort(first)


def subsample(points: np.ndarray, voxel: float) -> np.ndarray:
    """One real input point per occupied voxel (float64).

    Real points rather than voxel centroids: centroids of a scan's sparse rings lie off the
    surface and bias the registration (measured on the fast_gicp pair: ~2 cm worse).
    """
    return np.asarray(points, dtype=np.float64)[subsample_indices(points, voxel)]


def cap_points(points: np.ndarray, max_points: int, seed: int = 0) -> np.ndarray:
    """At most ``max_points`` of ``points``: an evenly spread, deterministic random subset, in order."""
    if max_points <= 0 or len(points) <= max_points:
        return points
    keep = np.random.default_rng(seed).choice(len(points), max_points, replace=False)
    return points[np.sort(keep)]


def estimate_normals(points: np.ndarray, k: int = 12, radius: float | None = None) -> np.ndarray:
    """Unit surface normals (N, 3) from the k nearest neighbours (open3d), sign arbitrary."""
    import open3d as o3d

    cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.asarray(points, dtype=np.float64)))
    param: o3d.geometry.KDTreeSearchParam
    if radius is None:
        param = o3d.geometry.KDTreeSearchParamKNN(knn=k)
    else:
        param = o3d.geometry.KDTreeSearchParamHybrid(radius=radius, max_nn=k)
    cloud.estimate_normals(param)
    return np.asarray(cloud.normals, dtype=np.float64)


class MapIndex:
    """The prior map prepared for registration: voxel centroids, normals and one k-d tree.

    ``points`` (M, 3) float64 are the centroids of the prior map at ``voxel``; ``normals`` their
    unit normals; ``structure`` marks points whose normal is far from vertical (walls, objects):
    these are what tells one place from another, while ground fits almost anywhere.
    """

    def __init__(
        self, points: np.ndarray, voxel: float = 0.2, normal_k: int = 12, max_target_points: int = 200_000
    ) -> None:
        pts = np.asarray(points, dtype=np.float64)
        pts = pts[np.isfinite(pts).all(axis=1)]
        if len(pts) < 10:
            from chamelion_cli.errors import InputError

            raise InputError(f"the prior map has {len(pts)} finite points; registration needs a real map")
        self.voxel = float(voxel)
        self.points = voxelize(pts, voxel)[0] if voxel > 0 else pts
        self.normals = estimate_normals(self.points, k=normal_k)
        self.structure = np.abs(self.normals[:, 2]) < 0.7
        self.tree = NearestNeighbors(self.points)
        self.lower = self.points.min(axis=0)
        self.upper = self.points.max(axis=0)
        self.max_target_points = max_target_points
        self.crop_margin = 10.0
        self._cloud: o3d.geometry.PointCloud | None = None
        self._crop: tuple[np.ndarray, float, o3d.geometry.PointCloud] | None = None

    def target(self, center: np.ndarray, radius: float):  # -> open3d.geometry.PointCloud
        """The map (points + normals) as an open3d cloud; a square crop around ``center`` when large.

        open3d builds a k-d tree over the ICP target on every call, so a large map is cut down to
        the part the scan can reach. The crop is cut with a margin and reused while the needed
        square stays inside it (consecutive scans are close to one another).
        """
        import open3d as o3d

        if len(self) <= self.max_target_points:
            if self._cloud is None:
                self._cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(self.points))
                self._cloud.normals = o3d.utility.Vector3dVector(self.normals)
            return self._cloud
        c = np.asarray(center, dtype=np.float64)[:2]
        if self._crop is not None:
            cc, cr, cloud = self._crop
            if np.all(np.abs(c - cc) + radius <= cr):
                return cloud
        half = radius + self.crop_margin
        near = np.all(np.abs(self.points[:, :2] - c) <= half, axis=1)
        cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(self.points[near]))
        cloud.normals = o3d.utility.Vector3dVector(self.normals[near])
        self._crop = (c, half, cloud)
        return cloud

    def __len__(self) -> int:
        return int(self.points.shape[0])

    def query(self, points: np.ndarray, max_distance: float) -> tuple[np.ndarray, np.ndarray]:
        """Distance and index of the nearest map point within ``max_distance`` (inf / len where none)."""
        return self.tree.query(points, k=1, max_distance=max_distance)

    def overlap(self, points: np.ndarray, distance: float = 0.3) -> float:
        """Fraction of ``points`` (map frame) that have a map point within ``distance``."""
        if len(points) == 0:
            return 0.0
        d, _ = self.query(points, distance)
        return float(np.mean(np.isfinite(d)))
