"""Growing the map: how precise the insertion of confirmed positive changes is, and its thresholds.

For each seed: simulate a small scenario, build the prior from session A, run ``detect`` on
session B once while recording what the insertion map is fed (sensor, points, final labels per
scan), then replay the insertion map over a grid of (miss weight, threshold) on those records. An
inserted point is true when a session-B point that the simulator labels positive change (1) lies
within 0.2 m of it (score's map matching distance); "walker" counts the inserted points nearer a
high-dynamic (251) point than that. Recall: the share of B's truly new 0.1 m cells seen in at least
three scans that have an inserted point within 0.2 m.

    .venv/bin/python bench/map_insert.py --seeds 201-208 --frames 30 -o out/p3/insert_tune
    .venv/bin/python bench/map_insert.py --seeds 301,401-403 --frames 30 --grid default -o out/p3/insert_test
    .venv/bin/python bench/map_insert.py --check OUT/run OUT/scenario/session_b   # a finished run
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
from pathlib import Path

import numpy as np

FAMILIES = ("site", "office")
MISS = (0.25, 0.5, 1.0, 2.0)
THRESHOLD = (2.0, 3.0, 4.0, 6.0, 8.0)
MATCH = 0.2  # metres: score's map label transfer distance


def _seeds(text: str) -> list[int]:
    out: list[int] = []
    for part in text.split(","):
        lo, _, hi = part.partition("-")
        out += list(range(int(lo), int(hi or lo) + 1))
    return out


def _cli(*args: str) -> None:
    subprocess.run([str(Path(sys.executable).with_name("chamelion")), *args], check=True)


def record(seed: int, frames: int, root: Path) -> dict:
    """Simulate, build the prior, detect once; the insertion map's inputs and B's truth."""
    from chamelion_cli.detect import map_insert, processor
    from chamelion_cli.detect.pipeline import detect
    from chamelion_cli.io.session import open_session

    family = FAMILIES[seed % 2]
    work = root / str(seed)
    sc = work / "scenario"
    if not (sc / "scenario.json").exists():
        _cli("simulate", str(sc), "--scene", family, "--frames", str(frames), "--seed", str(seed), "--force")
    prior = work / "prior.pcd"
    if not prior.exists():
        _cli("build-map", str(sc / "session_a"), "-o", str(prior), "--force", "-q")
    fed: list[tuple[np.ndarray, np.ndarray, np.ndarray]] = []
    frees: list = []

    class Recording(map_insert.InsertionMap):
        def __init__(self, config, free=None):
            super().__init__(config, free)
            frees.append(free)

        def fold(self, sensor, points_map, change):
            fed.append((np.array(sensor), np.array(points_map, dtype=np.float32), np.array(change)))
            return super().fold(sensor, points_map, change)

    processor.InsertionMap = Recording  # type: ignore[misc]
    try:
        summary = detect(sc / "session_b", prior, work / "run", force=True)
    finally:
        processor.InsertionMap = map_insert.InsertionMap  # type: ignore[misc]
    truth_pos, truth_dyn = [], []
    for scan in open_session(sc / "session_b"):
        if scan.pose is None:
            continue
        pts = scan.points_in_map()
        lab = np.asarray(scan.fields["label"])
        ok = scan.valid
        truth_pos.append((pts[ok & (lab == 1)], scan.index))
        truth_dyn.append(pts[ok & (lab == 251)])
    return {
        "seed": seed,
        "family": family,
        "fed": fed,
        "free": frees[0],
        "pos": truth_pos,
        "dyn": np.concatenate(truth_dyn) if truth_dyn else np.zeros((0, 3)),
        "num_pc": summary.num_pc,
    }


def score(rec: dict, miss: float, threshold: float) -> dict:
    """Replay the insertion map with these weights; precision and recall against B's truth."""
    from scipy.spatial import cKDTree

    from chamelion_cli.detect.config import DetectConfig
    from chamelion_cli.detect.map_insert import InsertionMap

    cfg = DetectConfig(insert_miss=miss, insert_threshold=threshold, insert_clamp=2 * threshold)
    imap = InsertionMap(cfg.insert_config(), rec["free"])
    for sensor, pts, change in rec["fed"]:
        imap.fold(sensor, pts.astype(np.float64), change)
    ins = imap.inserted().points
    pos = np.concatenate([p for p, _ in rec["pos"]]) if rec["pos"] else np.zeros((0, 3))
    n = len(ins)
    true = walker = 0
    if n and len(pos):
        d, _ = cKDTree(pos).query(ins, distance_upper_bound=MATCH)
        true = int(np.count_nonzero(np.isfinite(d)))
    if n and len(rec["dyn"]):
        dd, _ = cKDTree(rec["dyn"]).query(ins, distance_upper_bound=MATCH)
        walker = int(np.count_nonzero(np.isfinite(dd)))
    # truly new cells seen in >= 3 scans
    cells: dict[tuple[int, int, int], set[int]] = {}
    for p, idx in rec["pos"]:
        for c in {tuple(v) for v in np.floor(p / 0.1).astype(np.int64).tolist()}:
            cells.setdefault(c, set()).add(idx)
    seen = np.array([c for c, s in cells.items() if len(s) >= 3], dtype=np.float64).reshape(-1, 3)
    covered = 0
    if len(seen) and n:
        d2, _ = cKDTree(ins).query((seen + 0.5) * 0.1, distance_upper_bound=MATCH)
        covered = int(np.count_nonzero(np.isfinite(d2)))
    return {"inserted": n, "true": true, "walker": walker, "seen_cells": len(seen), "covered": covered}


def check(run: Path, session: Path) -> dict:
    """A finished run's inserted points (map_updated.pcd, source 1) against session B's truth."""
    from scipy.spatial import cKDTree

    from chamelion_cli.io.pcd import read_pcd
    from chamelion_cli.io.session import open_session

    grown = read_pcd(run / "map_updated.pcd")
    ins = grown.points[grown.fields["source"] == 1].astype(np.float64)
    pos, dyn = [], []
    for scan in open_session(session):
        if scan.pose is not None:
            pts, lab = scan.points_in_map(), np.asarray(scan.fields["label"])
            pos.append(pts[scan.valid & (lab == 1)])
            dyn.append(pts[scan.valid & (lab == 251)])
    out = {"inserted": len(ins), "true": 0, "walker": 0}
    for key, truth in (("true", np.concatenate(pos)), ("walker", np.concatenate(dyn))):
        if len(ins) and len(truth):
            d, _ = cKDTree(truth).query(ins, distance_upper_bound=MATCH)
            out[key] = int(np.count_nonzero(np.isfinite(d)))
    return out


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--check", nargs=2, type=Path, metavar=("RUN", "SESSION_B"))
    ap.add_argument("--seeds")
    ap.add_argument("--frames", type=int, default=30)
    ap.add_argument("--grid", choices=("full", "default"), default="full")
    ap.add_argument("-o", "--out", type=Path)
    args = ap.parse_args()
    if args.check:
        print(json.dumps(check(*args.check)))
        return 0
    from chamelion_cli.detect.config import DetectConfig

    d = DetectConfig()
    grid = (
        [(m, t) for m in MISS for t in THRESHOLD]
        if args.grid == "full"
        else [(d.insert_miss, d.insert_threshold)]
    )
    rows = []
    for seed in _seeds(args.seeds):
        rec = record(seed, args.frames, args.out)
        for miss, thr in grid:
            r = score(rec, miss, thr) | {
                "seed": seed,
                "family": rec["family"],
                "miss": miss,
                "threshold": thr,
            }
            rows.append(r)
            print(json.dumps(r), flush=True)
    (args.out / "rows.json").write_text(json.dumps(rows, indent=1))
    print("\n| miss | threshold | inserted | precision | walker share | recall (cells seen >= 3 scans) |")
    print("|---:|---:|---:|---:|---:|---:|")
    for miss, thr in grid:
        sel = [r for r in rows if r["miss"] == miss and r["threshold"] == thr]
        n = sum(r["inserted"] for r in sel)
        t = sum(r["true"] for r in sel)
        w = sum(r["walker"] for r in sel)
        c, s = sum(r["covered"] for r in sel), sum(r["seen_cells"] for r in sel)
        nan = float("nan")
        prec, walk = (t / n, w / n) if n else (nan, nan)
        recall = c / s if s else nan
        print(f"| {miss:g} | {thr:g} | {n} | {prec:.3f} | {walk:.4f} | {recall:.3f} |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
