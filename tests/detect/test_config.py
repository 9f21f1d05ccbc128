"""DetectConfig: one place for defaults, recommended values where none were given, no silent options;
FrameProcessor.process is infer + decide."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from chamelion_cli.cli import run
from chamelion_cli.detect.config import FALLBACK, RECOMMENDABLE, DetectConfig, MapUpdateConfig
from chamelion_cli.detect.decision import decide
from chamelion_cli.detect.detectors.base import get_detector
from chamelion_cli.detect.map_update import LogOddsMap
from chamelion_cli.detect.pipeline import detect
from chamelion_cli.detect.processor import FrameProcessor
from chamelion_cli.errors import InputError


def test_a_mistyped_option_is_an_error(tmp_path):
    with pytest.raises(TypeError):
        DetectConfig(tau_scann=0.5)  # type: ignore[call-arg]
    with pytest.raises(TypeError):
        detect(tmp_path / "s", tmp_path / "m.pcd", tmp_path / "o", tau_scan=0.5)  # type: ignore[call-arg]
    with pytest.raises(InputError, match="unknown option"):
        detect(
            tmp_path / "s",
            tmp_path / "m.pcd",
            tmp_path / "o",
            DetectConfig("occupancy", options={"bogus": 1}),
        )


def test_unset_values_take_the_recommendation_then_the_fallback():
    cfg = DetectConfig(tau_scan=0.6)
    assert all(getattr(cfg, k) is None for k in RECOMMENDABLE if k != "tau_scan")
    got = cfg.resolved({"tau_scan": 0.3, "tau_map": 0.8})
    assert (got.tau_scan, got.tau_map) == (0.6, 0.8)  # given wins, then the recommendation
    assert {k: getattr(got, k) for k in RECOMMENDABLE if k not in ("tau_scan", "tau_map")} == {
        k: v for k, v in FALLBACK.items() if k not in ("tau_scan", "tau_map")
    }
    assert got.resolved({"tau_scan": 0.1}) == got  # a resolved config stays as it is
    with pytest.raises(InputError, match="obs_min"):
        DetectConfig(prior=0.35).resolved({"obs_min": 0.38})  # checked again once resolved


def test_defaults_are_written_once():
    # the filter's defaults are DetectConfig's, the CLI shows DetectConfig's
    plain = MapUpdateConfig()
    assert DetectConfig().map_update() == plain
    assert {k: FALLBACK[k] for k in ("tau_map", "obs_min", "obs_max")} == {
        "tau_map": plain.tau_map,
        "obs_min": plain.obs_min,
        "obs_max": plain.obs_max,
    }
    assert (
        DetectConfig.default("max_range") == 50.0 and DetectConfig.default("tau_scan") == FALLBACK["tau_scan"]
    )


def test_detect_help_shows_the_config_defaults(capsys):
    assert run(["detect", "--help"]) == 0
    text = " ".join(capsys.readouterr().out.split())
    for name in ("max_range", "prior", "clamp_max", "fuse_map_range"):
        assert f"Default: {DetectConfig.default(name):g}" in text.replace("│ ", "").replace(" │", ""), name


@pytest.mark.parametrize("fusion", [{"fuse_scan": 0.5, "fuse_map": 1.0}, {"fuse_scan": 0.0, "fuse_map": 0.0}])
def test_process_is_infer_then_decide(scene, fusion):
    cfg = DetectConfig(method="occupancy", tau_change=0.3, **fusion)
    one = FrameProcessor(scene.prior, get_detector("occupancy"), cfg)
    two = FrameProcessor(scene.prior, get_detector("occupancy"), cfg)
    assert (one.fusion is not None) == (fusion["fuse_map"] > 0) and one.config == two.config
    state = LogOddsMap(two.work_map.num_points, two.config.map_update())
    for scan in scene.scans:
        res = one.process(scan)
        d = decide(two.infer(two.make_frame(scan)), two.config, state)
        np.testing.assert_array_equal(res.change, d.change)
        np.testing.assert_array_equal(res.p_change, d.p_change)
        np.testing.assert_array_equal(res.confidence, d.confidence)
        assert res.num_observed == d.num_observed
    np.testing.assert_array_equal(one.map_state.log_odds, state.log_odds)


def test_decide_refuses_a_config_the_outputs_cannot_answer(scene):
    proc = FrameProcessor(scene.prior, get_detector("occupancy"), DetectConfig("occupancy", fuse_map=1.0))
    outputs = proc.infer(proc.make_frame(scene.scans[0]))
    with pytest.raises(ValueError, match="limited to"):
        decide(outputs, dataclasses.replace(proc.config, fuse_map_range=5.0), proc.map_state)
    with pytest.raises(ValueError, match="resolve"):
        decide(outputs, DetectConfig("occupancy"), proc.map_state)
