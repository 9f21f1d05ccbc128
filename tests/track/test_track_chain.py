"""`chamelion track` over a scene that evolves over three sessions, each in its own odometry frame.

``simulate --sessions 3 --own-frames``: every later session's poses are off the map frame, so
detect must align it by itself; ``score SITE --truth`` then scores the chain. What session 2
added and session 3 still sees is not new again in session 3, and every map stays on the true
static world of its session.
"""

from __future__ import annotations

import json

import pytest

from chamelion_cli.cli import run
from chamelion_cli.io.pcd import read_pcd_header
from chamelion_cli.track.history import read_history


@pytest.mark.slow
def test_a_chain_in_own_frames_is_aligned_kept_and_not_flagged_again(tmp_path):
    scenario, site, score = tmp_path / "scenario", tmp_path / "site", tmp_path / "score"
    chain = ["--sessions", "3", "--frames", "10", "--seed", "201", "--own-frames", "-q"]
    assert run(["simulate", str(scenario), *chain]) == 0
    sessions = [str(scenario / f"session_{k}") for k in (1, 2, 3)]
    assert run(["track", *sessions, "-o", str(site), "--method", "visibility", "-q"]) == 0
    manifest = json.loads((site / "site.json").read_text())
    for entry in manifest["sessions"][1:]:
        assert entry["stats"]["pose_source"].startswith("aligned to the prior map"), entry["stats"]
    assert read_history(site / "history.npz").first.max() == 3  # sessions 2 and 3 both added voxels
    assert run(["score", str(site), "--truth", str(scenario), "-o", str(score), "--no-plots"]) == 0
    scored = {s["session"]: s for s in json.loads((score / "score.json").read_text())["sessions"]}
    # misplaced sessions would put their maps off the true surfaces
    assert all(scored[k]["map_accuracy"]["precision"] >= 0.95 for k in (1, 2, 3)), scored
    if "source" not in read_pcd_header(site / "map_2.pcd").fields:
        pytest.skip("detect does not insert new points into map_updated.pcd (issue #22, part 3)")
    again = scored[3]["reflagged"]
    assert again["points"] > 0 and again["rate"] <= 0.05, again  # issue 22's target
