"""Clustering, ground segmentation and tracking on small generated inputs."""

from __future__ import annotations

import numpy as np
import pytest

from chamelion_cli.geometry.cluster import cluster_points, describe_clusters
from chamelion_cli.geometry.ground import GroundGrid, estimate_sensor_height, make_ground_segmenter
from chamelion_cli.mapping.tracking.mot import MultiObjectTracker
from worlds import Box, Scene, cast


def _blob(centre, n, spread, rng):
    return np.asarray(centre) + rng.uniform(-spread, spread, size=(n, 3))


def test_clusters_split_by_gaps_and_join_when_touching():
    rng = np.random.default_rng(0)
    a = _blob((0, 0, 1), 200, 0.3, rng)
    b = _blob((3, 0, 1), 150, 0.3, rng)  # 2.4 m gap from a
    c = _blob((3.65, 0, 1), 100, 0.3, rng)  # overlaps b: same cluster
    lone = np.array([[10.0, 10.0, 1.0]])
    pts = np.vstack([a, b, c, lone])
    labels = cluster_points(pts, cell=0.3, min_points=2)
    assert len(set(labels[:200])) == 1
    assert len(set(labels[200:450])) == 1
    assert labels[0] != labels[200]
    assert labels[-1] == -1  # a single point is under min_points
    assert sorted(set(labels.tolist())) == [-1, 0, 1]
    clusters = describe_clusters(pts, labels)
    assert [len(c.indices) for c in clusters] == [200, 250]
    np.testing.assert_allclose(clusters[0].lo, a.min(axis=0))
    np.testing.assert_allclose(clusters[1].hi, np.vstack([b, c]).max(axis=0))


def test_cluster_gap_threshold_follows_cell_size():
    line = np.array([[0.0, 0, 0], [0.5, 0, 0]])
    # 0.5 m apart: neighbours with 0.3 m cells (adjacent cells), apart with 0.2 m cells.
    assert len(set(cluster_points(line, cell=0.3).tolist())) == 1
    assert len(set(cluster_points(line, cell=0.2).tolist())) == 2
    assert cluster_points(np.zeros((0, 3))).shape == (0,)


@pytest.mark.parametrize("method", ["travel", "patchwork"])
def test_ground_segmenters_find_the_ground_of_a_cast_scan(method):
    scene = Scene([Box((8, 0, 0), (2, 2, 2)), Box((-6, 4, 0), (0.6, 0.6, 1.7)), Box((0, -12, 0), (30, 1, 3))])
    pts, _ = cast(scene, (0, 0, 1.8), 0.0, beams=32, fov=(-25, 15), azimuths=900)
    sensor = pts.copy()  # sensor frame: the sensor at the origin, ground at z = -1.8
    truth = np.abs(sensor[:, 2] + 1.8) < 1e-3
    seg = make_ground_segmenter(method)
    mask = seg(sensor)
    assert mask.shape == truth.shape
    recall = (mask & truth).sum() / truth.sum()
    false_share = (mask & ~truth).sum() / (~truth).sum()
    assert recall > 0.85, recall
    assert false_share < 0.15, false_share
    if method == "patchwork":
        assert abs(seg.sensor_height - 1.8) < 0.1


def test_sensor_height_and_ground_grid():
    rng = np.random.default_rng(3)
    ground = np.column_stack([rng.uniform(-20, 20, 5000), rng.uniform(-20, 20, 5000), np.full(5000, -1.5)])
    assert abs(estimate_sensor_height(ground) - 1.5) < 0.05
    slope = ground.copy()
    slope[:, 2] = 0.1 * slope[:, 0]  # a 10 % slope: local heights follow it
    grid = GroundGrid(slope, cell=1.0)
    q = np.array([[5.2, 3.3, 0.52 + 0.4], [-10.5, 0.0, -1.05], [100.0, 100.0, 0.0]])
    h = grid.height(q)
    assert abs(h[0] - 0.4) < 0.1 and abs(h[1]) < 0.1
    assert np.isinf(h[2])


def _det(centre, size=(0.5, 0.5, 1.7)):
    from chamelion_cli.geometry.cluster import Cluster

    c = np.asarray(centre, float)
    half = np.asarray(size) / 2
    return Cluster(np.arange(1), c - half, c + half)


def test_tracker_follows_walker_and_calls_it_dynamic_but_not_parked_box():
    rng = np.random.default_rng(4)
    tracker = MultiObjectTracker()
    walker_ids, box_ids = set(), set()
    for k in range(30):
        walker = _det((1.4 * 0.1 * k, 2.0, 0.85))  # 1.4 m/s
        box = _det((5 + rng.normal(0, 0.03), -3 + rng.normal(0, 0.03), 0.5), (1.2, 0.8, 1.0))
        ids, ended = tracker.step([walker, box], k * 0.1, k)
        assert not ended
        walker_ids.add(int(ids[0]))
        box_ids.add(int(ids[1]))
    assert len(walker_ids) == 1 and len(box_ids) == 1  # one track each, all along
    walker_t = tracker.tracks[walker_ids.pop()]
    box_t = tracker.tracks[box_ids.pop()]
    assert walker_t.dynamic and not box_t.dynamic
    assert walker_t.hits == 30
    assert abs(walker_t.x[2] - 1.4) < 0.2  # the filter learnt the speed
    ended = []
    for k in range(30, 35):  # nothing seen: tracks end after max_misses
        ended += tracker.step([], k * 0.1, k)[1]
    assert {t.id for t in ended} == {walker_t.id, box_t.id}


def test_tracker_gates_reject_far_and_resized_detections():
    tracker = MultiObjectTracker()
    a = tracker.step([_det((0, 0, 1))], 0.0, 0)[0][0]
    b = tracker.step([_det((3.0, 0, 1))], 0.1, 1)[0][0]  # 3 m in 0.1 s: beyond the 2 m gate
    assert a != b
    tracker = MultiObjectTracker()
    a = tracker.step([_det((0, 0, 1))], 0.0, 0)[0][0]
    c = tracker.step([_det((0.05, 0, 1), size=(6, 6, 3))], 0.1, 1)[0][0]  # volume x 100
    assert a != c
    d = tracker.step([_det((0.05, 0, 1))], 0.2, 2)[0][0]
    assert d == a  # the first track was kept alive and matches again
