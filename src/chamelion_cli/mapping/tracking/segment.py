"""One scan cut into ground, detections to track and the rest (rules: :class:`.config.SegmentConfig`)."""

from __future__ import annotations

from dataclasses import dataclass
from enum import IntEnum

import numpy as np

from chamelion_cli.geometry.cluster import Cluster, cluster_points, describe_clusters
from chamelion_cli.geometry.ground import GroundGrid, make_ground_segmenter
from chamelion_cli.mapping.removal import MapFrame
from chamelion_cli.mapping.tracking.config import SegmentConfig

__all__ = ["Owner", "Segmentation", "Segmenter"]


class Owner(IntEnum):
    """Where a point that no detection owns goes (the owner array's negative values)."""

    MAP = -1  # straight into the map: ground, points above max_object_height
    CLUSTERED = -2  # in a cluster not yet given to a detection (only while segmenting)
    STRAY = -3  # non-ground point in no cluster: into the map after the see-through test
    LARGE = -4  # in a cluster too large to track (a wall): static, but see-through tested


@dataclass
class Segmentation:
    """The segmented scan: per point its owner, and the detections with their points."""

    owner: np.ndarray  # (n,) int64: the index of the detection owning the point (>= 0), or an Owner
    height: np.ndarray  # (n,) height above the local ground (nan or inf where none is known)
    detections: list[Cluster]  # the clusters to track (boxes of their clustered points only)
    indices: list[np.ndarray]  # per detection: its points, the ones above the floor first
    body: list[int]  # per detection: how many of its points lie above the floor

    def of(self, owner: Owner) -> np.ndarray:
        """Indices of the points with this owner."""
        return np.flatnonzero(self.owner == owner)


class Segmenter:
    """Ground segmentation, clustering and attaching of low points, for one scan at a time."""

    def __init__(self, config: SegmentConfig) -> None:
        self.config = config
        self.ground = make_ground_segmenter(config.ground)

    def __call__(self, frame: MapFrame) -> Segmentation:
        """Segment one non-empty scan."""
        cfg = self.config
        pts = frame.points_map
        n = len(pts)
        # The segmenters want the ground below and z up: give them the scan in map-frame axes
        # centred on the sensor, so tilted mounts (handheld, forward-facing solid-state) work.
        seg = self.ground((pts - frame.origin).astype(np.float32))
        # Segmenters leave some ground out (and take the bottoms of objects in): points close
        # to the local ground height count as ground for clustering, so that ground left over
        # cannot join objects into one cluster ...
        h = GroundGrid(pts[seg], cfg.ground_cell).height(pts)
        ground = seg | (h < cfg.refine_height)
        # Above max_object_height (ceilings, canopies, upper storeys) nothing is tracked: those
        # points go straight into the map and cannot bridge people to the walls they pass.
        high = ~ground & np.isfinite(h) & (h > cfg.max_object_height)
        ng = np.flatnonzero(~ground & ~high)
        labels = self._cluster(pts[ng], np.linalg.norm(frame.points_sensor[ng], axis=1))
        clusters = describe_clusters(pts[ng], labels)
        # ... and the low points inside a cluster's box (feet, wheels) go with the cluster, so
        # they leave the map with it. Points right on the ground stay, but for those right under
        # a standing walker-sized object (its feet: see ``floor_margin``).
        attachable = np.flatnonzero(ground & (h > cfg.ground_tolerance) & np.isfinite(h))
        att_order = attachable[np.argsort(pts[attachable, 0])]
        att_x = pts[att_order, 0]
        floor = (
            np.flatnonzero(ground & (h <= cfg.ground_tolerance)) if cfg.floor_margin >= 0 else attachable[:0]
        )
        floor_order = floor[np.argsort(pts[floor, 0])]
        floor_x = pts[floor_order, 0]
        owner = np.full(n, Owner.MAP, np.int64)
        owner[ng[labels >= 0]] = Owner.CLUSTERED
        owner[ng[labels < 0]] = Owner.STRAY
        out = Segmentation(owner, h, [], [], [])
        for c in self._split_large(pts, ng, clusters):
            idx = ng[c.indices]
            if float(c.size[:2].max()) > cfg.max_track_side:
                owner[idx] = Owner.LARGE  # a wall: static whatever its centroid does
                continue
            m = cfg.attach_margin
            # A standing object takes the low points under it down to the ground, however far
            # below its lowest clustered point they are: far out the rings are half a metre
            # apart, and the feet of a walker are often a ring below the rest of it. An object
            # floating higher (a table top, a canopy) reaches only ``attach_below`` down.
            below = np.inf if float(h[idx].min()) <= cfg.attach_reach else cfg.attach_below
            lo = c.lo - np.array([m, m, below])
            hi = c.hi + np.array([m, m, 0.0])
            a, b = np.searchsorted(att_x, [lo[0], hi[0]])
            cand = att_order[a:b]
            cand = cand[
                (owner[cand] == Owner.MAP) & (pts[cand] >= lo).all(axis=1) & (pts[cand] <= hi).all(axis=1)
            ]
            if len(cand):
                idx = np.concatenate([idx, cand])
            n_body = len(idx)
            if below == np.inf and len(floor_x) and float(c.size[:2].max()) <= cfg.floor_max_side:
                # Feet flush with the floor (within ground_tolerance: far out, where the rings
                # are metres apart on the floor, a foot's points are all the floor there is)
                # go with a standing object too, from right under its box. Only walker-sized
                # ones: the axis-aligned box of a car going at an angle covers open floor.
                fm = cfg.floor_margin
                a, b = np.searchsorted(floor_x, [c.lo[0] - fm, c.hi[0] + fm])
                fc = floor_order[a:b]
                fp = pts[fc, :2]
                fc = fc[
                    (owner[fc] == Owner.MAP)
                    & (fp >= c.lo[:2] - fm).all(axis=1)
                    & (fp <= c.hi[:2] + fm).all(axis=1)
                ]
                if len(fc):
                    idx = np.concatenate([idx, fc])
            owner[idx] = len(out.detections)
            out.detections.append(c)
            out.indices.append(idx)
            out.body.append(n_body)
        return out

    def _cluster(self, pts: np.ndarray, ranges: np.ndarray) -> np.ndarray:
        """Cluster ids; beyond ``far_range`` with the coarser ``far_cell`` (rings spread apart)."""
        cfg = self.config
        if cfg.far_range is None or not (ranges >= cfg.far_range).any():
            return cluster_points(pts, cfg.cluster_cell, cfg.min_cluster_points)
        far = ranges >= cfg.far_range
        labels = np.full(len(pts), -1, np.int64)
        near_l = cluster_points(pts[~far], cfg.cluster_cell, cfg.min_cluster_points)
        far_l = cluster_points(pts[far], cfg.far_cell, cfg.min_cluster_points)
        labels[~far] = near_l
        offset = int(near_l.max()) + 1 if len(near_l) else 0
        labels[far] = np.where(far_l >= 0, far_l + offset, -1)
        return labels

    def _split_large(self, pts: np.ndarray, ng: np.ndarray, clusters: list[Cluster]) -> list[Cluster]:
        """Look inside clusters too large to track for person-sized things standing off them.

        Someone walking half a metre from a fence joins the fence's cluster at the clustering
        cell size. Each large cluster is clustered again at ``split_cell``; pieces that are
        compact and upright become clusters of their own, the rest stays one large cluster.
        """
        cfg = self.config
        if cfg.split_cell is None:
            return clusters
        out: list[Cluster] = []
        for c in clusters:
            if float(c.size[:2].max()) <= cfg.max_track_side:
                out.append(c)
                continue
            sub = cluster_points(pts[ng[c.indices]], cfg.split_cell, cfg.min_cluster_points)
            rest = np.ones(len(c.indices), bool)
            for piece in describe_clusters(pts[ng[c.indices]], sub):
                size = piece.size
                if float(size[:2].max()) <= cfg.split_max_side and float(size[2]) >= cfg.split_min_height:
                    out.append(Cluster(c.indices[piece.indices], piece.lo, piece.hi))
                    rest[piece.indices] = False
            if rest.any():
                keep = c.indices[rest]
                out.append(Cluster(keep, pts[ng[keep]].min(axis=0), pts[ng[keep]].max(axis=0)))
        return out
