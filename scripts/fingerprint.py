"""Fingerprint of a detect run: hashes of every scan's labels, the map files and the scores.

Why: a refactor must not change what the tool outputs. Run the quickstart before and after a change
and compare the two fingerprints::

    OUT=out/before bash examples/quickstart.sh   # on the old commit
    python scripts/fingerprint.py out/before > before.json
    OUT=out/after bash examples/quickstart.sh    # on the new commit
    python scripts/fingerprint.py out/after > after.json
    python scripts/fingerprint.py --compare before.json after.json

Timing fields (wall clock, scans per second, versions, paths) are left out: only what the run
decided is hashed.
"""

from __future__ import annotations

import argparse
import csv
import hashlib
import json
import sys
from pathlib import Path

import numpy as np

# Columns of frames.csv and keys of run.json/score.json that measure time or name the machine.
_VOLATILE = ("time", "ms_", "seconds", "per_second", "version", "path", "machine", "host", "date")
_VOLATILE_KEYS = {"run", "run_dir", "free_space", "map_ground_truth"}


def _volatile(key: str) -> bool:
    key = key.lower()
    return key in _VOLATILE_KEYS or key.startswith("t_") or any(part in key for part in _VOLATILE)


def _digest(array: np.ndarray) -> str:
    return hashlib.sha256(np.ascontiguousarray(array).tobytes()).hexdigest()[:16]


def _clean(obj: object) -> object:
    if isinstance(obj, dict):
        return {k: _clean(v) for k, v in sorted(obj.items()) if not _volatile(str(k))}
    if isinstance(obj, list):
        return [_clean(v) for v in obj]
    if isinstance(obj, float):
        return round(obj, 9)
    return obj


def fingerprint(out: Path) -> dict[str, object]:
    """Hashes of a quickstart output folder (``OUT`` of examples/quickstart.sh)."""
    from chamelion_cli.io.pcd import read_pcd
    from chamelion_cli.io.runbag import MAP_TOPIC, SCANS_TOPIC, find_run_bag
    from chamelion_cli.io.session import open_session

    run = out / "run"
    result: dict[str, object] = {}
    for name in ("prior.pcd", "run/map_updated.pcd", "run/map_labels.pcd"):
        cloud = read_pcd(out / name)
        result[name] = {"points": _digest(cloud.points.astype(np.float32))} | {
            k: _digest(np.asarray(v)) for k, v in sorted(cloud.fields.items())
        }
    free = out / "prior.free.npz"
    if free.exists():
        with np.load(free) as npz:
            result["prior.free.npz"] = {k: _digest(npz[k]) for k in sorted(npz.files)}
    bag = find_run_bag(run)
    scans: dict[str, list[str]] = {}
    for topic in (SCANS_TOPIC, MAP_TOPIC):
        for scan in open_session(bag, topic=topic, require_poses=False):
            scans.setdefault(f"{topic}:points", []).append(_digest(scan.points.astype(np.float32)))
            for key, values in sorted(scan.fields.items()):
                scans.setdefault(f"{topic}:{key}", []).append(_digest(np.asarray(values)))
    result["bag"] = {k: hashlib.sha256("".join(v).encode()).hexdigest()[:16] for k, v in scans.items()}
    result["bag_messages"] = {k: len(v) for k, v in scans.items()}
    with open(run / "frames.csv", newline="") as f:
        rows = [{k: v for k, v in row.items() if not _volatile(k)} for row in csv.DictReader(f)]
    result["frames.csv"] = hashlib.sha256(json.dumps(rows, sort_keys=True).encode()).hexdigest()[:16]
    result["run.json:summary"] = _clean(json.loads((run / "run.json").read_text()).get("summary", {}))
    result["score.json"] = _clean(json.loads((run / "score.json").read_text()))
    return result


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("paths", nargs="+", type=Path)
    parser.add_argument("--compare", action="store_true", help="compare two fingerprint JSON files")
    args = parser.parse_args(argv)
    if args.compare:
        a, b = (json.loads(p.read_text()) for p in args.paths)
        diff = [k for k in sorted(set(a) | set(b)) if a.get(k) != b.get(k)]
        for key in diff:
            print(f"differs: {key}\n  before: {a.get(key)}\n  after:  {b.get(key)}")
        print("identical" if not diff else f"{len(diff)} of {len(set(a) | set(b))} entries differ")
        return 1 if diff else 0
    json.dump(fingerprint(args.paths[0]), sys.stdout, indent=1, sort_keys=True)
    print()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
