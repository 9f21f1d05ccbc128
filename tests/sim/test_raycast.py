"""The ray caster and surface distance against hand-computed geometry."""

from __future__ import annotations

import math

import numpy as np
import pytest

from chamelion_cli.sim.world import (
    GROUND,
    MISS,
    Ground,
    Instance,
    World,
    box_part,
    cone_part,
    cylinder_part,
    place_parts,
)


def _world(heights: np.ndarray | None = None) -> World:
    g = Ground(-20.0, -20.0, 1.0, np.zeros((41, 41)) if heights is None else heights)
    w = World(g)
    w.add(Instance(0, "ground", "structure", 0, 0, 0, 0, (0, 0, 0)), [])
    return w


def _add(w: World, parts, x=0.0, y=0.0, z=0.0, yaw=0.0) -> int:
    return w.add(Instance(0, "thing", "object", x, y, z, yaw, (1, 1, 1)), parts).id


def _unit(v) -> np.ndarray:
    v = np.asarray(v, float).reshape(-1, 3)
    return v / np.linalg.norm(v, axis=1, keepdims=True)


def test_box_cylinder_cone_and_ground_distances() -> None:
    w = _world()
    box = _add(w, [box_part((0, 0, 1), (2, 2, 2), 0.5)], x=5.0, yaw=math.radians(30))
    cyl = _add(w, [cylinder_part(0, 0, 0, 2, 0.5, 0.5)], y=5.0)
    cone = _add(w, [cone_part(0, 0, 0, 1, 0.5, 0.0, 0.5)], x=-5.0)
    rc = w.caster()
    o = np.array([0.0, 0.0, 0.5])
    d = _unit([[1, 0, 0], [0, 1, 0], [-1, 0, 0], [0, 0, -1], [0, -1, 0], [0, 0, 1]])
    t, hit, cos = rc.cast(o, d, 50.0)
    # a 2 m box yawed 30 deg: its near face is 1 m from the centre along its own x axis
    assert t[0] == pytest.approx(5.0 - 1.0 / math.cos(math.radians(30)), abs=1e-9)
    assert cos[0] == pytest.approx(math.cos(math.radians(30)), abs=1e-9)
    assert t[1] == pytest.approx(4.5, abs=1e-9) and cos[1] == pytest.approx(1.0)
    # the cone's radius at z = 0.5 is 0.25
    assert t[2] == pytest.approx(4.75, abs=1e-9)
    assert t[3] == pytest.approx(0.5, abs=1e-9) and hit[3] == GROUND
    assert np.isinf(t[4]) and hit[4] == MISS  # parallel to the ground, nothing there
    assert np.isinf(t[5]) and hit[5] == MISS
    inst = rc.instance[hit[:3]]
    assert list(inst) == [box, cyl, cone]


def test_nearest_hit_wins_and_thin_parts_occlude() -> None:
    w = _world()
    far = _add(w, [box_part((0, 0, 2), (0.2, 4, 4), 0.5)], x=10.0)
    near = _add(w, [box_part((0, 0, 1), (0.02, 4, 2), 0.5)], x=7.3)  # a thin board in front
    rc = w.caster()
    d = _unit([[1, 0, 0], [1, 0, 0.15]])
    t, hit, _ = rc.cast(np.array([0, 0, 1.0]), d, 50.0)
    assert t[0] == pytest.approx(7.29, abs=1e-9) and rc.instance[hit[0]] == near
    # the second ray clears the board's top (z = 2.09 at x = 7.29) and meets the far box at x = 9.9
    assert rc.instance[hit[1]] == far
    assert t[1] == pytest.approx(9.9 * math.sqrt(1 + 0.15**2), abs=1e-9)


@pytest.mark.slow
def test_ray_from_inside_hits_the_wall_on_the_way_out() -> None:
    w = _world()
    _add(w, [box_part((0, 0, 1.5), (4, 4, 3), 0.5)])
    rc = w.caster()
    t, _hit, _ = rc.cast(np.array([0.5, 0, 1.0]), _unit([[1, 0, 0]]), 50.0)
    assert t[0] == pytest.approx(1.5, abs=1e-9)


def test_sloped_ground_matches_the_height_field() -> None:
    h = np.add.outer(0.1 * np.arange(41), 0.05 * np.arange(41)) - 3.0
    w = _world(h)
    rc = w.caster()
    rng = np.random.default_rng(1)
    d = _unit(np.c_[rng.normal(size=(200, 2)), -np.abs(rng.normal(size=200)) - 0.3])
    o = np.array([0.3, -0.7, 2.0])
    t, hit, _ = rc.cast(o, d, 100.0)
    ok = hit == GROUND
    assert ok.mean() > 0.9
    p = o + d[ok] * t[ok, None]
    # the height field is a plane here: z = -3 + 0.1 (x + 20) + 0.05 (y + 20)
    assert np.allclose(p[:, 2], -3 + 0.1 * (p[:, 0] + 20) + 0.05 * (p[:, 1] + 20), atol=1e-9)
    assert np.allclose(w.ground.height_at(p[:, 0], p[:, 1]), p[:, 2], atol=1e-9)


def test_dynamic_primitives_occlude_and_are_reported_after_static_rows() -> None:
    w = _world()
    _add(w, [box_part((0, 0, 1), (0.2, 4, 2), 0.5)], x=10.0)
    rc = w.caster()
    k, p, _ = place_parts([cylinder_part(0, 0, 0, 1.8, 0.2, 0.3)], 4.0, 0.0, 0.0, 0.0)
    t, hit, _ = rc.cast(np.array([0, 0, 1.0]), _unit([[1, 0, 0], [1, 1, 0]]), 50.0, k, p)
    assert t[0] == pytest.approx(3.8, abs=1e-9) and hit[0] == len(rc.kinds)
    assert hit[1] != len(rc.kinds)


def test_surface_distance_of_known_points() -> None:
    w = _world()
    _add(w, [box_part((0, 0, 1), (2, 2, 2), 0.5)], x=5.0)
    _add(w, [cone_part(0, 0, 0, 2, 1.0, 0.0, 0.5)], x=-5.0)
    rc = w.caster()
    pts = np.array(
        [
            [5.0, 0.0, 2.3],  # 0.3 above the box top
            [5.0, 0.0, 1.0],  # the box centre: 1 m from every face
            [6.5, 0.0, 1.0],  # 0.5 out of the +x face
            [-5.0, 0.0, 2.5],  # 0.5 above the cone's apex
            [-3.0, 0.0, 0.0],  # 1 m out from the cone base rim, on the ground (ground distance 0)
            [0.0, 10.0, 0.7],  # 0.7 above open ground
        ]
    )
    d = rc.surface_distance(pts, cutoff=2.0)
    assert d[0] == pytest.approx(0.3, abs=1e-9)
    assert d[1] == pytest.approx(1.0, abs=1e-9)
    assert d[2] == pytest.approx(0.5, abs=1e-9)
    assert d[3] == pytest.approx(0.5, abs=1e-9)
    assert d[4] == pytest.approx(0.0, abs=1e-9)
    assert d[5] == pytest.approx(0.7, abs=1e-9)
    # without the ground, the nearest cone point is the rim of its base, 1 m away
    assert rc.surface_distance(pts[4:5], cutoff=2.0, ground=False)[0] == pytest.approx(1.0, abs=1e-9)
    # beside the cone's side at mid height: distance along the side's normal
    side = rc.surface_distance(np.array([[-5.0 + 0.5 + 1.0, 0.0, 1.0]]), cutoff=2.0, ground=False)[0]
    assert side == pytest.approx(1.0 * 2.0 / math.sqrt(5.0), abs=1e-9)


def test_cast_hits_lie_on_surfaces() -> None:
    """Every hit of random rays lies on a primitive or the ground (two independent computations)."""
    rng = np.random.default_rng(3)
    w = _world()
    for _ in range(40):
        x, y = rng.uniform(-15, 15, 2)
        if rng.random() < 0.5:
            parts = [box_part((0, 0, 0.6), tuple(rng.uniform(0.1, 1.5, 3)), 0.5, yaw=rng.uniform(0, 3))]
        else:
            r0, r1 = rng.uniform(0.05, 0.6, 2)
            parts = [cone_part(0, 0, 0, rng.uniform(0.3, 2.0), r0, r1, 0.5)]
        _add(w, parts, x=x, y=y)
    rc = w.caster()
    d = _unit(np.c_[rng.normal(size=(3000, 2)), rng.normal(size=3000) * 0.3])
    o = np.array([0.0, 0.0, 1.2])
    t, _hit, _ = rc.cast(o, d, 60.0)
    ok = np.isfinite(t)
    assert ok.sum() > 1000
    p = o + d[ok] * t[ok, None]
    assert np.abs(rc.surface_distance(p, cutoff=1.0)).max() < 1e-7


def test_agrees_with_open3d_embree_on_boxes_and_ground() -> None:
    """An independent caster (Open3D's Embree scene on the same boxes and ground triangles)."""
    o3d = pytest.importorskip("open3d")
    rng = np.random.default_rng(11)
    h = 0.3 * np.sin(np.add.outer(np.arange(41) / 5.0, np.arange(41) / 7.0))
    w = _world(h)
    for _ in range(60):
        x, y = rng.uniform(-15, 15, 2)
        size = tuple(rng.uniform([0.05, 0.05, 0.2], [2.0, 2.0, 3.0]))
        _add(
            w,
            [box_part((0, 0, size[2] / 2), size, 0.5, yaw=rng.uniform(0, 3), pitch=rng.uniform(-0.3, 0.3))],
            x=x,
            y=y,
        )
    rc = w.caster()
    cube = np.array([[x, y, z] for x in (-1, 1) for y in (-1, 1) for z in (-1, 1)], float)
    faces = np.array([[0, 1, 3], [0, 3, 2], [4, 6, 7], [4, 7, 5], [0, 4, 5], [0, 5, 1],
                      [2, 3, 7], [2, 7, 6], [0, 2, 6], [0, 6, 4], [1, 5, 7], [1, 7, 3]])  # fmt: skip
    verts, tris = [], []
    for p in rc.params:
        verts.append((cube * p[3:6]) @ p[6:15].reshape(3, 3).T + p[:3])
        tris.append(faces + 8 * len(tris))
    gx, gy = np.meshgrid(-20.0 + np.arange(41), -20.0 + np.arange(41), indexing="ij")
    base = 8 * len(tris)
    verts.append(np.c_[gx.ravel(), gy.ravel(), h.ravel()])
    idx = np.arange(41 * 41).reshape(41, 41)
    a, b, c, d = idx[:-1, :-1].ravel(), idx[1:, :-1].ravel(), idx[1:, 1:].ravel(), idx[:-1, 1:].ravel()
    tris.append(np.vstack([np.c_[a, b, c], np.c_[a, c, d]]) + base)
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(
        o3d.core.Tensor(np.vstack(verts).astype(np.float32)),
        o3d.core.Tensor(np.vstack(tris).astype(np.uint32)),
    )
    d = _unit(np.c_[rng.normal(size=(5000, 2)), rng.normal(size=5000) * 0.4 - 0.1])
    o = np.array([0.3, -0.2, 1.5])
    ours, _, _ = rc.cast(o, d, 100.0)
    rays = np.c_[np.broadcast_to(o, d.shape), d].astype(np.float32)
    theirs = scene.cast_rays(o3d.core.Tensor(rays))["t_hit"].numpy().astype(np.float64)
    theirs[theirs > 100.0] = np.inf
    assert np.isfinite(ours).sum() > 3000
    # both hit or both miss, except rays grazing an edge within float32 precision
    assert np.mean(np.isfinite(ours) == np.isfinite(theirs)) > 0.999
    both = np.isfinite(ours) & np.isfinite(theirs)
    assert np.mean(np.abs(ours[both] - theirs[both]) < 1e-3) > 0.999


def test_rotation_helpers_follow_the_rpy_convention():
    from chamelion_cli.geometry.transforms import matrix_from_xyz_rpy, rot_rpy, rot_x, rot_y, rot_z

    np.testing.assert_allclose(rot_z(math.pi / 2) @ [1.0, 0.0, 0.0], [0.0, 1.0, 0.0], atol=1e-15)
    np.testing.assert_allclose(rot_x(math.pi / 2) @ [0.0, 1.0, 0.0], [0.0, 0.0, 1.0], atol=1e-15)
    np.testing.assert_allclose(rot_y(math.pi / 2) @ [0.0, 0.0, 1.0], [1.0, 0.0, 0.0], atol=1e-15)
    for roll, pitch, yaw in [(0.1, -0.2, 2.5), (-1.0, 0.4, -3.0)]:
        r = rot_rpy(roll, pitch, yaw)
        np.testing.assert_allclose(r, matrix_from_xyz_rpy(0, 0, 0, roll, pitch, yaw)[:3, :3], atol=1e-15)
        np.testing.assert_allclose(r @ r.T, np.eye(3), atol=1e-15)
