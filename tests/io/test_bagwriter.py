"""BagWriter: what it writes is read back exactly by rosbags' AnyReader and the raw mcap reader."""

from __future__ import annotations

import numpy as np
import pytest

from chamelion_cli.errors import OutputExistsError
from chamelion_cli.geometry.transforms import matrix_from_xyz_rpy
from chamelion_cli.io.bagwriter import BagWriter
from chamelion_cli.io.cdr import parse_pointcloud2
from chamelion_cli.io.pointcloud2 import decode_pointcloud2

T0 = 1_700_000_000_123_456_789


def _cloud(rng, n):
    f = {
        "x": rng.normal(size=n).astype(np.float32),
        "y": rng.normal(size=n).astype(np.float32),
        "z": rng.normal(size=n).astype(np.float32),
        "intensity": rng.random(n, np.float32),
        "change": rng.choice(np.array([0, 1, 255], np.uint8), n),
        "confidence": rng.random(n, np.float32),
        "p_change": rng.random(n, np.float32),
        "rgb": rng.random(n, np.float32),
    }
    f["x"][0] = np.nan  # invalid points are written as they are
    return f


def _write(path, rng, frames=4):
    clouds, poses = [], []
    with BagWriter(path) as bag:
        bag.write_tf(T0, [("base_link", "lidar", matrix_from_xyz_rpy(0.5, 0, 1.8, 0, 0.05, 0))], static=True)
        for i in range(frames):
            c = _cloud(rng, 500 + 37 * i)
            pose = matrix_from_xyz_rpy(i * 1.0, 0.2 * i, 0, 0, 0, 0.1 * i)
            s = T0 + i * 100_000_000
            bag.write_pointcloud2("/chamelion/scan", s, "lidar", c)
            bag.write_tf(s, [("map", "lidar", pose)])
            bag.write_odometry("/odom", s, "map", "lidar", pose)
            bag.write_pose_stamped("/pose", s, "map", pose)
            clouds.append(c)
            poses.append(pose)
        bag.set_metadata("config", '{"tau_scan": 0.9}')
    return clouds, poses


def test_anyreader_reads_back_exactly(tmp_path):
    from rosbags.highlevel import AnyReader
    from rosbags.typesys import Stores, get_typestore

    rng = np.random.default_rng(0)
    clouds, poses = _write(tmp_path / "run", rng)
    assert sorted(p.name for p in (tmp_path / "run").iterdir()) == ["metadata.yaml", "run.mcap"]
    assert [p.name for p in tmp_path.iterdir()] == ["run"]  # no temp dirs left beside it
    got_clouds, got_odom, got_tf, got_static = [], [], [], []
    with AnyReader([tmp_path / "run"], default_typestore=get_typestore(Stores.LATEST)) as reader:
        counts = {c.topic: c.msgcount for c in reader.connections}
        for conn, stamp, raw in reader.messages():
            msg = reader.deserialize(raw, conn.msgtype)
            if conn.topic == "/chamelion/scan":
                assert msg.header.frame_id == "lidar"
                assert msg.header.stamp.sec * 10**9 + msg.header.stamp.nanosec == stamp
                got_clouds.append(decode_pointcloud2(msg))
            elif conn.topic == "/odom":
                p = msg.pose.pose.position
                got_odom.append((msg.child_frame_id, p.x, p.y, p.z))
            elif conn.topic == "/tf":
                got_tf.append(msg.transforms[0])
            elif conn.topic == "/tf_static":
                got_static.append(msg.transforms[0])
    assert counts == {"/tf_static": 1, "/chamelion/scan": 4, "/tf": 4, "/odom": 4, "/pose": 4}
    for c, (points, fields, valid) in zip(clouds, got_clouds, strict=True):
        np.testing.assert_array_equal(points, np.stack([c["x"], c["y"], c["z"]], axis=1))
        assert not valid[0] and valid[1:].all()
        for k in ("intensity", "change", "confidence", "p_change", "rgb"):
            assert fields[k].dtype == c[k].dtype
            np.testing.assert_array_equal(fields[k], c[k])
    for pose, (child, x, y, z) in zip(poses, got_odom, strict=True):
        assert child == "lidar" and np.allclose([x, y, z], pose[:3, 3])
    assert got_tf[2].header.frame_id == "map" and got_tf[2].child_frame_id == "lidar"
    assert np.isclose(got_tf[2].transform.translation.x, 2.0)
    assert got_static[0].header.frame_id == "base_link" and np.isclose(
        got_static[0].transform.translation.z, 1.8
    )


def test_raw_mcap_reader_and_metadata(tmp_path):
    from mcap.reader import make_reader
    from ruamel.yaml import YAML

    rng = np.random.default_rng(1)
    clouds, _ = _write(tmp_path / "run", rng, frames=3)
    with open(tmp_path / "run" / "run.mcap", "rb") as fh:
        reader = make_reader(fh)
        summary = reader.get_summary()
        assert {s.encoding for s in summary.schemas.values()} == {"ros2msg"}
        assert {c.message_encoding for c in summary.channels.values()} == {"cdr"}
        meta = {m.name: m.metadata for m in reader.iter_metadata()}
        assert '{"tau_scan": 0.9}' in meta["rosbag2"]["serialized_metadata"]
        scans = [
            parse_pointcloud2(m.data) for _, ch, m in reader.iter_messages() if ch.topic == "/chamelion/scan"
        ]
    assert [s.stamp_ns for s in scans] == [T0, T0 + 100_000_000, T0 + 200_000_000]
    for c, s in zip(clouds, scans, strict=True):
        _, fields, _ = decode_pointcloud2(s)
        np.testing.assert_array_equal(fields["change"], c["change"])
    info = YAML(typ="safe").load((tmp_path / "run" / "metadata.yaml").read_text())[
        "rosbag2_bagfile_information"
    ]
    assert info["custom_data"] == {"config": '{"tau_scan": 0.9}'}
    assert info["storage_identifier"] == "mcap" and info["version"] == 9
    assert info["relative_file_paths"] == ["run.mcap"] and info["message_count"] == 13


def test_exception_leaves_nothing_and_existing_is_refused(tmp_path):
    target = tmp_path / "run"
    with pytest.raises(RuntimeError, match="boom"), BagWriter(target) as bag:
        bag.write_pointcloud2("/s", T0, "lidar", _cloud(np.random.default_rng(2), 10))
        raise RuntimeError("boom")
    assert list(tmp_path.iterdir()) == []
    target.mkdir()
    (target / "metadata.yaml").write_text("old")  # overwrite replaces only a bag
    with pytest.raises(OutputExistsError, match="exists"):
        BagWriter(target)
    with BagWriter(target, overwrite=True) as bag:
        bag.write_pointcloud2("/s", T0, "lidar", _cloud(np.random.default_rng(3), 10))
    assert sorted(p.name for p in target.iterdir()) == ["metadata.yaml", "run.mcap"]
    assert [p.name for p in tmp_path.iterdir()] == ["run"]


def test_one_type_per_topic(tmp_path):
    with pytest.raises(ValueError, match="already carries"), BagWriter(tmp_path / "b") as bag:
        bag.write_pose_stamped("/p", T0, "map", np.eye(4))
        bag.write_odometry("/p", T0, "map", "lidar", np.eye(4))
    assert not (tmp_path / "b").exists()
