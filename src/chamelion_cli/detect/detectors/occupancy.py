"""``occupancy``: voxel occupancy differences (after Walcott-Bank et al. 2012).

The prior map and each scan are voxelized on one grid (``voxel`` metres, map side cached in
``prepare``):

* scan side — a scan voxel that no map voxel occupies (its own or, with ``dilate=1``, one of its six
  face neighbours, to absorb grid aliasing) is a positive change, provided the map knows that place
  at all (the map has points in the same ``known_cell`` × ``known_cell`` column): where the prior
  map has no data there is nothing to compare with (``p_change`` 0.5). Confidence is 1 for a voxel
  shared with the map, 0.7 when only a neighbour is, 0 otherwise. Scan points within
  ``ground_clearance`` of the map's ground height in their column count as occupied by the map
  (the far ground of a sparse map is rings, see ``_ground``).
* map side — a map voxel holding scan points (or next to one) is confirmed static. A map voxel with
  no scan points is a negative change only where the scan observed that space: its points were seen
  through by the scan's rays (free-space test in the scan's range image, the same window and
  range-dependent tolerance as ``visibility``; the ray in the point's own pixel must pass within
  ``lateral_abs + lateral_rel * r`` of it, half a voxel by default: a ray through the voxel).
  Otherwise (occluded, outside the field of view, no returns) the voxel gets confidence 0 and the
  map update ignores it.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from chamelion_cli.detect.detectors._ground import MapGround
from chamelion_cli.detect.detectors._kernels import SEEN, frame_ray_pass
from chamelion_cli.detect.detectors.base import DetectionOutput, FrameInput, build_options, register_detector
from chamelion_cli.geometry.range_image import RangeImage, RangeImageSpec
from chamelion_cli.geometry.voxels import lookup_keys, pack_keys, unpack_keys, voxel_coords

if TYPE_CHECKING:
    from chamelion_cli.detect.config import DetectConfig
    from chamelion_cli.types import PriorMap

__all__ = ["OccupancyDetector", "OccupancyOptions"]

_FACES = np.array(
    [[0, 0, 0], [1, 0, 0], [-1, 0, 0], [0, 1, 0], [0, -1, 0], [0, 0, 1], [0, 0, -1]], dtype=np.int64
)


@dataclass(frozen=True)
class OccupancyOptions:
    """Tunable options of the occupancy detector (``--opt key=value`` on the command line)."""

    voxel: float = 0.3
    dilate: int = 1
    known_cell: float = 2.0
    h_res_deg: float = 0.4
    v_res_deg: float = 0.4
    window_h_deg: float = 0.6
    window_v_deg: float = 2.4
    tol_abs: float = 0.3
    tol_rel: float = 0.01
    ground_clearance: float = 0.2
    ground_cell: float = 1.0
    require_ray: bool = True
    lateral_abs: float = 0.15  # half a voxel: a ray through the voxel frees it
    lateral_rel: float = 0.0015

    def __post_init__(self) -> None:
        if self.voxel <= 0 or self.known_cell <= 0:
            raise ValueError("voxel and known_cell must be positive")
        if self.dilate not in (0, 1):
            raise ValueError("dilate must be 0 or 1")
        RangeImageSpec(self.h_res_deg, self.v_res_deg, -90.0, 90.0)  # refuses a grid of gigabytes


@register_detector
class OccupancyDetector:
    """Voxel occupancy comparison with a ray free-space test (see the module docstring)."""

    name = "occupancy"

    def __init__(self, **options: object) -> None:
        self.options: OccupancyOptions = build_options(OccupancyOptions, dict(options), self.name)
        self._config: DetectConfig | None = None
        self._map_keys = np.zeros(0, dtype=np.int64)
        self._map_voxel = np.zeros(0, dtype=np.int64)
        self._known = np.zeros(0, dtype=np.int64)
        self._ground: MapGround | None = None

    def prepare(self, prior_map: PriorMap, config: DetectConfig) -> None:
        """Voxelize the whole prior map once: sorted voxel keys, each point's voxel, known columns."""
        o = self.options
        self._config = config
        pts = np.asarray(prior_map.points, dtype=np.float64)
        if len(pts) == 0:
            return
        keys = pack_keys(voxel_coords(pts, o.voxel))
        self._map_keys, inv = np.unique(keys, return_inverse=True)
        self._map_voxel = inv.reshape(-1).astype(np.int64)
        cells = np.floor(pts[:, :2] / o.known_cell).astype(np.int64)
        self._known = np.unique(pack_keys(np.c_[cells, np.zeros(len(cells), np.int64)]))
        self._ground = MapGround(pts, o.ground_cell) if o.ground_clearance > 0 else None

    def _neighbour_hits(self, coords: np.ndarray, table: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """For voxel coords: found in ``table`` as is, and found in a face neighbour."""
        own = lookup_keys(table, pack_keys(coords)) >= 0
        near = np.zeros_like(own)
        if self.options.dilate:
            for off in _FACES[1:]:
                near |= lookup_keys(table, pack_keys(coords + off)) >= 0
        return own, near

    def detect(self, frame: FrameInput) -> DetectionOutput:
        """Voxel comparison of one scan with its local map crop."""
        o = self.options
        cfg = self._config
        assert cfg is not None, "prepare() runs before detect()"
        n, k = frame.num_points, frame.num_map_points
        p_change = np.full(n, 0.5, dtype=np.float32)
        confidence = np.zeros(n, dtype=np.float32)
        p_removed = np.full(k, 0.5, dtype=np.float32)
        map_conf = np.zeros(k, dtype=np.float32)
        vi = np.flatnonzero(frame.valid)
        if vi.size == 0:
            return DetectionOutput(p_change, confidence, p_removed, map_conf)

        # --- scan side: voxels the map does not occupy.
        scoords = voxel_coords(frame.points_map[vi], o.voxel)
        skeys, sinv = np.unique(pack_keys(scoords), return_inverse=True)
        sinv = sinv.reshape(-1)
        ucoords = unpack_keys(skeys)
        own, near = self._neighbour_hits(ucoords, self._map_keys)
        cells = np.floor(ucoords[:, :2] * o.voxel / o.known_cell + 1e-9).astype(np.int64)
        known = lookup_keys(self._known, pack_keys(np.c_[cells, np.zeros(len(cells), np.int64)])) >= 0
        vox_p = np.where(own, 0.05, np.where(near, 0.2, np.where(known, 0.9, 0.5)))
        vox_c = np.where(own, 1.0, np.where(near, 0.7, 0.0))
        p_change[vi] = vox_p[sinv]
        confidence[vi] = vox_c[sinv]
        if self._ground is not None:
            # sparse far ground of the map: a later scan's rings fall between its rings (see _ground)
            on_ground = self._ground.near_ground(frame.points_map[vi], o.ground_clearance)
            p_change[vi[on_ground]] = 0.05
            confidence[vi[on_ground]] = 1.0

        # --- map side: voxels without scan points that the scan's rays passed through.
        if k and self._map_keys.size:
            spec = RangeImageSpec.fit(
                frame.points[vi], o.h_res_deg, o.v_res_deg, min_range=cfg.min_range, max_range=cfg.max_range
            )
            scan_img = RangeImage.from_points(frame.points, spec, frame.valid)
            _flat, _rng, state, _margin = frame_ray_pass(
                frame.map_points, frame.pose, frame.points, scan_img, o
            )
            seen = state == SEEN
            nvox = self._map_keys.size
            local_vox = self._map_voxel[frame.map_indices]
            # map voxels holding scan points, or face neighbours of scan voxels
            occupied = np.zeros(nvox, dtype=bool)
            offsets = _FACES if o.dilate else _FACES[:1]
            for off in offsets:
                idx = lookup_keys(self._map_keys, pack_keys(ucoords + off))
                occupied[idx[idx >= 0]] = True
            free = np.bincount(local_vox[seen], minlength=nvox) > 0
            v_occ = occupied[local_vox]
            v_free = free[local_vox] & ~v_occ
            p_removed = np.where(v_occ, 0.1, np.where(v_free, 0.85, 0.5)).astype(np.float32)
            map_conf = np.where(v_occ | v_free, 1.0, 0.0).astype(np.float32)
        return DetectionOutput(p_change, confidence, p_removed, map_conf)
