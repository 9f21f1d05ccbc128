"""What a recording or map holds, as a plain dict (``chamelion info`` renders it; ``--json`` dumps it).

:func:`inspect_path` reads headers only where it can (MCAP point clouds are parsed without
touching their point data; PCD maps and single KITTI scans are fully read for bounds and label
counts). Besides what a session can be (bags, MCAP, scan folders) it describes a single KITTI
``.bin`` scan and a KITTI sequence folder (``velodyne/`` beside ``poses.txt``), and says how to
read them.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

import numpy as np

from chamelion_cli.errors import ChamelionError, InputError, TopicError
from chamelion_cli.io.bags import PC2_TYPE, BagSource, classify_path, open_bag
from chamelion_cli.io.pointcloud2 import DATATYPE_NAMES

__all__ = ["inspect_path"]

LABEL_FIELD = "label"


def _stats(values: list[int]) -> dict[str, int]:
    if not values:
        return {"min": 0, "median": 0, "max": 0}
    a = np.asarray(values)
    return {"min": int(a.min()), "median": int(np.median(a)), "max": int(a.max())}


def _fields_of(cloud: Any) -> list[dict[str, Any]]:
    out = []
    for f in cloud.fields:
        out.append(
            {
                "name": f.name,
                "type": DATATYPE_NAMES.get(int(f.datatype), f"?{f.datatype}"),
                "count": max(int(f.count), 1),
            }
        )
    return out


def _cloud_topic(source: BagSource, topic: str) -> dict[str, Any]:
    frames: dict[str, int] = {}
    points: list[int] = []
    stamps: list[int] = []
    fields: list[dict[str, Any]] = []
    organized = bigendian = False
    for t, log_time, payload in source.read([topic]):
        cloud = source.cloud(t, payload)
        if not fields:
            fields = _fields_of(cloud)
        frames[cloud.frame_id] = frames.get(cloud.frame_id, 0) + 1
        points.append(int(cloud.width) * int(cloud.height))
        stamps.append(int(cloud.stamp_ns) or log_time)
        organized |= int(cloud.height) > 1
        bigendian |= bool(cloud.is_bigendian)
    rate = None
    if len(stamps) > 1 and stamps[-1] > stamps[0]:
        rate = round((len(stamps) - 1) / ((stamps[-1] - stamps[0]) / 1e9), 3)
    label = next((f for f in fields if f["name"] == LABEL_FIELD), None)
    return {
        "topic": topic,
        "messages": len(points),
        "frame_id": max(frames, key=lambda f: frames[f]) if frames else "",
        "frames": frames,
        "fields": fields,
        "points_per_message": _stats(points),
        "first_stamp_ns": stamps[0] if stamps else None,
        "last_stamp_ns": stamps[-1] if stamps else None,
        "rate_hz": rate,
        "organized": organized,
        "big_endian": bigendian,
        "ground_truth_labels": label is not None,
        "label_type": label["type"] if label else None,
    }


def _pose_topics(source: BagSource) -> list[dict[str, Any]]:
    from chamelion_cli.io.poses import pose_from_msg
    from chamelion_cli.io.session import find_pose_candidates

    out = []
    for topic in find_pose_candidates(source):
        info = source.topics[topic]
        first = last = None
        parent = child = ""
        n = 0
        for t, _, payload in source.read([topic]):
            s, parent, child, _ = pose_from_msg(info.msgtype, source.decode(t, payload))
            first = s if first is None else min(first, s)
            last = s if last is None else max(last, s)
            n += 1
        out.append(
            {
                "topic": topic,
                "type": info.msgtype,
                "messages": n,
                "frame_id": parent,
                "child_frame_id": child,
                "first_stamp_ns": first,
                "last_stamp_ns": last,
            }
        )
    return out


def _tf(source: BagSource) -> dict[str, Any] | None:
    from chamelion_cli.io.session import read_tf_tree

    tree = read_tf_tree(source)
    if tree is None:
        return None
    return {
        "topics": tree.description.split(" + "),
        "chains": tree.describe_chains(),
        "static_edges": sorted(f"{p} -> {c}" for c, (p, _) in tree.static.items()),
        "dynamic_edges": sorted(f"{p} -> {c}" for c, (p, _) in tree.dynamic.items()),
        "_tree": tree,
    }


def _auto_pose(path: Path, topic: str, map_frame: str, poses: Any) -> dict[str, Any]:
    from chamelion_cli.io.session import open_session

    try:
        with open_session(path, topic=topic, poses=poses, map_frame=map_frame) as s:
            return {"source": s.pose_source, "reason": None if s.pose_source != "none" else s.no_pose_reason}
    except ChamelionError as exc:
        if poses is not None:
            raise
        return {"source": None, "reason": str(exc)}


def _inspect_bag(path: Path, topic: str | None, map_frame: str, poses: Any) -> dict[str, Any]:
    with open_bag(path) as source:
        clouds = sorted(t for t, i in source.topics.items() if i.msgtype == PC2_TYPE)
        if topic is not None:
            if topic not in source.topics:
                listing = "".join(f"\n  --topic {t}" for t in clouds) or " (it has no PointCloud2 topic)"
                raise TopicError(f"{path}: no topic {topic}; PointCloud2 topics:{listing}")
            if source.topics[topic].msgtype != PC2_TYPE:
                raise TopicError(
                    f"{path}: topic {topic} is {source.topics[topic].msgtype}, "
                    "not sensor_msgs/msg/PointCloud2"
                )
            clouds = [topic]
        if not clouds:
            have = ", ".join(f"{t} ({i.msgtype})" for t, i in sorted(source.topics.items())) or "no topics"
            raise TopicError(f"{path}: no sensor_msgs/PointCloud2 topic (has {have})")
        start, end = source.start_ns, source.end_ns
        info: dict[str, Any] = {
            "path": str(path),
            "container": source.kind,
            "start_ns": start,
            "end_ns": end,
            "duration_s": round((end - start) / 1e9, 3) if start is not None and end is not None else 0.0,
            "messages": sum(i.count for i in source.topics.values()),
            "topics": [
                {"topic": t, "type": i.msgtype, "messages": i.count} for t, i in sorted(source.topics.items())
            ],
            "point_clouds": [_cloud_topic(source, t) for t in clouds],
            "pose_topics": _pose_topics(source),
            "metadata": dict(source.custom_metadata()),
        }
        tf = _tf(source)
    tree = tf.pop("_tree") if tf else None
    info["tf"] = tf
    for pc in info["point_clouds"]:
        frame = pc["frame_id"]
        pc["tf_resolves"] = bool(tree is not None and tree.resolves(map_frame, frame))
        pc["poses"] = _auto_pose(path, pc["topic"], map_frame, poses)
    info["map_frame"] = map_frame
    return info


def _inspect_folder(path: Path, poses: Any) -> dict[str, Any]:
    from chamelion_cli.io.folders import ScanFolder
    from chamelion_cli.io.pcd import read_pcd_header
    from chamelion_cli.io.session import open_session

    folder = ScanFolder(path)
    counts = []
    fields: list[dict[str, Any]] = []
    for f in folder.files:
        if f.suffix == ".bin":
            counts.append(f.stat().st_size // 16)
            fields = fields or [
                {"name": n, "type": "float32", "count": 1} for n in ("x", "y", "z", "intensity")
            ]
        else:
            h = read_pcd_header(f)
            counts.append(h.points)
            fields = fields or [
                {"name": n, "type": _pcd_type(t, s), "count": c}
                for n, s, t, c in zip(h.fields, h.sizes, h.types, h.counts, strict=True)
                if n != "_"
            ]
    with open_session(path, poses=poses) as s:
        pose = {"source": s.pose_source, "reason": None if s.pose_source != "none" else s.no_pose_reason}
    stamps = folder.stamps_ns
    return {
        "path": str(path),
        "container": f"folder of {len(folder)} {folder.format} scans",
        "start_ns": int(stamps[0]),
        "end_ns": int(stamps[-1]),
        "duration_s": round((int(stamps[-1]) - int(stamps[0])) / 1e9, 3),
        "stamps_from": folder.stamp_origin,
        "messages": len(folder),
        "topics": [],
        "point_clouds": [
            {
                "topic": None,
                "messages": len(folder),
                "frame_id": "lidar",
                "fields": fields,
                "points_per_message": _stats(counts),
                "ground_truth_labels": any(f["name"] == LABEL_FIELD for f in fields),
                "label_type": next((f["type"] for f in fields if f["name"] == LABEL_FIELD), None),
                "poses": pose,
            }
        ],
        "pose_topics": [],
        "tf": None,
        "metadata": {},
    }


def _pcd_type(t: str, size: int) -> str:
    return {"I": "int", "U": "uint", "F": "float"}[t] + str(8 * size)


def _inspect_pcd(path: Path) -> dict[str, Any]:
    from chamelion_cli.io.pcd import read_pcd, read_pcd_header

    h = read_pcd_header(path)
    m = read_pcd(path)
    finite = np.isfinite(m.points).all(axis=1)
    pts = m.points[finite]
    info: dict[str, Any] = {
        "path": str(path),
        "container": f"PCD map ({h.data})",
        "points": m.num_points,
        "finite_points": int(finite.sum()),
        "fields": [
            {"name": n, "type": _pcd_type(t, s), "count": c}
            for n, s, t, c in zip(h.fields, h.sizes, h.types, h.counts, strict=True)
            if n != "_"
        ],
        "bounds_min": [round(float(v), 3) for v in pts.min(axis=0)] if len(pts) else None,
        "bounds_max": [round(float(v), 3) for v in pts.max(axis=0)] if len(pts) else None,
        "ground_truth_labels": LABEL_FIELD in m.fields,
    }
    if LABEL_FIELD in m.fields:
        codes, n = np.unique(m.fields[LABEL_FIELD], return_counts=True)
        info["label_counts"] = {str(int(c)): int(k) for c, k in zip(codes, n, strict=True)}
    return info


def _pose_file_near(folder: Path) -> Path | None:
    """A poses file for the scans of ``folder``: inside it, beside it (a KITTI sequence's
    ``poses.txt`` next to ``velodyne/``), or KITTI odometry's ``poses/<sequence>.txt``."""
    from chamelion_cli.io.folders import POSE_FILE_NAMES

    for where in (folder, folder.parent):
        for name in POSE_FILE_NAMES:
            if (where / name).is_file():
                return where / name
    seq = folder.parent if folder.name == "velodyne" else folder
    odometry = seq.parent.parent / "poses" / f"{seq.name}.txt"  # dataset/sequences/00 -> dataset/poses/00.txt
    return odometry if odometry.is_file() else None


def _inspect_bin(path: Path) -> dict[str, Any]:
    """One KITTI ``.bin`` scan: its points, fields and bounds, and the folder it belongs to."""
    from chamelion_cli.io.folders import read_bin_scan

    points, _ = read_bin_scan(path)
    finite = np.isfinite(points).all(axis=1)
    pts = points[finite]
    scans = sum(1 for _ in path.parent.glob("*.bin"))
    pose_file = _pose_file_near(path.parent)
    return {
        "path": str(path),
        "container": "KITTI .bin scan (float32 x, y, z, intensity per point)",
        "points": len(points),
        "finite_points": int(finite.sum()),
        "fields": [{"name": n, "type": "float32", "count": 1} for n in ("x", "y", "z", "intensity")],
        "bounds_min": [round(float(v), 3) for v in pts.min(axis=0)] if len(pts) else None,
        "bounds_max": [round(float(v), 3) for v in pts.max(axis=0)] if len(pts) else None,
        "ground_truth_labels": False,
        "scan_folder": {
            "folder": str(path.parent),
            "scans": scans,
            "pose_file": None if pose_file is None else str(pose_file),
            "read_as": _read_as(path.parent, pose_file),
        },
    }


def _read_as(scans: Path, pose_file: Path | None) -> str:
    """How the commands read a folder of scans (it is a session; a single scan is not)."""
    if pose_file is None or pose_file.parent == scans:
        return f"chamelion build-map {scans} ..."
    return f"chamelion build-map {scans} --poses {pose_file} ..."


def _kitti_scans(path: Path) -> Path | None:
    """The ``velodyne/`` folder of a KITTI sequence folder, if ``path`` is one (and holds no
    session itself)."""
    velodyne = path / "velodyne"
    if not path.is_dir() or not velodyne.is_dir() or not any(velodyne.glob("*.bin")):
        return None
    own = any(any(path.glob(f"*.{ext}")) for ext in ("bin", "pcd", "mcap", "bag"))
    return None if own or (path / "metadata.yaml").exists() else velodyne


def _inspect_kitti(path: Path, scans: Path, poses: Any) -> dict[str, Any]:
    """A KITTI sequence: the scans of ``velodyne/`` with the poses file found beside them."""
    pose_file = Path(poses) if poses is not None else _pose_file_near(scans)
    info = _inspect_folder(scans, pose_file)
    info["path"] = str(path)
    info["container"] = f"KITTI sequence: velodyne/ holds {info['container'].removeprefix('folder of ')}"
    times = path / "times.txt"
    info["kitti"] = {
        "scans": str(scans),
        "pose_file": None if pose_file is None else str(pose_file),
        "times": str(times) if times.is_file() else None,
        "calib": str(path / "calib.txt") if (path / "calib.txt").is_file() else None,
        "labels": str(path / "labels") if (path / "labels").is_dir() else None,
        "read_as": _read_as(scans, pose_file),
    }
    return info


def inspect_path(
    path: str | os.PathLike[str],
    topic: str | None = None,
    map_frame: str = "map",
    poses: str | os.PathLike[str] | None = None,
) -> dict[str, Any]:
    """Describe a bag, MCAP, rosbag2 directory, split directory, scan folder, PCD map, KITTI
    ``.bin`` scan or KITTI sequence folder (``velodyne/`` + ``poses.txt``).

    Raises the same typed errors as :func:`~chamelion_cli.io.session.open_session`.
    """
    p = Path(path)
    if p.is_file() and p.suffix.lower() in (".pcd", ".bin"):
        if topic is not None:
            raise TopicError(f"{p}: is a {p.suffix.lower()[1:].upper()} file; --topic applies to bags only")
        return _inspect_pcd(p) if p.suffix.lower() == ".pcd" else _inspect_bin(p)
    kitti = _kitti_scans(p)
    if kitti is not None:
        if topic is not None:
            raise TopicError(f"{p}: is a KITTI sequence folder; --topic applies to bags only")
        return _inspect_kitti(p, kitti, poses)
    kind = classify_path(p)
    if kind == "folder":
        if topic is not None:
            raise TopicError(f"{p}: is a folder of scans; --topic applies to bags only")
        info = _inspect_folder(p, poses)
        near = _pose_file_near(p) if poses is None else None
        pose = info["point_clouds"][0]["poses"]
        if pose["source"] == "none" and near is not None and near.parent != p:
            pose["reason"] += f"; {near} lies beside it: pass --poses {near}"
        return info
    if kind not in ("ros1", "mcap", "rosbag2", "split-mcap", "split-ros1"):
        raise InputError(f"{p}: cannot inspect {kind}")
    return _inspect_bag(p, topic, map_frame, poses)
