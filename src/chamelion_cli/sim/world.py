"""The world model: object instances made of primitives, a ground height field, and a ray caster.

A :class:`World` holds every instance of a scenario (both sessions); :meth:`World.caster` builds a
:class:`RayCaster` over the instances present in one session. Other stages may reuse both, for
example to test occlusion of an inserted object with :meth:`RayCaster.cast`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from chamelion_cli.geometry.transforms import rot_rpy, rot_z
from chamelion_cli.sim.codes import BOX, GROUND, MISS, PARAM_WIDTH, REV

__all__ = [
    "BOX",
    "GROUND",
    "MISS",
    "REV",
    "Instance",
    "Part",
    "RayCaster",
    "World",
    "box_part",
    "cone_part",
    "cylinder_part",
    "place_parts",
]


@dataclass
class Part:
    """One primitive in an object's local frame (z = 0 on the ground, x forward).

    ``kind`` is ``BOX`` (``center``, ``half``, ``rot``) or ``REV`` (axis at ``center[:2]``,
    from ``z0`` to ``z1``, radii ``r0`` -> ``r1``). ``refl`` is the material reflectivity 0..1.
    """

    kind: int
    center: np.ndarray
    refl: float
    half: np.ndarray | None = None
    rot: np.ndarray | None = None
    z0: float = 0.0
    z1: float = 0.0
    r0: float = 0.0
    r1: float = 0.0


def box_part(
    center: tuple[float, float, float],
    size: tuple[float, float, float],
    refl: float,
    yaw: float = 0.0,
    pitch: float = 0.0,
    roll: float = 0.0,
) -> Part:
    """A box of full ``size`` (x, y, z) centred at ``center``, rotated by roll/pitch/yaw."""
    return Part(
        BOX,
        np.asarray(center, float),
        float(refl),
        half=np.asarray(size, float) / 2.0,
        rot=rot_rpy(roll, pitch, yaw),
    )


def cylinder_part(x: float, y: float, z0: float, z1: float, r: float, refl: float) -> Part:
    """A capped vertical cylinder."""
    return Part(REV, np.array([x, y, 0.0]), float(refl), z0=z0, z1=z1, r0=r, r1=r)


def cone_part(x: float, y: float, z0: float, z1: float, r0: float, r1: float, refl: float) -> Part:
    """A vertical cone frustum, radius ``r0`` at ``z0`` and ``r1`` at ``z1`` (either may be 0)."""
    return Part(REV, np.array([x, y, 0.0]), float(refl), z0=z0, z1=z1, r0=r0, r1=r1)


def place_parts(
    parts: list[Part], x: float, y: float, z: float, yaw: float
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Local parts -> world rows: (kinds (P,) int32, params (P, 15) float64, refl (P,) float64)."""
    r = rot_z(yaw)
    t = np.array([x, y, z])
    kinds = np.empty(len(parts), np.int32)
    params = np.zeros((len(parts), PARAM_WIDTH))
    refl = np.empty(len(parts))
    for i, p in enumerate(parts):
        kinds[i] = p.kind
        refl[i] = p.refl
        if p.kind == BOX:
            params[i, 0:3] = r @ p.center + t
            params[i, 3:6] = p.half
            params[i, 6:15] = (r @ p.rot).reshape(-1)
        else:
            c = r @ p.center + t
            params[i, 0:6] = (c[0], c[1], p.z0 + z, p.z1 + z, p.r0, p.r1)
    return kinds, params, refl


def _aabb(kinds: np.ndarray, params: np.ndarray) -> np.ndarray:
    """Axis-aligned bounds (P, 6) = xmin ymin zmin xmax ymax zmax."""
    out = np.zeros((len(kinds), 6))
    for i in range(len(kinds)):
        p = params[i]
        if kinds[i] == BOX:
            rot = p[6:15].reshape(3, 3)
            ext = np.abs(rot) @ p[3:6]
            out[i, :3] = p[:3] - ext
            out[i, 3:] = p[:3] + ext
        else:
            r = max(p[4], p[5])
            out[i] = (p[0] - r, p[1] - r, p[2], p[0] + r, p[1] + r, p[3])
    return out


@dataclass
class Instance:
    """One object instance: its pose, footprint and in which sessions it exists.

    ``category`` is ``structure`` (never changes), ``object`` (may be added / removed / moved) or
    ``agent`` (high-dynamic). ``status`` is ``static``, ``removed``, ``added``, ``moved_from`` or
    ``moved_to``. ``half_size`` is the half extent of the footprint box (x, y) and the height.
    In a scenario of more than two sessions ``life`` is (first, last) session it exists in (1-based,
    inclusive) and ``in_a`` / ``in_b`` are not used.
    """

    id: int
    kind: str
    category: str
    x: float
    y: float
    z: float
    yaw: float
    half_size: tuple[float, float, float]
    in_a: bool = True
    in_b: bool = True
    status: str = "static"
    pair: int | None = None
    prim_slice: tuple[int, int] = (0, 0)
    parts: list[Part] = field(default_factory=list, repr=False)
    life: tuple[int, int] | None = None

    def present_in(self, k: int) -> bool:
        """Whether the instance exists in session ``k`` of a multi-session scenario (``life`` set)."""
        return self.life is not None and self.life[0] <= k <= self.life[1]

    def to_json(self) -> dict:
        """A JSON-ready description."""
        out = {
            "id": self.id,
            "kind": self.kind,
            "category": self.category,
            "status": self.status,
            "position": [round(self.x, 4), round(self.y, 4), round(self.z, 4)],
            "yaw_deg": round(math.degrees(self.yaw), 3),
            "size": [
                round(2 * self.half_size[0], 3),
                round(2 * self.half_size[1], 3),
                round(self.half_size[2], 3),
            ],
            "in_a": self.in_a,
            "in_b": self.in_b,
        }
        if self.pair is not None:
            out["pair"] = self.pair
        if self.life is not None:
            del out["in_a"], out["in_b"]
            out["sessions"] = list(self.life)
        return out


@dataclass
class Ground:
    """A height field on a regular grid: ``heights[i, j]`` at (x0 + i * cell, y0 + j * cell)."""

    x0: float
    y0: float
    cell: float
    heights: np.ndarray
    refl: float = 0.25

    @property
    def shape(self) -> tuple[int, int]:
        """Cells (nx, ny)."""
        return self.heights.shape[0] - 1, self.heights.shape[1] - 1

    def height_at(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        """Ground height under each (x, y) (the same triangles the rays hit)."""
        from chamelion_cli.sim import raycast

        nx, ny = self.shape
        xs = np.atleast_1d(np.asarray(x, float))
        ys = np.atleast_1d(np.asarray(y, float))
        return raycast.ground_height(xs, ys, self.x0, self.y0, self.cell, nx, ny, self.heights)


@dataclass
class World:
    """Every instance of a scenario with its primitives, plus the ground.

    Primitive ``i`` belongs to instance ``prim_instance[i]`` (an index into ``instances``);
    instance 0 is the ground.
    """

    ground: Ground
    instances: list[Instance] = field(default_factory=list)
    kinds: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int32))
    params: np.ndarray = field(default_factory=lambda: np.zeros((0, PARAM_WIDTH)))
    refl: np.ndarray = field(default_factory=lambda: np.zeros(0))
    prim_instance: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int32))

    def add(self, inst: Instance, parts: list[Part]) -> Instance:
        """Append an instance (its id becomes its index) made of local ``parts`` at its pose."""
        inst.id = len(self.instances)
        k, p, r = place_parts(parts, inst.x, inst.y, inst.z, inst.yaw)
        start = len(self.kinds)
        self.kinds = np.concatenate([self.kinds, k])
        self.params = np.concatenate([self.params, p])
        self.refl = np.concatenate([self.refl, r])
        self.prim_instance = np.concatenate([self.prim_instance, np.full(len(k), inst.id, np.int32)])
        inst.prim_slice = (start, start + len(k))
        inst.parts = list(parts)
        self.instances.append(inst)
        return inst

    def session_mask(self, session: str) -> np.ndarray:
        """Primitives present in session ``a`` or ``b`` (agents excluded: they are dynamic)."""
        present = np.array(
            [(i.in_a if session == "a" else i.in_b) and i.category != "agent" for i in self.instances], bool
        )
        return present[self.prim_instance] if len(self.prim_instance) else np.zeros(0, bool)

    def present_mask(self, k: int) -> np.ndarray:
        """Primitives present in session ``k`` of a multi-session scenario (agents excluded)."""
        present = np.array([i.present_in(k) and i.category != "agent" for i in self.instances], bool)
        return present[self.prim_instance] if len(self.prim_instance) else np.zeros(0, bool)

    def caster(
        self, session: str | None = None, mask: np.ndarray | None = None, cell: float = 1.0
    ) -> RayCaster:
        """A ray caster over the static primitives of one session (or an explicit primitive mask)."""
        if mask is None:
            mask = self.session_mask(session) if session else np.ones(len(self.kinds), bool)
        idx = np.flatnonzero(mask)
        return RayCaster(
            self.ground,
            self.kinds[idx],
            self.params[idx],
            self.refl[idx],
            self.prim_instance[idx],
            cell=cell,
        )


class RayCaster:
    """Exact ray casting and point-to-surface distance against fixed primitives and the ground.

    Primitives are binned in a uniform xy grid aligned with the ground's cells (the ground
    triangles of a cell are tested with its primitives); rays walk the grid (2D DDA) and stop at
    the first cell that holds their nearest hit. ``cast`` also takes a few dynamic primitives
    (pedestrians) tested against every ray.
    """

    def __init__(
        self,
        ground: Ground,
        kinds: np.ndarray,
        params: np.ndarray,
        refl: np.ndarray,
        instance: np.ndarray,
        cell: float = 1.0,
    ) -> None:
        from chamelion_cli.sim import raycast

        self._rc = raycast
        self.ground = ground
        if abs(ground.cell - cell) > 1e-12:
            raise ValueError("the ray-caster grid must use the ground's cell size")
        self.kinds = np.ascontiguousarray(kinds, np.int32)
        self.params = np.ascontiguousarray(params, np.float64)
        self.refl = np.asarray(refl, np.float64)
        self.instance = np.asarray(instance, np.int32)
        self.cell = float(cell)
        self.nx, self.ny = ground.shape
        self.x0, self.y0 = ground.x0, ground.y0
        bounds = _aabb(self.kinds, self.params)
        heights = ground.heights
        ground_zmax = np.maximum(
            np.maximum(heights[:-1, :-1], heights[1:, :-1]), np.maximum(heights[:-1, 1:], heights[1:, 1:])
        )
        self.ground_zmax = np.ascontiguousarray(ground_zmax + 1e-6)
        cell_zmax = ground_zmax.copy()
        lists: list[list[int]] = [[] for _ in range(self.nx * self.ny)]
        for i, b in enumerate(bounds):
            i0 = max(math.floor((b[0] - self.x0) / cell), 0)
            i1 = min(math.floor((b[3] - self.x0) / cell), self.nx - 1)
            j0 = max(math.floor((b[1] - self.y0) / cell), 0)
            j1 = min(math.floor((b[4] - self.y0) / cell), self.ny - 1)
            for ix in range(i0, i1 + 1):
                for iy in range(j0, j1 + 1):
                    lists[ix * self.ny + iy].append(i)
                    cell_zmax[ix, iy] = max(cell_zmax[ix, iy], b[5])
        counts = np.array([len(x) for x in lists], np.int64)
        self.cell_start = np.zeros(len(lists) + 1, np.int64)
        np.cumsum(counts, out=self.cell_start[1:])
        self.cell_items = (
            np.concatenate([np.asarray(x, np.int32) for x in lists if x])
            if counts.sum()
            else np.zeros(0, np.int32)
        )
        self.cell_zmax = np.ascontiguousarray(cell_zmax + 1e-6)
        sup = self._rc.SUPER
        nsx, nsy = -(-self.nx // sup), -(-self.ny // sup)
        padded = np.full((nsx * sup, nsy * sup), -np.inf)
        padded[: self.nx, : self.ny] = self.cell_zmax
        self.sb_zmax = np.ascontiguousarray(padded.reshape(nsx, sup, nsy, sup).max(axis=(1, 3)))
        zmax = max(float(heights.max()), float(bounds[:, 5].max()) if len(bounds) else -np.inf)
        zmin = min(float(heights.min()), float(bounds[:, 2].min()) if len(bounds) else np.inf)
        self.zlo, self.zhi = zmin - 0.01, zmax + 0.01

    def cast(
        self,
        origins: np.ndarray,
        dirs: np.ndarray,
        max_range: float,
        dyn_kinds: np.ndarray | None = None,
        dyn_params: np.ndarray | None = None,
        dyn_groups: np.ndarray | None = None,
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Cast unit rays; returns (distance (R,) inf on miss, hit code (R,) int32, |cos| (R,)).

        ``dyn_kinds`` / ``dyn_params`` are extra (moving) primitives tested against every ray;
        ``dyn_groups`` (D,) labels which rows belong together (one agent), so that a ray skips a
        group whose bounding box it misses (default: every row its own group). The hit code is a
        row of this caster's primitives, ``n_static + k`` for dynamic row ``k``, :data:`GROUND`
        or :data:`MISS`.
        """
        origins = np.ascontiguousarray(np.broadcast_to(origins, dirs.shape), np.float64)
        dirs = np.ascontiguousarray(dirs, np.float64)
        if dyn_kinds is None or dyn_params is None:
            dyn_kinds = np.zeros(0, np.int32)
            dyn_params = np.zeros((0, PARAM_WIDTH))
        dyn_kinds = np.ascontiguousarray(dyn_kinds, np.int32)
        dyn_params = np.ascontiguousarray(dyn_params, np.float64)
        groups = np.arange(len(dyn_kinds)) if dyn_groups is None else np.asarray(dyn_groups)
        if len(groups) != len(dyn_kinds):
            raise ValueError("dyn_groups needs one entry per dynamic row")
        starts = (
            np.flatnonzero(np.r_[True, groups[1:] != groups[:-1]]) if len(groups) else np.zeros(0, np.int64)
        )
        if len(starts) != len(np.unique(groups)):
            raise ValueError("dynamic rows of one group must be consecutive")
        dyn_start = np.r_[starts, len(groups)].astype(np.int64)
        bounds = _aabb(dyn_kinds, dyn_params)
        dyn_box = np.empty((len(starts), 6))
        for g in range(len(starts)):
            b = bounds[dyn_start[g] : dyn_start[g + 1]]
            dyn_box[g, :3] = b[:, :3].min(axis=0) - 1e-9
            dyn_box[g, 3:] = b[:, 3:].max(axis=0) + 1e-9
        n = len(dirs)
        out_t = np.empty(n)
        out_hit = np.empty(n, np.int32)
        out_cos = np.empty(n)
        self._rc.cast_rays(
            origins,
            dirs,
            float(max_range),
            self.x0,
            self.y0,
            self.cell,
            self.nx,
            self.ny,
            self.zlo,
            self.zhi,
            self.cell_start,
            self.cell_items,
            self.cell_zmax,
            self.ground_zmax,
            self.sb_zmax,
            self.kinds,
            self.params,
            self.ground.heights,
            True,
            dyn_kinds,
            dyn_params,
            dyn_box,
            dyn_start,
            out_t,
            out_hit,
            out_cos,
        )
        return out_t, out_hit, out_cos

    def surface_distance(self, points: np.ndarray, cutoff: float = 1.0, ground: bool = True) -> np.ndarray:
        """Distance of each point (map frame) to the nearest surface, capped at ``cutoff``.

        Distances to the ground are vertical (a close upper bound on gentle slopes).
        """
        pts = np.ascontiguousarray(points, np.float64).reshape(-1, 3)
        out = np.empty(len(pts))
        self._rc.surface_distance(
            pts,
            float(cutoff),
            self.x0,
            self.y0,
            self.cell,
            self.nx,
            self.ny,
            self.cell_start,
            self.cell_items,
            self.kinds,
            self.params,
            self.ground.heights,
            bool(ground),
            out,
        )
        return out
