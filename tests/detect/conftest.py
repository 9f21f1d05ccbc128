"""Fixtures of the detect tests: the change scene of tests/worlds.py (ground, walls, boxes, ray-cast)."""

from __future__ import annotations

import pytest

from worlds import ChangeScene, make_change_scene


@pytest.fixture(scope="module")
def scene() -> ChangeScene:
    """Map: ground, walls, an occluded box and a removed box; scans: the same with an added box."""
    return make_change_scene()
