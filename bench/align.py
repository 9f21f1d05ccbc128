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

The cost of ``detect --align`` (issue #21), this tree against an earlier one, alternated:

    .venv/bin/python bench/align.py --speed SCENARIO... --base-src OLD/src [--reps 2]

SCENARIO: a ``chamelion simulate --pose-noise 1`` folder with ``prior.pcd`` from ``build-map
SCENARIO/session_a``. Per scenario and tree: the alignment alone as detect runs it
(``plan_alignment`` + ``wrap``: wall and CPU ms a scan after the initial burst, the decision's
seconds, pose errors against ``poses_b.tum``, scans refined); ``chamelion detect --align`` as a
process on ``prior.pcd`` (scans/s, wall clock, start-up included; ``t_read``, which holds the
alignment); and on the simulator's labelled ``prior_map.pcd``, scored by ``chamelion score``
(IoU_PC, map F1). OLD/src: e.g. ``git archive COMMIT src | tar -x -C OLD``.

The refine schedule's k (``AlignConfig.refine_every``), on scenarios of the same kind:

    .venv/bin/python bench/align.py --schedule SCENARIO...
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


def align_json(scenario: Path) -> dict:
    """Session B aligned as detect aligns it (decision + streamed aligner) against ``prior.pcd``:
    per-scan wall / CPU ms after the initial burst, pose errors (cm, degrees), scans refined."""
    import sys

    from chamelion_cli.align.hook import plan_alignment
    from chamelion_cli.io.pcd import read_pcd
    from chamelion_cli.io.poses import load_pose_file
    from chamelion_cli.io.session import open_session

    scans = list(open_session(scenario / "session_b"))
    truth = load_pose_file(scenario / "poses_b.tum")
    prior = read_pcd(scenario / "prior.pcd")
    t0, c0 = time.perf_counter(), time.process_time()
    plan = plan_alignment(scans, prior, align=True)
    plan_s = time.perf_counter() - t0
    assert plan.aligner is not None
    walls, cpus, poses = [], [], []
    t0, c0 = time.perf_counter(), time.process_time()
    for scan in plan.aligner.wrap(scans):
        t1, c1 = time.perf_counter(), time.process_time()
        walls.append(t1 - t0)
        cpus.append(c1 - c0)
        t0, c0 = t1, c1
        poses.append(scan.pose)
    burst = plan.aligner.aligner.config.submap_scans
    et, er = _errors(poses, [truth.at(s.stamp_ns) for s in scans])
    refined = getattr(plan.aligner, "refined", len(scans))
    return {
        "scans": len(scans),
        "plan_s": plan_s,
        "wall_ms": 1000 * float(np.mean(walls[burst:])),
        "cpu_ms": 1000 * float(np.mean(cpus[burst:])),
        "burst_s": float(np.sum(walls[:burst])),
        "err_cm": [float(np.median(et)) * 100, float(np.percentile(et, 90)) * 100, float(et.max()) * 100],
        "err_deg": [float(np.median(er)), float(np.percentile(er, 90)), float(er.max())],
        "refined": int(refined),
        "fallbacks": int(plan.aligner.fallbacks),
        "open3d": "open3d" in sys.modules,  # imported on the way (0.7 s in a fresh process, idle)
    }


def _in_tree(src: Path | None, args: list[str]) -> tuple[float, str]:
    """Run ``python ARGS`` with ``src`` first on the import path (None: this tree); wall seconds, stdout."""
    import subprocess
    import sys

    env = dict(os.environ)
    if src is not None:
        env["PYTHONPATH"] = str(src)
    t0 = time.perf_counter()
    done = subprocess.run([sys.executable, *args], env=env, capture_output=True, text=True, check=True)
    return time.perf_counter() - t0, done.stdout


_CLI = ["-c", "import sys; from chamelion_cli.cli import main; sys.argv[0] = 'chamelion'; main()"]


def _detect(src: Path | None, scenario: Path, map_name: str, out: Path) -> dict:
    import csv

    wall, _ = _in_tree(
        src,
        [
            *_CLI,
            "detect",
            str(scenario / "session_b"),
            "--map",
            str(scenario / map_name),
            "-o",
            str(out),
            "--align",
            "--force",
            "-q",
        ],
    )
    with open(out / "frames.csv", newline="") as f:
        rows = list(csv.DictReader(f))
    t_read = [float(r["t_read"]) for r in rows]
    return {"wall_s": wall, "scans_per_s": len(rows) / wall, "t_read_ms": 1000 * float(np.mean(t_read))}


def _score(scenario: Path, run: Path) -> dict:
    import json

    _in_tree(
        None,
        [
            *_CLI,
            "score",
            str(run),
            "--session",
            str(scenario / "session_b"),
            "--map",
            str(scenario / "prior_map.pcd"),
            "--no-plots",
        ],
    )
    data = json.loads((run / "score.json").read_text())
    return {"iou_pc": data["scan"]["iou"], "map_f1": data["map"]["f1"]}


def bench_speed(scenarios: list[Path], base_src: Path, reps: int, workdir: Path) -> list[str]:
    """``detect --align`` and its alignment, the tree at ``base_src`` ("before") against this one
    ("after"), alternated ``reps`` times (0: accuracy only); then accuracy, once per tree. Prints
    each measurement as it comes (JSON), then the tables."""
    import json

    trees = {"before": base_src.resolve(), "after": None}
    got: dict[tuple[str, str], list[dict]] = {}
    code = [
        "-c",
        f"import json, sys; sys.path.insert(0, {str(Path(__file__).parent)!r}); import align; "
        "print(json.dumps(align.align_json(__import__('pathlib').Path(sys.argv[1]))))",
    ]
    for rep in range(reps):
        order = list(trees) if rep % 2 == 0 else list(reversed(trees))
        for sc in scenarios:
            for name in order:
                _, out = _in_tree(trees[name], [*code, str(sc)])
                row = json.loads(out.strip().splitlines()[-1])
                row |= _detect(trees[name], sc, "prior.pcd", workdir / f"speed_{sc.name}_{name}")
                row["load"] = os.getloadavg()[0]
                got.setdefault((sc.name, name), []).append(row)
                print(json.dumps({"session": sc.name, "code": name, **row}), flush=True)
    lines = (
        []
        if not got
        else [
            "| session | code | align wall / CPU ms a scan (after the burst) | decision s | scans refined "
            "| pose error median / p90 / max | detect --align scans/s | t_read ms | load | open3d |",
            "|---|---|---|---|---|---|---|---|---|---|",
        ]
    )
    for (scn, name), rows in got.items():
        keys = ("wall_ms", "cpu_ms", "plan_s", "scans_per_s", "t_read_ms")
        med = {k: float(np.median([r[k] for r in rows])) for k in keys}
        r0, ec, ed = rows[0], rows[0]["err_cm"], rows[0]["err_deg"]
        speeds = " ".join(f"{r['scans_per_s']:.2f}" for r in rows)
        loads = " ".join(f"{r['load']:.1f}" for r in rows)
        lines.append(
            f"| {scn} | {name} | {med['wall_ms']:.1f} / {med['cpu_ms']:.1f} | {med['plan_s']:.2f} | "
            f"{r0['refined']}/{r0['scans']} | {ec[0]:.2f} / {ec[1]:.2f} / {ec[2]:.2f} cm, "
            f"{ed[0]:.3f} / {ed[1]:.3f} / {ed[2]:.3f}° | {speeds} | {med['t_read_ms']:.1f} | {loads} | "
            f"{r0['open3d']} |"
        )
    print("\n".join(lines), flush=True)  # the speed table first: the accuracy runs take a while
    lines = ["", "| session | code | IoU_PC | map F1 |", "|---|---|---|---|"]
    print("\n".join(lines), flush=True)
    for sc in scenarios:
        for name in trees:
            run = workdir / f"acc_{sc.name}_{name}"
            _detect(trees[name], sc, "prior_map.pcd", run)
            m = _score(sc, run)
            lines.append(f"| {sc.name} | {name} | {m['iou_pc']:.4f} | {m['map_f1']:.4f} |")
            print(lines[-1], flush=True)
    return lines


def bench_schedule(scenarios: list[Path]) -> list[str]:
    """The refine schedule's choice: pose errors and CPU ms a scan of ``align_session`` on each
    scenario's session B (published poses, ``prior.pcd``) at k = 1, 4 without and with the step, 8."""
    from chamelion_cli.align import AlignConfig, MapIndex, align_session
    from chamelion_cli.io.pcd import read_pcd
    from chamelion_cli.io.poses import load_pose_file
    from chamelion_cli.io.session import open_session

    configs = [
        ("k = 1", {"refine_every": 1}),
        ("k = 4, no step", {"refine_every": 4, "carry_steps": 0}),
        ("k = 4, one step", {"refine_every": 4, "carry_steps": 1}),
        ("k = 8, one step", {"refine_every": 8, "carry_steps": 1}),
    ]
    lines = [
        "| session | schedule | error median / p90 / max | refined | CPU ms a scan after the burst |",
        "|---|---|---|---|---|",
    ]
    for sc in scenarios:
        scans = list(open_session(sc / "session_b"))
        track = load_pose_file(sc / "poses_b.tum")
        truth = [track.at(s.stamp_ns) for s in scans]
        index = MapIndex(read_pcd(sc / "prior.pcd").points, voxel=AlignConfig().map_voxel)
        for name, kw in configs:
            cfg = AlignConfig(**kw)
            cpu: list[float] = []
            state = {"c": time.process_time()}

            def on_scan(_row, cpu=cpu, state=state) -> None:
                now = time.process_time()
                cpu.append(now - state["c"])
                state["c"] = now

            res = align_session(scans, index, config=cfg, on_scan=on_scan)
            et, er = _errors(res.poses, truth)
            lines.append(
                f"| {sc.name} | {name} | {np.median(et) * 100:.2f} / {np.percentile(et, 90) * 100:.2f} / "
                f"{et.max() * 100:.2f} cm, {np.median(er):.3f} / {np.percentile(er, 90):.3f} / "
                f"{er.max():.3f}° | {res.refined} | {np.mean(cpu[cfg.submap_scans :]) * 1000:.1f} |"
            )
            print(lines[-1], flush=True)
    return lines


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--frames", type=int, default=40)
    parser.add_argument("--levels", type=float, nargs="+", default=[1.0, 2.0, 3.0])
    parser.add_argument("--workdir", type=Path, default=Path("/tmp/align_bench"))
    parser.add_argument("--no-detect", action="store_true", help="Skip the detect F1 comparison.")
    parser.add_argument("--scenes", nargs="+", default=["site", "office"], help="Scenes for the pose table.")
    parser.add_argument("--speed", type=Path, nargs="+", help="Scenarios for the detect --align cost.")
    parser.add_argument("--base-src", type=Path, help="The earlier tree's src/ (with --speed).")
    parser.add_argument("--reps", type=int, default=2)
    parser.add_argument("--schedule", type=Path, nargs="+", help="Scenarios for the refine schedule's k.")
    args = parser.parse_args()
    args.workdir.mkdir(parents=True, exist_ok=True)
    if args.schedule:
        print("| session | schedule | error median / p90 / max | refined | CPU ms a scan after the burst |")
        print("|---|---|---|---|---|")
        bench_schedule(args.schedule)
        return
    if args.speed:
        if args.base_src is None:
            parser.error("--speed needs --base-src")
        print(
            f"{datetime.now(timezone.utc):%Y-%m-%d %H:%M} UTC, {platform.processor() or platform.machine()}, "
            f"{os.cpu_count()} cores, load average {os.getloadavg()[0]:.1f} at start\n"
        )
        bench_speed(args.speed, args.base_src, args.reps, args.workdir)
        return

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
