"""Tiny constructed worlds with a known answer: ground, walls and boxes, ray-cast from a sensor."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pytest

from chamelion_cli.types import PriorMap, Scan

SENSOR_Z = 1.8


@dataclass
class Box:
    """Axis-aligned box [lo, hi] in the map frame."""

    lo: tuple[float, float, float]
    hi: tuple[float, float, float]


def cast(origin: np.ndarray, boxes: list[Box], beams: int = 32, columns: int = 900, max_range: float = 40.0):
    """Ray-cast a spinning LiDAR at ``origin`` against the ground z=0 and ``boxes``.

    Returns sensor-frame points (identity rotation) and the index of the thing hit (-1 ground).
    """
    el = np.radians(np.linspace(-25.0, 10.0, beams))
    az = np.radians(np.arange(columns) * 360.0 / columns - 180.0)
    e, a = np.meshgrid(el, az, indexing="ij")
    d = np.stack([np.cos(e) * np.cos(a), np.cos(e) * np.sin(a), np.sin(e)], -1).reshape(-1, 3)
    t = np.full(len(d), np.inf)
    hit = np.full(len(d), -2)
    with np.errstate(divide="ignore", invalid="ignore"):
        tg = np.where(d[:, 2] < 0, -origin[2] / d[:, 2], np.inf)
    better = tg < t
    t[better], hit[better] = tg[better], -1
    for bi, b in enumerate(boxes):
        lo = (np.array(b.lo) - origin)[None]
        hi = (np.array(b.hi) - origin)[None]
        with np.errstate(divide="ignore", invalid="ignore"):
            t1, t2 = lo / d, hi / d
        tmin = np.nanmax(np.minimum(t1, t2), axis=1)
        tmax = np.nanmin(np.maximum(t1, t2), axis=1)
        ok = (tmax >= tmin) & (tmax > 0) & (tmin > 0)
        better = ok & (tmin < t)
        t[better], hit[better] = tmin[better], bi
    keep = t < max_range
    return (d[keep] * t[keep, None]).astype(np.float32), hit[keep]


def box_surface(b: Box, step: float = 0.1) -> np.ndarray:
    """Points on the faces of a box (what an accumulated map holds), bottom face excluded."""
    lo, hi = np.array(b.lo), np.array(b.hi)
    pts = []
    axes = [np.arange(lo[i], hi[i] + 1e-9, step) for i in range(3)]
    for i in range(3):
        j, k = [a for a in range(3) if a != i]
        g = np.stack(np.meshgrid(axes[j], axes[k], indexing="ij"), -1).reshape(-1, 2)
        for val in (lo[i], hi[i]):
            if i == 2 and val == lo[2]:
                continue
            p = np.zeros((len(g), 3))
            p[:, i], p[:, j], p[:, k] = val, g[:, 0], g[:, 1]
            pts.append(p)
    return np.unique(np.round(np.concatenate(pts), 3), axis=0)


def ground(extent: float = 25.0, step: float = 0.1) -> np.ndarray:
    g = np.arange(-extent, extent + 1e-9, step)
    xy = np.stack(np.meshgrid(g, g, indexing="ij"), -1).reshape(-1, 2)
    return np.c_[xy, np.zeros(len(xy))]


@dataclass
class Scene:
    """A prior map (with per-point role) and scans of the current world."""

    prior: PriorMap
    role: np.ndarray  # per map point: "ground", "wall", "removed", "occluded"
    scans: list[Scan]
    scan_role: list[np.ndarray]  # per scan point: "ground", "wall", "added", "occluded"


WALL = Box((12.0, -10.0, 0.0), (12.5, 10.0, 3.0))
SHIELD = Box((8.0, -7.5, 0.0), (8.4, -4.5, 2.6))  # a static wall hiding OCCLUDED from the sensor path
OCCLUDED = Box((10.0, -6.6, 0.0), (11.0, -5.6, 1.0))  # static, never visible in session B
REMOVED = Box((5.0, 2.5, 0.0), (6.0, 3.5, 1.2))  # in the map, gone now
ADDED = Box((5.0, -2.0, 0.0), (6.0, -1.0, 1.0))  # new now, absent from the map


def make_scene(num_scans: int = 5) -> Scene:
    """Map: ground, WALL, SHIELD, OCCLUDED, REMOVED. Now: ground, WALL, SHIELD, OCCLUDED, ADDED.

    The sensor drives along y=0 from x=-2 to x=0, so OCCLUDED stays behind SHIELD in every scan.
    """
    parts = [
        (ground(), "ground"),
        (box_surface(WALL), "wall"),
        (box_surface(SHIELD), "wall"),
        (box_surface(OCCLUDED), "occluded"),
        (box_surface(REMOVED), "removed"),
    ]
    pts = np.concatenate([p for p, _ in parts]).astype(np.float32)
    role = np.concatenate([np.full(len(p), r) for p, r in parts])
    prior = PriorMap(points=pts, fields={"label": (role == "removed").astype(np.uint8) * 2})
    now = [WALL, SHIELD, OCCLUDED, ADDED]
    names = np.array(["wall", "wall", "occluded", "added"])
    scans, roles = [], []
    for i, x in enumerate(np.linspace(-2.0, 0.0, num_scans)):
        origin = np.array([x, 0.0, SENSOR_Z])
        pts_s, hit = cast(origin, now)
        pose = np.eye(4)
        pose[:3, 3] = origin
        r = np.where(hit == -1, "ground", names[np.clip(hit, 0, None)])
        label = (r == "added").astype(np.uint8)
        scans.append(Scan(i, 1_000_000_000 + i * 100_000_000, "lidar", pts_s, {"label": label}, pose=pose))
        roles.append(r)
    return Scene(prior, role, scans, roles)


@pytest.fixture(scope="module")
def scene() -> Scene:
    return make_scene()
