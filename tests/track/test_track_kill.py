"""A killed `chamelion track` resumes: the next run finishes it, and the site is what one run makes.

The run is a real child process (``python -m chamelion_cli.cli track ...``) killed with SIGKILL
(nothing of its own clean-up runs) at named points of its steps (:mod:`chamelion_cli.testhooks`:
between build-map's two writes, after a step was recorded in site.json, between map_K.pcd and its
free space) or while detect writes a run. The same command run again must skip what was finished,
redo what was cut short, leave no temporaries, and end with the outputs of an uninterrupted run.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from chamelion_cli.cli import run
from chamelion_cli.testhooks import PAUSE_AT, PAUSE_FILE

CLI = [sys.executable, "-m", "chamelion_cli.cli"]


def _kill_at(args: list[str], point: str, tmp_path: Path) -> int:
    """Start ``chamelion`` with ``args``, SIGKILL it when it reaches pause ``point``; return its pid."""
    marker = tmp_path / "paused"
    env = {**os.environ, PAUSE_AT: point, PAUSE_FILE: str(marker)}
    proc = subprocess.Popen([*CLI, *args], env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    deadline = time.monotonic() + 120
    while not marker.exists():
        assert proc.poll() is None, proc.communicate()
        assert time.monotonic() < deadline, f"{point} never reached"
        time.sleep(0.02)
    proc.send_signal(signal.SIGKILL)
    proc.communicate(timeout=60)
    assert proc.returncode == -signal.SIGKILL
    return proc.pid


def _kill_while_writing(args: list[str], site: Path, name: str, delay: float) -> None:
    """SIGKILL ``chamelion`` ``delay`` s after a temporary of output ``name`` appears in ``site``."""
    proc = subprocess.Popen([*CLI, *args], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    deadline = time.monotonic() + 120
    prefix = f".{name}.{proc.pid}."
    while not (site.is_dir() and any(p.startswith(prefix) for p in os.listdir(site))):
        assert proc.poll() is None, proc.communicate()
        assert time.monotonic() < deadline, "no temporary output appeared"
        time.sleep(0.005)
    time.sleep(delay)
    proc.send_signal(signal.SIGKILL)
    proc.communicate(timeout=60)


def _resume_and_compare(args, site, reference_site, site_outputs, hidden) -> None:
    assert run(args) == 0  # the same command again
    assert hidden(site.parent) == []
    assert site_outputs(site) == site_outputs(reference_site)


def test_a_run_killed_between_a_map_and_its_free_space_resumes(
    tiny_scenario, reference_site, tmp_path, track_args, three, site_outputs, hidden
):
    site = tmp_path / "site"
    args = track_args(tiny_scenario, site, *three)
    _kill_at(args, "track:2:map-written", tmp_path)
    manifest = (site / "site.json").read_text()
    assert '"status": "detected"' in manifest and (site / "map_2.pcd").is_file()
    _resume_and_compare(args, site, reference_site, site_outputs, hidden)


@pytest.mark.slow
@pytest.mark.parametrize(
    "point",
    ["build-map:between-writes", "track:1:mapped", "track:2:detected", "track:3:mapped", "track:3:done"],
)
def test_a_run_killed_after_any_step_resumes(
    tiny_scenario, reference_site, tmp_path, track_args, three, site_outputs, hidden, point
):
    site = tmp_path / "site"
    args = track_args(tiny_scenario, site, *three)
    _kill_at(args, point, tmp_path)
    _resume_and_compare(args, site, reference_site, site_outputs, hidden)


@pytest.mark.slow
@pytest.mark.parametrize("delay", [0.0, 0.5])
def test_a_run_killed_while_detect_writes_resumes(
    tiny_scenario, reference_site, tmp_path, track_args, three, site_outputs, hidden, delay
):
    site = tmp_path / "site"
    args = track_args(tiny_scenario, site, *three)
    _kill_while_writing(args, site, "session_3", delay)
    assert any(p.name.startswith(".session_3.") for p in site.iterdir()) or (site / "session_3").is_dir()
    _resume_and_compare(args, site, reference_site, site_outputs, hidden)


@pytest.mark.slow
def test_an_added_session_killed_halfway_resumes_with_the_site_command(
    tiny_scenario, reference_site, tmp_path, track_args, three, site_outputs, hidden
):
    site = tmp_path / "site"
    assert run(track_args(tiny_scenario, site, *three[:2])) == 0
    add = ["track", str(site), "--add", str(tiny_scenario / three[2]), "-q"]
    _kill_at(add, "track:3:detected", tmp_path)
    _resume_and_compare(["track", str(site), "-q"], site, reference_site, site_outputs, hidden)


@pytest.mark.slow
def test_a_run_stopped_by_sigterm_cleans_up_and_resumes(
    tiny_scenario, reference_site, tmp_path, track_args, three, site_outputs, hidden
):
    site = tmp_path / "site"
    args = track_args(tiny_scenario, site, *three)
    proc = subprocess.Popen([*CLI, *args], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    deadline = time.monotonic() + 120
    while not (site.is_dir() and any(p.startswith(f".session_2.{proc.pid}.") for p in os.listdir(site))):
        assert proc.poll() is None, proc.communicate()
        assert time.monotonic() < deadline, "detect never started"
        time.sleep(0.005)
    proc.send_signal(signal.SIGTERM)
    _, err = proc.communicate(timeout=60)
    assert proc.returncode == 143 and err.strip().splitlines()[-1] == "chamelion: terminated", err
    assert hidden(tmp_path) == []  # its temporaries went with it
    statuses = [s["status"] for s in json.loads((site / "site.json").read_text())["sessions"]]
    assert statuses == ["done", "pending", "pending"]  # session 1 kept, session 2 not half done
    _resume_and_compare(args, site, reference_site, site_outputs, hidden)
