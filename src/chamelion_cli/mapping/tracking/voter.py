"""The see-through voter: votes of earlier and later scans on whether a point's place was seen through.

Rules and settings: :class:`~chamelion_cli.mapping.tracking.config.ProbeConfig`; the verdict on
the votes: :func:`~chamelion_cli.mapping.tracking.verdicts.seen_through`.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from chamelion_cli.mapping.tracking.config import ProbeConfig
from chamelion_cli.mapping.tracking.parts import Part, Votes

__all__ = ["SeeThroughVoter"]


@dataclass
class _Cohort:
    """The probed points of every part that started its see-through test in one scan.

    Votes are counted here, one array per cohort; each part's :class:`Votes` are views into
    them. One projection per stored scan then serves all cohorts at once, with
    no Python loop over the (many, small) parts.
    """

    k: int
    points: np.ndarray
    free: np.ndarray
    occupied: np.ndarray
    n_free: np.ndarray


class SeeThroughVoter:
    """Keeps the recent scans' range images and the parts collecting votes; counts the votes.

    Scans are numbered by a counter ``k`` that the caller advances once per scan. Per scan the
    caller calls :meth:`look` with the scan's range image, :meth:`start` for each new part to
    test, then :meth:`end_scan`.
    """

    def __init__(self, config: ProbeConfig, voxel: float) -> None:
        self.config = config
        self.voxel = voxel
        self.window = int(config.window)
        self.stride = max(1, int(config.stride))
        self.long_stride = max(0, int(config.long_stride))
        self.long_window = int(config.long_window) if self.long_stride else 0
        #: scans a part waits for its last vote
        self.horizon = max(self.window, self.long_window)
        self.empty_is_free = config.empty_is_free is not False
        self._spec: Any = None  # the range images' spec, from the first one
        self._images: list[tuple[int, np.ndarray, np.ndarray]] = []  # (k, pose, window-min image)
        self._active: list[_Cohort] = []  # parts still collecting votes
        # This scan's new parts, to be probed against earlier scans: (part, a point per voxel,
        # the voxel of each point).
        self._fresh: list[tuple[Part, np.ndarray, np.ndarray]] = []
        self._v_deg: float | None = None  # vertical half window, from the first voting scan

    def votes_at(self, k: int) -> bool:
        """Whether scan ``k`` votes: every ``stride``-th, and every ``long_stride``-th."""
        return k % self.stride == 0 or (self.long_stride > 0 and k % self.long_stride == 0)

    def vote_weight(self, k_image: int, k_part: int) -> float:
        """How much the vote of scan ``k_image`` on a part of scan ``k_part`` counts (0: none).

        Within ``window`` scans, every ``stride``-th scan votes; beyond it, up to
        ``long_window``, every ``long_stride``-th one, its vote weighted by the time it stands
        for, so that the share of free votes is the share of time the point's place was seen
        free.
        """
        dt = abs(k_image - k_part)
        if dt < self.window and k_image % self.stride == 0:
            return 1.0
        if self.window <= dt < self.long_window and k_image % self.long_stride == 0:
            return self.long_stride / self.stride
        return 0.0

    def look(self, k: int, pose: np.ndarray, image: Any) -> np.ndarray | None:
        """Votes of scan ``k`` (its pose and range image) on the parts still collecting votes.

        Returns the scan's window-min image for :meth:`end_scan` (None when it does not vote).
        """
        if not self.votes_at(k):
            return None
        self._spec = image.spec
        if self._v_deg is None:
            self._v_deg = self._vertical_window(image)
        window_min = image.min_filter(self.config.h_deg, self._v_deg)
        self._probe(self._active, k, pose, window_min)
        return window_min

    def start(self, part: Part, k: int) -> None:
        """Give a part of scan ``k`` votes from the stored earlier scans; later scans add theirs."""
        if len(part.points) == 0:
            return
        from chamelion_cli.geometry.voxels import pack_keys, voxel_coords

        keys = pack_keys(voxel_coords(part.points, self.voxel))
        _, first, inverse = np.unique(keys, return_index=True, return_inverse=True)
        part.probe_k = k
        self._fresh.append((part, part.points[first], inverse.reshape(-1)))

    def end_scan(self, k: int, pose: np.ndarray, window_min: np.ndarray | None) -> None:
        """Probe scan ``k``'s new parts against the stored scans, then store scan ``k``'s image."""
        self._probe_fresh(k)
        if window_min is not None:
            self._images.append((k, pose, window_min))
        # Kept while some future part may still take its vote.
        self._images = [
            im
            for im in self._images
            if self.vote_weight(im[0], k + 1) > 0 or self.vote_weight(im[0], k + self.window) > 0
        ]

    def done(self, part: Part, k: int) -> bool:
        """Whether every vote on the part is in by scan ``k`` (always, for parts not probed)."""
        return part.probe_k < 0 or k - part.probe_k >= self.horizon

    def forget_done(self, k: int) -> None:
        """Stop counting votes for parts whose votes are all in by scan ``k``."""
        if self._active:
            self._active = [c for c in self._active if k - c.k < self.horizon]

    def _vertical_window(self, image: Any) -> float:
        """Half height of the vote window: ``v_deg``, or more for sparser beams.

        The window must reach a beam above and below every direction, or the top edge of an
        object between two beams of another scan looks seen through.
        """
        rows = np.flatnonzero(image.occupied.mean(axis=1) > 0.2)
        if len(rows) < 3:
            return self.config.v_deg
        spacing = float(np.median(np.diff(rows))) * image.spec.v_res_deg
        return max(self.config.v_deg, 0.65 * spacing)

    def _probe_fresh(self, k: int) -> None:
        # All of this scan's new parts in one cohort, against each stored scan.
        if not self._fresh:
            return
        pts = np.concatenate([points for _, points, _ in self._fresh])
        n = len(pts)
        cohort = _Cohort(k, pts, np.zeros(n, np.float32), np.zeros(n, np.float32), np.zeros(n, np.int16))
        start = 0
        for p, points, inverse in self._fresh:
            end = start + len(points)
            s = slice(start, end)
            p.votes = Votes(cohort.free[s], cohort.occupied[s], cohort.n_free[s], inverse)
            start = end
        for k_image, pose, window_min in self._images:
            self._probe([cohort], k_image, pose, window_min)
        self._active.append(cohort)
        self._fresh = []

    def _probe(self, cohorts: list[_Cohort], k_image: int, pose: np.ndarray, window_min: np.ndarray) -> None:
        """Votes of one scan (its pose and window-min range image) for the points of ``cohorts``.

        Free: the nearest return of the scan within a small window around the point's direction
        lies well beyond it (the ray went through; the window keeps object edges from voting
        free). Occupied: that return is at the point.
        """
        from chamelion_cli.geometry.range_image import project

        voting = [(c, w) for c in cohorts if (w := self.vote_weight(k_image, c.k)) > 0]
        if not voting:
            return
        pts = np.concatenate([c.points for c, _ in voting]) if len(voting) > 1 else voting[0][0].points
        local = (pts - pose[:3, 3]) @ pose[:3, :3]
        row, col, rng, inside = project(local, self._spec)
        seen = window_min[row, col]
        margin = self.config.margin + self.config.margin_per_m * rng
        free = inside & (seen > rng + margin)
        if not self.empty_is_free:
            free &= np.isfinite(seen)
        occupied = inside & (np.abs(seen - rng) <= margin)
        start = 0
        for c, w in voting:
            end = start + len(c.points)
            c.free += w * free[start:end]
            c.occupied += w * occupied[start:end]
            c.n_free += free[start:end]
            start = end
