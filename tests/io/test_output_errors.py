"""An output that cannot be written (no space, a refusing folder, a file in the way): one line, exit 2.

Library tests raise the OSError a full disk gives inside the writers' blocks; the CLI tests run
``chamelion`` as a child process against real refusals: ``/proc`` (which takes no new files), a
file where the output's folder should be, a file-size limit (``RLIMIT_FSIZE``, what a full disk
does to a write) and, where this process may mount one, a tmpfs too small for the output. In
each case the old output stays as it was and no temporary is left behind.
"""

from __future__ import annotations

import errno
import os
import resource
import signal
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from chamelion_cli.errors import OutputError
from chamelion_cli.io.atomic import atomic_dir, atomic_path, atomic_write_bytes, dir_marker
from chamelion_cli.io.bagwriter import BagWriter
from chamelion_cli.io.pcd import write_pcd
from chamelion_cli.io.write_errors import output_error

linux = pytest.mark.skipif(not sys.platform.startswith("linux"), reason="needs Linux (/proc, rlimits, tmpfs)")
MARKER = dir_marker("a test output", "done.txt")


def _full_disk() -> OSError:
    return OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))


def _leftovers(folder: Path) -> list[str]:
    return sorted(p.name for p in folder.iterdir() if p.name.startswith("."))


# -- library ----------------------------------------------------------------------------------


def test_full_disk_while_writing_a_file_keeps_the_old_one(tmp_path):
    out = tmp_path / "map.pcd"
    out.write_bytes(b"old")
    with pytest.raises(OutputError) as err, atomic_path(out) as tmp:
        tmp.write_bytes(b"half of the new")
        raise _full_disk()
    assert str(err.value) == f"cannot write {out}: no space left on device"
    assert out.read_bytes() == b"old" and _leftovers(tmp_path) == []


def test_full_disk_inside_a_directory_names_the_final_path(tmp_path):
    out = tmp_path / "run"
    with pytest.raises(OutputError) as err, atomic_dir(out, marker=MARKER) as tmp:
        (tmp / "done.txt").write_text("x")
        raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC), str(tmp / "frames.csv"))
    assert str(err.value) == f"cannot write {out / 'frames.csv'}: no space left on device"
    assert not out.exists() and _leftovers(tmp_path) == []


def test_a_nested_writer_reports_the_path_under_the_final_name(tmp_path):
    out = tmp_path / "run"
    with (
        pytest.raises(OutputError) as err,
        atomic_dir(out, marker=MARKER) as tmp,
        BagWriter(tmp / "bag") as bag,
    ):
        bag.write_odometry("/odom", 1, "map", "lidar", np.eye(4))
        raise _full_disk()
    assert str(err.value) == f"cannot write {out / 'bag'}: no space left on device"
    assert not out.exists() and _leftovers(tmp_path) == []


def test_an_input_that_cannot_be_read_is_not_called_an_output_error(tmp_path):
    with pytest.raises(FileNotFoundError), atomic_dir(tmp_path / "run", marker=MARKER):
        (tmp_path / "missing-input.bag").read_bytes()
    assert (
        output_error(PermissionError(errno.EACCES, "Permission denied", "/data/in.pcd"), tmp_path / "o")
        is None
    )
    assert output_error(ValueError("not an OSError"), tmp_path / "o") is None


def test_a_file_in_place_of_the_folder(tmp_path):
    (tmp_path / "file").write_text("not a folder")
    for out in (tmp_path / "file" / "map.pcd", tmp_path / "file" / "deeper" / "map.pcd"):
        with pytest.raises(OutputError, match=f"cannot write {out}: {tmp_path / 'file'} is not a directory"):
            write_pcd(out, np.zeros((2, 3), np.float32))
    with (
        pytest.raises(OutputError, match="is not a directory"),
        atomic_dir(tmp_path / "file" / "run", marker=MARKER),
    ):
        pass


@linux
def test_proc_takes_no_new_files():
    expected = r"^cannot write /proc/x: /proc does not accept new files$"
    with pytest.raises(OutputError, match=expected):
        atomic_write_bytes("/proc/x", b"data")
    with pytest.raises(OutputError, match=expected), atomic_dir("/proc/x", marker=MARKER):
        pass


# -- CLI ----------------------------------------------------------------------------------------

T0 = 1_700_000_000_000_000_000


@pytest.fixture(scope="module")
def inputs(tmp_path_factory) -> Path:
    """A two-scan session (a floor seen from the map origin) and its map."""
    root = tmp_path_factory.mktemp("inputs")
    rng = np.random.default_rng(0)
    floor = np.c_[rng.uniform(-10, 10, (3000, 2)), np.full(3000, -1.5)].astype(np.float32)
    write_pcd(root / "map.pcd", floor)
    with BagWriter(root / "session") as bag:
        for i in range(2):
            bag.write_pointcloud2("/points", T0 + i, "lidar", {c: floor[:, k] for k, c in enumerate("xyz")})
            bag.write_odometry("/odom", T0 + i, "map", "lidar", np.eye(4))
    return root


def chamelion(*args: str | Path, preexec_fn=None) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-m", "chamelion_cli.cli", *map(str, args)],
        capture_output=True,
        text=True,
        timeout=120,
        preexec_fn=preexec_fn,
    )


def detect(inputs: Path, out: Path | str, *extra: str, preexec_fn=None) -> subprocess.CompletedProcess[str]:
    return chamelion(
        "detect",
        inputs / "session",
        "--map",
        inputs / "map.pcd",
        "-o",
        out,
        "--method",
        "occupancy",
        "--quiet",
        *extra,
        preexec_fn=preexec_fn,
    )


def one_line(res: subprocess.CompletedProcess[str]) -> str:
    assert res.returncode == 2, res.stderr
    lines = res.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("chamelion: error: cannot write "), res.stderr
    return lines[0]


def _snapshot(folder: Path) -> dict[str, bytes]:
    return {str(p.relative_to(folder)): p.read_bytes() for p in sorted(folder.rglob("*")) if p.is_file()}


@linux
def test_cli_output_under_proc(inputs):
    line = one_line(detect(inputs, "/proc/x"))
    assert line == "chamelion: error: cannot write /proc/x: /proc does not accept new files"


def test_cli_file_in_place_of_the_output_folder(inputs, tmp_path):
    (tmp_path / "file").write_text("x")
    line = one_line(chamelion("build-map", inputs / "session", "-o", tmp_path / "file" / "prior.pcd"))
    assert (
        line
        == f"chamelion: error: cannot write {tmp_path}/file/prior.pcd: {tmp_path}/file is not a directory"
    )
    assert sorted(p.name for p in tmp_path.iterdir()) == ["file"]


def _file_size_limit(limit: int):
    def apply() -> None:  # in the child: writes beyond ``limit`` bytes fail with EFBIG
        signal.signal(signal.SIGXFSZ, signal.SIG_IGN)
        resource.setrlimit(resource.RLIMIT_FSIZE, (limit, limit))

    return apply


@linux
def test_cli_write_that_fails_midway_keeps_the_old_run(inputs, tmp_path):
    out = tmp_path / "run"
    assert detect(inputs, out).returncode == 0
    before = _snapshot(out)
    res = detect(inputs, out, "--force", preexec_fn=_file_size_limit(20_000))
    assert one_line(res).endswith(": file too large")
    assert _snapshot(out) == before and _leftovers(tmp_path) == []


@pytest.fixture
def small_disk(tmp_path):
    """A tmpfs of 256 KiB mounted in ``tmp_path`` (skips where this process may not mount one)."""
    disk = tmp_path / "disk"
    disk.mkdir()
    if os.geteuid() != 0 or not sys.platform.startswith("linux"):
        pytest.skip("mounting a tmpfs needs root on Linux")
    res = subprocess.run(["mount", "-t", "tmpfs", "-o", "size=256k", "tmpfs", str(disk)], capture_output=True)
    if res.returncode != 0:
        pytest.skip(f"cannot mount a tmpfs here: {res.stderr.decode().strip()}")
    try:
        yield disk
    finally:
        subprocess.run(["umount", str(disk)], check=True)


def test_cli_full_disk_keeps_the_old_output(inputs, small_disk):
    old_map = small_disk / "prior.pcd"
    write_pcd(old_map, np.zeros((10, 3), np.float32))
    before = old_map.read_bytes()
    (small_disk / "filler").write_bytes(b"\0" * 240 * 1024)  # what is left cannot hold the new map
    line = one_line(chamelion("build-map", inputs / "session", "-o", old_map, "--force"))
    assert line == f"chamelion: error: cannot write {old_map}: no space left on device"
    assert old_map.read_bytes() == before and _leftovers(small_disk) == []


def test_training_state_on_a_full_disk(small_disk):
    import torch

    from chamelion_cli.model.train_state import save_state

    path = small_disk / "model.last.pt"
    with pytest.raises(OutputError, match=f"^cannot write {path}: no space left on device$"):
        save_state(path, {"weights": torch.zeros(100_000)})  # 400 kB on a 256 KiB disk
    assert list(small_disk.iterdir()) == []
