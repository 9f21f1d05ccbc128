"""The training-sample format written by ``chamelion augment`` and read by ``chamelion train``.

A training directory holds::

    manifest.json        format, seed, configuration, source session, counts, one entry per sample,
                         local_origin: the set's frame is the map frame minus this (0 unless the
                         map is georeferenced: float32 could not hold its coordinates)
    map.npz              points (M, 3) float32: the session's prior map (set's frame), label 0;
                         optional first_scan, last_scan (M,) int32: the first and last scan (by
                         position in the session) that observed each map point, -1 for none
                         (``chamelion train --map-holdout`` needs them; older sets lack them)
    shards/000000.npz    up to ``SHARD_SIZE`` samples each, arrays concatenated with offsets:
                           scan_points  (sum N, 3) float32  sensor frame
                           scan_labels  (sum N,)   uint8    0 static, 1 PC, 255 ignored
                           scan_offsets (S + 1,)   int64
                           poses        (S, 4, 4)  float64  sensor -> set's frame
                           nc_points    (sum K, 3) float32  set's frame, label 2
                           nc_offsets   (S + 1,)   int64

The map of sample ``s`` is ``map.npz`` plus its ``nc_points`` (label 2); the map is stored once per
session because every sample shares it. Samples are ``(shard, slot)`` pairs listed in the manifest.
Every file is written to a temporary name in its directory and renamed into place.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from chamelion_cli.augment.compose import Sample
from chamelion_cli.errors import InputError
from chamelion_cli.io.atomic import atomic_path, atomic_write_text

__all__ = ["FORMAT", "SHARD_SIZE", "StoredSample", "TrainingSet", "write_npz_atomic", "write_training_set"]

FORMAT = "chamelion-train/1"
SHARD_SIZE = 32


def write_npz_atomic(path: Path, **arrays: np.ndarray) -> None:
    """``np.savez`` to a temporary file beside ``path``, then rename it into place."""
    with atomic_path(path, suffix=".npz") as tmp, tmp.open("wb") as fh:
        np.savez(fh, **arrays)  # type: ignore[arg-type]  # numpy's stub matches ** to allow_pickle


def _write_shard(path: Path, samples: list[Sample]) -> None:
    scan_off = np.cumsum([0] + [len(s.scan_points) for s in samples]).astype(np.int64)
    nc_off = np.cumsum([0] + [len(s.nc_points) for s in samples]).astype(np.int64)
    write_npz_atomic(
        path,
        scan_points=np.concatenate([s.scan_points for s in samples]).astype(np.float32),
        scan_labels=np.concatenate([s.scan_labels for s in samples]).astype(np.uint8),
        scan_offsets=scan_off,
        poses=np.stack([s.pose for s in samples]).astype(np.float64),
        nc_points=np.concatenate([s.nc_points.reshape(-1, 3) for s in samples]).astype(np.float32),
        nc_offsets=nc_off,
    )


def write_training_set(
    out_dir: Path,
    map_points: np.ndarray,
    samples: list[Sample],
    meta: dict[str, Any],
    map_fields: dict[str, np.ndarray] | None = None,
) -> dict[str, Any]:
    """Write ``samples`` and the shared map under ``out_dir``; returns the manifest written.

    ``meta`` (seed, source, configuration) is stored in the manifest as given. ``map_fields`` are
    per-map-point arrays stored beside the points in ``map.npz`` (``first_scan``, ``last_scan``).
    The manifest is written last, so a directory without one is an interrupted run.
    """
    out_dir = Path(out_dir)
    (out_dir / "shards").mkdir(parents=True, exist_ok=True)
    extra = {}
    for name, arr in (map_fields or {}).items():
        arr = np.asarray(arr)
        if len(arr) != len(map_points):
            raise ValueError(f"map field {name!r} has {len(arr)} rows, the map {len(map_points)}")
        extra[name] = arr
    write_npz_atomic(out_dir / "map.npz", points=np.asarray(map_points, dtype=np.float32), **extra)
    entries = []
    for first in range(0, len(samples), SHARD_SIZE):
        chunk = samples[first : first + SHARD_SIZE]
        name = f"shards/{first // SHARD_SIZE:06d}.npz"
        _write_shard(out_dir / name, chunk)
        for slot, s in enumerate(chunk):
            entries.append(
                {
                    "shard": name,
                    "slot": slot,
                    "scan_index": int(s.scan_index),
                    "scan_points": len(s.scan_points),
                    "pc_points": int((s.scan_labels == 1).sum()),
                    "nc_points": len(s.nc_points),
                    "objects": [
                        {
                            "id": int(p.object_id),
                            "kind": p.kind,
                            "xyz": [round(float(v), 3) for v in p.position],
                            "yaw": round(p.yaw, 4),
                            "points": p.num_points,
                        }
                        for p in s.placements
                    ],
                }
            )
    counts = {
        "samples": len(samples),
        "pc_objects": sum(1 for s in samples for p in s.placements if p.kind == "pc"),
        "nc_objects": sum(1 for s in samples for p in s.placements if p.kind == "nc"),
        "pc_points": int(sum((s.scan_labels == 1).sum() for s in samples)),
        "nc_points": int(sum(len(s.nc_points) for s in samples)),
        "scan_points": int(sum(len(s.scan_points) for s in samples)),
        "map_points": len(map_points),
    }
    manifest = {"format": FORMAT, **meta, "counts": counts, "samples": entries}
    atomic_write_text(out_dir / "manifest.json", json.dumps(manifest, indent=1) + "\n")
    return manifest


@dataclass
class StoredSample:
    """One sample read back: scan (sensor frame), labels, pose, and the added NC points."""

    scan_points: np.ndarray
    scan_labels: np.ndarray
    pose: np.ndarray
    nc_points: np.ndarray
    source: str
    index: int
    scan_index: int = -1  # the scan's position in its session (-1: unknown)


class TrainingSet:
    """Read access to one training directory (see the module docstring)."""

    def __init__(self, root: Path) -> None:
        self.root = Path(root)
        mpath = self.root / "manifest.json"
        if not mpath.is_file():
            raise InputError(
                f"{self.root}: not a training directory (no manifest.json; run `chamelion augment`)"
            )
        try:
            self.manifest = json.loads(mpath.read_text())
        except (OSError, json.JSONDecodeError) as exc:
            raise InputError(f"{mpath}: unreadable manifest ({exc})") from exc
        if self.manifest.get("format") != FORMAT:
            raise InputError(f"{mpath}: format {self.manifest.get('format')!r}, expected {FORMAT!r}")
        self.entries = self.manifest["samples"]
        self._map: np.ndarray | None = None
        self._map_span: tuple[np.ndarray, np.ndarray] | None = None
        self._shards: dict[str, dict[str, np.ndarray]] = {}

    def __len__(self) -> int:
        return len(self.entries)

    def _load_map(self) -> None:
        path = self.root / "map.npz"
        try:
            with np.load(path) as z:
                points = z["points"].astype(np.float32)
                span = None
                if "first_scan" in z.files and "last_scan" in z.files:
                    span = (z["first_scan"].astype(np.int32), z["last_scan"].astype(np.int32))
        except (OSError, KeyError, ValueError) as exc:
            raise InputError(f"{path}: unreadable ({exc})") from exc
        if span is not None and not len(span[0]) == len(span[1]) == len(points):
            raise InputError(f"{path}: first_scan/last_scan do not match the points")
        self._map, self._map_span = points, span

    @property
    def map_points(self) -> np.ndarray:
        """The shared prior map (M, 3) float32, loaded once."""
        if self._map is None:
            self._load_map()
        return self._map  # type: ignore[return-value]

    @property
    def map_span(self) -> tuple[np.ndarray, np.ndarray] | None:
        """Per map point, the first and last observing scan (``None`` for sets written before them)."""
        if self._map is None:
            self._load_map()
        return self._map_span

    def _shard(self, name: str) -> dict[str, np.ndarray]:
        if name not in self._shards:
            try:
                with np.load(self.root / name) as z:
                    self._shards[name] = {k: z[k] for k in z.files}
            except (OSError, KeyError, ValueError) as exc:
                raise InputError(f"{self.root / name}: unreadable shard ({exc})") from exc
        return self._shards[name]

    def __getitem__(self, i: int) -> StoredSample:
        e = self.entries[i]
        sh = self._shard(e["shard"])
        k = int(e["slot"])
        a, b = sh["scan_offsets"][k], sh["scan_offsets"][k + 1]
        c, d = sh["nc_offsets"][k], sh["nc_offsets"][k + 1]
        return StoredSample(
            sh["scan_points"][a:b],
            sh["scan_labels"][a:b],
            sh["poses"][k],
            sh["nc_points"][c:d],
            str(self.root),
            i,
            int(e.get("scan_index", -1)),
        )
