"""`chamelion tune` end to end on a tiny simulated scenario (site, 16 beams, 4 frames a session).

The replayed decision is exactly what `detect` writes for the same values; the chosen values come
from the grid and land in the named model's metadata with --apply (the shipped model untouched);
bad input fails with one line.
"""

from __future__ import annotations

import hashlib
import json
import shutil
from pathlib import Path

import numpy as np
import pytest

from chamelion_cli.cli import run
from chamelion_cli.detect.config import DetectConfig
from chamelion_cli.detect.detectors.learned import default_weights_path, recommended_thresholds
from chamelion_cli.detect.pipeline import detect
from chamelion_cli.detect.tune import Grid, record, replay, replay_labels, setting
from chamelion_cli.io.pcd import read_pcd, write_pcd
from chamelion_cli.io.runbag import read_run_scans
from chamelion_cli.model.checkpoint import metadata_path, read_metadata
from chamelion_cli.score.compare import score_run

pytestmark = pytest.mark.skipif(not default_weights_path().is_file(), reason="shipped weights not built yet")

# Not the model's recommended values, so the run below cannot pass by taking those.
VALUES = {"tau_scan": 0.9, "tau_change": 0.3, "tau_map": 0.3, "obs_min": 0.3, "obs_max": 0.9}
FUSED = {"fuse_scan": 0.25, "fuse_map": 2.0}


@pytest.fixture(scope="module")
def scenario(tmp_path_factory) -> Path:
    from chamelion_cli.sim import simulate_scenario

    out = tmp_path_factory.mktemp("tune") / "site_vlp16"
    simulate_scenario(out, scene="site", sensor="vlp16", seed=3, frames=4)
    return out


@pytest.fixture
def model(tmp_path) -> Path:
    """A copy of the shipped model, for --apply to write into."""
    for suffix in (".pt", ".json"):
        shutil.copy(default_weights_path().with_suffix(suffix), tmp_path / f"model{suffix}")
    return tmp_path / "model.pt"


def _options(model: Path) -> dict:
    return {"model": str(model), "threads": 1}


@pytest.mark.slow
@pytest.mark.parametrize("fusion", [True, False])
def test_replayed_decision_is_what_detect_writes(scenario, model, tmp_path, fusion):
    base = DetectConfig(method="chamelion", options=_options(model), fuse_scan=0.0, fuse_map=1.0)
    rec = record(scenario, base, fusion=True)
    values = {**VALUES, **(FUSED if fusion else {"fuse_scan": 0.0, "fuse_map": 0.0})}
    changes, map_labels = replay_labels(rec, setting(base, **values))
    rd = tmp_path / "run"
    config = DetectConfig(method="chamelion", options=_options(model), **values)
    summary = detect(scenario / "session_b", scenario / "prior_map.pcd", rd, config, align=False)
    assert summary.free_space is not None  # the gate ran, in both
    written = [change for _, _, change in read_run_scans(rd)]
    assert len(written) == len(changes) == 4
    for got, want in zip(written, changes, strict=True):
        np.testing.assert_array_equal(got, want)
    np.testing.assert_array_equal(read_pcd(rd / "map_labels.pcd").fields["change"], map_labels)
    assert any((c == 1).any() for c in changes) and (map_labels == 2).any()  # not an empty answer
    # and the counts the sweep scores are `chamelion score`'s
    scan, mapc = replay(rec, setting(base, **values))
    scored = score_run(rd, scenario / "session_b", scenario / "prior_map.pcd", keep_bev=False)
    assert scan.iou == pytest.approx(scored.scan.iou, abs=1e-12)
    assert mapc.f1 == pytest.approx(scored.map.f1, abs=1e-12)


def _digest(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


@pytest.mark.slow
def test_tune_chooses_from_the_grid_and_applies(scenario, model, tmp_path, capsys):
    shipped = metadata_path(default_weights_path())
    before = _digest(shipped)
    out = tmp_path / "sweep.json"
    code = run(
        ["tune", str(scenario), "--model", str(model), "--opt", "threads=1", "--json", str(out), "--apply"]
    )
    assert code == 0
    printed = capsys.readouterr().out
    assert "| tau_change | tau_scan 0.7 |" in printed and "recommended: tau_scan" in printed
    training = read_metadata(model)["training"]
    chosen, sweep = training["recommended_thresholds"], training["threshold_sweep"]
    grid = Grid()
    assert chosen["tau_scan"] in grid.scan_taus and chosen["tau_change"] in grid.change_taus
    assert chosen["tau_map"] in grid.map_taus
    assert (chosen["obs_min"], chosen["obs_max"]) in grid.obs_bounds
    assert chosen["fuse_scan"] in grid.fuse_scans and chosen["fuse_map"] in grid.fuse_maps
    assert sweep == json.loads(out.read_text())
    assert chosen == {k: sweep[k] for k in chosen} and sweep["scenarios"] == ["site_vlp16"]
    assert set(sweep["network_only"]) == set(chosen) and sweep["network_only"]["fuse_map"] == 0.0
    assert recommended_thresholds(model) == chosen  # what detect --model takes from now on
    assert read_metadata(model)["weights_sha256"] == _digest(model)  # the weights file untouched
    assert _digest(shipped) == before


def test_tune_bad_input_fails_with_one_line(scenario, model, tmp_path, capsys):
    def err(*args: str) -> str:
        assert run(["tune", *args]) == 2
        text = capsys.readouterr().err
        assert text.startswith("chamelion: error:") and len(text.strip().splitlines()) == 1, text
        return text

    before = _digest(metadata_path(model))
    assert "scenario folders or --seeds" in err()
    assert "no such scenario folder" in err(str(tmp_path / "missing"))
    assert "not a scenario" in err(str(tmp_path))
    assert "comma-separated integers" in err("--seeds", "201,x", "--work", str(tmp_path))
    assert "--work" in err("--seeds", "201")
    assert "--model" in err(str(scenario), "--apply")
    assert "not found" in err(str(scenario), "--apply", "--model", str(tmp_path / "none.pt"))
    assert "unknown detection method" in err(str(scenario), "--method", "nope")
    assert "unknown option" in err(str(scenario), "--opt", "bogus=1")
    # a map without ground truth
    bare = tmp_path / "bare"
    shutil.copytree(scenario / "session_b", bare / "session_b")
    write_pcd(bare / "prior_map.pcd", read_pcd(scenario / "prior_map.pcd").points)
    assert "label" in err(str(bare), "--model", str(model))
    assert _digest(metadata_path(model)) == before
