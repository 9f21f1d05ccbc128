"""A walker who rides a shelf's track for seconds leaves; the shelf stays.

Walking 10 cm along a long shelf, the walker joins the shelf's cluster in every scan, so the
merged track hardly moves and is judged static, and rays toward where the walker was end on the
shelf right behind it. The shelf fills the same voxels scan after scan; the walker fills each of
its voxels in a scan or two, as a walker-sized blob. The see-through test is off here so that the
occupancy rule alone decides.
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from chamelion_cli.mapping.tracking import ProbeConfig, TrackingConfig, TransientConfig
from worlds import NO_REMOVAL, Box, Scene, built_maps, count_in_box, session

KW = {"beams": 32, "fov": (-25.0, 15.0), "azimuths": 900}


@pytest.mark.slow
def test_walker_along_a_shelf_leaves_and_the_shelf_stays(tmp_path):
    shelf = Box((3.5, 6.3, 0.0), (7.0, 0.5, 1.6))  # x 0-7, y 6.05-6.55
    # 15 cm off the shelf (y 5.6-5.9), x 0.5 -> 6.3 at 1.6 m/s
    walker = Box((0.5, 5.75, 0.0), (0.3, 0.3, 1.7), (1.6, 0.0, 0.0), 251)
    crate = Box((-5.0, -4.0, 0.0), (1.0, 0.8, 1.0))
    wall = Box((0.0, 14.0, 0.0), (40.0, 1.0, 3.0))
    path = np.stack([np.linspace(0.0, 2.0, 36), np.zeros(36)], axis=1)
    scans = session(Scene([shelf, walker, crate, wall]), path, **KW)
    off = TrackingConfig(probe=ProbeConfig(enabled=False))
    no_rule = replace(off, transient=TransientConfig(share=0.0))
    m = built_maps(scans, tmp_path, none=NO_REMOVAL, on=off, off=no_rule)
    none, on, no_rule = m["none"], m["on"], m["off"]
    w_lo, w_hi = np.array([0.3, 5.55, 0.3]), np.array([6.5, 5.95, 1.75])  # the walker's way
    assert count_in_box(none, w_lo, w_hi) > 100
    assert count_in_box(no_rule, w_lo, w_hi) >= 0.8 * count_in_box(none, w_lo, w_hi)  # rides a static track
    assert count_in_box(on, w_lo, w_hi) <= 0.3 * count_in_box(none, w_lo, w_hi)  # 21 % here
    s_lo, s_hi = shelf.bounds(0.0)
    assert (
        count_in_box(on, s_lo - 0.05, s_hi + 0.05)
        >= 0.97 * count_in_box(none, s_lo - 0.05, s_hi + 0.05)
        > 200
    )
    assert count_in_box(on, *wall.bounds(0.0)) >= 0.99 * count_in_box(none, *wall.bounds(0.0))
