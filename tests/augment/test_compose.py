"""Composition of pseudo-changes: labels follow the inserted geometry, no overlaps, occlusion, seeds."""

from __future__ import annotations

import numpy as np
import pytest

from chamelion_cli.augment.compose import IGNORE, ComposeConfig, compose_sample, yaw_matrix
from chamelion_cli.augment.occlusion import beam_spacing_deg, paste_with_occlusion
from chamelion_cli.augment.templates import ObjectTemplate, ground_elevation
from chamelion_cli.geometry.neighbors import NearestNeighbors
from chamelion_cli.geometry.transforms import transform_points
from worlds import RING_SENSOR_HEIGHT as SENSOR_HEIGHT
from worlds import RING_WALL_X as WALL_X
from worlds import box_object, ring_scan
from worlds import object_box_surface as box_surface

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


def test_ground_elevation_of_a_raised_object_and_of_one_on_the_ground():
    # A mapped floor (z = 0) around a 1 m table top whose legs the map lacks, and a box on the floor.
    g = np.arange(-4.0, 4.0, 0.1)
    xx, yy = np.meshgrid(g, g)
    floor = np.stack([xx.ravel(), yy.ravel(), np.zeros(xx.size)], 1)
    top = box_surface((1.0, 1.0, 0.05)) + np.array([0.0, 0.0, 0.72])
    box = box_surface((0.6, 0.6, 0.9)) + np.array([2.5, 0.0, 0.02])
    m = np.concatenate([floor, top, box])
    assert ground_elevation(m, np.array([0.0, 0.0, 0.72]), 0.7) == pytest.approx(0.72, abs=0.01)
    assert (
        ground_elevation(m, np.array([2.5, 0.0, 0.02]), 0.45) == 0.0
    )  # on the ground (noise, not elevation)
    assert ground_elevation(m, np.array([0.0, 0.0, 3.0]), 0.7) == 1.5  # clamped
    assert ground_elevation(m, np.array([20.0, 0.0, 0.5]), 0.7) == 0.0  # nothing mapped around it


def test_raised_objects_are_placed_at_their_elevation(scene):
    scan, pose, scan_map, objects = scene
    raised = [
        ObjectTemplate(o.object_id, o.accumulated, o.snapshots, o.views, o.source, elevation=0.6)
        for o in objects
    ]
    ground = scan[:, 2] < -SENSOR_HEIGHT + 0.05
    s = compose_sample(
        scan, pose, ground, NearestNeighbors(scan_map), raised, np.random.default_rng(3), ComposeConfig()
    )
    floor_z = ORIGIN[2] - SENSOR_HEIGHT
    assert s.placements
    for p in s.placements:
        assert p.position[2] == pytest.approx(floor_z + 0.6, abs=0.05)
    # Map-inserted objects float 0.6 m over the floor; pasted points too (none below the raised base).
    assert s.nc_points[:, 2].min() == pytest.approx(floor_z + 0.6, abs=0.05)
    pasted = transform_points(s.pose, s.scan_points[s.scan_labels == 1])
    assert pasted[:, 2].min() >= floor_z + 0.55

    # The sensor sees floor under a raised pasted object (beams pass below its base); under the
    # same object standing on the floor the body hides it (a stray point passes the sparse snapshot).
    def floor_under(sample, placement):
        pts = transform_points(sample.pose, sample.scan_points[sample.scan_labels == 0])
        near = np.hypot(*(pts[:, :2] - placement.position[:2]).T) < 0.3
        return int((near & (np.abs(pts[:, 2] - floor_z) < 0.05)).sum())

    raised_pc = [p for p in s.placements if p.kind == "pc"]
    plain = _compose(scene, 3)
    plain_pc = [p for p in plain.placements if p.kind == "pc"]
    assert raised_pc and plain_pc
    raised_floor = np.mean([floor_under(s, p) for p in raised_pc])
    assert raised_floor >= 4 and raised_floor > 3 * np.mean([floor_under(plain, p) for p in plain_pc])


def _scan_and_floor(scan_map: np.ndarray) -> np.ndarray:
    """A map: the scan plus a mapped floor all around (what other scans of the session saw)."""
    g = np.arange(-20.0, 20.0, 0.2)
    xx, yy = np.meshgrid(g, g)
    floor = np.stack(
        [xx.ravel() + ORIGIN[0], yy.ravel() + ORIGIN[1], np.full(xx.size, ORIGIN[2] - SENSOR_HEIGHT)], 1
    )
    floor = floor[floor[:, 0] < ORIGIN[0] + WALL_X - 0.5]
    return np.concatenate([scan_map, floor])


def test_map_floor_placement_reaches_where_the_scan_sees_no_ground(scene):
    scan, pose, scan_map, objects = scene
    ground = scan[:, 2] < -SENSOR_HEIGHT + 0.05
    horiz = np.hypot(*(scan_map[ground, :2] - ORIGIN[:2]).T)
    blind = horiz.min()  # the lowest beam meets the floor here (~6.3 m for 15 degrees at 1.7 m)
    assert blind > 5.5
    m = _scan_and_floor(scan_map)

    def dists(samples):
        return np.array([np.hypot(*(p.position[:2] - ORIGIN[:2])) for s in samples for p in s.placements])

    nn = NearestNeighbors(m)
    scan_only = [compose_sample(scan, pose, ground, nn, objects, np.random.default_rng(k)) for k in range(8)]
    with_map = [
        compose_sample(scan, pose, ground, nn, objects, np.random.default_rng(k), map_points=m)
        for k in range(8)
    ]
    assert dists(scan_only).min() >= blind - 0.6  # an object's base is a scan ground point
    d = dists(with_map)
    # Some now stand where the scan has no ground (distance is drawn uniformly: about a tenth expected).
    assert np.sum(d < blind - 0.6) >= 3 and np.mean(d < blind - 0.6) > 0.04
    assert d.min() >= ComposeConfig().min_range - 1e-6 and d.max() <= ComposeConfig().max_range + 1e-6
    for s in with_map:
        # On the floor, and labels still match geometry: the pasted points are the label-1 points.
        for p in s.placements:
            assert p.position[2] == pytest.approx(ORIGIN[2] - SENSOR_HEIGHT, abs=0.11)
        # a placement counts the points the sample finally holds, after later pastes hid some
        pasted = sum(p.num_points for p in s.placements if p.kind == "pc")
        assert (s.scan_labels == 1).sum() == pasted
    off = ComposeConfig(map_ground_share=0.0)
    again = compose_sample(scan, pose, ground, nn, objects, np.random.default_rng(0), off, map_points=m)
    np.testing.assert_array_equal(again.scan_points, scan_only[0].scan_points)


@pytest.mark.slow
def test_objects_stand_beside_the_sensor_but_clear_of_it(scene):
    scan, pose, scan_map, objects = scene
    ground = scan[:, 2] < -SENSOR_HEIGHT + 0.05
    m = _scan_and_floor(scan_map)
    nn = NearestNeighbors(m)
    cfg = ComposeConfig(map_ground_share=1.0, pc_per_sample=(4, 5), nc_per_sample=(4, 5), min_range=1.5)
    samples = [
        compose_sample(scan, pose, ground, nn, objects, np.random.default_rng(k), cfg, map_points=m)
        for k in range(12)
    ]
    near = 0
    for s in samples:
        for p in s.placements:
            d = np.hypot(*(p.position[:2] - ORIGIN[:2]))
            assert d >= cfg.min_range - 1e-6
            near += d < 3.0
        assert (s.scan_labels == 1).sum() == sum(p.num_points for p in s.placements if p.kind == "pc")
    # With no distance floor at all, an object's footprint still never reaches the robot.
    bare = ComposeConfig(map_ground_share=1.0, min_range=0.0, pc_per_sample=(4, 5), nc_per_sample=(4, 5))
    closest = []
    for k in range(12):
        s = compose_sample(scan, pose, ground, nn, objects, np.random.default_rng(k), bare, map_points=m)
        for p in s.placements:
            body = _placed(objects[p.object_id].accumulated, p)
            closest.append(np.hypot(*(body[:, :2] - ORIGIN[:2]).T).min())
    assert min(closest) >= bare.sensor_clearance - 1e-6
    assert min(closest) < 1.5  # and they do come close
    # Within 3 m, where the default 3 m floor never puts anything (about 1 in 12 expected).
    assert near >= 4
    # The default bound holds.
    old = ComposeConfig(map_ground_share=1.0)
    far = [
        compose_sample(scan, pose, ground, nn, objects, np.random.default_rng(k), old, map_points=m)
        for k in range(6)
    ]
    assert min(np.hypot(*(p.position[:2] - ORIGIN[:2])) for s in far for p in s.placements) >= 3.0 - 1e-6
