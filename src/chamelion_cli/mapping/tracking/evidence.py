"""Free-space votes on where moving-looking tracks were (rules: :class:`.config.EvidenceConfig`)."""

from __future__ import annotations

from collections.abc import Iterable, Sequence
from typing import Any

import numpy as np

from chamelion_cli.mapping.removal import MapFrame
from chamelion_cli.mapping.tracking.config import EvidenceConfig
from chamelion_cli.mapping.tracking.mot import Track
from chamelion_cli.mapping.tracking.parts import Pending
from chamelion_cli.mapping.tracking.verdicts import NO_VOTES

__all__ = ["FreeSpaceEvidence"]


class FreeSpaceEvidence:
    """Counts, per track, the rays of later scans through where it was.

    A track that seems to move could be a mover or the visible piece of a long wall sliding along
    it as the sensor moves. The ray of a later scan toward a point the track had ``lag`` seconds
    before tells them apart: a return well beyond the point means that space is free now (it
    moved), a return at the point means it is still there (static).
    """

    def __init__(self, config: EvidenceConfig) -> None:
        self.config = config
        self._votes: dict[int, list[int]] = {}  # track id -> near free, near occupied, far free, far occupied

    def votes(self, track_id: int) -> Sequence[int]:
        """The track's votes so far (near free, near occupied, far free, far occupied)."""
        return self._votes.get(track_id, NO_VOTES)

    def forget(self, track_id: int) -> None:
        """Drop an ended track's votes."""
        self._votes.pop(track_id, None)

    def gather(self, frame: MapFrame, image: Any, candidates: Iterable[tuple[int, Track, Pending]]) -> None:
        """Votes of this scan (``image``: its range image) on where the candidate tracks were."""
        from chamelion_cli.geometry.range_image import project

        cfg = self.config
        now = frame.stamp_ns
        lag = int(cfg.lag * 1e9)
        m = cfg.box_margin
        chunks, owners = [], []
        for tid, track, pend in candidates:
            # Two samples per track: the latest parts at least `lag` old ("near"), and the latest
            # ones whose box (grown by a margin) misses the track's latest box ("far": where it
            # was when it was wholly elsewhere). An object longer than the way it goes in `lag`
            # (a car at walking pace) still covers its near old points, which vote "occupied"
            # only because it is still there; a surface seen sliding is still there at its far
            # old places too. The verdict takes the far votes once there are enough of them.
            t_lo, t_hi = track.lo[:2] - m, track.hi[:2] + m
            near: list[np.ndarray] = []
            far: list[np.ndarray] = []
            for p in reversed(pend.parts):
                if now - p.stamp_ns < lag or p.testable is None or not p.testable.any():
                    continue
                if p.lo is None or p.hi is None:
                    continue  # every part a track holds has its box
                if len(near) < 3:
                    near.append(p.points[p.testable])
                if not ((p.lo[:2] <= t_hi).all() and (p.hi[:2] >= t_lo).all()):
                    far.append(p.points[p.testable])
                    if len(far) == 3:
                        break
            for is_far, old in ((0, near), (1, far)):
                if not old:
                    continue
                pts = np.concatenate(old)
                if len(pts) > cfg.points:
                    pts = pts[np.linspace(0, len(pts) - 1, cfg.points).astype(np.int64)]
                chunks.append(pts)
                owners.append(np.full(len(pts), 2 * tid + is_far, np.int64))  # votes[2 * is_far: ...]
        if not chunks:
            return
        pts = np.concatenate(chunks)
        owner = np.concatenate(owners)
        local = (pts - frame.pose[:3, 3]) @ frame.pose[:3, :3]
        row, col, rng, inside = project(local, image.spec)
        seen = np.where(inside, image.ranges[row, col], np.inf)
        ok = np.isfinite(seen)
        margin = 0.25 + 0.02 * rng
        free = ok & (seen > rng + margin)
        occupied = ok & (np.abs(seen - rng) <= margin)
        keys, inv = np.unique(owner, return_inverse=True)
        n_free = np.bincount(inv, weights=free, minlength=len(keys))
        n_occ = np.bincount(inv, weights=occupied, minlength=len(keys))
        for key, f, o in zip(keys.tolist(), n_free.tolist(), n_occ.tolist(), strict=True):
            votes = self._votes.setdefault(key // 2, [0, 0, 0, 0])
            votes[2 * (key % 2)] += int(f)
            votes[2 * (key % 2) + 1] += int(o)
