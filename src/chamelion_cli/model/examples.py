"""Network examples from composed pseudo-change samples (``chamelion augment`` output).

Data (:mod:`chamelion_cli.augment.dataset`) is turned into network examples in the *local frame*
of :mod:`chamelion_cli.model.frames` (map axes, origin at the sensor): the learned detector builds
its input with the same functions, so training and inference see identical geometry.

Targets per point:

- class: "changed" = scan label 1 (positive change) or map label 2 (negative change); 255 ignored;
- confidence, scan side: the paper's c(d) (Eq. 8) with d the distance to the nearest map point,
  c = 1 for d <= voxel, exp(-lambda (d - voxel)) below tau_ocl, 0 beyond (lambda 10,
  tau_ocl 3 m: the paper's values, not the reference code's hidden 0.3 m cut-off). The pipeline
  calls a scan point new only where this confidence is low, i.e. where the map does not explain it;
- confidence, map side: whether this scan observed the map point's place (some beam near its
  direction reached at least its range), 1 or 0, from the scan's range image. That is what the
  log-odds update gates on (``detect/detectors/base.py``): a gone object whose place the scan saw
  through must count, an occluded map point must not. The paper's c(d) would give a gone
  object's points a low confidence and so never remove them.

Augmentation: crop a box around the sensor (jittered), random yaw, x/y flips, per-axis scale,
scan and map point dropout, and a small scan-to-map pose perturbation (registration noise).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from chamelion_cli.augment.dataset import StoredSample, TrainingSet
from chamelion_cli.errors import InputError
from chamelion_cli.geometry.neighbors import NearestNeighbors
from chamelion_cli.geometry.transforms import rot_rpy, rot_z
from chamelion_cli.model.frames import map_to_local, sensor_to_local

__all__ = [
    "Example",
    "ExampleConfig",
    "SortedMap",
    "TrainData",
    "carve_footprints",
    "make_example",
    "map_visibility",
]


def map_visibility(
    map_sensor: np.ndarray,
    scan_sensor: np.ndarray,
    h_res_deg: float = 0.4,
    v_window_deg: float | None = None,
    margin: float = 0.3,
) -> np.ndarray:
    """1 where a scan beam near the map point's direction reached at least its range, else 0.

    Both inputs are in the sensor frame. The window is +-one azimuth bin and +-half the scan's ring
    spacing in elevation, so a map point between two rings is judged by the rings around it.
    """
    from chamelion_cli.augment.occlusion import beam_spacing_deg
    from chamelion_cli.geometry.range_image import RangeImage, RangeImageSpec

    out = np.zeros(len(map_sensor), np.float32)
    if len(map_sensor) == 0 or len(scan_sensor) == 0:
        return out
    spacing = beam_spacing_deg(scan_sensor)
    v_res = min(0.5, spacing / 2)
    spec = RangeImageSpec.fit(scan_sensor, h_res_deg=h_res_deg, v_res_deg=v_res, margin_deg=spacing)
    img = RangeImage.from_points(scan_sensor, spec)
    far = img.max_filter(h_res_deg, spacing / 2 if v_window_deg is None else v_window_deg)
    row, col, rng, inside = img.lookup(map_sensor)
    reach = far[row, col]
    out[inside & (reach >= rng - margin)] = 1.0
    return out


@dataclass(frozen=True)
class ExampleConfig:
    """How a stored sample becomes a network example."""

    voxel: float = 0.2  # network voxel; the paper's 0.1 m trains several times slower (docs/model-card.md)
    crop: float = 12.0  # half side of the square crop (m), around the sensor
    crop_jitter: float = 3.0  # the crop centre moves this far from the sensor at most
    z_min: float = -4.0  # height window of both domains relative to the sensor (m)
    z_max: float = 6.0
    augment: bool = True
    scale: tuple[float, float] = (0.9, 1.1)  # per axis
    scan_keep: tuple[float, float] = (0.6, 1.0)  # fraction of scan points kept
    map_keep: tuple[float, float] = (0.8, 1.0)
    # Regional map thinning: up to this many discs of the map crop keep only a small share of their
    # points (labels unchanged). Real prior maps are thin where the mapping session saw a surface
    # from far or obliquely; composed samples never are (their map comes from the same session), and
    # the first shipped model called such thinly mapped static points new. 0: off.
    map_thin_regions: int = 0
    map_thin_radius: tuple[float, float] = (2.0, 6.0)  # disc radius (m)
    map_thin_keep: tuple[float, float] = (0.05, 0.4)  # share of the disc's map points kept
    # Map hold-out: map points seen only by scans within K positions of the sample's own scan leave
    # its map, K drawn from 0..map_holdout per example (validation: always map_holdout). A composed
    # sample's map otherwise contains the very scan being checked, with the same rays and noise; a
    # real prior map was built from other viewpoints. Needs augment's first_scan/last_scan. 0: off.
    map_holdout: int = 0
    # Footprint carving: each map-inserted (negative-change) object has, with this probability, the
    # map's ground under it removed (cells of ``carve_cell`` m its points cover, up to ``carve_above``
    # m above its lowest point). The mapping session of a real prior map never saw the floor beneath
    # an object standing on it, so a real gone object leaves a hole there that the scan now fills;
    # composed samples put the object over mapped floor, and a model trained only on those called
    # gone objects over such holes "still here" (office/vlp16). 0: off.
    nc_carve: float = 0.0
    carve_cell: float = 0.2
    carve_above: float = 0.1
    pose_sigma_xyz: float = 0.05  # metres: registration noise between scan and map
    pose_sigma_yaw_deg: float = 0.5
    pose_sigma_rp_deg: float = 0.3


@dataclass
class Example:
    """One network example in the local frame (see the module docstring).

    Labels use the data-contract codes (scan 0/1, 255 ignored; map 0/2). ``scan_dist`` is each
    scan point's distance to the nearest map point (the paper's d); ``map_dist`` encodes the map
    side's visibility target as a distance for :func:`chamelion_cli.model.losses.change_loss`:
    0 where the scan observed the point's place (target 1), ``inf`` where it did not (target 0).
    """

    scan_xyz: np.ndarray  # (N, 3) float32
    scan_labels: np.ndarray  # (N,) uint8
    scan_dist: np.ndarray  # (N,) float32
    map_xyz: np.ndarray  # (M, 3) float32
    map_labels: np.ndarray  # (M,) uint8
    map_dist: np.ndarray  # (M,) float32


class SortedMap:
    """A map sorted by x for fast box crops (one searchsorted, then a y/z mask).

    ``span`` (optional): per point the first and last scan that observed it, for the hold-out.
    """

    def __init__(self, points: np.ndarray, span: tuple[np.ndarray, np.ndarray] | None = None) -> None:
        order = np.argsort(points[:, 0], kind="stable")
        self.points = np.ascontiguousarray(points[order])
        self.x = self.points[:, 0]
        self.span = None if span is None else (span[0][order], span[1][order])

    def box(self, lo: np.ndarray, hi: np.ndarray, holdout: tuple[int, int] | None = None) -> np.ndarray:
        """Points inside [lo, hi]; ``holdout=(k, K)`` drops those seen only by scans k-K..k+K."""
        a, b = np.searchsorted(self.x, [lo[0], hi[0]])
        p = self.points[a:b]
        m = (p[:, 1] >= lo[1]) & (p[:, 1] <= hi[1]) & (p[:, 2] >= lo[2]) & (p[:, 2] <= hi[2])
        if holdout is not None:
            if self.span is None:
                raise ValueError("a hold-out needs the map's first/last observing scans")
            k, half = holdout
            first, last = self.span[0][a:b], self.span[1][a:b]
            # Never-observed points (-1) stay: nothing says they came from the held-out scans.
            m &= ~((first >= k - half) & (last <= k + half) & (first >= 0))
        return p[m]


def carve_footprints(
    map_points: np.ndarray,
    nc_points: np.ndarray,
    probability: float,
    cell: float,
    above: float,
    rng: np.random.Generator,
) -> np.ndarray:
    """Remove the map's points under inserted objects (see ``ExampleConfig.nc_carve``).

    The objects are the 8-connected groups of ``cell``-sized xy cells ``nc_points`` occupy (augment
    keeps inserted objects >= its clearance apart, so groups are objects); each is carved with
    ``probability``: map points in its cells from 0.3 m below to ``above`` over its lowest point go.
    Returns the kept map points.
    """
    from scipy.ndimage import label as connected

    ij = np.floor(nc_points[:, :2] / cell).astype(np.int64)
    lo = ij.min(axis=0)
    ij -= lo
    grid = np.zeros(tuple(ij.max(axis=0) + 1), np.int32)
    grid[ij[:, 0], ij[:, 1]] = 1
    comp, n = connected(grid, structure=np.ones((3, 3), int))
    obj = comp[ij[:, 0], ij[:, 1]]  # 1..n per inserted point
    carve = np.concatenate([[False], rng.random(n) < probability])
    if not carve.any():
        return map_points
    zmin = np.full(n + 1, np.inf)
    np.minimum.at(zmin, obj, nc_points[:, 2])
    mij = np.floor(map_points[:, :2] / cell).astype(np.int64) - lo
    inside = np.all((mij >= 0) & (mij < grid.shape), axis=1)
    which = np.zeros(len(map_points), np.int64)
    which[inside] = comp[mij[inside, 0], mij[inside, 1]]
    z = map_points[:, 2]
    # Only the layer the object stood on: an object found above the floor (a desk top whose legs
    # the sensor missed) stands over floor its mapping session did see.
    gone = carve[which] & (z <= zmin[which] + above) & (z >= zmin[which] - 0.3)
    return map_points[~gone]


def make_example(
    sample: StoredSample,
    base_map: SortedMap,
    cfg: ExampleConfig,
    rng: np.random.Generator,
) -> Example:
    """Crop, augment and label one stored sample (see the module docstring)."""
    pose = np.asarray(sample.pose, np.float64)
    origin = pose[:3, 3]
    scan_pts = np.asarray(sample.scan_points, np.float64)
    scan_lab = np.asarray(sample.scan_labels)
    if cfg.augment and cfg.pose_sigma_xyz > 0:
        # Registration noise: move the scan a little relative to the map (labels stay with points).
        jitter = np.eye(4)
        roll, pitch = np.radians(rng.normal(0, cfg.pose_sigma_rp_deg, 2))
        yaw = math.radians(rng.normal(0, cfg.pose_sigma_yaw_deg))
        jitter[:3, :3] = rot_rpy(roll, pitch, yaw)
        jitter[:3, 3] = rng.normal(0, cfg.pose_sigma_xyz, 3) * [1, 1, 0.5]
        pose_used = pose @ jitter
    else:
        pose_used = pose
    # The origin stays the unperturbed sensor position: the map is cropped around it.
    scan_local = sensor_to_local(scan_pts, pose_used, origin)
    full_scan_sensor_view = scan_local @ pose_used[:3, :3]  # whole scan: beams beyond the crop count

    centre = np.zeros(3)
    if cfg.augment and cfg.crop_jitter > 0:
        centre[:2] = rng.uniform(-cfg.crop_jitter, cfg.crop_jitter, 2)
    lo = centre + np.array([-cfg.crop, -cfg.crop, cfg.z_min])
    hi = centre + np.array([cfg.crop, cfg.crop, cfg.z_max])
    holdout = None
    if cfg.map_holdout > 0:
        if base_map.span is None or sample.scan_index < 0:
            raise InputError(
                f"{sample.source}: --map-holdout needs a training set written with first_scan/last_scan "
                "(rerun `chamelion augment`)"
            )
        half = int(rng.integers(0, cfg.map_holdout + 1)) if cfg.augment else cfg.map_holdout
        holdout = (sample.scan_index, half)
    mp = base_map.box(lo + origin, hi + origin, holdout)
    nc = np.asarray(sample.nc_points, np.float64)
    nc = nc[np.all((nc >= lo + origin) & (nc <= hi + origin), axis=1)] if len(nc) else nc.reshape(0, 3)
    if cfg.augment and cfg.nc_carve > 0 and len(nc) and len(mp):
        mp = carve_footprints(mp, nc, cfg.nc_carve, cfg.carve_cell, cfg.carve_above, rng)
    map_local = np.concatenate([map_to_local(mp, origin), map_to_local(nc, origin)])
    map_lab = np.concatenate([np.zeros(len(mp), np.uint8), np.full(len(nc), 2, np.uint8)])
    in_box = np.all((scan_local >= lo) & (scan_local <= hi), axis=1)
    scan_local, scan_lab = scan_local[in_box], scan_lab[in_box]

    if cfg.augment:
        keep = rng.random(len(scan_local)) < rng.uniform(*cfg.scan_keep)
        scan_local, scan_lab = scan_local[keep], scan_lab[keep]
        keep = rng.random(len(map_local)) < rng.uniform(*cfg.map_keep)
        map_local, map_lab = map_local[keep], map_lab[keep]
        # No draw at all when off, so runs without thinning keep their random stream.
        n_thin = int(rng.integers(0, cfg.map_thin_regions + 1)) if cfg.map_thin_regions > 0 else 0
        for _ in range(n_thin):
            c = rng.uniform(lo[:2], hi[:2])
            rad = rng.uniform(*cfg.map_thin_radius)
            inside = ((map_local[:, :2] - c) ** 2).sum(1) < rad * rad
            keep = ~inside | (rng.random(len(map_local)) < rng.uniform(*cfg.map_thin_keep))
            map_local, map_lab = map_local[keep], map_lab[keep]

    # Targets are computed before the geometric augmentation (yaw, flips, scale change no distance
    # that matters at voxel scale, and visibility is a property of the real sensor geometry).
    scan_dist, _ = NearestNeighbors(map_local).query(scan_local, k=1)
    # Visibility uses the whole scan (before crop and dropout): a beam that passed through a gone
    # object and ended beyond the crop still observed its place.
    rot_s = pose_used[:3, :3]
    visible = map_visibility(map_local @ rot_s, full_scan_sensor_view) > 0.5
    map_dist = np.where(visible, 0.0, np.inf).astype(np.float32)

    if cfg.augment:
        r = rot_z(rng.uniform(-math.pi, math.pi))
        flip = np.diag([rng.choice([-1.0, 1.0]), rng.choice([-1.0, 1.0]), 1.0])
        scale = np.diag(rng.uniform(*cfg.scale, 3))
        m = (scale @ flip @ r).T
        scan_local = (scan_local @ m).astype(np.float32)
        map_local = (map_local @ m).astype(np.float32)
    return Example(scan_local, scan_lab.astype(np.uint8), scan_dist, map_local, map_lab, map_dist)


class TrainData:
    """Samples of one or more training directories, split into train / validation by a seed."""

    def __init__(self, roots: Sequence[Path], val_fraction: float, seed: int) -> None:
        if not roots:
            raise InputError("no training directory given")
        # Sorted, so the split and order do not depend on how the directories were listed.
        self.sets = [TrainingSet(Path(r)) for r in sorted({str(Path(r)) for r in roots})]
        self.maps: list[SortedMap | None] = [None] * len(self.sets)
        pairs = [(s, i) for s, ts in enumerate(self.sets) for i in range(len(ts))]
        if len(pairs) < 2:
            raise InputError("need at least 2 training samples (one for validation)")
        rng = np.random.default_rng(seed)
        order = rng.permutation(len(pairs))
        n_val = max(1, round(val_fraction * len(pairs))) if val_fraction > 0 else 0
        self.val = [pairs[i] for i in sorted(order[:n_val])]
        self.train = [pairs[i] for i in order[n_val:]]

    def _map(self, s: int) -> SortedMap:
        m = self.maps[s]
        if m is None:
            ts = self.sets[s]
            m = self.maps[s] = SortedMap(ts.map_points, ts.map_span)
        return m

    def example(self, pair: tuple[int, int], cfg: ExampleConfig, rng: np.random.Generator) -> Example:
        """Example for (set, sample)."""
        s, i = pair
        return make_example(self.sets[s][i], self._map(s), cfg, rng)

    def describe(self) -> dict[str, Any]:
        """Sources and split sizes (stored in the checkpoint metadata)."""
        return {
            "sources": [
                {
                    "path": str(ts.root),
                    "seed": ts.manifest.get("seed"),
                    "samples": len(ts),
                    "source": ts.manifest.get("source"),
                }
                for ts in self.sets
            ],
            "train_samples": len(self.train),
            "val_samples": len(self.val),
        }
