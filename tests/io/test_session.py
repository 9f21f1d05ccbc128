"""open_session over every container, written by our writer and by independent writers; poses."""

from __future__ import annotations

import shutil

import numpy as np
import pytest

from chamelion_cli.errors import ChamelionWarning, InputError, PoseError, TopicError
from chamelion_cli.geometry.transforms import interpolate_pose, matrix_from_xyz_rpy, quat_from_matrix
from chamelion_cli.io.bagwriter import BagWriter
from chamelion_cli.io.pcd import write_pcd
from chamelion_cli.io.session import open_session

N = 4


def _assert_same(scans, clouds, factory, start=0):
    assert [s.index for s in scans] == list(range(len(clouds)))
    for k, (s, c) in enumerate(zip(scans, clouds, strict=True)):
        assert s.stamp_ns == factory.T0 + (start + k) * factory.DT
        assert s.frame_id == "lidar"
        np.testing.assert_array_equal(s.points, np.stack([c["x"], c["y"], c["z"]], axis=1))
        assert s.valid.sum() == s.num_points - 1 and not s.valid[k]
        assert set(s.fields) == {"intensity", "ring", "label", "t", "uv"}
        for name in s.fields:
            assert s.fields[name].dtype == c[name].dtype, name
            np.testing.assert_array_equal(s.fields[name], c[name])


def _write_ours(path, clouds, poses, factory, start=0, compression=None):
    with BagWriter(path, compression=compression) as bag:
        for k, (c, p) in enumerate(zip(clouds, poses, strict=True)):
            s = factory.T0 + (start + k) * factory.DT
            bag.write_odometry("/odom", s, "map", "lidar", p)
            bag.write_pointcloud2("/points", s, "lidar", c)
        bag.set_metadata("run", "42")


@pytest.mark.parametrize("compression", [None, "zstd"])
def test_our_rosbag2_mcap_and_bare_mcap(tmp_path, factory, compression):
    clouds, poses = factory.make_clouds(N), factory.scan_poses(N)
    _write_ours(tmp_path / "bag", clouds, poses, factory, compression=compression)
    with open_session(tmp_path / "bag") as s:
        assert s.container == "rosbag2 (MCAP)" and s.topic == "/points" and s.num_messages == N
        assert s.metadata == {"run": "42"}
        assert s.pose_source.startswith("pose topic /odom")
        scans = list(s)
    _assert_same(scans, clouds, factory)
    for sc, p in zip(scans, poses, strict=True):
        np.testing.assert_allclose(sc.pose, p, atol=1e-12)
    # the .mcap alone, without metadata.yaml: the metadata comes from the MCAP metadata record
    shutil.copy(tmp_path / "bag" / "bag.mcap", tmp_path / "bare.mcap")
    with open_session(tmp_path / "bare.mcap") as s:
        assert s.container == "MCAP file" and s.metadata == {"run": "42"}
        _assert_same(list(s), clouds, factory)


@pytest.mark.parametrize("storage", ["sqlite3", "mcap"])
def test_rosbags_written_rosbag2(tmp_path, factory, storage):
    clouds, poses = factory.make_clouds(N, seed=1), factory.scan_poses(N)
    factory.write_rosbags_rosbag2(tmp_path / "bag", clouds, poses, storage)
    with open_session(tmp_path / "bag") as s:
        assert s.container == ("rosbag2 (sqlite3)" if storage == "sqlite3" else "rosbag2 (MCAP)")
        assert s.metadata == {"who": "rosbags"}
        scans = list(s)
    _assert_same(scans, clouds, factory)
    np.testing.assert_allclose(scans[2].pose, poses[2], atol=1e-12)


def test_ros1_bag_and_split_ros1(tmp_path, factory):
    clouds, poses = factory.make_clouds(2 * N, seed=2), factory.scan_poses(2 * N)
    factory.write_ros1(tmp_path / "one.bag", clouds, poses)
    with open_session(tmp_path / "one.bag") as s:
        assert s.container == "ROS1 bag"
        _assert_same(list(s), clouds, factory)
    split = tmp_path / "split"
    split.mkdir()
    factory.write_ros1(split / "rec_10.bag", clouds[N:], poses[N:], start=N)  # natural order: 2 < 10
    factory.write_ros1(split / "rec_2.bag", clouds[:N], poses[:N])
    with open_session(split) as s:
        assert s.container == "directory of 2 ROS1 bags" and s.num_messages == 2 * N
        _assert_same(list(s), clouds, factory)


def test_split_mcap_directory_and_foreign_mcap_writer(tmp_path, factory):
    clouds = factory.make_clouds(2 * N, seed=3)
    split = tmp_path / "split"
    split.mkdir()
    # the mcap package's writer: lz4, 4 KiB chunks, so clouds span chunk boundaries
    factory.write_mcap_lib(split / "part_1.mcap", clouds[N:], start=N, compression="lz4")
    factory.write_mcap_lib(split / "part_0.mcap", clouds[:N], compression="none", chunk_size=1 << 20)
    with open_session(split) as s:
        assert s.container == "directory of 2 MCAP files" and s.num_messages == 2 * N
        assert s.metadata == {"chamelion.config": "{}"}
        _assert_same(list(s), clouds, factory)


def test_mcap_with_overlapping_chunks_is_read_in_time_order(tmp_path, factory):
    from mcap.writer import CompressionType, Writer
    from rosbags.typesys import Stores, get_typestore

    clouds = factory.make_clouds(6, seed=4)
    ts = get_typestore(Stores.LATEST)
    msgdef, _ = ts.generate_msgdef("sensor_msgs/msg/PointCloud2", ros_version=2)
    order = [1, 0, 3, 2, 5, 4]  # written out of log-time order, one chunk per message
    with (tmp_path / "o.mcap").open("wb") as fh:
        w = Writer(fh, chunk_size=1, compression=CompressionType.NONE)
        w.start()
        cid = w.register_channel(
            "/points", "cdr", w.register_schema("sensor_msgs/msg/PointCloud2", "ros2msg", msgdef.encode())
        )
        for k in order:
            s = factory.T0 + k * factory.DT
            w.add_message(
                cid,
                log_time=s,
                publish_time=s,
                data=bytes(
                    ts.serialize_cdr(
                        factory._pc2_msg(ts, clouds[k], s, "lidar"), "sensor_msgs/msg/PointCloud2"
                    )
                ),
            )
        w.finish()
    with open_session(tmp_path / "o.mcap") as s:
        _assert_same(list(s), clouds, factory)


def test_real_embag_ros1(real_data):
    with open_session(real_data / "embag_luminar_ros1" / "test.bag") as s:
        assert s.topic == "/luminar_pointcloud" and s.frame_id == "luminar_lidar" and s.num_messages == 5
        # its only odometry topic is a simulator's clock (60 s), so it is not picked by itself
        assert s.pose_source == "none" and "does not overlap" in s.no_pose_reason
        scans = list(s)
    assert len(scans) == 5
    counts = [sc.num_points for sc in scans]
    assert min(counts) == 35_707 and max(counts) == 36_457
    want = {"intensity": np.float32, "time_sec": np.uint32, "time_nsec": np.uint32, "laser_id": np.uint16}
    for sc in scans:
        assert {k: v.dtype for k, v in sc.fields.items()} == {k: np.dtype(v) for k, v in want.items()}
        assert sc.valid.all() and sc.pose is None
        assert np.abs(sc.points).max() < 1000  # metres, not garbage from a misread layout
    # per-point times are those of the scan: a semantic check of the uint32 columns
    sec = scans[0].fields["time_sec"].astype(np.int64) * 10**9 + scans[0].fields["time_nsec"]
    assert abs(int(np.median(sec)) - scans[0].stamp_ns) < 200_000_000
    assert np.all(np.diff([sc.stamp_ns for sc in scans]) > 0)


def test_real_kitti_folder(real_data, tmp_path):
    src = real_data / "kitti00_frames0-5"
    with open_session(src) as s:
        assert s.container.startswith("folder of 6 KITTI .bin") and s.pose_source == "none"
        scans = list(s)
    assert len(scans) == 6 and all(120_000 < sc.num_points < 130_000 for sc in scans)
    raw = np.fromfile(src / "000003.bin", dtype=np.float32).reshape(-1, 4)
    np.testing.assert_array_equal(scans[3].points, raw[:, :3])
    np.testing.assert_array_equal(scans[3].fields["intensity"], raw[:, 3])
    # with a KITTI poses file (one row per scan) beside copies of the scans
    folder = tmp_path / "kitti"
    folder.mkdir()
    for f in sorted(src.glob("*.bin"))[:3]:
        (folder / f.name).symlink_to(f)
    poses = [matrix_from_xyz_rpy(k, 0, 0, 0, 0, 0.1 * k) for k in range(3)]
    (folder / "poses.txt").write_text(
        "".join(" ".join(f"{v:.9f}" for v in p[:3].ravel()) + "\n" for p in poses)
    )
    with open_session(folder, require_poses=True) as s:
        assert "KITTI" in s.pose_source
        got = list(s)
    for sc, p in zip(got, poses, strict=True):
        np.testing.assert_allclose(sc.pose, p, atol=1e-8)


def test_pcd_folder_with_tum_poses_and_stamped_names(tmp_path):
    rng = np.random.default_rng(5)
    stamps = [1_700_000_000_000_000_000 + k * 100_000_000 for k in range(4)]
    for s in stamps:
        write_pcd(
            tmp_path / f"{s}.pcd",
            rng.normal(size=(50, 3)).astype(np.float32),
            {"ring": np.arange(50, dtype=np.uint8)},
        )
    a, b = matrix_from_xyz_rpy(0, 0, 0, 0, 0, 0), matrix_from_xyz_rpy(10, 0, 0, 0, 0, 1.0)
    qa, qb = quat_from_matrix(a), quat_from_matrix(b)
    # the TUM poses span 0 .. 0.25 s: scans at 0, 0.1, 0.2 s are covered, the one at 0.3 s is not
    tum = tmp_path / "traj.tum"
    tum.write_text(
        "# stamp x y z qx qy qz qw\n"
        f"1700000000.000000000 0 0 0 {' '.join(map(str, qa))}\n"
        f"1700000000.250000000 10 0 0 {' '.join(map(str, qb))}\n"
    )
    with open_session(tmp_path, poses=tum) as s:
        assert s.container == "folder of 4 PCD scans" and "TUM" in s.pose_source
        with pytest.warns(ChamelionWarning, match="1 of 4 scans .* have no pose"):  # said, not only counted
            scans = list(s)
        assert s.skipped_no_pose == 1  # the scan at 0.3 s is after the last pose
    assert [sc.index for sc in scans] == [0, 1, 2]
    np.testing.assert_allclose(scans[1].pose, interpolate_pose(a, b, 0.4), atol=1e-9)
    assert scans[0].fields["ring"].dtype == np.uint8
    with (
        pytest.raises(PoseError, match="outside the poses"),
        open_session(tmp_path, poses=tum, strict_pose_range=True) as s,
    ):
        list(s)


def _tf_bag(path, factory, with_odom=0):
    clouds = factory.make_clouds(N, seed=6)
    ext = matrix_from_xyz_rpy(0.3, 0.0, 1.7, 0.0, 0.02, 0.0)
    body = [matrix_from_xyz_rpy(k * 1.0, 0, 0, 0, 0, 0.05 * k) for k in range(N + 1)]
    with BagWriter(path) as bag:
        bag.write_tf(factory.T0, [("base_link", "lidar", ext)], static=True)
        for k in range(N + 1):  # tf at the scan times minus 50 ms, so scans interpolate
            s = factory.T0 + k * factory.DT - 50_000_000
            bag.write_tf(s, [("map", "odom", np.eye(4)), ("odom", "base_link", body[k])])
            for j in range(with_odom):
                bag.write_odometry(f"/odom{j}", s, "odom", "base_link", body[k])
        for k, c in enumerate(clouds):
            bag.write_pointcloud2("/points", factory.T0 + k * factory.DT, "lidar", c)
    want = [interpolate_pose(body[k], body[k + 1], 0.5) @ ext for k in range(N)]
    return want, body, ext


def test_tf_chain_with_static_extrinsic(tmp_path, factory):
    want, _, _ = _tf_bag(tmp_path / "b", factory)
    with open_session(tmp_path / "b") as s:
        assert s.pose_source == "/tf chain map -> odom -> base_link -> lidar"
        scans = list(s)
    assert len(scans) == N and s.skipped_no_pose == 0
    for sc, p in zip(scans, want, strict=True):
        np.testing.assert_allclose(sc.pose, p, atol=1e-9)
    with open_session(tmp_path / "b", map_frame="odom") as s:
        assert s.pose_source == "/tf chain odom -> base_link -> lidar"


def test_odometry_of_body_frame_uses_static_extrinsic(tmp_path, factory):
    want, _, _ = _tf_bag(tmp_path / "b", factory, with_odom=2)
    # tf resolves, so it wins over the two odometry topics
    with open_session(tmp_path / "b") as s:
        assert s.pose_source.startswith("/tf chain")
    # without the map frame in tf, two odometry topics are ambiguous: listed as options
    with pytest.raises(PoseError, match=r"2 pose topics.*\n  --pose-topic /odom0\n  --pose-topic /odom1"):
        open_session(tmp_path / "b", map_frame="world")
    with open_session(tmp_path / "b", pose_topic="/odom1") as s:
        assert "then tf base_link -> lidar" in s.pose_source
        scans = list(s)
    for sc, p in zip(scans, want, strict=True):
        np.testing.assert_allclose(sc.pose, p, atol=1e-9)


def test_pose_stamped_and_transform_stamped_topics(tmp_path, factory):
    from rosbags.typesys import Stores, get_typestore

    ts = get_typestore(Stores.LATEST)
    t = ts.types
    clouds, poses = factory.make_clouds(N, seed=7), factory.scan_poses(N)
    with BagWriter(tmp_path / "b") as bag:
        for k, (c, p) in enumerate(zip(clouds, poses, strict=True)):
            s = factory.T0 + k * factory.DT
            bag.write_pose_stamped("/pose", s, "map", p)
            q = quat_from_matrix(p)
            sec, nsec = divmod(s, 10**9)
            tr = t["geometry_msgs/msg/TransformStamped"](
                header=t["std_msgs/msg/Header"](
                    stamp=t["builtin_interfaces/msg/Time"](sec=sec, nanosec=nsec), frame_id="map"
                ),
                child_frame_id="lidar",
                transform=t["geometry_msgs/msg/Transform"](
                    translation=t["geometry_msgs/msg/Vector3"](x=p[0, 3], y=p[1, 3], z=p[2, 3]),
                    rotation=t["geometry_msgs/msg/Quaternion"](x=q[0], y=q[1], z=q[2], w=q[3]),
                ),
            )
            bag.write_message("/tr", "geometry_msgs/msg/TransformStamped", s, tr)
            bag.write_pointcloud2("/points", s, "lidar", c)
    for topic in ("/pose", "/tr"):
        with open_session(tmp_path / "b", pose_topic=topic) as s:
            scans = list(s)
        for sc, p in zip(scans, poses, strict=True):
            np.testing.assert_allclose(sc.pose, p, atol=1e-12)


def test_topic_choice_errors(tmp_path, factory):
    clouds = factory.make_clouds(1)
    with BagWriter(tmp_path / "two") as bag:
        bag.write_pointcloud2("/a", factory.T0, "lidar", clouds[0])
        bag.write_pointcloud2("/b", factory.T0, "lidar", clouds[0])
        bag.write_pose_stamped("/pose", factory.T0, "map", np.eye(4))
    with pytest.raises(TopicError, match=r"2 PointCloud2 topics, pick one:\n  --topic /a\n  --topic /b$"):
        open_session(tmp_path / "two")
    with pytest.raises(TopicError, match="no topic /c; PointCloud2 topics:\n  --topic /a"):
        open_session(tmp_path / "two", topic="/c")
    with pytest.raises(TopicError, match="/pose is geometry_msgs/msg/PoseStamped, not sensor_msgs"):
        open_session(tmp_path / "two", topic="/pose")
    with pytest.raises(TopicError, match="/a is sensor_msgs/msg/PointCloud2; a pose topic is"):
        open_session(tmp_path / "two", topic="/b", pose_topic="/a")
    with BagWriter(tmp_path / "none") as bag:
        bag.write_pose_stamped("/pose", factory.T0, "map", np.eye(4))
    with pytest.raises(TopicError, match=r"no sensor_msgs/PointCloud2 topic \(has /pose"):
        open_session(tmp_path / "none")


def test_container_errors(tmp_path, factory):
    with pytest.raises(InputError, match="no such file or directory"):
        open_session(tmp_path / "missing.bag")
    (tmp_path / "notes.txt").write_text("hello")
    with pytest.raises(InputError, match="not a bag"):
        open_session(tmp_path / "notes.txt")
    _write_ours(tmp_path / "bag", factory.make_clouds(N), factory.scan_poses(N), factory)
    blob = (tmp_path / "bag" / "bag.mcap").read_bytes()
    (tmp_path / "half.mcap").write_bytes(blob[: len(blob) // 2])
    with pytest.raises(InputError, match="MCAP file is truncated"):
        open_session(tmp_path / "half.mcap")
    factory.write_ros1(tmp_path / "full.bag", factory.make_clouds(N), factory.scan_poses(N))
    blob = (tmp_path / "full.bag").read_bytes()
    (tmp_path / "half.bag").write_bytes(blob[: len(blob) // 2])
    with pytest.raises(InputError, match=r"half.bag: cannot read bag \(Bag index looks damaged"):
        open_session(tmp_path / "half.bag")
    (tmp_path / "empty").mkdir()
    with pytest.raises(InputError, match="no bag, MCAP or scan files"):
        open_session(tmp_path / "empty")
    with BagWriter(tmp_path / "nopose") as bag:
        bag.write_pointcloud2("/points", factory.T0, "lidar", factory.make_clouds(1)[0])
    with pytest.raises(PoseError, match="no pose source"):
        open_session(tmp_path / "nopose", require_poses=True)


def test_mcap_without_summary_section(tmp_path, factory):
    from mcap.writer import CompressionType, IndexType, Writer
    from rosbags.typesys import Stores, get_typestore

    clouds = factory.make_clouds(3, seed=8)
    ts = get_typestore(Stores.LATEST)
    msgdef, _ = ts.generate_msgdef("sensor_msgs/msg/PointCloud2", ros_version=2)
    with (tmp_path / "u.mcap").open("wb") as fh:
        w = Writer(
            fh,
            index_types=IndexType.NONE,
            repeat_channels=False,
            repeat_schemas=False,
            use_statistics=False,
            use_summary_offsets=False,
            compression=CompressionType.ZSTD,
        )
        w.start()
        cid = w.register_channel(
            "/points", "cdr", w.register_schema("sensor_msgs/msg/PointCloud2", "ros2msg", msgdef.encode())
        )
        for k, c in enumerate(clouds):
            s = factory.T0 + k * factory.DT
            w.add_message(
                cid,
                log_time=s,
                publish_time=s,
                data=bytes(
                    ts.serialize_cdr(factory._pc2_msg(ts, c, s, "lidar"), "sensor_msgs/msg/PointCloud2")
                ),
            )
        w.finish()
    with open_session(tmp_path / "u.mcap") as s:
        assert s.num_messages == 3
        _assert_same(list(s), clouds, factory)
