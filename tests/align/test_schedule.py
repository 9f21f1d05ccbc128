"""The refine schedule: scans carried along the odometry between refinements while the fit holds,
every scan refined when it does not; one map index serves the whole session."""

from __future__ import annotations

import numpy as np
import pytest

from chamelion_cli.align import AlignConfig, MapIndex, align_session
from chamelion_cli.align.icp import icp, se3_exp
from chamelion_cli.geometry.transforms import invert, matrix_from_xyz_rpy, rotation_angle_deg

# A short burst, so that most scans of a 20-scan toy session follow the schedule.
BURST = 4


def _pose_errors(poses, truth):
    d = [invert(t) @ p for t, p in zip(truth, poses, strict=True)]
    return np.array([np.linalg.norm(x[:3, 3]) for x in d]), np.array([rotation_angle_deg(x) for x in d])


@pytest.fixture(scope="module")
def toy_index(toy_map):
    return MapIndex(toy_map.points, voxel=AlignConfig().map_voxel)


@pytest.fixture(scope="module")
def toy_truth(toy_world):
    return toy_world.trajectory(20, step=0.6)


OFFSET = matrix_from_xyz_rpy(0.4, -0.3, 0.1, np.radians(1.0), np.radians(-1.0), np.radians(4.0))


def test_scans_between_refinements_carry_the_correction(toy_world, toy_index, toy_truth):
    # Published poses = a constant offset: the odometry increments are exact, every refinement
    # holds, so only every third scan after the burst runs ICP to convergence; the others take one
    # Gauss-Newton step from the carried pose and are as accurate.
    scans = toy_world.scans(toy_truth, published=[OFFSET @ t for t in toy_truth])
    result = align_session(scans, toy_index, config=AlignConfig(submap_scans=BURST, refine_every=3))
    refined = result.refined_mask
    assert refined[:BURST].all()
    # after the burst: refine, carry, carry, refine, ... (the burst's last refinement held)
    assert refined[BURST:].tolist() == [(k + 1) % 3 == 0 for k in range(len(scans) - BURST)]
    et, er = _pose_errors(result.poses, toy_truth)
    assert et.max() < 0.03 and er.max() < 0.2, (et, er)
    carried = ~refined
    assert (result.corrections[carried, 0] < 0.01).all()  # the one step moves little: the seed was good
    assert (result.fitness[carried] > 0.9).all()
    assert result.fallbacks == 0


def test_refine_every_one_refines_every_scan(toy_world, toy_index, toy_truth):
    scans = toy_world.scans(toy_truth, published=[OFFSET @ t for t in toy_truth])
    result = align_session(scans, toy_index, config=AlignConfig(submap_scans=BURST, refine_every=1))
    assert result.refined_mask.all()


def test_schedule_falls_back_to_every_scan_when_the_fit_degrades(toy_world, toy_index, toy_truth):
    # Odometry that drifts 4 cm a scan: each refinement moves its seed by more than the fit check's
    # 2.5 cm tolerance, so the fit never holds and every scan is registered, keeping the accuracy.
    drift = [OFFSET @ t @ matrix_from_xyz_rpy(0.04 * k, 0.0, 0.0, 0, 0, 0) for k, t in enumerate(toy_truth)]
    scans = toy_world.scans(toy_truth, published=drift)
    cfg = AlignConfig(submap_scans=BURST, refine_every=3)
    result = align_session(scans, toy_index, config=cfg)
    assert result.refined_mask.all()
    assert (result.corrections[BURST:, 0] > cfg.fit_max_m).all()
    et, _ = _pose_errors(result.poses, toy_truth)
    assert et.max() < 0.03, et
    # Carried as they are (no step) with the tolerance lifted, the drift would have come through.
    loose = AlignConfig(submap_scans=BURST, refine_every=3, carry_steps=0, fit_max_m=1.0, fit_max_deg=10.0)
    lax = align_session(scans, toy_index, config=loose)
    assert not lax.refined_mask.all()
    assert _pose_errors(lax.poses, toy_truth)[0].max() > 0.03  # a carried scan keeps its 4 cm of drift


def test_a_carried_scan_that_leaves_the_map_is_refined_at_once(toy_world, toy_index, toy_truth):
    # The odometry jumps 30 cm at a scan the schedule would carry: the carried pose's RMSE against
    # the map rises past carry_rmse_gain x the last refinement's, so that scan is registered
    # instead, and the jump corrected there and not three scans later.
    jump = BURST + 1  # carried under the schedule of the first test
    published = [OFFSET @ t for t in toy_truth]
    for k in range(jump, len(published)):
        published[k] = published[k] @ matrix_from_xyz_rpy(0.3, 0.0, 0.0, 0, 0, 0)
    scans = toy_world.scans(toy_truth, published=published)
    result = align_session(scans, toy_index, config=AlignConfig(submap_scans=BURST, refine_every=3))
    assert result.refined_mask[jump]
    assert 0.25 < result.corrections[jump, 0] < 0.35
    et, _ = _pose_errors(result.poses, toy_truth)
    assert et.max() < 0.03, et


def test_one_index_registers_scans_far_apart(toy_world, toy_index):
    # The k-d tree is built once over the whole map: a scan 35 m from the first is registered
    # against the same tree, nothing cut or rebuilt in between.
    rng = np.random.default_rng(8)
    tree = toy_index.tree
    for x, y in [(-15.0, -12.0), (18.0, 10.0)]:
        truth = matrix_from_xyz_rpy(x, y, 1.8, 0.0, 0.0, np.radians(10.0))
        local = (toy_world.sample(rng, 0.3, center=truth[:3, 3], radius=15.0) - truth[:3, 3]) @ truth[:3, :3]
        seed = se3_exp(np.array([0.0, 0.0, np.radians(1.0), 0.2, -0.1, 0.05])) @ truth
        res = icp(local, toy_index, seed)
        d = invert(truth) @ res.transform
        assert np.linalg.norm(d[:3, 3]) < 0.01 and rotation_angle_deg(d) < 0.05
        assert res.iterations < 20  # converged by the step tolerance, not the iteration cap
    assert toy_index.tree is tree


def test_simulated_noisy_session_keeps_its_accuracy_under_the_schedule(small_office_scenario):
    # A 20-scan simulated office session with --pose-noise 1 (a 0.5 m / 5 degree offset and
    # per-scan jitter): the default schedule refines only part of the scans, and the poses are as
    # good as with every scan refined, to a millimetre.
    from chamelion_cli.io.pcd import read_pcd
    from chamelion_cli.io.poses import load_pose_file
    from chamelion_cli.io.session import open_session

    scans = list(open_session(small_office_scenario / "session_b"))
    track = load_pose_file(small_office_scenario / "poses_b.tum")
    truth = [track.at(s.stamp_ns) for s in scans]
    index = MapIndex(read_pcd(small_office_scenario / "prior_map.pcd").points, voxel=AlignConfig().map_voxel)
    default = align_session(scans, index)
    every = align_session(scans, index, config=AlignConfig(refine_every=1))
    assert default.refined < len(scans) == every.refined
    et, er = _pose_errors(default.poses, truth)
    et1, _ = _pose_errors(every.poses, truth)
    assert np.median(et) < 0.02 and et.max() < 0.05 and er.max() < 0.3, (et, er)
    assert abs(np.median(et) - np.median(et1)) < 0.001 and et.max() < et1.max() + 0.005
