"""`chamelion detect` with alignment: automatic (noisy poses, another frame, another place), forced, off."""

from __future__ import annotations

import csv
import json

import numpy as np
import pytest

from chamelion_cli.align.hook import ALIGN_COLUMNS
from chamelion_cli.cli import run
from chamelion_cli.geometry.transforms import invert


def _median_error_m(aligned_tum, truth_tum) -> float:
    from chamelion_cli.io.poses import load_pose_file

    aligned, truth = load_pose_file(aligned_tum), load_pose_file(truth_tum)
    d = [invert(truth.at(int(s))) @ p for s, p in zip(aligned.stamps_ns, aligned.poses, strict=True)]
    return float(np.median([np.linalg.norm(x[:3, 3]) for x in d]))


def _frames(run_dir):
    with open(run_dir / "frames.csv") as fh:
        return list(csv.DictReader(fh))


@pytest.mark.slow
def test_detect_aligns_noisy_published_poses_by_itself(small_office_scenario, tmp_path, capsys):
    sc = small_office_scenario  # session B publishes poses with --pose-noise 1
    assert _median_error_m(sc / "poses_b_published.tum", sc / "poses_b.tum") > 0.05
    out = tmp_path / "run"
    # No flag: the fit check finds the published poses off the map and aligns them.
    code = run(["detect", str(sc / "session_b"), "--map", str(sc / "prior_map.pcd"), "-o", str(out)])
    err = capsys.readouterr().err
    assert code == 0, err
    assert "aligning the session to the prior map: the session's poses are" in err
    rows = _frames(out)
    assert len(rows) == 20
    assert set(ALIGN_COLUMNS) <= set(rows[0])
    assert all(float(r["align_fitness"]) > 0.5 and r["align_fallback"] == "0" for r in rows)
    info = json.loads((out / "run.json").read_text())
    assert info["alignment"]["scans"] == 20 and info["alignment"]["fallbacks"] == 0
    assert info["alignment"]["mode"] == "auto" and info["alignment"]["done"] is True
    assert info["pose_source"].startswith("aligned to the prior map")
    assert _median_error_m(out / "poses_aligned.tum", sc / "poses_b.tum") < 0.03


def _rotation_error_deg(aligned_tum, truth_tum) -> float:
    from chamelion_cli.geometry.transforms import rotation_angle_deg
    from chamelion_cli.io.poses import load_pose_file

    aligned, truth = load_pose_file(aligned_tum), load_pose_file(truth_tum)
    d = [invert(truth.at(int(s))) @ p for s, p in zip(aligned.stamps_ns, aligned.poses, strict=True)]
    return float(np.median([rotation_angle_deg(x) for x in d]))


def _score(run_dir, scenario) -> tuple[float, float]:
    args = ["score", str(run_dir), "--session", str(scenario / "session_b")]
    assert run([*args, "--map", str(scenario / "prior_map.pcd")]) == 0
    s = json.loads((run_dir / "score.json").read_text())
    return s["scan"]["iou"], s["map"]["f1"]


@pytest.mark.slow
def test_detect_aligns_by_itself_when_poses_are_in_another_frame(small_scenario, tmp_path, capsys):
    from chamelion_cli.align.output import write_tum
    from chamelion_cli.geometry.transforms import matrix_from_xyz_rpy
    from chamelion_cli.io.poses import load_pose_file

    sc = small_scenario
    # The session's poses in "that day's odometry frame": 35 degrees and 7 m off the map frame.
    truth = load_pose_file(sc / "poses_b.tum")
    frame = matrix_from_xyz_rpy(7.0, 0.0, 0.0, 0.0, 0.0, np.radians(35.0))
    odom = tmp_path / "odom.tum"
    write_tum(odom, truth.stamps_ns, np.array([frame @ p for p in truth.poses]))
    args = ["detect", str(sc / "session_b"), "--map", str(sc / "prior_map.pcd"), "--method", "occupancy"]
    auto, forced = tmp_path / "auto", tmp_path / "forced"
    code = run([*args, "--poses", str(odom), "-o", str(auto)])
    err = capsys.readouterr().err
    assert code == 0, err
    assert "notice: aligning the session to the prior map" in err and "not in the map frame" in err
    info = json.loads((auto / "run.json").read_text())["alignment"]
    assert info["mode"] == "auto" and info["done"] is True and info["initial_method"] == "global"
    assert info["fit_before"]["icp_fitness"] < 0.4
    assert info["fit_after"]["icp_fitness"] > 0.6 and info["fit_after"]["correction_m"] < 0.025
    assert _median_error_m(auto / "poses_aligned.tum", sc / "poses_b.tum") < 0.05
    assert _rotation_error_deg(auto / "poses_aligned.tum", sc / "poses_b.tum") < 0.5
    # ... and scores like the run the user asked to align.
    assert run([*args, "--poses", str(odom), "-o", str(forced), "--align"]) == 0
    assert json.loads((forced / "run.json").read_text())["alignment"]["mode"] == "forced"
    iou_auto, f1_auto = _score(auto, sc)
    iou_forced, f1_forced = _score(forced, sc)
    assert abs(iou_auto - iou_forced) < 0.01 and abs(f1_auto - f1_forced) < 0.01
    # With the map-frame poses nothing is aligned and frames.csv keeps its columns.
    capsys.readouterr()
    good = tmp_path / "good"
    assert run([*args, "-o", str(good)]) == 0
    assert "aligning" not in capsys.readouterr().err
    assert "align_fitness" not in _frames(good)[0]
    info = json.loads((good / "run.json").read_text())["alignment"]
    assert info["mode"] == "auto" and info["done"] is False and info["fit_after"] is None
    assert info["fit_before"]["correction_m"] < 0.025 and info["fit_before"]["correction_deg"] < 0.25
    iou_good, f1_good = _score(good, sc)  # aligned, the run is as good as with the map-frame poses
    assert abs(iou_auto - iou_good) < 0.03 and abs(f1_auto - f1_good) < 0.03, (
        iou_auto,
        iou_good,
        f1_auto,
        f1_good,
    )


@pytest.mark.slow
def test_detect_of_a_session_elsewhere_fails_in_one_line(
    small_scenario, small_office_scenario, tmp_path, capsys
):
    # The office's session against the site's map: the fit check calls for alignment, which
    # finds no placement; detect stops before writing anything.
    out = tmp_path / "run"
    session = small_office_scenario / "session_b"
    code = run(["detect", str(session), "--map", str(small_scenario / "prior_map.pcd"), "-o", str(out)])
    lines = capsys.readouterr().err.strip().splitlines()
    assert code == 2
    assert lines[0].startswith("notice: aligning the session to the prior map")
    assert len(lines) == 2 and lines[1].startswith("chamelion: error: could not localize the session")
    assert list(tmp_path.iterdir()) == []  # no run directory, no temporary beside it


def test_plan_alignment_decides_from_the_fit(toy_world, toy_map):
    from chamelion_cli.align.hook import DetectAlignment, plan_alignment
    from chamelion_cli.geometry.transforms import matrix_from_xyz_rpy
    from chamelion_cli.types import Scan

    truth = toy_world.trajectory(5)
    # 6 cm / 0.6 degrees: just over the change-detection target, far inside ICP's reach
    small = matrix_from_xyz_rpy(0.05, -0.03, 0.0, 0.0, 0.0, np.radians(0.6))
    far = matrix_from_xyz_rpy(500.0, 0.0, 0.0, 0.0, 0.0, 0.0)

    class Session(list):  # re-iterable, with the attribute detect reads
        pose_source = "test poses"

    def plan(poses, **kwargs):
        notes: list[str] = []
        scans = Session(toy_world.scans(truth, published=poses))
        return plan_alignment(scans, toy_map, notice=notes.append, **kwargs), notes

    fits, notes = plan(truth)
    assert fits.aligner is None and notes == [] and fits.mode == "auto"
    assert fits.fit_before.correction_m < 0.01 and fits.fit_before.correction_deg < 0.1
    rec = fits.record()
    assert rec["done"] is False and rec["fit_after"] is None and rec["fit_before"]["scans"] == 5
    assert "fit the map" in rec["reason"]

    off, notes = plan([small @ t for t in truth])
    assert isinstance(off.aligner, DetectAlignment) and "off the map" in off.reason
    assert notes == [f"aligning the session to the prior map: {off.reason}"]
    # the correction ICP found is the offset's size (about the first pose, rotation and shift)
    assert 0.3 < off.fit_before.correction_deg < 0.9

    elsewhere, _ = plan([far @ t for t in truth])
    assert isinstance(elsewhere.aligner, DetectAlignment) and "not in the map frame" in elsewhere.reason
    assert elsewhere.fit_before.icp_fitness < 0.4

    # A handful of points a scan cannot be checked (nor aligned): the poses are used, and said so.
    sparse = Session(
        Scan(s.index, s.stamp_ns, s.frame_id, s.points[:6], pose=s.pose)
        for s in toy_world.scans(truth, published=truth)
    )
    sparse_plan = plan_alignment(sparse, toy_map)
    assert sparse_plan.aligner is None and "too few points" in sparse_plan.reason
    assert sparse_plan.record()["fit_before"]["correction_m"] is None  # not NaN: run.json stays JSON

    trusted, notes = plan([far @ t for t in truth], align=False)
    assert trusted.aligner is None and trusted.mode == "off" and trusted.fit_before is None and notes == []
    forced, _ = plan(truth, align=True)
    assert isinstance(forced.aligner, DetectAlignment) and forced.mode == "forced"
    assert forced.record()["done"] is True
