"""Shared fixtures: the real recordings in ../shared/data/real (skipped where absent)."""

from __future__ import annotations

from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
REAL = ROOT.parent / "shared" / "data" / "real"


@pytest.fixture(scope="session")
def real_data() -> Path:
    """The folder of real recordings; skips the test where the shared data is absent."""
    if not REAL.is_dir():
        pytest.skip(f"real recordings not found at {REAL} (only present in the project workspace)")
    return REAL
