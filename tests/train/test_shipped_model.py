"""The shipped default weights: they load, and detect with them beats both classical detectors.

The scenario is the shared ``small_scenario`` (simulated site, os1-32, seed 0): a seed never used
to train the shipped model (training used seeds 101-108, see docs/model-card.md), with real
multi-session ground truth that training never saw.
"""

from __future__ import annotations

from pathlib import Path

import pytest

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
    assert set(rec) == {"tau_scan", "tau_change", "tau_map", "obs_min", "obs_max"}
    assert all(0.0 <= v <= 1.0 for v in rec.values())
    assert rec["obs_min"] < 0.4 < rec["obs_max"]  # both kinds of vote count with the default prior
    # the sweep that chose them is recorded with them
    assert meta["training"]["threshold_sweep"]["tau_map"] == rec["tau_map"]


@pytest.fixture(scope="module")
def scores(small_scenario: Path, tmp_path_factory) -> dict:
    """Each method run end to end on session B and scored against the ground truth."""
    out = tmp_path_factory.mktemp("shipped")
    session, prior = small_scenario / "session_b", small_scenario / "prior_map.pcd"
    rec = recommended_thresholds()
    result = {}
    for method in ("chamelion", "occupancy", "visibility"):
        cfg = rec if method == "chamelion" else {}
        run = out / f"run_{method}"
        detect(session, prior, run, method=method, force=True, align=False, **cfg)
        result[method] = score_run(run, session, prior, keep_bev=False)
    return result


def _value(s, metric: str) -> float:
    return s.scan.iou if metric == "scan_iou" else s.map.f1


@pytest.mark.slow
def test_chamelion_beats_classical_detectors_on_scan_iou(scores):
    ch = _value(scores["chamelion"], "scan_iou")
    for other in ("occupancy", "visibility"):
        assert ch > _value(scores[other], "scan_iou"), (other, ch, _value(scores[other], "scan_iou"))


@pytest.mark.slow
def test_chamelion_beats_classical_detectors_on_map_f1(scores):
    ch = _value(scores["chamelion"], "map_f1")
    for other in ("occupancy", "visibility"):
        assert ch > _value(scores[other], "map_f1"), (other, ch, _value(scores[other], "map_f1"))
