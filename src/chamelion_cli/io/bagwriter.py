"""Write rosbag2 directories with MCAP storage: point clouds with extra fields, odometry, poses, tf.

Built on rosbags' rosbag2 ``Writer`` with its MCAP storage plugin, which writes the
``metadata.yaml`` (version 9, type hashes, QoS) that ``ros2 bag play`` needs and a standard MCAP
file (schemas ``ros2msg``, encoding ``cdr``, chunk + message indexes, summary) that the ``mcap``
reader and Foxglove open. PointCloud2 messages are serialized by :mod:`chamelion_cli.io.cdr`
(byte-identical to rosbags' serializer, ~6x faster for 100k-point clouds); the small messages
(odometry, poses, tf) go through rosbags' typestore.

Metadata given to :meth:`BagWriter.set_metadata` lands in ``custom_data`` of ``metadata.yaml``
and, because rosbags embeds the same YAML in the MCAP file, in the MCAP metadata record
``rosbag2`` (key ``serialized_metadata``), so it survives when only the ``.mcap`` is copied.
``open_session(...).metadata`` gives it back.

The bag is written into a hidden temp directory beside the target and renamed into place on a
successful close (:func:`chamelion_cli.io.atomic.atomic_dir`); if the ``with`` block raises, the
temp directory is removed and nothing appears under the final name.
"""

from __future__ import annotations

import contextlib
import os
from collections.abc import Mapping, Sequence
from pathlib import Path
from types import TracebackType
from typing import Any

import numpy as np

from chamelion_cli.geometry.transforms import quat_from_matrix
from chamelion_cli.io.atomic import atomic_dir, dir_marker
from chamelion_cli.io.bags import PC2_TYPE, typestore
from chamelion_cli.io.cdr import serialize_pointcloud2
from chamelion_cli.io.pointcloud2 import pack_pointcloud2

__all__ = ["BAG_MARKER", "BagWriter"]

# What ``overwrite`` may replace: a rosbag2 directory.
BAG_MARKER = dir_marker("a rosbag2 directory", "metadata.yaml")

ODOM = "nav_msgs/msg/Odometry"
POSE = "geometry_msgs/msg/PoseStamped"
TF = "tf2_msgs/msg/TFMessage"


class BagWriter:
    """A rosbag2 (MCAP storage) writer; use as a context manager.

    >>> with BagWriter("out/run_bag") as bag:
    ...     bag.write_pointcloud2("/points", stamp_ns, "lidar", {"x": x, "y": y, "z": z, "change": c})
    ...     bag.write_tf(stamp_ns, [("map", "lidar", pose)])
    ...     bag.set_metadata("config", json.dumps(cfg))
    """

    def __init__(self, path: str | os.PathLike[str], overwrite: bool = False, compression: str | None = None):
        """Prepare to write the bag directory ``path`` (created on close).

        ``overwrite`` replaces an existing bag (a folder with ``metadata.yaml``, or an empty one);
        without it an existing path raises :class:`OutputExistsError` here, and anything else at
        ``path`` is refused (:func:`chamelion_cli.io.atomic.check_output`). ``compression="zstd"``
        compresses MCAP chunks (smaller, slower); the default writes them uncompressed, the fastest
        to write and to read.
        """
        self.path = Path(path)
        self.overwrite = overwrite
        self._out = atomic_dir(self.path, marker=BAG_MARKER, force=overwrite)
        if compression not in (None, "zstd"):
            raise ValueError(f"unknown compression {compression!r} (None or 'zstd')")
        self.compression = compression
        self._writer: Any = None
        self._ts: Any = None
        self._connections: dict[str, tuple[str, Any]] = {}
        self._custom: dict[str, str] = {}
        self.message_counts: dict[str, int] = {}

    # -- lifecycle ---------------------------------------------------------------------------
    def open(self) -> BagWriter:
        """Open the temp directory and the underlying writer (``with`` does this)."""
        from rosbags.rosbag2 import StoragePlugin, Writer

        tmp = self._out.open()
        # rosbags' Writer makes its directory itself and names the .mcap after it: the bag is built
        # one level down under the final name and lifted into the temporary on close.
        self._writer = Writer(tmp / self.path.name, version=9, storage_plugin=StoragePlugin.MCAP)
        if self.compression == "zstd":
            from rosbags.rosbag2 import CompressionFormat, CompressionMode

            self._writer.set_compression(CompressionMode.STORAGE, CompressionFormat.ZSTD)
        self._writer.open()
        self._ts = typestore()
        return self

    def close(self) -> None:
        """Finish the bag and move it to its final name."""
        if self._writer is None:
            return
        tmp = self._out.tmp
        assert tmp is not None
        for key, value in self._custom.items():
            self._writer.set_custom_data(key, value)
        self._writer.close()
        self._writer = None
        built = tmp / self.path.name
        for entry in built.iterdir():
            os.replace(entry, tmp / entry.name)
        built.rmdir()
        self._out.commit()

    def abort(self) -> None:
        """Drop everything written so far; nothing is left under the final name."""
        if self._writer is not None:
            with contextlib.suppress(Exception):  # aborting must not mask the original error
                self._writer.abort()
            self._writer = None
        self._out.discard()

    def __enter__(self) -> BagWriter:
        return self.open()

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        if exc_type is not None:
            self.abort()
            typed = self._out.output_error(exc)  # a write that failed (no space, ...): one line
            if typed is not None:
                raise typed from exc
            return
        try:
            self.close()
        except BaseException as err:
            self.abort()
            typed = self._out.output_error(err)
            if typed is not None:
                raise typed from err
            raise

    # -- connections -------------------------------------------------------------------------
    def _connection(self, topic: str, msgtype: str, qos: Sequence[Any] = ()) -> Any:
        if self._writer is None:
            raise RuntimeError("BagWriter is not open (use it as a context manager)")
        known = self._connections.get(topic)
        if known is not None:
            if known[0] != msgtype:
                raise ValueError(f"topic {topic} already carries {known[0]}, cannot write {msgtype}")
            return known[1]
        conn = self._writer.add_connection(topic, msgtype, typestore=self._ts, offered_qos_profiles=list(qos))
        self._connections[topic] = (msgtype, conn)
        self.message_counts[topic] = 0
        return conn

    def write_raw(self, topic: str, msgtype: str, stamp_ns: int, data: bytes | memoryview) -> None:
        """Write a CDR-serialized message of ROS 2 type ``msgtype`` (e.g. ``sensor_msgs/msg/Imu``)."""
        conn = self._connection(topic, msgtype)
        self._writer.write(conn, int(stamp_ns), data)
        self.message_counts[topic] += 1

    def write_message(self, topic: str, msgtype: str, stamp_ns: int, msg: Any) -> None:
        """Serialize a rosbags message object of type ``msgtype`` and write it."""
        self.write_raw(topic, msgtype, stamp_ns, self._ts.serialize_cdr(msg, msgtype))

    # -- typed writers -----------------------------------------------------------------------
    def write_pointcloud2(
        self,
        topic: str,
        stamp_ns: int,
        frame_id: str,
        fields: Mapping[str, np.ndarray],
        *,
        is_dense: bool | None = None,
    ) -> None:
        """Write one unorganized cloud (height 1) from per-point arrays: x, y, z first, then extras.

        See :func:`chamelion_cli.io.pointcloud2.encode_pointcloud2` for the accepted dtypes.
        ``is_dense`` defaults to whether x, y and z are all finite.
        """
        point_fields, point_step, data = pack_pointcloud2(fields)
        n = len(data) // point_step if point_step else 0
        if is_dense is None:
            is_dense = bool(all(np.isfinite(np.asarray(fields[c])).all() for c in ("x", "y", "z")))
        raw = serialize_pointcloud2(
            stamp_ns,
            frame_id,
            point_fields,
            point_step,
            data,  # type: ignore[arg-type]  # a flat uint8 array is a buffer; numpy's stub does not say so
            width=n,
            is_dense=is_dense,
        )
        self.write_raw(topic, PC2_TYPE, stamp_ns, raw)

    def _header(self, stamp_ns: int, frame_id: str) -> Any:
        t = self._ts.types
        sec, nsec = divmod(int(stamp_ns), 1_000_000_000)
        return t["std_msgs/msg/Header"](
            stamp=t["builtin_interfaces/msg/Time"](sec=sec, nanosec=nsec), frame_id=frame_id
        )

    def _pose(self, pose_4x4: np.ndarray) -> Any:
        t = self._ts.types
        m = np.asarray(pose_4x4, dtype=np.float64)
        q = quat_from_matrix(m[:3, :3])
        return t["geometry_msgs/msg/Pose"](
            position=t["geometry_msgs/msg/Point"](x=float(m[0, 3]), y=float(m[1, 3]), z=float(m[2, 3])),
            orientation=t["geometry_msgs/msg/Quaternion"](x=q[0], y=q[1], z=q[2], w=q[3]),
        )

    def _transform(self, pose_4x4: np.ndarray) -> Any:
        t = self._ts.types
        m = np.asarray(pose_4x4, dtype=np.float64)
        q = quat_from_matrix(m[:3, :3])
        return t["geometry_msgs/msg/Transform"](
            translation=t["geometry_msgs/msg/Vector3"](x=float(m[0, 3]), y=float(m[1, 3]), z=float(m[2, 3])),
            rotation=t["geometry_msgs/msg/Quaternion"](x=q[0], y=q[1], z=q[2], w=q[3]),
        )

    def write_odometry(
        self, topic: str, stamp_ns: int, frame_id: str, child_frame_id: str, pose_4x4: np.ndarray
    ) -> None:
        """Write ``nav_msgs/Odometry``: the pose of ``child_frame_id`` in ``frame_id`` (twist zero)."""
        t = self._ts.types
        zeros36 = np.zeros(36, dtype=np.float64)
        vec0 = t["geometry_msgs/msg/Vector3"](x=0.0, y=0.0, z=0.0)
        msg = t[ODOM](
            header=self._header(stamp_ns, frame_id),
            child_frame_id=child_frame_id,
            pose=t["geometry_msgs/msg/PoseWithCovariance"](pose=self._pose(pose_4x4), covariance=zeros36),
            twist=t["geometry_msgs/msg/TwistWithCovariance"](
                twist=t["geometry_msgs/msg/Twist"](linear=vec0, angular=vec0), covariance=zeros36.copy()
            ),
        )
        self.write_message(topic, ODOM, stamp_ns, msg)

    def write_pose_stamped(self, topic: str, stamp_ns: int, frame_id: str, pose_4x4: np.ndarray) -> None:
        """Write ``geometry_msgs/PoseStamped``."""
        msg = self._ts.types[POSE](header=self._header(stamp_ns, frame_id), pose=self._pose(pose_4x4))
        self.write_message(topic, POSE, stamp_ns, msg)

    def write_tf(
        self,
        stamp_ns: int,
        transforms: Sequence[tuple[str, str, np.ndarray]],
        static: bool = False,
    ) -> None:
        """Write one ``tf2_msgs/TFMessage`` to ``/tf`` (or ``/tf_static``).

        Each transform is ``(parent_frame, child_frame, pose_4x4)`` where the pose maps child
        coordinates into the parent frame (the tf convention).
        """
        t = self._ts.types
        items = [
            t["geometry_msgs/msg/TransformStamped"](
                header=self._header(stamp_ns, parent), child_frame_id=child, transform=self._transform(pose)
            )
            for parent, child, pose in transforms
        ]
        topic = "/tf_static" if static else "/tf"
        if static and topic not in self._connections:
            # /tf_static is latched in ROS 2: offer transient-local so late subscribers get it on replay.
            self._connection(topic, TF, qos=[_latched_qos()])
        self.write_message(topic, TF, stamp_ns, t[TF](transforms=items))

    def set_metadata(self, key: str, value: str) -> None:
        """Store a string under ``key`` in the bag's custom metadata (see the module docstring)."""
        if not isinstance(key, str) or not isinstance(value, str):
            raise TypeError("bag metadata keys and values are strings (serialize to JSON first)")
        self._custom[key] = value


def _latched_qos() -> Any:
    from rosbags.interfaces import Qos, QosDurability, QosHistory, QosLiveliness, QosReliability, QosTime

    zero = QosTime(0, 0)
    return Qos(
        QosHistory.KEEP_LAST,
        1,
        QosReliability.RELIABLE,
        QosDurability.TRANSIENT_LOCAL,
        zero,
        zero,
        QosLiveliness.AUTOMATIC,
        zero,
        False,
    )
