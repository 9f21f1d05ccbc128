"""augment's map provenance: which scans observed each map point (for train --map-holdout)."""

from __future__ import annotations

import numpy as np

from chamelion_cli.augment.pipeline import map_provenance
from chamelion_cli.geometry.neighbors import NearestNeighbors
from chamelion_cli.types import Scan


def _scan(i: int, points_map: list[list[float]], x: float, pose: bool = True) -> Scan:
    """A scan at (x, 0, 0) whose points land on ``points_map`` in the map frame."""
    t = np.eye(4)
    t[0, 3] = x
    pts = (np.asarray(points_map, np.float32) - t[:3, 3]).astype(np.float32)
    return Scan(i, i, "lidar", pts, pose=t if pose else None)


def test_first_and_last_observing_scan_per_map_point():
    m = np.array([[5.0, 0, 0], [5.0, 3, 0], [5.0, -3, 0], [80.0, 0, 0]], np.float32)
    near = [0.05, 0.0, 0.0]  # within the 0.2 m radius of a map point
    scans = [
        _scan(0, [m[0] + near], 0.0),
        _scan(1, [m[0], m[1] + near], 1.0),
        _scan(2, [m[1], m[0] + [0.5, 0, 0]], 2.0),  # 0.5 m off m0: not an observation of it
        _scan(3, [m[2]], 0.0, pose=False),  # no pose: skipped
        _scan(4, [m[1], m[3]], 3.0),  # m3 lies 77 m out, beyond max_range
    ]
    first, last = map_provenance(scans, NearestNeighbors(m), len(m), max_range=50.0)
    np.testing.assert_array_equal(first, [0, 1, -1, -1])
    np.testing.assert_array_equal(last, [1, 4, -1, -1])
    assert first.dtype == last.dtype == np.int32
