"""simulate -> detect -> score through the CLI on the small simulated site scenario.

The scenario comes from the shared ``small_scenario`` fixture (the function behind
``chamelion simulate``, made once per test worker); detect and score run through the CLI.
"""

from __future__ import annotations

import json

import numpy as np
import pytest

from chamelion_cli.cli import run
from chamelion_cli.io.pcd import read_pcd
from chamelion_cli.io.session import open_session

# Lower bounds under what each method reaches on this 20-frame scenario (measured: occupancy IoU 0.32,
# PR 0.998, RR 0.59; visibility IoU 0.45, PR 0.997, RR 0.28-0.40 as the simulator evolved) and far
# above what a detector that says "nothing changed" (IoU 0, RR 0) or "everything changed"
# (IoU ~0.001, PR 0) gets.
PLAUSIBLE = {
    "occupancy": {"iou": 0.2, "pr": 0.98, "rr": 0.3},
    "visibility": {"iou": 0.25, "pr": 0.98, "rr": 0.2},
}


@pytest.fixture(scope="module")
def scored(small_scenario, tmp_path_factory):
    root = tmp_path_factory.mktemp("detect_sim")
    sc = small_scenario
    runs = {}
    for method in PLAUSIBLE:
        rd = root / method
        code = run(
            [
                "detect",
                str(sc / "session_b"),
                "--map",
                str(sc / "prior_map.pcd"),
                "-o",
                str(rd),
                "--method",
                method,
                "-q",
            ]
        )
        assert code == 0
        runs[method] = rd
    code = run(
        ["score", *map(str, runs.values()), "--session", str(sc / "session_b"),
         "--map", str(sc / "prior_map.pcd"), "-o", str(root / "scores")]
    )  # fmt: skip
    assert code == 0
    return sc, root, runs


def test_outputs_and_input_order(scored):
    sc, _, runs = scored
    src = list(open_session(sc / "session_b"))
    prior = read_pcd(sc / "prior_map.pcd")
    for rd in runs.values():
        out = list(open_session(rd / "bag", topic="/chamelion/scans"))
        assert [s.stamp_ns for s in out] == [s.stamp_ns for s in src]
        for a, b in zip(src, out, strict=True):
            np.testing.assert_array_equal(b.points, a.points)
            np.testing.assert_array_equal(b.fields["intensity"], a.fields["intensity"])
            assert (b.fields["change"][~a.valid] == 255).all()
        labels = read_pcd(rd / "map_labels.pcd")
        np.testing.assert_array_equal(labels.points, prior.points)
        kept = read_pcd(rd / "map_updated.pcd")
        assert int(np.count_nonzero(kept.fields["source"] == 0)) == int(
            np.count_nonzero(labels.fields["change"] == 0)
        )
        assert "label" not in kept.fields


def test_scores_in_plausible_range(scored):
    _, root, runs = scored
    for method, rd in runs.items():
        s = json.loads((root / "scores" / rd.name / "score.json").read_text())
        assert s["method"] == method
        assert s["scan"]["tc"] > 0 and s["map"]["removed_nc"] > 0
        lo = PLAUSIBLE[method]
        assert s["scan"]["iou"] > lo["iou"], (method, s["scan"])
        assert s["map"]["pr"] > lo["pr"], (method, s["map"])
        assert s["map"]["rr"] > lo["rr"], (method, s["map"])
        # unlabelled ground truth (high-dynamic pedestrians) is left out, not counted as static
        assert s["scan"]["ignored"] > 0
        assert s["timings"]["scans_per_second"] > 0
        for png in ("iou_per_frame.png", "map_bev.png", "scans_bev.png"):
            assert (root / "scores" / rd.name / png).stat().st_size > 5000
    table = (root / "scores" / "comparison.md").read_text()
    assert "| occupancy |" in table and "| visibility |" in table
