"""Occlusion-aware pasting of an object into one scan with a spherical z-buffer.

A real sensor sees, along each beam, only the nearest surface. When an object is pasted into a
scan, two things follow: object points behind nearer scan structure are not seen (they are not
added), and scan points behind the pasted object are no longer seen (they are removed). Both tests
run in the sensor frame on a range image of (azimuth, elevation) bins.

Scan returns lie on rings (a 16-beam sensor leaves 2 degree gaps between rows), so an empty bin
between two rows does not mean "free". Each z-buffer is therefore closed vertically over the
scan's own beam spacing before it is used as an occluder; that keeps walls solid between rings.
The pasted object is treated as a solid silhouette per azimuth column (its elevation interval at
its nearest range), because its snapshot points are sparse and the scan must not see through it.

The project's ``geometry/range_image.py`` projects full scans for the detectors; here the needs
differ (a tiny angular window around one object, min-reductions, vertical closing), so this module
keeps its own few lines of binning.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = ["OcclusionConfig", "beam_spacing_deg", "paste_with_occlusion"]


@dataclass(frozen=True)
class OcclusionConfig:
    """Angular bin sizes and depth margins of the z-buffer."""

    az_res_deg: float = 0.4  # azimuth bin: about a spinning sensor's horizontal step, doubled
    el_res_deg: float = 0.25  # elevation bin: finer than any ring spacing; closing fills the gaps
    depth_margin: float = 0.25  # metres: a point must be this much nearer to hide another
    self_depth: float = 0.35  # metres: object points this far behind the object's nearest are self-hidden
    silhouette_pad_cols: int = 1  # azimuth columns the object's silhouette is widened by
    thin_az_deg: float = 0.2  # visible object points are thinned to one per (this, ring spacing) bin,
    # so a snapshot taken nearer than where it is pasted is not denser than this sensor would see it


def beam_spacing_deg(points_sensor: np.ndarray) -> float:
    """Typical vertical gap between scan rows in degrees (0.25..3), from the scan's own elevations.

    For a ringed sensor the well-filled 0.05-degree elevation bins form clusters one ring apart;
    the median gap between consecutive such bins that is larger than a cluster's width is the
    ring spacing. Bins holding only a few points (pasted objects, stray returns) are not counted.
    Dense patterns (solid state) give no such gaps and fall back to the minimum.
    """
    p = np.asarray(points_sensor, dtype=np.float64)
    if len(p) < 10:
        return 2.0
    rxy = np.hypot(p[:, 0], p[:, 1])
    el = np.degrees(np.arctan2(p[:, 2], rxy))
    occ, counts = np.unique(np.round(el / 0.05).astype(np.int64), return_counts=True)
    occ = occ[counts >= max(2.0, 0.05 * counts.max())]
    gaps = np.diff(occ) * 0.05
    gaps = gaps[gaps > 0.15]
    if len(gaps) < 3:
        return 0.25
    return float(np.clip(np.median(gaps), 0.25, 3.0))


def _spherical(points: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    p = np.asarray(points, dtype=np.float64)
    r = np.linalg.norm(p, axis=1)
    az = np.degrees(np.arctan2(p[:, 1], p[:, 0]))
    el = np.degrees(np.arctan2(p[:, 2], np.hypot(p[:, 0], p[:, 1])))
    return r, az, el


def _min_image(rows: np.ndarray, cols: np.ndarray, values: np.ndarray, shape: tuple[int, int]) -> np.ndarray:
    img = np.full(shape, np.inf)
    np.minimum.at(img, (rows, cols), values)
    return img


def _close(img: np.ndarray, half_rows: int, half_cols: int, through: bool) -> np.ndarray:
    """Close the gaps between returns, first along azimuth, then along elevation.

    A bin between two returns (within ``half`` bins on both sides) gets the farther of the two
    depths: the surface between two rows is assumed no nearer than the farther one. With
    ``through`` False only empty bins are filled (real returns stay as measured); with True a bin
    keeps the nearer of its own depth and the fill, so a far point seen through a gap of a sparse
    object is still behind that object's surface.
    """
    out = img
    for axis, half in ((1, half_cols), (0, half_rows)):
        if half <= 0:
            continue
        fill = _neighbour_fill(out if axis == 0 else out.T, half)
        fill = fill if axis == 0 else fill.T
        out = np.minimum(out, fill) if through else np.where(np.isinf(out), fill, out)
    return out


def _neighbour_fill(img: np.ndarray, half: int) -> np.ndarray:
    """Per bin, the larger of the nearest finite depths above and below it within ``half`` rows."""
    h = img.shape[0]
    above = np.full_like(img, np.inf)
    below = np.full_like(img, np.inf)
    for k in range(1, half + 1):
        up = np.full_like(img, np.inf)
        up[k:] = img[: h - k]
        dn = np.full_like(img, np.inf)
        dn[: h - k] = img[k:]
        above = np.where(np.isinf(above), up, above)
        below = np.where(np.isinf(below), dn, below)
    return np.where(np.isfinite(above) & np.isfinite(below), np.maximum(above, below), np.inf)


def paste_with_occlusion(
    scan_sensor: np.ndarray,
    object_sensor: np.ndarray,
    config: OcclusionConfig | None = None,
    ring_spacing_deg: float | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """Which object points a sensor at the origin would see, and which scan points they would hide.

    ``scan_sensor`` (N, 3) and ``object_sensor`` (M, 3) are in the sensor frame. Returns
    ``(object_visible (M,) bool, scan_hidden (N,) bool)``: an object point is visible when no scan
    structure is nearer along its beam (by ``depth_margin``) and it is not behind the object's own
    front surface; a scan point is hidden when it lies inside the object's silhouette farther than
    the object's front.
    """
    cfg = config or OcclusionConfig()
    scan = np.asarray(scan_sensor, dtype=np.float64)
    obj = np.asarray(object_sensor, dtype=np.float64)
    visible = np.zeros(len(obj), bool)
    hidden = np.zeros(len(scan), bool)
    if len(obj) == 0:
        return visible, hidden
    spacing = beam_spacing_deg(scan) if ring_spacing_deg is None else ring_spacing_deg

    r_o, az_o, el_o = _spherical(obj)
    ok = r_o > 1e-3
    # Work in a window around the object; re-centre azimuths so an object behind the sensor
    # (across the +-180 degree seam) does not wrap.
    az_c = np.degrees(np.arctan2(np.mean(obj[:, 1]), np.mean(obj[:, 0])))
    az_o = (az_o - az_c + 540.0) % 360.0 - 180.0
    pad_deg = spacing * 2 + cfg.az_res_deg * (cfg.silhouette_pad_cols + 2)
    az_lo, az_hi = az_o[ok].min() - pad_deg, az_o[ok].max() + pad_deg
    el_lo, el_hi = el_o[ok].min() - pad_deg, el_o[ok].max() + pad_deg
    ncol = int(np.ceil((az_hi - az_lo) / cfg.az_res_deg)) + 1
    nrow = int(np.ceil((el_hi - el_lo) / cfg.el_res_deg)) + 1
    shape = (nrow, ncol)

    def bins(az: np.ndarray, el: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        c = np.floor((az - az_lo) / cfg.az_res_deg).astype(np.int64)
        r = np.floor((el - el_lo) / cfg.el_res_deg).astype(np.int64)
        return r, c

    r_s, az_s, el_s = _spherical(scan)
    az_s = (az_s - az_c + 540.0) % 360.0 - 180.0
    in_win = (az_s >= az_lo) & (az_s < az_hi) & (el_s >= el_lo) & (el_s < el_hi) & (r_s > 1e-3)
    win_idx = np.flatnonzero(in_win)
    rs_row, rs_col = bins(az_s[win_idx], el_s[win_idx])
    scan_img = _min_image(rs_row, rs_col, r_s[win_idx], shape)
    half = int(np.ceil(1.1 * spacing / cfg.el_res_deg))
    scan_img = _close(scan_img, half, 2, through=False)

    oi = np.flatnonzero(ok)
    ro_row, ro_col = bins(az_o[oi], el_o[oi])
    # Self-occlusion: within a bin only the object's front surface is seen.
    obj_img = _min_image(ro_row, ro_col, r_o[oi], shape)
    obj_closed = _close(obj_img, half, 2, through=True)
    front = obj_closed[ro_row, ro_col]
    not_self_hidden = r_o[oi] <= front + cfg.self_depth
    not_scan_hidden = r_o[oi] < scan_img[ro_row, ro_col] + cfg.depth_margin
    visible[oi] = not_self_hidden & not_scan_hidden
    if cfg.thin_az_deg > 0 and visible.any():
        vi = np.flatnonzero(visible)
        tc = np.floor((az_o[vi] - az_lo) / cfg.thin_az_deg).astype(np.int64)
        tr = np.floor((el_o[vi] - el_lo) / (0.9 * spacing)).astype(np.int64)
        # nearest point per thinning bin: sort by (bin, range), keep the first of each bin
        key = tr * (tc.max() + 1) + tc
        order = np.lexsort((r_o[vi], key))
        first = np.ones(len(order), bool)
        first[1:] = key[order][1:] != key[order][:-1]
        visible[:] = False
        visible[vi[order[first]]] = True

    # Scan points hidden by the object: the silhouette per azimuth column is the elevation span of
    # the object points not behind scan structure (all of them, before self-occlusion and thinning:
    # the object is solid), at their nearest range, widened by the padding columns.
    sil = not_scan_hidden
    vis_rows, vis_cols = ro_row[sil], ro_col[sil]
    if len(vis_rows) and len(win_idx):
        lo = np.full(ncol, nrow, np.int64)
        hi = np.full(ncol, -1, np.int64)
        depth = np.full(ncol, np.inf)
        np.minimum.at(lo, vis_cols, vis_rows)
        np.maximum.at(hi, vis_cols, vis_rows)
        np.minimum.at(depth, vis_cols, r_o[oi][sil])
        for _ in range(cfg.silhouette_pad_cols):
            lo2, hi2, d2 = lo.copy(), hi.copy(), depth.copy()
            for shift in (-1, 1):
                lo2 = np.minimum(lo2, np.roll(lo, shift))
                hi2 = np.maximum(hi2, np.roll(hi, shift))
                d2 = np.minimum(d2, np.roll(depth, shift))
            lo, hi, depth = lo2, hi2, d2
        col_ok = hi[rs_col] >= 0
        inside = col_ok & (rs_row >= lo[rs_col]) & (rs_row <= hi[rs_col])
        behind = r_s[win_idx] > depth[rs_col] + cfg.depth_margin
        hidden[win_idx[inside & behind]] = True
    return visible, hidden
