"""``visibility``: change detection by comparing along rays (after Underwood et al. 2013 / LT-mapper).

Both the scan and the local map are projected into the scan's spherical range image
(:mod:`chamelion_cli.geometry.range_image`, min-range z-buffers), then compared per ray:

* map side — a map point lying clearly in front of what the scan sees along the same rays was
  seen through, so it is gone (``p_removed`` high, confident). To be "seen through" every return in
  a window of ±``window_v_deg`` × ±``window_h_deg`` around the map point's ray must lie beyond it
  (by a range-dependent tolerance). The window is what keeps ground and other surfaces at grazing
  incidence from being "seen through" between two beams: the next beam down hits the ground in front
  of such a point. With ``require_ray`` a ray must also pass the point itself: the return in its own
  pixel runs within ``lateral_abs + lateral_rel * r`` of it (thin wires sit between rays). And a map
  point whose ``support_voxel`` voxel holds scan points of this frame is never "seen through": a
  mesh fence is seen through and hit at once. A return at the map point's range (within tolerance)
  confirms it (static, confident); a return in front of it occludes it (no evidence, confidence 0),
  as do an empty window and points outside the scan's field of view or range. ``p_hit`` and
  ``p_seen``..``p_seen_max`` are the observation probabilities handed to the map update; a hit
  weighs as much as the most confident see-through.
* scan side — a scan point lying clearly in front of the map surface along its ray (the map's
  z-buffer, window ±``map_window_deg``) is new, graded by its distance to the nearest prior-map
  point. The confidence is the paper's cross-visibility: 1 where a prior-map point lies within
  ``static_dist``, decaying exponentially (scale ``conf_decay``) with the distance, so a point the
  map explains is never called new. A scan point behind the map surface (the map could not see it)
  or with no map along its ray has nothing to compare with: ``p_change`` 0.5, i.e. not a change.
  A scan point within ``ground_clearance`` of the map's ground height in its column is explained by
  the map (the far ground of a sparse map is rings, see ``_ground``). With ``unseen_known``, a scan
  point with no map surface along its ray at all, far from every map point, in a column where the
  map has ground, is new (``p_change`` 0.6): the map saw that place, and nothing stood there.

Tolerances grow with range: ``tol(r) = tol_abs + tol_rel * r`` (range noise plus the footprint of a
pixel at distance r).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from chamelion_cli.detect.detectors._ground import MapGround
from chamelion_cli.detect.detectors._kernels import frame_ray_pass, observation, zbuffer
from chamelion_cli.detect.detectors.base import DetectionOutput, FrameInput, build_options, register_detector
from chamelion_cli.geometry.range_image import RangeImage, RangeImageSpec, project
from chamelion_cli.geometry.voxels import lookup_keys, pack_keys, voxel_coords

if TYPE_CHECKING:
    from pykdtree.kdtree import KDTree

    from chamelion_cli.detect.config import DetectConfig
    from chamelion_cli.types import PriorMap

__all__ = ["VisibilityDetector", "VisibilityOptions", "nearest_map_distance", "ray_compare_map"]


@dataclass(frozen=True)
class VisibilityOptions:
    """Tunable options of the visibility detector (``--opt key=value`` on the command line)."""

    h_res_deg: float = 0.4
    v_res_deg: float = 0.4
    window_h_deg: float = 0.6
    window_v_deg: float = 2.4
    map_window_deg: float = 0.0
    tol_abs: float = 0.3
    tol_rel: float = 0.01
    static_dist: float = 0.15
    conf_decay: float = 0.1
    max_nn_dist: float = 1.0
    ground_clearance: float = 0.2
    ground_cell: float = 1.0
    require_ray: bool = True
    lateral_abs: float = 0.05
    support_voxel: float = 0.2
    unseen_known: bool = True
    # observation probabilities of "gone": a hit weighs as much as the most confident see-through, so
    # a see-through surface hit as often as it is seen through stays
    p_hit: float = 0.1
    p_seen: float = 0.6
    p_seen_max: float = 0.8
    lateral_rel: float = 0.0015

    def __post_init__(self) -> None:
        for name in ("h_res_deg", "v_res_deg", "tol_abs", "static_dist", "conf_decay", "max_nn_dist"):
            if getattr(self, name) <= 0:
                raise ValueError(f"{name} must be positive")
        RangeImageSpec(self.h_res_deg, self.v_res_deg, -90.0, 90.0)  # refuses a grid of gigabytes


def cross_visibility(dist: np.ndarray, static_dist: float, decay: float) -> np.ndarray:
    """The paper's confidence shape: 1 up to ``static_dist``, then exp(-(d - static_dist) / decay)."""
    d = np.asarray(dist, dtype=np.float64)
    with np.errstate(over="ignore", invalid="ignore"):
        c = np.exp(-(d - static_dist) / decay)
    c = np.where(d <= static_dist, 1.0, c)
    return np.nan_to_num(c, nan=0.0, posinf=1.0, neginf=0.0).astype(np.float32)


def nearest_map_distance(tree: KDTree | None, points: np.ndarray, max_dist: float) -> np.ndarray:
    """Distance of each point to the nearest prior-map point (inf beyond ``max_dist``)."""
    n = len(points)
    if tree is None or n == 0:
        return np.full(n, np.inf, dtype=np.float32)
    dist, _ = tree.query(np.ascontiguousarray(points, dtype=np.float32), k=1, distance_upper_bound=max_dist)
    return np.asarray(dist, dtype=np.float32)


def ray_compare_map(
    scan_img: RangeImage,
    projection: tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray],
    window_h_deg: float,
    window_v_deg: float,
    tol_abs: float,
    tol_rel: float,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Classify points (given by their :func:`project` result on ``scan_img``'s grid) against the
    scan's rays.

    Returns ``(seen_through, hit, occluded, margin)``: ``seen_through`` — every return in the window
    lies beyond the point by more than ``tol(r)`` (and there is at least one); ``hit`` — the point's
    own pixel holds a return within ``tol(r)`` of its range; ``occluded`` — that return lies in front
    of it. ``margin`` (float32) is how far beyond the point the nearest return of the window lies, in
    units of ``tol(r)`` (0 where not seen through).
    """
    row, col, rng, inside = projection
    tol = tol_abs + tol_rel * rng
    own = scan_img.ranges[row, col]
    wmin = scan_img.min_filter(window_h_deg, window_v_deg)[row, col]
    with np.errstate(invalid="ignore"):
        seen = inside & np.isfinite(wmin) & (wmin > rng + tol)
        hit = inside & np.isfinite(own) & (np.abs(own - rng) <= tol)
        occluded = inside & np.isfinite(own) & (own < rng - tol)
        margin = np.where(seen, (wmin - rng) / tol, 0.0).astype(np.float32)
    return seen, hit, occluded, margin


@register_detector
class VisibilityDetector:
    """Ray-based change detection against the prior map (see the module docstring)."""

    name = "visibility"

    def __init__(self, **options: object) -> None:
        self.options: VisibilityOptions = build_options(VisibilityOptions, dict(options), self.name)
        self._tree: KDTree | None = None
        self._config: DetectConfig | None = None

    def prepare(self, prior_map: PriorMap, config: DetectConfig) -> None:
        """Build the k-d tree over the whole prior map once (map-side work cached across frames)."""
        from pykdtree.kdtree import KDTree

        self._config = config
        pts = np.ascontiguousarray(prior_map.points, dtype=np.float32)
        self._tree = KDTree(pts) if len(pts) else None
        self._ground = MapGround(pts, self.options.ground_cell) if self.options.ground_clearance > 0 else None
        self._support = None
        if self.options.support_voxel > 0 and len(pts):
            keys = pack_keys(voxel_coords(pts, self.options.support_voxel))
            vkeys, inv = np.unique(keys, return_inverse=True)
            # map voxel keys, each point's voxel, and a reusable "holds scan points now" flag per voxel
            self._support = (vkeys, inv.reshape(-1).astype(np.int64), np.zeros(len(vkeys), dtype=bool))

    def detect(self, frame: FrameInput) -> DetectionOutput:
        """Per-ray comparison of one scan with its local map crop."""
        o = self.options
        cfg = self._config
        assert cfg is not None, "prepare() runs before detect()"
        n, k = frame.num_points, frame.num_map_points
        p_change = np.full(n, 0.5, dtype=np.float32)
        confidence = np.zeros(n, dtype=np.float32)
        p_removed = np.full(k, 0.5, dtype=np.float32)
        map_conf = np.zeros(k, dtype=np.float32)
        valid = frame.valid
        if not valid.any():
            return DetectionOutput(p_change, confidence, p_removed, map_conf)
        spec = RangeImageSpec.fit(
            frame.points[valid], o.h_res_deg, o.v_res_deg, min_range=cfg.min_range, max_range=cfg.max_range
        )
        scan_proj = project(frame.points, spec)
        scan_img = RangeImage.from_points(frame.points, spec, valid, projection=scan_proj)

        # --- map side: seen through = gone, hit = still there, anything else = no evidence.
        map_img = None
        if k:
            flat, rng_m, state, margin = frame_ray_pass(
                frame.map_points, frame.pose, frame.points, scan_img, o
            )
            supported = np.zeros(k, dtype=bool)
            if self._support is not None:
                # a see-through surface (mesh fence, frame) is seen through *and* hit: a map point
                # whose voxel holds scan points of this frame is not gone, whatever its own ray says
                vkeys, vox, flag = self._support
                skeys = pack_keys(voxel_coords(frame.points_map[valid], o.support_voxel))
                touched = lookup_keys(vkeys, skeys)
                touched = touched[touched >= 0]
                flag[touched] = True
                supported = flag[vox[frame.map_indices]]
                flag[touched] = False
            p_removed, map_conf = observation(state, margin, supported, o.p_hit, o.p_seen, o.p_seen_max)
            map_img = RangeImage(
                spec, zbuffer(flat, rng_m, spec.height, spec.width), np.empty((0, 0), np.int64)
            )

        # --- scan side: in front of the map surface and far from any map point = new.
        vi = np.flatnonzero(valid)
        on_ground = np.zeros(vi.size, dtype=bool)
        if self._ground is not None:
            # sparse far ground of the map: a later scan's rings fall between its rings (see _ground)
            on_ground = self._ground.near_ground(frame.points_map[vi], o.ground_clearance)
        # ground points are explained already: the k-d tree only sees the rest (often half the scan)
        dist = np.zeros(vi.size, dtype=np.float32)
        off = np.flatnonzero(~on_ground)
        dist[off] = nearest_map_distance(self._tree, frame.points_map[vi[off]], o.max_nn_dist)
        conf = cross_visibility(dist, o.static_dist, o.conf_decay)
        pc = np.full(vi.size, 0.5, dtype=np.float32)
        if map_img is not None:
            mmin = map_img.min_filter(o.map_window_deg, o.map_window_deg)
            row, col, rng = scan_proj[0][vi], scan_proj[1][vi], scan_proj[2][vi]
            tol = o.tol_abs + o.tol_rel * rng
            m = mmin[row, col]
            with np.errstate(invalid="ignore"):
                front = np.isfinite(m) & (m > rng + tol)
            # distance to the map beyond static_dist grades how sure "new" is (0..0.5 m -> 0.6..0.95)
            grade = np.clip((dist - o.static_dist) / 0.5, 0.0, 1.0)
            pc = np.where(front, 0.6 + 0.35 * grade, 0.5)
            if o.unseen_known and self._ground is not None:
                # no map surface along the ray at all, far from every map point, but in a column
                # where the map has ground: the map saw that place and nothing stood there
                with np.errstate(invalid="ignore"):
                    nomap = ~np.isfinite(m) & (dist > o.static_dist + 2 * o.conf_decay)
                known = np.isfinite(self._ground.at(frame.points_map[vi]))
                pc = np.where(nomap & known, np.float32(0.6), pc)
        explained = (dist <= o.static_dist) | on_ground
        pc = np.where(explained, 0.05, pc)
        p_change[vi] = pc
        confidence[vi] = conf
        return DetectionOutput(p_change, confidence, p_removed, map_conf)
