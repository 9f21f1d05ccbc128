"""The loop body without I/O: crop, infer, decide and update, for scans with poses.

:class:`FrameProcessor` is what ``detect`` runs per scan, and what callers that bring their own
scans use (tests, notebooks, a ROS node). One frame is two calls: :meth:`FrameProcessor.infer`
runs the detector (and the fused visibility detector) on the cropped frame, and
:func:`~chamelion_cli.detect.decision.decide` turns those outputs into labels and map evidence;
:meth:`FrameProcessor.process` is both.

State across scans: where the map crop was taken and where the learned detector's map-side cache
is centred depend on the sensor positions seen so far, and the outputs depend (in the last bits)
on them. :meth:`FrameProcessor.advance` is that sequential rule alone, per scan in input order,
and returns the scan's :class:`Anchors`; a frame made with given anchors
(:meth:`FrameProcessor.infer_scan`) comes out the same on any processor of the same map and
config, in any order. That is what lets ``detect --workers`` infer scans on other processes
(:mod:`~chamelion_cli.detect.parallel`) and fold them in order here (:meth:`FrameProcessor.conclude`)
with labels identical to the single-process run.
"""

from __future__ import annotations

import dataclasses
import math
import time
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from chamelion_cli.detect.config import DetectConfig
from chamelion_cli.detect.decision import Decision, FrameOutputs, decide
from chamelion_cli.detect.detectors.base import DetectionOutput, Detector, FrameInput, get_detector
from chamelion_cli.detect.evidence import FUSE_METHOD, FreeSpaceLookup, fused_map_confidence
from chamelion_cli.detect.local_map import LocalMapIndex
from chamelion_cli.detect.map_insert import Inserted, InsertionMap
from chamelion_cli.detect.map_update import LogOddsMap
from chamelion_cli.errors import InputError, PoseError
from chamelion_cli.geometry.voxels import KeyRangeError
from chamelion_cli.mapping.free_space import FreeSpace
from chamelion_cli.types import Label, PriorMap, Scan

__all__ = [
    "Anchors",
    "FrameProcessor",
    "FrameResult",
    "Inferred",
    "detector_options",
    "map_change",
    "recommended_values",
]


def recommended_values(detector: Detector) -> Mapping[str, float]:
    """The decision values ``detector`` recommends (the learned model's checkpoint has them)."""
    recommend = getattr(detector, "recommended_thresholds", None)
    return recommend() if callable(recommend) else {}


def detector_options(detector: Detector, given: Mapping[str, Any]) -> dict[str, Any]:
    """The options to record for ``detector``: every option with its default when the detector
    keeps them in a dataclass attribute ``options``, else those given."""
    effective = getattr(detector, "options", None)
    if dataclasses.is_dataclass(effective) and not isinstance(effective, type):
        return dataclasses.asdict(effective)
    return dict(given)


def map_change(
    map_state: LogOddsMap, full_index: np.ndarray | None, num_points: int
) -> tuple[np.ndarray, np.ndarray]:
    """Per prior point: change code (0 kept, 2 removed) and P(removed), from the filter over the
    work map; ``full_index`` places work-map points in the prior map (None: they are the same),
    the others (non-finite) are kept at the prior."""
    removed = map_state.removed()
    change = np.where(removed, Label.NEGATIVE, Label.STATIC).astype(np.uint8)
    post = map_state.posterior()
    if full_index is None:
        return change, post
    full_change = np.zeros(num_points, dtype=np.uint8)
    full_post = np.full(num_points, np.float32(map_state.config.prior), dtype=np.float32)
    full_change[full_index] = change
    full_post[full_index] = post
    return full_change, full_post


@dataclass(frozen=True)
class Anchors:
    """Where one scan's frame is taken from (see the module docstring): the centre of the map
    crop, the main detector's anchor (its map-side cache centre; None for a detector without
    one), and whether the scan is a keyframe (``DetectConfig.keyframe_distance``)."""

    crop: np.ndarray
    detector: np.ndarray | None = None
    keyframe: bool = True  # the detector runs on this scan (else it takes the last keyframe's results)


@dataclass
class Inferred:
    """One scan after inference, before the decision: what :meth:`FrameProcessor.conclude` needs.

    ``map_indices`` index the work map (the prior without non-finite points); ``points_map``: the
    scan's points in the map frame (float64), which the free-space gate and the map's growth read;
    ``outputs`` carry no free-space lookup yet (``conclude`` adds it where the free space is).
    ``timings``: seconds of the ``crop`` and ``detect`` stages.
    """

    index: int
    pose: np.ndarray
    points_map: np.ndarray
    map_indices: np.ndarray
    num_valid: int
    outputs: FrameOutputs
    timings: dict[str, float]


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

    @property
    def num_dynamic(self) -> int:
        """Number of scan points on moving things (251)."""
        return int(np.count_nonzero(self.change == Label.HIGH_DYNAMIC))


class FrameProcessor:
    """Crop, infer, decide and update for scans with poses (see the module docstring).

    ``config``'s unset recommendable fields take the detector's recommended values, else the
    fallbacks (:meth:`DetectConfig.resolved`); :attr:`config` is the resolved one. ``free_space``:
    the mapping session's free space (None: no gate, see
    :func:`~chamelion_cli.detect.evidence.gate_unobserved`). ``fused``: run the fused visibility
    detector (None: when the config's fusion weights ask for it).
    """

    def __init__(
        self,
        prior_map: PriorMap,
        detector: Detector,
        config: DetectConfig,
        cell: float = 5.0,
        crop_slack: float = 1.5,
        free_space: FreeSpace | None = None,
        fused: bool | None = None,
        prepare: bool = True,
    ) -> None:
        config = config.resolved(recommended_values(detector))
        self.prior_map = prior_map
        self.detector = detector
        self.config = config
        self.free_space = free_space
        # Non-finite map points can never be observed: the detectors and the filter work on the
        # finite ones ("work map"); map_change() puts the results back in prior order (NaN points kept).
        finite = np.isfinite(prior_map.points).all(axis=1)
        self.full_index: np.ndarray | None = None
        work = prior_map
        if not finite.all():
            self.full_index = np.flatnonzero(finite)
            work = PriorMap(
                prior_map.points[finite],
                {k: np.asarray(v)[finite] for k, v in prior_map.fields.items()},
                prior_map.frame_id,
            )
        self.work_map = work
        self.index = LocalMapIndex(work.points, cell=cell)
        # The crop is reused while the sensor stays within crop_slack of where it was taken (taken
        # with radius and height window widened by the slack, so it always covers what is in range);
        # the detectors' own range tests decide what is observed, so a superset is harmless.
        self.crop_slack = float(crop_slack)
        self._crop_center: np.ndarray | None = None  # where the crop held in _crop was taken
        self._crop: tuple[np.ndarray, np.ndarray] | None = None
        self._anchors: Anchors | None = None  # the latest scan's, for advance()
        self._key_pose: tuple[np.ndarray, int] | None = None  # the last keyframe's pose and stamp
        self._key_tree: Any = None  # its judged points in the map frame (k-d tree), for coverage
        self._judged_last: tuple[Scan, tuple[np.ndarray, np.ndarray, np.ndarray]] | None = None
        self._keyframe: _Keyframe | None = None  # the last keyframe's results, to carry (conclude)
        self.keyframes = 0  # scans the detector ran on, and scan points that had no keyframe point
        self.uncovered = 0
        self.map_state = LogOddsMap(work.num_points, config.map_update())
        # The map's growth: confirmed positive changes, and what this session saw empty.
        self.insertion = InsertionMap(config.insert_config(), free_space)
        # The second detector of evidence fusion (none when off or when it is the main one).
        if fused is None:
            fused = bool(config.fuse_scan or config.fuse_map)
        self.fusion: Detector | None = None
        if fused and detector.name != FUSE_METHOD:
            self.fusion = get_detector(FUSE_METHOD)
        for det in (detector, self.fusion):
            if det is None or not prepare:
                continue
            try:
                det.prepare(work, config)
            except KeyRangeError:
                raise InputError(_too_wide(det, "the prior map's points", work.points)) from None

    def advance(self, pose: np.ndarray, stamp_ns: int = 0, points_map: np.ndarray | None = None) -> Anchors:
        """The anchors of the next scan, whose sensor pose is ``pose``; call once per scan, in input
        order (see the module docstring).

        The crop is re-centred once the sensor has moved more than ``crop_slack`` from where it was
        taken (taken with radius and height window widened by the slack, so it always covers what
        is in range); the detector moves its anchor by its own rule (``next_anchor``); a scan is a
        keyframe by :meth:`_is_keyframe` (``stamp_ns``: its time, ``points_map``: its judged points
        in the map frame, for the coverage rule).
        """
        position = np.asarray(pose, dtype=np.float64)[:3, 3]
        last = self._anchors
        crop = None if last is None else last.crop
        if crop is None or np.linalg.norm(position - crop) > self.crop_slack:
            crop = position.copy()
        step = getattr(self.detector, "next_anchor", None)
        anchor = step(None if last is None else last.detector, position) if callable(step) else None
        keyframe = self._is_keyframe(np.asarray(pose, dtype=np.float64), int(stamp_ns), points_map)
        self._anchors = Anchors(crop, anchor, keyframe)
        return self._anchors

    def _is_keyframe(self, pose: np.ndarray, stamp_ns: int, points_map: np.ndarray | None) -> bool:
        """Whether the detector runs on the scan at ``pose``: always without keyframes, else once
        the sensor has moved ``keyframe_distance``, turned ``keyframe_angle`` or
        ``keyframe_interval`` has passed since the last keyframe (the first scan is one), or
        fewer than ``keyframe_coverage`` of the scan's ``points_map`` lie within ``keyframe_reach`` of
        the keyframe's (what the keyframe's results could be carried to)."""
        cfg = self.config
        if cfg.keyframe_distance <= 0:
            return True
        key = self._key_pose
        world = None if points_map is None else np.ascontiguousarray(points_map, dtype=np.float32)
        if key is not None and world is not None and cfg.keyframe_coverage > 0 and self._key_tree is not None:
            dist, _ = self._key_tree.query(world, k=1, distance_upper_bound=cfg.keyframe_reach)
            covered = float(np.mean(np.isfinite(dist))) if len(world) else 1.0
            if covered < cfg.keyframe_coverage:
                key = None
        if key is not None:
            moved = float(np.linalg.norm(pose[:3, 3] - key[0][:3, 3]))
            cos = (float(np.trace(key[0][:3, :3].T @ pose[:3, :3])) - 1.0) / 2.0
            turned = math.degrees(math.acos(min(1.0, max(-1.0, cos))))
            waited = (stamp_ns - key[1]) * 1e-9
            if (
                moved < cfg.keyframe_distance
                and (cfg.keyframe_angle <= 0 or turned < cfg.keyframe_angle)
                and (cfg.keyframe_interval <= 0 or abs(waited) < cfg.keyframe_interval)
            ):
                return False
        self._key_pose = (pose.copy(), stamp_ns)
        if world is not None and len(world):
            from pykdtree.kdtree import KDTree

            self._key_tree = KDTree(world)
        return True

    def anchors_for(self, scan: Scan) -> Anchors:
        """:meth:`advance` for ``scan``, whose pose is checked first (PoseError as make_frame's)."""
        pose = _checked_pose(scan)
        points = None
        if self.config.keyframe_distance > 0 and self.config.keyframe_coverage > 0:
            judged = self._judged(scan, pose)
            self._judged_last = (scan, judged)  # for make_frame
            points = judged[2][judged[1]]
        return self.advance(pose, scan.stamp_ns, points)

    def _judged(self, scan: Scan, pose: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The scan's points (float32), which of them are judged (valid, within the range bounds),
        and all of them in the map frame (float64). With keyframes :meth:`anchors_for` needs them
        first: it leaves them for the :meth:`make_frame` of the same scan, which takes them."""
        kept, self._judged_last = self._judged_last, None
        if kept is not None and kept[0] is scan:
            return kept[1]
        cfg = self.config
        pts = np.asarray(scan.points, dtype=np.float32)
        valid = np.asarray(scan.valid, dtype=bool).copy()
        with np.errstate(invalid="ignore"):
            far = np.nan_to_num(pts.astype(np.float64), nan=np.inf, posinf=np.inf, neginf=np.inf)
            rng = np.linalg.norm(far, axis=1)  # inf for NaN and inf points: out of range, no overflow
            valid &= (rng >= cfg.min_range) & (rng <= cfg.max_range)
        p64 = np.nan_to_num(pts.astype(np.float64), posinf=0.0, neginf=0.0)  # not judged; no overflow below
        points_map = np.empty_like(p64)
        # Explicit columns, not geometry.transforms.transform_points: BLAS threads on tiny matmuls
        # thrash a loaded machine, and the matmul rounds differently in the last bit, which the
        # labels of points on a voxel or cell boundary would see.
        for i in range(3):
            points_map[:, i] = (
                p64[:, 0] * pose[i, 0] + p64[:, 1] * pose[i, 1] + p64[:, 2] * pose[i, 2] + pose[i, 3]
            )
        return pts, valid, points_map

    def _local_crop(self, center: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The map crop taken at ``center`` (the last one is kept while the centre stays)."""
        cfg, slack = self.config, self.crop_slack
        if self._crop is None or self._crop_center is None or not np.array_equal(center, self._crop_center):
            self._crop = self.index.crop_points(
                center, cfg.max_range + slack, cfg.crop_z_min - slack, cfg.crop_z_max + slack
            )
            self._crop_center = np.array(center, dtype=np.float64)
        return self._crop

    def make_frame(self, scan: Scan, anchors: Anchors | None = None) -> FrameInput:
        """The detector's view of one scan: judged points and the local map crop taken at
        ``anchors`` (None: this processor's next, :meth:`advance`)."""
        pose = _checked_pose(scan)
        pts, valid, points_map = self._judged(scan, pose)
        if anchors is None:
            anchors = self.advance(pose, scan.stamp_ns)
        idx, map_points = self._local_crop(anchors.crop)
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
            anchor=anchors.detector,
        )

    def infer(
        self,
        frame: FrameInput,
        dynamic: np.ndarray | None = None,
        *,
        free_space_lookup: bool = True,
        main: bool = True,
    ) -> FrameOutputs:
        """The detector's outputs on ``frame``, with the fused detector's evidence (its map
        confidence limited to ``fuse_map_range``) and the frame's free-space lookup. ``dynamic``:
        the scan points on moving things (:mod:`~chamelion_cli.detect.dynamic`), which the
        decision labels 251; the map points near them get no evidence (a walker in front of a
        map point, or at its place, says nothing about whether the map point is still there).
        ``free_space_lookup=False``: the outputs get no free-space lookup (:meth:`conclude` adds
        it; a lookup holds the whole free space). ``main=False``: only the fused detector runs (a
        scan between keyframes; ``output`` is None until :meth:`conclude` carries the keyframe's
        over)."""
        try:
            out = self.detector.detect(frame).check(frame) if main else None
            fused = None if self.fusion is None else self.fusion.detect(frame).check(frame)
        except KeyRangeError:
            what = f"scan {frame.index}'s points"
            raise InputError(_too_wide(self.detector, what, frame.points_map[frame.valid])) from None
        near = None
        if dynamic is not None and dynamic.any():
            near = self._near_dynamic(frame, dynamic)
            for o in (out, fused):
                if o is not None and near.any():
                    o.map_confidence = np.where(near, np.float32(0.0), o.map_confidence).astype(np.float32)
        else:
            dynamic = None
        if fused is not None:
            fused.map_confidence = fused_map_confidence(
                fused.map_confidence, frame.map_points, frame.pose[:3, 3], self.config.fuse_map_range
            )
        return FrameOutputs(
            valid=frame.valid,
            map_indices=frame.map_indices,
            output=out,
            fused=fused,
            fused_reach=self.config.fuse_map_range,
            free_space=None
            if self.free_space is None or not free_space_lookup
            else FreeSpaceLookup(self.free_space, frame.points_map),
            dynamic=dynamic,
            near_dynamic=near,
        )

    def _near_dynamic(self, frame: FrameInput, dynamic: np.ndarray) -> np.ndarray:
        """Per map point of the crop: whether a moving scan point lies within ``dynamic_reach``."""
        from chamelion_cli.geometry.neighbors import NearestNeighbors

        reach = self.config.dynamic_reach
        moving = frame.points_map[dynamic & frame.valid]
        if len(moving) == 0 or frame.num_map_points == 0:
            return np.zeros(frame.num_map_points, dtype=bool)
        dist, _ = NearestNeighbors(moving).query(frame.map_points.astype(np.float64), k=1, max_distance=reach)
        return np.asarray(dist).reshape(-1) <= reach

    def decide(self, outputs: FrameOutputs) -> Decision:
        """:func:`~chamelion_cli.detect.decision.decide` with this processor's config and filter."""
        return decide(outputs, self.config, self.map_state)

    def process(self, scan: Scan, dynamic: np.ndarray | None = None) -> FrameResult:
        """Crop, infer, decide and update for one scan; ``dynamic``: its points on moving things
        (251, not judged, no map evidence)."""
        return self.conclude(self.infer_scan(scan, dynamic))

    def infer_scan(
        self, scan: Scan, dynamic: np.ndarray | None = None, anchors: Anchors | None = None
    ) -> Inferred:
        """The inference half of :meth:`process`: crop and detect one scan at ``anchors`` (None:
        this processor's next, :meth:`advance`). Changes nothing the decision reads, so it may run
        on another processor of the same map and config (see the module docstring)."""
        t0 = time.perf_counter()
        if anchors is None:
            anchors = self.anchors_for(scan)
        frame = self.make_frame(scan, anchors)
        t1 = time.perf_counter()
        outputs = self.infer(frame, dynamic, free_space_lookup=False, main=anchors.keyframe)
        t2 = time.perf_counter()
        return Inferred(
            index=frame.index,
            pose=frame.pose,
            points_map=frame.points_map,
            map_indices=frame.map_indices,
            num_valid=int(np.count_nonzero(frame.valid)),
            outputs=outputs,
            timings={"crop": t1 - t0, "detect": t2 - t1},
        )

    def conclude(self, inferred: Inferred) -> FrameResult:
        """The decision half of :meth:`process`: decide one inferred scan and fold it into the map
        (the log-odds filter and the map's growth). Scans must come in input order."""
        outputs = inferred.outputs
        t0 = time.perf_counter()
        if outputs.output is None:  # between keyframes: the last keyframe's results, carried over
            outputs = dataclasses.replace(outputs, output=self._carry(inferred))
        else:
            self.keyframes += 1
            if self.config.keyframe_distance > 0:
                self._keyframe = _Keyframe.of(inferred, outputs.output, len(self.work_map.points))
        inferred.timings["detect"] += time.perf_counter() - t0
        if outputs.free_space is None and self.free_space is not None:
            outputs = dataclasses.replace(
                outputs, free_space=FreeSpaceLookup(self.free_space, inferred.points_map)
            )
        decision = self.decide(outputs)
        t4 = time.perf_counter()
        # the final labels (251 included) go in: only the positive-change ones can grow the map
        self.insertion.fold(inferred.pose[:3, 3], inferred.points_map, decision.change)
        decision.seconds["update"] += time.perf_counter() - t4
        idx = inferred.map_indices
        return FrameResult(
            change=decision.change,
            p_change=decision.p_change,
            confidence=decision.confidence,
            map_indices=idx if self.full_index is None else self.full_index[idx],
            output=_given(outputs.output),
            num_valid=inferred.num_valid,
            num_observed=decision.num_observed,
            num_unseen=decision.num_unseen,
            timings={**inferred.timings, **decision.seconds},
        )

    def _carry(self, inferred: Inferred) -> DetectionOutput:
        """The last keyframe's results on a scan between keyframes: per valid scan point its
        nearest keyframe point's (within ``keyframe_reach``; none: not new), per map point of the
        crop the keyframe's evidence on it (none where the keyframe did not judge it, or a moving
        thing is near it now)."""
        outputs = inferred.outputs
        n, k = len(outputs.valid), len(inferred.map_indices)
        key = self._keyframe
        p_change = np.zeros(n, np.float32)
        confidence = np.ones(n, np.float32)
        p_removed = np.zeros(k, np.float32)
        map_conf = np.zeros(k, np.float32)
        if key is None:  # cannot happen: the first scan is a keyframe
            return DetectionOutput(p_change, confidence, p_removed, map_conf)
        valid = np.flatnonzero(outputs.valid)
        if len(valid) and key.tree is not None:
            reach = self.config.keyframe_reach
            query = inferred.points_map[valid].astype(np.float32)
            dist, idx = key.tree.query(query, k=1, distance_upper_bound=reach)
            hit = np.isfinite(dist) & (dist <= reach)
            p_change[valid[hit]] = key.p_change[idx[hit]]
            confidence[valid[hit]] = key.confidence[idx[hit]]
            # What the keyframe did not see stays "not new" until the next keyframe. Handing those
            # points to this scan's own ray evidence instead (the fused visibility detector) was
            # measured worse: quickstart scan IoU_PC 0.641 against 0.730 at 1 m keyframes.
            self.uncovered += int(np.count_nonzero(~hit))
        p_removed[:] = key.p_removed[inferred.map_indices]
        map_conf[:] = key.map_confidence[inferred.map_indices]
        if outputs.near_dynamic is not None:
            map_conf[outputs.near_dynamic] = 0.0
        return DetectionOutput(p_change, confidence, p_removed, map_conf)

    def map_growth(self, origin: np.ndarray) -> tuple[Inserted, FreeSpace | None]:
        """The inserted points and the updated map's free space (None where the run had no free
        space), both moved back into the map frame by the run's local ``origin``."""
        grown = self.insertion.inserted()
        shift = np.asarray(origin, dtype=np.float64)
        inserted = Inserted(grown.points + shift, grown.observations)
        if self.free_space is None:
            return inserted, None
        free = self.insertion.free_space(self.free_space)
        o = np.asarray(free.origin, dtype=np.float64) + shift
        back = (float(o[0]), float(o[1]), float(o[2]))
        return inserted, dataclasses.replace(free, origin=back)

    def map_change(self) -> tuple[np.ndarray, np.ndarray]:
        """Per prior point: change code (0 kept, 2 removed) and P(removed)."""
        return map_change(self.map_state, self.full_index, self.prior_map.num_points)


@dataclass
class _Keyframe:
    """What a keyframe leaves for the scans after it: its valid points in the map frame (a k-d
    tree) with their results, and its evidence per work-map point (confidence 0 where it had none)."""

    tree: Any
    p_change: np.ndarray
    confidence: np.ndarray
    p_removed: np.ndarray
    map_confidence: np.ndarray

    @classmethod
    def of(cls, inferred: Inferred, output: DetectionOutput, num_map_points: int) -> _Keyframe:
        from pykdtree.kdtree import KDTree

        valid = np.flatnonzero(inferred.outputs.valid)
        pts = np.ascontiguousarray(inferred.points_map[valid], dtype=np.float32)
        p_removed = np.zeros(num_map_points, np.float32)
        map_conf = np.zeros(num_map_points, np.float32)
        p_removed[inferred.map_indices] = output.p_removed
        map_conf[inferred.map_indices] = output.map_confidence
        return cls(
            KDTree(pts) if len(pts) else None,
            np.asarray(output.p_change, np.float32)[valid],
            np.asarray(output.confidence, np.float32)[valid],
            p_removed,
            map_conf,
        )


def _given(output: DetectionOutput | None) -> DetectionOutput:
    if output is None:
        raise AssertionError("conclude carries every scan's output")
    return output


def _checked_pose(scan: Scan) -> np.ndarray:
    """The scan's pose as float64; raises PoseError when it has none or one that is not finite."""
    if scan.pose is None:
        raise PoseError(f"scan {scan.index} has no pose")
    pose = np.asarray(scan.pose, dtype=np.float64)
    if not np.isfinite(pose).all():
        raise PoseError(f"scan {scan.index} (stamp {scan.stamp_ns}) has a pose that is not finite")
    return pose


def _too_wide(detector: Detector, what: str, points: np.ndarray) -> str:
    """Why a detector could not pack the voxel keys of ``points`` (one line)."""
    reach = float(np.max(np.abs(points))) if len(points) else 0.0
    return (
        f"{what} reach {reach:,.0f} m from the origin, beyond the voxel keys of the {detector.name} "
        "detector (21 bits per axis): choose a coarser voxel option (--opt) or crop the map"
    )
