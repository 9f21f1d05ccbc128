"""build_map end to end on a ray-cast session with pedestrians, a parked and a walking object."""

from __future__ import annotations

import json

import numpy as np
import pytest

from chamelion_cli.errors import InputError, OutputExistsError, PoseError
from chamelion_cli.io.pcd import read_pcd, write_pcd
from chamelion_cli.mapping.build import CropOptions, build_map
from chamelion_cli.mapping.object_db import load_object_db
from chamelion_cli.score.map_cleaning import score_map_cleaning
from worlds import Box, Scene, session

PARKED = Box((4.0, 5.0, 0.0), (1.0, 0.8, 1.0))  # a crate that never moves
WALKING = Box((14.0, 6.0, 0.0), (1.0, 0.8, 1.0), (-0.9, 0.0, 0.0), 251)  # the same crate, pushed along


def _scene() -> Scene:
    return Scene(
        [
            Box((10.0, 3.0, 0.0), (0.5, 0.5, 1.7), (0.0, -1.2, 0.0), 251),
            Box((6.0, -4.0, 0.0), (0.5, 0.5, 1.7), (0.8, 0.8, 0.0), 251),
            Box((20.0, -2.0, 0.0), (0.5, 0.5, 1.7), (-1.3, 0.0, 0.0), 251),
            PARKED,
            WALKING,
            Box((0.0, -12.0, 0.0), (60.0, 1.0, 3.0)),  # a wall
            Box((-8.0, 4.0, 0.0), (4.0, 1.8, 1.5)),  # a parked car: too big for the database
            Box((15.0, -5.0, 0.0), (0.3, 0.3, 3.0)),  # a pole
        ]
    )


@pytest.fixture(scope="module")
def scans():
    path = np.stack([np.linspace(0.0, 5.0, 50), np.zeros(50)], axis=1)
    return session(_scene(), path, beams=32, fov=(-25.0, 15.0), azimuths=900)


@pytest.fixture(scope="module")
def raw(scans):
    pts = np.concatenate([s.points_in_map() for s in scans])
    lab = np.concatenate([s.fields["label"] for s in scans]).astype(np.int64)
    return pts, lab


@pytest.fixture(scope="module")
def tracked(scans, tmp_path_factory):
    out = tmp_path_factory.mktemp("tracked")
    summary = build_map(scans, out / "prior.pcd", objects_dir=out / "objects", carry_labels=True)
    return summary, read_pcd(out / "prior.pcd"), out


def _inside(points, box: Box, t0: float, t1: float, margin: float = 0.05, above: float = 0.1):
    """Points within the volume a box sweeps between t0 and t1 (ground layer excluded)."""
    lo0, hi0 = box.bounds(t0)
    lo1, hi1 = box.bounds(t1)
    lo = np.minimum(lo0, lo1) - margin
    hi = np.maximum(hi0, hi1) + margin
    lo[2] = above
    return ((points >= lo) & (points <= hi)).all(axis=1)


@pytest.mark.slow
def test_tracking_keeps_static_and_drops_pedestrians(tracked, raw):
    summary, prior, _ = tracked
    score = score_map_cleaning(prior.points, *raw)
    # Targets are SA >= 0.98, DA >= 0.95; two of these walkers cross paths and merge for a while:
    # the track verdict alone reaches DA 0.94 here, the see-through test of the merged walkers'
    # points 0.98.
    assert score.sa >= 0.99, score
    assert score.da >= 0.97, score
    # Point-level (DynamicMap Benchmark) numbers are lower for DA: feet share the ground voxels.
    point = score_map_cleaning(prior.points, *raw, unit="point")
    assert point.sa >= 0.98 and point.da >= 0.9, point
    assert summary.scans == 50
    assert summary.hd_removal == "tracking"
    assert summary.dynamic_tracks >= 4  # three pedestrians and the pushed crate
    assert summary.voxels == prior.num_points
    assert summary.points_removed > 0
    assert summary.points_mapped == summary.points_in  # no crop asked for


@pytest.mark.slow
def test_map_fields_observations_and_carried_labels(tracked, raw):
    _, prior, _ = tracked
    assert set(prior.fields) == {"observations", "label"}
    obs = prior.fields["observations"]
    assert obs.min() >= 1 and obs.max() <= 50
    # Ground right under the sensor path is seen by many scans; most voxels are static.
    lab = prior.fields["label"]
    assert np.mean(lab == 0) > 0.99
    # Each built point is the centroid of its voxel: it lies inside that voxel of the raw map.
    from chamelion_cli.geometry.voxels import pack_keys, voxel_coords

    raw_keys = np.unique(pack_keys(voxel_coords(raw[0], 0.1)))
    assert np.isin(pack_keys(voxel_coords(prior.points, 0.1)), raw_keys).all()


@pytest.mark.slow
def test_parked_object_stays_walking_object_leaves(tracked, scans):
    _, prior, out = tracked
    t_end = scans[-1].stamp_ns * 1e-9
    assert _inside(prior.points, PARKED, 0, 0).sum() > 50
    # Of the voxels the pushed crate ever filled, a handful at most stay (isolated corner hits).
    from chamelion_cli.geometry.voxels import pack_keys, voxel_coords

    raw_pts = np.concatenate([s.points_in_map() for s in scans])
    swept = np.unique(pack_keys(voxel_coords(raw_pts[_inside(raw_pts, WALKING, 0, t_end)], 0.1)))
    left = _inside(prior.points, WALKING, 0, t_end).sum()
    assert len(swept) > 300
    assert left <= 0.02 * len(swept), (left, len(swept))
    db = load_object_db(out / "objects")
    index = json.loads((out / "objects" / "index.json").read_text())
    assert index["format"] == "chamelion-object-db" and index["version"] == 1
    assert len(db) == len(index["objects"]) >= 1
    objects = list(db)
    bases = np.array([o.base for o in objects])
    # The parked crate is in the database, recentred at its base ...
    d = np.hypot(bases[:, 0] - PARKED.start[0], bases[:, 1] - PARKED.start[1])
    crate = objects[int(np.argmin(d))]
    assert d.min() < 0.3 and abs(crate.base[2]) < 0.1
    acc = crate.accumulated
    assert abs(acc[:, 2].min()) < 1e-5
    assert np.all(np.abs(acc[:, :2]) <= np.array([0.5, 0.4]) + 0.2)
    assert crate.points_seen >= 1000 and np.all(crate.size <= 2.0)
    assert len(crate.snapshots) >= 3
    snap = crate.snapshots[0]
    # the sensor position is stored in the object frame
    sensor_map = scans[snap.scan_index].pose[:3, 3]
    np.testing.assert_allclose(snap.sensor_position, sensor_map - crate.base, atol=1e-6)
    assert snap.intensity is not None and len(snap.intensity) == len(snap.points)
    assert snap.labels is not None and np.all(snap.labels == 0)
    # ... and nothing that walked is.
    for o in objects:
        assert not (abs(o.base[1] - WALKING.start[1]) < 0.6 and o.base[0] > 9.0), o.base
        for s in o.snapshots:
            assert s.labels is not None and np.mean(s.labels == 251) < 0.05
    # neither the car (side > 2 m) nor the wall
    assert np.all([np.all(o.size <= 2.0) for o in objects])


@pytest.mark.slow
def test_none_and_dufomap_beside_tracking(scans, raw, tmp_path):
    s_none = build_map(scans, tmp_path / "none.pcd", hd_removal="none")
    none = score_map_cleaning(read_pcd(tmp_path / "none.pcd").points, *raw)
    assert none.sa == 1.0 and none.da == 0.0
    assert s_none.points_removed == 0 and s_none.dynamic_tracks == 0
    # DUFOMap casts every ray: every other scan keeps this test quick.
    sub = scans[::2]
    s_dufo = build_map(sub, tmp_path / "dufo.pcd", hd_removal="dufomap")
    sub_raw = np.concatenate([s.points_in_map() for s in sub])
    sub_lab = np.concatenate([s.fields["label"] for s in sub])
    dufo = score_map_cleaning(read_pcd(tmp_path / "dufo.pcd").points, sub_raw, sub_lab)
    assert dufo.sa >= 0.98 and dufo.da > 0.45, dufo
    assert s_dufo.points_removed > 0 and s_dufo.voxels < s_none.voxels


def test_crop_by_range_and_height(scans, tmp_path):
    crop = CropOptions(min_range=2.0, max_range=12.0, max_height=-0.5)
    s = build_map(scans[:5], tmp_path / "c.pcd", hd_removal="none", crop=crop)
    pts = read_pcd(tmp_path / "c.pcd").points.astype(float)
    assert 0 < s.points_mapped < s.points_in
    # every kept point was within 12 m of some sensor position and 0.5 m below it
    origins = np.array([sc.pose[:3, 3] for sc in scans[:5]])
    d = np.linalg.norm(pts[:, None] - origins[None], axis=2).min(axis=1)
    assert d.max() <= 12.0 + 0.1
    assert pts[:, 2].max() <= 1.8 - 0.5 + 0.1


def test_bad_inputs_raise_typed_errors(scans, tmp_path):
    import copy

    no_pose = [copy.copy(s) for s in scans[:2]]
    no_pose[1].pose = None
    with pytest.raises(PoseError, match="no pose"):
        build_map(no_pose, tmp_path / "a.pcd")
    assert not (tmp_path / "a.pcd").exists()
    with pytest.raises(InputError, match="no scans"):
        build_map([], tmp_path / "b.pcd")
    (tmp_path / "file").write_text("x")
    with pytest.raises(InputError, match="not a directory"):
        build_map(scans[:2], tmp_path / "c.pcd", objects_dir=tmp_path / "file")
    with pytest.raises(InputError, match="tracks objects"):
        build_map(scans[:2], tmp_path / "d.pcd", hd_removal="none", objects_dir=tmp_path / "db")
    with pytest.raises(InputError, match="unknown high-dynamic removal"):
        build_map(scans[:2], tmp_path / "e.pcd", hd_removal="magic")
    write_pcd(tmp_path / "exists.pcd", np.zeros((1, 3), np.float32))
    with pytest.raises(OutputExistsError):
        build_map(scans[:2], tmp_path / "exists.pcd")
    with pytest.raises(InputError, match=r"not a directory"):
        load_object_db(tmp_path / "file")
    (tmp_path / "broken").mkdir()
    (tmp_path / "broken" / "index.json").write_text("{not json")
    with pytest.raises(InputError, match="unreadable"):
        load_object_db(tmp_path / "broken")
    assert not list(tmp_path.glob(".*partial*"))  # no half-written database left behind


def test_a_registered_method_is_found_by_name(scans, tmp_path):
    from chamelion_cli.mapping.removal import REMOVAL_METHODS, HighDynamicRemoval, register_removal

    @register_removal
    class DropHigh(HighDynamicRemoval):
        """Keeps only points below 1 m: a stand-in for a third-party method."""

        name = "test-drop-high"

        def add(self, frame):
            low = frame.points_map[:, 2] < 1.0
            self.acc.add(frame.points_map[low], scan=frame.index)
            self.stats.points_removed += int((~low).sum())

    try:
        s = build_map(scans[:5], tmp_path / "m.pcd", hd_removal="test-drop-high")
        pts = read_pcd(tmp_path / "m.pcd").points
        assert pts[:, 2].max() < 1.0 and s.points_removed > 0
        assert s.points_mapped - s.points_removed == sum(
            int((sc.points_in_map()[:, 2] < 1.0).sum()) for sc in scans[:5]
        )
    finally:
        REMOVAL_METHODS.pop("test-drop-high", None)


@pytest.mark.slow
def test_a_tilted_sensor_gives_the_same_map(scans, tmp_path):
    """Points in a rotated sensor frame with the matching pose: same map, same removals."""
    import copy

    from chamelion_cli.geometry.transforms import matrix_from_xyz_rpy
    from chamelion_cli.score.map_cleaning import kept_mask

    mount = matrix_from_xyz_rpy(0, 0, 0, 0.4, -0.3, 1.2)  # sensor -> level frame
    level, tilted = [], []
    for s in scans[:25]:
        t = copy.copy(s)
        t.pose = s.pose.copy()
        t.pose[:3, 3] += 0.0345  # move the world off the voxel boundaries its axis-aligned faces lie on
        level.append(t)
        u = copy.copy(t)
        u.points = (s.points.astype(np.float64) @ mount[:3, :3]).astype(np.float32)  # level -> sensor
        u.pose = t.pose @ mount
        tilted.append(u)
    a = build_map(level, tmp_path / "a.pcd")
    b = build_map(tilted, tmp_path / "b.pcd")
    pa = read_pcd(tmp_path / "a.pcd").points
    pb = read_pcd(tmp_path / "b.pcd").points
    # Ground, clusters and tracks see the same map-frame geometry; only the free-space test bins
    # rays in the sensor's own frame, which moves a few verdicts.
    assert kept_mask(pa, pb).mean() > 0.99 and kept_mask(pb, pa).mean() > 0.99
    assert abs(len(pa) - len(pb)) < 0.01 * len(pa)
    assert a.dynamic_tracks > 0 and abs(a.dynamic_tracks - b.dynamic_tracks) <= 2
