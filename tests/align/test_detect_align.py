"""`chamelion detect` with alignment: asked for (--align) and automatic (poses in another frame)."""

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
def test_detect_align_on_noisy_published_poses(small_office_scenario, tmp_path, capsys):
    sc = small_office_scenario  # session B publishes poses with --pose-noise 1
    assert _median_error_m(sc / "poses_b_published.tum", sc / "poses_b.tum") > 0.05
    out = tmp_path / "run"
    code = run(
        ["detect", str(sc / "session_b"), "--map", str(sc / "prior_map.pcd"), "-o", str(out), "--align"]
    )
    err = capsys.readouterr().err
    assert code == 0, err
    assert "aligning the session to the prior map: asked for" in err
    rows = _frames(out)
    assert len(rows) == 20
    assert set(ALIGN_COLUMNS) <= set(rows[0])
    assert all(float(r["align_fitness"]) > 0.5 and r["align_fallback"] == "0" for r in rows)
    info = json.loads((out / "run.json").read_text())
    assert info["alignment"]["scans"] == 20 and info["alignment"]["fallbacks"] == 0
    assert info["pose_source"].startswith("aligned to the prior map")
    assert _median_error_m(out / "poses_aligned.tum", sc / "poses_b.tum") < 0.03


@pytest.mark.slow
def test_detect_aligns_by_itself_when_poses_are_in_another_frame(small_scenario, tmp_path, capsys):
    from chamelion_cli.align.output import write_tum
    from chamelion_cli.io.poses import load_pose_file

    # The session's poses re-expressed in "that day's odometry frame" (first pose = identity).
    truth = load_pose_file(small_scenario / "poses_b.tum")
    first_inv = invert(truth.poses[0])
    odom = tmp_path / "odom.tum"
    write_tum(odom, truth.stamps_ns, np.array([first_inv @ p for p in truth.poses]))
    out = tmp_path / "run"
    args = ["detect", str(small_scenario / "session_b"), "--map", str(small_scenario / "prior_map.pcd")]
    code = run([*args, "--poses", str(odom), "-o", str(out), "--method", "occupancy"])
    err = capsys.readouterr().err
    assert code == 0, err
    assert "notice: aligning the session to the prior map" in err and "not in the map frame" in err
    info = json.loads((out / "run.json").read_text())
    assert info["alignment"]["initial_method"] == "global"
    assert _median_error_m(out / "poses_aligned.tum", small_scenario / "poses_b.tum") < 0.03
    # With good poses nothing is aligned and frames.csv keeps its columns.
    out2 = tmp_path / "run2"
    assert run([*args, "-o", str(out2), "--method", "occupancy"]) == 0
    assert "aligning" not in capsys.readouterr().err
    assert "align_fitness" not in _frames(out2)[0]
    assert "alignment" not in json.loads((out2 / "run.json").read_text())


def test_plan_alignment_decides_from_the_overlap(toy_world, toy_map):
    from chamelion_cli.align.hook import DetectAlignment, plan_alignment
    from chamelion_cli.geometry.transforms import matrix_from_xyz_rpy

    truth = toy_world.trajectory(5)
    offset = matrix_from_xyz_rpy(1.0, -0.4, 0.5, 0.0, 0.0, np.radians(5.0))  # ~50 % overlap
    far = matrix_from_xyz_rpy(500.0, 0.0, 0.0, 0.0, 0.0, 0.0)

    class Session(list):  # re-iterable, with the attribute detect reads
        pose_source = "test poses"

    def plan(poses, **kwargs):
        notes: list[str] = []
        scans = Session(toy_world.scans(truth, published=poses))
        return plan_alignment(scans, toy_map, notice=notes.append, **kwargs), notes

    aligner, notes = plan(truth)
    assert aligner is None and notes == []
    aligner, notes = plan([offset @ t for t in truth])
    assert aligner is None and len(notes) == 1 and "rerun with --align" in notes[0]
    aligner, notes = plan([far @ t for t in truth])
    assert isinstance(aligner, DetectAlignment) and "not in the map frame" in aligner.reason
    assert notes == [f"aligning the session to the prior map: {aligner.reason}"]
    assert plan([far @ t for t in truth], align=False)[0] is None
    assert isinstance(plan(truth, align=True)[0], DetectAlignment)
