"""Benchmark of `chamelion build-map`: map-cleaning accuracy (SA, DA, AA) and speed.

    .venv/bin/python bench/build_map.py                 # site + office, 100 scans each, all methods
    .venv/bin/python bench/build_map.py --frames 60 --scenes site --methods tracking
    .venv/bin/python bench/build_map.py --seeds 0 1 2 3 4 5 --no-speed   # six draws of each scene
    .venv/bin/python bench/build_map.py --av2           # also the Argoverse 2 sweeps (needs pyarrow)

Accuracy: simulate's single-session scenarios, scored against their ``prior_map_raw.pcd`` with
``score_map_cleaning`` (GT voxels, the default of ``chamelion score-map``, and GT points, the
DynamicMap Benchmark's unit). Speed: scans per second of ``build_map`` on scans already in memory
(the mapping itself) and end to end from the bag; the ``none`` method in the same process is the
baseline (accumulation only), so the ratio shows what removal costs on this machine.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import tempfile
import time
from pathlib import Path

import numpy as np

from chamelion_cli.io.pcd import read_pcd
from chamelion_cli.io.session import open_session
from chamelion_cli.mapping.build import build_map
from chamelion_cli.score.map_cleaning import score_map_cleaning
from chamelion_cli.types import Scan

AV2 = Path(__file__).resolve().parents[1].parent / "shared" / "data" / "real" / "av2_sensor_test_logs"
AV2_LOG = AV2 / "sensor" / "val" / "7fab2350-7eaf-3b7e-a39d-6937a4c1bede"


def _scenario(root: Path, scene: str, frames: int, seed: int, sensor: str) -> Path:
    from chamelion_cli.sim import simulate_scenario

    out = root / f"{scene}_{sensor}_{frames}_{seed}"
    if not (out / "prior_map_raw.pcd").exists():
        simulate_scenario(out, scene=scene, sensor=sensor, seed=seed, frames=frames, single_session=True)
    return out


def accuracy(
    root: Path, scenes: list[str], methods: list[str], frames: int, seeds: list[int], sensor: str
) -> list[dict]:
    """SA / DA / AA per scene, seed and method, with the mapping speed (wall and CPU)."""
    rows = []
    for scene, seed in [(sc, sd) for sd in seeds for sc in scenes]:
        scen = _scenario(root, scene, frames, seed, sensor)
        scans = list(open_session(scen / "session_a", require_poses=True))
        raw = read_pcd(scen / "prior_map_raw.pcd")
        for method in methods:
            out = root / f"{scene}_{method}.pcd"
            t0, c0 = time.perf_counter(), time.process_time()
            summary = build_map(scans, out, hd_removal=method, force=True)
            dt, cpu = time.perf_counter() - t0, time.process_time() - c0
            built = read_pcd(out).points
            v = score_map_cleaning(built, raw.points, raw.fields["label"])
            p = score_map_cleaning(built, raw.points, raw.fields["label"], unit="point")
            row = {
                "scene": scene,
                "seed": seed,
                "sensor": sensor,
                "method": method,
                "scans": len(scans),
                "scans_per_s": len(scans) / dt,
                "cpu_ms_per_scan": 1000 * cpu / len(scans),
                "voxel": v.to_dict(),
                "point": p.to_dict(),
                "dynamic_tracks": summary.dynamic_tracks,
            }
            rows.append(row)
            print(
                f"{sensor} {scene:7s} {seed} {method:9s} SA {v.sa:.4f} DA {v.da:.4f} AA {v.aa:.4f} | points "
                f"SA {p.sa:.4f} DA {p.da:.4f} | {len(scans) / dt:5.1f} scans/s, "
                f"{1000 * cpu / len(scans):4.0f} ms CPU/scan",
                flush=True,
            )
    return rows


def speed(root: Path, frames: int, seed: int, sensor: str, repeats: int) -> dict:
    """Scans/s of tracking vs none on the same scans, and tracking end to end from the bag."""
    scen = _scenario(root, "site", frames, seed, sensor)
    scans = list(open_session(scen / "session_a", require_poses=True))
    n_points = int(np.mean([s.num_points for s in scans]))
    # Wall time and this process's CPU time: on a shared machine (other jobs on the same two
    # cores) the wall clock mostly measures the neighbours; CPU time is what one core spends.
    best: dict[str, float] = {}
    cpu: dict[str, float] = {}
    for _ in range(repeats):
        for method in ("none", "tracking"):
            t0, c0 = time.perf_counter(), time.process_time()
            build_map(scans, root / f"speed_{method}.pcd", hd_removal=method, force=True)
            best[method] = min(best.get(method, np.inf), time.perf_counter() - t0)
            cpu[method] = min(cpu.get(method, np.inf), time.process_time() - c0)
    t0, c0 = time.perf_counter(), time.process_time()
    build_map(scen / "session_a", root / "speed_e2e.pcd", force=True)
    e2e, e2e_cpu = time.perf_counter() - t0, time.process_time() - c0
    n = len(scans)
    res = {
        "sensor": sensor,
        "scans": n,
        "points_per_scan": n_points,
        "load_average": os.getloadavg()[0],
        "none_scans_per_s": n / best["none"],
        "tracking_scans_per_s": n / best["tracking"],
        "tracking_end_to_end_scans_per_s": n / e2e,
        "none_scans_per_cpu_s": n / cpu["none"],
        "tracking_scans_per_cpu_s": n / cpu["tracking"],
        "tracking_end_to_end_scans_per_cpu_s": n / e2e_cpu,
        "ratio_tracking_to_none_time": best["tracking"] / best["none"],
        "ratio_tracking_to_none_cpu": cpu["tracking"] / cpu["none"],
    }
    print(json.dumps(res, indent=1), flush=True)
    return res


def _feather(path: Path) -> dict[str, np.ndarray]:
    import pyarrow.feather as feather

    table = feather.read_table(path)
    return {name: table.column(name).to_numpy() for name in table.column_names}


def _se3(row: dict[str, np.ndarray], i: int) -> np.ndarray:
    from chamelion_cli.geometry.transforms import matrix_from_quat

    pose = np.eye(4)
    # Argoverse stores (qw, qx, qy, qz); matrix_from_quat takes (x, y, z, w)
    pose[:3, :3] = matrix_from_quat(np.array([row["qx"][i], row["qy"][i], row["qz"][i], row["qw"][i]]))
    pose[:3, 3] = [row["tx_m"][i], row["ty_m"][i], row["tz_m"][i]]
    return pose


def av2(root: Path, methods: list[str]) -> list[dict]:
    """Flagged-dynamic points of the labelled Argoverse 2 sweep that each method keeps in the map."""
    from chamelion_cli.geometry.voxels import pack_keys, voxel_coords

    sweeps = sorted((AV2_LOG / "sensors" / "lidar").glob("*.feather"))
    poses = _feather(AV2_LOG / "city_SE3_egovehicle.feather")
    calib = _feather(AV2_LOG / "calibration" / "egovehicle_SE3_sensor.feather")
    lidar = int(np.flatnonzero(calib["sensor_name"] == "up_lidar")[0])
    ego_lidar = _se3(calib, lidar)
    lidar_ego = np.linalg.inv(ego_lidar)
    flow = _feather(AV2_LOG / "flow_labels.feather")
    dynamic = flow["dynamic"].astype(bool)
    scans, first_city = [], None
    for k, path in enumerate(sweeps):
        stamp = int(path.stem)
        pts_ego = np.column_stack([_feather(path)[c] for c in "xyz"]).astype(np.float64)
        i = int(np.argmin(np.abs(poses["timestamp_ns"] - stamp)))
        city_ego = _se3(poses, i)
        sensor = (pts_ego @ lidar_ego[:3, :3].T + lidar_ego[:3, 3]).astype(np.float32)
        city_lidar = city_ego @ ego_lidar
        if k == 0:
            first_city = pts_ego @ city_ego[:3, :3].T + city_ego[:3, 3]
        labels = dynamic.astype(np.uint32) * 251 if k == 0 else np.zeros(len(sensor), np.uint32)
        scans.append(Scan(k, stamp, "up_lidar", sensor, {"label": labels}, pose=city_lidar))
    rows = []
    dyn_keys = pack_keys(voxel_coords(first_city[dynamic], 0.1))
    for method in methods:
        out = root / f"av2_{method}.pcd"
        build_map(scans, out, hd_removal=method, force=True)
        built = np.unique(pack_keys(voxel_coords(read_pcd(out).points, 0.1)))
        kept = int(np.isin(dyn_keys, built).sum())
        rows.append({"method": method, "dynamic_points": int(dynamic.sum()), "kept": kept})
        print(f"av2 {method:9s} keeps {kept} of {int(dynamic.sum())} flagged-dynamic points", flush=True)
    return rows


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scenes", nargs="+", default=["site", "office"])
    ap.add_argument("--methods", nargs="+", default=["tracking", "dufomap", "none"])
    ap.add_argument("--frames", type=int, default=100)
    ap.add_argument("--seeds", type=int, nargs="+", default=[0], help="simulate seeds (speed uses the first)")
    ap.add_argument("--sensor", default="os1-32")
    ap.add_argument("--repeats", type=int, default=2)
    ap.add_argument("--no-speed", action="store_true")
    ap.add_argument("--av2", action="store_true", help="also the Argoverse 2 sweeps (pip install pyarrow)")
    ap.add_argument("--work", type=Path, default=None, help="keep scenarios here (default: a temp dir)")
    ap.add_argument("--json", type=Path, default=None)
    args = ap.parse_args()
    root = args.work or Path(tempfile.mkdtemp(prefix="bench_build_map_"))
    root.mkdir(parents=True, exist_ok=True)
    print(
        f"machine: {platform.processor() or platform.machine()}, {os.cpu_count()} cpus; "
        f"{time.strftime('%Y-%m-%d')}"
    )
    result: dict = {
        "accuracy": accuracy(root, args.scenes, args.methods, args.frames, args.seeds, args.sensor)
    }
    if not args.no_speed:
        result["speed"] = speed(root, args.frames, args.seeds[0], args.sensor, args.repeats)
    if args.av2:
        result["av2"] = av2(root, args.methods)
    if args.json:
        args.json.write_text(json.dumps(result, indent=1) + "\n")


if __name__ == "__main__":
    main()
