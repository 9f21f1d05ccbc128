"""Benchmarks of the learned detector (``detect --method chamelion``): thresholds, accuracy, robustness, speed.

    .venv/bin/python bench/chamelion.py sweep    [--model M] [--seeds 201,...,208] [--frames 40] [--apply] [--no-fusion]
    .venv/bin/python bench/chamelion.py compare  [--model M] [--seed 301] [--frames 40]
    .venv/bin/python bench/chamelion.py robust   [--model M] [--seed 311] [--frames 40]
    .venv/bin/python bench/chamelion.py speed    [--model M] [--frames 40]

``sweep``: runs the network once per frame of held-out scenarios (seeds never used in training,
nor in ``compare``), keeps its per-frame outputs, and replays the scan decision and the log-odds
map update: every tau_scan, tau_map in {0.3, ..., 0.9} alone (the paper's Fig. 9), then tau_scan
with the class threshold tau_change, and tau_map with the update's observation bounds (obs_min /
obs_max); then (stage 3) evidence fusion with the visibility detector run on the same frames
(``fuse_scan`` with tau_change and tau_scan, ``fuse_map`` with the bounds); prints IoU_PC and
PR/RR/F1 and the values it recommends. Every scan decision passes the free-space gate, as in
``detect`` (each scenario's ``prior_map.free.npz``; made from session A where a cached scenario
lacks it).
``compare``: chamelion (the default: network + evidence fusion), the network alone (fusion off, its
own swept values), occupancy and visibility end to end (the CLI's code path), scored with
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
import shutil
import time
from pathlib import Path

import numpy as np

from chamelion_cli.detect.config import DetectConfig
from chamelion_cli.detect.detectors.base import get_detector
from chamelion_cli.detect.map_update import LogOddsMap, MapUpdateConfig
from chamelion_cli.detect.pipeline import (
    FrameProcessor,
    decide_scan,
    detect,
    fold_fused_map,
    fuse_p_change,
    fused_map_confidence,
    gate_unobserved,
)
from chamelion_cli.io.pcd import read_pcd
from chamelion_cli.io.session import open_session
from chamelion_cli.mapping.free_space import (
    free_space_from_scans,
    free_space_path,
    read_free_space,
    write_free_space,
)
from chamelion_cli.score.compare import score_run
from chamelion_cli.score.metrics import MapCounts, ScanCounts, map_counts, scan_counts
from chamelion_cli.sim import simulate_scenario

TAUS = (0.3, 0.4, 0.5, 0.6, 0.7, 0.8, 0.9)
FAMILIES = (("site", "vlp16"), ("site", "os1-32"), ("site", "hdl64"), ("site", "livox"),
            ("office", "vlp16"), ("office", "os1-32"), ("office", "hdl64"), ("office", "livox"))  # fmt: skip
# Every stage of the sweep uses every family. (Until 2026-12-20 the scan stages left the solid-state
# pattern out: the simulator placed no change where its 70-degree cone looked.) A scenario with no
# new point to find and none called has no IoU_PC and is left out of the means.
MAP_TAUS = (0.1, 0.2, 0.3, 0.5, 0.7)
CHANGE_TAUS = (0.1, 0.2, 0.3, 0.4, 0.5)
TIE = 0.005  # mean scores closer than this to the best are a tie (see _pick)
SCAN_TAUS = (0.7, 0.8, 0.9, 1.0)
OBS_BOUNDS = ((0.0, 1.0), (0.2, 0.9), (0.3, 0.9), (0.3, 0.7), (0.33, 0.7), (0.35, 0.7), (0.35, 0.9), (0.38, 0.7),
              (0.38, 0.9))  # fmt: skip
# The bounds exist to fix recall, not to trade the static map for it: a setting whose mean PR falls
# more than this below the unbounded filter's (at its best tau_map) is not eligible.
PR_SLACK = 0.005
# Stage 3, evidence fusion with the visibility detector (DetectConfig.fuse_scan / fuse_map).
FUSE_SCANS = (0.0, 0.25, 0.5, 0.75)
FUSE_MAPS = (0.0, 0.5, 1.0, 2.0, 3.0)


def _machine() -> str:
    return f"{platform.processor() or platform.machine()}, {len(os.sched_getaffinity(0))} cores"


def _scenario(
    root: Path, scene: str, sensor: str, frames: int, seed: int, pose_noise: float = 0.0, voxel: float = 0.1
) -> Path:
    tag = "" if voxel == 0.1 else f"_v{voxel:g}"
    out = root / f"{scene}_{sensor}_s{seed}_f{frames}_n{pose_noise:g}{tag}"
    if not (out / "scenario.json").is_file():
        shutil.rmtree(out, ignore_errors=True)
        simulate_scenario(
            out, scene=scene, sensor=sensor, seed=seed, frames=frames, pose_noise=pose_noise, voxel=voxel
        )
    free = free_space_path(out / "prior_map.pcd")
    if not free.is_file():
        # scenarios simulated before simulate wrote it: the same record from session A's bag
        write_free_space(free, free_space_from_scans(open_session(out / "session_a")))
    return out


def _opts(args: argparse.Namespace) -> dict:
    # One torch thread: on the shared 2-core machine two threads were measured ~10x slower under load.
    return {"threads": 1, **({"model": args.model} if args.model else {})}


def record_outputs(
    sc: Path, method: str, options: dict, max_range: float = 50.0, fusion: bool = False
) -> dict:
    """Run a detector over session B once; keep what the decision and the map update need (with
    ``fusion``, the visibility detector's outputs on the same frames too: keys ending in ``_v``)."""
    prior = read_pcd(sc / "prior_map.pcd")
    det = get_detector(method, **options)
    cfg = DetectConfig(method=method, max_range=max_range, fuse_map=1.0 if fusion else 0.0)
    proc = FrameProcessor(prior, det, cfg)
    free_file = free_space_path(sc / "prior_map.pcd")
    free = read_free_space(free_file) if free_file.is_file() else None
    frames = []
    for scan in open_session(sc / "session_b"):
        if scan.pose is None:
            continue
        f = proc.make_frame(scan)
        out = det.detect(f).check(f)
        frames.append({
            "gt": np.asarray(scan.fields["label"]).astype(np.int64), "valid": f.valid,
            "p": out.p_change, "c": out.confidence, "idx": f.map_indices,
            "pr": out.p_removed, "mc": out.map_confidence,
            "free": None if free is None else free.contains(f.points_map),
        })  # fmt: skip
        if proc.fusion is not None:
            aux = proc.fusion.detect(f).check(f)
            mc_v = fused_map_confidence(aux.map_confidence, f.map_points, f.pose[:3, 3], cfg.fuse_map_range)
            frames[-1].update({"p_v": aux.p_change, "pr_v": aux.p_removed, "mc_v": mc_v})
    return {
        "frames": frames,
        "map_gt": np.asarray(prior.fields["label"]).astype(np.int64),
        "n_map": prior.num_points,
    }


def replay(
    rec: dict,
    tau_scan: float,
    tau_map: float,
    prior: float = 0.4,
    obs: tuple[float, float] = (0.0, 1.0),
    tau_change: float = 0.5,
    fuse_scan: float = 0.0,
    fuse_map: float = 0.0,
) -> tuple[ScanCounts, MapCounts]:
    """The pipeline's decision and map update on recorded outputs, for one setting (the fusion
    weights need outputs recorded with ``fusion``; see ``FrameProcessor.process``), with the
    free-space gate where the scenario had its free space recorded, as ``detect`` applies it."""
    sc = ScanCounts()
    cfg = MapUpdateConfig(prior=prior, tau_map=tau_map, obs_min=obs[0], obs_max=obs[1])
    lo = LogOddsMap(rec["n_map"], cfg)
    for f in rec["frames"]:
        p = f["p"] if fuse_scan == 0 else fuse_p_change(f["p"], f["p_v"], fuse_scan)
        change = decide_scan(p, f["c"], f["valid"], tau_scan, tau_change)
        if f["free"] is not None:
            gate_unobserved(change, f["free"])
        sc = sc + scan_counts(f["gt"], change)
        lo.update(f["idx"], f["pr"], f["mc"])
        if fuse_map > 0:
            fold_fused_map(lo, f["idx"], f["pr_v"], f["mc_v"], fuse_map)
    pred = np.where(lo.removed(), 2, 0)
    return sc, map_counts(rec["map_gt"], pred)


def _grid_table(rows, cols, row_name: str, col_name: str, row_label, cell) -> dict:
    """Print a markdown table of ``cell(row, col) -> (score, other)`` and return {(row, col): value}."""
    print(f"\n| {row_name} | " + " | ".join(f"{col_name} {c:.1f}" for c in cols) + " |")
    print("|---|" + "---:|" * len(cols))
    grid = {}
    for r in rows:
        cells = []
        for c in cols:
            grid[(r, c)] = cell(r, c)
            cells.append(f"{grid[(r, c)][0]:.3f} ({grid[(r, c)][1]:.3f})")
        print(f"| {row_label(r)} | " + " | ".join(cells) + " |", flush=True)
    return grid


def _pick(grid: dict, departure) -> tuple:
    """The setting with the best mean score, where settings within TIE of it count as tied and the
    one nearest the paper's rule wins (smallest ``departure``: tau_change from 0.5, bounds from
    none). Ties are real here: on the tuning seeds tau_change 0.1 and 0.2 differ by 0.001."""
    top = max(v[0] for v in grid.values())
    return min((k for k, v in grid.items() if v[0] >= top - TIE), key=lambda k: (departure(k), -grid[k][0]))


def _mean_iou(counts: list[ScanCounts]) -> float:
    """Mean IoU_PC over scenarios, leaving out those with no change to find and none called."""
    values = [c.iou for c in counts if not np.isnan(c.iou)]
    return float(np.mean(values)) if values else float("nan")


def sweep(args: argparse.Namespace) -> None:
    """Stage 1: tau_scan and tau_map alone (the paper's Fig. 9); 1b: tau_change with tau_scan; 2: tau_map
    with observation bounds (see the module docstring)."""
    root = Path(args.out)
    recs = []
    for seed in (int(s) for s in args.seeds.split(",")):
        for scene, sensor in FAMILIES:
            sc = _scenario(root, scene, sensor, args.frames, seed)
            rec = record_outputs(sc, "chamelion", _opts(args), fusion=not args.no_fusion)
            recs.append((f"{scene}/{sensor}/s{seed}", rec))
            print(f"recorded {scene}/{sensor}/s{seed}", flush=True)
    srecs = recs  # the scan stages' scenarios: all of them (see FAMILIES)
    print(
        f"\n{_machine()}; {time.strftime('%Y-%m-%d')}; {args.frames} frames; scenarios: {', '.join(n for n, _ in recs)}"
    )
    print("\nStage 1, the other threshold at 0.5, no observation bounds; counts pooled over the scenarios:")
    print("\n| tau | IoU_PC (tau_scan) | PR (tau_map) | RR (tau_map) | F1 (tau_map) |")
    print("|---:|---:|---:|---:|---:|")
    results = {}
    for tau in TAUS:
        s_tot = sum((replay(rec, tau, 0.5)[0] for _, rec in srecs), ScanCounts())
        m_tot = sum((replay(rec, 0.5, tau)[1] for _, rec in recs), MapCounts())
        results[tau] = (s_tot.iou, m_tot.pr, m_tot.rr, m_tot.f1)
        print(
            f"| {tau:.1f} | {s_tot.iou:.3f} | {m_tot.pr:.3f} | {m_tot.rr:.3f} | {m_tot.f1:.3f} |", flush=True
        )

    # Stage 1b: the class threshold with the confidence gate, scored by the mean over scenarios of
    # their IoU_PC (each scenario family counts the same, as issue #7's targets do).
    def scan_cell(tc: float, ts: float) -> tuple[float, float]:
        counts = [replay(rec, ts, 0.5, tau_change=tc)[0] for _, rec in srecs]
        return _mean_iou(counts), sum(counts, ScanCounts()).iou

    print("\nStage 1b, mean IoU_PC over the scenarios (pooled in brackets); rows: tau_change:")
    scan_grid = _grid_table(
        CHANGE_TAUS, SCAN_TAUS, "tau_change", "tau_scan", lambda tc: f"{tc:.1f}", scan_cell
    )
    best_c, best_s = _pick(scan_grid, lambda k: abs(k[0] - 0.5))
    print(
        f"\nbest tau_scan {best_s} with tau_change {best_c} (mean IoU_PC {scan_grid[(best_c, best_s)][0]:.3f})"
    )

    # Stage 2: the map update's gate and observation bounds together, scored by the mean over
    # scenarios of their map F1 (each scenario family counts the same, as issue #7's targets do),
    # among the settings that keep the static map about as well as the unbounded filter (PR_SLACK).
    def map_cell(obs: tuple[float, float], tau: float) -> tuple[float, float]:
        ms = [replay(rec, 0.5, tau, obs=obs)[1] for _, rec in recs]
        return float(np.nanmean([m.f1 for m in ms])), float(np.mean([m.pr for m in ms]))

    print("\nStage 2, mean map F1 over the scenarios (mean PR in brackets); rows: obs_min / obs_max:")
    grid = _grid_table(
        OBS_BOUNDS, MAP_TAUS, "obs bounds", "tau_map", lambda o: f"{o[0]:g} / {o[1]:g}", map_cell
    )
    plain = max((k for k in grid if k[0] == (0.0, 1.0)), key=lambda k: grid[k][0])
    floor = grid[plain][1] - PR_SLACK
    eligible = {k: v for k, v in grid.items() if v[1] >= floor}
    best_obs, best_m = _pick(eligible, lambda k: k[0][0] + (1.0 - k[0][1]))
    print(
        f"\nPR floor {floor:.4f} (unbounded filter at tau_map {plain[1]}: PR {grid[plain][1]:.4f}); best tau_map "
        f"{best_m} with obs bounds {best_obs[0]:g} / {best_obs[1]:g} (mean F1 {grid[(best_obs, best_m)][0]:.3f}, "
        f"PR {grid[(best_obs, best_m)][1]:.3f})"
    )
    chosen = {"tau_scan": best_s, "tau_change": best_c, "tau_map": best_m, "obs_min": best_obs[0],
              "obs_max": best_obs[1], "fuse_scan": 0.0, "fuse_map": 0.0}  # fmt: skip
    record = {**chosen, "chosen_by": f"bench/chamelion.py sweep --seeds {args.seeds} --frames {args.frames}",
              "scenarios": [n for n, _ in recs], "stage1": {str(k): v for k, v in results.items()},
              "stage1b": [[tc, ts, *v] for (tc, ts), v in scan_grid.items()],
              "stage2": [[*obs, tau, *v] for (obs, tau), v in grid.items()],
              "free_space_gate": True}  # fmt: skip
    if not args.no_fusion:
        record["network_only"] = dict(chosen)  # the network's own best values, fusion off
        chosen.update(_sweep_fusion(srecs, recs, chosen, record))
        record.update(chosen)
    if args.json:
        Path(args.json).write_text(json.dumps(record, indent=1))
    if args.apply:
        from chamelion_cli.detect.detectors.learned import default_weights_path
        from chamelion_cli.model.checkpoint import metadata_path, update_training_metadata

        target = Path(args.model) if args.model else default_weights_path()
        update_training_metadata(target, {"recommended_thresholds": chosen, "threshold_sweep": record})
        print(f"recorded in {metadata_path(target)}: {chosen}")


def _sweep_fusion(srecs: list, recs: list, chosen: dict, record: dict) -> dict:
    """Stage 3: evidence fusion. The scan's fusion weight with tau_change and tau_scan, then the
    map's fusion weight with the observation bounds (tau_map as chosen); ties go to less fusion,
    tau_change nearer 0.5, tau_scan nearer the network's own choice and, for the bounds, to the
    setting nearest none. Records the grids in ``record``.

    tau_scan is searched again here: with the free-space gate the network alone does best at 0.9,
    where the fused rule's choice scored 0.850 mean IoU_PC against 0.865 at 1.0 on the tuning
    seeds (docs/benchmarks.md, "Free space of the mapping session")."""
    ts0, tm = chosen["tau_scan"], chosen["tau_map"]

    def scan_cell(ts: float, fs: float, tc: float) -> tuple[float, float]:
        counts = [replay(rec, ts, 0.5, tau_change=tc, fuse_scan=fs)[0] for _, rec in srecs]
        return _mean_iou(counts), sum(counts, ScanCounts()).iou

    sg = {}
    for ts in SCAN_TAUS:
        print(
            f"\nStage 3a, evidence fusion: mean IoU_PC (pooled in brackets), tau_scan {ts}; rows: fuse_scan:"
        )
        grid = _grid_table(FUSE_SCANS, CHANGE_TAUS, "fuse_scan", "tau_change", lambda f: f"{f:g}",
                           lambda fs, tc, ts=ts: scan_cell(ts, fs, tc))  # fmt: skip
        sg.update({(ts, fs, tc): v for (fs, tc), v in grid.items()})
    ts, fs, tc = _pick(sg, lambda k: (k[1], abs(k[2] - 0.5), abs(k[0] - ts0)))

    def map_cell(fm: float, obs: tuple[float, float]) -> tuple[float, float]:
        ms = [replay(rec, 0.5, tm, obs=obs, fuse_map=fm)[1] for _, rec in recs]
        return float(np.nanmean([m.f1 for m in ms])), float(np.mean([m.pr for m in ms]))

    print(f"\nStage 3b, evidence fusion: mean map F1 (mean PR in brackets), tau_map {tm}; rows: fuse_map:")
    cols = [(o, i) for i, o in enumerate(OBS_BOUNDS)]  # _grid_table prints columns as numbers
    mg = _grid_table(FUSE_MAPS, [i for _, i in cols], "fuse_map", "bounds #", lambda f: f"{f:g}",
                     lambda fm, i: map_cell(fm, OBS_BOUNDS[int(i)]))  # fmt: skip
    print("bounds #: " + ", ".join(f"{i} = {o[0]:g} / {o[1]:g}" for o, i in cols))
    plain_pr = mg[(0.0, OBS_BOUNDS.index((chosen["obs_min"], chosen["obs_max"])))][1]
    eligible = {k: v for k, v in mg.items() if v[1] >= plain_pr - PR_SLACK}
    fm, bi = _pick(eligible, lambda k: (k[0], OBS_BOUNDS[int(k[1])][0] + 1.0 - OBS_BOUNDS[int(k[1])][1]))
    obs = OBS_BOUNDS[int(bi)]
    print(
        f"\nbest fuse_scan {fs:g} with tau_change {tc}, tau_scan {ts} (mean IoU_PC {sg[(ts, fs, tc)][0]:.3f}); "
        f"best fuse_map {fm:g} "
        f"with obs bounds {obs[0]:g} / {obs[1]:g} (mean F1 {mg[(fm, bi)][0]:.3f}, PR {mg[(fm, bi)][1]:.3f})"
    )
    record["stage3a"] = [
        [f, t, *v, s] for (s, f, t), v in sg.items()
    ]  # fuse_scan, tau_change, mean, pooled, tau_scan
    record["stage3b"] = [[f, *OBS_BOUNDS[int(i)], *v] for (f, i), v in mg.items()]
    return {
        "tau_scan": ts,
        "tau_change": tc,
        "fuse_scan": fs,
        "fuse_map": fm,
        "obs_min": obs[0],
        "obs_max": obs[1],
    }


def _taus(method: str, options: dict) -> dict:
    """The thresholds ``chamelion detect`` uses by default for this method (the CLI's rule)."""
    if method != "chamelion":
        return {}
    from chamelion_cli.detect.detectors.learned import recommended_thresholds

    return recommended_thresholds(options.get("model") or None)


def _network_only(options: dict) -> dict:
    """The network's own swept values with evidence fusion off (the sweep's ``network_only``)."""
    from chamelion_cli.detect.detectors.learned import default_weights_path
    from chamelion_cli.model.checkpoint import read_metadata

    meta = read_metadata(options.get("model") or default_weights_path())
    values = meta.get("training", {}).get("threshold_sweep", {}).get("network_only")
    return {k: float(v) for k, v in (values or {"fuse_scan": 0.0, "fuse_map": 0.0}).items()}


def _run_and_score(sc: Path, method: str, options: dict, tag: str = "", **cfg) -> tuple:
    # The simulated poses are the true ones: no automatic alignment unless a setting asks for it.
    cfg = {"align": False, **_taus(method, options), **cfg}
    run = sc / f"run_{method}{tag}"
    summ = detect(sc / "session_b", sc / "prior_map.pcd", run, method=method, force=True,
                  detector_options=options, **cfg)  # fmt: skip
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
        kw = {"method": method, "force": True, "detector_options": opts, **cfg}
        detect(sc / "session_b", sc / "prior_map.pcd", run, **kw)
        w0 = time.perf_counter()
        summ = detect(sc / "session_b", sc / "prior_map.pcd", run, **kw)
        wall = time.perf_counter() - w0
        with (run / "frames.csv").open() as fh:
            rows = list(csv.DictReader(fh))
        stages = {k[2:]: 1000 * np.mean([float(r[k]) for r in rows]) for k in rows[0] if k.startswith("t_")}
        crop = np.mean([int(r["num_map_local"]) for r in rows])
        line = (f"{name:12s} {summ.num_scans / wall:5.2f} scans/s end to end; {crop:,.0f} map points/crop; ms/scan "
                + ", ".join(f"{k} {v:.1f}" for k, v in stages.items()))  # fmt: skip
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
    proc = FrameProcessor(prior, det, DetectConfig(method="chamelion", max_range=50.0))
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
    print(f"kernel-map search, learned detector alone, {rounds} alternating rounds, median ms/scan: "
          f"compiled detect {med['auto'][0]:.1f} (voxelize {med['auto'][1]:.1f}), torch detect {med['torch'][0]:.1f} "
          f"(voxelize {med['torch'][1]:.1f}); ratio {med['torch'][0] / med['auto'][0]:.2f}x", flush=True)  # fmt: skip


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("what", choices=("sweep", "compare", "robust", "speed"))
    p.add_argument("--model", default="", help="checkpoint (default: the shipped weights)")
    p.add_argument("--out", default="/tmp/bench_chamelion")
    p.add_argument("--frames", type=int, default=40)
    p.add_argument("--seed", type=int, default=301)
    p.add_argument("--seeds", default="201,202,203,204,205,206,207,208")
    p.add_argument("--json", default="")
    p.add_argument("--no-fusion", action="store_true", help="sweep: leave out stage 3 (evidence fusion)")
    p.add_argument(
        "--apply", action="store_true", help="sweep: record the chosen values in the model's metadata"
    )
    p.add_argument("--scene", default="", help="compare: only this scene family")
    p.add_argument("--sensor", default="", help="compare: only this sensor")
    args = p.parse_args(argv)
    {"sweep": sweep, "compare": compare, "robust": robust, "speed": speed}[args.what](args)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
