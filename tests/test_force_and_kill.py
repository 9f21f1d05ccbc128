"""What ``--force`` may replace, and what a killed run leaves, through the real CLI.

``--force`` replaces only a previous output of the same command: never an input of the call, a
folder holding one, the current directory or a folder above it, or anything that is not that
command's output. A run stopped by SIGTERM removes its temporaries and exits 143; one stopped by
SIGKILL leaves them, and the next run of the same command removes them. Either way every final
name holds the complete old output or the complete new one (docs/guarantees.md).

The kill tests start ``python -m chamelion_cli.cli`` as a child process and signal it at several
points: during start-up, as soon as its temporary output folder appears, and a while after.
"""

from __future__ import annotations

import hashlib
import json
import os
import re
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from chamelion_cli.cli import run

CLI = [sys.executable, "-m", "chamelion_cli.cli"]
FRAMES = 3  # scans a session of the tiny scenarios


def _digest(path: Path) -> str:
    data = path.read_bytes()
    if path.name == "scenario.json":  # its timing differs from run to run
        summary = json.loads(data)
        summary.pop("timing", None)
        summary.pop("scans_per_s", None)
        data = json.dumps(summary, sort_keys=True).encode()
    elif path.name in ("run.json", "frames.csv"):  # seconds per stage: only that it is there
        data = b""
    return hashlib.sha256(data).hexdigest()


def _tree(root: Path) -> dict[str, str]:
    """Every file under ``root`` (hidden ones included) by relative name, with its content hash."""
    return {p.relative_to(root).as_posix(): _digest(p) for p in sorted(root.rglob("*")) if p.is_file()}


def _hidden(folder: Path) -> list[str]:
    return sorted(p.name for p in folder.iterdir() if p.name.startswith("."))


def _one_error_line(capsys) -> str:
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("chamelion: error: "), err
    return err[0]


@pytest.fixture(scope="module")
def tiny(tmp_path_factory) -> Path:
    """A scenario of FRAMES scans a session, and its prior map with free space in a folder of its own."""
    from chamelion_cli.sim import simulate_scenario

    root = tmp_path_factory.mktemp("force")
    simulate_scenario(root / "scenario", frames=FRAMES, seed=0)
    (root / "maps").mkdir()
    shutil.copy(root / "scenario" / "prior_map.pcd", root / "maps" / "prior.pcd")
    shutil.copy(root / "scenario" / "prior_map.free.npz", root / "maps" / "prior.free.npz")
    return root


# -- --force -----------------------------------------------------------------------------------


def _detect_args(tiny: Path, out: str | Path, *extra: str) -> list[str]:
    session = tiny / "scenario" / "session_b"
    return ["detect", str(session), "--map", str(tiny / "maps" / "prior.pcd"), "-o", str(out), "-q", *extra]


@pytest.mark.parametrize(
    ("out", "cwd", "why"),
    [
        ("scenario/session_b", None, "it is an input of this call"),
        ("maps", None, "it holds .*prior.pcd, an input of this call"),
        ("scenario", None, "it holds .*session_b, an input of this call"),
        ("photos", None, r"it exists and is not a chamelion detect run \(no run.json\)"),
        (".", "photos", "it is the current directory"),
        ("..", "photos/2023", "it holds the current directory"),
    ],
)
def test_detect_force_refuses_what_is_not_a_previous_run(tiny, tmp_path, monkeypatch, capsys, out, cwd, why):
    photos = tiny / "photos" / "2023"
    photos.mkdir(parents=True, exist_ok=True)
    (photos / "beach.jpg").write_bytes(b"\xff\xd8 a photo")
    (tiny / "photos" / "notes.txt").write_text("keep me")
    if cwd is not None:
        monkeypatch.chdir(tiny / cwd)
    target = out if cwd is not None else tiny / out
    before = _tree(tiny)
    assert run(_detect_args(tiny, target, "-f")) == 2
    line = _one_error_line(capsys)
    assert "refusing to replace" in line
    assert re.search(why, line), line
    assert _tree(tiny) == before  # byte for byte, and no temporary or moved-aside folder anywhere
    assert not [p for p in tiny.rglob(".*")]  # not even an empty one


def test_detect_force_replaces_a_previous_run(tiny, tmp_path, capsys):
    out = tmp_path / "run"
    assert run(_detect_args(tiny, out, "--method", "visibility")) == 0
    first = _tree(out)
    assert "run.json" in first
    assert run(_detect_args(tiny, out, "--method", "occupancy")) == 2
    assert "exists (use --force" in _one_error_line(capsys)
    assert _tree(out) == first
    assert run(_detect_args(tiny, out, "--method", "occupancy", "-f")) == 0
    assert json.loads((out / "run.json").read_text())["method"] == "occupancy"
    assert _hidden(tmp_path) == [] and set(_tree(out)) == set(first)


def test_simulate_force_refuses_a_foreign_folder_and_the_working_directory(tmp_path, monkeypatch, capsys):
    mine = tmp_path / "mine"
    mine.mkdir()
    (mine / "thesis.tex").write_text("years of work")
    assert run(["simulate", str(mine), "--frames", "1", "--force", "-q"]) == 2
    assert "not a chamelion simulate scenario (no scenario.json)" in _one_error_line(capsys)
    monkeypatch.chdir(mine)
    assert run(["simulate", ".", "--frames", "1", "--force", "-q"]) == 2
    assert "it is the current directory" in _one_error_line(capsys)
    assert _tree(tmp_path) == {"mine/thesis.tex": _digest(mine / "thesis.tex")}


def test_build_map_force_refuses_inputs_and_foreign_files(tiny, tmp_path, capsys):
    session = str(tiny / "scenario" / "session_a")
    poses = tmp_path / "poses.tum"
    shutil.copy(tiny / "scenario" / "poses_a.tum", poses)
    (tmp_path / "notes.txt").write_text("not a map")
    (tmp_path / "db").mkdir()
    (tmp_path / "db" / "list.txt").write_text("not a database")
    (tmp_path / "m.free.npz").write_text("not free space")
    before = _tree(tmp_path)
    cases = [
        (["-o", str(poses), "--poses", str(poses)], "it is an input of this call"),
        (["-o", str(tmp_path / "notes.txt")], r"not a PCD map \(no PCD header\)"),
        (["-o", str(tmp_path / "new.pcd"), "--objects", str(tmp_path / "db")], "not an object database"),
        (["-o", str(tmp_path / "m.pcd")], "m.free.npz: it exists and is not a free-space file"),
    ]
    for extra, why in cases:
        assert run(["build-map", session, "--hd-removal", "none", "-q", "-f", *extra]) == 2
        line = _one_error_line(capsys)
        assert re.search(why, line), line
    assert _tree(tmp_path) == before


def test_augment_train_and_align_force_refuse_inputs_and_foreign_outputs(tiny, tmp_path, capsys):
    db = tmp_path / "objects"
    db.mkdir()
    (db / "index.json").write_text("{}")
    (tmp_path / "photos").mkdir()
    (tmp_path / "photos" / "a.jpg").write_bytes(b"jpg")
    (tmp_path / "set").mkdir()
    (tmp_path / "set" / "manifest.json").write_text("{}")
    (tmp_path / "set" / "model.pt").write_bytes(b"PK\x03\x04 an earlier model")
    (tmp_path / "notes.txt").write_text("mine")
    (tmp_path / "m.pt").write_bytes(b"PK\x03\x04 a model")
    (tmp_path / "m.json").write_text('{"my": "settings"}')
    session, prior = str(tiny / "scenario" / "session_b"), str(tiny / "maps" / "prior.pcd")
    before = _tree(tmp_path)
    augment = ["augment", session, "--map", prior, "--objects", str(db), "-f", "-o"]
    train = ["train", str(tmp_path / "set"), "--epochs", "1", "-f", "-o"]
    align = ["align", session, "--map", prior, "-q", "-f", "-o"]
    cases = [
        ([*augment, str(db)], "it is an input of this call"),
        ([*augment, str(tmp_path / "photos")], "not a chamelion training directory (no manifest.json)"),
        ([*train, str(tmp_path / "set" / "model.pt")], "it is inside"),
        ([*train, str(tmp_path / "m.pt")], "m.json: it exists and is not checkpoint metadata"),
        ([*align, prior], "it is an input of this call"),
        ([*align, str(tmp_path / "notes.txt")], "not a TUM poses file"),
    ]
    for args, why in cases:
        assert run(args) == 2, args
        line = _one_error_line(capsys)
        assert why in line, line
    assert _tree(tmp_path) == before


# -- killed runs -------------------------------------------------------------------------------


def _start(args: list[str], cwd: Path) -> subprocess.Popen:
    return subprocess.Popen([*CLI, *args], cwd=cwd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


def _signal_at(proc: subprocess.Popen, folder: Path, name: str, when: str, sig: int) -> None:
    """Send ``sig`` to ``proc`` at ``when``: "start+S" (S seconds after the start) or "temp+S" (S
    seconds after a temporary of output ``name`` appeared in ``folder``)."""
    point, seconds = when.split("+")
    if point == "temp":
        prefix = f".{name}.{proc.pid}."
        deadline = time.monotonic() + 120
        while not any(p.startswith(prefix) for p in os.listdir(folder)):
            assert proc.poll() is None, proc.communicate()
            assert time.monotonic() < deadline, "no temporary output appeared"
            time.sleep(0.005)
    time.sleep(float(seconds))
    proc.send_signal(sig)


@pytest.fixture(scope="module")
def scenarios(tmp_path_factory) -> dict[str, Path]:
    """The old output (seed 1) that a killed ``simulate --force`` replaces, and the new one (seed 0)."""
    from chamelion_cli.sim import simulate_scenario

    root = tmp_path_factory.mktemp("kill")
    simulate_scenario(root / "old", frames=FRAMES, seed=1)
    simulate_scenario(root / "new", frames=FRAMES, seed=0)
    return {"old": root / "old", "new": root / "new"}


def _simulate(out: Path) -> list[str]:
    return ["simulate", str(out), "--frames", str(FRAMES), "--seed", "0", "--force", "-q"]


@pytest.mark.parametrize("when", ["start+0.3", "temp+0", "temp+0.4", "temp+1.0"])
def test_sigterm_leaves_the_old_or_the_new_scenario_and_no_temporaries(scenarios, tmp_path, when):
    old, new = _tree(scenarios["old"]), _tree(scenarios["new"])
    out = tmp_path / "scenario"
    shutil.copytree(scenarios["old"], out)
    proc = _start(_simulate(out), tmp_path)
    _signal_at(proc, tmp_path, "scenario", when, signal.SIGTERM)
    _, err = proc.communicate(timeout=120)
    finished = proc.returncode == 0
    if proc.returncode == -signal.SIGTERM:
        # The default action: still starting Python, before the handler (nothing written yet), or
        # already shutting down after the work, when Python has put the default handlers back (a
        # run of a few frames can end within the second after its temporary appeared).
        finished = when != "start+0.3" and _tree(out) == new
    elif proc.returncode == 0:
        assert when != "temp+0", "the signal came while writing"
    else:
        assert proc.returncode == 143, err
        assert err.strip().splitlines()[-1] == "chamelion: terminated"
    assert _tree(out) == (new if finished else old)
    assert _hidden(tmp_path) == []  # nothing left behind, not even inside the old output
    assert _hidden(out) == []


@pytest.mark.parametrize("when", ["start+0.3", "temp+0", "temp+0.4", "temp+1.0"])
def test_after_sigkill_the_next_run_cleans_up_and_succeeds(scenarios, tmp_path, when):
    old, new = _tree(scenarios["old"]), _tree(scenarios["new"])
    out = tmp_path / "scenario"
    shutil.copytree(scenarios["old"], out)
    proc = _start(_simulate(out), tmp_path)
    _signal_at(proc, tmp_path, "scenario", when, signal.SIGKILL)
    proc.communicate(timeout=120)
    assert _tree(out) in (old, new)
    debris = _hidden(tmp_path)
    if when == "temp+0":
        assert proc.returncode == -signal.SIGKILL and _tree(out) == old
        assert debris and all(name.startswith(f".scenario.{proc.pid}.") for name in debris)
    assert run(_simulate(out)) == 0  # the next run of the same command
    assert _tree(out) == new and _hidden(tmp_path) == []


@pytest.mark.slow
@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGKILL])
def test_a_killed_detect_keeps_the_old_run_and_leaves_nothing_the_next_run_keeps(tiny, tmp_path, sig):
    out, fresh = tmp_path / "run", tmp_path / "fresh"
    assert run(_detect_args(tiny, out, "--method", "visibility")) == 0
    assert run(_detect_args(tiny, fresh, "--method", "occupancy")) == 0
    old, new = _tree(out), _tree(fresh)
    proc = _start(_detect_args(tiny, out, "--method", "occupancy", "-f"), tmp_path)
    _signal_at(proc, tmp_path, "run", "temp+0", sig)
    _, err = proc.communicate(timeout=120)
    assert _tree(out) == old
    if sig == signal.SIGTERM:
        assert proc.returncode == 143 and "chamelion: terminated" in err
        assert _hidden(tmp_path) == []
    else:
        assert proc.returncode == -signal.SIGKILL and _hidden(tmp_path)
        assert run(_detect_args(tiny, out, "--method", "occupancy", "-f")) == 0
        assert _tree(out) == new and _hidden(tmp_path) == []
