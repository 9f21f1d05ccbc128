"""The batch manifest (``MANIFEST.toml``): where the sites go, their options, and each one's sessions.

::

    output = "sites"                  # the output root: one site directory per [[site]] in it
    method = "visibility"             # options every site shares, named as `chamelion track` names them
    hd-removal = "none"
    opt = { tol_abs = 0.2 }           # detector options (or ["tol_abs=0.2"], as --opt takes them)

    [[site]]
    name = "north"                    # the site's folder: OUTPUT/north
    sessions = ["north/week1.mcap", "north/week2.mcap"]

    [[site]]
    name = "yard"
    voxel = 0.2                       # a site's own value replaces the shared one
    sessions = [
      "yard/week1",
      { path = "yard/week2.bag", poses = "yard/week2.tum", topic = "/points" },
    ]

Keys: the top level takes ``output`` (required), ``site`` (the sites, at least one), the site
options (:data:`OPTION_KEYS`) and the session defaults ``topic`` and ``pose-topic``; a site takes
``name``, ``sessions`` and the same options and defaults; a session is a path or a table of
``path``, ``poses``, ``topic``, ``pose-topic``. A dash and an underscore in a key are the same.
Relative paths are read from the manifest's folder. :func:`read_batch_manifest` checks everything
before any site runs and raises one-line :class:`~chamelion_cli.errors.InputError` naming the
manifest, the site and the key.
"""

from __future__ import annotations

import importlib
import os
import re
import sys
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from chamelion_cli.errors import InputError
from chamelion_cli.track import SessionInput

__all__ = ["OPTION_KEYS", "BatchManifest", "SiteSpec", "read_batch_manifest"]

# The site options, by their command-line name, and the keyword of `track` each one is.
OPTION_KEYS = {
    "method": "method",
    "opt": "detect_options",
    "voxel": "voxel",
    "hd-removal": "hd_removal",
    "free-voxel": "free_voxel",
    "map-frame": "map_frame",
}
# How the sessions are read, when a session does not say.
SESSION_DEFAULTS = ("topic", "pose-topic")
TOP_KEYS = ("output", "site", *OPTION_KEYS, *SESSION_DEFAULTS)
SITE_KEYS = ("name", "sessions", *OPTION_KEYS, *SESSION_DEFAULTS)
SESSION_KEYS = ("path", "poses", "topic", "pose-topic")

# A site's name is its folder under the output root: one path component, no hidden names.
_NAME = re.compile(r"[A-Za-z0-9][A-Za-z0-9._-]*")
RECORD = "batch.json"  # the batch's own record in the output root (run.py), never a site's name


@dataclass(frozen=True)
class SiteSpec:
    """One site of the manifest: its name, its sessions in order (absolute paths), and the options
    given for it (``track``'s keywords; what is not given takes the defaults of a new site)."""

    name: str
    sessions: tuple[SessionInput, ...]
    options: dict[str, Any] = field(default_factory=dict)


@dataclass(frozen=True)
class BatchManifest:
    """A read and checked manifest: its own path, the output root, the sites in manifest order."""

    path: Path
    output: Path
    sites: tuple[SiteSpec, ...]

    def site_dir(self, site: SiteSpec) -> Path:
        """Where ``site``'s directory is: ``OUTPUT/NAME``."""
        return self.output / site.name


class _Where:
    """Builds the one-line errors: the manifest, then the site, then the key."""

    def __init__(self, manifest: Path, *parts: str) -> None:
        self.manifest = manifest
        self.parts = parts

    def at(self, *more: str) -> _Where:
        return _Where(self.manifest, *self.parts, *more)

    def error(self, message: str) -> InputError:
        return InputError(": ".join([str(self.manifest), *self.parts, message]))


def _toml() -> Any:
    # tomllib is in the standard library from Python 3.11; 3.10 installs its backport (pyproject.toml)
    return importlib.import_module("tomllib" if sys.version_info >= (3, 11) else "tomli")


def read_batch_manifest(path: str | os.PathLike[str]) -> BatchManifest:
    """Read and check ``path``; raises :class:`InputError` on the first thing wrong with it."""
    path = Path(path)
    if not path.is_file():
        raise InputError(f"batch manifest not found: {path}")
    toml = _toml()
    try:
        data = toml.loads(path.read_text(encoding="utf-8"))
    except toml.TOMLDecodeError as exc:
        raise InputError(f"{path}: not valid TOML: {_one_line(exc)}") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise InputError(f"cannot read the batch manifest {path}: {_one_line(exc)}") from None
    where = _Where(path)
    base = path.resolve().parent
    top = _keys(data, TOP_KEYS, where)
    if "output" not in top:
        raise where.error('no output root: add output = "FOLDER" (where the site directories go)')
    output = _path(top["output"], base, where.at(top.key("output")))
    if output.exists() and not output.is_dir():
        raise where.at(top.key("output")).error(f"{output} is a file, not a folder")
    shared = _options(top, where)
    defaults = _session_defaults(top, where)
    if "site" not in top:
        raise where.error("no sites: add a [[site]] table with a name and its sessions")
    tables = top["site"]
    if not isinstance(tables, list) or not tables:
        raise where.at(top.key("site")).error("expected [[site]] tables, one a site")
    sites: list[SiteSpec] = []
    seen: dict[str, str] = {}
    for number, table in enumerate(tables, start=1):
        site = _site(table, number, base, where, shared, defaults)
        folded = site.name.casefold()  # folders differing only in case are one on some file systems
        if folded in seen:
            raise where.error(f"duplicate site name {site.name!r} (sites {seen[folded]} and {number})")
        seen[folded] = str(number)
        sites.append(site)
    return BatchManifest(path.resolve(), output, tuple(sites))


class _Table:
    """A TOML table with its keys folded (a dash and an underscore alike), keeping how each was written."""

    def __init__(self, values: dict[str, Any], written: dict[str, str]) -> None:
        self.values = values
        self.written = written

    def __contains__(self, key: str) -> bool:
        return key in self.values

    def __getitem__(self, key: str) -> Any:
        return self.values[key]

    def key(self, key: str) -> str:
        return self.written[key]


def _keys(data: Any, allowed: tuple[str, ...], where: _Where) -> _Table:
    if not isinstance(data, Mapping):
        raise where.error(f"expected a table, got {_kind(data)}")
    values: dict[str, Any] = {}
    written: dict[str, str] = {}
    for key, value in data.items():
        folded = key.replace("_", "-")
        if folded not in allowed:
            raise where.at(key).error(f"unknown key (known here: {', '.join(allowed)})")
        if folded in values:
            raise where.at(key).error(f"given twice (as {written[folded]!r} and {key!r})")
        values[folded] = value
        written[folded] = key
    return _Table(values, written)


def _site(
    table: Any,
    number: int,
    base: Path,
    where: _Where,
    shared: dict[str, Any],
    defaults: dict[str, Any],
) -> SiteSpec:
    named = table.get("name") if isinstance(table, Mapping) else None
    at = where.at(f"site {named!r}" if isinstance(named, str) and named else f"site {number}")
    keys = _keys(table, SITE_KEYS, at)
    if "name" not in keys:
        raise at.error('no name: every site needs name = "NAME" (its folder under the output root)')
    name = keys["name"]
    if not isinstance(name, str) or not _NAME.fullmatch(name) or name.casefold() == RECORD:
        raise at.at(keys.key("name")).error(
            f"{name!r} is not a site name (letters, digits, '.', '_', '-'; not starting with '.', "
            f"not {RECORD!r}): it is the site's folder"
        )
    options = {**shared, **_options(keys, at)}
    if "method" in options or "detect_options" in options:
        _check_detector(options, at)  # with the site's method: a shared opt may be for it
    defaults = {**defaults, **_session_defaults(keys, at)}
    if "sessions" not in keys:
        raise at.error('no sessions: add sessions = ["PATH", ...] (in the order they were recorded)')
    listed = keys["sessions"]
    key = keys.key("sessions")
    if not isinstance(listed, list):
        raise at.at(key).error(f"expected a list of sessions, got {_kind(listed)}")
    if not listed:
        raise at.at(key).error("empty: a site needs at least one session")
    sessions = tuple(_session(item, base, at.at(f"{key}[{i}]"), defaults) for i, item in enumerate(listed))
    return SiteSpec(name, sessions, options)


def _session(item: Any, base: Path, at: _Where, defaults: dict[str, Any]) -> SessionInput:
    if isinstance(item, str):
        item = {"path": item}
    keys = _keys(item, SESSION_KEYS, at)
    if "path" not in keys:
        raise at.error('no path: a session table needs path = "RECORDING"')
    path = _path(keys["path"], base, at.at(keys.key("path")))
    if not path.exists():
        raise at.at(keys.key("path")).error(f"session not found: {path}")
    poses = None
    if "poses" in keys:
        poses = _path(keys["poses"], base, at.at(keys.key("poses")))
        if not poses.is_file():
            raise at.at(keys.key("poses")).error(f"poses file not found: {poses}")
    read = {**defaults, **_session_defaults(keys, at)}
    return SessionInput(path, topic=read.get("topic"), poses=poses, pose_topic=read.get("pose_topic"))


def _session_defaults(keys: _Table, at: _Where) -> dict[str, Any]:
    out = {}
    for key in SESSION_DEFAULTS:
        if key in keys:
            out[key.replace("-", "_")] = _text(keys[key], at.at(keys.key(key)))
    return out


def _options(keys: _Table, at: _Where) -> dict[str, Any]:
    """The site options in ``keys`` as ``track``'s keywords, each checked."""
    out: dict[str, Any] = {}
    for key, keyword in OPTION_KEYS.items():
        if key not in keys:
            continue
        value, here = keys[key], at.at(keys.key(key))
        if key in ("voxel", "free-voxel"):
            if isinstance(value, bool) or not isinstance(value, (int, float)):
                raise here.error(f"expected a number (metres), got {_kind(value)}")
            if value < 0 or (key == "voxel" and value == 0):
                raise here.error(f"must be {'above' if key == 'voxel' else 'at least'} 0, got {value}")
            out[keyword] = float(value)
        elif key == "opt":
            out[keyword] = _detector_options(value, here)
        else:
            out[keyword] = _text(value, here)
            if key == "hd-removal":
                _check_removal(value, here)
    return out


def _detector_options(value: Any, at: _Where) -> dict[str, str]:
    """``opt``: a table of KEY = VALUE or a list of "KEY=VALUE", as the strings ``--opt`` passes, so
    that a site made by ``chamelion track --opt`` and one made here record the same options."""
    out: dict[str, str] = {}
    if isinstance(value, Mapping):
        items = list(value.items())
    elif isinstance(value, list):
        items = []
        for item in value:
            key, sep, text = item.partition("=") if isinstance(item, str) else ("", "", "")
            if not sep or not key.strip():
                raise at.error(f'expected "KEY=VALUE" items, got {item!r}')
            items.append((key, text.strip()))
    else:
        raise at.error(f'expected a table of KEY = VALUE or a list of "KEY=VALUE", got {_kind(value)}')
    for key, item in items:
        if isinstance(item, bool):
            item = "true" if item else "false"
        elif isinstance(item, (int, float)):
            item = repr(item)
        elif not isinstance(item, str):
            raise at.at(key).error(f"expected a string, number or boolean, got {_kind(item)}")
        out[key.strip().replace("-", "_")] = item
    return out


def _check_detector(options: dict[str, Any], at: _Where) -> None:
    """The method exists and takes the options (building the detector is cheap; it loads no model)."""
    from chamelion_cli.detect.config import DetectConfig
    from chamelion_cli.detect.detectors.base import get_detector
    from chamelion_cli.errors import ChamelionError

    method = options.get("method") or DetectConfig.default("method")
    try:
        get_detector(method, **options.get("detect_options", {}))
    except ChamelionError as exc:
        raise at.error(str(exc)) from None


def _check_removal(name: str, at: _Where) -> None:
    from chamelion_cli.mapping.removal import REMOVAL_METHODS, _load_builtin

    _load_builtin()
    if name not in REMOVAL_METHODS:
        raise at.error(
            f"unknown high-dynamic removal {name!r}; choose one of {', '.join(sorted(REMOVAL_METHODS))}"
        )


def _text(value: Any, at: _Where) -> str:
    if not isinstance(value, str) or not value.strip():
        raise at.error(f"expected a non-empty string, got {_kind(value)}")
    return value


def _path(value: Any, base: Path, at: _Where) -> Path:
    text = _text(value, at)
    path = Path(os.path.expanduser(text))
    return (path if path.is_absolute() else base / path).resolve()


def _kind(value: Any) -> str:
    if isinstance(value, Mapping):
        return "a table"
    if isinstance(value, list):
        return "a list"
    return f"{type(value).__name__} {value!r}"


def _one_line(exc: BaseException) -> str:
    lines = str(exc).strip().splitlines()
    return lines[0] if lines else type(exc).__name__
