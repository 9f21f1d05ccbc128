"""`chamelion align` through the CLI: outputs, accuracy against the simulator's truth, bad input."""

from __future__ import annotations

import csv

import numpy as np
import pytest

from chamelion_cli.cli import run
from chamelion_cli.geometry.transforms import invert, rotation_angle_deg
from worlds import ToyWorld


@pytest.fixture(scope="module")
def yard_pcd(tmp_path_factory):
    """A prior map of somewhere else (a toy yard), as a PCD file."""
    from chamelion_cli.io.pcd import write_pcd

    path = tmp_path_factory.mktemp("yard") / "yard.pcd"
    write_pcd(path, ToyWorld(seed=7, extent=20.0, boxes=12).prior_map().points)
    return path


def test_align_writes_tum_and_report_matching_truth(small_scenario, tmp_path, capsys):
    from chamelion_cli.io.poses import load_pose_file

    out = tmp_path / "aligned.tum"
    truth = load_pose_file(small_scenario / "poses_b.tum")
    first = truth.poses[0]
    x, y, z = first[:3, 3] + [0.5, -0.4, 0.2]  # a rough hand-made guess of the first pose
    yaw = np.degrees(np.arctan2(first[1, 0], first[0, 0])) - 4.0
    code = run(
        [
            "align",
            str(small_scenario / "session_b"),
            "--map",
            str(small_scenario / "prior_map.pcd"),
            "-o",
            str(out),
            "--max-scans",
            "10",
            "--initial-pose",
            f"{x},{y},{z},{yaw}",
        ]
    )
    err = capsys.readouterr().err
    assert code == 0, err
    assert "initial-pose" in err and "session" in err  # the summary names the method and the odometry
    aligned = load_pose_file(out)
    assert len(aligned) == 10
    errors = [invert(truth.at(int(s))) @ p for s, p in zip(aligned.stamps_ns, aligned.poses, strict=True)]
    et = np.array([np.linalg.norm(e[:3, 3]) for e in errors])
    er = np.array([rotation_angle_deg(e) for e in errors])
    assert np.median(et) < 0.03 and np.median(er) < 0.3, (et, er)
    with open(out.with_suffix(".csv")) as fh:
        rows = list(csv.DictReader(fh))
    assert len(rows) == 10
    assert [int(r["stamp_ns"]) for r in rows] == list(aligned.stamps_ns)
    assert all(float(r["fitness"]) > 0.5 for r in rows)
    assert {"correction_m", "correction_deg", "fallback", "rmse_m"} <= set(rows[0])
    # An existing output is not overwritten without --force.
    assert (
        run(
            [
                "align",
                str(small_scenario / "session_b"),
                "--map",
                str(small_scenario / "prior_map.pcd"),
                "-o",
                str(out),
            ]
        )
        == 2
    )
    assert "--force" in capsys.readouterr().err


def test_session_that_misses_the_map_exits_2_naming_initial_pose(small_scenario, yard_pcd, tmp_path, capsys):
    out = tmp_path / "aligned.tum"
    code = run(
        [
            "align",
            str(small_scenario / "session_b"),
            "--map",
            str(yard_pcd),
            "-o",
            str(out),
            "--max-scans",
            "6",
        ]
    )
    err = capsys.readouterr().err
    assert code == 2
    assert err.startswith("chamelion: error: could not localize the session in the prior map")
    assert "--initial-pose x,y,z,yaw" in err
    assert "Traceback" not in err
    assert not out.exists() and not out.with_suffix(".csv").exists()
    assert list(tmp_path.iterdir()) == []  # no temp file left behind either


@pytest.mark.parametrize(
    ("extra", "message"),
    [
        (["--initial-pose", "1,2"], "--initial-pose takes x,y,z,yaw"),
        (["--odometry", "magic"], "unknown --odometry"),
    ],
)
def test_bad_options_exit_2(small_scenario, tmp_path, capsys, extra, message):
    code = run(
        [
            "align",
            str(small_scenario / "session_b"),
            "--map",
            str(small_scenario / "prior_map.pcd"),
            "-o",
            str(tmp_path / "p.tum"),
            *extra,
        ]
    )
    assert code == 2
    assert message in capsys.readouterr().err


def test_missing_map_exits_2(small_scenario, tmp_path, capsys):
    code = run(
        [
            "align",
            str(small_scenario / "session_b"),
            "--map",
            str(tmp_path / "nope.pcd"),
            "-o",
            str(tmp_path / "p.tum"),
        ]
    )
    assert code == 2
    assert "nope.pcd" in capsys.readouterr().err
