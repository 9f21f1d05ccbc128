"""PCD read/write: real files from other tools, every encoding, broken headers, atomic writes."""

from __future__ import annotations

import os

import numpy as np
import pytest

from chamelion_cli.errors import InputError
from chamelion_cli.io.pcd import read_pcd, read_pcd_header, write_pcd

NEBULA = [
    "hesai_40p",
    "hesai_64",
    "hesai_at128",
    "hesai_ot128",
    "hesai_qt128",
    "hesai_qt64",
    "hesai_xt16",
    "hesai_xt32",
    "hesai_xt32m",
    "velodyne_vlp16",
    "velodyne_vlp32",
    "velodyne_vls128",
]


@pytest.mark.parametrize("name", NEBULA)
def test_nebula_pcds(real_data, name):
    path = real_data / "nebula_pcds" / f"{name}.pcd"
    header = read_pcd_header(path)
    m = read_pcd(path)
    assert m.num_points == header.points == header.width * header.height
    assert 10_000 <= m.num_points <= 210_000
    assert m.points.dtype == np.float32 and m.points.shape == (header.points, 3)
    # Cross-check against the raw bytes read independently with the header's record layout.
    raw = np.fromfile(path, dtype=header.dtype(), offset=header.data_offset, count=header.points)
    np.testing.assert_array_equal(m.points, np.stack([raw["x"], raw["y"], raw["z"]], axis=1))
    assert np.isfinite(m.points).all(axis=1).mean() > 0.9
    if name == "velodyne_vlp16":
        want = {
            "intensity": np.uint8,
            "return_type": np.uint8,
            "channel": np.uint16,
            "azimuth": np.float32,
            "elevation": np.float32,
            "distance": np.float32,
            "time_stamp": np.uint32,
        }
        assert {k: v.dtype for k, v in m.fields.items()} == {k: np.dtype(v) for k, v in want.items()}
        assert m.fields["channel"].max() == 15  # a 16-beam sensor
        for k in want:
            np.testing.assert_array_equal(m.fields[k], raw[k])
        # distance is the range of the point: a semantic check that the columns line up
        rng = np.linalg.norm(m.points.astype(np.float64), axis=1)
        assert np.allclose(rng, m.fields["distance"], atol=1e-3)
    else:
        assert m.fields == {}


def test_fast_gicp_pcds(real_data):
    for name in ("251370668", "251371071"):
        m = read_pcd(real_data / "fast_gicp_velodyne_pair" / f"{name}.pcd")
        assert 65_000 < m.num_points < 75_000
        assert list(m.fields) == ["intensity"] and m.fields["intensity"].dtype == np.float32
        assert np.isfinite(m.points).all()


@pytest.mark.parametrize("compressed", [False, True])
def test_round_trip_with_arbitrary_fields(tmp_path, compressed):
    rng = np.random.default_rng(0)
    n = 5000
    pts = rng.normal(size=(n, 3)).astype(np.float32) * 50
    pts[7] = np.nan
    fields = {
        "label": rng.choice(np.array([0, 2, 251], np.uint32), n),
        "change": rng.integers(0, 3, n).astype(np.uint8),
        "p_removed": rng.random(n).astype(np.float32),
        "t": rng.normal(size=n),
        "ring": rng.integers(-5, 5, n).astype(np.int16),
        "id": rng.integers(-(2**40), 2**40, n),
        "normal": rng.normal(size=(n, 3)).astype(np.float32),
        "removed": rng.random(n) > 0.5,
    }
    out = write_pcd(tmp_path / "map.pcd", pts, fields, compressed=compressed)
    assert out == tmp_path / "map.pcd" and os.listdir(tmp_path) == ["map.pcd"]  # no temp file left
    h = read_pcd_header(out)
    assert h.data == ("binary_compressed" if compressed else "binary")
    assert h.counts == [1, 1, 1, 1, 1, 1, 1, 1, 1, 3, 1]
    m = read_pcd(out)
    np.testing.assert_array_equal(m.points, pts)
    assert list(m.fields) == list(fields)
    for k, v in fields.items():
        want = v.astype(np.uint8) if v.dtype == bool else v
        assert m.fields[k].dtype == want.dtype
        np.testing.assert_array_equal(m.fields[k], want)
    if compressed:
        plain = write_pcd(tmp_path / "plain.pcd", pts, fields)
        assert out.stat().st_size < 0.95 * plain.stat().st_size  # LZF did compress (the codes compress well)


def test_written_pcds_read_by_other_tools(tmp_path):
    import open3d as o3d
    from pypcd4 import PointCloud

    rng = np.random.default_rng(1)
    pts = rng.normal(size=(300, 3)).astype(np.float32)
    lab = rng.integers(0, 3, 300).astype(np.uint32)
    for compressed in (False, True):
        p = write_pcd(tmp_path / f"m{int(compressed)}.pcd", pts, {"label": lab}, compressed=compressed)
        pc = PointCloud.from_path(p).pc_data
        np.testing.assert_array_equal(pc["label"], lab)
        np.testing.assert_array_equal(
            np.asarray(o3d.io.read_point_cloud(str(p)).points), pts.astype(np.float64)
        )


def test_ascii_with_counts_and_comments(tmp_path):
    p = tmp_path / "a.pcd"
    p.write_text(
        "# made by hand\nVERSION .7\nFIELDS x y z normal label\nSIZE 4 4 8 4 2\nTYPE F F F F U\n"
        "COUNT 1 1 1 3 1\nWIDTH 2\nHEIGHT 1\nVIEWPOINT 0 0 0 1 0 0 0\nPOINTS 2\nDATA ascii\n"
        "1 2 3 0.1 0.2 0.3 7\nnan 5 6 0.4 0.5 0.6 65535\n"
    )
    m = read_pcd(p)
    np.testing.assert_array_equal(m.points, np.array([[1, 2, 3], [np.nan, 5, 6]], np.float32))
    np.testing.assert_array_equal(
        m.fields["normal"], np.array([[0.1, 0.2, 0.3], [0.4, 0.5, 0.6]], np.float32)
    )
    assert m.fields["label"].dtype == np.uint16 and m.fields["label"].tolist() == [7, 65535]


def test_organized_pcd_and_padding_fields(tmp_path):
    # PCL pads with fields named "_"; an organized cloud has HEIGHT > 1.
    rec = np.zeros(
        6, dtype=[("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("_", "u1", (4,)), ("intensity", "<f4")]
    )
    rec["x"] = np.arange(6)
    rec["intensity"] = np.arange(6) * 2
    hdr = (
        "VERSION 0.7\nFIELDS x y z _ intensity\nSIZE 4 4 4 1 4\nTYPE F F F U F\nCOUNT 1 1 1 4 1\n"
        "WIDTH 3\nHEIGHT 2\nVIEWPOINT 0 0 0 1 0 0 0\nPOINTS 6\nDATA binary\n"
    )
    p = tmp_path / "o.pcd"
    p.write_bytes(hdr.encode() + rec.tobytes())
    m = read_pcd(p)
    assert list(m.fields) == ["intensity"]
    np.testing.assert_array_equal(m.points[:, 0], np.arange(6))
    np.testing.assert_array_equal(m.fields["intensity"], np.arange(6) * 2)


GOOD = (
    "VERSION 0.7\nFIELDS x y z\nSIZE 4 4 4\nTYPE F F F\nCOUNT 1 1 1\nWIDTH 2\nHEIGHT 1\nPOINTS 2\n"
    "DATA {data}\n"
)


@pytest.mark.parametrize(
    ("header", "message"),
    [
        (GOOD.replace("SIZE 4 4 4", "SIZE 4 4"), "3 FIELDS but 2 SIZE entries"),
        (GOOD.replace("TYPE F F F", "TYPE F F Q"), "TYPE Q SIZE 4"),
        (GOOD.replace("POINTS 2", "POINTS 3"), "POINTS 3 != WIDTH 2"),
        (GOOD.replace("WIDTH 2", "WIDTH two"), "WIDTH must be integers"),
        (GOOD.replace("DATA {data}", "DATA zip"), "DATA 'zip'"),
        (GOOD.replace("FIELDS x y z", "FIELDS x y q"), "no z field"),
        (GOOD.replace("FIELDS x y z\n", ""), "missing FIELDS"),
        (GOOD.replace("DATA {data}\n", ""), "no DATA line"),
        ("PNG garbage\n", "unknown line"),
        ("\x89PNG\r\n\x1a\n\x00", "not a PCD file"),
    ],
)
def test_broken_headers(tmp_path, header, message):
    p = tmp_path / "bad.pcd"
    p.write_bytes(header.format(data="binary").encode() + b"\x00" * 24)
    with pytest.raises(InputError, match=message):
        read_pcd(p)


def test_data_not_matching_header(tmp_path):
    p = tmp_path / "short.pcd"
    p.write_bytes(GOOD.format(data="binary").encode() + b"\x00" * 20)
    with pytest.raises(InputError, match="truncated: 20 bytes for 2 points"):
        read_pcd(p)
    p.write_text(GOOD.format(data="ascii") + "1 2 3\n")
    with pytest.raises(InputError, match="1 points, header says 2"):
        read_pcd(p)
    p.write_text(GOOD.format(data="ascii") + "1 2 3\n4 5\n")
    with pytest.raises(InputError, match="does not match the header"):
        read_pcd(p)
    good = write_pcd(tmp_path / "c.pcd", np.ones((100, 3), np.float32), compressed=True)
    blob = good.read_bytes()
    p.write_bytes(blob[: len(blob) - 5])
    with pytest.raises(InputError, match="truncated"):
        read_pcd(p)
    with pytest.raises(InputError, match="no such file"):
        read_pcd(tmp_path / "nope.pcd")


@pytest.mark.parametrize("compressed", [False, True])
def test_more_data_than_points_is_refused(tmp_path, compressed):
    # reading short would drop the points beyond POINTS without a word
    good = write_pcd(tmp_path / "m.pcd", np.ones((100, 3), np.float32), compressed=compressed)
    assert read_pcd(good).num_points == 100
    p = tmp_path / "long.pcd"
    p.write_bytes(good.read_bytes() + b"\x00" * 12)
    with pytest.raises(InputError, match="does not match its header"):
        read_pcd(p)
    p.write_bytes(good.read_bytes() + b"\n")  # a trailing newline is data too
    with pytest.raises(InputError, match="does not match its header"):
        read_pcd(p)


def test_failed_write_leaves_no_file(tmp_path, monkeypatch):
    target = tmp_path / "map.pcd"
    with pytest.raises(ValueError, match="M=3"):
        write_pcd(target, np.zeros((3, 3)), {"label": np.zeros(4)})

    def boom(*a, **k):
        raise OSError("disk full")

    write_pcd(target, np.zeros((3, 3)))  # an old good file stays untouched by a failed rewrite
    before = target.read_bytes()
    monkeypatch.setattr(os, "replace", boom)
    with pytest.raises(OSError, match="disk full"):
        write_pcd(target, np.ones((5, 3)))
    assert os.listdir(tmp_path) == ["map.pcd"] and target.read_bytes() == before
