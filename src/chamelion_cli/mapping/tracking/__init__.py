"""``tracking``: high-dynamic removal by multi-object tracking (the default of ``build-map``).

- ``config.py`` — :class:`TrackingConfig`, one frozen section per stage, each listing its rules.
- ``segment.py`` — one scan into ground, detections and the rest (:class:`Segmentation`, :class:`Owner`).
- ``mot.py`` — multi-object tracking of the detections (Kalman + Hungarian).
- ``evidence.py`` — free-space votes on where moving-looking tracks were.
- ``voter.py`` — :class:`SeeThroughVoter`: per point, was its place seen through before or after.
- ``verdicts.py`` — the verdict rules as pure functions.
- ``transient.py`` — passers-by in long-lived static tracks.
- ``parts.py`` — what is held between scans: a scan's points per track, a live track's state.
- ``object_records.py`` — static tracks as objects of the object database.
- ``method.py`` — :class:`TrackingRemoval`, the orchestrator.
"""

from chamelion_cli.mapping.tracking.config import (
    EvidenceConfig,
    ObjectConfig,
    ProbeConfig,
    SegmentConfig,
    TrackConfig,
    TrackingConfig,
    TransientConfig,
)
from chamelion_cli.mapping.tracking.method import TrackingRemoval
from chamelion_cli.mapping.tracking.mot import MultiObjectTracker, Track, TrackerConfig
from chamelion_cli.mapping.tracking.segment import Owner, Segmentation, Segmenter
from chamelion_cli.mapping.tracking.voter import SeeThroughVoter

__all__ = [
    "EvidenceConfig",
    "MultiObjectTracker",
    "ObjectConfig",
    "Owner",
    "ProbeConfig",
    "SeeThroughVoter",
    "SegmentConfig",
    "Segmentation",
    "Segmenter",
    "Track",
    "TrackConfig",
    "TrackerConfig",
    "TrackingConfig",
    "TrackingRemoval",
    "TransientConfig",
]
