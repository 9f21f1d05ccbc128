"""Robust point-to-plane ICP of a scan against the prior-map index (open3d), coarse to fine.

A Geman-McClure kernel down-weights the changed parts of the scene (new or removed objects) as
outliers instead of letting them drag the pose. open3d's ``registration_icp`` rebuilds a k-d tree
over its target on every call, yet it measured faster than a numpy Gauss-Newton loop over a
k-d tree built once per session (78 vs 105 ms a scan, one thread; ``bench/align.py``), so it
is used as is, with the map's normals computed once.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from chamelion_cli.align.cloud import MapIndex

__all__ = ["IcpResult", "IcpStage", "evaluate", "icp", "se3_exp"]


@dataclass(frozen=True)
class IcpStage:
    """One stage of a coarse-to-fine schedule: correspondence gate and kernel scale, in metres."""

    max_distance: float
    kernel: float
    max_iterations: int = 20


# From a good seed (odometry increment, a few cm off): one stage. Measured on the simulated site
# (bench/align.py): same accuracy as a 1 m -> 0.3 m two-stage schedule within 0.2 cm, 40 % less CPU
# (open3d rebuilds the target k-d tree at every call).
FINE_SCHEDULE = (IcpStage(0.6, 0.15, 20),)
# From a rough seed (published pose of unknown quality, user's --initial-pose, global registration).
COARSE_SCHEDULE = (
    IcpStage(3.0, 1.0, 20),
    IcpStage(1.5, 0.5, 20),
    IcpStage(0.6, 0.2, 20),
    IcpStage(0.3, 0.1, 20),
)


@dataclass
class IcpResult:
    """The registered pose (source -> map), its fitness and point-to-plane RMSE."""

    transform: np.ndarray
    fitness: float  # fraction of source points with a map point within the fitness distance
    rmse: float  # point-to-plane RMSE (m) over those inliers
    iterations: int
    converged: bool


def se3_exp(xi: np.ndarray) -> np.ndarray:
    """4x4 transform of a small twist (wx, wy, wz, vx, vy, vz): Rodrigues rotation, translation as is."""
    w = xi[:3]
    theta = float(np.linalg.norm(w))
    out = np.eye(4)
    if theta > 1e-12:
        k = w / theta
        kx = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
        out[:3, :3] = np.eye(3) + np.sin(theta) * kx + (1 - np.cos(theta)) * (kx @ kx)
    out[:3, 3] = xi[3:]
    return out


def evaluate(
    source: np.ndarray, index: MapIndex, transform: np.ndarray, distance: float = 0.3
) -> tuple[float, float]:
    """Fitness and point-to-plane RMSE of ``source`` at ``transform``.

    Fitness is the fraction of inliers, points within ``distance`` of the map.
    """
    if len(source) == 0:
        return 0.0, float("inf")
    q = source @ transform[:3, :3].T + transform[:3, 3]
    d, idx = index.query(q, distance)
    hit = np.isfinite(d)
    if not hit.any():
        return 0.0, float("inf")
    r = np.einsum("ij,ij->i", q[hit] - index.points[idx[hit]], index.normals[idx[hit]])
    return float(hit.mean()), float(np.sqrt(np.mean(r * r)))


def icp(
    source: np.ndarray,
    index: MapIndex,
    initial: np.ndarray,
    schedule: Sequence[IcpStage] = FINE_SCHEDULE,
    fitness_distance: float = 0.3,
    min_correspondences: int = 30,
) -> IcpResult:
    """Register ``source`` (N, 3, sensor frame) to the map starting from ``initial`` (sensor -> map).

    One open3d point-to-plane ICP per stage, with a Geman-McClure kernel of the stage's scale,
    against the map index's points and normals (cropped around the source when the map is large).
    """
    import open3d as o3d

    reg = o3d.pipelines.registration
    src = np.asarray(source, dtype=np.float64)
    pose = np.asarray(initial, dtype=np.float64).copy()
    if len(src) < min_correspondences:
        return IcpResult(pose, 0.0, float("inf"), 0, False)
    cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(src))
    reach = float(np.sqrt((src * src).sum(axis=1).max()))
    target = index.target(pose[:3, 3], reach + max(st.max_distance for st in schedule))
    total = 0
    for stage in schedule:
        result = reg.registration_icp(
            cloud,
            target,
            stage.max_distance,
            pose,
            reg.TransformationEstimationPointToPlane(reg.GMLoss(k=stage.kernel)),
            reg.ICPConvergenceCriteria(
                relative_fitness=1e-6, relative_rmse=1e-6, max_iteration=stage.max_iterations
            ),
        )
        total += stage.max_iterations
        if len(result.correspondence_set) < min_correspondences:
            break
        pose = np.array(result.transformation, dtype=np.float64)
    fitness, rmse = evaluate(src, index, pose, fitness_distance)
    return IcpResult(pose, fitness, rmse, total, True)
