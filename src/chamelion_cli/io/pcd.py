"""PCD (Point Cloud Data, PCL's format) read and write: ascii, binary, binary_compressed (LZF).

Written here instead of using a library because none handles every case we need:
open3d keeps only xyz/rgb/normals/intensity and drops arbitrary fields such as ``label`` or
``p_removed``; pypcd4 (1.5) splits ``COUNT > 1`` fields into ``name__0000`` columns, raises bare
IndexError/ValueError on broken headers, does not check the data size against ``POINTS`` and
writes in place (not atomically). LZF itself comes from ``python-lzf``.

Layout reminders: ``binary`` stores points one after another (each point all its fields, packed,
little-endian); ``binary_compressed`` stores ``uint32 compressed_size, uint32 raw_size`` then the
LZF-compressed data laid out field by field (all values of the first field, then the next, ...).
"""

from __future__ import annotations

import os
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from chamelion_cli.errors import InputError
from chamelion_cli.io.atomic import atomic_write_bytes
from chamelion_cli.io.write_errors import make_parent
from chamelion_cli.types import PriorMap

__all__ = ["PcdHeader", "read_pcd", "read_pcd_hashed", "read_pcd_header", "write_pcd"]

_TYPES = {
    ("I", 1): np.int8,
    ("I", 2): np.int16,
    ("I", 4): np.int32,
    ("I", 8): np.int64,
    ("U", 1): np.uint8,
    ("U", 2): np.uint16,
    ("U", 4): np.uint32,
    ("U", 8): np.uint64,
    ("F", 4): np.float32,
    ("F", 8): np.float64,
}
_KIND_TO_TYPE = {"i": "I", "u": "U", "f": "F"}
_MAX_HEADER_BYTES = 1 << 16


@dataclass
class PcdHeader:
    """The parsed header of a PCD file (``data_offset``: byte where the point data starts)."""

    fields: list[str]
    sizes: list[int]
    types: list[str]
    counts: list[int]
    width: int
    height: int
    points: int
    viewpoint: list[float]
    data: str
    data_offset: int

    def dtype(self) -> np.dtype:
        """Packed little-endian record dtype of one point (the ``binary`` layout)."""
        return np.dtype(
            [
                (_unique(name, i), np.dtype(_TYPES[(t, s)]).newbyteorder("<"), (c,) if c > 1 else ())
                for i, (name, s, t, c) in enumerate(
                    zip(self.fields, self.sizes, self.types, self.counts, strict=True)
                )
            ]
        )


def _unique(name: str, i: int) -> str:
    # PCL writes padding fields named "_"; numpy needs distinct names, the reader drops them later.
    return f"_{i}" if name == "_" else name


def read_pcd_header(path: str | os.PathLike[str]) -> PcdHeader:
    """Parse and validate the header of a PCD file; :class:`InputError` on anything broken."""
    path = Path(path)
    try:
        with path.open("rb") as fh:
            head = fh.read(_MAX_HEADER_BYTES)
    except FileNotFoundError:
        raise InputError(f"{path}: no such file") from None
    except IsADirectoryError:
        raise InputError(f"{path}: is a directory, expected a .pcd file") from None
    except OSError as exc:
        raise InputError(f"{path}: cannot read ({exc.strerror})") from None
    return _parse_header(path, head)


def _parse_header(path: Path, head: bytes) -> PcdHeader:
    entries: dict[str, list[str]] = {}
    pos = 0
    while True:
        end = head.find(b"\n", pos)
        if end < 0:
            raise InputError(f"{path}: not a PCD file (no DATA line in the header)")
        try:
            line = head[pos:end].decode("ascii").strip()
        except UnicodeDecodeError:
            raise InputError(f"{path}: not a PCD file (binary bytes in the header)") from None
        pos = end + 1
        if not line or line.startswith("#"):
            continue
        key, *values = line.split()
        key = key.upper()
        if key not in {
            "VERSION",
            "FIELDS",
            "SIZE",
            "TYPE",
            "COUNT",
            "WIDTH",
            "HEIGHT",
            "VIEWPOINT",
            "POINTS",
            "DATA",
        }:
            raise InputError(f"{path}: broken PCD header: unknown line {line[:60]!r}")
        entries[key] = values
        if key == "DATA":
            break

    def need(key: str) -> list[str]:
        if key not in entries or not entries[key]:
            raise InputError(f"{path}: broken PCD header: missing {key}")
        return entries[key]

    def ints(key: str, values: list[str]) -> list[int]:
        try:
            out = [int(v) for v in values]
        except ValueError:
            raise InputError(
                f"{path}: broken PCD header: {key} must be integers, got {' '.join(values)!r}"
            ) from None
        if any(v < 0 for v in out):
            raise InputError(f"{path}: broken PCD header: negative {key}")
        return out

    fields = need("FIELDS")
    sizes = ints("SIZE", need("SIZE"))
    types = [t.upper() for t in need("TYPE")]
    counts = ints("COUNT", entries["COUNT"]) if "COUNT" in entries else [1] * len(fields)
    for key, vals in (("SIZE", sizes), ("TYPE", types), ("COUNT", counts)):
        if len(vals) != len(fields):
            raise InputError(f"{path}: broken PCD header: {len(fields)} FIELDS but {len(vals)} {key} entries")
    for name, s, t in zip(fields, sizes, types, strict=True):
        if (t, s) not in _TYPES:
            raise InputError(f"{path}: broken PCD header: field {name!r} has TYPE {t} SIZE {s}")
    if any(c < 1 for c in counts):
        raise InputError(f"{path}: broken PCD header: COUNT must be at least 1")
    (width,) = ints("WIDTH", need("WIDTH")[:1])
    height = ints("HEIGHT", need("HEIGHT")[:1])[0] if "HEIGHT" in entries else 1
    points = ints("POINTS", need("POINTS")[:1])[0] if "POINTS" in entries else width * height
    if points != width * height:
        raise InputError(f"{path}: broken PCD header: POINTS {points} != WIDTH {width} x HEIGHT {height}")
    viewpoint = [0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0]
    if "VIEWPOINT" in entries:
        try:
            viewpoint = [float(v) for v in entries["VIEWPOINT"]]
        except ValueError:
            raise InputError(f"{path}: broken PCD header: VIEWPOINT must be 7 numbers") from None
    data = need("DATA")[0].lower()
    if data not in ("ascii", "binary", "binary_compressed"):
        raise InputError(f"{path}: broken PCD header: DATA {data!r} (ascii, binary or binary_compressed)")
    if len(set(fields) - {"_"}) != len([f for f in fields if f != "_"]):
        raise InputError(f"{path}: broken PCD header: duplicate field names in {' '.join(fields)}")
    header = PcdHeader(fields, sizes, types, counts, width, height, points, viewpoint, data, pos)
    try:
        header.dtype()
    except ValueError:  # numpy's limit on a record's size: far beyond any real point
        raise InputError(
            f"{path}: broken PCD header: COUNT {' '.join(map(str, counts))} is too large"
        ) from None
    return header


def read_pcd(
    path: str | os.PathLike[str], frame_id: str = "map", *, points_dtype: type[np.floating] = np.float32
) -> PriorMap:
    """Read a PCD file into a :class:`PriorMap`.

    ``points`` is (M, 3) ``points_dtype`` (float32; float64 keeps a georeferenced map's float64
    coordinates exact) from x, y, z (in file order, NaN points kept); every other field
    is in ``fields`` with its declared type, shape (M,) or (M, count). Padding fields named ``_``
    are dropped. Raises :class:`InputError` for a missing file, a broken header, or data that does
    not match the header's point count.
    """
    path = Path(path)
    data = _read_file(path)
    header = _parse_header(path, data[:_MAX_HEADER_BYTES])
    return _parse_pcd(path, memoryview(data)[header.data_offset :], header, frame_id, points_dtype)


def read_pcd_hashed(
    path: str | os.PathLike[str], frame_id: str = "map", *, points_dtype: type[np.floating] = np.float32
) -> tuple[PriorMap, PcdHeader, str]:
    """:func:`read_pcd`, with the header and the SHA-256 (hex) of the very bytes parsed.

    The file is read once: header, points and digest all come from the same bytes, so a file
    replaced while it is read cannot give one file's points and another's digest (what a free-space
    file names its map by, :func:`chamelion_cli.mapping.free_space.map_sha256`).
    """
    import hashlib

    path = Path(path)
    data = _read_file(path)
    header = _parse_header(path, data[:_MAX_HEADER_BYTES])
    prior = _parse_pcd(path, memoryview(data)[header.data_offset :], header, frame_id, points_dtype)
    return prior, header, hashlib.sha256(data).hexdigest()


def _read_file(path: Path) -> bytes:
    """The bytes of ``path``; :class:`InputError` where it cannot be read."""
    try:
        return path.read_bytes()
    except FileNotFoundError:
        raise InputError(f"{path}: no such file") from None
    except IsADirectoryError:
        raise InputError(f"{path}: is a directory, expected a .pcd file") from None
    except OSError as exc:
        raise InputError(f"{path}: cannot read ({exc.strerror})") from None


def _parse_pcd(
    path: Path, payload: memoryview, header: PcdHeader, frame_id: str, points_dtype: type[np.floating]
) -> PriorMap:
    """The cloud of ``payload`` (the data after the header) as ``header`` describes it."""
    dtype = header.dtype()
    assert dtype.names is not None  # a structured dtype, one field per PCD field
    n = header.points
    if header.data == "binary":
        need = n * dtype.itemsize
        if len(payload) < need:
            raise InputError(
                f"{path}: PCD data is truncated: {len(payload)} bytes for {n} points "
                f"of {dtype.itemsize} bytes"
            )
        if len(payload) > need:
            # more data than POINTS says: the header or the data is wrong, and reading short would
            # silently drop points
            raise InputError(
                f"{path}: PCD data does not match its header: {len(payload)} bytes for {n} points of "
                f"{dtype.itemsize} bytes ({len(payload) - need} bytes more)"
            )
        arr = np.frombuffer(payload, dtype=dtype, count=n)
        columns = {name: arr[name] for name in dtype.names}
    elif header.data == "binary_compressed":
        columns = _read_compressed(path, payload, header, dtype)
    else:
        columns = _read_ascii(path, bytes(payload), header, dtype)

    names = list(dtype.names)
    missing = [c for c in "xyz" if c not in names]
    if missing:
        raise InputError(f"{path}: PCD has no {', '.join(missing)} field (fields: {' '.join(header.fields)})")
    multi = [
        c
        for c, count in zip(header.fields, header.counts, strict=True)
        if c in ("x", "y", "z") and count != 1
    ]
    if multi:
        raise InputError(f"{path}: broken PCD header: {', '.join(multi)} must have COUNT 1")
    points = np.empty((n, 3), dtype=points_dtype)
    with np.errstate(all="ignore"):  # float64 beyond float32 range -> inf, below it -> 0
        for k, c in enumerate("xyz"):
            points[:, k] = columns[c]
    fields: dict[str, np.ndarray] = {}
    for name, orig in zip(names, header.fields, strict=True):
        if name in ("x", "y", "z") or orig == "_":
            continue
        col = columns[name]
        # Native byte order and own memory, so callers can modify and index freely.
        fields[name] = np.ascontiguousarray(col, dtype=col.dtype.newbyteorder("="))
    return PriorMap(points=points, fields=fields, frame_id=frame_id)


def _read_compressed(
    path: Path, payload: memoryview, header: PcdHeader, dtype: np.dtype
) -> dict[str, np.ndarray]:
    import lzf

    n = header.points
    if len(payload) < 8:
        raise InputError(f"{path}: PCD binary_compressed data is truncated (no size words)")
    # Python ints: numpy's uint32 would wrap (with a warning) in the size arithmetic below.
    csize, usize = (int(v) for v in np.frombuffer(payload[:8], dtype="<u4"))
    need = n * dtype.itemsize
    if usize != need:
        raise InputError(
            f"{path}: PCD binary_compressed holds {int(usize)} bytes uncompressed, "
            f"header needs {need} ({n} points x {dtype.itemsize} bytes)"
        )
    if len(payload) < 8 + csize:
        raise InputError(
            f"{path}: PCD binary_compressed data is truncated ({len(payload) - 8} of {int(csize)} bytes)"
        )
    if len(payload) > 8 + csize:
        raise InputError(
            f"{path}: PCD binary_compressed data does not match its header: {len(payload) - 8} bytes, "
            f"the size word says {int(csize)}"
        )
    if need == 0:
        raw = b""
    else:
        try:
            raw = lzf.decompress(bytes(payload[8 : 8 + int(csize)]), int(usize))
        except Exception as exc:  # python-lzf raises ValueError or a bare error on corrupt data
            raise InputError(f"{path}: PCD binary_compressed data is corrupt ({exc})") from None
        if raw is None or len(raw) != need:
            raise InputError(f"{path}: PCD binary_compressed data is corrupt (wrong decompressed size)")
    columns: dict[str, np.ndarray] = {}
    off = 0
    assert dtype.names is not None and dtype.fields is not None  # structured: one field per PCD field
    for name in dtype.names:
        sub = dtype.fields[name][0]
        base, shape = (sub.base, sub.shape) if sub.shape else (sub, ())
        nbytes = n * sub.itemsize
        columns[name] = np.frombuffer(
            raw, dtype=base, count=n * max(1, int(np.prod(shape))), offset=off
        ).reshape((n, *shape))
        off += nbytes
    return columns


def _read_ascii(path: Path, payload: bytes, header: PcdHeader, dtype: np.dtype) -> dict[str, np.ndarray]:
    import io

    n = header.points
    text = payload.decode("ascii", errors="replace")
    assert dtype.names is not None and dtype.fields is not None  # structured: one field per PCD field
    native = np.dtype([(name, dtype.fields[name][0].newbyteorder("=")) for name in dtype.names])
    assert native.names is not None
    try:
        arr = (
            np.loadtxt(io.StringIO(text), dtype=native, ndmin=1, comments="#")
            if text.strip()
            else np.zeros(0, native)
        )
    except ValueError as exc:
        msg = str(exc).splitlines()[0]
        raise InputError(f"{path}: PCD ascii data does not match the header ({msg})") from None
    if arr.shape[0] != n:
        raise InputError(f"{path}: PCD ascii data has {arr.shape[0]} points, header says {n}")
    return {name: arr[name] for name in native.names}


def write_pcd(
    path: str | os.PathLike[str],
    points: np.ndarray,
    fields: Mapping[str, np.ndarray] | None = None,
    compressed: bool = False,
    *,
    viewpoint: tuple[float, ...] = (0, 0, 0, 1, 0, 0, 0),
    xyz_dtype: type[np.floating] = np.float32,
) -> Path:
    """Write ``points`` (M, 3) as float32 x y z plus any extra per-point ``fields`` to a PCD file.

    ``xyz_dtype`` np.float64 writes x y z as float64 (TYPE F SIZE 8): georeferenced coordinates,
    which float32 would round to decimetres.

    Fields may be (M,) or (M, k) of any numeric dtype (bool is written as uint8, float16 as
    float32). ``compressed`` writes ``binary_compressed`` (LZF), else ``binary``. The file is
    written to a temp file in the same directory and renamed over ``path`` when complete.
    """
    path = Path(path)
    pts = np.asarray(points)
    if pts.ndim != 2 or pts.shape[1] != 3:
        raise ValueError(f"points must be (M, 3), got {pts.shape}")
    n = pts.shape[0]
    cols: dict[str, np.ndarray] = {"x": pts[:, 0], "y": pts[:, 1], "z": pts[:, 2]}
    for name, arr in (fields or {}).items():
        if name in cols:
            raise ValueError(f"field {name!r} clashes with the point coordinates")
        if not name or any(ch.isspace() for ch in name):
            raise ValueError(f"PCD field names cannot be empty or contain spaces: {name!r}")
        a = np.asarray(arr)
        if a.dtype == np.bool_:
            a = a.astype(np.uint8)
        elif a.dtype == np.float16:
            a = a.astype(np.float32)
        if a.dtype.kind not in "iuf" or a.ndim not in (1, 2) or a.shape[0] != n:
            raise ValueError(
                f"field {name!r}: need a numeric (M,) or (M, k) array with M={n}, got {a.dtype} {a.shape}"
            )
        cols[name] = a
    cols["x"], cols["y"], cols["z"] = (
        c.astype(xyz_dtype, copy=False) for c in (cols["x"], cols["y"], cols["z"])
    )

    names, sizes, types, counts, descr = [], [], [], [], []
    for name, a in cols.items():
        count = a.shape[1] if a.ndim == 2 else 1
        base = a.dtype.newbyteorder("<")
        names.append(name)
        sizes.append(str(base.itemsize))
        types.append(_KIND_TO_TYPE[base.kind])
        counts.append(str(count))
        descr.append((name, base, (count,) if count > 1 else ()))
    header = (
        "# .PCD v0.7 - Point Cloud Data file format (written by chamelion)\n"
        "VERSION 0.7\n"
        f"FIELDS {' '.join(names)}\n"
        f"SIZE {' '.join(sizes)}\n"
        f"TYPE {' '.join(types)}\n"
        f"COUNT {' '.join(counts)}\n"
        f"WIDTH {n}\n"
        "HEIGHT 1\n"
        f"VIEWPOINT {' '.join(repr(float(v)) for v in viewpoint)}\n"
        f"POINTS {n}\n"
        f"DATA {'binary_compressed' if compressed else 'binary'}\n"
    ).encode()

    if compressed:
        import lzf

        # Field by field, each column contiguous (the binary_compressed layout).
        raw = b"".join(np.ascontiguousarray(cols[name], dtype=d).tobytes() for name, d, _ in descr)
        if raw:
            # LZF may grow incompressible data slightly; allow for it instead of failing.
            comp = lzf.compress(raw, len(raw) + len(raw) // 16 + 64)
            assert comp is not None
        else:
            comp = b""
        body = np.array([len(comp), len(raw)], dtype="<u4").tobytes() + comp
    else:
        rec = np.empty(n, dtype=np.dtype(descr))
        for name, _, _ in descr:
            rec[name] = cols[name]
        body = rec.tobytes()

    make_parent(path)
    return atomic_write_bytes(path, header, body)
