"""What the tracking removal holds between scans: points on their way to the map, per scan and track."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

__all__ = ["Part", "Pending", "Votes", "thickness"]


@dataclass
class Votes:
    """A probed part's see-through votes, one per voxel of the part.

    Scans whose ray toward the voxel's point went well beyond it (``free``, weighted by the time
    each vote stands for; ``n_free`` by count) or ended at it (``occupied``).
    """

    free: np.ndarray  # (m,) float32
    occupied: np.ndarray  # (m,) float32
    n_free: np.ndarray  # (m,) int16
    inverse: np.ndarray  # (n,) the voxel of each point of the part

    def copy(self) -> Votes:
        """The votes as they stand now (the arrays of a live part keep counting)."""
        return Votes(self.free.copy(), self.occupied.copy(), self.n_free.copy(), self.inverse)


@dataclass
class Part:
    """Points of one scan that reach the map together, or leave it together (map frame).

    A part is a track's points from one scan, or the scan's points that no track holds.
    """

    scan: int
    stamp_ns: int
    points: np.ndarray  # (n, 3) float64, exactly as they would have been accumulated
    labels: np.ndarray | None
    intensity: np.ndarray | None
    pose: np.ndarray
    testable: np.ndarray | None = None  # points high enough above the ground for the free-space votes
    probe_k: int = -1  # scan counter when its see-through test began (-1: not tested)
    votes: Votes | None = None  # its see-through votes, from the end of the scan it began in
    votes_at_end: Votes | None = None  # the votes when its (static) track ended
    lo: np.ndarray | None = None  # box of the points (parts a track holds)
    hi: np.ndarray | None = None
    transient: np.ndarray | None = None  # points that only passed through a static track

    def without(self, gone: np.ndarray) -> Part:
        """A new part of the points not in ``gone`` (no votes: it goes straight to the map)."""
        keep = ~gone
        return Part(
            self.scan,
            self.stamp_ns,
            self.points[keep],
            None if self.labels is None else self.labels[keep],
            None if self.intensity is None else self.intensity[keep],
            self.pose,
        )


@dataclass
class Pending:
    """Everything a live track holds: its parts not yet in the map and its object snapshots."""

    parts: list[Part] = field(default_factory=list)  # not yet in the map
    snapshots: list[Part] = field(default_factory=list)  # kept for the object database
    snapshot_stride: int = 1
    seen_parts: int = 0
    points_seen: int = 0
    points_dropped: int = 0
    lo: np.ndarray = field(default_factory=lambda: np.full(3, np.inf))  # box of everything seen
    hi: np.ndarray = field(default_factory=lambda: np.full(3, -np.inf))
    too_big: bool = False
    sheet: list[bool] = field(default_factory=list)  # per part that could tell: a sheet

    @property
    def age_s(self) -> float:
        """Seconds between its first and its last held part."""
        return (self.parts[-1].stamp_ns - self.parts[0].stamp_ns) * 1e-9


def thickness(points: np.ndarray) -> float:
    """Standard deviation of the points across their main horizontal axis (m)."""
    xy = points[:, :2] - points[:, :2].mean(axis=0)
    a, c = float((xy[:, 0] ** 2).mean()), float((xy[:, 1] ** 2).mean())
    b = float((xy[:, 0] * xy[:, 1]).mean())
    minor = (a + c) / 2 - np.sqrt(((a - c) / 2) ** 2 + b * b)
    return float(np.sqrt(max(minor, 0.0)))
