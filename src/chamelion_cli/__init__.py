"""chamelion: long-term LiDAR change detection and map maintenance.

The public Python API is importable from here; heavy modules load on first use so that importing
the package (and ``chamelion --help``) stays instant.
"""

from __future__ import annotations

import importlib
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    # What the lazy __getattr__ below resolves, spelled out for type checkers.
    from chamelion_cli.align.pipeline import AlignConfig as AlignConfig
    from chamelion_cli.align.pipeline import AlignmentResult as AlignmentResult
    from chamelion_cli.align.pipeline import align_session as align_session
    from chamelion_cli.detect.config import DetectConfig as DetectConfig
    from chamelion_cli.detect.pipeline import detect as detect
    from chamelion_cli.detect.rundir import RunSummary as RunSummary
    from chamelion_cli.io.pcd import read_pcd as read_pcd
    from chamelion_cli.io.pcd import write_pcd as write_pcd
    from chamelion_cli.io.session import open_session as open_session
    from chamelion_cli.mapping.build import BuildMapSummary as BuildMapSummary
    from chamelion_cli.mapping.build import build_map as build_map
    from chamelion_cli.mapping.object_db import load_object_db as load_object_db
    from chamelion_cli.score.compare import score_run as score_run
    from chamelion_cli.score.compare import score_runs as score_runs
    from chamelion_cli.score.map_cleaning import score_map_cleaning as score_map_cleaning
    from chamelion_cli.types import Label as Label
    from chamelion_cli.types import PriorMap as PriorMap
    from chamelion_cli.types import Scan as Scan

__version__ = "0.1.0"

# name -> module that defines it; resolved lazily by __getattr__.
_API = {
    "Scan": "chamelion_cli.types",
    "PriorMap": "chamelion_cli.types",
    "Label": "chamelion_cli.types",
    "open_session": "chamelion_cli.io.session",
    "read_pcd": "chamelion_cli.io.pcd",
    "write_pcd": "chamelion_cli.io.pcd",
    "build_map": "chamelion_cli.mapping.build",
    "BuildMapSummary": "chamelion_cli.mapping.build",
    "load_object_db": "chamelion_cli.mapping.object_db",
    "score_map_cleaning": "chamelion_cli.score.map_cleaning",
    "detect": "chamelion_cli.detect.pipeline",
    "DetectConfig": "chamelion_cli.detect.config",
    "RunSummary": "chamelion_cli.detect.rundir",
    "score_run": "chamelion_cli.score.compare",
    "score_runs": "chamelion_cli.score.compare",
    "align_session": "chamelion_cli.align.pipeline",
    "AlignmentResult": "chamelion_cli.align.pipeline",
    "AlignConfig": "chamelion_cli.align.pipeline",
}

__all__ = ["__version__", *_API]


def __getattr__(name: str) -> Any:
    module = _API.get(name)
    if module is None:
        raise AttributeError(f"module 'chamelion_cli' has no attribute {name!r}")
    return getattr(importlib.import_module(module), name)
