"""Streaming voxel accumulation: one centroid per voxel, observation counts, label votes.

Memory is bounded by the number of occupied voxels (about 45 bytes each plus 4 per label value),
never by the number of scans: points are reduced into per-voxel sums as they arrive.
"""

from __future__ import annotations

import numpy as np

from chamelion_cli.geometry.voxels import VoxelIndex, pack_keys, voxel_coords

__all__ = ["VoxelAccumulator"]

# At most this many distinct label values get their own vote column; further values share an
# "other" column, which never wins a majority vote and reads back as UNLABELLED.
_MAX_LABEL_COLUMNS = 16
UNLABELLED = -1
_WINDOW = 64  # scans of per-voxel hit history (one uint64 mask)


class VoxelAccumulator:
    """Accumulate map-frame points into a voxel hash.

    Per voxel it keeps the sum of its points (for the centroid), the number of points, the number
    of scans that hit it (``observations``), the last scan that hit it, and, when labels are given,
    one vote count per label value (for a majority label).
    """

    def __init__(self, voxel: float, initial_capacity: int = 1 << 16) -> None:
        if not voxel > 0:
            raise ValueError(f"voxel size must be positive, got {voxel}")
        self.voxel = float(voxel)
        self.index = VoxelIndex()
        cap = max(int(initial_capacity), 16)
        self._sum = np.zeros((cap, 3), np.float64)
        self._npts = np.zeros(cap, np.int64)
        self._obs = np.zeros(cap, np.int32)
        self._last = np.full(cap, -1, np.int64)
        self._recent = np.zeros(cap, np.uint64)
        self._alive = np.zeros(cap, bool)
        self._votes = np.zeros((cap, 0), np.int32)
        self._label_values: list[int] = []
        self.points_added = 0
        self.points_removed = 0

    # -- growth ---------------------------------------------------------------------------------
    def _reserve(self, n: int) -> None:
        cap = len(self._npts)
        if n <= cap:
            return
        new_cap = max(n, 2 * cap)

        def grow(a: np.ndarray, fill: float | int | bool = 0) -> np.ndarray:
            out = np.full((new_cap, *a.shape[1:]), fill, a.dtype)
            out[:cap] = a
            return out

        self._sum = grow(self._sum)
        self._npts = grow(self._npts)
        self._obs = grow(self._obs)
        self._last = grow(self._last, -1)
        self._recent = grow(self._recent)
        self._alive = grow(self._alive, False)
        self._votes = grow(self._votes)

    def _label_columns(self, values: np.ndarray) -> np.ndarray:
        """Vote column of each label value, adding columns for values not seen before."""
        uniq, inverse = np.unique(values, return_inverse=True)
        cols = np.empty(len(uniq), np.int64)
        for i, v in enumerate(uniq.tolist()):
            if v in self._label_values:
                cols[i] = self._label_values.index(v)
            elif len(self._label_values) < _MAX_LABEL_COLUMNS:
                self._label_values.append(int(v))
                cols[i] = len(self._label_values) - 1
            else:
                cols[i] = _MAX_LABEL_COLUMNS  # the shared "other" column
        needed = min(
            len(self._label_values) + int((cols == _MAX_LABEL_COLUMNS).any()), _MAX_LABEL_COLUMNS + 1
        )
        if self._votes.shape[1] < needed:
            pad = np.zeros((self._votes.shape[0], needed - self._votes.shape[1]), np.int32)
            self._votes = np.concatenate([self._votes, pad], axis=1)
        return cols[inverse.reshape(-1)]

    # -- updates --------------------------------------------------------------------------------
    def keys_of(self, points: np.ndarray) -> np.ndarray:
        """Packed voxel keys of map-frame points."""
        return pack_keys(voxel_coords(points, self.voxel))

    def add(
        self, points: np.ndarray, labels: np.ndarray | None = None, scan: int | np.ndarray = -1
    ) -> np.ndarray:
        """Add map-frame points (N, 3); returns each point's voxel id.

        ``scan`` is the scan each point comes from (one int for all, or one per point, so that
        points of several scans can be added in one call). Each voxel counts one observation per
        distinct scan that hit it, whatever the order scans arrive in (``scan=-1``: every call is
        a new observation).
        """
        pts = np.asarray(points, dtype=np.float64).reshape(-1, 3)
        if len(pts) == 0:
            return np.zeros(0, np.int64)
        # Reduce within the batch first, so the cost is O(points), not O(map voxels).
        ukeys, inverse = np.unique(self.keys_of(pts), return_inverse=True)
        inverse = inverse.reshape(-1)
        hit = self.index.insert(ukeys)
        self._reserve(self.index.size)
        m = len(hit)
        for axis in range(3):
            self._sum[hit, axis] += np.bincount(inverse, weights=pts[:, axis], minlength=m)
        self._npts[hit] += np.bincount(inverse, minlength=m)
        scans = np.asarray(scan, dtype=np.int64)
        if scans.ndim == 0 and int(scans) < 0:
            self._obs[hit] += 1
        elif scans.ndim == 0:
            self._observe(hit, np.full(m, int(scans), np.int64), np.arange(m))
        else:
            if len(scans) != len(pts):
                raise ValueError(f"{len(scans)} scan indices for {len(pts)} points")
            # one (voxel, scan) pair per distinct combination in the batch
            pair = np.unique(inverse.astype(np.int64) << 24 | (scans & 0xFFFFFF))
            self._observe(hit, pair & 0xFFFFFF, pair >> 24)
        self._alive[hit] = True
        if labels is not None:
            lab = np.asarray(labels).reshape(-1)
            if len(lab) != len(pts):
                raise ValueError(f"{len(lab)} labels for {len(pts)} points")
            cols = self._label_columns(lab.astype(np.int64))
            width = self._votes.shape[1]
            votes = np.bincount(inverse * width + cols, minlength=m * width).reshape(m, width)
            self._votes[hit] += votes.astype(np.int32)
        ids = hit[inverse]
        self.points_added += len(pts)
        return ids

    def _observe(self, hit: np.ndarray, pair_scan: np.ndarray, pair_voxel: np.ndarray) -> None:
        """Count one observation per voxel per distinct scan, also for scans added out of order.

        ``(hit[pair_voxel[i]], pair_scan[i])`` are distinct (voxel, scan) pairs. Tracked objects'
        points reach the map when their track ends, after later scans: each voxel keeps a 64-bit
        mask of which of the 64 scans up to its latest one hit it, so a late batch is not counted
        twice. Scans more than 64 behind a voxel's latest count as new (rare: voxels shared by an
        object and its surroundings).
        """
        m = len(hit)
        latest = np.full(m, -1, np.int64)
        np.maximum.at(latest, pair_voxel, pair_scan)
        old_last = self._last[hit]
        new_last = np.maximum(old_last, latest)
        shift = new_last - old_last
        mask = np.where(
            shift < _WINDOW,
            np.left_shift(self._recent[hit], np.minimum(shift, 63).astype(np.uint64)),
            np.uint64(0),
        )
        d = new_last[pair_voxel] - pair_scan
        inwin = d < _WINDOW
        bit = np.where(inwin, np.left_shift(np.uint64(1), np.minimum(d, 63).astype(np.uint64)), np.uint64(0))
        seen = inwin & ((mask[pair_voxel] & bit) != 0)
        self._obs[hit] += np.bincount(pair_voxel, weights=~seen, minlength=m).astype(np.int32)
        np.bitwise_or.at(mask, pair_voxel, bit)
        self._recent[hit] = mask
        self._last[hit] = new_last

    def remove_voxels(self, ids: np.ndarray) -> int:
        """Drop voxels by id (their points leave the map); returns how many were alive."""
        ids = np.unique(np.asarray(ids, dtype=np.int64))
        ids = ids[(ids >= 0) & (ids < self.index.size)]
        ids = ids[self._alive[ids]]
        self.points_removed += int(self._npts[ids].sum())
        self._alive[ids] = False
        self._sum[ids] = 0.0
        self._npts[ids] = 0
        self._obs[ids] = 0
        self._last[ids] = -1
        self._recent[ids] = 0
        if self._votes.shape[1]:
            self._votes[ids] = 0
        return len(ids)

    # -- read-out -------------------------------------------------------------------------------
    def __len__(self) -> int:
        return int(self._alive[: self.index.size].sum())

    @property
    def has_labels(self) -> bool:
        """Whether any labels were added."""
        return bool(self._label_values)

    def alive_ids(self) -> np.ndarray:
        """Ids of the voxels in the map, in id (first-seen) order."""
        return np.flatnonzero(self._alive[: self.index.size])

    def centroids(self, ids: np.ndarray | None = None) -> np.ndarray:
        """Centroid (mean of its points) of each voxel, (V, 3) float64."""
        ids = self.alive_ids() if ids is None else ids
        return self._sum[ids] / self._npts[ids, None]

    def centroids_f32(self, ids: np.ndarray | None = None) -> np.ndarray:
        """Centroids as float32, each nudged to lie inside its own voxel.

        Rounding to float32 can move a centroid of points on a voxel boundary across it; reading
        the map back must give every point its own voxel, so such coordinates step back by ULPs.
        """
        ids = self.alive_ids() if ids is None else ids
        c64 = self.centroids(ids)
        c32 = c64.astype(np.float32)
        want = voxel_coords(c64, self.voxel)
        for _ in range(8):
            got = voxel_coords(c32, self.voxel)
            bad = got != want
            if not bad.any():
                break
            toward = np.where(got > want, -np.inf, np.inf).astype(np.float32)
            c32[bad] = np.nextafter(c32[bad], toward[bad])
        return c32

    def point_counts(self, ids: np.ndarray | None = None) -> np.ndarray:
        """Points per voxel."""
        ids = self.alive_ids() if ids is None else ids
        return self._npts[ids].copy()

    def observations(self, ids: np.ndarray | None = None) -> np.ndarray:
        """Scans that hit each voxel."""
        ids = self.alive_ids() if ids is None else ids
        return self._obs[ids].copy()

    def majority_labels(self, ids: np.ndarray | None = None) -> np.ndarray:
        """Most voted label per voxel (ties: the smallest label value), -1 where none."""
        ids = self.alive_ids() if ids is None else ids
        if not self._label_values:
            return np.full(len(ids), UNLABELLED, np.int64)
        k = len(self._label_values)
        votes = self._votes[ids, :k]
        # Break ties toward the smallest label value: order the columns by value first.
        order = np.argsort(self._label_values)
        best = order[np.argmax(votes[:, order], axis=1)]
        values = np.asarray(self._label_values, np.int64)[best]
        return np.where(votes.max(axis=1) > 0, values, UNLABELLED)

    def voxel_keys(self, ids: np.ndarray | None = None) -> np.ndarray:
        """Packed voxel key of each voxel."""
        ids = self.alive_ids() if ids is None else ids
        return self.index.keys_by_id()[ids]
