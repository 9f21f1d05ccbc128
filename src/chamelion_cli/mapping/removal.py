"""High-dynamic removal methods behind one interface, found by name in a registry.

A method receives the scans one at a time as :class:`MapFrame` (points already cropped and in the
map frame) and decides what reaches the :class:`VoxelAccumulator`: it may hold points back (the
tracker keeps a track's points aside until the track is judged) or remove voxels afterwards (free
space carving). Add a method with::

    @register_removal
    class MyRemoval(HighDynamicRemoval):
        name = "mine"
        def add(self, frame): ...

A method with settings names their type in ``config_type`` and takes an instance of it as its
constructor's ``config`` (:func:`make_removal` passes it on).
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from dataclasses import dataclass, field
from typing import Any, ClassVar

import numpy as np

from chamelion_cli.mapping.accumulator import VoxelAccumulator

__all__ = [
    "REMOVAL_METHODS",
    "HighDynamicRemoval",
    "MapFrame",
    "NoRemoval",
    "RemovalStats",
    "make_removal",
    "register_removal",
]


@dataclass
class MapFrame:
    """One scan ready for mapping: its valid, cropped points in the sensor and the map frame."""

    index: int
    stamp_ns: int
    pose: np.ndarray  # (4, 4) sensor -> map
    points_sensor: np.ndarray  # (N, 3) float32
    points_map: np.ndarray  # (N, 3) float64
    labels: np.ndarray | None = None  # (N,) int64 ground truth, when carried
    intensity: np.ndarray | None = None  # (N,) float32, when the scan has it

    @property
    def origin(self) -> np.ndarray:
        """Sensor position in the map frame."""
        return self.pose[:3, 3]

    def subset(self, idx: np.ndarray) -> MapFrame:
        """The same frame restricted to some points."""
        return MapFrame(
            self.index,
            self.stamp_ns,
            self.pose,
            self.points_sensor[idx],
            self.points_map[idx],
            None if self.labels is None else self.labels[idx],
            None if self.intensity is None else self.intensity[idx],
        )


@dataclass
class RemovalStats:
    """What a method removed."""

    points_removed: int = 0
    voxels_removed: int = 0
    dynamic_tracks: int = 0
    static_tracks: int = 0
    extra: dict[str, Any] = field(default_factory=dict)


class HighDynamicRemoval(ABC):
    """Base of every high-dynamic removal method."""

    name: ClassVar[str] = ""
    #: whether the method finds static objects for the object database
    makes_objects: ClassVar[bool] = False
    #: the type of the settings the constructor takes as ``config`` (None: it takes none)
    config_type: ClassVar[type | None] = None

    def __init__(self, accumulator: VoxelAccumulator, **options: Any) -> None:
        if options:
            raise TypeError(f"{self.name}: unknown options {sorted(options)}")
        self.acc = accumulator
        self.stats = RemovalStats()

    @abstractmethod
    def add(self, frame: MapFrame) -> None:
        """Take one scan."""

    def finish(self) -> None:  # noqa: B027 - optional hook, most methods need nothing here
        """End of the session: commit or remove whatever is still pending."""

    def objects(self) -> list:
        """Static objects found (only methods with ``makes_objects``)."""
        return []


REMOVAL_METHODS: dict[str, type[HighDynamicRemoval]] = {}


def register_removal(cls: type[HighDynamicRemoval]) -> type[HighDynamicRemoval]:
    """Class decorator: make a method available by its ``name``."""
    if not cls.name:
        raise ValueError(f"{cls.__name__} has no name")
    REMOVAL_METHODS[cls.name] = cls
    return cls


def _load_builtin() -> None:
    # The built-in methods register themselves on import; imported lazily to keep
    # `chamelion --help` light and to avoid an import cycle with this module.
    from chamelion_cli.mapping import dufomap_removal, tracking  # noqa: F401


def make_removal(
    name: str, accumulator: VoxelAccumulator, config: object | None = None
) -> HighDynamicRemoval:
    """Instantiate a registered method by name, with its settings (None: its defaults).

    Raises ValueError for an unknown name and TypeError for settings of the wrong type.
    """
    _load_builtin()
    try:
        cls = REMOVAL_METHODS[name]
    except KeyError:
        raise ValueError(
            f"unknown high-dynamic removal {name!r}; choose one of {', '.join(sorted(REMOVAL_METHODS))}"
        ) from None
    if config is None:
        return cls(accumulator)
    if cls.config_type is None:
        raise TypeError(f"{name}: takes no settings, got a {type(config).__name__}")
    if not isinstance(config, cls.config_type):
        raise TypeError(
            f"{name}: settings must be a {cls.config_type.__name__}, got a {type(config).__name__}"
        )
    return cls(accumulator, config=config)


@register_removal
class NoRemoval(HighDynamicRemoval):
    """Keep everything: the plain accumulated map."""

    name = "none"

    def add(self, frame: MapFrame) -> None:
        self.acc.add(frame.points_map, frame.labels, scan=frame.index)
