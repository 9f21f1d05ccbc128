"""Composition of pseudo-changes: labels follow the inserted geometry, no overlaps, occlusion, seeds."""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).parent))
from synth import SENSOR_HEIGHT, WALL_X, box_object, ring_scan

from chamelion_cli.augment.compose import IGNORE, ComposeConfig, compose_sample, yaw_matrix
from chamelion_cli.augment.occlusion import beam_spacing_deg, paste_with_occlusion
from chamelion_cli.geometry.neighbors import NearestNeighbors
from chamelion_cli.geometry.transforms import transform_points

ORIGIN = np.array([100.0, 50.0, SENSOR_HEIGHT])


@pytest.fixture(scope="module")
def scene():
    scan = ring_scan()
    pose = np.eye(4)
    pose[:3, 3] = ORIGIN
    # Rotate the sensor a little about z so sensor and map frames differ.
    pose[:3, :3] = yaw_matrix(0.3)
    scan_map = transform_points(pose, scan)
    objects = [box_object(i, (0.8 + 0.1 * i, 0.7, 1.0 + 0.05 * i)) for i in range(10)]
    return scan, pose, scan_map, objects


def _compose(scene, seed, **cfg):
    scan, pose, scan_map, objects = scene
    ground = scan[:, 2] < -SENSOR_HEIGHT + 0.05
    return compose_sample(
        scan,
        pose,
        ground,
        NearestNeighbors(scan_map),
        objects,
        np.random.default_rng(seed),
        ComposeConfig(**cfg),
    )


def _placed(obj_pts, placement):
    return obj_pts.astype(np.float64) @ yaw_matrix(placement.yaw).T + placement.position


def test_labels_match_inserted_geometry(scene):
    _, _, scan_map, objects = scene
    s = _compose(scene, 3)
    pcs = [p for p in s.placements if p.kind == "pc"]
    ncs = [p for p in s.placements if p.kind == "nc"]
    assert pcs and ncs
    # PC and NC objects are disjoint sets.
    assert not {p.object_id for p in pcs} & {p.object_id for p in ncs}
    pts_map = transform_points(s.pose, s.scan_points)
    # Every label-1 point lies exactly on one pasted snapshot; every label-0 point is an original scan point.
    snaps = np.concatenate([_placed(objects[p.object_id].snapshots[0], p) for p in pcs])
    d_snap, _ = NearestNeighbors(snaps).query(pts_map)
    d_orig, _ = NearestNeighbors(scan_map).query(pts_map)
    pc = s.scan_labels == 1
    assert pc.sum() == sum(p.num_points for p in pcs)
    assert np.all(d_snap[pc] < 1e-3)
    assert np.all(d_orig[~pc] < 1e-3)
    assert np.all(d_orig[pc] > 0.05)  # pasted points are new geometry, not relabelled scan points
    # The map's added points are exactly the accumulated objects, placed.
    nc = np.concatenate([_placed(objects[p.object_id].accumulated, p) for p in ncs])
    assert s.nc_points.shape == nc.shape
    np.testing.assert_allclose(s.nc_points, nc, atol=1e-3)
    # Nothing was unmapped in this scene, so nothing is ignored.
    assert not (s.scan_labels == IGNORE).any()


def test_no_overlaps(scene):
    _, _, scan_map, objects = scene
    for seed in range(4):
        s = _compose(scene, seed, pc_per_sample=(4, 5), nc_per_sample=(4, 5))
        assert len(s.placements) >= 4
        placed = [_placed(objects[p.object_id].accumulated, p) for p in s.placements]
        # Objects do not touch each other (horizontal footprints are apart).
        for i in range(len(placed)):
            for j in range(i + 1, len(placed)):
                d, _ = NearestNeighbors(placed[j]).query(placed[i])
                assert d.min() > 0.3
        # Nor existing structure above their base (the ground under them is allowed).
        nn = NearestNeighbors(scan_map)
        for p, pts in zip(s.placements, placed, strict=True):
            body = pts[pts[:, 2] - p.position[2] > 0.35]
            d, _ = nn.query(body)
            assert d.min() > 0.3


def test_occluded_insert_points_absent():
    scan = ring_scan()
    obj = box_object(0).accumulated.astype(np.float64)
    # Behind the wall (x > WALL_X): nothing of it can be seen, nothing of the scan is hidden.
    behind = obj + np.array([WALL_X + 3.0, 0.0, -SENSOR_HEIGHT])
    vis, hid = paste_with_occlusion(scan, behind)
    assert not vis.any()
    assert not hid.any()
    # In front of the wall: it is seen, and the wall points right behind it disappear.
    front = obj + np.array([6.0, 0.0, -SENSOR_HEIGHT])
    vis, hid = paste_with_occlusion(scan, front)
    assert vis.sum() > 20
    assert hid.any()
    # Only the surfaces facing the sensor are seen (self-occlusion): the near face x = 5.5 and the
    # top (below the sensor); nothing of the far face or the sides.
    v = front[vis]
    top = v[:, 2] > 1.2 - SENSOR_HEIGHT - 1e-3
    assert top.any() and (~top).any()
    assert np.all(np.abs(v[~top, 0] - 5.5) < 0.35)
    # Every hidden scan point lies behind the object, inside its angular extent.
    h = scan[hid]
    assert np.all(np.linalg.norm(h, axis=1) > np.linalg.norm(front[vis], axis=1).min())
    az = np.degrees(np.arctan2(h[:, 1], h[:, 0]))
    az_obj = np.degrees(np.arctan2(front[:, 1], front[:, 0]))
    assert az.min() > az_obj.min() - 1.0 and az.max() < az_obj.max() + 1.0
    # Every wall point in the middle of the silhouette is hidden (no see-through between rings).
    wall = (np.abs(scan[:, 0] - WALL_X) < 1e-3) & (np.abs(scan[:, 1]) < 0.1)
    # The box's silhouette on the wall spans z from the ground up to its top's far edge (z -0.92).
    wall &= (scan[:, 2] > -SENSOR_HEIGHT + 0.05) & (scan[:, 2] < -1.0)
    assert wall.any() and hid[wall].all()


def test_ring_spacing_estimate():
    assert beam_spacing_deg(ring_scan(rings=16, fov=(-15, 15))) == pytest.approx(2.0, abs=0.1)
    assert beam_spacing_deg(ring_scan(rings=32, fov=(-15, 16))) == pytest.approx(1.0, abs=0.1)


def test_same_seed_same_sample(scene):
    a, b, c = _compose(scene, 11), _compose(scene, 11), _compose(scene, 12)
    np.testing.assert_array_equal(a.scan_points, b.scan_points)
    np.testing.assert_array_equal(a.scan_labels, b.scan_labels)
    np.testing.assert_array_equal(a.nc_points, b.nc_points)
    assert [p.object_id for p in a.placements] == [p.object_id for p in b.placements]
    assert not np.array_equal(a.nc_points, c.nc_points) or a.scan_points.shape != c.scan_points.shape


def test_unmapped_scan_points_are_ignored(scene):
    scan, pose, scan_map, objects = scene
    # A map without the wall: the wall points are "moving things" the map builder removed.
    on_wall = np.abs(scan[:, 0] - WALL_X) < 1e-3
    ground = scan[:, 2] < -SENSOR_HEIGHT + 0.05
    s = compose_sample(
        scan,
        pose,
        ground,
        NearestNeighbors(scan_map[~on_wall]),
        objects,
        np.random.default_rng(0),
        ComposeConfig(pc_per_sample=(0, 0), nc_per_sample=(0, 0)),
    )
    np.testing.assert_array_equal(s.scan_labels == IGNORE, on_wall)
