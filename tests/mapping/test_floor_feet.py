"""Feet flush with the floor leave with their walker.

Far out the floor rings are metres apart, so where a walker's foot is, its points are all the
floor there is, and the voxel is the walker's. Those points are within ``ground_tolerance`` of the
ground height, where the usual low-point rule (feet a ring below the body) leaves them out: a
standing, walker-sized object also takes the floor-level points right under its box.
"""

from __future__ import annotations

import numpy as np
import pytest

from chamelion_cli.io.pcd import read_pcd
from chamelion_cli.mapping.build import build_map
from chamelion_cli.mapping.tracking import SegmentConfig, TrackingConfig
from chamelion_cli.types import Scan
from worlds import Box, Scene, session

KW = {"beams": 32, "fov": (-25.0, 15.0), "azimuths": 900}


def _with_feet(scans: list[Scan], walker: Box) -> list[Scan]:
    """Each scan plus 8 floor-level points (z 5-20 mm, label 251): the walker's feet, on the side
    of its box that faces the sensor (the sensor passes on the -y side), where a ray meets them."""
    rng = np.random.default_rng(3)
    out = []
    for s in scans:
        lo, hi = walker.bounds(s.stamp_ns * 1e-9)
        feet = np.column_stack(
            [
                rng.uniform(lo[0] + 0.05, hi[0] - 0.05, 8),
                rng.uniform(lo[1], lo[1] + 0.03, 8),
                rng.uniform(0.005, 0.02, 8),
            ]
        )
        local = (feet - s.pose[:3, 3]).astype(np.float32)  # identity rotation (see worlds.session)
        fields = {
            "label": np.concatenate([s.fields["label"], np.full(8, 251, np.uint32)]),
            "intensity": np.concatenate([s.fields["intensity"], np.full(8, 10.0, np.float32)]),
        }
        out.append(
            Scan(s.index, s.stamp_ns, s.frame_id, np.concatenate([s.points, local]), fields, pose=s.pose)
        )
    return out


@pytest.mark.slow
def test_feet_flush_with_the_floor_leave_with_the_walker(tmp_path):
    walker = Box((-2.0, 18.0, 0.0), (0.5, 0.5, 1.7), (1.3, 0.0, 0.0), 251)  # rings 5 m apart there
    crate = Box((-5.0, -4.0, 0.0), (1.0, 0.8, 1.0))
    wall = Box((0.0, 26.0, 0.0), (40.0, 1.0, 3.0))
    path = np.stack([np.linspace(0.0, 2.0, 40), np.zeros(40)], axis=1)
    scans = _with_feet(session(Scene([walker, crate, wall]), path, **KW), walker)
    maps = {}
    for name, cfg in (
        ("on", TrackingConfig()),
        ("off", TrackingConfig(segment=SegmentConfig(floor_margin=-1.0))),
    ):
        build_map(scans, tmp_path / f"{name}.pcd", carry_labels=True, removal_config=cfg)
        maps[name] = read_pcd(tmp_path / f"{name}.pcd")
    build_map(scans, tmp_path / "none.pcd", carry_labels=True, hd_removal="none")
    maps["none"] = read_pcd(tmp_path / "none.pcd")

    def feet(m) -> int:  # walker voxels at floor level
        return int(((m.fields["label"] == 251) & (m.points[:, 2] < 0.05)).sum())

    def floor(m) -> int:  # static floor voxels
        return int(((m.fields["label"] == 0) & (m.points[:, 2] < 0.05)).sum())

    assert feet(maps["none"]) > 40
    assert feet(maps["off"]) >= 0.8 * feet(maps["none"])  # the body leaves, its feet stay
    assert feet(maps["on"]) <= 0.1 * feet(maps["none"])
    assert floor(maps["on"]) >= 0.99 * floor(maps["none"]) > 1000
    c_lo, c_hi = crate.bounds(0.0)
    inside = ((maps["on"].points >= c_lo - 0.05) & (maps["on"].points <= c_hi + 0.05)).all(axis=1)
    assert inside.sum() > 50
