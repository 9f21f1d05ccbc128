"""The bag reader for ROS1 bags and rosbag2 sqlite3 (or compressed) bags, through rosbags' ``AnyReader``.

:func:`chamelion_cli.io.bags.open_bag` chooses :class:`RosbagsSource` for what the MCAP fast path
(:mod:`chamelion_cli.io.mcap_source`) does not read.
"""

from __future__ import annotations

from collections.abc import Iterable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from chamelion_cli.errors import InputError
from chamelion_cli.io.bags import BagSource, TopicInfo, normalize_msgtype, one_line, typestore

__all__ = ["RosbagsSource"]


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
        frame: str = self.msg.header.frame_id
        return frame

    def __getattr__(self, name: str) -> Any:
        return getattr(self.msg, name)


class RosbagsSource(BagSource):
    """ROS1 bags and rosbag2 sqlite3 (or file/message-compressed) bags through rosbags' AnyReader."""

    def __init__(self, path: Path, paths: list[Path], kind: str, metadata: dict[str, str] | None = None):
        super().__init__(path=path, kind=kind, metadata=dict(metadata or {}))
        from rosbags.highlevel import AnyReader

        try:
            self._reader = AnyReader(paths, default_typestore=typestore())
            self._reader.open()
        except Exception as exc:  # rosbags raises its own ReaderError / AnyReaderError types
            raise InputError(f"{path}: cannot read bag ({one_line(exc)})") from None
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
            raise InputError(f"{self.path}: bag is corrupt or truncated ({one_line(exc)})") from None

    def decode(self, topic: str, payload: Any) -> Any:
        """Deserialize through AnyReader (ROS1 or CDR)."""
        conn, raw = payload
        try:
            return self._reader.deserialize(raw, conn.msgtype)
        except Exception as exc:
            raise InputError(
                f"{self.path}: cannot decode a {conn.msgtype} message on {topic} ({one_line(exc)})"
            ) from None

    def cloud(self, topic: str, payload: Any) -> Any:
        """A deserialized PointCloud2 wrapped to look like :class:`~chamelion_cli.io.cdr.PointCloud2View`."""
        return _CloudFromMsg(self.decode(topic, payload))

    def close(self) -> None:
        """Close the reader."""
        reader, self._reader = getattr(self, "_reader", None), None  # type: ignore[assignment]  # closed
        if reader is not None:
            reader.close()
