"""detect -> score through the CLI on a small ray-cast session written as a real MCAP bag.

Independent of the simulator: the change scene of tests/worlds.py (ground, walls, an added box, a
removed box, an occluded box) with a few NaN points mixed into each scan, odometry poses, and a
prior map PCD with ground-truth labels.
"""

from __future__ import annotations

import json

import numpy as np
import pytest

from chamelion_cli.cli import run
from chamelion_cli.detect.detectors.base import DetectionOutput
from chamelion_cli.io.bagwriter import BagWriter
from chamelion_cli.io.pcd import read_pcd, write_pcd
from chamelion_cli.io.session import open_session


def _write_session(path, scene, with_poses=True, shift=(0.0, 0.0, 0.0)):
    with BagWriter(path) as bw:
        for s in scene.scans:
            pts = s.points.copy()
            label = s.fields["label"].astype(np.uint16)
            pts[::997] = np.nan  # invalid points stay in place, must come back as 255
            fields = {
                "x": pts[:, 0],
                "y": pts[:, 1],
                "z": pts[:, 2],
                "intensity": np.arange(len(pts), dtype=np.float32),
                "label": label,
            }
            bw.write_pointcloud2("/lidar", s.stamp_ns, s.frame_id, fields)
            if with_poses:
                pose = s.pose.copy()
                pose[:3, 3] += shift
                bw.write_odometry("/odom", s.stamp_ns, "map", s.frame_id, pose)


@pytest.fixture(scope="module")
def inputs(tmp_path_factory, scene):
    root = tmp_path_factory.mktemp("e2e")
    _write_session(root / "session", scene)
    write_pcd(root / "prior.pcd", scene.prior.points, {"label": scene.prior.fields["label"]})
    return root


@pytest.fixture(scope="module")
def runs(inputs):
    out = {}
    for method in ("occupancy", "visibility"):
        rd = inputs / f"run_{method}"
        code = run(
            [
                "detect",
                str(inputs / "session"),
                "--map",
                str(inputs / "prior.pcd"),
                "-o",
                str(rd),
                "--method",
                method,
                "--quiet",
                "--publish-every",
                "2",
            ]
        )
        assert code == 0
        out[method] = rd
    return out


def test_run_directory_follows_the_contract(runs, inputs, scene):
    rd = runs["visibility"]
    for name in ("bag/metadata.yaml", "map_updated.pcd", "map_labels.pcd", "frames.csv", "run.json"):
        assert (rd / name).is_file(), name
    assert not list(inputs.glob(".run_*"))  # no temp dirs left behind
    info = json.loads((rd / "run.json").read_text())
    assert info["method"] == "visibility"
    assert info["config"]["tau_scan"] == 0.5
    assert info["config"]["options"]["window_v_deg"] == 2.4  # the detector's effective options, defaults too
    assert "Odometry" in info["pose_source"]
    assert info["summary"]["num_scans"] == len(scene.scans)
    rows = (rd / "frames.csv").read_text().strip().splitlines()
    assert len(rows) == 1 + len(scene.scans)
    stages = ["t_read", "t_dynamic", "t_crop", "t_detect", "t_decide", "t_update", "t_write"]
    assert rows[0].split(",")[-7:] == stages

    # annotated scans: exactly the input points in input order, with the contract's fields
    src = list(open_session(inputs / "session"))
    out = list(open_session(rd / "bag", topic="/chamelion/scans"))
    assert len(out) == len(src)
    for a, b in zip(src, out, strict=True):
        assert b.stamp_ns == a.stamp_ns and b.frame_id == a.frame_id
        np.testing.assert_array_equal(b.points, a.points)  # NaN rows included, same positions
        np.testing.assert_array_equal(b.fields["intensity"], a.fields["intensity"])
        assert b.fields["change"].dtype == np.uint8
        for f in ("confidence", "p_change", "rgb"):
            assert b.fields[f].dtype == np.float32
        nan = ~np.isfinite(a.points).all(axis=1)
        assert (b.fields["change"][nan] == 255).all()
        assert set(np.unique(b.fields["change"][~nan]).tolist()) <= {0, 1}
        assert "label" not in b.fields  # ground truth is not passed through

    # updated map: prior order, every K=2 scans and at the end
    maps = list(open_session(rd / "bag", topic="/chamelion/map"))
    assert len(maps) == len(scene.scans) // 2 + 1
    assert maps[-1].frame_id == "map"
    np.testing.assert_array_equal(maps[-1].points, scene.prior.points)
    labels = read_pcd(rd / "map_labels.pcd")
    np.testing.assert_array_equal(labels.points, scene.prior.points)
    np.testing.assert_array_equal(labels.fields["change"], maps[-1].fields["change"])
    updated = read_pcd(rd / "map_updated.pcd")
    assert int(np.count_nonzero(updated.fields["source"] == 0)) == int(
        np.count_nonzero(labels.fields["change"] == 0)
    )
    assert set(np.unique(labels.fields["change"]).tolist()) <= {0, 2}
    meta = open_session(rd / "bag", topic="/chamelion/scans").metadata
    assert json.loads(meta["chamelion.config"])["method"] == "visibility"


def test_score_single_and_comparison(runs, inputs, scene, capsys):
    rdirs = [str(runs["occupancy"]), str(runs["visibility"])]
    code = run(["score", *rdirs, "--session", str(inputs / "session"), "--map", str(inputs / "prior.pcd")])
    assert code == 0
    out = capsys.readouterr().out
    assert "comparison" in out and "IoU_PC" in out
    scores = {}
    for m, rd in runs.items():
        for name in ("score.json", "report.md", "iou_per_frame.png", "map_bev.png", "scans_bev.png"):
            assert (rd / name).is_file(), name
        s = json.loads((rd / "score.json").read_text())
        scores[m] = s
        assert s["missing_frames"] == 0
        assert len(s["frames"]) == len(scene.scans)
        # counts are consistent with the rates
        sc = s["scan"]
        assert sc["iou"] == pytest.approx(sc["tc"] / (sc["tc"] + sc["fc"] + sc["fs"]))
    # plausible ranges on this easy world (one added box, one removed box, no noise)
    assert scores["visibility"]["scan"]["iou"] > 0.6
    assert scores["occupancy"]["scan"]["iou"] > 0.3
    for s in scores.values():
        assert s["map"]["pr"] > 0.999
        assert s["map"]["rr"] > 0.5
    comp = json.loads((inputs / "comparison.json").read_text())
    assert [c["method"] for c in comp] == ["occupancy", "visibility"]
    assert "| visibility |" in (inputs / "comparison.md").read_text()


def _detect(inputs, *extra):
    return run(["detect", str(inputs / "session"), "--map", str(inputs / "prior.pcd"), "--quiet", *extra])


def test_existing_run_needs_force(runs, inputs, capsys):
    rd = runs["occupancy"]
    before = (rd / "run.json").read_text()
    assert _detect(inputs, "-o", str(rd), "--method", "occupancy") == 2
    assert "exists" in capsys.readouterr().err
    assert (rd / "run.json").read_text() == before


def test_bad_inputs_fail_with_one_line(inputs, tmp_path, scene, capsys):
    def err(code):
        assert code == 2
        text = capsys.readouterr().err
        assert text.startswith("chamelion: error:") and len(text.strip().splitlines()) == 1
        return text

    assert "nope" in err(_detect(inputs, "-o", str(tmp_path / "a"), "--method", "nope"))
    assert "unknown option" in err(_detect(inputs, "-o", str(tmp_path / "a"), "--opt", "bogus=1"))
    assert "obs_min" in err(_detect(inputs, "-o", str(tmp_path / "a"), "--obs-min", "0.45"))
    assert "fuse_scan" in err(_detect(inputs, "-o", str(tmp_path / "a"), "--fuse-scan", "1.5"))
    assert "fuse_map" in err(_detect(inputs, "-o", str(tmp_path / "a"), "--fuse-map", "-1"))
    assert "fuse_map_range" in err(_detect(inputs, "-o", str(tmp_path / "a"), "--fuse-map-range", "-5"))
    code = run(
        ["detect", str(inputs / "session"), "--map", str(tmp_path / "missing.pcd"), "-o", str(tmp_path / "b")]
    )
    assert "missing.pcd" in err(code)
    # poses in some other frame 5 km away: no overlap (--no-align: by default detect would align
    # such a session to the map, see tests/align/test_detect_align.py)
    _write_session(tmp_path / "far", scene, shift=(5000.0, 0.0, 0.0))
    code = run(
        [
            "detect",
            str(tmp_path / "far"),
            "--map",
            str(inputs / "prior.pcd"),
            "-o",
            str(tmp_path / "c"),
            "--no-align",
        ]
    )
    assert "no overlap" in err(code)
    # no poses at all
    _write_session(tmp_path / "nopose", scene, with_poses=False)
    code = run(
        [
            "detect",
            str(tmp_path / "nopose"),
            "--map",
            str(inputs / "prior.pcd"),
            "-o",
            str(tmp_path / "d"),
            "--no-align",
        ]
    )
    assert "pose" in err(code)
    assert not any(tmp_path.glob("[abcd]")) and not any(tmp_path.glob(".*"))


class _FailsOnThirdFrame:
    name = "test-fails-midway"

    def prepare(self, prior_map, config):
        self.n = 0

    def detect(self, frame):
        self.n += 1
        if self.n == 3:
            raise RuntimeError("boom")
        return DetectionOutput(
            np.zeros(frame.num_points),
            np.zeros(frame.num_points),
            np.zeros(frame.num_map_points),
            np.zeros(frame.num_map_points),
        )


def test_failure_midway_leaves_nothing(inputs, tmp_path, capsys, registered_detector):
    registered_detector(_FailsOnThirdFrame)
    rd = tmp_path / "run"
    assert _detect(inputs, "-o", str(rd), "--method", "test-fails-midway") == 1
    assert "boom" in capsys.readouterr().err
    assert list(tmp_path.iterdir()) == []


def test_score_against_another_map_carries_labels(inputs, scene, tmp_path):
    # the run uses every other prior point (as a map built by build-map would differ); ground truth
    # comes from the full labelled map by nearest neighbour
    sub = scene.prior.points[::2]
    write_pcd(tmp_path / "sub.pcd", sub)
    rd = tmp_path / "run"
    assert (
        run(
            [
                "detect",
                str(inputs / "session"),
                "--map",
                str(tmp_path / "sub.pcd"),
                "-o",
                str(rd),
                "-q",
                "--method",
                "visibility",
            ]
        )
        == 0
    )
    assert (
        run(["score", str(rd), "--session", str(inputs / "session"), "--map", str(inputs / "prior.pcd")]) == 0
    )
    s = json.loads((rd / "score.json").read_text())
    assert "nearest neighbour" in s["map_ground_truth"]
    m = s["map"]
    n_nc = int(np.count_nonzero(scene.prior.fields["label"][::2] == 2))
    # (the removed box's lowest row coincides with ground points: a few ties may take the ground label)
    assert abs(m["removed_nc"] + m["kept_nc"] - n_nc) <= 0.02 * n_nc
    assert m["kept_static"] + m["removed_static"] + m["removed_nc"] + m["kept_nc"] == len(sub)
    assert m["rr"] > 0.5 and m["pr"] > 0.999


class _Recommends:
    name = "test-recommends"

    def recommended_thresholds(self):
        return {
            "tau_scan": 0.3,
            "tau_map": 0.8,
            "obs_min": 0.3,
            "obs_max": 0.9,
            "fuse_scan": 0.5,
            "fuse_map": 2.0,
        }

    def prepare(self, prior_map, config):
        pass

    def detect(self, frame):
        return DetectionOutput(
            np.zeros(frame.num_points),
            np.zeros(frame.num_points),
            np.zeros(frame.num_map_points),
            np.zeros(frame.num_map_points),
        )


@pytest.mark.slow
def test_detector_recommended_thresholds_apply_unless_given(inputs, tmp_path, registered_detector):
    registered_detector(_Recommends)
    assert _detect(inputs, "-o", str(tmp_path / "r"), "--method", "test-recommends") == 0
    cfg = json.loads((tmp_path / "r" / "run.json").read_text())["config"]
    assert (cfg["tau_scan"], cfg["tau_map"]) == (0.3, 0.8)
    code = _detect(inputs, "-o", str(tmp_path / "g"), "--method", "test-recommends", "--tau-scan", "0.6")
    assert code == 0
    cfg = json.loads((tmp_path / "g" / "run.json").read_text())["config"]
    assert (cfg["tau_scan"], cfg["tau_map"]) == (0.6, 0.8)
    assert (cfg["obs_min"], cfg["obs_max"]) == (0.3, 0.9)
    code = _detect(inputs, "-o", str(tmp_path / "b"), "--method", "test-recommends", "--obs-max", "0.95")
    assert code == 0
    cfg = json.loads((tmp_path / "b" / "run.json").read_text())["config"]
    assert (cfg["obs_min"], cfg["obs_max"]) == (0.3, 0.95)
    assert (cfg["fuse_scan"], cfg["fuse_map"]) == (0.5, 2.0)  # evidence fusion as recommended
    assert cfg["fuse_map_range"] == 20.0  # its reach: not a recommended value, the pipeline's default
    code = _detect(inputs, "-o", str(tmp_path / "n"), "--method", "test-recommends", "--fuse-map", "0")
    assert code == 0
    cfg = json.loads((tmp_path / "n" / "run.json").read_text())["config"]
    assert (cfg["fuse_scan"], cfg["fuse_map"]) == (0.5, 0.0)
    # A classical detector recommends nothing: observations are taken as they are.
    assert _detect(inputs, "-o", str(tmp_path / "o"), "--method", "occupancy") == 0
    cfg = json.loads((tmp_path / "o" / "run.json").read_text())["config"]
    assert (cfg["obs_min"], cfg["obs_max"], cfg["fuse_scan"], cfg["fuse_map"]) == (0.0, 1.0, 0.0, 0.0)


def test_python_api_as_the_readme_shows(inputs, tmp_path, scene):
    from chamelion_cli import DetectConfig, detect

    config = DetectConfig(method="occupancy", max_range=40.0)
    summary = detect(inputs / "session", inputs / "prior.pcd", tmp_path / "run", config)
    assert summary.num_scans == len(scene.scans) and summary.method == "occupancy"
    assert json.loads((tmp_path / "run" / "run.json").read_text())["config"]["max_range"] == 40.0
