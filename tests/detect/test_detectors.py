"""Each classical detector on a tiny ray-cast world with a known answer.

The world (the change scene of tests/worlds.py): ground, a back wall, a shield wall hiding an
OCCLUDED box, a REMOVED box (in the map only) and an ADDED box (in the scans only). The sensor
drives past for five scans.
"""

from __future__ import annotations

import numpy as np
import pytest

from chamelion_cli.detect.config import DetectConfig
from chamelion_cli.detect.decision import decide_scan
from chamelion_cli.detect.detectors.base import (
    DEFAULT_METHOD,
    DetectionOutput,
    UnknownMethodError,
    available_methods,
    get_detector,
    register_detector,
    unregister_detector,
)
from chamelion_cli.detect.detectors.learned import default_weights_path
from chamelion_cli.detect.evidence import fused_map_confidence
from chamelion_cli.detect.processor import FrameProcessor
from chamelion_cli.errors import InputError
from chamelion_cli.types import Label, PriorMap, Scan

METHODS = ["occupancy", "visibility"]


@pytest.fixture(scope="module", params=METHODS)
def processed(request, scene):
    method = request.param
    proc = FrameProcessor(scene.prior, get_detector(method), DetectConfig(method=method))
    results = [proc.process(s) for s in scene.scans]
    return method, proc, results


def test_added_box_is_positive_change(processed, scene):
    method, _, results = processed
    for res, role in zip(results, scene.scan_role, strict=True):
        added = role == "added"
        assert added.sum() > 100  # the box is in view
        recall = np.mean(res.change[added] == Label.POSITIVE)
        # the lowest part of the box sits within a voxel / static distance of the map's ground
        assert recall > (0.3 if method == "occupancy" else 0.6), recall


def test_static_scene_is_not_change(processed, scene):
    _, _, results = processed
    for res, role in zip(results, scene.scan_role, strict=True):
        static = (role == "ground") | (role == "wall")
        assert np.mean(res.change[static] == Label.POSITIVE) < 0.005


def test_removed_box_is_removed_and_static_map_kept(processed, scene):
    _, proc, _ = processed
    removed = proc.map_state.removed()
    assert removed[scene.role == "removed"].mean() > 0.5
    for role in ("ground", "wall"):
        assert removed[scene.role == role].mean() < 0.001, role


def test_occluded_box_is_not_called_removed(processed, scene):
    _, proc, results = processed
    occ = scene.role == "occluded"
    assert not proc.map_state.removed()[occ].any()
    # and it was never "seen through": no frame gave it confident gone-evidence
    for res in results:
        local = np.isin(res.map_indices, np.flatnonzero(occ))
        out = res.output
        assert not np.any((out.p_removed[local] > 0.5) & (out.map_confidence[local] > 0.5))


def test_never_observed_points_keep_the_prior(processed, scene):
    _, proc, _ = processed
    unobserved = ~proc.map_state.observed()
    assert unobserved.sum() > 1000  # ground far away / behind walls
    assert np.allclose(proc.map_state.posterior()[unobserved], proc.map_state.config.prior, atol=1e-6)
    assert not proc.map_state.removed()[unobserved].any()


def test_invalid_and_out_of_range_points_are_unknown(scene):
    scan = scene.scans[0]
    pts = scan.points.copy()
    pts[:5] = np.nan
    far = np.array([[80.0, 0.0, 0.0]], dtype=np.float32)
    pts = np.concatenate([pts, far])
    s = Scan(0, scan.stamp_ns, scan.frame_id, pts, pose=scan.pose)
    for method in METHODS:
        proc = FrameProcessor(scene.prior, get_detector(method), DetectConfig(method=method, max_range=40.0))
        res = proc.process(s)
        assert (res.change[:5] == Label.UNKNOWN).all()
        assert res.change[-1] == Label.UNKNOWN
        assert res.change.shape == (len(pts),)
        assert set(np.unique(res.change[5:-1]).tolist()) <= {0, 1}


def test_decide_scan_rule():
    p = np.array([0.9, 0.9, 0.4, 0.51, 0.5, 0.9])
    c = np.array([0.1, 0.6, 0.0, 0.49, 0.0, 0.0])
    valid = np.array([True, True, True, True, True, False])
    assert decide_scan(p, c, valid, tau_scan=0.5, tau_change=0.5).tolist() == [1, 0, 0, 1, 0, 255]
    # a lower class threshold calls the 0.4 and 0.5 points new too, the confidence gate still holds
    assert decide_scan(p, c, valid, tau_scan=0.5, tau_change=0.3).tolist() == [1, 0, 1, 1, 1, 255]


def test_registry_and_protocol():
    assert set(METHODS) <= set(available_methods())
    assert DEFAULT_METHOD in available_methods()
    with pytest.raises(UnknownMethodError, match="unknown detection method 'nope'"):
        get_detector("nope")
    with pytest.raises(InputError, match="unknown option"):
        get_detector("visibility", not_an_option=1)
    assert get_detector("occupancy", voxel="0.2").options.voxel == pytest.approx(0.2)

    # the decorator, and its undo (so that the name does not leak into the other tests)
    @register_detector
    class Constant:
        name = "test-constant"

        def prepare(self, prior_map, config):
            self.n_map = prior_map.num_points

        def detect(self, frame):
            return DetectionOutput(
                np.ones(frame.num_points),
                np.zeros(frame.num_points),
                np.ones(frame.num_map_points),
                np.ones(frame.num_map_points),
            )

    try:
        assert "test-constant" in available_methods()
        assert isinstance(get_detector("test-constant"), Constant)
    finally:
        assert unregister_detector("test-constant") is Constant
    assert "test-constant" not in available_methods()
    assert unregister_detector("test-constant") is None
    with pytest.raises(ValueError, match="built-in"):
        unregister_detector("occupancy")


def test_nan_map_points_are_kept_in_order_and_never_judged(scene):
    pts = scene.prior.points.copy()
    nan_rows = np.arange(0, len(pts), 1000)
    pts[nan_rows] = np.nan
    prior = PriorMap(pts, dict(scene.prior.fields))
    for method in METHODS:
        proc = FrameProcessor(prior, get_detector(method), DetectConfig(method=method))
        res = [proc.process(s) for s in scene.scans]
        assert not np.isin(nan_rows, np.concatenate([r.map_indices for r in res])).any()
        change, post = proc.map_change()
        assert change.shape == (len(pts),) and post.shape == (len(pts),)
        assert (change[nan_rows] == 0).all()
        assert np.allclose(post[nan_rows], proc.map_state.config.prior)
        removed = (change == 2) & (scene.role == "removed")
        assert removed.sum() > 0.3 * np.count_nonzero(scene.role == "removed")


def _learned_frame(scene, scan, **options):
    """One frame through the shipped network (no map cache), with these detector options."""
    det = get_detector("chamelion", threads=1, cache_margin=0.0, **options)
    frame = FrameProcessor(scene.prior, det, DetectConfig(method="chamelion")).make_frame(scan)
    return frame, det.detect(frame).check(frame)


@pytest.mark.skipif(not default_weights_path().is_file(), reason="shipped weights not built yet")
def test_learned_map_points_beyond_map_max_range_give_no_evidence(scene):
    scan = scene.scans[0]
    frame, full = _learned_frame(scene, scan, map_max_range=0.0)
    _, gated = _learned_frame(scene, scan, map_max_range=8.0)
    far = np.linalg.norm(frame.map_points.astype(np.float64) - scan.pose[:3, 3], axis=1) > 8.0
    assert 0 < far.sum() < len(far)  # the reach splits this crop
    assert (full.map_confidence[far] > 0).any()  # without the limit far points do get evidence
    assert (gated.map_confidence[far] == 0).all()
    # nearer points, and everything about the scan, are exactly what the unlimited run gave
    np.testing.assert_array_equal(gated.map_confidence[~far], full.map_confidence[~far])
    np.testing.assert_array_equal(gated.p_removed, full.p_removed)
    np.testing.assert_array_equal(gated.p_change, full.p_change)


class _Blind:
    """Sees nothing: every scan point static, every map point "still here" but never confident.

    Registered only for the tests that take the ``blind`` fixture.
    """

    name = "test-blind"

    def prepare(self, prior_map, config):
        pass

    def detect(self, frame):
        return DetectionOutput(
            np.full(frame.num_points, 0.2),
            np.zeros(frame.num_points),
            np.zeros(frame.num_map_points),
            np.zeros(frame.num_map_points),
        )


@pytest.fixture
def blind(registered_detector) -> type:
    return registered_detector(_Blind)


def test_evidence_fusion_adds_visibility_evidence(scene, blind):
    def run_with(**kw):
        proc = FrameProcessor(
            scene.prior, get_detector("test-blind"), DetectConfig(method="test-blind", **kw)
        )
        return proc, [proc.process(s) for s in scene.scans]

    vis = FrameProcessor(scene.prior, get_detector("visibility"), DetectConfig(method="visibility"))
    vis_res = [vis.process(s) for s in scene.scans]
    off, off_res = run_with()
    assert off.fusion is None
    assert not any((r.change == Label.POSITIVE).any() for r in off_res) and not off.map_state.removed().any()
    # Full scan fusion gives the visibility detector's P(change); half gives the mean of both.
    full, full_res = run_with(fuse_scan=1.0)
    _, half_res = run_with(fuse_scan=0.5, tau_change=0.3)
    for v, f, h, s in zip(vis_res, full_res, half_res, scene.scans, strict=True):
        valid = s.valid
        np.testing.assert_allclose(f.p_change[valid], v.p_change[valid], atol=1e-6)
        np.testing.assert_allclose(h.p_change[valid], 0.5 * 0.2 + 0.5 * v.p_change[valid], atol=1e-6)
        # the confidence gate stays the main detector's (here 0 everywhere: never gated)
        np.testing.assert_array_equal(
            f.change, decide_scan(v.p_change, np.zeros(len(valid)), valid, 0.5, 0.5)
        )
        mean = 0.5 * 0.2 + 0.5 * v.p_change
        np.testing.assert_array_equal(h.change, decide_scan(mean, np.zeros(len(valid)), valid, 0.5, 0.3))
    assert not full.map_state.removed().any()  # scan fusion alone leaves the map to the main detector
    # Map fusion: the visibility detector's see-through evidence removes the gone box, the static map stays.
    fm, _ = run_with(fuse_map=1.0)
    removed = fm.map_state.removed()
    np.testing.assert_array_equal(removed, vis.map_state.removed())
    assert removed[scene.role == "removed"].mean() > 0.5
    assert removed[(scene.role == "ground") | (scene.role == "wall")].mean() < 0.001
    # the visibility detector never fuses with itself
    assert FrameProcessor(scene.prior, get_detector("visibility"), DetectConfig(fuse_map=1.0)).fusion is None


def test_fused_map_evidence_stops_at_its_reach(scene, blind):
    # The gone box's distance from the sensor over the session: a reach short of it keeps its points.
    box = scene.prior.points[scene.role == "removed"].astype(np.float64)
    dist = [np.linalg.norm(box - s.pose[:3, 3], axis=1) for s in scene.scans]
    near, far = min(d.min() for d in dist), max(d.max() for d in dist)
    assert far < 20.0  # the default reach covers it (the removal above)

    def removed_with(reach):
        cfg = DetectConfig(method="test-blind", fuse_map=1.0, fuse_map_range=reach)
        proc = FrameProcessor(scene.prior, get_detector("test-blind"), cfg)
        for s in scene.scans:
            proc.process(s)
        return proc.map_state.removed()

    unlimited = removed_with(0.0)
    assert unlimited[scene.role == "removed"].mean() > 0.5
    assert not removed_with(0.9 * near)[scene.role == "removed"].any()
    np.testing.assert_array_equal(
        removed_with(far + 1.0)[scene.role == "removed"], unlimited[scene.role == "removed"]
    )
    # the helper itself: points beyond the reach lose their confidence, nearer ones keep it exactly
    pts = np.array([[1.0, 0, 0], [0, 4.9, 0], [0, 0, 5.1], [30.0, 0, 0]], np.float32)
    conf = np.array([0.3, 0.6, 0.9, 1.0], np.float32)
    got = fused_map_confidence(conf, pts, np.zeros(3), 5.0)
    np.testing.assert_array_equal(got, np.array([0.3, 0.6, 0.0, 0.0], np.float32))
    np.testing.assert_array_equal(fused_map_confidence(conf, pts, np.zeros(3), 0.0), conf)
    with pytest.raises(InputError):
        DetectConfig(fuse_map_range=-1.0)


@pytest.mark.skipif(not default_weights_path().is_file(), reason="shipped weights not built yet")
def test_learned_map_points_outside_the_field_of_view_give_no_evidence(scene):
    # A solid-state-like scan: only the returns within 35 degrees of the sensor's forward axis.
    full_scan = scene.scans[0]
    az = np.degrees(np.arctan2(full_scan.points[:, 1], full_scan.points[:, 0]))
    keep = np.abs(az) < 35.0
    scan = Scan(0, full_scan.stamp_ns, "lidar", full_scan.points[keep], pose=full_scan.pose)
    frame, free = _learned_frame(scene, scan, fov_res=0.0)
    _, gated = _learned_frame(scene, scan, fov_res=1.0)
    rel = (frame.map_points.astype(np.float64) - scan.pose[:3, 3]) @ scan.pose[:3, :3]
    map_az = np.degrees(np.arctan2(rel[:, 1], rel[:, 0]))
    map_el = np.degrees(np.arctan2(rel[:, 2], np.hypot(rel[:, 0], rel[:, 1])))
    # the test sensor's beams span elevations -25..10 degrees (conftest.cast): below them, e.g. the
    # floor right around the sensor, lies outside the field of view too
    outside = np.abs(map_az) > 40.0
    inside = (np.abs(map_az) < 30.0) & (map_el > -24.0) & (map_el < 9.0)
    assert outside.sum() > 100 and inside.sum() > 100
    # the network alone does take map points beside the cone as observed ...
    assert (free.map_confidence[outside] > 0).any()
    # ... the learned field of view gives them none, and leaves the cone's points as they were
    assert (gated.map_confidence[outside] == 0).all()
    assert (gated.map_confidence[map_el < -27.0] == 0).all()  # nor the floor under the lowest beam
    np.testing.assert_array_equal(gated.map_confidence[inside], free.map_confidence[inside])
    np.testing.assert_array_equal(gated.p_removed, free.p_removed)
    np.testing.assert_array_equal(gated.p_change, free.p_change)


@pytest.mark.skipif(not default_weights_path().is_file(), reason="shipped weights not built yet")
def test_learned_field_of_view_is_the_frames_own(scene):
    # A rosette covers its cone only partly in one frame: the view is this frame's returns, not
    # every direction an earlier frame of the session looked in.
    full_scan = scene.scans[0]
    az = np.degrees(np.arctan2(full_scan.points[:, 1], full_scan.points[:, 0]))

    def cone(lo, hi):
        keep = (az > lo) & (az < hi)
        return Scan(0, full_scan.stamp_ns, "lidar", full_scan.points[keep], pose=full_scan.pose)

    det = get_detector("chamelion", threads=1, cache_margin=0.0)
    proc = FrameProcessor(scene.prior, det, DetectConfig(method="chamelion"))
    wide = proc.make_frame(cone(-35.0, 35.0))
    det.detect(wide)  # an earlier frame that looked at the whole cone
    half = proc.make_frame(cone(-35.0, 0.0))
    out = det.detect(half).check(half)
    rel = (half.map_points.astype(np.float64) - full_scan.pose[:3, 3]) @ full_scan.pose[:3, :3]
    map_az = np.degrees(np.arctan2(rel[:, 1], rel[:, 0]))
    right = (map_az > 5.0) & (map_az < 30.0)
    assert right.sum() > 100
    assert (out.map_confidence[right] == 0).all()  # not looked at by this frame: no evidence
    _, free = _learned_frame(scene, cone(-35.0, 0.0), fov_res=0.0)
    left = (map_az < -5.0) & (map_az > -30.0)
    assert (free.map_confidence[right] > 0).any()  # what the network alone would have counted
    assert (out.map_confidence[left] > 0).any()


def test_learned_fov_res_is_validated():
    with pytest.raises(InputError):
        get_detector("chamelion", fov_res=-1)
