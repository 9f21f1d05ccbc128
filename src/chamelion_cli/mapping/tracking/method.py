"""``tracking``: the paper's Sec. III-A high-dynamic removal by multi-object tracking.

The orchestrator: per scan it segments (:mod:`.segment`), tracks (:mod:`.mot`), gathers the
free-space votes (:mod:`.evidence`) and the see-through votes (:mod:`.voter`), holds each track's
points until the verdict (:mod:`.verdicts`, :mod:`.transient`) and hands what stays to the
accumulator. The rules are listed with their settings in :mod:`.config`.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from chamelion_cli.geometry.cluster import Cluster
from chamelion_cli.mapping.accumulator import VoxelAccumulator
from chamelion_cli.mapping.object_db import ObjectRecord
from chamelion_cli.mapping.removal import HighDynamicRemoval, MapFrame, register_removal
from chamelion_cli.mapping.tracking import verdicts
from chamelion_cli.mapping.tracking.config import TrackingConfig
from chamelion_cli.mapping.tracking.evidence import FreeSpaceEvidence
from chamelion_cli.mapping.tracking.mot import MultiObjectTracker, Track
from chamelion_cli.mapping.tracking.object_records import object_record, take_snapshot
from chamelion_cli.mapping.tracking.parts import Part, Pending
from chamelion_cli.mapping.tracking.segment import Owner, Segmenter
from chamelion_cli.mapping.tracking.transient import passers_by
from chamelion_cli.mapping.tracking.voter import SeeThroughVoter

__all__ = ["TrackingRemoval"]


@register_removal
class TrackingRemoval(HighDynamicRemoval):
    """Ground segmentation + clustering + Kalman/Hungarian tracking; moving tracks leave the map."""

    name = "tracking"
    makes_objects = True
    config_type = TrackingConfig

    def __init__(self, accumulator: VoxelAccumulator, config: TrackingConfig | None = None) -> None:
        super().__init__(accumulator)
        self.config = config = config or TrackingConfig()
        self.segmenter = Segmenter(config.segment)
        self.tracker = MultiObjectTracker(config.track.tracker)
        self.voter = SeeThroughVoter(config.probe, accumulator.voxel)
        self.evidence = FreeSpaceEvidence(config.evidence)
        self._spec: Any = None  # range image spec, fitted to the first scan
        self._k = 0  # scans seen
        self._waiting: dict[int, list[Part]] = {}  # committed parts by the scan their votes are in
        self._queue: list[Part] = []  # parts for the next accumulator call
        self._pending: dict[int, Pending] = {}  # by track id
        self._objects: list[ObjectRecord] = []
        self.dynamic_track_ids: list[int] = []

    # -- per scan -------------------------------------------------------------------------------
    def add(self, frame: MapFrame) -> None:
        cfg = self.config
        if len(frame.points_map) == 0:
            self._end(self.tracker.step([], frame.stamp_ns * 1e-9, frame.index)[1])
            self._k += 1
            self._flush()
            return
        seg = self.segmenter(frame)
        owner = seg.owner
        if not cfg.probe.large:
            owner[owner == Owner.LARGE] = Owner.MAP
        image = self._range_image(frame) if cfg.probe.enabled or cfg.evidence.enabled else None
        # Earlier scans' parts, seen from here.
        window_min = self.voter.look(self._k, frame.pose, image) if cfg.probe.enabled else None
        pts = frame.points_map
        for kind in (Owner.MAP, Owner.STRAY, Owner.LARGE):
            d = seg.of(kind)
            part = Part(
                frame.index,
                frame.stamp_ns,
                pts[d],
                None if frame.labels is None else frame.labels[d],
                None,
                frame.pose,
            )
            if kind != Owner.MAP:
                self._start_probe(part)
            self._commit([part])
        track_ids, ended = self.tracker.step(seg.detections, frame.stamp_ns * 1e-9, frame.index)
        track_ids = self._absorb_fragments(seg.detections, track_ids)
        if cfg.evidence.enabled:
            tc = self.tracker.config
            candidates = [
                (tid, t, self._pending[tid])
                for tid, t in self.tracker.tracks.items()
                if tid in self._pending and t.hits >= tc.min_hits and t.max_displacement > tc.min_motion
            ]
            if candidates:
                self.evidence.gather(frame, image, candidates)
        for tid, idx, nb in zip(track_ids.tolist(), seg.indices, seg.body, strict=True):
            sub = frame.subset(idx)
            testable = seg.height[idx] > cfg.evidence.test_min_height
            sheet = verdicts.is_sheet(sub.points_map[:nb], cfg.segment)
            self._hold(self.tracker.tracks[tid], sub, testable, sheet)
        self._end(ended)
        self._bound_memory()
        self.voter.end_scan(self._k, frame.pose, window_min)
        self._k += 1
        self._flush()

    def _range_image(self, frame: MapFrame) -> Any:
        from chamelion_cli.geometry.range_image import RangeImage, RangeImageSpec

        if self._spec is None:
            self._spec = RangeImageSpec.fit(frame.points_sensor, h_res_deg=0.4, v_res_deg=0.5, margin_deg=1.0)
        return RangeImage.from_points(frame.points_sensor, self._spec)

    def _start_probe(self, part: Part) -> None:
        if self.config.probe.enabled:
            self.voter.start(part, self._k)

    def _absorb_fragments(self, dets: list[Cluster], track_ids: np.ndarray) -> np.ndarray:
        """Give clusters that just started a track next to a moving object to that object.

        A moving object is sometimes cut in two (the top of a box seen from above, a limb); the
        piece starts a track of its own that lives too short to be judged and would stay in the
        map. A track born this scan whose box touches (within ``fragment_margin``) the box of a
        dynamic track's detection of this scan is dropped and its points go with the mover.
        """
        tracks = self.tracker.tracks
        ids = track_ids.tolist()
        movers = np.array([j for j, t in enumerate(ids) if tracks[t].dynamic], np.int64)
        born = np.array([j for j, t in enumerate(ids) if tracks[t].hits == 1], np.int64)
        if len(movers) == 0 or len(born) == 0:
            return track_ids
        m = self.config.track.fragment_margin
        lo = np.array([d.lo for d in dets])
        hi = np.array([d.hi for d in dets])
        touch = ((lo[born, None] - m <= hi[None, movers]) & (lo[None, movers] - m <= hi[born, None])).all(
            axis=2
        )
        out = track_ids.copy()
        for bi, mi in zip(*np.nonzero(touch), strict=True):
            j = born[bi]
            if out[j] != track_ids[j]:
                continue  # already given to another mover
            self.tracker.drop(ids[j])
            out[j] = track_ids[movers[mi]]
        return out

    # -- holding, committing ---------------------------------------------------------------------
    def _hold(self, track: Track, part: MapFrame, testable: np.ndarray, sheet: bool | None) -> None:
        pend = self._pending.setdefault(track.id, Pending())
        pend.points_seen += len(part.points_map)
        p = Part(part.index, part.stamp_ns, part.points_map, part.labels, part.intensity, part.pose, testable)
        self._start_probe(p)
        pend.parts.append(p)
        lo, hi = part.points_map.min(axis=0), part.points_map.max(axis=0)
        p.lo, p.hi = lo, hi
        pend.lo = np.minimum(pend.lo, lo)
        pend.hi = np.maximum(pend.hi, hi)
        if sheet is not None:
            pend.sheet.append(sheet)
        if self.config.objects.collect:
            take_snapshot(pend, p, self.config.objects)

    def _commit(self, parts: list[Part]) -> None:
        for p in parts:
            if self.voter.done(p, self._k):
                self._queue.append(self._without_seen_through(p))
            else:  # into the map once its see-through votes are in
                self._waiting.setdefault(p.probe_k + self.voter.horizon, []).append(p)

    def _without_seen_through(self, part: Part) -> Part:
        """The part without its points that later or earlier scans saw through (or transient)."""
        gone = verdicts.seen_through(part, self.config.probe, self.config.transient)
        transient = part.transient if part.transient is not None else np.zeros_like(gone)
        # Each removed point is counted under one reason: passer-by first, then seen through.
        self._count_removed("points_transient", int(transient.sum()))
        self._count_removed("points_seen_through", int((gone & ~transient).sum()))
        gone |= transient
        if not gone.any():
            return part
        return part.without(gone)

    def _count_removed(self, reason: str, n: int) -> None:
        if n:
            self.stats.points_removed += n
            self.stats.extra[reason] = self.stats.extra.get(reason, 0) + n

    def _flush(self, final: bool = False) -> None:
        """Everything that reached the map during one scan, in one accumulator call."""
        if final:
            self._k += self.voter.horizon  # no more scans: every vote is in
        self.voter.forget_done(self._k)
        for k in [k for k in self._waiting if k <= self._k]:
            self._queue.extend(self._without_seen_through(p) for p in self._waiting.pop(k))
        parts = [p for p in self._queue if len(p.points)]
        self._queue.clear()
        if not parts:
            return
        pts = np.concatenate([p.points for p in parts])
        scans = np.concatenate([np.full(len(p.points), p.scan, np.int64) for p in parts])
        labels = None
        if all(p.labels is not None for p in parts):
            labels = np.concatenate([p.labels for p in parts])
        self.acc.add(pts, labels, scan=scans)

    # -- verdicts --------------------------------------------------------------------------------
    def _bound_memory(self) -> None:
        # A track that lives very long (a parked car) would hold its points forever; past
        # max_buffer_scans its oldest scans leave the buffer: into the map if it looks static now,
        # dropped if it looks like a mover.
        cfg = self.config
        limit = cfg.track.max_buffer_scans
        for tid, pend in self._pending.items():
            if len(pend.parts) > limit:
                k = len(pend.parts) - limit
                track = self.tracker.tracks.get(tid)
                votes = self.evidence.votes(tid)
                dynamic = track is not None and verdicts.is_dynamic(
                    track, votes, self.tracker.config, cfg.evidence
                )
                if dynamic and verdicts.is_thin(pend):
                    dynamic = verdicts.thin_moved(votes, cfg.evidence)
                if dynamic:
                    pend.points_dropped += sum(len(p.points) for p in pend.parts[:k])
                else:
                    self._commit(pend.parts[:k])
                del pend.parts[:k]

    def _end(self, tracks: list[Track], at_end: bool = False) -> None:
        cfg = self.config
        for t in tracks:
            pend = self._pending.pop(t.id, None)
            dynamic = verdicts.is_mover(
                t,
                pend,
                self.evidence.votes(t.id),
                self.tracker.config,
                cfg.track,
                cfg.evidence,
                cfg.probe,
                at_end=at_end,
            )
            self.evidence.forget(t.id)
            if pend is None:
                continue
            if dynamic:
                self.stats.dynamic_tracks += 1
                self.stats.points_removed += pend.points_dropped + sum(len(p.points) for p in pend.parts)
                self.dynamic_track_ids.append(t.id)
                continue
            self.stats.static_tracks += 1
            self._mark_votes_at_end(pend)
            passed = passers_by(pend.parts, self.acc.voxel, cfg.transient, cfg.segment)
            for p, gone in zip(pend.parts, passed, strict=True):
                if gone is not None:
                    p.transient = gone  # leaves when the part reaches the map
            self._commit(pend.parts)
            if cfg.objects.collect and not pend.too_big:
                rec = object_record(t.id, pend, len(self._objects), cfg.objects)
                if rec is not None:
                    self._objects.append(rec)

    def _mark_votes_at_end(self, pend: Pending) -> None:
        """Snapshot the see-through votes of a static track's walker-like parts as it ends.

        Votes cast after this judge whether a walker who stood still inside the track has left.
        Not for thin tracks (a mesh fence: see :func:`.verdicts.thin_moved`).
        """
        if self.config.transient.after_min_free <= 0 or verdicts.is_thin(pend):
            return
        for p, walker in zip(pend.parts, verdicts.walker_parts(pend.parts, self.config.segment), strict=True):
            if p.votes is not None and walker:
                p.votes_at_end = p.votes.copy()

    def finish(self) -> None:
        self._end(self.tracker.flush(), at_end=True)
        self._flush(final=True)
        self.stats.extra["ground"] = self.config.segment.ground

    def objects(self) -> list[ObjectRecord]:
        return list(self._objects)
