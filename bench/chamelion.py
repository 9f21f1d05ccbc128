"""Benchmarks of the learned detector (``detect --method chamelion``): accuracy, robustness, speed.

    .venv/bin/python bench/chamelion.py compare  [--model M] [--seed 301] [--frames 40]
    .venv/bin/python bench/chamelion.py robust   [--model M] [--seed 311] [--frames 40]
    .venv/bin/python bench/chamelion.py speed    [--model M] [--frames 40]

The thresholds these runs use are the model's recommended ones, chosen by ``chamelion tune``
(:mod:`chamelion_cli.detect.tune`, on seeds never used here).
``compare``: chamelion (the default: network + evidence fusion), the network alone (fusion off, its
own tuned values), occupancy and visibility end to end (the CLI's code path), scored with
``chamelion score``'s code, on site and office scenarios with 16/32/64-beam and solid-state sensors.
``robust``: F1 at ``--pose-noise`` 0 and 1 (same scene and seed), and with the prior map
accumulated at 0.05-0.3 m (site only; the simulator builds the same scenario's map at that voxel).
``speed``: a 32-beam site session, 50 m crop: scans/s and ms per stage for chamelion and occupancy
in the same process, plus the learned detector's own split (voxelize / network / slice); also the
network alone (fusion off) and the default with the kernel-map search in torch ops (the baseline
of the compiled search).
"""

from __future__ import annotations

import argparse
import csv
import json
import os
import platform
import time
from pathlib import Path

import numpy as np

from chamelion_cli.detect.config import DetectConfig
from chamelion_cli.detect.detectors.base import get_detector
from chamelion_cli.detect.pipeline import detect
from chamelion_cli.detect.processor import FrameProcessor
from chamelion_cli.detect.tune import FAMILIES, simulated_scenario
from chamelion_cli.io.pcd import read_pcd
from chamelion_cli.io.session import open_session
from chamelion_cli.score.compare import score_run


def _machine() -> str:
    return f"{platform.processor() or platform.machine()}, {len(os.sched_getaffinity(0))} cores"


def _scenario(
    root: Path, scene: str, sensor: str, frames: int, seed: int, pose_noise: float = 0.0, voxel: float = 0.1
) -> Path:
    return simulated_scenario(root, scene, sensor, seed, frames, pose_noise=pose_noise, voxel=voxel)


def _opts(args: argparse.Namespace) -> dict:
    # One torch thread: two threads are far slower on a small machine that other jobs load.
    return {"threads": 1, **({"model": args.model} if args.model else {})}


def _network_only(options: dict) -> dict:
    """The network's own tuned values with evidence fusion off (``chamelion tune``'s ``network_only``)."""
    from chamelion_cli.detect.detectors.learned import default_weights_path
    from chamelion_cli.model.checkpoint import read_metadata

    meta = read_metadata(options.get("model") or default_weights_path())
    values = meta.get("training", {}).get("threshold_sweep", {}).get("network_only")
    return {k: float(v) for k, v in (values or {"fuse_scan": 0.0, "fuse_map": 0.0}).items()}


def _run_and_score(
    sc: Path, method: str, options: dict, tag: str = "", align: bool = False, **values
) -> tuple:
    # The simulated poses are the true ones: no automatic alignment unless a setting asks for it.
    # Values not given: the detector's recommended ones (detect's rule).
    run = sc / f"run_{method}{tag}"
    config = DetectConfig(method=method, options=options, **values)
    summ = detect(sc / "session_b", sc / "prior_map.pcd", run, config, force=True, align=align)
    s = score_run(run, sc / "session_b", sc / "prior_map.pcd", keep_bev=False)
    return s, summ


def compare(args: argparse.Namespace) -> None:
    root = Path(args.out)
    rows = []
    fams = [f for f in FAMILIES if args.scene in ("", f[0]) and args.sensor in ("", f[1])]
    for scene, sensor in fams:
        sc = _scenario(root, scene, sensor, args.frames, args.seed)
        # "network": the same model with evidence fusion off, at the network's own swept values.
        for method in ("chamelion", "network", "occupancy", "visibility"):
            opts = _opts(args) if method in ("chamelion", "network") else {}
            if method == "network":
                s, summ = _run_and_score(sc, "chamelion", opts, tag="_network", **_network_only(opts))
            else:
                s, summ = _run_and_score(sc, method, opts)
            rows.append(
                (scene, sensor, method, s.scan.iou, s.map.pr, s.map.rr, s.map.f1, summ.scans_per_second)
            )
            print(f"{scene} {sensor} {method}: IoU {s.scan.iou:.3f} PR {s.map.pr:.3f} RR {s.map.rr:.3f} "
                  f"F1 {s.map.f1:.3f}", flush=True)  # fmt: skip
    if args.json:
        keys = ("scene", "sensor", "method", "iou", "pr", "rr", "f1", "scans_per_second")
        Path(args.json).write_text(json.dumps([dict(zip(keys, r, strict=True)) for r in rows], indent=1))
    print(f"\n{_machine()}; {time.strftime('%Y-%m-%d')}; seed {args.seed}, {args.frames} frames per session")
    print("\n| scene | sensor | method | IoU_PC | PR | RR | F1 | scans/s |")
    print("|---|---|---|---:|---:|---:|---:|---:|")
    for r in rows:
        print(f"| {r[0]} | {r[1]} | {r[2]} | " + " | ".join(f"{v:.3f}" for v in r[3:7]) + f" | {r[7]:.1f} |")
    for learned in ("chamelion", "network"):
        wins = []
        for scene, sensor in fams:
            got = {r[2]: r for r in rows if r[0] == scene and r[1] == sensor}
            c = got[learned]
            wins.append((scene, sensor, all(c[3] > got[m][3] for m in ("occupancy", "visibility")),
                         all(c[6] > got[m][6] for m in ("occupancy", "visibility"))))  # fmt: skip
        print(f"\n{learned} beats both classical detectors (IoU_PC, F1): "
              + ", ".join(f"{a}/{b} {i}/{f}" for a, b, i, f in wins))  # fmt: skip


def robust(args: argparse.Namespace) -> None:
    root = Path(args.out)
    print(f"{_machine()}; {time.strftime('%Y-%m-%d')}; seed {args.seed}, {args.frames} frames")
    print("\n| scene | sensor | setting | IoU_PC | PR | RR | F1 |")
    print("|---|---|---|---:|---:|---:|---:|")
    for scene, sensor in (("site", "os1-32"), ("office", "os1-32")):
        for noise, align in ((0.0, False), (1.0, False), (1.0, True)):
            sc = _scenario(root, scene, sensor, args.frames, args.seed, pose_noise=noise)
            s, _ = _run_and_score(sc, "chamelion", _opts(args), tag="_align" if align else "", align=align)
            what = f"pose noise {noise:g}" + (" + --align" if align else "")
            print(f"| {scene} | {sensor} | {what} | {s.scan.iou:.3f} | {s.map.pr:.3f} | "
                  f"{s.map.rr:.3f} | {s.map.f1:.3f} |", flush=True)  # fmt: skip
        if scene != "site":
            continue  # map voxel sizes on one scene: each is a full simulate + detect run
        for v in (0.05, 0.1, 0.2, 0.3):
            # The same scenario (seed, sessions) with its prior map accumulated at voxel v.
            sc = _scenario(root, scene, sensor, args.frames, args.seed, voxel=v)
            s, _ = _run_and_score(sc, "chamelion", _opts(args))
            print(f"| {scene} | {sensor} | map voxel {v:g} m | {s.scan.iou:.3f} | {s.map.pr:.3f} | "
                  f"{s.map.rr:.3f} | {s.map.f1:.3f} |", flush=True)  # fmt: skip


def speed(args: argparse.Namespace) -> None:
    from chamelion_cli.detect.detectors import learned

    root = Path(args.out)
    sc = _scenario(root, "site", "os1-32", args.frames, args.seed)
    print(f"{_machine()}; {time.strftime('%Y-%m-%d')}; site os1-32, {args.frames} frames, 50 m crop")
    captured: dict = {}
    orig = learned.LearnedDetector.prepare

    def keep(self, prior_map, config, _orig=orig):
        captured["det"] = self
        return _orig(self, prior_map, config)

    learned.LearnedDetector.prepare = keep
    # "network": the learned detector with evidence fusion off (what fusion costs, same process);
    # "torch search": the default again with the kernel-map search in torch ops instead of the
    # compiled loop (the baseline of that optimisation, same process; same outputs)
    from chamelion_cli.model.sparse import kernel_map

    for name in ("occupancy", "chamelion", "network", "torch search"):
        method = "occupancy" if name == "occupancy" else "chamelion"
        opts = _opts(args) if method == "chamelion" else {}
        cfg = {"fuse_scan": 0.0, "fuse_map": 0.0} if name == "network" else {}
        kernel_map.SEARCH_ENGINE = "torch" if name == "torch search" else "auto"
        run = sc / f"speed_{name.replace(' ', '_')}"
        config = DetectConfig(method=method, options=opts, **cfg)
        detect(sc / "session_b", sc / "prior_map.pcd", run, config, force=True)
        w0 = time.perf_counter()
        summ = detect(sc / "session_b", sc / "prior_map.pcd", run, config, force=True)
        wall = time.perf_counter() - w0
        with (run / "frames.csv").open() as fh:
            rows = list(csv.DictReader(fh))
        stages = {k[2:]: 1000 * np.mean([float(r[k]) for r in rows]) for k in rows[0] if k.startswith("t_")}
        crop = np.mean([int(r["num_map_local"]) for r in rows])
        line = (
            f"{name:12s} {summ.num_scans / wall:5.2f} scans/s end to end; {crop:,.0f} map points/crop; "
            "ms/scan " + ", ".join(f"{k} {v:.1f}" for k, v in stages.items())
        )
        if method == "chamelion":
            t = captured["det"].timings
            line += (
                " (of detect: "
                + ", ".join(f"{k} {1000 * v / summ.num_scans:.1f}" for k, v in t.items())
                + ")"
            )
        print(line, flush=True)
    kernel_map.SEARCH_ENGINE = "auto"
    learned.LearnedDetector.prepare = orig
    _search_ab(sc, args)


def _search_ab(sc: Path, args: argparse.Namespace, rounds: int = 3) -> None:
    """The learned detector alone on the same 40 frames, the kernel-map search engine alternating
    between rounds (same process, same inputs): median ms a scan of detect and of its voxelize."""
    from chamelion_cli.model.sparse import kernel_map

    prior = read_pcd(sc / "prior_map.pcd")
    det = get_detector("chamelion", **_opts(args))
    proc = FrameProcessor(prior, det, DetectConfig(method="chamelion"), fused=False)
    frames = [proc.make_frame(s) for s in open_session(sc / "session_b") if s.pose is not None]
    res: dict[str, list[tuple[float, float]]] = {"auto": [], "torch": []}
    for _ in range(rounds):
        for engine in ("auto", "torch"):
            kernel_map.SEARCH_ENGINE = engine
            det.detect(frames[0])  # warm (compilation, the map cache)
            det.timings["voxelize"] = 0.0
            t0 = time.perf_counter()
            for f in frames:
                det.detect(f)
            res[engine].append(
                ((time.perf_counter() - t0) / len(frames), det.timings["voxelize"] / len(frames))
            )
    kernel_map.SEARCH_ENGINE = "auto"
    med = {e: (1000 * float(np.median([a for a, _ in v])), 1000 * float(np.median([b for _, b in v])))
           for e, v in res.items()}  # fmt: skip
    print(
        f"kernel-map search, learned detector alone, {rounds} alternating rounds, median ms/scan: "
        f"compiled detect {med['auto'][0]:.1f} (voxelize {med['auto'][1]:.1f}), "
        f"torch detect {med['torch'][0]:.1f} (voxelize {med['torch'][1]:.1f}); "
        f"ratio {med['torch'][0] / med['auto'][0]:.2f}x",
        flush=True,
    )


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("what", choices=("compare", "robust", "speed"))
    p.add_argument("--model", default="", help="checkpoint (default: the shipped weights)")
    p.add_argument("--out", default="/tmp/bench_chamelion")
    p.add_argument("--frames", type=int, default=40)
    p.add_argument("--seed", type=int, default=301)
    p.add_argument("--json", default="")
    p.add_argument("--scene", default="", help="compare: only this scene family")
    p.add_argument("--sensor", default="", help="compare: only this sensor")
    args = p.parse_args(argv)
    {"compare": compare, "robust": robust, "speed": speed}[args.what](args)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
