"""`chamelion track` through the CLI over three tiny sessions: the site, the history, --add, resuming."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest

from chamelion_cli.cli import run
from chamelion_cli.geometry.voxels import lookup_keys, pack_keys, voxel_coords
from chamelion_cli.io.pcd import read_pcd_header
from chamelion_cli.io.runbag import find_run_bag
from chamelion_cli.io.session import open_session
from chamelion_cli.mapping.free_space import read_free_space
from chamelion_cli.track.history import read_history


def _one_error_line(capsys) -> str:
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("chamelion: error: "), err
    return err[0]


def _manifest(site: Path) -> dict:
    return json.loads((site / "site.json").read_text())


def _new_points_in(run: Path, voxels: np.ndarray, voxel: float, origin: np.ndarray) -> int:
    """Scan points the run called new (1) that lie in one of ``voxels`` (history keys)."""
    found = 0
    for scan in open_session(find_run_bag(run), topic="/chamelion/scans"):
        new = scan.points_in_map()[np.asarray(scan.fields["change"]).reshape(-1) == 1]
        found += int(np.count_nonzero(lookup_keys(voxels, pack_keys(voxel_coords(new - origin, voxel))) >= 0))
    return found


def test_the_site_holds_every_session_s_map_run_history_and_report(reference_site, hidden):
    site = reference_site
    manifest = _manifest(site)
    assert [s["status"] for s in manifest["sessions"]] == ["done"] * 3
    assert manifest["format"] == "chamelion-site" and manifest["chamelion"]
    for k in (1, 2, 3):
        # every map has its free space, and the pair matches (detect would refuse it otherwise)
        read_free_space(site / f"map_{k}.free.npz", site / f"map_{k}.pcd")
        assert (site / f"bev_{k}.png").stat().st_size > 0
    for k in (2, 3):
        assert (site / f"session_{k}" / "run.json").is_file()
        run_json = json.loads((site / f"session_{k}" / "run.json").read_text())
        assert run_json["inputs"]["map"] == str(site / f"map_{k - 1}.pcd")
        updated = site / f"session_{k}" / "map_updated.pcd"
        assert (site / f"map_{k}.pcd").read_bytes() == updated.read_bytes()
    report = (site / "report.md").read_text()
    assert "| 2 | `session_b` | done |" in report and "![map after session 3](bev_3.png)" in report
    assert hidden(site) == []


def test_the_history_dates_what_each_session_removed_and_added(reference_site):
    site = reference_site
    history = read_history(site / "history.npz")
    stats = [s["stats"] for s in _manifest(site)["sessions"]]
    assert history.sessions == 3
    rows = [(k, st["voxels"], st["appeared"], st["removed"]) for k, st in enumerate(stats, start=1)]
    assert history.summary_rows() == rows
    assert rows[0][2] == rows[0][1] > 0  # session 1: every voxel of the prior appeared
    assert rows[1][3] == stats[1]["num_removed"] > 0  # what detect removed went in session 2
    # voxels still dated "removed in 2" hold none of map 3's points
    gone = history.keys[history.removed == 2]
    from chamelion_cli.io.pcd import read_pcd

    map3 = read_pcd(site / "map_3.pcd", points_dtype=np.float64).points
    keys3 = pack_keys(voxel_coords(map3 - history.origin, history.voxel))
    assert len(gone) and not np.isin(keys3, gone).any()


def test_session_3_does_not_flag_again_what_session_2_added(reference_site):
    site = reference_site
    if "source" not in read_pcd_header(site / "map_2.pcd").fields:
        pytest.skip("detect does not insert new points into map_updated.pcd (issue #22, part 3)")
    history = read_history(site / "history.npz")
    added = history.keys[history.first == 2]
    assert len(added) > 0, "session 2 added nothing to the map"
    flagged = [_new_points_in(site / f"session_{k}", added, history.voxel, history.origin) for k in (2, 3)]
    # session 3 sees the same world as session 2: what session 2 added is in map_2, not new again
    assert flagged[0] > 0 and flagged[1] <= 0.05 * flagged[0], flagged


def test_add_continues_a_site_and_ends_where_one_run_of_all_sessions_does(
    tiny_scenario, reference_site, tmp_path, track_args, site_outputs, three
):
    site = tmp_path / "site"
    assert run(track_args(tiny_scenario, site, *three[:2])) == 0
    assert [s["index"] for s in _manifest(site)["sessions"]] == [1, 2]
    assert run(["track", str(site), "--add", str(tiny_scenario / three[2]), "-q"]) == 0
    assert site_outputs(site) == site_outputs(reference_site)


def test_a_finished_site_run_again_is_left_as_it_is(
    tiny_scenario, reference_site, tmp_path, track_args, three
):
    site = tmp_path / "site"
    shutil.copytree(reference_site, site)
    # the copy names the reference's inputs; only the site folder differs
    before = {p.name: p.stat().st_mtime_ns for p in site.iterdir() if p.name != "report.md"}
    assert run(["track", str(site), "-q"]) == 0
    assert run(track_args(tiny_scenario, site, *three)) == 0
    after = {p.name: p.stat().st_mtime_ns for p in site.iterdir() if p.name != "report.md"}
    assert after == before


def test_options_and_sessions_of_a_site_are_kept(
    tiny_scenario, reference_site, tmp_path, capsys, track_args, site_outputs
):
    site = tmp_path / "site"
    shutil.copytree(reference_site, site)
    before = site_outputs(site)
    b = str(tiny_scenario / "session_b")
    cases = [
        (["track", str(site), "--add", b, "--method", "occupancy", "-q"], "the site was made with --method"),
        (track_args(tiny_scenario, site, "session_b", "session_a"), "is a site of other sessions"),
        (["track", str(tmp_path), "-q"], "is not a chamelion site (no site.json)"),
        (["track", str(site), "--add", b, "--poses", b, "--poses", b, "-q"], "--poses given 2 times"),
        (["track", str(site), "--add", str(tmp_path / "nowhere"), "-q"], "session not found"),
    ]
    for args, why in cases:
        assert run(args) == 2, args
        assert why in _one_error_line(capsys)
    assert site_outputs(site) == before


def test_force_starts_a_site_over_and_replaces_nothing_else(
    tiny_scenario, tmp_path, capsys, track_args, hidden
):
    photos = tmp_path / "photos"
    photos.mkdir()
    (photos / "beach.jpg").write_bytes(b"a photo")
    assert run(track_args(tiny_scenario, photos, "session_a", extra=("-f",))) == 2
    assert "not a chamelion site (no site.json)" in _one_error_line(capsys)
    assert [p.name for p in photos.iterdir()] == ["beach.jpg"]
    site = tmp_path / "site"
    assert run(track_args(tiny_scenario, site, "session_a", "session_b")) == 0
    assert run(track_args(tiny_scenario, site, "session_b", extra=("-f",))) == 0
    assert [Path(s["input"]).name for s in _manifest(site)["sessions"]] == ["session_b"]
    assert sorted(p.name for p in site.iterdir()) == [
        "bev_1.png", "history.csv", "history.npz", "map_1.free.npz", "map_1.pcd", "report.md", "site.json"
    ]  # fmt: skip
    assert hidden(tmp_path) == []
