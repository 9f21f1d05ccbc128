"""``dufomap``: free-space carving by ray casting (DUFOMap, Duberg et al. 2024, pip ``dufomap``).

Every scan is integrated into DUFOMap's octree (rays from the sensor to each point mark space as
seen-free); at the end, map voxels that lie in space some ray saw free are removed. Points go into
the accumulator as they come; only the final classification removes voxels.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from chamelion_cli.mapping.accumulator import VoxelAccumulator
from chamelion_cli.mapping.removal import HighDynamicRemoval, MapFrame, register_removal

__all__ = ["DufomapRemoval"]


@register_removal
class DufomapRemoval(HighDynamicRemoval):
    """DUFOMap ray casting; parameters as in its paper (v = map voxel, d_s = 0.2 m, d_p = 1).

    d_p = 1 is the paper's and its reference code's default; d_p = 2 (this method's first
    default) leaves far more of the moved space unknown: DA 0.41 -> 0.53 on simulate's scenes.
    """

    name = "dufomap"

    def __init__(
        self,
        accumulator: VoxelAccumulator,
        resolution: float | None = None,
        d_s: float = 0.2,
        d_p: int = 1,
        num_threads: int = 0,
        **options: Any,
    ) -> None:
        super().__init__(accumulator, **options)
        from dufomap import dufomap

        res = float(resolution) if resolution else accumulator.voxel
        self._dufo = dufomap(res, d_s, d_p, num_threads=num_threads)

    def add(self, frame: MapFrame) -> None:
        if len(frame.points_map) == 0:
            return
        self.acc.add(frame.points_map, frame.labels, scan=frame.index)
        pts = np.ascontiguousarray(frame.points_map, dtype=np.float32)
        self._dufo.run(pts, np.asarray(frame.pose, np.float64), cloud_transform=False)

    def finish(self) -> None:
        ids = self.acc.alive_ids()
        if len(ids) == 0:
            return
        self._dufo.oncePropagateCluster(if_propagate=True, if_cluster=False)
        centroids = np.ascontiguousarray(self.acc.centroids(ids), dtype=np.float32)
        dynamic = self._dufo.segment(centroids, np.eye(4), cloud_transform=False).astype(bool)
        before = self.acc.points_removed
        self.stats.voxels_removed = self.acc.remove_voxels(ids[dynamic])
        self.stats.points_removed = self.acc.points_removed - before
