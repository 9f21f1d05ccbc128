"""Spherical projection and the min-range z-buffer."""

from __future__ import annotations

import numpy as np
import pytest

from chamelion_cli.geometry.range_image import RangeImage, RangeImageSpec, project


def test_projection_pixels_and_zbuffer():
    spec = RangeImageSpec(h_res_deg=1.0, v_res_deg=1.0, v_min_deg=-10.0, v_max_deg=10.0)
    assert (spec.height, spec.width) == (20, 360)
    pts = np.array(
        [
            [10.0, 0.0, 0.0],  # az 0 -> col 180, el 0 -> row 10
            [5.0, 0.0, 0.0],  # same pixel, nearer: wins the z-buffer
            [0.0, 3.0, 0.0],  # az +90 -> col 270
            [-4.0, 0.001, 0.0],  # az just below +180 -> col 359
            [10.0, 0.0, 5.0],  # el 26.6 deg: outside the field of view
            [np.nan, 0.0, 0.0],
        ],
        dtype=np.float32,
    )
    row, col, _rng, inside = project(pts, spec)
    assert inside.tolist() == [True, True, True, True, False, False]
    assert row[:4].tolist() == [10, 10, 10, 10]
    assert col[:4].tolist() == [180, 180, 270, 179 + 180]
    img = RangeImage.from_points(pts, spec)
    assert img.ranges[10, 180] == np.float32(5.0)
    assert img.index[10, 180] == 1
    assert img.index[10, 270] == 2
    assert np.isinf(img.ranges).sum() == spec.height * spec.width - 3


def test_window_filters_wrap_azimuth():
    spec = RangeImageSpec(h_res_deg=1.0, v_res_deg=1.0, v_min_deg=-5.0, v_max_deg=5.0)
    pts = np.array([[-7.0, 0.01, 0.0], [7.0, 0.01, 0.0]], dtype=np.float32)  # cols 359 and 180
    img = RangeImage.from_points(pts, spec)
    mn = img.min_filter(1.0, 1.0)
    assert mn[5, 0] == pytest.approx(7.0, abs=1e-4)  # column 0 sees column 359 through the wrap
    assert np.isinf(mn[5, 100])
    assert img.count_filter(1.0, 1.0)[5, 0] == 1
    assert img.max_filter(2.0, 0.0)[5, 182] == pytest.approx(7.0, abs=1e-4)


def test_fit_covers_scan_elevations():
    pts = np.array([[10, 0, -3.0], [10, 0, 1.0]], dtype=np.float32)
    spec = RangeImageSpec.fit(pts, margin_deg=0.5)
    assert spec.v_min_deg < np.degrees(np.arctan2(-3, 10)) and spec.v_max_deg > np.degrees(np.arctan2(1, 10))
    assert project(pts, spec)[3].all()
