"""PointCloud2 codec: a property test against a slow reference decoder, and encode/decode round trips."""

from __future__ import annotations

import struct

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from chamelion_cli.errors import InputError
from chamelion_cli.io.cdr import parse_pointcloud2, serialize_pointcloud2
from chamelion_cli.io.pointcloud2 import (
    PointField,
    decode_pointcloud2,
    decode_pointcloud2_parts,
    encode_pointcloud2,
)

# datatype -> (struct code, size)
STRUCT = {
    1: ("b", 1),
    2: ("B", 1),
    3: ("h", 2),
    4: ("H", 2),
    5: ("i", 4),
    6: ("I", 4),
    7: ("f", 4),
    8: ("d", 8),
}
NP = {
    1: np.int8,
    2: np.uint8,
    3: np.int16,
    4: np.uint16,
    5: np.int32,
    6: np.uint32,
    7: np.float32,
    8: np.float64,
}


def reference_decode(data: bytes, height, width, fields, point_step, row_step, big):
    """One point, one field, one element at a time with struct: slow and obviously right."""
    e = ">" if big else "<"
    out: dict[str, list] = {}
    counts: dict[str, int] = {}
    for r in range(height):
        for c in range(width):
            base = r * row_step + c * point_step
            for f in fields:
                code, size = STRUCT[f.datatype]
                vals = [
                    struct.unpack_from(e + code, data, base + f.offset + k * size)[0] for k in range(f.count)
                ]
                out.setdefault(f.name, []).append(vals)
                counts[f.name] = f.count
    res = {}
    for f in fields:
        rows = out.get(f.name, [])
        a = np.array(rows, dtype=NP[f.datatype]).reshape(len(rows), f.count)
        res[f.name] = a[:, 0] if f.count == 1 else a
    return res


@st.composite
def layouts(draw):
    big = draw(st.booleans())
    xyz_type = draw(st.sampled_from([7, 7, 8, 3, 5]))
    extra_names = draw(
        st.lists(st.sampled_from(["intensity", "ring", "t", "label", "rgb", "n"]), unique=True, max_size=4)
    )
    specs = [(c, xyz_type, 1) for c in "xyz"]
    specs += [(n, draw(st.integers(1, 8)), draw(st.integers(1, 3))) for n in extra_names]
    specs = draw(st.permutations(specs))  # fields need not be in offset order, x need not come first
    fields, offset = [], 0
    for name, dt, count in specs:
        size = STRUCT[dt][1]
        if draw(st.booleans()):
            offset = (offset + size - 1) // size * size  # natural alignment ...
        offset += draw(st.integers(0, 3))  # ... or not, plus padding between fields
        fields.append(PointField(name, offset, dt, count))
        offset += size * count
    point_step = offset + draw(st.integers(0, 5))
    height = draw(st.integers(0, 3))
    width = draw(st.integers(0, 6))
    row_step = width * point_step + draw(st.sampled_from([0, 0, 1, 3, 8]))
    nbytes = max(0, height * row_step)
    data = bytearray(draw(st.binary(min_size=nbytes, max_size=nbytes)))
    # Plant NaN / Inf x values in some points (random bytes make some anyway for float64).
    if xyz_type in (7, 8) and height * width:
        code, size = STRUCT[xyz_type]
        xoff = next(f.offset for f in fields if f.name == "x")
        for _ in range(draw(st.integers(0, 3))):
            r, c = draw(st.integers(0, height - 1)), draw(st.integers(0, width - 1))
            v = draw(st.sampled_from([float("nan"), float("inf"), -float("inf"), 1.5]))
            struct.pack_into((">" if big else "<") + code, data, r * row_step + c * point_step + xoff, v)
    lead = draw(st.integers(0, 7))  # start the payload at an odd address, like ROS1 bags do
    return bytes(lead * b"\x00" + data), lead, height, width, fields, point_step, row_step, big


@pytest.mark.filterwarnings("ignore::chamelion_cli.errors.ChamelionWarning")  # float64 beyond float32
@settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(layouts())
def test_decoder_matches_reference(layout):
    raw, lead, height, width, fields, point_step, row_step, big = layout
    data = memoryview(raw)[lead:]
    points, got, valid = decode_pointcloud2_parts(
        data,
        height=height,
        width=width,
        fields=fields,
        point_step=point_step,
        row_step=row_step,
        is_bigendian=big,
    )
    ref = reference_decode(bytes(data), height, width, fields, point_step, row_step, big)
    n = height * width
    assert points.shape == (n, 3) and points.dtype == np.float32 and points.flags.c_contiguous
    with np.errstate(over="ignore", invalid="ignore"):  # float64 beyond float32 range: inf, as the decoder
        ref_xyz = (
            np.stack([ref[c].astype(np.float32) for c in "xyz"], axis=1)
            if n
            else np.zeros((0, 3), np.float32)
        )
    np.testing.assert_array_equal(points, ref_xyz)  # NaN == NaN for assert_array_equal
    np.testing.assert_array_equal(valid, np.isfinite(ref_xyz).all(axis=1))
    assert set(got) == {f.name for f in fields} - {"x", "y", "z"}
    for f in fields:
        if f.name in "xyz":
            continue
        assert got[f.name].dtype == np.dtype(NP[f.datatype])  # native order, declared type
        assert got[f.name].shape == ((n, f.count) if f.count > 1 else (n,))
        np.testing.assert_array_equal(got[f.name], ref[f.name])


def test_aligned_fields_are_views_unaligned_are_copies():
    n = 1000
    rng = np.random.default_rng(1)
    pf, step, data = encode_pointcloud2(
        {
            "x": rng.random(n, np.float32),
            "y": rng.random(n, np.float32),
            "z": rng.random(n, np.float32),
            "intensity": rng.random(n, np.float32),
        }
    )
    buf = np.frombuffer(data, np.uint8)
    _, f, _ = decode_pointcloud2_parts(buf, height=1, width=n, fields=pf, point_step=step, row_step=step * n)
    assert np.shares_memory(f["intensity"], buf)
    odd = np.frombuffer(b"\x00" + data, np.uint8)[1:]  # a ROS1-like payload at an odd address
    _, f2, _ = decode_pointcloud2_parts(odd, height=1, width=n, fields=pf, point_step=step, row_step=step * n)
    assert not np.shares_memory(f2["intensity"], odd) and f2["intensity"].flags.aligned
    np.testing.assert_array_equal(f2["intensity"], f["intensity"])


def test_encode_decode_round_trip_every_dtype_through_cdr():
    n = 257
    rng = np.random.default_rng(2)
    fields = {
        "x": rng.normal(size=n).astype(np.float32),
        "y": rng.normal(size=n).astype(np.float32),
        "z": rng.normal(size=n).astype(np.float32),
        "i8": rng.integers(-128, 127, n).astype(np.int8),
        "change": rng.integers(0, 3, n).astype(np.uint8),
        "i16": rng.integers(-3000, 3000, n).astype(np.int16),
        "ring": rng.integers(0, 128, n).astype(np.uint16),
        "i32": rng.integers(-(2**31), 2**31 - 1, n).astype(np.int32),
        "label": rng.integers(0, 2**32 - 1, n).astype(np.uint32),
        "f64": rng.normal(size=n),
        "normal": rng.normal(size=(n, 3)).astype(np.float32),
        "flag": rng.random(n) > 0.5,
    }
    fields["x"][[3, 7]] = np.nan
    pf, step, data = encode_pointcloud2(fields)
    raw = serialize_pointcloud2(123_456_789_000_000_001, "velodyne", pf, step, data, width=n)
    view = parse_pointcloud2(raw)
    assert view.stamp_ns == 123_456_789_000_000_001 and view.frame_id == "velodyne"
    points, got, valid = decode_pointcloud2(view)
    np.testing.assert_array_equal(points, np.stack([fields[c] for c in "xyz"], axis=1))
    assert valid.sum() == n - 2 and not valid[3] and not valid[7]
    assert list(got) == [k for k in fields if k not in "xyz"]
    for k, v in fields.items():
        if k not in "xyz":
            np.testing.assert_array_equal(got[k], v.astype(np.uint8) if v.dtype == bool else v)
    assert got["normal"].shape == (n, 3) and got["flag"].dtype == np.uint8


def test_cdr_matches_rosbags_serializer():
    from rosbags.typesys import Stores, get_typestore

    ts = get_typestore(Stores.LATEST)
    t = ts.types
    n = 50
    pf, step, data = encode_pointcloud2(
        {
            "x": np.arange(n, dtype=np.float32),
            "y": np.ones(n, np.float32),
            "z": np.zeros(n, np.float32),
            "ring": np.arange(n, dtype=np.uint16),
        }
    )
    msg = t["sensor_msgs/msg/PointCloud2"](
        header=t["std_msgs/msg/Header"](
            stamp=t["builtin_interfaces/msg/Time"](sec=17, nanosec=5), frame_id="abc"
        ),
        height=1,
        width=n,
        fields=[
            t["sensor_msgs/msg/PointField"](name=f.name, offset=f.offset, datatype=f.datatype, count=f.count)
            for f in pf
        ],
        is_bigendian=False,
        point_step=step,
        row_step=step * n,
        data=np.frombuffer(data, np.uint8),
        is_dense=True,
    )
    ref = bytes(ts.serialize_cdr(msg, "sensor_msgs/msg/PointCloud2"))
    assert serialize_pointcloud2(17_000_000_005, "abc", pf, step, data, width=n, is_dense=True) == ref
    back = ts.deserialize_cdr(ref, "sensor_msgs/msg/PointCloud2")
    v = parse_pointcloud2(ref)
    assert (v.height, v.width, v.point_step, v.row_step, v.is_dense) == (
        1,
        n,
        back.point_step,
        back.row_step,
        True,
    )
    assert [tuple(f) for f in v.fields] == [(f.name, f.offset, f.datatype, f.count) for f in back.fields]


def test_zero_points_and_bad_layouts():
    pf = [PointField("x", 0, 7), PointField("y", 4, 7), PointField("z", 8, 7)]
    p, f, v = decode_pointcloud2_parts(b"", height=1, width=0, fields=pf, point_step=12, row_step=0)
    assert p.shape == (0, 3) and v.shape == (0,) and f == {}
    with pytest.raises(InputError, match="data holds"):
        decode_pointcloud2_parts(b"\x00" * 20, height=1, width=2, fields=pf, point_step=12, row_step=24)
    with pytest.raises(InputError, match="no z"):
        decode_pointcloud2_parts(b"\x00" * 24, height=1, width=2, fields=pf[:2], point_step=12, row_step=24)
    with pytest.raises(InputError, match="unknown datatype"):
        decode_pointcloud2_parts(
            b"\x00" * 24, height=1, width=2, fields=[*pf, PointField("q", 0, 9)], point_step=12, row_step=24
        )
    with pytest.raises(InputError, match="does not fit"):
        decode_pointcloud2_parts(
            b"\x00" * 24, height=1, width=2, fields=[*pf, PointField("q", 10, 7)], point_step=12, row_step=24
        )
    with pytest.raises(InputError, match=r"truncated|declares"):
        parse_pointcloud2(serialize_pointcloud2(0, "a", pf, 12, b"\x00" * 24, width=2)[:-10])


def test_encode_rejects_what_pointcloud2_cannot_hold():
    with pytest.raises(ValueError, match="needs an 'z'"):
        encode_pointcloud2({"x": np.zeros(2), "y": np.zeros(2)})
    with pytest.raises(ValueError, match="do not fit"):
        encode_pointcloud2({"x": np.zeros(2), "y": np.zeros(2), "z": np.zeros(2), "id": np.array([0, 2**40])})
    with pytest.raises(ValueError, match="rows"):
        encode_pointcloud2({"x": np.zeros(2), "y": np.zeros(2), "z": np.zeros(3)})
    pf, _, _ = encode_pointcloud2(
        {"x": np.zeros(2), "y": np.zeros(2), "z": np.zeros(2), "id": np.array([1, 2])}
    )
    assert pf[3].datatype == 5 and pf[0].datatype == 8  # int64 narrowed to int32; float64 kept


def test_big_endian_cdr_message_and_big_endian_points():
    from rosbags.typesys import Stores, get_typestore

    ts = get_typestore(Stores.LATEST)
    t = ts.types
    n = 7
    rec = np.zeros(n, dtype=[("x", ">f4"), ("y", ">f4"), ("z", ">f4"), ("ring", ">u2")])
    rec["x"], rec["y"], rec["z"], rec["ring"] = np.arange(n), -np.arange(n), 0.5, np.arange(n) * 3
    pf = [PointField("x", 0, 7), PointField("y", 4, 7), PointField("z", 8, 7), PointField("ring", 12, 4)]
    msg = t["sensor_msgs/msg/PointCloud2"](
        header=t["std_msgs/msg/Header"](
            stamp=t["builtin_interfaces/msg/Time"](sec=3, nanosec=9), frame_id="be"
        ),
        height=1,
        width=n,
        fields=[
            t["sensor_msgs/msg/PointField"](name=f.name, offset=f.offset, datatype=f.datatype, count=f.count)
            for f in pf
        ],
        is_bigendian=True,
        point_step=rec.itemsize,
        row_step=rec.itemsize * n,
        data=np.frombuffer(rec.tobytes(), np.uint8),
        is_dense=True,
    )
    raw = bytes(ts.serialize_cdr(msg, "sensor_msgs/msg/PointCloud2", little_endian=False))
    assert raw[1] == 0  # big-endian CDR encapsulation
    view = parse_pointcloud2(raw)
    assert (view.stamp_ns, view.frame_id, view.width, view.is_bigendian) == (3_000_000_009, "be", n, True)
    points, fields, valid = decode_pointcloud2(view)
    np.testing.assert_array_equal(points[:, 0], np.arange(n))
    np.testing.assert_array_equal(points[:, 1], -np.arange(n))
    assert fields["ring"].dtype == np.uint16 and fields["ring"].tolist() == [0, 3, 6, 9, 12, 15, 18]
    assert valid.all()


def _cloud(n: int, order: str, dtype=np.float32, seed: int = 4) -> tuple[bytes, list[PointField], int]:
    """A lidar-like cloud (metres, a floor at z = -1.5, some NaN rows) packed in byte order ``order``."""
    rng = np.random.default_rng(seed)
    xyz = np.c_[rng.uniform(-30, 30, (n, 2)), np.full(n, -1.5)]
    xyz[::7] = np.nan  # no-return rows of an organized cloud
    rec = np.zeros(n, dtype=[(c, np.dtype(dtype).newbyteorder(order)) for c in "xyz"])
    for k, c in enumerate("xyz"):
        rec[c] = xyz[:, k]
    code = 7 if np.dtype(dtype) == np.float32 else 8
    size = np.dtype(dtype).itemsize
    return rec.tobytes(), [PointField(c, k * size, code) for k, c in enumerate("xyz")], rec.itemsize


@pytest.mark.parametrize("dtype", [np.float32, np.float64])
def test_byte_order_flag_that_contradicts_the_values_is_refused(dtype):
    n = 300
    for order, big in (("<", True), (">", False)):
        data, pf, step = _cloud(n, order, dtype)
        with pytest.raises(InputError) as err:
            decode_pointcloud2_parts(
                data, height=1, width=n, fields=pf, point_step=step, row_step=step * n, is_bigendian=big
            )
        said, seen = ("big", "little") if big else ("little", "big")
        assert f"flagged {said}-endian but its x, y, z values look {seen}-endian" in str(err.value)
        # the same bytes with the right flag decode to the cloud
        points, _, valid = decode_pointcloud2_parts(
            data, height=1, width=n, fields=pf, point_step=step, row_step=step * n, is_bigendian=not big
        )
        assert valid.sum() == n - len(range(0, n, 7)) and np.all(points[valid, 2] == -1.5)


def test_byte_order_check_leaves_uninformative_clouds_alone():
    n = 64
    pf = [PointField("x", 0, 7), PointField("y", 4, 7), PointField("z", 8, 7)]
    for data in (
        bytes(12 * n),  # all zeros: the same in both orders
        np.random.default_rng(5).integers(0, 256, 12 * n, dtype=np.uint8).tobytes(),  # noise
        np.full(3 * n, np.nan, "<f4").tobytes(),  # no returns at all
    ):
        for big in (False, True):
            decode_pointcloud2_parts(
                data, height=1, width=n, fields=pf, point_step=12, row_step=12 * n, is_bigendian=big
            )
    # too few telling points to judge: decoded as flagged
    data, pf, step = _cloud(5, "<")
    decode_pointcloud2_parts(
        data, height=1, width=5, fields=pf, point_step=step, row_step=5 * step, is_bigendian=True
    )


def test_float64_beyond_float32_marks_points_invalid_and_counts_them(recwarn):
    import warnings

    from chamelion_cli.errors import ChamelionWarning
    from chamelion_cli.io.pointcloud2 import DecodeCounts

    n = 10
    xyz = np.tile([1.0, 2.0, 3.0], (n, 1))
    xyz[2, 0], xyz[5, 1], xyz[5, 2], xyz[7, 2] = 1e300, -1e300, 1e300, 1e-310  # 1e-310 only rounds to 0
    pf = [PointField(c, 8 * k, 8) for k, c in enumerate("xyz")]
    data = xyz.astype("<f8").tobytes()
    counts = DecodeCounts()
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # no RuntimeWarning, and no warning when counted
        for _ in range(2):
            points, _, valid = decode_pointcloud2_parts(
                data, height=1, width=n, fields=pf, point_step=24, row_step=24 * n, counts=counts
            )
    assert (counts.overflow_points, counts.overflow_messages) == (4, 2)
    assert valid.tolist() == [i not in (2, 5) for i in range(n)]
    assert np.isinf(points[2, 0]) and points[7, 2] == 0.0
    with pytest.warns(ChamelionWarning, match="2 PointCloud2 points have a float64"):
        decode_pointcloud2_parts(data, height=1, width=n, fields=pf, point_step=24, row_step=24 * n)
