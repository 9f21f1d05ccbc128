"""High-dynamic agents: pedestrians (and a site vehicle) walking their own paths in each session.

An agent is a path, a speed and a body built from primitives at each instant (a pedestrian's legs
swing with its gait). Paths are rejected when they pass too close to the platform.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from chamelion_cli.sim import object_library as lib
from chamelion_cli.sim.codes import PARAM_WIDTH
from chamelion_cli.sim.scenes import Layout
from chamelion_cli.sim.trajectory import Route, grid_walk, nearest_node, offset_polyline, round_corners
from chamelion_cli.sim.world import Ground, Part, box_part, cylinder_part, place_parts

__all__ = ["Agent", "agent_rows", "plan_agents"]


@dataclass
class Agent:
    """One moving thing: ``kind`` is ``pedestrian`` or ``vehicle``; ``instance`` its world id."""

    kind: str
    path: Route
    speed: float
    s0: float
    scale: float
    instance: int = -1
    phase: float = 0.0
    pause_at: float = math.inf  # seconds: when the agent stops walking for a while
    pause_for: float = 0.0

    def walked(self, t: np.ndarray) -> np.ndarray:
        """Seconds of walking up to each time ``t`` (time spent standing still is left out)."""
        t = np.asarray(t, float)
        return t - np.clip(t - self.pause_at, 0.0, self.pause_for)

    def pose(self, t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Positions (K, 2) and headings (K,) at times ``t`` (seconds from the session start)."""
        return self.path.at(self.s0 + self.speed * self.walked(t))

    def parts(self, t: float) -> list[Part]:
        """The body at time ``t`` in the agent's local frame."""
        if self.kind == "vehicle":
            paint = lib.M["paint"]
            out = [
                box_part((0, 0, 0.85), (4.5, 1.9, 0.9), paint),
                box_part((-0.3, 0, 1.55), (2.3, 1.75, 0.6), lib.M["black"]),
            ]
            for sx in (-1.4, 1.4):
                for sy in (-0.85, 0.85):
                    out.append(box_part((sx, sy, 0.35), (0.7, 0.25, 0.7), lib.M["black"]))
            return out
        s = self.scale
        # legs swing with the distance walked, so a pedestrian standing still stands still
        walked = float(self.walked(np.array([t]))[0])
        stride = 0.25 * s * math.sin(2 * math.pi * 1.0 * self.speed * walked + self.phase)
        cloth = lib.M["fabric"]
        return [
            cylinder_part(stride, 0.1 * s, 0.0, 0.85 * s, 0.075 * s, cloth),
            cylinder_part(-stride, -0.1 * s, 0.0, 0.85 * s, 0.075 * s, cloth),
            cylinder_part(0.0, 0.0, 0.85 * s, 1.45 * s, 0.19 * s, cloth),
            cylinder_part(-0.4 * stride, 0.24 * s, 0.9 * s, 1.4 * s, 0.045 * s, cloth),
            cylinder_part(0.4 * stride, -0.24 * s, 0.9 * s, 1.4 * s, 0.045 * s, cloth),
            cylinder_part(0.0, 0.0, 1.5 * s, 1.72 * s, 0.1 * s, 0.5),
        ]

    def rows(self, t: float, ground: Ground) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """World-frame primitive rows (kinds, params, refl) of the body at time ``t``."""
        pos, yaw = self.pose(np.array([t]))
        z = float(ground.height_at(pos[:, 0], pos[:, 1])[0])
        return place_parts(self.parts(t), float(pos[0, 0]), float(pos[0, 1]), z, float(yaw[0]))


def plan_agents(
    layout: Layout,
    rng: np.random.Generator,
    platform_xy: np.ndarray,
    duration: float,
    rate_hz: float,
    pedestrians: int,
    vehicles: int,
) -> list[Agent]:
    """Agents for one session, starting near the platform's route and never closer than 1.5 m to it
    (4 m for vehicles) at the same instant. About a third of the pedestrians stop for 1.5-5 s."""
    agents: list[Agent] = []
    t = np.arange(len(platform_xy)) / rate_hz
    for kind, count in (("pedestrian", pedestrians), ("vehicle", vehicles)):
        for _ in range(count):
            for _attempt in range(30):
                anchor = platform_xy[int(rng.integers(len(platform_xy)))]
                start = nearest_node(layout, anchor + rng.normal(0, 6.0, 2))
                nbrs = layout.neighbours(*start)
                first = nbrs[int(rng.integers(len(nbrs)))]
                speed = float(rng.uniform(0.9, 1.6)) if kind == "pedestrian" else float(rng.uniform(2.0, 3.5))
                nodes = grid_walk(layout, rng, start, first, speed * duration + 2 * layout.aisle)
                pts = np.asarray([layout.node(*n) for n in nodes])
                half = layout.aisle / 2
                lateral = float(rng.uniform(-0.6, 0.6)) * half if kind == "pedestrian" else -0.35 * half
                path = Route(
                    round_corners(offset_polyline(pts, lateral), 0.5 if kind == "pedestrian" else 3.0)
                )
                s0 = float(rng.uniform(0, max(path.length - speed * duration, 0.0)))
                agent = Agent(
                    kind, path, speed, s0, float(rng.uniform(0.92, 1.1)), phase=float(rng.uniform(0, 6.28))
                )
                if kind == "pedestrian" and rng.random() < 0.35:
                    # some stop for a while (a chat, a phone call): the hard case for removing
                    # moving things, which must not keep them as static
                    agent.pause_at = float(rng.uniform(0.0, duration * 0.7))
                    agent.pause_for = float(rng.uniform(1.5, 5.0))
                pos, _ = agent.pose(t)
                clear = 1.5 if kind == "pedestrian" else 4.0
                if np.min(np.linalg.norm(pos - platform_xy, axis=1)) < clear:
                    continue
                if any(np.min(np.linalg.norm(pos - other.pose(t)[0], axis=1)) < 0.8 for other in agents):
                    continue
                agents.append(agent)
                break
    return agents


def agent_rows(
    agents: list[Agent], t: float, ground: Ground
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """All agents' primitive rows at time ``t`` and each row's world instance id."""
    kinds, params, refl, inst = [], [], [], []
    for a in agents:
        k, p, r = a.rows(t, ground)
        kinds.append(k)
        params.append(p)
        refl.append(r)
        inst.append(np.full(len(k), a.instance, np.int32))
    if not kinds:
        return np.zeros(0, np.int32), np.zeros((0, PARAM_WIDTH)), np.zeros(0), np.zeros(0, np.int32)
    return np.concatenate(kinds), np.concatenate(params), np.concatenate(refl), np.concatenate(inst)
