"""The network's local frame: one pair of functions, bit for bit what training and inference
computed before they shared it, and what both sides feed the network today."""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np
import pytest

from chamelion_cli.augment.dataset import StoredSample
from chamelion_cli.detect.detectors.base import FrameInput
from chamelion_cli.detect.detectors.learned import LearnedDetector
from chamelion_cli.geometry.transforms import matrix_from_xyz_rpy
from chamelion_cli.model import inference, network
from chamelion_cli.model.checkpoint import save_checkpoint
from chamelion_cli.model.examples import ExampleConfig, SortedMap, make_example
from chamelion_cli.model.frames import map_to_local, sensor_to_local
from chamelion_cli.model.network import ChangeNet, ChangeNetConfig


def _same_bits(a: np.ndarray, b: np.ndarray) -> None:
    assert a.dtype == b.dtype == np.float32 and a.shape == b.shape
    assert a.tobytes() == b.tobytes()  # stricter than ==: -0.0 and 0.0 differ here


def _pose(rng: np.random.Generator, dtype=np.float64) -> np.ndarray:
    t = matrix_from_xyz_rpy(*rng.uniform(-300, 300, 3), *rng.uniform(-np.pi, np.pi, 3))
    return t.astype(dtype)


def _points(rng: np.random.Generator, n: int, scale: float, dtype) -> np.ndarray:
    p = rng.normal(0.0, scale, (n, 3))
    p[rng.random((n, 3)) < 0.05] = 0.0  # exact zeros, where a sign of zero could flip
    p[rng.random((n, 3)) < 0.02] = -0.0
    return p.astype(dtype)


@pytest.mark.parametrize("seed", range(5))
def test_training_frames_are_bit_identical_to_the_former_expressions(seed):
    rng = np.random.default_rng(seed)
    pose = _pose(rng)
    origin = pose[:3, 3]
    jitter = matrix_from_xyz_rpy(*rng.normal(0, 0.05, 3), *rng.normal(0, 0.01, 3))
    scan_pts = _points(rng, 5000, 20.0, np.float64)  # make_example's scan: float64
    mp = (_points(rng, 4000, 20.0, np.float64) + origin).astype(np.float32)  # the stored map: float32
    nc = _points(rng, 300, 20.0, np.float64) + origin  # inserted objects, read as float64
    for pose_used in (pose, pose @ jitter):
        old = (scan_pts @ pose_used[:3, :3].T + (pose_used[:3, 3] - origin)).astype(np.float32)
        _same_bits(sensor_to_local(scan_pts, pose_used, origin), old)
    old_map = np.concatenate([mp - origin, nc - origin]).astype(np.float32)
    _same_bits(np.concatenate([map_to_local(mp, origin), map_to_local(nc, origin)]), old_map)


@pytest.mark.parametrize("seed", range(5))
def test_inference_frames_are_bit_identical_to_the_former_expressions(seed):
    rng = np.random.default_rng(100 + seed)
    pose = _pose(rng)
    rot, origin = pose[:3, :3], pose[:3, 3]
    pts = _points(rng, 6000, 30.0, np.float32)  # FrameInput.points: float32, sensor frame
    valid = np.flatnonzero(rng.random(len(pts)) < 0.9)
    map_points = (_points(rng, 5000, 30.0, np.float64) + origin).astype(np.float32)
    # Without the map-side cache: origin at the sensor itself.
    old_scan = (pts[valid].astype(np.float64) @ rot.T).astype(np.float32)
    old_map = (map_points.astype(np.float64) - origin).astype(np.float32)
    _same_bits(sensor_to_local(pts[valid], pose), old_scan)
    _same_bits(map_to_local(map_points, origin), old_map)
    # With the cache: origin at the cache centre, a sensor position near this one (or this one).
    for centre in (origin + rng.uniform(-5, 5, 3), np.asarray(origin, np.float64).copy()):
        old_scan = (pts[valid].astype(np.float64) @ rot.T + (origin - centre)).astype(np.float32)
        old_map = (map_points.astype(np.float64) - centre).astype(np.float32)
        _same_bits(sensor_to_local(pts[valid], pose, centre), old_scan)
        _same_bits(map_to_local(map_points, centre), old_map)


def _ring_scan(n_az: int = 360, rings: int = 16) -> np.ndarray:
    """A spinning sensor's returns off a 10 m cylinder (sensor frame)."""
    az = np.radians(np.arange(n_az) * 360.0 / n_az)
    el = np.radians(np.linspace(-15.0, 15.0, rings))
    a, e = np.meshgrid(az, el)
    r = 10.0 / np.cos(e)
    return np.stack([r * np.cos(e) * np.cos(a), r * np.cos(e) * np.sin(a), r * np.sin(e)], -1).reshape(-1, 3)


@pytest.fixture
def tiny_model(tmp_path):
    net = ChangeNet(ChangeNetConfig(widths_down=(4, 8), widths_up=(8, 4), stem_width=4, voxel_size=0.25))
    return save_checkpoint(tmp_path / "tiny.pt", net)


@pytest.mark.parametrize("cache_margin", [0.0, 5.0])
def test_training_example_and_detector_input_agree(tiny_model, monkeypatch, cache_margin):
    """One frame seen by make_example (no augmentation) and by LearnedDetector: the same local
    coordinates, scan and map, with and without the map-side cache."""
    rng = np.random.default_rng(7)
    pose = _pose(rng)
    scan = _ring_scan().astype(np.float32)
    map_pts = (scan[::3].astype(np.float64) @ pose[:3, :3].T + pose[:3, 3] + 0.05).astype(np.float32)

    sample = StoredSample(scan, np.zeros(len(scan), np.uint8), pose, np.zeros((0, 3), np.float32), "t", 0)
    cfg = ExampleConfig(voxel=0.25, crop=40.0, z_min=-40.0, z_max=40.0, augment=False)
    ex = make_example(sample, SortedMap(map_pts), cfg, np.random.default_rng(0))
    assert len(ex.scan_xyz) == len(scan) and len(ex.map_xyz) == len(map_pts)  # nothing cropped

    seen: dict[str, np.ndarray] = {}
    real_build, real_input, real_init = (
        network.build_input,
        inference.MapCache.input,
        inference.MapCache.__init__,
    )

    def build_input(scan_local, map_local, *a, **kw):
        seen["scan"], seen["map"] = scan_local, map_local
        return real_build(scan_local, map_local, *a, **kw)

    def cache_input(self, scan_local, *a, **kw):
        seen["scan"] = scan_local
        return real_input(self, scan_local, *a, **kw)

    def cache_init(self, net, map_local, *a, **kw):
        seen["map"] = map_local
        real_init(self, net, map_local, *a, **kw)

    monkeypatch.setattr(network, "build_input", build_input)
    monkeypatch.setattr(inference.MapCache, "input", cache_input)
    monkeypatch.setattr(inference.MapCache, "__init__", cache_init)

    det = LearnedDetector(model=str(tiny_model), device="cpu", threads=1, cache_margin=cache_margin)
    det.prepare(
        SimpleNamespace(points=map_pts), SimpleNamespace(max_range=40.0, crop_z_min=-40.0, crop_z_max=40.0)
    )
    points_map = (scan.astype(np.float64) @ pose[:3, :3].T + pose[:3, 3]).astype(np.float32)
    frame = FrameInput(
        index=0,
        stamp_ns=0,
        frame_id="lidar",
        points=scan,
        valid=np.ones(len(scan), bool),
        pose=pose,
        points_map=points_map,
        map_indices=np.arange(len(map_pts)),
        map_points=map_pts,
    )
    det.detect(frame)
    np.testing.assert_array_equal(seen["scan"], ex.scan_xyz)

    # The example's map is sorted along x (its crop index); the same rows, in another order.
    def rows(p):
        return p[np.lexsort(p.T[::-1])]

    np.testing.assert_array_equal(rows(seen["map"]), rows(ex.map_xyz))
