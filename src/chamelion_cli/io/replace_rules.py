"""What ``--force`` may replace: the one rule for every output of the tool (:func:`check_output`).

Only a previous output of the same command may be replaced, recognised by its :class:`Marker`
(``run.json`` in a detect run, a PCD header in a map file, ...), and never an input of the same
call, a folder that holds one, or the current directory or a folder above it. The writers
(:mod:`chamelion_cli.io.atomic`) check here before any work and again before the final rename.
"""

from __future__ import annotations

import os
from collections.abc import Callable, Iterable
from dataclasses import dataclass
from pathlib import Path

from chamelion_cli.errors import OutputExistsError, ReplaceRefusedError

__all__ = [
    "Marker",
    "PathArg",
    "check_output",
    "dir_marker",
    "entry_exists",
    "file_marker",
    "read_head",
]

PathArg = str | os.PathLike[str]


@dataclass(frozen=True)
class Marker:
    """How a previous output of one command is recognised, so that ``--force`` replaces only that.

    ``what`` names the output in a refusal ("a chamelion detect run"), ``lacks`` says what
    anything else lacks ("no run.json"), ``directory`` whether the output is a folder, and
    ``matches(path)`` tells a previous output from anything else.
    """

    what: str
    lacks: str
    directory: bool
    matches: Callable[[Path], bool]


def dir_marker(what: str, filename: str) -> Marker:
    """A folder output recognised by the file ``filename`` in it (``run.json`` of a detect run)."""
    return Marker(what, f"no {filename}", True, lambda p: p.is_dir() and (p / filename).is_file())


def file_marker(what: str, lacks: str, test: Callable[[Path], bool]) -> Marker:
    """A file output recognised by ``test(path)`` (its header, say; see :func:`read_head`).

    ``test`` is called only for a regular file; an OSError or ValueError from it means no.
    """

    def matches(path: Path) -> bool:
        if not path.is_file():
            return False
        try:
            return bool(test(path))
        except (OSError, ValueError):
            return False

    return Marker(what, lacks, False, matches)


def read_head(path: PathArg, size: int = 4096) -> bytes:
    """The first ``size`` bytes of the file ``path`` (for a :func:`file_marker` test)."""
    with open(path, "rb") as fh:
        return fh.read(size)


def entry_exists(path: Path) -> bool:
    """Whether anything is at ``path``, a broken symbolic link included."""
    return path.exists() or path.is_symlink()


def _is_empty_dir(path: Path) -> bool:
    return path.is_dir() and not path.is_symlink() and not any(path.iterdir())


def _refuse_unsafe(target: Path, inputs: Iterable[PathArg | None]) -> None:
    """Raise ReplaceRefusedError when replacing ``target`` would touch the working directory or an input."""
    real = Path(os.path.realpath(target))
    cwd = Path(os.path.realpath(os.getcwd()))
    if real == cwd:
        raise ReplaceRefusedError(f"refusing to replace {target}: it is the current directory")
    if real in cwd.parents:
        raise ReplaceRefusedError(f"refusing to replace {target}: it holds the current directory")
    for given in inputs:
        if given is None:
            continue
        item = Path(os.path.realpath(given))
        if item == real:
            raise ReplaceRefusedError(f"refusing to replace {target}: it is an input of this call")
        if real in item.parents:
            raise ReplaceRefusedError(
                f"refusing to replace {target}: it holds {given}, an input of this call"
            )
        if item in real.parents:
            raise ReplaceRefusedError(
                f"refusing to replace {target}: it is inside {given}, an input of this call"
            )


def check_output(
    path: PathArg,
    *,
    force: bool,
    marker: Marker,
    inputs: Iterable[PathArg | None] = (),
    empty_ok: bool = False,
) -> None:
    """Raise unless this call may write ``path``: the one rule for every output of the tool.

    Nothing at ``path``: fine. Otherwise :class:`ReplaceRefusedError` (whatever ``force``) when
    ``path`` is the current directory or holds it, is one of ``inputs`` (the paths the call
    reads; None entries are skipped), holds one or lies inside one, or is not ``marker``'s kind
    of output (an empty folder counts as one for a folder output); :class:`OutputExistsError`
    when it is a previous output and ``force`` is not given. With ``empty_ok`` an empty folder
    counts as absent. Callers that read their inputs for a while before writing call this
    first, so a refusal comes before the work.
    """
    target = Path(path)
    if not entry_exists(target):
        return
    inputs = list(inputs)
    _refuse_unsafe(target, inputs)
    empty = marker.directory and _is_empty_dir(target)
    if empty and empty_ok:
        return
    if not (empty or marker.matches(target)):
        raise ReplaceRefusedError(
            f"refusing to replace {target}: it exists and is not {marker.what} ({marker.lacks})"
        )
    if not force:
        if empty_ok:
            raise OutputExistsError(f"{target} exists and is not empty (use --force to overwrite)")
        raise OutputExistsError(f"{target} exists (use --force to overwrite)")
