"""Small recordings written by independent writers, for the reader tests (the ``factory`` fixture)."""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pytest

from chamelion_cli.geometry.transforms import matrix_from_xyz_rpy, quat_from_matrix
from chamelion_cli.io.pointcloud2 import encode_pointcloud2

T0 = 1_700_000_000_000_000_000
DT = 100_000_000


def make_clouds(n_scans: int = 4, seed: int = 0) -> list[dict[str, np.ndarray]]:
    """Per-scan field dicts with several dtypes, a count-2 field and NaN rows."""
    rng = np.random.default_rng(seed)
    out = []
    for i in range(n_scans):
        n = 200 + 31 * i
        c = {
            "x": (rng.normal(size=n) * 20).astype(np.float32),
            "y": (rng.normal(size=n) * 20).astype(np.float32),
            "z": rng.normal(size=n).astype(np.float32),
            "intensity": rng.random(n, dtype=np.float32),
            "ring": rng.integers(0, 64, n).astype(np.uint16),
            "label": rng.choice(np.array([0, 1, 251], np.uint32), n),
            "t": rng.random(n),
            "uv": rng.integers(-100, 100, (n, 2)).astype(np.int16),
        }
        c["x"][i] = np.nan
        out.append(c)
    return out


def scan_poses(n_scans: int) -> list[np.ndarray]:
    return [matrix_from_xyz_rpy(2.0 * i, 0.5 * i, 0.1, 0, 0, 0.2 * i) for i in range(n_scans)]


def _pc2_msg(ts, fields_dict, stamp_ns, frame, ros1=False):
    t = ts.types
    pf, step, data = encode_pointcloud2(fields_dict)
    n = len(data) // step
    sec, nsec = divmod(stamp_ns, 1_000_000_000)
    stamp = t["builtin_interfaces/msg/Time"](sec=sec, nanosec=nsec)
    header = (
        t["std_msgs/msg/Header"](seq=0, stamp=stamp, frame_id=frame)
        if ros1
        else t["std_msgs/msg/Header"](stamp=stamp, frame_id=frame)
    )
    return t["sensor_msgs/msg/PointCloud2"](
        header=header,
        height=1,
        width=n,
        fields=[
            t["sensor_msgs/msg/PointField"](name=f.name, offset=f.offset, datatype=f.datatype, count=f.count)
            for f in pf
        ],
        is_bigendian=False,
        point_step=step,
        row_step=step * n,
        data=np.frombuffer(data, np.uint8),
        is_dense=False,
    )


def _odom_msg(ts, stamp_ns, pose, ros1=False):
    t = ts.types
    sec, nsec = divmod(stamp_ns, 1_000_000_000)
    stamp = t["builtin_interfaces/msg/Time"](sec=sec, nanosec=nsec)
    header = (
        t["std_msgs/msg/Header"](seq=0, stamp=stamp, frame_id="map")
        if ros1
        else t["std_msgs/msg/Header"](stamp=stamp, frame_id="map")
    )
    q = quat_from_matrix(pose)
    p = t["geometry_msgs/msg/Pose"](
        position=t["geometry_msgs/msg/Point"](x=pose[0, 3], y=pose[1, 3], z=pose[2, 3]),
        orientation=t["geometry_msgs/msg/Quaternion"](x=q[0], y=q[1], z=q[2], w=q[3]),
    )
    v = t["geometry_msgs/msg/Vector3"](x=0.0, y=0.0, z=0.0)
    return t["nav_msgs/msg/Odometry"](
        header=header,
        child_frame_id="lidar",
        pose=t["geometry_msgs/msg/PoseWithCovariance"](pose=p, covariance=np.zeros(36)),
        twist=t["geometry_msgs/msg/TwistWithCovariance"](
            twist=t["geometry_msgs/msg/Twist"](linear=v, angular=v), covariance=np.zeros(36)
        ),
    )


def write_rosbags_rosbag2(path: Path, clouds, poses, storage: str, start: int = 0) -> None:
    """rosbag2 (sqlite3 or mcap) written by rosbags' own Writer and serializer."""
    from rosbags.rosbag2 import StoragePlugin, Writer
    from rosbags.typesys import Stores, get_typestore

    ts = get_typestore(Stores.ROS2_HUMBLE)
    plugin = StoragePlugin.SQLITE3 if storage == "sqlite3" else StoragePlugin.MCAP
    with Writer(path, version=8, storage_plugin=plugin) as w:
        cc = w.add_connection("/points", "sensor_msgs/msg/PointCloud2", typestore=ts)
        oc = w.add_connection("/odom", "nav_msgs/msg/Odometry", typestore=ts)
        w.set_custom_data("who", "rosbags")
        for k, (c, p) in enumerate(zip(clouds, poses, strict=True)):
            s = T0 + (start + k) * DT
            w.write(oc, s, ts.serialize_cdr(_odom_msg(ts, s, p), "nav_msgs/msg/Odometry"))
            w.write(cc, s, ts.serialize_cdr(_pc2_msg(ts, c, s, "lidar"), "sensor_msgs/msg/PointCloud2"))


def write_ros1(path: Path, clouds, poses, start: int = 0) -> None:
    """A ROS1 bag written by rosbags' rosbag1 Writer (ROS1 serialization, unaligned payloads)."""
    from rosbags.rosbag1 import Writer
    from rosbags.typesys import Stores, get_typestore

    ts = get_typestore(Stores.ROS1_NOETIC)
    with Writer(path) as w:
        cc = w.add_connection("/points", "sensor_msgs/msg/PointCloud2", typestore=ts)
        oc = w.add_connection("/odom", "nav_msgs/msg/Odometry", typestore=ts)
        for k, (c, p) in enumerate(zip(clouds, poses, strict=True)):
            s = T0 + (start + k) * DT
            w.write(oc, s, ts.serialize_ros1(_odom_msg(ts, s, p, ros1=True), "nav_msgs/msg/Odometry"))
            w.write(
                cc,
                s,
                ts.serialize_ros1(_pc2_msg(ts, c, s, "lidar", ros1=True), "sensor_msgs/msg/PointCloud2"),
            )


def write_mcap_lib(
    path: Path, clouds, start: int = 0, compression: str = "lz4", chunk_size: int = 4096
) -> None:
    """A bare MCAP written by the `mcap` package's Writer (small lz4 chunks, several per cloud)."""
    from mcap.writer import CompressionType, Writer
    from rosbags.typesys import Stores, get_typestore

    ts = get_typestore(Stores.LATEST)
    msgdef, _ = ts.generate_msgdef("sensor_msgs/msg/PointCloud2", ros_version=2)
    comp = {"lz4": CompressionType.LZ4, "zstd": CompressionType.ZSTD, "none": CompressionType.NONE}[
        compression
    ]
    with path.open("wb") as fh:
        w = Writer(fh, chunk_size=chunk_size, compression=comp)
        w.start(profile="ros2", library="test")
        sid = w.register_schema("sensor_msgs/msg/PointCloud2", "ros2msg", msgdef.encode())
        cid = w.register_channel("/points", "cdr", sid)
        w.add_metadata("chamelion", {"config": "{}"})
        for k, c in enumerate(clouds):
            s = T0 + (start + k) * DT
            raw = ts.serialize_cdr(_pc2_msg(ts, c, s, "lidar"), "sensor_msgs/msg/PointCloud2")
            w.add_message(cid, log_time=s, data=bytes(raw), publish_time=s)
        w.finish()


@pytest.fixture(scope="session")
def factory():
    """This module: writers and data builders for the reader tests."""
    return sys.modules[__name__]
