"""The shipped default weights: they load, and detect with them keeps up with both classical
detectors, with the recommended evidence fusion (the default) and the network alone on the map.

The scenario is the shared ``small_scenario`` (simulated site, os1-32, seed 0): a seed never used
to train the shipped model (training used seeds 101-108, see docs/model-card.md), with real
multi-session ground truth that training never saw.
"""

from __future__ import annotations

from pathlib import Path

import pytest

from chamelion_cli.detect.config import DetectConfig
from chamelion_cli.detect.detectors.learned import default_weights_path, recommended_thresholds
from chamelion_cli.detect.pipeline import detect
from chamelion_cli.model.checkpoint import load_checkpoint
from chamelion_cli.score.compare import score_run

pytestmark = pytest.mark.skipif(not default_weights_path().is_file(), reason="shipped weights not built yet")


def test_shipped_weights_load():
    net, meta = load_checkpoint(default_weights_path())
    assert net.num_parameters() == meta["num_parameters"] > 0
    assert default_weights_path().stat().st_size < 20 * 1024 * 1024
    assert meta["training"]["data"]["train_samples"] > 0
    rec = recommended_thresholds()
    assert set(rec) == {"tau_scan", "tau_change", "tau_map", "obs_min", "obs_max", "fuse_scan", "fuse_map"}
    assert all(
        0.0 <= rec[k] <= 1.0 for k in ("tau_scan", "tau_change", "tau_map", "obs_min", "obs_max", "fuse_scan")
    )
    assert 0.0 <= rec["fuse_map"] <= 10.0
    assert rec["obs_min"] < 0.4 < rec["obs_max"]  # both kinds of vote count with the default prior
    # the sweep that chose them is recorded with them, and with the network's own values
    sweep = meta["training"]["threshold_sweep"]
    assert sweep["tau_map"] == rec["tau_map"] and sweep["fuse_map"] == rec["fuse_map"]
    assert sweep["network_only"]["fuse_scan"] == sweep["network_only"]["fuse_map"] == 0.0


@pytest.fixture(scope="module")
def scores(small_scenario: Path, tmp_path_factory) -> dict:
    """Each method run end to end on session B and scored against the ground truth."""
    out = tmp_path_factory.mktemp("shipped")
    session, prior = small_scenario / "session_b", small_scenario / "prior_map.pcd"
    rec = recommended_thresholds()
    _, meta = load_checkpoint(default_weights_path())
    network_only = meta["training"]["threshold_sweep"]["network_only"]
    result = {}
    for name, method, cfg in (
        ("chamelion", "chamelion", rec),  # the default: network + evidence fusion
        ("network", "chamelion", network_only),  # the network alone at its own swept values
        ("occupancy", "occupancy", {}),
        ("visibility", "visibility", {}),
    ):
        run = out / f"run_{name}"
        detect(session, prior, run, DetectConfig(method=method, **cfg), force=True, align=False)
        result[name] = score_run(run, session, prior, keep_bev=False)
    return result


def _value(s, metric: str) -> float:
    return s.scan.iou if metric == "scan_iou" else s.map.f1


# One scenario's ranking of methods is not a property of the methods, and a classical detector
# that gets better must not fail these tests. So the shipped model's scores are held to a fixed
# floor under what they reach here (the figures: docs/benchmarks.md, "Held-out accuracy", the test
# suite's scenario), which a better detector clears as well, and may trail a classical detector by
# at most TOLERANCE instead of having to beat it.
FLOOR = {
    ("chamelion", "scan_iou"): 0.85,
    ("chamelion", "map_f1"): 0.85,
    ("network", "scan_iou"): 0.75,
    ("network", "map_f1"): 0.83,
}
TOLERANCE = 0.02


def _keeps_up(scores, name: str, other: str, metric: str) -> None:
    ours, theirs = _value(scores[name], metric), _value(scores[other], metric)
    assert ours >= theirs - TOLERANCE, (name, other, metric, ours, theirs)


@pytest.mark.slow
def test_chamelion_keeps_up_with_classical_detectors_on_scan_iou(scores):
    assert _value(scores["chamelion"], "scan_iou") >= FLOOR["chamelion", "scan_iou"]
    for other in ("occupancy", "visibility"):
        _keeps_up(scores, "chamelion", other, "scan_iou")


@pytest.mark.slow
def test_network_alone_on_scan_iou(scores):
    # With the free-space gate beside this scenario's map the visibility detector's scan IoU_PC is
    # ahead of the network alone's; fused, the two keep up with both. The network alone keeps up
    # with occupancy here, and with both on the map (below).
    assert _value(scores["network"], "scan_iou") >= FLOOR["network", "scan_iou"]
    _keeps_up(scores, "network", "occupancy", "scan_iou")
    _keeps_up(scores, "chamelion", "network", "scan_iou")


@pytest.mark.slow
@pytest.mark.parametrize("name", ["chamelion", "network"])
def test_chamelion_keeps_up_with_classical_detectors_on_map_f1(scores, name):
    assert _value(scores[name], "map_f1") >= FLOOR[name, "map_f1"]
    for other in ("occupancy", "visibility"):
        _keeps_up(scores, name, other, "map_f1")
