"""Threshold tuning (``chamelion tune``): a detector's decision values chosen on labelled scenarios.

The detector (and the fused visibility detector) runs once per frame of each scenario
(:func:`record`, through :meth:`FrameProcessor.infer`); the decision and the log-odds update are
then replayed for every setting of a grid (:func:`replay`, through
:func:`~chamelion_cli.detect.decision.decide`: exactly what ``detect`` would have written with
those values). :func:`tune` searches in stages:

* stage 1, the paper's Fig. 9: tau_scan and tau_map alone, the other at its fallback;
* stage 1b: tau_change with tau_scan, by the mean IoU_PC over the scenarios;
* stage 2: tau_map with the observation bounds, by the mean map F1, among the settings whose mean
  PR is within :data:`PR_SLACK` of the unbounded filter's (the bounds fix recall; they must not
  trade the static map for it);
* stage 3 (with fusion): fuse_scan with tau_change and tau_scan, then fuse_map with the bounds
  (tau_map as chosen), under the same PR rule.

Settings within :data:`TIE` of the best mean score are tied, and the one nearest the paper's rule
wins (tau_change nearest 0.5, bounds nearest none, less fusion). A scenario: a folder as
``chamelion simulate`` writes it (``session_b/`` with a ground-truth ``label`` field,
``prior_map.pcd`` with ``label``, and ``prior_map.free.npz`` for the free-space gate, used where it
is there, as ``detect`` does). docs/model-card.md, "Decision thresholds, map-update bounds and
evidence fusion", has what the shipped model's tuning found.
"""

from __future__ import annotations

import dataclasses
import shutil
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from chamelion_cli.detect.config import FALLBACK, DetectConfig
from chamelion_cli.detect.decision import FrameOutputs, decide
from chamelion_cli.detect.detectors.base import get_detector
from chamelion_cli.detect.dynamic import flagged_scans
from chamelion_cli.detect.map_update import LogOddsMap
from chamelion_cli.detect.pipeline import LocalPoses, load_local_map
from chamelion_cli.detect.processor import FrameProcessor, map_change
from chamelion_cli.errors import InputError
from chamelion_cli.score.metrics import MapCounts, ScanCounts, map_counts, scan_counts

__all__ = [
    "FAMILIES",
    "PR_SLACK",
    "TIE",
    "Grid",
    "Recording",
    "TuneResult",
    "record",
    "replay",
    "replay_labels",
    "simulated_scenario",
    "tune",
    "tuning_scenarios",
]

# The simulated scene/sensor families of the tuning set (one scenario of each per seed).
FAMILIES = (("site", "vlp16"), ("site", "os1-32"), ("site", "hdl64"), ("site", "livox"),
            ("office", "vlp16"), ("office", "os1-32"), ("office", "hdl64"), ("office", "livox"))  # fmt: skip
TIE = 0.005  # mean scores closer than this to the best are a tie
PR_SLACK = 0.005  # how far a bounded setting's mean PR may fall below the unbounded filter's


@dataclass(frozen=True)
class Grid:
    """The values each stage searches (see the module docstring)."""

    taus: tuple[float, ...] = (0.3, 0.4, 0.5, 0.6, 0.7, 0.8, 0.9)  # stage 1
    change_taus: tuple[float, ...] = (0.1, 0.2, 0.3, 0.4, 0.5)
    scan_taus: tuple[float, ...] = (0.7, 0.8, 0.9, 1.0)
    map_taus: tuple[float, ...] = (0.1, 0.2, 0.3, 0.5, 0.7)
    obs_bounds: tuple[tuple[float, float], ...] = (
        (0.0, 1.0), (0.2, 0.9), (0.3, 0.9), (0.3, 0.7), (0.33, 0.7), (0.35, 0.7), (0.35, 0.9), (0.38, 0.7),
        (0.38, 0.9),
    )  # fmt: skip
    fuse_scans: tuple[float, ...] = (0.0, 0.25, 0.5, 0.75)
    fuse_maps: tuple[float, ...] = (0.0, 0.5, 1.0, 2.0, 3.0)

    def __post_init__(self) -> None:
        if (0.0, 1.0) not in self.obs_bounds:
            raise InputError("the grid's observation bounds must include (0, 1), the unbounded filter")
        if 0.0 not in self.fuse_maps:
            raise InputError("the grid's fuse_map values must include 0 (no map fusion)")


@dataclass
class Recording:
    """One scenario's inference, kept to replay the decision: per frame the ground truth and the
    outputs, and the map's ground truth with how work-map points sit in the prior map."""

    name: str
    frames: list[tuple[np.ndarray, FrameOutputs]]
    map_truth: np.ndarray
    full_index: np.ndarray | None
    num_work_points: int

    @property
    def num_map_points(self) -> int:
        """Points of the prior map."""
        return len(self.map_truth)


@dataclass
class TuneResult:
    """The chosen values and the sweep that chose them (what ``--apply`` records)."""

    chosen: dict[str, float]
    sweep: dict[str, Any] = field(default_factory=dict)


def simulated_scenario(
    root: Path, scene: str, sensor: str, seed: int, frames: int, pose_noise: float = 0.0, voxel: float = 0.1
) -> Path:
    """A simulated scenario under ``root`` (``chamelion simulate``), made once and reused after."""
    from chamelion_cli.sim import simulate_scenario

    tag = "" if voxel == 0.1 else f"_v{voxel:g}"
    out = Path(root) / f"{scene}_{sensor}_s{seed}_f{frames}_n{pose_noise:g}{tag}"
    if not (out / "scenario.json").is_file():
        shutil.rmtree(out, ignore_errors=True)
        simulate_scenario(
            out, scene=scene, sensor=sensor, seed=seed, frames=frames, pose_noise=pose_noise, voxel=voxel
        )
    return out


def tuning_scenarios(root: Path, seeds: Iterable[int], frames: int) -> list[tuple[str, Path]]:
    """The tuning set: every family of :data:`FAMILIES` for each seed, as (name, folder)."""
    return [
        (f"{scene}/{sensor}/s{seed}", simulated_scenario(root, scene, sensor, seed, frames))
        for seed in seeds
        for scene, sensor in FAMILIES
    ]


def record(scenario: Path, config: DetectConfig, *, fusion: bool, name: str = "") -> Recording:
    """Run ``config``'s detector over the scenario's session B once (with ``fusion``, the fused
    visibility detector too) and keep what :func:`replay` needs. Raises InputError for a folder
    that is not a labelled scenario."""
    from chamelion_cli.io.session import open_session

    sc = Path(scenario)
    map_path, session_path = sc / "prior_map.pcd", sc / "session_b"
    if not map_path.is_file() or not session_path.exists():
        raise InputError(
            f"{sc}: not a scenario (needs session_b/ and prior_map.pcd, as `chamelion simulate` writes)"
        )
    # detect's own loading: a georeferenced map and its poses in the same local frame, the free
    # space moved into it and checked against the map bytes read
    map_in, free, _ = load_local_map(map_path, "map", None)
    prior = map_in.prior
    if "label" not in prior.fields:
        raise InputError(f"{map_path}: no ground-truth 'label' field to tune against")
    detector = get_detector(config.method, **config.options)
    proc = FrameProcessor(map_in.local, detector, config, free_space=free, fused=fusion)
    frames = []
    session = LocalPoses(open_session(session_path), map_in.origin)
    try:
        # detect's high-dynamic flagging too, so that the replay writes 251 where detect does
        for scan, moving, _, _ in flagged_scans(iter(session), proc.config, proc.work_map.points):
            if scan.pose is None:
                continue
            if "label" not in scan.fields:
                raise InputError(f"{session_path}: scan {scan.index} has no ground-truth 'label' field")
            outputs = proc.infer(proc.make_frame(scan), moving)
            if outputs.free_space is not None:
                outputs.free_space.resolve_all()  # asked again by every replay
            frames.append((np.asarray(scan.fields["label"]).astype(np.int64), outputs))
    finally:
        session.close()
    if not frames:
        raise InputError(f"{session_path}: no scans with poses")
    return Recording(
        name=name or sc.name,
        frames=frames,
        map_truth=np.asarray(prior.fields["label"]).astype(np.int64),
        full_index=proc.full_index,
        num_work_points=proc.work_map.num_points,
    )


def setting(base: DetectConfig, **values: float) -> DetectConfig:
    """``base`` with the decision values ``values``, the others at their fallbacks."""
    chosen: dict[str, Any] = {**FALLBACK, **values}
    return dataclasses.replace(base, **chosen)


def replay_labels(rec: Recording, config: DetectConfig) -> tuple[list[np.ndarray], np.ndarray]:
    """The labels ``detect`` would write with ``config`` (resolved): per frame the scan's change
    codes, and the map's (0 kept, 2 removed) in prior order."""
    map_state = LogOddsMap(rec.num_work_points, config.map_update())
    changes = [decide(outputs, config, map_state).change for _, outputs in rec.frames]
    return changes, map_change(map_state, rec.full_index, rec.num_map_points)[0]


def replay(rec: Recording, config: DetectConfig) -> tuple[ScanCounts, MapCounts]:
    """Scan and map counts of ``config`` (resolved) on one recording."""
    changes, map_labels = replay_labels(rec, config)
    scan = sum((scan_counts(gt, c) for (gt, _), c in zip(rec.frames, changes, strict=True)), ScanCounts())
    return scan, map_counts(rec.map_truth, map_labels)


def mean_iou(counts: Sequence[ScanCounts]) -> float:
    """Mean IoU_PC over scenarios, leaving out those with no change to find and none called."""
    values = [c.iou for c in counts if not np.isnan(c.iou)]
    return float(np.mean(values)) if values else float("nan")


def pick(grid: dict[Any, tuple[float, float]], departure: Callable[[Any], Any]) -> Any:
    """The key with the best mean score (``grid[key][0]``), where keys within :data:`TIE` of it
    are tied and the one with the smallest ``departure`` from the paper's rule wins."""
    top = max(v[0] for v in grid.values())
    return min((k for k, v in grid.items() if v[0] >= top - TIE), key=lambda k: (departure(k), -grid[k][0]))


def tune(
    recs: Sequence[Recording],
    base: DetectConfig,
    *,
    fusion: bool,
    grid: Grid | None = None,
    chosen_by: str = "chamelion tune",
) -> TuneResult:
    """Search the grid in stages on the recordings (see the module docstring); ``base``: the
    config they were recorded with (its ranges stay, its decision values are searched);
    ``fusion``: search stage 3 (needs recordings made with fusion)."""
    g = grid or Grid()
    if not recs:
        raise InputError("no scenarios to tune on")

    def run(**values: float) -> list[tuple[ScanCounts, MapCounts]]:
        cfg = setting(base, **values)
        return [replay(rec, cfg) for rec in recs]

    stage1 = {}
    for tau in g.taus:
        s_tot = sum((s for s, _ in run(tau_scan=tau)), ScanCounts())
        m_tot = sum((m for _, m in run(tau_map=tau)), MapCounts())
        stage1[tau] = (s_tot.iou, m_tot.pr, m_tot.rr, m_tot.f1)

    def scan_cell(**values: float) -> tuple[float, float]:
        counts = [s for s, _ in run(**values)]
        return mean_iou(counts), sum(counts, ScanCounts()).iou

    def map_cell(**values: float) -> tuple[float, float]:
        ms = [m for _, m in run(**values)]
        return float(np.nanmean([m.f1 for m in ms])), float(np.mean([m.pr for m in ms]))

    scan_grid = {
        (tc, ts): scan_cell(tau_scan=ts, tau_change=tc) for tc in g.change_taus for ts in g.scan_taus
    }
    best_c, best_s = pick(scan_grid, lambda k: abs(k[0] - 0.5))
    map_grid = {
        (obs, tm): map_cell(tau_map=tm, obs_min=obs[0], obs_max=obs[1])
        for obs in g.obs_bounds
        for tm in g.map_taus
    }
    plain = max((k for k in map_grid if k[0] == (0.0, 1.0)), key=lambda k: map_grid[k][0])
    floor = map_grid[plain][1] - PR_SLACK
    eligible = {k: v for k, v in map_grid.items() if v[1] >= floor}
    best_obs, best_m = pick(eligible, lambda k: k[0][0] + (1.0 - k[0][1]))
    chosen = {"tau_scan": best_s, "tau_change": best_c, "tau_map": best_m, "obs_min": best_obs[0],
              "obs_max": best_obs[1], "fuse_scan": 0.0, "fuse_map": 0.0}  # fmt: skip
    sweep: dict[str, Any] = {**chosen, "chosen_by": chosen_by, "scenarios": [r.name for r in recs],
                             "stage1": {str(k): v for k, v in stage1.items()},
                             "stage1b": [[tc, ts, *v] for (tc, ts), v in scan_grid.items()],
                             "stage2": [[*obs, tm, *v] for (obs, tm), v in map_grid.items()],
                             "free_space_gate": True}  # fmt: skip
    if fusion:
        sweep["network_only"] = dict(chosen)  # the main detector's own best values, fusion off
        chosen.update(_tune_fusion(g, chosen, sweep, scan_cell, map_cell))
        sweep.update(chosen)
    return TuneResult(chosen={k: float(v) for k, v in chosen.items()}, sweep=sweep)


def _tune_fusion(
    g: Grid,
    chosen: dict[str, float],
    sweep: dict[str, Any],
    scan_cell: Callable[..., tuple[float, float]],
    map_cell: Callable[..., tuple[float, float]],
) -> dict[str, float]:
    """Stage 3: the scan's fusion weight with tau_change and tau_scan, then the map's fusion weight
    with the observation bounds (tau_map as chosen); ties go to less fusion, tau_change nearer
    0.5, tau_scan nearer the unfused choice and, for the bounds, to the setting nearest none.
    tau_scan is searched again: the gate and the fused probabilities move its best value."""
    ts0, tm = chosen["tau_scan"], chosen["tau_map"]
    sg = {
        (ts, fs, tc): scan_cell(tau_scan=ts, tau_change=tc, fuse_scan=fs)
        for ts in g.scan_taus
        for fs in g.fuse_scans
        for tc in g.change_taus
    }
    ts, fs, tc = pick(sg, lambda k: (k[1], abs(k[2] - 0.5), abs(k[0] - ts0)))
    mg = {
        (fm, i): map_cell(tau_map=tm, obs_min=obs[0], obs_max=obs[1], fuse_map=fm)
        for fm in g.fuse_maps
        for i, obs in enumerate(g.obs_bounds)
    }
    plain_pr = mg[(0.0, g.obs_bounds.index((chosen["obs_min"], chosen["obs_max"])))][1]
    eligible = {k: v for k, v in mg.items() if v[1] >= plain_pr - PR_SLACK}
    fm, bi = pick(eligible, lambda k: (k[0], g.obs_bounds[k[1]][0] + 1.0 - g.obs_bounds[k[1]][1]))
    obs = g.obs_bounds[bi]
    sweep["stage3a"] = [
        [f, t, *v, s] for (s, f, t), v in sg.items()
    ]  # fuse_scan, tau_change, mean, pooled, tau_scan
    sweep["stage3b"] = [[f, *g.obs_bounds[i], *v] for (f, i), v in mg.items()]
    return {
        "tau_scan": ts,
        "tau_change": tc,
        "fuse_scan": fs,
        "fuse_map": fm,
        "obs_min": obs[0],
        "obs_max": obs[1],
    }
