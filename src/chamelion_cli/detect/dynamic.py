"""Streaming high-dynamic flagging: moving things of the later session become 251, never changes.

:class:`DynamicFlagger` runs ``build-map``'s segmentation (:class:`~chamelion_cli.mapping.tracking.
Segmenter`: ground, clustering, the low points of each object) and its multi-object tracker
(:class:`~chamelion_cli.mapping.tracking.MultiObjectTracker`: Kalman filters, Hungarian
association) on each scan as it arrives, and holds the last ``lookahead`` scans back. A track is
*moving* once the ground it covered exceeds its own width, more than a static object's changing
views explain (the rules and their reasons: :class:`~chamelion_cli.detect.config.DynamicConfig`);
from then on it stays moving. When a scan leaves the buffer, every point of a moving track in it
is flagged, but for the points on a prior-map surface (the static world the mover touched). The
processor then writes the flagged points as 251 and gives the map points near them no evidence
from that scan (:meth:`~chamelion_cli.detect.processor.FrameProcessor.infer`): a walker in front
of a map point says nothing about it, and what is 251 never enters the map. A walker is seen
moving within a few scans of entering the view, so with a look-ahead longer than that its first
scans are flagged too.

Latency and memory: a scan's labels come out ``lookahead`` scans after it was read (at 10 Hz, the
default look-ahead is one second); at most ``lookahead + 1`` scans are held.
"""

from __future__ import annotations

import time
from collections import deque
from collections.abc import Iterator
from dataclasses import dataclass

import numpy as np

from chamelion_cli.detect.config import DetectConfig, DynamicConfig
from chamelion_cli.geometry.neighbors import NearestNeighbors
from chamelion_cli.mapping.removal import MapFrame
from chamelion_cli.mapping.tracking.config import SegmentConfig
from chamelion_cli.mapping.tracking.mot import MultiObjectTracker, Track, TrackerConfig
from chamelion_cli.mapping.tracking.segment import Segmenter
from chamelion_cli.types import Scan

__all__ = ["DynamicFlagger", "Flagged", "flagged_scans"]


@dataclass
class Flagged:
    """A scan leaving the flagger: ``moving`` marks its points on moving tracks; ``seconds`` is
    the time segmenting and tracking it took."""

    scan: Scan
    moving: np.ndarray
    seconds: float


@dataclass
class _Held:
    scan: Scan
    tracks: list[tuple[int, np.ndarray]]  # (track id, indices of its points in the scan)
    seconds: float


class DynamicFlagger:
    """Segment and track each scan, hold ``lookahead`` of them, flag moving tracks' points.

    ``min_range``/``max_range``: the points looked at (those the detector judges). Feed scans in
    input order with :meth:`push`; :meth:`finish` hands out the held ones at the end.
    """

    def __init__(
        self,
        config: DynamicConfig,
        lookahead: int,
        min_range: float,
        max_range: float,
        map_points: np.ndarray | None = None,
    ) -> None:
        self.config = config
        # The prior map (same frame as the poses): a point of a moving track that lies on one of
        # its surfaces is the static world (a desk a walker brushed past), not the mover.
        self._map: NearestNeighbors | None = None
        if map_points is not None and len(map_points):
            finite = np.isfinite(map_points).all(axis=1)
            self._map = NearestNeighbors(np.asarray(map_points[finite], dtype=np.float64))
        self.min_range = float(min_range)
        self.max_range = float(max_range)
        self.segmenter = Segmenter(SegmentConfig())
        # build-map's association gates and Kalman noise; the motion rule is this module's own
        self.tracker = MultiObjectTracker(
            TrackerConfig(min_hits=config.min_hits, min_motion=config.min_motion)
        )
        self.lookahead = int(lookahead)
        self._held: deque[_Held] = deque()
        self._moving: set[int] = set()  # track ids called moving (live or held in the buffer)
        self._side: dict[int, float] = {}  # live track id -> largest horizontal box side so far
        # live track id -> the plan-view box around all its detections so far
        self._covered: dict[int, tuple[np.ndarray, np.ndarray]] = {}

    @property
    def held(self) -> int:
        """Scans held back now."""
        return len(self._held)

    def push(self, scan: Scan) -> list[Flagged]:
        """Take one scan; returns the scans that leave the buffer (at most one, the oldest)."""
        t0 = time.perf_counter()
        tracks = self._track(scan)
        self._held.append(_Held(scan, tracks, time.perf_counter() - t0))
        out = []
        while len(self._held) > self.lookahead:
            out.append(self._release(self._held.popleft()))
        return out

    def finish(self) -> list[Flagged]:
        """The scans still held, in input order (the end of the session)."""
        out = [self._release(h) for h in self._held]
        self._held.clear()
        return out

    # -- per scan -------------------------------------------------------------------------------
    def _track(self, scan: Scan) -> list[tuple[int, np.ndarray]]:
        stamp_s = scan.stamp_ns * 1e-9
        if scan.pose is None:  # the processor refuses it; the tracks only coast
            self._end(self.tracker.step([], stamp_s, scan.index)[1])
            return []
        pose = np.asarray(scan.pose, dtype=np.float64)
        pts = np.asarray(scan.points, dtype=np.float32)
        keep = np.asarray(scan.valid, dtype=bool).copy()
        with np.errstate(invalid="ignore"):  # the processor's range test, to the last bit
            far = np.nan_to_num(pts.astype(np.float64), nan=np.inf, posinf=np.inf, neginf=np.inf)
            rng = np.linalg.norm(far, axis=1)
            keep &= (rng >= self.min_range) & (rng <= self.max_range)
        idx = np.flatnonzero(keep)
        if len(idx) == 0 or not np.isfinite(pose).all():
            self._end(self.tracker.step([], stamp_s, scan.index)[1])
            return []
        local = pts[idx]
        world = local.astype(np.float64) @ pose[:3, :3].T + pose[:3, 3]
        frame = MapFrame(scan.index, scan.stamp_ns, pose, local, world)
        seg = self.segmenter(frame)
        ids, ended = self.tracker.step(seg.detections, stamp_s, scan.index)
        self._end(ended)
        live = self.tracker.tracks
        for tid, det in zip(ids.tolist(), seg.detections, strict=True):
            side = float((det.hi[:2] - det.lo[:2]).max())
            self._side[tid] = max(self._side.get(tid, 0.0), side)
            lo, hi = self._covered.get(tid, (det.lo[:2], det.hi[:2]))
            self._covered[tid] = (np.minimum(lo, det.lo[:2]), np.maximum(hi, det.hi[:2]))
            if self._is_moving(live[tid]):
                self._moving.add(tid)
        self._absorb_fragments(seg.detections, ids)
        return [(tid, idx[sub]) for tid, sub in zip(ids.tolist(), seg.indices, strict=True)]

    def _is_moving(self, track: Track) -> bool:
        """Covered more ground than its own width (and moved ``min_motion``) after ``min_hits``
        matches.

        Every view of a static object lies within the object, however its box centre wanders as
        the sensor sees more or less of it (an object coming into view grows from a sliver): the
        plan-view box around all its detections stays its own size. A walker's grows with every
        step: half a metre wide, it covers its own width again within a second. Heights play no
        part: the tracker follows the centre in x, y.
        """
        cfg = self.config
        if track.hits < cfg.min_hits or track.max_displacement <= cfg.min_motion:
            return False
        side = self._side.get(track.id, 0.0)
        lo, hi = self._covered.get(track.id, (np.zeros(2), np.zeros(2)))
        return float((hi - lo).max()) - side > cfg.size_share * side

    def _absorb_fragments(self, dets: list, ids: np.ndarray) -> None:
        """A track born this scan whose box touches a moving track's box is a piece of the mover.

        A walker is sometimes cut in two (an arm, the head over a ring gap); the piece starts a
        track of its own that would live too short to be seen moving.
        """
        tracks = self.tracker.tracks
        id_list = ids.tolist()
        movers = [j for j, t in enumerate(id_list) if t in self._moving]
        born = [j for j, t in enumerate(id_list) if tracks[t].hits == 1]
        if not movers or not born:
            return
        m = self.config.fragment_margin
        for j in born:
            lo, hi = dets[j].lo - m, dets[j].hi + m
            if any((lo <= dets[k].hi).all() and (dets[k].lo <= hi).all() for k in movers):
                self._moving.add(id_list[j])

    def _end(self, ended: list[Track]) -> None:
        # Ended tracks are judged on their last state; ids no held scan refers to are forgotten.
        for t in ended:
            if self._is_moving(t):
                self._moving.add(t.id)
            self._side.pop(t.id, None)
            self._covered.pop(t.id, None)

    def _release(self, held: _Held) -> Flagged:
        moving = np.zeros(held.scan.num_points, dtype=bool)
        for tid, idx in held.tracks:
            if tid in self._moving:
                moving[idx] = True
        if self._map is not None and moving.any():
            idx = np.flatnonzero(moving)
            pose = np.asarray(held.scan.pose, dtype=np.float64)
            world = np.asarray(held.scan.points, dtype=np.float64)[idx] @ pose[:3, :3].T + pose[:3, 3]
            if self._map is not None:
                reach = self.config.map_explained
                dist, _ = self._map.query(world, k=1, max_distance=reach)
                moving[idx[np.asarray(dist).reshape(-1) <= reach]] = False
        self._forget()
        return Flagged(held.scan, moving, held.seconds)

    def _forget(self) -> None:
        """Keep only the moving ids of live tracks and of scans still held (memory stays bounded)."""
        if len(self._moving) < 64:
            return
        wanted = set(self.tracker.tracks)
        for h in self._held:
            wanted.update(tid for tid, _ in h.tracks)
        self._moving &= wanted


def flagged_scans(
    scans: Iterator[Scan], config: DetectConfig, map_points: np.ndarray | None = None
) -> Iterator[tuple[Scan, np.ndarray | None, float, float]]:
    """``scans`` in input order with their moving points (None with ``config.dynamic`` off), the
    seconds reading each took and the seconds segmenting and tracking it took.

    With flagging on, a scan comes out ``config.lookahead`` scans after it was read (the rest at
    the end); reading happens while the caller is not busy, so the read times are the reads'.
    ``map_points``: the prior map, whose surfaces are never flagged (see :class:`DynamicFlagger`).
    """
    flagger = None
    if config.dynamic:
        flagger = DynamicFlagger(
            DynamicConfig(), config.lookahead, config.min_range, config.max_range, map_points
        )
    reads: deque[float] = deque()
    while True:
        t0 = time.perf_counter()
        scan = next(scans, None)
        t_read = time.perf_counter() - t0
        if scan is None:
            break
        if flagger is None:
            yield scan, None, t_read, 0.0
            continue
        reads.append(t_read)
        for f in flagger.push(scan):
            yield f.scan, f.moving, reads.popleft(), f.seconds
    if flagger is not None:
        for f in flagger.finish():
            yield f.scan, f.moving, reads.popleft(), f.seconds
