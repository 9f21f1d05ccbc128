"""A scene evolving over N sessions (``simulate --sessions N``, N >= 3), planned in memory.

:func:`build_chain` lays out one scene, N routes (session 1 like the two-session layout's A, every
later one like its B: starting near the middle of session 1's route and preferring its aisles, so
each session overlaps the first), the changes between each pair of consecutive sessions (the
two-session change planning, run once per pair on the objects that exist in the earlier session),
each session's own agents, and with ``own_frames`` a rigid offset per session. Every instance gets
its ``life`` (first and last session it exists in). :func:`chamelion_cli.sim.chain_writer.simulate_chain`
casts and writes it.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass, field
from typing import TypedDict

import numpy as np

from chamelion_cli.errors import InputError
from chamelion_cli.geometry.transforms import matrix_from_xyz_rpy
from chamelion_cli.sim.agents import plan_agents
from chamelion_cli.sim.scenario import (
    _S_AGENTS,
    _S_CHANGE,
    _S_ROUTE,
    T0_A,
    SessionPlan,
    _make_changes,
    _rng,
    _views,
    check_setting,
)
from chamelion_cli.sim.scenes import Scene
from chamelion_cli.sim.sensors import SensorModel
from chamelion_cli.sim.trajectory import (
    path_from_nodes,
    platform_poses,
    route_a,
    route_b,
    start_offset_b,
)
from chamelion_cli.sim.world import Instance, World

__all__ = ["MAX_SESSIONS", "Chain", "build_chain"]

# The label and session fields are uint8 and a session index must fit beside them; a site is
# revisited tens of times at most in any scenario worth simulating.
MAX_SESSIONS = 99
# Sessions are 91 days apart, as the two-session layout's A and B.
SESSION_GAP_NS = 91 * 86_400 * 1_000_000_000
# The stream of the own-frame offsets (the two-session layout uses 1-7).
_S_FRAMES = 8
# Own odometry frames: a robot may start facing any way, so the yaw is drawn over the full circle;
# the shift is that of a start point elsewhere on a small site (2-10 m).
_FRAME_SHIFT_M = (2.0, 10.0)


@dataclass
class Chain:
    """Everything about a multi-session scenario except the ray-cast points.

    ``sessions[k - 1]`` is session ``k``; ``changes[k - 2]`` the changes from session ``k - 1`` to
    ``k`` (``added``, ``removed``, ``moved`` as in the two-session layout); ``offsets[k - 1]`` the
    map -> own odometry frame transform of session ``k`` (identity without ``own_frames``).
    """

    scene: Scene
    sensor: SensorModel
    seed: int
    sessions: list[SessionPlan]
    changes: list[dict[str, list]]
    offsets: list[np.ndarray]
    voxel: float
    options: dict = field(default_factory=dict)

    @property
    def world(self) -> World:
        """The world holding every session's instances."""
        return self.scene.world


def _exists_in(k: int, inst: Instance) -> bool:
    return inst.present_in(k)


def _positive(world: World, k: int) -> np.ndarray:
    """Per instance: whether it is new in session ``k`` (exists in ``k``, not in ``k - 1``)."""
    return np.array(
        [i.category == "object" and i.life is not None and i.life[0] == k > 1 for i in world.instances], bool
    )


def _frame_offset(seed: int, k: int) -> np.ndarray:
    """The map -> own odometry frame transform of session ``k``: a random yaw about z and a shift."""
    rng = _rng(seed, _S_FRAMES, k)
    yaw = float(rng.uniform(-math.pi, math.pi))
    dist = float(rng.uniform(*_FRAME_SHIFT_M))
    ang = float(rng.uniform(0.0, 2 * math.pi))
    return matrix_from_xyz_rpy(dist * math.cos(ang), dist * math.sin(ang), 0.0, 0.0, 0.0, yaw)


class ChainOptions(TypedDict, total=False):
    """The options of :func:`build_chain` after ``sessions``, by name, for a caller that passes them
    on (:func:`~chamelion_cli.sim.chain_writer.simulate_chain`): their defaults stay in build_chain."""

    scene: str
    sensor: str
    seed: int
    frames: int
    changes: int
    mix: tuple[float, float, float]
    pedestrians: int | None
    vehicles: int | None
    platform: str | None
    size: str
    voxel: float
    own_frames: bool


def build_chain(
    sessions: int,
    scene: str = "site",
    sensor: str = "os1-32",
    seed: int = 0,
    frames: int = 60,
    changes: int = 8,
    mix: tuple[float, float, float] = (0.4, 0.4, 0.2),
    pedestrians: int | None = None,
    vehicles: int | None = None,
    platform: str | None = None,
    size: str = "small",
    voxel: float = 0.1,
    own_frames: bool = False,
) -> Chain:
    """Lay out a scene over ``sessions`` sessions: routes, changes per pair, agents, frames.

    ``changes`` and ``mix`` are per pair of consecutive sessions. Raises
    :class:`~chamelion_cli.errors.InputError` on a bad option.
    """
    if not (3 <= sessions <= MAX_SESSIONS):
        # two sessions are the two-session layout (build_scenario), which --sessions 2 writes
        raise InputError(f"a chain of sessions needs 3 to {MAX_SESSIONS} sessions, got {sessions}")
    s = check_setting(scene, sensor, seed, frames, changes, mix, pedestrians, vehicles, platform, size, voxel)
    model, sc, plat, counts, pedestrians, vehicles = s
    world = sc.world
    for inst in world.instances:
        inst.life = (1, sessions)

    rate = model.rate_hz
    rr = _rng(seed, _S_ROUTE)
    used = plat.speed * (frames - 1) / rate
    path_1, nodes_1 = route_a(sc.layout, rr, plat, used)
    routes = [path_1]
    poses = [platform_poses(path_1, world.ground, plat, frames, rate, rr)]
    for _ in range(1, sessions):
        if model.pattern == "spinning":
            path, _, lead = route_b(sc.layout, rr, plat, used, nodes_1, path_1, used)
            s0 = start_offset_b(path, path_1, used, search=lead + 2 * plat.turn_radius + sc.layout.aisle)
        else:
            # a forward-looking sensor repeats session 1's mission (see build_scenario)
            path = path_from_nodes(
                sc.layout, nodes_1, 0.5 * plat.lateral * sc.layout.aisle / 2, plat.turn_radius
            )
            s0 = 0.0
        routes.append(path)
        poses.append(platform_poses(path, world.ground, plat, frames, rate, rr, s0=s0))

    radius = 14.0 if scene == "site" else 8.0
    change_lists = []
    for k in range(2, sessions + 1):
        before = len(world.instances)
        ch = _make_changes(
            sc, _rng(seed, _S_CHANGE, k), poses[k - 2][:, :2, 3], poses[k - 1][:, :2, 3], counts, radius,
            _views(model, poses[k - 2], poses[k - 1]), eligible=functools.partial(_exists_in, k - 1),
        )  # fmt: skip
        for inst in world.instances[before:]:
            inst.life = (k, sessions)
        for gone in ch["removed"] + [m["from"] for m in ch["moved"]]:
            first = world.instances[gone].life
            world.instances[gone].life = (first[0] if first else 1, k - 1)
        change_lists.append(ch)

    step = round(1e9 / rate)
    plans = []
    offsets = []
    for k in range(1, sessions + 1):
        xy = poses[k - 1][:, :2, 3]
        agents = plan_agents(
            sc.layout, _rng(seed, _S_AGENTS, k - 1), xy, frames / rate, rate, pedestrians,
            vehicles if scene == "site" else 0,
        )  # fmt: skip
        for a in agents:
            x, y = a.path.pts[0]
            half_size = (0.3, 0.3, 1.8) if a.kind == "pedestrian" else (2.3, 1.0, 1.9)
            inst = Instance(0, a.kind, "agent", float(x), float(y), 0.0, 0.0, half_size, in_a=False,
                            in_b=False, status="dynamic", life=(k, k))  # fmt: skip
            a.instance = world.add(inst, []).id
        # session 1's odometry frame is the map frame: the map is built from it
        offset = _frame_offset(seed, k) if own_frames and k > 1 else np.eye(4)
        offsets.append(offset)
        stamps = T0_A + (k - 1) * SESSION_GAP_NS + step * np.arange(frames, dtype=np.int64)
        published = np.einsum("ij,fjk->fik", offset, poses[k - 1])
        plans.append(SessionPlan(f"session_{k}", poses[k - 1], published, stamps, agents, routes[k - 1],
                                 stream=k - 1))  # fmt: skip
    for k, plan in enumerate(plans, start=1):
        plan.positive = _positive(world, k)
    return Chain(
        sc, model, int(seed), plans, change_lists, offsets, float(voxel),
        options={"requested": list(counts), "scene": scene, "sensor": model.name, "platform": plat.name,
                 "size": size, "changes": changes, "mix": list(mix), "pedestrians": pedestrians,
                 "vehicles": vehicles, "frames": frames, "sessions": sessions, "own_frames": own_frames},
    )  # fmt: skip
