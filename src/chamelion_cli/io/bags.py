"""Bag readers: one interface over ROS1 ``.bag``, rosbag2 (MCAP / sqlite3), bare and split MCAP.

:func:`open_bag` looks at a path (:func:`classify_path`) and returns a :class:`BagSource`:

- :class:`~chamelion_cli.io.mcap_source.McapSource` (the fast path) for ``.mcap`` files, rosbag2
  directories with MCAP storage and directories of split ``.mcap`` files: the raw ``mcap`` reader
  plus the hand-written PointCloud2 CDR parser of :mod:`chamelion_cli.io.cdr`; other messages via
  rosbags' typestore.
- :class:`~chamelion_cli.io.rosbags_source.RosbagsSource` for ROS1 bags (one or a split set) and
  rosbag2 sqlite3 (or file-compressed) bags, through rosbags' ``AnyReader``.

Both yield raw payloads from :meth:`BagSource.read` in log-time order and decode them on demand,
so a session streams: only one message is held at a time.
"""

from __future__ import annotations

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


def typestore() -> Any:
    """rosbags' typestore of the latest ROS 2 message definitions (the readers' and the bag writer's)."""
    from rosbags.typesys import Stores, get_typestore

    return get_typestore(Stores.LATEST)


def one_line(exc: BaseException) -> str:
    """The first line of ``exc``'s message (its type name if it has none), for a one-line InputError."""
    text = str(exc).strip().splitlines()
    return text[0] if text else type(exc).__name__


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

    def custom_metadata(self) -> dict[str, str]:
        """The bag's custom metadata (rosbag2 ``custom_data``, MCAP metadata records)."""
        return self.metadata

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


# -- dispatch --------------------------------------------------------------------------------


def _rosbag2_metadata(path: Path, text: str) -> dict[str, Any]:
    from ruamel.yaml import YAML

    try:
        info = YAML(typ="safe").load(text)
        return dict(info["rosbag2_bagfile_information"])
    except Exception as exc:
        raise InputError(f"{path}/metadata.yaml: not a rosbag2 metadata file ({one_line(exc)})") from None


def _unquote(v: str) -> str:
    v = v.strip()
    if len(v) >= 2 and v[0] == v[-1] and v[0] in "'\"":
        return v[1:-1]
    return v


def _quick_rosbag2_layout(text: str) -> tuple[str, str, list[str]] | None:
    """storage, compression mode and files from block-style metadata.yaml, without a YAML parser.

    Parsing the whole file with ruamel costs ~20 ms; opening a bag needs only these three keys.
    Anything not in the plain layout that rosbag2 and rosbags write returns None (full parse).
    """
    storage = re.search(r"^\s+storage_identifier:[ \t]*(\S+)[ \t]*$", text, re.M)
    comp = re.search(r"^\s+compression_mode:[ \t]*(.*?)[ \t]*$", text, re.M)
    files = re.search(r"^\s+relative_file_paths:[ \t]*\n((?:[ \t]*-[ \t]+\S.*\n?)+)", text, re.M)
    if not (storage and comp and files) or "rosbag2_bagfile_information:" not in text:
        return None
    names = [_unquote(line.split("-", 1)[1]) for line in files.group(1).splitlines() if line.strip()]
    return _unquote(storage.group(1)), _unquote(comp.group(1)), names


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
    # Imported here: each reader's module imports the base class from this one.
    from chamelion_cli.io.mcap_source import McapSource
    from chamelion_cli.io.rosbags_source import RosbagsSource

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
        try:
            text = (p / "metadata.yaml").read_text(encoding="utf-8")
        except (OSError, UnicodeDecodeError) as exc:
            raise InputError(f"{p}/metadata.yaml: cannot read ({one_line(exc)})") from None

        def custom() -> dict[str, str]:
            info = _rosbag2_metadata(p, text)
            return {str(k): str(v) for k, v in (info.get("custom_data") or {}).items()}

        quick = _quick_rosbag2_layout(text)
        if quick is None:
            info = _rosbag2_metadata(p, text)
            quick = (
                str(info.get("storage_identifier", "")),
                str(info.get("compression_mode", "") or ""),
                [str(f) for f in info.get("relative_file_paths", [])],
            )
        storage, compression, names = quick
        rel = [p / f for f in names]
        if storage == "mcap" and compression in ("", "none") and rel:
            missing = [f for f in rel if not f.is_file()]
            if missing:
                raise InputError(f"{p}: metadata.yaml lists {missing[0].name}, which is missing")
            return McapSource(p, rel, "rosbag2 (MCAP)", metadata_loader=custom)
        return RosbagsSource(p, [p], f"rosbag2 ({storage or 'unknown storage'})", metadata=custom())
    raise InputError(f"{p}: is a folder of scans, not a bag")
