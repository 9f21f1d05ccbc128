"""The verdict rules of the tracking removal as pure functions of a track, its parts and its votes.

``votes`` are a track's free-space votes (see :class:`~.evidence.FreeSpaceEvidence`): near free,
near occupied, far free, far occupied. The rules themselves are listed with their settings in
:mod:`chamelion_cli.mapping.tracking.config`.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from chamelion_cli.mapping.tracking.config import (
    EvidenceConfig,
    ProbeConfig,
    SegmentConfig,
    TrackConfig,
    TransientConfig,
)
from chamelion_cli.mapping.tracking.mot import Track, TrackerConfig
from chamelion_cli.mapping.tracking.parts import Part, Pending, thickness

__all__ = [
    "NO_VOTES",
    "confirmed_mover",
    "cut_short",
    "evidence",
    "is_dynamic",
    "is_mover",
    "is_sheet",
    "is_thin",
    "mostly_seen_through",
    "old_place_occupied",
    "seen_through",
    "thin_moved",
    "walker_like",
    "walker_parts",
]

NO_VOTES = (0, 0, 0, 0)
"""The votes of a track that has none."""


def evidence(votes: Sequence[int], cfg: EvidenceConfig) -> tuple[int, int, float]:
    """(free, occupied, free share a mover needs): the far votes when there are enough.

    Where a mover was when it was wholly elsewhere is seen free most of the time; a mesh fence
    piece seen "sliding" passes about half the rays there, so the far votes need a larger free
    share than the near ones (which a long, slow car still covers).
    """
    if votes[2] + votes[3] >= cfg.min_votes:
        return votes[2], votes[3], cfg.far_free_share
    return votes[0], votes[1], cfg.free_share


def old_place_occupied(votes: Sequence[int], cfg: EvidenceConfig) -> bool:
    """Whether enough free-space votes say where the track was is still occupied (no mover)."""
    free, occupied, share = evidence(votes, cfg)
    n = free + occupied
    return n >= cfg.min_votes and free < share * n


def confirmed_mover(votes: Sequence[int], cfg: EvidenceConfig) -> bool:
    """Whether the near votes say clearly that where the track was is free now.

    Only the near votes: the far ones lie on what a porous static thing (a mesh fence) showed of
    itself earlier, which later rays pass through as often as not.
    """
    free, occupied = votes[0], votes[1]
    n = free + occupied
    return n >= cfg.min_votes and free >= cfg.confirm_share * n


def is_dynamic(track: Track, votes: Sequence[int], tracker: TrackerConfig, cfg: EvidenceConfig) -> bool:
    """The motion rule checked against the free-space votes.

    Dynamic when it moved farther than its size and where it came from is not still occupied
    (that would be a surface seen sliding), or when it moved at least ``min_motion`` and where it
    came from is clearly free now (two movers walking together make one box larger than the
    distance either walks while tracked).
    """
    if track.hits < tracker.min_hits or track.max_displacement <= tracker.min_motion:
        return False
    if track.dynamic:
        return not old_place_occupied(votes, cfg)
    return confirmed_mover(votes, cfg)


def thin_moved(votes: Sequence[int], cfg: EvidenceConfig) -> bool:
    """Whether a thin track that looked dynamic really moved: its old place is clearly free.

    A see-through mesh fence is tracked in pieces that "slide" as the view changes, and later
    rays pass through where they were about half the time, so the motion rule and the usual
    free-space shares take it for a mover. A van's flat side leaves its place empty, a mesh
    does not.
    """
    free, occupied, _ = evidence(votes, cfg)
    n = free + occupied
    return n >= cfg.min_votes and free >= cfg.thin_free_share * n


def is_thin(pend: Pending) -> bool:
    """Whether most of a track's parts (three or more could tell) lie on a vertical sheet."""
    return len(pend.sheet) >= 3 and 2 * sum(pend.sheet) >= len(pend.sheet)


def is_sheet(points: np.ndarray, cfg: SegmentConfig) -> bool | None:
    """Whether a detection's points lie on a vertical sheet (None: too few points to tell).

    A mesh fence piece is a few mm across in plan view; a walker is centimetres across. A flat
    solid side (a van, a hoarding) is thin too: :func:`thin_moved` parts them.
    """
    if cfg.thin_side <= 0 or len(points) < cfg.thin_min_points:
        return None
    return thickness(points) < cfg.thin_side


def walker_like(points: np.ndarray, cfg: SegmentConfig) -> bool:
    """Person-sized in plan view (at most ``split_max_side``) and not a sheet."""
    if len(points) == 0:
        return False
    side = float((points[:, :2].max(axis=0) - points[:, :2].min(axis=0)).max())
    if side > cfg.split_max_side:
        return False
    return len(points) < cfg.thin_min_points or thickness(points) >= cfg.thin_side


def cut_short(
    track: Track,
    pend: Pending,
    votes: Sequence[int],
    tracker: TrackerConfig,
    cfg: TrackConfig,
    evidence_cfg: EvidenceConfig,
) -> bool:
    """Whether a young track that the session's end cut off was on its way (a mover).

    The motion rule needs a track to go farther than its own size, which takes a walker more
    than a second; one that came into view in the session's last second cannot pass it, and no
    later scan looks through where it was.
    """
    if cfg.end_min_speed <= 0 or track.hits < tracker.min_hits or len(pend.parts) < 2:
        return False
    age = pend.age_s
    if not 0 < age <= cfg.end_max_age or track.max_side > cfg.end_max_side or is_thin(pend):
        return False
    if track.max_displacement < max(cfg.end_min_motion, cfg.end_min_speed * age):
        return False
    return not old_place_occupied(votes, evidence_cfg)


def mostly_seen_through(parts: Sequence[Part], cfg: ProbeConfig) -> bool:
    """Whether most (``track_share``) of a track's voxels were seen through, on the votes so far."""
    if cfg.track_share <= 0:
        return False
    gone = total = 0
    for p in parts:
        if p.votes is None:
            continue
        vt = p.votes
        g = (vt.n_free >= cfg.min_free) & (vt.free >= cfg.free_share * (vt.free + vt.occupied))
        gone += int(g.sum())
        total += len(g)
    return total > 0 and gone >= cfg.track_share * total


def is_mover(
    track: Track,
    pend: Pending | None,
    votes: Sequence[int],
    tracker: TrackerConfig,
    cfg: TrackConfig,
    evidence_cfg: EvidenceConfig,
    probe: ProbeConfig,
    at_end: bool = False,
) -> bool:
    """The verdict on a track that ended (``at_end``: cut off by the session's end).

    Dynamic by the motion rule and the free-space votes, or seen through for most of it, or cut
    short on its way; a thin track only if its old place is clearly free.
    """
    dynamic = is_dynamic(track, votes, tracker, evidence_cfg) or (
        pend is not None and mostly_seen_through(pend.parts, probe)
    )
    if at_end and not dynamic and pend is not None:
        dynamic = cut_short(track, pend, votes, tracker, cfg, evidence_cfg)
    if dynamic and pend is not None and is_thin(pend):
        dynamic = thin_moved(votes, evidence_cfg)
    return dynamic


def seen_through(part: Part, probe: ProbeConfig, transient: TransientConfig) -> np.ndarray:
    """Per point of a probed part: whether its see-through votes say its place was seen through."""
    vt = part.votes
    if vt is None:
        return np.zeros(len(part.points), bool)
    seen = (vt.n_free >= probe.min_free) & (vt.free >= probe.free_share * (vt.free + vt.occupied))
    if probe.part_share > 0:
        # Points at the edge of a static object (a desk's top edge, between two beams of a later
        # scan) get some free votes; a walker's old place gets them all over.
        f, o = int(vt.free.sum()), int(vt.occupied.sum())
        if f < probe.part_share * (f + o):
            seen[:] = False
    if part.votes_at_end is not None:
        # Votes cast after the point's track ended: a walker who stood still inside a
        # static-looking track left, and its place is seen through from then on.
        v0 = part.votes_at_end
        fa, oa = vt.free - v0.free, vt.occupied - v0.occupied
        seen |= (vt.n_free - v0.n_free >= transient.after_min_free) & (
            fa >= transient.after_free_share * (fa + oa)
        )
    return seen[vt.inverse]


def walker_parts(parts: Sequence[Part], segment: SegmentConfig) -> list[bool]:
    """Per part of a static track: whether it may be a walker who stood still inside the track.

    Walker-like parts are; parts too small to tell are judged by the rest of their track.
    """
    like = [walker_like(p.points, segment) for p in parts]
    sized = [w for w, p in zip(like, parts, strict=True) if len(p.points) >= segment.thin_min_points]
    small_ok = len(sized) > 0 and 2 * sum(sized) >= len(sized)
    return [
        w and (len(p.points) >= segment.thin_min_points or small_ok) for p, w in zip(parts, like, strict=True)
    ]
