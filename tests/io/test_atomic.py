"""Write-then-rename (chamelion_cli.io.atomic): whole files or none, readable like any data file."""

from __future__ import annotations

import pytest

from chamelion_cli.errors import OutputExistsError
from chamelion_cli.io.atomic import (
    atomic_dir,
    atomic_path,
    atomic_write_bytes,
    atomic_write_text,
    check_output_dir,
)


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


def _names(folder) -> list[str]:
    return sorted(p.name for p in folder.iterdir())


def _plain_mkdir_mode(tmp_path) -> int:
    probe = tmp_path / "probe"
    probe.mkdir()
    mode = probe.stat().st_mode & 0o777
    probe.rmdir()
    return mode


def test_atomic_dir_builds_in_a_sibling_and_renames_with_mkdir_permissions(tmp_path):
    expected_mode = _plain_mkdir_mode(tmp_path)
    target = tmp_path / "deep" / "run"
    with atomic_dir(target) as tmp:
        assert tmp.parent == target.parent and tmp.is_dir() and not any(tmp.iterdir())
        assert tmp.name.startswith(".run.") and not target.exists()
        (tmp / "a.txt").write_text("a")
    assert (target / "a.txt").read_text() == "a"
    assert target.stat().st_mode & 0o777 == expected_mode  # mkdtemp alone would leave 0700
    assert _names(target.parent) == ["run"]


def test_atomic_dir_without_force_refuses_an_existing_output(tmp_path):
    target = tmp_path / "run"
    target.mkdir()
    (target / "old.txt").write_text("old")
    with pytest.raises(OutputExistsError, match="exists"):
        atomic_dir(target)
    with pytest.raises(OutputExistsError, match="exists"):
        check_output_dir(target, force=False, empty_ok=True)
    (tmp_path / "file").write_text("x")
    with pytest.raises(OutputExistsError):
        atomic_dir(tmp_path / "file")
    assert _names(tmp_path) == ["file", "run"] and _names(target) == ["old.txt"]


def test_atomic_dir_empty_ok_takes_an_empty_directory(tmp_path):
    target = tmp_path / "run"
    target.mkdir()
    with pytest.raises(OutputExistsError):
        atomic_dir(target)
    with atomic_dir(target, empty_ok=True) as tmp:
        (tmp / "new.txt").write_text("new")
    assert _names(target) == ["new.txt"] and _names(tmp_path) == ["run"]


def test_atomic_dir_force_replaces_the_old_output_whole(tmp_path):
    target = tmp_path / "run"
    target.mkdir()
    (target / "old.txt").write_text("old")
    with atomic_dir(target, force=True) as tmp:
        (tmp / "new.txt").write_text("new")
        assert _names(target) == ["old.txt"]  # the old output stays until the new one is complete
    assert _names(target) == ["new.txt"]
    assert _names(tmp_path) == ["run"]  # neither the temporary nor the moved-aside old one is left


@pytest.mark.parametrize("error", [RuntimeError("disk full"), KeyboardInterrupt()])
def test_atomic_dir_failure_midway_keeps_the_old_output_and_leaves_no_debris(tmp_path, error):
    target = tmp_path / "run"
    target.mkdir()
    (target / "old.txt").write_text("old")
    with pytest.raises(type(error)), atomic_dir(target, force=True) as tmp:
        (tmp / "half.txt").write_text("half")
        raise error
    assert _names(tmp_path) == ["run"] and (target / "old.txt").read_text() == "old"
    with pytest.raises(RuntimeError), atomic_dir(tmp_path / "fresh") as tmp:
        raise RuntimeError("no space")
    assert _names(tmp_path) == ["run"]


def test_atomic_dir_refuses_an_output_that_appeared_while_writing(tmp_path):
    target = tmp_path / "run"
    with pytest.raises(OutputExistsError), atomic_dir(target) as tmp:
        (tmp / "new.txt").write_text("new")
        target.mkdir()
        (target / "theirs.txt").write_text("theirs")
    assert _names(tmp_path) == ["run"] and _names(target) == ["theirs.txt"]


def test_atomic_dir_open_commit_discard_for_writers_with_their_own_life_cycle(tmp_path):
    a = atomic_dir(tmp_path / "bag")
    tmp = a.open()
    (tmp / "x").write_text("x")
    a.discard()
    assert _names(tmp_path) == []
    b = atomic_dir(tmp_path / "bag")
    (b.open() / "y").write_text("y")
    assert b.commit() == tmp_path / "bag" and _names(tmp_path / "bag") == ["y"]


def test_atomic_dir_puts_the_old_output_back_when_the_final_rename_fails(tmp_path, monkeypatch):
    import os

    target = tmp_path / "run"
    target.mkdir()
    (target / "old.txt").write_text("old")
    real_replace = os.replace

    def replace(src, dst):
        if str(src).endswith(".partial"):
            raise OSError("rename failed")
        real_replace(src, dst)

    monkeypatch.setattr(os, "replace", replace)
    with pytest.raises(OSError, match="rename failed"), atomic_dir(target, force=True) as tmp:
        (tmp / "new.txt").write_text("new")
    assert _names(tmp_path) == ["run"] and _names(target) == ["old.txt"]
