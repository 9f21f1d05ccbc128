"""The batch tests' inputs: a tiny simulated scenario, manifests over it, and sites made by ``track``
alone to compare a batch's sites with.

Sites use the fast detector and no high-dynamic removal (as the track tests do); the sessions are
the scenario's session_a and session_b in different orders, so each site's chain is its own.
"""

from __future__ import annotations

import shutil
from collections.abc import Callable
from pathlib import Path
from types import SimpleNamespace

import pytest

from sites import site_outputs

FRAMES = 10  # scans a session, as tests/track uses: enough for detect to confirm an insertion
OPTIONS = {"method": "visibility", "hd_removal": "none"}  # track's keywords
HEADER = 'method = "visibility"\nhd-removal = "none"\n'  # the same, as a manifest writes them
# The sites of the 3-site batch: name -> its sessions (names in the scenario), in order.
SITES = {
    "north": ("session_a", "session_b"),
    "south": ("session_b", "session_a"),
    "east": ("session_a", "session_a"),
}


@pytest.fixture(scope="session")
def scenario(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A scenario of FRAMES scans a session (read-only: shared by every batch test)."""
    from chamelion_cli.sim import simulate_scenario

    out = tmp_path_factory.mktemp("batch") / "scenario"
    simulate_scenario(out, frames=FRAMES, seed=0)
    return out


def manifest_text(scenario: Path, output: str, sites: dict[str, tuple[str, ...]]) -> str:
    """A manifest of ``sites`` (session names in ``scenario``, or paths) into ``output``."""
    lines = [f'output = "{output}"', HEADER]
    for name, sessions in sites.items():
        paths = ", ".join(f'"{(scenario / s).as_posix()}"' for s in sessions)
        lines += ["[[site]]", f'name = "{name}"', f"sessions = [{paths}]", ""]
    return "\n".join(lines)


@pytest.fixture(scope="session")
def reference_sites(scenario: Path, tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    """Each site of SITES made by ``track`` alone (read-only)."""
    from chamelion_cli.track import SessionInput, track

    root = tmp_path_factory.mktemp("reference")
    out = {}
    for name, sessions in SITES.items():
        track(root / name, [SessionInput(scenario / s) for s in sessions], **OPTIONS)
        out[name] = root / name
    return out


def mtimes(folder: Path) -> dict[str, int]:
    """Every file under ``folder`` with its modification time (ns)."""
    return {p.relative_to(folder).as_posix(): p.stat().st_mtime_ns for p in folder.rglob("*") if p.is_file()}


def corrupt_copy(scenario: Path, dest: Path) -> Callable[[], None]:
    """Write a corrupt MCAP at ``dest`` (the first third of session_b's recording: no footer) and
    return the function that puts the whole recording there (the fix)."""
    good = next((scenario / "session_b").glob("*.mcap"))
    dest.write_bytes(good.read_bytes()[: good.stat().st_size // 3])
    return lambda: shutil.copyfile(good, dest)


@pytest.fixture(scope="session")
def kit() -> SimpleNamespace:
    """The helpers and constants above, for the test modules (a conftest is not importable by name)."""
    return SimpleNamespace(
        SITES=SITES,
        OPTIONS=OPTIONS,
        manifest_text=manifest_text,
        site_outputs=site_outputs,
        mtimes=mtimes,
        corrupt_copy=corrupt_copy,
    )
