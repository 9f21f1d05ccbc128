"""Georeferenced maps and absurd coordinates: detect and build-map in a local frame, through the CLI.

A georeferenced case is the same world moved by a UTM-like offset: the prior map written as a
float64 PCD, the poses moved by the same offset. Each run must label every point as the run on
the unmoved world does, and write its outputs back in the input's frame. Map points that are not
finite or lie absurdly far away are skipped and counted, quickly and without a huge allocation.
"""

from __future__ import annotations

import json
import resource
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from chamelion_cli.io.bagwriter import BagWriter
from chamelion_cli.io.pcd import read_pcd, read_pcd_header
from chamelion_cli.io.runbag import MAP_TOPIC, SCANS_TOPIC, find_run_bag
from chamelion_cli.io.session import open_session

OFFSET = np.array([500_000.0, 5_000_000.0, 100.0])  # UTM-like easting, northing and height
# Address space a detect run may use in the tests that feed it absurd coordinates: far below what
# a grid over a 10^9 m span would ask for.
_MEMORY_LIMIT = 6 << 30


def _cli(*args: str, limit_memory: bool = False, check: bool = True) -> subprocess.CompletedProcess[str]:
    """``chamelion ARGS`` as a child process (address space capped with ``limit_memory``)."""

    def cap() -> None:
        resource.setrlimit(resource.RLIMIT_AS, (_MEMORY_LIMIT, _MEMORY_LIMIT))

    proc = subprocess.run(
        [sys.executable, "-m", "chamelion_cli.cli", *args],
        capture_output=True,
        text=True,
        preexec_fn=cap if limit_memory else None,
        timeout=300,
    )
    if check:
        assert proc.returncode == 0, proc.stderr
    return proc


def write_pcd64(path: Path, points: np.ndarray, fields: dict[str, np.ndarray] | None = None) -> None:
    """A binary PCD with float64 x y z (what georeferenced maps come as) and the given fields."""
    cols = [(c, np.asarray(points[:, k], dtype="<f8")) for k, c in enumerate("xyz")]
    cols += [(k, np.asarray(v)) for k, v in (fields or {}).items()]
    kind = {"f": "F", "i": "I", "u": "U"}
    header = (
        "VERSION 0.7\n"
        f"FIELDS {' '.join(k for k, _ in cols)}\n"
        f"SIZE {' '.join(str(v.dtype.itemsize) for _, v in cols)}\n"
        f"TYPE {' '.join(kind[v.dtype.kind] for _, v in cols)}\n"
        f"COUNT {' '.join('1' for _ in cols)}\n"
        f"WIDTH {len(points)}\nHEIGHT 1\nVIEWPOINT 0 0 0 1 0 0 0\nPOINTS {len(points)}\nDATA binary\n"
    )
    rec = np.empty(len(points), dtype=[(k, v.dtype.newbyteorder("<")) for k, v in cols])
    for k, v in cols:
        rec[k] = v
    path.write_bytes(header.encode() + rec.tobytes())


def write_session(path: Path, scene, shift: np.ndarray) -> None:
    """The scene's scans as a bag with odometry poses moved by ``shift``."""
    with BagWriter(path) as bw:
        for s in scene.scans:
            pts = s.points
            bw.write_pointcloud2(
                "/lidar", s.stamp_ns, s.frame_id, {"x": pts[:, 0], "y": pts[:, 1], "z": pts[:, 2]}
            )
            pose = s.pose.copy()
            pose[:3, 3] += shift
            bw.write_odometry("/odom", s.stamp_ns, "map", s.frame_id, pose)


def shift_tum(src: Path, dst: Path, shift: np.ndarray) -> None:
    """A TUM pose file moved by ``shift`` (written with 6 decimals, as pose files usually are)."""
    rows = []
    for line in src.read_text().splitlines():
        if line.startswith("#") or not line.strip():
            continue
        v = line.split()
        xyz = [f"{float(v[1 + k]) + shift[k]:.6f}" for k in range(3)]
        rows.append(" ".join([v[0], *xyz, *v[4:]]))
    dst.write_text("\n".join(rows) + "\n")


def scan_changes(run: Path) -> list[np.ndarray]:
    return [
        s.fields["change"] for s in open_session(find_run_bag(run), topic=SCANS_TOPIC, require_poses=False)
    ]


def detect(session: Path, prior: Path, out: Path, *extra: str, **kw) -> subprocess.CompletedProcess[str]:
    return _cli("detect", str(session), "--map", str(prior), "-o", str(out), "--quiet", *extra, **kw)


@pytest.fixture(scope="module")
def worlds(tmp_path_factory, scene):
    """The constructed world twice: local (float32 map) and moved by OFFSET (float64 map)."""
    root = tmp_path_factory.mktemp("georef")
    pts = scene.prior.points.astype(np.float64)
    label = scene.prior.fields["label"]
    write_pcd64(root / "local.pcd", pts, {"label": label})
    write_pcd64(root / "geo.pcd", pts + OFFSET, {"label": label})
    write_session(root / "local_session", scene, np.zeros(3))
    write_session(root / "geo_session", scene, OFFSET)
    return root


@pytest.mark.parametrize("method", ["occupancy", "visibility", "chamelion"])
def test_a_georeferenced_run_labels_as_the_local_one(worlds, tmp_path, method):
    local, geo = tmp_path / "local", tmp_path / "geo"
    detect(worlds / "local_session", worlds / "local.pcd", local, "--method", method, "--no-align")
    detect(worlds / "geo_session", worlds / "geo.pcd", geo, "--method", method, "--no-align")
    # The origin is the offset itself, so the local frame holds the map's very float32 numbers; only
    # the sensor height is not exact (1.8 + 100 - 100 != 1.8 in float64), which can tip a point
    # lying on a decision boundary: at most a handful may differ.
    a, b = scan_changes(local), scan_changes(geo)
    assert sum(int(np.count_nonzero(x == 1)) for x in a) > 0
    assert sum(int(np.count_nonzero(x != y)) for x, y in zip(a, b, strict=True)) <= 5
    la = read_pcd(local / "map_labels.pcd")
    lb = read_pcd(geo / "map_labels.pcd", points_dtype=np.float64)
    assert np.count_nonzero(la.fields["change"] == 2) > 0
    assert np.count_nonzero(la.fields["change"] != lb.fields["change"]) <= 5
    info = json.loads((geo / "run.json").read_text())
    assert info["local_origin"] == OFFSET.tolist()
    assert info["skipped_map_points"] == {"non_finite": 0, "far": 0}
    assert json.loads((local / "run.json").read_text())["local_origin"] == [0.0, 0.0, 0.0]


def test_outputs_are_written_in_the_inputs_frame(worlds, tmp_path):
    run = tmp_path / "geo"
    detect(worlds / "geo_session", worlds / "geo.pcd", run, "--method", "visibility", "--no-align")
    prior = read_pcd(worlds / "geo.pcd", points_dtype=np.float64)
    for name in ("map_labels.pcd", "map_updated.pcd"):
        assert read_pcd_header(run / name).sizes[:3] == [8, 8, 8]  # float64 like the input
    labels = read_pcd(run / "map_labels.pcd", points_dtype=np.float64)
    np.testing.assert_array_equal(labels.points, prior.points)  # bit for bit, not rounded
    kept = labels.fields["change"] != 2
    updated = read_pcd(run / "map_updated.pcd", points_dtype=np.float64)
    np.testing.assert_array_equal(updated.points[updated.fields["source"] == 0], prior.points[kept])
    # /tf carries the poses in the map frame, as the session gave them
    given = [s.pose for s in open_session(worlds / "geo_session")]
    used = [s.pose for s in open_session(find_run_bag(run), topic=SCANS_TOPIC)]
    np.testing.assert_allclose(np.array(used), np.array(given), rtol=0, atol=1e-9)
    # the map cloud of the bag: float64 coordinates, the input's
    from rosbags.highlevel import AnyReader

    with AnyReader([find_run_bag(run)]) as reader:
        conns = [c for c in reader.connections if c.topic == MAP_TOPIC]
        _, _, raw = next(iter(reader.messages(conns)))
        msg = reader.deserialize(raw, conns[0].msgtype)
    assert {f.name: f.datatype for f in msg.fields}["x"] == 8  # PointField FLOAT64
    cloud = list(open_session(find_run_bag(run), topic=MAP_TOPIC, require_poses=False))[-1]
    assert np.abs(cloud.points.astype(np.float64) - prior.points).max() < 1.0  # float32 reader, same place


@pytest.fixture(scope="module")
def reference_run(worlds):
    """The occupancy run on the local world, for the runs on odd maps to compare with."""
    run = worlds / "reference_run"
    detect(worlds / "local_session", worlds / "local.pcd", run, "--method", "occupancy", "--no-align")
    return run


def _outlier_map(worlds: Path, path: Path, rows: dict[int, list[float]]) -> np.ndarray:
    prior = read_pcd(worlds / "local.pcd", points_dtype=np.float64)
    pts = prior.points.copy()
    for i, xyz in rows.items():
        pts[i] = xyz
    write_pcd64(path, pts, prior.fields)
    return pts


@pytest.mark.parametrize(
    ("rows", "skipped"),
    [
        ({5: [1e9, 0.0, 0.0]}, {"non_finite": 0, "far": 1}),  # one absurd point
        ({5: [1e9, 0.0, 0.0], 6: [-1e9, 1e9, 0.0]}, {"non_finite": 0, "far": 2}),  # two far apart
        ({5: [np.nan, 0.0, 0.0], 7: [np.inf, 1.0, 2.0], 9: [0.0, -np.inf, 0.0]}, {"non_finite": 3, "far": 0}),
    ],
    ids=["one-far", "two-far", "non-finite"],
)
def test_absurd_map_points_are_skipped_and_counted(worlds, reference_run, tmp_path, rows, skipped):
    pts = _outlier_map(worlds, tmp_path / "odd.pcd", rows)
    run = tmp_path / "run"
    t0 = time.perf_counter()
    detect(
        worlds / "local_session",
        tmp_path / "odd.pcd",
        run,
        "--method",
        "occupancy",
        "--no-align",
        limit_memory=True,
    )
    assert time.perf_counter() - t0 < 60  # seconds, not the minutes of a grid over the span
    info = json.loads((run / "run.json").read_text())
    assert info["skipped_map_points"] == skipped
    assert info["local_origin"] == [0.0, 0.0, 0.0]  # a few odd points do not move the origin
    labels = read_pcd(run / "map_labels.pcd", points_dtype=np.float64)
    odd = np.array(sorted(rows))
    np.testing.assert_array_equal(labels.points, pts)  # every point kept in place and order
    assert (labels.fields["change"][odd] == 0).all()  # never observed: kept
    ref_labels = read_pcd(reference_run / "map_labels.pcd").fields["change"]
    others = np.setdiff1d(np.arange(len(pts)), odd)
    # the other points were judged on their own: the run is the reference run but for the odd rows
    # (a removed one among them can only make its neighbours' voxels emptier)
    assert np.count_nonzero(labels.fields["change"][others] != ref_labels[others]) <= 2
    assert sum(int((x == 1).sum()) for x in scan_changes(run)) > 0


def test_poses_far_from_the_map_are_refused_with_one_line(worlds, tmp_path):
    proc = detect(
        worlds / "geo_session",
        worlds / "local.pcd",
        tmp_path / "run",
        "--method",
        "occupancy",
        "--no-align",
        check=False,
    )
    assert proc.returncode == 2
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("chamelion: error:"), proc.stderr
    assert "skipped" in lines[0] and "100 km" in lines[0]
    assert not (tmp_path / "run").exists()


def test_a_georeferenced_session_builds_and_detects_as_the_local_one(small_scenario, tmp_path):
    """build-map on session A with moved poses, then detect on session B against that map and its
    free space: the same map (moved), the same free space, the same labels."""
    sim = small_scenario
    for name in ("poses_a.tum", "poses_b.tum"):
        shift_tum(sim / name, tmp_path / f"local_{name}", np.zeros(3))
        shift_tum(sim / name, tmp_path / f"geo_{name}", OFFSET)
    for frame in ("local", "geo"):
        _cli(
            "build-map", str(sim / "session_a"), "--poses", str(tmp_path / f"{frame}_poses_a.tum"),
            "-o", str(tmp_path / f"{frame}.pcd"), "--max-scans", "6", "--quiet",
        )  # fmt: skip
    assert read_pcd_header(tmp_path / "geo.pcd").sizes[:3] == [8, 8, 8]
    a = read_pcd(tmp_path / "local.pcd")
    b = read_pcd(tmp_path / "geo.pcd", points_dtype=np.float64)
    assert a.num_points == b.num_points > 1000
    np.testing.assert_array_equal(a.fields["observations"], b.fields["observations"])
    # the poses' last decimal rounds differently at 5e6 m: a centroid may move by a float32 ulp
    np.testing.assert_allclose((b.points - OFFSET).astype(np.float32), a.points, rtol=0, atol=2e-6)
    from chamelion_cli.mapping.free_space import read_free_space

    fa, fb = read_free_space(tmp_path / "local.free.npz"), read_free_space(tmp_path / "geo.free.npz")
    assert fa.origin == (0.0, 0.0, 0.0) and fb.origin == tuple(OFFSET.tolist())
    np.testing.assert_array_equal(fa.keys, fb.keys)

    runs = {}
    for frame in ("local", "geo"):
        runs[frame] = tmp_path / f"run_{frame}"
        detect(
            sim / "session_b", tmp_path / f"{frame}.pcd", runs[frame], "--method", "occupancy",
            "--poses", str(tmp_path / f"{frame}_poses_b.tum"),
        )  # fmt: skip
    info = {f: json.loads((r / "run.json").read_text()) for f, r in runs.items()}
    assert info["geo"]["summary"]["free_space"] is not None  # gated with the moved free space
    assert info["geo"]["summary"]["num_pc_unseen"] == info["local"]["summary"]["num_pc_unseen"] > 0
    changed = sum(
        int(np.count_nonzero(x != y))
        for x, y in zip(scan_changes(runs["local"]), scan_changes(runs["geo"]), strict=True)
    )
    assert changed <= 5  # points on a voxel boundary may fall either way
    la = read_pcd(runs["local"] / "map_labels.pcd").fields["change"]
    lb = read_pcd(runs["geo"] / "map_labels.pcd").fields["change"]
    assert np.count_nonzero(la != lb) <= 5


def test_align_places_a_session_in_a_georeferenced_map(small_scenario, tmp_path):
    sim = small_scenario
    prior = read_pcd(sim / "prior_map.pcd", points_dtype=np.float64)
    write_pcd64(tmp_path / "local.pcd", prior.points)
    write_pcd64(tmp_path / "geo.pcd", prior.points + OFFSET)
    poses = {}
    for frame in ("local", "geo"):
        out = tmp_path / f"{frame}.tum"
        _cli("align", str(sim / "session_b"), "--map", str(tmp_path / f"{frame}.pcd"), "-o", str(out),
             "--max-scans", "4", "--quiet")  # fmt: skip
        rows = [line.split() for line in out.read_text().splitlines() if not line.startswith("#")]
        poses[frame] = np.array([[float(v) for v in r[1:4]] for r in rows])
    assert len(poses["local"]) == 4
    # written in the map's frame, and where the local run puts them (to the TUM file's 6 decimals)
    np.testing.assert_allclose(poses["geo"] - OFFSET, poses["local"], rtol=0, atol=2e-6)


def test_build_map_voxel_keys_that_cannot_reach_the_points_fail_in_one_line(small_scenario, tmp_path):
    proc = _cli(
        "build-map", str(small_scenario / "session_a"), "-o", str(tmp_path / "m.pcd"),
        "--voxel", "0.00001", "--max-scans", "1", "--quiet", check=False,
    )  # fmt: skip
    assert proc.returncode == 2
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("chamelion: error:") and "--voxel" in lines[0], proc.stderr
    assert not (tmp_path / "m.pcd").exists()
