"""`chamelion score` on a run written by some other tool that follows only the data contract."""

from __future__ import annotations

import json

import numpy as np
import pytest

from chamelion_cli.cli import run
from chamelion_cli.io.bagwriter import BagWriter
from chamelion_cli.io.pcd import write_pcd


@pytest.fixture()
def world(tmp_path):
    rng = np.random.default_rng(5)
    scans = []
    with BagWriter(tmp_path / "session") as bw:
        for i in range(4):
            pts = rng.uniform(-10, 10, (500, 3)).astype(np.float32)
            label = rng.choice(np.array([0, 0, 0, 1, 251], dtype=np.uint8), 500)
            stamp = 2_000_000_000 + i * 100_000_000
            bw.write_pointcloud2(
                "/velodyne", stamp, "velo", {"x": pts[:, 0], "y": pts[:, 1], "z": pts[:, 2], "label": label}
            )
            bw.write_odometry("/odom", stamp, "map", "velo", np.eye(4))
            scans.append((stamp, pts, label))
    mpts = rng.uniform(-10, 10, (300, 3)).astype(np.float32)
    mlab = rng.choice(np.array([0, 0, 2, 251], dtype=np.uint8), 300)
    write_pcd(tmp_path / "prior.pcd", mpts, {"label": mlab})
    return tmp_path, scans, mpts, mlab


def _other_tool_run(root, scans, mpts, change_of):
    """Another tool's layout: its own bag name and topic names, a map topic too, map_labels.pcd."""
    rd = root / "their_run"
    rd.mkdir()
    with BagWriter(rd / "output_bag") as bw:
        for stamp, pts, label in scans:
            f = {"x": pts[:, 0], "y": pts[:, 1], "z": pts[:, 2], "change": change_of(label)}
            bw.write_pointcloud2("/their/annotated", stamp, "velo", f)
        m = {"x": mpts[:, 0], "y": mpts[:, 1], "z": mpts[:, 2], "change": np.zeros(len(mpts), np.uint8)}
        bw.write_pointcloud2("/their/map", scans[-1][0], "map", m)
    return rd


def test_perfect_foreign_run_scores_one(world, capsys):
    root, scans, mpts, mlab = world
    rd = _other_tool_run(root, scans, mpts, lambda lab: np.where(lab == 1, 1, 0).astype(np.uint8))
    write_pcd(rd / "map_labels.pcd", mpts, {"change": np.where(mlab == 2, 2, 0).astype(np.uint8)})
    assert run(["score", str(rd), "--session", str(root / "session"), "--map", str(root / "prior.pcd")]) == 0
    s = json.loads((rd / "score.json").read_text())
    assert s["method"] == "their_run"  # no run.json: named after the directory
    assert s["scan"]["iou"] == 1.0 and s["scan"]["fc"] == 0 and s["scan"]["fs"] == 0
    n1 = sum(int(np.count_nonzero(lab == 1)) for _, _, lab in scans)
    n251 = sum(int(np.count_nonzero(lab == 251)) for _, _, lab in scans)
    assert s["scan"]["tc"] == n1 and s["scan"]["ignored"] == n251
    assert s["map"]["pr"] == 1.0 and s["map"]["rr"] == 1.0
    assert s["map"]["ignored"] == int(np.count_nonzero(mlab == 251))
    assert s["timings"] == {}  # nothing to say about a foreign run's speed


def test_foreign_run_with_wrong_point_count_is_rejected(world, capsys):
    root, scans, mpts, _mlab = world
    bad = [(st, p[:-1], lab[:-1]) for st, p, lab in scans]
    rd = _other_tool_run(root, bad, mpts, lambda lab: np.zeros(len(lab), np.uint8))
    write_pcd(rd / "map_labels.pcd", mpts, {"change": np.zeros(len(mpts), np.uint8)})
    assert run(["score", str(rd), "--session", str(root / "session"), "--map", str(root / "prior.pcd")]) == 2
    assert "exactly the input points" in capsys.readouterr().err


def test_missing_predictions_count_as_static(world):
    root, scans, mpts, _mlab = world
    rd = _other_tool_run(root, scans[:2], mpts, lambda lab: np.where(lab == 1, 1, 0).astype(np.uint8))
    write_pcd(rd / "map_labels.pcd", mpts, {"change": np.zeros(len(mpts), np.uint8)})
    assert (
        run(
            [
                "score",
                str(rd),
                "--session",
                str(root / "session"),
                "--map",
                str(root / "prior.pcd"),
                "--no-plots",
            ]
        )
        == 0
    )
    s = json.loads((rd / "score.json").read_text())
    assert s["missing_frames"] == 2
    missed = sum(int(np.count_nonzero(lab == 1)) for _, _, lab in scans[2:])
    assert s["scan"]["fs"] == missed
    assert s["map"]["rr"] == 0.0 and s["map"]["pr"] == 1.0
    assert not (rd / "map_bev.png").exists()
