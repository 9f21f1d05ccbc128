"""`chamelion score SITE --truth SCENARIO`: a hand-made site and scenario with hand-computed counts, and
the one-line refusals."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest

from chamelion_cli.cli import run
from chamelion_cli.io.bagwriter import BagWriter
from chamelion_cli.io.pcd import write_pcd
from chamelion_cli.score.chain import map_tolerance, score_chain

T0 = 1_700_000_000_000_000_000
STEP = 100_000_000


def _bag(path: Path, topic: str, scans: list[dict[str, np.ndarray]]) -> None:
    with BagWriter(path) as bag:
        for k, fields in enumerate(scans):
            bag.write_pointcloud2(topic, T0 + k * STEP, "lidar", fields)
            bag.write_tf(T0 + k * STEP, [("map", "lidar", np.eye(4))])


def _xyz(n: int, x0: float = 0.0) -> dict[str, np.ndarray]:
    pts = np.c_[np.arange(n) + x0 + 1.0, np.full(n, 2.0), np.zeros(n)].astype(np.float32)
    return {"x": pts[:, 0], "y": pts[:, 1], "z": pts[:, 2]}


def _pcd(path: Path, pts: list[tuple[float, float, float]], **fields: np.ndarray) -> None:
    write_pcd(path, np.asarray(pts, np.float64), fields)


# session 2's two scans: ground-truth labels and the run's change codes
LABELS = [np.array([0, 0, 1, 1, 251, 251], np.uint8), np.array([0, 0, 0, 251], np.uint8)]
CHANGE = [np.array([0, 1, 1, 0, 251, 0], np.uint8), np.array([251, 0, 0, 251], np.uint8)]
WORLD_1 = [(0.0, 0, 0), (1.0, 0, 0), (2.0, 0, 0), (3.0, 0, 0), (4.0, 0, 0)]
WORLD_2 = [(0.0, 0, 0), (1.0, 0, 0), (5.0, 0, 0)]


@pytest.fixture
def chain(tmp_path: Path) -> tuple[Path, Path]:
    """A two-session chain small enough to count by hand: (site, truth)."""
    truth, site = tmp_path / "truth", tmp_path / "site"
    truth.mkdir()
    site.mkdir()
    sessions = [{"index": k, "bag": f"session_{k}", "world": f"world_{k}.pcd"} for k in (1, 2)]
    (truth / "scenario.json").write_text(json.dumps({"voxel_m": 0.1, "sessions": sessions}))
    _bag(truth / "session_2", "/lidar/points", [{**_xyz(len(lab)), "label": lab} for lab in LABELS])
    _pcd(truth / "world_1.pcd", WORLD_1, label=np.array([0, 0, 0, 2, 2], np.uint8), seen=np.ones(5, np.uint8))
    _pcd(truth / "world_2.pcd", WORLD_2, label=np.zeros(3, np.uint8), seen=np.array([1, 0, 1], np.uint8))

    entries = [{"index": 1, "status": "done"}, {"index": 2, "status": "done"}]
    (site / "site.json").write_text(
        json.dumps({"format": "chamelion-site", "version": 1, "sessions": entries})
    )
    run = site / "session_2"
    run.mkdir()
    (run / "run.json").write_text(json.dumps({"method": "hand"}))
    _bag(run / "bag", "/chamelion/scans", [{**_xyz(len(c)), "change": c} for c in CHANGE])
    _pcd(run / "map_labels.pcd", WORLD_1, change=np.array([0, 2, 0, 2, 0], np.uint8))
    # map_1: on the surface, 0.3 m off it, far away; map_2: on, on, 0.2 m off
    _pcd(site / "map_1.pcd", [(0.0, 0, 0.05), (1.0, 0, 0.3), (10.0, 0, 0)])
    _pcd(site / "map_2.pcd", [(0.0, 0, 0), (1.0, 0, 0), (5.0, 0, 0.2)])
    return site, truth


def test_chain_counts_by_hand(chain: tuple[Path, Path]) -> None:
    site, truth = chain
    assert 0.2 > map_tolerance(0.1) > 0.05  # 0.3 and 0.2 m off are off, 0.05 m is on
    score = score_chain(site, truth)
    s1, s2 = score.sessions
    assert (s1.run, s1.high_dynamic) == (None, None)  # session 1 has no run
    a1 = s1.map_accuracy
    assert (a1.map_points, a1.on_surface, a1.seen, a1.covered) == (3, 1, 5, 1)
    a2 = s2.map_accuracy
    assert (a2.map_points, a2.on_surface, a2.seen, a2.covered) == (3, 2, 2, 1)
    assert s2.run is not None and s2.high_dynamic is not None
    sc = s2.run.scan
    assert (sc.tc, sc.fc, sc.fs) == (1, 1, 1) and math.isclose(sc.iou, 1 / 3)
    m = s2.run.map
    assert (m.kept_static, m.removed_static, m.removed_nc, m.kept_nc) == (2, 1, 1, 1)
    hd = s2.high_dynamic
    assert (hd.tp, hd.fp, hd.fn, hd.static, hd.static_flagged) == (2, 1, 1, 5, 1)
    assert math.isclose(hd.recall, 2 / 3) and math.isclose(hd.precision, 2 / 3)


def test_objects_added_before_flagged_new_again(chain: tuple[Path, Path]) -> None:
    """Session 3 sees object 7, which session 2 added: its static points called new again are counted."""
    site, truth = chain
    data = json.loads((truth / "scenario.json").read_text())
    data["sessions"].append({"index": 3, "bag": "session_3", "world": "world_3.pcd", "poses": "poses_3.tum"})
    data["objects"] = [{"id": 7, "category": "object", "sessions": [2, 3]}, {"id": 8, "category": "object"}]
    (truth / "scenario.json").write_text(json.dumps(data))
    labels, change = np.array([0, 0, 0, 251], np.uint8), np.array([1, 0, 1, 251], np.uint8)
    _bag(truth / "session_3", "/lidar/points", [{**_xyz(4), "label": labels}])
    (truth / "poses_3.tum").write_text(f"{T0 // 10**9}.000000000 0 0 0 0 0 0 1\n")
    # the scan's points are (1, 2, 0) .. (4, 2, 0): the first two on object 7, the others on the ground
    world_3 = [(1.0, 2, 0), (2.0, 2, 0), (3.0, 2, 0), (4.0, 2, 0)]
    _pcd(truth / "world_3.pcd", world_3, label=np.zeros(4, np.uint8), seen=np.ones(4, np.uint8),
         instance=np.array([7, 7, 0, 0], np.int32))  # fmt: skip
    run3 = site / "session_3"
    run3.mkdir()
    (run3 / "run.json").write_text(json.dumps({"method": "hand"}))
    _bag(run3 / "bag", "/chamelion/scans", [{**_xyz(4), "change": change}])
    _pcd(run3 / "map_labels.pcd", WORLD_2, change=np.zeros(3, np.uint8))
    _pcd(site / "map_3.pcd", world_3)
    manifest = json.loads((site / "site.json").read_text())
    manifest["sessions"].append({"index": 3, "status": "done"})
    (site / "site.json").write_text(json.dumps(manifest))
    _, s2, s3 = score_chain(site, truth).sessions
    assert s2.reflagged is None  # session 1 added nothing
    assert s3.reflagged is not None and (s3.reflagged.points, s3.reflagged.flagged) == (2, 1)
    assert s3.high_dynamic is not None and (s3.high_dynamic.tp, s3.high_dynamic.static) == (1, 3)


def test_chain_cli_writes_reports(chain: tuple[Path, Path], capsys: pytest.CaptureFixture[str]) -> None:
    site, truth = chain
    assert run(["score", str(site), "--truth", str(truth)]) == 0, capsys.readouterr().err
    data = json.loads((site / "score.json").read_text())
    assert [s["session"] for s in data["sessions"]] == [1, 2]
    assert data["sessions"][1]["high_dynamic"]["tp"] == 2
    assert math.isclose(data["sessions"][0]["map_accuracy"]["precision"], 1 / 3)
    assert "| 2 | 33.3 % |" in (site / "score.md").read_text()


def test_unfinished_session_is_listed(chain: tuple[Path, Path]) -> None:
    site, truth = chain
    (site / "map_2.pcd").unlink()
    score = score_chain(site, truth)
    assert [s.index for s in score.sessions] == [1]
    assert score.not_scored == [{"session": 2, "missing": ["map_2.pcd"]}]


def test_refusals_are_one_line(
    chain: tuple[Path, Path], tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    site, truth = chain
    two = tmp_path / "two"
    two.mkdir()
    (two / "scenario.json").write_text(json.dumps({"voxel_m": 0.1, "frames": {"a": 1, "b": 1}}))
    nosite = tmp_path / "nosite"
    nosite.mkdir()
    cases = [
        ((str(nosite), "--truth", str(truth)), "is not a chamelion site (no site.json)"),
        ((str(site), "--truth", str(two)), "is a two-session scenario"),
        ((str(site), "--truth", str(nosite)), "is not a chamelion simulate scenario"),
        ((str(site), str(site), "--truth", str(truth)), "--truth scores one site"),
        ((str(site / "session_2"),), "--session and --map are needed"),
    ]
    for args, text in cases:
        code = run(["score", *args])
        err = capsys.readouterr().err
        lines = [ln for ln in err.splitlines() if ln.strip()]
        assert code == 2 and len(lines) == 1, err
        assert lines[0].startswith("chamelion: error:") and text in lines[0], err
    assert not (nosite / "score.json").exists()


@pytest.mark.slow
def test_chain_of_a_simulated_site(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """A site laid out by hand as track does it (build-map, then detect per session), 3 simulated sessions."""
    import shutil

    from chamelion_cli.detect.config import DetectConfig
    from chamelion_cli.detect.pipeline import detect
    from chamelion_cli.mapping.build import build_map
    from chamelion_cli.score.compare import score_run
    from chamelion_cli.sim.chain_writer import simulate_chain

    truth, site = tmp_path / "truth", tmp_path / "site"
    summary = simulate_chain(truth, 3, frames=6, seed=201)
    site.mkdir()
    build_map(truth / "session_1", site / "map_1.pcd")
    for k in (2, 3):
        detect(
            truth / f"session_{k}",
            site / f"map_{k - 1}.pcd",
            site / f"session_{k}",
            DetectConfig(method="visibility"),
        )
        shutil.copy(site / f"session_{k}" / "map_updated.pcd", site / f"map_{k}.pcd")
    entries = [{"index": k, "status": "done"} for k in (1, 2, 3)]
    (site / "site.json").write_text(
        json.dumps({"format": "chamelion-site", "version": 1, "sessions": entries})
    )
    assert run(["score", str(site), "--truth", str(truth)]) == 0, capsys.readouterr().err
    data = json.loads((site / "score.json").read_text())
    s1, s2, s3 = data["sessions"]
    # build-map's map of session 1 is session 1's true world, within the tolerance
    assert s1["map_accuracy"]["precision"] > 0.95 and s1["map_accuracy"]["recall"] > 0.95
    for k, s in ((2, s2), (3, s3)):
        labels = summary["sessions"][k - 1]["labels"]
        hd = s["high_dynamic"]
        # the truth side counts exactly what the simulator labelled
        assert hd["tp"] + hd["fn"] == labels["251"] and hd["static"] == labels["0"]
        direct = score_run(
            site / f"session_{k}", truth / f"session_{k}", truth / f"world_{k - 1}.pcd", keep_bev=False
        )
        assert s["scan"]["tc"] == direct.scan.tc and s["map"]["removed_nc"] == direct.map.removed_nc
        assert s["scan"]["iou"] > 0.3 and s["map_accuracy"]["precision"] > 0.9
