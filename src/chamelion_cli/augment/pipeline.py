"""Augment a whole session: pick scans, segment their ground, compose samples, write the set.

:func:`augment_files` is what ``chamelion augment`` runs: it reads the session, its static prior
map and its object database (``chamelion build-map --objects``) and writes the training directory
whole or not at all; :func:`augment_session` does the same from data in memory. Nothing here reads
ground truth or a second session.
"""

from __future__ import annotations

import platform
import time
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np

from chamelion_cli.augment.compose import ComposeConfig, Sample, compose_sample
from chamelion_cli.augment.dataset import write_training_set
from chamelion_cli.augment.templates import ObjectTemplate, ground_elevation
from chamelion_cli.errors import InputError, PoseError
from chamelion_cli.geometry.neighbors import NearestNeighbors
from chamelion_cli.io.atomic import atomic_dir, check_output, dir_marker
from chamelion_cli.types import Scan

__all__ = [
    "TRAINING_SET_MARKER",
    "AugmentResult",
    "augment_files",
    "augment_session",
    "check_training_output",
    "choose_scans",
    "map_provenance",
    "templates_from_db",
]

# What ``augment --force`` may replace: a previous training set.
TRAINING_SET_MARKER = dir_marker("a chamelion training directory", "manifest.json")


@dataclass
class AugmentResult:
    """What a run produced (for the summary table); :func:`augment_files` also fills the input sizes."""

    manifest: dict[str, Any]
    seconds: float
    scans: int = 0  # posed scans in the session
    objects_usable: int = 0  # templates taken from the database
    objects_in_db: int = 0

    @property
    def counts(self) -> dict[str, int]:
        """Totals from the manifest."""
        return self.manifest["counts"]


def templates_from_db(
    db: Any,
    max_side: float = 5.0,
    max_height: float = 3.5,
    min_points: int = 50,
    map_points: np.ndarray | None = None,
    origin: np.ndarray | None = None,
) -> list[ObjectTemplate]:
    """Object templates from an :class:`~chamelion_cli.mapping.object_db.ObjectDatabase`.

    Objects larger than ``max_side`` (horizontal) or ``max_height``, or with fewer than
    ``min_points`` accumulated points, are left out: a wall fragment or a few stray returns make
    implausible pasted objects. With ``map_points`` (the session's prior map) each template gets
    its :func:`~chamelion_cli.augment.templates.ground_elevation`; without, all stand on the ground.
    ``origin``: where ``map_points`` are in a local frame, its origin in the map frame (the
    database's object bases are in the map frame).
    """
    shift = np.zeros(3) if origin is None else np.asarray(origin, np.float64)
    out = []
    for rec in db:
        acc = np.asarray(rec.accumulated, np.float32).reshape(-1, 3)
        if len(acc) < min_points:
            continue
        size = acc.max(axis=0) - acc.min(axis=0)
        if max(size[0], size[1]) > max_side or size[2] > max_height:
            continue
        snaps = [np.asarray(s.points, np.float32).reshape(-1, 3) for s in rec.snapshots]
        views: list[np.ndarray | None] = [np.asarray(s.sensor_position, np.float64) for s in rec.snapshots]
        tpl = ObjectTemplate(int(rec.object_id), acc, snaps, views, source=str(getattr(db, "path", "")))
        if map_points is not None:
            base = np.asarray(rec.base, np.float64) - shift
            tpl.elevation = ground_elevation(map_points, base, tpl.radius)
        out.append(tpl)
    return out


def choose_scans(num_scans: int, samples: int, rng: np.random.Generator) -> np.ndarray:
    """Scan index per sample: every scan used about equally often, in a seeded random order."""
    if num_scans <= 0:
        raise InputError("the session has no scans")
    reps = int(np.ceil(samples / num_scans))
    picks = np.concatenate([rng.permutation(num_scans) for _ in range(reps)])[:samples]
    return picks


def _usable_points(scan: Scan, max_range: float) -> np.ndarray:
    """A scan's valid points within ``max_range`` (sensor frame, float32): what augmentation uses."""
    pts = np.asarray(scan.points, np.float32)
    return pts[np.asarray(scan.valid, bool) & (np.linalg.norm(pts, axis=1) <= max_range)]


def map_provenance(
    scans: Sequence[Scan],
    map_index: NearestNeighbors,
    num_map_points: int,
    max_range: float = 50.0,
    radius: float = 0.2,
) -> tuple[np.ndarray, np.ndarray]:
    """The first and last scan (list position) that observed each map point; -1 where none did.

    A scan observes a map point when one of its points (map frame, within ``max_range``) has that
    map point as its nearest neighbour within ``radius``. Training uses the range to take a
    sample's own neighbourhood in time out of its map (``chamelion train --map-holdout``): in a
    real revisit the prior map was never built from the scan being checked.
    """
    first = np.full(num_map_points, -1, np.int32)
    last = np.full(num_map_points, -1, np.int32)
    for j, scan in enumerate(scans):
        if scan.pose is None:
            continue
        pose = np.asarray(scan.pose, np.float64)
        # float32 on purpose, not transform_points' float64: the shipped model's training sets were
        # written with this arithmetic, and float64 moves 0-5 points a session across ``radius``.
        world = _usable_points(scan, max_range) @ pose[:3, :3].T.astype(np.float32) + pose[:3, 3].astype(
            np.float32
        )
        _, idx = map_index.query(world, k=1, max_distance=radius)
        hit = np.unique(idx[idx < num_map_points])
        # Scans come in order, so the first write is the earliest scan and the latest write the last.
        unseen = hit[first[hit] < 0]
        first[unseen] = j
        last[hit] = j
    return first, last


def augment_session(
    scans: Sequence[Scan],
    map_points: np.ndarray,
    objects: list[ObjectTemplate],
    out_dir: Path,
    samples: int = 200,
    seed: int = 0,
    config: ComposeConfig | None = None,
    ground: Callable[[np.ndarray], np.ndarray] | None = None,
    max_range: float = 50.0,
    source: dict[str, Any] | None = None,
    progress: Callable[[int, int], None] | None = None,
    origin: np.ndarray | None = None,
) -> AugmentResult:
    """Compose ``samples`` training samples from ``scans`` and write them to ``out_dir``.

    ``scans``' poses and ``map_points`` are in one frame, the map frame minus ``origin`` (default 0;
    the manifest records it as ``local_origin``).

    ``ground`` maps a sensor-frame scan to a ground mask (default: TRAVEL from
    :mod:`chamelion_cli.geometry.ground`). Scan points beyond ``max_range`` or not finite are
    dropped before composing. The same inputs and seed give the same samples.
    """
    cfg = config or ComposeConfig()
    if not objects:
        raise InputError("the object database has no usable objects (need static objects with snapshots)")
    if not any(o.snapshots for o in objects):
        raise InputError("no object in the database has snapshots to paste into scans")
    if len(map_points) == 0:
        raise InputError("the prior map is empty")
    if samples <= 0:
        raise InputError("--samples must be positive")
    if ground is None:
        from chamelion_cli.geometry.ground import make_ground_segmenter

        ground = make_ground_segmenter("travel")
    t0 = time.perf_counter()
    rng = np.random.default_rng(seed)
    picks = choose_scans(len(scans), samples, rng)
    map_index = NearestNeighbors(map_points)
    ground_cache: dict[int, tuple[np.ndarray, np.ndarray, np.ndarray]] = {}
    out: list[Sample] = []
    for n, k in enumerate(picks):
        k = int(k)
        if k not in ground_cache:
            scan = scans[k]
            if scan.pose is None:
                raise PoseError(f"scan {scan.index} has no pose; augmentation needs posed scans")
            pts = _usable_points(scan, max_range)
            ground_cache[k] = (pts, np.asarray(scan.pose, np.float64), np.asarray(ground(pts), bool))
        pts, pose, gmask = ground_cache[k]
        # One child generator per sample: a sample does not depend on how many draws earlier ones took.
        child = np.random.default_rng([seed, n])
        out.append(
            compose_sample(
                pts, pose, gmask, map_index, objects, child, cfg, scan_index=k, map_points=map_points
            )
        )
        if progress is not None:
            progress(n + 1, len(picks))
    first, last = map_provenance(scans, map_index, len(map_points), max_range=max_range)
    meta = {
        "seed": int(seed),
        "source": source or {},
        "config": {**asdict(cfg), "max_range": max_range},
        "local_origin": [0.0, 0.0, 0.0] if origin is None else [float(v) for v in origin],
        "objects_available": len(objects),
        "created_with": {"python": platform.python_version()},
    }
    manifest = write_training_set(
        Path(out_dir), map_points, out, meta, map_fields={"first_scan": first, "last_scan": last}
    )
    return AugmentResult(manifest, time.perf_counter() - t0)


def check_training_output(output: Path, force: bool, inputs: Sequence[Path | None] = ()) -> None:
    """Refuse an ``output`` that is not ours to write: without ``force`` any non-empty directory
    (:class:`OutputExistsError`), and whatever ``force`` anything but a previous training set, or
    a path touching one of ``inputs`` (:func:`~chamelion_cli.io.atomic.check_output`)."""
    check_output(output, force=force, marker=TRAINING_SET_MARKER, inputs=inputs, empty_ok=True)


def augment_files(
    session: Path,
    map_path: Path,
    objects: Path,
    output: Path,
    config: ComposeConfig,
    samples: int = 200,
    seed: int = 0,
    topic: str | None = None,
    poses: Path | None = None,
    ground: str = "travel",
    force: bool = False,
    progress: Callable[[int, int], None] | None = None,
) -> AugmentResult:
    """Compose ``samples`` samples from the session at ``session`` and write them to ``output``.

    ``map_path`` is the session's prior map (PCD), ``objects`` its object database; ``topic`` and
    ``poses`` choose the cloud topic and pose file as in :func:`~chamelion_cli.io.session.open_session`;
    ``ground`` names the ground segmentation used for placement. The output is checked before any
    input is read (:func:`check_training_output`) and written through
    :func:`~chamelion_cli.io.atomic.atomic_dir`: an existing set is replaced (with ``force``) only
    once the new one is complete. ``progress(done, total)`` is called after each sample.
    """
    from chamelion_cli.geometry.ground import make_ground_segmenter
    from chamelion_cli.io.pcd import read_pcd
    from chamelion_cli.io.session import open_session
    from chamelion_cli.mapping.object_db import load_object_db

    output = Path(output)
    read = [session, map_path, objects, poses]
    check_training_output(output, force, read)
    map_points, origin = _local_map(read_pcd(map_path, points_dtype=np.float64).points)
    db = load_object_db(objects)
    templates = templates_from_db(db, map_points=map_points, origin=origin)
    kwargs: dict[str, Any] = {}
    if topic is not None:
        kwargs["topic"] = topic
    if poses is not None:
        kwargs["poses"] = poses
    scans = [_local_pose(s, origin) for s in open_session(session, **kwargs) if s.pose is not None]
    if not scans:
        raise InputError(f"{session}: no scan has a pose")
    segmenter = make_ground_segmenter(ground)
    source = {
        "session": str(session),
        "map": str(map_path),
        "objects": str(objects),
        "scans": len(scans),
        "ground": ground,
    }
    with atomic_dir(output, marker=TRAINING_SET_MARKER, force=force, empty_ok=True, inputs=read) as tmp:
        result = augment_session(
            scans,
            map_points,
            templates,
            tmp,
            samples=samples,
            seed=seed,
            config=config,
            ground=segmenter,
            source=source,
            progress=progress,
            origin=origin,
        )
    result.scans = len(scans)
    result.objects_usable = len(templates)
    result.objects_in_db = len(db)
    return result


def _local_map(points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """A prior map (float64, map frame) in augmentation's local frame: its finite points within
    :data:`~chamelion_cli.geometry.local_frame.MAX_EXTENT` of the origin, minus the origin, as
    float32 (the nearest-neighbour search, the placement and the set written are float32, which
    spaces georeferenced coordinates half a metre apart), and the origin (0 for a local map, whose
    points stay the float32 numbers they were)."""
    from chamelion_cli.geometry.local_frame import choose_origin, within_extent

    origin = choose_origin(points)
    keep = points[within_extent(points, origin)]
    return (keep - origin).astype(np.float32), origin


def _local_pose(scan: Scan, origin: np.ndarray) -> Scan:
    """``scan`` with its pose moved into the local frame of ``origin`` (the subtraction in float64)."""
    from dataclasses import replace

    from chamelion_cli.geometry.local_frame import is_zero

    if is_zero(origin):
        return scan
    pose = np.array(scan.pose, dtype=np.float64)
    pose[:3, 3] -= origin
    return replace(scan, pose=pose)
