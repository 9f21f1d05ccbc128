"""The prior-map index: crops equal a brute-force range + height query."""

from __future__ import annotations

import numpy as np
import pytest

from chamelion_cli.detect.local_map import LocalMapIndex


@pytest.mark.parametrize("cell", [0.7, 5.0, 40.0])
def test_crop_matches_brute_force(cell):
    rng = np.random.default_rng(3)
    pts = np.c_[rng.uniform(-60, 80, (20000, 2)), rng.uniform(-5, 15, 20000)].astype(np.float32)
    index = LocalMapIndex(pts, cell=cell)
    for center, radius, zlo, zhi in [
        ((0.0, 0.0, 1.0), 20.0, -2.0, 3.0),
        ((70.0, -55.0, 0.0), 30.0, -np.inf, np.inf),
        ((200.0, 0.0, 0.0), 10.0, -10.0, 10.0),  # outside the map
        ((10.0, 10.0, 5.0), 0.5, -1.0, 1.0),
    ]:
        c = np.array(center)
        got = np.sort(index.crop(c, radius, zlo, zhi))
        d2 = (pts[:, 0] - c[0]) ** 2 + (pts[:, 1] - c[1]) ** 2
        dz = pts[:, 2] - c[2]
        want = np.flatnonzero((d2 <= radius**2) & (dz >= zlo) & (dz <= zhi))
        assert np.array_equal(got, want)
    idx, sub = index.crop_points(np.zeros(3), 20.0)
    assert np.array_equal(sub, pts[idx])


def test_empty_map():
    index = LocalMapIndex(np.zeros((0, 3), np.float32))
    assert index.crop(np.zeros(3), 50.0).size == 0
