"""A walker that comes into view only in the session's last scans leaves the map.

The motion rule needs a track to go farther than its own size (about 1.5 s for a walker); one
cut off by the session's end before that is judged by its pace instead. The see-through test is
off here so that the track verdict alone decides (in the office scenario the walker's place was
hidden before it came, so nothing saw through it).
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from chamelion_cli.mapping.tracking import ProbeConfig, TrackConfig, TrackingConfig
from worlds import NO_REMOVAL, Box, Scene, built_maps, count_in_box, session

KW = {"beams": 32, "fov": (-25.0, 15.0), "azimuths": 900}
APPEARS = 4.45  # s; the session has 50 scans at 10 Hz, so the walker is in its last 5 scans


class _LateWalker(Box):
    """Out of range until ``APPEARS``, then walks at 1 m/s: 0.4 m while in view (at 1.3 m/s for
    7 scans the free-space votes behind it already confirm it without the end-of-session rule)."""

    def bounds(self, t: float) -> tuple[np.ndarray, np.ndarray]:
        x = 6.0 + 1.0 * (t - APPEARS) if t >= APPEARS else 500.0
        lo = np.array([x - 0.25, 5.75, 0.0])
        return lo, lo + np.array([0.5, 0.5, 1.7])


@pytest.mark.slow
def test_walker_seen_only_in_the_last_scans_leaves(tmp_path):
    walker = _LateWalker((0.0, 0.0, 0.0), (0.5, 0.5, 1.7), label=251)
    crate = Box((-5.0, -4.0, 0.0), (1.0, 0.8, 1.0))
    wall = Box((0.0, 14.0, 0.0), (40.0, 1.0, 3.0))
    path = np.stack([np.linspace(0.0, 2.0, 50), np.zeros(50)], axis=1)
    scans = session(Scene([walker, crate, wall]), path, **KW)
    off = TrackingConfig(probe=ProbeConfig(enabled=False))
    m = built_maps(
        scans, tmp_path, none=NO_REMOVAL, on=off, off=replace(off, track=TrackConfig(end_min_speed=0))
    )
    none, on, no_rule = m["none"], m["on"], m["off"]
    w_lo, w_hi = np.array([5.5, 5.6, 0.3]), np.array([7.5, 6.4, 1.8])
    assert count_in_box(none, w_lo, w_hi) > 50
    assert count_in_box(no_rule, w_lo, w_hi) >= 0.8 * count_in_box(none, w_lo, w_hi)  # too young to judge
    assert count_in_box(on, w_lo, w_hi) <= 0.1 * count_in_box(none, w_lo, w_hi)
    c_lo, c_hi = crate.bounds(0.0)
    assert (
        count_in_box(on, c_lo - 0.05, c_hi + 0.05) >= 0.99 * count_in_box(none, c_lo - 0.05, c_hi + 0.05) > 50
    )
    assert count_in_box(on, *wall.bounds(0.0)) >= 0.99 * count_in_box(none, *wall.bounds(0.0))
