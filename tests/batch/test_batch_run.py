"""``run_batch`` over tiny sites: the same sites as ``track`` alone, in this process and on Ray; a
failing site does not stop the others; running again redoes only what is missing or failed."""

from __future__ import annotations

import json
import sys
from pathlib import Path

import pytest

from chamelion_cli.batch import plan_batch, run_batch
from chamelion_cli.track import SessionInput
from chamelion_cli.track.site import SiteManifest, read_manifest, write_manifest


def _record(output: Path) -> dict[str, dict]:
    data = json.loads((output / "batch.json").read_text())
    assert data["format"] == "chamelion-batch" and data["finished"] is True
    return {s["name"]: s for s in data["sites"]}


def _check_same_as_alone(kit, output: Path, reference_sites: dict[str, Path]) -> None:
    for name, alone in reference_sites.items():
        assert kit.site_outputs(output / name) == kit.site_outputs(alone), name


def test_sites_one_after_another_here_are_the_sites_track_makes_alone(
    scenario, reference_sites, kit, tmp_path, monkeypatch
):
    monkeypatch.setitem(sys.modules, "ray", None)  # with one worker Ray is never imported
    manifest = tmp_path / "fleet.toml"
    manifest.write_text(kit.manifest_text(scenario, "out", kit.SITES))
    seen: list[str] = []
    result = run_batch(manifest, notice=seen.append)
    output = tmp_path / "out"
    assert result.output == output and not result.failed
    assert [s.name for s in result.sites] == list(kit.SITES)
    assert all(s.status == "done" and s.sessions_done == s.sessions == 2 for s in result.sites)
    _check_same_as_alone(kit, output, reference_sites)
    record = _record(output)
    assert list(record) == list(kit.SITES)
    for entry in record.values():
        assert entry["status"] == "done" and entry["error"] is None and entry["seconds"] > 0
        assert entry["peak_rss_mb"] > 0 and entry["worker"].startswith("pid ")
    assert any(text.startswith("site south: done") for text in seen), seen
    assert sorted(p.name for p in output.iterdir()) == sorted([*kit.SITES, "batch.json"])


@pytest.mark.slow
def test_sites_side_by_side_on_a_local_ray_are_the_sites_track_makes_alone(
    scenario, reference_sites, kit, tmp_path
):
    manifest = tmp_path / "fleet.toml"
    manifest.write_text(kit.manifest_text(scenario, "out", kit.SITES))
    result = run_batch(manifest, workers=2)
    assert not result.failed and [s.status for s in result.sites] == ["done"] * 3
    _check_same_as_alone(kit, tmp_path / "out", reference_sites)
    record = _record(tmp_path / "out")
    assert record["north"]["worker"].startswith("pid ") and record["north"]["peak_rss_mb"] > 0
    import os

    # the sites ran in Ray's worker processes, not here
    assert all(f"pid {os.getpid()} " not in e["worker"] for e in record.values())


@pytest.mark.slow
def test_a_session_s_scans_across_workers_give_the_same_site(scenario, reference_sites, kit, tmp_path):
    manifest = tmp_path / "fleet.toml"
    manifest.write_text(kit.manifest_text(scenario, "out", {"north": kit.SITES["north"]}))
    result = run_batch(manifest, session_workers=2)
    assert not result.failed
    site = tmp_path / "out" / "north"
    assert kit.site_outputs(site) == kit.site_outputs(reference_sites["north"])
    assert json.loads((site / "session_2" / "run.json").read_text())["workers"]["workers"] == 2


@pytest.mark.slow
def test_a_site_whose_ray_worker_is_killed_runs_again_and_ends_as_made_alone(
    scenario, reference_sites, kit, tmp_path, monkeypatch
):
    import os
    import signal
    import threading
    import time

    from chamelion_cli.testhooks import PAUSE_AT, PAUSE_FILE

    manifest = tmp_path / "fleet.toml"
    manifest.write_text(kit.manifest_text(scenario, "out", {"north": kit.SITES["north"]}))
    marker = tmp_path / "paused.pid"
    # the worker stops once session 1 is recorded as mapped, and is killed there (SIGKILL: no clean-up)
    monkeypatch.setenv(PAUSE_AT, "track:1:mapped")
    monkeypatch.setenv(PAUSE_FILE, str(marker))
    killed: list[int] = []
    map_1 = tmp_path / "out" / "north" / "map_1.pcd"
    at_kill: list[int] = []

    def kill_the_worker() -> None:
        deadline = time.monotonic() + 120
        while time.monotonic() < deadline and not marker.is_file():
            time.sleep(0.05)
        if marker.is_file():
            pid = int(marker.read_text())
            os.kill(pid, signal.SIGKILL)
            killed.append(pid)
            at_kill.append(map_1.stat().st_mtime_ns)

    killer = threading.Thread(target=kill_the_worker)
    killer.start()
    result = run_batch(manifest, workers=2)
    killer.join()
    assert killed, "the site's worker never reached the pause point"
    (site,) = result.sites
    assert site.status == "done" and site.worker is not None and f"pid {killed[0]} " not in site.worker
    output = tmp_path / "out" / "north"
    # the retried task resumed the site (session 1's map kept) and it ends as made in one go
    assert map_1.stat().st_mtime_ns == at_kill[0]
    assert kit.site_outputs(output) == kit.site_outputs(reference_sites["north"])
    assert sorted(p.name for p in output.rglob(".*")) == []  # no temporaries left behind


@pytest.mark.slow
@pytest.mark.parametrize("workers", [1, 2])
def test_a_driver_stopped_mid_site_leaves_no_temporaries_and_the_rerun_finishes(
    scenario, reference_sites, kit, tmp_path, workers
):
    import os
    import signal
    import subprocess
    import time

    from chamelion_cli.testhooks import PAUSE_AT, PAUSE_FILE

    manifest = tmp_path / "fleet.toml"
    manifest.write_text(kit.manifest_text(scenario, "out", {"north": kit.SITES["north"]}))
    marker = tmp_path / "paused.pid"
    env = {**os.environ, PAUSE_AT: "track:1:mapped", PAUSE_FILE: str(marker)}
    command = [sys.executable, "-m", "chamelion_cli.cli", "batch", str(manifest), "--no-progress"]
    driver = subprocess.Popen([*command, "--workers", str(workers)], env=env, stderr=subprocess.PIPE)
    deadline = time.monotonic() + 120
    while time.monotonic() < deadline and not marker.is_file() and driver.poll() is None:
        time.sleep(0.05)
    assert marker.is_file(), "the site never reached the pause point"
    driver.send_signal(signal.SIGTERM)  # as `kill` or systemd stop it
    assert driver.wait(timeout=60) == 143, driver.stderr.read() if driver.stderr else ""
    output = tmp_path / "out"
    assert [s.status for s in read_manifest(output / "north").sessions] == ["mapped", "pending"]
    assert json.loads((output / "batch.json").read_text())["finished"] is False
    result = run_batch(manifest, workers=workers)
    assert not result.failed
    assert kit.site_outputs(output / "north") == kit.site_outputs(reference_sites["north"])
    assert sorted(p.relative_to(output).as_posix() for p in output.rglob(".*")) == []


def test_a_failed_site_is_reported_the_others_finish_and_a_rerun_redoes_only_it(
    scenario, reference_sites, kit, tmp_path, monkeypatch
):
    bad = tmp_path / "recordings" / "week2.mcap"
    bad.parent.mkdir()
    fix = kit.corrupt_copy(scenario, bad)
    sites = {"one": ("session_a",), "two": ("session_b",), "bad": ("session_a", str(bad))}
    manifest = tmp_path / "fleet.toml"
    manifest.write_text(kit.manifest_text(scenario, "out", sites))
    output = tmp_path / "out"

    result = run_batch(manifest)
    assert [s.name for s in result.failed] == ["bad"]
    error = result.failed[0].error
    assert error.startswith("session 2 (week2.mcap): ") and str(bad) in error and "truncated" in error, error
    assert "\n" not in error
    record = _record(output)
    assert [record[n]["status"] for n in ("one", "two", "bad")] == ["done", "done", "failed"]
    assert record["bad"]["error"] == error and record["bad"]["sessions_done"] == 1
    assert [s.status for s in read_manifest(output / "bad").sessions] == ["done", "pending"]

    before = {name: kit.mtimes(output / name) for name in sites}
    fix()
    assert [p.action for p in plan_batch(manifest)] == ["skip", "skip", "resume"]
    result = run_batch(manifest)
    assert not result.failed
    assert [(s.name, s.skipped) for s in result.sites] == [("one", True), ("two", True), ("bad", False)]
    # the finished sites were not touched, and the failed one kept its first session
    assert kit.mtimes(output / "one") == before["one"] and kit.mtimes(output / "two") == before["two"]
    for name in ("map_1.pcd", "map_1.free.npz", "bev_1.png"):
        assert (output / "bad" / name).stat().st_mtime_ns == before["bad"][name], name
    # and it ended as the site of the same two recordings made in one go
    alone = reference_sites["north"]
    for name in ("map_1.pcd", "map_2.pcd"):
        assert (output / "bad" / name).read_bytes() == (alone / name).read_bytes(), name
    record = _record(output)
    assert record["bad"]["status"] == "done" and record["bad"]["error"] is None
    assert record["one"]["skipped"] is True

    # a third run runs nothing at all
    def no_track(*args, **kwargs):
        raise AssertionError("a done site was run again")

    monkeypatch.setattr("chamelion_cli.batch.run.track", no_track)
    result = run_batch(manifest)
    assert all(s.skipped for s in result.sites)
    monkeypatch.undo()

    # a session appended to a site's list is added to it, its first one kept
    sites["one"] = ("session_a", "session_b")
    manifest.write_text(kit.manifest_text(scenario, "out", sites))
    assert [p.action for p in plan_batch(manifest)] == ["add", "skip", "skip"]
    result = run_batch(manifest, only=["one"])
    assert [(s.name, s.status, s.sessions_done) for s in result.sites] == [("one", "done", 2)]
    assert (output / "one" / "map_1.pcd").stat().st_mtime_ns == before["one"]["map_1.pcd"]
    assert kit.site_outputs(output / "one") == kit.site_outputs(alone)
    record = _record(output)
    assert record["two"]["skipped"] is True  # not run this time: what the last record said of it


def test_a_folder_holding_a_site_of_other_sessions_fails_untouched(scenario, kit, tmp_path):
    from chamelion_cli.track import site_options
    from chamelion_cli.track.site import SessionEntry

    output = tmp_path / "out"
    other = SiteManifest(site_options(), [SessionEntry(1, str(scenario / "session_b"))])
    (output / "north").mkdir(parents=True)
    write_manifest(output / "north", other)
    manifest = tmp_path / "fleet.toml"
    manifest.write_text(kit.manifest_text(scenario, "out", {"north": ("session_a",)}))
    before = kit.mtimes(output / "north")
    result = run_batch(manifest)
    assert [s.name for s in result.failed] == ["north"]
    assert "a site of other sessions than the manifest lists" in result.failed[0].error
    assert kit.mtimes(output / "north") == before


def test_track_passes_workers_to_detect_only_when_more_than_one(scenario, kit, tmp_path, monkeypatch):
    import functools

    from chamelion_cli.errors import InputError
    from chamelion_cli.track import pipeline, track

    calls: list[dict] = []

    class Called(Exception):
        pass

    @functools.wraps(pipeline.detect)  # the same signature: track reads detect's defaults from it
    def stand_in(*args, **kwargs):  # detect, recording how it was called (this is about the call)
        calls.append(dict(kwargs))
        raise Called

    sessions = [SessionInput(scenario / "session_a"), SessionInput(scenario / "session_b")]
    monkeypatch.setattr(pipeline, "detect", stand_in)
    with pytest.raises(Called):
        track(tmp_path / "one", sessions, **kit.OPTIONS)
    assert len(calls) == 1 and "workers" not in calls[0]  # one worker: detect is called as before
    with pytest.raises(Called):
        track(tmp_path / "one", sessions, workers=3, **kit.OPTIONS)  # resumed: session 1 is done
    assert len(calls) == 2 and calls[1]["workers"] == 3
    same = {k: v for k, v in calls[1].items() if k not in ("workers", "notice")}
    assert same == {k: v for k, v in calls[0].items() if k != "notice"}
    with pytest.raises(InputError, match="at least 1"):
        track(tmp_path / "three", sessions, workers=0, **kit.OPTIONS)
    assert not (tmp_path / "three").exists() and len(calls) == 2
