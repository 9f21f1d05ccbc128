"""Scenario generation: world, changes, routes, agents and the ray-cast sessions, in memory.

:func:`build_scenario` makes everything that does not need ray casting (cheap, deterministic);
:func:`simulate_session` casts one session's frames. :func:`chamelion_cli.sim.writer.simulate_scenario`
runs both and writes the output directory.

Every random draw comes from a numpy ``Generator`` seeded from ``(seed, stream)``; the ray caster
is per-ray independent, so the output is the same bit for bit for the same arguments.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from typing import TypedDict

import numpy as np

from chamelion_cli.errors import InputError
from chamelion_cli.geometry.transforms import matrix_from_xyz_rpy
from chamelion_cli.sim import object_library as lib
from chamelion_cli.sim.agents import Agent, agent_rows, plan_agents
from chamelion_cli.sim.codes import GROUND
from chamelion_cli.sim.scenes import SCENES, Scene, build_scene
from chamelion_cli.sim.sensors import SensorModel, get_sensor
from chamelion_cli.sim.trajectory import (
    PLATFORMS,
    Platform,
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
    "ScenarioOptions",
    "SessionPlan",
    "build_scenario",
    "simulate_session",
]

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
    # a session of a multi-session scenario: which instances its label 1 marks (those new since the
    # session before) and its random stream of range noise; None in the two-session layout
    positive: np.ndarray | None = None
    stream: int | None = None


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


def check_setting(
    scene: str,
    sensor: str,
    seed: int,
    frames: int,
    changes: int,
    mix: tuple[float, float, float],
    pedestrians: int | None,
    vehicles: int | None,
    platform: str | None,
    size: str,
    voxel: float,
) -> tuple[SensorModel, Scene, Platform, tuple[int, int, int], int, int]:
    """Check the options every simulated scenario shares and build its scene.

    Returns ``(sensor model, scene, platform, change counts (added, removed, moved), pedestrians,
    vehicles)``; raises :class:`~chamelion_cli.errors.InputError` on a bad option.
    """
    if scene not in SCENES:
        raise InputError(f"unknown scene {scene!r}; choose one of: {', '.join(SCENES)}")
    model = get_sensor(sensor)
    if frames < 1 or frames > 100_000:
        raise InputError(f"--frames must be between 1 and 100000, got {frames}")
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
    pedestrians = (4 if scene == "site" else 3) if pedestrians is None else pedestrians
    vehicles = (1 if scene == "site" else 0) if vehicles is None else vehicles
    if pedestrians < 0 or vehicles < 0:
        raise InputError("--pedestrians and --vehicles must be >= 0")
    return model, sc, PLATFORMS[plat_name], counts, pedestrians, vehicles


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
    eligible: Callable[[Instance], bool] | None = None,
) -> dict[str, list]:
    """Remove, move and add objects close to both routes; returns the change lists (ids).

    With ``views`` (session A's and B's, for a sensor that does not see all round), a change must
    also lie in the sensor's view: a removed or moved object in both sessions' views, an added
    object or a move's new place in session B's. ``eligible`` limits which objects may be removed
    or moved (a multi-session scenario: those that exist in the earlier session).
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
        and (eligible is None or eligible(inst))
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


class ScenarioOptions(TypedDict, total=False):
    """The options of :func:`build_scenario` by name, for a caller that passes them on
    (:func:`~chamelion_cli.sim.writer.simulate_scenario`): their defaults stay in build_scenario."""

    scene: str
    sensor: str
    seed: int
    frames: int
    frames_b: int | None
    pose_noise: float
    changes: int
    mix: tuple[float, float, float]
    pedestrians: int | None
    vehicles: int | None
    platform: str | None
    size: str
    voxel: float
    single_session: bool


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
    frames_b = frames if frames_b is None else frames_b
    if frames_b < 1:
        raise InputError(f"frames of session B must be at least 1, got {frames_b}")
    if not (0.0 <= pose_noise <= 20.0) or not math.isfinite(pose_noise):
        raise InputError(f"--pose-noise must be between 0 and 20, got {pose_noise}")
    s = check_setting(scene, sensor, seed, frames, changes, mix, pedestrians, vehicles, platform, size, voxel)
    model, sc, plat, counts, pedestrians, vehicles = s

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
            half_size = (0.3, 0.3, 1.8) if a.kind == "pedestrian" else (2.3, 1.0, 1.9)
            inst = Instance(
                0, a.kind, "agent", float(x), float(y), 0.0, 0.0, half_size,
                in_a=session == "a", in_b=session == "b", status="dynamic",
            )  # fmt: skip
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
        options={"requested": list(counts), "scene": scene, "sensor": model.name, "platform": plat.name,
                 "size": size, "changes": changes, "mix": list(mix), "pedestrians": pedestrians,
                 "vehicles": vehicles, "frames": frames, "frames_b": frames_b,
                 "single_session": single_session},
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
    sidx = plan.stream if plan.stream is not None else (0 if session == "a" else 1)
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
        if plan.positive is not None:
            label[plan.positive[inst]] = Label.POSITIVE
        elif session == "b":
            label[inst_status[inst]] = Label.POSITIVE
        label[inst_agent[inst]] = Label.HIGH_DYNAMIC
        yield Frame(k, int(plan.stamps_ns[k]), pose, pts, intensity[keep], label, inst)
