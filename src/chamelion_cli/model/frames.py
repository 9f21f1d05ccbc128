"""The network's local frame: map axes, origin at a sensor position, float32 coordinates.

Training (:func:`chamelion_cli.model.examples.make_example`) and inference
(:class:`chamelion_cli.detect.detectors.learned.LearnedDetector`) both build the network's input
with these two functions, so the geometry the network was trained on is the geometry it is run on.

The origin is usually the frame's own sensor position. It may be another sensor position nearby:
inference reuses one origin (the map-side cache's centre) for several frames, and training keeps
the unperturbed sensor position as origin when it jitters the scan's pose. The arithmetic is
float64 with one cast to float32 at the end.
"""

from __future__ import annotations

import numpy as np

__all__ = ["map_to_local", "sensor_to_local"]


def sensor_to_local(points: np.ndarray, pose: np.ndarray, origin: np.ndarray | None = None) -> np.ndarray:
    """Sensor-frame points of the scan taken at ``pose`` (4x4) in the local frame, (N, 3) float32.

    The points are rotated by the pose; with ``origin`` (3,) they are also shifted by the pose's
    position minus ``origin``. Without it the origin is the pose's own position and no shift is
    added at all (not even a zero one, which would turn -0.0 into 0.0).
    """
    p = np.asarray(points, dtype=np.float64)
    if origin is None:
        return (p @ pose[:3, :3].T).astype(np.float32)
    return (p @ pose[:3, :3].T + (pose[:3, 3] - origin)).astype(np.float32)


def map_to_local(points: np.ndarray, origin: np.ndarray) -> np.ndarray:
    """Map-frame points in the local frame with origin ``origin`` (3,), (N, 3) float32."""
    return (np.asarray(points, dtype=np.float64) - origin).astype(np.float32)
