"""``build_map``: a clean static prior map from one session (streaming), with high-dynamic removal.

Each scan is transformed to the map frame with its pose, cropped by range and height around the
sensor, handed to the chosen high-dynamic removal method, and reduced into a voxel hash (one
centroid per voxel). Memory holds the voxel hash and the method's small state, never the scans.
The voxels the scans' rays crossed (the session's free space) are written beside the map.

Georeferenced poses: the build works in a local frame, the first pose's position rounded
(:func:`chamelion_cli.geometry.local_frame.choose_origin`; 0 when it is already local), and writes
the map in float64 and the free space with that origin. Scans whose pose is not finite or lies
farther than :data:`~chamelion_cli.geometry.local_frame.MAX_EXTENT` from the origin, and points
beyond :data:`~chamelion_cli.geometry.local_frame.MAX_SENSOR_RANGE` of their sensor, are skipped
and counted.
"""

from __future__ import annotations

import os
import time
from collections.abc import Callable, Iterable
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np

from chamelion_cli.errors import InputError, PoseError
from chamelion_cli.geometry.local_frame import MAX_SENSOR_RANGE, choose_origin, is_zero, within_extent
from chamelion_cli.geometry.voxels import KeyRangeError, packable_extent
from chamelion_cli.io.atomic import check_output, file_marker, read_head
from chamelion_cli.mapping.accumulator import UNLABELLED, VoxelAccumulator
from chamelion_cli.mapping.free_space import FreeSpaceBuilder, free_space_path, map_sha256, write_free_space
from chamelion_cli.mapping.removal import MapFrame, make_removal
from chamelion_cli.types import Scan

__all__ = ["BuildMapSummary", "CropOptions", "build_map", "frame_from_scan"]


@dataclass
class CropOptions:
    """Which points of a scan are mapped: range from the sensor and height relative to it (m)."""

    min_range: float = 0.0
    max_range: float | None = None
    min_height: float | None = None  # map-frame z minus sensor z
    max_height: float | None = None


@dataclass
class BuildMapSummary:
    """What a build did."""

    output: str
    objects_dir: str | None
    hd_removal: str
    voxel: float
    scans: int = 0
    points_in: int = 0  # valid points read
    points_mapped: int = 0  # after cropping, handed to the removal method
    points_removed: int = 0  # dropped as high-dynamic
    voxels: int = 0  # points in the output map
    dynamic_tracks: int = 0
    static_tracks: int = 0
    objects: int = 0
    labels_carried: bool = False
    free_space: str | None = None  # the free-space file written beside the map
    free_voxels: int = 0
    seconds: float = 0.0
    extra: dict[str, Any] = field(default_factory=dict)
    local_origin: list[float] = field(default_factory=lambda: [0.0, 0.0, 0.0])  # map frame
    scans_skipped: int = 0  # pose not finite, or far from the first one
    points_skipped_far: int = 0  # valid points beyond MAX_SENSOR_RANGE of their sensor

    @property
    def scans_per_second(self) -> float:
        """Throughput over the whole build (reading included)."""
        return self.scans / self.seconds if self.seconds > 0 else float("nan")

    def to_dict(self) -> dict[str, Any]:
        """Plain dict (for JSON)."""
        d = asdict(self)
        d["scans_per_second"] = self.scans_per_second
        return d

    def rows(self) -> list[tuple[str, str]]:
        """(name, value) rows for a summary table."""
        rows = [
            ("output", self.output),
            (
                "high-dynamic removal",
                self.hd_removal + (f" (ground: {self.extra['ground']})" if "ground" in self.extra else ""),
            ),
            ("voxel", f"{self.voxel:g} m"),
            ("scans used", f"{self.scans:,}"),
            *(
                [("scans skipped (pose not finite or far away)", f"{self.scans_skipped:,}")]
                if self.scans_skipped
                else []
            ),
            *(
                [("local origin (map frame)", ", ".join(f"{v:.0f}" for v in self.local_origin))]
                if any(self.local_origin)
                else []
            ),
            ("points in", f"{self.points_in:,}"),
            ("points mapped (after crop)", f"{self.points_mapped:,}"),
            *(
                [(f"points skipped (beyond {MAX_SENSOR_RANGE:g} m)", f"{self.points_skipped_far:,}")]
                if self.points_skipped_far
                else []
            ),
            ("points removed (high-dynamic)", f"{self.points_removed:,}"),
            ("map voxels (points out)", f"{self.voxels:,}"),
        ]
        if self.hd_removal == "tracking":
            rows.append(("tracks dynamic / static", f"{self.dynamic_tracks:,} / {self.static_tracks:,}"))
        if self.objects_dir is not None:
            rows.append(("objects in database", f"{self.objects:,} -> {self.objects_dir}"))
        if self.labels_carried:
            rows.append(("label field", "carried (majority per voxel)"))
        if self.free_space is not None:
            rows.append(("free space (voxels seen empty)", f"{self.free_voxels:,} -> {self.free_space}"))
        rows.append(("time", f"{self.seconds:.2f} s ({self.scans_per_second:.1f} scans/s)"))
        return rows


def frame_from_scan(scan: Scan, crop: CropOptions, carry_labels: bool = False) -> MapFrame:
    """The valid, cropped points of a posed scan in both frames."""
    if scan.pose is None:
        raise PoseError(
            f"scan {scan.index} (stamp {scan.stamp_ns}) has no pose; build-map needs one per scan"
        )
    pose = np.asarray(scan.pose, np.float64)
    valid = np.asarray(scan.valid, bool) if scan.valid is not None else np.ones(scan.num_points, bool)
    sensor = np.asarray(scan.points, np.float32)[valid]
    world = sensor.astype(np.float64) @ pose[:3, :3].T + pose[:3, 3]
    # a return beyond any sensor's range is a corrupt value: never mapped, whatever the crop
    max_range = MAX_SENSOR_RANGE if crop.max_range is None else min(crop.max_range, MAX_SENSOR_RANGE)
    r = np.linalg.norm(sensor.astype(np.float64), axis=1)
    keep = (r >= crop.min_range) & (r <= max_range)
    if crop.min_height is not None or crop.max_height is not None:
        h = world[:, 2] - pose[2, 3]
        if crop.min_height is not None:
            keep &= h >= crop.min_height
        if crop.max_height is not None:
            keep &= h <= crop.max_height
    labels = None
    if carry_labels:
        lab = scan.fields.get("label")
        if lab is None:
            raise InputError(f"--carry-labels: scan {scan.index} has no 'label' field")
        labels = np.asarray(lab).reshape(len(valid), -1)[:, 0][valid][keep].astype(np.int64)
    intensity = scan.fields.get("intensity")
    if intensity is not None:
        intensity = np.asarray(intensity, np.float32).reshape(len(valid), -1)[:, 0][valid][keep]
    return MapFrame(scan.index, int(scan.stamp_ns), pose, sensor[keep], world[keep], labels, intensity)


def _pcd_header(head: bytes) -> bool:
    """Whether ``head`` starts like a PCD file: comment lines, then VERSION or FIELDS."""
    for line in head.splitlines():
        words = line.split()
        if words and not words[0].startswith(b"#"):
            return words[0] in (b"VERSION", b"FIELDS")
    return False


# What build-map --force may replace: a PCD map and the free space beside it (an .npz archive).
_MAP_MARKER = file_marker("a PCD map", "no PCD header", lambda p: _pcd_header(read_head(p, 1024)))
_FREE_MARKER = file_marker(
    "a free-space file", "not an .npz archive", lambda p: read_head(p, 4) == b"PK\x03\x04"
)


def _local_scan(scan: Scan, origin: np.ndarray) -> Scan | None:
    """``scan`` with its pose moved into the build's local frame (minus ``origin``); None when its
    pose is not finite or puts the sensor farther than MAX_EXTENT from the origin."""
    pose = np.asarray(scan.pose, dtype=np.float64)
    if not (np.isfinite(pose).all() and within_extent(pose[:3, 3], origin)[0]):
        return None
    if is_zero(origin):
        return scan
    local = pose.copy()
    local[:3, 3] -= origin
    return replace(scan, pose=local)


def _far_points(scan: Scan) -> int:
    """Valid points of ``scan`` farther than MAX_SENSOR_RANGE from its sensor."""
    pts = np.asarray(scan.points, np.float32)
    if scan.valid is not None:
        pts = pts[np.asarray(scan.valid, bool)]
    return int(np.count_nonzero(np.linalg.norm(pts.astype(np.float64), axis=1) > MAX_SENSOR_RANGE))


def _check_outputs(output: Path, objects_dir: Path | None, force: bool, inputs: list) -> None:
    if output.is_dir():
        raise InputError(f"output {output} is a directory")
    check_output(output, force=force, marker=_MAP_MARKER, inputs=inputs)
    check_output(free_space_path(output), force=force, marker=_FREE_MARKER, inputs=inputs)
    if not output.parent.exists():
        raise InputError(f"output folder {output.parent} does not exist")
    if objects_dir is not None:
        from chamelion_cli.mapping.object_db import OBJECT_DB_MARKER

        if objects_dir.exists() and not objects_dir.is_dir():
            raise InputError(f"objects directory {objects_dir} exists and is not a directory")
        if objects_dir.is_dir():
            if not os.access(objects_dir, os.R_OK | os.W_OK | os.X_OK):
                raise InputError(f"objects directory {objects_dir} is not readable and writable")
            check_output(objects_dir, force=force, marker=OBJECT_DB_MARKER, inputs=inputs, empty_ok=True)
        parent = objects_dir.parent
        while not parent.exists():
            parent = parent.parent
        if not os.access(parent, os.W_OK | os.X_OK):
            raise InputError(f"cannot create objects directory {objects_dir}: {parent} is not writable")


def _tracking_config(
    config: object | None, crop: CropOptions, objects: bool, object_min_points: int, object_max_side: float
) -> object:
    """The tracking removal's settings for this build: what the crop and ``objects_dir`` imply."""
    from dataclasses import replace

    from chamelion_cli.mapping.tracking import TrackingConfig

    if config is None:
        config = TrackingConfig()
    if not isinstance(config, TrackingConfig):
        return config  # make_removal says what is wrong with it
    if config.probe.empty_is_free is None and crop.max_range is not None:
        # The see-through test counts a direction with no return as seen free; cropped-off far
        # returns would look like that.
        config = replace(config, probe=replace(config.probe, empty_is_free=False))
    if objects:
        found = replace(config.objects, collect=True, min_points=object_min_points, max_side=object_max_side)
        config = replace(config, objects=found)
    return config


def build_map(
    session: str | os.PathLike | Iterable[Scan],
    output: str | os.PathLike,
    voxel: float = 0.1,
    hd_removal: str = "tracking",
    objects_dir: str | os.PathLike | None = None,
    *,
    crop: CropOptions | None = None,
    carry_labels: bool = False,
    topic: str | None = None,
    poses: str | os.PathLike | None = None,
    pose_topic: str | None = None,
    map_frame: str = "map",
    force: bool = False,
    removal_config: object | None = None,
    object_min_points: int = 1000,
    object_max_side: float = 2.0,
    compressed: bool = False,
    progress: Callable[[int], None] | None = None,
    source: str | None = None,
    free_voxel: float = 0.5,
    inputs: Iterable[str | os.PathLike | None] = (),
) -> BuildMapSummary:
    """Build ``output`` (binary PCD: x y z, ``observations``, and ``label`` with ``carry_labels``).

    ``session`` is a session path (read with :func:`chamelion_cli.io.session.open_session`, poses
    required) or any iterable of posed :class:`Scan`. ``hd_removal`` names a registered method
    (``tracking``, ``dufomap``, ``none``); ``removal_config`` is its settings, an instance of its
    ``config_type`` (:class:`~chamelion_cli.mapping.tracking.TrackingConfig` for ``tracking``;
    None: its defaults). With ``objects_dir`` the static tracked objects are written there
    (``docs/object-db.md``), with ``object_min_points`` and ``object_max_side``; that needs
    ``tracking``. ``progress`` is called with the number of scans done; ``source`` names the
    session in the object database's index when ``session`` is not a path. ``free_voxel`` > 0 also
    writes the session's free space at that voxel size beside the map (``prior.free.npz`` for
    ``prior.pcd``, :mod:`chamelion_cli.mapping.free_space`), which ``detect`` gates with; 0 writes
    none (and removes a stale one under ``force``). ``inputs``: paths the caller read the scans
    from (a session path and ``poses`` count by themselves); ``force`` never replaces one of them
    nor anything but a previous map, free space and object database
    (:func:`~chamelion_cli.io.atomic.check_output`).
    """
    t0 = time.perf_counter()
    if not voxel > 0:
        raise InputError(f"voxel size must be positive, got {voxel}")
    if not (free_voxel >= 0 and np.isfinite(free_voxel)):
        raise InputError(f"free-space voxel must be >= 0 (0: none), got {free_voxel}")
    output = Path(output)
    objects_path = None if objects_dir is None else Path(objects_dir)
    read = [*inputs, *((session, poses) if isinstance(session, (str, os.PathLike)) else ())]
    _check_outputs(output, objects_path, force, read)
    free_out = free_space_path(output)
    free = FreeSpaceBuilder(free_voxel) if free_voxel > 0 else None
    crop = crop or CropOptions()

    if isinstance(session, (str, os.PathLike)):
        from chamelion_cli.io.session import open_session

        scans: Iterable[Scan] = open_session(
            session, topic=topic, poses=poses, pose_topic=pose_topic, map_frame=map_frame, require_poses=True
        )
        source = str(session)
    else:
        scans = session
        source = source or "<scans>"

    acc = VoxelAccumulator(voxel)
    if objects_path is not None:
        from chamelion_cli.mapping.removal import REMOVAL_METHODS, _load_builtin

        _load_builtin()
        cls = REMOVAL_METHODS.get(hd_removal)
        if cls is None or not cls.makes_objects:
            raise InputError(f"--objects needs a method that tracks objects (tracking), not {hd_removal!r}")
    config = removal_config
    if hd_removal == "tracking":
        config = _tracking_config(config, crop, objects_path is not None, object_min_points, object_max_side)
    try:
        method = make_removal(hd_removal, acc, config)
    except (ValueError, TypeError) as exc:
        raise InputError(str(exc)) from None

    summary = BuildMapSummary(
        str(output), None if objects_path is None else str(objects_path), hd_removal, voxel
    )
    origin: np.ndarray | None = None  # of the local frame, set by the first usable pose
    for scan in scans:
        if scan.pose is not None:
            if origin is None and np.isfinite(scan.pose).all():
                origin = choose_origin(np.asarray(scan.pose, dtype=np.float64)[:3, 3])
            local = None if origin is None else _local_scan(scan, origin)
            if local is None:
                summary.scans_skipped += 1
                continue
            scan = local
        frame = frame_from_scan(scan, crop, carry_labels)
        summary.points_skipped_far += _far_points(scan)
        summary.scans += 1
        summary.points_in += int(np.count_nonzero(scan.valid)) if scan.valid is not None else scan.num_points
        summary.points_mapped += len(frame.points_map)
        try:
            method.add(frame)
            if free is not None:
                free.add(frame.origin, frame.points_map)
        except KeyRangeError:
            reach = float(np.max(np.abs(frame.points_map))) if len(frame.points_map) else 0.0
            raise InputError(
                f"scan {scan.index}: its points lie {reach:,.0f} m from the map's local origin, beyond "
                f"what voxel keys of --voxel {voxel:g} m reach (±{packable_extent(voxel):,.0f} m): use a "
                "coarser --voxel or map a shorter stretch of the session"
            ) from None
        if progress is not None:
            progress(summary.scans)
    if summary.scans == 0 and summary.scans_skipped:
        raise PoseError(
            f"session {source}: every scan was skipped ({summary.scans_skipped}): their poses are not "
            "finite or lie more than 100 km from the first usable one"
        )
    if summary.scans == 0:
        raise InputError(f"session {source} has no scans")
    if summary.points_mapped == 0:
        raise InputError(
            f"session {source}: no points left to map after cropping ({summary.points_in:,} read)"
        )
    method.finish()

    ids = acc.alive_ids()
    points = acc.centroids_f32(ids)
    origin = np.zeros(3) if origin is None else origin
    summary.local_origin = [float(v) for v in origin]
    xyz = np.float32
    if not is_zero(origin):  # back in the map frame, in float64 (float32 would round to decimetres)
        points, xyz = points.astype(np.float64) + origin, np.float64
    fields: dict[str, np.ndarray] = {"observations": acc.observations(ids).astype(np.uint32)}
    if carry_labels:
        lab = acc.majority_labels(ids)
        lab = np.where(lab == UNLABELLED, 255, lab)
        fits = lab.size == 0 or (lab.min() >= 0 and lab.max() <= 255)
        fields["label"] = lab.astype(np.uint8 if fits else np.int32)
        summary.labels_carried = True
    from chamelion_cli.io.pcd import write_pcd

    objects = method.objects()
    if not is_zero(origin):
        for rec in objects:
            rec.base = np.asarray(rec.base, dtype=np.float64) + origin
    if objects_path is not None:
        from chamelion_cli.mapping.object_db import write_object_db

        meta = {
            "voxel": voxel,
            "frame_id": map_frame,
            "session": source,
            "min_points": object_min_points,
            "max_side": object_max_side,
        }
        write_object_db(objects_path, objects, meta=meta, force=force, inputs=read)
        summary.objects = len(objects)
    from chamelion_cli.testhooks import pause_point

    fs = free.result() if free is not None else None
    if fs is not None and not is_zero(origin):
        fs = replace(fs, origin=(float(origin[0]), float(origin[1]), float(origin[2])))
    # The map first, then the free space that names the map's bytes (or, without one, the old
    # file removed): a run cut short between the two leaves a free space naming the old map beside
    # the new map, which detect refuses instead of gating with it.
    pause_point("build-map:before-writes")
    write_pcd(output, points, fields, compressed=compressed, xyz_dtype=xyz)
    pause_point("build-map:between-writes")
    if fs is not None:
        write_free_space(free_out, fs, map_sha256(output))
        summary.free_space = str(free_out)
        summary.free_voxels = len(fs)
    else:
        free_out.unlink(missing_ok=True)
    pause_point("build-map:after-writes")

    st = method.stats
    summary.points_removed = st.points_removed
    summary.dynamic_tracks = st.dynamic_tracks
    summary.static_tracks = st.static_tracks
    summary.voxels = len(ids)
    summary.extra = dict(st.extra)
    summary.seconds = time.perf_counter() - t0
    return summary
