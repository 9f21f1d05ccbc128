"""The shipped default weights: they load, and detect with them beats both classical detectors,
with the recommended evidence fusion (the default); the network alone beats them on the map.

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


@pytest.mark.slow
def test_chamelion_beats_classical_detectors_on_scan_iou(scores):
    ch = _value(scores["chamelion"], "scan_iou")
    for other in ("occupancy", "visibility"):
        assert ch > _value(scores[other], "scan_iou"), (other, ch, _value(scores[other], "scan_iou"))


@pytest.mark.slow
def test_network_alone_on_scan_iou(scores):
    # With the free-space gate beside this scenario's map the visibility detector's scan IoU_PC
    # rose above the network alone's here (0.828 against 0.799 on 2026-12-20); fused, the two
    # beat both. The network alone still beats occupancy, and both on the map (below).
    net = _value(scores["network"], "scan_iou")
    assert net > _value(scores["occupancy"], "scan_iou")
    assert _value(scores["chamelion"], "scan_iou") > max(net, _value(scores["visibility"], "scan_iou"))


@pytest.mark.slow
@pytest.mark.parametrize("name", ["chamelion", "network"])
def test_chamelion_beats_classical_detectors_on_map_f1(scores, name):
    ch = _value(scores[name], "map_f1")
    for other in ("occupancy", "visibility"):
        assert ch > _value(scores[other], "map_f1"), (other, ch, _value(scores[other], "map_f1"))
