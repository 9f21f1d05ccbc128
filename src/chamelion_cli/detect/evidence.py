"""Evidence fusion with the visibility detector, and the free-space gate of the mapping session.

Evidence fusion (``DetectConfig.fuse_scan`` / ``fuse_map``): the ``visibility`` detector also runs
on every frame and its evidence is combined with the main detector's. A scan point's P(change) is
the weighted mean of the two (:func:`fuse_p_change`); the visibility detector's map observations,
within ``fuse_map_range`` of the sensor (:func:`fused_map_confidence`), are a second update of the
same log-odds filter with weight ``fuse_map``, gated at :data:`FUSE_TAU_MAP` and unbounded
(:func:`fold_fused_map`). Why: the network judges each place from the local shape of scan and
map, which a sparse sensor undersamples; explicit ray evidence (this scan saw through where the
map has a surface) is what it lacks most there (docs/benchmarks.md, "Evidence fusion").

The free-space gate (:func:`gate_unobserved`): a point is called new only where the mapping
session's rays passed (:mod:`chamelion_cli.mapping.free_space`); :func:`resolve_free_space` finds
the file a run gates with, :class:`FreeSpaceLookup` answers for one scan's points.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import TYPE_CHECKING, Literal

import numpy as np

from chamelion_cli.mapping.free_space import FreeSpace, free_space_path, read_free_space
from chamelion_cli.types import Label

if TYPE_CHECKING:
    from chamelion_cli.detect.map_update import LogOddsMap

__all__ = [
    "FUSE_METHOD",
    "FUSE_TAU_MAP",
    "FreeSpaceLookup",
    "fold_fused_map",
    "fuse_p_change",
    "fused_map_confidence",
    "gate_unobserved",
    "resolve_free_space",
]

# The detector whose evidence is fused with the main one's.
FUSE_METHOD = "visibility"
# The gate and observation bounds of the fused visibility evidence: the visibility detector's own
# defaults in a run of its own (tau_map 0.5, bounds 0..1).
FUSE_TAU_MAP = 0.5


def fuse_p_change(p_change: np.ndarray, p_fused: np.ndarray, weight: float) -> np.ndarray:
    """Evidence fusion on the scan: ``(1 - weight) * p_change + weight * p_fused`` (float32)."""
    if weight == 0:
        return p_change
    w = np.float32(weight)
    return (1 - w) * p_change + w * p_fused


def fused_map_confidence(
    confidence: np.ndarray, map_points: np.ndarray, origin: np.ndarray, reach: float
) -> np.ndarray:
    """The fused detector's map confidence with the points farther than ``reach`` metres from the
    sensor ``origin`` set to 0 (``reach`` 0: unchanged).

    Why: a ray's verdict on a map point is only as good as the pose, and an angular pose error
    moves a far point by range x angle; cutting the see-through evidence at the network's own map
    reach (``map_max_range``) keeps part of the map F1 that pose noise costs with the whole crop,
    at almost no cost without pose noise (docs/benchmarks.md, "Solid-state changes in view, the
    fused map evidence's reach").
    """
    if reach <= 0:
        return confidence
    rel = np.asarray(map_points)[:, :3].astype(np.float64) - np.asarray(origin, dtype=np.float64)
    far = np.einsum("ij,ij->i", rel, rel) > reach * reach
    return np.where(far, np.float32(0), confidence).astype(np.float32)


def fold_fused_map(
    map_state: LogOddsMap, indices: np.ndarray, p_removed: np.ndarray, confidence: np.ndarray, weight: float
) -> int:
    """Evidence fusion on the map: the fused detector's observations of ``indices`` as a second
    update of ``map_state``, gated at :data:`FUSE_TAU_MAP`, unbounded, step scaled by ``weight``
    (``confidence`` already limited to the fusion's reach, see :func:`fused_map_confidence`)."""
    if weight == 0:
        return 0
    return map_state.update(
        indices, p_removed, confidence, weight=weight, tau=FUSE_TAU_MAP, bounds=(0.0, 1.0)
    )


def gate_unobserved(change: np.ndarray, in_free_space: np.ndarray) -> int:
    """The free-space gate, in place: a point called new that lies outside the mapping session's
    free space becomes static (nothing says it was not there). Returns how many were turned.

    ``in_free_space``: per point, whether it lies in that free space. Why: the prior map lists
    surfaces, not where the first session looked; a surface it never saw (behind a container that
    has since gone, outside a narrow solid-state cone) is no change
    (:mod:`chamelion_cli.mapping.free_space`; docs/benchmarks.md, "Free space of the mapping session").
    """
    turned = (change == Label.POSITIVE) & ~np.asarray(in_free_space, dtype=bool)
    change[turned] = Label.STATIC
    return int(np.count_nonzero(turned))


class FreeSpaceLookup:
    """Which of one scan's points lie in the mapping session's free space.

    Looked up on demand for the points asked about (the gate asks about those called new only, a
    few percent of a scan), or once for all of them with :meth:`resolve_all` (for replays that
    ask again and again; the scan's points are dropped then).
    """

    def __init__(self, free_space: FreeSpace, points_map: np.ndarray) -> None:
        self._free: FreeSpace | None = free_space
        self._points: np.ndarray | None = points_map
        self._all: np.ndarray | None = None

    def contains(self, select: np.ndarray) -> np.ndarray:
        """Per selected point (boolean mask or indices into the scan): inside the free space?"""
        if self._all is not None:
            return self._all[select]
        assert self._free is not None and self._points is not None
        return self._free.contains(self._points[select])

    def resolve_all(self) -> FreeSpaceLookup:
        """Look every point up now and keep only the answers; returns self."""
        if self._all is None:
            assert self._free is not None and self._points is not None
            self._all = self._free.contains(self._points)
            self._free = self._points = None
        return self


def resolve_free_space(
    map_path: str | os.PathLike[str],
    free_space: str | os.PathLike[str] | Literal[False] | None,
    map_digest: str | None = None,
) -> tuple[FreeSpace | None, Path | None]:
    """The free space a run gates with, and its file: ``None`` takes the file beside the map
    (``prior.free.npz`` for ``prior.pcd``, see :func:`~chamelion_cli.mapping.free_space.free_space_path`)
    when there is one, ``False`` none, a path that file (it must exist). Either file must name the
    bytes of ``map_path`` (:func:`~chamelion_cli.mapping.free_space.read_free_space`): a map beside
    another map's free space, or one from before the hash, is refused, never used. ``map_digest``:
    the SHA-256 of the map's bytes as the run read them (default: the file hashed now)."""
    if free_space is False:
        return None, None
    if free_space is None:
        path = free_space_path(map_path)
        if not path.is_file():
            return None, None
    else:
        path = Path(free_space)
    return read_free_space(path, map_path, map_digest=map_digest), path
