"""Benchmark of `chamelion track`: memory and time per session over a chain of sessions.

    .venv/bin/chamelion simulate out/chain5 --sessions 5 --own-frames --frames 100 --seed 201
    .venv/bin/python bench/track.py out/chain5 --site out/chain5_site --method visibility

Runs :func:`chamelion_cli.track.track` over ``SCENARIO/session_1 .. session_N`` in this process and
prints, per session, the seconds of its parts (build-map or detect, the history fold and picture),
the process's resident memory after the session and its peak so far. Memory is flat when the
resident size after each session stays where it was after the second; runtime is the sum of its
parts when the total equals the summed parts plus a constant start-up (no cost that grows with the
number of sessions done before).
"""

from __future__ import annotations

import argparse
import json
import shutil
import time
from pathlib import Path


def _memory_mb() -> tuple[float, float]:
    """(resident, peak resident) of this process in MB, from /proc/self/status."""
    values = {}
    for line in Path("/proc/self/status").read_text().splitlines():
        key, _, rest = line.partition(":")
        if key in ("VmRSS", "VmHWM"):
            values[key] = int(rest.split()[0]) / 1024.0
    return values["VmRSS"], values["VmHWM"]


def main() -> None:
    """Parse the arguments, run the chain, print the table and a JSON line."""
    raw = argparse.RawDescriptionHelpFormatter
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=raw)
    parser.add_argument("scenario", type=Path, help="a `simulate --sessions N` scenario")
    parser.add_argument("--site", type=Path, required=True, help="the site to write (replaced)")
    parser.add_argument("--method", default=None, help="detector (default: detect's)")
    args = parser.parse_args()

    from chamelion_cli.track import SessionInput, track

    sessions = sorted(args.scenario.glob("session_*"), key=lambda p: int(p.name.split("_")[1]))
    if args.site.exists():
        shutil.rmtree(args.site)
    memory: list[tuple[float, float]] = []
    t0 = time.perf_counter()
    track(args.site, [SessionInput(sessions[0])], method=args.method)
    memory.append(_memory_mb())
    for session in sessions[1:]:
        track(args.site, [SessionInput(session)], add=True)
        memory.append(_memory_mb())
    total = time.perf_counter() - t0
    manifest = json.loads((args.site / "site.json").read_text())
    parts = 0.0
    print("session  scans  map/detect s  history s  map points  appeared  removed  RSS MB  peak MB")
    for entry, (rss, peak) in zip(manifest["sessions"], memory, strict=True):
        st = entry["stats"]
        main_s = st.get("seconds_map", st.get("seconds_detect", 0.0))
        parts += main_s + st["seconds_history"]
        print(
            f"{entry['index']:>7}  {st['scans']:>5}  {main_s:>12.1f}  {st['seconds_history']:>9.2f}  "
            f"{st['map_points']:>10,}  {st['appeared']:>8,}  {st['removed']:>7,}  {rss:>6.0f}  {peak:>7.0f}"
        )
    print(f"total {total:.1f} s, parts {parts:.1f} s, the rest {total - parts:.1f} s")
    print(json.dumps({"total_s": total, "parts_s": parts, "memory_mb": memory}))


if __name__ == "__main__":
    main()
