"""Keyframes: the detector runs on keyframes only; the scans between take its results through the map.

On the change scene of tests/worlds.py (a ray-cast ground, walls, an added and a removed box, the
sensor driving 0.5 m a scan): which scans are keyframes (distance, angle, interval), that the
detector runs on those only, and that a scan between keyframes carries the keyframe's verdicts
(the added box stays new, the removed box's evidence reaches the map filter).
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from chamelion_cli.detect.config import DetectConfig
from chamelion_cli.detect.detectors.base import get_detector
from chamelion_cli.detect.processor import FrameProcessor
from chamelion_cli.errors import InputError
from chamelion_cli.geometry.transforms import rot_z
from chamelion_cli.types import Label


def _still(scene, n=3):
    """The scene's first scan taken again and again from the same pose (a sensor standing still)."""
    first = scene.scans[0]
    return [dataclasses.replace(first, index=i, stamp_ns=first.stamp_ns + i * 100_000_000) for i in range(n)]


def _processor(scene, **values):
    config = DetectConfig(method="visibility", **values)
    return FrameProcessor(scene.prior, get_detector("visibility"), config, fused=False)


def test_keyframes_follow_distance_angle_and_interval(scene):
    proc = _processor(scene, keyframe_distance=1.0, keyframe_angle=10.0, keyframe_interval=1.0)
    pose = np.eye(4)
    keys = []
    for i, (dx, yaw, t) in enumerate(
        [(0, 0, 0.0), (0.5, 0, 0.1), (0.99, 0, 0.2), (1.0, 0, 0.3), (1.2, 9, 0.4), (1.2, 21, 0.5),
         (1.2, 21, 1.4), (1.2, 21, 1.6)]
    ):  # fmt: skip
        p = pose.copy()
        p[:3, :3] = rot_z(np.radians(yaw))
        p[0, 3] = dx
        keys.append(proc.advance(p, int(t * 1e9)).keyframe)
        assert keys[-1] == (i in (0, 3, 5, 7)), (i, keys)
    # without a keyframe distance every scan is one
    proc = _processor(scene)
    assert all(proc.advance(pose, i).keyframe for i in range(5))


def test_detector_runs_on_keyframes_only_and_their_results_are_carried(scene):
    calls = []
    every = _processor(scene)
    keyed = _processor(scene, keyframe_distance=1.0, keyframe_interval=0.0, keyframe_coverage=0.0)
    detect = keyed.detector.detect

    def counting(frame):
        calls.append(frame.index)
        return detect(frame)

    keyed.detector.detect = counting
    steps = np.diff([s.pose[0, 3] for s in scene.scans])
    assert np.allclose(steps, 0.5)  # the scene's sensor drives 0.5 m a scan
    new_every, new_kept = [], []
    for scan, role in zip(scene.scans, scene.scan_role, strict=True):
        full, kept = every.process(scan), keyed.process(scan)
        added = role == "added"
        new_every.append((full.change[added] == Label.POSITIVE).mean())
        new_kept.append((kept.change[added] == Label.POSITIVE).mean())
        assert kept.map_indices.size == full.map_indices.size
        # what was static stays static: carrying never turns a wall or the ground new
        static = (role == "wall") | (role == "ground")
        assert (kept.change[static] == Label.POSITIVE).mean() <= (
            full.change[static] == Label.POSITIVE
        ).mean() + 0.01
    assert calls == [0, 2, 4]  # moved 1.0 m at scans 2 and 4
    assert keyed.keyframes == 3 and every.keyframes == 5
    assert min(new_every) > 0.5  # the scene has a change to carry ...
    assert min(new_kept) > 0.5  # ... and the scans between keyframes keep it
    # the keyframes' evidence reaches the filter: the removed box goes in both runs, less of it
    # with keyframes (3 viewpoints instead of 5 here: 0.49 of its points against 0.66), and
    # nothing else does
    removed = scene.role == "removed"
    gone_every, gone_keyed = every.map_state.removed(), keyed.map_state.removed()
    assert gone_keyed[removed].mean() > 0.4 and gone_every[removed].mean() > gone_keyed[removed].mean()
    assert gone_keyed[~removed].mean() <= gone_every[~removed].mean() + 0.01


def test_a_scan_the_keyframe_does_not_cover_is_a_keyframe(scene):
    """A scan whose points mostly lie farther than keyframe_reach from the keyframe's (a solid-state
    pattern that never repeats) gets the detector, whatever the distance rule says."""
    first = scene.scans[0]
    shifted = dataclasses.replace(first, index=1, stamp_ns=first.stamp_ns + 1, points=first.points + 0.5)
    again = dataclasses.replace(first, index=2, stamp_ns=first.stamp_ns + 2)
    for coverage, expected in ((0.8, [True, True, True]), (0.0, [True, False, False])):
        proc = _processor(scene, keyframe_distance=1.0, keyframe_coverage=coverage)
        assert [proc.anchors_for(s).keyframe for s in (first, shifted, again)] == expected


def test_a_still_sensor_carries_every_label_exactly(scene):
    """At the keyframe's own pose every scan point has its keyframe point at distance 0, so a scan
    between keyframes gets the keyframe's labels and confidences bit for bit."""
    proc = _processor(scene, keyframe_distance=1.0, keyframe_interval=0.0)
    scans = _still(scene)
    first = proc.process(scans[0])
    for scan in scans[1:]:
        res = proc.process(scan)
        assert np.array_equal(res.change, first.change)
        assert np.array_equal(res.confidence, first.confidence)
    assert proc.keyframes == 1 and proc.uncovered == 0


def test_negative_keyframe_settings_are_refused():
    for name in (
        "keyframe_distance",
        "keyframe_angle",
        "keyframe_interval",
        "keyframe_reach",
        "keyframe_coverage",
    ):
        with pytest.raises(InputError, match=name):
            DetectConfig(**{name: -1.0})
    with pytest.raises(InputError, match="keyframe_coverage"):
        DetectConfig(keyframe_coverage=1.5)
