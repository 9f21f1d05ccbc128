"""Settings of the ``tracking`` removal: one frozen section per stage, each listing the rules it tunes.

Override single values with :func:`dataclasses.replace` or by building only the section that
changes, e.g. ``TrackingConfig(probe=ProbeConfig(enabled=False))``.
"""

from __future__ import annotations

from dataclasses import dataclass, field

from chamelion_cli.mapping.tracking.mot import TrackerConfig

__all__ = [
    "EvidenceConfig",
    "ObjectConfig",
    "ProbeConfig",
    "SegmentConfig",
    "TrackConfig",
    "TrackingConfig",
    "TransientConfig",
]


@dataclass(frozen=True)
class SegmentConfig:
    """Cutting one scan into ground, objects to track and the rest (map frame, z up).

    - Ground is what the segmenter (``ground``: ``travel`` or ``patchwork``, run in map-frame axes
      around the sensor, so tilted mounts work) calls ground, plus every point within
      ``refine_height`` of a local ground-height grid of ``ground_cell`` cells: ground the
      segmenter left out cannot join objects.
    - Nothing above ``max_object_height`` is tracked (ceilings, canopies): it goes straight into
      the map and cannot bridge people to the walls they pass.
    - Clusters form at ``cluster_cell`` (``min_cluster_points`` or more), at the coarser
      ``far_cell`` beyond ``far_range`` (None: one cell everywhere) where the rings spread apart.
    - A cluster wider than ``max_track_side`` is a wall: static. Inside it, pieces at
      ``split_cell`` (None: none) no wider than ``split_max_side`` and at least
      ``split_min_height`` tall are person-sized things standing off it and are tracked.
    - A cluster takes the low points inside its box grown by ``attach_margin`` (feet, wheels):
      down to the ground when its bottom is within ``attach_reach`` of it, else ``attach_below``.
    - A standing one no wider than ``floor_max_side`` also takes the floor-level points (within
      ``ground_tolerance``) right under its box grown by ``floor_margin`` (< 0: off): far out,
      where the floor rings are metres apart, a foot's points are all the floor there is.
    - Walker-sized means no wider than ``split_max_side``; a sheet (a mesh fence piece, a van's
      flat side) is thinner than ``thin_side`` across its main horizontal axis (0: never), told
      apart on ``thin_min_points`` points or more.
    """

    ground: str = "travel"
    ground_cell: float = 1.0
    refine_height: float = 0.2
    ground_tolerance: float = 0.03
    max_object_height: float = 2.3
    cluster_cell: tuple[float, float, float] = (0.25, 0.25, 0.5)
    min_cluster_points: int = 2
    far_range: float | None = 20.0
    far_cell: tuple[float, float, float] = (0.4, 0.4, 1.1)
    max_track_side: float = 8.0
    split_cell: tuple[float, float, float] | None = (0.12, 0.12, 0.5)
    split_max_side: float = 1.2
    split_min_height: float = 0.8
    attach_margin: float = 0.15
    attach_below: float = 0.3
    attach_reach: float = 1.0
    floor_margin: float = 0.05
    floor_max_side: float = 1.2
    thin_side: float = 0.025
    thin_min_points: int = 6


@dataclass(frozen=True)
class TrackConfig:
    """Tracking the clusters (Kalman + Hungarian, ``tracker``) and what a track's end decides.

    - A tracked cluster's points are held in its track's buffer until the track ends: a dynamic
      track's points are dropped, a static track's go into the map (so a voxel stays removable
      after the fact without keeping every scan).
    - Dynamic is the paper's rule: moved farther than its own size after ``tracker.min_hits``
      matches, checked against the free-space evidence (:class:`EvidenceConfig`).
    - A track born next to a mover's detection (boxes within ``fragment_margin``) is a piece of
      the mover cut off (a box's top, a limb) and goes with it.
    - Past ``max_buffer_scans`` a track's oldest scans leave its buffer: into the map if it looks
      static now, dropped if it looks dynamic (a parked car would hold its points forever).
    - A young track cut off by the session's end, before it could go its own size (at most
      ``end_max_age`` s old, no wider than ``end_max_side``, not a sheet), is a mover when it went
      ``end_min_motion`` at ``end_min_speed`` on average (0: off), unless its old place is still
      occupied.
    """

    tracker: TrackerConfig = field(default_factory=TrackerConfig)
    max_buffer_scans: int = 300
    fragment_margin: float = 0.3
    end_min_speed: float = 0.5
    end_min_motion: float = 0.3
    end_max_side: float = 2.0
    end_max_age: float = 2.0


@dataclass(frozen=True)
class EvidenceConfig:
    """Free-space votes on whether a moving-looking track left where it was (``enabled``).

    - Rays of later scans go toward ``points`` samples of the track's points at least ``lag`` s
      old ("near") and of where it was when wholly elsewhere (boxes ``box_margin`` apart: "far";
      a slow car still covers its near old points). Only points ``test_min_height`` above the
      ground are sampled.
    - Once there are ``min_votes`` far votes they decide, else the near ones do. A dynamic track
      whose old place is still occupied (``min_votes`` votes, under ``free_share`` free; under
      ``far_free_share`` for far votes, since a see-through mesh fence passes about half the rays
      there) is a surface seen sliding: static.
    - A track the motion rule did not call dynamic (two movers merged into one box too large for
      it) is a mover when it went ``tracker.min_motion`` and its near votes are ``confirm_share``
      free.
    - A thin track (most of its parts sheets, see :class:`SegmentConfig`) moved only if its old
      place is clearly free (``thin_free_share``): a van's side leaves its place empty, a mesh
      fence does not.
    """

    enabled: bool = True
    lag: float = 0.5
    points: int = 48
    min_votes: int = 8
    free_share: float = 0.3
    far_free_share: float = 0.6
    confirm_share: float = 0.7
    box_margin: float = 0.2
    test_min_height: float = 0.3
    thin_free_share: float = 0.8


@dataclass(frozen=True)
class ProbeConfig:
    """The see-through test, point by point: what the track verdict misses (``enabled``).

    - Every point of a track, every stray non-ground point and (``large``) every point of a
      cluster too large to track is looked up in the range images of the ``window`` scans before
      and after it (every ``stride``-th) and, out to ``long_window``, of every ``long_stride``-th
      (0: none), each vote weighted by the time it stands for. Ground and high points are not.
    - Free: the nearest return within ``h_deg`` by ``v_deg`` (more for sparser beams) of the
      point's direction lies beyond it by more than ``margin`` + ``margin_per_m`` per metre of
      range (the window keeps object edges from voting free); occupied: the return is at it. A
      direction with no return is free with ``empty_is_free`` (None: free, except that
      ``build_map`` says not free when it crops by range: cropped-off returns would look free).
    - A point with ``min_free`` free votes and ``free_share`` of its weighted votes free is
      dropped; with ``part_share`` > 0 only in parts whose votes are that share free. The long
      window clears a walker who stood for seconds: its place was seen through before and after.
    - A track whose voxels are seen through for ``track_share`` of them (0: off) is dynamic.
    - Points wait for their last votes before they reach the map.
    """

    enabled: bool = True
    window: int = 20
    stride: int = 3
    long_window: int = 60
    long_stride: int = 10
    margin: float = 0.2
    margin_per_m: float = 0.015
    h_deg: float = 0.4
    v_deg: float = 1.0
    min_free: int = 2
    free_share: float = 0.6
    part_share: float = 0.0
    track_share: float = 0.5
    large: bool = True
    empty_is_free: bool | None = None


@dataclass(frozen=True)
class TransientConfig:
    """Walkers that a static-looking track took in.

    - Passer-by: in a static track of ``min_parts`` scans or more whose points typically (the
      median) sit in voxel neighbourhoods filled in ``min_median`` of its scans, points whose
      neighbourhoods were filled in at most ``share`` of that median and ``max_hits`` scans
      (``share`` 0: off) leave when, in their scan, they form a walker-like blob: ``min_points``
      or more but at most half the scan's part, ``min_height`` tall, walker-sized, not a sheet.
    - Left after standing: a walker-like part of a static track (not a thin track) leaves when
      the see-through votes cast after the track ended are ``after_free_share`` free (at least
      ``after_min_free`` free votes; 0: off): its place is seen through from then on.
    """

    min_parts: int = 20
    min_median: float = 20.0
    share: float = 0.2
    max_hits: int = 4
    min_points: int = 10
    min_height: float = 0.5
    after_min_free: int = 1
    after_free_share: float = 0.8


@dataclass(frozen=True)
class ObjectConfig:
    """Static tracks kept as objects of the object database (``build-map --objects``).

    - With ``collect``, a static track that saw ``min_points`` points, was never wider than
      ``max_side`` and has ``min_snapshots`` snapshots becomes an object. At most
      ``max_snapshots`` snapshots are kept per track, thinned evenly.
    """

    collect: bool = False
    min_points: int = 1000
    max_side: float = 2.0
    min_snapshots: int = 3
    max_snapshots: int = 200


@dataclass(frozen=True)
class TrackingConfig:
    """Every setting of :class:`~chamelion_cli.mapping.tracking.TrackingRemoval`, by stage."""

    segment: SegmentConfig = field(default_factory=SegmentConfig)
    track: TrackConfig = field(default_factory=TrackConfig)
    evidence: EvidenceConfig = field(default_factory=EvidenceConfig)
    probe: ProbeConfig = field(default_factory=ProbeConfig)
    transient: TransientConfig = field(default_factory=TransientConfig)
    objects: ObjectConfig = field(default_factory=ObjectConfig)
