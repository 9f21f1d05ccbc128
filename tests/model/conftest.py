"""Helpers for the model tests: small random sparse grids."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from chamelion_cli.model.sparse import quantize


def random_rows(rng: np.random.Generator, n: int, size: int, t_values=(0,), stride: int = 1) -> torch.Tensor:
    """Up to ``n`` unique (batch 0, x, y, z, t) rows in a size^3 cube (multiples of ``stride``)."""
    xyz = rng.integers(0, size, (n, 3)) * stride
    t = rng.choice(np.asarray(t_values), n)
    rows = np.c_[np.zeros(n, np.int64), xyz, t]
    return torch.from_numpy(np.unique(rows, axis=0))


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
