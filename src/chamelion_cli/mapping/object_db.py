"""The object database: static tracked objects with their per-scan snapshots o_j^k and their
accumulated points O^k, in the object frame. Format: ``docs/object-db.md``.

The object frame has the map's axes and its origin at the object's base: the x, y centre of the
bounding box of O^k and its lowest z. ``base`` is that origin in the map frame.
"""

from __future__ import annotations

import json
import os
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from chamelion_cli.errors import InputError
from chamelion_cli.io.atomic import atomic_dir, dir_marker

__all__ = [
    "FORMAT",
    "OBJECT_DB_MARKER",
    "VERSION",
    "ObjectDatabase",
    "ObjectRecord",
    "ObjectSnapshot",
    "load_object_db",
    "write_object_db",
]

FORMAT = "chamelion-object-db"
VERSION = 1
# What ``build-map --objects DIR --force`` may replace: a previous object database.
OBJECT_DB_MARKER = dir_marker("an object database", "index.json")


@dataclass
class ObjectSnapshot:
    """One scan's view o_j^k of an object, in the object frame."""

    scan_index: int
    stamp_ns: int
    points: np.ndarray  # (n, 3) float32
    sensor_position: np.ndarray  # (3,) sensor origin in the object frame
    sensor_rotation: np.ndarray  # (3, 3) sensor -> map rotation (object axes = map axes)
    intensity: np.ndarray | None = None  # (n,) float32
    labels: np.ndarray | None = None  # (n,) ground-truth labels, when carried

    @property
    def sensor_pose(self) -> np.ndarray:
        """Sensor -> object frame, 4x4."""
        pose = np.eye(4)
        pose[:3, :3] = self.sensor_rotation
        pose[:3, 3] = self.sensor_position
        return pose


@dataclass
class ObjectRecord:
    """One static object: O^k (all its snapshots together) and the snapshots, in the object frame."""

    object_id: int
    base: np.ndarray  # (3,) object origin in the map frame
    accumulated: np.ndarray  # (M, 3) float32
    snapshots: list[ObjectSnapshot] = field(default_factory=list)
    points_seen: int = 0  # points over every scan that saw it (snapshots may be thinned)
    track_id: int = -1

    @property
    def size(self) -> np.ndarray:
        """Sides of the bounding box of O^k (3,)."""
        if len(self.accumulated) == 0:
            return np.zeros(3)
        return self.accumulated.max(axis=0) - self.accumulated.min(axis=0)

    @property
    def views(self) -> list[np.ndarray]:
        """Sensor position per snapshot (object frame)."""
        return [s.sensor_position for s in self.snapshots]

    def in_map(self, points: np.ndarray) -> np.ndarray:
        """Object-frame points back in the map frame."""
        return np.asarray(points, np.float64) + self.base


def _npz_arrays(rec: ObjectRecord) -> dict[str, np.ndarray]:
    snaps = rec.snapshots
    counts = np.array([len(s.points) for s in snaps], np.int64)
    offsets = np.zeros(len(snaps) + 1, np.int64)
    offsets[1:] = np.cumsum(counts)
    out: dict[str, np.ndarray] = {
        "base": np.asarray(rec.base, np.float64),
        "size": rec.size.astype(np.float32),
        "accumulated": np.asarray(rec.accumulated, np.float32).reshape(-1, 3),
        "snapshot_offsets": offsets,
        "snapshot_points": (
            np.concatenate([s.points for s in snaps]).astype(np.float32)
            if snaps
            else np.zeros((0, 3), np.float32)
        ),
        "snapshot_scan": np.array([s.scan_index for s in snaps], np.int64),
        "snapshot_stamp_ns": np.array([s.stamp_ns for s in snaps], np.int64),
        "snapshot_sensor_position": np.array([s.sensor_position for s in snaps], np.float64).reshape(-1, 3),
        "snapshot_sensor_rotation": np.array([s.sensor_rotation for s in snaps], np.float64).reshape(
            -1, 3, 3
        ),
    }
    if snaps and all(s.intensity is not None for s in snaps):
        out["snapshot_intensity"] = np.concatenate([s.intensity for s in snaps]).astype(np.float32)
    if snaps and all(s.labels is not None for s in snaps):
        out["snapshot_labels"] = np.concatenate([s.labels for s in snaps]).astype(np.int64)
    return out


def write_object_db(
    directory: str | os.PathLike,
    objects: list[ObjectRecord],
    meta: dict | None = None,
    force: bool = False,
    inputs: Sequence[str | os.PathLike | None] = (),
) -> Path:
    """Write the database (``index.json`` + one ``object_NNNNN.npz`` each) atomically.

    Everything is written to a temporary folder beside ``directory`` and renamed into place, so a
    failed run leaves no half-written database. An existing ``directory`` is replaced only with
    ``force`` and only if it is empty or an object database, and never when it touches one of
    ``inputs`` (the paths the call reads; :func:`~chamelion_cli.io.atomic.check_output`).
    """
    final = Path(directory)
    if final.exists() and not final.is_dir():
        raise InputError(f"objects directory {final} exists and is not a directory")
    out = atomic_dir(final, marker=OBJECT_DB_MARKER, force=force, empty_ok=True, inputs=inputs)
    try:
        tmp = out.open()
    except OSError as exc:
        raise InputError(f"cannot create objects directory {final}: {exc.strerror or exc}") from None
    try:
        entries = []
        for rec in objects:
            name = f"object_{rec.object_id:05d}.npz"
            arrays = _npz_arrays(rec)
            np.savez_compressed(tmp / name, **arrays)  # type: ignore[arg-type]  # ** read as allow_pickle
            entries.append(
                {
                    "id": rec.object_id,
                    "file": name,
                    "track_id": rec.track_id,
                    "base": [round(float(v), 6) for v in rec.base],
                    "size": [round(float(v), 4) for v in arrays["size"]],
                    "num_accumulated": len(arrays["accumulated"]),
                    "points_seen": int(rec.points_seen),
                    "num_snapshots": len(rec.snapshots),
                    "first_scan": int(arrays["snapshot_scan"].min()) if rec.snapshots else -1,
                    "last_scan": int(arrays["snapshot_scan"].max()) if rec.snapshots else -1,
                    "has_intensity": "snapshot_intensity" in arrays,
                    "has_labels": "snapshot_labels" in arrays,
                }
            )
        index = {"format": FORMAT, "version": VERSION, **(meta or {}), "objects": entries}
        (tmp / "index.json").write_text(json.dumps(index, indent=1) + "\n")
        out.commit()
    except BaseException:
        out.discard()
        raise
    return final


class ObjectDatabase:
    """A database on disk: ``index`` (the parsed index.json) and lazy per-object loading."""

    def __init__(self, directory: str | os.PathLike) -> None:
        self.path = Path(directory)
        index_path = self.path / "index.json"
        if not self.path.is_dir():
            raise InputError(f"object database {self.path} is not a directory")
        try:
            self.index = json.loads(index_path.read_text())
        except FileNotFoundError:
            raise InputError(f"object database {self.path} has no index.json") from None
        except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
            raise InputError(f"object database index {index_path} is unreadable: {exc}") from None
        if not isinstance(self.index, dict) or self.index.get("format") != FORMAT:
            raise InputError(f"{index_path} is not a chamelion object database index")
        if int(self.index.get("version", 0)) > VERSION:
            raise InputError(
                f"{index_path} has format version {self.index.get('version')}; this reader knows {VERSION}"
            )
        self.entries: list[dict] = list(self.index.get("objects", []))

    def __len__(self) -> int:
        return len(self.entries)

    def __iter__(self):
        return (self.load(i) for i in range(len(self)))

    def __getitem__(self, i: int) -> ObjectRecord:
        return self.load(i)

    def load(self, i: int) -> ObjectRecord:
        """Read object ``i`` (position in the index)."""
        entry = self.entries[i]
        path = self.path / entry["file"]
        try:
            with np.load(path) as z:
                a = {k: z[k] for k in z.files}
        except (OSError, ValueError, KeyError) as exc:
            raise InputError(f"object file {path} is unreadable: {exc}") from None
        try:
            off = a["snapshot_offsets"]
            snaps = []
            for j in range(len(off) - 1):
                sl = slice(int(off[j]), int(off[j + 1]))
                snaps.append(
                    ObjectSnapshot(
                        scan_index=int(a["snapshot_scan"][j]),
                        stamp_ns=int(a["snapshot_stamp_ns"][j]),
                        points=a["snapshot_points"][sl],
                        sensor_position=a["snapshot_sensor_position"][j],
                        sensor_rotation=a["snapshot_sensor_rotation"][j],
                        intensity=a["snapshot_intensity"][sl] if "snapshot_intensity" in a else None,
                        labels=a["snapshot_labels"][sl] if "snapshot_labels" in a else None,
                    )
                )
            return ObjectRecord(
                object_id=int(entry["id"]),
                base=a["base"],
                accumulated=a["accumulated"],
                snapshots=snaps,
                points_seen=int(entry.get("points_seen", 0)),
                track_id=int(entry.get("track_id", -1)),
            )
        except (KeyError, IndexError, ValueError) as exc:
            raise InputError(f"object file {path} is malformed: {exc}") from None


def load_object_db(directory: str | os.PathLike) -> ObjectDatabase:
    """Open an object database written by ``chamelion build-map --objects``."""
    return ObjectDatabase(directory)
