"""Scenario generation: world, changes, routes, agents, ray-cast sessions, ground truth, files.

:func:`build_scenario` makes everything that does not need ray casting (cheap, deterministic);
:func:`simulate_session` casts one session's frames; :func:`simulate_scenario` runs it all and
writes the output directory (``docs/simulate.md`` describes the files).

Every random draw comes from a numpy ``Generator`` seeded from ``(seed, stream)``; the ray caster
is per-ray independent, so the output is the same bit for bit for the same arguments.
"""

from __future__ import annotations

import json
import math
import os
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from chamelion_cli.errors import InputError, OutputExistsError
from chamelion_cli.geometry.transforms import matrix_from_xyz_rpy, quat_from_matrix
from chamelion_cli.io.atomic import atomic_dir, check_output_dir
from chamelion_cli.sim import object_library as lib
from chamelion_cli.sim.agents import Agent, agent_rows, plan_agents
from chamelion_cli.sim.codes import GROUND
from chamelion_cli.sim.scenes import SCENES, Scene, build_scene
from chamelion_cli.sim.sensors import SensorModel, get_sensor
from chamelion_cli.sim.trajectory import (
    PLATFORMS,
    Route,
    path_from_nodes,
    platform_poses,
    route_a,
    route_b,
    start_offset_b,
)
from chamelion_cli.sim.world import Instance, RayCaster, World
from chamelion_cli.types import Label

__all__ = [
    "Frame",
    "Scenario",
    "SessionPlan",
    "build_scenario",
    "simulate_scenario",
    "simulate_session",
]

FORMAT_VERSION = 1
TOPIC_POINTS = "/lidar/points"
TOPIC_ODOM = "/odom"
MAP_FRAME = "map"
SENSOR_FRAME = "lidar"
# session A starts 2024-03-04 09:00:00 UTC; session B 91 days later
T0_A = 1_709_542_800_000_000_000
T0_B = T0_A + 91 * 86_400 * 1_000_000_000

# fixed random-stream numbers, so adding a stream never shifts another
_S_SCENE, _S_ROUTE, _S_CHANGE, _S_AGENTS, _S_POSE, _S_NOISE, _S_NOISE_POSE = 1, 2, 3, 4, 5, 6, 7


def _rng(seed: int, *stream: int) -> np.random.Generator:
    return np.random.default_rng([int(seed), *stream])


@dataclass
class SessionPlan:
    """One session before ray casting: true and published poses, stamps, agents."""

    name: str
    poses: np.ndarray  # (F, 4, 4) true sensor -> map
    published: np.ndarray  # (F, 4, 4) what the bag's odometry and tf carry
    stamps_ns: np.ndarray  # (F,) int64
    agents: list[Agent]
    route: Route


@dataclass
class Scenario:
    """Everything about a scenario except the ray-cast points."""

    scene: Scene
    sensor: SensorModel
    seed: int
    sessions: dict[str, SessionPlan]
    changes: dict[str, list]
    pose_noise: float
    pose_offset: np.ndarray
    voxel: float
    options: dict = field(default_factory=dict)

    @property
    def world(self) -> World:
        """The world holding both sessions' instances."""
        return self.scene.world

    def caster(self, session: str) -> RayCaster:
        """A ray caster over the static world of session ``a`` or ``b``."""
        return self.world.caster(session)


@dataclass
class Frame:
    """One simulated scan: points in the sensor frame with intensity, label and hit instance."""

    index: int
    stamp_ns: int
    pose: np.ndarray
    points: np.ndarray  # (N, 3) float32, sensor frame
    intensity: np.ndarray  # (N,) float32
    label: np.ndarray  # (N,) uint8
    instance: np.ndarray  # (N,) int32, world instance id (0 = ground)

    def points_in_map(self) -> np.ndarray:
        """The points in the map frame (float64) under the true pose."""
        return self.points.astype(np.float64) @ self.pose[:3, :3].T + self.pose[:3, 3]


def _split_counts(total: int, mix: tuple[float, float, float]) -> tuple[int, int, int]:
    w = np.maximum(np.asarray(mix, float), 0.0)
    if w.sum() <= 0:
        raise InputError("--mix needs at least one positive weight (added, removed, moved)")
    raw = total * w / w.sum()
    out = np.floor(raw).astype(int)
    for i in np.argsort(-(raw - out), kind="stable")[: total - out.sum()]:
        out[i] += 1
    return int(out[0]), int(out[1]), int(out[2])


def _near(points_xy: np.ndarray, x: float, y: float, radius: float) -> bool:
    return bool(np.min(np.hypot(points_xy[:, 0] - x, points_xy[:, 1] - y)) < radius)


@dataclass(frozen=True)
class _View:
    """Where a sensor with a limited field of view looks during one session.

    A point is seen when, from at least one of the session's poses, it lies within ``half_angle``
    (radians) of the sensor's +x axis and between ``near`` and ``far`` metres away. Occlusion is
    left to the ray caster: this only keeps changes out of places the sensor never faces.
    """

    poses: np.ndarray  # (F, 4, 4) sensor -> map
    half_angle: float
    near: float
    far: float

    def sees(self, p: np.ndarray) -> bool:
        """Whether the map point ``p`` (3,) is in view from some pose."""
        d = np.einsum("fji,fj->fi", self.poses[:, :3, :3], p[None, :] - self.poses[:, :3, 3])
        r = np.linalg.norm(d, axis=1)
        ok = (r > self.near) & (r < self.far)
        return bool(np.any(ok & (d[:, 0] > r * math.cos(self.half_angle))))

    def ahead(self, rng: np.random.Generator) -> tuple[float, float]:
        """A random map (x, y) ahead of a random pose, within the cone's width (for :meth:`sees`)."""
        k = int(rng.integers(len(self.poses)))
        fwd = self.poses[k, :2, 0] / max(float(np.linalg.norm(self.poses[k, :2, 0])), 1e-9)
        d = float(rng.uniform(self.near + 1.0, self.far - 1.0))
        side = float(rng.uniform(-1.0, 1.0)) * d * math.tan(self.half_angle)
        x, y = self.poses[k, :2, 3] + d * fwd + side * np.array([-fwd[1], fwd[0]])
        return float(x), float(y)


# A change for a limited-view sensor is kept where the sensor faces it squarely and sees it from close
# enough to hit it with many rays: 8 degrees inside the cone's edge, 2-20 m away.
_VIEW_MARGIN_DEG = 8.0
_VIEW_NEAR, _VIEW_FAR = 2.0, 20.0


def _views(model: SensorModel, poses_a: np.ndarray, poses_b: np.ndarray) -> tuple[_View, _View] | None:
    if model.pattern == "spinning":
        return None
    half = math.radians(max(model.fov_deg / 2.0 - _VIEW_MARGIN_DEG, 1.0))
    return (_View(poses_a, half, _VIEW_NEAR, _VIEW_FAR), _View(poses_b, half, _VIEW_NEAR, _VIEW_FAR))


def _place_in_view(
    scene: Scene,
    rng: np.random.Generator,
    view: _View,
    kinds: list[str],
    weights: np.ndarray,
    centre: Callable[[float, float, float | None, float], np.ndarray],
) -> Instance | None:
    """Add one movable object at a free spot that ``view`` sees; None when 20 tries find none."""
    kind = str(rng.choice(kinds, p=weights / weights.sum()))
    parts, (hx, hy, h) = lib.build(kind, rng)
    for _ in range(20):
        x, y = view.ahead(rng)
        yaw = float(rng.uniform(0, 2 * math.pi))
        if view.sees(centre(x, y, None, h)) and scene.occupancy.is_free(
            x, y, yaw, hx + scene.gap, hy + scene.gap
        ):
            return scene.put(
                kind, "object", parts, (hx, hy, h), x, y, yaw, in_a=False, in_b=True, status="added"
            )
    return None


def _make_changes(
    scene: Scene,
    rng: np.random.Generator,
    xy_a: np.ndarray,
    xy_b: np.ndarray,
    counts: tuple[int, int, int],
    radius: float,
    views: tuple[_View, _View] | None = None,
) -> dict[str, list]:
    """Remove, move and add objects close to both routes; returns the change lists (ids).

    With ``views`` (session A's and B's, for a sensor that does not see all round), a change must
    also lie in the sensor's view: a removed or moved object in both sessions' views, an added
    object or a move's new place in session B's.
    """
    world = scene.world
    n_add, n_rem, n_move = counts

    def centre(x: float, y: float, z: float | None, h: float) -> np.ndarray:
        if z is None:
            z = float(world.ground.height_at(np.array([x]), np.array([y]))[0])
        return np.array([x, y, z + 0.5 * h])

    candidates = [
        inst
        for inst in world.instances
        if inst.category == "object"
        and _near(xy_a, inst.x, inst.y, radius)
        and _near(xy_b, inst.x, inst.y, radius)
        and (views is None or all(v.sees(centre(inst.x, inst.y, inst.z, inst.half_size[2])) for v in views))
    ]
    order = rng.permutation(len(candidates))
    picked = [candidates[i] for i in order]
    removed: list[int] = []
    moved: list[dict] = []
    added: list[int] = []
    # moves first (a move can fail for want of a free spot nearby), then removals from the rest
    used: set[int] = set()
    for inst in picked:
        if len(moved) >= n_move:
            break
        hx, hy, h = inst.half_size
        for _ in range(200):
            dist = float(rng.uniform(1.5, 8.0))
            ang = float(rng.uniform(0, 2 * math.pi))
            x, y = inst.x + dist * math.cos(ang), inst.y + dist * math.sin(ang)
            yaw = inst.yaw + float(rng.normal(0, 0.6))
            if not (_near(xy_a, x, y, radius) and _near(xy_b, x, y, radius)):
                continue
            if views is not None and not views[1].sees(centre(x, y, None, h)):
                continue
            if scene.occupancy.is_free(x, y, yaw, hx + scene.gap, hy + scene.gap):
                new = scene.put(inst.kind, inst.category, inst.parts, inst.half_size, x, y, yaw,
                                in_a=False, in_b=True, status="moved_to")  # fmt: skip
                inst.in_b = False
                inst.status = "moved_from"
                inst.pair = new.id
                new.pair = inst.id
                moved.append({"from": inst.id, "to": new.id})
                used.add(inst.id)
                break
    for inst in picked:
        if len(removed) >= n_rem:
            break
        if inst.id in used:
            continue
        inst.in_b = False
        inst.status = "removed"
        removed.append(inst.id)
    kinds = list(scene.movable)
    weights = np.array([scene.movable[k] for k in kinds], float)
    tries = 0
    while len(added) < n_add and tries < 100 * max(n_add, 1):
        tries += 1
        if views is not None:
            inst = _place_in_view(scene, rng, views[1], kinds, weights, centre)
            if inst is not None:
                added.append(inst.id)
            continue
        anchor = xy_b[int(rng.integers(len(xy_b)))]
        kind = str(rng.choice(kinds, p=weights / weights.sum()))
        r = radius * 0.8
        region = (anchor[0] - r, anchor[1] - r, anchor[0] + r, anchor[1] + r)
        inst = scene.place(kind, "object", rng, region, tries=20, in_a=False, in_b=True, status="added")
        if inst is not None:
            added.append(inst.id)
    return {"added": added, "removed": removed, "moved": moved}


def build_scenario(
    scene: str = "site",
    sensor: str = "os1-32",
    seed: int = 0,
    frames: int = 60,
    frames_b: int | None = None,
    pose_noise: float = 0.0,
    changes: int = 8,
    mix: tuple[float, float, float] = (0.4, 0.4, 0.2),
    pedestrians: int | None = None,
    vehicles: int | None = None,
    platform: str | None = None,
    size: str = "small",
    voxel: float = 0.1,
    single_session: bool = False,
) -> Scenario:
    """Lay out a scenario: scene, routes, changes, agents, (noisy) published poses.

    Raises :class:`~chamelion_cli.errors.InputError` on a bad option.
    """
    if scene not in SCENES:
        raise InputError(f"unknown scene {scene!r}; choose one of: {', '.join(SCENES)}")
    model = get_sensor(sensor)
    if frames < 1 or frames > 100_000:
        raise InputError(f"--frames must be between 1 and 100000, got {frames}")
    frames_b = frames if frames_b is None else frames_b
    if frames_b < 1:
        raise InputError(f"frames of session B must be at least 1, got {frames_b}")
    if not (0.0 <= pose_noise <= 20.0) or not math.isfinite(pose_noise):
        raise InputError(f"--pose-noise must be between 0 and 20, got {pose_noise}")
    if changes < 0:
        raise InputError(f"--changes must be >= 0, got {changes}")
    if not (0.01 <= voxel <= 2.0):
        raise InputError(f"--voxel must be between 0.01 and 2 m, got {voxel}")
    if size not in ("small", "large"):
        raise InputError(f"--size must be small or large, got {size!r}")
    counts = _split_counts(changes, mix)

    sc = build_scene(scene, _rng(seed, _S_SCENE), size)
    plat_name = platform or sc.platform
    if plat_name not in PLATFORMS:
        raise InputError(f"unknown platform {plat_name!r}; choose one of: {', '.join(PLATFORMS)}")
    plat = PLATFORMS[plat_name]
    if pedestrians is None:
        pedestrians = 4 if scene == "site" else 3
    if vehicles is None:
        vehicles = 1 if scene == "site" else 0
    if pedestrians < 0 or vehicles < 0:
        raise InputError("--pedestrians and --vehicles must be >= 0")

    rate = model.rate_hz
    rr = _rng(seed, _S_ROUTE)
    used_a = plat.speed * (frames - 1) / rate
    path_a, nodes_a = route_a(sc.layout, rr, plat, used_a)
    poses_a = platform_poses(path_a, sc.world.ground, plat, frames, rate, rr)
    used_b = plat.speed * (frames_b - 1) / rate
    if model.pattern == "spinning":
        path_b, _, lead = route_b(sc.layout, rr, plat, used_b, nodes_a, path_a, used_a)
        s0_b = start_offset_b(path_b, path_a, used_a, search=lead + 2 * plat.turn_radius + sc.layout.aisle)
    else:
        # A forward-looking sensor that came back the other way would look at the backs of what it
        # saw before and share almost no view with session A; a repeated mission drives the same
        # way. So B follows A's aisles in A's direction, nearer the aisle's middle, from A's start.
        path_b = path_from_nodes(
            sc.layout, nodes_a, 0.5 * plat.lateral * sc.layout.aisle / 2, plat.turn_radius
        )
        s0_b = 0.0
    poses_b = platform_poses(path_b, sc.world.ground, plat, frames_b, rate, rr, s0=s0_b)

    xy_a = poses_a[:, :2, 3]
    xy_b = poses_b[:, :2, 3]
    radius = 14.0 if scene == "site" else 8.0
    change_lists = (
        _make_changes(sc, _rng(seed, _S_CHANGE), xy_a, xy_b, counts, radius, _views(model, poses_a, poses_b))
        if not single_session
        else {"added": [], "removed": [], "moved": []}
    )

    ra = _rng(seed, _S_AGENTS, 0)
    agents_a = plan_agents(
        sc.layout, ra, xy_a, frames / rate, rate, pedestrians, vehicles if scene == "site" else 0
    )
    rb = _rng(seed, _S_AGENTS, 1)
    agents_b = plan_agents(
        sc.layout, rb, xy_b, frames_b / rate, rate, pedestrians, vehicles if scene == "site" else 0
    )
    for session, agents in (("a", agents_a), ("b", agents_b)):
        for a in agents:
            x, y = a.path.pts[0]
            inst = Instance(0, a.kind, "agent", float(x), float(y), 0.0, 0.0, (0.3, 0.3, 1.8) if a.kind == "pedestrian" else (2.3, 1.0, 1.9),
                            in_a=session == "a", in_b=session == "b", status="dynamic")  # fmt: skip
            a.instance = sc.world.add(inst, []).id

    # session B's published poses: a constant rigid offset about its start plus small jitter
    offset = np.eye(4)
    published_b = poses_b.copy()
    if pose_noise > 0:
        rp = _rng(seed, _S_POSE)
        lv = pose_noise
        d = rp.normal(0, 0.05 * lv, 3)
        ang = np.radians(rp.normal(0, [1.0 * lv, 1.0 * lv, 2.0 * lv]))
        rot = matrix_from_xyz_rpy(0, 0, 0, *ang)
        c = poses_b[0, :3, 3]
        offset[:3, :3] = rot[:3, :3]
        offset[:3, 3] = c - rot[:3, :3] @ c + d
        for k in range(frames_b):
            jd = rp.normal(0, 0.005 * lv, 3)
            ja = np.radians(rp.normal(0, 0.05 * lv, 3))
            published_b[k] = offset @ poses_b[k] @ matrix_from_xyz_rpy(*jd, *ja)

    step = round(1e9 / rate)
    sessions = {
        "a": SessionPlan(
            "a", poses_a, poses_a.copy(), T0_A + step * np.arange(frames, dtype=np.int64), agents_a, path_a
        ),
        "b": SessionPlan(
            "b", poses_b, published_b, T0_B + step * np.arange(frames_b, dtype=np.int64), agents_b, path_b
        ),
    }
    if single_session:
        del sessions["b"]
    return Scenario(
        sc, model, int(seed), sessions, change_lists, float(pose_noise), offset, float(voxel),
        options={"requested": list(counts), "scene": scene, "sensor": model.name, "platform": plat.name, "size": size,
                 "changes": changes, "mix": list(mix), "pedestrians": pedestrians, "vehicles": vehicles,
                 "frames": frames, "frames_b": frames_b, "single_session": single_session},
    )  # fmt: skip


def simulate_session(scenario: Scenario, session: str, caster: RayCaster | None = None) -> Iterator[Frame]:
    """Ray-cast the frames of one session; labels: 0 static, 1 on added objects, 251 on agents.

    Label 1 here marks every hit on an added (or moved-to) object; :func:`simulate_scenario`
    turns those within one voxel of the prior map back into 0.
    """
    plan = scenario.sessions[session]
    world = scenario.world
    sensor = scenario.sensor
    caster = caster or scenario.caster(session)
    n_static = len(caster.kinds)
    inst_status = np.array([i.status in ("added", "moved_to") for i in world.instances], bool)
    inst_agent = np.array([i.category == "agent" for i in world.instances], bool)
    rate = sensor.rate_hz
    sidx = 0 if session == "a" else 1
    for k in range(len(plan.poses)):
        pose = plan.poses[k]
        dirs_s = sensor.directions(k)
        dirs_w = dirs_s @ pose[:3, :3].T
        dk, dp, dr, dinst = agent_rows(plan.agents, k / rate, world.ground)
        dist, hit, cos = caster.cast(pose[:3, 3], dirs_w, sensor.max_range, dk, dp, dinst)
        refl = np.full(len(hit), world.ground.refl)
        inst = np.zeros(len(hit), np.int32)
        st = (hit >= 0) & (hit < n_static)
        refl[st] = caster.refl[hit[st]]
        inst[st] = caster.instance[hit[st]]
        dy = hit >= n_static
        refl[dy] = dr[hit[dy] - n_static]
        inst[dy] = dinst[hit[dy] - n_static]
        inst[hit == GROUND] = 0
        rng = _rng(scenario.seed, _S_NOISE, sidx, k)
        keep, rng_m, intensity = sensor.measure(dist, cos, refl, rng)
        pts = (dirs_s[keep] * rng_m[keep, None]).astype(np.float32)
        inst = inst[keep]
        label = np.zeros(len(inst), np.uint8)
        if session == "b":
            label[inst_status[inst]] = Label.POSITIVE
        label[inst_agent[inst]] = Label.HIGH_DYNAMIC
        yield Frame(k, int(plan.stamps_ns[k]), pose, pts, intensity[keep], label, inst)


def _reduce(keys, labels, sums, isum, counts):
    """Sum rows that share (voxel key, label); output sorted by (key, label)."""
    order = np.lexsort((labels, keys))
    k, lab = keys[order], labels[order]
    start = np.flatnonzero(np.r_[True, (k[1:] != k[:-1]) | (lab[1:] != lab[:-1])])
    return (
        k[start],
        lab[start],
        np.add.reduceat(sums[order], start, axis=0),
        np.add.reduceat(isum[order], start),
        np.add.reduceat(counts[order], start),
    )


class _MapAccumulator:
    """Centroid per (voxel, label), accumulated scan by scan so long sessions stay small in memory.

    Mixed voxels keep one point per label, so the ground truth stays exact.
    """

    def __init__(self, voxel: float) -> None:
        self.voxel = voxel
        self.parts: list[tuple] = []
        self.rows = 0

    def add(self, points: np.ndarray, labels: np.ndarray, intensity: np.ndarray) -> None:
        from chamelion_cli.geometry.voxels import pack_keys, voxel_coords

        if len(points) == 0:
            return
        keys = pack_keys(voxel_coords(points, self.voxel))
        part = _reduce(keys, labels, points, intensity.astype(np.float64), np.ones(len(keys), np.int64))
        self.parts.append(part)
        self.rows += len(part[0])
        if self.rows > 1_500_000 and len(self.parts) > 1:
            self._compact()

    def _compact(self) -> None:
        merged = _reduce(*(np.concatenate([p[i] for p in self.parts]) for i in range(5)))
        self.parts = [merged]
        self.rows = len(merged[0])

    def result(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(centroids (M, 3) float64, labels (M,), mean intensity (M,) float32)."""
        if not self.parts:
            return np.zeros((0, 3)), np.zeros(0, np.uint8), np.zeros(0, np.float32)
        self._compact()
        _, lab, sums, isum, counts = self.parts[0]
        return sums / counts[:, None], lab, (isum / counts).astype(np.float32)


def _write_tum(path: Path, stamps_ns: np.ndarray, poses: np.ndarray) -> None:
    lines = []
    for s, p in zip(stamps_ns, poses, strict=True):
        q = quat_from_matrix(p[:3, :3])
        sec, ns = divmod(int(s), 1_000_000_000)
        lines.append(
            f"{sec}.{ns:09d} {p[0, 3]:.6f} {p[1, 3]:.6f} {p[2, 3]:.6f} {q[0]:.9f} {q[1]:.9f} {q[2]:.9f} {q[3]:.9f}"
        )
    path.write_text("# timestamp tx ty tz qx qy qz qw (sensor 'lidar' in 'map')\n" + "\n".join(lines) + "\n")


def _write_session(
    bag_dir: Path, frames_iter: Iterator[Frame], plan: SessionPlan, meta: dict, on_frame
) -> int:
    from chamelion_cli.io.bagwriter import BagWriter

    written = 0
    with BagWriter(bag_dir) as bag:
        bag.set_metadata("chamelion_simulate", json.dumps(meta, sort_keys=True))
        for fr in frames_iter:
            pub = plan.published[fr.index]
            bag.write_pointcloud2(
                TOPIC_POINTS,
                fr.stamp_ns,
                SENSOR_FRAME,
                {
                    "x": fr.points[:, 0],
                    "y": fr.points[:, 1],
                    "z": fr.points[:, 2],
                    "intensity": fr.intensity,
                    "label": fr.label,
                },
            )
            bag.write_odometry(TOPIC_ODOM, fr.stamp_ns, MAP_FRAME, SENSOR_FRAME, pub)
            bag.write_tf(fr.stamp_ns, [(MAP_FRAME, SENSOR_FRAME, pub)])
            written += 1
            on_frame(fr)
    return written


def _label_counts(labels: np.ndarray) -> dict[str, int]:
    vals, cnt = np.unique(labels, return_counts=True)
    return {str(int(v)): int(c) for v, c in zip(vals, cnt, strict=True)}


def simulate_scenario(
    out_dir: str | os.PathLike[str],
    scene: str = "site",
    sensor: str = "os1-32",
    seed: int = 0,
    frames: int = 60,
    pose_noise: float = 0.0,
    single_session: bool = False,
    changes: int = 8,
    mix: tuple[float, float, float] = (0.4, 0.4, 0.2),
    pedestrians: int | None = None,
    vehicles: int | None = None,
    platform: str | None = None,
    size: str = "small",
    voxel: float = 0.1,
    frames_b: int | None = None,
    force: bool = False,
    progress: Callable[[str, int, int], None] | None = None,
) -> dict:
    """Generate a scenario into ``out_dir`` and return its summary (the ``scenario.json`` content).

    ``progress(stage, done, total)`` is called after each frame. The directory is assembled under a
    temporary name beside ``out_dir`` and renamed at the end, so a failed run leaves nothing behind.
    Raises :class:`OutputExistsError` when ``out_dir`` exists and is not empty, unless ``force``.
    """
    out = Path(out_dir)
    if out.exists() and not out.is_dir():
        raise OutputExistsError(f"{out} exists and is not a directory")
    check_output_dir(out, force=force, empty_ok=True)
    t_start = time.perf_counter()
    sc = build_scenario(
        scene=scene, sensor=sensor, seed=seed, frames=frames, frames_b=frames_b, pose_noise=pose_noise,
        changes=changes, mix=mix, pedestrians=pedestrians, vehicles=vehicles, platform=platform, size=size,
        voxel=voxel, single_session=single_session,
    )  # fmt: skip
    t_plan = time.perf_counter() - t_start
    with atomic_dir(out, force=force, empty_ok=True) as tmp:
        summary = _run(sc, tmp, progress)
        summary["timing"]["plan_s"] = round(t_plan, 3)
        (tmp / "scenario.json").write_text(json.dumps(summary, indent=2, sort_keys=False) + "\n")
    return summary


def _run(sc: Scenario, tmp: Path, progress: Callable[[str, int, int], None] | None) -> dict:
    from scipy.spatial import cKDTree

    from chamelion_cli.io.pcd import write_pcd
    from chamelion_cli.mapping.free_space import FreeSpaceBuilder, free_space_path, write_free_space

    world = sc.world
    voxel = sc.voxel
    timing: dict[str, float] = {}
    meta = {"generator": "chamelion simulate", "seed": sc.seed, **sc.options}

    def tick(stage: str, total: int):
        def f(fr: Frame) -> None:
            if progress is not None:
                progress(stage, fr.index + 1, total)

        return f

    # -- session A and the prior map -----------------------------------------------------------
    plan_a = sc.sessions["a"]
    caster_a = sc.caster("a")
    gone = np.array([not i.in_b and i.category == "object" for i in world.instances], bool)
    if "b" not in sc.sessions:
        gone[:] = False
    acc = _MapAccumulator(voxel)
    # the free space of session A beside the prior map, as build-map writes it (detect gates with it)
    free = FreeSpaceBuilder()
    per_obj_a = np.zeros(len(world.instances), np.int64)
    tally_a = np.zeros(256, np.int64)
    tick_a = tick("session A", len(plan_a.poses))

    def on_a(fr: Frame) -> None:
        # map classes: 0 static, 2 on objects gone in B (checked against B's world below), 251
        cls = fr.label.copy()
        cls[(cls == Label.STATIC) & gone[fr.instance]] = Label.NEGATIVE
        pm = fr.points_in_map()
        acc.add(pm, cls, fr.intensity)
        free.add(fr.pose[:3, 3], pm)
        per_obj_a[:] += np.bincount(fr.instance, minlength=len(per_obj_a))
        tally_a[:] += np.bincount(fr.label, minlength=256)
        tick_a(fr)

    t0 = time.perf_counter()
    _write_session(
        tmp / "session_a", simulate_session(sc, "a", caster_a), plan_a, {**meta, "session": "a"}, on_a
    )
    timing["session_a_s"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    mpts, mlab, mint = acc.result()
    if "b" in sc.sessions and (mlab == Label.NEGATIVE).any():
        # a point on a removed object that is within one voxel of a surface still there in B
        # (the ground under a barrel's rim) is not a change at this resolution
        caster_b = sc.caster("b")
        neg = np.flatnonzero(mlab == Label.NEGATIVE)
        d = caster_b.surface_distance(mpts[neg], cutoff=2 * voxel)
        mlab[neg[d <= voxel]] = Label.STATIC
    static = mlab != Label.HIGH_DYNAMIC
    write_pcd(tmp / "prior_map_raw.pcd", mpts, {"intensity": mint, "label": mlab.astype(np.uint8)})
    prior_pts, prior_lab = mpts[static], mlab[static]
    write_pcd(
        tmp / "prior_map.pcd", prior_pts, {"intensity": mint[static], "label": prior_lab.astype(np.uint8)}
    )
    write_free_space(free_space_path(tmp / "prior_map.pcd"), free.result())
    timing["maps_s"] = time.perf_counter() - t0
    _write_tum(tmp / "poses_a.tum", plan_a.stamps_ns, plan_a.poses)

    per_obj_b = np.zeros(len(world.instances), np.int64)
    counts_b: dict[str, int] = {}
    unseen = 0
    n_static_b = 0
    n_b = 0
    # -- session B, labelled against the prior map ---------------------------------------------
    if "b" in sc.sessions:
        plan_b = sc.sessions["b"]
        # scipy's tree: exact in float64 (the labels sit on a distance threshold) and
        # single-threaded, which is faster here than an OpenMP tree for a few thousand queries
        tree = cKDTree(prior_pts.astype(np.float64)) if len(prior_pts) else None
        tally = np.zeros(256, np.int64)

        def labelled() -> Iterator[Frame]:
            nonlocal unseen, n_b, n_static_b
            for fr in simulate_session(sc, "b"):
                if len(fr.points) and tree is not None:
                    pm = fr.points_in_map()
                    cand = np.flatnonzero(fr.label == Label.POSITIVE)
                    # searches stop at 3 voxels (all we need to know), which keeps them fast
                    dist, _ = tree.query(pm[cand], k=1, distance_upper_bound=3 * voxel)
                    fr.label[cand[dist <= voxel]] = Label.STATIC
                    # static points that A never saw, estimated on every 8th static point
                    stat = np.flatnonzero(fr.label == Label.STATIC)[::8]
                    ds, _ = tree.query(pm[stat], k=1, distance_upper_bound=3 * voxel)
                    unseen += int((ds > 3 * voxel).sum())
                    n_static_b += len(stat)
                np.add.at(per_obj_b, fr.instance, 1)
                tally[:] += np.bincount(fr.label, minlength=256)
                n_b += len(fr.label)
                yield fr

        t0 = time.perf_counter()
        _write_session(tmp / "session_b", labelled(), plan_b, {**meta, "session": "b"},
                       tick("session B", len(plan_b.poses)))  # fmt: skip
        timing["session_b_s"] = time.perf_counter() - t0
        counts_b = {str(i): int(c) for i, c in enumerate(tally) if c}
        _write_tum(tmp / "poses_b.tum", plan_b.stamps_ns, plan_b.poses)
        if sc.pose_noise > 0:
            _write_tum(tmp / "poses_b_published.tum", plan_b.stamps_ns, plan_b.published)

    n_frames = sum(len(p.poses) for p in sc.sessions.values())
    cast_s = timing.get("session_a_s", 0.0) + timing.get("session_b_s", 0.0)
    objects = []
    for inst in world.instances[1:]:
        if inst.category == "structure" and inst.kind in ("hoarding", "exterior_wall", "ceiling"):
            continue
        j = inst.to_json()
        j["points_a"] = int(per_obj_a[inst.id])
        if "b" in sc.sessions:
            j["points_b"] = int(per_obj_b[inst.id])
        objects.append(j)
    files = [
        "session_a",
        "prior_map.pcd",
        "prior_map.free.npz",
        "prior_map_raw.pcd",
        "poses_a.tum",
        "scenario.json",
    ]
    if "b" in sc.sessions:
        files += ["session_b", "poses_b.tum"] + (["poses_b_published.tum"] if sc.pose_noise > 0 else [])
    summary = {
        "format_version": FORMAT_VERSION,
        "generator": "chamelion simulate",
        "seed": sc.seed,
        "scene": sc.options["scene"],
        "size": sc.options["size"],
        "sensor": sc.sensor.to_json(),
        "platform": sc.options["platform"],
        "voxel_m": voxel,
        "single_session": "b" not in sc.sessions,
        "frames": {s: len(p.poses) for s, p in sc.sessions.items()},
        "rate_hz": sc.sensor.rate_hz,
        "topics": {"points": TOPIC_POINTS, "odometry": TOPIC_ODOM, "tf": "/tf"},
        "frames_id": {"map": MAP_FRAME, "sensor": SENSOR_FRAME},
        "stamps_ns": {s: [int(p.stamps_ns[0]), int(p.stamps_ns[-1])] for s, p in sc.sessions.items()},
        "pose_noise": {
            "level": sc.pose_noise,
            "offset_matrix": np.round(sc.pose_offset, 9).tolist(),
            "sigma": {
                "translation_m": 0.05 * sc.pose_noise,
                "roll_pitch_deg": 1.0 * sc.pose_noise,
                "yaw_deg": 2.0 * sc.pose_noise,
            },
        },
        "changes": {
            "added": sc.changes["added"],
            "removed": sc.changes["removed"],
            "moved": sc.changes["moved"],
            "requested": dict(zip(("added", "removed", "moved"), sc.options["requested"], strict=True)),
            "options": {"count": sc.options["changes"], "mix_added_removed_moved": sc.options["mix"]},
        },
        "agents": {
            s: [{"id": a.instance, "kind": a.kind, "speed_mps": round(a.speed, 3)} for a in p.agents]
            for s, p in sc.sessions.items()
        },
        "objects": objects,
        "labels": {
            "session_a": {str(i): int(c) for i, c in enumerate(tally_a) if c},
            **({"session_b": counts_b} if "b" in sc.sessions else {}),
            "prior_map": _label_counts(prior_lab),
            "prior_map_raw": _label_counts(mlab),
        },
        "points": {
            "session_a": int(tally_a.sum()),
            **({"session_b": int(n_b)} if "b" in sc.sessions else {}),
            "prior_map": len(prior_pts),
            "prior_map_raw": len(mpts),
        },
        "b_static_unseen_in_a_fraction": round(unseen / n_static_b, 5) if n_static_b else 0.0,
        "materials": lib.MATERIALS,
        "files": files,
        "timing": {k: round(v, 3) for k, v in timing.items()},
        "scans_per_s": round(n_frames / cast_s, 2) if cast_s > 0 else None,
    }
    return summary
