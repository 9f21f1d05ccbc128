"""The tracking removal's parts on their own: settings, segmentation result, verdict rules."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from chamelion_cli.mapping.accumulator import VoxelAccumulator
from chamelion_cli.mapping.removal import MapFrame, make_removal
from chamelion_cli.mapping.tracking import (
    EvidenceConfig,
    Owner,
    ProbeConfig,
    SegmentConfig,
    Segmenter,
    Track,
    TrackConfig,
    TrackerConfig,
    TrackingConfig,
    TrackingRemoval,
    TransientConfig,
)
from chamelion_cli.mapping.tracking import verdicts as v
from chamelion_cli.mapping.tracking.parts import Part, Pending, Votes
from worlds import Box, Scene, cast

EV = EvidenceConfig()
TRACKER = TrackerConfig()


def _track(hits=5, moved=2.0, dynamic=True, side=0.5) -> Track:
    return Track(
        id=7,
        x=np.zeros(4),
        P=np.eye(4),
        lo=np.zeros(3),
        hi=np.full(3, side),
        first_centre=np.zeros(3),
        first_scan=0,
        last_scan=hits,
        hits=hits,
        max_side=side,
        max_displacement=moved,
        dynamic=dynamic,
    )


def _part(points, stamp_s=0.0) -> Part:
    return Part(0, round(stamp_s * 1e9), np.asarray(points, float), None, None, np.eye(4))


def _voted(n_voxels, free, occupied, n_free, inverse=None) -> Part:
    """A probed part with one point per voxel (or ``inverse`` mapping points to voxels)."""
    inverse = np.arange(n_voxels) if inverse is None else np.asarray(inverse)
    p = _part(np.zeros((len(inverse), 3)))
    p.votes = Votes(
        np.asarray(free, np.float32), np.asarray(occupied, np.float32), np.asarray(n_free, np.int16), inverse
    )
    p.probe_k = 0
    return p


# -- settings --------------------------------------------------------------------------------------
def test_the_settings_are_frozen_and_replaced_by_section():
    cfg = TrackingConfig()
    with pytest.raises(dataclasses.FrozenInstanceError):
        cfg.probe.window = 3  # type: ignore[misc]
    off = dataclasses.replace(cfg, probe=dataclasses.replace(cfg.probe, enabled=False))
    assert not off.probe.enabled and cfg.probe.enabled
    assert off.segment == cfg.segment and off == TrackingConfig(probe=ProbeConfig(enabled=False))


def test_make_removal_takes_the_method_settings_only():
    acc = VoxelAccumulator(0.1)
    cfg = TrackingConfig(segment=SegmentConfig(ground="patchwork"))
    method = make_removal("tracking", acc, cfg)
    assert isinstance(method, TrackingRemoval) and method.config is cfg
    assert make_removal("tracking", acc).config == TrackingConfig()
    with pytest.raises(TypeError, match="TrackingConfig"):
        make_removal("tracking", acc, {"see_through": False})
    with pytest.raises(TypeError, match="takes no settings"):
        make_removal("none", acc, cfg)


def test_build_map_settles_empty_directions_and_objects():
    from chamelion_cli.mapping.build import CropOptions, _tracking_config

    cropped = _tracking_config(None, CropOptions(max_range=30.0), True, 50, 1.5)
    assert cropped.probe.empty_is_free is False
    assert cropped.objects.collect and cropped.objects.min_points == 50 and cropped.objects.max_side == 1.5
    explicit = TrackingConfig(probe=ProbeConfig(empty_is_free=True))
    assert _tracking_config(explicit, CropOptions(max_range=30.0), False, 50, 1.5) is explicit
    assert _tracking_config(None, CropOptions(), False, 50, 1.5) == TrackingConfig()


# -- segmentation ----------------------------------------------------------------------------------
def _frame(scene: Scene) -> MapFrame:
    sensor, labels = cast(
        scene, (0.0, 0.0, 1.8), 0.0, beams=32, fov=(-25.0, 15.0), azimuths=900, max_range=30.0
    )
    pose = np.eye(4)
    pose[:3, 3] = (0.0, 0.0, 1.8)
    return MapFrame(0, 0, pose, sensor, sensor.astype(np.float64) + pose[:3, 3], labels)


def test_segmentation_gives_each_point_an_owner():
    walker = Box((6.0, 0.0, 0.0), (0.5, 0.5, 1.7), label=251)
    wall = Box((0.0, -10.0, 0.0), (30.0, 1.0, 2.0))
    frame = _frame(Scene([walker, wall]))
    # no splitting of large clusters: the sparse rings cut this wall into walker-wide pieces
    seg = Segmenter(SegmentConfig(split_cell=None))(frame)
    pts = frame.points_map
    n = len(pts)
    assert seg.owner.shape == (n,) and seg.owner.dtype == np.int64
    assert {int(o) for o in seg.owner if o < 0} <= {Owner.MAP, Owner.STRAY, Owner.LARGE}
    assert not seg.of(Owner.CLUSTERED).size  # every cluster went to a detection or stayed large
    # the walker is one detection, the whole body of it; the wall is too large to track
    body = np.flatnonzero((frame.labels == 251) & (pts[:, 2] > 0.3))
    assert len(body) > 20
    j = int(seg.owner[body[0]])
    assert j >= 0 and (seg.owner[body] == j).all()
    assert len(seg.detections) == len(seg.indices) == len(seg.body)
    np.testing.assert_array_equal(np.sort(seg.indices[j]), np.flatnonzero(seg.owner == j))
    assert 0 < seg.body[j] <= len(seg.indices[j])
    w_lo, w_hi = wall.bounds(0.0)
    on_wall = ((pts >= w_lo - 0.01) & (pts <= w_hi + 0.01)).all(axis=1) & (pts[:, 2] > 0.5)
    assert on_wall.sum() > 100 and (seg.owner[on_wall] == Owner.LARGE).all()
    floor = np.abs(pts[:, 2]) < 1e-3
    far_floor = floor & (np.linalg.norm(pts[:, :2] - [6.0, 0.0], axis=1) > 1.5)
    assert (seg.owner[far_floor] == Owner.MAP).all()
    assert np.isfinite(seg.height[floor]).all() and np.abs(seg.height[floor]).max() < 0.05


def test_segmentation_takes_the_floor_under_a_walker_only_when_asked():
    walker = Box((6.0, 0.0, 0.0), (0.5, 0.5, 1.7), label=251)
    frame = _frame(Scene([walker]))
    on = Segmenter(SegmentConfig(floor_margin=1.0))(frame)
    off = Segmenter(SegmentConfig(floor_margin=-1.0))(frame)
    j = int(on.owner[np.flatnonzero(frame.labels == 251)[0]])
    assert j >= 0 and len(on.detections) == len(off.detections)
    assert off.body == [len(idx) for idx in off.indices]  # nothing from the floor
    floor_taken = on.indices[j][on.body[j] :]
    assert len(floor_taken) > 0 and (np.abs(frame.points_map[floor_taken, 2]) < 0.05).all()


# -- verdicts --------------------------------------------------------------------------------------
def test_far_votes_decide_once_there_are_enough():
    assert v.evidence((1, 9, 3, 2), EV) == (1, 9, EV.free_share)
    assert v.evidence((1, 9, 6, 2), EV) == (6, 2, EV.far_free_share)


def test_old_place_occupied_needs_enough_votes():
    assert v.old_place_occupied((1, 9, 0, 0), EV)
    assert not v.old_place_occupied((4, 6, 0, 0), EV)  # 40 % free: a mover's near votes
    assert not v.old_place_occupied((0, 5, 0, 0), EV)  # too few votes to say
    assert v.old_place_occupied((9, 1, 4, 6), EV)  # the far votes: a surface seen sliding


def test_is_dynamic_checks_the_motion_rule_against_the_votes():
    assert v.is_dynamic(_track(), v.NO_VOTES, TRACKER, EV)
    assert not v.is_dynamic(_track(hits=2), v.NO_VOTES, TRACKER, EV)
    assert not v.is_dynamic(_track(moved=0.4), v.NO_VOTES, TRACKER, EV)
    assert not v.is_dynamic(_track(), (1, 9, 0, 0), TRACKER, EV)  # sliding surface
    # too large for the motion rule: a mover only where its old place is clearly free
    big = _track(dynamic=False, side=3.0)
    assert not v.is_dynamic(big, v.NO_VOTES, TRACKER, EV)
    assert v.is_dynamic(big, (8, 2, 0, 0), TRACKER, EV)
    assert not v.is_dynamic(big, (6, 4, 10, 0), TRACKER, EV)  # far votes do not confirm


def test_sheets_and_walkers():
    rng = np.random.default_rng(0)
    seg = SegmentConfig()
    sheet = np.column_stack([rng.uniform(0, 1, 50), rng.normal(0, 0.002, 50), rng.uniform(0, 1.5, 50)])
    blob = rng.uniform([0, 0, 0], [0.4, 0.3, 1.7], (50, 3))
    assert v.is_sheet(sheet, seg) is True
    assert v.is_sheet(blob, seg) is False
    assert v.is_sheet(blob[:3], seg) is None
    assert v.is_sheet(sheet, SegmentConfig(thin_side=0)) is None
    assert v.walker_like(blob, seg) and not v.walker_like(sheet, seg)
    assert not v.walker_like(blob * [5, 1, 1], seg)  # 2 m wide
    assert not v.walker_like(blob[:0], seg)
    assert v.walker_like(sheet[:3], seg)  # too few points to call it a sheet
    assert v.is_thin(Pending(sheet=[True, True, False]))
    assert not v.is_thin(Pending(sheet=[True, False, False]))
    assert not v.is_thin(Pending(sheet=[True, True]))
    # a part too small to tell goes by the rest of its track: walker-like when most of it is
    assert v.walker_parts([_part(blob), _part(sheet), _part(sheet), _part(blob[:2])], seg) == [
        True,
        False,
        False,
        False,
    ]
    assert v.walker_parts([_part(blob), _part(blob), _part(blob[:2])], seg) == [True, True, True]


def test_thin_tracks_move_only_where_their_place_is_clearly_free():
    assert v.thin_moved((0, 0, 9, 1), EV)
    assert not v.thin_moved((0, 0, 6, 4), EV)  # a mesh fence passes about half the rays
    thin = Pending(parts=[_part(np.zeros((1, 3)))], sheet=[True, True, True])
    kw = {"tracker": TRACKER, "cfg": TrackConfig(), "evidence_cfg": EV, "probe": ProbeConfig()}
    assert v.is_mover(_track(), Pending(), (0, 0, 6, 4), **kw)
    assert not v.is_mover(_track(), thin, (0, 0, 6, 4), **kw)
    assert v.is_mover(_track(), thin, (0, 0, 9, 1), **kw)


def test_a_young_track_cut_off_by_the_end_goes_by_its_pace():
    young = _track(dynamic=False, moved=0.6)
    pend = Pending(parts=[_part(np.zeros((1, 3)), 0.0), _part(np.zeros((1, 3)), 1.0)])
    cfg = TrackConfig()
    assert v.cut_short(young, pend, v.NO_VOTES, TRACKER, cfg, EV)
    assert not v.cut_short(young, pend, (1, 9, 0, 0), TRACKER, cfg, EV)  # still there
    assert not v.cut_short(young, pend, v.NO_VOTES, TRACKER, TrackConfig(end_min_speed=0), EV)
    assert not v.cut_short(_track(dynamic=False, moved=0.4), pend, v.NO_VOTES, TRACKER, cfg, EV)  # slow
    old = Pending(parts=[_part(np.zeros((1, 3)), 0.0), _part(np.zeros((1, 3)), 3.0)])
    assert not v.cut_short(_track(dynamic=False, moved=3.0), old, v.NO_VOTES, TRACKER, cfg, EV)
    kw = {"tracker": TRACKER, "cfg": cfg, "evidence_cfg": EV, "probe": ProbeConfig()}
    assert v.is_mover(young, pend, v.NO_VOTES, at_end=True, **kw)
    assert not v.is_mover(young, pend, v.NO_VOTES, **kw)


def test_see_through_votes_point_by_point():
    probe, tr = ProbeConfig(), TransientConfig()
    # voxel 0 seen through, 1 occupied, 2 free but from one scan only; points 3 and 4 in voxel 0
    part = _voted(3, [5, 0, 1], [1, 4, 0], [5, 0, 1], inverse=[0, 1, 2, 0, 0])
    np.testing.assert_array_equal(v.seen_through(part, probe, tr), [True, False, False, True, True])
    # with part_share, a part voted mostly occupied keeps its points
    assert not v.seen_through(part, ProbeConfig(part_share=0.6), tr).any()
    assert not v.seen_through(_part(np.zeros((2, 3))), probe, tr).any()  # no votes
    # votes cast after its track ended clear a walker who stood still
    stood = _voted(2, [3, 3], [9, 9], [3, 3])
    stood.votes_at_end = _voted(2, [0, 3], [9, 5], [0, 3]).votes
    np.testing.assert_array_equal(v.seen_through(stood, probe, tr), [True, False])
    assert not v.seen_through(stood, probe, TransientConfig(after_min_free=4)).any()


def test_a_track_mostly_seen_through_is_dynamic():
    probe = ProbeConfig()
    gone = _voted(4, [5, 5, 5, 0], [0, 0, 0, 5], [5, 5, 5, 0])
    kept = _voted(4, [5, 0, 0, 0], [0, 5, 5, 5], [5, 0, 0, 0])
    assert v.mostly_seen_through([gone, _part(np.zeros((3, 3)))], probe)
    assert not v.mostly_seen_through([kept], probe)
    assert not v.mostly_seen_through([gone], ProbeConfig(track_share=0))
    kw = {"tracker": TRACKER, "cfg": TrackConfig(), "evidence_cfg": EV, "probe": probe}
    assert v.is_mover(_track(hits=1), Pending(parts=[gone]), v.NO_VOTES, **kw)
