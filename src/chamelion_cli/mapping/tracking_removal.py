"""``tracking``: the paper's Sec. III-A high-dynamic removal by multi-object tracking.

Per scan: ground segmentation (TRAVEL or Patchwork++, in map-frame axes around the sensor), a
local ground-height grid that also takes in what the segmenter left (so leftover ground cannot
join objects), clustering of the points between the ground and ``max_object_height`` (map frame;
coarser cells beyond ``far_range``), tracking of the clusters (Kalman + Hungarian). Ground points,
unclustered points and clusters too large to be a movable object go straight into the map; low
points under a cluster's box (feet, wheels, down to the ground however far below the lowest
clustered ring they are) go with the cluster, and so do the floor-level points right under a
standing walker-sized one (far out the floor rings are metres apart: a foot's points are all the
floor there is where it stands). A tracked cluster's points are
held in its track's buffer until the track ends: a dynamic track's points are dropped, a static
track's are added to the map (and, when it fits, the track becomes an object of the object
database). This is how a voxel stays removable after the fact without keeping every scan.

"Dynamic" is the paper's rule (moved farther than its own size after at least 3 matches),
checked against free-space evidence gathered on the way: rays of later scans through where the
track was (where it was when wholly elsewhere, once there are such places: a slow car still covers
its recent old points). A surface seen "sliding" as the view changes (its old place still
occupied) is vetoed; a mover merged with a neighbour (box too large for the rule) is confirmed
when its old place is clearly free. Votes on where a track was when wholly elsewhere need a larger
free share (a see-through mesh fence passes about half the rays there), and a thin track (points
on a vertical sheet, a mesh fence piece) moved only if its old place is clearly free. A young
track cut off by the session's end, before it could go its own size, is judged by its pace. A
walker riding a furniture track for seconds leaves as a passer-by: a walker-sized blob in voxels
that track filled in only a few of its many scans (see ``_without_transient``). And a walker
who stood still inside a static-looking track leaves once its track has ended, when the votes
cast after that (the see-through test below) are ``after_free_share`` free: its place is seen
through from then on (only person-sized, non-sheet parts: a mesh fence passes many rays).

What the verdict misses (tracks too short to judge, walkers merged with furniture, a walker who
stops, far walkers with a few returns) is caught point by point: every point of a track and every
stray non-ground point is looked up in the range images of the ``probe_window`` scans before and
after it (every ``probe_stride``-th one) and, further out to ``probe_long_window`` scans, of every
``probe_long_stride``-th one, each vote weighted by the time it stands for. A point whose place
was seen through (the nearest return in a small window around its direction lies beyond it) for
most of the time that it was looked at is dropped; the window keeps object edges from voting
free. The long window clears a walker who stood for seconds: its place was seen through before it
came and after it left. Points wait for their last votes before the map.
Points of clusters too large to track (walls, and walkers merged into them) are tested too;
ground and high points are not.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np

from chamelion_cli.geometry.cluster import Cluster, cluster_points, describe_clusters
from chamelion_cli.geometry.ground import GroundGrid, make_ground_segmenter
from chamelion_cli.geometry.tracking import MultiObjectTracker, Track, TrackerConfig
from chamelion_cli.mapping.accumulator import VoxelAccumulator
from chamelion_cli.mapping.object_db import ObjectRecord, ObjectSnapshot
from chamelion_cli.mapping.removal import HighDynamicRemoval, MapFrame, register_removal

__all__ = ["TrackingRemoval"]


@dataclass
class _Part:
    """A track's points from one scan (map frame)."""

    scan: int
    stamp_ns: int
    points: np.ndarray  # (n, 3) float64, exactly as they would have been accumulated
    labels: np.ndarray | None
    intensity: np.ndarray | None
    pose: np.ndarray
    testable: np.ndarray | None = None  # points high enough above the ground for the free-space test
    # See-through votes per point (only parts that are probed): scans whose ray toward the point
    # went well beyond it (free) or ended at it (occupied); ``probe_k`` is the scan counter at birth.
    # (voted per voxel of the part: ``probe_points`` one per voxel, ``probe_inverse`` maps back).
    free: np.ndarray | None = None
    occupied: np.ndarray | None = None
    probe_points: np.ndarray | None = None
    probe_inverse: np.ndarray | None = None
    probe_k: int = -1
    n_free: np.ndarray | None = None  # free votes by count (``free`` is weighted by time)
    lo: np.ndarray | None = None  # box of the points (held track parts)
    hi: np.ndarray | None = None
    transient: np.ndarray | None = None  # points that only passed through a static track
    votes_at_end: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None  # (free, occupied, n_free)


@dataclass
class _Cohort:
    """The probed points of every part that started its see-through test in one scan.

    Votes are counted here, one array per cohort; each part's ``free``/``occupied``/``n_free``
    are views into them. One projection per stored scan then serves all cohorts at once, with
    no Python loop over the (many, small) parts.
    """

    k: int
    points: np.ndarray
    free: np.ndarray
    occupied: np.ndarray
    n_free: np.ndarray


@dataclass
class _Pending:
    parts: list[_Part] = field(default_factory=list)  # not yet in the map
    snapshots: list[_Part] = field(default_factory=list)  # kept for the object database
    snapshot_stride: int = 1
    seen_parts: int = 0
    points_seen: int = 0
    points_dropped: int = 0
    lo: np.ndarray | None = None  # box of everything seen
    hi: np.ndarray | None = None
    too_big: bool = False
    sheet: list[bool] = field(default_factory=list)  # per part: a see-through sheet (see _sheet)


def _thickness(points: np.ndarray) -> float:
    """Standard deviation of the points across their main horizontal axis (m)."""
    xy = points[:, :2] - points[:, :2].mean(axis=0)
    a, c = float((xy[:, 0] ** 2).mean()), float((xy[:, 1] ** 2).mean())
    b = float((xy[:, 0] * xy[:, 1]).mean())
    minor = (a + c) / 2 - np.sqrt(((a - c) / 2) ** 2 + b * b)
    return float(np.sqrt(max(minor, 0.0)))


@register_removal
class TrackingRemoval(HighDynamicRemoval):
    """Ground segmentation + clustering + Kalman/Hungarian tracking; moving tracks leave the map."""

    name = "tracking"
    makes_objects = True

    def __init__(
        self,
        accumulator: VoxelAccumulator,
        ground: str = "travel",
        cluster_cell: tuple[float, float, float] = (0.25, 0.25, 0.5),
        min_cluster_points: int = 2,
        max_track_side: float = 8.0,
        tracker: TrackerConfig | dict | None = None,
        max_buffer_scans: int = 300,
        ground_cell: float = 1.0,
        refine_height: float = 0.2,
        ground_tolerance: float = 0.03,
        attach_margin: float = 0.15,
        attach_below: float = 0.3,
        attach_reach: float = 1.0,
        floor_margin: float = 0.05,
        floor_max_side: float = 1.2,
        fragment_margin: float = 0.3,
        max_object_height: float = 2.3,
        split_cell: tuple[float, float, float] | None = (0.12, 0.12, 0.5),
        far_range: float | None = 20.0,
        far_cell: tuple[float, float, float] = (0.4, 0.4, 1.1),
        split_max_side: float = 1.2,
        split_min_height: float = 0.8,
        free_space_check: bool = True,
        evidence_lag: float = 0.5,
        evidence_points: int = 48,
        evidence_min_votes: int = 8,
        evidence_free_share: float = 0.3,
        evidence_far_free_share: float = 0.6,
        evidence_confirm_share: float = 0.7,
        evidence_box_margin: float = 0.2,
        test_min_height: float = 0.3,
        thin_side: float = 0.025,
        thin_min_points: int = 6,
        thin_free_share: float = 0.8,
        end_min_speed: float = 0.5,
        end_min_motion: float = 0.3,
        end_max_side: float = 2.0,
        end_max_age: float = 2.0,
        transient_min_parts: int = 20,
        transient_min_median: float = 20.0,
        transient_share: float = 0.2,
        after_min_free: int = 1,
        after_free_share: float = 0.8,
        transient_max_hits: int = 4,
        transient_min_points: int = 10,
        transient_min_height: float = 0.5,
        see_through: bool = True,
        probe_window: int = 20,
        probe_stride: int = 3,
        probe_long_window: int = 60,
        probe_long_stride: int = 10,
        probe_margin: float = 0.2,
        probe_margin_per_m: float = 0.015,
        probe_h_deg: float = 0.4,
        probe_v_deg: float = 1.0,
        probe_min_free: int = 2,
        probe_free_share: float = 0.6,
        probe_part_share: float = 0.0,
        probe_track_share: float = 0.5,
        probe_large: bool = True,
        probe_empty_is_free: bool = True,
        collect_objects: bool = False,
        object_min_points: int = 1000,
        object_max_side: float = 2.0,
        object_min_snapshots: int = 3,
        max_snapshots: int = 200,
        **options: Any,
    ) -> None:
        super().__init__(accumulator, **options)
        self.ground_name = ground
        self.ground = make_ground_segmenter(ground)
        self.cluster_cell = cluster_cell
        self.min_cluster_points = int(min_cluster_points)
        self.max_track_side = float(max_track_side)
        cfg = TrackerConfig(**tracker) if isinstance(tracker, dict) else tracker
        self.tracker = MultiObjectTracker(cfg)
        self.max_buffer_scans = int(max_buffer_scans)
        self.ground_cell = float(ground_cell)
        self.refine_height = float(refine_height)
        self.ground_tolerance = float(ground_tolerance)
        self.attach_margin = float(attach_margin)
        self.attach_below = float(attach_below)
        self.attach_reach = float(attach_reach)
        self.floor_margin = float(floor_margin)
        self.floor_max_side = float(floor_max_side)
        self.fragment_margin = float(fragment_margin)
        self.max_object_height = float(max_object_height)
        self.split_cell = split_cell
        self.far_range = far_range
        self.far_cell = far_cell
        self.split_max_side = float(split_max_side)
        self.split_min_height = float(split_min_height)
        self.free_space_check = bool(free_space_check)
        self.evidence_lag = float(evidence_lag)
        self.evidence_points = int(evidence_points)
        self.evidence_min_votes = int(evidence_min_votes)
        self.evidence_free_share = float(evidence_free_share)
        self.evidence_far_free_share = float(evidence_far_free_share)
        self.evidence_confirm_share = float(evidence_confirm_share)
        self.evidence_box_margin = float(evidence_box_margin)
        self.test_min_height = float(test_min_height)
        self.thin_side = float(thin_side)
        self.thin_min_points = int(thin_min_points)
        self.thin_free_share = float(thin_free_share)
        self.end_min_speed = float(end_min_speed)
        self.end_min_motion = float(end_min_motion)
        self.end_max_side = float(end_max_side)
        self.end_max_age = float(end_max_age)
        self.transient_min_parts = int(transient_min_parts)
        self.transient_min_median = float(transient_min_median)
        self.transient_share = float(transient_share)
        self.after_min_free = int(after_min_free)
        self.after_free_share = float(after_free_share)
        self.transient_max_hits = int(transient_max_hits)
        self.transient_min_points = int(transient_min_points)
        self.transient_min_height = float(transient_min_height)
        self.see_through = bool(see_through)
        self.probe_window = int(probe_window)
        self.probe_stride = max(1, int(probe_stride))
        self.probe_long_stride = max(0, int(probe_long_stride))
        self.probe_long_window = int(probe_long_window) if self.probe_long_stride else 0
        # Scans a point waits for its last vote.
        self._horizon = max(self.probe_window, self.probe_long_window)
        self.probe_margin = float(probe_margin)
        self.probe_margin_per_m = float(probe_margin_per_m)
        self.probe_h_deg = float(probe_h_deg)
        self.probe_v_deg = float(probe_v_deg)
        self.probe_min_free = int(probe_min_free)
        self.probe_free_share = float(probe_free_share)
        self.probe_part_share = float(probe_part_share)
        self.probe_track_share = float(probe_track_share)
        self.probe_large = bool(probe_large)
        self.probe_empty_is_free = bool(probe_empty_is_free)
        self._k = 0  # scans seen
        self._images: list[tuple[int, np.ndarray, np.ndarray]] = []  # (k, pose, window-min image)
        self._active: list[_Cohort] = []  # parts still collecting see-through votes
        self._probe_v: float | None = None  # vertical half window (deg), from the first scan
        self._fresh: list[_Part] = []  # this scan's new parts, to be probed against earlier scans
        self._waiting: dict[int, list[_Part]] = {}  # committed parts by the scan their votes are in
        self._votes: dict[int, list[int]] = {}
        self._queue: list[_Part] = []
        self._spec = None
        self.collect_objects = bool(collect_objects)
        self.object_min_points = int(object_min_points)
        self.object_max_side = float(object_max_side)
        self.object_min_snapshots = int(object_min_snapshots)
        self.max_snapshots = int(max_snapshots)
        self._pending: dict[int, _Pending] = {}
        self._objects: list[ObjectRecord] = []
        self.dynamic_track_ids: list[int] = []

    # -- per scan -------------------------------------------------------------------------------
    def add(self, frame: MapFrame) -> None:
        n = len(frame.points_map)
        if n == 0:
            self._end(self.tracker.step([], frame.stamp_ns * 1e-9, frame.index)[1])
            self._k += 1
            self._flush()
            return
        pts = frame.points_map
        # The segmenters want the ground below and z up: give them the scan in map-frame axes
        # centred on the sensor, so tilted mounts (handheld, forward-facing solid-state) work.
        seg = self.ground((pts - frame.origin).astype(np.float32))
        # Segmenters leave some ground out (and take the bottoms of objects in): points close
        # to the local ground height count as ground for clustering, so that ground left over
        # cannot join objects into one cluster ...
        h = GroundGrid(pts[seg], self.ground_cell).height(pts)
        ground = seg | (h < self.refine_height)
        # Above max_object_height (ceilings, canopies, upper storeys) nothing is tracked: those
        # points go straight into the map and cannot bridge people to the walls they pass.
        high = ~ground & np.isfinite(h) & (h > self.max_object_height)
        ng = np.flatnonzero(~ground & ~high)
        labels = self._cluster(pts[ng], np.linalg.norm(frame.points_sensor[ng], axis=1))
        clusters = describe_clusters(pts[ng], labels)
        # ... and the low points inside a cluster's box (feet, wheels) go with the cluster, so
        # they leave the map with it. Points right on the ground stay, but for those right under
        # a standing walker-sized object (its feet: see ``floor_margin``).
        attachable = np.flatnonzero(ground & (h > self.ground_tolerance) & np.isfinite(h))
        att_order = attachable[np.argsort(pts[attachable, 0])]
        att_x = pts[att_order, 0]
        floor = (
            np.flatnonzero(ground & (h <= self.ground_tolerance))
            if self.floor_margin >= 0
            else attachable[:0]
        )
        floor_order = floor[np.argsort(pts[floor, 0])]
        floor_x = pts[floor_order, 0]
        owner = np.full(n, -1, np.int64)
        owner[ng[labels >= 0]] = -2  # clustered: decided below
        owner[ng[labels < 0]] = -3  # stray non-ground points: mapped after the see-through test
        dets: list[Cluster] = []
        det_idx: list[np.ndarray] = []
        det_body: list[int] = []  # points of each detection above the floor (the first ones)
        clusters = self._split_large(pts, ng, clusters)
        for c in clusters:
            idx = ng[c.indices]
            if float(c.size[:2].max()) > self.max_track_side:
                owner[idx] = -4 if self.probe_large else -1  # a wall: static whatever its centroid does
                continue
            m = self.attach_margin
            # A standing object takes the low points under it down to the ground, however far
            # below its lowest clustered point they are: beyond 15 m the rings are half a metre
            # apart, and the feet of a walker are often a ring below the rest of it. An object
            # floating higher (a table top, a canopy) reaches only ``attach_below`` down.
            below = np.inf if float(h[idx].min()) <= self.attach_reach else self.attach_below
            lo = c.lo - np.array([m, m, below])
            hi = c.hi + np.array([m, m, 0.0])
            a, b = np.searchsorted(att_x, [lo[0], hi[0]])
            cand = att_order[a:b]
            cand = cand[(owner[cand] == -1) & (pts[cand] >= lo).all(axis=1) & (pts[cand] <= hi).all(axis=1)]
            if len(cand):
                idx = np.concatenate([idx, cand])
            n_body = len(idx)
            if below == np.inf and len(floor_x) and float(c.size[:2].max()) <= self.floor_max_side:
                # Feet flush with the floor (within ground_tolerance: far out, where the rings
                # are metres apart on the floor, a foot's points are all the floor there is)
                # go with a standing object too, from right under its box. Only walker-sized
                # ones: the axis-aligned box of a car going at an angle covers open floor.
                fm = self.floor_margin
                a, b = np.searchsorted(floor_x, [c.lo[0] - fm, c.hi[0] + fm])
                fc = floor_order[a:b]
                fp = pts[fc, :2]
                fc = fc[
                    (owner[fc] == -1) & (fp >= c.lo[:2] - fm).all(axis=1) & (fp <= c.hi[:2] + fm).all(axis=1)
                ]
                if len(fc):
                    idx = np.concatenate([idx, fc])
            owner[idx] = len(dets)
            dets.append(c)
            det_idx.append(idx)
            det_body.append(n_body)
        image = self._range_image(frame) if self.see_through or self.free_space_check else None
        window_min = None
        if self.see_through and self._votes_at(self._k):
            if self._probe_v is None:
                self._probe_v = self._vertical_window(image)
            window_min = image.min_filter(self.probe_h_deg, self._probe_v)
            self._probe(self._active, self._k, frame.pose, window_min)  # earlier scans' parts, seen from here
        for code in (-1, -3, -4):
            d = np.flatnonzero(owner == code)
            part = _Part(
                frame.index,
                frame.stamp_ns,
                pts[d],
                None if frame.labels is None else frame.labels[d],
                None,
                frame.pose,
            )
            if code != -1:
                self._start_probe(part)
            self._commit([part])
        track_ids, ended = self.tracker.step(dets, frame.stamp_ns * 1e-9, frame.index)
        track_ids = self._absorb_fragments(dets, track_ids)
        if self.free_space_check:
            self._gather_evidence(frame, image)
        for tid, idx, nb in zip(track_ids.tolist(), det_idx, det_body, strict=True):
            sub = frame.subset(idx)
            self._hold(
                self.tracker.tracks[tid], sub, h[idx] > self.test_min_height, self._sheet(sub.points_map[:nb])
            )
        self._end(ended)
        self._bound_memory()
        self._probe_fresh()
        if window_min is not None:
            self._images.append((self._k, frame.pose, window_min))
        # Kept while some future part may still take its vote (see _vote_weight).
        self._images = [
            im
            for im in self._images
            if self._vote_weight(im[0], self._k + 1) > 0
            or self._vote_weight(im[0], self._k + self.probe_window) > 0
        ]
        self._k += 1
        self._flush()

    # -- see-through test ------------------------------------------------------------------------
    def _range_image(self, frame: MapFrame) -> Any:
        from chamelion_cli.geometry.range_image import RangeImage, RangeImageSpec

        if self._spec is None:
            self._spec = RangeImageSpec.fit(frame.points_sensor, h_res_deg=0.4, v_res_deg=0.5, margin_deg=1.0)
        return RangeImage.from_points(frame.points_sensor, self._spec)

    def _vertical_window(self, image: Any) -> float:
        """Half height of the vote window: ``probe_v_deg``, or more for sparser beams.

        The window must reach a beam above and below every direction, or the top edge of an
        object between two beams of another scan looks seen through (16 beams 2 deg apart).
        """
        rows = np.flatnonzero(image.occupied.mean(axis=1) > 0.2)
        if len(rows) < 3:
            return self.probe_v_deg
        spacing = float(np.median(np.diff(rows))) * image.spec.v_res_deg
        return max(self.probe_v_deg, 0.65 * spacing)

    def _start_probe(self, part: _Part) -> None:
        """Give a part see-through votes from the stored earlier scans; later scans add theirs."""
        if not self.see_through or len(part.points) == 0:
            return
        from chamelion_cli.geometry.voxels import pack_keys, voxel_coords

        keys = pack_keys(voxel_coords(part.points, self.acc.voxel))
        _, first, inverse = np.unique(keys, return_index=True, return_inverse=True)
        part.probe_points = part.points[first]
        part.probe_inverse = inverse.reshape(-1)
        part.probe_k = self._k
        self._fresh.append(part)

    def _probe_fresh(self) -> None:
        # All of this scan's new parts in one cohort, against each stored scan.
        if not self._fresh:
            return
        pts = np.concatenate([p.probe_points for p in self._fresh])
        n = len(pts)
        cohort = _Cohort(
            self._k, pts, np.zeros(n, np.float32), np.zeros(n, np.float32), np.zeros(n, np.int16)
        )
        start = 0
        for p in self._fresh:
            end = start + len(p.probe_points)
            p.free, p.occupied, p.n_free = (
                cohort.free[start:end],
                cohort.occupied[start:end],
                cohort.n_free[start:end],
            )
            start = end
        for k, pose, window_min in self._images:
            self._probe([cohort], k, pose, window_min)
        self._active.append(cohort)
        self._fresh = []

    def _votes_at(self, k: int) -> bool:
        """Whether scan ``k`` votes: every ``probe_stride``-th, and every ``probe_long_stride``-th."""
        return k % self.probe_stride == 0 or (self.probe_long_stride > 0 and k % self.probe_long_stride == 0)

    def _vote_weight(self, k_image: int, k_part: int) -> float:
        """How much the vote of scan ``k_image`` on a part of scan ``k_part`` counts (0: none).

        Within ``probe_window`` scans, every ``probe_stride``-th scan votes; beyond it, up to
        ``probe_long_window``, every ``probe_long_stride``-th one, its vote weighted by the time
        it stands for, so that the share of free votes is the share of time the point's place
        was seen free. The long window is what clears a walker who stood still for seconds:
        where it stood was seen through before it came and after it left.
        """
        dt = abs(k_image - k_part)
        if dt < self.probe_window and k_image % self.probe_stride == 0:
            return 1.0
        if self.probe_window <= dt < self.probe_long_window and k_image % self.probe_long_stride == 0:
            return self.probe_long_stride / self.probe_stride
        return 0.0

    def _probe(self, cohorts: list[_Cohort], k_image: int, pose: np.ndarray, window_min: np.ndarray) -> None:
        """Votes of one scan (its pose and window-min range image) for the points of ``cohorts``.

        Free: the nearest return of the scan within a small window around the point's direction
        lies well beyond it (the ray went through; the window keeps object edges from voting
        free). Occupied: that return is at the point.
        """
        from chamelion_cli.geometry.range_image import project

        voting = [(c, w) for c in cohorts if (w := self._vote_weight(k_image, c.k)) > 0]
        if not voting:
            return
        pts = np.concatenate([c.points for c, _ in voting]) if len(voting) > 1 else voting[0][0].points
        local = (pts - pose[:3, 3]) @ pose[:3, :3]
        row, col, rng, inside = project(local, self._spec)
        seen = window_min[row, col]
        margin = self.probe_margin + self.probe_margin_per_m * rng
        free = inside & (seen > rng + margin)
        if not self.probe_empty_is_free:
            free &= np.isfinite(seen)
        occupied = inside & (np.abs(seen - rng) <= margin)
        start = 0
        for c, w in voting:
            end = start + len(c.points)
            c.free += w * free[start:end]
            c.occupied += w * occupied[start:end]
            c.n_free += free[start:end]
            start = end

    def _mostly_seen_through(self, pend: _Pending) -> bool:
        """Whether most of a track's voxels (votes so far) were seen through."""
        if self.probe_track_share <= 0:
            return False
        gone = total = 0
        for p in pend.parts:
            if p.free is None:
                continue
            g = (p.n_free >= self.probe_min_free) & (p.free >= self.probe_free_share * (p.free + p.occupied))
            gone += int(g.sum())
            total += len(g)
        return total > 0 and gone >= self.probe_track_share * total

    def _probed(self, part: _Part) -> bool:
        return part.probe_k < 0 or self._k - part.probe_k >= self._horizon

    def _seen_through(self, part: _Part) -> _Part:
        """The part without its points that later or earlier scans saw through (or transient)."""
        gone = np.zeros(len(part.points), bool)
        if part.free is not None:
            seen = (part.n_free >= self.probe_min_free) & (
                part.free >= self.probe_free_share * (part.free + part.occupied)
            )
            if self.probe_part_share > 0:
                # Points at the edge of a static object (a desk's top edge, between two beams of a
                # later scan) get some free votes; a walker's old place gets them all over.
                f, o = int(part.free.sum()), int(part.occupied.sum())
                if f < self.probe_part_share * (f + o):
                    seen[:] = False
            if part.votes_at_end is not None:
                # Votes cast after the point's track ended: a walker who stood still inside a
                # static-looking track left, and its place is seen through from then on.
                f0, o0, n0 = part.votes_at_end
                fa, oa = part.free - f0, part.occupied - o0
                seen |= (part.n_free - n0 >= self.after_min_free) & (fa >= self.after_free_share * (fa + oa))
            gone = seen[part.probe_inverse]
        transient = part.transient if part.transient is not None else np.zeros_like(gone)
        # Each removed point is counted under one reason: passer-by first, then seen through.
        self._count_removed("points_transient", int(transient.sum()))
        self._count_removed("points_seen_through", int((gone & ~transient).sum()))
        gone |= transient
        if not gone.any():
            return part
        keep = ~gone
        return _Part(
            part.scan,
            part.stamp_ns,
            part.points[keep],
            None if part.labels is None else part.labels[keep],
            None if part.intensity is None else part.intensity[keep],
            part.pose,
        )

    def _count_removed(self, reason: str, n: int) -> None:
        if n:
            self.stats.points_removed += n
            self.stats.extra[reason] = self.stats.extra.get(reason, 0) + n

    def _cluster(self, pts: np.ndarray, ranges: np.ndarray) -> np.ndarray:
        """Cluster ids; beyond ``far_range`` with the coarser ``far_cell`` (rings spread apart)."""
        if self.far_range is None or not (ranges >= self.far_range).any():
            return cluster_points(pts, self.cluster_cell, self.min_cluster_points)
        far = ranges >= self.far_range
        labels = np.full(len(pts), -1, np.int64)
        near_l = cluster_points(pts[~far], self.cluster_cell, self.min_cluster_points)
        far_l = cluster_points(pts[far], self.far_cell, self.min_cluster_points)
        labels[~far] = near_l
        offset = int(near_l.max()) + 1 if len(near_l) else 0
        labels[far] = np.where(far_l >= 0, far_l + offset, -1)
        return labels

    def _split_large(self, pts: np.ndarray, ng: np.ndarray, clusters: list[Cluster]) -> list[Cluster]:
        """Look inside clusters too large to track for person-sized things standing off them.

        Someone walking half a metre from a fence joins the fence's cluster at the clustering
        cell size. Each large cluster is clustered again at ``split_cell``; pieces that are
        compact and upright (no side over ``split_max_side``, at least ``split_min_height`` tall)
        become clusters of their own, the rest stays one large cluster (static).
        """
        if self.split_cell is None:
            return clusters
        out: list[Cluster] = []
        for c in clusters:
            if float(c.size[:2].max()) <= self.max_track_side:
                out.append(c)
                continue
            sub = cluster_points(pts[ng[c.indices]], self.split_cell, self.min_cluster_points)
            rest = np.ones(len(c.indices), bool)
            for piece in describe_clusters(pts[ng[c.indices]], sub):
                size = piece.size
                if float(size[:2].max()) <= self.split_max_side and float(size[2]) >= self.split_min_height:
                    out.append(Cluster(c.indices[piece.indices], piece.lo, piece.hi))
                    rest[piece.indices] = False
            if rest.any():
                keep = c.indices[rest]
                out.append(Cluster(keep, pts[ng[keep]].min(axis=0), pts[ng[keep]].max(axis=0)))
        return out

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
        m = self.fragment_margin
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

    def _gather_evidence(self, frame: MapFrame, image: Any) -> None:
        """Look through this scan at where moving-looking tracks were a while ago.

        A track that seems to move could be a mover or the visible piece of a long wall sliding
        along it as the sensor moves. The ray of this scan toward a point the track had
        ``evidence_lag`` seconds ago tells them apart: a return well beyond the point means that
        space is free now (it moved), a return at the point means it is still there (static).
        """
        from chamelion_cli.geometry.range_image import project

        candidates = [
            (tid, self._pending[tid])
            for tid, t in self.tracker.tracks.items()
            if tid in self._pending
            and t.hits >= self.tracker.config.min_hits
            and t.max_displacement > self.tracker.config.min_motion
        ]
        if not candidates:
            return
        spec = self._spec
        now = frame.stamp_ns
        lag = int(self.evidence_lag * 1e9)
        m = self.evidence_box_margin
        chunks, owners = [], []
        for tid, pend in candidates:
            # Two samples per track: the latest parts at least `lag` old ("near"), and the latest
            # ones whose box (grown by a margin) misses the track's latest box ("far": where it
            # was when it was wholly elsewhere). An object longer than the way it goes in `lag`
            # (a car at walking pace) still covers its near old points, which vote "occupied"
            # only because it is still there; a surface seen sliding is still there at its far
            # old places too. The verdict takes the far votes once there are enough of them.
            track = self.tracker.tracks[tid]
            t_lo, t_hi = track.lo[:2] - m, track.hi[:2] + m
            near: list[np.ndarray] = []
            far: list[np.ndarray] = []
            for p in reversed(pend.parts):
                if now - p.stamp_ns < lag or p.testable is None or not p.testable.any():
                    continue
                if len(near) < 3:
                    near.append(p.points[p.testable])
                if not ((p.lo[:2] <= t_hi).all() and (p.hi[:2] >= t_lo).all()):
                    far.append(p.points[p.testable])
                    if len(far) == 3:
                        break
            for is_far, old in ((0, near), (1, far)):
                if not old:
                    continue
                pts = np.concatenate(old)
                if len(pts) > self.evidence_points:
                    pts = pts[np.linspace(0, len(pts) - 1, self.evidence_points).astype(np.int64)]
                chunks.append(pts)
                owners.append(np.full(len(pts), 2 * tid + is_far, np.int64))  # votes[2 * is_far: ...]
        if not chunks:
            return
        pts = np.concatenate(chunks)
        owner = np.concatenate(owners)
        local = (pts - frame.pose[:3, 3]) @ frame.pose[:3, :3]
        row, col, rng, inside = project(local, spec)
        seen = np.where(inside, image.ranges[row, col], np.inf)
        ok = np.isfinite(seen)
        margin = 0.25 + 0.02 * rng
        free = ok & (seen > rng + margin)
        occupied = ok & (np.abs(seen - rng) <= margin)
        keys, inv = np.unique(owner, return_inverse=True)
        n_free = np.bincount(inv, weights=free, minlength=len(keys))
        n_occ = np.bincount(inv, weights=occupied, minlength=len(keys))
        for key, f, o in zip(keys.tolist(), n_free.tolist(), n_occ.tolist(), strict=True):
            votes = self._votes.setdefault(key // 2, [0, 0, 0, 0])
            votes[2 * (key % 2)] += int(f)
            votes[2 * (key % 2) + 1] += int(o)

    def _evidence(self, track: Track) -> tuple[int, int, float]:
        """(free, occupied, free share a mover needs): the far votes when there are enough.

        Where a mover was when it was wholly elsewhere is seen free most of the time; a mesh
        fence piece seen "sliding" passes about half the rays there, so the far votes need a
        larger free share than the near ones (which a long, slow car still covers).
        """
        v = self._votes.get(track.id, (0, 0, 0, 0))
        if v[2] + v[3] >= self.evidence_min_votes:
            return v[2], v[3], self.evidence_far_free_share
        return v[0], v[1], self.evidence_free_share

    def _old_place_occupied(self, track: Track) -> bool:
        """Whether enough free-space votes say where the track was is still occupied (no mover)."""
        free, occupied, share = self._evidence(track)
        votes = free + occupied
        return votes >= self.evidence_min_votes and free < share * votes

    def _is_dynamic(self, track: Track) -> bool:
        """Final verdict from the motion rule and the free-space votes.

        Dynamic when it moved farther than its size and where it came from is not still occupied
        (that would be a surface seen sliding), or when it moved at least ``min_motion`` and
        where it came from is clearly free now (two movers walking together make one box larger
        than the distance either walks while tracked).
        """
        cfg = self.tracker.config
        if track.hits < cfg.min_hits or track.max_displacement <= cfg.min_motion:
            return False
        if track.dynamic:
            return not self._old_place_occupied(track)
        # Confirming a track the motion rule did not call dynamic takes the near votes only: the
        # far ones lie on what a porous static thing (a mesh fence) showed of itself earlier,
        # which later rays pass through as often as not.
        free, occupied = self._votes.get(track.id, (0, 0, 0, 0))[:2]
        votes = free + occupied
        return votes >= self.evidence_min_votes and free >= self.evidence_confirm_share * votes

    def _sheet(self, points: np.ndarray) -> bool | None:
        """Whether a detection's points lie on a vertical sheet (None: too few points to tell).

        A mesh fence piece is a few mm across in plan view; a walker is centimetres across. A flat
        solid side (a van, a hoarding) is thin too: see ``_thin_verdict`` for how they part.
        """
        if self.thin_side <= 0 or len(points) < self.thin_min_points:
            return None
        return _thickness(points) < self.thin_side

    def _hold(
        self, track: Track, part: MapFrame, testable: np.ndarray | None = None, sheet: bool | None = None
    ) -> None:
        pend = self._pending.setdefault(track.id, _Pending())
        n = len(part.points_map)
        pend.points_seen += n
        p = _Part(
            part.index, part.stamp_ns, part.points_map, part.labels, part.intensity, part.pose, testable
        )
        self._start_probe(p)
        pend.parts.append(p)
        lo, hi = part.points_map.min(axis=0), part.points_map.max(axis=0)
        p.lo, p.hi = lo, hi
        pend.lo = lo if pend.lo is None else np.minimum(pend.lo, lo)
        pend.hi = hi if pend.hi is None else np.maximum(pend.hi, hi)
        if sheet is not None:
            pend.sheet.append(sheet)
        if not self.collect_objects or pend.too_big:
            return
        if float((pend.hi - pend.lo).max()) > self.object_max_side:
            pend.too_big = True  # never an object of the database: stop keeping snapshots
            pend.snapshots.clear()
            return
        if pend.seen_parts % pend.snapshot_stride == 0:
            pend.snapshots.append(p)
            if len(pend.snapshots) > self.max_snapshots:
                # Thin evenly: keep every other snapshot and take every other one from now on.
                pend.snapshots = pend.snapshots[::2]
                pend.snapshot_stride *= 2
        pend.seen_parts += 1

    def _commit(self, parts: list[_Part]) -> None:
        for p in parts:
            if self._probed(p):
                self._queue.append(self._seen_through(p))
            else:  # into the map once its see-through votes are in
                self._waiting.setdefault(p.probe_k + self._horizon, []).append(p)

    def _flush(self, final: bool = False) -> None:
        """Everything that reached the map during one scan, in one accumulator call."""
        if final:
            self._k += self._horizon  # no more scans: every vote is in
        if self._active:
            self._active = [c for c in self._active if self._k - c.k < self._horizon]
        for k in [k for k in self._waiting if k <= self._k]:
            self._queue.extend(self._seen_through(p) for p in self._waiting.pop(k))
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

    def _bound_memory(self) -> None:
        # A track that lives very long (a parked car) would hold its points forever; past
        # max_buffer_scans its oldest scans leave the buffer: into the map if it looks static now,
        # dropped if it looks like a mover.
        for tid, pend in self._pending.items():
            if len(pend.parts) > self.max_buffer_scans:
                k = len(pend.parts) - self.max_buffer_scans
                track = self.tracker.tracks.get(tid)
                dynamic = track is not None and self._is_dynamic(track)
                if dynamic and self._is_thin(pend):
                    dynamic = self._thin_verdict(track, pend)
                if dynamic:
                    pend.points_dropped += sum(len(p.points) for p in pend.parts[:k])
                else:
                    self._commit(pend.parts[:k])
                del pend.parts[:k]

    def _thin_verdict(self, track: Track, pend: _Pending) -> bool:
        """Whether a thin track (most parts on a vertical sheet) that looked dynamic really moved.

        A see-through mesh fence is tracked in pieces that "slide" as the view changes, and later
        rays pass through where they were about half the time, so the motion rule and the usual
        free-space shares take it for a mover. A thin track is a mover only when where it was is
        clearly free (``thin_free_share`` of the free-space votes): a van's flat side leaves its
        place empty, a mesh does not. Its points still go through the see-through test.
        """
        free, occupied, _ = self._evidence(track)
        votes = free + occupied
        return votes >= self.evidence_min_votes and free >= self.thin_free_share * votes

    @staticmethod
    def _is_thin(pend: _Pending) -> bool:
        return len(pend.sheet) >= 3 and 2 * sum(pend.sheet) >= len(pend.sheet)

    def _cut_short(self, track: Track, pend: _Pending) -> bool:
        """Whether a young track that the session's end cut off was on its way (a mover).

        The motion rule needs a track to go farther than its own size, which takes a walker
        about 1.5 s; one that came into view in the session's last second cannot pass it, and
        no later scan looks through where it was. Such a track (at most ``end_max_age`` s old,
        object-sized, not thin) is a mover when it went at least ``end_min_motion`` at
        ``end_min_speed`` or more on average, unless its free-space votes say its old place is
        still occupied.
        """
        cfg = self.tracker.config
        if self.end_min_speed <= 0 or track.hits < cfg.min_hits or len(pend.parts) < 2:
            return False
        age = (pend.parts[-1].stamp_ns - pend.parts[0].stamp_ns) * 1e-9
        if not 0 < age <= self.end_max_age or track.max_side > self.end_max_side or self._is_thin(pend):
            return False
        if track.max_displacement < max(self.end_min_motion, self.end_min_speed * age):
            return False
        return not self._old_place_occupied(track)

    def _end(self, tracks: list[Track], at_end: bool = False) -> None:
        for t in tracks:
            pend = self._pending.pop(t.id, None)
            dynamic = self._is_dynamic(t) or (pend is not None and self._mostly_seen_through(pend))
            if at_end and not dynamic and pend is not None:
                dynamic = self._cut_short(t, pend)
            if dynamic and pend is not None and self._is_thin(pend):
                dynamic = self._thin_verdict(t, pend)
            self._votes.pop(t.id, None)
            if pend is None:
                continue
            if dynamic:
                self.stats.dynamic_tracks += 1
                self.stats.points_removed += pend.points_dropped + sum(len(p.points) for p in pend.parts)
                self.dynamic_track_ids.append(t.id)
                continue
            self.stats.static_tracks += 1
            self._mark_votes_at_end(pend)
            self._commit(self._without_transient(pend.parts))
            if self.collect_objects and not pend.too_big:
                rec = self._object(t, pend)
                if rec is not None:
                    self._objects.append(rec)

    def _mark_votes_at_end(self, pend: _Pending) -> None:
        """Snapshot the see-through votes of a static track's walker-like parts as it ends.

        Votes cast after this (``_seen_through``) judge whether a walker who stood still inside
        the track has left. Not for thin tracks (a mesh fence: see ``_thin_verdict``).
        """
        if self.after_min_free <= 0 or self._is_thin(pend):
            return
        like = [self._walker_like(p.points) for p in pend.parts]
        sized = [w for w, p in zip(like, pend.parts, strict=True) if len(p.points) >= self.thin_min_points]
        # Parts too small to tell are judged by the rest of their track.
        small_ok = len(sized) > 0 and 2 * sum(sized) >= len(sized)
        for p, w in zip(pend.parts, like, strict=True):
            if p.free is not None and w and (len(p.points) >= self.thin_min_points or small_ok):
                p.votes_at_end = (p.free.copy(), p.occupied.copy(), p.n_free.copy())

    def _without_transient(self, parts: list[_Part]) -> list[_Part]:
        """A long-lived static track's parts, their passers-by marked to leave (``transient``).

        A walker merged for seconds with a desk or a shelf rides that object's track, and rays
        toward where it was end on the furniture right behind it, so the see-through test keeps
        it. The object fills the same voxels scan after scan; a passer-by fills each of its
        voxels (and their neighbours) in a few scans only. In a track of at least
        ``transient_min_parts`` scans whose points typically (median) sit in voxel
        neighbourhoods occupied in ``transient_min_median`` of its scans or more, points in
        neighbourhoods occupied in at most ``transient_share`` of that and at most
        ``transient_max_hits`` scans are candidates (the cap: a static thing that came into view
        late fills its voxels in every scan since). In each scan, a blob of them leaves when it
        is walker-like: ``transient_min_points`` or more but at most half the scan's part, at
        most ``split_max_side`` across, ``transient_min_height`` tall, and not a sheet (a wall
        piece seen sliding).
        """
        if self.transient_share <= 0 or len(parts) < self.transient_min_parts:
            return parts
        from chamelion_cli.geometry.voxels import pack_keys, unpack_keys, voxel_coords

        coords = [voxel_coords(p.points, self.acc.voxel) for p in parts]
        per_part = [np.unique(pack_keys(c)) for c in coords]
        keys, hits = np.unique(np.concatenate(per_part), return_counts=True)
        # Most hits over each voxel's 27-neighbourhood: the rings sweep over a surface as the
        # sensor moves, so a static voxel's own count varies more than its neighbourhood's.
        centre = unpack_keys(keys)
        best = hits.copy()
        offsets = np.stack(np.meshgrid(*[[-1, 0, 1]] * 3, indexing="ij"), -1).reshape(-1, 3)
        for off in offsets:
            if not off.any():
                continue
            nk = pack_keys(centre + off)
            i = np.minimum(np.searchsorted(keys, nk), len(keys) - 1)
            best = np.maximum(best, np.where(keys[i] == nk, hits[i], 0))
        per_point = [best[np.searchsorted(keys, pack_keys(c))] for c in coords]
        median = float(np.median(np.concatenate(per_point)))
        if median < self.transient_min_median:
            return parts
        most = min(self.transient_share * median, self.transient_max_hits)
        for p, n in zip(parts, per_point, strict=True):
            cand = np.flatnonzero(n <= most)
            if len(cand) < self.transient_min_points:
                continue
            # Only a walker-sized blob of them is a passer-by; scattered ones are the edges of
            # the object that a few scans caught.
            gone = np.zeros(len(p.points), bool)
            sub = cluster_points(p.points[cand], self.cluster_cell, self.min_cluster_points)
            for blob in describe_clusters(p.points[cand], sub):
                idx = cand[blob.indices]
                if (
                    self.transient_min_points <= len(idx) <= len(p.points) / 2
                    and float(blob.size[2]) >= self.transient_min_height
                    and self._walker_like(p.points[idx])
                ):
                    gone[idx] = True
            if gone.any():
                p.transient = gone  # leaves when the part reaches the map (see _seen_through)
        return parts

    def _walker_like(self, points: np.ndarray) -> bool:
        """Person-sized in plan view (at most ``split_max_side``) and not a sheet."""
        if len(points) == 0:
            return False
        side = float((points[:, :2].max(axis=0) - points[:, :2].min(axis=0)).max())
        if side > self.split_max_side:
            return False
        return len(points) < self.thin_min_points or _thickness(points) >= self.thin_side

    def _object(self, track: Track, pend: _Pending) -> ObjectRecord | None:
        if pend.points_seen < self.object_min_points or len(pend.snapshots) < self.object_min_snapshots:
            return None
        acc = np.concatenate([p.points for p in pend.snapshots])
        lo, hi = acc.min(axis=0), acc.max(axis=0)
        if float((hi - lo).max()) > self.object_max_side:
            return None
        base = np.array([(lo[0] + hi[0]) / 2, (lo[1] + hi[1]) / 2, lo[2]])
        snaps = [
            ObjectSnapshot(
                scan_index=p.scan,
                stamp_ns=p.stamp_ns,
                points=(p.points - base).astype(np.float32),
                sensor_position=p.pose[:3, 3] - base,
                sensor_rotation=p.pose[:3, :3].copy(),
                intensity=p.intensity,
                labels=p.labels,
            )
            for p in pend.snapshots
        ]
        return ObjectRecord(
            object_id=len(self._objects),
            base=base,
            accumulated=(acc - base).astype(np.float32),
            snapshots=snaps,
            points_seen=pend.points_seen,
            track_id=track.id,
        )

    def finish(self) -> None:
        self._end(self.tracker.flush(), at_end=True)
        self._flush(final=True)
        self.stats.extra["ground"] = self.ground_name

    def objects(self) -> list[ObjectRecord]:
        return list(self._objects)
