"""A tiny analytic scene for augmentation tests: flat ground, one wall, box-shaped objects.

Scans are cast with a 16-ring pattern from a sensor 1.7 m above the ground; objects are boxes
sampled on their surface (accumulated) and seen from one side (snapshots).
"""

from __future__ import annotations

import numpy as np

from chamelion_cli.augment.templates import ObjectTemplate

SENSOR_HEIGHT = 1.7
WALL_X = 12.0  # a wall x = WALL_X, |y| < 6, 0 < z < 3


def ring_scan(n_az: int = 900, rings: int = 16, fov: tuple[float, float] = (-15.0, 15.0)) -> np.ndarray:
    """Points (sensor frame) of a 16-ring sensor over flat ground with one wall; sky rays dropped."""
    el = np.radians(np.linspace(fov[0], fov[1], rings))
    az = np.radians(np.arange(n_az) * 360.0 / n_az)
    e, a = np.meshgrid(el, az, indexing="ij")
    d = np.stack([np.cos(e) * np.cos(a), np.cos(e) * np.sin(a), np.sin(e)], -1).reshape(-1, 3)
    t = np.full(len(d), np.inf)
    down = d[:, 2] < -1e-6
    t[down] = -SENSOR_HEIGHT / d[down, 2]
    fwd = d[:, 0] > 1e-6
    tw = np.full(len(d), np.inf)
    tw[fwd] = WALL_X / d[fwd, 0]
    with np.errstate(invalid="ignore"):  # 0 * inf on rays parallel to the wall: masked by fwd below
        hit = d * tw[:, None]
    on_wall = (
        fwd & (np.abs(hit[:, 1]) < 6.0) & (hit[:, 2] + SENSOR_HEIGHT > 0) & (hit[:, 2] + SENSOR_HEIGHT < 3)
    )
    t = np.where(on_wall & (tw < t), tw, t)
    ok = np.isfinite(t) & (t < 60.0)
    return (d[ok] * t[ok, None]).astype(np.float32)


def box_surface(size: tuple[float, float, float], step: float = 0.05) -> np.ndarray:
    """Points on the surface of a box in the object frame (centred in x, y; base at z = 0)."""
    sx, sy, sz = size
    pts = []
    xs, ys = (np.arange(-s / 2, s / 2 + 1e-9, step) for s in (sx, sy))
    zs = np.arange(0, sz + 1e-9, step)
    for x in (-sx / 2, sx / 2):
        y, z = np.meshgrid(ys, zs)
        pts.append(np.stack([np.full(y.size, x), y.ravel(), z.ravel()], 1))
    for y in (-sy / 2, sy / 2):
        x, z = np.meshgrid(xs, zs)
        pts.append(np.stack([x.ravel(), np.full(x.size, y), z.ravel()], 1))
    x, y = np.meshgrid(xs, ys)
    pts.append(np.stack([x.ravel(), y.ravel(), np.full(x.size, sz)], 1))
    return np.concatenate(pts).astype(np.float32)


def box_object(object_id: int, size: tuple[float, float, float] = (1.0, 0.8, 1.2)) -> ObjectTemplate:
    """A box object with one snapshot: its -x face and top, as seen by a sensor at -x."""
    acc = box_surface(size)
    view = np.array([-8.0, 0.0, SENSOR_HEIGHT])
    seen = (acc[:, 0] <= -size[0] / 2 + 1e-6) | (acc[:, 2] >= size[2] - 1e-6)
    snap = acc[seen][::3]
    return ObjectTemplate(object_id, acc, [snap], [view], source="synthetic")
