"""The options of one detect run, and the only place their defaults are written.

:class:`DetectConfig` is what the streaming loop and every detector see (run.json and the bag
metadata record its effective values); :class:`MapUpdateConfig` is the part the log-odds filter
takes (:mod:`chamelion_cli.detect.map_update`). The command line reads its defaults from these
fields, so this module stays free of numpy: ``chamelion --help`` imports it.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping
from dataclasses import asdict, dataclass, field, fields
from types import MappingProxyType
from typing import Any

from chamelion_cli.detect.detectors import DEFAULT_METHOD
from chamelion_cli.errors import InputError

__all__ = ["FALLBACK", "RECOMMENDABLE", "DetectConfig", "DynamicConfig", "InsertConfig", "MapUpdateConfig"]


@dataclass(frozen=True)
class MapUpdateConfig:
    """Options of the log-odds filter.

    ``prior``: prior probability that a map point is gone (``l_0 = logit(prior)``), must be in
    (0, 0.5] so an unobserved point is kept. ``tau_map``: an observation counts only where its
    confidence exceeds this. ``clamp_min``/``clamp_max``: bounds on the log-odds (None: unbounded).
    ``obs_min``/``obs_max``: bounds on one observation's P(gone), with
    ``0 <= obs_min < prior < obs_max <= 1`` so both kinds of vote still count. Raises ValueError.
    """

    prior: float = 0.4
    tau_map: float = 0.5
    clamp_min: float | None = -2.0
    clamp_max: float | None = 3.5
    obs_min: float = 0.0
    obs_max: float = 1.0

    def __post_init__(self) -> None:
        if not 0.0 < self.prior <= 0.5:
            raise ValueError(f"map prior must be in (0, 0.5], got {self.prior}")
        if not 0.0 <= self.tau_map <= 1.0:
            raise ValueError(f"tau_map must be in [0, 1], got {self.tau_map}")
        if not 0.0 <= self.obs_min < self.prior < self.obs_max <= 1.0:
            raise ValueError(
                f"need 0 <= obs_min < prior < obs_max <= 1, got obs_min {self.obs_min}, prior {self.prior}, "
                f"obs_max {self.obs_max}"
            )
        if self.clamp_min is not None and self.clamp_max is not None and self.clamp_min >= self.clamp_max:
            raise ValueError("clamp_min must be below clamp_max")
        # the filter's own logit (it clips p away from 0 and 1): the bounds are checked against
        # the very l_0 the filter starts from; imported here so that this module needs no numpy
        from chamelion_cli.detect.map_update import logit

        l0 = float(logit(self.prior))
        if self.clamp_min is not None and self.clamp_min > l0:
            raise ValueError(f"clamp_min {self.clamp_min} lies above the prior log-odds {l0:.3f}")
        if self.clamp_max is not None and self.clamp_max < l0:
            raise ValueError(f"clamp_max {self.clamp_max} lies below the prior log-odds {l0:.3f}")


@dataclass(frozen=True)
class DynamicConfig:
    """The rules of the streaming high-dynamic flagger (:mod:`chamelion_cli.detect.dynamic`).

    A track (``build-map``'s segmentation and tracker, run on each scan) is moving once it was
    matched ``min_hits`` times, its box centre has gone ``min_motion`` from where it was first
    seen, and the plan-view box around all its detections so far is wider than its widest
    detection by more than ``size_share`` times that width; a track born touching a moving one's
    box (within ``fragment_margin``) is a piece of it. Points of moving tracks within
    ``map_explained`` of a prior-map point are not flagged.
    """

    # Three matches: a single wrong association (two objects passing close) can make one jump,
    # but not three in a row, and by then the Kalman filter has a velocity.
    min_hits: int = 3
    # Pose error is centimetres; what moves a static object's box centre is which of its sides
    # the rings happen to cut: about one ring spacing at 20 m (0.35 m for 1 degree beams).
    min_motion: float = 0.5
    # Every view of a static object lies within the object, so the ground its track covers stays
    # its own width (the paper's "moved farther than its own size", robust to an object that
    # grows from a sliver as it comes into view); a walker covers its width again within a second.
    size_share: float = 1.0
    # An arm or a head cut off a walker lies within a hand's width of its box.
    fragment_margin: float = 0.3
    # A point this close to a prior-map point lies on a surface the map holds: the static world
    # (a desk a walker brushed past and was clustered with), never flagged. One and a half map
    # voxels (0.1 m): a surface point is at most about a voxel from the map's point for it.
    map_explained: float = 0.15


@dataclass(frozen=True)
class InsertConfig:
    """Options of the insertion map (:mod:`chamelion_cli.detect.map_insert`), as
    :meth:`DetectConfig.insert_config` takes them from the ``insert*`` fields (meaning there).
    ``enabled`` False: the map only records what the session saw empty, nothing is inserted."""

    enabled: bool
    hit: float
    miss: float
    threshold: float
    clamp: float
    cell: float


# The DetectConfig fields a detector may recommend values for (the learned model's checkpoint
# records them): None in a DetectConfig means "the detector's recommended value, else FALLBACK".
RECOMMENDABLE = ("tau_scan", "tau_change", "tau_map", "obs_min", "obs_max", "fuse_scan", "fuse_map")

# What a recommendable field takes where neither the caller nor the detector gave a value: the
# paper's scan rule (the class head's argmax, gated at 0.5), the log-odds filter's own defaults,
# and no evidence fusion.
FALLBACK: Mapping[str, float] = MappingProxyType(
    {
        "tau_scan": 0.5,
        "tau_change": 0.5,
        "tau_map": MapUpdateConfig.tau_map,
        "obs_min": MapUpdateConfig.obs_min,
        "obs_max": MapUpdateConfig.obs_max,
        "fuse_scan": 0.0,
        "fuse_map": 0.0,
    }
)


@dataclass
class DetectConfig:
    """Options of the streaming loop that every detector sees.

    ``method``: the detector's name; ``options``: its own options (validated by the detector).
    Ranges are in metres from the sensor. ``min_range``/``max_range`` bound the scan points that
    are judged (others are 255) and the map crop. ``crop_z_min``/``crop_z_max`` is the height window
    of the map crop relative to the sensor (map frame z). ``tau_scan``, ``tau_change``: a scan
    point is a positive change iff ``p_change > tau_change`` and ``confidence < tau_scan``.
    ``tau_map``, ``prior``, ``clamp_min``/``clamp_max``, ``obs_min``/``obs_max``: the log-odds map
    update (:class:`MapUpdateConfig`).
    ``fuse_scan``, ``fuse_map``: evidence fusion with the ``visibility`` detector run on the same
    frame (:mod:`chamelion_cli.detect.evidence`): a scan point's P(change) becomes
    ``(1 - fuse_scan) * p + fuse_scan * p_visibility``, and the visibility detector's confident map
    observations are folded into the same log-odds filter with weight ``fuse_map`` (0, 0: off),
    only for map points within ``fuse_map_range`` of the sensor (0: no limit).
    ``publish_every``: also publish the updated map every K scans (0: only at the end).
    ``dynamic``: flag the points of moving things (walkers, vehicles) as 251, never judged as
    changes (:mod:`chamelion_cli.detect.dynamic`, rules in
    :class:`DynamicConfig`); map points within ``dynamic_reach`` of their points get no
    evidence from that scan; a scan's labels come out ``lookahead`` scans after it was read. Off
    by default: in cluttered rooms the tracker hops between neighbouring detections and flags
    new objects as moving (docs/benchmarks.md, "High-dynamic flagging"), and it costs time every
    scan; ``--dynamic`` turns it on.
    ``insert``: grow the updated map with positive changes confirmed over several scans (off by
    default: without ``dynamic`` the walkers a scan calls new would enter the map; ``chamelion
    track`` turns both on)
    (:mod:`chamelion_cli.detect.map_insert`): per free-space voxel a log-odds of existence rises by
    ``insert_hit`` for each scan that sees a positive-change point in it, falls by ``insert_miss``
    for each scan whose ray passes through it, stays within ``[0, insert_clamp]``, and the voxel's
    points (one per ``insert_voxel`` cell) are inserted where it ends at ``insert_threshold`` or more.
    ``keyframe_distance`` (0: off): the detector runs on keyframes only, a scan where the sensor
    has moved ``keyframe_distance`` or turned ``keyframe_angle`` degrees since the last keyframe,
    or ``keyframe_interval`` seconds have passed, or fewer than ``keyframe_coverage`` of its points
    lie within ``keyframe_reach`` of the keyframe's; the scans between take the keyframe's results
    carried through the map frame (scan points: its nearest point's within ``keyframe_reach``;
    map points: the keyframe's own evidence on them), and the fused visibility detector still
    runs on every scan (:meth:`~chamelion_cli.detect.processor.FrameProcessor.conclude`).

    The :data:`RECOMMENDABLE` fields may be None: the detector's recommended value, else
    :data:`FALLBACK` (:meth:`resolved` fills them in; the loop always runs on a resolved config).
    Raises InputError for values out of range (``max_range`` above
    :data:`~chamelion_cli.geometry.local_frame.MAX_SENSOR_RANGE` included).
    """

    method: str = DEFAULT_METHOD
    min_range: float = 0.5
    max_range: float = 50.0
    crop_z_min: float = -10.0
    crop_z_max: float = 10.0
    tau_scan: float | None = None
    tau_change: float | None = None
    tau_map: float | None = None
    prior: float = MapUpdateConfig.prior
    clamp_min: float | None = MapUpdateConfig.clamp_min
    clamp_max: float | None = MapUpdateConfig.clamp_max
    obs_min: float | None = None
    obs_max: float | None = None
    fuse_scan: float | None = None
    fuse_map: float | None = None
    fuse_map_range: float = 20.0
    publish_every: int = 0
    dynamic: bool = False
    # Map points this close to a moving scan point get no evidence from the scan: the distance
    # within which a scan point explains a map point (the visibility detector's static_dist).
    # Not more: the floor a walker stands on is there, and its feet are within a hand of it.
    dynamic_reach: float = 0.15
    # Scans held back for the flagger: a walker (about 1 m/s, 0.6 m wide) is seen moving about
    # 0.7 s after its track starts, so a second at 10 Hz gives its first scans their flag too.
    lookahead: int = 10
    insert: bool = False
    # The evidence scale: one scan's sighting. The others are in its units (docs/benchmarks.md,
    # "Growing the map": chosen on the tuning seeds).
    insert_hit: float = 1.0
    insert_miss: float = 1.0
    insert_threshold: float = 6.0
    insert_clamp: float = 12.0
    # build-map's default voxel: inserted points are as dense as the prior map's own.
    insert_voxel: float = 0.1
    # Keyframes (0: the detector runs on every scan): it runs once the sensor has moved this far
    # since the last scan it ran on. Chosen by measurement (docs/benchmarks.md, "Keyframes").
    keyframe_distance: float = 0.0
    # ... or turned this far (deg): a solid-state sensor's ~70 deg cone sweeps new ground into view
    # as it turns; 10 deg is a seventh of it. A spinning sensor's view does not change with yaw.
    keyframe_angle: float = 10.0
    # ... or this long has passed (s): labels carried over are at most this old (a sensor standing
    # still sees the same place, but what parks or leaves in front of it shows within a second).
    keyframe_interval: float = 1.0
    # A scan point takes the result of the keyframe's nearest point within this reach (m): one
    # voxel of the shipped network (0.2 m), whose outputs are per voxel; farther points (places the
    # keyframe did not see) are not called new until the next keyframe.
    keyframe_reach: float = 0.2
    # ... or when fewer than this share of a scan's points lie within keyframe_reach of the
    # keyframe's, i.e. could take its results: a solid-state sensor's pattern never repeats, so
    # there carrying would leave most points unjudged (docs/benchmarks.md, "Keyframes"). Not swept:
    # 0.8 is the one value measured (it made every solid-state scan a keyframe, as it must).
    keyframe_coverage: float = 0.8
    options: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        if not (0.0 <= self.min_range < self.max_range) or not math.isfinite(self.max_range):
            raise InputError(f"need 0 <= min_range < max_range < inf, got {self.min_range}, {self.max_range}")
        # imported here: this module stays free of numpy for `chamelion --help`
        from chamelion_cli.geometry.local_frame import MAX_SENSOR_RANGE

        if self.max_range > MAX_SENSOR_RANGE:  # no return comes from farther (its reason is stated there)
            raise InputError(
                f"max_range {self.max_range:g} m is beyond any LiDAR's reach (at most {MAX_SENSOR_RANGE:g} m)"
            )
        if self.crop_z_min >= self.crop_z_max:
            raise InputError("crop_z_min must be below crop_z_max")
        for name in ("tau_scan", "tau_change", "tau_map"):
            value = getattr(self, name)
            if value is not None and not 0.0 <= value <= 1.0:
                raise InputError(f"{name} must be in [0, 1], got {value}")
        if self.fuse_scan is not None and not 0.0 <= self.fuse_scan <= 1.0:
            raise InputError(f"fuse_scan must be in [0, 1], got {self.fuse_scan}")
        if self.fuse_map is not None and not (math.isfinite(self.fuse_map) and 0.0 <= self.fuse_map <= 10.0):
            raise InputError(f"fuse_map must be in [0, 10], got {self.fuse_map}")
        if not (math.isfinite(self.fuse_map_range) and self.fuse_map_range >= 0.0):
            raise InputError(f"fuse_map_range must be >= 0 m (0: no limit), got {self.fuse_map_range}")
        if self.publish_every < 0:
            raise InputError("publish_every must be >= 0")
        if self.lookahead < 0:
            raise InputError(f"lookahead must be >= 0 scans, got {self.lookahead}")
        for name in ("insert_hit", "insert_miss", "insert_threshold", "insert_clamp", "insert_voxel"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0):
                raise InputError(f"{name} must be positive, got {value}")
        if not 0.0 <= self.keyframe_coverage <= 1.0:
            raise InputError(f"keyframe_coverage must be in [0, 1], got {self.keyframe_coverage}")
        for name in ("keyframe_distance", "keyframe_angle", "keyframe_interval", "keyframe_reach"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value >= 0):
                raise InputError(f"{name} must be >= 0, got {value}")
        if self.insert_threshold > self.insert_clamp:
            raise InputError(
                f"insert_threshold {self.insert_threshold:g} lies above insert_clamp {self.insert_clamp:g}: "
                "nothing could be inserted"
            )
        # Fields left to the detector are checked with FALLBACK's values here, the widest (no
        # bounds), so this rejects only what no recommendation could make valid; resolved()
        # checks the final values again.
        try:
            self.map_update()
        except ValueError as exc:
            raise InputError(str(exc)) from exc

    @classmethod
    def default(cls, name: str) -> Any:
        """The default of field ``name`` (for a recommendable field: its :data:`FALLBACK`)."""
        if name in FALLBACK:
            return FALLBACK[name]
        spec = {f.name: f for f in fields(cls)}[name]
        if spec.default is dataclasses.MISSING:
            raise KeyError(f"{name} has no plain default")
        return spec.default

    def value(self, name: str) -> Any:
        """Field ``name``'s value, :data:`FALLBACK` for a recommendable one left unset."""
        got = getattr(self, name)
        return FALLBACK[name] if got is None and name in FALLBACK else got

    def resolved_value(self, name: str) -> float:
        """Recommendable field ``name`` of a resolved config; raises ValueError where it is unset."""
        got = getattr(self, name)
        if got is None:
            raise ValueError(f"{name} is unset: resolve the config first (DetectConfig.resolved)")
        return float(got)

    def resolved(self, recommended: Mapping[str, float] | None = None) -> DetectConfig:
        """A copy with every unset recommendable field taken from ``recommended``, else FALLBACK."""
        rec = recommended or {}
        values: dict[str, Any] = {
            name: rec.get(name, FALLBACK[name]) if getattr(self, name) is None else getattr(self, name)
            for name in RECOMMENDABLE
        }
        return dataclasses.replace(self, **values)

    def map_update(self) -> MapUpdateConfig:
        """The log-odds filter options (unset recommendable fields at their FALLBACK)."""
        return MapUpdateConfig(
            prior=self.prior,
            tau_map=self.value("tau_map"),
            clamp_min=self.clamp_min,
            clamp_max=self.clamp_max,
            obs_min=self.value("obs_min"),
            obs_max=self.value("obs_max"),
        )

    def insert_config(self) -> InsertConfig:
        """The insertion map's options (:mod:`chamelion_cli.detect.map_insert`)."""
        return InsertConfig(
            enabled=self.insert,
            hit=self.insert_hit,
            miss=self.insert_miss,
            threshold=self.insert_threshold,
            clamp=self.insert_clamp,
            cell=self.insert_voxel,
        )

    def to_dict(self) -> dict[str, Any]:
        """Plain JSON-ready dict."""
        return asdict(self)
