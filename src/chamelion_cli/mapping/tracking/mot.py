"""Multi-object tracking of clusters in the map frame: constant-velocity Kalman filters on the box
centre (x, y), Hungarian association with gates on distance, overlap and size change.

A track is *dynamic* when it has been matched ``min_hits`` times and its centre has moved farther
from where it was first seen than its own largest side so far (and at least ``min_motion``): the
paper's Sec. III-A rule. Callers take the verdict when the track ends, so every point the track
ever owned can be dropped.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from chamelion_cli.geometry.cluster import Cluster

__all__ = ["MultiObjectTracker", "Track", "TrackerConfig"]


@dataclass(frozen=True)
class TrackerConfig:
    """Association gates, filter noise and the dynamic rule."""

    gate_distance: float = 2.0  # m between the predicted and the measured box centre
    gate_margin: float = 0.3  # m: boxes grown by this much must overlap
    max_size_change: float = 0.95  # |V1 - V2| / max(V1, V2) of box volumes
    max_misses: int = 3  # scans a track lives on without a match
    accel_noise: float = 2.0  # m/s^2, constant-velocity model's process noise
    meas_noise: float = 0.15  # m, box-centre measurement noise
    init_speed: float = 2.0  # m/s, prior speed uncertainty of a new track
    min_hits: int = 3  # matches before a track may be called dynamic
    min_motion: float = 0.5  # m: never dynamic for less displacement than this
    size_quantile: float = 1.0  # "its own size": this quantile of the largest box side over its hits


@dataclass
class Track:
    """One tracked object."""

    id: int
    x: np.ndarray  # (4,) state: x, y, vx, vy
    P: np.ndarray  # (4, 4) covariance
    lo: np.ndarray  # last measured box
    hi: np.ndarray
    first_centre: np.ndarray
    first_scan: int
    last_scan: int
    hits: int = 1
    misses: int = 0
    max_side: float = 0.0
    sides: list[float] = field(default_factory=list)
    max_displacement: float = 0.0
    dynamic: bool = False

    @property
    def centre(self) -> np.ndarray:
        """Last measured box centre."""
        return (self.lo + self.hi) / 2

    @property
    def speed(self) -> float:
        """Filtered speed (m/s)."""
        return float(np.hypot(self.x[2], self.x[3]))


def _box_iou(lo_a: np.ndarray, hi_a: np.ndarray, lo_b: np.ndarray, hi_b: np.ndarray) -> np.ndarray:
    """Pairwise 3D IoU of axis-aligned boxes, (A, B)."""
    inter = np.clip(
        np.minimum(hi_a[:, None], hi_b[None]) - np.maximum(lo_a[:, None], lo_b[None]), 0, None
    ).prod(axis=2)
    va = np.clip(hi_a - lo_a, 1e-3, None).prod(axis=1)
    vb = np.clip(hi_b - lo_b, 1e-3, None).prod(axis=1)
    return inter / (va[:, None] + vb[None] - inter)


class MultiObjectTracker:
    """Tracks clusters scan by scan; :meth:`step` returns the track of each detection."""

    def __init__(self, config: TrackerConfig | None = None) -> None:
        self.config = config or TrackerConfig()
        self.tracks: dict[int, Track] = {}
        self._next_id = 0
        self._last_stamp: float | None = None

    def _predict(self, dt: float) -> None:
        if not self.tracks or dt <= 0:
            return
        c = self.config
        F = np.eye(4)
        F[0, 2] = F[1, 3] = dt
        q = c.accel_noise**2
        g = np.array([dt * dt / 2, dt])
        Q = np.zeros((4, 4))
        for a, b in ((0, 2), (1, 3)):  # per axis: [pos, vel] block of the white-acceleration model
            Q[np.ix_([a, b], [a, b])] = q * np.outer(g, g)
        for t in self.tracks.values():
            t.x = F @ t.x
            t.P = F @ t.P @ F.T + Q

    def _cost(self, dets: list[Cluster]) -> tuple[np.ndarray, list[int]]:
        c = self.config
        ids = list(self.tracks)
        tr = [self.tracks[i] for i in ids]
        pred_xy = np.array([t.x[:2] for t in tr])
        shift = np.zeros((len(tr), 3))
        shift[:, :2] = pred_xy - np.array([t.centre[:2] for t in tr])
        t_lo = np.array([t.lo for t in tr]) + shift
        t_hi = np.array([t.hi for t in tr]) + shift
        d_lo = np.array([d.lo for d in dets])
        d_hi = np.array([d.hi for d in dets])
        d_c = (d_lo + d_hi) / 2
        dist = np.linalg.norm(pred_xy[:, None] - d_c[None, :, :2], axis=2)
        iou = _box_iou(t_lo, t_hi, d_lo, d_hi)
        m = c.gate_margin
        overlap = _box_iou(t_lo - m, t_hi + m, d_lo - m, d_hi + m) > 0
        vt = np.clip(t_hi - t_lo, 0.05, None).prod(axis=1)
        vd = np.clip(d_hi - d_lo, 0.05, None).prod(axis=1)
        change = np.abs(vt[:, None] - vd[None]) / np.maximum(vt[:, None], vd[None])
        cost = (1.0 - iou) + dist / c.gate_distance + change
        ok = (dist <= c.gate_distance) & overlap & (change <= c.max_size_change)
        return np.where(ok, cost, np.inf), ids

    def _update(self, pairs: list[tuple[Track, Cluster]], scan: int) -> None:
        """Kalman update of every matched track at once (position-only measurement)."""
        if not pairs:
            return
        r2 = self.config.meas_noise**2
        x = np.stack([t.x for t, _ in pairs])
        P = np.stack([t.P for t, _ in pairs])
        z = np.stack([(d.lo[:2] + d.hi[:2]) / 2 for _, d in pairs])
        S = P[:, :2, :2] + r2 * np.eye(2)
        K = P[:, :, :2] @ np.linalg.inv(S)  # (k, 4, 2)
        x = x + np.einsum("kij,kj->ki", K, z - x[:, :2])
        P = P - K @ P[:, :2, :]
        for i, (t, det) in enumerate(pairs):
            t.x, t.P = x[i], P[i]
            t.lo, t.hi = det.lo.copy(), det.hi.copy()
            t.hits += 1
            t.misses = 0
            t.last_scan = scan
            self._judge(t)

    def _judge(self, t: Track) -> None:
        c = self.config
        size = t.hi - t.lo
        t.max_side = max(t.max_side, float(size.max()))
        t.sides.append(float(size.max()))
        t.max_displacement = max(t.max_displacement, float(np.hypot(*(t.centre[:2] - t.first_centre[:2]))))
        # Re-judged at every match: the size seen so far only grows, so a piece of a large
        # surface that looked like it moved becomes static again once more of it is seen.
        side = t.max_side if c.size_quantile >= 1 else float(np.quantile(t.sides, c.size_quantile))
        t.dynamic = t.hits >= c.min_hits and t.max_displacement > max(side, c.min_motion)

    def _new(self, det: Cluster, scan: int) -> Track:
        c = self.config
        x = np.array([*det.centre[:2], 0.0, 0.0])
        P = np.diag([c.meas_noise**2, c.meas_noise**2, c.init_speed**2, c.init_speed**2])
        t = Track(self._next_id, x, P, det.lo.copy(), det.hi.copy(), det.centre.copy(), scan, scan)
        self._judge(t)
        self.tracks[t.id] = t
        self._next_id += 1
        return t

    def step(self, detections: list[Cluster], stamp_s: float, scan: int) -> tuple[np.ndarray, list[Track]]:
        """Associate one scan's clusters; returns (track id per detection, tracks that ended)."""
        from scipy.optimize import linear_sum_assignment

        dt = 0.0 if self._last_stamp is None else stamp_s - self._last_stamp
        self._last_stamp = stamp_s
        self._predict(dt)
        assigned = np.full(len(detections), -1, np.int64)
        matched: set[int] = set()
        if self.tracks and detections:
            cost, ids = self._cost(detections)
            finite = np.isfinite(cost)
            if finite.any():
                big = np.where(finite, cost, 1e6)
                rows, cols = linear_sum_assignment(big)
                pairs = []
                for r, col in zip(rows, cols, strict=True):
                    if finite[r, col]:
                        tid = ids[r]
                        pairs.append((self.tracks[tid], detections[col]))
                        assigned[col] = tid
                        matched.add(tid)
                self._update(pairs, scan)
        for j, det in enumerate(detections):
            if assigned[j] < 0:
                t = self._new(det, scan)
                assigned[j] = t.id
                matched.add(t.id)
        ended = []
        for tid in list(self.tracks):
            if tid in matched:
                continue
            t = self.tracks[tid]
            t.misses += 1
            if t.misses > self.config.max_misses:
                ended.append(self.tracks.pop(tid))
        return assigned, ended

    def drop(self, track_id: int) -> None:
        """Forget a track (its detection was given to another one)."""
        self.tracks.pop(track_id, None)

    def flush(self) -> list[Track]:
        """End every live track (at the end of a session)."""
        ended = list(self.tracks.values())
        self.tracks.clear()
        return ended
