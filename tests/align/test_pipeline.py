"""The session aligner on the toy world: offset poses, no poses, poses in another frame, fallbacks."""

from __future__ import annotations

import numpy as np
import pytest

from chamelion_cli.align import AlignConfig, MapIndex, align_session, parse_initial_pose, poses_fit_map
from chamelion_cli.errors import AlignmentError, InputError
from chamelion_cli.geometry.transforms import invert, matrix_from_xyz_rpy, rotation_angle_deg
from chamelion_cli.types import Scan


@pytest.fixture(scope="module")
def index(toy_map):
    return MapIndex(toy_map.points, voxel=0.2)


@pytest.fixture(scope="module")
def truth(toy_world):
    return toy_world.trajectory(16, step=0.6)


def _pose_errors(result, truth):
    d = [invert(t) @ p for t, p in zip(truth, result.poses, strict=True)]
    return np.array([np.linalg.norm(x[:3, 3]) for x in d]), np.array([rotation_angle_deg(x) for x in d])


def test_offset_session_poses_are_corrected(toy_world, index, truth):
    # Published poses = a constant SE(3) offset (as the simulator's --pose-noise) plus jitter.
    rng = np.random.default_rng(3)
    offset = matrix_from_xyz_rpy(0.4, -0.3, 0.1, np.radians(1.0), np.radians(-1.0), np.radians(4.0))
    jitter = [matrix_from_xyz_rpy(*rng.normal(0, 0.01, 3), *rng.normal(0, np.radians(0.1), 3)) for _ in truth]
    published = [offset @ t @ j for t, j in zip(truth, jitter, strict=True)]
    scans = toy_world.scans(truth, published=published)
    before = np.median(
        [np.linalg.norm((invert(t) @ p)[:3, 3]) for t, p in zip(truth, published, strict=True)]
    )
    assert before > 0.5
    assert poses_fit_map(scans, index) < 0.5  # the published poses visibly miss the map
    result = align_session(scans, index)
    et, er = _pose_errors(result, truth)
    assert result.initial.method == "session-poses"
    assert result.odometry == "session"
    assert np.median(et) < 0.03 and np.median(er) < 0.3, (et, er)
    assert et.max() < 0.05
    assert result.fallbacks == 0
    assert len(result) == len(truth) and list(result.indices) == list(range(len(truth)))
    assert (result.fitness > 0.9).all()


def test_no_poses_uses_odometry_and_global_registration(toy_world, index, truth):
    scans = toy_world.scans(truth)  # Scan.pose is None everywhere
    result = align_session(scans, index)
    et, er = _pose_errors(result, truth)
    assert result.odometry == "kiss-icp"
    assert result.initial.method == "global"
    assert np.median(et) < 0.03 and np.median(er) < 0.3, (et, er)


def test_poses_in_another_frame_fall_back_to_global(toy_world, index, truth):
    # That day's odometry frame: the first pose is the identity, 30 m and 100 degrees away.
    first_inv = invert(truth[0])
    scans = toy_world.scans(truth, published=[first_inv @ t for t in truth])
    assert poses_fit_map(scans, index) < 0.3
    result = align_session(scans, index, config=AlignConfig(submap_scans=8))
    et, _ = _pose_errors(result, truth)
    assert result.initial.method == "global"
    assert np.median(et) < 0.03


def test_initial_pose_seeds_the_alignment(toy_world, index, truth):
    scans = toy_world.scans(truth[:10])
    x, y, z = truth[0][:3, 3] + [0.8, -0.5, 0.3]
    yaw = np.degrees(np.arctan2(truth[0][1, 0], truth[0][0, 0])) + 5.0
    seed = parse_initial_pose(f"{x},{y},{z},{yaw}")
    result = align_session(scans, index, initial_pose=seed, config=AlignConfig(use_global=False))
    et, _ = _pose_errors(result, truth[:10])
    assert result.initial.method == "initial-pose"
    assert np.median(et) < 0.03


def test_bad_registration_falls_back_to_odometry_and_is_counted(toy_world, index, truth):
    rng = np.random.default_rng(9)
    offset = matrix_from_xyz_rpy(0.2, 0.1, 0.0, 0.0, 0.0, np.radians(2.0))
    scans = toy_world.scans(truth, published=[offset @ t for t in truth])
    # Scan 12 is garbage (a sensor fault: points floating in the air); its pose must come from
    # odometry: previous aligned pose x published increment.
    bad = 12
    scans[bad] = Scan(
        bad,
        scans[bad].stamp_ns,
        "lidar",
        rng.uniform(-20, 20, (3000, 3)).astype(np.float32),
        pose=scans[bad].pose,
    )
    result = align_session(scans, index)
    assert result.fallbacks == 1
    assert np.flatnonzero(result.fallback_mask).tolist() == [bad]
    assert "fitness" in result.reasons[bad]
    increment = invert(scans[bad - 1].pose) @ scans[bad].pose
    assert np.allclose(result.poses[bad], result.poses[bad - 1] @ increment, atol=1e-9)
    et, _ = _pose_errors(result, truth)
    assert et[bad] < 0.05  # odometry is good over one step
    assert np.median(np.delete(et, bad)) < 0.03


def test_a_session_elsewhere_is_refused(index, truth, toy_world_class):
    # Scans of another yard (different boxes and walls) do not fit this map anywhere.
    elsewhere = toy_world_class(seed=7, boxes=40).scans(truth[:10])
    with pytest.raises(AlignmentError, match="--initial-pose"):
        align_session(elsewhere, index, config=AlignConfig(submap_scans=10))


def test_parse_initial_pose_rejects_bad_text():
    p = parse_initial_pose("1,2,3,90")
    assert np.allclose(p[:3, 3], [1, 2, 3]) and np.allclose(p[:3, 0], [0, 1, 0], atol=1e-12)
    assert np.allclose(parse_initial_pose("0,0,0,0,0,180")[:2, :2], [[-1, 0], [0, -1]], atol=1e-12)
    for bad in ["1,2,3", "a,b,c,d", "1,2,3,nan", ""]:
        with pytest.raises(InputError, match="--initial-pose"):
            parse_initial_pose(bad)


def test_empty_session_is_an_alignment_error(index):
    with pytest.raises(AlignmentError, match="no scans"):
        align_session([], index)
