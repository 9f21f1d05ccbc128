"""The streaming detect loop: read -> crop -> detect -> decide -> update -> write.

:func:`detect` is the Python API behind ``chamelion detect``. It streams the session (one scan in
memory at a time) through a :class:`~chamelion_cli.detect.processor.FrameProcessor` (crop the
prior map around the sensor, run the detector and the fused evidence, decide, fold the map-side
output into the log-odds filter) and writes the run directory of the data contract with a
:class:`~chamelion_cli.detect.rundir.RunDirWriter` (built beside ``out_dir``, renamed into place
at the end).

Where the pieces live: :mod:`~chamelion_cli.detect.config` (the options and their defaults),
:mod:`~chamelion_cli.detect.processor` (the loop body), :mod:`~chamelion_cli.detect.decision`
(the pure decision), :mod:`~chamelion_cli.detect.evidence` (evidence fusion, the free-space
gate), :mod:`~chamelion_cli.detect.rundir` (the run directory), the detectors in
:mod:`~chamelion_cli.detect.detectors`.
"""

from __future__ import annotations

import contextlib
import dataclasses
import os
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any, Literal

import numpy as np

from chamelion_cli.detect.config import DetectConfig
from chamelion_cli.detect.detectors.base import get_detector
from chamelion_cli.detect.evidence import resolve_free_space
from chamelion_cli.detect.processor import FrameProcessor, detector_options
from chamelion_cli.detect.rundir import STAGES, RunDirWriter, RunInputs, RunSummary, versions
from chamelion_cli.errors import InputError, NoOverlapError, PoseError
from chamelion_cli.io.atomic import check_output_dir
from chamelion_cli.types import Label, PriorMap, Scan

__all__ = ["RunSummary", "detect"]

# Frames at the start of a session that may miss the map before we call it "no overlap".
_OVERLAP_PATIENCE = 10


def detect(
    session_path: str | os.PathLike[str],
    map_path: str | os.PathLike[str],
    out_dir: str | os.PathLike[str],
    config: DetectConfig | None = None,
    *,
    topic: str | None = None,
    poses: str | os.PathLike[str] | None = None,
    pose_topic: str | None = None,
    map_frame: str = "map",
    force: bool = False,
    progress: bool = False,
    align: bool | None = None,
    initial_pose: str | None = None,
    notice: Callable[[str], None] | None = None,
    free_space: str | os.PathLike[str] | Literal[False] | None = None,
) -> RunSummary:
    """Run change detection over a session against a prior map and write the run directory.

    ``config``: the method, its options (``config.options``) and the loop's options (default:
    :class:`DetectConfig`'s defaults: the default method at its recommended thresholds). Its
    unset thresholds, observation bounds and fusion weights take the detector's recommended
    values (the learned model's checkpoint), else the fallbacks. ``free_space``: the mapping
    session's free space (:func:`~chamelion_cli.detect.evidence.resolve_free_space`; default: the
    file beside the map when there is one). ``align``, ``initial_pose``: multi-session alignment
    (:func:`chamelion_cli.align.hook.plan_alignment`); ``notice`` is told why it aligns. Raises
    typed errors (:mod:`chamelion_cli.errors`) for bad input.
    """
    from chamelion_cli.io.session import open_session

    out = Path(out_dir)
    config = config if config is not None else DetectConfig()
    detector = get_detector(config.method, **config.options)  # unknown method / options fail before any work
    # record every option, defaults included
    config = dataclasses.replace(config, options=detector_options(detector, config.options))
    check_output_dir(out, force=force)  # before any work
    prior = _load_map(map_path, map_frame)
    free, free_path = resolve_free_space(map_path, free_space)
    session = open_session(session_path, topic=topic, poses=poses, pose_topic=pose_topic, map_frame=map_frame)
    pose_source = str(getattr(session, "pose_source", "none") or "none")
    # Multi-session alignment (see chamelion_cli.align.hook): poses aligned to the prior map when
    # asked for (align=True / initial_pose) or, with align=None, when the session's poses are
    # missing or clearly not in the map frame; never with align=False.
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
    inputs = RunInputs(Path(session_path), Path(map_path), free_path, topic, poses, pose_topic, map_frame)
    try:
        t_start = time.perf_counter()
        processor = FrameProcessor(prior, detector, config, free_space=free)
        clock = _Clock(t_start, prepare=time.perf_counter() - t_start)
        writer = RunDirWriter(
            out, force=force, map_frame=map_frame, extra_columns=_align_columns() if aligner else ()
        )
        return _stream(_Source(session, aligner, pose_source), processor, inputs, writer, clock, progress)
    finally:
        session.close()


@dataclasses.dataclass(frozen=True)
class _Source:
    """The scans of a run: the session, the aligner that corrects its poses (or None), and where
    the session's own poses come from."""

    session: Any
    aligner: Any
    pose_source: str


@dataclasses.dataclass(frozen=True)
class _Clock:
    """When the run began (perf_counter) and how long preparing the detectors took."""

    start: float
    prepare: float

    def elapsed(self) -> float:
        return time.perf_counter() - self.start


def _align_columns() -> list[str]:
    from chamelion_cli.align.hook import ALIGN_COLUMNS

    return list(ALIGN_COLUMNS)


def _stream(
    source: _Source,
    processor: FrameProcessor,
    inputs: RunInputs,
    writer: RunDirWriter,
    clock: _Clock,
    progress: bool,
) -> RunSummary:
    """Every scan of ``source`` through ``processor``, written by ``writer``; returns the summary
    run.json holds."""
    session, aligner = source.session, source.aligner
    cfg, prior = processor.config, processor.prior_map
    stage_total = dict.fromkeys(STAGES, 0.0)
    totals = {"scans": 0, "points": 0, "valid": 0, "pc": 0, "unseen": 0, "overlap": 0}
    num_messages = getattr(session, "num_messages", None)
    with writer, _progress(progress, num_messages) as bar:
        task = bar.add_task("detect", total=num_messages, rate=0.0) if bar else None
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
                raise NoOverlapError(_no_overlap_message(processor, scan, n_done + 1, inputs.map_frame))
            t1 = time.perf_counter()
            writer.write_scan(scan, res.change, res.confidence, res.p_change)
            last_stamp = scan.stamp_ns
            if cfg.publish_every and (n_done + 1) % cfg.publish_every == 0:
                ch, pr = processor.map_change()
                writer.write_map(scan.stamp_ns, prior.points, ch, pr)
            timings = {"read": t_read, **res.timings, "write": time.perf_counter() - t1}
            for s in STAGES:
                stage_total[s] += timings[s]
            writer.write_row(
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
                bar.update(task, advance=1, rate=totals["scans"] / max(clock.elapsed(), 1e-9))
        if totals["scans"] == 0:
            raise InputError(f"{inputs.session}: no scans with poses to process")
        if totals["overlap"] == 0:
            raise NoOverlapError(_no_overlap_message(processor, None, totals["scans"], inputs.map_frame))
        t1 = time.perf_counter()
        change, p_removed = processor.map_change()
        writer.write_map(last_stamp, prior.points, change, p_removed)
        seconds = clock.elapsed()
        skipped = int(getattr(session, "skipped_no_pose", 0) or 0)
        pose_source = source.pose_source
        if aligner is not None:  # the aligned poses and how they were found
            pose_source = aligner.pose_source
            aligner.write_poses(writer.path / "poses_aligned.tum")
        summary = RunSummary(
            run_dir=writer.out,
            method=cfg.method,
            num_scans=totals["scans"],
            num_points=totals["points"],
            num_valid=totals["valid"],
            num_pc=totals["pc"],
            num_pc_unseen=totals["unseen"],
            free_space=None if inputs.free_space is None else str(inputs.free_space),
            num_map_points=prior.num_points,
            num_map_observed=int(np.count_nonzero(processor.map_state.observed())),
            num_removed=int(np.count_nonzero(change == Label.NEGATIVE)),
            skipped_no_pose=skipped,
            pose_source=pose_source,
            seconds=seconds,
            stage_seconds={"prepare": clock.prepare, **stage_total},
        )
        run_info: dict[str, Any] = {
            "method": cfg.method,
            "config": cfg.to_dict(),
            "inputs": inputs.to_dict(),
            "pose_source": pose_source,
            "skipped_no_pose": skipped,
            "versions": versions(),
            "summary": summary.to_dict(),
        }
        if aligner is not None:
            run_info["alignment"] = aligner.summary()
        writer.set_config(run_info["config"] | {"inputs": run_info["inputs"], "pose_source": pose_source})
        writer.write_map_files(prior, change, p_removed)
        stage_total["write"] += time.perf_counter() - t1
        summary.stage_seconds["write"] = stage_total["write"]
        summary.seconds = clock.elapsed()
        run_info["summary"] = summary.to_dict()
        writer.write_run_json(run_info)
    return summary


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
