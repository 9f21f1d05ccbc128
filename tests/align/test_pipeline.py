"""The session aligner: offset poses and fallbacks (toy yard), odometry + global registration (simulator)."""

from __future__ import annotations

import numpy as np
import pytest

from chamelion_cli.align import AlignConfig, MapIndex, align_session, parse_initial_pose, poses_fit_map
from chamelion_cli.errors import AlignmentError, InputError
from chamelion_cli.geometry.transforms import invert, matrix_from_xyz_rpy, rotation_angle_deg
from chamelion_cli.types import Scan
from worlds import ToyWorld


def _pose_errors(poses, truth):
    d = [invert(t) @ p for t, p in zip(truth, poses, strict=True)]
    return np.array([np.linalg.norm(x[:3, 3]) for x in d]), np.array([rotation_angle_deg(x) for x in d])


def _with_poses(scans, poses):
    return [
        Scan(s.index, s.stamp_ns, s.frame_id, s.points, s.fields, s.valid, p)
        for s, p in zip(scans, poses, strict=True)
    ]


# -- toy yard: session poses given (no odometry to run, fast) ------------------------------------


@pytest.fixture(scope="module")
def toy_index(toy_map):
    return MapIndex(toy_map.points, voxel=AlignConfig().map_voxel)


@pytest.fixture(scope="module")
def toy_truth(toy_world):
    return toy_world.trajectory(12, step=0.6)


def test_offset_session_poses_are_corrected(toy_world, toy_index, toy_truth):
    # Published poses = a constant SE(3) offset (as the simulator's --pose-noise) plus jitter.
    rng = np.random.default_rng(3)
    offset = matrix_from_xyz_rpy(0.4, -0.3, 0.1, np.radians(1.0), np.radians(-1.0), np.radians(4.0))
    jitter = [
        matrix_from_xyz_rpy(*rng.normal(0, 0.01, 3), *rng.normal(0, np.radians(0.1), 3)) for _ in toy_truth
    ]
    published = [offset @ t @ j for t, j in zip(toy_truth, jitter, strict=True)]
    scans = toy_world.scans(toy_truth, published=published)
    assert np.median(_pose_errors(published, toy_truth)[0]) > 0.5
    assert poses_fit_map(scans, toy_index) < 0.5  # the published poses visibly miss the map
    result = align_session(scans, toy_index)
    et, er = _pose_errors(result.poses, toy_truth)
    assert result.initial.method == "session-poses"
    assert result.odometry == "session"
    assert np.median(et) < 0.03 and np.median(er) < 0.3, (et, er)
    assert et.max() < 0.05
    assert result.fallbacks == 0
    assert list(result.indices) == list(range(len(toy_truth)))
    assert (result.fitness > 0.9).all()
    # The correction column is the refinement of the odometry seed: a few cm here (jitter).
    assert (result.corrections[1:, 0] < 0.1).all() and result.corrections[1:, 0].max() > 0.005


def test_bad_registration_falls_back_to_odometry_and_is_counted(toy_world, toy_index, toy_truth):
    rng = np.random.default_rng(9)
    offset = matrix_from_xyz_rpy(0.2, 0.1, 0.0, 0.0, 0.0, np.radians(2.0))
    scans = toy_world.scans(toy_truth, published=[offset @ t for t in toy_truth])
    # Scan 8 is garbage (a sensor fault: points floating in the air); its pose must come from
    # odometry: the previous aligned pose x the published increment.
    bad = 8
    junk = rng.uniform(-20, 20, (3000, 3)).astype(np.float32)
    scans[bad] = Scan(bad, scans[bad].stamp_ns, "lidar", junk, pose=scans[bad].pose)
    result = align_session(scans, toy_index)
    assert result.fallbacks == 1
    assert np.flatnonzero(result.fallback_mask).tolist() == [bad]
    assert "fitness" in result.reasons[bad]
    increment = invert(scans[bad - 1].pose) @ scans[bad].pose
    assert np.allclose(result.poses[bad], result.poses[bad - 1] @ increment, atol=1e-9)
    et, _ = _pose_errors(result.poses, toy_truth)
    assert et[bad] < 0.05  # odometry is good over one step
    assert np.median(np.delete(et, bad)) < 0.03


def test_jump_check_rejects_a_large_correction(toy_world, toy_index, toy_truth):
    # One published pose jumps 0.8 m (a glitch in the odometry): the registration would fix the
    # scan, but the increment it implies is not trusted beyond max_jump_m, and it is counted.
    published = [t.copy() for t in toy_truth]
    published[6] = published[6] @ matrix_from_xyz_rpy(0.8, 0.0, 0.0, 0.0, 0.0, 0.0)
    scans = toy_world.scans(toy_truth, published=published)
    result = align_session(scans, toy_index, config=AlignConfig(max_jump_m=0.5))
    assert result.fallback_mask[6] and "jump" in result.reasons[6]
    assert 0.7 < result.corrections[6, 0] < 0.9  # the registration found the glitch


def test_a_scan_without_pose_is_predicted_at_constant_velocity(toy_world, toy_index, toy_truth):
    scans = toy_world.scans(toy_truth, published=list(toy_truth))
    scans[3].pose = None  # inside the initial submap
    scans[9].pose = None  # later on
    result = align_session(scans, toy_index)
    et, _ = _pose_errors(result.poses, toy_truth)
    assert len(result) == len(toy_truth) and result.fallbacks == 0
    assert et.max() < 0.03


# -- simulated site session (os1-32): odometry and global registration --------------------------


@pytest.fixture(scope="module")
def sim(small_scenario):
    from chamelion_cli.io.pcd import read_pcd
    from chamelion_cli.io.poses import load_pose_file
    from chamelion_cli.io.session import open_session

    scans = list(open_session(small_scenario / "session_b"))[:12]
    track = load_pose_file(small_scenario / "poses_b.tum")
    truth = [track.at(s.stamp_ns) for s in scans]
    index = MapIndex(read_pcd(small_scenario / "prior_map.pcd").points, voxel=AlignConfig().map_voxel)
    return scans, truth, index


FAST = AlignConfig(submap_scans=6, global_tries=2)


def test_no_poses_uses_odometry_and_global_registration(sim):
    scans, truth, index = sim
    result = align_session(_with_poses(scans, [None] * len(scans)), index, config=FAST)
    et, er = _pose_errors(result.poses, truth)
    assert result.odometry == "kiss-icp"
    assert result.initial.method == "global"
    assert np.median(et) < 0.03 and np.median(er) < 0.3, (et, er)


def test_poses_in_another_frame_fall_back_to_global(sim):
    # That day's odometry frame: the first pose is the identity, far from the map's origin.
    scans, truth, index = sim
    first_inv = invert(truth[0])
    shifted = _with_poses(scans, [first_inv @ t for t in truth])
    assert poses_fit_map(shifted, index) < 0.3 < poses_fit_map(scans, index)
    result = align_session(shifted, index, config=FAST)
    et, er = _pose_errors(result.poses, truth)
    assert result.initial.method == "global" and result.odometry == "session"
    assert np.median(et) < 0.03 and np.median(er) < 0.3


def test_initial_pose_seeds_the_alignment(sim):
    scans, truth, index = sim
    x, y, z = truth[0][:3, 3] + [0.8, -0.5, 0.3]
    yaw = np.degrees(np.arctan2(truth[0][1, 0], truth[0][0, 0])) + 5.0
    seed = parse_initial_pose(f"{x},{y},{z},{yaw}")
    config = AlignConfig(submap_scans=6, use_global=False)
    result = align_session(_with_poses(scans, [None] * len(scans)), index, initial_pose=seed, config=config)
    et, _ = _pose_errors(result.poses, truth)
    assert result.initial.method == "initial-pose"
    assert np.median(et) < 0.03


def test_a_session_elsewhere_is_refused(sim):
    # The simulated site's scans do not fit a toy yard at their poses nor at a given seed. (Global
    # registration failing too is covered through the CLI in test_cli.py.)
    scans, _, _ = sim
    yard = MapIndex(ToyWorld(seed=7, extent=20.0, boxes=12).prior_map().points, voxel=0.3)
    local_only = AlignConfig(submap_scans=6, use_global=False)
    with pytest.raises(AlignmentError, match=r"may not overlap the map.*--initial-pose x,y,z,yaw"):
        align_session(scans, yard, config=local_only)
    with pytest.raises(AlignmentError, match="check the --initial-pose"):
        align_session(scans, yard, initial_pose=np.eye(4), config=FAST)


def test_parse_initial_pose_rejects_bad_text():
    p = parse_initial_pose("1,2,3,90")
    assert np.allclose(p[:3, 3], [1, 2, 3]) and np.allclose(p[:3, 0], [0, 1, 0], atol=1e-12)
    assert np.allclose(parse_initial_pose("0,0,0,0,0,180")[:2, :2], [[-1, 0], [0, -1]], atol=1e-12)
    for bad in ["1,2,3", "a,b,c,d", "1,2,3,nan", ""]:
        with pytest.raises(InputError, match="--initial-pose"):
            parse_initial_pose(bad)


def test_empty_session_is_an_alignment_error(toy_index):
    with pytest.raises(AlignmentError, match="no scans"):
        align_session([], toy_index)
