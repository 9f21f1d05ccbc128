"""Global registration of a submap against the prior map: FPFH features + RANSAC (open3d)."""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass

import numpy as np

__all__ = ["GlobalCandidate", "fpfh_ransac"]


@dataclass
class GlobalCandidate:
    """A RANSAC hypothesis: submap -> map transform and its inlier fraction at the feature voxel."""

    transform: np.ndarray
    fitness: float


def _features(points: np.ndarray, voxel: float):  # -> (open3d cloud, open3d feature)
    import open3d as o3d

    cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points))
    cloud.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=2.5 * voxel, max_nn=30))
    feature = o3d.pipelines.registration.compute_fpfh_feature(  # type: ignore[call-arg]
        cloud, o3d.geometry.KDTreeSearchParamHybrid(radius=5.0 * voxel, max_nn=100)
    )  # open3d's stub leaves out the default of ``indices`` (all points)
    return cloud, feature


def fpfh_ransac(
    submap: np.ndarray,
    map_points: np.ndarray,
    voxel: float = 0.5,
    tries: int = 3,
    max_iterations: int = 100_000,
    seed: int = 0,
) -> Iterator[GlobalCandidate]:
    """Candidate transforms that place ``submap`` in the map, one RANSAC run each, lazily.

    Both clouds are voxel-downsampled to ``voxel``; features are FPFH at 5 voxels, matched by
    mutual nearest neighbour in feature space; RANSAC on 3-point samples with edge-length and
    distance checks. Several tries with different seeds, because a single RANSAC run on a
    repetitive site can settle on a look-alike place; the caller refines and validates each and
    stops asking once one fits (features are computed once, before the first candidate).
    """
    import open3d as o3d

    from chamelion_cli.geometry.voxels import voxelize

    reg = o3d.pipelines.registration
    src_pts = voxelize(submap, voxel)[0]
    dst_pts = voxelize(map_points, voxel)[0]
    src, src_f = _features(src_pts, voxel)
    dst, dst_f = _features(dst_pts, voxel)
    for k in range(tries):
        o3d.utility.random.seed(seed + k)
        result = reg.registration_ransac_based_on_feature_matching(
            src,
            dst,
            src_f,
            dst_f,
            True,
            1.5 * voxel,
            reg.TransformationEstimationPointToPoint(False),
            3,
            [
                reg.CorrespondenceCheckerBasedOnEdgeLength(0.9),
                reg.CorrespondenceCheckerBasedOnDistance(1.5 * voxel),
            ],
            reg.RANSACConvergenceCriteria(max_iterations, 0.9999),
        )
        yield GlobalCandidate(np.array(result.transformation), float(result.fitness))
