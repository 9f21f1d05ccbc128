"""The detect output bag (a rosbag2 directory with MCAP storage, built on :class:`BagWriter`).

Layout of a run directory (``docs/data-contract.md``)::

    RUN_DIR/
      bag/                 rosbag2 (metadata.yaml + .mcap): ros2 bag play RUN_DIR/bag, or open in Foxglove
        /chamelion/scans   sensor_msgs/PointCloud2 per input scan, input points in input order, fields
                           x y z [intensity] change(uint8) confidence(f32) p_change(f32) rgb(f32 packed)
        /chamelion/map     sensor_msgs/PointCloud2 in the map frame: prior points in prior order with
                           change(uint8: 0 kept, 2 removed) p_removed(f32) rgb; at the end (and every K scans)
        /tf                map -> sensor pose used for each scan
        metadata           ``chamelion.config``: the effective configuration as JSON
      map_updated.pcd, map_labels.pcd, frames.csv, run.json

Readers (:func:`find_run_bag`, :func:`read_run_scans`) find predictions by content, not by our topic
names, so runs of other tools that follow the data contract score too: the scans topic is the
PointCloud2 topic with a ``change`` field whose frame is not the map frame.
"""

from __future__ import annotations

import json
import os
from collections.abc import Iterator, Mapping
from pathlib import Path
from typing import Any

import numpy as np

from chamelion_cli.errors import InputError
from chamelion_cli.types import Label

__all__ = [
    "MAP_TOPIC",
    "SCANS_TOPIC",
    "RunBagWriter",
    "change_colors",
    "find_run_bag",
    "read_run_scans",
]

SCANS_TOPIC = "/chamelion/scans"
MAP_TOPIC = "/chamelion/map"
BAG_DIRNAME = "bag"

# rgb per change code: static grey, positive change red, negative change blue, unknown dark grey.
_COLORS = {
    int(Label.STATIC): (170, 170, 170),
    int(Label.POSITIVE): (230, 40, 40),
    int(Label.NEGATIVE): (40, 90, 230),
    int(Label.HIGH_DYNAMIC): (240, 200, 40),
    int(Label.UNKNOWN): (70, 70, 70),
}


def change_colors(change: np.ndarray) -> np.ndarray:
    """PCL-style packed rgb (0x00RRGGBB as uint32 bits in a float32) per change code."""
    lut = np.full(256, (70 << 16) | (70 << 8) | 70, dtype=np.uint32)
    for code, (r, g, b) in _COLORS.items():
        lut[code] = (r << 16) | (g << 8) | b
    return lut[np.asarray(change, dtype=np.uint8)].view(np.float32)


class RunBagWriter:
    """Writes annotated scans, the updated map, poses and the configuration; a context manager.

    Atomic like :class:`BagWriter`: nothing appears at ``path`` unless the ``with`` block ends cleanly.
    """

    def __init__(self, path: str | os.PathLike[str], map_frame: str = "map", overwrite: bool = False) -> None:
        from chamelion_cli.io.bagwriter import BagWriter

        self.path = Path(path)
        self.map_frame = map_frame
        self._bag = BagWriter(self.path, overwrite=overwrite)

    def __enter__(self) -> RunBagWriter:
        self._bag.__enter__()
        return self

    def __exit__(self, *exc: Any) -> None:
        self._bag.__exit__(*exc)

    def write_scan(
        self,
        stamp_ns: int,
        frame_id: str,
        points: np.ndarray,
        change: np.ndarray,
        confidence: np.ndarray,
        p_change: np.ndarray,
        intensity: np.ndarray | None = None,
    ) -> None:
        """One annotated scan: all input points (sensor frame, input order)."""
        fields: dict[str, np.ndarray] = {
            "x": points[:, 0],
            "y": points[:, 1],
            "z": points[:, 2],
        }
        if intensity is not None:
            fields["intensity"] = intensity
        fields["change"] = np.asarray(change, dtype=np.uint8)
        fields["confidence"] = np.asarray(confidence, dtype=np.float32)
        fields["p_change"] = np.asarray(p_change, dtype=np.float32)
        fields["rgb"] = change_colors(change)
        self._bag.write_pointcloud2(SCANS_TOPIC, stamp_ns, frame_id, fields)

    def write_pose(self, stamp_ns: int, frame_id: str, pose: np.ndarray) -> None:
        """The map -> sensor transform used for a scan, on /tf."""
        self._bag.write_tf(stamp_ns, [(self.map_frame, frame_id, pose)])

    def write_map(self, stamp_ns: int, points: np.ndarray, change: np.ndarray, p_removed: np.ndarray) -> None:
        """The updated map: every prior point in prior order with change (0/2) and p_removed."""
        fields = {
            "x": points[:, 0],
            "y": points[:, 1],
            "z": points[:, 2],
            "change": np.asarray(change, dtype=np.uint8),
            "p_removed": np.asarray(p_removed, dtype=np.float32),
            "rgb": change_colors(change),
        }
        self._bag.write_pointcloud2(MAP_TOPIC, stamp_ns, self.map_frame, fields)

    def set_config(self, config: Mapping[str, Any]) -> None:
        """The effective configuration, as JSON under the metadata key ``chamelion.config``."""
        self._bag.set_metadata("chamelion.config", json.dumps(config, sort_keys=True, default=str))


def find_run_bag(run_dir: str | os.PathLike[str]) -> Path:
    """The bag of a run directory: ``RUN_DIR/bag``, else RUN_DIR itself if it is a bag, else the one
    sub-directory (or ``.mcap`` file) that holds one."""
    run = Path(run_dir)
    if not run.is_dir():
        raise InputError(f"{run}: no such run directory")
    if (run / BAG_DIRNAME / "metadata.yaml").is_file():
        return run / BAG_DIRNAME
    if (run / "metadata.yaml").is_file():
        return run
    mcaps = sorted(run.glob("*.mcap"))
    if len(mcaps) == 1:
        return mcaps[0]
    candidates = sorted(p.parent for p in run.glob("*/metadata.yaml"))
    if len(candidates) == 1:
        return candidates[0]
    if not candidates:
        raise InputError(f"{run}: no run bag found (expected {run / BAG_DIRNAME}/metadata.yaml)")
    raise InputError(
        f"{run}: several bags found ({', '.join(c.name for c in candidates)}); cannot tell the run bag"
    )


def read_run_scans(
    run_dir: str | os.PathLike[str], map_frame: str = "map", topic: str | None = None
) -> Iterator[tuple[int, int, np.ndarray]]:
    """Yield ``(index, stamp_ns, change)`` of each annotated scan of a run, in bag order.

    The topic is ``topic`` if given, else ours if present, else the only PointCloud2 topic with a
    ``change`` field not in ``map_frame``.
    """
    from chamelion_cli.io.session import open_session

    bag = find_run_bag(run_dir)
    chosen = topic or _pick_scans_topic(bag, map_frame)
    session = open_session(bag, topic=chosen, require_poses=False)
    for scan in session:
        change = scan.fields.get("change")
        if change is None:
            raise InputError(f"{bag}: topic {chosen} has no `change` field; not a detect run")
        yield scan.index, scan.stamp_ns, np.asarray(change).reshape(-1)


def _pick_scans_topic(bag: Path, map_frame: str) -> str:
    from chamelion_cli.io.bags import PC2_TYPE, open_bag
    from chamelion_cli.io.pointcloud2 import decode_pointcloud2

    source = open_bag(bag)
    try:
        topics = [t for t, info in source.topics.items() if info.msgtype == PC2_TYPE and info.count > 0]
        if SCANS_TOPIC in topics:
            return SCANS_TOPIC
        cands = []
        for t in topics:
            for topic, _log_time, payload in source.read([t]):
                cloud = source.cloud(topic, payload)
                _, fields, _ = decode_pointcloud2(cloud)
                if "change" in fields and cloud.frame_id != map_frame:
                    cands.append(t)
                break
    finally:
        source.close()
    if len(cands) == 1:
        return cands[0]
    if not cands:
        raise InputError(
            f"{bag}: no PointCloud2 topic with a `change` field in a sensor frame; not a detect run"
        )
    raise InputError(f"{bag}: several candidate scan topics ({', '.join(cands)}); pass --topic")
