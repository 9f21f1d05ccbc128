"""Two hard cases of the tracking method: a walker who stands still for seconds right next to a
desk, and a car longer than the way it goes in half a second."""

from __future__ import annotations

import numpy as np
import pytest

from chamelion_cli.io.pcd import read_pcd
from chamelion_cli.mapping.build import build_map
from chamelion_cli.mapping.tracking import ProbeConfig, TrackingConfig
from chamelion_cli.score.map_cleaning import score_map_cleaning
from worlds import NO_REMOVAL, Box, Scene, built_maps, count_in_box, session

KW = {"beams": 32, "fov": (-25.0, 15.0), "azimuths": 900}
DESK = Box((10.0, 0.9, 0.0), (1.6, 1.0, 0.75))
WALL = Box((18.0, 0.0, 0.0), (1.0, 30.0, 3.0))
SPOT_LO = np.array([9.7, 1.42, 0.1])  # where the walker stands (its feet's ground layer left out)
SPOT_HI = np.array([10.3, 2.0, 1.8])


class _StoppingWalker(Box):
    """Walks up to the desk (1.2 m/s), stands 5 cm from it for 3.5 s, then walks off along it."""

    def bounds(self, t: float) -> tuple[np.ndarray, np.ndarray]:
        if t < 1.5:
            x, y = 10.0, 3.5 - 1.2 * t
        elif t < 5.0:
            x, y = 10.0, 1.7
        else:
            x, y = 10.0 + 1.2 * (t - 5.0), 1.7
        lo = np.array([x - 0.25, y - 0.25, 0.0])
        return lo, lo + np.array([0.5, 0.5, 1.7])


@pytest.mark.slow
def test_walker_standing_at_a_desk_for_seconds_leaves_and_the_desk_stays(tmp_path):
    walker = _StoppingWalker((0.0, 0.0, 0.0), (0.5, 0.5, 1.7), label=251)
    path = np.stack([np.linspace(0.0, 3.0, 100), np.zeros(100)], axis=1)
    scans = session(Scene([walker, DESK, WALL]), path, **KW)
    m = built_maps(
        scans,
        tmp_path,
        on=TrackingConfig(),
        short=TrackingConfig(probe=ProbeConfig(long_stride=0)),
        none=NO_REMOVAL,
    )
    on, short, none = m["on"], m["short"], m["none"]
    # The walker joins the desk's cluster while it stands there (5 cm apart), and the rays of
    # the scans within 2 s all end on it: with the short window alone it mostly stays ...
    assert count_in_box(none, SPOT_LO, SPOT_HI) > 150
    assert count_in_box(short, SPOT_LO, SPOT_HI) > 30
    # ... the long window sees through its place before it came and after it left.
    assert count_in_box(on, SPOT_LO, SPOT_HI) <= 0.25 * count_in_box(short, SPOT_LO, SPOT_HI)
    d_lo, d_hi = DESK.bounds(0.0)
    d_lo, d_hi = d_lo - 0.05, d_hi + np.array([0.05, 0.02, 0.05])  # not the walker 5 cm off its side
    # The desk stays; the few of its voxels seen only in the scans where it shared a cluster
    # with the walker leave with the walker's track (28 of 410 here, with or without the test).
    assert count_in_box(on, d_lo, d_hi) >= 0.9 * count_in_box(none, d_lo, d_hi) > 200
    assert count_in_box(on, *WALL.bounds(0.0)) >= 0.99 * count_in_box(none, *WALL.bounds(0.0))


@pytest.mark.slow
def test_slow_car_longer_than_its_half_second_way_leaves(tmp_path):
    # 4.5 m long at 2 m/s: half a second after any scan most of it still covers where it was,
    # which must not count as "its old place is still occupied" (a surface seen sliding).
    car = Box((-4.0, 8.0, 0.0), (4.5, 1.9, 1.5), (2.0, 0.0, 0.0), 251)
    crate = Box((6.0, -4.0, 0.0), (1.0, 0.8, 1.0))
    wall = Box((0.0, 14.0, 0.0), (60.0, 1.0, 3.0))
    path = np.stack([np.linspace(0.0, 3.0, 50), np.zeros(50)], axis=1)
    scans = session(Scene([car, crate, wall]), path, **KW)
    raw = np.concatenate([s.points_in_map() for s in scans])
    labels = np.concatenate([s.fields["label"] for s in scans])
    summary = build_map(scans, tmp_path / "prior.pcd")
    built = read_pcd(tmp_path / "prior.pcd").points
    score = score_map_cleaning(built, raw, labels)
    assert summary.dynamic_tracks >= 1
    assert score.da >= 0.9, score
    assert score.sa >= 0.99, score
    c_lo, c_hi = crate.bounds(0.0)
    assert count_in_box(built, c_lo - 0.05, c_hi + 0.05) > 100
