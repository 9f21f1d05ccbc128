"""An ``OSError`` met while writing an output, as an :class:`~chamelion_cli.errors.OutputError`.

Writers build every output under a temporary name beside it (:mod:`chamelion_cli.io.atomic`), so
the path an ``OSError`` names is often that temporary, and a write that fails for lack of space
names no path at all. :func:`output_error` tells whether an ``OSError`` belongs to an output and
words it for the user: the output's final name and the reason ("no space left on device"). An
``OSError`` of something else (an input that cannot be read) is left alone.
"""

from __future__ import annotations

import errno
import os
from pathlib import Path

from chamelion_cli.errors import OutputError

__all__ = ["make_parent", "output_error"]

# Failures only writing gives: an OSError that names no path and is one of these is the output's.
_WRITE_ONLY = {errno.ENOSPC, errno.EDQUOT, errno.EFBIG, errno.EROFS}


def _within(path: Path, folder: Path) -> bool:
    return path == folder or folder in path.parents


def _is_temporary_of(path: Path, target: Path) -> bool:
    """Whether ``path`` is one of the temporaries io.atomic names after ``target`` (``.NAME.*``)."""
    return path.parent == target.parent and path.name.startswith(f".{target.name}.")


def _not_a_folder(target: Path) -> Path | None:
    """The nearest path above ``target`` that exists and is not a folder (a file in the way)."""
    for above in target.parents:
        if above.exists() or above.is_symlink():
            return None if above.is_dir() else above
    return None


def _reason(exc: OSError, target: Path, named: Path | None) -> str:
    """The cause in words, lower case like the rest of the line."""
    if exc.errno in (errno.ENOTDIR, errno.EEXIST) and (blocker := _not_a_folder(target)) is not None:
        return f"{blocker} is not a directory"
    if (
        exc.errno == errno.ENOENT
        and named is not None
        and target.parent.is_dir()
        and named.parent == target.parent
    ):
        # an existing folder that refuses new entries (/proc, /sys)
        return f"{target.parent} does not accept new files"
    text = exc.strerror or str(exc) or type(exc).__name__
    return text[:1].lower() + text[1:]


def output_error(
    exc: BaseException,
    target: str | os.PathLike[str],
    tmp: str | os.PathLike[str] | None = None,
    *,
    parents: bool = False,
) -> OutputError | None:
    """The :class:`OutputError` for ``exc`` if it came from writing ``target``, else None.

    ``tmp`` is the temporary file or folder the output is built in. An ``OSError`` is the
    output's when it names ``target``, ``tmp`` or a path inside either, or another temporary of
    ``target`` (``.NAME.*`` beside it, one that failed to be made), when it names no path and
    only writing gives it (no space, quota, file too large, read-only file system), and, with
    ``parents`` (the step that creates the folders above ``target``), when it names one of those.
    An :class:`OutputError` of a writer nested inside ``tmp`` is given the path it will have under
    ``target``, so the user sees final names only.
    """
    target = Path(target)
    temp = Path(tmp) if tmp is not None else None
    if isinstance(exc, OutputError):
        inner = Path(exc.path)
        if temp is not None and _within(inner, temp):
            return OutputError(target / inner.relative_to(temp), exc.reason)
        return None
    if not isinstance(exc, OSError):
        return None
    names = [Path(os.fsdecode(n)) for n in (exc.filename, exc.filename2) if n is not None]
    for name in names:
        if temp is not None and _within(name, temp):
            shown = target / name.relative_to(temp)
        elif _within(name, target):
            shown = name
        elif _is_temporary_of(name, target) or (parents and name in target.parents):
            shown = target
        else:
            continue
        return OutputError(shown, _reason(exc, target, name))
    if not names and exc.errno in _WRITE_ONLY:
        return OutputError(target, _reason(exc, target, None))
    return None


def make_parent(path: str | os.PathLike[str]) -> None:
    """Create the folders above the output ``path`` (like ``mkdir -p``), failing with OutputError.

    A file where one of the folders should be, a folder that refuses new entries or no
    permission is reported as the output's, in one line.
    """
    target = Path(path)
    try:
        target.parent.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        typed = output_error(exc, target, parents=True)
        if typed is None:
            raise
        raise typed from exc
