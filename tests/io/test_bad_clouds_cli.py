"""Clouds with wrong byte-order flags or overflowing values, through the CLI as a child process.

A small session (a floor and two walls, three scans at the map origin) written as a real MCAP bag
with hand-serialized PointCloud2 messages, and its map as a PCD: ``detect`` on it must refuse a
wrong ``is_bigendian`` flag with one line and exit 2, and run on float64 clouds with values beyond
float32 with one counted warning and no RuntimeWarning.
"""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from chamelion_cli.io.bagwriter import BagWriter
from chamelion_cli.io.cdr import serialize_pointcloud2
from chamelion_cli.io.pcd import write_pcd
from chamelion_cli.io.pointcloud2 import pack_pointcloud2

T0 = 1_700_000_000_000_000_000


def _room(rng: np.random.Generator, n: int = 2000) -> np.ndarray:
    floor = np.c_[rng.uniform(-15, 15, (n, 2)), np.full(n, -1.5)]
    wall = np.c_[rng.uniform(-15, 15, n // 2), np.full(n // 2, 8.0), rng.uniform(-1.5, 2, n // 2)]
    side = np.c_[np.full(n // 2, -9.0), rng.uniform(-15, 15, n // 2), rng.uniform(-1.5, 2, n // 2)]
    return np.vstack([floor, wall, side])


def write_inputs(root: Path, *, xyz_dtype=np.float32, flag_big: bool = False, huge: int = 0) -> Path:
    """session/ (3 scans, odometry at the origin) and map.pcd under ``root``; returns ``root``.

    The clouds are little-endian; ``flag_big`` flags them big-endian anyway, ``huge`` sets that
    many x values of each scan to 1e300.
    """
    rng = np.random.default_rng(0)
    write_pcd(root / "map.pcd", _room(rng))
    with BagWriter(root / "session") as bag:
        for i in range(3):
            pts = _room(rng)
            fields = {c: pts[:, k].astype(xyz_dtype) for k, c in enumerate("xyz")}
            if huge:
                fields["x"][:huge] = 1e300
            pf, step, data = pack_pointcloud2(fields)
            stamp = T0 + i * 100_000_000
            raw = serialize_pointcloud2(
                stamp, "lidar", pf, step, data.tobytes(), width=len(pts), is_bigendian=flag_big
            )
            bag.write_raw("/points", "sensor_msgs/msg/PointCloud2", stamp, raw)
            bag.write_odometry("/odom", stamp, "map", "lidar", np.eye(4))
    return root


def chamelion(*args: str | Path) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-m", "chamelion_cli.cli", *map(str, args)],
        capture_output=True,
        text=True,
        timeout=120,
    )


def _detect(root: Path) -> subprocess.CompletedProcess[str]:
    return chamelion(
        "detect",
        root / "session",
        "--map",
        root / "map.pcd",
        "-o",
        root / "run",
        "--method",
        "occupancy",
        "--quiet",
    )


def test_little_endian_data_flagged_big_endian_is_refused_with_one_line(tmp_path):
    root = write_inputs(tmp_path, flag_big=True)
    res = _detect(root)
    assert res.returncode == 2, res.stderr
    lines = res.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("chamelion: error: ")
    assert "flagged big-endian but its x, y, z values look little-endian" in lines[0]
    assert not (root / "run").exists() and not list(root.glob(".run.*"))


def test_values_beyond_float32_give_one_counted_warning_and_no_runtime_warning(tmp_path):
    root = write_inputs(tmp_path, xyz_dtype=np.float64, huge=5)
    res = _detect(root)
    assert res.returncode == 0, res.stderr
    assert "RuntimeWarning" not in res.stderr and "Traceback" not in res.stderr
    lines = res.stderr.strip().splitlines()
    assert lines == [
        f"chamelion: warning: 15 points in 3 of 3 scans of {root / 'session'} have a float64 x, y or z "
        "beyond the float32 range: read as invalid (not used)"
    ]
    assert (root / "run" / "run.json").is_file()


@pytest.mark.parametrize("command", ["info", "detect"])
def test_good_float64_clouds_print_nothing_on_stderr(tmp_path, command):
    root = write_inputs(tmp_path, xyz_dtype=np.float64)
    res = chamelion("info", root / "session") if command == "info" else _detect(root)
    assert res.returncode == 0 and res.stderr == ""
