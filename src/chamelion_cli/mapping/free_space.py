"""The space the mapping session saw empty: voxels its rays crossed before their returns.

A prior map lists surfaces, not what was looked at. A point of a later scan that lies far from
every map point is new only if the first session could have seen something there: its rays must
have passed through that place. Where they never did (behind an object that has since gone, a
corner the route never faced, the edge of a narrow solid-state cone) nothing is known, and calling
such a point new is a guess. ``build-map`` writes this record beside the prior map
(``prior.free.npz`` for ``prior.pcd``); ``detect`` reads it and calls a scan point new only inside
it (``docs/benchmarks.md``, "Free space of the mapping session").

File format (``.npz``, numpy's zip of arrays), version 1:

- ``format``: the string ``chamelion-free-space``; ``version``: 1;
- ``voxel``: the voxel edge in metres (float64 scalar);
- ``keys``: sorted unique int64 voxel keys of the free voxels, as
  :func:`chamelion_cli.geometry.voxels.pack_keys` packs ``floor(xyz / voxel)`` (map frame);
- ``margin``: how far short of each return a ray stopped (metres); ``scans``: scans recorded;
- ``map_sha256``: the SHA-256 (hex) of the bytes of the map file it was written with;
- ``origin`` (only where not 0): float64 (3,), the map-frame point the keys count from: the keys
  pack ``floor((xyz - origin) / voxel)``, so a georeferenced map's free space stays packable.

A map and its free space are two files, written one after the other; a run cut short between the
two, or files copied apart, would pair a map with another map's free space. ``map_sha256`` ties
the pair: :func:`read_free_space` given the map refuses a file that names other bytes, or none (a
file from before the hash cannot be checked).
"""

from __future__ import annotations

import hashlib
import os
import struct
import zipfile
import zlib
from collections.abc import Iterable
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from chamelion_cli.errors import InputError
from chamelion_cli.geometry.local_frame import is_zero
from chamelion_cli.geometry.voxels import lookup_keys, pack_keys, packable, voxel_coords

if TYPE_CHECKING:
    from chamelion_cli.types import Scan

__all__ = [
    "FORMAT",
    "VERSION",
    "FreeSpace",
    "FreeSpaceBuilder",
    "check_map",
    "free_space_from_scans",
    "free_space_path",
    "map_sha256",
    "read_free_space",
    "update_free_space",
    "write_free_space",
]

_RAYS_PER_CHUNK = 4096
# Voxels one chunk of rays may cross (24 bytes each): fewer rays per chunk where each ray is long
# in voxels (a fine voxel), so a chunk never asks for more than about 100 MB.
_VOXELS_PER_CHUNK = 1 << 22
FORMAT = "chamelion-free-space"
VERSION = 1


@dataclass(frozen=True)
class FreeSpace:
    """Voxels (edge ``voxel`` m, map frame) that the mapping session's rays crossed."""

    voxel: float
    keys: np.ndarray  # (M,) sorted unique int64
    margin: float = 0.3
    scans: int = 0
    map_sha256: str | None = None  # the map file it belongs to (None: not known)
    # The point (frame of the points asked about) the keys count from: they pack
    # floor((xyz - origin) / voxel), so a georeferenced map's free space stays packable.
    origin: tuple[float, float, float] = (0.0, 0.0, 0.0)

    def __len__(self) -> int:
        return len(self.keys)

    def contains(self, points_map: np.ndarray) -> np.ndarray:
        """(N,) bool: which map-frame points lie in a free voxel (non-finite points: False)."""
        pts = np.asarray(points_map, dtype=np.float64).reshape(-1, 3)
        out = np.zeros(len(pts), dtype=bool)
        ok = np.flatnonzero(np.isfinite(pts).all(axis=1))
        if len(ok) == 0 or len(self.keys) == 0:
            return out
        c = voxel_coords(pts[ok] if is_zero(self.origin) else pts[ok] - np.asarray(self.origin), self.voxel)
        # a point beyond the packable range lies in no recorded voxel
        fits = packable(c)
        out[ok[fits]] = lookup_keys(self.keys, pack_keys(c[fits])) >= 0
        return out


@dataclass
class FreeSpaceBuilder:
    """Collects the free voxels of posed scans, one scan at a time.

    Each scan's returns are thinned to one per ``voxel / 2`` cell first: rays to neighbouring
    returns cross the same voxels, and a 64-beam scan has ~10^5 of them.
    """

    voxel: float = 0.5
    margin: float = 0.3
    max_reach: float = 60.0  # a longer ray counts as free this far only (bounds memory and time)
    scans: int = 0
    _parts: list[np.ndarray] = field(default_factory=list)
    _merged: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int64))

    def __post_init__(self) -> None:
        if not self.voxel > 0:
            raise InputError(f"free-space voxel must be positive, got {self.voxel}")
        if not self.margin >= 0:
            raise InputError(f"free-space margin must be >= 0, got {self.margin}")

    def add(self, origin: np.ndarray, points_map: np.ndarray) -> None:
        """Record one scan: sensor ``origin`` and its returns (N, 3), both in the map frame."""
        from chamelion_cli.geometry.raymarch import crossed_voxels

        pts = np.asarray(points_map, dtype=np.float64).reshape(-1, 3)
        pts = pts[np.isfinite(pts).all(axis=1)]
        self.scans += 1
        if len(pts) == 0:
            return
        fine = pack_keys(voxel_coords(pts, 0.5 * self.voxel))
        _, first = np.unique(fine, return_index=True)
        ends = pts[first]
        # in chunks of rays: a ray's voxel list is up to 2 * max_reach / voxel long
        reach = min(self.max_reach, float(np.max(np.linalg.norm(ends - np.asarray(origin), axis=1))))
        chunk = int(max(1, min(_RAYS_PER_CHUNK, _VOXELS_PER_CHUNK // (2 * reach / self.voxel + 1))))
        for lo in range(0, len(ends), chunk):
            crossed = crossed_voxels(origin, ends[lo : lo + chunk], self.voxel, self.margin, self.max_reach)
            self._parts.append(np.unique(pack_keys(crossed)))
        if len(self._parts) >= 64:
            self._merge()

    def _merge(self) -> None:
        if self._parts:
            self._merged = np.unique(np.concatenate([self._merged, *self._parts]))
            self._parts = []

    def result(self) -> FreeSpace:
        """The free voxels recorded so far."""
        self._merge()
        return FreeSpace(float(self.voxel), self._merged.copy(), float(self.margin), self.scans)


def free_space_from_scans(
    scans: Iterable[Scan], voxel: float = 0.5, max_range: float = np.inf, margin: float = 0.3
) -> FreeSpace:
    """The free space of posed scans (valid returns within ``max_range`` of the sensor; defaults as
    ``build-map`` and ``simulate`` write it); scans without a pose are skipped."""
    builder = FreeSpaceBuilder(voxel, margin)
    for scan in scans:
        if scan.pose is None:
            continue
        pose = np.asarray(scan.pose, dtype=np.float64)
        pts = np.asarray(scan.points, dtype=np.float64)[:, :3]
        ok = np.asarray(scan.valid, dtype=bool) & np.isfinite(pts).all(axis=1)
        ok &= np.linalg.norm(np.nan_to_num(pts), axis=1) <= max_range
        builder.add(pose[:3, 3], pts[ok] @ pose[:3, :3].T + pose[:3, 3])
    return builder.result()


def update_free_space(prior: FreeSpace | None, seen: FreeSpace, surfaces: np.ndarray) -> FreeSpace:
    """The free space of an updated map: ``prior``'s voxels plus those a later session's rays
    crossed (``seen``, built with ``prior``'s voxel and margin, keys from ``prior``'s origin), minus
    the voxels of ``surfaces`` (points (N, 3) the map gained, relative to that origin): where the
    later session saw something new, the space is no longer free. ``prior`` None: ``seen`` alone.
    The result names no map yet (its ``map_sha256`` is None) and keeps ``prior``'s origin."""
    if prior is not None and (prior.voxel != seen.voxel or prior.margin != seen.margin):
        raise ValueError(
            f"free spaces of voxel {prior.voxel:g} m, margin {prior.margin:g} m and voxel "
            f"{seen.voxel:g} m, margin {seen.margin:g} m cannot be merged"
        )
    keys = seen.keys if prior is None else np.union1d(prior.keys, seen.keys)
    pts = np.asarray(surfaces, dtype=np.float64).reshape(-1, 3)
    pts = pts[np.isfinite(pts).all(axis=1)]
    if len(pts) and len(keys):
        coords = voxel_coords(pts, seen.voxel)
        occupied = np.unique(pack_keys(coords[packable(coords)]))
        keys = keys[~np.isin(keys, occupied, assume_unique=True)]
    scans = seen.scans + (0 if prior is None else prior.scans)
    origin = (0.0, 0.0, 0.0) if prior is None else prior.origin
    return FreeSpace(
        float(seen.voxel), np.asarray(keys, dtype=np.int64), float(seen.margin), scans, None, origin
    )


def free_space_path(prior_path: str | os.PathLike) -> Path:
    """Where the free space of a prior map lives: ``prior.pcd`` -> ``prior.free.npz``."""
    p = Path(prior_path)
    return p.with_name(p.stem + ".free.npz")


def map_sha256(map_path: str | os.PathLike) -> str:
    """The SHA-256 (hex) of a map file's bytes: what its free-space file names it by."""
    digest = hashlib.sha256()
    try:
        with open(map_path, "rb") as fh:
            while chunk := fh.read(1 << 20):
                digest.update(chunk)
    except OSError as exc:
        raise InputError(f"cannot read map {map_path} ({exc.strerror})") from None
    return digest.hexdigest()


def write_free_space(path: str | os.PathLike, free: FreeSpace, digest: str | None = None) -> Path:
    """Write ``free`` to ``path`` (through a temp file renamed into place), naming its map by
    ``digest``, the map file's :func:`map_sha256` (default ``free.map_sha256``): write the map
    first, then this file."""
    from chamelion_cli.io.atomic import atomic_path

    digest = digest or free.map_sha256
    if not digest:
        # a file that names no map could be paired with any map without a word
        raise ValueError("write_free_space needs the map file's SHA-256 (digest)")
    path = Path(path)
    origin = {} if is_zero(free.origin) else {"origin": np.asarray(free.origin, dtype=np.float64)}
    with atomic_path(path, suffix=".npz") as tmp:
        np.savez_compressed(
            tmp,
            format=np.array(FORMAT),
            version=np.array(VERSION),
            voxel=np.array(free.voxel, dtype=np.float64),
            margin=np.array(free.margin, dtype=np.float64),
            scans=np.array(free.scans, dtype=np.int64),
            keys=np.asarray(free.keys, dtype=np.int64),
            map_sha256=np.array(digest),
            **origin,  # type: ignore[arg-type]  # numpy's stub matches ** to allow_pickle
        )
    return path


def _rebuild_hint(map_path: str | os.PathLike) -> str:
    return (
        f"rebuild both with `chamelion build-map SESSION -o {map_path} --force`, "
        "or run without the free-space gate (--no-free-space)"
    )


# What a truncated or damaged zip raises from np.load and from reading its members.
_CORRUPT = (OSError, ValueError, KeyError, EOFError, zipfile.BadZipFile, zlib.error, struct.error)


def read_free_space(
    path: str | os.PathLike, map_path: str | os.PathLike | None = None, *, map_digest: str | None = None
) -> FreeSpace:
    """Read a free-space file; :class:`InputError` if it is not one, is damaged, or (with
    ``map_path``) does not name that map file's bytes (``map_digest``: their SHA-256 as the caller
    read them, see :func:`check_map`)."""
    path = Path(path)
    if not path.is_file():
        raise InputError(f"free-space file {path} does not exist")
    try:
        with np.load(path, allow_pickle=False) as z:
            fmt = str(z["format"]) if "format" in z.files else ""
            if fmt != FORMAT:
                raise InputError(f"{path} is not a chamelion free-space file")
            version = int(z["version"])
            if version != VERSION:
                raise InputError(
                    f"{path}: free-space format version {version}, this chamelion reads {VERSION}"
                )
            voxel = float(z["voxel"])
            keys = np.asarray(z["keys"], dtype=np.int64)
            margin = float(z["margin"])
            scans = int(z["scans"])
            digest = str(z["map_sha256"]) if "map_sha256" in z.files else None
            origin = np.asarray(z["origin"], dtype=np.float64) if "origin" in z.files else np.zeros(3)
    except InputError:
        raise
    except _CORRUPT as exc:
        why = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
        hint = "" if map_path is None else f"; {_rebuild_hint(map_path)}"
        raise InputError(f"cannot read free-space file {path} (damaged or cut short: {why}){hint}") from None
    if not voxel > 0 or keys.ndim != 1 or (len(keys) > 1 and np.any(np.diff(keys) <= 0)):
        raise InputError(f"{path}: malformed free-space file (voxel {voxel}, keys not sorted and unique)")
    if origin.shape != (3,) or not np.isfinite(origin).all():
        raise InputError(f"{path}: malformed free-space file (origin {origin.tolist()})")
    free = FreeSpace(
        voxel, keys, margin, scans, digest, (float(origin[0]), float(origin[1]), float(origin[2]))
    )
    if map_path is not None:
        check_map(free, path, map_path, map_digest)
    return free


def check_map(
    free: FreeSpace, path: str | os.PathLike, map_path: str | os.PathLike, digest: str | None = None
) -> None:
    """:class:`InputError` unless ``free`` (read from ``path``) names the bytes of ``map_path``.

    ``digest``: the SHA-256 of the map's bytes as the caller parsed them
    (:func:`chamelion_cli.io.pcd.read_pcd_hashed`); give it wherever the map was read already, since
    hashing the file again would check whatever lies at ``map_path`` now, not the map in use (a map
    replaced between the two reads would pass). None: hash the file now.
    """
    if free.map_sha256 is None:
        raise InputError(
            f"{path} does not name its map (written by an older chamelion), so it cannot be checked "
            f"against {map_path}; {_rebuild_hint(map_path)}"
        )
    if free.map_sha256 != (digest or map_sha256(map_path)):
        raise InputError(
            f"{path} belongs to another map than {map_path} (the two were not written together, e.g. "
            f"by a build-map cut short); {_rebuild_hint(map_path)}"
        )
