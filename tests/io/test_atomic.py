"""Write-then-rename (chamelion_cli.io.atomic): whole files or none, readable like any data file."""

from __future__ import annotations

import pytest

from chamelion_cli.io.atomic import atomic_path, atomic_write_bytes, atomic_write_text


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
