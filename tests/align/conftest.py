"""Fixtures of the alignment tests: the toy yard of tests/worlds.py and its map."""

from __future__ import annotations

import pytest

from chamelion_cli.types import PriorMap
from worlds import ToyWorld


@pytest.fixture(scope="session")
def toy_world() -> ToyWorld:
    return ToyWorld()


@pytest.fixture(scope="session")
def toy_map(toy_world: ToyWorld) -> PriorMap:
    return toy_world.prior_map()
