"""Both detectors on a real registered Velodyne pair (fast_gicp): the same street a moment later.

Scan 1 voxelized at 0.1 m is the prior map, scan 2 the current scan at its ground-truth relative
pose. Almost nothing changed, so few points may be called new and (almost) no map point removed;
at a wrong pose (the inverse transform, ~0.5 m off) the same code must see many "changes", which
shows the test can fail.
"""

from __future__ import annotations

import numpy as np
import pytest

from chamelion_cli.detect.config import DetectConfig
from chamelion_cli.detect.detectors.base import get_detector
from chamelion_cli.detect.processor import FrameProcessor
from chamelion_cli.geometry.voxels import voxelize
from chamelion_cli.io.pcd import read_pcd
from chamelion_cli.types import PriorMap, Scan


@pytest.fixture(scope="module")
def pair(real_data):
    d = real_data / "fast_gicp_velodyne_pair"
    a = read_pcd(d / "251370668.pcd")
    b = read_pcd(d / "251371071.pcd")
    rel = np.loadtxt(d / "relative.txt")
    pa = a.points[np.isfinite(a.points).all(axis=1)]
    centroids, _ = voxelize(pa, 0.1)
    return PriorMap(centroids.astype(np.float32)), b, rel


@pytest.mark.parametrize("method", ["occupancy", "visibility"])
def test_static_real_pair(pair, method):
    prior, scan_b, rel = pair

    def run(pose):
        proc = FrameProcessor(prior, get_detector(method), DetectConfig(method=method))
        res = proc.process(Scan(0, 0, "velodyne", scan_b.points, pose=pose))
        change, _ = proc.map_change()
        return np.mean(res.change == 1), np.mean(change == 2), res

    pc, removed, res = run(rel)
    assert res.change.shape == (scan_b.num_points,)
    assert pc < 0.05, pc
    assert removed < 0.005, removed
    pc_wrong, _, _ = run(np.linalg.inv(rel))
    assert pc_wrong > 3 * pc and pc_wrong > 0.1
