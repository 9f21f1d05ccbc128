"""The mapping session's free space: which voxels its rays crossed, its file, and the detect gate.

The end-to-end case is the one the gate exists for (a disocclusion): in session A a container hides
a wall; in session B the container is gone, the wall is seen for the first time, and a new box
stands where A looked. The wall is no change (it stood there all along), the box is.
"""

from __future__ import annotations

import hashlib
import json

import numpy as np
import pytest

from chamelion_cli.cli import run
from chamelion_cli.detect.config import DetectConfig
from chamelion_cli.detect.detectors.base import get_detector
from chamelion_cli.detect.evidence import gate_unobserved
from chamelion_cli.detect.processor import FrameProcessor
from chamelion_cli.errors import InputError
from chamelion_cli.geometry.raymarch import crossed_voxels
from chamelion_cli.io.bagwriter import BagWriter
from chamelion_cli.io.session import open_session
from chamelion_cli.mapping.free_space import (
    FreeSpace,
    FreeSpaceBuilder,
    free_space_from_scans,
    free_space_path,
    map_sha256,
    read_free_space,
    write_free_space,
)
from chamelion_cli.types import Label, PriorMap, Scan
from worlds import StaticBox, box_faces, cast_static, floor_grid

CONTAINER = StaticBox((4.0, -3.0, 0.0), (5.0, 3.0, 4.0))
WALL = StaticBox((10.0, -2.0, 0.0), (10.3, 2.0, 3.0))  # behind the container, seen from A's poses
NEW = StaticBox((3.0, -7.0, 0.0), (4.0, -6.0, 1.2))  # where A saw the floor
A_POSES = [(0.0, 0.0), (-1.0, 0.0)]
B_POSES = [(0.0, 0.0), (-0.5, 0.0)]


def _pose(x: float, y: float) -> np.ndarray:
    pose = np.eye(4)
    pose[:3, 3] = (x, y, 1.8)
    return pose


def _scans(boxes: list[StaticBox], poses) -> list[Scan]:
    out = []
    for i, (x, y) in enumerate(poses):
        pose = _pose(x, y)
        pts, hit = cast_static(pose[:3, 3], boxes, columns=720)
        scan = Scan(points=pts, stamp_ns=(i + 1) * 100_000_000, frame_id="lidar", index=i, pose=pose)
        scan.fields["hit"] = hit
        out.append(scan)
    return out


def test_a_ray_frees_the_voxels_before_its_return():
    origin = np.array([0.25, 0.25, 0.25])
    end = np.array([[5.25, 0.25, 0.25]])
    c = crossed_voxels(origin, end, voxel=0.5, margin=0.3)
    # the ray walks x 0.25 .. 4.95: voxels 0..9 along x, not the return's own voxel 10
    assert sorted(c[:, 0].tolist()) == list(range(10))
    assert np.all(c[:, 1:] == 0)
    # max_reach stops it early; a return closer than the margin frees nothing
    assert crossed_voxels(origin, end, 0.5, 0.3, max_reach=2.0)[:, 0].max() == 4
    assert len(crossed_voxels(origin, np.array([[0.45, 0.25, 0.25]]), 0.5, 0.3)) == 0


def test_free_space_sees_in_front_of_the_container_not_behind_it():
    free = free_space_from_scans(_scans([CONTAINER], A_POSES))
    assert free.scans == len(A_POSES) and len(free) > 1000
    probe = np.array(
        [
            [2.0, 0.0, 1.0],  # between the sensor and the container
            [3.5, -6.5, 0.6],  # where the new box will stand: A saw the floor through it
            [10.1, 0.0, 1.5],  # the hidden wall's place
            [7.0, 0.0, 1.0],  # right behind the container
            [np.nan, 0.0, 0.0],
            [1e7, 0.0, 1.0],  # beyond what a voxel key can hold: in no recorded voxel
        ]
    )
    assert free.contains(probe).tolist() == [True, True, False, False, False, False]


def test_free_space_file_round_trip_and_errors(tmp_path):
    free = FreeSpace(0.5, np.array([3, 7, 11], dtype=np.int64), 0.3, 2)
    (tmp_path / "m.pcd").write_bytes(b"the map's bytes")
    digest = map_sha256(tmp_path / "m.pcd")
    assert digest == hashlib.sha256(b"the map's bytes").hexdigest()
    path = write_free_space(tmp_path / "m.free.npz", free, digest)
    back = read_free_space(path)
    assert back.voxel == 0.5 and back.scans == 2 and back.keys.tolist() == [3, 7, 11]
    assert back.map_sha256 == digest
    assert read_free_space(path, tmp_path / "m.pcd").map_sha256 == digest  # it names this map
    (tmp_path / "m.pcd").write_bytes(b"another map")
    with pytest.raises(InputError, match="belongs to another map"):
        read_free_space(path, tmp_path / "m.pcd")
    with pytest.raises(ValueError, match="SHA-256"):
        write_free_space(tmp_path / "nameless.free.npz", free)  # a file must name its map
    assert free_space_path(tmp_path / "prior.pcd") == tmp_path / "prior.free.npz"
    with pytest.raises(InputError, match="does not exist"):
        read_free_space(tmp_path / "none.free.npz")
    np.savez(tmp_path / "other.npz", keys=np.arange(3))
    with pytest.raises(InputError, match="not a chamelion free-space file"):
        read_free_space(tmp_path / "other.npz")
    (tmp_path / "junk.npz").write_bytes(b"not a zip")
    with pytest.raises(InputError, match="cannot read"):
        read_free_space(tmp_path / "junk.npz")
    bad = FreeSpace(0.5, np.array([7, 3], dtype=np.int64))
    write_free_space(tmp_path / "bad.free.npz", bad, digest)
    with pytest.raises(InputError, match="malformed"):
        read_free_space(tmp_path / "bad.free.npz")
    with pytest.raises(InputError):
        FreeSpaceBuilder(voxel=0.0)


def test_gate_turns_only_new_points_outside_free_space():
    change = np.array([1, 1, 0, 255, 1], dtype=np.uint8)
    inside = np.array([True, False, False, False, True])
    assert gate_unobserved(change, inside) == 1
    assert change.tolist() == [1, 0, 0, 255, 1]  # static and unknown points stay as they were


def _prior() -> PriorMap:
    pts = np.concatenate([floor_grid(12.0, 0.2), box_faces(CONTAINER, 0.2)])
    return PriorMap(pts.astype(np.float32))


def test_processor_keeps_the_disoccluded_wall_static_and_finds_the_new_box():
    prior = _prior()
    free = free_space_from_scans(_scans([CONTAINER], A_POSES))
    b_scans = _scans([WALL, NEW], B_POSES)
    cfg = DetectConfig(method="occupancy")
    found = {}
    for gated in (False, True):
        proc = FrameProcessor(prior, get_detector("occupancy"), cfg, free_space=free if gated else None)
        wall = new = wall_pc = new_pc = unseen = 0
        for scan in b_scans:
            res = proc.process(scan)
            hit = scan.fields["hit"]
            wall += int((hit == 0).sum())
            new += int((hit == 1).sum())
            wall_pc += int((res.change[hit == 0] == Label.POSITIVE).sum())
            new_pc += int((res.change[hit == 1] == Label.POSITIVE).sum())
            unseen += res.num_unseen
        found[gated] = (wall_pc / wall, new_pc / new, unseen)
    # Without the gate the wall A never saw is "new"; with it, static. The new box stays new.
    assert found[False][0] > 0.6 and found[False][1] > 0.4 and found[False][2] == 0
    assert found[True][0] < 0.05
    assert found[True][1] > 0.9 * found[False][1]
    assert found[True][2] > 0


def _write_bag(path, scans: list[Scan]) -> None:
    with BagWriter(path) as bw:
        for s in scans:
            p = s.points
            bw.write_pointcloud2("/lidar", s.stamp_ns, "lidar", {"x": p[:, 0], "y": p[:, 1], "z": p[:, 2]})
            bw.write_odometry("/odom", s.stamp_ns, "map", "lidar", s.pose)


def test_build_map_writes_it_and_detect_gates_with_it(tmp_path, capsys):
    a_scans = _scans([CONTAINER], A_POSES * 3)
    _write_bag(tmp_path / "a", a_scans)
    _write_bag(tmp_path / "b", _scans([WALL, NEW], B_POSES))
    prior = tmp_path / "prior.pcd"
    assert run(["build-map", str(tmp_path / "a"), "-o", str(prior), "--hd-removal", "none", "-q"]) == 0
    free_file = tmp_path / "prior.free.npz"
    free = read_free_space(free_file, prior)  # it names the map written beside it
    assert free.voxel == 0.5 and free.scans == len(a_scans)
    assert free.map_sha256 == hashlib.sha256(prior.read_bytes()).hexdigest()
    # the file is what the library builds from the same bag
    again = free_space_from_scans(open_session(tmp_path / "a"))
    np.testing.assert_array_equal(free.keys, again.keys)

    def detect(name: str, *extra: str) -> dict:
        code = run(["detect", str(tmp_path / "b"), "--map", str(prior), "-o", str(tmp_path / name),
                    "--method", "occupancy", "-q", *extra])  # fmt: skip
        assert code == 0, capsys.readouterr().err
        return json.loads((tmp_path / name / "run.json").read_text())

    auto, off = detect("auto"), detect("off", "--no-free-space")
    explicit = detect("explicit", "--free-space", str(free_file))
    assert auto["inputs"]["free_space"] == str(free_file.resolve())
    assert off["inputs"]["free_space"] is None and off["summary"]["num_pc_unseen"] == 0
    assert auto["summary"]["num_pc_unseen"] > 0
    assert auto["summary"]["num_pc"] + auto["summary"]["num_pc_unseen"] == off["summary"]["num_pc"]
    assert explicit["summary"]["num_pc"] == auto["summary"]["num_pc"]
    header = (tmp_path / "auto" / "frames.csv").read_text().splitlines()[0].split(",")
    assert "num_pc_unseen" in header

    # bad input: one line, exit 2, nothing written
    capsys.readouterr()
    code = run(["detect", str(tmp_path / "b"), "--map", str(prior), "-o", str(tmp_path / "bad"),
                "--free-space", str(tmp_path / "nothing.free.npz"), "-q"])  # fmt: skip
    assert code == 2 and "does not exist" in capsys.readouterr().err
    assert not (tmp_path / "bad").exists()
    code = run(["detect", str(tmp_path / "b"), "--map", str(prior), "-o", str(tmp_path / "bad"),
                "--free-space", str(free_file), "--no-free-space", "-q"])  # fmt: skip
    assert code == 2 and "exclude each other" in capsys.readouterr().err
    # build-map again: the free space beside the map counts as an output (--force replaces it)
    code = run(["build-map", str(tmp_path / "a"), "-o", str(tmp_path / "other.pcd"), "--hd-removal", "none",
                "--free-voxel", "0", "-q"])  # fmt: skip
    assert code == 0 and not (tmp_path / "other.free.npz").exists()
    (tmp_path / "prior.pcd").unlink()
    code = run(["build-map", str(tmp_path / "a"), "-o", str(prior), "--hd-removal", "none", "-q"])
    assert code == 2 and "prior.free.npz exists" in capsys.readouterr().err
