"""The detector protocol of ``chamelion detect`` and the registry of methods by name.

Protocol
--------
A detector is a plain class with a ``name`` and two methods::

    class MyDetector:
        name = "mine"

        def __init__(self, **options): ...            # detector-specific options (validated here)

        def prepare(self, prior_map: PriorMap, config: DetectConfig) -> None:
            '''Called once before the first frame. Cache all map-side work here
            (voxelization, k-d trees, kernel maps): the prior map never changes during a run.'''

        def detect(self, frame: FrameInput) -> DetectionOutput:
            '''Called once per scan, in input order.'''

The pipeline owns everything around it: reading, the map crop, the scan decision, the log-odds map
update and writing. A detector never reads files, never decides labels and never touches the map
state; it returns probabilities and confidences only:

* :class:`FrameInput` — one scan with its pose and the local map crop. ``points`` (N, 3) float32
  are all input points in the sensor frame and input order; ``valid`` (N,) marks the points to judge
  (finite and within [min_range, max_range]); ``pose`` 4x4 sensor->map; ``points_map`` (N, 3)
  float64 the same points in the map frame; ``map_indices`` (K,) int64 indices into the prior map
  of the local crop (unique, in no particular order): every prior point within ``max_range``
  (horizontally) and the height window, and possibly some up to the pipeline's crop slack (1.5 m)
  beyond, since the crop is reused while the sensor moves less than that — a detector must apply
  its own range test; ``map_points`` (K, 3) float32 those map points in the map frame;
  ``map_points_sensor`` (lazy, cached) the same in the sensor frame (a column-major view: call
  ``np.ascontiguousarray`` if row-major is needed); ``fields`` the other per-point input fields
  (``label`` is removed: inference never sees ground truth). Indices refer to the map handed to
  ``prepare`` (the prior map without non-finite points, if it had any; the pipeline maps results
  back to prior order).
* ``config`` (:class:`~chamelion_cli.detect.config.DetectConfig`): min/max range, crop height
  window, thresholds; detector options arrive in ``__init__``. A detector that keeps its options
  in a dataclass attribute ``options`` gets them recorded in run.json (see ``build_options``).
* :class:`DetectionOutput` — per scan point ``p_change`` (probability of a positive change) and
  ``confidence``; per local-map point (aligned with ``map_indices``) ``p_removed`` (probability
  that the map point is gone) and ``map_confidence``. All float32 in [0, 1]; values at invalid scan
  points are ignored.

What the confidences mean (the paper's cross-visibility, as the pipeline uses it):

* scan ``confidence`` — how far the prior map explains the point (the point lies on a surface seen
  in both domains). The pipeline calls a scan point a positive change iff ``p_change > tau_change``
  (0.5 unless the detector recommends another) and ``confidence < tau_scan``; so a point the map
  explains is never called new.
* ``map_confidence`` — how far this scan observed the map point's place (a return on it, or rays
  that passed through it). The map update folds ``p_removed`` in only where ``map_confidence >
  tau_map``; occluded or out-of-view map points must get a low confidence.

The learned detector (``learned.py``) fits as is: voxelize the map and build the map-side kernel maps in
``prepare`` (keyed by voxel so that a crop is a lookup, not a rebuild), and in ``detect`` voxelize
the scan, run the network on scan + cropped map voxels, and slice the class/confidence heads back
to ``points`` and ``map_indices``. Invalid scan points may get any value.

Registry
--------
``get_detector(name, **options)`` builds a detector by name. Built-in methods are modules of this
package listed in ``_BUILTIN`` and imported on first use; a third party can add one with the
``@register_detector`` decorator (and remove it with ``unregister_detector``).
:data:`DEFAULT_METHOD` (defined in the light package ``__init__`` so ``--help`` can show it) is
the one constant that says which method ``chamelion detect`` runs when none is named.
"""

from __future__ import annotations

import dataclasses
import importlib
from dataclasses import dataclass, field
from functools import cached_property
from typing import TYPE_CHECKING, Any, ClassVar, Protocol, TypeVar, runtime_checkable

import numpy as np

from chamelion_cli.detect.detectors import DEFAULT_METHOD
from chamelion_cli.errors import InputError

if TYPE_CHECKING:
    from _typeshed import DataclassInstance

    from chamelion_cli.detect.config import DetectConfig
    from chamelion_cli.types import PriorMap

__all__ = [
    "DEFAULT_METHOD",
    "DetectionOutput",
    "Detector",
    "FrameInput",
    "UnknownMethodError",
    "available_methods",
    "build_options",
    "get_detector",
    "register_detector",
    "unregister_detector",
]


# name -> module defining it; imported lazily so `chamelion --help` stays light.
_BUILTIN: dict[str, str] = {
    "occupancy": "chamelion_cli.detect.detectors.occupancy",
    "visibility": "chamelion_cli.detect.detectors.visibility",
    "chamelion": "chamelion_cli.detect.detectors.learned",
}
_REGISTRY: dict[str, type] = {}
_Options = TypeVar("_Options", bound="DataclassInstance")


class UnknownMethodError(InputError):
    """The requested detection method does not exist."""


@dataclass
class FrameInput:
    """One scan and its local map crop, as a detector sees it (see the module docstring)."""

    index: int
    stamp_ns: int
    frame_id: str
    points: np.ndarray
    valid: np.ndarray
    pose: np.ndarray
    points_map: np.ndarray
    map_indices: np.ndarray
    map_points: np.ndarray
    fields: dict[str, np.ndarray] = field(default_factory=dict)
    # The detector's anchor for this frame (FrameProcessor.advance; None: the detector keeps its own).
    anchor: np.ndarray | None = None

    @property
    def num_points(self) -> int:
        """Number of scan points (valid or not)."""
        return int(self.points.shape[0])

    @property
    def num_map_points(self) -> int:
        """Number of points in the local map crop."""
        return int(self.map_indices.shape[0])

    @property
    def origin(self) -> np.ndarray:
        """Sensor position in the map frame (3,)."""
        return self.pose[:3, 3]

    @cached_property
    def map_points_sensor(self) -> np.ndarray:
        """The local map points in the sensor frame, (K, 3) float32 (computed once, on demand)."""
        # R^T (p - t), written as (R^T @ P^T)^T: numpy's (N,3) @ (3,3) path is far slower here. In
        # float32, unlike geometry.transforms.transform_points (float64, other bits): the detectors'
        # outputs depend on these exact values.
        # The result is a Fortran-ordered view (columns contiguous), which is what per-axis math wants.
        rel = self.map_points - self.pose[:3, 3].astype(np.float32)
        rot_t = np.ascontiguousarray(self.pose[:3, :3].T, dtype=np.float32)
        sensor: np.ndarray = (rot_t @ rel.T).T
        return sensor


@dataclass
class DetectionOutput:
    """What a detector returns for one frame (see the module docstring)."""

    p_change: np.ndarray
    confidence: np.ndarray
    p_removed: np.ndarray
    map_confidence: np.ndarray

    def check(self, frame: FrameInput) -> DetectionOutput:
        """Validate shapes against the frame; returns self with float32 arrays clipped to [0, 1]."""
        n, k = frame.num_points, frame.num_map_points
        for name, size in (("p_change", n), ("confidence", n), ("p_removed", k), ("map_confidence", k)):
            arr = np.asarray(getattr(self, name), dtype=np.float32).reshape(-1)
            if arr.shape[0] != size:
                raise ValueError(f"detector output {name} has {arr.shape[0]} values, expected {size}")
            arr = np.clip(arr, 0.0, 1.0)  # a copy: the detector's arrays are never modified
            if not np.isfinite(arr.sum(dtype=np.float64)):  # one cheap pass; NaN only in buggy detectors
                arr[np.isnan(arr)] = 0.0
            setattr(self, name, arr)
        return self


@runtime_checkable
class Detector(Protocol):
    """What the pipeline calls; see the module docstring."""

    name: ClassVar[str]

    def prepare(self, prior_map: PriorMap, config: DetectConfig) -> None: ...

    def detect(self, frame: FrameInput) -> DetectionOutput: ...


def register_detector(cls: type) -> type:
    """Class decorator: make a detector available under ``cls.name``."""
    name = getattr(cls, "name", None)
    if not isinstance(name, str) or not name:
        raise TypeError("a detector class needs a non-empty string attribute `name`")
    _REGISTRY[name] = cls
    return cls


def unregister_detector(name: str) -> type | None:
    """Undo :func:`register_detector`: forget the detector called ``name``; returns its class, if any.

    For tests and plugins that add a detector for a while. A built-in method cannot be removed (its
    module registers it once, on import, so it would not come back).
    """
    if name in _BUILTIN:
        raise ValueError(f"{name!r} is a built-in detection method and cannot be unregistered")
    return _REGISTRY.pop(name, None)


def _load(name: str) -> type | None:
    if name in _REGISTRY:
        return _REGISTRY[name]
    module = _BUILTIN.get(name)
    if module is None:
        return None
    try:
        importlib.import_module(module)
    except ModuleNotFoundError as exc:
        if exc.name == module:  # that method is not built (yet); any other missing module is a bug
            return None
        raise
    return _REGISTRY.get(name)


def available_methods() -> list[str]:
    """Names of the methods that can be built here."""
    return sorted(n for n in {*_BUILTIN, *_REGISTRY} if _load(n) is not None)


def get_detector(name: str, **options: Any) -> Detector:
    """Build the detector called ``name`` with its options; raises UnknownMethodError."""
    cls = _load(name)
    if cls is None:
        raise UnknownMethodError(
            f"unknown detection method {name!r}; available: {', '.join(available_methods())}"
        )
    detector: Detector = cls(**options)
    return detector


def build_options(options_cls: type[_Options], options: dict[str, Any], method: str) -> _Options:
    """Build a detector's options dataclass from keyword options, as a typed error when one is unknown.

    String values (from the command line) are converted to the field's default's type.
    """
    known = {f.name: f for f in dataclasses.fields(options_cls)}
    unknown = sorted(set(options) - set(known))
    if unknown:
        raise InputError(
            f"unknown option(s) for method {method!r}: {', '.join(unknown)}; "
            f"known: {', '.join(sorted(known))}"
        )
    defaults = options_cls()
    values: dict[str, Any] = {}
    for key, value in options.items():
        default = getattr(defaults, key)
        if isinstance(value, str) and isinstance(default, bool):
            if value.lower() not in ("1", "0", "true", "false", "yes", "no", "on", "off"):
                raise InputError(f"option {key}={value!r} of method {method!r} is not a boolean")
            value = value.lower() in ("1", "true", "yes", "on")
        elif isinstance(value, str) and not isinstance(default, str):
            try:
                value = type(default)(float(value)) if isinstance(default, (int, float)) else value
            except ValueError as exc:
                raise InputError(f"option {key}={value!r} of method {method!r} is not a number") from exc
        values[key] = value
    try:
        return options_cls(**values)
    except (TypeError, ValueError) as exc:
        raise InputError(f"bad options for method {method!r}: {exc}") from exc
