"""Typer options that several commands share: a session's cloud topic, poses, pose topic and map frame.

Each is an ``Annotated`` type; a command declares ``topic: Topic = None`` and gets the flag, the
type and the help text from here. A command whose option means something narrower (``info``'s
``--topic`` filters what is shown) keeps the flag and type but says so itself:
``topic: Annotated[str | None, topic_option("Only this PointCloud2 topic.")] = None``.
"""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Any

import typer

__all__ = [
    "MAP_FRAME",
    "MapFrame",
    "PoseTopic",
    "Poses",
    "RayAddress",
    "Topic",
    "Workers",
    "map_frame_option",
    "pose_topic_option",
    "poses_option",
    "topic_option",
]

MAP_FRAME = "map"  # the default --map-frame

TOPIC_HELP = "PointCloud2 topic (auto when only one)."
POSES_HELP = "Pose file (TUM or KITTI) of the session."
POSE_TOPIC_HELP = "Odometry / pose topic."
MAP_FRAME_HELP = "Map frame for /tf poses."


def topic_option(help: str = TOPIC_HELP) -> Any:
    """``--topic``: the session's PointCloud2 topic (``str | None``, default ``None``)."""
    return typer.Option("--topic", help=help)


def poses_option(help: str = POSES_HELP) -> Any:
    """``--poses``: a TUM or KITTI pose file (``Path | None``, default ``None``)."""
    return typer.Option("--poses", help=help)


def pose_topic_option(help: str = POSE_TOPIC_HELP) -> Any:
    """``--pose-topic``: the odometry or pose topic (``str | None``, default ``None``)."""
    return typer.Option("--pose-topic", help=help)


def map_frame_option(help: str = MAP_FRAME_HELP) -> Any:
    """``--map-frame``: the frame poses are looked up in (``str``, default :data:`MAP_FRAME`)."""
    return typer.Option("--map-frame", help=help)


Topic = Annotated[str | None, topic_option()]
Poses = Annotated[Path | None, poses_option()]
PoseTopic = Annotated[str | None, pose_topic_option()]
MapFrame = Annotated[str, map_frame_option()]


WORKERS_HELP = (
    "Ray workers that infer the scans (1: in this process, no Ray). Output identical either way. "
    "Needs the extra: pip install 'chamelion-cli[cluster]'."
)
RAY_ADDRESS_HELP = "Ray cluster to run the workers on (`ray start --head` prints it). Default: a local one."

# --workers N and --ray-address ADDRESS (detect, track, batch)
Workers = Annotated[int, typer.Option("--workers", min=1, help=WORKERS_HELP)]
RayAddress = Annotated[str | None, typer.Option("--ray-address", help=RAY_ADDRESS_HELP, show_default=False)]
