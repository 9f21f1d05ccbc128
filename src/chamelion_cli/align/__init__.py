"""Multi-session alignment: odometry, initial alignment and per-scan registration to the prior map.

Public API: :func:`align_session` (-> :class:`AlignmentResult`), the streaming
:class:`SessionAligner`, :class:`AlignConfig`, :func:`poses_fit_map` (are a session's poses in
the map frame?), :func:`register_pair` (two scans), :func:`write_tum`.
"""

from __future__ import annotations

from chamelion_cli.align.cloud import MapIndex
from chamelion_cli.align.odometry import KissOdometry, Open3dOdometry, make_odometry, register_pair
from chamelion_cli.align.output import write_report, write_tum
from chamelion_cli.align.pipeline import (
    AlignConfig,
    AlignmentResult,
    InitialAlignment,
    ScanAlignment,
    SessionAligner,
    align_session,
    parse_initial_pose,
    poses_fit_map,
)

__all__ = [
    "AlignConfig",
    "AlignmentResult",
    "InitialAlignment",
    "KissOdometry",
    "MapIndex",
    "Open3dOdometry",
    "ScanAlignment",
    "SessionAligner",
    "align_session",
    "make_odometry",
    "parse_initial_pose",
    "poses_fit_map",
    "register_pair",
    "write_report",
    "write_tum",
]
