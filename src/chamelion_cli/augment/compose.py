"""Compose one pseudo multi-session training sample from a single session (the paper's Sec. III-A).

Given one scan of a session (sensor frame + pose), the session's static prior map and its object
database, a sample is:

- the scan with single-frame snapshots o_j^k of some objects pasted in: positive changes (label 1);
  pasted points hidden behind nearer structure are dropped, scan points the object would hide are
  removed (:mod:`chamelion_cli.augment.occlusion`);
- the map with the accumulated shapes O^k of *other* objects added: negative changes (label 2);
  the scan, taken without them, shows the space where they stand as empty.

Objects are placed on ground points of the scan or, for a share of them, of the prior map's floor
(``ComposeConfig.map_ground_share``), raised by their ``elevation``, with a random yaw (a snapshot
is turned so the side its sensor saw faces the new sensor, then jittered), never overlapping
existing structure (map or scan) or another inserted object. Scan points with no map point near
them are things the map builder removed as moving; they get 255 (ignored by training) rather than
a wrong "static".
All randomness comes from the ``numpy.random.Generator`` passed in, so a seed reproduces a sample.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from chamelion_cli.augment.occlusion import OcclusionConfig, beam_spacing_deg, paste_with_occlusion
from chamelion_cli.augment.templates import ObjectTemplate
from chamelion_cli.geometry.neighbors import NearestNeighbors
from chamelion_cli.geometry.transforms import invert, transform_points

__all__ = ["IGNORE", "ComposeConfig", "Placement", "Sample", "compose_sample", "yaw_matrix"]

IGNORE = 255  # label for scan points training must not judge (see the module docstring)


@dataclass(frozen=True)
class ComposeConfig:
    """How many objects go in, where, and how strictly collisions are refused."""

    pc_per_sample: tuple[int, int] = (2, 5)  # inclusive range of snapshots pasted into the scan
    nc_per_sample: tuple[int, int] = (2, 5)  # inclusive range of objects added to the map
    # Metres from the sensor (horizontal) of a placement's base. Real changes stand nearer too (a
    # shelf 2.5 m from the aisle the robot drives down), but a model trained with 1.5 m scored
    # below the shipped one on the tuning seeds (docs/benchmarks.md, "Free space of the mapping
    # session"), so 3 m stays the default.
    min_range: float = 3.0
    max_range: float = 20.0
    sensor_clearance: float = 0.5  # metres between the sensor and an inserted object's footprint
    clearance: float = 0.3  # metres between an inserted object and structure or other objects
    base_skip: float = 0.35  # object points this low above the base are not collision-tested (ground)
    min_visible_points: int = 15  # a pasted snapshot that leaves fewer visible points is refused
    min_snapshot_points: int = 20
    yaw_jitter_deg: float = 25.0
    unmapped_distance: float = 0.3  # scan points farther than this from the map are labelled IGNORE
    tries_per_object: int = 12
    # Share of placements drawn from the prior map's floor rather than the scan's ground points.
    # A scan has ground only where its beams reach the floor: a 16-beam sensor 1.7 m up sees none
    # within ~6 m, so scan-ground placement never puts an object where the sensor sees only its
    # upper part, and a model trained that way called near gone objects "still here". The map's
    # floor covers those places (drawn uniformly in distance). 0: scan ground only (the paper's choice).
    map_ground_share: float = 0.5
    map_ground_slope: float = 0.05  # a map floor point may differ in height from the nearest scan
    # ground point by 0.1 m + this x their horizontal distance (slopes, not steps, pass)
    occlusion: OcclusionConfig = field(default_factory=OcclusionConfig)


@dataclass
class Placement:
    """One inserted object: which, where, and how many points it contributed."""

    object_id: int
    kind: str  # "pc" (pasted into the scan) or "nc" (added to the map)
    position: np.ndarray  # (3,) base point in the map frame
    yaw: float
    num_points: int


@dataclass
class Sample:
    """One training sample; see :mod:`chamelion_cli.augment.dataset` for the file format."""

    scan_points: np.ndarray  # (N, 3) float32, sensor frame
    scan_labels: np.ndarray  # (N,) uint8: 0 static, 1 pasted (PC), 255 ignored
    pose: np.ndarray  # (4, 4) float64 sensor -> map
    nc_points: np.ndarray  # (K, 3) float32, map frame: points added to the map (label 2)
    placements: list[Placement]
    scan_index: int = -1


def yaw_matrix(yaw: float) -> np.ndarray:
    """3x3 rotation about +z."""
    c, s = np.cos(yaw), np.sin(yaw)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def _place(points: np.ndarray, yaw: float, base: np.ndarray) -> np.ndarray:
    return np.asarray(points, dtype=np.float64) @ yaw_matrix(yaw).T + base


def _subsample(points: np.ndarray, n: int, rng: np.random.Generator) -> np.ndarray:
    if len(points) <= n:
        return points
    return points[rng.choice(len(points), n, replace=False)]


class _Collider:
    """Refuses placements that touch existing structure or earlier inserted objects."""

    def __init__(self, structure: list[NearestNeighbors], cfg: ComposeConfig) -> None:
        self.structure = structure
        self.cfg = cfg
        self.discs: list[tuple[np.ndarray, float]] = []  # (xy centre, radius) of inserted objects

    def free(self, obj: ObjectTemplate, placed_test: np.ndarray, base: np.ndarray) -> bool:
        r = obj.radius
        for centre, radius in self.discs:
            if np.hypot(*(base[:2] - centre)) < r + radius + self.cfg.clearance:
                return False
        if len(placed_test) == 0:
            return True
        for nn in self.structure:
            d, _ = nn.query(placed_test, k=1, max_distance=self.cfg.clearance)
            if np.isfinite(d).any():
                return False
        return True

    def add(self, obj: ObjectTemplate, base: np.ndarray) -> None:
        self.discs.append((base[:2].copy(), obj.radius))


def _map_floor(
    map_points: np.ndarray, scan_ground: np.ndarray, sensor_pos: np.ndarray, cfg: ComposeConfig
) -> tuple[np.ndarray, np.ndarray]:
    """Map points in the placement range at the height of the scan's ground nearby (map frame),
    with draw weights that make the placement distance uniform (a uniform draw over the floor
    would put 19 in 20 objects beyond the blind zone it is meant to reach)."""
    if cfg.map_ground_share <= 0 or len(scan_ground) == 0:
        return np.zeros((0, 3)), np.zeros(0)
    m = np.asarray(map_points, dtype=np.float64)
    horiz = np.hypot(m[:, 0] - sensor_pos[0], m[:, 1] - sensor_pos[1])
    keep = (horiz >= cfg.min_range) & (horiz <= cfg.max_range)
    m, horiz = m[keep], horiz[keep]
    if len(m) == 0:
        return m, np.zeros(0)
    d, i = NearestNeighbors(scan_ground[:, :2]).query(m[:, :2], k=1)
    ok = np.abs(m[:, 2] - scan_ground[i, 2]) <= 0.1 + cfg.map_ground_slope * d
    w = 1.0 / np.maximum(horiz[ok], 1e-3)
    return m[ok], w / w.sum()


def compose_sample(
    scan_sensor: np.ndarray,
    pose: np.ndarray,
    ground_mask: np.ndarray,
    map_index: NearestNeighbors,
    objects: list[ObjectTemplate],
    rng: np.random.Generator,
    config: ComposeConfig | None = None,
    scan_index: int = -1,
    map_points: np.ndarray | None = None,
) -> Sample:
    """Compose one sample from a scan (sensor frame, finite points only), its pose and ground mask.

    ``map_index`` indexes the prior map (map frame). ``objects`` is the database; the sets pasted
    into the scan and added to the map are disjoint. Placements that cannot be found in
    ``tries_per_object`` attempts are skipped, so a crowded scan yields fewer objects.
    ``map_points`` (the prior map, map frame) enables placement on the map's floor
    (``ComposeConfig.map_ground_share``).
    """
    cfg = config or ComposeConfig()
    scan = np.asarray(scan_sensor, dtype=np.float64)
    pose = np.asarray(pose, dtype=np.float64)
    scan_map = transform_points(pose, scan)
    sensor_pos = pose[:3, 3]
    to_sensor = invert(pose)

    d_map, _ = map_index.query(scan_map, k=1, max_distance=cfg.unmapped_distance)
    labels = np.where(np.isfinite(d_map), 0, IGNORE).astype(np.uint8)

    # Candidate base points: scan ground in the allowed horizontal range.
    horiz = np.hypot(scan_map[:, 0] - sensor_pos[0], scan_map[:, 1] - sensor_pos[1])
    cand = np.flatnonzero(ground_mask & (horiz >= cfg.min_range) & (horiz <= cfg.max_range))
    floor, floor_w = (
        _map_floor(map_points, scan_map[cand], sensor_pos, cfg) if map_points is not None else (None, None)
    )
    usable = [o for o in objects if len(o.accumulated) > 0]
    placements: list[Placement] = []
    if len(cand) == 0 or not usable:
        return Sample(
            scan.astype(np.float32), labels, pose, np.zeros((0, 3), np.float32), placements, scan_index
        )

    n_pc = int(rng.integers(cfg.pc_per_sample[0], cfg.pc_per_sample[1] + 1))
    n_nc = int(rng.integers(cfg.nc_per_sample[0], cfg.nc_per_sample[1] + 1))
    order = rng.permutation(len(usable))
    pc_objs = [usable[i] for i in order[:n_pc] if usable[i].snapshots]
    nc_objs = [usable[i] for i in order[n_pc : n_pc + n_nc]]

    collider = _Collider([map_index, NearestNeighbors(scan_map)], cfg)
    spacing = beam_spacing_deg(scan)
    cur_pts, cur_lab = scan, labels
    # which placement each point came from (-1: the scan's own): a later paste may hide part of an
    # earlier one, and a placement's count must be what the sample finally holds
    cur_own = np.full(len(scan), -1, dtype=np.int32)
    nc_parts: list[np.ndarray] = []

    def draw_base(obj: ObjectTemplate) -> np.ndarray:
        if floor is not None and len(floor) and rng.random() < cfg.map_ground_share:
            ground_pt = floor[rng.choice(len(floor), p=floor_w)]
        else:
            ground_pt = scan_map[cand[rng.integers(len(cand))]]
        return ground_pt + np.array([0.0, 0.0, obj.elevation])

    def clear_of_sensor(obj: ObjectTemplate, base: np.ndarray) -> bool:
        # the robot stands where the sensor is: no object may enclose or touch it
        return bool(np.hypot(*(base[:2] - sensor_pos[:2])) >= obj.radius + cfg.sensor_clearance)

    def test_points(obj: ObjectTemplate) -> np.ndarray:
        pts = obj.accumulated[obj.accumulated[:, 2] > cfg.base_skip]
        return _subsample(pts, 256, rng)

    for obj in pc_objs:
        snaps = [j for j, s in enumerate(obj.snapshots) if len(s) >= cfg.min_snapshot_points]
        if not snaps:
            continue
        probe = test_points(obj)
        for _ in range(cfg.tries_per_object):
            base = draw_base(obj)
            if not clear_of_sensor(obj, base):
                continue
            j = snaps[int(rng.integers(len(snaps)))]
            view = obj.views[j] if j < len(obj.views) else None
            jitter = np.radians(rng.uniform(-cfg.yaw_jitter_deg, cfg.yaw_jitter_deg))
            if view is not None:
                # Turn the snapshot so the side its own sensor saw faces this sensor.
                to_new = np.arctan2(sensor_pos[1] - base[1], sensor_pos[0] - base[0])
                yaw = to_new - np.arctan2(view[1], view[0]) + jitter
            else:
                yaw = rng.uniform(-np.pi, np.pi)
            if not collider.free(obj, _place(probe, yaw, base), base):
                continue
            snap_map = _place(obj.snapshots[j], yaw, base)
            snap_sensor = transform_points(to_sensor, snap_map)
            # Earlier pasted objects occlude and are occluded like any other structure.
            visible, hidden = paste_with_occlusion(cur_pts, snap_sensor, cfg.occlusion, spacing)
            if visible.sum() < cfg.min_visible_points:
                continue
            cur_pts = np.concatenate([cur_pts[~hidden], snap_sensor[visible]])
            cur_lab = np.concatenate([cur_lab[~hidden], np.ones(int(visible.sum()), np.uint8)])
            cur_own = np.concatenate(
                [cur_own[~hidden], np.full(int(visible.sum()), len(placements), np.int32)]
            )
            collider.add(obj, base)
            placements.append(Placement(obj.object_id, "pc", base, float(yaw), int(visible.sum())))
            break

    for obj in nc_objs:
        probe = test_points(obj)
        for _ in range(cfg.tries_per_object):
            base = draw_base(obj)
            if not clear_of_sensor(obj, base):
                continue
            yaw = rng.uniform(-np.pi, np.pi)
            if not collider.free(obj, _place(probe, yaw, base), base):
                continue
            nc_parts.append(_place(obj.accumulated, yaw, base))
            collider.add(obj, base)
            placements.append(Placement(obj.object_id, "nc", base, float(yaw), len(obj.accumulated)))
            break

    held = np.bincount(cur_own[cur_own >= 0], minlength=len(placements))
    for i, pl in enumerate(placements):
        if pl.kind == "pc":
            pl.num_points = int(held[i])
    nc = np.concatenate(nc_parts) if nc_parts else np.zeros((0, 3))
    return Sample(
        cur_pts.astype(np.float32),
        cur_lab,
        pose,
        nc.astype(np.float32),
        placements,
        scan_index,
    )
