"""The streaming detect loop: read -> crop -> detect -> decide -> update -> write.

:func:`detect` is the Python API behind ``chamelion detect``. It streams the session (one scan in
memory at a time) through a :class:`~chamelion_cli.detect.processor.FrameProcessor` (crop the
prior map around the sensor, run the detector and the fused evidence, decide, fold the map-side
output into the log-odds filter) and writes the run directory of the data contract with a
:class:`~chamelion_cli.detect.rundir.RunDirWriter` (built beside ``out_dir``, renamed into place
at the end).

Georeferenced maps: the run works in a local frame. :func:`load_local_map` reads the map in float64,
picks an origin (:func:`chamelion_cli.geometry.local_frame.choose_origin`: 0 for a map that is
already local) and subtracts it before anything becomes float32; the session's poses and the
free space are moved by the same origin, and every output is written back in the input's frame.
Map points that are not finite or lie absurdly far from the origin, and scans whose pose does, are
skipped and counted (run.json: ``local_origin``, ``skipped_map_points``, ``skipped_bad_pose``,
``skipped_scan_points``).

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
from chamelion_cli.detect.dynamic import flagged_scans
from chamelion_cli.detect.evidence import resolve_free_space
from chamelion_cli.detect.processor import FrameProcessor, detector_options
from chamelion_cli.detect.rundir import RUN_MARKER, STAGES, RunDirWriter, RunInputs, RunSummary, versions
from chamelion_cli.errors import InputError, NoOverlapError, PoseError
from chamelion_cli.geometry.local_frame import MAX_EXTENT, choose_origin, is_zero, within_extent
from chamelion_cli.io.atomic import check_output
from chamelion_cli.mapping.free_space import FreeSpace
from chamelion_cli.testhooks import pause_point
from chamelion_cli.types import Label, PriorMap, Scan

__all__ = ["LocalPoses", "RunSummary", "detect", "load_local_map"]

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
    workers: int = 1,
    ray_address: str | None = None,
) -> RunSummary:
    """Run change detection over a session against a prior map and write the run directory.

    ``config``: the method, its options (``config.options``) and the loop's options (default:
    :class:`DetectConfig`'s defaults: the default method at its recommended thresholds). Its
    unset thresholds, observation bounds and fusion weights take the detector's recommended
    values (the learned model's checkpoint), else the fallbacks. ``free_space``: the mapping
    session's free space (:func:`~chamelion_cli.detect.evidence.resolve_free_space`; default: the
    file beside the map when there is one). ``align``, ``initial_pose``: multi-session alignment
    (:func:`chamelion_cli.align.hook.plan_alignment`); ``notice`` is told why it aligns.
    ``workers``: infer the scans on that many Ray workers (:mod:`~chamelion_cli.detect.parallel`;
    1: in this process, without Ray); ``ray_address``: the Ray cluster to run them on (None: a
    local instance started for this call, unless Ray is already initialised). The run directory
    is the same either way, apart from timings and run.json's ``workers``. Raises typed errors
    (:mod:`chamelion_cli.errors`) for bad input.
    """
    from chamelion_cli.io.session import open_session

    out = Path(out_dir)
    if int(workers) != workers or workers < 1:
        raise InputError(f"--workers must be a whole number >= 1, got {workers}")
    parallel = workers > 1 or ray_address is not None
    if parallel:
        from chamelion_cli.distributed import require_ray

        require_ray("--workers > 1" if workers > 1 else "--ray-address")  # before any work
    config = config if config is not None else DetectConfig()
    detector = get_detector(config.method, **config.options)  # unknown method / options fail before any work
    # record every option, defaults included
    config = dataclasses.replace(config, options=detector_options(detector, config.options))
    read = [session_path, map_path, poses, free_space or None, config.options.get("model") or None]
    check_output(out, force=force, marker=RUN_MARKER, inputs=read)  # before any work
    map_in, free, free_path = load_local_map(map_path, map_frame, free_space)
    seed = _local_initial_pose(initial_pose, map_in.origin)
    opened = open_session(session_path, topic=topic, poses=poses, pose_topic=pose_topic, map_frame=map_frame)
    session = LocalPoses(opened, map_in.origin)
    pose_source = str(getattr(session, "pose_source", "none") or "none")
    # Multi-session alignment (see chamelion_cli.align.hook): poses aligned to the prior map when
    # asked for (align=True / initial_pose) or, with align=None, when the session's poses are
    # missing or its first scans do not fit the map at them; never with align=False.
    from chamelion_cli.align.hook import plan_alignment

    session.for_alignment = True  # the check reads the first scans as they are, far poses included
    try:
        plan = plan_alignment(session, map_in.local, align=align, initial_pose=seed, notice=notice)
    except BaseException:
        session.close()
        raise
    aligner = plan.aligner
    session.for_alignment = aligner is not None
    if pose_source == "none" and aligner is None:
        session.close()
        reason = getattr(session, "no_pose_reason", None) or f"{session_path}: the scans have no poses"
        raise PoseError(f"{reason} (detect needs the sensor pose in the map frame for every scan)")
    inputs = RunInputs(Path(session_path), Path(map_path), free_path, topic, poses, pose_topic, map_frame)
    try:
        t_start = time.perf_counter()
        # with workers, the model is loaded by each of them, not here
        processor = FrameProcessor(map_in.local, detector, config, free_space=free, prepare=not parallel)
        writer = RunDirWriter(
            out,
            force=force,
            map_frame=map_frame,
            extra_columns=_align_columns() if aligner else (),
            inputs=[*read, free_path],
            origin=map_in.origin,
        )
        source = _Source(session, aligner, pose_source, plan)
        if not parallel:
            clock = _Clock(t_start, prepare=time.perf_counter() - t_start)
            return _stream(source, processor, map_in, inputs, writer, clock, progress, None)
        from chamelion_cli.distributed import ray_session

        with ray_session(ray_address, num_cpus=max(os.cpu_count() or 1, workers)) as ray_env:
            from chamelion_cli.detect.parallel import RayInference

            threads = _worker_threads(workers, ray_env)
            pool = RayInference(processor, workers, threads, ray_address, ray_env.handlers)
            try:
                clock = _Clock(t_start, prepare=time.perf_counter() - t_start)
                return _stream(source, processor, map_in, inputs, writer, clock, progress, pool)
            finally:
                pool.close()
    finally:
        session.close()


def _worker_threads(workers: int, ray_env: Any) -> int:
    """Threads per worker: the cores shared out (workers x threads = cores), at most what one
    machine of the cluster has; raises ClusterError when the workers cannot all be placed."""
    from chamelion_cli.distributed import threads_per_worker
    from chamelion_cli.errors import ClusterError

    if ray_env.started_here and ray_env.address is None:
        return threads_per_worker(workers, os.cpu_count() or 1)
    import ray

    alive = ray.nodes()  # type: ignore[no-untyped-call]
    nodes = [n.get("Resources", {}).get("CPU", 0) for n in alive if n.get("Alive")]
    threads = min(threads_per_worker(workers, ray_env.num_cpus), int(max(nodes, default=1)) or 1)
    if workers * threads > ray_env.num_cpus:
        raise ClusterError(
            f"{workers} workers need {workers * threads} CPUs; the Ray cluster has {ray_env.num_cpus}"
        )
    return threads


@dataclasses.dataclass(frozen=True)
class _MapInput:
    """The prior map as read and as the run uses it.

    ``prior``: in the input's frame and order, what the outputs are written from (points float64
    where the file's are, else float32). ``local``: the same points minus ``origin`` as float32,
    NaN where skipped (the processor never observes NaN points, and keeps them at the prior).
    ``skipped``: how many points were skipped, by reason (``non_finite``, ``far``).
    """

    prior: PriorMap
    local: PriorMap
    origin: np.ndarray
    skipped: dict[str, int]


class LocalPoses:
    """A session whose scans' poses are moved into the run's local frame (minus ``origin``).

    Scans whose pose is not finite or puts the sensor farther than
    :data:`~chamelion_cli.geometry.local_frame.MAX_EXTENT` from the origin are skipped and counted
    (:attr:`skipped_bad_pose`, of the latest pass): no map point lies there. With
    :attr:`for_alignment` they are kept instead (a far pose still gives the aligner its odometry
    increments; a non-finite one is dropped from its scan). Everything else is the session's
    (re-iterable, like the session).
    """

    def __init__(self, session: Any, origin: np.ndarray) -> None:
        self._session = session
        self._origin = np.asarray(origin, dtype=np.float64)
        self._shift = not is_zero(origin)
        self.skipped_bad_pose = 0
        self.for_alignment = False

    def __getattr__(self, name: str) -> Any:
        return getattr(self._session, name)

    def __iter__(self) -> Any:
        self.skipped_bad_pose = 0
        for scan in self._session:
            if scan.pose is not None:
                pose = np.asarray(scan.pose, dtype=np.float64)
                finite = bool(np.isfinite(pose).all())
                if self.for_alignment and not finite:
                    scan = dataclasses.replace(scan, pose=None)
                    yield scan
                    continue
                if not self.for_alignment and not (finite and within_extent(pose[:3, 3], self._origin)[0]):
                    self.skipped_bad_pose += 1
                    continue
                if self._shift:
                    local = pose.copy()
                    local[:3, 3] -= self._origin
                    scan = dataclasses.replace(scan, pose=local)
            yield scan

    def close(self) -> None:
        """Close the session."""
        self._session.close()


@dataclasses.dataclass(frozen=True)
class _Source:
    """The scans of a run: the session, the aligner that corrects its poses (or None), where the
    session's own poses come from, and the alignment plan (run.json's ``alignment``)."""

    session: Any
    aligner: Any
    pose_source: str
    alignment: Any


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
    map_in: _MapInput,
    inputs: RunInputs,
    writer: RunDirWriter,
    clock: _Clock,
    progress: bool,
    pool: Any,
) -> RunSummary:
    """Every scan of ``source`` through ``processor`` (inferred by ``pool``'s workers when given),
    written by ``writer``; returns the summary run.json holds."""
    session, aligner = source.session, source.aligner
    cfg, prior = processor.config, map_in.prior
    stage_total = dict.fromkeys(STAGES, 0.0)
    totals = {"scans": 0, "points": 0, "valid": 0, "pc": 0, "unseen": 0, "overlap": 0}
    skipped_points = {"non_finite": 0, "out_of_range": 0}
    num_messages = getattr(session, "num_messages", None)
    with writer, _progress(progress, num_messages) as bar:
        task = bar.add_task("detect", total=num_messages, rate=0.0) if bar else None
        last_stamp = 0
        it = iter(session) if aligner is None else aligner.wrap(session)
        # with high-dynamic flagging, each scan comes out cfg.lookahead scans after it was read
        flagged = flagged_scans(it, cfg, processor.work_map.points)
        for scan, inferred, t_read, t_dynamic in _inferred(flagged, processor, pool):
            res = processor.conclude(inferred)
            n_done = totals["scans"]
            if res.map_indices.size:
                totals["overlap"] += 1
            elif totals["overlap"] == 0 and n_done + 1 >= _OVERLAP_PATIENCE:
                raise NoOverlapError(
                    _no_overlap_message(processor, map_in, scan, n_done + 1, inputs.map_frame)
                )
            t1 = time.perf_counter()
            pause_point(f"detect:scan:{n_done}")  # the kill tests stop the run here
            writer.write_scan(scan, res.change, res.confidence, res.p_change)
            last_stamp = scan.stamp_ns
            if cfg.publish_every and (n_done + 1) % cfg.publish_every == 0:
                ch, pr = processor.map_change()
                writer.write_map(scan.stamp_ns, prior.points, ch, pr)
            timings = {"read": t_read, "dynamic": t_dynamic, **res.timings, "write": time.perf_counter() - t1}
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
            finite = int(np.count_nonzero(np.asarray(scan.valid, dtype=bool)))
            skipped_points["non_finite"] += scan.num_points - finite
            skipped_points["out_of_range"] += finite - res.num_valid
            if bar is not None:
                bar.update(task, advance=1, rate=totals["scans"] / max(clock.elapsed(), 1e-9))
        bad_pose = int(getattr(session, "skipped_bad_pose", 0))
        if totals["scans"] == 0:
            why = "no scans with poses to process"
            if bad_pose:
                why += (
                    f" ({bad_pose} skipped: their poses are not finite or lie more than "
                    f"{MAX_EXTENT / 1000:g} km from the map, origin {_xyz(map_in.origin)} in frame "
                    f"'{inputs.map_frame}'; are the poses in the map's frame?)"
                )
            raise InputError(f"{inputs.session}: {why}")
        if totals["overlap"] == 0:
            raise NoOverlapError(
                _no_overlap_message(processor, map_in, None, totals["scans"], inputs.map_frame)
            )
        t1 = time.perf_counter()
        change, p_removed = processor.map_change()
        writer.write_map(last_stamp, prior.points, change, p_removed)
        seconds = clock.elapsed()
        skipped = int(getattr(session, "skipped_no_pose", 0) or 0)
        pose_source = source.pose_source
        if aligner is not None:  # the aligned poses and how they were found
            pose_source = aligner.pose_source
            aligner.write_poses(writer.path / "poses_aligned.tum", origin=map_in.origin)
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
            local_origin=_origin_list(map_in.origin),
            skipped_map_points=dict(map_in.skipped),
            skipped_bad_pose=bad_pose,
            skipped_scan_points=skipped_points,
        )
        run_info: dict[str, Any] = {
            "method": cfg.method,
            "config": cfg.to_dict(),
            "inputs": inputs.to_dict(),
            "pose_source": pose_source,
            "skipped_no_pose": skipped,
            "skipped_bad_pose": bad_pose,
            "local_origin": summary.local_origin,
            "skipped_map_points": summary.skipped_map_points,
            "skipped_scan_points": skipped_points,
            "versions": versions(),
            "summary": summary.to_dict(),
        }
        run_info["alignment"] = source.alignment.record()
        run_info["workers"] = {"workers": 1} if pool is None else pool.stats.record()
        # scans the detector ran on, and scan points between keyframes that no keyframe point explained
        run_info["keyframes"] = {"keyframes": processor.keyframes, "uncovered_points": processor.uncovered}
        writer.set_config(run_info["config"] | {"inputs": run_info["inputs"], "pose_source": pose_source})
        inserted, grown_free = processor.map_growth(map_in.origin)
        run_info["map_insert"] = processor.insertion.record(inserted, grown_free)
        writer.write_map_files(prior, change, p_removed, inserted, grown_free)
        stage_total["write"] += time.perf_counter() - t1
        summary.stage_seconds["write"] = stage_total["write"]
        summary.seconds = clock.elapsed()
        run_info["summary"] = summary.to_dict()
        writer.write_run_json(run_info)
    return summary


def _inferred(flagged: Any, processor: FrameProcessor, pool: Any) -> Any:
    """(scan, inferred, read seconds, dynamic seconds) per flagged scan, in input order: inferred
    here, or by ``pool``'s workers at the anchors this processor advances to."""
    if pool is None:
        for scan, moving, t_read, t_dynamic in flagged:
            yield scan, processor.infer_scan(scan, moving), t_read, t_dynamic
        return

    def anchored() -> Any:
        for scan, moving, t_read, t_dynamic in flagged:
            yield scan, moving, t_read, t_dynamic, processor.anchors_for(scan)

    yield from pool.run(anchored())


def load_local_map(
    map_path: str | os.PathLike[str],
    map_frame: str,
    free_space: str | os.PathLike[str] | Literal[False] | None,
) -> tuple[_MapInput, FreeSpace | None, Path | None]:
    """The prior map as read and in the run's local frame, the free space the run gates with
    (:func:`~chamelion_cli.detect.evidence.resolve_free_space`, checked against the very bytes
    read) moved into that frame, and its file. What ``detect`` and ``tune`` run on."""
    map_in, digest = _load_map(map_path, map_frame)
    free, free_path = resolve_free_space(map_path, free_space, digest)
    if free is not None and not is_zero(map_in.origin):
        # the free space's keys count from its own origin: express it in the run's local frame
        free = dataclasses.replace(free, origin=tuple((np.asarray(free.origin) - map_in.origin).tolist()))
    return map_in, free, free_path


def _load_map(map_path: str | os.PathLike[str], map_frame: str) -> tuple[_MapInput, str]:
    """The map as read (float64 where the file's coordinates are) and in the run's local frame,
    and the SHA-256 of the bytes it was read from."""
    from chamelion_cli.io.pcd import read_pcd_hashed

    prior, header, digest = read_pcd_hashed(map_path, frame_id=map_frame, points_dtype=np.float64)
    wide = any(s > 4 for f, s in zip(header.fields, header.sizes, strict=True) if f in ("x", "y", "z"))
    p64 = prior.points
    finite = np.isfinite(p64).all(axis=1)
    if not finite.any():
        raise InputError(f"{map_path}: the prior map has no (finite) points")
    origin = choose_origin(p64)
    keep = within_extent(p64, origin)
    local = np.full(p64.shape, np.nan, dtype=np.float32)
    local[keep] = p64[keep] if is_zero(origin) else p64[keep] - origin
    skipped = {"non_finite": int(np.count_nonzero(~finite)), "far": int(np.count_nonzero(finite & ~keep))}
    if not wide:  # float32 coordinates: the outputs keep them as they were
        prior = dataclasses.replace(prior, points=p64.astype(np.float32))
    return _MapInput(prior, PriorMap(local, prior.fields, map_frame), origin, skipped), digest


def _local_initial_pose(initial_pose: str | None, origin: np.ndarray) -> np.ndarray | None:
    """``--initial-pose`` (map frame) as a pose in the run's local frame."""
    if initial_pose is None:
        return None
    from chamelion_cli.align.pipeline import parse_initial_pose

    seed: np.ndarray = np.asarray(parse_initial_pose(initial_pose), dtype=np.float64).copy()
    if not is_zero(origin):
        seed[:3, 3] -= origin
    return seed


def _origin_list(origin: np.ndarray) -> list[float]:
    return [float(v) for v in origin]


def _xyz(p: np.ndarray) -> str:
    return f"({p[0]:.1f}, {p[1]:.1f}, {p[2]:.1f})"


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


def _no_overlap_message(
    processor: FrameProcessor, map_in: _MapInput, scan: Scan | None, frames: int, map_frame: str
) -> str:
    idx = processor.index
    where = ""
    if scan is not None and scan.pose is not None:
        p = scan.pose[:3, 3] + map_in.origin  # in the input's frame, as the user knows it
        where = f" (sensor at {p[0]:.1f}, {p[1]:.1f}, {p[2]:.1f})"
    lo, hi = idx.bounds_min + map_in.origin, idx.bounds_max + map_in.origin
    return (
        f"no overlap: the first {frames} scans{where} see no prior-map point within max_range; the map "
        f"spans x {lo[0]:.1f}..{hi[0]:.1f}, y {lo[1]:.1f}..{hi[1]:.1f} in frame '{map_frame}' — is it the "
        "right map, in the same frame as the poses?"
    )
