"""Bag readers: one interface over ROS1 ``.bag``, rosbag2 (MCAP / sqlite3), bare and split MCAP.

:func:`open_bag` looks at a path and returns a :class:`BagSource`:

- :class:`McapSource` (the fast path) for ``.mcap`` files, rosbag2 directories with MCAP storage
  and directories of split ``.mcap`` files: the raw ``mcap`` reader plus the hand-written
  PointCloud2 CDR parser of :mod:`chamelion_cli.io.cdr`; other messages via rosbags' typestore.
- :class:`RosbagsSource` for ROS1 bags (one or a split set) and rosbag2 sqlite3 (or
  file-compressed) bags, through rosbags' ``AnyReader``.

Both yield raw payloads from :meth:`BagSource.read` in log-time order and decode them on demand,
so a session streams: only one message is held at a time.
"""

from __future__ import annotations

import heapq
import os
import re
from collections.abc import Iterable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from chamelion_cli.errors import InputError

__all__ = [
    "PC2_TYPE",
    "BagSource",
    "McapSource",
    "RosbagsSource",
    "TopicInfo",
    "classify_path",
    "normalize_msgtype",
    "open_bag",
]

PC2_TYPE = "sensor_msgs/msg/PointCloud2"
ROS1_MAGIC = b"#ROSBAG V2.0\n"
MCAP_MAGIC = b"\x89MCAP0\r\n"


def normalize_msgtype(name: str) -> str:
    """``sensor_msgs/PointCloud2`` (ROS 1 / IDL style) -> ``sensor_msgs/msg/PointCloud2``."""
    parts = name.split("/")
    if len(parts) == 2:
        return f"{parts[0]}/msg/{parts[1]}"
    return name


def _natural_key(p: Path) -> list[Any]:
    return [int(t) if t.isdigit() else t for t in re.split(r"(\d+)", p.name)]


def _typestore() -> Any:
    from rosbags.typesys import Stores, get_typestore

    return get_typestore(Stores.LATEST)


@dataclass
class TopicInfo:
    """One topic of a bag: name, message type (ROS 2 spelling), message count, encoding."""

    name: str
    msgtype: str
    count: int
    encoding: str = "cdr"


@dataclass
class BagSource:
    """Base of the bag readers; see :func:`open_bag`."""

    path: Path
    kind: str
    topics: dict[str, TopicInfo] = field(default_factory=dict)
    start_ns: int | None = None
    end_ns: int | None = None
    metadata: dict[str, str] = field(default_factory=dict)

    def read(self, topics: Iterable[str]) -> Iterator[tuple[str, int, Any]]:
        """Yield ``(topic, log_time_ns, payload)`` for the given topics in log-time order."""
        raise NotImplementedError

    def decode(self, topic: str, payload: Any) -> Any:
        """Deserialize a payload into a message object (attribute access like ROS messages)."""
        raise NotImplementedError

    def cloud(self, topic: str, payload: Any) -> Any:
        """A PointCloud2-like object (``header``-less: ``stamp_ns``, ``frame_id``, layout, ``data``)."""
        raise NotImplementedError

    def close(self) -> None:
        """Release files."""

    def __enter__(self) -> BagSource:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


@dataclass
class _CloudFromMsg:
    """Adapter giving a rosbags PointCloud2 message the attributes of :class:`PointCloud2View`."""

    msg: Any

    @property
    def stamp_ns(self) -> int:
        from chamelion_cli.io.poses import stamp_ns_of

        return stamp_ns_of(self.msg.header)

    @property
    def frame_id(self) -> str:
        return self.msg.header.frame_id

    def __getattr__(self, name: str) -> Any:
        return getattr(self.msg, name)


# -- MCAP -----------------------------------------------------------------------------------


def _check_mcap_file(path: Path) -> None:
    try:
        size = path.stat().st_size
        with path.open("rb") as fh:
            head = fh.read(8)
            if head != MCAP_MAGIC:
                raise InputError(f"{path}: not an MCAP file (bad magic bytes)")
            fh.seek(max(0, size - 8))
            tail = fh.read(8)
    except OSError as exc:
        raise InputError(f"{path}: cannot read ({exc.strerror})") from None
    if size < 16 or tail != MCAP_MAGIC:
        raise InputError(
            f"{path}: MCAP file is truncated (no footer: the recording was cut short or is still being written)"
        )


class McapSource(BagSource):
    """The fast path: ``mcap`` reader + hand-written PointCloud2 CDR parsing."""

    def __init__(self, path: Path, files: list[Path], kind: str, metadata: dict[str, str] | None = None):
        super().__init__(path=path, kind=kind, metadata=dict(metadata or {}))
        from mcap.exceptions import McapError
        from mcap.reader import make_reader

        self.files = files
        self._handles: list[Any] = []
        self._readers: list[Any] = []
        self._schemas: dict[str, str] = {}
        self._ts: Any = None
        counts: dict[str, int] = {}
        types: dict[str, str] = {}
        encodings: dict[str, str] = {}
        starts, ends = [], []
        for f in files:
            _check_mcap_file(f)
            fh = f.open("rb")
            self._handles.append(fh)
            try:
                reader = make_reader(fh)
                summary = reader.get_summary()
                if summary is None:
                    raise InputError(
                        f"{f}: MCAP file has no summary section (unindexed); re-index it with `mcap recover`"
                    )
                for md in reader.iter_metadata():
                    self._take_metadata(md.name, md.metadata)
            except McapError as exc:
                raise InputError(f"{f}: MCAP file is corrupt ({exc})") from None
            except (ValueError, KeyError, OSError, EOFError) as exc:
                raise InputError(
                    f"{f}: MCAP file is corrupt or truncated ({type(exc).__name__}: {exc})"
                ) from None
            self._readers.append(reader)
            per_channel = summary.statistics.channel_message_counts if summary.statistics else {}
            for cid, ch in summary.channels.items():
                schema = summary.schemas.get(ch.schema_id)
                name = normalize_msgtype(schema.name) if schema else "(no schema)"
                types.setdefault(ch.topic, name)
                encodings.setdefault(ch.topic, ch.message_encoding)
                counts[ch.topic] = counts.get(ch.topic, 0) + int(per_channel.get(cid, 0))
            if summary.statistics and summary.statistics.message_count:
                starts.append(summary.statistics.message_start_time)
                ends.append(summary.statistics.message_end_time)
        self.topics = {t: TopicInfo(t, types[t], counts[t], encodings[t]) for t in types}
        self.start_ns = min(starts) if starts else None
        self.end_ns = max(ends) if ends else None

    def _take_metadata(self, name: str, md: dict[str, str]) -> None:
        if name == "rosbag2" and "serialized_metadata" in md:
            # rosbag2 embeds its metadata.yaml here; its custom_data is our bag metadata.
            from ruamel.yaml import YAML

            try:
                info = YAML(typ="safe").load(md["serialized_metadata"]) or {}
            except Exception:  # unreadable embedded YAML: the messages are still fine
                return
            for k, v in (info.get("custom_data") or {}).items():
                self.metadata.setdefault(str(k), str(v))
        else:
            for k, v in md.items():
                self.metadata.setdefault(f"{name}.{k}" if name else k, v)

    def read(self, topics: Iterable[str]) -> Iterator[tuple[str, int, Any]]:
        """Messages of ``topics`` from every file, merged by log time."""
        from mcap.exceptions import McapError

        wanted = [t for t in topics if t in self.topics]
        for t in wanted:
            enc = self.topics[t].encoding
            if enc != "cdr":
                raise InputError(
                    f"{self.path}: topic {t} is encoded as {enc!r}; chamelion reads ROS 2 (cdr) MCAP"
                )
        if not wanted:
            return

        def one(reader: Any, f: Path) -> Iterator[tuple[int, int, str, bytes]]:
            try:
                for k, (_, channel, message) in enumerate(
                    reader.iter_messages(topics=wanted, log_time_order=True)
                ):
                    yield message.log_time, k, channel.topic, message.data
            except McapError as exc:
                raise InputError(f"{f}: MCAP file is corrupt ({exc})") from None
            except (ValueError, KeyError, OSError, EOFError) as exc:
                raise InputError(
                    f"{f}: MCAP file is corrupt or truncated ({type(exc).__name__}: {exc})"
                ) from None

        streams = [one(r, f) for r, f in zip(self._readers, self.files, strict=True)]
        merged = streams[0] if len(streams) == 1 else heapq.merge(*streams, key=lambda m: (m[0], m[1]))
        for log_time, _, topic, data in merged:
            yield topic, log_time, data

    def decode(self, topic: str, payload: Any) -> Any:
        """rosbags' CDR deserializer for everything that is not a point cloud."""
        if self._ts is None:
            self._ts = _typestore()
        msgtype = self.topics[topic].msgtype
        try:
            return self._ts.deserialize_cdr(payload, msgtype)
        except KeyError:
            raise InputError(f"{self.path}: message type {msgtype} on {topic} is not known") from None
        except Exception as exc:
            raise InputError(f"{self.path}: cannot decode a {msgtype} message on {topic} ({exc})") from None

    def cloud(self, topic: str, payload: Any) -> Any:
        """Parse a PointCloud2 without copying its point data."""
        from chamelion_cli.io.cdr import parse_pointcloud2

        return parse_pointcloud2(payload)

    def close(self) -> None:
        """Close every file handle."""
        for fh in self._handles:
            fh.close()
        self._handles.clear()
        self._readers.clear()


# -- rosbags (ROS1, sqlite3) -----------------------------------------------------------------


class RosbagsSource(BagSource):
    """ROS1 bags and rosbag2 sqlite3 (or file/message-compressed) bags through rosbags' AnyReader."""

    def __init__(self, path: Path, paths: list[Path], kind: str, metadata: dict[str, str] | None = None):
        super().__init__(path=path, kind=kind, metadata=dict(metadata or {}))
        from rosbags.highlevel import AnyReader

        try:
            self._reader = AnyReader(paths, default_typestore=_typestore())
            self._reader.open()
        except Exception as exc:  # rosbags raises its own ReaderError / AnyReaderError types
            raise InputError(f"{path}: cannot read bag ({_one_line(exc)})") from None
        counts: dict[str, int] = {}
        types: dict[str, str] = {}
        for conn in self._reader.connections:
            types.setdefault(conn.topic, normalize_msgtype(conn.msgtype))
            counts[conn.topic] = counts.get(conn.topic, 0) + conn.msgcount
        self.topics = {t: TopicInfo(t, types[t], counts[t]) for t in types}
        if self._reader.message_count:
            self.start_ns = self._reader.start_time
            self.end_ns = self._reader.end_time - 1  # rosbags reports end as last stamp + 1

    def read(self, topics: Iterable[str]) -> Iterator[tuple[str, int, Any]]:
        """Messages of ``topics`` in log-time order (AnyReader merges split ROS1 bags)."""
        wanted = set(topics)
        conns = [c for c in self._reader.connections if c.topic in wanted]
        if not conns:
            return
        try:
            for conn, stamp, raw in self._reader.messages(connections=conns):
                yield conn.topic, stamp, (conn, raw)
        except InputError:
            raise
        except Exception as exc:
            raise InputError(f"{self.path}: bag is corrupt or truncated ({_one_line(exc)})") from None

    def decode(self, topic: str, payload: Any) -> Any:
        """Deserialize through AnyReader (ROS1 or CDR)."""
        conn, raw = payload
        try:
            return self._reader.deserialize(raw, conn.msgtype)
        except Exception as exc:
            raise InputError(
                f"{self.path}: cannot decode a {conn.msgtype} message on {topic} ({_one_line(exc)})"
            ) from None

    def cloud(self, topic: str, payload: Any) -> Any:
        """A deserialized PointCloud2 wrapped to look like :class:`~chamelion_cli.io.cdr.PointCloud2View`."""
        return _CloudFromMsg(self.decode(topic, payload))

    def close(self) -> None:
        """Close the reader."""
        reader, self._reader = getattr(self, "_reader", None), None
        if reader is not None:
            reader.close()


def _one_line(exc: BaseException) -> str:
    text = str(exc).strip().splitlines()
    return text[0] if text else type(exc).__name__


# -- dispatch --------------------------------------------------------------------------------


def _rosbag2_metadata(path: Path) -> dict[str, Any]:
    from ruamel.yaml import YAML

    try:
        info = YAML(typ="safe").load((path / "metadata.yaml").read_text())
        return dict(info["rosbag2_bagfile_information"])
    except Exception as exc:
        raise InputError(f"{path}/metadata.yaml: not a rosbag2 metadata file ({_one_line(exc)})") from None


def classify_path(path: str | os.PathLike[str]) -> str:
    """What ``path`` is: ``ros1``, ``mcap``, ``rosbag2``, ``split-mcap``, ``split-ros1``, ``folder``.

    Raises :class:`InputError` for a missing path or something that is none of these.
    """
    p = Path(path)
    if not p.exists():
        raise InputError(f"{p}: no such file or directory")
    if p.is_file():
        try:
            with p.open("rb") as fh:
                head = fh.read(16)
        except OSError as exc:
            raise InputError(f"{p}: cannot read ({exc.strerror})") from None
        if head.startswith(ROS1_MAGIC):
            return "ros1"
        if head.startswith(MCAP_MAGIC):
            return "mcap"
        if head.startswith(b"#ROSBAG V1"):
            raise InputError(
                f"{p}: ROS1 bag format 1.x is not supported (re-record or `rosbag fix` it to 2.0)"
            )
        if p.suffix == ".db3":
            raise InputError(f"{p}: a rosbag2 .db3 file is read from its bag directory (with metadata.yaml)")
        if p.name == "metadata.yaml":
            return classify_path(p.parent)
        raise InputError(
            f"{p}: not a bag (expected a ROS1 .bag, an .mcap file, a rosbag2 directory or a folder of scans)"
        )
    if (p / "metadata.yaml").is_file():
        return "rosbag2"
    if any(p.glob("*.mcap")):
        return "split-mcap"
    if any(p.glob("*.bag")):
        return "split-ros1"
    if any(p.glob("*.bin")) or any(p.glob("*.pcd")):
        return "folder"
    if any(p.glob("*.db3")):
        raise InputError(f"{p}: has .db3 files but no metadata.yaml (a rosbag2 sqlite3 bag needs it)")
    raise InputError(f"{p}: no bag, MCAP or scan files (*.bin, *.pcd) in this directory")


def open_bag(path: str | os.PathLike[str]) -> BagSource:
    """Open any bag container; a folder of scans is :mod:`chamelion_cli.io.folders`' job."""
    p = Path(path)
    kind = classify_path(p)
    if kind == "ros1":
        return RosbagsSource(p, [p], "ROS1 bag")
    if kind == "mcap":
        return McapSource(p, [p], "MCAP file")
    if kind == "split-mcap":
        files = sorted(p.glob("*.mcap"), key=_natural_key)
        return McapSource(
            p, files, f"directory of {len(files)} MCAP files" if len(files) > 1 else "MCAP file"
        )
    if kind == "split-ros1":
        files = sorted(p.glob("*.bag"), key=_natural_key)
        return RosbagsSource(
            p, files, f"directory of {len(files)} ROS1 bags" if len(files) > 1 else "ROS1 bag"
        )
    if kind == "rosbag2":
        info = _rosbag2_metadata(p)
        custom = {str(k): str(v) for k, v in (info.get("custom_data") or {}).items()}
        storage = str(info.get("storage_identifier", ""))
        compression = str(info.get("compression_mode", "") or "")
        rel = [p / f for f in info.get("relative_file_paths", [])]
        if storage == "mcap" and compression in ("", "none") and rel:
            missing = [f for f in rel if not f.is_file()]
            if missing:
                raise InputError(f"{p}: metadata.yaml lists {missing[0].name}, which is missing")
            return McapSource(p, rel, "rosbag2 (MCAP)", metadata=custom)
        return RosbagsSource(p, [p], f"rosbag2 ({storage or 'unknown storage'})", metadata=custom)
    raise InputError(f"{p}: is a folder of scans, not a bag")
