"""Robust point-to-plane ICP of a scan against the prior-map index.

Written here rather than calling open3d's ``registration_icp`` because open3d rebuilds a k-d tree
over the target on every call (see :mod:`chamelion_cli.align.cloud`); the maths is the textbook
Gauss-Newton point-to-plane step with a Geman-McClure kernel, so that changed parts of the scene
(new or removed objects) are down-weighted as outliers instead of dragging the pose.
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


# From a good seed (odometry increment): a 1 m gate catches the seed error, 0.3 m then refines.
FINE_SCHEDULE = (IcpStage(1.0, 0.3, 15), IcpStage(0.3, 0.1, 15))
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
    """Fitness (inlier fraction within ``distance``) and point-to-plane RMSE of ``source`` at ``transform``."""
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

    Each iteration: nearest map point within the stage's gate, residual along the map normal,
    Geman-McClure weights ``1 / (1 + (r/k)^2)^2``, one damped Gauss-Newton step on the twist
    (left perturbation in the map frame).
    """
    src = np.asarray(source, dtype=np.float64)
    pose = np.asarray(initial, dtype=np.float64).copy()
    total = 0
    converged = False
    for stage in schedule:
        k2 = stage.kernel * stage.kernel
        converged = False
        for _ in range(stage.max_iterations):
            total += 1
            q = src @ pose[:3, :3].T + pose[:3, 3]
            d, idx = index.query(q, stage.max_distance)
            hit = np.isfinite(d)
            if int(hit.sum()) < min_correspondences:
                break
            qh = q[hit]
            n = index.normals[idx[hit]]
            r = np.einsum("ij,ij->i", qh - index.points[idx[hit]], n)
            w = 1.0 / (1.0 + r * r / k2) ** 2
            jac = np.empty((len(qh), 6))
            jac[:, :3] = np.cross(qh, n)
            jac[:, 3:] = n
            jw = jac * w[:, None]
            h = jw.T @ jac
            g = jw.T @ r
            # Light damping keeps the step finite in degenerate scenes (a corridor, a flat field).
            h[np.diag_indices(6)] += 1e-6 * np.trace(h) / 6 + 1e-9
            xi = -np.linalg.solve(h, g)
            pose = se3_exp(xi) @ pose
            if np.linalg.norm(xi[:3]) < 1e-5 and np.linalg.norm(xi[3:]) < 1e-4:
                converged = True
                break
    fitness, rmse = evaluate(src, index, pose, fitness_distance)
    return IcpResult(pose, fitness, rmse, total, converged)
