"""The static objects augmentation pastes: one accumulated shape O^k and its per-frame snapshots o_j^k.

Points are in the object frame: x, y centred on the object, z = 0 at its base (lowest point), so
placing an object is a yaw about z plus a translation onto a ground point, raised by the object's
``elevation``: how far its base was above the ground where it was found. Sparse sensors often miss
a desk's or a table's thin legs, so the object found is the top alone; dropped onto the floor it
would become a low box, not the raised surface over open floor that a real such object is.
``views`` holds, per snapshot, the sensor position in the object frame when it was taken (when
known); a pasted snapshot is turned so that its seen side faces the new sensor.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

__all__ = ["ObjectTemplate", "ground_elevation", "recentre"]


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
    elevation: float = 0.0  # metres from the ground to the base where the object was found

    @property
    def radius(self) -> float:
        """Largest horizontal distance of a point from the object's z axis."""
        a = self.accumulated
        return float(np.hypot(a[:, 0], a[:, 1]).max()) if len(a) else 0.0

    @property
    def height(self) -> float:
        """Height above the base."""
        return float(self.accumulated[:, 2].max()) if len(self.accumulated) else 0.0


def ground_elevation(
    map_points: np.ndarray,
    base: np.ndarray,
    radius: float,
    ring: float = 1.0,
    on_ground: float = 0.2,
    max_elevation: float = 1.5,
) -> float:
    """Height of an object's ``base`` (map frame) above the ground around it, from the map.

    The ground is the median height of the map points within ``radius + ring`` (horizontally) of
    the base that lie no higher than the base (+5 cm): the floor around a desk top, the terrain
    around a barrel. Below ``on_ground`` the object stands on the ground (0: slopes and noise, not
    elevation); above ``max_elevation`` it is clamped (a shelf board high on a wall is no support
    the augmentation can reproduce). No such point: 0.
    """
    p = np.asarray(map_points, dtype=np.float64)
    b = np.asarray(base, dtype=np.float64)
    near = np.hypot(p[:, 0] - b[0], p[:, 1] - b[1]) <= radius + ring
    low = p[near & (p[:, 2] <= b[2] + 0.05), 2]
    if len(low) == 0:
        return 0.0
    h = float(b[2] - np.median(low))
    return 0.0 if h < on_ground else min(h, max_elevation)
