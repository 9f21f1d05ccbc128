"""Test-only hooks: stop a command at a named point so that a test can kill it exactly there.

Set ``CHAMELION_TEST_PAUSE_AT`` to a point's name and ``CHAMELION_TEST_PAUSE_FILE`` to a path:
when the command reaches :func:`pause_point` with that name it writes its process id to the file
and sleeps (at most :data:`MAX_PAUSE_S`, then goes on), so the test can send it a signal at a
known moment instead of guessing a delay. Unset (every real run) it does nothing. Only the kill
tests set these variables; no user-facing behaviour depends on them.

Points: ``build-map:before-writes`` (the map and its free space computed, neither written yet),
``build-map:between-writes`` (the map is written, its free space not yet),
``build-map:after-writes`` (both written, the command not yet finished).
``detect:scan:K`` (scan K, counted from 0, decided and about to be written),
``track:K:STEP`` (session K's step STEP, ``mapped``, ``detected`` or ``done``, recorded in
``site.json``), ``track:K:map-written`` (``map_K.pcd`` in place, its free space not yet).
"""

from __future__ import annotations

import os
import time
from pathlib import Path

__all__ = ["MAX_PAUSE_S", "PAUSE_AT", "PAUSE_FILE", "pause_point"]

PAUSE_AT = "CHAMELION_TEST_PAUSE_AT"
PAUSE_FILE = "CHAMELION_TEST_PAUSE_FILE"
MAX_PAUSE_S = 60.0  # a test that forgot to kill the process does not leave it behind for long


def pause_point(name: str) -> None:
    """Pause here when a test asked for ``name`` (see the module docstring); else return at once."""
    if os.environ.get(PAUSE_AT) != name:
        return
    marker = os.environ.get(PAUSE_FILE)
    if marker:
        Path(marker).write_text(f"{os.getpid()}\n")
    deadline = time.monotonic() + MAX_PAUSE_S
    while time.monotonic() < deadline:
        time.sleep(0.05)
