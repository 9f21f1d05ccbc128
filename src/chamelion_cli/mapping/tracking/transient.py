"""Passers-by in a long-lived static track (rules: :class:`.config.TransientConfig`)."""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from chamelion_cli.geometry.cluster import cluster_points, describe_clusters
from chamelion_cli.mapping.tracking.config import SegmentConfig, TransientConfig
from chamelion_cli.mapping.tracking.parts import Part
from chamelion_cli.mapping.tracking.verdicts import walker_like

__all__ = ["passers_by"]


def passers_by(
    parts: Sequence[Part], voxel: float, cfg: TransientConfig, segment: SegmentConfig
) -> list[np.ndarray | None]:
    """Per part of a static track: the points of walkers who only passed through it (None: none).

    A walker merged for seconds with a desk or a shelf rides that object's track, and rays toward
    where it was end on the furniture right behind it, so the see-through test keeps it. The
    object fills the same voxels scan after scan; a passer-by fills each of its voxels (and their
    neighbours) in a few scans only. The cap ``max_hits`` keeps a static thing that came into view
    late, which fills its voxels in every scan since.
    """
    if cfg.share <= 0 or len(parts) < cfg.min_parts:
        return [None] * len(parts)
    from chamelion_cli.geometry.voxels import pack_keys, unpack_keys, voxel_coords

    coords = [voxel_coords(p.points, voxel) for p in parts]
    per_part = [np.unique(pack_keys(c)) for c in coords]
    keys, hits = np.unique(np.concatenate(per_part), return_counts=True)
    # Most hits over each voxel's 27-neighbourhood: the rings sweep over a surface as the sensor
    # moves, so a static voxel's own count varies more than its neighbourhood's.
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
    out: list[np.ndarray | None] = [None] * len(parts)
    if median < cfg.min_median:
        return out
    most = min(cfg.share * median, cfg.max_hits)
    for j, (p, n) in enumerate(zip(parts, per_point, strict=True)):
        cand = np.flatnonzero(n <= most)
        if len(cand) < cfg.min_points:
            continue
        # Only a walker-sized blob of them is a passer-by; scattered ones are the edges of the
        # object that a few scans caught.
        gone = np.zeros(len(p.points), bool)
        sub = cluster_points(p.points[cand], segment.cluster_cell, segment.min_cluster_points)
        for blob in describe_clusters(p.points[cand], sub):
            idx = cand[blob.indices]
            if (
                cfg.min_points <= len(idx) <= len(p.points) / 2
                and float(blob.size[2]) >= cfg.min_height
                and walker_like(p.points[idx], segment)
            ):
                gone[idx] = True
        if gone.any():
            out[j] = gone
    return out
