"""The effective configuration of one detect run (what run.json and the bag metadata record)."""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field, fields
from typing import Any

from chamelion_cli.detect.map_update import MapUpdateConfig
from chamelion_cli.errors import InputError

__all__ = ["RECOMMENDABLE", "DetectConfig"]

# The DetectConfig fields a detector may recommend values for (the learned model's checkpoint
# records them); the pipeline uses them where the caller gave none.
RECOMMENDABLE = ("tau_scan", "tau_change", "tau_map", "obs_min", "obs_max", "fuse_scan", "fuse_map")


@dataclass
class DetectConfig:
    """Options of the streaming loop that every detector sees.

    Ranges are in metres from the sensor. ``min_range``/``max_range`` bound the scan points that
    are judged (others are 255) and the map crop. ``crop_z_min``/``crop_z_max`` is the height window
    of the map crop relative to the sensor (map frame z). ``tau_scan``, ``tau_change``: a scan
    point is a positive change iff ``p_change > tau_change`` and ``confidence < tau_scan`` (the
    paper's rule has ``tau_change`` 0.5, the class head's argmax). ``tau_map``, ``prior``,
    ``clamp_min``/``clamp_max``, ``obs_min``/``obs_max``: the log-odds map update
    (:mod:`chamelion_cli.detect.map_update`).
    ``fuse_scan``, ``fuse_map``: evidence fusion with the ``visibility`` detector run on the same
    frame (:mod:`chamelion_cli.detect.pipeline`): a scan point's P(change) becomes
    ``(1 - fuse_scan) * p + fuse_scan * p_visibility``, and the visibility detector's confident map
    observations are folded into the same log-odds filter with weight ``fuse_map`` (0, 0: off),
    only for map points within ``fuse_map_range`` of the sensor (0: no limit).
    ``publish_every``: also publish the updated map every K scans (0: only at the end).
    ``options``: detector-specific options, validated by the detector.
    """

    method: str = ""
    min_range: float = 0.5
    max_range: float = 50.0
    crop_z_min: float = -10.0
    crop_z_max: float = 10.0
    tau_scan: float = 0.5
    tau_change: float = 0.5
    tau_map: float = 0.5
    prior: float = 0.4
    clamp_min: float | None = -2.0
    clamp_max: float | None = 3.5
    obs_min: float = 0.0
    obs_max: float = 1.0
    fuse_scan: float = 0.0
    fuse_map: float = 0.0
    fuse_map_range: float = 20.0
    publish_every: int = 0
    options: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        if not (0.0 <= self.min_range < self.max_range) or not math.isfinite(self.max_range):
            raise InputError(f"need 0 <= min_range < max_range < inf, got {self.min_range}, {self.max_range}")
        if self.crop_z_min >= self.crop_z_max:
            raise InputError("crop_z_min must be below crop_z_max")
        for name in ("tau_scan", "tau_change", "tau_map"):
            value = getattr(self, name)
            if not 0.0 <= value <= 1.0:
                raise InputError(f"{name} must be in [0, 1], got {value}")
        if not 0.0 <= self.fuse_scan <= 1.0:
            raise InputError(f"fuse_scan must be in [0, 1], got {self.fuse_scan}")
        if not (math.isfinite(self.fuse_map) and 0.0 <= self.fuse_map <= 10.0):
            raise InputError(f"fuse_map must be in [0, 10], got {self.fuse_map}")
        if not (math.isfinite(self.fuse_map_range) and self.fuse_map_range >= 0.0):
            raise InputError(f"fuse_map_range must be >= 0 m (0: no limit), got {self.fuse_map_range}")
        if self.publish_every < 0:
            raise InputError("publish_every must be >= 0")
        try:
            self.map_update()
        except ValueError as exc:
            raise InputError(str(exc)) from exc

    def map_update(self) -> MapUpdateConfig:
        """The log-odds filter options."""
        return MapUpdateConfig(
            prior=self.prior,
            tau_map=self.tau_map,
            clamp_min=self.clamp_min,
            clamp_max=self.clamp_max,
            obs_min=self.obs_min,
            obs_max=self.obs_max,
        )

    def to_dict(self) -> dict[str, Any]:
        """Plain JSON-ready dict."""
        return asdict(self)

    @classmethod
    def split_kwargs(cls, kwargs: dict[str, Any]) -> tuple[dict[str, Any], dict[str, Any]]:
        """Split keyword options into (pipeline options, detector options)."""
        names = {f.name for f in fields(cls)} - {"options", "method"}
        mine = {k: v for k, v in kwargs.items() if k in names}
        rest = {k: v for k, v in kwargs.items() if k not in names}
        return mine, rest
