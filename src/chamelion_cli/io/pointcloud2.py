"""``sensor_msgs/PointCloud2`` <-> numpy: decode any legal layout, encode with extra fields.

Decoding keeps every point in input order (organized clouds are flattened row-major) and marks
NaN/Inf rows invalid instead of dropping them, so that outputs can be written back in input order.
float64 coordinates beyond the float32 range become Inf, so invalid too, and are counted
(:class:`DecodeCounts`) or reported with a :class:`~chamelion_cli.errors.ChamelionWarning`.
Float x, y, z that look byte-swapped against the ``is_bigendian`` flag are refused with
:class:`InputError` rather than decoded into garbage or silently swapped.
Per-point fields are zero-copy strided views into the message buffer where the buffer allows it
(native byte order, aligned offsets, no ``row_step`` padding); otherwise they are copied. Views
into an immutable buffer (``bytes``) are read-only: copy a field before changing it in place.
``points`` is always a fresh, contiguous, writable (N, 3) float32 array.

Written here rather than taken from a library because the ROS helpers (``sensor_msgs_py``,
``ros_numpy``) need a ROS install, drop or reorder points, or do not handle every legal layout
(big-endian, ``count > 1``, ``row_step`` padding).
"""

from __future__ import annotations

import warnings
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any, Literal, NamedTuple

import numpy as np

from chamelion_cli.errors import ChamelionWarning, InputError

__all__ = [
    "DATATYPE_NAMES",
    "DATATYPE_TO_DTYPE",
    "DecodeCounts",
    "PointField",
    "decode_pointcloud2",
    "decode_pointcloud2_parts",
    "dtype_to_datatype",
    "encode_pointcloud2",
    "pack_pointcloud2",
]

# PointField datatype codes (sensor_msgs/PointField).
INT8, UINT8, INT16, UINT16, INT32, UINT32, FLOAT32, FLOAT64 = range(1, 9)

DATATYPE_TO_DTYPE: dict[int, np.dtype] = {
    INT8: np.dtype(np.int8),
    UINT8: np.dtype(np.uint8),
    INT16: np.dtype(np.int16),
    UINT16: np.dtype(np.uint16),
    INT32: np.dtype(np.int32),
    UINT32: np.dtype(np.uint32),
    FLOAT32: np.dtype(np.float32),
    FLOAT64: np.dtype(np.float64),
}

DATATYPE_NAMES: dict[int, str] = {
    INT8: "int8",
    UINT8: "uint8",
    INT16: "int16",
    UINT16: "uint16",
    INT32: "int32",
    UINT32: "uint32",
    FLOAT32: "float32",
    FLOAT64: "float64",
}

_KIND_SIZE_TO_DATATYPE = {
    ("i", 1): INT8,
    ("u", 1): UINT8,
    ("i", 2): INT16,
    ("u", 2): UINT16,
    ("i", 4): INT32,
    ("u", 4): UINT32,
    ("f", 4): FLOAT32,
    ("f", 8): FLOAT64,
}


@dataclass
class DecodeCounts:
    """What decoding set aside, summed over every message decoded with the same counter.

    ``overflow_points``: points with a float64 x, y or z beyond the float32 range (read as Inf,
    so invalid), in ``overflow_messages`` messages.
    """

    overflow_points: int = 0
    overflow_messages: int = 0


class PointField(NamedTuple):
    """One entry of ``PointCloud2.fields`` (same attribute names as the ROS message)."""

    name: str
    offset: int
    datatype: int
    count: int = 1  # type: ignore[assignment]  # the ROS field's name, shadowing tuple.count


def dtype_to_datatype(dtype: np.dtype) -> int:
    """PointField datatype code for a numpy dtype (int8..float64); ValueError for others."""
    dt = np.dtype(dtype)
    code = _KIND_SIZE_TO_DATATYPE.get((dt.kind, dt.itemsize))
    if code is None:
        raise ValueError(f"dtype {dt} has no PointField datatype")
    return code


def _as_uint8_buffer(data: Any) -> np.ndarray:
    """A flat uint8 array over ``data`` without copying (bytes, bytearray, memoryview, ndarray)."""
    if isinstance(data, np.ndarray):
        arr = data if data.dtype == np.uint8 else data.view(np.uint8)
        return arr.reshape(-1) if arr.flags.c_contiguous else np.ascontiguousarray(arr).reshape(-1)
    return np.frombuffer(data, dtype=np.uint8)


def _field_attrs(f: Any) -> tuple[str, int, int, int]:
    """(name, offset, datatype, count) from a PointField-like object or a 4-tuple."""
    if isinstance(f, tuple) and not hasattr(f, "name"):
        name, offset, datatype, count = f
    else:
        name, offset, datatype, count = f.name, f.offset, f.datatype, f.count
    return str(name), int(offset), int(datatype), int(count)


def decode_pointcloud2_parts(
    data: Any,
    *,
    height: int,
    width: int,
    fields: Sequence[Any],
    point_step: int,
    row_step: int,
    is_bigendian: bool = False,
    counts: DecodeCounts | None = None,
) -> tuple[np.ndarray, dict[str, np.ndarray], np.ndarray]:
    """Decode the raw parts of a PointCloud2.

    ``fields`` are PointField-like objects (``name, offset, datatype, count`` attributes) or
    4-tuples. Returns ``(points, fields, valid)``: points (N, 3) float32 with N = height * width
    in row-major order, every other field by name with shape (N,) or (N, count) in its own dtype
    (native byte order), and ``valid`` (N,) True where x, y and z are all finite.
    Raises :class:`InputError` for layouts that do not fit the buffer, unknown datatypes, or
    float x, y, z whose values contradict ``is_bigendian``. Points whose float64 coordinates
    overflow float32 are counted in ``counts`` when given (a reader of many messages says so
    once), else each such message gives a :class:`ChamelionWarning`.
    """
    height, width, point_step, row_step = int(height), int(width), int(point_step), int(row_step)
    n = height * width
    buf = _as_uint8_buffer(data)
    if height < 0 or width < 0 or point_step < 0 or row_step < 0:
        raise InputError("PointCloud2 has a negative height, width, point_step or row_step")
    if n and width * point_step > row_step:
        raise InputError(
            f"PointCloud2 row_step {row_step} is smaller than width * point_step ({width} * {point_step})"
        )
    if n and buf.size < (height - 1) * row_step + width * point_step:
        raise InputError(
            f"PointCloud2 data holds {buf.size} bytes, the layout needs "
            f"{(height - 1) * row_step + width * point_step} ({height} x {width} points, "
            f"point_step {point_step}, row_step {row_step})"
        )
    order: Literal["<", ">"] = ">" if is_bigendian else "<"
    # Without row padding the cloud is one run of n points, each point_step apart.
    flat = height <= 1 or row_step == width * point_step

    def gather(offset: int, nbytes: int) -> np.ndarray:
        """Copy ``nbytes`` at ``offset`` of every point into a fresh contiguous (n * nbytes,) buffer.

        Via a void dtype, which has no alignment requirement, so misaligned payloads cost the same.
        """
        vd = np.dtype(f"V{nbytes}")
        if flat:
            v = np.ndarray((n,), dtype=vd, buffer=buf, offset=offset, strides=(point_step,))
        else:
            v = np.ndarray(
                (height, width), dtype=vd, buffer=buf, offset=offset, strides=(row_step, point_step)
            )
        return np.array(v).reshape(-1).view(np.uint8)  # np.array copies even when v is contiguous

    specs: list[tuple[str, int, np.dtype, int]] = []
    seen: set[str] = set()
    for f in fields:
        name, offset, datatype, count = _field_attrs(f)
        base = DATATYPE_TO_DTYPE.get(datatype)
        if base is None:
            raise InputError(f"PointCloud2 field {name!r} has unknown datatype {datatype}")
        count = max(count, 1)  # some ROS1 drivers write count 0 for scalars
        if offset < 0 or offset + base.itemsize * count > point_step:
            raise InputError(
                f"PointCloud2 field {name!r} (offset {offset}, {count} x {base.itemsize} bytes) "
                f"does not fit point_step {point_step}"
            )
        if not name or name in seen:
            continue  # unnamed padding fields, or a duplicate name: the first one wins
        seen.add(name)
        specs.append((name, offset, base, count))
    by_name = {sp[0]: sp for sp in specs}
    missing = [c for c in ("x", "y", "z") if c not in by_name or by_name[c][3] != 1]
    if missing:
        raise InputError(f"PointCloud2 has no {', '.join(missing)} field (fields: {_names(fields)})")

    out: dict[str, np.ndarray] = {}
    for name, offset, base, count in specs:
        if name in ("x", "y", "z"):
            continue
        dt = base.newbyteorder(order) if base.itemsize > 1 else base
        tail = (count,) if count > 1 else ()
        if n == 0:
            out[name] = np.zeros((0, *tail), dtype=base)
            continue
        tail_strides = (dt.itemsize,) if count > 1 else ()
        if flat:
            arr = np.ndarray(
                (n, *tail), dtype=dt, buffer=buf, offset=offset, strides=(point_step, *tail_strides)
            )
        else:
            arr = np.ndarray(
                (height, width, *tail),
                dtype=dt,
                buffer=buf,
                offset=offset,
                strides=(row_step, point_step, *tail_strides),
            ).reshape(n, *tail)  # padded rows: this reshape copies
        if not dt.isnative:
            arr = arr.astype(base)  # byte swap into native order (a copy)
        elif not arr.flags.aligned:
            arr = arr.copy()  # e.g. ROS1 payloads, MCAP records: copy once into aligned memory
        out[name] = arr  # otherwise a zero-copy view

    ox, oy, oz = (by_name[c][1] for c in "xyz")
    bx, by, bz = (by_name[c][2] for c in "xyz")
    if n and all(b.kind == "f" for b in (bx, by, bz)):
        xyz = ((ox, bx), (oy, by), (oz, bz))
        _check_byte_order(
            buf,
            xyz,
            n=n,
            height=height,
            width=width,
            point_step=point_step,
            row_step=row_step,
            big=is_bigendian,
        )
    if n and bx == by == bz == np.float32 and oy == ox + 4 and oz == ox + 8:
        # The usual layout: x, y, z as 12 consecutive bytes; one gather gives the (n, 3) block
        # (assigning misaligned columns into a strided (n, 3) target is numpy's slowest path).
        points = gather(ox, 12).view(np.dtype(np.float32).newbyteorder(order)).reshape(n, 3)
        if is_bigendian:
            points = points.astype(np.float32)
    else:
        points = np.empty((n, 3), dtype=np.float32)
        overflow: np.ndarray | None = None
        with np.errstate(all="ignore"):  # float64 beyond float32 range -> inf, below it -> 0
            for k, (o, b) in enumerate(((ox, bx), (oy, by), (oz, bz)) if n else ()):
                dt = b.newbyteorder(order) if b.itemsize > 1 else b
                column = gather(o, b.itemsize).view(dt)
                points[:, k] = column
                if b == np.float64:
                    lost = np.isinf(points[:, k]) & np.isfinite(column)
                    overflow = lost if overflow is None else overflow | lost
        lost_points = 0 if overflow is None else int(np.count_nonzero(overflow))
        if lost_points and counts is not None:
            counts.overflow_points += lost_points
            counts.overflow_messages += 1
        elif lost_points:
            warnings.warn(
                f"{lost_points} PointCloud2 points have a float64 x, y or z beyond the float32 range: "
                "read as invalid (not used)",
                ChamelionWarning,
                stacklevel=2,
            )
    # Column by column: isfinite(...).all(axis=1) is ~15x slower on (N, 3).
    valid = np.isfinite(points[:, 0])
    valid &= np.isfinite(points[:, 1])
    valid &= np.isfinite(points[:, 2])
    return points, out, valid


# Coordinates a sensor or a map can hold, in metres: zero, or between these magnitudes. Floats
# read in the wrong byte order take their exponent from a mantissa byte, so they land far outside
# (denormals below, 1e20 and beyond above) for all but a small share of points.
_PLAUSIBLE_MIN = 1e-20
_PLAUSIBLE_MAX = 1e9
_ORDER_SAMPLE = 512  # points looked at, spread over the cloud
_ORDER_MIN_TELLING = 8  # fewer telling points than this: too few to judge, decode as flagged
_ORDER_SHARE = 0.9


def _plausible(values: np.ndarray) -> np.ndarray:
    """(k, 3) float64 coordinates -> (k,) True where all three are zero or of a plausible magnitude."""
    a = np.abs(values)
    with np.errstate(invalid="ignore"):
        ok = (a == 0) | ((a >= _PLAUSIBLE_MIN) & (a <= _PLAUSIBLE_MAX))
    return ok.all(axis=1)


def _check_byte_order(
    buf: np.ndarray,
    xyz: tuple[tuple[int, np.dtype], ...],
    *,
    n: int,
    height: int,
    width: int,
    point_step: int,
    row_step: int,
    big: bool,
) -> None:
    """Raise :class:`InputError` when float x, y, z read in the flagged byte order look byte-swapped.

    A sample of points is read in both orders. Points plausible in both (zeros) or in neither
    (NaN, noise) tell nothing; when nearly all the others are plausible only in the order the
    flag does not name, the flag is wrong. The data is refused rather than swapped: a wrong flag
    means the writer is broken, and what else it got wrong is unknown.
    """
    rows = np.unique(np.linspace(0, n - 1, min(n, _ORDER_SAMPLE)).astype(np.int64))
    # One row (or no padding): rows are point_step apart and row_step, which may hold anything, is unused.
    starts = rows * point_step if height <= 1 else (rows // width) * row_step + (rows % width) * point_step
    flagged = np.empty((rows.size, 3), dtype=np.float64)
    other = np.empty((rows.size, 3), dtype=np.float64)
    with np.errstate(invalid="ignore"):  # signalling NaNs (common in swapped bytes) warn when widened
        for k, (offset, base) in enumerate(xyz):
            raw = buf[(starts + offset)[:, None] + np.arange(base.itemsize)]
            flagged[:, k] = raw.view(base.newbyteorder(">" if big else "<")).reshape(-1)
            other[:, k] = raw.view(base.newbyteorder("<" if big else ">")).reshape(-1)
    pf, po = _plausible(flagged), _plausible(other)
    telling = int(np.count_nonzero(pf != po))
    if telling >= _ORDER_MIN_TELLING and np.count_nonzero(po & ~pf) >= _ORDER_SHARE * telling:
        said, seen = ("big", "little") if big else ("little", "big")
        raise InputError(
            f"PointCloud2 is flagged {said}-endian but its x, y, z values look {seen}-endian: its "
            "is_bigendian flag is wrong (fix the writer or the recording; the byte order is not guessed)"
        )


def _names(fields: Sequence[Any]) -> str:
    return ", ".join(_field_attrs(f)[0] for f in fields) or "none"


def decode_pointcloud2(
    msg: Any, counts: DecodeCounts | None = None
) -> tuple[np.ndarray, dict[str, np.ndarray], np.ndarray]:
    """Decode any object with PointCloud2 attributes (a rosbags message, a ROS message, ...).

    Returns ``(points (N, 3) float32, fields, valid (N,) bool)``; see
    :func:`decode_pointcloud2_parts` (and for ``counts``).
    """
    return decode_pointcloud2_parts(
        msg.data,
        height=msg.height,
        width=msg.width,
        fields=msg.fields,
        point_step=msg.point_step,
        row_step=msg.row_step,
        is_bigendian=bool(msg.is_bigendian),
        counts=counts,
    )


def _as_field_array(name: str, arr: Any, n: int | None) -> np.ndarray:
    a = np.asarray(arr)
    if a.dtype == np.bool_:
        a = a.astype(np.uint8)
    elif a.dtype == np.float16:
        a = a.astype(np.float32)
    elif a.dtype.kind in "iu" and a.dtype.itemsize == 8:
        # PointCloud2 has no 64-bit integers: narrow when the values fit, refuse otherwise.
        narrow = np.dtype(np.int32 if a.dtype.kind == "i" else np.uint32)
        if a.size and (a.min() < np.iinfo(narrow).min or a.max() > np.iinfo(narrow).max):
            raise ValueError(f"field {name!r}: 64-bit integer values do not fit {narrow}")
        a = a.astype(narrow)
    if a.dtype.kind not in "iuf":
        raise ValueError(f"field {name!r}: dtype {a.dtype} is not numeric")
    if a.ndim not in (1, 2):
        raise ValueError(f"field {name!r}: shape {a.shape} is not (N,) or (N, k)")
    if n is not None and a.shape[0] != n:
        raise ValueError(f"field {name!r} has {a.shape[0]} rows, expected {n}")
    return a


def encode_pointcloud2(
    fields: Mapping[str, np.ndarray], *, points: np.ndarray | None = None
) -> tuple[list[PointField], int, bytes]:
    """Pack per-point arrays into a PointCloud2 layout (little-endian).

    ``fields`` is an ordered mapping: ``x``, ``y``, ``z`` (or pass ``points`` (N, 3), which
    provides them), then any extra fields of any numeric dtype, shape (N,) or (N, k) -> count k.
    bool becomes uint8, float16 float32, 64-bit integers narrow to 32-bit when the values fit.
    Each field sits at an offset aligned to its item size (like a C struct), so a decoder can
    view it without copying. Returns ``(point_fields, point_step, data)``.
    """
    point_fields, point_step, packed = pack_pointcloud2(fields, points=points)
    return point_fields, point_step, packed.tobytes()


def pack_pointcloud2(
    fields: Mapping[str, np.ndarray], *, points: np.ndarray | None = None
) -> tuple[list[PointField], int, np.ndarray]:
    """Like :func:`encode_pointcloud2`, but the packed data is a flat uint8 array (no copy to bytes)."""
    cols: dict[str, np.ndarray] = {}
    if points is not None:
        p = np.asarray(points)
        if p.ndim != 2 or p.shape[1] != 3:
            raise ValueError(f"points must be (N, 3), got {p.shape}")
        p = p.astype(np.float32, copy=False)
        cols["x"], cols["y"], cols["z"] = p[:, 0], p[:, 1], p[:, 2]
    for name in ("x", "y", "z"):
        if name in fields:
            cols[name] = fields[name]
        elif name not in cols:
            raise ValueError(f"encode_pointcloud2 needs an {name!r} field (or points=)")
    for name, arr in fields.items():
        if name not in ("x", "y", "z"):
            cols[name] = arr

    n: int | None = None
    arrays: dict[str, np.ndarray] = {}
    for name, arr in cols.items():
        a = _as_field_array(name, arr, n)
        n = a.shape[0]
        arrays[name] = a
    assert n is not None

    point_fields: list[PointField] = []
    names, formats, offsets = [], [], []
    offset = 0
    max_align = 1
    for name, a in arrays.items():
        base = a.dtype.newbyteorder("<") if a.dtype.itemsize > 1 else a.dtype
        count = a.shape[1] if a.ndim == 2 else 1
        size = base.itemsize
        offset = (offset + size - 1) // size * size
        max_align = max(max_align, size)
        point_fields.append(PointField(name, offset, dtype_to_datatype(base), count))
        names.append(name)
        formats.append((base, (count,)) if a.ndim == 2 else base)
        offsets.append(offset)
        offset += size * count
    point_step = (offset + max_align - 1) // max_align * max_align
    record = np.dtype({"names": names, "formats": formats, "offsets": offsets, "itemsize": point_step})
    packed = np.zeros(n, dtype=record)
    for name, a in arrays.items():
        packed[name] = a
    return point_fields, point_step, packed.view(np.uint8).reshape(-1)
