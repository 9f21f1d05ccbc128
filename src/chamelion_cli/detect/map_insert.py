"""The map grows: positive changes confirmed over several scans are inserted into the updated map.

The mirror of the removal filter (:mod:`chamelion_cli.detect.map_update`). Every voxel (edge
``voxel``, the free space's voxel) in which some scan saw a positive-change point keeps a log-odds
``l`` of "something new exists here", relative to the prior:

- it starts at 0 (no evidence) when a scan first sees a positive point in it;
- each scan that sees a positive point in it adds ``hit``;
- each scan whose ray passed through it (and returned from at least a voxel diagonal beyond it)
  without seeing a positive point in it subtracts ``miss``;
- ``l`` is clamped to ``[0, clamp]``: the floor forgets an explained-away candidate (its points are
  dropped with it), the ceiling lets an object that stood a long time leave after a bounded number
  of misses (OctoMap's clamping).

A voxel whose ``l`` reaches ``threshold`` by the end of the run is inserted: one point per cell
(edge ``cell``, the prior map's voxel) of its positive-change points, at their centroid, as
``build-map`` writes voxel centroids, with ``observations`` the number of scans that saw the cell.

Only points labelled positive change (1) enter: high-dynamic (251), static and unjudged points
never do, whatever the detector's other outputs. Memory is per voxel and per cell, never per point
or per scan: a long session over the same place keeps the same arrays.

A second walk of the same rays, at the free space's own margin, records what the session saw
empty (a :class:`~chamelion_cli.mapping.free_space.FreeSpaceBuilder` of the prior's free-space voxel
and margin, as ``build-map`` walks them), so that the run can write the updated map's free space
(:func:`~chamelion_cli.mapping.free_space.update_free_space`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from chamelion_cli.detect.config import InsertConfig
from chamelion_cli.geometry.voxels import VoxelIndex, pack_keys, packable, voxel_coords
from chamelion_cli.mapping.free_space import FreeSpace, FreeSpaceBuilder, update_free_space
from chamelion_cli.types import Label

__all__ = ["InsertConfig", "Inserted", "InsertionMap"]

_RAYS_PER_CHUNK = 4096  # as the free-space builder: bounds one chunk's crossed-voxel list


@dataclass(frozen=True)
class Inserted:
    """The inserted points (local frame, float64) and the number of scans that saw each one."""

    points: np.ndarray
    observations: np.ndarray

    def __len__(self) -> int:
        return len(self.points)


class _Grow:
    """Append-only per-id arrays (read as attributes), grown by doubling."""

    def __init__(self, **columns: tuple[tuple[int, ...], type, float]) -> None:
        self._spec = columns
        self.cap = 256
        self._arrays: dict[str, np.ndarray] = {
            name: np.full((self.cap, *shape), fill, dtype) for name, (shape, dtype, fill) in columns.items()
        }

    def __getattr__(self, name: str) -> np.ndarray:
        try:
            return self.__dict__["_arrays"][name]
        except KeyError:
            raise AttributeError(name) from None

    def reserve(self, n: int) -> None:
        """Room for ids ``0..n-1``."""
        if n <= self.cap:
            return
        new_cap = max(n, 2 * self.cap)
        for name, (shape, dtype, fill) in self._spec.items():
            grown: np.ndarray = np.full((new_cap, *shape), fill, dtype)
            grown[: self.cap] = self._arrays[name]
            self._arrays[name] = grown
        self.cap = new_cap


class InsertionMap:
    """Per-voxel existence log-odds of positive changes, and their points per cell (module docstring).

    ``free``: the prior's free space (its voxel, margin and key origin are used for the evidence
    voxels and for recording what this session saw empty); None: evidence voxels of
    :class:`FreeSpaceBuilder`'s default voxel and margin, keys from the origin, and no record of
    the free space (there is none to update).
    """

    def __init__(self, config: InsertConfig, free: FreeSpace | None = None) -> None:
        self.config = config
        seen = FreeSpaceBuilder() if free is None else FreeSpaceBuilder(free.voxel, free.margin)
        self.seen = seen
        # what the session saw empty is recorded only where there is a prior free space to update
        self.record_free = free is not None
        self.voxel = float(seen.voxel)
        self.origin = np.zeros(3) if free is None else np.asarray(free.origin, dtype=np.float64)
        # A ray counts against a voxel only where it passed a voxel diagonal (plus the free
        # space's margin) before its return: the voxel of the return itself, and the one before
        # it that a slanted ray clips, are never "seen empty" by that ray.
        self.miss_margin = float(seen.margin) + math.sqrt(3.0) * self.voxel
        self._voxels = VoxelIndex()
        self._v = _Grow(log_odds=((), np.float32, 0.0), epoch=((), np.int32, 0))
        self._cells = VoxelIndex()
        self._c = _Grow(
            total=((3,), np.float64, 0.0),
            count=((), np.int64, 0),
            observations=((), np.uint32, 0),
            last=((), np.int64, -1),
            parent=((), np.int64, -1),
            epoch=((), np.int32, -1),
        )
        self.scans = 0

    def __len__(self) -> int:
        """Candidate voxels held (the memory is per voxel)."""
        return len(self._voxels)

    def _keys(self, points: np.ndarray, voxel: float) -> tuple[np.ndarray, np.ndarray]:
        coords = voxel_coords(points - self.origin, voxel)
        fits = packable(coords)
        return pack_keys(coords[fits]), fits

    def fold(self, sensor: np.ndarray, points_map: np.ndarray, change: np.ndarray) -> int:
        """Fold one scan in: ``sensor`` origin (3,), its points (N, 3) in the map (local) frame and
        their labels (N,); returns how many positive-change points it took.

        Rays go to every judged point (label not 255); hits come only from points labelled 1.
        """
        cfg = self.config
        scan = self.scans
        self.scans += 1
        pts = np.asarray(points_map, dtype=np.float64).reshape(-1, 3)
        lab = np.asarray(change)
        judged = (lab != Label.UNKNOWN) & np.isfinite(pts).all(axis=1)
        sensor = np.asarray(sensor, dtype=np.float64).reshape(3)
        returns = pts[judged]
        if self.record_free:
            self.seen.add(sensor - self.origin, returns - self.origin)
        if not cfg.enabled:
            return 0
        positive = pts[judged & (lab == Label.POSITIVE)]
        hit_keys, fits = self._keys(positive, self.voxel)
        hit_keys = np.unique(hit_keys)
        if len(self._voxels) and len(returns):
            self._misses(sensor, returns, hit_keys)
        if len(hit_keys) == 0:
            return 0
        ids = self._voxels.insert(hit_keys)
        self._v.reserve(len(self._voxels))
        self._v.log_odds[ids] = np.minimum(self._v.log_odds[ids] + np.float32(cfg.hit), np.float32(cfg.clamp))
        self._add_cells(positive[fits], scan)
        return len(positive)

    def _misses(self, sensor: np.ndarray, returns: np.ndarray, hit_keys: np.ndarray) -> None:
        """Lower the voxels this scan's rays crossed and saw no positive point in."""
        from chamelion_cli.geometry.raymarch import crossed_voxels

        rel = returns - self.origin
        # one ray per voxel of returns: rays to returns in one voxel cross nearly the same voxels
        # (the free-space builder, which must not miss a voxel, thins to half a voxel)
        _, first = np.unique(pack_keys(voxel_coords(rel, self.voxel)), return_index=True)
        ends = rel[first]
        o = sensor - self.origin
        reach = float(self.seen.max_reach)
        held = []
        for lo in range(0, len(ends), _RAYS_PER_CHUNK):
            cv = crossed_voxels(o, ends[lo : lo + _RAYS_PER_CHUNK], self.voxel, self.miss_margin, reach)
            # looked up as they come, not deduplicated first: the candidates are few, the crossed
            # voxels millions, and a sorted lookup into few keys is cheaper than sorting the many
            ids = self._voxels.lookup(pack_keys(cv[packable(cv)]))
            held.append(np.unique(ids[ids >= 0]))
        ids = np.unique(np.concatenate(held)) if held else np.zeros(0, np.int64)
        hit_ids = self._voxels.lookup(hit_keys)
        ids = ids[~np.isin(ids, hit_ids[hit_ids >= 0])]  # a hit wins over a miss in one scan
        if len(ids) == 0:
            return
        lo_new = self._v.log_odds[ids] - np.float32(self.config.miss)
        floored = lo_new <= 0
        self._v.log_odds[ids] = np.maximum(lo_new, np.float32(0.0))
        # explained away: the voxel's cells are forgotten (a fresh epoch), so a later hit starts over
        self._v.epoch[ids[floored]] += 1

    def _add_cells(self, positive: np.ndarray, scan: int) -> None:
        cell_keys, fits = self._keys(positive, self.config.cell)
        positive = positive[fits]
        vox_keys, _ = self._keys(positive, self.voxel)
        parents = self._voxels.lookup(vox_keys)
        ucells, first, inverse = np.unique(cell_keys, return_index=True, return_inverse=True)
        inverse = inverse.reshape(-1)
        cid = self._cells.insert(ucells)
        c = self._c
        c.reserve(len(self._cells))
        parent = parents[first]
        epoch = self._v.epoch[parent]
        stale = (c.parent[cid] != parent) | (c.epoch[cid] != epoch)
        if stale.any():  # new cells, or cells of a voxel explained away since: start over
            s = cid[stale]
            c.total[s] = 0.0
            c.count[s] = 0
            c.observations[s] = 0
            c.last[s] = -1
            c.parent[s] = parent[stale]
            c.epoch[s] = epoch[stale]
        m = len(ucells)
        for axis in range(3):
            c.total[cid, axis] += np.bincount(inverse, weights=positive[:, axis], minlength=m)
        c.count[cid] += np.bincount(inverse, minlength=m)
        fresh = c.last[cid] != scan
        c.observations[cid[fresh]] += 1
        c.last[cid] = scan

    def inserted(self) -> Inserted:
        """The cells of the voxels whose log-odds reached the threshold (in the order first seen)."""
        n = len(self._cells)
        c = self._c
        if n == 0:
            return Inserted(np.zeros((0, 3)), np.zeros(0, np.uint32))
        parent = c.parent[:n]
        alive = (c.count[:n] > 0) & (c.epoch[:n] == self._v.epoch[parent])
        alive &= self._v.log_odds[parent] >= np.float32(self.config.threshold)
        pts = c.total[:n][alive] / c.count[:n][alive, None]
        return Inserted(pts, c.observations[:n][alive].copy())

    def free_space(self, prior: FreeSpace | None) -> FreeSpace:
        """The updated map's free space: ``prior``'s plus what this session's rays crossed, minus
        the voxels of the inserted points (:func:`~chamelion_cli.mapping.free_space.update_free_space`),
        with ``prior``'s key origin (None: this session's alone)."""
        seen = self.seen.result()
        surfaces = self.inserted().points
        return update_free_space(prior, seen, surfaces - self.origin)

    def record(self, inserted: Inserted, free: FreeSpace | None) -> dict[str, Any]:
        """run.json's ``map_insert``: what grew (``inserted``, as :meth:`inserted` gave it) and the
        updated free space written (``free``, None: none)."""
        held = len(self._voxels)
        lo = self._v.log_odds[:held]
        return {
            "enabled": bool(self.config.enabled),
            "num_inserted": len(inserted),
            "num_voxels_inserted": int(np.count_nonzero(lo >= np.float32(self.config.threshold))),
            "num_candidate_voxels": held,
            "voxel": self.voxel,
            "cell": float(self.config.cell),
            "free_space": None if free is None else "map_updated.free.npz",
            "free_voxels": None if free is None else len(free),
        }
