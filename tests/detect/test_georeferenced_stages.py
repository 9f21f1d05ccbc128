"""Georeferenced inputs beyond detect and build-map: tune, score and augment in a local frame, through
the CLI; the free space checked against the very map bytes read; an absurd --max-range refused.

The georeferenced case is the small simulated scenario moved by a UTM-like offset: its maps written
as float64 PCDs, its sessions' odometry moved by the same offset, its free space with that origin
(what build-map writes for such a map). float32 spaces numbers near 5·10^6 m half a metre apart, so
any stage that reads the map as float32 scores, tunes or composes on a map rounded to decimetres.
"""

from __future__ import annotations

import json
import shutil
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from chamelion_cli.cli import run
from chamelion_cli.io.bagwriter import BagWriter
from chamelion_cli.io.pcd import read_pcd, read_pcd_hashed, write_pcd
from chamelion_cli.io.runbag import read_run_scans
from chamelion_cli.io.session import open_session
from chamelion_cli.mapping.free_space import free_space_path, map_sha256, read_free_space, write_free_space

OFFSET = np.array([500_000.0, 5_000_000.0, 100.0])  # UTM-like easting, northing and height
# Decision values of the replay and the run (not the fallbacks, so neither can pass by defaults).
VALUES = {"tau_scan": 0.9, "tau_change": 0.3, "tau_map": 0.3, "obs_min": 0.3, "obs_max": 0.9}
FLAGS = [f"--{k.replace('_', '-')}={v}" for k, v in VALUES.items()] + ["--fuse-scan=0", "--fuse-map=0"]


def shift_map(src: Path, dst: Path, shift: np.ndarray) -> None:
    """``src`` moved by ``shift``, every field kept, as a float64 PCD (what georeferenced maps are)."""
    prior = read_pcd(src, points_dtype=np.float64)
    write_pcd(dst, prior.points + shift, prior.fields, xyz_dtype=np.float64)


def shift_session(src: Path, dst: Path, shift: np.ndarray) -> None:
    """A session's scans (every field) as a bag with odometry poses moved by ``shift``."""
    with BagWriter(dst) as bw:
        for s in open_session(src):
            pts = s.points
            bw.write_pointcloud2(
                "/lidar", s.stamp_ns, s.frame_id, {"x": pts[:, 0], "y": pts[:, 1], "z": pts[:, 2], **s.fields}
            )
            pose = np.array(s.pose, dtype=np.float64)
            pose[:3, 3] += shift
            bw.write_odometry("/odom", s.stamp_ns, "map", s.frame_id, pose)


def cli(*args: str) -> None:
    assert run([*args]) == 0


@pytest.fixture(scope="module")
def geo(small_scenario: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The small scenario moved by OFFSET: sessions, ground-truth map, free space."""
    root = tmp_path_factory.mktemp("geo") / "scenario"
    root.mkdir()
    for name in ("session_a", "session_b"):
        shift_session(small_scenario / name, root / name, OFFSET)
    shift_map(small_scenario / "prior_map.pcd", root / "prior_map.pcd", OFFSET)
    free = read_free_space(free_space_path(small_scenario / "prior_map.pcd"))
    moved = replace(free, origin=(float(OFFSET[0]), float(OFFSET[1]), float(OFFSET[2])))
    write_free_space(free_space_path(root / "prior_map.pcd"), moved, map_sha256(root / "prior_map.pcd"))
    return root


def _replay_and_run(
    scenario: Path, out: Path
) -> tuple[list[np.ndarray], np.ndarray, list[np.ndarray], np.ndarray]:
    """tune's replay at VALUES (recorded once, as `chamelion tune` does), and `chamelion detect`'s
    labels at the same values: per scan and for the map, each."""
    from chamelion_cli.detect.config import DetectConfig
    from chamelion_cli.detect.tune import record, replay_labels, setting

    base = DetectConfig(method="occupancy", fuse_scan=0.0, fuse_map=0.0)
    changes, map_labels = replay_labels(record(scenario, base, fusion=False), setting(base, **VALUES))
    cli("detect", str(scenario / "session_b"), "--map", str(scenario / "prior_map.pcd"), "-o", str(out),
        "--method", "occupancy", "--no-align", "--quiet", *FLAGS)  # fmt: skip
    written = [change for _, _, change in read_run_scans(out)]
    return changes, map_labels, written, read_pcd(out / "map_labels.pcd").fields["change"]


@pytest.mark.slow
def test_tune_replays_on_a_georeferenced_scenario_what_detect_writes(small_scenario, geo, tmp_path):
    changes, map_labels, written, map_written = _replay_and_run(geo, tmp_path / "geo")
    info = json.loads((tmp_path / "geo" / "run.json").read_text())
    assert info["local_origin"] == OFFSET.tolist() and info["summary"]["free_space"] is not None
    assert len(written) == len(changes) == 20
    for got, want in zip(written, changes, strict=True):
        judged = got != 251  # detect's flag of moving things, which the replay leaves to detect
        np.testing.assert_array_equal(got[judged], want[judged])
    assert sum(int((c == 1).sum()) for c in changes) > 0 and (map_labels == 2).any()  # not an empty answer
    # the same as on the unmoved scenario: the replay's labels, and where detect's map differs from
    # the replay (the flag of moving things keeps their points out of detect's map evidence)
    local_changes, local_map, _, local_written = _replay_and_run(small_scenario, tmp_path / "local")
    assert sum(int(np.count_nonzero(a != b)) for a, b in zip(changes, local_changes, strict=True)) <= 5
    assert np.count_nonzero(map_labels != local_map) <= 5
    assert np.count_nonzero((map_written != map_labels) != (local_written != local_map)) <= 5


@pytest.mark.slow
def test_score_of_a_georeferenced_run_is_the_local_runs(small_scenario, geo, tmp_path):
    """A run on another map than the ground truth's (as on a built map): its map points take their
    labels from the ground truth by nearest neighbour within 0.2 m, in the georeferenced frame too."""
    sim = small_scenario
    prior = read_pcd(sim / "prior_map.pcd")
    rng = np.random.default_rng(0)
    other = prior.points[::2] + rng.uniform(-0.05, 0.05, (len(prior.points[::2]), 3)).astype(np.float32)
    write_pcd(tmp_path / "other.pcd", other)
    local = tmp_path / "local"
    cli("detect", str(sim / "session_b"), "--map", str(tmp_path / "other.pcd"), "-o", str(local),
        "--method", "occupancy", "--no-align", "--quiet")  # fmt: skip
    # the same run as a georeferenced one writes it: map labels in the map's frame, float64
    moved = tmp_path / "geo"
    shutil.copytree(local, moved)
    shift_map(local / "map_labels.pcd", moved / "map_labels.pcd", OFFSET)
    cli(
        "score",
        str(local),
        "--session",
        str(sim / "session_b"),
        "--map",
        str(sim / "prior_map.pcd"),
        "--no-plots",
    )
    cli(
        "score",
        str(moved),
        "--session",
        str(geo / "session_b"),
        "--map",
        str(geo / "prior_map.pcd"),
        "--no-plots",
    )
    a, b = (json.loads((r / "score.json").read_text()) for r in (local, moved))
    assert "carried" in a["map_ground_truth"]  # the label transfer ran
    assert a["map"]["f1"] > 0 and a["scan"]["iou"] > 0
    assert b["map"] == a["map"] and b["scan"] == a["scan"] and b["frames"] == a["frames"]


@pytest.fixture(scope="module")
def mapped(small_scenario: Path, geo: Path, tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    """build-map's map and object database of session A, and both moved by OFFSET."""
    from chamelion_cli.mapping.object_db import load_object_db, write_object_db

    root = tmp_path_factory.mktemp("geo_aug")
    cli("build-map", str(small_scenario / "session_a"), "-o", str(root / "prior.pcd"), "--objects",
        str(root / "objects"), "--object-min-points", "200", "--object-max-side", "4", "--max-scans", "12",
        "-q")  # fmt: skip
    shift_map(root / "prior.pcd", root / "geo.pcd", OFFSET)
    db = load_object_db(root / "objects")
    write_object_db(root / "geo_objects", [replace(r, base=np.asarray(r.base) + OFFSET) for r in db])
    return {"root": root, "local_session": small_scenario / "session_a", "geo_session": geo / "session_a"}


@pytest.mark.slow
def test_augment_on_a_georeferenced_session_gives_the_local_samples(mapped):
    from chamelion_cli.augment.dataset import TrainingSet

    root = mapped["root"]
    for frame, prior, objects in (("local", "prior.pcd", "objects"), ("geo", "geo.pcd", "geo_objects")):
        cli("augment", str(mapped[f"{frame}_session"]), "--map", str(root / prior), "--objects",
            str(root / objects), "-o", str(root / f"set_{frame}"), "-n", "6", "--seed", "5")  # fmt: skip
    a, b = TrainingSet(root / "set_local"), TrainingSet(root / "set_geo")
    assert a.manifest["local_origin"] == [0.0, 0.0, 0.0] and b.manifest["local_origin"] == OFFSET.tolist()
    assert a.manifest["counts"] == b.manifest["counts"] and a.manifest["counts"]["pc_objects"] > 0
    # the set is written in the local frame: the same numbers, up to float64's rounding at 5e6 m
    # (1e-9 m) of the poses and of the map's points that lie within micrometres of a zero
    np.testing.assert_allclose(a.map_points, b.map_points, rtol=0, atol=1e-6)
    for i in range(len(a)):
        sa, sb = a[i], b[i]
        np.testing.assert_array_equal(sa.scan_points, sb.scan_points)
        np.testing.assert_array_equal(sa.scan_labels, sb.scan_labels)
        np.testing.assert_allclose(sa.pose, sb.pose, rtol=0, atol=1e-6)
        np.testing.assert_allclose(sa.nc_points, sb.nc_points, rtol=0, atol=1e-4)
    ea, eb = a.manifest["samples"], b.manifest["samples"]
    assert [[o["kind"], o["id"]] for e in ea for o in e["objects"]] == [
        [o["kind"], o["id"]] for e in eb for o in e["objects"]
    ]


def test_detect_checks_the_free_space_against_the_map_bytes_it_read(
    small_scenario, tmp_path, monkeypatch, capsys
):
    """The map is swapped for the free space's own map right after detect read it: the check must be
    on the bytes parsed (another map's), not on the file as it is when hashed."""
    import chamelion_cli.io.pcd as pcd

    sim = small_scenario
    prior = tmp_path / "prior.pcd"
    shutil.copy(sim / "prior_map.pcd", prior)
    shutil.copy(free_space_path(sim / "prior_map.pcd"), free_space_path(prior))
    original = prior.read_bytes()  # the map its free space names
    cloud = read_pcd(prior)
    moved = cloud.points.copy()
    moved[0] += 1.0  # another map: one point a metre away
    write_pcd(prior, moved, cloud.fields)
    read_file = pcd._read_file

    def read_then_swap(path: Path) -> bytes:
        data = read_file(path)
        if Path(path) == prior:
            prior.write_bytes(original)  # the file now matches the free space; what was read does not
        return data

    monkeypatch.setattr(pcd, "_read_file", read_then_swap)
    out = tmp_path / "run"
    code = run(["detect", str(sim / "session_b"), "--map", str(prior), "-o", str(out),
                "--method", "occupancy", "--no-align", "--quiet"])  # fmt: skip
    err = capsys.readouterr().err
    assert code == 2, err
    assert err.startswith("chamelion: error:") and len(err.strip().splitlines()) == 1
    assert "belongs to another map" in err
    assert not out.exists()
    # the digest is that of the very bytes parsed, the same as hashing the file when nothing moves
    monkeypatch.undo()
    _, header, digest = read_pcd_hashed(prior)
    assert digest == map_sha256(prior) and header.points == len(moved)


@pytest.mark.parametrize("value", ["2000.5", "1e9"])
def test_an_absurd_max_range_is_refused_up_front(small_scenario, tmp_path, capsys, value):
    out = tmp_path / "run"
    code = run(["detect", str(small_scenario / "session_b"), "--map", str(small_scenario / "prior_map.pcd"),
                "-o", str(out), "--max-range", value, "--quiet"])  # fmt: skip
    err = capsys.readouterr().err
    assert code == 2
    assert err.startswith("chamelion: error:") and len(err.strip().splitlines()) == 1, err
    assert "max_range" in err and "2000 m" in err
    assert not out.exists()


def test_max_range_bound_is_the_sensor_range():
    from chamelion_cli.detect.config import DetectConfig
    from chamelion_cli.errors import InputError
    from chamelion_cli.geometry.local_frame import MAX_SENSOR_RANGE

    assert DetectConfig(max_range=MAX_SENSOR_RANGE).max_range == MAX_SENSOR_RANGE  # the bound itself is fine
    with pytest.raises(InputError, match="beyond any LiDAR"):
        DetectConfig(max_range=np.nextafter(MAX_SENSOR_RANGE, np.inf))
