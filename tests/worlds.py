"""Hand-built test worlds: small inputs with a known answer, made in milliseconds without the simulator.

Every test folder builds its scenes, scans, maps and recordings from here; a folder's conftest.py
only wraps them in fixtures. Import it as ``from worlds import ...`` (tests/conftest.py puts this
folder on ``sys.path``). The sections:

- Spinning-sensor rays: :func:`ring_directions` and :func:`ground_distance`, shared by the casters.
- Moving boxes (mapping tests): :class:`Box`, :class:`Scene`, :func:`cast`, :func:`session`,
  :func:`count_in_box`, :func:`built_maps` -- a 16-beam sensor among boxes that may move.
- The change scene (detect tests): :class:`StaticBox`, :func:`cast_static`, :func:`box_faces`,
  :func:`floor_grid`, :func:`make_change_scene` -- a prior map with a role per point and scans of
  the world after a box was removed and another added.
- Ring scan and box objects (augment and train tests): :func:`ring_scan`, :func:`object_box_surface`,
  :func:`box_object` -- a scan over flat ground with one wall, and object templates to paste in it.
- The toy yard (align tests): :class:`ToyWorld` -- surfaces sampled at random, no ray casting.
- Recordings written by independent writers (io tests): :func:`recording_clouds`,
  :func:`recording_poses`, :func:`write_rosbags_rosbag2`, :func:`write_rosbags_ros1`,
  :func:`write_mcap_lib` (and the messages they write, :func:`pointcloud2_msg`, :func:`odometry_msg`).
- Sparse grids (model tests): :func:`random_rows`.

The worlds differ where their tests need them to (beam pattern, whether the sensor may stand inside
a box, the box's description), and each keeps its exact arithmetic: a test's input is bit for bit
what it was when its thresholds were chosen. One module on purpose, although over 500 lines: it is
the one place to look for a test input.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from chamelion_cli.geometry.transforms import matrix_from_xyz_rpy, quat_from_matrix
from chamelion_cli.types import PriorMap, Scan

if TYPE_CHECKING:
    import torch

    from chamelion_cli.augment.templates import ObjectTemplate
    from chamelion_cli.mapping.tracking import TrackingConfig


# ---------------------------------------------------------------------------------------------------
# Spinning-sensor rays
# ---------------------------------------------------------------------------------------------------


def ring_directions(elevation: np.ndarray, azimuth: np.ndarray) -> np.ndarray:
    """Unit ray directions (N, 3) of a spinning sensor, ring by ring; angles in radians."""
    e, a = np.meshgrid(elevation, azimuth, indexing="ij")
    return np.stack([np.cos(e) * np.cos(a), np.cos(e) * np.sin(a), np.sin(e)], axis=-1).reshape(-1, 3)


def ground_distance(dirs: np.ndarray, origin_z: float, ground_z: float = 0.0) -> np.ndarray:
    """Distance along each ray from height ``origin_z`` to the plane z = ``ground_z`` (inf if never)."""
    with np.errstate(divide="ignore", invalid="ignore"):
        t = (ground_z - origin_z) / dirs[:, 2]
    return np.where(t > 0, t, np.inf)


# ---------------------------------------------------------------------------------------------------
# Moving boxes (mapping tests)
# ---------------------------------------------------------------------------------------------------


@dataclass
class Box:
    """An axis-aligned box: centre of its base at ``start + velocity * t``; size (sx, sy, sz).

    ``label`` is what the scans call its points (0 static, 251 moving).
    """

    start: tuple[float, float, float]
    size: tuple[float, float, float]
    velocity: tuple[float, float, float] = (0.0, 0.0, 0.0)
    label: int = 0

    def bounds(self, t: float) -> tuple[np.ndarray, np.ndarray]:
        """The box's corners (lo, hi) at time ``t`` (s)."""
        base = np.asarray(self.start) + np.asarray(self.velocity) * t
        half = np.array([self.size[0] / 2, self.size[1] / 2, 0.0])
        lo = base - half
        hi = base + half + np.array([0.0, 0.0, self.size[2]])
        return lo, hi


@dataclass
class Scene:
    """Boxes (static or moving) on a ground plane z = ``ground_z``."""

    boxes: list[Box] = field(default_factory=list)
    ground_z: float = 0.0


def _ray_box(origin: np.ndarray, dirs: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    """Entry distance of each ray into the box (inf where it misses), slab method.

    A ray that starts inside the box hits it on the way out (a box may move over the sensor).
    """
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
    """Points (N, 3) in the sensor frame (axes = map axes) of a spinning LiDAR at time ``t``, and labels.

    ``noise`` (m, with ``rng``) is added to each range.
    """
    elev = np.deg2rad(np.linspace(fov[0], fov[1], beams))
    az = np.linspace(0, 2 * np.pi, azimuths, endpoint=False)
    dirs = ring_directions(elev, az)
    origin = np.asarray(sensor_xyz, dtype=np.float64)
    best = ground_distance(dirs, origin[2], scene.ground_z)
    label = np.zeros(len(dirs), np.int64)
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
    **kw: Any,
) -> list[Scan]:
    """Scans along a path of sensor positions (identity rotation), one each ``dt`` seconds, with
    ``label`` and ``intensity`` fields; ``kw`` goes to :func:`cast`."""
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


def built_maps(scans: list[Scan], out_dir: Path, **variants: TrackingConfig | None) -> dict[str, np.ndarray]:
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


# ---------------------------------------------------------------------------------------------------
# The change scene (detect tests)
# ---------------------------------------------------------------------------------------------------


@dataclass
class StaticBox:
    """An axis-aligned box [lo, hi] in the map frame that does not move."""

    lo: tuple[float, float, float]
    hi: tuple[float, float, float]


def cast_static(
    origin: np.ndarray, boxes: list[StaticBox], beams: int = 32, columns: int = 900, max_range: float = 40.0
) -> tuple[np.ndarray, np.ndarray]:
    """Ray-cast a spinning LiDAR at ``origin`` against the ground z=0 and ``boxes``.

    Returns sensor-frame points (identity rotation) and the index of the thing hit (-1 ground).
    The sensor must stand outside every box (a ray that starts inside one hits nothing of it).
    """
    el = np.radians(np.linspace(-25.0, 10.0, beams))
    az = np.radians(np.arange(columns) * 360.0 / columns - 180.0)
    d = ring_directions(el, az)
    t = ground_distance(d, origin[2])
    hit = np.where(np.isfinite(t), -1, -2)
    for bi, b in enumerate(boxes):
        # The slab test divides by the direction (the moving-box caster multiplies by its
        # reciprocal): the two differ in the last bit, and each world keeps its own points.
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


def box_faces(b: StaticBox, step: float = 0.1) -> np.ndarray:
    """Points on the faces of a box on a ``step`` grid (what an accumulated map holds), bottom excluded."""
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


def floor_grid(extent: float = 25.0, step: float = 0.1) -> np.ndarray:
    """Points of the ground z = 0 on a ``step`` grid over [-extent, extent]^2."""
    g = np.arange(-extent, extent + 1e-9, step)
    xy = np.stack(np.meshgrid(g, g, indexing="ij"), -1).reshape(-1, 2)
    return np.c_[xy, np.zeros(len(xy))]


@dataclass
class ChangeScene:
    """A prior map (with per-point role) and scans of the current world."""

    prior: PriorMap
    role: np.ndarray  # per map point: "ground", "wall", "removed", "occluded"
    scans: list[Scan]
    scan_role: list[np.ndarray]  # per scan point: "ground", "wall", "added", "occluded"


CHANGE_SENSOR_Z = 1.8
WALL = StaticBox((12.0, -10.0, 0.0), (12.5, 10.0, 3.0))
SHIELD = StaticBox((8.0, -7.5, 0.0), (8.4, -4.5, 2.6))  # a static wall hiding OCCLUDED from the sensor path
OCCLUDED = StaticBox((10.0, -6.6, 0.0), (11.0, -5.6, 1.0))  # static, never visible in session B
REMOVED = StaticBox((5.0, 2.5, 0.0), (6.0, 3.5, 1.2))  # in the map, gone now
ADDED = StaticBox((5.0, -2.0, 0.0), (6.0, -1.0, 1.0))  # new now, absent from the map


def make_change_scene(num_scans: int = 5) -> ChangeScene:
    """Map: ground, WALL, SHIELD, OCCLUDED, REMOVED. Now: ground, WALL, SHIELD, OCCLUDED, ADDED.

    The sensor drives along y=0 from x=-2 to x=0, so OCCLUDED stays behind SHIELD in every scan.
    The map's ``label`` field is the ground truth (2 on the removed box); each scan's ``label``
    is 1 on the added box.
    """
    parts = [
        (floor_grid(), "ground"),
        (box_faces(WALL), "wall"),
        (box_faces(SHIELD), "wall"),
        (box_faces(OCCLUDED), "occluded"),
        (box_faces(REMOVED), "removed"),
    ]
    pts = np.concatenate([p for p, _ in parts]).astype(np.float32)
    role = np.concatenate([np.full(len(p), r) for p, r in parts])
    prior = PriorMap(points=pts, fields={"label": (role == "removed").astype(np.uint8) * 2})
    now = [WALL, SHIELD, OCCLUDED, ADDED]
    names = np.array(["wall", "wall", "occluded", "added"])
    scans, roles = [], []
    for i, x in enumerate(np.linspace(-2.0, 0.0, num_scans)):
        origin = np.array([x, 0.0, CHANGE_SENSOR_Z])
        pts_s, hit = cast_static(origin, now)
        pose = np.eye(4)
        pose[:3, 3] = origin
        r = np.where(hit == -1, "ground", names[np.clip(hit, 0, None)])
        label = (r == "added").astype(np.uint8)
        scans.append(Scan(i, 1_000_000_000 + i * 100_000_000, "lidar", pts_s, {"label": label}, pose=pose))
        roles.append(r)
    return ChangeScene(prior, role, scans, roles)


# ---------------------------------------------------------------------------------------------------
# Ring scan and box objects (augment and train tests)
# ---------------------------------------------------------------------------------------------------

RING_SENSOR_HEIGHT = 1.7
RING_WALL_X = 12.0  # the ring scan's wall: x = RING_WALL_X, |y| < 6, 0 < z < 3 above the ground


def ring_scan(n_az: int = 900, rings: int = 16, fov: tuple[float, float] = (-15.0, 15.0)) -> np.ndarray:
    """Points (sensor frame) of a ring sensor RING_SENSOR_HEIGHT above flat ground and a wall; no sky."""
    d = ring_directions(
        np.radians(np.linspace(fov[0], fov[1], rings)), np.radians(np.arange(n_az) * 360.0 / n_az)
    )
    t = ground_distance(d, 0.0, -RING_SENSOR_HEIGHT)
    fwd = d[:, 0] > 1e-6
    tw = np.full(len(d), np.inf)
    tw[fwd] = RING_WALL_X / d[fwd, 0]
    with np.errstate(invalid="ignore"):  # 0 * inf on rays parallel to the wall: masked by fwd below
        hit = d * tw[:, None]
    z = hit[:, 2] + RING_SENSOR_HEIGHT
    on_wall = fwd & (np.abs(hit[:, 1]) < 6.0) & (z > 0) & (z < 3)
    t = np.where(on_wall & (tw < t), tw, t)
    ok = np.isfinite(t) & (t < 60.0)
    return (d[ok] * t[ok, None]).astype(np.float32)


def object_box_surface(size: tuple[float, float, float], step: float = 0.05) -> np.ndarray:
    """Points on the surface of a box in the object frame (centred in x, y; base at z = 0; no bottom)."""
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
    from chamelion_cli.augment.templates import ObjectTemplate

    acc = object_box_surface(size)
    view = np.array([-8.0, 0.0, RING_SENSOR_HEIGHT])
    seen = (acc[:, 0] <= -size[0] / 2 + 1e-6) | (acc[:, 2] >= size[2] - 1e-6)
    snap = acc[seen][::3]
    return ObjectTemplate(object_id, acc, [snap], [view], source="synthetic")


# ---------------------------------------------------------------------------------------------------
# The toy yard (align tests)
# ---------------------------------------------------------------------------------------------------


class ToyWorld:
    """A yard of uneven ground, boxes and walls (default 60 m x 60 m); ``sample`` draws surface points.

    No ray casting (that is the simulator's job): scans are fresh random samples of the surfaces near
    the sensor, so a scan and the map never share points, as in real data.
    """

    def __init__(self, seed: int = 0, extent: float = 30.0, boxes: int = 30) -> None:
        rng = np.random.default_rng(seed)
        self.extent = extent
        self.boxes = []
        for _ in range(boxes):
            cx, cy = rng.uniform(-extent + 3, extent - 3, 2)
            sx, sy = rng.uniform(0.8, 4.0, 2)
            h = rng.uniform(0.8, 3.5)
            yaw = rng.uniform(0, np.pi)
            self.boxes.append((cx, cy, sx, sy, h, yaw))
        # Two long walls with a gap, so that the yard is not a symmetric field.
        self.boxes.append((0.0, extent - 1.0, 50.0, 0.3, 3.0, 0.0))
        self.boxes.append((-extent + 1.0, -10.0, 0.3, 40.0, 2.5, 0.0))

    @staticmethod
    def ground(x: np.ndarray, y: np.ndarray) -> np.ndarray:
        """Height of the uneven ground at (x, y)."""
        return 0.15 * np.sin(x / 7.0) + 0.1 * np.cos(y / 9.0)

    def sample(
        self,
        rng: np.random.Generator,
        spacing: float,
        center: np.ndarray | None = None,
        radius: float | None = None,
    ) -> np.ndarray:
        """Random surface points, about one per ``spacing``^2 of surface (within ``radius`` of ``center``)."""
        parts = []
        lo, hi = -self.extent, self.extent
        n = int((hi - lo) ** 2 / spacing**2)
        xy = rng.uniform(lo, hi, (n, 2))
        parts.append(np.column_stack([xy, self.ground(xy[:, 0], xy[:, 1])]))
        for cx, cy, sx, sy, h, yaw in self.boxes:
            area = 2 * (sx + sy) * h + sx * sy
            m = max(int(area / spacing**2), 10)
            u = rng.uniform(-0.5, 0.5, (m, 3))
            face = rng.integers(0, 5, m)
            u[face == 0, 0], u[face == 1, 0] = -0.5, 0.5
            u[face == 2, 1], u[face == 3, 1] = -0.5, 0.5
            u[face == 4, 2] = 0.5
            local = u * [sx, sy, h] + [0, 0, h / 2]
            c, s = np.cos(yaw), np.sin(yaw)
            world = local @ np.array([[c, s, 0], [-s, c, 0], [0, 0, 1]]) + [cx, cy, self.ground(cx, cy)]
            parts.append(world)
        pts = np.concatenate(parts)
        if center is not None:
            pts = pts[np.linalg.norm(pts[:, :2] - np.asarray(center)[:2], axis=1) <= radius]
        return pts

    def prior_map(self, seed: int = 1) -> PriorMap:
        """A dense map of the yard (0.1 m spacing)."""
        return PriorMap(self.sample(np.random.default_rng(seed), 0.1).astype(np.float32))

    def trajectory(self, n: int, step: float = 0.5) -> list[np.ndarray]:
        """A gentle curve through the yard at sensor height 1.8 m."""
        poses = []
        for k in range(n):
            yaw = 0.3 + 0.02 * k
            x = -15.0 + sum(step * np.cos(0.3 + 0.02 * j) for j in range(k))
            y = -12.0 + sum(step * np.sin(0.3 + 0.02 * j) for j in range(k))
            poses.append(matrix_from_xyz_rpy(x, y, 1.8 + self.ground(x, y), 0.01, -0.01, yaw))
        return poses

    def scans(
        self,
        poses: list[np.ndarray],
        seed: int = 2,
        radius: float = 30.0,
        noise: float = 0.01,
        published: list[np.ndarray | None] | None = None,
    ) -> list[Scan]:
        """Scans in the sensor frame at the true ``poses``; ``published`` poses go into Scan.pose."""
        rng = np.random.default_rng(seed)
        out = []
        for k, pose in enumerate(poses):
            pts = self.sample(rng, 0.35, center=pose[:3, 3], radius=radius)
            pts = pts + rng.normal(0, noise, pts.shape)
            local = (pts - pose[:3, 3]) @ pose[:3, :3]
            pub = None if published is None else published[k]
            out.append(Scan(k, 1_000_000_000 + k * 100_000_000, "lidar", local.astype(np.float32), pose=pub))
        return out


# ---------------------------------------------------------------------------------------------------
# Recordings written by independent writers (io tests)
# ---------------------------------------------------------------------------------------------------

RECORDING_T0 = 1_700_000_000_000_000_000  # the first message's stamp (ns)
RECORDING_DT = 100_000_000  # between messages (ns)


def recording_clouds(n_scans: int = 4, seed: int = 0) -> list[dict[str, np.ndarray]]:
    """Per-scan field dicts with several dtypes, a count-2 field and NaN rows."""
    rng = np.random.default_rng(seed)
    out = []
    for i in range(n_scans):
        n = 200 + 31 * i
        c = {
            "x": (rng.normal(size=n) * 20).astype(np.float32),
            "y": (rng.normal(size=n) * 20).astype(np.float32),
            "z": rng.normal(size=n).astype(np.float32),
            "intensity": rng.random(n, dtype=np.float32),
            "ring": rng.integers(0, 64, n).astype(np.uint16),
            "label": rng.choice(np.array([0, 1, 251], np.uint32), n),
            "t": rng.random(n),
            "uv": rng.integers(-100, 100, (n, 2)).astype(np.int16),
        }
        c["x"][i] = np.nan
        out.append(c)
    return out


def recording_poses(n_scans: int) -> list[np.ndarray]:
    """One sensor pose per scan of :func:`recording_clouds`."""
    return [matrix_from_xyz_rpy(2.0 * i, 0.5 * i, 0.1, 0, 0, 0.2 * i) for i in range(n_scans)]


def pointcloud2_msg(
    ts: Any, fields_dict: dict[str, np.ndarray], stamp_ns: int, frame: str, ros1: bool = False
) -> Any:
    """A sensor_msgs/PointCloud2 message of the ``rosbags`` typestore ``ts`` (ROS1 header if ``ros1``)."""
    from chamelion_cli.io.pointcloud2 import encode_pointcloud2

    t = ts.types
    pf, step, data = encode_pointcloud2(fields_dict)
    n = len(data) // step
    sec, nsec = divmod(stamp_ns, 1_000_000_000)
    stamp = t["builtin_interfaces/msg/Time"](sec=sec, nanosec=nsec)
    header = (
        t["std_msgs/msg/Header"](seq=0, stamp=stamp, frame_id=frame)
        if ros1
        else t["std_msgs/msg/Header"](stamp=stamp, frame_id=frame)
    )
    return t["sensor_msgs/msg/PointCloud2"](
        header=header,
        height=1,
        width=n,
        fields=[
            t["sensor_msgs/msg/PointField"](name=f.name, offset=f.offset, datatype=f.datatype, count=f.count)
            for f in pf
        ],
        is_bigendian=False,
        point_step=step,
        row_step=step * n,
        data=np.frombuffer(data, np.uint8),
        is_dense=False,
    )


def odometry_msg(ts: Any, stamp_ns: int, pose: np.ndarray, ros1: bool = False) -> Any:
    """A nav_msgs/Odometry message of the ``rosbags`` typestore ``ts`` at ``pose`` (map -> lidar)."""
    t = ts.types
    sec, nsec = divmod(stamp_ns, 1_000_000_000)
    stamp = t["builtin_interfaces/msg/Time"](sec=sec, nanosec=nsec)
    header = (
        t["std_msgs/msg/Header"](seq=0, stamp=stamp, frame_id="map")
        if ros1
        else t["std_msgs/msg/Header"](stamp=stamp, frame_id="map")
    )
    q = quat_from_matrix(pose)
    p = t["geometry_msgs/msg/Pose"](
        position=t["geometry_msgs/msg/Point"](x=pose[0, 3], y=pose[1, 3], z=pose[2, 3]),
        orientation=t["geometry_msgs/msg/Quaternion"](x=q[0], y=q[1], z=q[2], w=q[3]),
    )
    v = t["geometry_msgs/msg/Vector3"](x=0.0, y=0.0, z=0.0)
    return t["nav_msgs/msg/Odometry"](
        header=header,
        child_frame_id="lidar",
        pose=t["geometry_msgs/msg/PoseWithCovariance"](pose=p, covariance=np.zeros(36)),
        twist=t["geometry_msgs/msg/TwistWithCovariance"](
            twist=t["geometry_msgs/msg/Twist"](linear=v, angular=v), covariance=np.zeros(36)
        ),
    )


def write_rosbags_rosbag2(
    path: Path, clouds: list[dict[str, np.ndarray]], poses: list[np.ndarray], storage: str, start: int = 0
) -> None:
    """rosbag2 (sqlite3 or mcap) written by rosbags' own Writer and serializer."""
    from rosbags.rosbag2 import StoragePlugin, Writer
    from rosbags.typesys import Stores, get_typestore

    ts = get_typestore(Stores.ROS2_HUMBLE)
    plugin = StoragePlugin.SQLITE3 if storage == "sqlite3" else StoragePlugin.MCAP
    with Writer(path, version=8, storage_plugin=plugin) as w:
        cc = w.add_connection("/points", "sensor_msgs/msg/PointCloud2", typestore=ts)
        oc = w.add_connection("/odom", "nav_msgs/msg/Odometry", typestore=ts)
        w.set_custom_data("who", "rosbags")
        for k, (c, p) in enumerate(zip(clouds, poses, strict=True)):
            s = RECORDING_T0 + (start + k) * RECORDING_DT
            w.write(oc, s, ts.serialize_cdr(odometry_msg(ts, s, p), "nav_msgs/msg/Odometry"))
            w.write(
                cc, s, ts.serialize_cdr(pointcloud2_msg(ts, c, s, "lidar"), "sensor_msgs/msg/PointCloud2")
            )


def write_rosbags_ros1(
    path: Path, clouds: list[dict[str, np.ndarray]], poses: list[np.ndarray], start: int = 0
) -> None:
    """A ROS1 bag written by rosbags' rosbag1 Writer (ROS1 serialization, unaligned payloads)."""
    from rosbags.rosbag1 import Writer
    from rosbags.typesys import Stores, get_typestore

    ts = get_typestore(Stores.ROS1_NOETIC)
    with Writer(path) as w:
        cc = w.add_connection("/points", "sensor_msgs/msg/PointCloud2", typestore=ts)
        oc = w.add_connection("/odom", "nav_msgs/msg/Odometry", typestore=ts)
        for k, (c, p) in enumerate(zip(clouds, poses, strict=True)):
            s = RECORDING_T0 + (start + k) * RECORDING_DT
            w.write(oc, s, ts.serialize_ros1(odometry_msg(ts, s, p, ros1=True), "nav_msgs/msg/Odometry"))
            w.write(
                cc,
                s,
                ts.serialize_ros1(
                    pointcloud2_msg(ts, c, s, "lidar", ros1=True), "sensor_msgs/msg/PointCloud2"
                ),
            )


def write_mcap_lib(
    path: Path,
    clouds: list[dict[str, np.ndarray]],
    start: int = 0,
    compression: str = "lz4",
    chunk_size: int = 4096,
) -> None:
    """A bare MCAP written by the `mcap` package's Writer (small lz4 chunks, several per cloud)."""
    from mcap.writer import CompressionType, Writer
    from rosbags.typesys import Stores, get_typestore

    ts = get_typestore(Stores.LATEST)
    msgdef, _ = ts.generate_msgdef("sensor_msgs/msg/PointCloud2", ros_version=2)
    comp = {"lz4": CompressionType.LZ4, "zstd": CompressionType.ZSTD, "none": CompressionType.NONE}[
        compression
    ]
    with path.open("wb") as fh:
        w = Writer(fh, chunk_size=chunk_size, compression=comp)
        w.start(profile="ros2", library="test")
        sid = w.register_schema("sensor_msgs/msg/PointCloud2", "ros2msg", msgdef.encode())
        cid = w.register_channel("/points", "cdr", sid)
        w.add_metadata("chamelion", {"config": "{}"})
        for k, c in enumerate(clouds):
            s = RECORDING_T0 + (start + k) * RECORDING_DT
            raw = ts.serialize_cdr(pointcloud2_msg(ts, c, s, "lidar"), "sensor_msgs/msg/PointCloud2")
            w.add_message(cid, log_time=s, data=bytes(raw), publish_time=s)
        w.finish()


# ---------------------------------------------------------------------------------------------------
# Sparse grids (model tests)
# ---------------------------------------------------------------------------------------------------


def random_rows(
    rng: np.random.Generator, n: int, size: int, t_values: tuple[int, ...] = (0,), stride: int = 1
) -> torch.Tensor:
    """Up to ``n`` unique (batch 0, x, y, z, t) rows in a size^3 cube (multiples of ``stride``)."""
    import torch

    xyz = rng.integers(0, size, (n, 3)) * stride
    t = rng.choice(np.asarray(t_values), n)
    rows = np.c_[np.zeros(n, np.int64), xyz, t]
    return torch.from_numpy(np.unique(rows, axis=0))
