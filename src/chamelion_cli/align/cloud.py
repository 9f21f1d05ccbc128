"""Point preparation for registration: range filtering, voxel subsampling, and the prior-map index."""

from __future__ import annotations

import numpy as np

from chamelion_cli.geometry.voxels import pack_keys, voxel_coords, voxelize

__all__ = ["MapIndex", "cap_points", "estimate_normals", "range_filter", "subsample", "subsample_indices"]


def range_filter(
    points: np.ndarray, valid: np.ndarray | None = None, min_range: float = 0.5, max_range: float = 100.0
) -> np.ndarray:
    """The finite points (float64) whose distance from the sensor lies in [min_range, max_range]."""
    pts = np.asarray(points)
    keep = np.isfinite(pts).all(axis=1) if valid is None else np.asarray(valid, bool).copy()
    rng = np.linalg.norm(np.where(keep[:, None], pts, 0.0), axis=1)
    keep &= (rng >= min_range) & (rng <= max_range)
    return pts[keep].astype(np.float64)


def subsample_indices(points: np.ndarray, voxel: float) -> np.ndarray:
    """Indices of one real input point per occupied voxel (the first in input order), sorted."""
    if voxel <= 0 or len(points) == 0:
        return np.arange(len(points))
    _, first = np.unique(pack_keys(voxel_coords(points, voxel)), return_index=True)
    return np.sort(first)


def subsample(points: np.ndarray, voxel: float) -> np.ndarray:
    """One real input point per occupied voxel (float64).

    Real points rather than voxel centroids: centroids of a scan's sparse rings lie off the
    surface and bias the registration (measured on the fast_gicp pair: ~2 cm worse).
    """
    return np.asarray(points, dtype=np.float64)[subsample_indices(points, voxel)]


def cap_points(points: np.ndarray, max_points: int, seed: int = 0) -> np.ndarray:
    """At most ``max_points`` of ``points``: an evenly spread, deterministic random subset, in order."""
    if max_points <= 0 or len(points) <= max_points:
        return points
    keep = np.random.default_rng(seed).choice(len(points), max_points, replace=False)
    return points[np.sort(keep)]


def estimate_normals(points: np.ndarray, k: int = 12) -> np.ndarray:
    """Unit surface normals (N, 3), sign arbitrary: the least-variance direction of each point's k
    nearest neighbours (itself included).

    open3d's k-NN estimate (the same normals, |n . n'| > 1 - 1e-12 on a simulated site map) in
    numpy and scipy, so that detect's alignment need not import open3d (0.7 s in a fresh process,
    idle).
    """
    from scipy.spatial import cKDTree

    pts = np.asarray(points, dtype=np.float64)
    if len(pts) < 3:
        return np.tile([0.0, 0.0, 1.0], (len(pts), 1))
    _, idx = cKDTree(pts).query(pts, k=min(k, len(pts)))
    out = np.empty_like(pts)
    step = 100_000  # neighbourhoods per batch: bounds the (batch, k, 3) temporaries
    for a in range(0, len(pts), step):
        nb = pts[idx[a : a + step]]
        centred = nb - nb.mean(axis=1, keepdims=True)
        _, vectors = np.linalg.eigh(np.einsum("nki,nkj->nij", centred, centred))
        out[a : a + step] = vectors[:, :, 0]  # eigenvalues ascending: the first is the normal
    return out


class MapIndex:
    """The prior map prepared for registration: voxel centroids, normals and one k-d tree.

    ``points`` (M, 3) float64 are the centroids of the prior map at ``voxel``; ``normals`` their
    unit normals; ``structure`` marks points whose normal is far from vertical (walls, objects):
    these are what tells one place from another, while ground fits almost anywhere.

    The k-d tree is built once per session over the whole map and every registration of every
    scan queries it (:func:`chamelion_cli.align.icp.icp`): a query costs the logarithm of the map
    size, so there is no local crop to cut or rebuild as the sensor moves. scipy's tree, on one
    thread: pykdtree (``geometry.neighbors``) queries with an OpenMP team of its own, which made
    these small queries (4,000 points) 6x slower on a loaded 2-core machine (9.5 against 1.5 ms
    single-threaded, load 4).
    """

    def __init__(self, points: np.ndarray, voxel: float = 0.2, normal_k: int = 12) -> None:
        from scipy.spatial import cKDTree

        pts = np.asarray(points, dtype=np.float64)
        pts = pts[np.isfinite(pts).all(axis=1)]
        if len(pts) < 10:
            from chamelion_cli.errors import InputError

            raise InputError(f"the prior map has {len(pts)} finite points; registration needs a real map")
        self.voxel = float(voxel)
        self.points = voxelize(pts, voxel)[0] if voxel > 0 else pts
        self.normals = estimate_normals(self.points, k=normal_k)
        self.structure = np.abs(self.normals[:, 2]) < 0.7
        self.tree = cKDTree(self.points)
        self.lower = self.points.min(axis=0)
        self.upper = self.points.max(axis=0)

    def __len__(self) -> int:
        return int(self.points.shape[0])

    def query(self, points: np.ndarray, max_distance: float) -> tuple[np.ndarray, np.ndarray]:
        """Distance and index of the nearest map point within ``max_distance`` (inf / len where none)."""
        return self.tree.query(np.asarray(points, dtype=np.float64), k=1, distance_upper_bound=max_distance)

    def overlap(self, points: np.ndarray, distance: float = 0.3) -> float:
        """Fraction of ``points`` (map frame) that have a map point within ``distance``."""
        if len(points) == 0:
            return 0.0
        d, _ = self.query(points, distance)
        return float(np.mean(np.isfinite(d)))
