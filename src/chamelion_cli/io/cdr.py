"""Hand-written CDR (ROS 2 serialization) for ``sensor_msgs/msg/PointCloud2``.

rosbags' generic (de)serializer builds Python message objects field by field; for point clouds
that is the reading bottleneck (measured 5-7x slower end to end). PointCloud2 has a fixed, simple
layout, so it is parsed and written here directly, and the point payload is never copied on read:
:class:`PointCloud2View` holds a memoryview into the message bytes. Every other message type goes
through rosbags' typestore.

CDR rules used: a 4-byte encapsulation header (``00 01`` little-endian, ``00 00`` big-endian), then
each primitive aligned to its size relative to the end of that header; strings are a uint32 length
that counts the trailing NUL, then the bytes; sequences are a uint32 count then the elements.
"""

from __future__ import annotations

import struct
from dataclasses import dataclass, field
from typing import Any

from chamelion_cli.errors import InputError
from chamelion_cli.io.pointcloud2 import PointField

__all__ = ["PointCloud2View", "parse_pointcloud2", "serialize_pointcloud2"]


@dataclass
class PointCloud2View:
    """A decoded PointCloud2 whose ``data`` is a view into the serialized message."""

    stamp_ns: int
    frame_id: str
    height: int
    width: int
    fields: list[PointField]
    is_bigendian: bool
    point_step: int
    row_step: int
    data: Any
    is_dense: bool
    extra: dict[str, Any] = field(default_factory=dict)


def parse_pointcloud2(raw: bytes | bytearray | memoryview) -> PointCloud2View:
    """Parse a CDR-serialized ``sensor_msgs/msg/PointCloud2`` without copying the point data."""
    mv = memoryview(raw).cast("B") if not isinstance(raw, memoryview) else raw.cast("B")
    try:
        if len(mv) < 4:
            raise InputError("PointCloud2 message is shorter than its CDR header")
        little = mv[1] == 1
        e = "<" if little else ">"
        u32 = struct.Struct(e + "I")
        i32u32 = struct.Struct(e + "iI")
        pos = 4  # offsets below are relative to the byte after the encapsulation header

        def align(p: int, a: int) -> int:
            return 4 + ((p - 4 + a - 1) // a) * a

        sec, nsec = i32u32.unpack_from(mv, pos)
        pos += 8
        (slen,) = u32.unpack_from(mv, pos)
        pos += 4
        frame_id = bytes(mv[pos : pos + slen - 1]).decode() if slen else ""
        pos += slen
        pos = align(pos, 4)
        height, width, nfields = struct.unpack_from(e + "III", mv, pos)
        pos += 12
        fields: list[PointField] = []
        for _ in range(nfields):
            pos = align(pos, 4)
            (slen,) = u32.unpack_from(mv, pos)
            pos += 4
            name = bytes(mv[pos : pos + slen - 1]).decode() if slen else ""
            pos += slen
            pos = align(pos, 4)
            (offset,) = u32.unpack_from(mv, pos)
            datatype = mv[pos + 4]
            pos = align(pos + 5, 4)
            (count,) = u32.unpack_from(mv, pos)
            pos += 4
            fields.append(PointField(name, offset, datatype, count))
        is_bigendian = bool(mv[pos])
        pos = align(pos + 1, 4)
        point_step, row_step, dlen = struct.unpack_from(e + "III", mv, pos)
        pos += 12
        if pos + dlen > len(mv):
            raise InputError(
                f"PointCloud2 message declares {dlen} data bytes but only {len(mv) - pos} remain"
            )
        data = mv[pos : pos + dlen]
        pos += dlen
        is_dense = bool(mv[pos]) if pos < len(mv) else False
    except (struct.error, IndexError, UnicodeDecodeError) as exc:
        raise InputError(f"PointCloud2 message is malformed or truncated ({exc})") from None
    return PointCloud2View(
        stamp_ns=sec * 1_000_000_000 + nsec,
        frame_id=frame_id,
        height=height,
        width=width,
        fields=fields,
        is_bigendian=is_bigendian,
        point_step=point_step,
        row_step=row_step,
        data=data,
        is_dense=is_dense,
    )


def _pad(n: int, a: int) -> int:
    """Padding bytes to align body offset ``n`` (relative to the body start) to ``a``."""
    return (-n) % a


def serialize_pointcloud2(
    stamp_ns: int,
    frame_id: str,
    fields: list[PointField],
    point_step: int,
    data: bytes | bytearray | memoryview,
    *,
    height: int = 1,
    width: int | None = None,
    row_step: int | None = None,
    is_bigendian: bool = False,
    is_dense: bool = False,
) -> bytes:
    """CDR (little-endian) bytes of a ``sensor_msgs/msg/PointCloud2``."""
    if width is None:
        width = len(data) // point_step // max(height, 1) if point_step else 0
    if row_step is None:
        row_step = width * point_step
    parts: list[bytes | bytearray | memoryview] = [b"\x00\x01\x00\x00"]
    body = 0

    def put(b: bytes) -> None:
        nonlocal body
        parts.append(b)
        body += len(b)

    def align(a: int) -> None:
        p = _pad(body, a)
        if p:
            put(b"\x00" * p)

    sec, nsec = divmod(int(stamp_ns), 1_000_000_000)
    fid = frame_id.encode()
    put(struct.pack("<iII", sec, nsec, len(fid) + 1) + fid + b"\x00")
    align(4)
    put(struct.pack("<III", height, width, len(fields)))
    for f in fields:
        align(4)
        name = f.name.encode()
        put(struct.pack("<I", len(name) + 1) + name + b"\x00")
        align(4)
        put(struct.pack("<IB", f.offset, f.datatype))
        align(4)
        put(struct.pack("<I", f.count))
    put(b"\x01" if is_bigendian else b"\x00")
    align(4)
    put(struct.pack("<III", point_step, row_step, len(data)))
    parts.append(data)
    body += len(data)
    put(b"\x01" if is_dense else b"\x00")
    return b"".join(parts)
