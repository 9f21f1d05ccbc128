"""Benchmark of `chamelion batch`: sites side by side on Ray against one after another and one alone.

    .venv/bin/python bench/batch.py WORK [--sites 3] [--sessions 3] [--frames 20] [--workers 3]

Simulates ``--sites`` scenes of ``--sessions`` sessions each (``simulate --sessions``, seeds 201,
202, ...) under WORK (kept between runs), writes the manifest, then, each in a fresh process:

- ``chamelion batch`` with one worker: the sites one after another in one process (sequential);
- ``chamelion batch --workers W``: one Ray task a site on a local Ray instance of W CPUs;
- ``chamelion track`` of the site that took longest in the sequential run, alone.

It prints the wall time of each, the parallel run against the longest site alone and against the
sequential run, and each site's seconds and peak resident memory (of the process that ran it: the
Ray worker, or the one process of the sequential run) from ``batch.json``; then one JSON line.
``--repeats N`` runs the three N times, alternating their order, so that a change of machine load
falls on all of them.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import time
from pathlib import Path

CHAMELION = [sys.executable, "-m", "chamelion_cli.cli"]
OPTIONS = ["--method", "visibility"]  # the fast detector, as bench/track.py; build-map's defaults


def _run(args: list[str]) -> float:
    t0 = time.perf_counter()
    subprocess.run([*CHAMELION, *args], check=True, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    return time.perf_counter() - t0


def _scenarios(work: Path, sites: int, sessions: int, frames: int) -> list[Path]:
    out = []
    for i in range(sites):
        scene = work / f"scene_{201 + i}"
        if not (scene / f"session_{sessions}").is_dir():
            shutil.rmtree(scene, ignore_errors=True)
            chain = ["--sessions", str(sessions), "--frames", str(frames), "--seed", str(201 + i), "-q"]
            subprocess.run([*CHAMELION, "simulate", str(scene), *chain], check=True)
        out.append(scene)
    return out


def _manifest(work: Path, scenes: list[Path], sessions: int, output: str) -> Path:
    lines = [f'output = "{output}"', 'method = "visibility"', ""]
    for scene in scenes:
        paths = ", ".join(f'"{(scene / f"session_{k}").as_posix()}"' for k in range(1, sessions + 1))
        lines += ["[[site]]", f'name = "{scene.name}"', f"sessions = [{paths}]", ""]
    path = work / f"{output}.toml"
    path.write_text("\n".join(lines))
    return path


def _sites(output: Path) -> dict[str, dict]:
    data = json.loads((output / "batch.json").read_text())
    sites = {s["name"]: s for s in data["sites"]}
    sites[""] = {"ray_start_seconds": data["ray_start_seconds"], "seconds": data["seconds"]}
    return sites


def main() -> None:
    """Parse the arguments, run the three, print the table and a JSON line."""
    raw = argparse.RawDescriptionHelpFormatter
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=raw)
    parser.add_argument("work", type=Path, help="scratch folder (scenarios kept, outputs replaced)")
    parser.add_argument("--sites", type=int, default=3)
    parser.add_argument("--sessions", type=int, default=3)
    parser.add_argument("--frames", type=int, default=20, help="scans a session")
    parser.add_argument("--workers", type=int, default=3, help="Ray CPUs of the parallel run")
    parser.add_argument("--repeats", type=int, default=1)
    args = parser.parse_args()

    work = args.work.resolve()
    work.mkdir(parents=True, exist_ok=True)
    scenes = _scenarios(work, args.sites, args.sessions, args.frames)
    seq_toml = _manifest(work, scenes, args.sessions, "sequential")
    par_toml = _manifest(work, scenes, args.sessions, "parallel")
    longest: str | None = None
    times: dict[str, list[float]] = {"sequential": [], "parallel": [], "alone": []}
    seq_sites: dict[str, dict] = {}
    par_sites: dict[str, dict] = {}
    load = [os.getloadavg()[0]]
    for r in range(args.repeats):
        order = ["sequential", "parallel", "alone"] if r % 2 == 0 else ["parallel", "sequential", "alone"]
        for what in order:
            if what == "alone" and longest is None:
                continue
            out = work / what
            shutil.rmtree(out, ignore_errors=True)
            if what == "sequential":
                times[what].append(_run(["batch", str(seq_toml), "--no-progress"]))
                seq_sites = _sites(out)
                longest = max((n for n in seq_sites if n), key=lambda n: seq_sites[n]["seconds"])
            elif what == "parallel":
                times[what].append(
                    _run(["batch", str(par_toml), "--no-progress", "--workers", str(args.workers)])
                )
                par_sites = _sites(out)
            else:
                scene = work / str(longest)
                paths = [str(scene / f"session_{k}") for k in range(1, args.sessions + 1)]
                times[what].append(_run(["track", *paths, "-o", str(out / "site"), *OPTIONS, "-q"]))
            load.append(os.getloadavg()[0])

    best = {k: min(v) for k, v in times.items() if v}
    print(f"{args.sites} sites x {args.sessions} sessions of {args.frames} scans, {os.cpu_count()} cores")
    print(f"load average (1 min) during the runs: {min(load):.1f}-{max(load):.1f}")
    print("run                          wall s (each repeat)")
    print(f"sequential (1 process)       {', '.join(f'{t:.1f}' for t in times['sequential'])}")
    print(f"parallel (--workers {args.workers})       {', '.join(f'{t:.1f}' for t in times['parallel'])}")
    print(f"longest site alone ({longest})  {', '.join(f'{t:.1f}' for t in times['alone'])}")
    print(
        f"parallel / longest alone: {best['parallel'] / best['alone']:.2f}   "
        f"parallel / sequential: {best['parallel'] / best['sequential']:.2f}"
    )
    nan = float("nan")
    print(f"last parallel run: Ray started in {par_sites.get('', {}).get('ray_start_seconds') or nan:.1f} s")
    print("site         sequential s  peak MB   parallel s  peak MB (its Ray worker)  started after s")
    for name in (n for n in seq_sites if n):
        s, p = seq_sites[name], par_sites.get(name, {})
        print(
            f"{name:12} {s['seconds']:12.1f} {s['peak_rss_mb']:8.0f} "
            f"{p.get('seconds', nan):12.1f} {p.get('peak_rss_mb', nan):8.0f} {p.get('started', nan):28.1f}"
        )
    print(
        json.dumps(
            {
                "times": times,
                "longest": longest,
                "load": load,
                "sequential_sites": seq_sites,
                "parallel_sites": par_sites,
            }
        )
    )


if __name__ == "__main__":
    main()
