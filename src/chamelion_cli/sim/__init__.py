"""`chamelion simulate`: synthetic multi-session LiDAR scenarios with ground truth.

Public API: :func:`simulate_scenario` (write a scenario directory), :func:`simulate_chain` (write
a scenario of N sessions), :func:`build_scenario`, :func:`build_chain` and :func:`simulate_session`
(in memory), the world model (:class:`World`, :class:`RayCaster`) and
the sensor models (:func:`get_sensor`). Importing this package does not import numba; the ray
caster compiles (and caches) its kernels on first use.
"""

from __future__ import annotations

from chamelion_cli.sim.chain_writer import simulate_chain
from chamelion_cli.sim.scenario import Frame, Scenario, build_scenario, simulate_session
from chamelion_cli.sim.sensors import SENSORS, SensorModel, get_sensor, sensor_names
from chamelion_cli.sim.sessions import Chain, build_chain
from chamelion_cli.sim.world import Instance, RayCaster, World
from chamelion_cli.sim.writer import simulate_scenario

__all__ = [
    "SENSORS",
    "Chain",
    "Frame",
    "Instance",
    "RayCaster",
    "Scenario",
    "SensorModel",
    "World",
    "build_chain",
    "build_scenario",
    "get_sensor",
    "sensor_names",
    "simulate_chain",
    "simulate_scenario",
    "simulate_session",
]
