"""The static objects augmentation pastes: one accumulated shape O^k and its per-frame snapshots o_j^k.

Points are in the object frame: x, y centred on the object, z = 0 at its base (lowest point), so
placing an object is a yaw about z plus a translation onto a ground point. ``views`` holds, per
snapshot, the sensor position in the object frame when it was taken (when known); a pasted
snapshot is turned so that its seen side faces the new sensor.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

__all__ = ["ObjectTemplate", "recentre"]


def recentre(points: np.ndarray) -> np.ndarray:
    """Offset (3,) that moves points to the object frame: x, y centre of the bounding box, z at the base."""
    p = np.asarray(points, dtype=np.float64)
    lo, hi = p.min(axis=0), p.max(axis=0)
    return np.array([(lo[0] + hi[0]) / 2, (lo[1] + hi[1]) / 2, lo[2]])


@dataclass
class ObjectTemplate:
    """One static object of the database, in its own frame (see the module docstring)."""

    object_id: int
    accumulated: np.ndarray  # (M, 3) float32: O^k, all snapshots together
    snapshots: list[np.ndarray] = field(default_factory=list)  # each (n_j, 3) float32: o_j^k
    views: list[np.ndarray | None] = field(default_factory=list)  # sensor position per snapshot
    source: str = ""

    @property
    def radius(self) -> float:
        """Largest horizontal distance of a point from the object's z axis."""
        a = self.accumulated
        return float(np.hypot(a[:, 0], a[:, 1]).max()) if len(a) else 0.0

    @property
    def height(self) -> float:
        """Height above the base."""
        return float(self.accumulated[:, 2].max()) if len(self.accumulated) else 0.0
