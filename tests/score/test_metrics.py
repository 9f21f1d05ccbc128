"""Metric functions against hand-computed confusion counts (255 and unlabelled included)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from chamelion_cli.score.metrics import MapCounts, ScanCounts, map_counts, scan_counts


def test_scan_counts_by_hand():
    gt = np.array([0, 0, 0, 1, 1, 1, 1, 251, 7, 0, 1], dtype=np.uint16)
    pred = np.array([0, 1, 255, 1, 1, 0, 255, 1, 1, 1, 1], dtype=np.uint8)
    c = scan_counts(gt, pred)
    # GT 1 & pred 1: idx 3, 4, 10 -> 3; GT 0 & pred 1: idx 1, 9 -> 2;
    # GT 1 & pred not 1 (0 or 255): idx 5, 6 -> 2; GT 0 & pred not 1: idx 0, 2 -> 2; unlabelled: 7, 8.
    assert (c.tc, c.fc, c.fs, c.ts, c.ignored) == (3, 2, 2, 2, 2)
    assert c.iou == pytest.approx(3 / 7)
    assert c.precision == pytest.approx(3 / 5)
    assert c.recall == pytest.approx(3 / 5)


def test_micro_average_is_not_mean_of_frames():
    a = scan_counts(np.array([1, 1, 1, 1]), np.array([1, 1, 1, 1]))  # IoU 1 over 4 points
    b = scan_counts(np.array([1, 0]), np.array([0, 1]))  # IoU 0 over 2 points
    total = a + b
    assert (total.tc, total.fc, total.fs) == (4, 1, 1)
    assert total.iou == pytest.approx(4 / 6)
    assert total.iou != pytest.approx((a.iou + b.iou) / 2)


def test_empty_frame_iou_is_nan_not_zero():
    c = scan_counts(np.array([0, 0, 251]), np.array([0, 255, 1]))
    assert math.isnan(c.iou)
    assert c.ts == 2 and c.ignored == 1


def test_map_counts_by_hand():
    gt = np.array([0, 0, 0, 0, 2, 2, 2, 251, 3], dtype=np.int32)
    pred = np.array([0, 2, 0, 255, 2, 2, 0, 2, 2], dtype=np.uint8)
    m = map_counts(gt, pred)
    assert (m.kept_static, m.removed_static, m.removed_nc, m.kept_nc, m.ignored) == (3, 1, 2, 1, 2)
    total = m + m  # pooling over runs (chamelion tune) adds the counts, not the rates
    assert total.as_tuple() == (6, 2, 4, 2, 4)
    assert total.pr == pytest.approx(m.pr) and total.f1 == pytest.approx(m.f1)
    assert m.pr == pytest.approx(3 / 4)
    assert m.rr == pytest.approx(2 / 3)
    assert m.f1 == pytest.approx(2 * 0.75 * (2 / 3) / (0.75 + 2 / 3))


def test_f1_edge_cases():
    assert MapCounts(kept_static=0, removed_static=5, removed_nc=0, kept_nc=3).f1 == 0.0
    assert math.isnan(MapCounts(kept_static=4).f1)  # no NC at all: RR undefined
    d = ScanCounts(tc=1, fc=1, fs=0).to_dict()
    assert d["iou"] == pytest.approx(0.5) and d["tc"] == 1


def test_length_mismatch_raises():
    with pytest.raises(ValueError):
        scan_counts(np.zeros(3), np.zeros(4))
    with pytest.raises(ValueError):
        map_counts(np.zeros(3), np.zeros(2))
