"""Write-then-rename (chamelion_cli.io.atomic): whole files or none, readable like any data file;
what ``--force`` may replace; stale temporaries of killed writers."""

from __future__ import annotations

import os
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from chamelion_cli.errors import OutputExistsError, ReplaceRefusedError
from chamelion_cli.io import atomic, stale
from chamelion_cli.io.atomic import (
    atomic_dir,
    atomic_path,
    atomic_write_bytes,
    atomic_write_text,
    check_output,
    dir_marker,
    file_marker,
    read_head,
)
from chamelion_cli.io.stale import clean_stale

# A test command's output folder: recognised by its done.txt.
RUN = dir_marker("a test run", "done.txt")
# A test command's output file: recognised by its first bytes.
MAGIC = file_marker("a magic file", "no MAGIC header", lambda p: read_head(p, 5) == b"MAGIC")


def _names(folder) -> list[str]:
    return sorted(p.name for p in folder.iterdir())


def _old_run(path, text="old"):
    path.mkdir()
    (path / "done.txt").write_text(text)
    return path


def test_written_file_replaces_the_target_and_is_0644(tmp_path):
    target = tmp_path / "out.txt"
    target.write_text("old")
    atomic_write_text(target, "new ✓\n")
    assert target.read_text(encoding="utf-8") == "new ✓\n"
    assert target.stat().st_mode & 0o777 == 0o644  # mkstemp alone would leave 0600
    atomic_write_bytes(target, b"ab", b"cd", fsync=True)
    assert target.read_bytes() == b"abcd"
    assert [p.name for p in tmp_path.iterdir()] == ["out.txt"]  # no temporary left


def test_a_failed_write_keeps_the_old_file_and_leaves_nothing(tmp_path):
    target = tmp_path / "map.pcd"
    target.write_bytes(b"previous")
    with pytest.raises(RuntimeError), atomic_path(target, suffix=".pcd") as tmp:
        assert tmp.parent == tmp_path and tmp.suffix == ".pcd" and tmp != target
        tmp.write_bytes(b"half")
        raise RuntimeError("disk full")
    assert target.read_bytes() == b"previous"
    assert [p.name for p in tmp_path.iterdir()] == ["map.pcd"]


def _plain_mkdir_mode(tmp_path) -> int:
    probe = tmp_path / "probe"
    probe.mkdir()
    mode = probe.stat().st_mode & 0o777
    probe.rmdir()
    return mode


def test_temporaries_carry_the_writers_pid(tmp_path):
    pid = os.getpid()
    with atomic_path(tmp_path / "map.pcd", suffix=".pcd") as tmp:
        assert re.fullmatch(rf"\.map\.pcd\.{pid}\.[0-9a-z_]{{8}}\.pcd", tmp.name), tmp.name
    with atomic_dir(tmp_path / "run", marker=RUN) as tmp:
        assert re.fullmatch(rf"\.run\.{pid}\.[0-9a-f]{{8}}\.partial", tmp.name), tmp.name


def test_atomic_dir_builds_in_a_sibling_and_renames_with_mkdir_permissions(tmp_path):
    expected_mode = _plain_mkdir_mode(tmp_path)
    target = tmp_path / "deep" / "run"
    with atomic_dir(target, marker=RUN) as tmp:
        assert tmp.parent == target.parent and tmp.is_dir() and not any(tmp.iterdir())
        assert tmp.name.startswith(".run.") and not target.exists()
        (tmp / "a.txt").write_text("a")
    assert (target / "a.txt").read_text() == "a"
    assert target.stat().st_mode & 0o777 == expected_mode  # mkdtemp alone would leave 0700
    assert _names(target.parent) == ["run"]


def test_without_force_an_existing_output_is_refused(tmp_path):
    target = _old_run(tmp_path / "run")
    with pytest.raises(OutputExistsError, match=r"exists \(use --force"):
        atomic_dir(target, marker=RUN)
    with pytest.raises(OutputExistsError, match="exists and is not empty"):
        check_output(target, force=False, marker=RUN, empty_ok=True)
    assert _names(tmp_path) == ["run"] and _names(target) == ["done.txt"]


def test_atomic_dir_empty_ok_takes_an_empty_directory(tmp_path):
    target = tmp_path / "run"
    target.mkdir()
    with pytest.raises(OutputExistsError):
        atomic_dir(target, marker=RUN)
    with atomic_dir(target, marker=RUN, empty_ok=True) as tmp:
        (tmp / "new.txt").write_text("new")
    assert _names(target) == ["new.txt"] and _names(tmp_path) == ["run"]
    empty = tmp_path / "empty"
    empty.mkdir()
    with atomic_dir(empty, marker=RUN, force=True) as tmp:  # an empty folder loses nothing
        (tmp / "done.txt").write_text("new")
    assert _names(empty) == ["done.txt"]


def test_force_replaces_the_old_output_whole(tmp_path):
    target = _old_run(tmp_path / "run")
    with atomic_dir(target, marker=RUN, force=True) as tmp:
        (tmp / "new.txt").write_text("new")
        assert _names(target) == ["done.txt"]  # the old output stays until the new one is complete
    assert _names(target) == ["new.txt"]
    assert _names(tmp_path) == ["run"]  # neither the temporary nor the old one is left


def test_force_replaces_only_a_previous_output_of_the_same_kind(tmp_path):
    foreign = tmp_path / "photos"
    foreign.mkdir()
    (foreign / "a.jpg").write_bytes(b"jpg")
    (tmp_path / "notes.txt").write_text("mine")
    for path in (foreign, tmp_path / "notes.txt"):
        with pytest.raises(ReplaceRefusedError, match=r"it exists and is not a test run \(no done.txt\)"):
            atomic_dir(path, marker=RUN, force=True)
        with pytest.raises(ReplaceRefusedError, match="not a test run"):  # same answer without force
            check_output(path, force=False, marker=RUN)
    assert _names(foreign) == ["a.jpg"] and (tmp_path / "notes.txt").read_text() == "mine"
    with pytest.raises(ReplaceRefusedError, match=r"is not a magic file \(no MAGIC header\)"):
        check_output(tmp_path / "notes.txt", force=True, marker=MAGIC)
    with pytest.raises(ReplaceRefusedError, match="magic"):  # a folder is no file output
        check_output(foreign, force=True, marker=MAGIC)
    (tmp_path / "m.bin").write_bytes(b"MAGIC and more")
    check_output(tmp_path / "m.bin", force=True, marker=MAGIC)
    with pytest.raises(OutputExistsError, match="--force"):
        check_output(tmp_path / "m.bin", force=False, marker=MAGIC)
    check_output(tmp_path / "absent", force=False, marker=MAGIC)  # nothing there: nothing to refuse


def test_a_file_marker_whose_test_fails_means_no(tmp_path):
    def broken(path):
        raise ValueError("cannot parse")

    (tmp_path / "x").write_text("x")
    with pytest.raises(ReplaceRefusedError):
        check_output(tmp_path / "x", force=True, marker=file_marker("a thing", "unreadable", broken))


def test_force_never_replaces_the_working_directory_or_a_folder_above_it(tmp_path, monkeypatch):
    (tmp_path / "a").mkdir()
    work = _old_run(tmp_path / "a" / "work")
    monkeypatch.chdir(work)
    cases = [(".", "is the current directory"), (work, "is the current directory")]
    cases += [("..", "holds the current directory"), (tmp_path, "holds the current directory")]
    for path, why in cases:
        with pytest.raises(ReplaceRefusedError, match=why):
            atomic_dir(path, marker=RUN, force=True)
    assert _names(work) == ["done.txt"] and _names(tmp_path / "a") == ["work"]


def test_force_never_replaces_an_input_a_folder_holding_one_or_a_path_inside_one(tmp_path):
    session = _old_run(tmp_path / "session")
    (session / "scan.bin").write_bytes(b"scan")
    maps = _old_run(tmp_path / "maps")
    (maps / "prior.pcd").write_bytes(b"map")
    inside = _old_run(session / "run")
    link = tmp_path / "link"
    link.symlink_to(session)
    inputs = [session / "scan.bin", maps / "prior.pcd", None]
    cases = [
        (session / "scan.bin", "is an input of this call", MAGIC),
        (maps, "holds .*prior.pcd, an input of this call", RUN),
        (session, "holds .*scan.bin, an input of this call", RUN),
        (link, "holds .*scan.bin, an input of this call", RUN),  # the same folder by another name
    ]
    for path, why, marker in cases:
        with pytest.raises(ReplaceRefusedError, match=why):
            check_output(path, force=True, marker=marker, inputs=inputs)
    with pytest.raises(ReplaceRefusedError, match=r"is inside .*session, an input of this call"):
        atomic_dir(inside, marker=RUN, force=True, inputs=[session])
    assert (session / "scan.bin").read_bytes() == b"scan" and (maps / "prior.pcd").read_bytes() == b"map"
    check_output(tmp_path / "elsewhere", force=True, marker=RUN, inputs=inputs)


@pytest.mark.parametrize("error", [RuntimeError("disk full"), KeyboardInterrupt()])
def test_atomic_dir_failure_midway_keeps_the_old_output_and_leaves_no_debris(tmp_path, error):
    target = _old_run(tmp_path / "run")
    with pytest.raises(type(error)), atomic_dir(target, marker=RUN, force=True) as tmp:
        (tmp / "half.txt").write_text("half")
        raise error
    assert _names(tmp_path) == ["run"] and (target / "done.txt").read_text() == "old"
    with pytest.raises(RuntimeError), atomic_dir(tmp_path / "fresh", marker=RUN) as tmp:
        raise RuntimeError("no space")
    assert _names(tmp_path) == ["run"]


def test_atomic_dir_checks_an_output_that_appeared_while_writing(tmp_path):
    target = tmp_path / "run"
    with pytest.raises(OutputExistsError), atomic_dir(target, marker=RUN) as tmp:
        (tmp / "new.txt").write_text("new")
        _old_run(target, "theirs")
    assert _names(tmp_path) == ["run"] and (target / "done.txt").read_text() == "theirs"
    with pytest.raises(ReplaceRefusedError), atomic_dir(tmp_path / "x", marker=RUN, force=True) as tmp:
        (tmp_path / "x").mkdir()
        (tmp_path / "x" / "theirs.txt").write_text("not a run")
    assert _names(tmp_path / "x") == ["theirs.txt"]


def test_atomic_dir_open_commit_discard_for_writers_with_their_own_life_cycle(tmp_path):
    a = atomic_dir(tmp_path / "bag", marker=RUN)
    tmp = a.open()
    (tmp / "x").write_text("x")
    a.discard()
    assert _names(tmp_path) == []
    b = atomic_dir(tmp_path / "bag", marker=RUN)
    (b.open() / "y").write_text("y")
    assert b.commit() == tmp_path / "bag" and _names(tmp_path / "bag") == ["y"]


def test_without_an_exchange_the_old_output_is_moved_aside_then_removed(tmp_path, monkeypatch):
    monkeypatch.setattr(atomic, "_exchange", lambda a, b: False)  # a kernel without renameat2
    target = _old_run(tmp_path / "run")
    with atomic_dir(target, marker=RUN, force=True) as tmp:
        (tmp / "done.txt").write_text("new")
    assert (target / "done.txt").read_text() == "new" and _names(tmp_path) == ["run"]


def test_the_old_output_is_put_back_when_the_final_rename_fails(tmp_path, monkeypatch):
    monkeypatch.setattr(atomic, "_exchange", lambda a, b: False)
    target = _old_run(tmp_path / "run")
    real_replace = os.replace

    def replace(src, dst):
        if str(src).endswith(".partial"):
            raise OSError("rename failed")
        real_replace(src, dst)

    monkeypatch.setattr(os, "replace", replace)
    with pytest.raises(OSError, match="rename failed"), atomic_dir(target, marker=RUN, force=True) as tmp:
        (tmp / "new.txt").write_text("new")
    assert _names(tmp_path) == ["run"] and _names(target) == ["done.txt"]


def test_an_interrupt_while_swapping_waits_until_the_swap_is_done(tmp_path):
    ran_on = []
    with pytest.raises(KeyboardInterrupt), stale.signals_held():
        signal.raise_signal(signal.SIGINT)
        ran_on.append("after the signal")
    assert ran_on == ["after the signal"]
    assert signal.getsignal(signal.SIGINT) is signal.default_int_handler


# -- stale temporaries ------------------------------------------------------------------------


def _dead_pid() -> int:
    child = subprocess.Popen([sys.executable, "-c", "pass"])
    child.wait()
    return child.pid


def _temp(tmp_path, name, pid, tail=".deadbeef.partial", age_s=0.0):
    path = tmp_path / f".{name}.{pid}{tail}"
    if tail.endswith((".partial", ".old")):
        path.mkdir()
        (path / "half.txt").write_text("half")
    else:
        path.write_text("half")
    if age_s:
        then = time.time() - age_s
        os.utime(path, (then, then))
    return path


def test_a_later_writer_removes_the_temporaries_of_dead_writers_only(tmp_path):
    dead = _dead_pid()
    sleeper = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(60)"])
    try:
        time.sleep(0.1)
        stale = [
            _temp(tmp_path, "run", dead),
            _temp(tmp_path, "run", dead, ".0badc0de.old"),
            _temp(tmp_path, "run", os.getpid(), ".feedf00d.partial"),  # this pid, not this process's
            _temp(tmp_path, "run", sleeper.pid, ".0000aaaa.partial", age_s=3600),  # a recycled pid
        ]
        kept = [
            _temp(tmp_path, "run", sleeper.pid, ".1111bbbb.partial"),  # a live writer's
            _temp(tmp_path, "other", dead),  # another output's
            tmp_path / f".run.{dead}.backup",  # not a name of ours
        ]
        kept[-1].write_text("user file")
        with atomic_dir(tmp_path / "run", marker=RUN) as tmp:
            (tmp / "done.txt").write_text("new")
        assert not any(p.exists() for p in stale)
        assert all(p.exists() for p in kept)
        assert _names(tmp_path / "run") == ["done.txt"]
    finally:
        sleeper.kill()
        sleeper.wait()
    assert clean_stale(tmp_path / "run") == [kept[0]]  # its writer is gone now


def test_stale_temporary_files_are_removed_by_the_next_write_of_the_same_file(tmp_path):
    dead = _dead_pid()
    stale = [
        _temp(tmp_path, "map.pcd", dead, ".abc_1234.tmp"),
        _temp(tmp_path, "map.pcd", dead, ".zz9yy8xx.pcd"),
    ]
    atomic_write_text(tmp_path / "map.pcd", "new")
    assert _names(tmp_path) == ["map.pcd"] and not any(p.exists() for p in stale)


def test_an_exited_but_unreaped_writer_counts_as_gone(tmp_path):
    child = subprocess.Popen([sys.executable, "-c", "pass"])
    deadline = time.monotonic() + 10
    while time.monotonic() < deadline:  # a zombie until waited for
        if Path(f"/proc/{child.pid}/stat").read_text().rsplit(")", 1)[1].split()[0] == "Z":
            break
        time.sleep(0.02)
    try:
        temp = _temp(tmp_path, "run", child.pid)
        assert clean_stale(tmp_path / "run") == [temp]
    finally:
        child.wait()


def test_an_output_moved_aside_by_a_writer_that_died_is_put_back(tmp_path):
    trash = _temp(tmp_path, "run", _dead_pid(), ".0badc0de.old")
    _old_run(trash / "old", "the old output")
    clean_stale(tmp_path / "run")
    assert _names(tmp_path) == ["run"] and (tmp_path / "run" / "done.txt").read_text() == "the old output"
