"""The streaming detect loop: read -> crop -> detect -> decide -> update -> write.

:func:`detect` is the Python API behind ``chamelion detect``. It streams the session (one scan in
memory at a time), crops the prior map around each sensor pose (:class:`LocalMapIndex`), runs a
detector (:mod:`chamelion_cli.detect.detectors.base` has the protocol), applies the paper's scan
decision (:func:`decide_scan`), folds the map-side output into the log-odds filter
(:class:`LogOddsMap`) and writes the run directory of the data contract (see
:mod:`chamelion_cli.io.runbag`). Everything is written into a temp directory beside ``out_dir`` and
renamed into place at the end, so a run that fails midway leaves nothing under the final name.

:class:`FrameProcessor` is the same loop body without any I/O, for callers that bring their own
scans (tests, notebooks, a ROS node).

Evidence fusion (``DetectConfig.fuse_scan`` / ``fuse_map``): the ``visibility`` detector also runs
on every frame and its evidence is combined with the main detector's. A scan point's P(change) is
the weighted mean of the two; the visibility detector's map observations (gated at
:data:`FUSE_TAU_MAP`, unbounded) are a second update of the same log-odds filter with weight
``fuse_map``. Why: the network judges each place from the local shape of scan and map, which a
sparse sensor undersamples; explicit ray evidence (this scan saw through where the map has a
surface) is what it lacks most there (docs/benchmarks.md, "Evidence fusion").
"""

from __future__ import annotations

import contextlib
import csv
import dataclasses
import json
import os
import platform
import shutil
import tempfile
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Literal

import numpy as np

from chamelion_cli.detect.config import RECOMMENDABLE, DetectConfig
from chamelion_cli.detect.detectors.base import (
    DEFAULT_METHOD,
    DetectionOutput,
    Detector,
    FrameInput,
    get_detector,
)
from chamelion_cli.detect.local_map import LocalMapIndex
from chamelion_cli.detect.map_update import LogOddsMap
from chamelion_cli.errors import InputError, NoOverlapError, OutputExistsError, PoseError
from chamelion_cli.mapping.free_space import FreeSpace, free_space_path, read_free_space
from chamelion_cli.types import Label, PriorMap, Scan

__all__ = [
    "STAGES",
    "FrameProcessor",
    "FrameResult",
    "RunSummary",
    "decide_scan",
    "detect",
    "fold_fused_map",
    "fuse_p_change",
    "fused_map_confidence",
    "gate_unobserved",
    "resolve_free_space",
]

STAGES = ("read", "crop", "detect", "decide", "update", "write")
# The gate and observation bounds of the fused visibility evidence: the visibility detector's own
# defaults in a run of its own (DetectConfig's tau_map 0.5, bounds 0..1).
FUSE_TAU_MAP = 0.5
FUSE_METHOD = "visibility"
# Frames at the start of a session that may miss the map before we call it "no overlap".
_OVERLAP_PATIENCE = 10


def decide_scan(
    p_change: np.ndarray, confidence: np.ndarray, valid: np.ndarray, tau_scan: float, tau_change: float = 0.5
) -> np.ndarray:
    """The paper's scan rule: 1 where p_change > tau_change and confidence < tau_scan, else 0; 255 where invalid."""
    is_new = (p_change > tau_change) & (confidence < tau_scan)
    change = np.where(is_new, Label.POSITIVE, Label.STATIC).astype(np.uint8)
    change[~np.asarray(valid, dtype=bool)] = Label.UNKNOWN
    return change


def gate_unobserved(change: np.ndarray, in_free_space: np.ndarray) -> int:
    """The free-space gate, in place: a point called new that lies outside the mapping session's
    free space becomes static (nothing says it was not there). Returns how many were turned.

    ``in_free_space``: per point, whether it lies in that free space. Why: the prior map lists surfaces, not where the first session looked; a surface it never saw
    (behind a container that has since gone, outside a narrow solid-state cone) is no change
    (:mod:`chamelion_cli.mapping.free_space`; docs/benchmarks.md, "Free space of the mapping session").
    """
    turned = (change == Label.POSITIVE) & ~np.asarray(in_free_space, dtype=bool)
    change[turned] = Label.STATIC
    return int(np.count_nonzero(turned))


def fuse_p_change(p_change: np.ndarray, p_fused: np.ndarray, weight: float) -> np.ndarray:
    """Evidence fusion on the scan: ``(1 - weight) * p_change + weight * p_fused`` (float32)."""
    if weight == 0:
        return p_change
    w = np.float32(weight)
    return (1 - w) * p_change + w * p_fused


def fused_map_confidence(
    confidence: np.ndarray, map_points: np.ndarray, origin: np.ndarray, reach: float
) -> np.ndarray:
    """The fused detector's map confidence with the points farther than ``reach`` metres from the
    sensor ``origin`` set to 0 (``reach`` 0: unchanged).

    Why: a ray's verdict on a map point is only as good as the pose, and an angular pose error
    moves a far point by range x angle. At ``--pose-noise 1`` the site's map F1 (seed 311) fell by
    0.100 with the see-through evidence of the whole 50 m crop, by 0.082 with it cut at 20 m, at
    a cost of 0.0004 without pose noise (docs/benchmarks.md, "Solid-state changes in view, the
    fused map evidence's reach, ..."). The network's own map evidence stops at 20 m too
    (``map_max_range``).
    """
    if reach <= 0:
        return confidence
    rel = np.asarray(map_points)[:, :3].astype(np.float64) - np.asarray(origin, dtype=np.float64)
    far = np.einsum("ij,ij->i", rel, rel) > reach * reach
    return np.where(far, np.float32(0), confidence).astype(np.float32)


def fold_fused_map(
    map_state: LogOddsMap, indices: np.ndarray, p_removed: np.ndarray, confidence: np.ndarray, weight: float
) -> int:
    """Evidence fusion on the map: the fused detector's observations of ``indices`` as a second
    update of ``map_state``, gated at :data:`FUSE_TAU_MAP`, unbounded, step scaled by ``weight``
    (``confidence`` already limited to the fusion's reach, see :func:`fused_map_confidence`)."""
    if weight == 0:
        return 0
    return map_state.update(
        indices, p_removed, confidence, weight=weight, tau=FUSE_TAU_MAP, bounds=(0.0, 1.0)
    )


@dataclass
class FrameResult:
    """What one frame produced: the scan's labels and outputs, and the map indices it touched."""

    change: np.ndarray
    p_change: np.ndarray
    confidence: np.ndarray
    map_indices: np.ndarray
    output: DetectionOutput
    num_valid: int
    num_observed: int
    num_unseen: int = 0  # called new but outside the mapping session's free space, so kept static
    timings: dict[str, float] = field(default_factory=dict)

    @property
    def num_pc(self) -> int:
        """Number of scan points called positive change."""
        return int(np.count_nonzero(self.change == Label.POSITIVE))


class FrameProcessor:
    """The loop body without I/O: crop, detect, decide and update for scans with poses."""

    def __init__(
        self,
        prior_map: PriorMap,
        detector: Detector,
        config: DetectConfig,
        cell: float = 5.0,
        crop_slack: float = 1.5,
        free_space: FreeSpace | None = None,
    ) -> None:
        self.prior_map = prior_map
        self.detector = detector
        self.config = config
        # The mapping session's free space (None: no gate): see gate_unobserved.
        self.free_space = free_space
        # Non-finite map points can never be observed: the detectors and the filter work on the
        # finite ones ("work map"); map_change() puts the results back in prior order (NaN points kept).
        finite = np.isfinite(prior_map.points).all(axis=1)
        self._full_index: np.ndarray | None = None
        work = prior_map
        if not finite.all():
            self._full_index = np.flatnonzero(finite)
            work = PriorMap(
                prior_map.points[finite],
                {k: np.asarray(v)[finite] for k, v in prior_map.fields.items()},
                prior_map.frame_id,
            )
        self.work_map = work
        prior_map = work
        self.index = LocalMapIndex(prior_map.points, cell=cell)
        # The crop is reused while the sensor stays within crop_slack of where it was taken (taken
        # with radius and height window widened by the slack, so it always covers what is in range);
        # the detectors' own range tests decide what is observed, so a superset is harmless.
        self.crop_slack = float(crop_slack)
        self._crop_center: np.ndarray | None = None
        self._crop: tuple[np.ndarray, np.ndarray] | None = None
        self.map_state = LogOddsMap(prior_map.num_points, config.map_update())
        detector.prepare(prior_map, config)
        # The second detector of evidence fusion (none when off or when it is the main one).
        self.fusion: Detector | None = None
        if (config.fuse_scan > 0 or config.fuse_map > 0) and detector.name != FUSE_METHOD:
            self.fusion = get_detector(FUSE_METHOD)
            self.fusion.prepare(prior_map, config)

    def _local_crop(self, center: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        cfg, slack = self.config, self.crop_slack
        if (
            self._crop is None
            or self._crop_center is None
            or np.linalg.norm(center - self._crop_center) > slack
        ):
            self._crop = self.index.crop_points(
                center, cfg.max_range + slack, cfg.crop_z_min - slack, cfg.crop_z_max + slack
            )
            self._crop_center = np.array(center, dtype=np.float64)
        return self._crop

    def make_frame(self, scan: Scan) -> FrameInput:
        """The detector's view of one scan: judged points and the local map crop."""
        if scan.pose is None:
            raise PoseError(f"scan {scan.index} has no pose")
        cfg = self.config
        pts = np.asarray(scan.points, dtype=np.float32)
        valid = np.asarray(scan.valid, dtype=bool).copy()
        with np.errstate(invalid="ignore"):
            rng = np.linalg.norm(np.nan_to_num(pts.astype(np.float64), nan=np.inf), axis=1)
            valid &= (rng >= cfg.min_range) & (rng <= cfg.max_range)
        pose = np.asarray(scan.pose, dtype=np.float64)
        p64 = np.nan_to_num(pts.astype(np.float64))
        points_map = np.empty_like(p64)
        for i in range(3):  # explicit columns: BLAS threads on tiny matmuls thrash a loaded 2-core box
            points_map[:, i] = (
                p64[:, 0] * pose[i, 0] + p64[:, 1] * pose[i, 1] + p64[:, 2] * pose[i, 2] + pose[i, 3]
            )
        idx, map_points = self._local_crop(pose[:3, 3])
        fields = {k: v for k, v in scan.fields.items() if k != "label"}  # inference never sees ground truth
        return FrameInput(
            index=scan.index,
            stamp_ns=scan.stamp_ns,
            frame_id=scan.frame_id,
            points=pts,
            valid=valid,
            pose=pose,
            points_map=points_map,
            map_indices=idx,
            map_points=map_points,
            fields=fields,
        )

    def process(self, scan: Scan) -> FrameResult:
        """Crop, detect, decide and update for one scan."""
        t0 = time.perf_counter()
        frame = self.make_frame(scan)
        t1 = time.perf_counter()
        out = self._run_detector(frame)
        aux = None if self.fusion is None else self.fusion.detect(frame).check(frame)
        t2 = time.perf_counter()
        p_fused = (
            out.p_change if aux is None else fuse_p_change(out.p_change, aux.p_change, self.config.fuse_scan)
        )
        change = decide_scan(
            p_fused, out.confidence, frame.valid, self.config.tau_scan, self.config.tau_change
        )
        unseen = 0
        if self.free_space is not None:
            # looked up for the points called new only: a few percent of the scan
            new = change == Label.POSITIVE
            inside = np.ones(len(change), dtype=bool)
            inside[new] = self.free_space.contains(frame.points_map[new])
            unseen = gate_unobserved(change, inside)
        p_change = np.where(frame.valid, p_fused, 0.0).astype(np.float32)
        confidence = np.where(frame.valid, out.confidence, 0.0).astype(np.float32)
        t3 = time.perf_counter()
        observed = self.map_state.update(
            frame.map_indices, out.p_removed, out.map_confidence
        )  # work-map indices
        if aux is not None:
            conf_v = fused_map_confidence(
                aux.map_confidence, frame.map_points, frame.pose[:3, 3], self.config.fuse_map_range
            )
            fold_fused_map(self.map_state, frame.map_indices, aux.p_removed, conf_v, self.config.fuse_map)
        t4 = time.perf_counter()
        return FrameResult(
            change=change,
            p_change=p_change,
            confidence=confidence,
            map_indices=frame.map_indices
            if self._full_index is None
            else self._full_index[frame.map_indices],
            output=out,
            num_valid=int(np.count_nonzero(frame.valid)),
            num_observed=observed,
            num_unseen=unseen,
            timings={"crop": t1 - t0, "detect": t2 - t1, "decide": t3 - t2, "update": t4 - t3},
        )

    def _run_detector(self, frame: FrameInput) -> DetectionOutput:
        return self.detector.detect(frame).check(frame)

    def map_change(self) -> tuple[np.ndarray, np.ndarray]:
        """Per prior point: change code (0 kept, 2 removed) and P(removed)."""
        removed = self.map_state.removed()
        change = np.where(removed, Label.NEGATIVE, Label.STATIC).astype(np.uint8)
        post = self.map_state.posterior()
        if self._full_index is None:
            return change, post
        full_change = np.zeros(self.prior_map.num_points, dtype=np.uint8)
        full_post = np.full(
            self.prior_map.num_points, np.float32(self.map_state.config.prior), dtype=np.float32
        )
        full_change[self._full_index] = change
        full_post[self._full_index] = post
        return full_change, full_post


@dataclass
class RunSummary:
    """What a detect run did; ``to_dict`` is what run.json holds under ``summary``."""

    run_dir: Path
    method: str
    num_scans: int
    num_points: int
    num_valid: int
    num_pc: int
    num_pc_unseen: int  # called new outside the mapping session's free space: kept static
    free_space: str | None  # the free-space file used (None: no gate)
    num_map_points: int
    num_map_observed: int
    num_removed: int
    skipped_no_pose: int
    pose_source: str
    seconds: float
    stage_seconds: dict[str, float]

    @property
    def scans_per_second(self) -> float:
        """End-to-end throughput."""
        return self.num_scans / self.seconds if self.seconds > 0 else float("nan")

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready dict."""
        d = asdict(self)
        d["run_dir"] = str(self.run_dir)
        d["scans_per_second"] = self.scans_per_second
        return d


def _versions() -> dict[str, str]:
    import numpy
    import rosbags
    import scipy

    from chamelion_cli import __version__

    return {
        "chamelion": __version__,
        "python": platform.python_version(),
        "numpy": numpy.__version__,
        "scipy": scipy.__version__,
        "rosbags": getattr(rosbags, "__version__", "?"),
    }


def _load_map(map_path: str | os.PathLike[str], map_frame: str) -> PriorMap:
    from chamelion_cli.io.pcd import read_pcd

    prior = read_pcd(map_path, frame_id=map_frame)
    if not np.isfinite(prior.points).all(axis=1).any():
        raise InputError(f"{map_path}: the prior map has no (finite) points")
    return prior


def _progress(enabled: bool, total: int | None) -> Any:
    if not enabled:
        return contextlib.nullcontext(None)
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

    return Progress(
        TextColumn("[bold]detect[/bold]"),
        BarColumn(),
        MofNCompleteColumn(),
        TextColumn("{task.fields[rate]:>6.1f} scans/s"),
        TimeElapsedColumn(),
        transient=False,
    )


def detect(
    session_path: str | os.PathLike[str],
    map_path: str | os.PathLike[str],
    out_dir: str | os.PathLike[str],
    method: str = DEFAULT_METHOD,
    *,
    topic: str | None = None,
    poses: str | os.PathLike[str] | None = None,
    pose_topic: str | None = None,
    map_frame: str = "map",
    force: bool = False,
    progress: bool = False,
    detector_options: dict[str, Any] | None = None,
    align: bool | None = None,
    initial_pose: str | None = None,
    notice: Any = None,
    free_space: str | os.PathLike[str] | Literal[False] | None = None,
    **config: Any,
) -> RunSummary:
    """Run change detection over a session against a prior map and write the run directory.

    ``config`` takes the :class:`DetectConfig` fields (max_range, tau_scan, tau_map, prior,
    clamp_min, clamp_max, obs_min, obs_max, fuse_scan, fuse_map, publish_every, ...); tau_scan /
    tau_change / tau_map / obs_min / obs_max / fuse_scan / fuse_map left out or None take the
    detector's recommended values (the learned model's
    checkpoint), else DetectConfig's defaults. Any other keyword is a
    detector option (as are the entries of ``detector_options``). ``free_space``: the mapping
    session's free space (:func:`resolve_free_space`; default: the file beside the map when there is
    one). Raises typed errors (:mod:`chamelion_cli.errors`) for bad input.
    """
    from chamelion_cli.io.session import open_session

    out = Path(out_dir)
    pipeline_kwargs, extra = DetectConfig.split_kwargs(config)
    options = {**(detector_options or {}), **extra}
    detector = get_detector(method, **options)  # unknown method / options fail before any work
    # Thresholds and observation bounds not given (or None): the detector's recommended values
    # when it has them (the learned model stores them in its checkpoint), else DetectConfig's.
    recommended = getattr(detector, "recommended_thresholds", dict)()
    for name in RECOMMENDABLE:
        if pipeline_kwargs.get(name) is None:
            pipeline_kwargs.pop(name, None)
            if name in recommended:
                pipeline_kwargs[name] = recommended[name]
    cfg = DetectConfig(method=method, options=options, **pipeline_kwargs)
    effective = getattr(detector, "options", None)
    if dataclasses.is_dataclass(effective) and not isinstance(effective, type):
        cfg.options = dataclasses.asdict(effective)  # record every option, defaults included
    if out.exists() and not force:
        raise OutputExistsError(f"{out} exists; pass --force to overwrite it")
    prior = _load_map(map_path, map_frame)
    free, free_path = resolve_free_space(map_path, free_space)
    session = open_session(session_path, topic=topic, poses=poses, pose_topic=pose_topic, map_frame=map_frame)
    pose_source = str(getattr(session, "pose_source", "none") or "none")
    # Multi-session alignment (issue #8, see chamelion_cli.align.hook): poses aligned to the prior
    # map when asked for (align=True / initial_pose) or, with align=None, when the session's poses
    # are missing or clearly not in the map frame; never with align=False. ``notice`` is told why.
    from chamelion_cli.align.hook import plan_alignment

    try:
        aligner = plan_alignment(session, prior, align=align, initial_pose=initial_pose, notice=notice)
    except BaseException:
        session.close()
        raise
    if pose_source == "none" and aligner is None:
        session.close()
        reason = getattr(session, "no_pose_reason", None) or f"{session_path}: the scans have no poses"
        raise PoseError(f"{reason} (detect needs the sensor pose in the map frame for every scan)")
    try:
        return _run(
            session,
            session_path,
            map_path,
            out,
            method,
            cfg,
            detector,
            prior,
            pose_source,
            force,
            progress,
            topic,
            poses,
            pose_topic,
            map_frame,
            aligner,
            free,
            free_path,
        )
    finally:
        session.close()


def _run(
    session: Any,
    session_path: str | os.PathLike[str],
    map_path: str | os.PathLike[str],
    out: Path,
    method: str,
    cfg: DetectConfig,
    detector: Detector,
    prior: PriorMap,
    pose_source: str,
    force: bool,
    progress: bool,
    topic: str | None,
    poses: str | os.PathLike[str] | None,
    pose_topic: str | None,
    map_frame: str,
    aligner: Any = None,
    free: FreeSpace | None = None,
    free_path: Path | None = None,
) -> RunSummary:
    from chamelion_cli.align.hook import ALIGN_COLUMNS
    from chamelion_cli.io.runbag import BAG_DIRNAME, RunBagWriter

    t_start = time.perf_counter()
    processor = FrameProcessor(prior, detector, cfg, free_space=free)
    t_prepare = time.perf_counter() - t_start
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{out.name}.tmp-", dir=out.parent))
    umask = os.umask(0)
    os.umask(umask)
    os.chmod(tmp, 0o777 & ~umask)  # mkdtemp makes it private; the final run dir should not be
    stage_total = dict.fromkeys(STAGES, 0.0)
    totals = {"scans": 0, "points": 0, "valid": 0, "pc": 0, "unseen": 0, "overlap": 0}
    try:
        with (
            RunBagWriter(tmp / BAG_DIRNAME, map_frame=map_frame) as bag,
            (tmp / "frames.csv").open("w", newline="") as fcsv,
            _progress(progress, getattr(session, "num_messages", None)) as bar,
        ):
            writer = csv.writer(fcsv)
            writer.writerow(
                [
                    "index",
                    "stamp_ns",
                    "num_points",
                    "num_valid",
                    "num_pc",
                    "num_pc_unseen",
                    "num_map_local",
                    "num_map_observed",
                ]
                + [f"t_{s}" for s in STAGES]
                + (ALIGN_COLUMNS if aligner is not None else [])
            )
            task = (
                bar.add_task("detect", total=getattr(session, "num_messages", None), rate=0.0)
                if bar
                else None
            )
            last_stamp = 0
            it = iter(session) if aligner is None else aligner.wrap(session)
            while True:
                t0 = time.perf_counter()
                scan = next(it, None)
                t_read = time.perf_counter() - t0
                if scan is None:
                    break
                res = processor.process(scan)
                n_done = totals["scans"]
                if res.map_indices.size:
                    totals["overlap"] += 1
                elif totals["overlap"] == 0 and n_done + 1 >= _OVERLAP_PATIENCE:
                    raise NoOverlapError(_no_overlap_message(processor, scan, n_done + 1, map_frame))
                t1 = time.perf_counter()
                intensity = scan.fields.get("intensity")
                bag.write_scan(
                    scan.stamp_ns,
                    scan.frame_id,
                    scan.points,
                    res.change,
                    res.confidence,
                    res.p_change,
                    intensity,
                )
                bag.write_pose(scan.stamp_ns, scan.frame_id, scan.pose)
                last_stamp = scan.stamp_ns
                if cfg.publish_every and (n_done + 1) % cfg.publish_every == 0:
                    ch, pr = processor.map_change()
                    bag.write_map(scan.stamp_ns, prior.points, ch, pr)
                t_write = time.perf_counter() - t1
                timings = {"read": t_read, **res.timings, "write": t_write}
                for s in STAGES:
                    stage_total[s] += timings[s]
                writer.writerow(
                    [
                        scan.index,
                        scan.stamp_ns,
                        scan.num_points,
                        res.num_valid,
                        res.num_pc,
                        res.num_unseen,
                        int(res.map_indices.size),
                        res.num_observed,
                    ]
                    + [f"{timings[s]:.6f}" for s in STAGES]
                    + (aligner.columns(scan.index) if aligner is not None else [])
                )
                totals["scans"] += 1
                totals["points"] += scan.num_points
                totals["valid"] += res.num_valid
                totals["pc"] += res.num_pc
                totals["unseen"] += res.num_unseen
                if bar is not None:
                    elapsed = time.perf_counter() - t_start
                    bar.update(task, advance=1, rate=totals["scans"] / max(elapsed, 1e-9))
            if totals["scans"] == 0:
                raise InputError(f"{session_path}: no scans with poses to process")
            if totals["overlap"] == 0:
                raise NoOverlapError(_no_overlap_message(processor, None, totals["scans"], map_frame))
            t1 = time.perf_counter()
            change, p_removed = processor.map_change()
            bag.write_map(last_stamp, prior.points, change, p_removed)
            seconds = time.perf_counter() - t_start
            skipped = int(getattr(session, "skipped_no_pose", 0) or 0)
            if aligner is not None:  # issue #8: the aligned poses and how they were found
                pose_source = aligner.pose_source
                aligner.write_poses(tmp / "poses_aligned.tum")
            summary = RunSummary(
                run_dir=out,
                method=method,
                num_scans=totals["scans"],
                num_points=totals["points"],
                num_valid=totals["valid"],
                num_pc=totals["pc"],
                num_pc_unseen=totals["unseen"],
                free_space=None if free_path is None else str(free_path),
                num_map_points=prior.num_points,
                num_map_observed=int(np.count_nonzero(processor.map_state.observed())),
                num_removed=int(np.count_nonzero(change == Label.NEGATIVE)),
                skipped_no_pose=skipped,
                pose_source=pose_source,
                seconds=seconds,
                stage_seconds={"prepare": t_prepare, **stage_total},
            )
            run_info = {
                "method": method,
                "config": cfg.to_dict(),
                "inputs": {
                    "session": str(Path(session_path).resolve()),
                    "map": str(Path(map_path).resolve()),
                    "free_space": None if free_path is None else str(free_path.resolve()),
                    "topic": topic,
                    "poses": str(poses) if poses else None,
                    "pose_topic": pose_topic,
                    "map_frame": map_frame,
                },
                "pose_source": pose_source,
                "skipped_no_pose": skipped,
                "versions": _versions(),
                "summary": summary.to_dict(),
            }
            if aligner is not None:
                run_info["alignment"] = aligner.summary()
            bag.set_config(run_info["config"] | {"inputs": run_info["inputs"], "pose_source": pose_source})
            _write_map_files(tmp, prior, change, p_removed)
            stage_total["write"] += time.perf_counter() - t1
            summary.stage_seconds["write"] = stage_total["write"]
            summary.seconds = time.perf_counter() - t_start
            run_info["summary"] = summary.to_dict()
            (tmp / "run.json").write_text(json.dumps(run_info, indent=2, default=str) + "\n")
        _publish(tmp, out, force)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return summary


def resolve_free_space(
    map_path: str | os.PathLike[str], free_space: str | os.PathLike[str] | Literal[False] | None
) -> tuple[FreeSpace | None, Path | None]:
    """The free space a run gates with, and its file: ``None`` takes the file beside the map
    (``prior.free.npz`` for ``prior.pcd``, see :func:`~chamelion_cli.mapping.free_space.free_space_path`)
    when there is one, ``False`` none, a path that file (it must exist)."""
    if free_space is False:
        return None, None
    if free_space is None:
        path = free_space_path(map_path)
        if not path.is_file():
            return None, None
    else:
        path = Path(free_space)
    return read_free_space(path), path


def _no_overlap_message(processor: FrameProcessor, scan: Scan | None, frames: int, map_frame: str) -> str:
    idx = processor.index
    where = ""
    if scan is not None and scan.pose is not None:
        p = scan.pose[:3, 3]
        where = f" (sensor at {p[0]:.1f}, {p[1]:.1f}, {p[2]:.1f})"
    lo, hi = idx.bounds_min, idx.bounds_max
    return (
        f"no overlap: the first {frames} scans{where} see no prior-map point within max_range; the map "
        f"spans x {lo[0]:.1f}..{hi[0]:.1f}, y {lo[1]:.1f}..{hi[1]:.1f} in frame '{map_frame}' — is it the "
        "right map, in the same frame as the poses?"
    )


def _write_map_files(run: Path, prior: PriorMap, change: np.ndarray, p_removed: np.ndarray) -> None:
    from chamelion_cli.io.pcd import write_pcd

    keep = change != Label.NEGATIVE
    kept_fields = {k: v[keep] for k, v in prior.fields.items() if k != "label"}
    write_pcd(run / "map_updated.pcd", prior.points[keep], kept_fields)
    write_pcd(run / "map_labels.pcd", prior.points, {"change": change, "p_removed": p_removed})


def _publish(tmp: Path, out: Path, force: bool) -> None:
    """Move the finished run into place; with ``force`` an existing run is replaced."""
    if out.exists():
        if not force:
            raise OutputExistsError(f"{out} exists; pass --force to overwrite it")
        trash = Path(tempfile.mkdtemp(prefix=f".{out.name}.old-", dir=out.parent))
        os.replace(out, trash / out.name)
        os.replace(tmp, out)
        shutil.rmtree(trash, ignore_errors=True)
    else:
        os.replace(tmp, out)
