"""Scene families: a construction site and an office, laid out as blocks between free aisles.

Both scenes share one layout: aisle (road / corridor) centre lines on a grid, and rectangular
blocks between them that hold structures and objects. The aisles stay free, so the platform and
the pedestrians move along them without collisions. An occupancy raster keeps objects apart.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from chamelion_cli.errors import InputError
from chamelion_cli.sim import object_library as lib
from chamelion_cli.sim.world import Ground, Instance, Part, World, box_part

__all__ = ["SCENES", "Layout", "Occupancy", "Scene", "build_scene"]

SCENES = ("site", "office")


@dataclass
class Layout:
    """Aisle centre lines ``xs`` (running along y) and ``ys`` (along x), their width, the blocks."""

    xs: np.ndarray
    ys: np.ndarray
    aisle: float
    blocks: list[tuple[float, float, float, float]]
    bounds: tuple[float, float, float, float]

    def node(self, i: int, j: int) -> np.ndarray:
        """The (x, y) of grid node (i, j)."""
        return np.array([self.xs[i], self.ys[j]])

    def neighbours(self, i: int, j: int) -> list[tuple[int, int]]:
        """Grid nodes joined to (i, j) by an aisle."""
        out = []
        for di, dj in ((1, 0), (-1, 0), (0, 1), (0, -1)):
            a, b = i + di, j + dj
            if 0 <= a < len(self.xs) and 0 <= b < len(self.ys):
                out.append((a, b))
        return out


class Occupancy:
    """A boolean raster of the ground plan; objects are placed only on free cells."""

    def __init__(self, bounds: tuple[float, float, float, float], res: float = 0.2) -> None:
        self.x0, self.y0, x1, y1 = bounds
        self.res = res
        self.grid = np.zeros((math.ceil((x1 - self.x0) / res), math.ceil((y1 - self.y0) / res)), bool)

    def _cells(self, x: float, y: float, yaw: float, hx: float, hy: float) -> tuple[np.ndarray, np.ndarray]:
        rad = math.hypot(hx, hy)
        i0 = max(int((x - rad - self.x0) / self.res), 0)
        i1 = min(int((x + rad - self.x0) / self.res) + 1, self.grid.shape[0])
        j0 = max(int((y - rad - self.y0) / self.res), 0)
        j1 = min(int((y + rad - self.y0) / self.res) + 1, self.grid.shape[1])
        if i0 >= i1 or j0 >= j1:
            return np.zeros(0, int), np.zeros(0, int)
        ii, jj = np.meshgrid(np.arange(i0, i1), np.arange(j0, j1), indexing="ij")
        cx = self.x0 + (ii + 0.5) * self.res - x
        cy = self.y0 + (jj + 0.5) * self.res - y
        c, s = math.cos(yaw), math.sin(yaw)
        lx = c * cx + s * cy
        ly = -s * cx + c * cy
        inside = (np.abs(lx) <= hx + self.res / 2) & (np.abs(ly) <= hy + self.res / 2)
        return ii[inside], jj[inside]

    def is_free(self, x: float, y: float, yaw: float, hx: float, hy: float) -> bool:
        """Whether the footprint rectangle is inside the raster and unoccupied."""
        if (
            x - hx < self.x0
            or y - hy < self.y0
            or x + hx > self.x0 + self.grid.shape[0] * self.res
            or y + hy > self.y0 + self.grid.shape[1] * self.res
        ):
            return False
        ii, jj = self._cells(x, y, yaw, hx, hy)
        return not self.grid[ii, jj].any()

    def mark(self, x: float, y: float, yaw: float, hx: float, hy: float) -> None:
        """Occupy the footprint rectangle."""
        ii, jj = self._cells(x, y, yaw, hx, hy)
        self.grid[ii, jj] = True


@dataclass
class Scene:
    """A generated scene: the world (session A's objects), its layout and placement state."""

    name: str
    world: World
    layout: Layout
    occupancy: Occupancy
    movable: dict[str, int]
    platform: str
    gap: float = 0.3
    notes: dict = field(default_factory=dict)

    def place(
        self,
        kind: str,
        category: str,
        rng: np.random.Generator,
        region: tuple[float, float, float, float],
        yaw: float | None = None,
        tries: int = 40,
        built: tuple[list[Part], tuple[float, float, float]] | None = None,
        in_a: bool = True,
        in_b: bool = True,
        status: str = "static",
    ) -> Instance | None:
        """Place one object of ``kind`` at a free spot in ``region`` (x0, y0, x1, y1); None if none."""
        parts, (hx, hy, h) = built if built is not None else lib.build(kind, rng)
        for _ in range(tries):
            a = float(rng.uniform(0, 2 * math.pi)) if yaw is None else yaw
            x = float(rng.uniform(region[0] + hx, region[2] - hx)) if region[2] - region[0] > 2 * hx else None
            y = float(rng.uniform(region[1] + hy, region[3] - hy)) if region[3] - region[1] > 2 * hy else None
            if x is None or y is None:
                # the footprint may still fit when rotated; try the centre
                x = (region[0] + region[2]) / 2 if x is None else x
                y = (region[1] + region[3]) / 2 if y is None else y
            if self.occupancy.is_free(x, y, a, hx + self.gap, hy + self.gap):
                return self.put(kind, category, parts, (hx, hy, h), x, y, a, in_a, in_b, status)
        return None

    def put(
        self,
        kind: str,
        category: str,
        parts: list[Part],
        half: tuple[float, float, float],
        x: float,
        y: float,
        yaw: float,
        in_a: bool = True,
        in_b: bool = True,
        status: str = "static",
        occupy: bool = True,
    ) -> Instance:
        """Put an object at a given pose, resting on the lowest ground under its footprint."""
        hx, hy, h = half
        c, s = math.cos(yaw), math.sin(yaw)
        corners_x = x + np.array([1, 1, -1, -1, 0]) * hx * c - np.array([1, -1, 1, -1, 0]) * hy * s
        corners_y = y + np.array([1, 1, -1, -1, 0]) * hx * s + np.array([1, -1, 1, -1, 0]) * hy * c
        z = float(self.world.ground.height_at(corners_x, corners_y).min())
        inst = Instance(0, kind, category, x, y, z, yaw, (hx, hy, h), in_a=in_a, in_b=in_b, status=status)
        self.world.add(inst, parts)
        if occupy:
            # the footprint itself; placement checks add the gap, so neighbours keep ``gap`` apart
            self.occupancy.mark(x, y, yaw, hx, hy)
        return inst


def _grid_layout(nbx: int, nby: int, bx: float, by: float, aisle: float) -> Layout:
    w = nbx * bx + (nbx + 1) * aisle
    h = nby * by + (nby + 1) * aisle
    xs = -w / 2 + aisle / 2 + np.arange(nbx + 1) * (bx + aisle)
    ys = -h / 2 + aisle / 2 + np.arange(nby + 1) * (by + aisle)
    blocks = [
        (xs[i] + aisle / 2, ys[j] + aisle / 2, xs[i + 1] - aisle / 2, ys[j + 1] - aisle / 2)
        for i in range(nbx)
        for j in range(nby)
    ]
    return Layout(xs, ys, aisle, blocks, (-w / 2, -h / 2, w / 2, h / 2))


def _ground(
    bounds: tuple[float, float, float, float], margin: float, rng: np.random.Generator, rough: float
) -> Ground:
    x0 = math.floor(bounds[0] - margin)
    y0 = math.floor(bounds[1] - margin)
    nx = math.ceil(bounds[2] + margin - x0)
    ny = math.ceil(bounds[3] + margin - y0)
    gx = x0 + np.arange(nx + 1)[:, None]
    gy = y0 + np.arange(ny + 1)[None, :]
    hgt = np.zeros((nx + 1, ny + 1))
    if rough > 0:
        slope = rng.normal(0, 0.01, 2)
        hgt += slope[0] * gx + slope[1] * gy
        for _ in range(6):  # a few smooth undulations, 12-40 m wavelength
            wl = rng.uniform(12, 40)
            ang = rng.uniform(0, 2 * math.pi)
            ph = rng.uniform(0, 2 * math.pi)
            amp = rough * rng.uniform(0.3, 1.0) / 3
            hgt += amp * np.sin(2 * math.pi / wl * (math.cos(ang) * gx + math.sin(ang) * gy) + ph)
    return Ground(float(x0), float(y0), 1.0, hgt)


def _fill_block_edges(
    scene: Scene, rng: np.random.Generator, block, kinds: dict[str, float], count: int
) -> None:
    x0, y0, x1, y1 = block
    names = list(kinds)
    w = np.array([kinds[k] for k in names], float)
    for _ in range(count):
        kind = str(rng.choice(names, p=w / w.sum()))
        side = int(rng.integers(4))
        band = 2.0
        region = [
            (x0, y0, x1, y0 + band),
            (x0, y1 - band, x1, y1),
            (x0, y0, x0 + band, y1),
            (x1 - band, y0, x1, y1),
        ][side]
        scene.place(kind, "object", rng, region)


def _site(rng: np.random.Generator, size: str) -> Scene:
    nbx, nby = (3, 2) if size == "large" else (2, 2)
    layout = _grid_layout(nbx, nby, 16.0, 13.0, 7.0)
    ground = _ground(layout.bounds, 14.0, rng, rough=0.35)
    world = World(ground)
    world.add(Instance(0, "ground", "structure", 0, 0, 0, 0, (0, 0, 0)), [])
    bx0, by0, bx1, by1 = layout.bounds
    occ = Occupancy(layout.bounds)  # nothing is placed outside the hoarding
    scene = Scene("site", world, layout, occ, lib.MOVABLE_SITE, platform="drive")
    # aisles are never built on
    for x in layout.xs:
        occ.mark(float(x), 0.0, 0.0, layout.aisle / 2, (by1 - by0) / 2 + 2)
    for y in layout.ys:
        occ.mark(0.0, float(y), 0.0, (bx1 - bx0) / 2 + 2, layout.aisle / 2)
    # perimeter hoarding: solid plywood panels just outside the outer roads, with one gate gap
    gate = int(rng.integers(4))
    for side in range(4):
        horizontal = side < 2
        length = (bx1 - bx0) if horizontal else (by1 - by0)
        n = int(length / 2.4)
        for k in range(n):
            t = -length / 2 + (k + 0.5) * length / n
            if side == gate and abs(t) < 4.0:
                continue
            if horizontal:
                x, y, yaw = t, (by0 - 0.3) if side == 0 else (by1 + 0.3), 0.0
            else:
                x, y, yaw = (bx0 - 0.3) if side == 2 else (bx1 + 0.3), t, math.pi / 2
            parts, half = lib.hoarding_panel(rng, length / n)
            scene.put("hoarding", "structure", parts, half, x, y, yaw, occupy=False)
    themes = ["building", "yard", "materials", "compound", "earthworks"]
    order = rng.permutation(len(layout.blocks))
    for n_block, bi in enumerate(order):
        block = layout.blocks[bi]
        theme = themes[n_block % len(themes)] if n_block < len(themes) else str(rng.choice(themes))
        _site_block(scene, rng, block, theme)
        _fill_block_edges(
            scene, rng, block, {"cone": 3, "barrel": 2, "pallet_stack": 1, "ladder": 1, "toilet": 0.3}, 9
        )
    return scene


def _site_block(scene: Scene, rng: np.random.Generator, block, theme: str) -> None:
    x0, y0, x1, y1 = block
    cx, cy = (x0 + x1) / 2, (y0 + y1) / 2
    inner = (x0 + 1.0, y0 + 1.0, x1 - 1.0, y1 - 1.0)
    if theme == "building":
        # a half-built house: walls on three or four sides, scaffolding along one
        lx, ly = float(rng.uniform(8, 11)), float(rng.uniform(6, 8))
        walls = [
            ((cx, cy - ly / 2), lx, 0.0),
            ((cx, cy + ly / 2), lx, 0.0),
            ((cx - lx / 2, cy), ly, math.pi / 2),
        ]
        if rng.random() < 0.6:
            walls.append(((cx + lx / 2, cy), ly, math.pi / 2))
        for (wx, wy), length, yaw in walls:
            parts, half = lib.masonry_wall(rng, length)
            scene.put("half_built_wall", "structure", parts, half, wx, wy, yaw)
        sparts, shalf = lib.scaffold(rng, bays=int(lx // 2.5), lifts=int(rng.integers(2, 4)))
        scene.put("scaffolding", "structure", sparts, shalf, cx, cy - ly / 2 - 0.9, 0.0)
        for _ in range(3):
            kind = str(rng.choice(["pallet_stack", "barrel", "timber_stack"]))
            area = (cx - lx / 2 + 0.5, cy - ly / 2 + 0.5, cx + lx / 2 - 0.5, cy + ly / 2 - 0.5)
            scene.place(kind, "object", rng, area)
    elif theme == "yard":
        scene.place("site_hut", "structure", rng, inner, yaw=0.0)
        for _ in range(2):
            scene.place("container", "object", rng, inner, yaw=float(rng.choice([0.0, math.pi / 2, math.pi])))
        for kind in ("skip", "generator", "toilet", "toilet"):
            scene.place(kind, "object", rng, inner)
    elif theme == "materials":
        for _ in range(9):
            kind = str(rng.choice(["pallet_stack", "pallet_stack", "timber_stack", "pipe_stack", "barrel"]))
            scene.place(
                kind, "object", rng, inner, yaw=float(rng.choice([0.0, math.pi / 2])) + rng.normal(0, 0.05)
            )
    elif theme == "compound":
        # a fenced compound with a gap, things stored inside
        fx0, fy0, fx1, fy1 = x0 + 2.0, y0 + 2.0, x1 - 2.0, y1 - 2.0
        for side in range(4):
            horizontal = side < 2
            length = (fx1 - fx0) if horizontal else (fy1 - fy0)
            n = max(round(length / 3.5), 1)
            for k in range(n):
                if side == 0 and k == n // 2:
                    continue  # the entrance
                t = -length / 2 + (k + 0.5) * length / n
                if horizontal:
                    x, y, yaw = (fx0 + fx1) / 2 + t, fy0 if side == 0 else fy1, 0.0
                else:
                    x, y, yaw = fx0 if side == 2 else fx1, (fy0 + fy1) / 2 + t, math.pi / 2
                parts, half = lib.fence_panel(rng, length / n - 0.05)
                scene.put("fence", "structure", parts, half, x, y, yaw)
        for kind in ("generator", "pallet_stack", "pipe_stack", "barrel", "barrel", "skip"):
            scene.place(kind, "object", rng, (fx0 + 0.6, fy0 + 0.6, fx1 - 0.6, fy1 - 0.6))
    else:  # earthworks: spoil heaps in the ground, an excavator, cones around
        g = scene.world.ground
        gx = g.x0 + np.arange(g.heights.shape[0])[:, None]
        gy = g.y0 + np.arange(g.heights.shape[1])[None, :]
        for _ in range(2):
            hx_, hy_ = float(rng.uniform(x0 + 4, x1 - 4)), float(rng.uniform(y0 + 4, y1 - 4))
            rad, hgt = float(rng.uniform(2.0, 3.0)), float(rng.uniform(0.8, 1.6))
            g.heights += hgt * np.exp(-((gx - hx_) ** 2 + (gy - hy_) ** 2) / (2 * (rad / 1.5) ** 2))
            scene.occupancy.mark(hx_, hy_, 0.0, rad + 0.5, rad + 0.5)
        scene.place("excavator", "structure", rng, inner)
        for _ in range(4):
            scene.place("cone", "object", rng, inner)


def _office(rng: np.random.Generator, size: str) -> Scene:
    nbx, nby = (4, 3) if size == "large" else (3, 2)
    layout = _grid_layout(nbx, nby, 6.0, 4.6, 1.8)
    ground = _ground(layout.bounds, 6.0, rng, rough=0.0)
    world = World(ground)
    world.ground.refl = lib.M["carpet"]
    world.add(Instance(0, "ground", "structure", 0, 0, 0, 0, (0, 0, 0)), [])
    bx0, by0, bx1, by1 = layout.bounds
    occ = Occupancy(layout.bounds)  # nothing is placed outside the walls
    scene = Scene("office", world, layout, occ, lib.MOVABLE_OFFICE, platform="walk", gap=0.1)
    for x in layout.xs:
        occ.mark(float(x), 0.0, 0.0, layout.aisle / 2, (by1 - by0) / 2 + 1)
    for y in layout.ys:
        occ.mark(0.0, float(y), 0.0, (bx1 - bx0) / 2 + 1, layout.aisle / 2)
    height = 2.9
    wall = lib.M["wall"]
    # ceiling slab, cut in tiles so that no single primitive spans the whole grid
    tile = 4.0
    nx_t, ny_t = math.ceil((bx1 - bx0) / tile), math.ceil((by1 - by0) / tile)
    ceiling: list[Part] = []
    for i in range(nx_t):
        for j in range(ny_t):
            tx0, ty0 = bx0 + i * tile, by0 + j * tile
            tx1, ty1 = min(tx0 + tile, bx1), min(ty0 + tile, by1)
            ceiling.append(
                box_part(((tx0 + tx1) / 2, (ty0 + ty1) / 2, height + 0.05), (tx1 - tx0, ty1 - ty0, 0.1), wall)
            )
    scene.put(
        "ceiling",
        "structure",
        ceiling,
        ((bx1 - bx0) / 2, (by1 - by0) / 2, height + 0.1),
        0.0,
        0.0,
        0.0,
        occupy=False,
    )
    # exterior walls with windows (sill + head; glass lets the rays out) and a door
    door_side = int(rng.integers(4))
    for side in range(4):
        horizontal = side < 2
        length = (bx1 - bx0) if horizontal else (by1 - by0)
        n = int(length / 2.0)
        for k in range(n):
            t = -length / 2 + (k + 0.5) * length / n
            seg = length / n
            if horizontal:
                x, y, yaw = t, (by0 - 0.1) if side == 0 else (by1 + 0.1), 0.0
            else:
                x, y, yaw = (bx0 - 0.1) if side == 2 else (bx1 + 0.1), t, math.pi / 2
            if side == door_side and k == n // 2:
                parts = [box_part((0, 0, 2.1 + (height - 2.1) / 2), (seg, 0.2, height - 2.1), wall)]
            elif k % 2 == 1:
                parts = [
                    box_part((0, 0, 0.45), (seg, 0.2, 0.9), wall),
                    box_part((0, 0, 2.2 + (height - 2.2) / 2), (seg, 0.2, height - 2.2), wall),
                ]
            else:
                parts = [box_part((0, 0, height / 2), (seg, 0.2, height), wall)]
            scene.put("exterior_wall", "structure", parts, (seg / 2, 0.1, height), x, y, yaw, occupy=False)
    themes = ["desks", "meeting", "storage", "lab", "lounge", "desks"]
    order = rng.permutation(len(layout.blocks))
    for n_block, bi in enumerate(order):
        theme = themes[n_block % len(themes)] if n_block < len(themes) else str(rng.choice(themes))
        _office_block(scene, rng, layout.blocks[bi], theme, height)
    return scene


def _room_walls(scene: Scene, rng: np.random.Generator, block, height: float, glazed: bool) -> None:
    """Walls around a block with a door on a random side; glazed rooms have a solid lower band."""
    x0, y0, x1, y1 = block
    door_side = int(rng.integers(4))
    wall = lib.M["wall"]
    t = 0.12
    for side in range(4):
        horizontal = side < 2
        length = (x1 - x0) if horizontal else (y1 - y0)
        if horizontal:
            cx, cy, yaw = (x0 + x1) / 2, y0 + t / 2 if side == 0 else y1 - t / 2, 0.0
        else:
            cx, cy, yaw = x0 + t / 2 if side == 2 else x1 - t / 2, (y0 + y1) / 2, math.pi / 2
        parts: list[Part] = []
        lo, hi = -length / 2, length / 2
        door = (-0.5, 0.5) if side == door_side else None
        for a, b in ((lo, door[0]), (door[1], hi)) if door else ((lo, hi),):
            mid, seg = (a + b) / 2, b - a
            if glazed:
                parts.append(box_part((mid, 0, 0.5), (seg, t, 1.0), wall))
                parts.append(box_part((mid, 0, height - 0.2), (seg, t, 0.4), wall))
                for m in np.arange(a + 0.02, b, 1.2):  # mullions
                    parts.append(
                        box_part((m, 0, 1.0 + (height - 1.4) / 2), (0.04, t, height - 1.4), lib.M["metal"])
                    )
            else:
                parts.append(box_part((mid, 0, height / 2), (seg, t, height), wall))
        if door:
            parts.append(box_part((0, 0, 2.1 + (height - 2.1) / 2), (1.0, t, height - 2.1), wall))
        scene.put("room_wall", "structure", parts, (length / 2, t / 2, height), cx, cy, yaw)


def _office_block(scene: Scene, rng: np.random.Generator, block, theme: str, height: float) -> None:
    x0, y0, x1, y1 = block
    # a structural column at one corner of most blocks
    if rng.random() < 0.7:
        corner = [(x0 + 0.3, y0 + 0.3), (x1 - 0.3, y1 - 0.3)][int(rng.integers(2))]
        column = [box_part((0, 0, height / 2), (0.4, 0.4, height), lib.M["concrete"])]
        scene.put("column", "structure", column, (0.2, 0.2, height), corner[0], corner[1], 0.0)
    inner = (x0 + 0.25, y0 + 0.25, x1 - 0.25, y1 - 0.25)
    if theme in ("meeting", "lab") and rng.random() < 0.8:
        _room_walls(scene, rng, block, height, glazed=theme == "meeting" and rng.random() < 0.6)
        inner = (x0 + 0.3, y0 + 0.3, x1 - 0.3, y1 - 0.3)
    if theme == "desks":
        cx, cy = (x0 + x1) / 2, (y0 + y1) / 2
        for i in (-1, 0, 1):
            for j in (-1, 1):
                parts, half = lib.desk(rng)
                dx, dy = cx + i * 1.65, cy + j * 0.42
                yaw = 0.0 if j > 0 else math.pi
                if scene.occupancy.is_free(dx, dy, yaw, half[0], half[1]):
                    scene.put("desk", "object", parts, half, dx, dy, yaw, occupy=True)
                    scene.place(
                        "chair",
                        "object",
                        rng,
                        (dx - 0.5, dy + j * 0.75 - 0.35, dx + 0.5, dy + j * 0.75 + 0.35),
                    )
        scene.place("partition", "object", rng, inner)
        scene.place("plant", "object", rng, inner)
    elif theme == "meeting":
        scene.place(
            "table",
            "object",
            rng,
            ((x0 + x1) / 2 - 1.5, (y0 + y1) / 2 - 0.7, (x0 + x1) / 2 + 1.5, (y0 + y1) / 2 + 0.7),
            yaw=0.0,
        )
        for _ in range(4):
            scene.place("chair", "object", rng, inner)
    elif theme == "storage":
        for _ in range(4):
            scene.place("shelf", "object", rng, inner, yaw=float(rng.choice([0.0, math.pi / 2])))
        for _ in range(3):
            scene.place("boxes", "object", rng, inner)
    elif theme == "lab":
        scene.place("bench", "structure", rng, (x0 + 0.3, y1 - 1.2, x1 - 0.3, y1 - 0.3), yaw=0.0)
        scene.place("bench", "structure", rng, (x0 + 0.3, y0 + 0.3, x1 - 0.3, y0 + 1.2), yaw=math.pi)
        for kind in ("cabinet", "trolley", "trolley", "chair", "boxes"):
            scene.place(kind, "object", rng, inner)
    else:  # lounge
        for kind in ("table", "plant", "chair", "chair", "partition"):
            scene.place(kind, "object", rng, inner)


def build_scene(name: str, rng: np.random.Generator, size: str = "small") -> Scene:
    """Generate the scene family ``name`` (``site`` or ``office``) at ``size`` ``small`` or ``large``."""
    if name == "site":
        return _site(rng, size)
    if name == "office":
        return _office(rng, size)
    raise InputError(f"unknown scene {name!r}; choose one of: {', '.join(SCENES)}")
