"""Fuzz the PCD and PointCloud2 decoders: any input either decodes or raises InputError.

Every example runs with warnings turned into errors, so a decoder that prints a RuntimeWarning
(an overflow, a cast of NaN) fails like one that crashes; only the project's own one-line
ChamelionWarning may be given. Inputs start from valid files and
messages written by the project's own writers, then get their header fields replaced, their
bytes flipped, or their end cut off. The runs are derandomized: the same examples every time.
"""

from __future__ import annotations

import atexit
import os
import shutil
import struct
import tempfile
import warnings
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

import numpy as np
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from chamelion_cli.errors import ChamelionWarning, InputError
from chamelion_cli.io.cdr import parse_pointcloud2, serialize_pointcloud2
from chamelion_cli.io.pcd import read_pcd, write_pcd
from chamelion_cli.io.pointcloud2 import PointField, decode_pointcloud2, decode_pointcloud2_parts

# CHAMELION_FUZZ_EXAMPLES=N: N random examples per test instead of the fixed 200, to hunt longer.
_HUNT = int(os.environ.get("CHAMELION_FUZZ_EXAMPLES", "0"))
FUZZ = settings(
    max_examples=_HUNT or 200,
    deadline=None,
    derandomize=not _HUNT,
    database=None,
    suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large],
)

# Strategies write files too (write_pcd), so the folder is the module's, not a fixture's.
_DIR = Path(tempfile.mkdtemp(prefix="chamelion-fuzz-"))
atexit.register(shutil.rmtree, _DIR, ignore_errors=True)


@contextmanager
def strict() -> Iterator[list[warnings.WarningMessage]]:
    """Warnings become errors, numpy's floating-point ones included; ChamelionWarnings are collected."""
    with warnings.catch_warnings(record=True) as seen, np.errstate(all="warn"):
        warnings.simplefilter("error")
        warnings.simplefilter("always", ChamelionWarning)
        yield seen
    for w in seen:
        assert "\n" not in str(w.message), f"not a one-line warning: {w.message!r}"


def decode_or_input_error(fn, *args, **kwargs):
    """Call ``fn``; return its result, or None when it raised InputError (the only allowed failure)."""
    with strict():
        try:
            return fn(*args, **kwargs)
        except InputError as exc:
            assert str(exc) and "\n" not in str(exc), f"not a one-line message: {exc!r}"
            return None


# -- PCD ------------------------------------------------------------------------------------

_EXTRA_DTYPES = [np.uint8, np.int16, np.uint16, np.int32, np.uint32, np.float32, np.float64, np.int64]


@st.composite
def valid_pcds(draw) -> bytes:
    """A valid PCD file: random points and extra fields, written by write_pcd or as ascii text."""
    n = draw(st.integers(0, 12))
    rng = np.random.default_rng(draw(st.integers(0, 2**32 - 1)))
    points = rng.normal(scale=draw(st.sampled_from([1.0, 100.0, 1e30])), size=(n, 3)).astype(np.float32)
    if n and draw(st.booleans()):
        points[rng.integers(0, n)] = np.nan
    fields = {}
    for name in draw(st.lists(st.sampled_from(["intensity", "ring", "label", "t", "normal"]), unique=True)):
        dtype = draw(st.sampled_from(_EXTRA_DTYPES))
        shape = (n, 3) if name == "normal" else (n,)
        fields[name] = (np.abs(rng.normal(size=shape)) * 100).astype(dtype)
    kind = draw(st.sampled_from(["binary", "binary_compressed", "ascii"]))
    path = _DIR / "valid.pcd"
    write_pcd(path, points, fields, compressed=kind == "binary_compressed")
    raw = path.read_bytes()
    if kind != "ascii":
        return raw
    head, _, _ = raw.partition(b"DATA binary\n")
    lines = []
    for i in range(n):
        values = [repr(float(v)) for v in points[i]]
        for a in fields.values():
            row = a[i] if a.ndim == 2 else [a[i]]
            values += [repr(v.item()) for v in row]
        lines.append(" ".join(values))
    return head + b"DATA ascii\n" + "".join(line + "\n" for line in lines).encode()


_HEADER_KEYS = [b"FIELDS", b"SIZE", b"TYPE", b"COUNT", b"WIDTH", b"HEIGHT", b"POINTS", b"DATA", b"VIEWPOINT"]
_TOKENS = st.sampled_from(
    [b"0", b"1", b"2", b"3", b"4", b"8", b"-1", b"7", b"99999999999", b"1e3", b"F", b"I", b"U", b"x", b"_",
     b"nan", b"ascii", b"binary", b"binary_compressed", b"\xff", b"", b"x y z", b"4294967296"]
)  # fmt: skip


@st.composite
def mutated_pcds(draw) -> bytes:
    """A valid PCD with header values replaced, bytes changed, and/or its end cut off."""
    raw = bytearray(draw(valid_pcds()))
    for _ in range(draw(st.integers(0, 3))):
        action = draw(st.sampled_from(["token", "token", "line", "sizes", "flip", "truncate", "append"]))
        if action == "token":
            # one value of one header line: the other lines stay consistent, so it gets past them
            key = draw(st.sampled_from(_HEADER_KEYS))
            start = raw.find(b"\n" + key + b" ")
            if start < 0:
                continue
            end = raw.find(b"\n", start + 1) % (len(raw) + 1)  # no newline: to the end
            values = bytes(raw[start + 1 : end]).split()[1:]
            if values:
                values[draw(st.integers(0, len(values) - 1))] = draw(_TOKENS)
            raw[start + 1 : end] = b" ".join([key, *values])
        elif action == "sizes":
            # binary_compressed: the two uint32 size words after the DATA line
            at = raw.find(b"DATA binary_compressed\n")
            if at < 0 or len(raw) < at + 31:
                continue
            at += len(b"DATA binary_compressed\n") + 4 * draw(st.integers(0, 1))
            word = draw(st.sampled_from([0, 1, 7, 2**31, 2**32 - 1])) if draw(st.booleans()) else None
            old = struct.unpack_from("<I", raw, at)[0]
            struct.pack_into(
                "<I", raw, at, word if word is not None else (old + draw(st.integers(-3, 3))) % 2**32
            )
        elif action == "line":
            key = draw(st.sampled_from(_HEADER_KEYS))
            start = raw.find(b"\n" + key + b" ")
            if start < 0:
                continue
            end = raw.find(b"\n", start + 1) % (len(raw) + 1)  # no newline: to the end
            values = b" ".join(draw(st.lists(_TOKENS, min_size=0, max_size=5)))
            raw[start + 1 : end] = key + b" " + values
        elif action == "flip" and raw:
            for _ in range(draw(st.integers(1, 8))):
                i = draw(st.integers(0, len(raw) - 1))
                raw[i] = draw(st.integers(0, 255))
        elif action == "truncate" and raw:
            del raw[draw(st.integers(0, len(raw) - 1)) :]
        else:
            raw += draw(st.binary(max_size=40))
    return bytes(raw)


def _read_pcd_bytes(raw: bytes):
    path = _DIR / f"fuzz-{os.getpid()}.pcd"
    path.write_bytes(raw)
    return decode_or_input_error(read_pcd, path)


def _check_map(prior) -> None:
    if prior is None:
        return
    n = prior.points.shape[0]
    assert prior.points.shape == (n, 3) and prior.points.dtype == np.float32
    for name, a in prior.fields.items():
        assert a.shape[0] == n, name


@FUZZ
@given(valid_pcds())
def test_valid_pcds_decode(raw):
    prior = _read_pcd_bytes(raw)
    assert prior is not None
    _check_map(prior)


@FUZZ
@given(mutated_pcds())
def test_mutated_pcds_decode_or_raise_input_error(raw):
    _check_map(_read_pcd_bytes(raw))


@FUZZ
@given(st.binary(max_size=300), st.sampled_from([b"", b"VERSION 0.7\nFIELDS x y z\n"]))
def test_random_bytes_as_pcd(tail, head):
    _check_map(_read_pcd_bytes(head + tail))


# -- PointCloud2 ----------------------------------------------------------------------------


_SIZES = {1: 1, 2: 1, 3: 2, 4: 2, 5: 4, 6: 4, 7: 4, 8: 8}


@st.composite
def random_layouts(draw):
    """PointCloud2 parts: a layout that fits its data, then maybe one value of it set to anything.

    Fields sit anywhere in the point (misaligned, overlapping, out of order) with any datatype;
    the changed value may be a field's offset, datatype, count or name, a step, the size, the
    byte-order flag, or the data length.
    """
    names = ["x", "y", "z", *draw(st.lists(st.sampled_from(["i", "ring", "", "x"]), max_size=3))]
    xyz_type = draw(st.sampled_from([7, 7, 8, 1, 3, 6]))
    specs = [
        (name, xyz_type, draw(st.sampled_from([1, 1, 0])))  # some ROS1 drivers write count 0 for scalars
        if name in ("x", "y", "z")
        else (name, draw(st.integers(1, 8)), draw(st.integers(0, 3)))
        for name in names
    ]
    point_step = draw(st.integers(max(_SIZES[t] * max(c, 1) for _, t, c in specs), 40))
    fields = []
    for name, datatype, count in specs:
        size = _SIZES[datatype] * max(count, 1)
        fields.append(PointField(name, draw(st.integers(0, point_step - size)), datatype, count))
    height, width = draw(st.integers(0, 4)), draw(st.integers(0, 8))
    row_step = width * point_step + draw(st.sampled_from([0, 0, 1, 5]))
    size = height * row_step
    big = draw(st.booleans())
    change = draw(
        st.sampled_from(["none", "none", "field", "point_step", "row_step", "height", "width", "size"])
    )
    edge = st.sampled_from([-1, 0, 1, 2, 3, 7, 255, 2**31 - 1, 2**32 - 1, 2**63])
    if change == "field" and fields:
        k = draw(st.integers(0, len(fields) - 1))
        name, offset, datatype, count = fields[k]
        what = draw(st.sampled_from(["offset", "datatype", "count", "name"]))
        if what == "offset":
            offset = draw(st.one_of(edge, st.integers(0, 48)))
        elif what == "datatype":
            datatype = draw(st.integers(0, 10))
        elif what == "count":
            count = draw(edge)
        else:
            name = draw(st.sampled_from(["", "x", "y", "z", "X", "x\x00"]))
        fields[k] = PointField(name, offset, datatype, count)
    elif change == "point_step":
        point_step = draw(st.one_of(edge, st.integers(0, 48)))
    elif change == "row_step":
        row_step = draw(st.one_of(edge, st.integers(0, 400)))
    elif change == "height":
        height = draw(edge)
    elif change == "width":
        width = draw(edge)
    elif change == "size":
        size = draw(st.integers(0, 400))
    data = draw(st.binary(min_size=min(size, 600), max_size=min(size, 600)))
    if xyz_type in (7, 8) and height * width and size >= height * row_step and change == "none":
        # plausible coordinates in most points, so that the byte-order check sees real clouds too
        dtype = np.dtype(np.float32 if xyz_type == 7 else np.float64).newbyteorder(">" if big else "<")
        values = np.random.default_rng(draw(st.integers(0, 2**32 - 1))).normal(
            scale=20, size=(height, width, 3)
        )
        raw = bytearray(data)
        for r in range(height):
            for c in range(width):
                for f in fields[:3]:
                    at = r * row_step + c * point_step + f.offset
                    raw[at : at + dtype.itemsize] = values[r, c, "xyz".index(f.name)].astype(dtype).tobytes()
        data = bytes(raw)
    return data, dict(
        height=height, width=width, fields=fields, point_step=point_step, row_step=row_step, is_bigendian=big
    )


@FUZZ
@given(random_layouts())
def test_random_pointcloud2_layouts(layout):
    data, parts = layout
    got = decode_or_input_error(decode_pointcloud2_parts, data, **parts)
    if got is not None:
        points, fields, valid = got
        n = parts["height"] * parts["width"]
        assert points.shape == (n, 3) and points.dtype == np.float32 and valid.shape == (n,)
        assert all(a.shape[0] == n for a in fields.values())


_XYZ_TYPES = [(7, np.float32), (8, np.float64), (3, np.int16), (5, np.int32), (2, np.uint8)]


@st.composite
def valid_messages(draw) -> bytes:
    """A CDR PointCloud2 with plausible or extreme values (1e300 in float64, NaN, Inf)."""
    n = draw(st.integers(0, 20))
    code, dtype = draw(st.sampled_from(_XYZ_TYPES))
    rng = np.random.default_rng(draw(st.integers(0, 2**32 - 1)))
    if dtype in (np.float32, np.float64):
        scale = draw(st.sampled_from([1.0, 50.0, 1e6]))
        values = rng.normal(scale=scale, size=(n, 3))
        for _ in range(draw(st.integers(0, 3)) if n else 0):
            values[rng.integers(0, n), rng.integers(0, 3)] = draw(
                st.sampled_from([np.nan, np.inf, -np.inf, 1e300, -1e300, 3.5e38, 1e-310])
            )
    else:
        info = np.iinfo(dtype)
        values = rng.integers(info.min, info.max, size=(n, 3), endpoint=True)
    big = draw(st.booleans())
    order = ">" if big else "<"
    step = 3 * np.dtype(dtype).itemsize + draw(st.integers(0, 4))
    size = np.dtype(dtype).itemsize
    rec = np.zeros((n, step), np.uint8)
    with np.errstate(all="ignore"):  # 1e300 into a float32 field: inf, as a writer would store it
        for k in range(3):
            column = values[:, k].astype(np.dtype(dtype).newbyteorder(order))
            rec[:, k * size : (k + 1) * size] = column.view(np.uint8).reshape(n, size)
    fields = [PointField(c, k * size, code, 1) for k, c in enumerate("xyz")]
    return serialize_pointcloud2(1, "lidar", fields, step, rec.tobytes(), width=n, is_bigendian=big)


@st.composite
def mutated_messages(draw) -> bytes:
    """A valid CDR PointCloud2 with bytes changed, cut off or added."""
    raw = bytearray(draw(valid_messages()))
    for _ in range(draw(st.integers(1, 3))):
        action = draw(st.sampled_from(["flip", "word", "truncate", "append"]))
        if action == "flip" and raw:
            i = draw(st.integers(0, len(raw) - 1))
            raw[i] = draw(st.integers(0, 255))
        elif action == "word" and len(raw) >= 4:
            # a header word (height, width, steps, lengths) set to an edge value
            i = draw(st.integers(0, min(len(raw), 120) - 4))
            struct.pack_into("<I", raw, i, draw(st.sampled_from([0, 1, 3, 255, 2**31, 2**32 - 1])))
        elif action == "truncate" and raw:
            del raw[draw(st.integers(0, len(raw) - 1)) :]
        else:
            raw += draw(st.binary(max_size=16))
    return bytes(raw)


def _decode_message(raw: bytes):
    view = decode_or_input_error(parse_pointcloud2, raw)
    if view is None:
        return None
    return decode_or_input_error(decode_pointcloud2, view)


@FUZZ
@given(valid_messages())
def test_valid_messages_decode_and_mark_overflow_invalid(raw):
    got = _decode_message(raw)
    assert got is not None
    points, _, valid = got
    np.testing.assert_array_equal(valid, np.isfinite(points).all(axis=1))


@FUZZ
@given(mutated_messages())
def test_mutated_messages_decode_or_raise_input_error(raw):
    got = _decode_message(raw)
    if got is not None:
        points, fields, valid = got
        assert points.shape[0] == valid.shape[0]
        assert all(a.shape[0] == points.shape[0] for a in fields.values())


@FUZZ
@given(st.binary(max_size=200))
def test_random_bytes_as_message(raw):
    _decode_message(raw)
