"""Robust point-to-plane ICP of a scan against the prior-map index, coarse to fine.

A Geman-McClure kernel down-weights the changed parts of the scene (new or removed objects) as
outliers instead of letting them drag the pose. Gauss-Newton in numpy over the map index's k-d
tree, which is built once per session: open3d's ``registration_icp`` (the same cost, used before)
rebuilt a k-d tree over its target on every call, 8 of its 19 ms a scan on a 36k-point map, and
ran a fixed 20 iterations where a seed a few centimetres off converges in 4-5
(docs/benchmarks.md, "Alignment").
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from chamelion_cli.align.cloud import MapIndex

__all__ = ["STEP_TOLERANCE", "IcpResult", "IcpStage", "evaluate", "icp", "se3_exp"]


@dataclass(frozen=True)
class IcpStage:
    """One stage of a coarse-to-fine schedule: correspondence gate (m), Geman-McClure parameter k."""

    max_distance: float
    kernel: float
    max_iterations: int = 20


# From a good seed (odometry increment, a few cm off): one stage. Measured on the simulated site
# (bench/align.py): same accuracy as a 1 m -> 0.3 m two-stage schedule within 0.2 cm, 40 % less CPU
# (measured with open3d, which rebuilt the target k-d tree at every call).
FINE_SCHEDULE = (IcpStage(0.6, 0.15, 20),)
# From a rough seed (published pose of unknown quality, user's --initial-pose, global registration).
COARSE_SCHEDULE = (
    IcpStage(3.0, 1.0, 20),
    IcpStage(1.5, 0.5, 20),
    IcpStage(0.6, 0.2, 20),
    IcpStage(0.3, 0.1, 20),
)


# A step below 0.5 mm and 2e-5 rad (1 mm at 50 m) ends a stage: far under the centimetre the
# alignment reaches. It cannot be much smaller: at the optimum, points sliding along a wall switch
# between neighbouring 0.3 m map centroids and keep the pose creeping by ~0.2 mm a step (measured on
# the toy yard of the tests); from a seed a few centimetres off the stage ends in 3-6 steps.
STEP_TOLERANCE = (5e-4, 2e-5)


@dataclass
class IcpResult:
    """The registered pose (source -> map), its fitness and point-to-plane RMSE."""

    transform: np.ndarray
    fitness: float  # fraction of source points with a map point within the fitness distance
    rmse: float  # point-to-plane RMSE (m) over those inliers
    iterations: int  # Gauss-Newton steps taken over all stages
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

    Per stage, Gauss-Newton steps of the point-to-plane cost with a Geman-McClure kernel of the
    stage's scale (weight 1 / (k + r^2)^2 for residual r), each against the nearest map point
    within the stage's gate, until the step is below :data:`STEP_TOLERANCE` or the stage's
    iterations are spent. A stage with fewer than ``min_correspondences`` ends the schedule with
    the pose reached so far.
    """
    src = np.asarray(source, dtype=np.float64)
    pose = np.asarray(initial, dtype=np.float64).copy()
    if len(src) < min_correspondences:
        return IcpResult(pose, 0.0, float("inf"), 0, False)
    total = 0
    for stage in schedule:
        step = _stage(src, index, pose, stage, min_correspondences)
        if step is None:
            break
        pose, iterations = step
        total += iterations
    fitness, rmse = evaluate(src, index, pose, fitness_distance)
    return IcpResult(pose, fitness, rmse, total, True)


def _stage(
    src: np.ndarray, index: MapIndex, pose: np.ndarray, stage: IcpStage, min_correspondences: int
) -> tuple[np.ndarray, int] | None:
    """The pose after one stage and its iterations; None when too few correspondences (pose kept)."""
    iterations = 0
    for _ in range(stage.max_iterations):
        q = src @ pose[:3, :3].T + pose[:3, 3]
        d, j = index.query(q, stage.max_distance)
        hit = np.isfinite(d)
        if int(hit.sum()) < min_correspondences:
            return None if iterations == 0 else (pose, iterations)
        q, j = q[hit], j[hit]
        n = index.normals[j]
        r = np.einsum("ij,ij->i", q - index.points[j], n)
        w = 1.0 / (stage.kernel + r * r) ** 2
        jac = np.hstack([np.cross(q, n), n])  # d r / d (rotation, translation) of a left update
        jw = jac * w[:, None]
        try:
            xi = -np.linalg.solve(jw.T @ jac, jw.T @ r)
        except np.linalg.LinAlgError:  # degenerate geometry (one plane): keep what we have
            return pose, iterations
        pose = se3_exp(xi) @ pose
        iterations += 1
        if np.linalg.norm(xi[3:]) < STEP_TOLERANCE[0] and np.linalg.norm(xi[:3]) < STEP_TOLERANCE[1]:
            break
    return pose, iterations
