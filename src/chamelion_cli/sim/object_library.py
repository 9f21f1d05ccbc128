"""The object library: each builder returns the parts of one object in its local frame.

Local frame: origin on the ground at the footprint centre, x along the object's length, z up.
Every builder returns ``(parts, (half_x, half_y, height))``. Reflectivities are rough material
values (0..1) that the sensor turns into intensity.
"""

from __future__ import annotations

import math

import numpy as np

from chamelion_cli.sim.world import Part, box_part, cone_part, cylinder_part

__all__ = ["MATERIALS", "MOVABLE_OFFICE", "MOVABLE_SITE", "build"]

MATERIALS = {
    "soil": 0.22,
    "concrete": 0.35,
    "brick": 0.3,
    "plywood": 0.45,
    "steel": 0.5,
    "galvanized": 0.6,
    "orange_plastic": 0.7,
    "blue_plastic": 0.4,
    "timber": 0.4,
    "fabric": 0.3,
    "paint": 0.4,
    "carpet": 0.15,
    "wall": 0.7,
    "wood": 0.45,
    "metal": 0.55,
    "cardboard": 0.5,
    "black": 0.08,
    "plant": 0.35,
}
M = MATERIALS

Built = tuple[list[Part], tuple[float, float, float]]


# ---------------------------------------------------------------------------------------------
# construction site
def container(rng: np.random.Generator, open_doors: bool | None = None) -> Built:
    """A 20 ft shipping container with thin walls; the doors at +x may be open (hollow inside)."""
    lx, ly, lz, w = 6.06, 2.44, 2.59, 0.05
    refl = float(rng.uniform(0.35, 0.6))
    if open_doors is None:
        open_doors = bool(rng.random() < 0.5)
    parts = [
        box_part((0, 0, w / 2 + 0.1), (lx, ly, w), refl),  # floor, on corner castings
        box_part((0, 0, lz - w / 2), (lx, ly, w), refl),  # roof
        box_part((0, ly / 2 - w / 2, lz / 2 + 0.05), (lx, w, lz - 0.1), refl),
        box_part((0, -ly / 2 + w / 2, lz / 2 + 0.05), (lx, w, lz - 0.1), refl),
        box_part((-lx / 2 + w / 2, 0, lz / 2 + 0.05), (w, ly, lz - 0.1), refl),
    ]
    for sx in (-1, 1):
        for sy in (-1, 1):  # corner castings
            parts.append(box_part((sx * (lx / 2 - 0.1), sy * (ly / 2 - 0.1), 0.05), (0.2, 0.2, 0.1), refl))
    if open_doors:  # two door leaves swung open to the sides
        for sy in (-1, 1):
            parts.append(
                box_part((lx / 2 + ly / 4, sy * (ly / 2 + 0.03), lz / 2), (ly / 2, w, lz - 0.2), refl)
            )
    else:
        parts.append(box_part((lx / 2 - w / 2, 0, lz / 2 + 0.05), (w, ly, lz - 0.1), refl))
    return parts, (lx / 2 + (ly / 2 if open_doors else 0.0), ly / 2 + 0.1, lz)


def site_hut(rng: np.random.Generator) -> Built:
    """A closed site office (a container with a door step and a roof overhang)."""
    parts, (_hx, hy, hz) = container(rng, open_doors=False)
    parts.append(box_part((0, 0, hz + 0.05), (6.3, 2.7, 0.1), M["steel"]))
    parts.append(box_part((0, hy + 0.3, 0.1), (1.0, 0.6, 0.2), M["timber"]))
    return parts, (3.15, hy + 0.6, hz + 0.1)


def cone(rng: np.random.Generator) -> Built:
    """A traffic cone on a square base."""
    h = float(rng.choice([0.5, 0.75]))
    return [
        box_part((0, 0, 0.015), (0.38, 0.38, 0.03), M["black"]),
        cone_part(0, 0, 0.03, h, 0.15 * h / 0.75 + 0.05, 0.025, M["orange_plastic"]),
    ], (0.19, 0.19, h)


def barrel(rng: np.random.Generator) -> Built:
    """A steel or plastic drum."""
    refl = float(rng.choice([M["steel"], M["blue_plastic"], M["orange_plastic"]]))
    return [cylinder_part(0, 0, 0.0, 0.88, 0.29, refl)], (0.29, 0.29, 0.88)


def pallet_stack(rng: np.random.Generator) -> Built:
    """Stacked pallets, some loaded with bags or blocks."""
    n = int(rng.integers(1, 4))
    parts: list[Part] = []
    z = 0.0
    for _ in range(n):
        parts.append(box_part((0, 0, z + 0.07), (1.2, 1.0, 0.14), M["timber"]))
        load = float(rng.uniform(0.3, 0.8))
        parts.append(box_part((0, 0, z + 0.14 + load / 2), (1.1, 0.9, load), float(rng.uniform(0.25, 0.55))))
        z += 0.14 + load
    return parts, (0.6, 0.5, z)


def timber_stack(rng: np.random.Generator) -> Built:
    """Planks on bearers: a low, long stack with gaps underneath."""
    length = float(rng.uniform(2.5, 4.0))
    h = float(rng.uniform(0.3, 0.7))
    return [
        box_part((-length / 3, 0, 0.05), (0.1, 1.0, 0.1), M["timber"]),
        box_part((length / 3, 0, 0.05), (0.1, 1.0, 0.1), M["timber"]),
        box_part((0, 0, 0.1 + h / 2), (length, 0.9, h), M["timber"]),
    ], (length / 2, 0.5, 0.1 + h)


def pipe_stack(rng: np.random.Generator) -> Built:
    """Steel beams stacked in layers (thin boxes crossing each other)."""
    length = float(rng.uniform(3.0, 5.0))
    parts: list[Part] = []
    layers = int(rng.integers(2, 4))
    for k in range(layers):
        for j in range(4):
            parts.append(box_part((0, -0.45 + 0.3 * j, 0.08 + 0.16 * k), (length, 0.15, 0.15), M["steel"]))
    return parts, (length / 2, 0.55, 0.16 * layers)


def skip_bin(rng: np.random.Generator) -> Built:
    """An open-top skip: floor and four thin walls (hollow)."""
    lx, ly, lz, w = 3.6, 1.8, 1.4, 0.06
    refl = float(rng.choice([M["paint"], M["orange_plastic"]]))
    return [
        box_part((0, 0, 0.05), (lx - 0.6, ly, 0.1), refl),
        box_part((0, ly / 2 - w / 2, lz / 2), (lx, w, lz), refl),
        box_part((0, -ly / 2 + w / 2, lz / 2), (lx, w, lz), refl),
        box_part((lx / 2 - w / 2, 0, lz / 2), (w, ly, lz), refl, pitch=-0.4),
        box_part((-lx / 2 + w / 2, 0, lz / 2), (w, ly, lz), refl, pitch=0.4),
    ], (lx / 2 + 0.3, ly / 2, lz)


def generator(rng: np.random.Generator) -> Built:
    """A site generator or compressor on a skid, with an exhaust stack."""
    return [
        box_part((0, 0, 0.08), (2.2, 1.0, 0.16), M["steel"]),
        box_part((0, 0, 0.16 + 0.55), (2.0, 0.95, 1.1), float(rng.uniform(0.3, 0.6))),
        cylinder_part(0.7, 0.2, 1.26, 1.6, 0.05, M["black"]),
    ], (1.1, 0.5, 1.6)


def toilet(rng: np.random.Generator) -> Built:
    """A portable toilet cabin."""
    return [
        box_part((0, 0, 1.15), (1.1, 1.1, 2.3), M["blue_plastic"]),
        box_part((0, 0, 2.35), (1.2, 1.2, 0.1), M["galvanized"]),
    ], (0.6, 0.6, 2.4)


def ladder(rng: np.random.Generator) -> Built:
    """An A-frame step ladder: two leaning frames of rails and rungs (thin, mostly empty)."""
    h = float(rng.uniform(1.5, 2.5))
    tilt = 0.26
    spread = h * math.tan(tilt)
    parts: list[Part] = []
    for side in (-1, 1):
        xc = side * spread / 2
        pitch = -side * tilt
        for ry in (-0.25, 0.25):  # rails
            parts.append(
                box_part((xc, ry, h / 2), (0.05, 0.04, h / math.cos(tilt)), M["galvanized"], pitch=pitch)
            )
        for k in range(1, int(h / 0.3)):
            z = k * 0.3
            x = side * spread / 2 * (1 - (z - h / 2) / (h / 2))
            parts.append(box_part((x, 0, z), (0.06, 0.5, 0.03), M["galvanized"]))
    return parts, (spread + 0.1, 0.3, h)


def fence_panel(rng: np.random.Generator, length: float = 3.5) -> Built:
    """A mesh fence panel on two concrete feet: a tube frame and sparse thin wires (see-through)."""
    h = 2.0
    g = M["galvanized"]
    parts = [
        box_part((-length / 2, 0, h / 2 + 0.1), (0.04, 0.04, h), g),
        box_part((length / 2, 0, h / 2 + 0.1), (0.04, 0.04, h), g),
        box_part((0, 0, h + 0.1), (length, 0.04, 0.04), g),
        box_part((0, 0, 0.12), (length, 0.04, 0.04), g),
        box_part((-length / 2, 0, 0.07), (0.6, 0.2, 0.14), M["concrete"]),
        box_part((length / 2, 0, 0.07), (0.6, 0.2, 0.14), M["concrete"]),
    ]
    n = int(length / 0.3)
    for k in range(1, n):
        x = -length / 2 + k * length / n
        parts.append(box_part((x, 0, h / 2 + 0.1), (0.012, 0.012, h), g))
    for z in (0.7, 1.4):
        parts.append(box_part((0, 0, z), (length, 0.012, 0.012), g))
    return parts, (length / 2 + 0.3, 0.1, h + 0.12)


def hoarding_panel(rng: np.random.Generator, length: float = 2.4) -> Built:
    """A solid plywood hoarding panel with a post."""
    return [
        box_part((0, 0, 1.2), (length, 0.02, 2.4), M["plywood"]),
        box_part((length / 2, 0.06, 1.2), (0.1, 0.1, 2.4), M["timber"]),
    ], (length / 2, 0.11, 2.4)


def masonry_wall(rng: np.random.Generator, length: float) -> Built:
    """A half-built wall: courses up to a stepped top, with window and door openings."""
    parts: list[Part] = []
    t = 0.3
    refl = float(rng.choice([M["brick"], M["concrete"]]))
    x = -length / 2
    while x < length / 2 - 0.2:
        seg = float(min(rng.uniform(1.0, 2.5), length / 2 - x))
        kind = rng.random()
        top = float(rng.uniform(0.6, 3.0))
        cx = x + seg / 2
        if kind < 0.15 and seg > 1.0:  # door opening: nothing but a lintel when tall enough
            if top > 2.3:
                parts.append(box_part((cx, 0, 2.2 + (top - 2.2) / 2), (seg, t, top - 2.2), refl))
        elif kind < 0.35 and top > 1.8 and seg > 1.0:  # window: sill wall + lintel
            parts.append(box_part((cx, 0, 0.45), (seg, t, 0.9), refl))
            parts.append(box_part((cx, 0, 1.6 + (top - 1.6) / 2), (seg, t, top - 1.6), refl))
            parts.append(box_part((x + 0.1, 0, 1.25), (0.2, t, 0.7), refl))
        else:
            parts.append(box_part((cx, 0, top / 2), (seg, t, top), refl))
        x += seg
    return parts, (length / 2, t / 2, 3.0)


def scaffold(rng: np.random.Generator, bays: int, lifts: int) -> Built:
    """Tube-and-board scaffolding: standards (thin tubes), ledgers, transoms, boards, braces."""
    bay, depth, lift = 2.5, 1.0, 2.0
    length = bay * bays
    g = M["galvanized"]
    parts: list[Part] = []
    xs = [-length / 2 + i * bay for i in range(bays + 1)]
    height = lift * lifts + 1.0
    for x in xs:
        for y in (-depth / 2, depth / 2):
            parts.append(cylinder_part(x, y, 0.0, height, 0.024, g))
            parts.append(box_part((x, y, 0.02), (0.15, 0.15, 0.04), M["timber"]))
    for k in range(1, lifts + 1):
        z = k * lift
        for y in (-depth / 2, depth / 2):
            parts.append(box_part((0, y, z), (length, 0.048, 0.048), g))
            parts.append(box_part((0, y, z + 1.0), (length, 0.048, 0.048), g))  # guard rail
        for x in xs:
            parts.append(box_part((x, 0, z), (0.048, depth, 0.048), g))
        for i in range(bays):
            if rng.random() < 0.8:
                parts.append(
                    box_part((xs[i] + bay / 2, 0, z + 0.05), (bay - 0.1, depth - 0.1, 0.05), M["timber"])
                )
    diag = math.atan2(lift, bay)
    for i in range(0, bays, 2):
        parts.append(
            box_part(
                (xs[i] + bay / 2, -depth / 2 - 0.05, lift / 2 + 0.1),
                (math.hypot(bay, lift), 0.048, 0.048),
                g,
                pitch=-diag,
            )
        )
    return parts, (length / 2 + 0.1, depth / 2 + 0.1, height)


def excavator(rng: np.random.Generator) -> Built:
    """A parked excavator: tracks, body, cab and a lowered arm."""
    refl = M["orange_plastic"] * 0.8
    return [
        box_part((0, 1.0, 0.4), (3.6, 0.6, 0.8), M["black"]),
        box_part((0, -1.0, 0.4), (3.6, 0.6, 0.8), M["black"]),
        box_part((-0.3, 0, 1.3), (2.8, 2.4, 1.0), refl),
        box_part((0.5, 0.6, 2.3), (1.0, 0.9, 1.0), refl),
        box_part((2.2, -0.3, 1.8), (2.5, 0.35, 0.35), refl, pitch=0.5),
        box_part((3.6, -0.3, 1.0), (0.35, 0.35, 1.6), refl, pitch=-0.2),
        box_part((3.8, -0.3, 0.3), (0.8, 0.9, 0.5), M["steel"]),
    ], (4.3, 1.3, 2.8)


# ---------------------------------------------------------------------------------------------
# office / lab
def desk(rng: np.random.Generator) -> Built:
    """A desk: top on two side panels with a modesty panel (hollow underneath)."""
    lx, ly = float(rng.choice([1.4, 1.6])), 0.8
    refl = M["wood"]
    return [
        box_part((0, 0, 0.72), (lx, ly, 0.03), refl),
        box_part((-lx / 2 + 0.02, 0, 0.355), (0.03, ly - 0.05, 0.71), M["metal"]),
        box_part((lx / 2 - 0.02, 0, 0.355), (0.03, ly - 0.05, 0.71), M["metal"]),
        box_part((0, ly / 2 - 0.05, 0.45), (lx - 0.1, 0.02, 0.5), M["metal"]),
        box_part((0.2, 0.2, 0.92), (0.55, 0.04, 0.35), M["black"]),  # monitor
    ], (lx / 2, ly / 2, 1.1)


def chair(rng: np.random.Generator) -> Built:
    """An office chair: five-star base (a disc), gas lift, seat and backrest."""
    return [
        cylinder_part(0, 0, 0.03, 0.08, 0.32, M["black"]),
        cylinder_part(0, 0, 0.08, 0.45, 0.03, M["metal"]),
        box_part((0, 0, 0.48), (0.48, 0.48, 0.07), M["fabric"]),
        box_part((-0.22, 0, 0.8), (0.05, 0.46, 0.5), M["fabric"]),
    ], (0.32, 0.32, 1.05)


def shelf(rng: np.random.Generator) -> Built:
    """An open shelving unit: two sides and several shelves, some items on them."""
    lx, ly, h = 0.9, 0.4, float(rng.choice([1.2, 1.8, 2.0]))
    parts = [
        box_part((-lx / 2, 0, h / 2), (0.02, ly, h), M["metal"]),
        box_part((lx / 2, 0, h / 2), (0.02, ly, h), M["metal"]),
    ]
    n = int(h / 0.4)
    for k in range(n + 1):
        z = 0.05 + k * (h - 0.1) / n
        parts.append(box_part((0, 0, z), (lx, ly, 0.02), M["metal"]))
        if k < n and rng.random() < 0.6:
            w = float(rng.uniform(0.2, 0.6))
            parts.append(
                box_part((float(rng.uniform(-0.2, 0.2)), 0, z + 0.13), (w, 0.3, 0.24), M["cardboard"])
            )
    return parts, (lx / 2 + 0.02, ly / 2, h)


def cabinet(rng: np.random.Generator) -> Built:
    """A closed cabinet or filing cabinet."""
    h = float(rng.choice([0.7, 1.2, 1.9]))
    return [box_part((0, 0, h / 2), (0.8, 0.5, h), M["metal"])], (0.4, 0.25, h)


def boxes(rng: np.random.Generator) -> Built:
    """A small stack of cardboard boxes."""
    parts: list[Part] = []
    z = 0.0
    for _ in range(int(rng.integers(1, 4))):
        sx, sy, sz = (float(v) for v in rng.uniform([0.3, 0.3, 0.2], [0.6, 0.5, 0.45]))
        parts.append(
            box_part((0, 0, z + sz / 2), (sx, sy, sz), M["cardboard"], yaw=float(rng.uniform(-0.3, 0.3)))
        )
        z += sz
    return parts, (0.4, 0.4, z)


def plant(rng: np.random.Generator) -> Built:
    """A potted plant: pot and a leafy crown (an inverted cone)."""
    h = float(rng.uniform(0.9, 1.6))
    return [
        cone_part(0, 0, 0.0, 0.4, 0.16, 0.2, M["black"]),
        cone_part(0, 0, 0.4, h, 0.08, 0.35, M["plant"]),
    ], (0.35, 0.35, h)


def partition(rng: np.random.Generator) -> Built:
    """A freestanding screen on two feet."""
    lx = float(rng.choice([1.2, 1.6]))
    h = float(rng.choice([1.2, 1.5]))
    return [
        box_part((0, 0, 0.05 + h / 2), (lx, 0.05, h), M["fabric"]),
        box_part((-lx / 2 + 0.1, 0, 0.02), (0.05, 0.5, 0.04), M["metal"]),
        box_part((lx / 2 - 0.1, 0, 0.02), (0.05, 0.5, 0.04), M["metal"]),
    ], (lx / 2, 0.25, h + 0.05)


def table(rng: np.random.Generator) -> Built:
    """A meeting table on four thin legs."""
    lx, ly = float(rng.uniform(1.6, 2.6)), 1.0
    parts = [box_part((0, 0, 0.73), (lx, ly, 0.04), M["wood"])]
    for sx in (-1, 1):
        for sy in (-1, 1):
            parts.append(
                cylinder_part(sx * (lx / 2 - 0.1), sy * (ly / 2 - 0.1), 0.0, 0.71, 0.025, M["metal"])
            )
    return parts, (lx / 2, ly / 2, 0.75)


def trolley(rng: np.random.Generator) -> Built:
    """A lab trolley: two shelves on four posts."""
    parts = [
        box_part((0, 0, 0.2), (0.8, 0.5, 0.02), M["metal"]),
        box_part((0, 0, 0.85), (0.8, 0.5, 0.02), M["metal"]),
        box_part((0.1, 0, 0.95), (0.4, 0.3, 0.18), M["black"]),
    ]
    for sx in (-1, 1):
        for sy in (-1, 1):
            parts.append(cylinder_part(sx * 0.38, sy * 0.23, 0.05, 0.9, 0.012, M["metal"]))
    return parts, (0.4, 0.25, 1.05)


def bench(rng: np.random.Generator) -> Built:
    """A lab bench with a shelf above (fixed furniture)."""
    lx = float(rng.uniform(2.0, 3.2))
    return [
        box_part((0, 0, 0.45), (lx, 0.75, 0.9), M["wood"]),
        box_part((0, 0.3, 1.45), (lx, 0.3, 0.02), M["metal"]),
        box_part((-lx / 2 + 0.05, 0.3, 1.2), (0.03, 0.3, 0.6), M["metal"]),
        box_part((lx / 2 - 0.05, 0.3, 1.2), (0.03, 0.3, 0.6), M["metal"]),
    ], (lx / 2, 0.4, 1.5)


_BUILDERS = {
    "container": container,
    "site_hut": site_hut,
    "cone": cone,
    "barrel": barrel,
    "pallet_stack": pallet_stack,
    "timber_stack": timber_stack,
    "pipe_stack": pipe_stack,
    "skip": skip_bin,
    "generator": generator,
    "toilet": toilet,
    "ladder": ladder,
    "fence_panel": fence_panel,
    "excavator": excavator,
    "desk": desk,
    "chair": chair,
    "shelf": shelf,
    "cabinet": cabinet,
    "boxes": boxes,
    "plant": plant,
    "partition": partition,
    "table": table,
    "trolley": trolley,
    "bench": bench,
}

# kinds that changes draw from, with weights
MOVABLE_SITE = {
    "cone": 3,
    "barrel": 3,
    "pallet_stack": 3,
    "timber_stack": 1,
    "pipe_stack": 1,
    "skip": 1,
    "generator": 1,
    "toilet": 1,
    "ladder": 2,
    "container": 1,
}
MOVABLE_OFFICE = {
    "chair": 4,
    "boxes": 3,
    "desk": 1,
    "shelf": 1,
    "cabinet": 1,
    "plant": 2,
    "partition": 2,
    "trolley": 2,
    "table": 1,
}


def build(kind: str, rng: np.random.Generator) -> Built:
    """Build an object of ``kind`` (a key of the library)."""
    return _BUILDERS[kind](rng)
