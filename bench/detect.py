"""Benchmark of `chamelion detect` with the classical detectors: accuracy, speed per stage, memory.

    .venv/bin/python bench/detect.py accuracy [--frames 60] [--out /tmp/bench_detect]
    .venv/bin/python bench/detect.py speed    [--frames 100]
    .venv/bin/python bench/detect.py memory   [--scans 1000]

``accuracy``: simulates site and office scenarios with two sensors each, runs both detectors end to
end (the same code path as the CLI), scores them and prints one markdown table (IoU_PC, PR, RR, F1).
``speed``: one 32-beam site session; end-to-end scans/s (wall and process CPU time) and ms per stage
from frames.csv, with a no-op detector in the same process as the baseline (what reading, cropping,
the update and writing cost without any detection).
``memory``: peak RSS sampled while detect streams a long session (a short simulated session
repeated to ``--scans`` scans in one bag), reported against the RSS after the first scans.
"""

from __future__ import annotations

import argparse
import platform
import shutil
import sys
import threading
import time
from pathlib import Path

import numpy as np

from chamelion_cli.detect.config import DetectConfig
from chamelion_cli.detect.detectors.base import DetectionOutput, register_detector
from chamelion_cli.detect.pipeline import detect
from chamelion_cli.score.compare import score_run
from chamelion_cli.sim import simulate_scenario

METHODS = ("occupancy", "visibility")


@register_detector
class _NoOp:
    """Baseline: says nothing (every point static, no map evidence); measures the loop around it."""

    name = "bench-noop"

    def prepare(self, prior_map, config):
        pass

    def detect(self, frame):
        n, k = frame.num_points, frame.num_map_points
        return DetectionOutput(np.zeros(n), np.ones(n), np.zeros(k), np.zeros(k))


def _scenario(root: Path, scene: str, sensor: str, frames: int, seed: int) -> Path:
    out = root / f"{scene}_{sensor}_s{seed}_f{frames}"
    if not (out / "scenario.json").is_file():
        shutil.rmtree(out, ignore_errors=True)
        simulate_scenario(out, scene=scene, sensor=sensor, seed=seed, frames=frames)
    return out


def accuracy(args: argparse.Namespace) -> None:
    root = Path(args.out)
    rows = []
    for scene in ("site", "office"):
        for sensor in args.sensors.split(","):
            sc = _scenario(root, scene, sensor, args.frames, args.seed)
            for method in METHODS:
                run = sc / f"run_{method}"
                summ = detect(
                    sc / "session_b", sc / "prior_map.pcd", run, DetectConfig(method=method), force=True
                )
                s = score_run(run, sc / "session_b", sc / "prior_map.pcd", keep_bev=False)
                rows.append(
                    (scene, sensor, method, s.scan.iou, s.scan.precision, s.scan.recall,
                     s.map.pr, s.map.rr, s.map.f1, summ.scans_per_second)
                )  # fmt: skip
                print(f"{scene} {sensor} {method}: IoU {s.scan.iou:.3f} PR {s.map.pr:.3f} RR {s.map.rr:.3f} "
                      f"F1 {s.map.f1:.3f} ({summ.scans_per_second:.1f} scans/s)", flush=True)  # fmt: skip
    print()
    print(f"seed {args.seed}, {args.frames} frames per session; rates in %")
    print()
    print("| scene | sensor | method | IoU_PC | PC prec | PC rec | PR | RR | F1 | scans/s |")
    print("|---|---|---|---:|---:|---:|---:|---:|---:|---:|")
    for r in rows:
        vals = " | ".join(f"{100 * v:.1f}" for v in r[3:9])
        print(f"| {r[0]} | {r[1]} | {r[2]} | {vals} | {r[9]:.1f} |")


class _StageCpu:
    """Wraps the pipeline's stage functions to add up process CPU time per stage (wall time on this
    shared, oversubscribed machine says more about the neighbours than about this code)."""

    def __init__(self) -> None:
        from chamelion_cli.detect.map_update import LogOddsMap
        from chamelion_cli.detect.processor import FrameProcessor
        from chamelion_cli.io import runbag

        self.cpu = dict.fromkeys(("crop", "detect", "update", "write"), 0.0)
        self._orig = []
        self._wrap(FrameProcessor, "make_frame", "crop")
        self._wrap(FrameProcessor, "infer", "detect")
        self._wrap(LogOddsMap, "update", "update")
        self._wrap(runbag.RunBagWriter, "write_scan", "write")
        self._wrap(runbag.RunBagWriter, "write_pose", "write")

    def _wrap(self, owner: type, name: str, stage: str) -> None:
        fn = getattr(owner, name)
        self._orig.append((owner, name, fn))
        cpu = self.cpu

        def timed(*a, **k):
            c0 = time.process_time()
            try:
                return fn(*a, **k)
            finally:
                cpu[stage] += time.process_time() - c0

        setattr(owner, name, timed)

    def restore(self) -> None:
        for owner, name, fn in self._orig:
            setattr(owner, name, fn)


def speed(args: argparse.Namespace) -> None:
    import csv
    import os

    root = Path(args.out)
    sc = _scenario(root, "site", args.sensor, args.frames, args.seed)
    threads = os.environ.get("NUMBA_NUM_THREADS", "all"), os.environ.get("OMP_NUM_THREADS", "all")
    print(
        f"{platform.machine()}, {len(os.sched_getaffinity(0))} cores, "
        f"load average {os.getloadavg()[0]:.1f}, numba/OpenMP threads {threads[0]}/{threads[1]}"
    )
    for method in ("bench-noop", *METHODS):
        run = sc / f"speed_{method}"
        config = DetectConfig(method=method)
        detect(sc / "session_b", sc / "prior_map.pcd", run, config, force=True)  # warm-up (JIT, cache)
        stages = _StageCpu()
        try:
            c0, w0 = time.process_time(), time.perf_counter()
            summ = detect(sc / "session_b", sc / "prior_map.pcd", run, config, force=True)
            cpu, wall = time.process_time() - c0, time.perf_counter() - w0
        finally:
            stages.restore()
        with (run / "frames.csv").open() as fh:
            rows = list(csv.DictReader(fh))
        wall_stages = {
            k[2:]: 1000 * np.mean([float(r[k]) for r in rows]) for k in rows[0] if k.startswith("t_")
        }
        crop = np.mean([int(r["num_map_local"]) for r in rows])
        pts = np.mean([int(r["num_points"]) for r in rows])
        n = summ.num_scans
        cpu_stages = {k: 1000 * v / n for k, v in stages.cpu.items()}
        print(
            f"{method:12s} end to end (prepare and final map files included): {n / wall:5.1f} scans/s wall, "
            f"{n / cpu:5.1f} scans per CPU-second ({1000 * cpu / n:.1f} ms CPU/scan); "
            f"{pts:,.0f} points/scan, "
            f"{crop:,.0f} map points/crop\n"
            f"{'':12s} CPU ms/scan "
            + ", ".join(f"{k} {v:.1f}" for k, v in cpu_stages.items())
            + "; wall ms/scan "
            + ", ".join(f"{k} {v:.1f}" for k, v in wall_stages.items()),
            flush=True,
        )


def _rss_mb() -> dict[str, float]:
    """VmRSS and its anonymous / file-backed parts (MB). File-backed pages are the session reader's
    memory-mapped MCAP chunks: they grow with the bytes read and the kernel reclaims them freely."""
    out = {}
    with open("/proc/self/status") as fh:
        for line in fh:
            key = line.split(":")[0]
            if key in ("VmRSS", "RssAnon", "RssFile"):
                out[key] = int(line.split()[1]) / 1024.0
    return out


def memory(args: argparse.Namespace) -> None:
    from chamelion_cli.io.bagwriter import BagWriter
    from chamelion_cli.io.session import open_session

    root = Path(args.out)
    sc = _scenario(root, "site", args.sensor, args.frames, args.seed)
    long_bag = root / f"long_{args.scans}"
    if not (long_bag / "metadata.yaml").is_file():
        shutil.rmtree(long_bag, ignore_errors=True)
        scans = list(open_session(sc / "session_b"))
        dt = 100_000_000
        with BagWriter(long_bag) as bw:
            for i in range(args.scans):
                s = scans[i % len(scans)]
                stamp = 1_000_000_000 + i * dt
                f = {"x": s.points[:, 0], "y": s.points[:, 1], "z": s.points[:, 2], **s.fields}
                bw.write_pointcloud2("/lidar/points", stamp, s.frame_id, f)
                bw.write_odometry("/odom", stamp, "map", s.frame_id, s.pose)
    for method in METHODS:
        samples: list[tuple[float, dict[str, float]]] = []
        stop = threading.Event()

        def sample(samples=samples, stop=stop) -> None:
            t0 = time.perf_counter()
            while not stop.is_set():
                samples.append((time.perf_counter() - t0, _rss_mb()))
                time.sleep(0.2)

        base = _rss_mb()
        th = threading.Thread(target=sample, daemon=True)
        th.start()
        run = root / f"long_run_{method}"
        summ = detect(long_bag, sc / "prior_map.pcd", run, DetectConfig(method=method), force=True)
        stop.set()
        th.join()
        t = np.array([s[0] for s in samples])
        early_t = max(t[-1] * 0.05, 2.0)
        parts = []
        for key in ("VmRSS", "RssAnon", "RssFile"):
            v = np.array([s[1][key] for s in samples])
            early = v[t <= early_t].max()
            parts.append(
                f"{key} before {base[key]:.0f}, after the first 5 % {early:.0f}, peak {v.max():.0f}, "
                f"growth {v.max() - early:.0f} MB"
            )
        print(f"{method}: {summ.num_scans} scans in {summ.seconds:.0f} s; " + "; ".join(parts), flush=True)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("what", choices=["accuracy", "speed", "memory"])
    p.add_argument("--out", default="/tmp/bench_detect")
    p.add_argument("--frames", type=int, default=60)
    p.add_argument("--seed", type=int, default=1)
    p.add_argument("--sensors", default="os1-32,vlp16")
    p.add_argument("--sensor", default="os1-32")
    p.add_argument("--scans", type=int, default=1000)
    args = p.parse_args(argv)
    {"accuracy": accuracy, "speed": speed, "memory": memory}[args.what](args)
    return 0


if __name__ == "__main__":
    sys.exit(main())
