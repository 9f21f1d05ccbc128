"""A toy world for alignment tests: uneven ground, boxes and walls sampled on their surfaces.

No ray casting (that is the simulator's job): scans are fresh random samples of the surfaces near
the sensor, so a scan and the map never share points, as in real data.
"""

from __future__ import annotations

import numpy as np
import pytest

from chamelion_cli.geometry.transforms import matrix_from_xyz_rpy
from chamelion_cli.types import PriorMap, Scan


class ToyWorld:
    """Surfaces of a square yard (default 60 m x 60 m); ``sample`` draws points at a given density."""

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
        return 0.15 * np.sin(x / 7.0) + 0.1 * np.cos(y / 9.0)

    def sample(self, rng: np.random.Generator, spacing: float, center=None, radius=None) -> np.ndarray:
        """Random surface points, about one per ``spacing``^2 of surface."""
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

    def scans(self, poses, seed: int = 2, radius: float = 30.0, noise: float = 0.01, published=None):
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


@pytest.fixture(scope="session")
def toy_world() -> ToyWorld:
    return ToyWorld()


@pytest.fixture(scope="session")
def toy_world_class() -> type[ToyWorld]:
    """The class itself, for tests that need another yard (conftest is not importable)."""
    return ToyWorld


@pytest.fixture(scope="session")
def toy_map(toy_world: ToyWorld) -> PriorMap:
    return toy_world.prior_map()
