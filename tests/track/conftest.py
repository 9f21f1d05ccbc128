"""The tiny sessions of the track tests: a simulated scenario of a few scans, and a site made of it.

The three sessions are the scenario's session_a (the prior), session_b (objects added and removed)
and session_b again: a third visit that finds the world as session 2 left it.
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

import pytest

from sites import site_outputs as _site_outputs

FRAMES = 10  # scans a session: detect confirms an insertion after 6 net sightings (insert_threshold)


@pytest.fixture(scope="session")
def tiny_scenario(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A scenario of FRAMES scans a session (read-only: shared by every track test)."""
    from chamelion_cli.sim import simulate_scenario

    out = tmp_path_factory.mktemp("track") / "scenario"
    simulate_scenario(out, frames=FRAMES, seed=0)
    return out


THREE = ("session_a", "session_b", "session_b")


def _track_args(scenario: Path, site: Path, *sessions: str, extra: tuple[str, ...] = ()) -> list[str]:
    """``chamelion track`` of the named sessions of ``scenario`` into ``site`` (fast detector, no removal)."""
    paths = [str(scenario / s) for s in sessions]
    return ["track", *paths, "-o", str(site), "--method", "visibility", "--hd-removal", "none", "-q", *extra]


@pytest.fixture(scope="session")
def track_args() -> Callable[..., list[str]]:
    """``track_args(scenario, site, *sessions, extra=())``: the arguments of a track run (fast detector)."""
    return _track_args


@pytest.fixture(scope="session")
def three() -> tuple[str, ...]:
    """The three sessions of the tests, by name in the scenario."""
    return THREE


@pytest.fixture(scope="session")
def reference_site(tiny_scenario: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The site of the three sessions, made in one uninterrupted run (read-only)."""
    from chamelion_cli.cli import run

    site = tmp_path_factory.mktemp("reference") / "site"
    assert run(_track_args(tiny_scenario, site, *THREE)) == 0
    return site


def _hidden(folder: Path) -> list[str]:
    return sorted(p.relative_to(folder).as_posix() for p in folder.rglob(".*"))


@pytest.fixture(scope="session")
def site_outputs() -> Callable[[Path], dict[str, str]]:
    """``site_outputs(site)``: what a site holds, by name, with the content that must not depend on
    how the run went (maps, free spaces, history, manifest without timings, report, runs' maps)."""
    return _site_outputs


@pytest.fixture(scope="session")
def hidden() -> Callable[[Path], list[str]]:
    """``hidden(folder)``: temporaries (dot entries) anywhere under ``folder``."""
    return _hidden
