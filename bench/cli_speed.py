"""Benchmark of the user's path: ``chamelion detect`` run as a separate process.

    .venv/bin/python bench/cli_speed.py [--work out/bench_cli] [--repeats 3] [--json R.json] [--quick]
                                        [--cases readme,site100,site100_align] [--no-loaded]

What a user waits for: each run is ``.venv/bin/chamelion detect ...`` in a fresh process, so the wall
clock includes interpreter start-up, imports (torch, open3d through the alignment check), loading
the cached Numba kernels (or compiling them), loading the model and building the map cache.

Cases (inputs generated once with the CLI and cached under ``--work``; reruns skip generation):

- ``readme``: the README example (``examples/quickstart.sh``): site, 40 scans, seed 1, the prior
  from ``build-map`` over session A.
- ``site100``: a 100-scan 32-beam (os1-32) site session, seed 601 (outside training 101-108 and
  tuning 201-208), against a prior built by ``build-map`` from the same scenario's 100-scan
  mapping session (session A).
- ``site100_align``: the same scene with session B's poses perturbed (``--pose-noise 1``), run
  with ``--align``.

Every row of a case (:data:`ROWS`, extra CLI arguments per row) runs ``--repeats`` times,
alternating rows (default, occupancy, default, ...), idle and with one other core-bound job running
(a busy-loop Python process started for the loaded runs and killed after them); the table gives
medians, and each row's ratio to the occupancy row measured in the same script run. Per run it
records the wall seconds, scans/s end to end, the run's own seconds and per-stage seconds from
run.json (``summary.stage_seconds``), the per-stage sums of frames.csv, the first scan's seconds,
the child's CPU seconds and the load average. Start-up alone: ``chamelion --help`` and
``python -c "import chamelion_cli.cli"`` (median of ``--repeats``), and with ``--startup`` a
breakdown of what a fresh process spends before its first scan (imports, kernels, model, map cache).
"""

from __future__ import annotations

import argparse
import csv
import json
import os
import platform
import resource
import shutil
import signal
import statistics
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]
BIN = ROOT / ".venv" / "bin"

# (row name, extra `chamelion detect` arguments). The occupancy row is the baseline of each case's
# ratio column; add rows here (e.g. ("default --workers 2", ["--workers", "2"])).
ROWS: list[tuple[str, list[str]]] = [
    ("default", []),
    ("occupancy", ["--method", "occupancy"]),
]
ALIGN_ROWS: list[tuple[str, list[str]]] = [
    ("default --align", ["--align"]),
    ("occupancy --align", ["--method", "occupancy", "--align"]),
]
BASELINE = "occupancy"
STAGE_ORDER = ("prepare", "read", "dynamic", "crop", "detect", "decide", "update", "write")


@dataclass(frozen=True)
class Case:
    """One benchmark input: the scenario's ``simulate`` arguments and the rows run on it."""

    name: str
    simulate: list[str]
    rows: list[tuple[str, list[str]]] = field(default_factory=lambda: list(ROWS))
    inputs: str = ""  # the case whose generated inputs this one reuses (default: its own)


CASES = {
    "readme": Case("readme", ["--scene", "site", "--frames", "40", "--seed", "1"]),
    "site100": Case("site100", ["--scene", "site", "--sensor", "os1-32", "--frames", "100", "--seed", "601"]),
    "site100_align": Case(
        "site100_align",
        ["--scene", "site", "--sensor", "os1-32", "--frames", "100", "--seed", "601", "--pose-noise", "1"],
        list(ALIGN_ROWS),
    ),
}
# detect --workers and --keyframe on the 100-scan session (issues #21, #23): the default (torch's
# 2 threads), one thread, 2 Ray workers x 1 thread, keyframes, both.
SCALE_ROWS: list[tuple[str, list[str]]] = [
    ("default", []),
    ("default, 1 thread", ["--opt", "threads=1"]),
    ("--workers 2", ["--workers", "2"]),
    ("--keyframe 1", ["--keyframe", "1"]),
    ("--keyframe 1 --workers 2", ["--keyframe", "1", "--workers", "2"]),
    ("occupancy", ["--method", "occupancy"]),
]
CASES["site100_scale"] = Case("site100_scale", CASES["site100"].simulate, SCALE_ROWS, inputs="site100")
QUICK = Case("quick", ["--scene", "site", "--frames", "8", "--seed", "601"])


def _cli(*args: str | Path) -> list[str]:
    return [str(BIN / "chamelion"), *map(str, args)]


def _check(cmd: list[str]) -> None:
    res = subprocess.run(cmd, capture_output=True, text=True)
    if res.returncode != 0:
        sys.exit(f"failed ({res.returncode}): {' '.join(cmd)}\n{res.stderr[-2000:]}")


def prepare_case(case: Case, work: Path) -> Path:
    """Simulate the scenario and build its prior map with the CLI, once (cached under ``work``)."""
    root = work / (case.inputs or case.name)
    done = root / "inputs.json"
    want = {"simulate": case.simulate}
    if done.is_file() and json.loads(done.read_text()) == want:
        return root
    shutil.rmtree(root, ignore_errors=True)
    root.mkdir(parents=True)
    print(f"[{case.name}] generating inputs under {root}", flush=True)
    _check(_cli("simulate", root / "scenario", *case.simulate, "--force", "--quiet"))
    _check(
        _cli(
            "build-map",
            root / "scenario" / "session_a",
            "-o",
            root / "prior.pcd",
            "--objects",
            root / "objects",
            "--force",
            "--quiet",
        )
    )
    done.write_text(json.dumps(want))
    return root


def _read_frames(run: Path) -> dict[str, Any]:
    with open(run / "frames.csv", newline="") as f:
        rows = list(csv.DictReader(f))
    stages = [k[2:] for k in (rows[0] if rows else {}) if k.startswith("t_")]
    sums = {s: sum(float(r["t_" + s]) for r in rows) for s in stages}
    per = [sum(float(r["t_" + s]) for s in stages) for r in rows]
    detect = [float(r["t_detect"]) for r in rows] if "detect" in stages else []
    return {
        "frames_stage_seconds": sums,
        "first_scan_seconds": per[0] if per else float("nan"),
        "first_detect_seconds": detect[0] if detect else float("nan"),
        "median_detect_seconds": statistics.median(detect[1:]) if len(detect) > 1 else float("nan"),
        "map_local_median": statistics.median(int(r["num_map_local"]) for r in rows) if rows else 0,
    }


# The CLI in the same kind of fresh process, with the learned detector's own per-call split
# (voxelize / network / slice, which it accumulates but run.json does not carry) written at exit.
SPLIT_HOOK = r"""
import atexit, json, sys
from chamelion_cli.detect.detectors import learned
seen = []
_prepare = learned.LearnedDetector.prepare
def prepare(self, *a, **k):
    seen.append(self)
    return _prepare(self, *a, **k)
learned.LearnedDetector.prepare = prepare
path = sys.argv.pop(1)
atexit.register(lambda: open(path, "w").write(json.dumps([d.timings for d in seen])))
sys.argv[0] = "chamelion"
from chamelion_cli.cli import main
main()
"""


def run_detect(root: Path, name: str, extra: list[str], out: Path, split: bool = False) -> dict[str, Any]:
    """One ``chamelion detect`` process; wall clock, CPU and what its run directory recorded.

    ``split``: through :data:`SPLIT_HOOK` (the detector's own timings recorded too)."""
    session, prior = root / "scenario" / "session_b", root / "prior.pcd"
    args = ["detect", session, "--map", prior, "-o", out, "--force", "--quiet", *extra]
    split_json = out.parent / (out.name + ".split.json")
    cmd = [str(BIN / "python"), "-c", SPLIT_HOOK, str(split_json), *map(str, args)] if split else _cli(*args)
    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    t0 = time.perf_counter()
    res = subprocess.run(cmd, capture_output=True, text=True)
    wall = time.perf_counter() - t0
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    if res.returncode != 0:
        sys.exit(f"detect failed ({res.returncode}): {' '.join(cmd)}\n{res.stderr[-2000:]}")
    info = json.loads((out / "run.json").read_text())
    summ = info["summary"]
    rec: dict[str, Any] = {
        "row": name,
        "args": extra,
        "wall_s": wall,
        "cpu_s": (after.ru_utime - before.ru_utime) + (after.ru_stime - before.ru_stime),
        "scans": summ["num_scans"],
        "scans_per_s": summ["num_scans"] / wall,
        "run_seconds": summ["seconds"],
        "before_run_s": wall - summ["seconds"],  # process start .. the run's clock (imports, map, check)
        "stage_seconds": summ.get("stage_seconds", {}),
        "map_points": summ.get("num_map_points"),
        "loadavg": os.getloadavg(),
        "alignment_done": (info.get("alignment") or {}).get("done"),
    }
    if split and split_json.is_file():
        timings = json.loads(split_json.read_text())
        if timings:
            rec["detector_timings"] = timings[0]
    rec.update(_read_frames(out))
    return rec


class BusyLoad:
    """One other core-bound job: a Python busy loop in its own process, killed on exit."""

    def __enter__(self) -> BusyLoad:
        self.proc = subprocess.Popen([sys.executable, "-c", "while True: pass"])
        time.sleep(0.5)  # let it reach the loop before the timed run starts
        return self

    def __exit__(self, *exc: object) -> None:
        self.proc.send_signal(signal.SIGKILL)
        self.proc.wait()


def _median_time(cmd: list[str], n: int, env: dict[str, str] | None = None) -> float:
    times = []
    for _ in range(n):
        t0 = time.perf_counter()
        subprocess.run(cmd, capture_output=True, check=True, env=env)
        times.append(time.perf_counter() - t0)
    return statistics.median(times)


STARTUP_PROBE = r"""
import json, sys, time
t = {}
c = time.perf_counter()
def lap(name):
    global c
    now = time.perf_counter(); t[name] = now - c; c = now
import chamelion_cli.cli; lap("import chamelion_cli.cli")
import numpy as np
import torch; lap("import torch")
import numba; lap("import numba")
import open3d; lap("import open3d")
from chamelion_cli.detect.detectors.learned import LearnedDetector, default_weights_path
from chamelion_cli.model.checkpoint import load_checkpoint
lap("import detector modules")
net, meta = load_checkpoint(default_weights_path(), map_location=torch.device("cpu"))
net = net if net.is_fused else net.fused()
lap("load model (+ fuse)")
from chamelion_cli.model.sparse import fused, search_numba
fused._KERNEL.get(); lap("numba: define conv kernel")
search_numba._KERNEL.get(); lap("numba: define search kernel")
from chamelion_cli.detect.detectors import _kernels; lap("numba: import detectors._kernels")
from chamelion_cli.geometry import raymarch; lap("numba: import geometry.raymarch")
from chamelion_cli.model.inference import MapCache
rng = np.random.default_rng(0)
pts = (rng.random((20000, 3)) * [60, 60, 4] - [30, 30, 0]).astype(np.float32)
scan = (rng.random((5000, 3)) * [40, 40, 3] - [20, 20, 0]).astype(np.float32)
torch.set_num_threads(1)
with torch.inference_mode():
    cache = MapCache(net, pts, device=torch.device("cpu")); lap("map cache build (20k pts, first)")
    inp = cache.input(scan); lap("first input (search kernel load/compile)")
    net(inp); lap("first forward (conv kernel load/compile)")
    inp = cache.input(scan); net(inp); lap("second input + forward (warm)")
json.dump(t, sys.stdout)
"""


def startup_breakdown(n: int) -> dict[str, Any]:
    """A fresh process's steps before the first scan, with the Numba cache as installed and with
    an empty cache directory (what the first run after install, or a read-only install, pays)."""
    out: dict[str, Any] = {}
    py = str(BIN / "python")
    for label in ("cached kernels", "empty NUMBA_CACHE_DIR"):
        runs = []
        for _ in range(n):
            env = dict(os.environ)
            tmp = None
            if label.startswith("empty"):
                tmp = tempfile.mkdtemp(prefix="nbcache_")
                env["NUMBA_CACHE_DIR"] = tmp
            res = subprocess.run([py, "-c", STARTUP_PROBE], capture_output=True, text=True, env=env)
            if tmp:
                shutil.rmtree(tmp, ignore_errors=True)
            if res.returncode != 0:
                sys.exit(f"startup probe failed:\n{res.stderr[-2000:]}")
            runs.append(json.loads(res.stdout))
        out[label] = {k: statistics.median(r[k] for r in runs) for k in runs[0]}
    return out


def _fmt(x: float, nd: int = 2) -> str:
    return f"{x:.{nd}f}"


def report(results: dict[str, Any]) -> str:
    """The markdown tables of one script run."""
    lines = []
    pkg = results.get("package", {})
    lines.append(f"package: `{pkg.get('src', '?')}` at {pkg.get('commit', '?')[:7]}")
    lines.append(
        f"machine: {results['machine']}; {results['date']}; repeats {results['repeats']}; "
        f"load average at start {results['load_start']}, at end {results['load_end']}"
    )
    lines.append("")
    lines.append(
        "| case | row | load | map pts (crop) | wall s | scans/s | ratio to occupancy | before run s "
        "| first scan s | detect ms/scan (median) | CPU s | load avg (1 min) |"
    )
    lines.append("|---|---|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|")
    groups: dict[tuple[str, str, str], list[dict]] = {}
    for r in results["runs"]:
        groups.setdefault((r["case"], r["row"], r["load"]), []).append(r)
    med = {
        k: {m: statistics.median(x[m] for x in v) for m in ("wall_s", "scans_per_s")}
        for k, v in groups.items()
    }
    for (case, row, load), v in groups.items():
        base = next(
            (med[k] for k in med if k[0] == case and k[2] == load and k[1].startswith(BASELINE)), None
        )
        m = med[(case, row, load)]
        ratio = m["scans_per_s"] / base["scans_per_s"] if base else float("nan")
        lines.append(
            f"| {case} | {row} | {load} | {int(statistics.median(x['map_local_median'] for x in v)):,} "
            f"| {_fmt(m['wall_s'], 1)} ({', '.join(_fmt(x['wall_s'], 1) for x in v)}) "
            f"| {_fmt(m['scans_per_s'])} "
            f"| {_fmt(ratio)} | {_fmt(statistics.median(x['before_run_s'] for x in v))} "
            f"| {_fmt(statistics.median(x['first_scan_seconds'] for x in v))} "
            f"| {_fmt(1000 * statistics.median(x['median_detect_seconds'] for x in v), 0)} "
            f"| {_fmt(statistics.median(x['cpu_s'] for x in v), 1)} "
            f"| {_fmt(statistics.median(x['loadavg'][0] for x in v))} |"
        )
    lines.append("")
    present = {s for r in results["runs"] for s in r["stage_seconds"]}
    stages = [s for s in STAGE_ORDER if s in present] + sorted(present - set(STAGE_ORDER))
    lines.append(
        "Seconds per stage (median over repeats; `summary.stage_seconds` of run.json; "
        "`before run` = wall - the run's own clock: start-up, imports, map load, alignment check)"
    )
    lines.append("")
    lines.append("| case | row | load | before run | " + " | ".join(stages) + " | run total |")
    lines.append("|---|---|---|" + "---:|" * (len(stages) + 2))
    for (case, row, load), v in groups.items():
        cells = [_fmt(statistics.median(x["stage_seconds"].get(s, 0.0) for x in v)) for s in stages]
        lines.append(
            f"| {case} | {row} | {load} | {_fmt(statistics.median(x['before_run_s'] for x in v))} | "
            + " | ".join(cells)
            + f" | {_fmt(statistics.median(x['run_seconds'] for x in v))} |"
        )
    if results.get("split_runs"):
        lines.append("")
        lines.append(
            "The learned detector's own split (seconds over the run; one extra idle run per case "
            "with `--split`; run.json does not carry it)"
        )
        lines.append("")
        lines.append(
            "| case | row | wall s | detect stage | voxelize (input) | network | slice (+ gates) | "
            "first scan s |"
        )
        lines.append("|---|---|---:|---:|---:|---:|---:|---:|")
        for r in results["split_runs"]:
            t = r.get("detector_timings", {})
            lines.append(
                f"| {r['case']} | {r['row']} | {_fmt(r['wall_s'], 1)} "
                f"| {_fmt(r['stage_seconds'].get('detect', float('nan')))} "
                f"| {_fmt(t.get('voxelize', float('nan')))} | {_fmt(t.get('network', float('nan')))} "
                f"| {_fmt(t.get('slice', float('nan')))} | {_fmt(r['first_scan_seconds'])} |"
            )
    lines.append("")
    lines.append("| start-up alone (fresh process, median) | seconds |")
    lines.append("|---|---:|")
    for k, v in results["startup"].items():
        lines.append(f"| `{k}` | {_fmt(v)} |")
    if results.get("startup_breakdown"):
        lines.append("")
        bd = results["startup_breakdown"]
        labels = list(bd)
        lines.append("| step in a fresh process (median) | " + " | ".join(labels) + " |")
        lines.append("|---|" + "---:|" * len(labels))
        for step in bd[labels[0]]:
            lines.append(f"| {step} | " + " | ".join(_fmt(bd[lab][step]) for lab in labels) + " |")
        lines.append("| total | " + " | ".join(_fmt(sum(bd[lab].values())) for lab in labels) + " |")
    return "\n".join(lines)


def _machine() -> str:
    model = platform.processor() or platform.machine()
    try:
        for line in subprocess.run(["lscpu"], capture_output=True, text=True).stdout.splitlines():
            if line.startswith("Model name:"):
                model = line.split(":", 1)[1].strip()
    except OSError:
        pass
    return f"{model}, {len(os.sched_getaffinity(0))} cores"


def _package() -> dict[str, str]:
    """Where the children import chamelion_cli from, and the commit of that tree where known."""
    res = subprocess.run(
        [str(BIN / "python"), "-c", "import chamelion_cli; print(chamelion_cli.__file__)"],
        capture_output=True,
        text=True,
    )
    where = Path(res.stdout.strip()).parents[1] if res.stdout.strip() else ROOT / "src"
    commit = ""
    if (where.parent / "HEAD").is_file():  # a snapshot made with `git archive` records it here
        commit = (where.parent / "HEAD").read_text().strip()
    else:
        git = subprocess.run(["git", "-C", str(where), "rev-parse", "HEAD"], capture_output=True, text=True)
        commit = git.stdout.strip()
    return {"src": str(where), "commit": commit}


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--work", default="out/bench_cli", help="inputs and runs (inputs are reused)")
    ap.add_argument("--repeats", type=int, default=3, help="runs per row and load (median)")
    ap.add_argument("--cases", default="readme,site100,site100_align", help=f"of {', '.join(CASES)}")
    ap.add_argument("--no-loaded", action="store_true", help="idle runs only")
    ap.add_argument("--no-idle", action="store_true", help="loaded runs only")
    ap.add_argument("--startup", action="store_true", help="also the start-up breakdown (imports, kernels)")
    ap.add_argument("--json", help="write the raw results here")
    ap.add_argument("--src", help="run the package of this tree (DIR/src) instead of the installed one")
    ap.add_argument(
        "--split", action="store_true", help="also one run per case with the detector's own split"
    )
    ap.add_argument("--quick", action="store_true", help="smoke run: 8 scans, one repeat, idle only")
    ap.add_argument(
        "--report", metavar="JSON", nargs="+", help="only print the tables of earlier --json files"
    )
    args = ap.parse_args(argv)
    if args.report:
        parts = [json.loads(Path(p).read_text()) for p in args.report]
        merged = {**parts[0], "startup": {}, "load_end": parts[-1].get("load_end", "?")}
        for key in ("runs", "split_runs"):
            merged[key] = [r for part in parts for r in part.get(key, [])]
        for part in parts:  # the last file's start-up measurements win
            merged["startup"].update(part.get("startup", {}))
            if part.get("startup_breakdown"):
                merged["startup_breakdown"] = part["startup_breakdown"]
        merged["repeats"] = "/".join(str(part["repeats"]) for part in parts)
        print(report(merged))
        return
    work = Path(args.work)
    # SIGTERM runs the finally clauses too: the busy-loop job of a loaded run is killed with us
    signal.signal(signal.SIGTERM, lambda *_: sys.exit(143))
    if args.quick:
        cases, repeats, loads = [QUICK], 1, ["idle"]
    else:
        cases = [CASES[c] for c in args.cases.split(",")]
        repeats = args.repeats
        loads = [x for x, off in (("idle", args.no_idle), ("1 core busy", args.no_loaded)) if not off]
    if args.src:
        # children import the package from this tree (e.g. a snapshot of HEAD), not the installed one
        os.environ["PYTHONPATH"] = str(Path(args.src).resolve() / "src")
    results: dict[str, Any] = {
        "package": _package(),
        "machine": _machine(),
        "date": time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime()),
        "repeats": repeats,
        "load_start": tuple(round(x, 2) for x in os.getloadavg()),
        "python": sys.version.split()[0],
        "runs": [],
        "split_runs": [],
    }

    def save(res: dict[str, Any]) -> None:
        if args.json:  # after every run, so an interrupted run keeps what it measured
            Path(args.json).write_text(json.dumps(res, indent=1))

    roots = {c.name: prepare_case(c, work) for c in cases}
    for case in cases:
        for rep in range(repeats):
            # alternate: idle and loaded, each row in turn, then the next repeat
            for load in loads:
                busy = BusyLoad() if load != "idle" else None
                if busy:
                    busy.__enter__()
                try:
                    for name, extra in case.rows:
                        out = work / case.name / "runs" / f"{name.replace(' ', '_')}_{load.split()[0]}"
                        rec = run_detect(roots[case.name], name, extra, out)
                        rec.update(case=case.name, load=load, rep=rep)
                        results["runs"].append(rec)
                        save(results)
                        print(
                            f"[{case.name}] {name} ({load}, #{rep + 1}): {rec['wall_s']:.1f} s, "
                            f"{rec['scans_per_s']:.2f} scans/s, load {rec['loadavg'][0]:.2f}",
                            flush=True,
                        )
                finally:
                    if busy:
                        busy.__exit__()
    if args.split:
        for case in cases:
            for name, extra in case.rows:
                if name.startswith(BASELINE):
                    continue
                out = work / case.name / "runs" / f"{name.replace(' ', '_')}_split"
                rec = run_detect(roots[case.name], name, extra, out, split=True)
                rec.update(case=case.name, load="idle (split)", rep=0)
                results["split_runs"].append(rec)
                print(f"[{case.name}] {name} (split): {rec['wall_s']:.1f} s", flush=True)
    n = max(repeats, 3)
    results["startup"] = {
        "chamelion --help": _median_time(_cli("--help"), n),
        'python -c "import chamelion_cli.cli"': _median_time(
            [str(BIN / "python"), "-c", "import chamelion_cli.cli"], n
        ),
        'python -c "import torch"': _median_time([str(BIN / "python"), "-c", "import torch"], n),
        'python -c "pass"': _median_time([str(BIN / "python"), "-c", "pass"], n),
    }
    if args.startup:
        results["startup_breakdown"] = startup_breakdown(n)
    results["load_end"] = tuple(round(x, 2) for x in os.getloadavg())
    text = report(results)
    print()
    print(text)
    save(results)


if __name__ == "__main__":
    main()
