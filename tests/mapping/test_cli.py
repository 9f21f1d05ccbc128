"""build-map and score-map through the CLI on a simulated session; bad input exits 2 with one line."""

from __future__ import annotations

import json

import numpy as np
import pytest

from chamelion_cli.cli import run
from chamelion_cli.io.pcd import read_pcd, write_pcd
from chamelion_cli.mapping.object_db import load_object_db


@pytest.fixture(scope="module")
def built(small_scenario, tmp_path_factory):
    out = tmp_path_factory.mktemp("cli")
    args = [
        "build-map", str(small_scenario / "session_a"), "-o", str(out / "prior.pcd"),
        "--objects", str(out / "objects"), "--carry-labels", "--summary-json", str(out / "summary.json"),
        "--object-min-points", "200",
    ]  # fmt: skip
    assert run(args) == 0
    return out


@pytest.mark.slow
def test_build_map_writes_map_summary_and_objects(built, small_scenario, capsys):
    prior = read_pcd(built / "prior.pcd")
    assert {"observations", "label"} <= set(prior.fields)
    assert prior.num_points > 1000
    summary = json.loads((built / "summary.json").read_text())
    assert (built / "summary.json").stat().st_mode & 0o777 == 0o644  # not mkstemp's private 0600
    assert summary["scans"] == 20 and summary["voxels"] == prior.num_points
    assert summary["hd_removal"] == "tracking" and summary["extra"]["ground"] == "travel"
    assert summary["points_in"] >= summary["points_mapped"] > 0
    db = load_object_db(built / "objects")
    index = json.loads((built / "objects" / "index.json").read_text())
    assert index["min_points"] == 200 and len(db) == len(index["objects"])
    for obj in db:
        assert np.all(obj.size <= 2.0 + 1e-6) and obj.points_seen >= 200
        assert abs(float(obj.accumulated[:, 2].min())) < 1e-5  # recentred at its base


@pytest.mark.slow
def test_score_map_cli_reads_raw_truth(built, small_scenario, tmp_path, capsys):
    capsys.readouterr()
    raw = small_scenario / "prior_map_raw.pcd"
    code = run(["score-map", str(built / "prior.pcd"), "--raw", str(raw), "--json", str(tmp_path / "s.json")])
    assert code == 0
    out = capsys.readouterr().out
    assert "SA" in out and "DA" in out
    score = json.loads((tmp_path / "s.json").read_text())
    assert score["unit"] == "voxel" and score["static_total"] > 0 and score["dynamic_total"] > 0
    assert score["sa"] >= 0.97
    assert score["da"] > 0.5  # 20 scans: short tracks; the full numbers are in docs/benchmarks.md
    # The raw map scored against itself keeps everything.
    assert (
        run(["score-map", str(raw), "--raw", str(raw), "--unit", "point", "--json", str(tmp_path / "t.json")])
        == 0
    )
    same = json.loads((tmp_path / "t.json").read_text())
    assert same["sa"] == 1.0 and same["da"] == 0.0


def _one_error_line(capsys) -> str:
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1, err
    assert err[0].startswith("chamelion: error: ")
    return err[0]


def test_bad_inputs_exit_2_with_one_line(small_scenario, tmp_path, capsys):
    session = str(small_scenario / "session_a")
    nopose = tmp_path / "nopose"
    nopose.mkdir()
    for i in range(2):
        np.random.default_rng(i).uniform(-5, 5, (200, 4)).astype(np.float32).tofile(nopose / f"{i:06d}.bin")
    assert run(["build-map", str(nopose), "-o", str(tmp_path / "a.pcd")]) == 2
    assert "no poses" in _one_error_line(capsys)
    (tmp_path / "empty").mkdir()
    assert run(["build-map", str(tmp_path / "empty"), "-o", str(tmp_path / "a.pcd")]) == 2
    _one_error_line(capsys)
    far = tmp_path / "far.tum"
    far.write_text("1.0 0 0 0 0 0 0 1\n2.0 0 0 0 0 0 0 1\n")
    assert run(["build-map", session, "-o", str(tmp_path / "a.pcd"), "--poses", str(far)]) == 2
    assert "have no pose" in _one_error_line(capsys)
    (tmp_path / "afile").write_text("not a folder")
    assert (
        run(["build-map", session, "-o", str(tmp_path / "a.pcd"), "--objects", str(tmp_path / "afile")]) == 2
    )
    assert "not a directory" in _one_error_line(capsys)
    assert run(["build-map", session, "-o", str(tmp_path / "a.pcd"), "--hd-removal", "magic"]) == 2
    assert "--hd-removal" in _one_error_line(capsys)
    assert not (tmp_path / "a.pcd").exists()
    write_pcd(tmp_path / "nolabel.pcd", np.zeros((3, 3), np.float32))
    assert run(["score-map", str(tmp_path / "nolabel.pcd"), "--raw", str(tmp_path / "nolabel.pcd")]) == 2
    assert "label" in _one_error_line(capsys)
    assert run(["score-map", str(tmp_path / "missing.pcd"), "--raw", str(tmp_path / "nolabel.pcd")]) == 2
    assert "not found" in _one_error_line(capsys)


def test_every_and_max_scans_pick_scans(small_scenario, tmp_path):
    args = [
        "build-map",
        str(small_scenario / "session_a"),
        "-o",
        str(tmp_path / "m.pcd"),
        "--hd-removal",
        "none",
    ]
    assert (
        run([*args, "--every", "3", "--max-scans", "4", "--summary-json", str(tmp_path / "s.json"), "-q"])
        == 0
    )
    assert json.loads((tmp_path / "s.json").read_text())["scans"] == 4
    assert run([*args, "-q"]) == 2  # exists, no --force
    assert run([*args, "-q", "--force", "--every", "0"]) == 2
