"""A tiny ray-cast scene for the mapping tests: ground plane, boxes (static or moving), a spinning LiDAR.

It exists so these tests do not wait on the simulator: rays from a 16-beam sensor are intersected
analytically with a ground plane and axis-aligned boxes, giving real ring patterns, occlusion and
labels (0 static, 251 moving).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from chamelion_cli.mapping.tracking import TrackingConfig
from chamelion_cli.types import Scan


@dataclass
class Box:
    """An axis-aligned box: centre of its base at ``start + velocity * t``; size (sx, sy, sz)."""

    start: tuple[float, float, float]
    size: tuple[float, float, float]
    velocity: tuple[float, float, float] = (0.0, 0.0, 0.0)
    label: int = 0

    def bounds(self, t: float) -> tuple[np.ndarray, np.ndarray]:
        base = np.asarray(self.start) + np.asarray(self.velocity) * t
        half = np.array([self.size[0] / 2, self.size[1] / 2, 0.0])
        lo = base - half
        hi = base + half + np.array([0.0, 0.0, self.size[2]])
        return lo, hi


@dataclass
class Scene:
    boxes: list[Box] = field(default_factory=list)
    ground_z: float = 0.0


def _ray_box(origin: np.ndarray, dirs: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    """Entry distance of each ray into the box (inf where it misses), slab method."""
    with np.errstate(divide="ignore", invalid="ignore"):
        inv = 1.0 / dirs
        t1 = (lo - origin) * inv
        t2 = (hi - origin) * inv
    tmin = np.nanmax(np.minimum(t1, t2), axis=1)
    tmax = np.nanmin(np.maximum(t1, t2), axis=1)
    hit = (tmax >= tmin) & (tmax > 0)
    t = np.where(tmin > 0, tmin, tmax)
    return np.where(hit, t, np.inf)


def cast(
    scene: Scene,
    sensor_xyz: tuple[float, float, float],
    t: float,
    beams: int = 16,
    fov: tuple[float, float] = (-15.0, 15.0),
    azimuths: int = 900,
    max_range: float = 60.0,
    noise: float = 0.0,
    rng: np.random.Generator | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """Points (N, 3) in the sensor frame (axes = map axes) and their labels."""
    elev = np.deg2rad(np.linspace(fov[0], fov[1], beams))
    az = np.linspace(0, 2 * np.pi, azimuths, endpoint=False)
    e, a = np.meshgrid(elev, az, indexing="ij")
    dirs = np.stack([np.cos(e) * np.cos(a), np.cos(e) * np.sin(a), np.sin(e)], axis=-1).reshape(-1, 3)
    origin = np.asarray(sensor_xyz, dtype=np.float64)
    best = np.full(len(dirs), np.inf)
    label = np.zeros(len(dirs), np.int64)
    with np.errstate(divide="ignore"):
        tg = (scene.ground_z - origin[2]) / dirs[:, 2]
    tg = np.where(tg > 0, tg, np.inf)
    best = np.minimum(best, tg)
    for box in scene.boxes:
        lo, hi = box.bounds(t)
        tb = _ray_box(origin, dirs, lo, hi)
        closer = tb < best
        best = np.where(closer, tb, best)
        label = np.where(closer, box.label, label)
    keep = best < max_range
    r = best[keep]
    if noise and rng is not None:
        r = r + rng.normal(0, noise, len(r))
    pts = dirs[keep] * r[:, None]
    return pts.astype(np.float32), label[keep]


def session(
    scene: Scene,
    path_xy: np.ndarray,
    height: float = 1.8,
    dt: float = 0.1,
    **kw,
) -> list[Scan]:
    """Scans along a path of sensor positions (identity rotation), with ``label`` fields."""
    scans = []
    for i, (x, y) in enumerate(path_xy):
        t = i * dt
        pts, lab = cast(scene, (x, y, height), t, **kw)
        pose = np.eye(4)
        pose[:3, 3] = (x, y, height)
        scans.append(
            Scan(
                index=i,
                stamp_ns=round(t * 1e9),
                frame_id="lidar",
                points=pts,
                fields={"label": lab.astype(np.uint32), "intensity": np.full(len(pts), 10.0, np.float32)},
                pose=pose,
            )
        )
    return scans


def count_in_box(points: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> int:
    """How many of ``points`` lie inside the axis-aligned box [lo, hi] (bounds included)."""
    return int(((points >= lo) & (points <= hi)).all(axis=1).sum())


NO_REMOVAL = None
"""A :func:`built_maps` variant: the map with ``hd_removal="none"``."""


def built_maps(scans: list[Scan], out_dir, **variants: TrackingConfig | None) -> dict[str, np.ndarray]:
    """The map points ``build_map`` makes of ``scans`` per named variant.

    A variant's value is the tracking removal's settings (``TrackingConfig()`` for its defaults), or
    :data:`NO_REMOVAL` for a map that keeps everything. The PCDs are written under ``out_dir``.
    """
    from chamelion_cli.io.pcd import read_pcd
    from chamelion_cli.mapping.build import build_map

    maps = {}
    for name, opts in variants.items():
        path = out_dir / f"{name}.pcd"
        if opts is NO_REMOVAL:
            build_map(scans, path, hd_removal="none")
        else:
            build_map(scans, path, removal_config=opts)
        maps[name] = read_pcd(path).points
    return maps
