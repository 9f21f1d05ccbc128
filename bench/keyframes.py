"""Keyframes (``detect --keyframe D``): accuracy and detector time against every scan, per setting.

    .venv/bin/python bench/keyframes.py choose [--seeds 201 202] [--distances 0 0.5 1 1.5]
    .venv/bin/python bench/keyframes.py check  [--seeds 301 401] [--distances 0 1]

``choose`` runs on tuning seeds (201-208: never training, never test), ``check`` on test seeds;
both run ``detect`` (the default method, the CLI's code path in-process, true poses) on simulated
site/office scenarios (32-beam spinning and a solid-state cone) at each keyframe distance and
score it with ``chamelion score``'s code. Reported: scan IoU_PC, map PR/RR/F1, keyframes share,
the detect stage's seconds a scan, each setting's difference to every scan (distance 0).
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import time
from pathlib import Path

from chamelion_cli.detect.config import DetectConfig
from chamelion_cli.detect.pipeline import detect
from chamelion_cli.detect.tune import simulated_scenario
from chamelion_cli.score.compare import score_run

FAMILIES = (("site", "os1-32"), ("office", "os1-32"), ("site", "livox"))


def _run(sc: Path, distance: float) -> dict:
    out = sc / f"run_keyframe{distance:g}"
    t0 = time.perf_counter()
    summary = detect(sc / "session_b", sc / "prior_map.pcd", out, DetectConfig(keyframe_distance=distance),
                     force=True, align=False)  # fmt: skip
    wall = time.perf_counter() - t0
    score = score_run(out, sc / "session_b", sc / "prior_map.pcd", keep_bev=False)
    key = json.loads((out / "run.json").read_text())["keyframes"]
    return {
        "iou": score.scan.iou,
        "pr": score.map.pr,
        "rr": score.map.rr,
        "f1": score.map.f1,
        "keyframes": key["keyframes"] / max(1, summary.num_scans),
        "detect_ms": 1e3 * summary.stage_seconds["detect"] / max(1, summary.num_scans),
        "wall_s": wall,
    }


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("mode", choices=("choose", "check"))
    ap.add_argument("--seeds", type=int, nargs="+")
    ap.add_argument("--distances", type=float, nargs="+")
    ap.add_argument("--frames", type=int, default=40)
    ap.add_argument("--out", default="out/bench_keyframes")
    ap.add_argument("--json")
    args = ap.parse_args(argv)
    seeds = args.seeds or ([201, 202] if args.mode == "choose" else [301, 401])
    distances = args.distances or ([0.0, 0.5, 1.0, 1.5] if args.mode == "choose" else [0.0, 1.0])
    if 0.0 not in distances:
        distances = [0.0, *distances]
    rows = []
    for seed in seeds:
        for scene, sensor in FAMILIES:
            sc = simulated_scenario(Path(args.out), scene, sensor, seed, args.frames)
            base = None
            for d in distances:
                r = {"scene": scene, "sensor": sensor, "seed": seed, "distance": d, **_run(sc, d)}
                base = base or r
                r["d_iou"], r["d_f1"] = r["iou"] - base["iou"], r["f1"] - base["f1"]
                rows.append(r)
                print(json.dumps(r), flush=True)
    if args.json:
        Path(args.json).write_text(json.dumps(rows, indent=1))
    print(f"\n{platform.processor() or platform.machine()}, {len(os.sched_getaffinity(0))} cores; "
          f"{time.strftime('%Y-%m-%d %H:%M UTC', time.gmtime())}; load {os.getloadavg()[0]:.1f}; "
          f"seeds {seeds}, {args.frames} frames")  # fmt: skip
    head = "| scene | sensor | seed | keyframe m | keyframes | IoU_PC | Δ | PR | RR | F1 | Δ | detect ms |"
    print("\n" + head)
    print("|---|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|")
    for r in rows:
        print(f"| {r['scene']} | {r['sensor']} | {r['seed']} | {r['distance']:g} | {r['keyframes']:.2f} | "
              f"{r['iou']:.3f} | {r['d_iou']:+.3f} | {r['pr']:.3f} | {r['rr']:.3f} | {r['f1']:.3f} | "
              f"{r['d_f1']:+.3f} | {r['detect_ms']:.0f} |")  # fmt: skip
    print("\n| keyframe m | mean Δ IoU_PC | worst Δ IoU_PC | mean Δ F1 | worst Δ F1 | keyframes |")
    print("|---:|---:|---:|---:|---:|---:|")
    for d in distances:
        sel = [r for r in rows if r["distance"] == d]
        n = len(sel)
        print(f"| {d:g} | {sum(r['d_iou'] for r in sel) / n:+.4f} | {min(r['d_iou'] for r in sel):+.4f} | "
              f"{sum(r['d_f1'] for r in sel) / n:+.4f} | {min(r['d_f1'] for r in sel):+.4f} | "
              f"{sum(r['keyframes'] for r in sel) / n:.2f} |")  # fmt: skip
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
