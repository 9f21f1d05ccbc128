"""A first end-to-end check of the simulator output (the thorough tests live beside this file)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from chamelion_cli.io.pcd import read_pcd


def test_small_scenario_writes_every_file(small_scenario: Path) -> None:
    summary = json.loads((small_scenario / "scenario.json").read_text())
    for name in summary["files"]:
        assert (small_scenario / name).exists(), name
    prior = read_pcd(small_scenario / "prior_map.pcd")
    labels = np.asarray(prior.fields["label"])
    assert set(np.unique(labels)) <= {0, 2}
    assert (labels == 2).any()
    raw = read_pcd(small_scenario / "prior_map_raw.pcd")
    assert (np.asarray(raw.fields["label"]) == 251).any()
    assert summary["labels"]["session_b"].get("1", 0) > 0
