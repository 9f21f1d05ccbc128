"""Static tracks as objects of the object database (rules: :class:`.config.ObjectConfig`)."""

from __future__ import annotations

import numpy as np

from chamelion_cli.mapping.object_db import ObjectRecord, ObjectSnapshot
from chamelion_cli.mapping.tracking.config import ObjectConfig
from chamelion_cli.mapping.tracking.parts import Part, Pending

__all__ = ["object_record", "take_snapshot"]


def take_snapshot(pend: Pending, part: Part, cfg: ObjectConfig) -> None:
    """Keep a track's new part as a snapshot while the track may still become an object."""
    if pend.too_big:
        return
    if float((pend.hi - pend.lo).max()) > cfg.max_side:
        pend.too_big = True  # never an object of the database: stop keeping snapshots
        pend.snapshots.clear()
        return
    if pend.seen_parts % pend.snapshot_stride == 0:
        pend.snapshots.append(part)
        if len(pend.snapshots) > cfg.max_snapshots:
            # Thin evenly: keep every other snapshot and take every other one from now on.
            pend.snapshots = pend.snapshots[::2]
            pend.snapshot_stride *= 2
    pend.seen_parts += 1


def object_record(track_id: int, pend: Pending, object_id: int, cfg: ObjectConfig) -> ObjectRecord | None:
    """The object a static track that ended makes (None: too small, too few snapshots, too big)."""
    if pend.points_seen < cfg.min_points or len(pend.snapshots) < cfg.min_snapshots:
        return None
    acc = np.concatenate([p.points for p in pend.snapshots])
    lo, hi = acc.min(axis=0), acc.max(axis=0)
    if float((hi - lo).max()) > cfg.max_side:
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
        object_id=object_id,
        base=base,
        accumulated=(acc - base).astype(np.float32),
        snapshots=snaps,
        points_seen=pend.points_seen,
        track_id=track_id,
    )
