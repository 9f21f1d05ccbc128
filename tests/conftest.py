"""Shared fixtures: real recordings (skipped where absent), small simulated scenarios, test detectors.

This folder goes on ``sys.path`` so that every test can ``from worlds import ...`` (the hand-built
test worlds, tests/worlds.py): with ``--import-mode=importlib`` pytest puts no test folder there.
"""

from __future__ import annotations

import sys
from pathlib import Path

import pytest

TESTS = Path(__file__).resolve().parent
if str(TESTS) not in sys.path:
    sys.path.insert(0, str(TESTS))

ROOT = TESTS.parent
REAL = ROOT.parent / "shared" / "data" / "real"


@pytest.fixture(scope="session")
def real_data() -> Path:
    """The folder of real recordings; skips the test where the shared data is absent."""
    if not REAL.is_dir():
        pytest.skip(f"real recordings not found at {REAL} (only present in the project workspace)")
    return REAL


@pytest.fixture(scope="session")
def small_scenario(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A small simulated site scenario (32-beam os1-32, 20 frames a session, seed 0), made once per worker.

    The directory holds session_a/, session_b/ (rosbag2 MCAP with a ground-truth `label` field),
    prior_map.pcd, prior_map_raw.pcd, poses_a.tum, poses_b.tum and scenario.json
    (see docs/simulate.md). Treat it as read-only: it is shared by every test of the worker.
    """
    from chamelion_cli.sim import simulate_scenario

    out = tmp_path_factory.mktemp("sim") / "site_os1-32_seed0"
    simulate_scenario(out, scene="site", sensor="os1-32", seed=0, frames=20)
    return out


@pytest.fixture(scope="session")
def small_office_scenario(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A small simulated office scenario (os1-32, 20 frames a session, seed 0, pose noise level 1).

    Like :func:`small_scenario`, plus poses_b_published.tum: session B's bag carries poses
    perturbed by a constant SE(3) offset (scenario.json ``pose_noise.offset_matrix``) and jitter.
    """
    from chamelion_cli.sim import simulate_scenario

    out = tmp_path_factory.mktemp("sim") / "office_os1-32_seed0_noise1"
    simulate_scenario(out, scene="office", sensor="os1-32", seed=0, frames=20, pose_noise=1.0)
    return out


@pytest.fixture
def registered_detector():
    """Register detector classes for one test: ``registered_detector(cls)`` registers ``cls`` and
    returns it; each is unregistered when the test ends, so no test leaks a detector into another."""
    from chamelion_cli.detect.detectors.base import register_detector, unregister_detector

    names: list[str] = []

    def register(cls: type) -> type:
        register_detector(cls)
        names.append(cls.name)
        return cls

    yield register
    for name in names:
        unregister_detector(name)
