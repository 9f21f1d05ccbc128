"""`chamelion simulate --sessions N`: the multi-session layout, labels relative to the session before,
own odometry frames, the two-session output unchanged, refusals."""

from __future__ import annotations

import hashlib
import json
from pathlib import Path

import numpy as np
import pytest

from chamelion_cli.cli import run
from chamelion_cli.io.pcd import read_pcd
from chamelion_cli.io.session import open_session


def _simulate(out: Path, *args: str) -> dict:
    assert run(["simulate", str(out), "--frames", "5", "--quiet", *args]) == 0
    return json.loads((out / "scenario.json").read_text())


@pytest.fixture(scope="module")
def chain(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, dict]:
    """Three sessions in their own frames, default changes."""
    out = tmp_path_factory.mktemp("chain") / "c3"
    return out, _simulate(out, "--sessions", "3", "--own-frames")


@pytest.fixture(scope="module")
def additions(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, dict]:
    """Three sessions where objects are only added (so what session 2 added is still there in 3)."""
    out = tmp_path_factory.mktemp("chain") / "adds"
    return out, _simulate(out, "--sessions", "3", "--changes", "4", "--mix", "1,0,0")


def _in_box(pm: np.ndarray, obj: dict, pad: float = 0.05) -> np.ndarray:
    """Points inside an object's box (above its foot, where the ground is not)."""
    x, y, z = obj["position"]
    length, width, height = obj["size"]
    yaw = np.radians(obj["yaw_deg"])
    dx, dy = pm[:, 0] - x, pm[:, 1] - y
    lx, ly = np.cos(yaw) * dx + np.sin(yaw) * dy, -np.sin(yaw) * dx + np.cos(yaw) * dy
    return (
        (np.abs(lx) <= length / 2 + pad)
        & (np.abs(ly) <= width / 2 + pad)
        & (pm[:, 2] > z + 0.15)
        & (pm[:, 2] < z + height + pad)
    )


def _labels_on(out: Path, k: int, objects: list[dict]) -> dict[int, np.ndarray]:
    """Per object: session k's label counts (0, 1) of the points in its box, under the true poses."""
    counts = {o["id"]: np.zeros(2, int) for o in objects}
    ses = open_session(out / f"session_{k}", poses=out / f"poses_{k}.tum")
    try:
        for scan in ses:
            pm = scan.points_in_map()
            lab = np.asarray(scan.fields["label"])
            for o in objects:
                m = _in_box(pm, o)
                counts[o["id"]] += [np.count_nonzero(m & (lab == 0)), np.count_nonzero(m & (lab == 1))]
    finally:
        ses.close()
    return counts


def test_layout(chain: tuple[Path, dict]) -> None:
    out, sj = chain
    names = {p.name for p in out.iterdir()}
    for k in (1, 2, 3):
        assert {f"session_{k}", f"world_{k}.pcd", f"poses_{k}.tum", f"poses_{k}_published.tum"} <= names
    assert "session_a" not in names and "prior_map.pcd" not in names
    assert [s["index"] for s in sj["sessions"]] == [1, 2, 3]
    assert [(c["from_session"], c["to_session"]) for c in sj["changes"]] == [(1, 2), (2, 3)]
    assert all(c["added"] and c["removed"] for c in sj["changes"])
    # session 1 has nothing new; every later one has
    assert "1" not in sj["sessions"][0]["labels"] and sj["sessions"][1]["labels"]["1"] > 0
    for k in (1, 2, 3):
        w = read_pcd(out / f"world_{k}.pcd")
        assert {"intensity", "label", "seen", "instance"} <= set(w.fields)
        labels = set(np.unique(w.fields["label"]).tolist())
        # what goes in session k + 1 is 2; the last world has no next session
        assert labels == ({0} if k == 3 else {0, 2})
        assert 0 < int(np.count_nonzero(w.fields["seen"])) <= w.num_points
    # the removed objects of 1 -> 2 carry 2 in world 1 and are not in world 2
    objs = {o["id"]: o for o in sj["objects"]}
    gone = [objs[i] for i in sj["changes"][0]["removed"]]
    w1, w2 = read_pcd(out / "world_1.pcd"), read_pcd(out / "world_2.pcd")
    in1 = np.any([_in_box(w1.points, o) for o in gone], axis=0)
    in2 = np.any([_in_box(w2.points, o) for o in gone], axis=0)
    assert in1.sum() > 0 and (w1.fields["label"][in1] == 2).mean() > 0.9 and in2.sum() == 0
    assert set(np.unique(w1.fields["instance"][in1]).tolist()) <= {0, *sj["changes"][0]["removed"]}


def test_session_3_is_labelled_against_world_2(additions: tuple[Path, dict]) -> None:
    out, sj = additions
    objs = {o["id"]: o for o in sj["objects"]}
    added_2 = [objs[i] for i in sj["changes"][0]["added"]]
    added_3 = [objs[i] for i in sj["changes"][1]["added"]]
    in_2 = _labels_on(out, 2, added_2)
    in_3 = _labels_on(out, 3, added_2 + added_3)
    seen_twice = [o["id"] for o in added_2 if in_2[o["id"]].sum() > 20 and in_3[o["id"]].sum() > 20]
    assert seen_twice, "no object added in session 2 is seen in sessions 2 and 3"
    for i in seen_twice:
        assert in_2[i][1] > 0.95 * in_2[i].sum()  # new in session 2
        assert in_3[i][1] == 0  # static in session 3: it is in world 2
    assert sum(in_3[o["id"]][1] for o in added_3) > 0  # session 3's own additions are new
    assert objs[seen_twice[0]]["sessions"] == [2, 3]


def test_own_frames_are_one_rigid_transform_per_session(chain: tuple[Path, dict]) -> None:
    out, sj = chain
    offsets = []
    for rec in sj["sessions"]:
        k = rec["index"]
        bag = [s.pose for s in open_session(out / f"session_{k}")]
        true = [s.pose for s in open_session(out / f"session_{k}", poses=out / f"poses_{k}.tum")]
        published = [
            s.pose for s in open_session(out / f"session_{k}", poses=out / f"poses_{k}_published.tum")
        ]
        per_scan = [b @ np.linalg.inv(t) for b, t in zip(bag, true, strict=True)]
        for t_k in per_scan:
            np.testing.assert_allclose(t_k, per_scan[0], atol=1e-4)
        np.testing.assert_allclose(np.asarray(bag), np.asarray(published), atol=1e-5)
        np.testing.assert_allclose(per_scan[0], np.asarray(rec["odom_offset_matrix"]), atol=1e-4)
        offsets.append(per_scan[0])
    np.testing.assert_allclose(offsets[0], np.eye(4), atol=1e-6)  # session 1's frame is the map
    for off in offsets[1:]:
        assert np.linalg.norm(off[:3, 3]) >= 2.0 - 1e-6  # shifted 2-10 m
        np.testing.assert_allclose(off[2, :], [0, 0, 1, 0], atol=1e-6)  # a yaw and a shift in the plane
    assert not np.allclose(offsets[1], offsets[2])


def _hashes(out: Path) -> dict[str, str]:
    files = {
        str(p.relative_to(out)): hashlib.sha256(p.read_bytes()).hexdigest()
        for p in out.rglob("*")
        if p.is_file()
    }
    summary = json.loads((out / "scenario.json").read_text())
    del summary["timing"], summary["scans_per_s"]
    files["scenario.json"] = json.dumps(summary, sort_keys=True)
    return files


def test_two_sessions_are_todays_output(tmp_path: Path) -> None:
    _simulate(tmp_path / "plain", "--frames", "3", "--seed", "3")
    _simulate(tmp_path / "two", "--frames", "3", "--seed", "3", "--sessions", "2")
    assert _hashes(tmp_path / "plain") == _hashes(tmp_path / "two")
    assert (tmp_path / "two" / "session_b").is_dir() and not (tmp_path / "two" / "world_1.pcd").exists()


def test_same_seed_same_chain(chain: tuple[Path, dict], tmp_path: Path) -> None:
    out, _ = chain
    again = tmp_path / "again"
    _simulate(again, "--sessions", "3", "--own-frames")
    assert _hashes(out) == _hashes(again)


@pytest.mark.parametrize(
    ("args", "text"),
    [
        (("--sessions", "1"), "--sessions must be between 2 and"),
        (("--own-frames",), "--own-frames needs --sessions 3 or more"),
        (("--sessions", "3", "--pose-noise", "1"), "--pose-noise is for two sessions"),
        (("--sessions", "3", "--single-session"), "exclude each other"),
        (("--sessions", "3", "--frames-b", "4"), "--frames-b is for two sessions"),
    ],
)
def test_bad_options_are_one_line(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], args: tuple[str, ...], text: str
) -> None:
    code = run(["simulate", str(tmp_path / "out"), "--frames", "2", *args])
    err = capsys.readouterr().err
    assert code == 2 and err.startswith("chamelion: error:") and len(err.strip().splitlines()) == 1, err
    assert text in err and not (tmp_path / "out").exists()
