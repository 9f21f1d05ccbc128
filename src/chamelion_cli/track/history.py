"""``history.npz``: per voxel of the union of a site's maps, the session it appeared in and went in.

Each map ``map_K.pcd`` is cut into voxels of the site's map voxel; the history is the sorted union
of those voxels' keys with, per voxel, ``first`` (the first session whose map holds it) and
``removed`` (the session whose map no longer held it after its last presence; -1 while the latest
map holds it). Folding session K in costs one pass over the union and over map K, so a site of n
sessions costs the sum of its sessions, not their square.

File format (``.npz``), version 1: ``format`` (``chamelion-site-history``), ``version`` (1),
``voxel`` (metres), ``origin`` (float64 (3,), the point the keys count from), ``sessions`` (the
last session folded in), ``keys`` (sorted unique int64, :func:`~chamelion_cli.geometry.voxels.pack_keys`
of ``floor((xyz - origin) / voxel)``), ``first`` and ``removed`` (int32 per key), ``counts``
(int64 (sessions, 3): per session, the voxels its map holds, those that appeared and those that
went in it). ``history.csv`` beside it holds ``counts``, one row per session.
"""

from __future__ import annotations

import os
import struct
import zipfile
import zlib
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from chamelion_cli.errors import InputError
from chamelion_cli.geometry.local_frame import choose_origin
from chamelion_cli.geometry.voxels import pack_keys, packable, unpack_keys, voxel_coords
from chamelion_cli.io.atomic import atomic_path, atomic_write_text

__all__ = ["FORMAT", "VERSION", "History", "map_keys", "read_history", "write_history"]

FORMAT = "chamelion-site-history"
VERSION = 1


def map_keys(points: np.ndarray, voxel: float, origin: np.ndarray) -> np.ndarray:
    """Sorted unique voxel keys of a map's finite points (those beyond the packable range left out)."""
    pts = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    pts = pts[np.isfinite(pts).all(axis=1)]
    coords = voxel_coords(pts - origin, voxel)
    return np.unique(pack_keys(coords[packable(coords)]))


@dataclass
class History:
    """Per voxel of the union of the maps folded in so far: ``first`` and ``removed`` session."""

    voxel: float
    origin: np.ndarray  # (3,) float64
    sessions: int  # the last session folded in (0: none)
    keys: np.ndarray  # (U,) sorted unique int64
    first: np.ndarray  # (U,) int32
    removed: np.ndarray  # (U,) int32, -1 while present
    counts: np.ndarray  # (sessions, 3) int64: voxels present, appeared, removed, per session

    @classmethod
    def empty(cls, voxel: float, points: np.ndarray) -> History:
        """A history with nothing folded in; its origin is chosen from the first map's ``points``."""
        if not voxel > 0:
            raise InputError(f"history voxel must be positive, got {voxel}")
        return cls(
            float(voxel),
            choose_origin(np.asarray(points)),
            0,
            np.zeros(0, np.int64),
            np.zeros(0, np.int32),
            np.zeros(0, np.int32),
            np.zeros((0, 3), np.int64),
        )

    def fold(self, session: int, points: np.ndarray) -> History:
        """The history after the map of ``session`` (the next one) holds ``points``."""
        if session != self.sessions + 1:
            raise ValueError(f"history holds sessions 1..{self.sessions}; cannot fold session {session}")
        now = map_keys(points, self.voxel, self.origin)
        keys = np.union1d(self.keys, now)
        old = np.searchsorted(keys, self.keys)  # where the known voxels sit in the union
        first = np.full(len(keys), session, np.int32)
        removed = np.full(len(keys), session, np.int32)  # absent now unless held below
        first[old] = self.first
        removed[old] = np.where(self.removed >= 0, self.removed, session)
        removed[np.searchsorted(keys, now)] = -1
        # dated this session now: the voxels held until the previous map and absent from this one
        went = np.count_nonzero(removed == session)
        row = np.array([[len(now), np.count_nonzero(first == session), went]], np.int64)
        counts = np.concatenate([self.counts, row])
        return History(self.voxel, self.origin, session, keys, first, removed, counts)

    def appeared_in(self, session: int) -> np.ndarray:
        """(U,) bool: the voxels that first appeared in ``session``'s map."""
        return self.first == session

    def removed_in(self, session: int) -> np.ndarray:
        """(U,) bool: the voxels whose removal is dated ``session``."""
        return self.removed == session

    def centres(self, mask: np.ndarray | None = None) -> np.ndarray:
        """(N, 3) float64 map-frame centres of the voxels (of ``mask``, or all)."""
        keys = self.keys if mask is None else self.keys[mask]
        return (unpack_keys(keys) + 0.5) * self.voxel + self.origin

    def summary_rows(self) -> list[tuple[int, int, int, int]]:
        """(session, voxels its map holds, appeared in it, removed in it) per session folded in."""
        return [(k + 1, int(row[0]), int(row[1]), int(row[2])) for k, row in enumerate(self.counts)]


def write_history(path: str | os.PathLike[str], history: History) -> Path:
    """Write ``history`` to ``path`` (``.npz``) and its summary to the ``.csv`` beside it, atomically each."""
    path = Path(path)
    with atomic_path(path, suffix=".npz") as tmp:
        np.savez_compressed(
            tmp,
            format=np.array(FORMAT),
            version=np.array(VERSION),
            voxel=np.array(history.voxel, dtype=np.float64),
            origin=np.asarray(history.origin, dtype=np.float64),
            sessions=np.array(history.sessions, dtype=np.int64),
            keys=history.keys.astype(np.int64),
            first=history.first.astype(np.int32),
            removed=history.removed.astype(np.int32),
            counts=history.counts.astype(np.int64),
        )
    lines = ["session,voxels_present,appeared,removed"]
    lines += [",".join(str(v) for v in row) for row in history.summary_rows()]
    atomic_write_text(path.with_suffix(".csv"), "\n".join(lines) + "\n")
    return path


def read_history(path: str | os.PathLike[str]) -> History:
    """Read a history file; :class:`InputError` if it is not one or is damaged."""
    path = Path(path)
    try:
        with np.load(path, allow_pickle=False) as z:
            if str(z["format"]) != FORMAT or int(z["version"]) != VERSION:
                raise InputError(f"{path} is not a chamelion site history (version {VERSION})")
            history = History(
                float(z["voxel"]),
                np.asarray(z["origin"], np.float64),
                int(z["sessions"]),
                np.asarray(z["keys"], np.int64),
                np.asarray(z["first"], np.int32),
                np.asarray(z["removed"], np.int32),
                np.asarray(z["counts"], np.int64).reshape(-1, 3),
            )
    except InputError:
        raise
    except (OSError, ValueError, KeyError, EOFError, zipfile.BadZipFile, zlib.error, struct.error) as exc:
        raise InputError(f"cannot read site history {path} (damaged: {exc})") from None
    n = len(history.keys)
    shapes_ok = len(history.first) == n and len(history.removed) == n and history.origin.shape == (3,)
    if not shapes_ok or len(history.counts) != history.sessions:
        raise InputError(f"{path}: malformed site history")
    return history
