"""The tracking method's see-through test: what other scans' rays pass through leaves the map."""

from __future__ import annotations

import numpy as np
import pytest

from chamelion_cli.mapping.tracking import ProbeConfig, TrackingConfig
from worlds import Box, Scene, built_maps, session

# A walker who stops in the open for three scans (too short a track to be judged dynamic) and a
# crate that stays the whole time, both in front of a wall.
STOPPED = Box((9.0, 2.0, 0.0), (0.5, 0.5, 1.7), label=251)
CRATE = Box((9.0, -2.0, 0.0), (1.0, 0.8, 1.0))
WALL = Box((16.0, 0.0, 0.0), (1.0, 30.0, 3.0))


def _scans():
    path = np.stack([np.linspace(0.0, 4.0, 40), np.zeros(40)], axis=1)
    kw = {"beams": 32, "fov": (-25.0, 15.0), "azimuths": 900}
    with_walker = session(Scene([STOPPED, CRATE, WALL]), path, **kw)
    without = session(Scene([CRATE, WALL]), path, **kw)
    return [with_walker[i] if 18 <= i < 21 else without[i] for i in range(len(path))]


def _inside(points: np.ndarray, box: Box) -> int:
    lo, hi = box.bounds(0.0)
    lo = lo - 0.05
    hi = hi + 0.05
    lo[2] = 0.1  # not the ground under it
    return int(((points >= lo) & (points <= hi)).all(axis=1).sum())


@pytest.mark.slow
def test_short_stop_is_seen_through_and_crate_stays(tmp_path):
    scans = _scans()
    m = built_maps(scans, tmp_path, on=TrackingConfig(), off=TrackingConfig(probe=ProbeConfig(enabled=False)))
    on, off = m["on"], m["off"]
    # Without the test the stop stays (three scans, no motion); with it, the rays of the scans
    # before and after pass through where the walker stood.
    assert _inside(off, STOPPED) > 50
    assert _inside(on, STOPPED) <= 0.1 * _inside(off, STOPPED), (_inside(on, STOPPED), _inside(off, STOPPED))
    # The crate is there in every scan: nothing sees through it.
    assert _inside(on, CRATE) >= 0.97 * _inside(off, CRATE) > 100
    assert _inside(on, WALL) >= 0.99 * _inside(off, WALL)
