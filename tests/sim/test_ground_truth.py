"""Ground truth of a simulated scenario, checked geometrically against the world, not trusted.

Each test runs on both shared fixtures (``small_scenario``: site; ``small_office_scenario``: office
with pose noise). The world is rebuilt in memory from the fixture's arguments (``build_scenario``
is deterministic and cheap), and the written files are read back.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from scipy.spatial import cKDTree

from chamelion_cli.io.pcd import read_pcd
from chamelion_cli.io.session import open_session
from chamelion_cli.sim import build_scenario
from chamelion_cli.sim.agents import agent_rows
from chamelion_cli.sim.world import RayCaster

VOXEL = 0.1
NOISE_TOL = 0.1  # 5 sigma of the os1-32 range noise (0.02 m)


# the fixtures' arguments (tests/conftest.py), to rebuild the same world in memory
SCENARIOS = {
    "small_scenario": dict(scene="site", sensor="os1-32", seed=0, frames=20),
    "small_office_scenario": dict(scene="office", sensor="os1-32", seed=0, frames=20, pose_noise=1.0),
}


@pytest.fixture(scope="module", params=list(SCENARIOS))
def scenario_dir(request) -> Path:
    return request.getfixturevalue(request.param)


@pytest.fixture(scope="module")
def world(scenario_dir: Path):
    summary = json.loads((scenario_dir / "scenario.json").read_text())
    name = next(k for k, v in SCENARIOS.items() if v["scene"] == summary["scene"])
    sc = build_scenario(**SCENARIOS[name])
    # the rebuilt world is the one that was simulated: same objects, same changes
    assert [o["id"] for o in summary["objects"] if o["status"] != "static"] == [
        i.id for i in sc.world.instances if i.status != "static" and i.category != "structure"
    ]
    return sc, summary


def _session_points(path: Path, poses: Path) -> tuple[list[np.ndarray], list[np.ndarray], list[np.ndarray]]:
    pts, labels, origins = [], [], []
    with open_session(path, poses=poses) as s:
        for scan in s:
            pts.append(scan.points_in_map())
            labels.append(np.asarray(scan.fields["label"]).astype(np.int64))
            origins.append(np.broadcast_to(scan.pose[:3, 3], (scan.num_points, 3)))
    return pts, labels, origins


@pytest.fixture(scope="module")
def session_b(scenario_dir: Path):
    # the true poses: with --pose-noise the bag's own poses are the perturbed ones
    pts, labels, origins = _session_points(scenario_dir / "session_b", scenario_dir / "poses_b.tum")
    return np.concatenate(pts), np.concatenate(labels), np.concatenate(origins)


@pytest.fixture(scope="module")
def session_a(scenario_dir: Path):
    pts, labels, _ = _session_points(scenario_dir / "session_a", scenario_dir / "poses_a.tum")
    return pts, labels


def test_positive_points_are_farther_than_a_voxel_from_the_prior_map(scenario_dir: Path, session_b) -> None:
    pts, labels, _ = session_b
    prior = read_pcd(scenario_dir / "prior_map.pcd")
    d, _ = cKDTree(prior.points.astype(np.float64)).query(pts[labels == 1])
    assert (labels == 1).sum() > 200
    assert d.min() > VOXEL
    # and static points of B are mostly where the map has points (B re-drives A's aisles)
    d0, _ = cKDTree(prior.points.astype(np.float64)).query(pts[labels == 0])
    assert np.median(d0) < VOXEL


def test_static_points_of_b_lie_on_surfaces_of_a(world, session_b) -> None:
    sc, _ = world
    pts, labels, _ = session_b
    caster_a = sc.caster("a")
    d_static = caster_a.surface_distance(pts[labels == 0], cutoff=1.0)
    # label 0 includes added-object points within one voxel of the map: allow voxel + noise there
    assert d_static.max() <= VOXEL + NOISE_TOL + 0.05
    assert np.mean(d_static <= NOISE_TOL) > 0.995
    # the check has teeth: points on added objects are mostly off A's surfaces
    d_pos = caster_a.surface_distance(pts[labels == 1], cutoff=1.0)
    assert np.median(d_pos) > 0.2


def test_negative_map_points_are_on_removed_objects_that_b_does_not_hit(
    world, session_b, scenario_dir: Path
) -> None:
    sc, summary = world
    world = sc.world
    prior = read_pcd(scenario_dir / "prior_map.pcd")
    lab = np.asarray(prior.fields["label"])
    neg = prior.points[lab == 2].astype(np.float64)
    assert len(neg) > 50
    gone = [i for i in world.instances if i.category == "object" and i.in_a and not i.in_b]
    assert {i.id for i in gone} == set(summary["changes"]["removed"]) | {
        m["from"] for m in summary["changes"]["moved"]
    }
    mask = np.zeros(len(world.kinds), bool)
    for inst in gone:
        mask[inst.prim_slice[0] : inst.prim_slice[1]] = True
    removed_only = world.caster(mask=mask)
    # every label-2 point lies on a removed object (voxel centroids: within half a voxel + noise)
    d_removed = removed_only.surface_distance(neg, cutoff=1.0, ground=False)
    assert d_removed.max() < VOXEL / 2 + NOISE_TOL
    # ... and is more than a voxel away from everything in session B's world
    d_b = sc.caster("b").surface_distance(neg, cutoff=1.0)
    assert d_b.min() > VOXEL
    # no session-B point lies on a removed object unless a B surface is there too
    pts, _, origins = session_b
    d_pts_removed = removed_only.surface_distance(pts, cutoff=0.5, ground=False)
    on_removed = d_pts_removed < 0.01
    if on_removed.any():
        assert sc.caster("b").surface_distance(pts[on_removed], cutoff=0.5).max() < NOISE_TOL
    # B's rays do cross the removed objects' volume: it saw through where they stood
    dirs = pts - origins
    rng = np.linalg.norm(dirs, axis=1)
    t, _, _ = removed_only.cast(origins, dirs / rng[:, None], 200.0)
    crossed = t < rng - 0.3
    assert crossed.sum() > 20


def test_pedestrians_are_absent_from_the_prior_map(world, session_a, scenario_dir: Path) -> None:
    sc, _ = world
    prior = read_pcd(scenario_dir / "prior_map.pcd")
    raw = read_pcd(scenario_dir / "prior_map_raw.pcd")
    raw_lab = np.asarray(raw.fields["label"])
    assert (raw_lab == 251).sum() > 100
    # prior_map is the raw map without its 251 points
    assert len(prior.points) == int((raw_lab != 251).sum())
    assert np.array_equal(prior.points, raw.points[raw_lab != 251])
    # geometrically: no prior-map point lies on an agent's body at any instant of session A,
    # except where the body touches a static surface (feet on the ground)
    plan = sc.sessions["a"]
    world = sc.world
    static_a = sc.caster("a")
    prior_pts = prior.points.astype(np.float64)
    near_static = static_a.surface_distance(prior_pts, cutoff=0.5) < 0.05
    scan_pts, scan_labels = session_a
    on_agent_any = np.zeros(len(prior_pts), bool)
    hd_hits = 0
    for k in range(len(plan.poses)):
        kinds, params, refl, inst = agent_rows(plan.agents, k / sc.sensor.rate_hz, world.ground)
        bodies = RayCaster(world.ground, kinds, params, refl, inst)
        on_agent_any |= bodies.surface_distance(prior_pts, cutoff=0.5, ground=False) < 0.03
        # and in the scans, points on a body (off the static world) are labelled 251
        d_body = bodies.surface_distance(scan_pts[k], cutoff=0.5, ground=False)
        d_stat = static_a.surface_distance(scan_pts[k], cutoff=0.5)
        on_body = (d_body < 0.01) & (d_stat > NOISE_TOL)
        hd_hits += int(on_body.sum())
        assert np.all(scan_labels[k][on_body] == 251)
    assert hd_hits > 100
    assert not (on_agent_any & ~near_static).any()
