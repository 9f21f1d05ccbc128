"""Routes along the aisles: platform trajectories at 10 Hz and pedestrian / vehicle paths.

A route is a walk on the aisle grid (no U-turns), shifted to one side of the aisle in the direction
of travel, with rounded corners, resampled by arc length at the platform's speed.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from chamelion_cli.geometry.transforms import rot_rpy
from chamelion_cli.sim.scenes import Layout
from chamelion_cli.sim.world import Ground

__all__ = [
    "PLATFORMS",
    "Platform",
    "Route",
    "grid_walk",
    "nearest_node",
    "offset_polyline",
    "platform_poses",
    "round_corners",
    "route_a",
    "route_b",
]


@dataclass(frozen=True)
class Platform:
    """How the sensor moves: speed (m/s), sensor height above ground, lateral offset in the aisle."""

    name: str
    speed: float
    height: float
    lateral: float  # fraction of the half-aisle width
    turn_radius: float
    sway_deg: float


PLATFORMS = {
    "walk": Platform("walk", 1.3, 1.8, 0.25, 0.6, 0.8),
    "drive": Platform("drive", 4.0, 2.0, 0.35, 3.0, 0.2),
}


class Route:
    """A polyline with arc-length parametrisation."""

    def __init__(self, pts: np.ndarray) -> None:
        keep = np.ones(len(pts), bool)
        keep[1:] = np.linalg.norm(np.diff(pts, axis=0), axis=1) > 1e-9
        self.pts = np.asarray(pts, float)[keep]
        seg = np.linalg.norm(np.diff(self.pts, axis=0), axis=1)
        self.s = np.concatenate([[0.0], np.cumsum(seg)])

    @property
    def length(self) -> float:
        """Total arc length."""
        return float(self.s[-1])

    def at(self, s: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Positions (K, 2) and headings (K,) at arc lengths ``s`` (clamped to the ends)."""
        s = np.clip(np.asarray(s, float), 0.0, self.length)
        i = np.clip(np.searchsorted(self.s, s, side="right") - 1, 0, len(self.pts) - 2)
        u = (s - self.s[i]) / np.maximum(self.s[i + 1] - self.s[i], 1e-12)
        a, b = self.pts[i], self.pts[i + 1]
        pos = a + (b - a) * u[:, None]
        # heading from a slightly wider chord, so rounded corners turn smoothly
        eps = 0.25
        lo, hi = np.clip(s - eps, 0, self.length), np.clip(s + eps, 0, self.length)
        ilo = np.clip(np.searchsorted(self.s, lo, side="right") - 1, 0, len(self.pts) - 2)
        ihi = np.clip(np.searchsorted(self.s, hi, side="right") - 1, 0, len(self.pts) - 2)
        plo = (
            self.pts[ilo]
            + (self.pts[ilo + 1] - self.pts[ilo])
            * ((lo - self.s[ilo]) / np.maximum(self.s[ilo + 1] - self.s[ilo], 1e-12))[:, None]
        )
        phi = (
            self.pts[ihi]
            + (self.pts[ihi + 1] - self.pts[ihi])
            * ((hi - self.s[ihi]) / np.maximum(self.s[ihi + 1] - self.s[ihi], 1e-12))[:, None]
        )
        d = phi - plo
        return pos, np.arctan2(d[:, 1], d[:, 0])


def grid_walk(
    layout: Layout,
    rng: np.random.Generator,
    start: tuple[int, int],
    first: tuple[int, int],
    length: float,
    prefer: set[frozenset] | None = None,
    prefer_weight: float = 6.0,
) -> list[tuple[int, int]]:
    """A walk on the grid from ``start`` via ``first``, no U-turns, at least ``length`` long.

    Edges in ``prefer`` (sets of two nodes) are ``prefer_weight`` times as likely to be taken.
    """
    nodes = [start, first]
    total = float(np.linalg.norm(layout.node(*first) - layout.node(*start)))
    straight_bias = 1.5
    while total < length:
        cur, prev = nodes[-1], nodes[-2]
        options = [n for n in layout.neighbours(*cur) if n != prev]
        if not options:
            options = [prev]
        heading = (cur[0] - prev[0], cur[1] - prev[1])
        w = []
        for n in options:
            weight = 1.0
            if prefer is not None and frozenset((cur, n)) in prefer:
                weight *= prefer_weight
            if (n[0] - cur[0], n[1] - cur[1]) == heading:
                weight *= straight_bias
            w.append(weight)
        p = np.asarray(w) / sum(w)
        nxt = options[int(rng.choice(len(options), p=p))]
        total += float(np.linalg.norm(layout.node(*nxt) - layout.node(*cur)))
        nodes.append(nxt)
    return nodes


def offset_polyline(pts: np.ndarray, offset: float) -> np.ndarray:
    """Shift a polyline of axis-aligned segments ``offset`` to the right of travel."""
    out = []
    for k in range(len(pts)):
        d_in = pts[k] - pts[k - 1] if k > 0 else pts[1] - pts[0]
        d_out = pts[k + 1] - pts[k] if k + 1 < len(pts) else d_in
        d_in = d_in / np.linalg.norm(d_in)
        d_out = d_out / np.linalg.norm(d_out)
        r_in = np.array([d_in[1], -d_in[0]])
        r_out = np.array([d_out[1], -d_out[0]])
        if abs(float(d_in @ d_out)) > 0.99:  # straight on
            out.append(pts[k] + offset * r_in)
        else:  # a right-angle turn: the corner of the two shifted lines
            out.append(pts[k] + offset * (r_in + r_out))
    return np.asarray(out)


def round_corners(pts: np.ndarray, radius: float, samples: int = 8) -> np.ndarray:
    """Replace each interior corner by a quadratic Bezier arc of about ``radius``."""
    if len(pts) < 3:
        return pts
    out = [pts[0]]
    for k in range(1, len(pts) - 1):
        a, b, c = pts[k - 1], pts[k], pts[k + 1]
        la, lc = np.linalg.norm(b - a), np.linalg.norm(c - b)
        r = min(radius, la / 2, lc / 2)
        p0 = b + (a - b) / la * r
        p2 = b + (c - b) / lc * r
        for u in np.linspace(0, 1, samples):
            out.append((1 - u) ** 2 * p0 + 2 * (1 - u) * u * b + u**2 * p2)
    out.append(pts[-1])
    return np.asarray(out)


def path_from_nodes(layout: Layout, nodes: list[tuple[int, int]], offset: float, radius: float) -> Route:
    """The smoothed, side-shifted path through grid nodes."""
    pts = np.asarray([layout.node(*n) for n in nodes])
    return Route(round_corners(offset_polyline(pts, offset), radius))


def nearest_node(layout: Layout, xy: np.ndarray) -> tuple[int, int]:
    """The grid node closest to a point."""
    return int(np.argmin(np.abs(layout.xs - xy[0]))), int(np.argmin(np.abs(layout.ys - xy[1])))


def route_a(
    layout: Layout, rng: np.random.Generator, platform: Platform, length: float
) -> tuple[Route, list]:
    """Session A's route: a walk from a random grid node."""
    start = (int(rng.integers(len(layout.xs))), int(rng.integers(len(layout.ys))))
    first = layout.neighbours(*start)[int(rng.integers(len(layout.neighbours(*start))))]
    nodes = grid_walk(layout, rng, start, first, length + 4 * layout.aisle + 10.0)
    offset = platform.lateral * layout.aisle / 2
    return path_from_nodes(layout, nodes, offset, platform.turn_radius), nodes


def route_b(
    layout: Layout,
    rng: np.random.Generator,
    platform: Platform,
    length: float,
    nodes_a: list,
    path_a: Route,
    used_a: float,
) -> tuple[Route, list, float]:
    """Session B's route: it starts halfway along A's driven part and goes the other way.

    It prefers A's aisles, so most of what B sees was seen by A, but it drives on the other side,
    in the other direction, and may leave A's route.
    """
    mid, _ = path_a.at(np.array([used_a / 2]))
    # the A segment that holds the midpoint: B starts at its far node and drives back along it
    pts = np.asarray([layout.node(*n) for n in nodes_a])
    seg_d = []
    for k in range(len(pts) - 1):
        a, b = pts[k], pts[k + 1]
        u = np.clip((mid[0] - a) @ (b - a) / max((b - a) @ (b - a), 1e-12), 0, 1)
        seg_d.append(np.linalg.norm(a + u * (b - a) - mid[0]))
    k = int(np.argmin(seg_d))
    start, first = nodes_a[k + 1], nodes_a[k]
    prefer = {frozenset((nodes_a[i], nodes_a[i + 1])) for i in range(len(nodes_a) - 1)}
    # long enough for B's frames after its start near A's middle, with slack for cut corners
    lead = float(np.linalg.norm(pts[k + 1] - mid[0]))
    nodes = grid_walk(layout, rng, start, first, length + lead + 4 * layout.aisle + 10.0, prefer)
    offset = platform.lateral * layout.aisle / 2
    path = path_from_nodes(layout, nodes, offset, platform.turn_radius)
    return path, nodes, lead


def start_offset_b(path_b: Route, path_a: Route, used_a: float, search: float | None = None) -> float:
    """Arc length on B's path where B's recording starts: a little before the point closest to the
    middle of A's driven part, looking only at B's first ``search`` metres (B's walk may come back
    to the same place later)."""
    mid, _ = path_a.at(np.array([used_a / 2]))
    end = path_b.length if search is None else min(path_b.length, search)
    s = np.linspace(0, end, max(int(end / 0.1), 2))
    pos, _ = path_b.at(s)
    k = int(np.argmin(np.linalg.norm(pos - mid[0], axis=1)))
    # start a little before it so that B's first half overlaps A's driven part
    return float(max(s[k] - used_a / 4, 0.0))


def platform_poses(
    path: Route,
    ground: Ground,
    platform: Platform,
    frames: int,
    rate_hz: float,
    rng: np.random.Generator,
    s0: float = 0.0,
) -> np.ndarray:
    """Sensor poses (frames, 4, 4) (sensor -> map) along ``path`` from arc length ``s0``.

    Height follows the ground; roll and pitch follow its slope (driving) plus a gentle sway (walking).
    """
    t = np.arange(frames) / rate_hz
    s = s0 + platform.speed * t
    pos, yaw = path.at(s)
    # the ground's slope under the platform, from heights one metre ahead / to the side
    c, sn = np.cos(yaw), np.sin(yaw)
    h0 = ground.height_at(pos[:, 0], pos[:, 1])
    hf = ground.height_at(pos[:, 0] + c, pos[:, 1] + sn)
    hb = ground.height_at(pos[:, 0] - c, pos[:, 1] - sn)
    hl = ground.height_at(pos[:, 0] - sn, pos[:, 1] + c)
    hr = ground.height_at(pos[:, 0] + sn, pos[:, 1] - c)
    pitch = -np.arctan2(hf - hb, 2.0)
    roll = np.arctan2(hl - hr, 2.0)
    phase = rng.uniform(0, 2 * math.pi, 2)
    sway = math.radians(platform.sway_deg)
    roll = roll + sway * np.sin(2 * math.pi * 0.9 * t + phase[0])
    pitch = pitch + sway * np.sin(2 * math.pi * 1.8 * t + phase[1])
    z = h0 + platform.height + (0.02 if platform.name == "walk" else 0.0) * np.sin(2 * math.pi * 1.8 * t)
    out = np.zeros((frames, 4, 4))
    for k in range(frames):
        out[k, :3, :3] = rot_rpy(roll[k], pitch[k], yaw[k])
        out[k, :3, 3] = (pos[k, 0], pos[k, 1], z[k])
        out[k, 3, 3] = 1.0
    return out
