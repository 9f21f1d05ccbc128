"""Benchmark: read a 100-scan, 30k-point MCAP with chamelion's reader and with rosbags' AnyReader.

    .venv/bin/python bench/io_read.py [--scans 100] [--points 30000] [--repeat 3]

Writes a rosbag2 MCAP (uncompressed chunks) with BagWriter into a temp dir, then, in the same
process, times (best of ``--repeat``):
  1. ``open_session(...)`` iterated to the end: Scan records with points (N, 3) float32, fields
     and validity mask (the project's fast path: raw ``mcap`` reader + own CDR parsing);
  2. rosbags ``AnyReader.messages()`` + ``deserialize()`` per message (message objects only, no
     numpy points: the baseline does less work than we do);
  3. the same plus ``decode_pointcloud2`` on the message, i.e. equal output.
Prints points/s for each and the ratios.
"""

from __future__ import annotations

import argparse
import os
import platform
import shutil
import tempfile
import time
from pathlib import Path

import numpy as np

from chamelion_cli.io.bagwriter import BagWriter
from chamelion_cli.io.pointcloud2 import decode_pointcloud2
from chamelion_cli.io.session import open_session


def write_bag(path: Path, scans: int, points: int) -> float:
    rng = np.random.default_rng(0)
    t0 = 1_700_000_000_000_000_000
    start = time.perf_counter()
    with BagWriter(path) as bag:
        for i in range(scans):
            n = points
            fields = {
                "x": rng.normal(size=n).astype(np.float32) * 30,
                "y": rng.normal(size=n).astype(np.float32) * 30,
                "z": rng.normal(size=n).astype(np.float32),
                "intensity": rng.random(n, dtype=np.float32),
                "ring": rng.integers(0, 64, n).astype(np.uint16),
                "time": rng.random(n, dtype=np.float32) * 0.1,
            }
            bag.write_pointcloud2("/points", t0 + i * 100_000_000, "lidar", fields)
    return time.perf_counter() - start


def write_detect_clouds(path: Path, clouds: int = 20, points: int = 100_000) -> float:
    """Seconds per 100k-point cloud with the detect output's fields (BagWriter must keep up with 10 Hz)."""
    rng = np.random.default_rng(1)
    n = points
    fields = {
        "x": rng.normal(size=n).astype(np.float32),
        "y": rng.normal(size=n).astype(np.float32),
        "z": rng.normal(size=n).astype(np.float32),
        "intensity": rng.random(n, dtype=np.float32),
        "change": rng.integers(0, 3, n).astype(np.uint8),
        "confidence": rng.random(n, dtype=np.float32),
        "p_change": rng.random(n, dtype=np.float32),
        "rgb": rng.random(n, dtype=np.float32),
    }
    start = time.perf_counter()
    with BagWriter(path) as bag:
        for i in range(clouds):
            bag.write_pointcloud2(
                "/chamelion/scan", 1_700_000_000_000_000_000 + i * 100_000_000, "lidar", fields
            )
            bag.write_tf(1_700_000_000_000_000_000 + i * 100_000_000, [("map", "lidar", np.eye(4))])
    return (time.perf_counter() - start) / clouds


def read_ours(path: Path) -> int:
    total = 0
    with open_session(path) as session:
        for scan in session:
            total += scan.num_points
            assert scan.points.dtype == np.float32 and scan.valid.shape[0] == scan.num_points
    return total


def read_anyreader(path: Path, decode: bool) -> int:
    from rosbags.highlevel import AnyReader
    from rosbags.typesys import Stores, get_typestore

    total = 0
    with AnyReader([path], default_typestore=get_typestore(Stores.LATEST)) as reader:
        for conn, _, raw in reader.messages():
            msg = reader.deserialize(raw, conn.msgtype)
            if decode:
                points, _, _ = decode_pointcloud2(msg)
                total += points.shape[0]
            else:
                total += msg.width * msg.height
    return total


def best(fn, repeat: int) -> tuple[float, float, int]:
    """Best wall time, best CPU time of this process (robust when other jobs share the cores), result."""
    walls, cpus, n = [], [], 0
    for _ in range(repeat):
        t, c = time.perf_counter(), time.process_time()
        n = fn()
        walls.append(time.perf_counter() - t)
        cpus.append(time.process_time() - c)
    return min(walls), min(cpus), n


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scans", type=int, default=100)
    ap.add_argument("--points", type=int, default=30_000)
    ap.add_argument("--repeat", type=int, default=3)
    args = ap.parse_args()
    tmp = Path(tempfile.mkdtemp(prefix="chamelion-bench-"))
    try:
        bag = tmp / "bench_bag"
        wt = write_bag(bag, args.scans, args.points)
        size = sum(f.stat().st_size for f in bag.iterdir())
        n_pts = args.scans * args.points
        print(
            f"machine: {platform.processor() or platform.machine()}, {os.cpu_count()} cpus, "
            f"python {platform.python_version()}"
        )
        print(
            f"bag: {args.scans} scans x {args.points} points, {size / 1e6:.1f} MB, written in {wt:.2f} s "
            f"({n_pts / wt / 1e6:.1f} M points/s)"
        )
        # warm the page cache and imports once
        read_ours(bag)
        read_anyreader(bag, decode=False)
        t_ours, c_ours, n1 = best(lambda: read_ours(bag), args.repeat)
        t_any, c_any, n2 = best(lambda: read_anyreader(bag, decode=False), args.repeat)
        t_dec, c_dec, n3 = best(lambda: read_anyreader(bag, decode=True), args.repeat)
        assert n1 == n2 == n3 == n_pts
        for label, t, c in (
            ("chamelion open_session:         ", t_ours, c_ours),
            ("rosbags AnyReader + deserialize:", t_any, c_any),
            ("  ... + decode_pointcloud2:     ", t_dec, c_dec),
        ):
            print(
                f"{label} wall {t * 1e3:7.1f} ms {n_pts / t / 1e6:6.1f} M points/s | "
                f"cpu {c * 1e3:7.1f} ms {n_pts / c / 1e6:6.1f} M points/s"
            )
        print(
            f"ratio (wall) vs AnyReader+deserialize: {t_any / t_ours:.1f}x, "
            f"vs AnyReader+decode: {t_dec / t_ours:.1f}x"
        )
        print(
            f"ratio (cpu)  vs AnyReader+deserialize: {c_any / c_ours:.1f}x, "
            f"vs AnyReader+decode: {c_dec / c_ours:.1f}x"
        )
        per = min(write_detect_clouds(tmp / f"w{k}") for k in range(args.repeat))
        print(
            f"BagWriter, 100k-point detect-output cloud + tf: {per * 1e3:.1f} ms per cloud "
            f"({1 / per:.0f} clouds/s; 10 Hz needs {per * 10 * 100:.0f} % of one core)"
        )
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


if __name__ == "__main__":
    main()
