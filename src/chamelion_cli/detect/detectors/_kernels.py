# ruff: noqa: RUF046  (explicit int() keeps the numba kernels typed the same under any numba version)
"""Fused numba kernels for the map side of the ray tests (the per-frame hot loop).

The map side touches every point of the local crop (10^5 to 10^6 per frame): transform to the
sensor frame, spherical projection, lookup in the scan's range images and the comparison. In numpy
that is some twenty passes over the crop with temporaries; one fused pass is several times faster.
Semantics are exactly those of :func:`chamelion_cli.geometry.range_image.project` followed by
:func:`chamelion_cli.detect.detectors.visibility.ray_compare_map` (tested against them).
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING, Protocol

import numpy as np

from chamelion_cli.geometry._jit import njit_cached

if TYPE_CHECKING:
    from chamelion_cli.geometry.range_image import RangeImage, RangeImageSpec

__all__ = ["HIT", "NONE", "OCCLUDED", "SEEN", "map_ray_pass"]

NONE, SEEN, HIT, OCCLUDED = 0, 1, 2, 3
_DEG = 180.0 / math.pi


# No fastmath: its no-inf/no-NaN assumption would turn the "empty pixel" (inf) tests into always-true.
# Serial on purpose: on a small machine that other jobs load, a parallel loop is slower end to end
# (its threads wait on each other whenever one is descheduled), and it compiles several times slower.
@njit_cached()
def _map_ray_pass(pts, rot_t, origin, h_res, v_res, v_max, height, width, min_range, max_range,
                  own, wmin, tol_abs, tol_rel, require_own, scan_pts, index, lat_abs, lat_rel,
                  flat, rng, state, margin):  # fmt: skip
    n = pts.shape[0]
    for i in range(n):
        # float32 math after the float64 subtraction: ranges of a 50 m crop need no more (and it is
        # faster); the subtraction itself stays float64 for maps in large (UTM) coordinates.
        dx = np.float32(np.float64(pts[i, 0]) - origin[0])
        dy = np.float32(np.float64(pts[i, 1]) - origin[1])
        dz = np.float32(np.float64(pts[i, 2]) - origin[2])
        x = rot_t[0, 0] * dx + rot_t[0, 1] * dy + rot_t[0, 2] * dz
        y = rot_t[1, 0] * dx + rot_t[1, 1] * dy + rot_t[1, 2] * dz
        z = rot_t[2, 0] * dx + rot_t[2, 1] * dy + rot_t[2, 2] * dz
        h2 = x * x + y * y
        horiz = math.sqrt(h2)  # sqrt, not hypot: no overflow at these magnitudes, and much cheaper
        r = math.sqrt(h2 + z * z)
        rng[i] = r
        flat[i] = -1
        state[i] = NONE
        margin[i] = 0.0
        if not (r >= min_range and r <= max_range):
            continue
        rowf = math.floor((v_max - _DEG * math.atan2(z, horiz)) / v_res)
        if rowf < 0 or rowf >= height:
            continue
        col = int(math.floor((_DEG * math.atan2(y, x) + 180.0) / h_res)) % width
        row = int(rowf)
        flat[i] = row * width + col
        tol = tol_abs + tol_rel * r
        w = wmin[row, col]
        o = own[row, col]
        passed = True
        if require_own:
            # a ray must pass the point itself: its own pixel holds a return whose ray runs within the
            # lateral tolerance of the point (thin wires and frames sit between rays)
            j = index[row, col]
            if j < 0 or not math.isfinite(o) or o <= 0.0:
                passed = False
            else:
                ux = scan_pts[j, 0] / o
                uy = scan_pts[j, 1] / o
                uz = scan_pts[j, 2] / o
                along = x * ux + y * uy + z * uz
                perp2 = r * r - along * along
                lat = lat_abs + lat_rel * r
                passed = perp2 <= lat * lat
        if not passed:
            if math.isfinite(o) and abs(o - r) <= tol:
                state[i] = HIT
            elif math.isfinite(o) and o < r - tol:
                state[i] = OCCLUDED
        elif math.isfinite(w) and w > r + tol:
            state[i] = SEEN
            margin[i] = (w - r) / tol
        elif math.isfinite(o) and abs(o - r) <= tol:
            state[i] = HIT
        elif math.isfinite(o) and o < r - tol:
            state[i] = OCCLUDED


@njit_cached()
def _observation(state, margin, supported, p_hit, p_seen, p_seen_max):
    n = state.shape[0]
    p = np.empty(n, dtype=np.float32)
    c = np.empty(n, dtype=np.float32)
    for i in range(n):
        st = state[i]
        if st == SEEN and not supported[i]:
            ramp = min(max(margin[i] - 1.0, 0.0), 1.0)
            p[i] = p_seen + (p_seen_max - p_seen) * ramp
            c[i] = 1.0
        elif st == HIT:
            p[i] = p_hit
            c[i] = 1.0
        else:
            p[i] = 0.5
            c[i] = 0.0
    return p, c


def observation(
    state: np.ndarray,
    margin: np.ndarray,
    supported: np.ndarray,
    p_hit: float,
    p_seen: float,
    p_seen_max: float,
) -> tuple[np.ndarray, np.ndarray]:
    """Map-side (p_removed, confidence) from the ray states: SEEN (unless ``supported``) -> p_seen ..
    p_seen_max graded by the margin (1 to 2 tolerances), HIT -> p_hit, both confidence 1; else 0.5, 0."""
    return _observation(state, margin, np.ascontiguousarray(supported, dtype=np.bool_), float(p_hit),
                        float(p_seen), float(p_seen_max))  # fmt: skip


@njit_cached()
def _zbuffer(flat, rng, size):
    img = np.full(size, np.inf, dtype=np.float32)
    for i in range(flat.shape[0]):
        f = flat[i]
        if f >= 0 and rng[i] < img[f]:
            img[f] = rng[i]
    return img


def zbuffer(flat: np.ndarray, rng: np.ndarray, height: int, width: int) -> np.ndarray:
    """Min-range image (H, W) float32 from flat pixel indices (negative = outside) and ranges."""
    return _zbuffer(
        np.ascontiguousarray(flat), np.ascontiguousarray(rng, dtype=np.float32), height * width
    ).reshape(height, width)


def map_ray_pass(
    map_points: np.ndarray,
    pose: np.ndarray,
    spec: RangeImageSpec,
    own: np.ndarray,
    wmin: np.ndarray,
    tol_abs: float,
    tol_rel: float,
    require_own: bool = True,
    scan_points: np.ndarray | None = None,
    index: np.ndarray | None = None,
    lat_abs: float = 0.05,
    lat_rel: float = 0.0015,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """For map-frame points: (flat pixel or -1, range, state NONE/SEEN/HIT/OCCLUDED, margin).

    ``own`` is the scan's z-buffer, ``wmin`` its window minimum (both (H, W) float32, inf = empty).
    SEEN needs every return of the window beyond the point and, with ``require_own``, a ray that
    actually passed the point: the return in its own pixel (``index`` into the sensor-frame
    ``scan_points``) must run within ``lat_abs + lat_rel * r`` of it, not only rays above and below
    it (thin wires and frames sit between rays).
    """
    if require_own and (scan_points is None or index is None):
        raise ValueError("require_own needs the scan points and the z-buffer's index image")
    if scan_points is None or index is None:
        scan_points = np.zeros((1, 3), dtype=np.float32)
        index = np.full((1, 1), -1, dtype=np.int64)
    n = len(map_points)
    flat = np.empty(n, dtype=np.int64)
    rng = np.empty(n, dtype=np.float32)
    state = np.empty(n, dtype=np.uint8)
    margin = np.empty(n, dtype=np.float32)
    if n:
        pose = np.asarray(pose, dtype=np.float64)
        _map_ray_pass(
            np.ascontiguousarray(map_points, dtype=np.float32),
            np.ascontiguousarray(pose[:3, :3].T, dtype=np.float32),
            np.ascontiguousarray(pose[:3, 3]),
            float(spec.h_res_deg),
            float(spec.v_res_deg),
            float(spec.v_max_deg),
            int(spec.height),
            int(spec.width),
            float(spec.min_range),
            float(spec.max_range),
            np.ascontiguousarray(own, dtype=np.float32),
            np.ascontiguousarray(wmin, dtype=np.float32),
            float(tol_abs),
            float(tol_rel),
            bool(require_own),
            np.ascontiguousarray(scan_points, dtype=np.float32),
            np.ascontiguousarray(index, dtype=np.int64),
            float(lat_abs),
            float(lat_rel),
            flat,
            rng,
            state,
            margin,
        )
    return flat, rng, state, margin


class RayTestOptions(Protocol):
    """The ray-test tolerances that occupancy's and visibility's options both carry."""

    @property
    def window_h_deg(self) -> float: ...
    @property
    def window_v_deg(self) -> float: ...
    @property
    def tol_abs(self) -> float: ...
    @property
    def tol_rel(self) -> float: ...
    @property
    def require_ray(self) -> bool: ...
    @property
    def lateral_abs(self) -> float: ...
    @property
    def lateral_rel(self) -> float: ...


def frame_ray_pass(
    map_points: np.ndarray,
    pose: np.ndarray,
    scan_points: np.ndarray,
    scan_img: RangeImage,
    options: RayTestOptions,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """:func:`map_ray_pass` of map points against one scan's range image, tolerances from ``options``.

    ``scan_img`` is a :class:`~chamelion_cli.geometry.range_image.RangeImage` of ``scan_points``;
    ``options`` any detector options with ``window_h_deg``, ``window_v_deg``, ``tol_abs``,
    ``tol_rel``, ``require_ray``, ``lateral_abs`` and ``lateral_rel`` (occupancy and visibility).
    """
    o = options
    return map_ray_pass(
        map_points,
        pose,
        scan_img.spec,
        scan_img.ranges,
        scan_img.min_filter(o.window_h_deg, o.window_v_deg),
        o.tol_abs,
        o.tol_rel,
        o.require_ray,
        scan_points,
        scan_img.index,
        o.lateral_abs,
        o.lateral_rel,
    )
