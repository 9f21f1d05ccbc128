"""`chamelion score` refuses what it cannot score, in one line with exit 2, and writes nothing.

A run of another session (no scan stamp in common), change codes outside the data contract and a
`p_removed` that is no probability would otherwise be scored as if they were a poor run. Each case
runs the CLI as a child process on a run written the way any tool may write one.
"""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pytest

from chamelion_cli.io.bagwriter import BagWriter
from chamelion_cli.io.pcd import write_pcd

CLI = [sys.executable, "-c", "from chamelion_cli.cli import main; main()"]
T0 = 2_000_000_000
DT = 100_000_000


def _session(path, stamps, rng):
    scans = []
    with BagWriter(path) as bw:
        for stamp in stamps:
            pts = rng.uniform(-10, 10, (200, 3)).astype(np.float32)
            label = rng.choice(np.array([0, 0, 1, 251], dtype=np.uint8), len(pts))
            bw.write_pointcloud2(
                "/velodyne", stamp, "velo", {"x": pts[:, 0], "y": pts[:, 1], "z": pts[:, 2], "label": label}
            )
            bw.write_odometry("/odom", stamp, "map", "velo", np.eye(4))
            scans.append((stamp, pts, label))
    return scans


@pytest.fixture()
def world(tmp_path):
    """Session A (4 scans), session B (4 scans at other stamps) and a ground-truth map."""
    rng = np.random.default_rng(3)
    a = _session(tmp_path / "session_a", [T0 + i * DT for i in range(4)], rng)
    _session(tmp_path / "session_b", [T0 + 10 * DT + i * DT for i in range(4)], rng)
    mpts = rng.uniform(-10, 10, (150, 3)).astype(np.float32)
    write_pcd(tmp_path / "prior.pcd", mpts, {"label": rng.choice(np.array([0, 2], np.uint8), len(mpts))})
    return tmp_path, a, mpts


def _run_dir(root, scans, mpts, scan_change=None, map_fields=None, name="run"):
    """A run as another tool writes it: annotated scans (``scan_change(label)``) and map_labels.pcd."""
    rd = root / name
    rd.mkdir()
    with BagWriter(rd / "bag") as bw:
        for stamp, pts, label in scans:
            change = (
                np.where(label == 1, 1, 0).astype(np.uint8) if scan_change is None else scan_change(label)
            )
            bw.write_pointcloud2(
                "/annotated",
                stamp,
                "velo",
                {"x": pts[:, 0], "y": pts[:, 1], "z": pts[:, 2], "change": change},
            )
    fields = {"change": np.zeros(len(mpts), np.uint8), "p_removed": np.full(len(mpts), 0.3, np.float32)}
    write_pcd(rd / "map_labels.pcd", mpts, fields | (map_fields or {}))
    return rd


def _score(root, rd, session="session_a"):
    args = [
        "score",
        str(rd),
        "--session",
        str(root / session),
        "--map",
        str(root / "prior.pcd"),
        "--no-plots",
    ]
    return subprocess.run([*CLI, *args], capture_output=True, text=True, timeout=120)


def _refused(r, rd, *why):
    lines = r.stderr.strip().splitlines()
    assert r.returncode == 2 and len(lines) == 1, r.stderr
    assert lines[0].startswith("chamelion: error: ")
    for w in why:
        assert w in lines[0], lines[0]
    assert "PR" not in r.stdout and not (rd / "score.json").exists()


def test_a_good_run_scores(world):
    root, a, mpts = world
    rd = _run_dir(root, a, mpts)
    r = _score(root, rd)
    assert r.returncode == 0, r.stderr
    s = json.loads((rd / "score.json").read_text())
    assert s["scan"]["iou"] == 1.0 and s["missing_frames"] == 0 and s["extra_frames"] == 0


def test_a_run_of_another_session_is_refused(world):
    root, a, mpts = world
    rd = _run_dir(root, a, mpts)
    r = _score(root, rd, session="session_b")
    _refused(r, rd, "none of its 4 annotated scans", "(2.000 .. 2.300 s)", "4 scans, 3.000 .. 3.300 s")
    # a run without annotated scans is refused too
    empty = _run_dir(root, [], mpts, name="empty")
    _refused(_score(root, empty), empty, "not a detect run")


def test_a_run_that_shares_some_stamps_scores_with_missing_and_extra_frames(world):
    root, a, mpts = world
    # the first two scans of A, one prediction at a stamp A does not have between them, and one after
    shifted = [a[0], (a[0][0] + DT // 2, a[0][1], a[0][2]), a[1], (a[3][0] + DT, a[3][1], a[3][2])]
    rd = _run_dir(root, shifted, mpts)
    r = _score(root, rd)
    assert r.returncode == 0, r.stderr
    s = json.loads((rd / "score.json").read_text())
    assert s["missing_frames"] == 2 and s["extra_frames"] == 2


@pytest.mark.parametrize("code", [2, 77])
def test_scan_change_codes_outside_the_contract_are_refused(world, code):
    root, a, mpts = world
    rd = _run_dir(root, a, mpts, scan_change=lambda lab: np.where(lab == 1, code, 0).astype(np.uint8))
    _refused(
        _score(root, rd), rd, "the prediction for scan 0", f"change code outside the data contract ({code}"
    )


def test_unknown_255_in_scans_and_maps_is_within_the_contract(world):
    root, a, mpts = world
    rd = _run_dir(
        root,
        a,
        mpts,
        scan_change=lambda lab: np.where(lab == 1, 1, 255).astype(np.uint8),
        map_fields={"change": np.full(len(mpts), 255, np.uint8)},
    )
    r = _score(root, rd)
    assert r.returncode == 0, r.stderr
    assert json.loads((rd / "score.json").read_text())["map"]["rr"] == 0.0  # not judged = kept


@pytest.mark.parametrize("code", [1, 77])
def test_map_change_codes_outside_the_contract_are_refused(world, code):
    root, a, mpts = world
    rd = _run_dir(root, a, mpts, map_fields={"change": np.full(len(mpts), code, np.uint8)})
    _refused(_score(root, rd), rd, "map_labels.pcd: `change`: 150 points", f"the data contract ({code};")


@pytest.mark.parametrize("bad", [1.5, -0.1, float("nan")])
def test_p_removed_outside_0_1_is_refused(world, bad):
    root, a, mpts = world
    p = np.full(len(mpts), 0.4, np.float32)
    p[7] = bad
    rd = _run_dir(root, a, mpts, map_fields={"p_removed": p})
    _refused(_score(root, rd), rd, "map_labels.pcd: `p_removed`", "1 values outside [0, 1]")
