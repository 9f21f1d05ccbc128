"""Poses that do not cover the scans, and a --map-frame the bag does not have: said, or refused.

Scans outside the poses' time range are skipped; the user is told on stderr how many, and when
more than half of the scans have no pose in the source the user named, the command stops (exit 2)
instead of running on what is left. A map frame the user named that /tf does not know is refused
with the frames /tf has, instead of taking the poses from somewhere else without a word.
"""

from __future__ import annotations

import subprocess
import sys
import warnings

import numpy as np
import pytest

from chamelion_cli.errors import ChamelionWarning, PoseError
from chamelion_cli.geometry.transforms import matrix_from_xyz_rpy
from chamelion_cli.io.bagwriter import BagWriter
from chamelion_cli.io.session import open_session

CLI = [sys.executable, "-c", "from chamelion_cli.cli import main; main()"]
T0 = 1_700_000_000_000_000_000
DT = 100_000_000
N = 6


def _cloud(k: int) -> dict[str, np.ndarray]:
    rng = np.random.default_rng(k)
    pts = rng.uniform(-5, 5, (300, 3)).astype(np.float32)
    return {"x": pts[:, 0], "y": pts[:, 1], "z": pts[:, 2]}


def _pose(k: int) -> np.ndarray:
    return matrix_from_xyz_rpy(0.5 * k, 0, 1.5, 0, 0, 0.02 * k)


def _bag(path, tf: list[tuple[str, str]] | None = None, odom: tuple[str, str] | None = None) -> None:
    """N scans in frame ``lidar``; ``tf`` edges (parent, child) and an ``odom`` topic (parent, child)."""
    with BagWriter(path) as bag:
        for k in range(N):
            s = T0 + k * DT
            if tf:
                bag.write_tf(s, [(p, c, _pose(k) if c == "lidar" else np.eye(4)) for p, c in tf])
            if odom:
                bag.write_odometry("/odom", s, odom[0], odom[1], _pose(k))
            bag.write_pointcloud2("/points", s, "lidar", _cloud(k))


def _tum(path, scans: range) -> None:
    """TUM poses at the stamps of ``scans`` (scans outside them get none)."""
    lines = []
    for k in scans:
        p, s = _pose(k), T0 + k * DT
        q = f"0 0 {np.sin(0.01 * k)} {np.cos(0.01 * k)}"
        lines.append(f"{s // 10**9}.{s % 10**9:09d} {p[0, 3]} {p[1, 3]} {p[2, 3]} {q}")  # exact stamps
    path.write_text("\n".join(lines) + "\n")


def _cli(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([*CLI, *args], capture_output=True, text=True, timeout=120)


def _one_error(r: subprocess.CompletedProcess, *why: str) -> str:
    lines = r.stderr.strip().splitlines()
    assert r.returncode == 2 and len(lines) == 1, r.stderr
    assert lines[0].startswith("chamelion: error: ")
    for w in why:
        assert w in lines[0], lines[0]
    return lines[0]


def test_poses_covering_part_of_the_bag_are_said_on_stderr(tmp_path):
    _bag(tmp_path / "b")
    _tum(tmp_path / "p.tum", range(0, 4))  # scans 4 and 5 lie after the last pose
    out = tmp_path / "m.pcd"
    r = _cli("build-map", str(tmp_path / "b"), "--poses", str(tmp_path / "p.tum"), "-o", str(out),
             "--hd-removal", "none", "--free-voxel", "0", "-q")  # fmt: skip
    assert r.returncode == 0, r.stderr
    warned = [ln for ln in r.stderr.splitlines() if ln.startswith("chamelion: warning: ")]
    assert len(warned) == 1, r.stderr  # said once, even with -q
    assert "2 of 6 scans" in warned[0] and "have no pose" in warned[0] and "p.tum" in warned[0]
    assert out.is_file()


def test_poses_covering_less_than_half_of_the_bag_are_refused(tmp_path):
    _bag(tmp_path / "b")
    _tum(tmp_path / "p.tum", range(3, 5))  # 2 of 6 scans
    out = tmp_path / "m.pcd"
    r = _cli("build-map", str(tmp_path / "b"), "--poses", str(tmp_path / "p.tum"), "-o", str(out),
             "--hd-removal", "none", "-q")  # fmt: skip
    _one_error(r, "more than half of its 6 scans have no pose", "p.tum", "poses of another recording")
    assert not out.exists() and not (tmp_path / "m.free.npz").exists()


def test_the_library_warns_and_refuses_likewise(tmp_path):
    _bag(tmp_path / "b")
    _tum(tmp_path / "most.tum", range(1, 6))
    _tum(tmp_path / "few.tum", range(0, 2))
    with open_session(tmp_path / "b", poses=tmp_path / "most.tum") as s:
        with pytest.warns(ChamelionWarning, match=r"1 of 6 scans .* have no pose"):
            assert [sc.index for sc in s] == [1, 2, 3, 4, 5]
        assert s.skipped_no_pose == 1
    with (
        open_session(tmp_path / "b", poses=tmp_path / "few.tum") as s,
        pytest.raises(PoseError, match="half"),
    ):
        list(s)
    # every scan covered, or a pass cut short (--max-scans): no warning
    _tum(tmp_path / "all.tum", range(N))
    with warnings.catch_warnings():
        warnings.simplefilter("error", ChamelionWarning)
        with open_session(tmp_path / "b", poses=tmp_path / "all.tum") as s:
            assert len(list(s)) == N
        with open_session(tmp_path / "b", poses=tmp_path / "most.tum") as s:
            scans = iter(s)
            assert next(scans).index == 1 and s.skipped_no_pose == 1
            scans.close()


def test_a_map_frame_that_tf_does_not_have_is_refused(tmp_path):
    # /tf map -> lidar and an odometry topic in "map": before, --map-frame nosuch fell back to the
    # odometry without a word
    _bag(tmp_path / "b", tf=[("map", "lidar")], odom=("map", "lidar"))
    r = _cli("build-map", str(tmp_path / "b"), "--map-frame", "nosuch", "-o", str(tmp_path / "m.pcd"), "-q")
    _one_error(r, "--map-frame nosuch: /tf has no frame nosuch (frames: lidar, map)")
    r = _cli("info", str(tmp_path / "b"), "--map-frame", "nosuch")
    assert r.returncode == 0 and "/tf has no frame nosuch" in " ".join(r.stdout.split())
    with pytest.raises(PoseError, match="/tf has no frame nosuch"):
        open_session(tmp_path / "b", map_frame="nosuch")
    # a frame /tf has but that does not connect to the cloud
    _bag(tmp_path / "c", tf=[("map", "lidar"), ("world", "other")])
    with pytest.raises(
        PoseError, match=r"/tf has no chain world -> lidar \(frames: lidar, map, other, world\)"
    ):
        open_session(tmp_path / "c", map_frame="world")
    # /tf as the named pose topic: the frames are listed too
    with pytest.raises(PoseError, match=r"no chain nosuch -> lidar \(frames: lidar, map\)"):
        open_session(tmp_path / "b", map_frame="nosuch", pose_topic="/tf")


def test_map_frames_that_still_work(tmp_path):
    # the default frame absent from /tf: the only odometry topic, as before
    _bag(tmp_path / "b", tf=[("base", "lidar")], odom=("odom", "lidar"))
    with open_session(tmp_path / "b") as s:
        assert s.pose_source.startswith("pose topic /odom")
    # a named frame that the odometry is in
    _bag(tmp_path / "w", tf=[("base", "lidar")], odom=("world", "lidar"))
    with open_session(tmp_path / "w", map_frame="world") as s:
        assert s.pose_source.startswith("pose topic /odom")
        np.testing.assert_allclose(next(iter(s)).pose, _pose(0), atol=1e-9)
    # a named frame with a chain
    _bag(tmp_path / "t", tf=[("world", "map"), ("map", "lidar")])
    with open_session(tmp_path / "t", map_frame="world") as s:
        assert s.pose_source == "/tf chain world -> map -> lidar"
    # a bag without /tf: the map frame only names the output's frame
    _bag(tmp_path / "o", odom=("map", "lidar"))
    with open_session(tmp_path / "o", map_frame="site") as s:
        assert s.pose_source.startswith("pose topic /odom")
