"""``open_session``: one streaming API over every session container and pose source.

    with open_session("drive.bag") as session:
        print(session.topic, session.frame_id, session.pose_source)
        for scan in session:          # Scan records, one at a time
            ...
        print(session.skipped_no_pose)

Topic choice: ``topic`` if given, else the only ``sensor_msgs/PointCloud2`` topic; several ->
:class:`TopicError` listing each as a ``--topic`` line. Pose choice (data contract): ``poses``
(a TUM / KITTI file) or ``pose_topic`` if given; else the ``/tf`` chain from ``map_frame`` to the
cloud's frame if it resolves; else the only odometry / pose topic; several -> :class:`PoseError`
listing each as a ``--pose-topic`` line; none -> scans without poses (an error with
``require_poses``). A ``map_frame`` other than the default ``map`` that the bag's ``/tf`` does not
connect to the cloud's frame is a :class:`PoseError` listing the frames ``/tf`` has (unless the
pose topic picked instead is in that frame). Scans outside the pose time range are skipped and
counted in ``skipped_no_pose`` (an error with ``strict_pose_range``); a finished pass that skipped
any says so with a :class:`~chamelion_cli.errors.ChamelionWarning`, and when more than half of
the scans have no pose in a source the caller named (``poses``, ``pose_topic``) or required
(``require_poses``), the pass stops with a :class:`PoseError`.
"""

from __future__ import annotations

import os
import warnings
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np

from chamelion_cli.errors import ChamelionWarning, InputError, PoseError, TopicError
from chamelion_cli.io.bags import PC2_TYPE, BagSource, classify_path, open_bag
from chamelion_cli.io.folders import ScanFolder
from chamelion_cli.io.pointcloud2 import DecodeCounts, decode_pointcloud2
from chamelion_cli.io.poses import (
    POSE_TYPES,
    IndexedPoses,
    PoseSource,
    PoseTrack,
    TfTree,
    load_pose_file,
    track_from_messages,
)
from chamelion_cli.types import Scan

__all__ = ["TF_TYPES", "Session", "find_pose_candidates", "open_session", "read_tf_tree"]

TF_TYPES = {"tf2_msgs/msg/TFMessage", "tf/msg/tfMessage"}
# The map frame every command assumes unless told otherwise: a bag whose /tf lacks it may still
# take its poses from a pose topic. A map frame the user named must be one the bag has.
DEFAULT_MAP_FRAME = "map"


def _is_static_tf(topic: str) -> bool:
    return topic.rstrip("/").endswith("tf_static")


def read_tf_tree(source: BagSource) -> TfTree | None:
    """All ``/tf`` and ``/tf_static`` transforms of a bag as a :class:`TfTree` (None without tf topics)."""
    tf_topics = [t for t, info in source.topics.items() if info.msgtype in TF_TYPES]
    if not tf_topics:
        return None
    tree = TfTree(description=" + ".join(sorted(tf_topics)))
    for topic, _, payload in source.read(tf_topics):
        tree.add_tf_message(source.decode(topic, payload), static=_is_static_tf(topic))
    return tree.finish()


def find_pose_candidates(source: BagSource) -> list[str]:
    """Topics carrying Odometry, PoseStamped or TransformStamped messages."""
    return sorted(t for t, info in source.topics.items() if info.msgtype in POSE_TYPES and info.count)


def _pick_topic(source: BagSource, topic: str | None) -> str:
    clouds = sorted(t for t, info in source.topics.items() if info.msgtype == PC2_TYPE)
    if topic is not None:
        info = source.topics.get(topic)
        if info is None:
            listing = "".join(f"\n  --topic {t}" for t in clouds) or " (it has no PointCloud2 topic)"
            raise TopicError(f"{source.path}: no topic {topic}; PointCloud2 topics:{listing}")
        if info.msgtype != PC2_TYPE:
            raise TopicError(
                f"{source.path}: topic {topic} is {info.msgtype}, not sensor_msgs/msg/PointCloud2"
            )
        return topic
    if not clouds:
        have = ", ".join(f"{t} ({i.msgtype})" for t, i in sorted(source.topics.items())) or "no topics"
        raise TopicError(f"{source.path}: no sensor_msgs/PointCloud2 topic (has {have})")
    if len(clouds) > 1:
        listing = "".join(f"\n  --topic {t}" for t in clouds)
        raise TopicError(f"{source.path}: {len(clouds)} PointCloud2 topics, pick one:{listing}")
    return clouds[0]


class Session:
    """A stream of :class:`Scan` records from one recording (use :func:`open_session`).

    Attributes: ``path``, ``container`` (what was read), ``topic`` (None for folders),
    ``frame_id``, ``pose_source`` (a sentence naming the source, or ``"none"``),
    ``num_messages`` (scans in the input), ``skipped_no_pose`` (scans skipped because the pose
    source does not cover them; updated while iterating), ``metadata`` (the bag's custom
    metadata, e.g. what :class:`~chamelion_cli.io.bagwriter.BagWriter` stored).
    """

    def __init__(
        self,
        path: str | os.PathLike[str],
        topic: str | None = None,
        poses: str | os.PathLike[str] | None = None,
        pose_topic: str | None = None,
        map_frame: str = "map",
        require_poses: bool = False,
        strict_pose_range: bool = False,
    ):
        self.path = Path(path)
        self.map_frame = map_frame
        self.strict_pose_range = strict_pose_range
        self.skipped_no_pose = 0
        self.decode_counts = DecodeCounts()  # of the last pass over the scans
        self._said: set[str] = set()
        # a source the caller named or needs: most scans without a pose is an error, not a skip
        self._poses_needed = require_poses or poses is not None or pose_topic is not None
        self._pose_parent: str | None = None  # the parent frame of a pose topic's poses
        self.topic: str | None = None  # the cloud topic (None for folders)
        self._source: BagSource | None = None
        self._folder: ScanFolder | None = None
        self._poses: PoseSource | None = None
        if poses is not None and pose_topic is not None:
            raise PoseError("give either a poses file or a pose topic, not both")
        self.no_pose_reason = f"{self.path}: no pose source; pass --poses FILE"
        kind = classify_path(self.path)
        try:
            if kind == "folder":
                self._open_folder(topic, poses, pose_topic)
            else:
                self._open_bag(topic, poses, pose_topic)
            if self._poses is None and require_poses:
                raise PoseError(self.no_pose_reason)
        except BaseException:
            self.close()
            raise
        self.pose_source = "none" if self._poses is None else self._poses.description

    # -- setup -------------------------------------------------------------------------------
    def _open_folder(self, topic: str | None, poses: Any, pose_topic: str | None) -> None:
        if topic is not None:
            raise TopicError(f"{self.path}: is a folder of scans; --topic applies to bags only")
        if pose_topic is not None:
            raise PoseError(
                f"{self.path}: is a folder of scans; pose topics apply to bags only (use --poses FILE)"
            )
        folder = ScanFolder(self.path)
        self._folder = folder
        self.container = f"folder of {len(folder)} {folder.format} scans"
        self.topic = None
        self.frame_id = "lidar"
        self.num_messages = len(folder)
        pose_path = Path(poses) if poses is not None else folder.pose_file()
        self.no_pose_reason = (
            f"{self.path}: no poses (pass --poses FILE or put poses.txt / poses.tum in the folder)"
        )
        if pose_path is not None:
            src = load_pose_file(pose_path)
            if isinstance(src, PoseTrack) and folder.synthetic_stamps:
                raise PoseError(
                    f"{pose_path}: TUM poses need scan stamps, but {self.path} has no times.txt and its "
                    "file names are not stamps; use KITTI poses (one row per scan) or add times.txt"
                )
            self._poses = self._check_indexed(src)

    def _check_indexed(self, src: PoseTrack | IndexedPoses) -> PoseSource:
        if isinstance(src, IndexedPoses) and len(src) != self.num_messages:
            raise PoseError(
                f"{src.description}: {len(src)} poses for {self.num_messages} scans (one row per scan)"
            )
        return src

    def _open_bag(self, topic: str | None, poses: Any, pose_topic: str | None) -> None:
        source = open_bag(self.path)
        self._source = source
        self.container = source.kind
        picked = _pick_topic(source, topic)
        self.topic = picked
        self.num_messages = source.topics[picked].count
        self.frame_id, first_stamp = self._first_cloud(source)
        candidates = find_pose_candidates(source)
        self.no_pose_reason = (
            f"{self.path}: no pose source (no /tf chain {self.map_frame} -> {self.frame_id}, no odometry or "
            "pose topic); pass --poses FILE or --pose-topic TOPIC"
        )
        if poses is not None:
            self._poses = self._check_indexed(load_pose_file(poses))
            return
        if pose_topic is not None:
            self._poses = self._from_topic(source, pose_topic, candidates)
            return
        tree = read_tf_tree(source)
        if tree is not None and tree.resolves(self.map_frame, self.frame_id):
            self._poses = tree.for_frames(self.map_frame, self.frame_id)
            return
        # a map frame the user named that /tf does not connect to the cloud's frame
        unknown_frame = tree is not None and self.map_frame.lstrip("/") != DEFAULT_MAP_FRAME
        if len(candidates) == 1:
            track = self._from_topic(source, candidates[0], candidates, tree)
            if unknown_frame and (self._pose_parent or "").lstrip("/") != self.map_frame.lstrip("/"):
                assert tree is not None
                raise PoseError(self._no_chain(tree))
            # Picked by itself, it must at least overlap the scans' stamps (which span about the
            # bag's duration from the first scan); otherwise it is some other clock (a simulator's).
            span = (source.end_ns or 0) - (source.start_ns or 0)
            if isinstance(track, PoseTrack) and (
                track.end_ns < first_stamp or track.start_ns > first_stamp + span
            ):
                self.no_pose_reason = (
                    f"{self.path}: the only pose topic {candidates[0]} ({track.start_ns / 1e9:.3f}-"
                    f"{track.end_ns / 1e9:.3f} s) does not overlap the scan stamps "
                    f"(from {first_stamp / 1e9:.3f} s); pass --pose-topic to use it anyway, or --poses FILE"
                )
                return
            self._poses = track
            return
        if len(candidates) > 1:
            listing = "".join(f"\n  --pose-topic {t}" for t in candidates)
            why = "" if tree is None else f" (/tf has no chain {self.map_frame} -> {self.frame_id})"
            raise PoseError(f"{self.path}: {len(candidates)} pose topics{why}, pick one:{listing}")
        if tree is not None:
            frames = ", ".join(sorted(tree.frames)) or "none"
            self.no_pose_reason = (
                f"{self.path}: /tf has no chain {self.map_frame} -> {self.frame_id} (frames: {frames}); "
                "pass --map-frame, --poses FILE or --pose-topic TOPIC"
            )
            if unknown_frame:
                raise PoseError(self._no_chain(tree))

    def _no_chain(self, tree: TfTree) -> str:
        """Why ``map_frame`` gives no /tf poses, with the frames /tf has."""
        frames = ", ".join(sorted(tree.frames)) or "none"
        if self.map_frame.lstrip("/") not in tree.frames:
            why = f"/tf has no frame {self.map_frame}"
        else:
            why = f"/tf has no chain {self.map_frame} -> {self.frame_id}"
        return f"{self.path}: --map-frame {self.map_frame}: {why} (frames: {frames})"

    def _first_cloud(self, source: BagSource) -> tuple[str, int]:
        assert self.topic is not None
        for topic, log_time, payload in source.read([self.topic]):
            cloud = source.cloud(topic, payload)
            return cloud.frame_id, cloud.stamp_ns or log_time
        return "", 0

    def _from_topic(
        self, source: BagSource, topic: str, candidates: list[str], tree: TfTree | None = None
    ) -> PoseSource:
        info = source.topics.get(topic)
        if info is None:
            listing = "".join(f"\n  --pose-topic {t}" for t in candidates) or " none"
            raise TopicError(f"{source.path}: no topic {topic}; pose topics:{listing}")
        if info.msgtype in TF_TYPES:
            tree = read_tf_tree(source)
            assert tree is not None
            if not tree.resolves(self.map_frame, self.frame_id):
                frames = ", ".join(sorted(tree.frames)) or "none"
                raise PoseError(
                    f"{source.path}: /tf has no chain {self.map_frame} -> {self.frame_id} (frames: {frames})"
                )
            return tree.for_frames(self.map_frame, self.frame_id)
        if info.msgtype not in POSE_TYPES:
            raise TopicError(
                f"{source.path}: topic {topic} is {info.msgtype}; a pose topic is nav_msgs/Odometry, "
                "geometry_msgs/PoseStamped or geometry_msgs/TransformStamped"
            )
        msgs = ((info.msgtype, source.decode(t, payload)) for t, _, payload in source.read([topic]))
        track, parent, child = track_from_messages(
            msgs, f"pose topic {topic} ({info.msgtype.split('/')[-1]})"
        )
        self._pose_parent = parent
        note = ""
        if child and child.lstrip("/") != self.frame_id.lstrip("/"):
            if tree is None:
                tree = read_tf_tree(source)
            ext = None
            if tree is not None and tree.resolves(child, self.frame_id):
                # Odometry of a body frame: carry it to the LiDAR frame with the static extrinsic.
                ext = tree.lookup(child, self.frame_id, track.start_ns)
            if ext is not None:
                track.extrinsic = ext
                note = f", then tf {child} -> {self.frame_id}"
            else:
                note = f", {child} taken as the sensor frame {self.frame_id}"
        track.description += f" [{parent or '?'} -> {child or self.frame_id}{note}]"
        return track

    @property
    def metadata(self) -> dict[str, str]:
        """Custom metadata stored in the bag (empty for folders and bags without any)."""
        return {} if self._source is None else dict(self._source.custom_metadata())

    # -- streaming ---------------------------------------------------------------------------
    def __iter__(self) -> Iterator[Scan]:
        self.skipped_no_pose = 0
        self.decode_counts = DecodeCounts()
        if self._folder is not None:
            yield from self._iter_folder()
        else:
            yield from self._iter_bag()
        lost = self.decode_counts
        text = (
            f"{lost.overflow_points} points in {lost.overflow_messages} of {self.num_messages} scans of "
            f"{self.path} have a float64 x, y or z beyond the float32 range: read as invalid (not used)"
        )
        if lost.overflow_points and text not in self._said:  # a second full pass says it once
            self._said.add(text)
            warnings.warn(text, ChamelionWarning, stacklevel=2)
        if self.skipped_no_pose:
            warnings.warn(
                f"{self.skipped_no_pose} of {self.num_messages} scans of {self.path} have no pose "
                f"(outside {self._pose_span()}) and were skipped",
                ChamelionWarning,
                stacklevel=2,
            )

    def _pose_span(self) -> str:
        """The pose source and, where it has one, its time range."""
        src = self._poses
        if isinstance(src, PoseTrack) and len(src):
            return f"{self.pose_source}, {src.start_ns / 1e9:.3f} .. {src.end_ns / 1e9:.3f} s"
        return self.pose_source

    def _pose(self, index: int, stamp_ns: int) -> tuple[bool, np.ndarray | None]:
        """(keep, pose) for one scan."""
        if self._poses is None:
            return True, None
        pose = self._poses.pose_for(index, stamp_ns)
        if pose is not None:
            return True, pose
        if self.strict_pose_range:
            raise PoseError(
                f"scan {index} (stamp {stamp_ns / 1e9:.6f} s) is outside the poses of {self.pose_source}"
            )
        self.skipped_no_pose += 1
        if self._poses_needed and 2 * self.skipped_no_pose > self.num_messages:
            raise PoseError(
                f"{self.path}: more than half of its {self.num_messages} scans have no pose (outside "
                f"{self._pose_span()}; scan {index} at {stamp_ns / 1e9:.3f} s is the "
                f"{self.skipped_no_pose}th without): poses of another recording, or of only part of this one"
            )
        return False, None

    def _iter_folder(self) -> Iterator[Scan]:
        assert self._folder is not None
        for index, stamp, _ in self._folder:
            keep, pose = self._pose(index, stamp)
            if not keep:
                continue
            points, fields = self._folder.read(index)
            valid = np.isfinite(points[:, 0]) & np.isfinite(points[:, 1]) & np.isfinite(points[:, 2])
            yield Scan(index, stamp, self.frame_id, points, fields, valid, pose)

    def _iter_bag(self) -> Iterator[Scan]:
        assert self._source is not None and self.topic is not None
        source = self._source
        for index, (topic, log_time, payload) in enumerate(source.read([self.topic])):
            cloud = source.cloud(topic, payload)
            stamp = cloud.stamp_ns or log_time  # a zero header stamp: fall back to the record time
            keep, pose = self._pose(index, stamp)
            if not keep:
                continue
            points, fields, valid = decode_pointcloud2(cloud, self.decode_counts)
            yield Scan(index, stamp, cloud.frame_id, points, fields, valid, pose)

    def __len__(self) -> int:
        return self.num_messages

    def close(self) -> None:
        """Close the underlying files."""
        if self._source is not None:
            self._source.close()

    def __enter__(self) -> Session:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def open_session(
    path: str | os.PathLike[str],
    topic: str | None = None,
    poses: str | os.PathLike[str] | None = None,
    pose_topic: str | None = None,
    map_frame: str = "map",
    require_poses: bool = False,
    strict_pose_range: bool = False,
) -> Session:
    """Open a recording (bag, MCAP, rosbag2 directory, split bags, scan folder) as a :class:`Session`.

    Raises :class:`InputError` (missing path, not a bag, truncated), :class:`TopicError` and
    :class:`PoseError` with one-line messages; see the module docstring for the choice rules.
    """
    if not str(path):
        raise InputError("no input path given")
    return Session(path, topic, poses, pose_topic, map_frame, require_poses, strict_pose_range)
