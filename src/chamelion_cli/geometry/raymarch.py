# ruff: noqa: RUF046  (explicit int() keeps the numba kernel typed the same under any numba version)
"""The voxels a ray crosses before its return: the free space one scan observed.

A ray from the sensor to a return passed through empty space up to just before the return. This
module walks each ray in steps of half a voxel and lists the voxels it entered, stopping
``margin`` metres short of the return (the surface's own voxel is not free). Imports Numba at
import time; :mod:`chamelion_cli.mapping.free_space` imports it lazily, so ``chamelion --help``
never loads Numba. Why not open3d's or a ray-casting library's traversal: they index a dense grid
or a mesh, and what is needed here is the sparse set of crossed voxels of millions of rays.
"""

from __future__ import annotations

import math

import numpy as np

from chamelion_cli.geometry._jit import njit_cached

__all__ = ["crossed_voxels"]


# Serial on purpose (as the detector kernels): on the shared 2-core machines a parallel loop was
# slower end to end, and one scan's rays are a few milliseconds of work.
@njit_cached()
def _walk(origin, ends, voxel, step, margin, max_reach, out):
    n = ends.shape[0]
    w = 0
    for i in range(n):
        dx = ends[i, 0] - origin[0]
        dy = ends[i, 1] - origin[1]
        dz = ends[i, 2] - origin[2]
        length = math.sqrt(dx * dx + dy * dy + dz * dz)
        reach = min(length - margin, max_reach)
        if reach <= 0.0:
            continue
        ux, uy, uz = dx / length, dy / length, dz / length
        k = int(reach / step)
        px, py, pz = -(1 << 40), 0, 0
        for s in range(k + 1):
            t = s * step
            if t > reach:
                break
            cx = int(math.floor((origin[0] + ux * t) / voxel))
            cy = int(math.floor((origin[1] + uy * t) / voxel))
            cz = int(math.floor((origin[2] + uz * t) / voxel))
            # consecutive samples mostly fall in the same voxel: write each voxel once per ray
            if cx != px or cy != py or cz != pz:
                out[w, 0] = cx
                out[w, 1] = cy
                out[w, 2] = cz
                w += 1
                px, py, pz = cx, cy, cz
    return w


def crossed_voxels(
    origin: np.ndarray, ends: np.ndarray, voxel: float, margin: float, max_reach: float = np.inf
) -> np.ndarray:
    """Integer voxel coordinates (M, 3) int64, not deduplicated across rays, of the voxels the rays
    ``origin -> ends[i]`` (map frame, metres) enter before stopping ``margin`` short of the end, or
    ``max_reach`` from the origin, whichever comes first."""
    o = np.asarray(origin, dtype=np.float64).reshape(3)
    e = np.ascontiguousarray(ends, dtype=np.float64).reshape(-1, 3)
    if len(e) == 0:
        return np.zeros((0, 3), np.int64)
    step = 0.5 * voxel
    length = np.linalg.norm(e - o, axis=1)
    # one sample per half voxel plus the start: an upper bound on what a ray writes
    cap = int(np.sum(np.minimum(np.maximum(length - margin, 0.0), max_reach) // step + 1))
    out = np.empty((max(cap, 1), 3), np.int64)
    w = _walk(o, e, float(voxel), float(step), float(margin), float(max_reach), out)
    return out[:w]
