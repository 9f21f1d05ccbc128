"""Map-cleaning accuracy against a labelled raw map: the DynamicMap Benchmark's SA, DA and AA.

As in the DynamicMap Benchmark (Zhang et al., ITSC 2023), the unit is the ground-truth point of
the raw (accumulated, labelled) map: each one is *kept* if the built map has a point "at the same
place", else *removed*.

- SA (static accuracy)  = kept static GT points / all static GT points
- DA (dynamic accuracy) = removed dynamic GT points / all dynamic GT points
- AA = sqrt(SA · DA)  (and HA = 2·SA·DA / (SA + DA), also printed by the benchmark)

"At the same place" is, with ``match="nn"``, the benchmark's own rule (its ``export_eval_pcd``):
the nearest built-map point is within ``radius``. With ``match="voxel"`` (the default here), the
built map has a point in the GT point's voxel of size ``voxel``: exact for maps from
``chamelion build-map`` at that voxel size, whose points are voxel centroids, where a radius
would both miss kept points near voxel corners and credit removed points next to kept voxels.

Static GT = labels 0, 1, 2 (not high-dynamic); dynamic GT = 251; other labels are left out.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass

import numpy as np

from chamelion_cli.geometry.voxels import pack_keys, voxel_coords
from chamelion_cli.types import Label

__all__ = ["MapCleaningScore", "score_map_cleaning"]

STATIC_CODES = (int(Label.STATIC), int(Label.POSITIVE), int(Label.NEGATIVE))
DYNAMIC_CODES = (int(Label.HIGH_DYNAMIC),)
_BOUNDARY_EPS = 1e-4  # m: well above float32 rounding of map coordinates up to ~1 km


@dataclass
class MapCleaningScore:
    """SA, DA, AA and the counts behind them."""

    sa: float
    da: float
    aa: float
    ha: float
    static_total: int
    static_kept: int
    dynamic_total: int
    dynamic_removed: int
    built_points: int
    unit: str
    match: str
    tolerance: float

    def to_dict(self) -> dict:
        """Plain dict (for JSON)."""
        return asdict(self)


def _ratio(num: int, den: int) -> float:
    return num / den if den else float("nan")


def kept_mask(
    built: np.ndarray, raw: np.ndarray, match: str = "voxel", voxel: float = 0.1, radius: float | None = None
) -> np.ndarray:
    """Whether each raw point is still in the built map (see the module docstring)."""
    built = np.asarray(built, np.float64).reshape(-1, 3)
    raw = np.asarray(raw, np.float64).reshape(-1, 3)
    if len(raw) == 0:
        return np.zeros(0, bool)
    if len(built) == 0:
        return np.zeros(len(raw), bool)
    if match == "voxel":
        bk = np.unique(pack_keys(voxel_coords(built, voxel)))
        kept = np.isin(pack_keys(voxel_coords(raw, voxel)), bk)
        # A surface exactly on a voxel boundary (common in simulated scenes) puts points within
        # float32 rounding of it on either side depending on how they were computed: a GT point
        # that close to a boundary also counts as kept when a voxel across it is occupied.
        eps = _BOUNDARY_EPS
        lo = voxel_coords(raw - eps, voxel)
        hi = voxel_coords(raw + eps, voxel)
        near = np.flatnonzero(~kept & (lo != hi).any(axis=1))
        for corner in range(8):
            if len(near) == 0:
                break
            pick = [(corner >> a) & 1 for a in range(3)]
            c = np.stack([(hi if pick[a] else lo)[near, a] for a in range(3)], axis=1)
            hit = np.isin(pack_keys(c), bk)
            kept[near[hit]] = True
            near = near[~hit]
        return kept
    if match == "nn":
        from chamelion_cli.geometry.neighbors import NearestNeighbors

        r = voxel if radius is None else radius
        dist, _ = NearestNeighbors(built).query(raw, k=1, max_distance=r * 1.0001)
        return dist <= r
    raise ValueError(f"unknown match {match!r}; use 'voxel' or 'nn'")


def score_map_cleaning(
    built_points: np.ndarray,
    raw_points: np.ndarray,
    raw_labels: np.ndarray,
    unit: str = "voxel",
    match: str = "voxel",
    voxel: float = 0.1,
    radius: float | None = None,
) -> MapCleaningScore:
    """Score a built map against the labelled raw map it was built from.

    ``unit="voxel"`` (default) counts GT voxels: the raw map binned at ``voxel``, each voxel taking
    the label most of its points have (static or dynamic; unlabelled points do not vote) and kept
    when any of its points is kept. ``unit="point"`` counts raw points, as the DynamicMap Benchmark
    does (there a foot's points share voxels with the ground, which caps DA for voxel maps).
    """
    labels = np.asarray(raw_labels).reshape(-1).astype(np.int64)
    raw = np.asarray(raw_points, np.float64).reshape(-1, 3)
    if len(labels) != len(raw):
        raise ValueError(f"{len(labels)} labels for {len(raw)} raw points")
    if unit not in ("voxel", "point"):
        raise ValueError(f"unknown unit {unit!r}; use 'voxel' or 'point'")
    kept = kept_mask(built_points, raw, match, voxel, radius)
    static = np.isin(labels, STATIC_CODES)
    dynamic = np.isin(labels, DYNAMIC_CODES)
    if unit == "voxel":
        scored = static | dynamic
        _, inv = np.unique(pack_keys(voxel_coords(raw[scored], voxel)), return_inverse=True)
        inv = inv.reshape(-1)
        nv = int(inv.max()) + 1 if len(inv) else 0
        n_static = np.bincount(inv, weights=static[scored], minlength=nv)
        n_dynamic = np.bincount(inv, weights=dynamic[scored], minlength=nv)
        kept = np.bincount(inv, weights=kept[scored], minlength=nv) > 0
        dynamic = n_dynamic > n_static
        static = ~dynamic
    s_tot, d_tot = int(static.sum()), int(dynamic.sum())
    s_kept = int((kept & static).sum())
    d_rem = int((~kept & dynamic).sum())
    sa, da = _ratio(s_kept, s_tot), _ratio(d_rem, d_tot)
    aa = math.sqrt(sa * da) if not (math.isnan(sa) or math.isnan(da)) else float("nan")
    ha = 2 * sa * da / (sa + da) if (sa + da) > 0 else float("nan")
    return MapCleaningScore(
        sa=sa,
        da=da,
        aa=aa,
        ha=ha,
        static_total=s_tot,
        static_kept=s_kept,
        dynamic_total=d_tot,
        dynamic_removed=d_rem,
        built_points=len(np.asarray(built_points).reshape(-1, 3)),
        unit=unit,
        match=match,
        tolerance=float(voxel if match == "voxel" or radius is None else radius),
    )
