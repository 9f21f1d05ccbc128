"""LiDAR sensor models by name: beam patterns, range limits, noise, dropout and intensity.

Spinning sensors fire every beam of a column at once; columns go round the full circle (with a
small azimuth phase that changes from frame to frame, as a free-running motor does). The Livox-like
sensor follows the rosette of a two-prism (Risley) scanner, whose pattern never repeats: frame ``k``
continues the pattern where frame ``k-1`` stopped.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from chamelion_cli.errors import InputError

__all__ = ["SENSORS", "SensorModel", "get_sensor", "sensor_names"]


def _vlp32c_angles() -> tuple[float, ...]:
    # VLP-32C: dense around the horizon, sparse towards -25 / +15 degrees
    return (
        -25.0, -15.639, -11.31, -8.843, -7.254, -6.148, -5.333, -4.667, -4.0, -3.667, -3.333, -3.0,
        -2.667, -2.333, -2.0, -1.667, -1.333, -1.0, -0.667, -0.333, 0.0, 0.333, 0.667, 1.0, 1.333,
        1.667, 2.333, 3.333, 4.667, 7.0, 10.333, 15.0,
    )  # fmt: skip


def _hdl64_angles() -> tuple[float, ...]:
    # HDL-64E: upper block +2 .. -8.33 in 1/3 degree steps, lower block -8.83 .. -24.33 in 1/2 steps
    upper = [2.0 - i / 3.0 for i in range(32)]
    lower = [-8.83 - 0.5 * i for i in range(32)]
    return tuple(round(a, 3) for a in upper + lower)


def _uniform(lo: float, hi: float, n: int) -> tuple[float, ...]:
    return tuple(round(lo + (hi - lo) * i / (n - 1), 4) for i in range(n))


@dataclass(frozen=True)
class SensorModel:
    """A LiDAR model.

    ``pattern`` is ``spinning`` (``vertical_deg`` beams x ``columns`` azimuth steps per turn) or
    ``rosette`` (``points`` per frame in a circular field of view of ``fov_deg``, facing +x).
    Ranges are in metres; ``max_range`` is reached on a target of reflectivity ``ref_refl`` seen
    face-on, and shrinks as sqrt(reflectivity x cos incidence). ``range_sigma`` is the Gaussian
    range noise, ``dropout`` the base probability that a return is lost.
    """

    name: str
    description: str
    pattern: str
    vertical_deg: tuple[float, ...] = ()
    columns: int = 0
    points: int = 0
    fov_deg: float = 0.0
    max_range: float = 100.0
    min_range: float = 0.5
    range_sigma: float = 0.02
    dropout: float = 0.01
    ref_refl: float = 0.1
    rate_hz: float = 10.0

    @property
    def beams(self) -> int:
        """Number of beams (rows) of a spinning sensor; 1 for the rosette."""
        return len(self.vertical_deg) if self.pattern == "spinning" else 1

    @property
    def rays_per_frame(self) -> int:
        """Rays fired per frame."""
        return self.beams * self.columns if self.pattern == "spinning" else self.points

    def directions(self, frame: int) -> np.ndarray:
        """Unit ray directions (R, 3) float64 in the sensor frame for frame number ``frame``."""
        if self.pattern == "spinning":
            elev = np.radians(np.asarray(self.vertical_deg, float))
            # a free-running motor: each turn starts at a slightly different azimuth
            phase = ((frame * 0.6180339887498949) % 1.0) * 2.0 * math.pi / self.columns
            az = phase + 2.0 * math.pi * np.arange(self.columns) / self.columns
            # column-major order, as sensors packetise their firings
            ce = np.cos(elev)[None, :]
            out = np.empty((self.columns, len(elev), 3))
            out[..., 0] = np.cos(az)[:, None] * ce
            out[..., 1] = np.sin(az)[:, None] * ce
            out[..., 2] = np.broadcast_to(np.sin(elev)[None, :], (self.columns, len(elev)))
            return out.reshape(-1, 3)
        # Risley rosette: deflection = A (e^{i w1 t} + e^{i w2 t}) with counter-rotating prisms at
        # incommensurate rates, so the pattern keeps filling the field of view over time
        n = self.points
        t = (frame * n + np.arange(n)) / (n * self.rate_hz)
        half = math.radians(self.fov_deg) / 2.0
        w1 = 2.0 * math.pi * 127.3
        w2 = -2.0 * math.pi * 93.1
        a = half / 2.0
        dy = a * (np.cos(w1 * t) + np.cos(w2 * t))
        dz = a * (np.sin(w1 * t) + np.sin(w2 * t))
        theta = np.hypot(dy, dz)  # angle off the optical axis
        phi = np.arctan2(dz, dy)
        out = np.empty((n, 3))
        out[:, 0] = np.cos(theta)
        out[:, 1] = np.sin(theta) * np.cos(phi)
        out[:, 2] = np.sin(theta) * np.sin(phi)
        return out

    def rings(self) -> np.ndarray:
        """Beam index of each ray (R,) in :meth:`directions` order."""
        if self.pattern == "spinning":
            return np.tile(np.arange(self.beams, dtype=np.uint16), self.columns)
        return np.zeros(self.points, np.uint16)

    def measure(
        self,
        distance: np.ndarray,
        cos_inc: np.ndarray,
        refl: np.ndarray,
        rng: np.random.Generator,
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Turn true hit distances into returns: (keep mask, measured range, intensity float32).

        A return is kept when it hit something within the effective range, is not closer than
        ``min_range`` and survives dropout (more likely far away and on dark or grazing surfaces).
        """
        n = len(distance)
        strength = np.clip(refl * np.maximum(cos_inc, 0.02), 1e-4, None)
        eff_range = self.max_range * np.minimum(1.0, np.sqrt(strength / self.ref_refl))
        noise = rng.standard_normal(n)
        u = rng.random(n)
        speckle = rng.standard_normal(n)
        finite = np.isfinite(distance)
        d = np.where(finite, distance, 0.0)
        p_drop = self.dropout + 0.2 * (d / self.max_range) ** 2 + 0.05 * (strength < 0.02)
        keep = finite & (d >= self.min_range) & (d <= eff_range) & (u >= p_drop)
        rng_m = d + self.range_sigma * noise
        intensity = 255.0 * refl * (0.25 + 0.75 * np.clip(cos_inc, 0.0, 1.0)) * (1.0 + 0.05 * speckle)
        intensity = np.clip(intensity, 0.0, 255.0).astype(np.float32)
        return keep, rng_m, intensity

    def to_json(self) -> dict:
        """A JSON-ready description."""
        out = {
            "name": self.name,
            "description": self.description,
            "pattern": self.pattern,
            "rays_per_frame": self.rays_per_frame,
            "max_range_m": self.max_range,
            "min_range_m": self.min_range,
            "range_sigma_m": self.range_sigma,
            "dropout": self.dropout,
            "rate_hz": self.rate_hz,
        }
        if self.pattern == "spinning":
            out["beams"] = self.beams
            out["columns"] = self.columns
            out["vertical_deg"] = list(self.vertical_deg)
        else:
            out["fov_deg"] = self.fov_deg
        return out


SENSORS: dict[str, SensorModel] = {
    s.name: s
    for s in (
        SensorModel(
            "vlp16", "Velodyne VLP-16: 16 beams -15..+15 deg, 0.2 deg azimuth", "spinning",
            vertical_deg=_uniform(-15.0, 15.0, 16), columns=1800, max_range=100.0, range_sigma=0.02,
        ),
        SensorModel(
            "os1-32", "Ouster OS1-32 (1024x10 mode): 32 beams -22.5..+22.5 deg", "spinning",
            vertical_deg=_uniform(-22.5, 22.5, 32), columns=1024, max_range=120.0, range_sigma=0.02,
        ),
        SensorModel(
            "hdl32", "Velodyne HDL-32E: 32 beams -30.67..+10.67 deg, ~0.33 deg azimuth", "spinning",
            vertical_deg=_uniform(-30.67, 10.67, 32), columns=1084, max_range=100.0, range_sigma=0.02,
        ),
        SensorModel(
            "vlp32", "Velodyne VLP-32C: 32 beams -25..+15 deg (dense at the horizon), 0.33 deg azimuth",
            "spinning", vertical_deg=_vlp32c_angles(), columns=1084, max_range=200.0, range_sigma=0.03,
        ),
        SensorModel(
            "os1-64", "Ouster OS1-64 (1024x10 mode): 64 beams -22.5..+22.5 deg", "spinning",
            vertical_deg=_uniform(-22.5, 22.5, 64), columns=1024, max_range=120.0, range_sigma=0.02,
        ),
        SensorModel(
            "hdl64", "Velodyne HDL-64E: 64 beams +2..-24.3 deg, ~0.18 deg azimuth", "spinning",
            vertical_deg=_hdl64_angles(), columns=2000, max_range=120.0, range_sigma=0.02,
        ),
        SensorModel(
            "livox", "Livox Mid-70-like: non-repetitive rosette, 70.4 deg circular FOV, 10k points/frame",
            "rosette", points=10000, fov_deg=70.4, max_range=90.0, min_range=0.05, range_sigma=0.02,
            dropout=0.005,
        ),
        SensorModel(
            "livox-avia", "Livox Avia-like: non-repetitive rosette, 70.4 deg FOV, 24k points/frame",
            "rosette", points=24000, fov_deg=70.4, max_range=190.0, min_range=1.0, range_sigma=0.02,
            dropout=0.005,
        ),
    )
}  # fmt: skip
_ALIASES = {"vlp-16": "vlp16", "vlp-32c": "vlp32", "vlp32c": "vlp32", "hdl-32e": "hdl32",
            "hdl-64e": "hdl64", "os1_32": "os1-32", "os1_64": "os1-64", "mid70": "livox",
            "livox-mid70": "livox", "avia": "livox-avia"}  # fmt: skip


def sensor_names() -> list[str]:
    """The sensor names :func:`get_sensor` accepts (aliases left out)."""
    return list(SENSORS)


def get_sensor(name: str) -> SensorModel:
    """The sensor model called ``name`` (case-insensitive; a few aliases such as ``vlp-16``)."""
    key = name.strip().lower()
    key = _ALIASES.get(key, key)
    if key not in SENSORS:
        raise InputError(f"unknown sensor {name!r}; choose one of: {', '.join(SENSORS)}")
    return SENSORS[key]
