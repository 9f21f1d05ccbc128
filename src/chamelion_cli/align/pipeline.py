"""Localize a later session in the prior map: odometry, initial alignment, per-scan refinement.

The flow, streaming over the scans (only the first ``submap_scans`` are held at once):

1. Odometry for every scan: the session's own poses when it has them (their increments are
   trusted, their frame is not), else KISS-ICP scan-to-map odometry.
2. Initial alignment of the first scans, merged into a submap with the odometry: from the user's
   ``initial_pose``, else from the session's first pose, refined coarse-to-fine by ICP against the
   map; when that does not fit (poses missing or in another frame), global registration (FPFH +
   RANSAC) proposes candidates, each refined and validated. Validation counts structure points
   (walls, objects) that land on the map, because ground fits almost anywhere.
3. Per scan: seed = previous aligned pose x odometry increment; robust point-to-plane ICP against
   the map; the result is rejected (the seed kept, the fallback counted) when fitness is low, the
   RMSE high, or the correction jumps. While the fit holds, ICP runs to convergence on every
   ``refine_every``-th scan only; the scans between carry the correction along the odometry and
   take one Gauss-Newton step from there (``AlignConfig.refine_every``).
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass, field
from typing import TYPE_CHECKING

import numpy as np

from chamelion_cli.align.cloud import MapIndex, cap_points, estimate_normals, range_filter, subsample
from chamelion_cli.align.icp import COARSE_SCHEDULE, FINE_SCHEDULE, IcpStage, evaluate, icp
from chamelion_cli.errors import AlignmentError
from chamelion_cli.geometry.transforms import invert, matrix_from_xyz_rpy, rotation_angle_deg
from chamelion_cli.types import PriorMap, Scan

if TYPE_CHECKING:
    from chamelion_cli.align.odometry import Odometry

__all__ = [
    "AlignConfig",
    "AlignmentResult",
    "InitialAlignment",
    "ScanAlignment",
    "SessionAligner",
    "align_session",
    "parse_initial_pose",
    "poses_fit_map",
]


@dataclass
class AlignConfig:
    """Parameters of the alignment (lengths in metres, angles in degrees)."""

    min_range: float = 0.5
    max_range: float = 80.0
    scan_voxel: float = 0.3  # source subsampling for per-scan ICP
    max_source_points: int = 4000  # then at most this many (bounds the ICP cost per scan)
    map_voxel: float = 0.3  # the map index resolution (normals from 12 neighbours at this spacing)
    submap_scans: int = 10  # scans merged for the initial alignment
    submap_voxel: float = 0.2
    max_submap_points: int = 10000
    global_voxel: float = 0.5  # FPFH / RANSAC resolution
    global_tries: int = 2
    use_global: bool = True  # allow global registration when no seed fits
    fitness_distance: float = 0.3
    min_fitness: float = 0.3  # per scan: inlier fraction below this -> fallback
    max_rmse: float = 0.12  # per scan: point-to-plane RMSE above this -> fallback
    max_jump_m: float = 0.5  # per scan: correction of the seed larger than this -> fallback
    max_jump_deg: float = 3.0
    min_initial_fitness: float = 0.4  # submap: structure points within fitness_distance
    accept_initial_fitness: float = 0.75  # a global candidate this good ends the search
    odometry: str = "auto"  # auto | session | kiss-icp | open3d-gicp
    # Refine schedule (after the first submap_scans): ICP to convergence every refine_every-th scan
    # while the fit holds; the scans between start from the seed (the last correction carried along
    # the odometry) and take carry_steps Gauss-Newton steps. The fit holds while a refinement moves
    # its seed by at most the fit check's tolerance below (fit_max_m / fit_max_deg: the carried
    # poses were that close), and a carried scan is refined after all when its RMSE exceeds
    # carry_rmse_gain x the last refinement's (an odometry jump) or its step would jump; after a
    # refinement that does not hold, every scan is refined until one holds again. Chosen on the
    # tuning seeds 201-208 (docs/benchmarks.md, "Alignment"): k = 4 keeps the poses of every-scan
    # ICP to 0.05 cm (median, p90) and saves 40 % of the alignment's CPU; 8 saves 5 % more.
    refine_every: int = 4
    carry_steps: int = 1  # Gauss-Newton steps of a carried scan's pose (0: carried as is)
    carry_rmse_gain: float = 1.3
    # detect's fit check (align/fit.py): the first scans at the session's poses. Five scans at
    # 10 Hz cover half a second of travel, enough surfaces for ICP to pin all six degrees of
    # freedom. The tolerance is half the accuracy change detection needs (5 cm / 0.5 degrees, a
    # 9 cm shift of a point 10 m away): poses off by less keep to it with the per-scan jitter on
    # top; ICP's own residual at true poses is far below it (docs/benchmarks.md).
    fit_scans: int = 5
    fit_max_m: float = 0.025
    fit_max_deg: float = 0.25


@dataclass
class ScanAlignment:
    """The outcome for one scan: aligned pose (sensor -> map) and how it was obtained."""

    index: int
    stamp_ns: int
    pose: np.ndarray
    fitness: float
    rmse: float
    correction_m: float  # translation of the ICP correction applied to the odometry seed
    correction_deg: float  # rotation of that correction
    fallback: bool  # True: the registration was rejected and the odometry seed kept
    reason: str = ""  # why it fell back
    seconds: float = 0.0
    refined: bool = True  # False: carried (seed pose checked against the map, no ICP)


@dataclass
class InitialAlignment:
    """How the session was placed in the map."""

    method: str  # initial-pose | session-poses | global
    pose: np.ndarray  # first scan's pose in the map
    fitness: float  # structure fitness of the submap
    candidates_tried: int
    seconds: float


@dataclass
class AlignmentResult:
    """Aligned poses and per-scan diagnostics for a whole session."""

    indices: np.ndarray  # (N,) scan indices
    stamps_ns: np.ndarray  # (N,) int64
    poses: np.ndarray  # (N, 4, 4) sensor -> map
    fitness: np.ndarray  # (N,)
    rmse: np.ndarray  # (N,)
    corrections: np.ndarray  # (N, 2): metres, degrees
    fallback_mask: np.ndarray  # (N,) bool
    initial: InitialAlignment
    odometry: str
    seconds: float
    reasons: list[str] = field(default_factory=list)
    seconds_per_scan: np.ndarray = field(default_factory=lambda: np.zeros(0))
    refined_mask: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=bool))  # (N,) ICP ran

    @property
    def refined(self) -> int:
        """Number of scans registered by ICP (the others carried the correction along the odometry)."""
        return int(self.refined_mask.sum())

    @property
    def fallbacks(self) -> int:
        """Number of scans whose registration was rejected (odometry pose kept)."""
        return int(self.fallback_mask.sum())

    def __len__(self) -> int:
        return len(self.indices)

    def pose_by_stamp(self) -> dict[int, np.ndarray]:
        """Map stamp (ns) -> aligned pose."""
        return {int(s): p for s, p in zip(self.stamps_ns, self.poses, strict=True)}


def parse_initial_pose(text: str) -> np.ndarray:
    """A 4x4 pose from ``x,y,z,yaw`` (yaw in degrees) or ``x,y,z,roll,pitch,yaw`` (degrees)."""
    from chamelion_cli.errors import InputError

    try:
        values = [float(v) for v in text.replace(" ", "").split(",") if v != ""]
    except ValueError:
        values = []
    if len(values) not in (4, 6) or not all(math.isfinite(v) for v in values):
        raise InputError(f"--initial-pose takes x,y,z,yaw (degrees) or x,y,z,roll,pitch,yaw; got {text!r}")
    x, y, z = values[:3]
    roll, pitch, yaw = (0.0, 0.0, values[3]) if len(values) == 4 else values[3:]
    return matrix_from_xyz_rpy(x, y, z, math.radians(roll), math.radians(pitch), math.radians(yaw))


def _as_index(prior_map: PriorMap | MapIndex | np.ndarray, config: AlignConfig) -> MapIndex:
    if isinstance(prior_map, MapIndex):
        return prior_map
    points = prior_map.points if isinstance(prior_map, PriorMap) else np.asarray(prior_map)
    return MapIndex(points, voxel=config.map_voxel)


def _structure_fitness(points: np.ndarray, structure: np.ndarray, index: MapIndex, pose, dist) -> float:
    """Fraction of structure points (or of all points, when there are too few) near the map."""
    q = points @ pose[:3, :3].T + pose[:3, 3]
    use = q[structure] if int(structure.sum()) >= 50 else q
    return index.overlap(use, dist)


def poses_fit_map(
    scans: Iterable[Scan],
    prior_map: PriorMap | MapIndex,
    config: AlignConfig | None = None,
    max_scans: int = 5,
) -> float:
    """Structure fitness of the first scans placed at their own poses (0 when a pose is missing).

    The fraction of wall / object points (or of all points, when there are few) that land
    within ``fitness_distance`` of the map. Tells whether a session's poses are in the map frame:
    below ``AlignConfig.min_initial_fitness`` they are not (or the session misses the map).
    """
    cfg = config or AlignConfig()
    index = _as_index(prior_map, cfg)
    parts = []
    for k, scan in enumerate(scans):
        if k >= max_scans:
            break
        if scan.pose is None:
            return 0.0
        pts = subsample(range_filter(scan.points, scan.valid, cfg.min_range, cfg.max_range), cfg.submap_voxel)
        parts.append(pts @ scan.pose[:3, :3].T + scan.pose[:3, 3])
    if not parts:
        return 0.0
    merged = cap_points(subsample(np.concatenate(parts), cfg.submap_voxel), cfg.max_submap_points)
    if len(merged) < 20:
        return 0.0
    structure = np.abs(estimate_normals(merged, k=12)[:, 2]) < 0.7
    return _structure_fitness(merged, structure, index, np.eye(4), cfg.fitness_distance)


class SessionAligner:
    """Streaming alignment of a session against one prior map (see the module docstring)."""

    def __init__(
        self,
        prior_map: PriorMap | MapIndex | np.ndarray,
        initial_pose: np.ndarray | None = None,
        config: AlignConfig | None = None,
    ) -> None:
        self.config = config or AlignConfig()
        self.index = _as_index(prior_map, self.config)
        self.initial_pose = None if initial_pose is None else np.asarray(initial_pose, dtype=np.float64)
        self.initial: InitialAlignment | None = None
        self.odometry_name = ""
        self._odometry: Odometry | None = None
        self._prev_odom: np.ndarray | None = None
        self._prev_pose: np.ndarray | None = None
        self._read_odom: list[np.ndarray] = []  # odometry of the last two scans read
        self._since_refined = 0  # scans carried since the last refinement
        self._holds = False  # the last refinement held (see AlignConfig.refine_every)
        self._refined_rmse = float("inf")  # RMSE of the last accepted refinement

    # -- odometry ---------------------------------------------------------------------------
    def _choose_odometry(self, first: Scan) -> None:
        mode = self.config.odometry
        if mode == "auto":
            mode = "session" if first.pose is not None else "kiss-icp"
        if mode == "session" and first.pose is None:
            raise AlignmentError("odometry 'session' was asked for but the session has no poses")
        if mode != "session":
            from chamelion_cli.align.odometry import make_odometry

            kwargs = {"min_range": self.config.min_range, "max_range": self.config.max_range}
            self._odometry = make_odometry(mode, **kwargs) if mode == "kiss-icp" else make_odometry(mode)
        self.odometry_name = mode

    def _odom(self, scan: Scan, points: np.ndarray) -> np.ndarray:
        if self._odometry is not None:
            odom = self._odometry.update(points)
        elif scan.pose is not None:
            odom = np.asarray(scan.pose, dtype=np.float64)
        elif len(self._read_odom) == 2:
            # A scan without a pose in a session that has them: constant-velocity prediction.
            a, b = self._read_odom
            odom = b @ (invert(a) @ b)
        else:
            odom = self._read_odom[-1].copy()
        self._read_odom = [*self._read_odom[-1:], odom]
        return odom

    # -- initial alignment --------------------------------------------------------------------
    def _initialize(self, first: list[tuple[Scan, np.ndarray, np.ndarray]]) -> np.ndarray:
        cfg = self.config
        t0 = time.perf_counter()
        odom0_inv = invert(first[0][2])
        parts = []
        for _scan, pts, odom in first:
            rel = odom0_inv @ odom
            sub = subsample(pts, cfg.submap_voxel)
            parts.append(sub @ rel[:3, :3].T + rel[:3, 3])
        submap = cap_points(subsample(np.concatenate(parts), cfg.submap_voxel), cfg.max_submap_points)
        if len(submap) < 50:
            raise AlignmentError(
                f"the first {len(first)} scans hold only {len(submap)} usable points; "
                "cannot align the session"
            )
        structure = np.abs(estimate_normals(submap, k=12)[:, 2]) < 0.7

        seeds: list[tuple[str, np.ndarray]] = []
        if self.initial_pose is not None:
            seeds.append(("initial-pose", self.initial_pose))
        elif self.odometry_name == "session":
            seeds.append(("session-poses", first[0][2]))
        best = ("", np.eye(4), -1.0)
        tried = 0
        for method, seed in seeds:
            tried += 1
            res = icp(submap, self.index, seed, COARSE_SCHEDULE, cfg.fitness_distance)
            fit = _structure_fitness(submap, structure, self.index, res.transform, cfg.fitness_distance)
            if fit > best[2]:
                best = (method, res.transform, fit)
        if best[2] < cfg.min_initial_fitness and cfg.use_global and self.initial_pose is None:
            from chamelion_cli.align.global_reg import fpfh_ransac

            for cand in fpfh_ransac(submap, self.index.points, cfg.global_voxel, tries=cfg.global_tries):
                tried += 1
                res = icp(submap, self.index, cand.transform, COARSE_SCHEDULE, cfg.fitness_distance)
                fit = _structure_fitness(submap, structure, self.index, res.transform, cfg.fitness_distance)
                if fit > best[2]:
                    best = ("global", res.transform, fit)
                if fit >= cfg.accept_initial_fitness:
                    break
        method, pose, fit = best
        if fit < cfg.min_initial_fitness:
            if self.initial_pose is not None:
                hint = "check the --initial-pose value (x,y,z,yaw of the first scan in the map frame)"
            else:
                hint = (
                    "the session may not overlap the map; if it does, give the first scan's pose in the "
                    "map frame with --initial-pose x,y,z,yaw"
                )
            raise AlignmentError(
                f"could not localize the session in the prior map (best fit: {fit:.0%} of structure points "
                f"within {cfg.fitness_distance} m, need {cfg.min_initial_fitness:.0%}); {hint}"
            )
        self.initial = InitialAlignment(method, pose, fit, tried, time.perf_counter() - t0)
        return pose

    # -- per scan -----------------------------------------------------------------------------
    def _source(self, scan: Scan, points: np.ndarray) -> np.ndarray:
        cfg = self.config
        return cap_points(subsample(points, cfg.scan_voxel), cfg.max_source_points, seed=scan.index)

    def _step(self, scan: Scan, points: np.ndarray, odom: np.ndarray) -> ScanAlignment:
        """A scan after the initial burst: carried while the fit holds and the schedule allows, else
        refined (see ``AlignConfig.refine_every``)."""
        cfg = self.config
        if self._holds and self._since_refined + 1 < cfg.refine_every:
            carried = self._carry(scan, points, odom)
            if carried is not None:
                return carried
        return self._refine(scan, points, odom, None)

    def _carry(self, scan: Scan, points: np.ndarray, odom: np.ndarray) -> ScanAlignment | None:
        """The seed pose checked against the map; None when it no longer fits (refine instead)."""
        cfg = self.config
        t0 = time.perf_counter()
        assert self._prev_pose is not None and self._prev_odom is not None  # set by the scan before
        seed = self._prev_pose @ (invert(self._prev_odom) @ odom)
        src = self._source(scan, points)
        pose = seed
        if cfg.carry_steps > 0:
            stage = FINE_SCHEDULE[0]
            short = (IcpStage(stage.max_distance, stage.kernel, cfg.carry_steps),)
            res = icp(src, self.index, seed, short, cfg.fitness_distance)
            pose, fitness, rmse = res.transform, res.fitness, res.rmse
        else:
            fitness, rmse = evaluate(src, self.index, seed, cfg.fitness_distance)
        if len(src) < 30 or fitness < cfg.min_fitness or rmse > cfg.carry_rmse_gain * self._refined_rmse:
            return None
        corr = invert(seed) @ pose
        corr_m, corr_deg = float(np.linalg.norm(corr[:3, 3])), rotation_angle_deg(corr)
        if corr_m > cfg.max_jump_m or corr_deg > cfg.max_jump_deg:
            return None
        self._since_refined += 1
        self._prev_pose, self._prev_odom = pose, odom
        return ScanAlignment(
            index=scan.index,
            stamp_ns=int(scan.stamp_ns),
            pose=pose,
            fitness=fitness,
            rmse=rmse,
            correction_m=corr_m,
            correction_deg=corr_deg,
            fallback=False,
            seconds=time.perf_counter() - t0,
            refined=False,
        )

    def _refine(
        self, scan: Scan, points: np.ndarray, odom: np.ndarray, seed: np.ndarray | None
    ) -> ScanAlignment:
        cfg = self.config
        t0 = time.perf_counter()
        if seed is None:
            assert self._prev_pose is not None and self._prev_odom is not None  # set by the scan before
            seed = self._prev_pose @ (invert(self._prev_odom) @ odom)
        src = self._source(scan, points)
        res = icp(src, self.index, seed, FINE_SCHEDULE, cfg.fitness_distance)
        corr = invert(seed) @ res.transform
        corr_m = float(np.linalg.norm(corr[:3, 3]))
        corr_deg = rotation_angle_deg(corr)
        reason = ""
        if len(src) < 30 or res.fitness < cfg.min_fitness:
            reason = f"fitness {res.fitness:.2f} < {cfg.min_fitness}"
        elif res.rmse > cfg.max_rmse:
            reason = f"rmse {res.rmse:.3f} m > {cfg.max_rmse}"
        elif corr_m > cfg.max_jump_m or corr_deg > cfg.max_jump_deg:
            reason = f"jump {corr_m:.2f} m / {corr_deg:.2f} deg"
        pose = seed if reason else res.transform
        self._prev_pose = pose
        self._prev_odom = odom
        self._since_refined = 0
        self._holds = not reason and corr_m <= cfg.fit_max_m and corr_deg <= cfg.fit_max_deg
        if not reason:
            self._refined_rmse = res.rmse
        return ScanAlignment(
            index=scan.index,
            stamp_ns=int(scan.stamp_ns),
            pose=pose,
            fitness=res.fitness,
            rmse=res.rmse,
            correction_m=corr_m,
            correction_deg=corr_deg,
            fallback=bool(reason),
            reason=reason,
            seconds=time.perf_counter() - t0,
        )

    def align(self, scans: Iterable[Scan]) -> Iterator[ScanAlignment]:
        """Yield one :class:`ScanAlignment` per scan, in order (streaming)."""
        for _scan, row in self.align_scans(scans):
            yield row

    def align_scans(self, scans: Iterable[Scan]) -> Iterator[tuple[Scan, ScanAlignment]]:
        """Yield ``(scan, alignment)`` per scan, in order; the first ``submap_scans`` come in a burst."""
        cfg = self.config
        buffered: list[tuple[Scan, np.ndarray, np.ndarray]] = []
        times: list[float] = []
        started = False
        for scan in scans:
            t0 = time.perf_counter()
            if self.odometry_name == "":
                self._choose_odometry(scan)
            points = range_filter(scan.points, scan.valid, cfg.min_range, cfg.max_range)
            odom = self._odom(scan, points)
            if not started:
                buffered.append((scan, points, odom))
                times.append(time.perf_counter() - t0)
                if len(buffered) < cfg.submap_scans:
                    continue
                yield from self._flush(buffered, times)
                buffered, started = [], True
                continue
            out = self._step(scan, points, odom)
            out.seconds = time.perf_counter() - t0
            yield scan, out
        if not started and buffered:
            yield from self._flush(buffered, times)
        if not started and not buffered:
            raise AlignmentError("the session has no scans to align")

    def _flush(self, buffered, times) -> Iterator[tuple[Scan, ScanAlignment]]:
        first_pose = self._initialize(buffered)
        init_share = self.initial.seconds / len(buffered) if self.initial else 0.0
        for k, (scan, points, odom) in enumerate(buffered):
            out = self._refine(scan, points, odom, first_pose if k == 0 else None)
            out.seconds += times[k] + init_share
            yield scan, out


def align_session(
    scans: Iterable[Scan],
    prior_map: PriorMap | MapIndex | np.ndarray,
    initial_pose: np.ndarray | None = None,
    config: AlignConfig | None = None,
    on_scan: Callable[[ScanAlignment], None] | None = None,
) -> AlignmentResult:
    """Align every scan of a session to the prior map; see the module docstring for the method.

    ``scans`` is any iterable of :class:`Scan` (a :class:`~chamelion_cli.io.session.Session`);
    ``initial_pose`` (4x4, sensor -> map) seeds the first scan when given. Raises
    :class:`AlignmentError` when the session cannot be placed in the map.
    """
    t0 = time.perf_counter()
    aligner = SessionAligner(prior_map, initial_pose, config)
    rows: list[ScanAlignment] = []
    for row in aligner.align(scans):
        rows.append(row)
        if on_scan is not None:
            on_scan(row)
    assert aligner.initial is not None
    return AlignmentResult(
        indices=np.array([r.index for r in rows], dtype=np.int64),
        stamps_ns=np.array([r.stamp_ns for r in rows], dtype=np.int64),
        poses=np.stack([r.pose for r in rows]),
        fitness=np.array([r.fitness for r in rows]),
        rmse=np.array([r.rmse for r in rows]),
        corrections=np.array([[r.correction_m, r.correction_deg] for r in rows]),
        fallback_mask=np.array([r.fallback for r in rows], dtype=bool),
        initial=aligner.initial,
        odometry=aligner.odometry_name,
        seconds=time.perf_counter() - t0,
        reasons=[r.reason for r in rows],
        seconds_per_scan=np.array([r.seconds for r in rows]),
        refined_mask=np.array([r.refined for r in rows], dtype=bool),
    )
