"""Accuracy and speed of `chamelion align` (issue #8); prints a markdown block for docs/benchmarks.md.

    .venv/bin/python bench/align.py [--frames 40] [--levels 1 2 3] [--workdir /tmp/align_bench]

1. The real fast_gicp pair: ``register_pair`` against ``relative.txt``.
2. Simulated site / VLP-32 session B at each ``--pose-noise`` level: error of the published and of
   the aligned poses against the true ``poses_b.tum``; fallbacks; scans/s (alignment only: scans
   are read first, so the reader's speed is not counted).
3. The same session with its poses dropped: KISS-ICP odometry + global initial alignment.
4. Odometry choice: KISS-ICP vs open3d scan-to-scan GICP on session B (per-step error, drift,
   speed), against the true poses.
5. detect's map F1 with the true poses, the noisy published poses and ``--align``.
"""

from __future__ import annotations

import argparse
import itertools
import os
import platform
import time
from datetime import datetime, timezone
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
REAL = ROOT.parent / "shared" / "data" / "real"


def _errors(estimates, truths) -> tuple[np.ndarray, np.ndarray]:
    from chamelion_cli.geometry.transforms import invert, rotation_angle_deg

    d = [invert(t) @ e for e, t in zip(estimates, truths, strict=True)]
    return np.array([np.linalg.norm(x[:3, 3]) for x in d]), np.array([rotation_angle_deg(x) for x in d])


def _scenario(workdir: Path, level: float, frames: int, scene: str = "site") -> Path:
    from chamelion_cli.sim import simulate_scenario

    out = workdir / f"{scene}_vlp32_f{frames}_noise{level:g}"
    if not (out / "scenario.json").exists():
        simulate_scenario(out, scene=scene, sensor="vlp32", seed=0, frames=frames, pose_noise=level)
    return out


def _read(scenario: Path):
    from chamelion_cli.io.pcd import read_pcd
    from chamelion_cli.io.poses import load_pose_file
    from chamelion_cli.io.session import open_session

    t0 = time.perf_counter()
    scans = list(open_session(scenario / "session_b"))
    read_s = time.perf_counter() - t0
    truth = load_pose_file(scenario / "poses_b.tum")
    true_poses = [truth.at(s.stamp_ns) for s in scans]
    return scans, true_poses, read_pcd(scenario / "prior_map.pcd"), read_s


def bench_pair() -> list[str]:
    from chamelion_cli.align import register_pair
    from chamelion_cli.io.pcd import read_pcd

    folder = REAL / "fast_gicp_velodyne_pair"
    if not folder.is_dir():
        return ["fast_gicp pair: shared data absent, skipped"]
    tgt = read_pcd(folder / "251370668.pcd").points
    src = read_pcd(folder / "251371071.pcd").points
    truth = np.loadtxt(folder / "relative.txt")
    rows = []
    for voxel in (0.1, 0.0):
        t0 = time.perf_counter()
        est = register_pair(src, tgt, voxel_size=voxel)
        dt = time.perf_counter() - t0
        et, er = _errors([est], [truth])
        label = f"source {voxel} m" if voxel else "source full"
        rows.append(f"| {label} | {et[0] * 100:.2f} cm | {er[0]:.3f}° | {dt:.2f} s |")
    return [
        "| register_pair (GICP) | translation error | rotation error | time |",
        "|---|---|---|---|",
        *rows,
    ]


def bench_levels(
    workdir: Path, levels: list[float], frames: int, scenes: tuple[str, ...] = ("site",)
) -> tuple[list[str], dict]:
    from chamelion_cli.align import AlignConfig, MapIndex, align_session

    lines = [
        "| session B | poses in | published error (median) | aligned error median / p90 / max"
        " | fallbacks | initial | scans/s (wall, all)"
        " | per scan after the initial alignment: wall / CPU ms |",
        "|---|---|---|---|---|---|---|---|",
    ]
    keep = {}
    for scene, level in [(sc, lv) for sc in scenes for lv in levels]:
        scenario = _scenario(workdir, level, frames, scene)
        scans, truth, prior, _ = _read(scenario)
        index = MapIndex(prior.points, voxel=AlignConfig().map_voxel)
        pub_t, pub_r = _errors([s.pose for s in scans], truth)
        runs = [("published", scans)]
        if level == levels[0] and scene == scenes[0]:
            dropped = []
            for s in scans:
                s2 = type(s)(s.index, s.stamp_ns, s.frame_id, s.points, s.fields, s.valid, None)
                dropped.append(s2)
            runs.append(("dropped", dropped))
        for name, data in runs:
            cfg = AlignConfig()
            steady_cpu: list[float] = []
            state = {"cpu": time.process_time()}

            def on_scan(row, steady_cpu=steady_cpu, state=state, cfg=cfg) -> None:
                now = time.process_time()
                if row.index >= cfg.submap_scans:
                    steady_cpu.append(now - state["cpu"])
                state["cpu"] = now

            res = align_session(data, index, config=cfg, on_scan=on_scan)
            wall = float(np.median(res.seconds_per_scan[cfg.submap_scans :]))
            cpu = float(np.median(steady_cpu))
            et, er = _errors(res.poses, truth)
            speed = len(res) / res.seconds
            keep[(scene, level, name)] = res
            pub = f"{np.median(pub_t):.3f} m, {np.median(pub_r):.2f}°" if name == "published" else "—"
            lines.append(
                f"| {scene}, --pose-noise {level:g} | {name} | {pub} | "
                f"{np.median(et) * 100:.2f} / {np.percentile(et, 90) * 100:.2f} / {et.max() * 100:.2f} cm, "
                f"{np.median(er):.3f} / {np.percentile(er, 90):.3f} / {er.max():.3f}° | "
                f"{res.fallbacks}/{len(res)} | {res.initial.method} ({res.initial.seconds:.1f} s) | "
                f"{speed:.1f} | "
                f"{wall * 1000:.0f} / {cpu * 1000:.0f} |"
            )
    return lines, keep


def bench_odometry(workdir: Path, level: float, frames: int) -> list[str]:
    from chamelion_cli.align import make_odometry
    from chamelion_cli.align.cloud import range_filter
    from chamelion_cli.geometry.transforms import invert

    scans, truth, _, _ = _read(_scenario(workdir, level, frames))
    pts = [range_filter(s.points, s.valid, 0.5, 80.0) for s in scans]
    lines = [
        "| odometry | per-step error median (translation / rotation) | drift at the end | ms/scan |",
        "|---|---|---|---|",
    ]
    for name in ("kiss-icp", "open3d-gicp"):
        odo = make_odometry(name)
        poses, times = [], []
        for p in pts:
            t0 = time.perf_counter()
            poses.append(odo.update(p))
            times.append(time.perf_counter() - t0)
        est_steps = [invert(a) @ b for a, b in itertools.pairwise(poses)]
        true_steps = [invert(a) @ b for a, b in itertools.pairwise(truth)]
        st, sr = _errors(est_steps, true_steps)
        end_t, end_r = _errors([invert(poses[0]) @ poses[-1]], [invert(truth[0]) @ truth[-1]])
        lines.append(
            f"| {name} | {np.median(st) * 100:.2f} cm / {np.median(sr):.3f}° | "
            f"{end_t[0] * 100:.1f} cm / {end_r[0]:.2f}° over {len(pts)} scans | "
            f"{np.median(times[1:]) * 1000:.0f} |"
        )
    return lines


def bench_detect_f1(workdir: Path, levels: list[float], frames: int) -> list[str]:
    """Map F1 of detect with true poses, with the noisy published poses, and with --align."""
    from chamelion_cli.detect.pipeline import detect
    from chamelion_cli.io.pcd import read_pcd
    from chamelion_cli.score.metrics import map_counts

    lines = [
        "| session B | detect poses | map PR | map RR | map F1 | F1 - F1(true poses) |",
        "|---|---|---|---|---|---|",
    ]
    for level in levels:
        sc = _scenario(workdir, level, frames)
        gt = np.asarray(read_pcd(sc / "prior_map.pcd").fields["label"]).reshape(-1)
        base = None
        for name, kwargs in [
            ("true (poses_b.tum)", {"poses": sc / "poses_b.tum", "align": False}),
            ("published, not aligned", {"align": False}),
            ("published + --align", {"align": True}),
        ]:
            out = (
                workdir
                / f"run_{sc.name}_{name.split()[0].strip(',')}_{'align' if kwargs['align'] else 'raw'}"
            )
            detect(sc / "session_b", sc / "prior_map.pcd", out, force=True, **kwargs)
            pred = np.asarray(read_pcd(out / "map_labels.pcd").fields["change"]).reshape(-1)
            m = map_counts(gt, pred)
            base = m.f1 if base is None else base
            lines.append(
                f"| --pose-noise {level:g} | {name} | {m.pr:.3f} | {m.rr:.3f} | {m.f1:.3f} | "
                f"{m.f1 - base:+.3f} |"
            )
    return lines


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--frames", type=int, default=40)
    parser.add_argument("--levels", type=float, nargs="+", default=[1.0, 2.0, 3.0])
    parser.add_argument("--workdir", type=Path, default=Path("/tmp/align_bench"))
    parser.add_argument("--no-detect", action="store_true", help="Skip the detect F1 comparison.")
    parser.add_argument("--scenes", nargs="+", default=["site", "office"], help="Scenes for the pose table.")
    args = parser.parse_args()
    args.workdir.mkdir(parents=True, exist_ok=True)

    load = os.getloadavg()[0]
    print("## Alignment (`bench/align.py`)\n")
    print(
        f"{datetime.now(timezone.utc):%Y-%m-%d %H:%M} UTC, {platform.processor() or platform.machine()}, "
        f"{os.cpu_count()} cores (load average {load:.1f} at start: the machine is shared), "
        f"simulated site and office scenes (seed 0), VLP-32 (34,688 rays), {args.frames} scans a session.\n"
    )
    print("\n".join(bench_pair()), "\n")
    lines, _results = bench_levels(args.workdir, args.levels, args.frames, tuple(args.scenes))
    print("\n".join(lines), "\n")
    print("\n".join(bench_odometry(args.workdir, args.levels[0], args.frames)), "\n")
    if not args.no_detect:
        print("\n".join(bench_detect_f1(args.workdir, args.levels, args.frames)), "\n")


if __name__ == "__main__":
    main()
