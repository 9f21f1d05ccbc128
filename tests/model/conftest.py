"""Fixtures of the model tests: small random sparse grids (tests/worlds.py), one torch thread."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from chamelion_cli.model.sparse import quantize
from worlds import random_rows


@pytest.fixture
def rng() -> np.random.Generator:
    return np.random.default_rng(1234)


@pytest.fixture
def make_coords(rng):
    def make(n: int, size: int, t_values=(0,)):
        coords, _ = quantize(random_rows(rng, n, size, t_values))
        return coords

    return make


@pytest.fixture(autouse=True)
def _one_torch_thread():
    """One intra-op thread per test process: CI runs two xdist workers on two cores, and an
    oversubscribed OpenMP pool was measured 10x slower here. Tests that compare thread counts set
    them explicitly."""
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)
