"""Determinism, sensors, pose noise, single-session mode, read-back through the project's reader and
rosbags, and the CLI."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest

from chamelion_cli.cli import run
from chamelion_cli.errors import InputError, OutputExistsError
from chamelion_cli.geometry.transforms import invert, rotation_angle_deg
from chamelion_cli.io.pcd import read_pcd
from chamelion_cli.io.session import open_session
from chamelion_cli.mapping.free_space import read_free_space
from chamelion_cli.sim import build_scenario, get_sensor, sensor_names, simulate_scenario, simulate_session


def _frames(seed: int, n: int = 3, **kw):
    sc = build_scenario(
        scene=kw.pop("scene", "site"), sensor=kw.pop("sensor", "os1-32"), seed=seed, frames=n, **kw
    )
    return [(f.points.copy(), f.intensity.copy(), f.label.copy()) for f in simulate_session(sc, "b")]


def test_same_seed_same_bits_different_seed_differs() -> None:
    a = _frames(5)
    b = _frames(5)
    for (pa, ia, la), (pb, ib, lb) in zip(a, b, strict=True):
        assert pa.tobytes() == pb.tobytes()
        assert ia.tobytes() == ib.tobytes()
        assert la.tobytes() == lb.tobytes()
    c = _frames(6)
    assert any(len(x[0]) != len(y[0]) or not np.array_equal(x[0], y[0]) for x, y in zip(a, c, strict=True))


def test_output_independent_of_thread_count() -> None:
    import numba

    before = numba.get_num_threads()
    try:
        numba.set_num_threads(1)
        one = _frames(2, n=2, scene="office")
        numba.set_num_threads(numba.config.NUMBA_NUM_THREADS)
        many = _frames(2, n=2, scene="office")
    finally:
        numba.set_num_threads(before)
    for (pa, ia, la), (pb, ib, lb) in zip(one, many, strict=True):
        assert pa.tobytes() == pb.tobytes() and ia.tobytes() == ib.tobytes() and la.tobytes() == lb.tobytes()


def test_written_files_are_identical_for_the_same_arguments(tmp_path: Path) -> None:
    kw = dict(scene="office", sensor="vlp16", seed=3, frames=3, pose_noise=0.5)
    s1 = simulate_scenario(tmp_path / "one", **kw)
    s2 = simulate_scenario(tmp_path / "two", **kw)
    for name in ("prior_map.pcd", "prior_map_raw.pcd", "poses_a.tum", "poses_b.tum", "poses_b_published.tum"):
        assert (tmp_path / "one" / name).read_bytes() == (tmp_path / "two" / name).read_bytes(), name
    # session A's free space beside the prior map (an .npz, whose zip entries carry a time stamp)
    f1, f2 = (read_free_space(tmp_path / d / "prior_map.free.npz") for d in ("one", "two"))
    assert len(f1) > 0 and f1.voxel == 0.5 and f1.scans == 3
    np.testing.assert_array_equal(f1.keys, f2.keys)
    for sess in ("session_a", "session_b"):
        with open_session(tmp_path / "one" / sess) as x, open_session(tmp_path / "two" / sess) as y:
            for sx, sy in zip(x, y, strict=True):
                assert sx.points.tobytes() == sy.points.tobytes()
                assert np.array_equal(sx.fields["label"], sy.fields["label"])
    s1.pop("timing"), s2.pop("timing"), s1.pop("scans_per_s"), s2.pop("scans_per_s")
    assert s1 == s2


@pytest.mark.parametrize("name", sensor_names())
def test_sensor_patterns(name: str) -> None:
    s = get_sensor(name)
    d0 = s.directions(0)
    assert d0.shape == (s.rays_per_frame, 3)
    assert np.allclose(np.linalg.norm(d0, axis=1), 1.0)
    if s.pattern == "spinning":
        elev = np.degrees(np.arcsin(d0[:, 2])).reshape(s.columns, s.beams)
        assert np.allclose(elev, np.asarray(s.vertical_deg)[None, :], atol=1e-9)
        az = np.arctan2(d0[:: s.beams, 1], d0[:: s.beams, 0])
        step = np.diff(np.unwrap(az))
        assert np.allclose(step, 2 * math.pi / s.columns)
    else:
        off_axis = np.degrees(np.arccos(np.clip(d0[:, 0], -1, 1)))
        assert off_axis.max() <= s.fov_deg / 2 + 1e-6
        assert off_axis.max() > s.fov_deg / 2 * 0.95
        # non-repetitive: the next frame fires in other directions
        d1 = s.directions(1)
        assert np.abs(d1 - d0).max() > 0.01


def test_sensor_beams_in_a_scan(tmp_path: Path) -> None:
    """Spinning-sensor returns sit on the beam elevations (up to range noise at short range)."""
    sc = build_scenario(scene="office", sensor="vlp16", seed=0, frames=1, single_session=True)
    fr = next(simulate_session(sc, "a"))
    r = np.linalg.norm(fr.points, axis=1)
    far = r > 5.0
    elev = np.degrees(np.arcsin(fr.points[far, 2] / r[far]))
    beams = np.asarray(get_sensor("vlp16").vertical_deg)
    assert np.abs(elev[:, None] - beams[None, :]).min(axis=1).max() < 0.5
    assert fr.intensity.dtype == np.float32 and (fr.intensity >= 0).all() and (fr.intensity <= 255).all()
    assert (r >= get_sensor("vlp16").min_range - 0.1).all() and (
        r <= get_sensor("vlp16").max_range + 0.1
    ).all()


def test_bad_options_raise_typed_errors(tmp_path: Path) -> None:
    with pytest.raises(InputError, match="unknown sensor"):
        build_scenario(sensor="nope")
    with pytest.raises(InputError, match="unknown scene"):
        build_scenario(scene="moon")
    with pytest.raises(InputError, match="frames"):
        build_scenario(frames=0)
    with pytest.raises(InputError, match="pose-noise"):
        build_scenario(pose_noise=-1)
    (tmp_path / "full").mkdir()
    (tmp_path / "full" / "x").write_text("keep me")
    with pytest.raises(OutputExistsError):
        simulate_scenario(tmp_path / "full", frames=1)
    assert (tmp_path / "full" / "x").read_text() == "keep me"


def test_bags_read_back_through_open_session_and_rosbags(small_scenario: Path) -> None:
    summary = json.loads((small_scenario / "scenario.json").read_text())
    tum = np.loadtxt(small_scenario / "poses_a.tum")
    with open_session(small_scenario / "session_a") as s:
        assert s.topic == "/lidar/points" and s.frame_id == "lidar"
        scans = list(s)
    assert len(scans) == summary["frames"]["a"] == len(tum)
    assert set(scans[0].fields) >= {"intensity", "label"}
    labels = np.concatenate([np.asarray(x.fields["label"]) for x in scans])
    assert set(np.unique(labels)) == {0, 251}
    assert len(labels) == summary["points"]["session_a"]
    assert np.allclose(scans[3].pose[:3, 3], tum[3, 1:4], atol=1e-6)

    from rosbags.highlevel import AnyReader

    with AnyReader([small_scenario / "session_b"]) as reader:
        topics = {c.topic: c.msgtype for c in reader.connections}
        assert topics["/lidar/points"] == "sensor_msgs/msg/PointCloud2"
        assert topics["/odom"] == "nav_msgs/msg/Odometry"
        assert topics["/tf"] == "tf2_msgs/msg/TFMessage"
        conns = [c for c in reader.connections if c.topic == "/lidar/points"]
        msgs = [reader.deserialize(raw, c.msgtype) for c, _, raw in reader.messages(connections=conns)]
        odom_c = [c for c in reader.connections if c.topic == "/odom"]
        odoms = [reader.deserialize(raw, c.msgtype) for c, _, raw in reader.messages(connections=odom_c)]
    assert len(msgs) == summary["frames"]["b"] == len(odoms)
    m = msgs[0]
    assert [f.name for f in m.fields] == ["x", "y", "z", "intensity", "label"]
    assert (
        m.header.frame_id == "lidar"
        and odoms[0].header.frame_id == "map"
        and odoms[0].child_frame_id == "lidar"
    )
    lab_field = m.fields[4]
    assert lab_field.datatype == 2  # UINT8
    lab = np.frombuffer(bytes(m.data), np.uint8).reshape(-1, m.point_step)[:, lab_field.offset]
    assert set(np.unique(lab)) <= {0, 1, 251}


def test_chamelion_info_shows_the_label_field(small_scenario: Path, capsys) -> None:
    code = run(["info", str(small_scenario / "session_b")])
    out = capsys.readouterr()
    if code != 0 and "not implemented" in out.err:
        pytest.skip("`chamelion info` has not landed yet (issue #2)")
    assert code == 0
    assert "label" in out.out


def test_pose_noise_perturbs_only_published_poses(small_office_scenario: Path) -> None:
    d = small_office_scenario
    summary = json.loads((d / "scenario.json").read_text())
    true_b = np.loadtxt(d / "poses_b.tum")
    pub = np.loadtxt(d / "poses_b_published.tum")
    assert np.array_equal(true_b[:, 0], pub[:, 0])
    offset = np.asarray(summary["pose_noise"]["offset_matrix"])
    assert offset.shape == (4, 4) and not np.allclose(offset, np.eye(4))
    with open_session(d / "session_b") as s:
        bag_poses = [x.pose for x in s]
    from chamelion_cli.geometry.transforms import matrix_from_xyz_quat

    for k in range(len(pub)):
        t = matrix_from_xyz_quat(true_b[k, 1:4], true_b[k, 4:8])
        p = matrix_from_xyz_quat(pub[k, 1:4], pub[k, 4:8])
        # the bag carries the published (noisy) poses
        assert np.allclose(bag_poses[k], p, atol=1e-5)
        # published = offset * true * small jitter
        jitter = invert(offset @ t) @ p
        assert np.linalg.norm(jitter[:3, 3]) < 0.05 and rotation_angle_deg(jitter[:3, :3]) < 0.5
        err = invert(t) @ p
        assert np.linalg.norm(err[:3, 3]) > 0.0
    # session A's poses are untouched
    ta = np.loadtxt(d / "poses_a.tum")
    with open_session(d / "session_a") as s:
        assert np.allclose([x.pose[:3, 3] for x in s], ta[:, 1:4], atol=1e-6)


def test_single_session_writes_only_a(tmp_path: Path) -> None:
    out = tmp_path / "single"
    summary = simulate_scenario(out, scene="office", seed=1, frames=3, single_session=True)
    assert (out / "session_a").is_dir() and not (out / "session_b").exists()
    assert summary["single_session"] and summary["changes"]["added"] == []
    prior = read_pcd(out / "prior_map.pcd")
    assert set(np.unique(prior.fields["label"])) == {0}


def test_cli_simulate_and_its_errors(tmp_path: Path, capsys) -> None:
    out = tmp_path / "demo"
    assert (
        run(
            [
                "simulate",
                str(out),
                "--scene",
                "office",
                "--frames",
                "2",
                "--sensor",
                "livox",
                "--changes",
                "3",
            ]
        )
        == 0
    )
    cap = capsys.readouterr()
    assert "changes" in cap.out and "livox" in cap.out
    summary = json.loads((out / "scenario.json").read_text())
    assert summary["sensor"]["name"] == "livox" and summary["frames"] == {"a": 2, "b": 2}
    # exists -> exit 2, one line, nothing touched
    assert run(["simulate", str(out), "--frames", "2"]) == 2
    err = capsys.readouterr().err
    assert err.startswith("chamelion: error:") and "--force" in err and "Traceback" not in err
    # bad input -> exit 2 and no directory left behind
    bad = tmp_path / "bad"
    assert run(["simulate", str(bad), "--sensor", "nope"]) == 2
    assert run(["simulate", str(bad), "--mix", "1,2"]) == 2
    capsys.readouterr()
    assert not bad.exists()
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".")]


@pytest.mark.parametrize("scene", ["site", "office"])
def test_routes_run_through_free_space_and_overlap(scene: str) -> None:
    sc = build_scenario(scene=scene, seed=4, frames=300)
    world = sc.world
    for name in ("a", "b"):
        poses = sc.sessions[name].poses
        caster = sc.caster(name)
        # the sensor keeps clear of every object and structure (ground excluded) ...
        clear = caster.surface_distance(poses[:, :3, 3], cutoff=2.0, ground=False)
        assert clear.min() > 0.3
        # ... and rides at its mount height above the ground
        ground = world.ground.height_at(poses[:, 0, 3], poses[:, 1, 3])
        assert np.allclose(poses[:, 2, 3] - ground, 2.0 if scene == "site" else 1.8, atol=0.05)
        # 10 Hz at the platform's speed
        step = np.linalg.norm(np.diff(poses[:, :2, 3], axis=0), axis=1)
        assert np.allclose(step, (4.0 if scene == "site" else 1.3) / 10, rtol=0.1, atol=0.02)
    a = sc.sessions["a"].poses[:, :2, 3]
    b = sc.sessions["b"].poses[:, :2, 3]
    d_ba = np.linalg.norm(b[:, None, :] - a[None, :, :], axis=2).min(axis=1)
    # a different route (other side of the aisle, other direction, may leave A's route) that
    # stays mostly within sight of A's
    assert np.median(d_ba) > 0.3
    assert np.mean(d_ba < 10.0) > 0.5


@pytest.mark.parametrize("scene", ["site", "office"])
def test_objects_stand_inside_the_site_without_overlap(scene: str) -> None:
    sc = build_scenario(scene=scene, seed=1, frames=100, changes=12)
    x0, y0, x1, y1 = sc.scene.layout.bounds
    for session in ("a", "b"):
        insts = [
            i for i in sc.world.instances
            if i.category == "object" and (i.in_a if session == "a" else i.in_b)
        ]  # fmt: skip
        for inst in insts:
            hx, hy, _ = inst.half_size
            c, s = abs(math.cos(inst.yaw)), abs(math.sin(inst.yaw))
            ex, ey = hx * c + hy * s, hx * s + hy * c
            assert x0 <= inst.x - ex and inst.x + ex <= x1 and y0 <= inst.y - ey and inst.y + ey <= y1, inst
        # footprints (oriented rectangles) of one session's objects do not overlap: separating axes
        for i, a in enumerate(insts):
            for b in insts[i + 1 :]:
                assert not _overlap(a, b), (a.kind, a.id, b.kind, b.id)


def _overlap(a, b) -> bool:
    def corners(o):
        hx, hy, _ = o.half_size
        c, s = math.cos(o.yaw), math.sin(o.yaw)
        loc = np.array([[hx, hy], [hx, -hy], [-hx, hy], [-hx, -hy]])
        return loc @ np.array([[c, s], [-s, c]]) + [o.x, o.y]

    ca, cb = corners(a), corners(b)
    for o in (a, b):
        for ang in (o.yaw, o.yaw + math.pi / 2):
            axis = np.array([math.cos(ang), math.sin(ang)])
            pa, pb = ca @ axis, cb @ axis
            if pa.max() <= pb.min() or pb.max() <= pa.min():
                return False
    return True


def test_pedestrians_walk_and_some_stand_still_for_a_while() -> None:
    sc = build_scenario(scene="site", seed=2, frames=100, pedestrians=8)
    t = np.arange(100) / 10.0
    paused = 0
    for agents in (sc.sessions["a"].agents, sc.sessions["b"].agents):
        for a in agents:
            pos, _ = a.pose(t)
            step = np.linalg.norm(np.diff(pos, axis=0), axis=1)
            if a.pause_for > 0 and a.pause_at + a.pause_for < t[-1]:
                still = (t[1:] > a.pause_at + 0.1) & (t[1:] < a.pause_at + a.pause_for - 0.05)
                if still.any():
                    paused += 1
                    assert np.all(step[still] < 1e-9)
                    # the body does not move either (legs included)
                    k0, k1 = np.flatnonzero(still)[[0, -1]]
                    r0 = a.rows(t[k0 + 1], sc.world.ground)[1]
                    r1 = a.rows(t[k1 + 1], sc.world.ground)[1]
                    assert np.allclose(r0, r1)
            walking = np.ones(len(step), bool) if a.pause_for == 0 else (t[1:] < a.pause_at)
            if walking.sum() > 3:
                assert np.median(step[walking]) == pytest.approx(a.speed / 10, rel=0.05)
    assert paused >= 1


@pytest.mark.parametrize("scene", ["site", "office"])
def test_solid_state_sessions_drive_the_same_way_and_see_their_changes(scene: str, tmp_path: Path) -> None:
    # A forward-looking 70-degree cone: session B repeats A's route in A's direction, and the changes
    # are where both sessions look, so a solid-state scenario has change points to score.
    out = tmp_path / scene
    summary = simulate_scenario(out, scene=scene, sensor="livox", seed=301, frames=40)
    sc = build_scenario(scene=scene, sensor="livox", seed=301, frames=40)
    fa, fb = sc.sessions["a"].poses[:, :2, 0], sc.sessions["b"].poses[:, :2, 0]
    assert np.all(np.einsum("ij,ij->i", fa, fb) > 0.5)  # same heading, frame by frame
    a, b = sc.sessions["a"].poses[:, :2, 3], sc.sessions["b"].poses[:, :2, 3]
    assert np.linalg.norm(b[:, None, :] - a[None, :, :], axis=2).min(axis=1).max() < 2.0
    ch = summary["changes"]
    assert len(ch["removed"]) + len(ch["moved"]) >= 2 and len(ch["added"]) + len(ch["moved"]) >= 2
    half = math.radians(get_sensor("livox").fov_deg / 2)
    for session, ids in (("a", ch["removed"]), ("b", ch["removed"] + ch["added"])):
        poses = sc.sessions[session].poses
        for oid in ids:
            inst = sc.world.instances[oid]
            p = np.array([inst.x, inst.y, inst.z + 0.5 * inst.half_size[2]])
            d = np.einsum("fji,fj->fi", poses[:, :3, :3], p - poses[:, :3, 3])
            ang = np.arccos(d[:, 0] / np.linalg.norm(d, axis=1))
            assert ang.min() < half, (session, inst.kind, oid)  # faced by some frame of the session
    # and the ray-cast ground truth has them: new points in B, gone points in the prior map
    labels = json.loads((out / "scenario.json").read_text())["labels"]
    assert labels["session_b"].get("1", 0) > 100
    assert labels["prior_map"].get("2", 0) > 100


def test_spinning_sensors_keep_the_opposite_way_route() -> None:
    sc = build_scenario(scene="site", sensor="vlp16", seed=301, frames=40)
    fa, fb = sc.sessions["a"].poses[:, :2, 0], sc.sessions["b"].poses[:, :2, 0]
    assert np.mean(np.einsum("ij,ij->i", fa, fb) < -0.5) > 0.5  # B mostly drives back along A
