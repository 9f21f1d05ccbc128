"""Sensor poses in the map frame: TUM / KITTI files, odometry and pose topics, /tf chains.

Every source answers one question, :meth:`PoseSource.pose_for` ``(scan index, stamp) -> 4x4 or
None``: the pose of the scan's sensor (its cloud ``frame_id``) in the map frame, or None when the
scan lies outside what the source covers (the session then skips the scan and counts it).

- :class:`PoseTrack`: stamped poses, interpolated to the scan stamp (linear translation, SLERP
  rotation); scans before the first or after the last pose get None. From TUM files and topics.
- :class:`IndexedPoses`: KITTI files, one 3x4 row per scan, matched by scan index.
- :class:`TfTree`: ``/tf`` + ``/tf_static`` edges, chained from the map frame to the cloud frame.

KITTI rows are taken as the sensor pose in the map frame as they are: no camera-to-LiDAR
calibration is applied (convert the official KITTI camera poses first).
"""

from __future__ import annotations

import os
import re
from collections.abc import Iterable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Protocol

import numpy as np

from chamelion_cli.errors import PoseError
from chamelion_cli.geometry.transforms import (
    invert,
    matrix_from_quat,
    matrix_from_xyz_quat,
    quat_from_matrix,
    slerp,
)

__all__ = [
    "IndexedPoses",
    "PoseSource",
    "PoseTrack",
    "TfTree",
    "load_pose_file",
    "pose_from_msg",
    "stamp_ns_of",
]

POSE_TYPES = {
    "nav_msgs/msg/Odometry",
    "geometry_msgs/msg/PoseStamped",
    "geometry_msgs/msg/TransformStamped",
}
TF_TYPE = "tf2_msgs/msg/TFMessage"


class PoseSource(Protocol):
    """Anything that gives the sensor pose (4x4, sensor -> map) for a scan, or None."""

    description: str

    def pose_for(self, index: int, stamp_ns: int) -> np.ndarray | None:
        """Pose of scan ``index`` taken at ``stamp_ns``; None where the source does not cover it."""
        ...


@dataclass
class PoseTrack:
    """Stamped poses (sorted by time), interpolated to any stamp inside their range.

    ``extrinsic`` (4x4, sensor -> tracked frame) is applied on the right, for odometry of a body
    frame that must be carried to the LiDAR frame with a static transform.
    """

    stamps_ns: np.ndarray
    poses: np.ndarray
    description: str
    extrinsic: np.ndarray | None = None
    _quats: np.ndarray = field(init=False, repr=False)

    def __post_init__(self) -> None:
        stamps = np.asarray(self.stamps_ns, dtype=np.int64)
        poses = np.asarray(self.poses, dtype=np.float64).reshape(-1, 4, 4)
        order = np.argsort(stamps, kind="stable")
        self.stamps_ns, self.poses = stamps[order], poses[order]
        self._quats = np.array([quat_from_matrix(p[:3, :3]) for p in self.poses]).reshape(-1, 4)

    def __len__(self) -> int:
        return int(self.stamps_ns.shape[0])

    @property
    def start_ns(self) -> int:
        """First pose stamp."""
        return int(self.stamps_ns[0])

    @property
    def end_ns(self) -> int:
        """Last pose stamp."""
        return int(self.stamps_ns[-1])

    def at(self, stamp_ns: int) -> np.ndarray | None:
        """Pose at ``stamp_ns`` (tracked frame, without the extrinsic), None outside the range."""
        n = len(self)
        if n == 0 or stamp_ns < self.stamps_ns[0] or stamp_ns > self.stamps_ns[-1]:
            return None
        j = int(np.searchsorted(self.stamps_ns, stamp_ns, side="left"))
        if self.stamps_ns[j] == stamp_ns:
            exact: np.ndarray = self.poses[j].copy()
            return exact
        i = j - 1
        t0, t1 = int(self.stamps_ns[i]), int(self.stamps_ns[j])
        s = (stamp_ns - t0) / (t1 - t0)
        out = np.eye(4)
        out[:3, :3] = matrix_from_quat(slerp(self._quats[i], self._quats[j], s))
        out[:3, 3] = (1 - s) * self.poses[i, :3, 3] + s * self.poses[j, :3, 3]
        return out

    def pose_for(self, index: int, stamp_ns: int) -> np.ndarray | None:
        """Interpolated pose at the scan stamp (the scan index is not used)."""
        p = self.at(stamp_ns)
        if p is None or self.extrinsic is None:
            return p
        sensor: np.ndarray = p @ self.extrinsic
        return sensor


@dataclass
class IndexedPoses:
    """One pose per scan, by scan index (KITTI pose files)."""

    poses: np.ndarray
    description: str

    def __len__(self) -> int:
        return int(self.poses.shape[0])

    def pose_for(self, index: int, stamp_ns: int) -> np.ndarray | None:
        """The pose in row ``index``; None past the end of the file."""
        return self.poses[index].copy() if 0 <= index < len(self) else None


# -- files -----------------------------------------------------------------------------------

_NUM = re.compile(r"^[+-]?(\d+\.?\d*|\.\d+)([eE][+-]?\d+)?$")


def _seconds_to_ns(text: str) -> int:
    """Decimal seconds to integer ns without float rounding (TUM stamps like 1700000000.123456789)."""
    t = text.strip()
    if "e" in t.lower():
        return round(float(t) * 1e9)
    neg = t.startswith("-")
    t = t.lstrip("+-")
    whole, _, frac = t.partition(".")
    ns = int(whole or "0") * 1_000_000_000 + int((frac + "000000000")[:9] or "0")
    if len(frac) > 9 and frac[9] >= "5":  # round the tenth digit
        ns += 1
    return -ns if neg else ns


def load_pose_file(path: str | os.PathLike[str]) -> PoseTrack | IndexedPoses:
    """Read a TUM (``stamp x y z qx qy qz qw``) or KITTI (12 numbers a row) pose file.

    The format is detected from the first data row (8 or 12 columns); lines starting with ``#``
    and blank lines are skipped; commas are accepted as separators. Any bad row raises
    :class:`PoseError` naming the file and line.
    """
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8", errors="replace")
    except FileNotFoundError:
        raise PoseError(f"{path}: poses file not found") from None
    except IsADirectoryError:
        raise PoseError(f"{path}: is a directory, expected a TUM or KITTI poses file") from None
    except OSError as exc:
        raise PoseError(f"{path}: cannot read poses file ({exc.strerror})") from None
    rows: list[tuple[int, list[str]]] = []
    for lineno, line in enumerate(text.splitlines(), start=1):
        s = line.strip()
        if not s or s.startswith("#"):
            continue
        rows.append((lineno, s.replace(",", " ").split()))
    if not rows:
        raise PoseError(f"{path}: poses file has no pose rows")
    ncol = len(rows[0][1])
    if ncol == 8:
        fmt = "TUM"
    elif ncol == 12:
        fmt = "KITTI"
    else:
        raise PoseError(
            f"{path}:{rows[0][0]}: {ncol} columns; expected 8 (TUM: stamp x y z qx qy qz qw) "
            "or 12 (KITTI: a 3x4 matrix row-major)"
        )
    stamps: list[int] = []
    poses = np.empty((len(rows), 4, 4))
    for k, (lineno, cols) in enumerate(rows):
        where = f"{path}:{lineno}"
        if len(cols) != ncol:
            raise PoseError(f"{where}: {len(cols)} columns, expected {ncol} like the first row ({fmt})")
        bad = next((c for c in cols if not _NUM.match(c) and c.lower() not in ("nan", "inf", "-inf")), None)
        if bad is not None:
            raise PoseError(f"{where}: {bad!r} is not a number")
        vals = np.array([float(c) for c in cols])
        if not np.isfinite(vals).all():
            raise PoseError(f"{where}: pose has NaN or Inf values")
        if fmt == "TUM":
            q = vals[4:8]
            norm = float(np.linalg.norm(q))
            if not 0.5 < norm < 1.5:
                raise PoseError(f"{where}: quaternion (qx qy qz qw) has norm {norm:.3g}, expected 1")
            stamps.append(_seconds_to_ns(cols[0]))
            poses[k] = matrix_from_xyz_quat(vals[1:4], q)
        else:
            m = np.eye(4)
            m[:3, :4] = vals.reshape(3, 4)
            err = float(np.abs(m[:3, :3].T @ m[:3, :3] - np.eye(3)).max())
            if err > 1e-2:
                raise PoseError(f"{where}: the 3x3 part is not a rotation (|R^T R - I| = {err:.3g})")
            poses[k] = m
    if fmt == "TUM":
        st = np.array(stamps, dtype=np.int64)
        if len(st) > 1 and np.any(np.diff(np.sort(st)) == 0):
            dup = int(np.sort(st)[np.flatnonzero(np.diff(np.sort(st)) == 0)[0]])
            raise PoseError(f"{path}: two poses share the stamp {dup / 1e9:.9f}")
        return PoseTrack(st, poses, description=f"poses file {path} (TUM, {len(st)} poses)")
    return IndexedPoses(poses, description=f"poses file {path} (KITTI, {len(poses)} poses, one per scan)")


# -- messages --------------------------------------------------------------------------------


def stamp_ns_of(header: Any) -> int:
    """Nanoseconds of a ``std_msgs/Header`` stamp (ROS 1 ``nsec`` or ROS 2 ``nanosec``)."""
    st = header.stamp
    nsec = getattr(st, "nanosec", None)
    if nsec is None:
        nsec = st.nsec
    return int(st.sec) * 1_000_000_000 + int(nsec)


def _matrix(translation: Any, rotation: Any) -> np.ndarray:
    q = np.array([rotation.x, rotation.y, rotation.z, rotation.w], dtype=np.float64)
    n = np.linalg.norm(q)
    if not np.isfinite(n) or n < 1e-9:
        q = np.array([0.0, 0.0, 0.0, 1.0])  # an all-zero quaternion (unset) means identity
    return matrix_from_xyz_quat(np.array([translation.x, translation.y, translation.z], dtype=np.float64), q)


def pose_from_msg(msgtype: str, msg: Any) -> tuple[int, str, str, np.ndarray]:
    """``(stamp_ns, parent_frame, child_frame, pose_4x4)`` of an Odometry, PoseStamped or TransformStamped.

    PoseStamped has no child frame: it is returned as ``""`` (the pose of "the robot").
    """
    if msgtype == "nav_msgs/msg/Odometry":
        p = msg.pose.pose
        return (
            stamp_ns_of(msg.header),
            msg.header.frame_id,
            msg.child_frame_id,
            _matrix(p.position, p.orientation),
        )
    if msgtype == "geometry_msgs/msg/PoseStamped":
        p = msg.pose
        return stamp_ns_of(msg.header), msg.header.frame_id, "", _matrix(p.position, p.orientation)
    if msgtype == "geometry_msgs/msg/TransformStamped":
        t = msg.transform
        return (
            stamp_ns_of(msg.header),
            msg.header.frame_id,
            msg.child_frame_id,
            _matrix(t.translation, t.rotation),
        )
    raise PoseError(f"{msgtype} is not a pose message (Odometry, PoseStamped or TransformStamped)")


def _strip(frame: str) -> str:
    return frame[1:] if frame.startswith("/") else frame  # ROS 1 tf frames may carry a leading slash


@dataclass
class TfTree:
    """The tf tree of a recording: static edges plus time-varying edges, parent <- child."""

    static: dict[str, tuple[str, np.ndarray]] = field(default_factory=dict)
    dynamic: dict[str, tuple[str, PoseTrack]] = field(default_factory=dict)
    description: str = "/tf"
    _target: tuple[str, str] | None = None
    _raw: dict[str, tuple[str, list[int], list[np.ndarray]]] = field(default_factory=dict)

    def add(self, parent: str, child: str, stamp_ns: int, pose: np.ndarray, static: bool) -> None:
        """Record one transform (``pose`` maps child coordinates into ``parent``)."""
        parent, child = _strip(parent), _strip(child)
        if static:
            self.static[child] = (parent, pose)
        else:
            rec = self._raw.setdefault(child, (parent, [], []))
            if rec[0] == parent:  # a frame with two parents is broken tf; keep the first parent
                rec[1].append(stamp_ns)
                rec[2].append(pose)

    def add_tf_message(self, msg: Any, static: bool) -> None:
        """Record every transform of a ``tf2_msgs/TFMessage``."""
        for tr in msg.transforms:
            s, parent, child, m = pose_from_msg("geometry_msgs/msg/TransformStamped", tr)
            self.add(parent, child, s, m, static)

    def finish(self) -> TfTree:
        """Build the interpolation tracks after all messages are added."""
        for child, (parent, stamps, poses) in self._raw.items():
            if child not in self.static:
                self.dynamic[child] = (
                    parent,
                    PoseTrack(np.array(stamps), np.array(poses), f"{parent}->{child}"),
                )
        self._raw.clear()
        return self

    @property
    def frames(self) -> set[str]:
        """Every frame named in the tree."""
        out = set(self.static) | set(self.dynamic)
        out |= {p for p, _ in self.static.values()} | {p for p, _ in self.dynamic.values()}
        return out

    def _parent(self, frame: str) -> str | None:
        if frame in self.dynamic:
            return self.dynamic[frame][0]
        if frame in self.static:
            return self.static[frame][0]
        return None

    def _chain_to_root(self, frame: str) -> list[str]:
        chain, seen = [frame], {frame}
        while (p := self._parent(chain[-1])) is not None and p not in seen:
            chain.append(p)
            seen.add(p)
        return chain

    def path(self, target: str, source: str) -> tuple[list[str], list[str]] | None:
        """Frames from ``source`` and from ``target`` up to their common ancestor; None if unconnected."""
        target, source = _strip(target), _strip(source)
        up_s = self._chain_to_root(source)
        up_t = self._chain_to_root(target)
        common = next((f for f in up_s if f in set(up_t)), None)
        if common is None:
            return None
        return up_s[: up_s.index(common) + 1], up_t[: up_t.index(common) + 1]

    def resolves(self, target: str, source: str) -> bool:
        """Whether a chain connects ``target`` and ``source``."""
        return target == source or self.path(target, source) is not None

    def describe_chains(self) -> list[str]:
        """One line per root: ``root -> a -> b`` for every leaf, for ``chamelion info``."""
        leaves = self.frames - {p for p, _ in self.static.values()} - {p for p, _ in self.dynamic.values()}
        lines = []
        for leaf in sorted(leaves):
            chain = self._chain_to_root(leaf)
            lines.append(" -> ".join(reversed(chain)))
        return lines

    def _up(self, chain: list[str], stamp_ns: int) -> np.ndarray | None:
        """Transform from chain[0] into chain[-1] at ``stamp_ns`` (product of the edges)."""
        t = np.eye(4)
        for child in chain[:-1]:
            if child in self.dynamic:
                e = self.dynamic[child][1].at(stamp_ns)
                if e is None:
                    return None
            else:
                e = self.static[child][1]
            t = e @ t
        return t

    def lookup(self, target: str, source: str, stamp_ns: int) -> np.ndarray | None:
        """Transform of ``source`` coordinates into ``target`` at ``stamp_ns``; None outside the data."""
        if _strip(target) == _strip(source):
            return np.eye(4)
        p = self.path(target, source)
        if p is None:
            return None
        up_s, up_t = p
        a = self._up(up_s, stamp_ns)
        b = self._up(up_t, stamp_ns)
        if a is None or b is None:
            return None
        source_in_target: np.ndarray = invert(b) @ a
        return source_in_target

    def for_frames(self, target: str, source: str) -> TfChainPoses:
        """A :class:`PoseSource` giving ``source`` (the cloud frame) in ``target`` (the map frame)."""
        p = self.path(target, source)
        chain = "" if p is None else " -> ".join([*p[1], *reversed(p[0][:-1])])
        return TfChainPoses(self, target, source, f"/tf chain {chain or target + ' -> ' + source}")


@dataclass
class TfChainPoses:
    """Poses from a tf chain, for one (map frame, cloud frame) pair."""

    tree: TfTree
    target: str
    source: str
    description: str

    def pose_for(self, index: int, stamp_ns: int) -> np.ndarray | None:
        """Chain the tf edges at the scan stamp."""
        return self.tree.lookup(self.target, self.source, stamp_ns)


def track_from_messages(
    items: Iterable[tuple[str, Any]], description: str, extrinsic: np.ndarray | None = None
) -> tuple[PoseTrack, str, str]:
    """A :class:`PoseTrack` from ``(msgtype, msg)`` pairs of one pose topic; also its frames."""
    stamps, poses = [], []
    parent = child = ""
    for msgtype, msg in items:
        s, parent, child, m = pose_from_msg(msgtype, msg)
        stamps.append(s)
        poses.append(m)
    if not stamps:
        raise PoseError(f"{description} has no messages")
    track = PoseTrack(np.array(stamps), np.array(poses), description, extrinsic=extrinsic)
    if len(track) > 1 and np.any(np.diff(track.stamps_ns) == 0):
        # Duplicate stamps make interpolation ill-defined; keep the last pose at each stamp.
        keep = np.append(np.diff(track.stamps_ns) != 0, True)
        track = PoseTrack(track.stamps_ns[keep], track.poses[keep], description, extrinsic=extrinsic)
    return track, parent, child
