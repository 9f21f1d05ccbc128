"""The fused map-side kernel against the numpy reference, the lateral ray test, and the map ground."""

from __future__ import annotations

import numpy as np

from chamelion_cli.detect.detectors._ground import MapGround
from chamelion_cli.detect.detectors._kernels import HIT, OCCLUDED, SEEN, map_ray_pass, zbuffer
from chamelion_cli.detect.detectors.visibility import ray_compare_map
from chamelion_cli.geometry.range_image import RangeImage, RangeImageSpec, project


def _pose(yaw: float, t: tuple[float, float, float]) -> np.ndarray:
    c, s = np.cos(yaw), np.sin(yaw)
    pose = np.eye(4)
    pose[:3, :3] = [[c, -s, 0], [s, c, 0], [0, 0, 1]]
    pose[:3, 3] = t
    return pose


def test_kernel_matches_numpy_reference():
    rng = np.random.default_rng(7)
    spec = RangeImageSpec(0.5, 0.5, -20.0, 15.0, 0.5, 40.0)
    scan = np.c_[rng.uniform(-30, 30, (8000, 2)), rng.uniform(-4, 4, 8000)].astype(np.float32)
    img = RangeImage.from_points(scan, spec)
    wmin = img.min_filter(0.5, 1.5)
    pose = _pose(0.7, (100.0, -50.0, 2.0))
    local = np.c_[rng.uniform(-35, 35, (20000, 2)), rng.uniform(-5, 5, 20000)].astype(np.float32)
    map_pts = ((pose[:3, :3] @ local.T).T + pose[:3, 3]).astype(np.float32)
    flat, rng_k, state, margin = map_ray_pass(
        map_pts, pose, spec, img.ranges, wmin, 0.3, 0.01, require_own=False
    )
    proj = project(local, spec)
    seen, hit, occ, marg = ray_compare_map(img, proj, 0.5, 1.5, 0.3, 0.01)
    np.testing.assert_allclose(rng_k, proj[2], rtol=1e-5, atol=1e-4)
    # float32 vs float64 trigonometry may put a handful of points on the other side of a pixel edge
    agree = (
        np.mean((state == SEEN) == seen)
        + np.mean((state == HIT) == hit)
        + np.mean((state == OCCLUDED) == occ)
    )
    assert agree / 3 > 0.999
    inside_ref = proj[3]
    assert np.mean((flat >= 0) == inside_ref) > 0.999
    same = (state == SEEN) & seen
    np.testing.assert_allclose(margin[same], marg[same], rtol=1e-3)
    assert seen.sum() > 100 and hit.sum() > 0 and occ.sum() > 100  # the test exercises every state
    # the kernel's z-buffer equals the numpy one
    np.testing.assert_array_equal(zbuffer(flat, rng_k, spec.height, spec.width) < np.inf,
                                  RangeImage.from_flat(spec, flat, rng_k).ranges < np.inf)  # fmt: skip


def test_lateral_test_needs_a_ray_through_the_point():
    spec = RangeImageSpec(2.0, 2.0, -9.0, 11.0, 0.0, 100.0)  # 2-degree pixels: all three points share one
    scan = np.array([[20.0, 0.0, 0.0]], dtype=np.float32)  # one ray along +x, hits at 20 m
    img = RangeImage.from_points(scan, spec)
    wmin = img.min_filter(0.0, 0.0)
    pts = np.array([[10.0, 0.0, 0.0], [10.0, 0.0, 0.12], [10.0, 0.0, 0.04]], dtype=np.float32)
    _, _, state, _ = map_ray_pass(
        pts, np.eye(4), spec, img.ranges, wmin, 0.3, 0.0, True, scan, img.index, 0.05, 0.0
    )
    # on the ray: seen through; 12 cm beside it (same pixel): no evidence; 4 cm beside it: seen
    assert state.tolist() == [SEEN, 0, SEEN]
    _, _, state, _ = map_ray_pass(pts, np.eye(4), spec, img.ranges, wmin, 0.3, 0.0, False)
    assert state.tolist() == [SEEN, SEEN, SEEN]


def test_map_ground_bridges_gaps_and_rejects_objects():
    g = np.arange(0.0, 10.0, 0.1)
    xy = np.stack(np.meshgrid(g, g, indexing="ij"), -1).reshape(-1, 2)
    keep = ~((xy[:, 0] >= 4.0) & (xy[:, 0] < 5.0))  # a one-metre gap between rings
    ground = np.c_[xy[keep], 0.02 * xy[keep, 0]]  # gentle slope
    box = np.array([[7.5, 7.5, z] for z in np.arange(0.0, 1.0, 0.1)])
    mg = MapGround(np.concatenate([ground, box]), cell=1.0)
    q = np.array([[4.5, 5.0, 0.1], [4.5, 5.0, 0.5], [7.5, 7.5, 0.6], [2.0, 2.0, 0.12], [50.0, 50.0, 0.0]])
    assert mg.near_ground(q, 0.2).tolist() == [True, False, False, True, False]
    assert np.isnan(mg.at(q[4:]))[0]
