"""`chamelion info` and the one-line error contract of the I/O layer, through the CLI."""

from __future__ import annotations

import json

import numpy as np
import pytest

from chamelion_cli.cli import run
from chamelion_cli.geometry.transforms import matrix_from_xyz_rpy
from chamelion_cli.io.bagwriter import BagWriter
from chamelion_cli.io.pcd import write_pcd

T0 = 1_700_000_000_000_000_000


def _bag(path, n_scans=3, label=True):
    rng = np.random.default_rng(0)
    with BagWriter(path) as bag:
        bag.write_tf(T0, [("base_link", "velodyne", matrix_from_xyz_rpy(0, 0, 1.5, 0, 0, 0))], static=True)
        for k in range(n_scans):
            n = 100 + 10 * k
            f = {c: rng.normal(size=n).astype(np.float32) for c in "xyz"}
            f["intensity"] = rng.random(n, dtype=np.float32)
            if label:
                f["label"] = rng.choice(np.array([0, 1, 251], np.uint16), n)
            f["normal"] = rng.normal(size=(n, 3)).astype(np.float32)
            s = T0 + k * 100_000_000
            bag.write_tf(s, [("map", "base_link", matrix_from_xyz_rpy(k, 0, 0, 0, 0, 0))])
            bag.write_odometry("/odom", s, "map", "base_link", matrix_from_xyz_rpy(k, 0, 0, 0, 0, 0))
            bag.write_pointcloud2("/velodyne_points", s, "velodyne", f)
        bag.set_metadata("source", "test")


def _json(capsys, args):
    assert run(args) == 0
    return json.loads(capsys.readouterr().out)


def test_info_json_on_our_bag(tmp_path, capsys):
    _bag(tmp_path / "b")
    info = _json(capsys, ["info", str(tmp_path / "b"), "--json"])
    assert info["container"] == "rosbag2 (MCAP)" and info["duration_s"] == 0.2
    assert {t["topic"]: t["messages"] for t in info["topics"]} == {
        "/tf_static": 1,
        "/tf": 3,
        "/odom": 3,
        "/velodyne_points": 3,
    }
    (pc,) = info["point_clouds"]
    assert pc["frame_id"] == "velodyne" and pc["messages"] == 3 and pc["rate_hz"] == 10.0
    assert pc["points_per_message"] == {"min": 100, "median": 110, "max": 120}
    assert [(f["name"], f["type"], f["count"]) for f in pc["fields"]] == [
        ("x", "float32", 1),
        ("y", "float32", 1),
        ("z", "float32", 1),
        ("intensity", "float32", 1),
        ("label", "uint16", 1),
        ("normal", "float32", 3),
    ]
    assert pc["ground_truth_labels"] is True and pc["label_type"] == "uint16"
    assert pc["tf_resolves"] is True
    assert pc["poses"]["source"] == "/tf chain map -> base_link -> velodyne"
    assert (
        info["pose_topics"][0]["topic"] == "/odom" and info["pose_topics"][0]["child_frame_id"] == "base_link"
    )
    assert info["tf"]["chains"] == ["map -> base_link -> velodyne"]
    assert info["tf"]["static_edges"] == ["base_link -> velodyne"]
    assert info["metadata"] == {"source": "test"}


def test_info_tables(tmp_path, capsys):
    _bag(tmp_path / "b", label=False)
    assert run(["info", str(tmp_path / "b")]) == 0
    out = capsys.readouterr().out
    for text in (
        "/velodyne_points",
        "sensor_msgs/msg/PointCloud2",
        "min 100",
        "max 120",
        "no `label` field",
        "map -> base_link -> velodyne",
        "normal",
        "poses for /velodyne_points: /tf chain",
    ):
        assert text in out, text


def test_info_on_real_recordings(real_data, capsys):
    info = _json(capsys, ["info", str(real_data / "embag_luminar_ros1" / "test.bag"), "--json"])
    (pc,) = info["point_clouds"]
    assert pc["topic"] == "/luminar_pointcloud" and pc["messages"] == 5
    assert pc["points_per_message"]["min"] == 35_707 and pc["points_per_message"]["max"] == 36_457
    assert [f["name"] for f in pc["fields"]] == [
        "x",
        "y",
        "z",
        "intensity",
        "time_sec",
        "time_nsec",
        "laser_id",
    ]
    assert pc["ground_truth_labels"] is False and pc["poses"]["source"] == "none"
    info = _json(capsys, ["info", str(real_data / "kitti00_frames0-5"), "--json"])
    assert info["messages"] == 6 and info["point_clouds"][0]["points_per_message"]["max"] == 124_668
    info = _json(capsys, ["info", str(real_data / "nebula_pcds" / "velodyne_vlp16.pcd"), "--json"])
    assert info["points"] == 14_831 and info["fields"][5] == {"name": "channel", "type": "uint16", "count": 1}


def test_info_on_pcd_with_labels(tmp_path, capsys):
    write_pcd(tmp_path / "m.pcd", np.zeros((5, 3)), {"label": np.array([0, 0, 2, 251, 0], np.uint8)})
    info = _json(capsys, ["info", str(tmp_path / "m.pcd"), "--json"])
    assert info["label_counts"] == {"0": 3, "2": 1, "251": 1}


def _error(capsys, args, message):
    code = run(args)
    err = capsys.readouterr().err
    assert code == 2, err
    lines = err.strip().splitlines()
    assert lines[0].startswith("chamelion: error: ") and "Traceback" not in err
    assert message in err, err
    return err


def test_cli_errors(tmp_path, capsys):
    _error(capsys, ["info", str(tmp_path / "nope.bag")], "nope.bag: no such file or directory")
    (tmp_path / "notes.txt").write_text("not a bag")
    _error(capsys, ["info", str(tmp_path / "notes.txt")], "not a bag (expected a ROS1 .bag, an .mcap file")
    _bag(tmp_path / "b")
    blob = (tmp_path / "b" / "b.mcap").read_bytes()
    (tmp_path / "half.mcap").write_bytes(blob[: len(blob) // 2])
    _error(capsys, ["info", str(tmp_path / "half.mcap")], "MCAP file is truncated")
    err = _error(
        capsys, ["info", str(tmp_path / "b"), "--topic", "/lidar"], "no topic /lidar; PointCloud2 topics:"
    )
    assert "  --topic /velodyne_points" in err
    _error(
        capsys,
        ["info", str(tmp_path / "b"), "--topic", "/odom"],
        "topic /odom is nav_msgs/msg/Odometry, not sensor_msgs",
    )
    with BagWriter(tmp_path / "poses_only") as bag:
        bag.write_odometry("/odom", T0, "map", "base_link", np.eye(4))
    _error(
        capsys,
        ["info", str(tmp_path / "poses_only")],
        "no sensor_msgs/PointCloud2 topic (has /odom (nav_msgs/msg/Odometry))",
    )
    (tmp_path / "broken.pcd").write_text(
        "VERSION 0.7\nFIELDS x y z\nSIZE 4 4\nTYPE F F F\nWIDTH 1\nPOINTS 1\nDATA ascii\n1 2 3\n"
    )
    _error(capsys, ["info", str(tmp_path / "broken.pcd")], "broken PCD header: 3 FIELDS but 2 SIZE entries")
    folder = tmp_path / "scans"
    folder.mkdir()
    np.zeros((10, 4), np.float32).tofile(folder / "000000.bin")
    (tmp_path / "bad_poses.txt").write_text("1 0 0 0 0 1 0 0 0 0 1 0\n1 0 0 0 0 1 0 0 0 0 1\n")
    _error(
        capsys,
        ["info", str(folder), "--poses", str(tmp_path / "bad_poses.txt")],
        "bad_poses.txt:2: 11 columns, expected 12",
    )


def _kitti_scans(folder, n=3):
    folder.mkdir(parents=True)
    for k in range(n):
        rows = np.random.default_rng(k).normal(size=(50 + k, 4)).astype("<f4")
        rows[0, 0] = np.nan
        rows.tofile(folder / f"{k:06d}.bin")


def _kitti_poses(path, n=3):
    path.write_text("".join(f"1 0 0 {k} 0 1 0 0 0 0 1 0\n" for k in range(n)))


def test_info_on_one_kitti_scan(tmp_path, capsys):
    _kitti_scans(tmp_path / "seq" / "velodyne")
    _kitti_poses(tmp_path / "seq" / "poses.txt")
    scan = tmp_path / "seq" / "velodyne" / "000001.bin"
    info = _json(capsys, ["info", str(scan), "--json"])
    assert info["container"].startswith("KITTI .bin scan") and info["points"] == 51
    assert info["finite_points"] == 50
    assert [f["name"] for f in info["fields"]] == ["x", "y", "z", "intensity"]
    sf = info["scan_folder"]
    assert sf["scans"] == 3 and sf["pose_file"] == str(tmp_path / "seq" / "poses.txt")
    assert sf["read_as"] == f"chamelion build-map {scan.parent} --poses {tmp_path / 'seq' / 'poses.txt'} ..."
    assert run(["info", str(scan)]) == 0
    out = " ".join(capsys.readouterr().out.split())
    assert "points: 51 (50 finite)" in out and "one of 3 .bin scans" in out and "read the scans as:" in out
    # a scan that is not a whole number of KITTI points: one line, exit 2
    (tmp_path / "odd.bin").write_bytes(b"\x00" * 20)
    _error(capsys, ["info", str(tmp_path / "odd.bin")], "not a whole number of KITTI points")


def test_info_on_a_kitti_sequence_folder(tmp_path, capsys):
    seq = tmp_path / "dataset" / "sequences" / "00"
    _kitti_scans(seq / "velodyne")
    (seq / "calib.txt").write_text("Tr: 1 0 0 0 0 1 0 0 0 0 1 0\n")
    # no poses.txt in the sequence: KITTI odometry keeps them in dataset/poses/00.txt
    (tmp_path / "dataset" / "poses").mkdir()
    _kitti_poses(tmp_path / "dataset" / "poses" / "00.txt")
    info = _json(capsys, ["info", str(seq), "--json"])
    assert info["container"] == "KITTI sequence: velodyne/ holds 3 KITTI .bin scans"
    pc = info["point_clouds"][0]
    assert pc["messages"] == 3 and pc["points_per_message"] == {"min": 50, "median": 51, "max": 52}
    assert pc["poses"]["source"].startswith("poses file") and "3 poses, one per scan" in pc["poses"]["source"]
    k = info["kitti"]
    assert k["pose_file"] == str(tmp_path / "dataset" / "poses" / "00.txt") and k["calib"] and not k["times"]
    # the velodyne/ folder itself: its poses lie one folder up in a SemanticKITTI layout
    _kitti_poses(seq / "poses.txt")
    info = _json(capsys, ["info", str(seq / "velodyne"), "--json"])
    assert f"{seq / 'poses.txt'} lies beside it: pass --poses" in info["point_clouds"][0]["poses"]["reason"]
    assert run(["info", str(seq)]) == 0
    assert f"read the scans as: chamelion build-map {seq / 'velodyne'}" in capsys.readouterr().out
    # a poses file with another count of rows is refused when named
    _kitti_poses(tmp_path / "two.txt", n=2)
    _error(capsys, ["info", str(seq), "--poses", str(tmp_path / "two.txt")], "2 poses for 3 scans")


def test_info_on_the_real_kitti_layout_session(real_data, capsys):
    info = _json(capsys, ["info", str(real_data / "balm_hall_session_a"), "--json"])
    assert info["container"] == "KITTI sequence: velodyne/ holds 30 KITTI .bin scans"
    assert info["point_clouds"][0]["poses"]["source"].endswith("(KITTI, 30 poses, one per scan)")
    assert info["kitti"]["times"].endswith("times.txt")


def test_info_on_a_pcd_with_more_data_than_points(tmp_path, capsys):
    good = write_pcd(tmp_path / "m.pcd", np.zeros((5, 3)))
    (tmp_path / "long.pcd").write_bytes(good.read_bytes() + b"\x00" * 12)
    _error(capsys, ["info", str(tmp_path / "long.pcd")], "PCD data does not match its header: 72 bytes for 5")


def test_split_bag_through_cli(tmp_path, capsys):
    split = tmp_path / "split"
    split.mkdir()
    _bag(tmp_path / "a", n_scans=2)
    (tmp_path / "a" / "a.mcap").rename(split / "rec_0.mcap")
    info = _json(capsys, ["info", str(split), "--json"])
    assert info["container"] == "MCAP file" and info["point_clouds"][0]["messages"] == 2


@pytest.mark.parametrize("flag", ["--debug"])
def test_debug_shows_traceback(tmp_path, capsys, flag):
    assert run([flag, "info", str(tmp_path / "nope")]) == 2
    err = capsys.readouterr().err
    assert "Traceback" in err and err.strip().splitlines()[-1].startswith("chamelion: error:")
