"""Pose files (TUM / KITTI), interpolation and tf chains."""

from __future__ import annotations

import numpy as np
import pytest

from chamelion_cli.errors import PoseError
from chamelion_cli.geometry.transforms import interpolate_pose, invert, matrix_from_xyz_rpy, quat_from_matrix
from chamelion_cli.io.poses import IndexedPoses, PoseTrack, TfTree, load_pose_file


def _tum_line(stamp: str, m: np.ndarray) -> str:
    q = quat_from_matrix(m)
    vals = [m[0, 3], m[1, 3], m[2, 3], *q]
    return stamp + "".join(f" {float(v)!r}" for v in vals) + "\n"


def test_tum_file_exact_stamps_and_interpolation(tmp_path):
    a = matrix_from_xyz_rpy(1, 2, 3, 0.1, -0.2, 0.3)
    b = matrix_from_xyz_rpy(4, 0, 3, 0.0, 0.1, 1.3)
    p = tmp_path / "t.tum"
    p.write_text(
        "# timestamp tx ty tz qx qy qz qw\n\n"
        + _tum_line("1700000000.123456789", a)
        + _tum_line("1700000001.123456789", b)
    )
    track = load_pose_file(p)
    assert isinstance(track, PoseTrack) and "TUM" in track.description
    assert track.stamps_ns.tolist() == [1_700_000_000_123_456_789, 1_700_000_001_123_456_789]
    np.testing.assert_allclose(track.pose_for(0, 1_700_000_000_123_456_789), a, atol=1e-12)
    np.testing.assert_allclose(
        track.pose_for(0, 1_700_000_000_373_456_789), interpolate_pose(a, b, 0.25), atol=1e-12
    )
    np.testing.assert_allclose(track.pose_for(9, 1_700_000_001_123_456_789), b, atol=1e-12)
    assert track.pose_for(0, 1_700_000_000_123_456_788) is None
    assert track.pose_for(0, 1_700_000_001_123_456_790) is None


def test_kitti_file_one_row_per_scan(tmp_path):
    ms = [matrix_from_xyz_rpy(k, -k, 0.5, 0, 0.01 * k, 0.2 * k) for k in range(3)]
    p = tmp_path / "poses.txt"
    p.write_text("".join(" ".join(f"{v:.12e}" for v in m[:3].ravel()) + "\n" for m in ms))
    src = load_pose_file(p)
    assert isinstance(src, IndexedPoses) and len(src) == 3
    np.testing.assert_allclose(src.pose_for(2, 0), ms[2], atol=1e-11)
    assert src.pose_for(3, 0) is None


@pytest.mark.parametrize(
    ("text", "message"),
    [
        ("1 2 3 4 5\n", r"p.txt:1: 5 columns; expected 8 \(TUM"),
        ("0 0 0 0 0 0 0 1\n0.1 0 0 0 0 0 1\n", r"p.txt:2: 7 columns, expected 8 like the first row \(TUM\)"),
        ("# c\n0 0 0 0 0 0 0 1\n0.1 0 0 x 0 0 0 1\n", r"p.txt:3: 'x' is not a number"),
        ("0 0 0 0 0 0 0 0\n", r"p.txt:1: quaternion .* has norm 0"),
        ("0 0 0 0 0 0 0 1\n0 1 1 1 0 0 0 1\n", "two poses share the stamp"),
        ("1 0 0 0 0 1 0 0 0 0 1 0\n2 0 0 0 0 1 0 0 0 0 1 0\n", r"p.txt:2: the 3x3 part is not a rotation"),
        ("0 0 0 nan 0 0 0 1\n", r"p.txt:1: pose has NaN"),
        ("# only a comment\n", "has no pose rows"),
    ],
)
def test_bad_pose_files(tmp_path, text, message):
    p = tmp_path / "p.txt"
    p.write_text(text)
    with pytest.raises(PoseError, match=message):
        load_pose_file(p)


def test_missing_pose_file(tmp_path):
    with pytest.raises(PoseError, match="poses file not found"):
        load_pose_file(tmp_path / "nope.txt")


def test_tf_tree_chains_through_common_ancestor():
    tree = TfTree()
    odom_base = [matrix_from_xyz_rpy(k, 0, 0, 0, 0, 0.1 * k) for k in range(3)]
    ext = matrix_from_xyz_rpy(0.2, 0, 1.5, 0, 0.05, 0)
    gps = matrix_from_xyz_rpy(-0.5, 0.1, 1.0, 0, 0, 0)
    tree.add("base_link", "lidar", 0, ext, static=True)
    tree.add("base_link", "gps", 0, gps, static=True)
    for k, m in enumerate(odom_base):
        tree.add("/map", "/odom", k * 100, np.eye(4), static=False)  # ROS1-style leading slashes
        tree.add("odom", "base_link", k * 100, m, static=False)
    tree.finish()
    assert tree.resolves("map", "lidar") and not tree.resolves("map", "camera")
    np.testing.assert_allclose(tree.lookup("map", "lidar", 100), odom_base[1] @ ext, atol=1e-12)
    np.testing.assert_allclose(
        tree.lookup("map", "lidar", 150), interpolate_pose(odom_base[1], odom_base[2], 0.5) @ ext, atol=1e-12
    )
    np.testing.assert_allclose(tree.lookup("gps", "lidar", 0), invert(gps) @ ext, atol=1e-12)
    assert tree.lookup("map", "lidar", 201) is None
    src = tree.for_frames("map", "lidar")
    assert src.description == "/tf chain map -> odom -> base_link -> lidar"
    assert sorted(tree.describe_chains()) == [
        "map -> odom -> base_link -> gps",
        "map -> odom -> base_link -> lidar",
    ]
