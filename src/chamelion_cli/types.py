"""The nouns every stage shares: scans, prior maps, poses and the label codes of the data contract."""

from __future__ import annotations

from dataclasses import dataclass, field
from enum import IntEnum

import numpy as np

__all__ = ["Label", "PriorMap", "Scan", "as_pose"]


class Label(IntEnum):
    """Per-point label codes (``docs/data-contract.md``)."""

    STATIC = 0
    POSITIVE = 1  # present now, absent from the prior map (scans)
    NEGATIVE = 2  # in the prior map, gone now (maps)
    HIGH_DYNAMIC = 251  # a moving thing (ground truth)
    UNKNOWN = 255  # not judged (predictions)


def as_pose(matrix: np.ndarray) -> np.ndarray:
    """Check and return a 4x4 float64 rigid transform (sensor -> map)."""
    pose = np.asarray(matrix, dtype=np.float64)
    if pose.shape != (4, 4):
        raise ValueError(f"a pose is a 4x4 matrix, got shape {pose.shape}")
    return pose


@dataclass
class Scan:
    """One LiDAR scan in the sensor frame.

    ``points`` keeps every input point in input order; ``valid`` marks the finite ones (NaN/Inf
    rows are kept and marked invalid so outputs can be written in input order). ``fields`` holds
    every other per-point field by name, shape (N,) or (N, count). ``pose`` is the sensor pose in
    the map frame (4x4, sensor -> map) when poses are known.
    """

    index: int
    stamp_ns: int
    frame_id: str
    points: np.ndarray
    fields: dict[str, np.ndarray] = field(default_factory=dict)
    valid: np.ndarray | None = None
    pose: np.ndarray | None = None

    def __post_init__(self) -> None:
        if self.valid is None:
            self.valid = np.isfinite(self.points).all(axis=1) if len(self.points) else np.zeros(0, bool)

    @property
    def num_points(self) -> int:
        """Number of points, valid or not."""
        return int(self.points.shape[0])

    def points_in_map(self) -> np.ndarray:
        """The points transformed into the map frame (float64), in input order."""
        if self.pose is None:
            raise ValueError(f"scan {self.index} has no pose")
        from chamelion_cli.geometry.transforms import transform_points

        return transform_points(self.pose, self.points)


@dataclass
class PriorMap:
    """A point map in the map frame: points (M, 3) float32 plus named per-point fields."""

    points: np.ndarray
    fields: dict[str, np.ndarray] = field(default_factory=dict)
    frame_id: str = "map"

    @property
    def num_points(self) -> int:
        """Number of map points."""
        return int(self.points.shape[0])
