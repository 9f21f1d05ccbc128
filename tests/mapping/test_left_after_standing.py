"""A walker who stood still from the session's start and then left leaves the map.

It never moves while tracked, so its track is static, and for most of the time that its points
are looked at they are looked at while it still stands there (occupied). What tells it from a
static object is what the scans after its track ended saw: its place, seen through.
"""

from __future__ import annotations

import numpy as np
import pytest

from chamelion_cli.mapping.tracking import TrackingConfig, TransientConfig
from worlds import NO_REMOVAL, Box, Scene, built_maps, count_in_box, session

KW = {"beams": 32, "fov": (-25.0, 15.0), "azimuths": 900}
LEAVES = 2.5  # s: stands until then, then it is gone (out of range)
SPOT_LO = np.array([9.7, 3.7, 0.3])
SPOT_HI = np.array([10.3, 4.3, 1.8])


class _Stander(Box):
    def bounds(self, t: float) -> tuple[np.ndarray, np.ndarray]:
        x = 10.0 if t < LEAVES else 500.0
        lo = np.array([x - 0.25, 3.75, 0.0])
        return lo, lo + np.array([0.5, 0.5, 1.7])


@pytest.mark.slow
def test_walker_who_stood_then_left_leaves_and_the_crate_stays(tmp_path):
    walker = _Stander((0.0, 0.0, 0.0), (0.5, 0.5, 1.7), label=251)
    crate = Box((4.0, 4.0, 0.0), (0.6, 0.6, 1.0))  # stands as still, and stays
    wall = Box((0.0, 14.0, 0.0), (40.0, 1.0, 3.0))
    path = np.stack([np.linspace(0.0, 2.0, 50), np.zeros(50)], axis=1)
    scans = session(Scene([walker, crate, wall]), path, **KW)
    m = built_maps(
        scans,
        tmp_path,
        none=NO_REMOVAL,
        on=TrackingConfig(),
        off=TrackingConfig(transient=TransientConfig(after_min_free=0)),
    )
    none, on, no_rule = m["none"], m["on"], m["off"]
    assert count_in_box(none, SPOT_LO, SPOT_HI) > 100
    assert count_in_box(no_rule, SPOT_LO, SPOT_HI) >= 0.8 * count_in_box(
        none, SPOT_LO, SPOT_HI
    )  # 110 of 110 here
    assert count_in_box(on, SPOT_LO, SPOT_HI) <= 0.1 * count_in_box(none, SPOT_LO, SPOT_HI)  # 0 here
    c_lo, c_hi = crate.bounds(0.0)
    assert (
        count_in_box(on, c_lo - 0.05, c_hi + 0.05)
        >= 0.97 * count_in_box(none, c_lo - 0.05, c_hi + 0.05)
        > 100
    )
    assert count_in_box(on, *wall.bounds(0.0)) >= 0.99 * count_in_box(none, *wall.bounds(0.0))
