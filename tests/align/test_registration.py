"""Registration core: known-transform recovery, the real fast_gicp pair, the map index."""

from __future__ import annotations

import numpy as np
import pytest

from chamelion_cli.align.cloud import MapIndex, cap_points, range_filter, subsample
from chamelion_cli.align.icp import COARSE_SCHEDULE, icp, se3_exp
from chamelion_cli.align.odometry import register_pair
from chamelion_cli.geometry.transforms import invert, matrix_from_xyz_rpy, rotation_angle_deg


def _errors(estimate: np.ndarray, truth: np.ndarray) -> tuple[float, float]:
    d = invert(truth) @ estimate
    return float(np.linalg.norm(d[:3, 3])), rotation_angle_deg(d)


@pytest.fixture(scope="module")
def toy_index(toy_map):
    return MapIndex(toy_map.points, voxel=0.2)


def test_icp_recovers_known_transform_of_a_submap(toy_world, toy_index):
    # A submap of fresh surface samples around one spot, moved into a local frame by a known pose.
    rng = np.random.default_rng(5)
    truth = matrix_from_xyz_rpy(3.0, -4.0, 1.7, np.radians(1.5), np.radians(-1.0), np.radians(40.0))
    world_pts = toy_world.sample(rng, 0.3, center=truth[:3, 3], radius=25.0)
    local = (world_pts - truth[:3, 3]) @ truth[:3, :3]
    # Seed off by 0.6 m and 4 degrees: the coarse schedule must pull it in.
    seed = se3_exp(np.array([0.01, -0.01, np.radians(4.0), 0.5, -0.3, 0.1])) @ truth
    assert _errors(seed, truth)[0] > 0.5
    res = icp(local, toy_index, seed, COARSE_SCHEDULE)
    dt, dr = _errors(res.transform, truth)
    assert dt < 0.01 and dr < 0.05, (dt, dr)
    assert res.fitness > 0.95
    assert res.rmse < 0.05


def test_icp_ignores_changed_objects(toy_world, toy_index):
    # 20 % of the scan is a new object (a block of points 2 m off any surface): still exact.
    rng = np.random.default_rng(6)
    truth = matrix_from_xyz_rpy(-5.0, 8.0, 1.8, 0.0, 0.0, np.radians(-70.0))
    pts = toy_world.sample(rng, 0.3, center=truth[:3, 3], radius=20.0)
    blob = rng.uniform([-2, -2, 2.5], [2, 2, 5.0], (len(pts) // 4, 3)) + truth[:3, 3] * [1, 1, 0]
    local = (np.concatenate([pts, blob]) - truth[:3, 3]) @ truth[:3, :3]
    seed = se3_exp(np.array([0.0, 0.0, np.radians(1.0), 0.15, 0.1, 0.0])) @ truth
    res = icp(local, toy_index, seed)
    dt, dr = _errors(res.transform, truth)
    assert dt < 0.01 and dr < 0.05, (dt, dr)
    assert 0.7 < res.fitness < 0.9  # the blob is counted as outliers


def test_map_index_and_point_helpers():
    pts = np.array([[0.0, 0, 0], [0.05, 0, 0], [0.5, 0, 0], [np.nan, 0, 0], [200.0, 0, 0]])
    kept = range_filter(pts, min_range=0.01, max_range=100.0)
    assert kept.shape == (2, 3) and kept[0, 0] == 0.05
    sub = subsample(np.array([[0.01, 0, 0], [0.02, 0, 0], [0.31, 0, 0]]), 0.3)
    assert sub.tolist() == [[0.01, 0, 0], [0.31, 0, 0]]  # real points, first per voxel
    many = np.arange(30.0).reshape(10, 3)
    capped = cap_points(many, 4)
    assert len(capped) == 4 and np.all(np.diff(capped[:, 0]) > 0)
    # A plane: normals vertical, nothing counts as structure.
    g = np.stack(np.meshgrid(np.arange(20.0), np.arange(20.0)), -1).reshape(-1, 2)
    index = MapIndex(np.column_stack([g * 0.5, np.zeros(len(g))]), voxel=0.0)
    assert np.allclose(np.abs(index.normals[:, 2]), 1.0)
    assert not index.structure.any()
    assert index.overlap(np.array([[1.0, 1.0, 0.1], [1.0, 1.0, 2.0]]), 0.3) == 0.5


def test_fast_gicp_real_pair_matches_relative_txt(real_data):
    from chamelion_cli.io.pcd import read_pcd

    folder = real_data / "fast_gicp_velodyne_pair"
    target = read_pcd(folder / "251370668.pcd").points
    source = read_pcd(folder / "251371071.pcd").points
    truth = np.loadtxt(folder / "relative.txt")
    estimate = register_pair(source, target)
    dt, dr = _errors(estimate, truth)
    assert dt < 0.05 and dr < 0.5, (dt, dr)
    # And the identity start really was off: the test is not passing by doing nothing.
    assert _errors(np.eye(4), truth)[0] > 0.4


@pytest.mark.slow
def test_global_alignment_of_a_real_kitti_revisit(real_data):
    # Two HDL-64E scans of one place 78 s apart, driven the other way round: no pose is given,
    # so the global path (FPFH + RANSAC, then ICP) must find it. Without ground truth, the two
    # directions, found independently, must be each other's inverse.
    from chamelion_cli.align import AlignConfig, align_session
    from chamelion_cli.types import Scan

    folder = real_data / "kitti08_revisit_pair"
    a = np.fromfile(folder / "000720.bin", np.float32).reshape(-1, 4)[:, :3]
    b = np.fromfile(folder / "001500.bin", np.float32).reshape(-1, 4)[:, :3]
    cfg = AlignConfig(submap_scans=1)
    ab = align_session([Scan(0, 0, "velodyne", b)], MapIndex(a, cfg.map_voxel), config=cfg)
    ba = align_session([Scan(0, 0, "velodyne", a)], MapIndex(b, cfg.map_voxel), config=cfg)
    assert ab.initial.method == ba.initial.method == "global"
    assert ab.initial.fitness > 0.6 and ba.initial.fitness > 0.6
    t_ab = ab.poses[0]
    assert abs(np.degrees(np.arctan2(t_ab[1, 0], t_ab[0, 0]))) > 90  # far from the identity
    loop = t_ab @ ba.poses[0]
    assert np.linalg.norm(loop[:3, 3]) < 0.05 and rotation_angle_deg(loop) < 0.3
