"""Streaming high-dynamic flagging: a person walking through session B is 251, never a change, and
never reaches the updated map; static things stay unflagged; the look-ahead holds K scans.

The world (tests/worlds.py's moving boxes): flat ground, a static crate that the prior map holds,
and a walker-sized box crossing the sensor's view at walking speed.
"""

from __future__ import annotations

import numpy as np
import pytest

from chamelion_cli.cli import run
from chamelion_cli.detect.config import DetectConfig, DynamicConfig
from chamelion_cli.detect.dynamic import DynamicFlagger, flagged_scans
from chamelion_cli.io.bagwriter import BagWriter
from chamelion_cli.io.pcd import read_pcd, write_pcd
from chamelion_cli.io.runbag import read_run_scans
from worlds import Box, Scene, StaticBox, box_faces, floor_grid, session

SCANS = 24
CRATE = Box((6.0, 4.0, 0.0), (1.2, 1.0, 1.0))
# 0.5 m wide, 1.7 m tall, walking 1.2 m/s across the view 6 m ahead
WALKER = Box((6.0, -2.0, 0.0), (0.5, 0.5, 1.7), velocity=(0.0, 1.2, 0.0), label=251)


@pytest.fixture(scope="module")
def scans():
    path = np.c_[np.linspace(0.0, 0.5, SCANS), np.zeros(SCANS)]
    return session(Scene([CRATE, WALKER]), path)


@pytest.fixture(scope="module")
def prior_points():
    lo, hi = CRATE.bounds(0.0)
    crate = box_faces(StaticBox(tuple(lo), tuple(hi)))
    return np.concatenate([floor_grid(12.0), crate]).astype(np.float32)


def _flag_all(scans, prior_points, lookahead=10):
    flagger = DynamicFlagger(DynamicConfig(), lookahead, 0.5, 50.0, prior_points)
    out, held = [], []
    for s in scans:
        got = flagger.push(s)
        assert len(got) <= 1
        held.append(flagger.held)
        out += got
    out += flagger.finish()
    return out, held


def test_walker_is_flagged_and_static_things_are_not(scans, prior_points):
    out, held = _flag_all(scans, prior_points)
    assert [f.scan.index for f in out] == [s.index for s in scans]  # input order, every scan
    assert max(held) == 10 and held[:10] == list(range(1, 11))  # the look-ahead, and no more
    walker = np.concatenate([f.scan.fields["label"] == 251 for f in out])
    moving = np.concatenate([f.moving for f in out])
    assert walker.sum() > 500
    assert moving[walker].mean() >= 0.9
    assert moving[~walker].mean() <= 0.01


def test_without_look_ahead_the_walkers_first_scans_are_missed(scans, prior_points):
    # the reason for the look-ahead: a track is called moving only after it has moved
    late, _ = _flag_all(scans, prior_points, lookahead=0)
    ahead, _ = _flag_all(scans, prior_points, lookahead=10)
    first = [f for f in late[:5] if (f.scan.fields["label"] == 251).any()]
    assert first and not any(f.moving.any() for f in first)
    assert sum(int(f.moving.sum()) for f in ahead) > sum(int(f.moving.sum()) for f in late)


def test_flagged_scans_off_passes_scans_through_at_once(scans):
    got = list(flagged_scans(iter(scans[:3]), DetectConfig(dynamic=False)))
    assert [(s.index, m) for s, m, _, _ in got] == [(0, None), (1, None), (2, None)]


def _write(root, scans, prior_points):
    with BagWriter(root / "session") as bw:
        for s in scans:
            p = s.points
            fields = {"x": p[:, 0], "y": p[:, 1], "z": p[:, 2], "label": s.fields["label"].astype(np.uint16)}
            bw.write_pointcloud2("/lidar", s.stamp_ns, s.frame_id, fields)
            bw.write_odometry("/odom", s.stamp_ns, "map", s.frame_id, s.pose)
    write_pcd(root / "prior.pcd", prior_points, {"label": np.zeros(len(prior_points), np.uint8)})


def _detect(root, name, *extra):
    rd = root / name
    args = ["detect", str(root / "session"), "--map", str(root / "prior.pcd"), "-o", str(rd)]
    assert run([*args, "--method", "visibility", "--quiet", *extra]) == 0
    return rd


@pytest.mark.slow  # two detect runs (about 30 s on two loaded cores)
def test_a_person_walking_through_b_is_251_and_absent_from_the_updated_map(tmp_path, scans, prior_points):
    _write(tmp_path, scans, prior_points)
    rd = _detect(tmp_path, "run", "--dynamic")
    change = np.concatenate([c for _, _, c in read_run_scans(rd)])
    truth = np.concatenate([s.fields["label"] for s in scans])
    walker = truth == 251
    assert (change[walker] == 251).mean() >= 0.9
    assert (change[~walker] == 251).mean() <= 0.01
    # the updated map holds nothing where the walker went (above the floor)
    lo, hi = WALKER.bounds(0.0)[0], WALKER.bounds(SCANS * 0.1)[1]
    updated = read_pcd(rd / "map_updated.pcd").points
    inside = ((updated >= lo - 0.3) & (updated <= hi + 0.3)).all(axis=1) & (updated[:, 2] > 0.2)
    assert not inside.any()
    # without the flagging the walker's points are judged like any other: no 251 anywhere
    off = _detect(tmp_path, "run_off", "--no-dynamic")
    change_off = np.concatenate([c for _, _, c in read_run_scans(off)])
    assert not (change_off == 251).any() and (change_off[walker] == 1).mean() > 0.5


def test_lookahead_below_zero_is_one_line(tmp_path, capsys):
    assert run(["detect", str(tmp_path), "--map", str(tmp_path / "m.pcd"), "-o", str(tmp_path / "r"),
                "--lookahead", "-1"]) == 2  # fmt: skip
    err = capsys.readouterr().err
    assert err.startswith("chamelion: error:") and "lookahead" in err and len(err.strip().splitlines()) == 1
