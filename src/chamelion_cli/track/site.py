"""The site directory of ``chamelion track``: its layout and its manifest, ``site.json``.

A site is one place mapped over many sessions (docs/data-contract.md, "Site directory"):

- ``site.json``: the manifest: the chamelion version, the site's options, the sessions in order
  with their inputs, each one's status and output names. It is rewritten atomically after every
  finished step, so it always says how far the site got; it is also what marks a folder as a site
  (what ``track --force`` may replace).
- ``map_1.pcd`` + ``map_1.free.npz``: the prior built from session 1.
- ``session_K/``: the detect run of session K against ``map_{K-1}`` (K >= 2).
- ``map_K.pcd`` + ``map_K.free.npz``: the map after session K.
- ``history.npz`` + ``history.csv``: per voxel of the union of the maps, when it appeared and went.
- ``report.md`` + ``bev_K.png``: the timeline.

A session goes through the steps of :data:`STEPS` in order; its ``status`` is the last step done.
"""

from __future__ import annotations

import json
import os
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

from chamelion_cli.errors import InputError
from chamelion_cli.io.atomic import atomic_write_text, dir_marker

__all__ = [
    "FORMAT",
    "MANIFEST",
    "SITE_MARKER",
    "STEPS",
    "VERSION",
    "SessionEntry",
    "SiteManifest",
    "SiteOptions",
    "read_manifest",
    "write_manifest",
]

FORMAT = "chamelion-site"
VERSION = 1
MANIFEST = "site.json"

# What ``track --force`` may replace: a folder holding a site manifest.
SITE_MARKER = dir_marker("a chamelion site", MANIFEST)

# The steps of one session, in order: "pending" (nothing done), "detected" (session_K/ written;
# session 1 has no detect run and skips it), "mapped" (map_K.pcd and its free space in place),
# "done" (history, picture and report updated).
STEPS = ("pending", "detected", "mapped", "done")


@dataclass(frozen=True)
class SiteOptions:
    """The options of a site, fixed when it is made: every session is built and detected alike.

    ``voxel``, ``hd_removal``, ``free_voxel``: build-map's, for the prior of session 1 (``voxel``
    is also the history's voxel). ``method`` and ``detect_options``: the detector of every later
    session and its options. ``map_frame``: the frame poses are looked up in.
    """

    voxel: float
    hd_removal: str
    free_voxel: float
    method: str
    detect_options: dict[str, Any] = field(default_factory=dict)
    map_frame: str = "map"

    def to_dict(self) -> dict[str, Any]:
        """Plain JSON-ready dict."""
        return asdict(self)


@dataclass
class SessionEntry:
    """One session of a site: where it is read from, how far it got, what it wrote.

    ``input``, ``poses``: absolute paths; ``topic``, ``pose_topic``: as given. ``status``: one of
    :data:`STEPS`. ``outputs``: names inside the site (``run``, ``map``, ``free_space``,
    ``picture``; absent until written, ``free_space`` None where the map has none). ``stats``: what
    the session changed (``map_points``, ``appeared``, ``removed``, and detect's ``num_pc``,
    ``num_removed``, ``pose_source`` for K >= 2).
    """

    index: int
    input: str
    topic: str | None = None
    poses: str | None = None
    pose_topic: str | None = None
    status: str = "pending"
    outputs: dict[str, Any] = field(default_factory=dict)
    stats: dict[str, Any] = field(default_factory=dict)

    def reached(self, step: str) -> bool:
        """Whether the session has done ``step`` (one of :data:`STEPS`)."""
        return STEPS.index(self.status) >= STEPS.index(step)

    def same_input(self, other: SessionEntry) -> bool:
        """Whether ``other`` reads the same recording the same way (status and outputs aside)."""
        keys = ("input", "topic", "poses", "pose_topic")
        return all(getattr(self, k) == getattr(other, k) for k in keys)

    @property
    def map_name(self) -> str:
        """``map_K.pcd``."""
        return f"map_{self.index}.pcd"

    @property
    def free_name(self) -> str:
        """``map_K.free.npz``."""
        return f"map_{self.index}.free.npz"

    @property
    def run_name(self) -> str:
        """``session_K`` (only sessions after the first have a run)."""
        return f"session_{self.index}"

    @property
    def picture_name(self) -> str:
        """``bev_K.png``."""
        return f"bev_{self.index}.png"


@dataclass
class SiteManifest:
    """``site.json``: the site's options and sessions."""

    options: SiteOptions
    sessions: list[SessionEntry]
    version: str = ""  # the chamelion that last wrote the manifest

    def to_dict(self) -> dict[str, Any]:
        """Plain JSON-ready dict (what ``site.json`` holds)."""
        return {
            "format": FORMAT,
            "version": VERSION,
            "chamelion": self.version,
            "options": self.options.to_dict(),
            "sessions": [asdict(s) for s in self.sessions],
        }

    def pending(self) -> list[SessionEntry]:
        """The sessions not done yet, in order."""
        return [s for s in self.sessions if s.status != "done"]


def write_manifest(site: str | os.PathLike[str], manifest: SiteManifest) -> Path:
    """Write ``SITE/site.json`` atomically (the whole manifest, replacing the previous one)."""
    from chamelion_cli import __version__

    manifest.version = __version__
    path = Path(site) / MANIFEST
    atomic_write_text(path, json.dumps(manifest.to_dict(), indent=1) + "\n")
    return path


def read_manifest(site: str | os.PathLike[str]) -> SiteManifest:
    """Read ``SITE/site.json``; :class:`InputError` if it is missing, damaged or of another format."""
    path = Path(site) / MANIFEST
    if not path.is_file():
        raise InputError(f"{site} is not a chamelion site (no {MANIFEST})")
    try:
        data = json.loads(path.read_text())
        if data.get("format") != FORMAT:
            raise InputError(f"{path} is not a chamelion site manifest")
        if data.get("version") != VERSION:
            found = data.get("version")
            raise InputError(f"{path}: site format version {found}, this chamelion reads {VERSION}")
        options = SiteOptions(**data["options"])
        sessions = [SessionEntry(**s) for s in data["sessions"]]
    except InputError:
        raise
    except (OSError, ValueError, KeyError, TypeError) as exc:
        raise InputError(f"cannot read {path} (damaged: {exc})") from None
    for i, entry in enumerate(sessions, start=1):
        if entry.index != i or entry.status not in STEPS:
            why = f"entry {i}: index {entry.index}, {entry.status!r}"
            raise InputError(f"{path}: damaged session list ({why})")
    return SiteManifest(options, sessions, str(data.get("chamelion", "")))
