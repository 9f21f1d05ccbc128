"""Write-then-rename: every output file and directory of the tool appears whole or not at all.

A file is written to a temporary name in its own folder (so the rename cannot cross file
systems), made readable like any data file (``mkstemp`` creates it 0600), and renamed over the
target with :func:`os.replace`. If anything fails, the temporary file is removed and an existing
target is left as it was.

A directory (:func:`atomic_dir`) is built the same way: in a temporary folder beside the target,
created like a normal ``mkdir``, then renamed into place. An existing target is moved aside first
and removed only once the new one is in place, so the final name never holds a half-written
directory and a failure at any point leaves the old output as it was.
"""

from __future__ import annotations

import os
import secrets
import shutil
import tempfile
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from types import TracebackType

from chamelion_cli.errors import OutputExistsError

__all__ = [
    "AtomicDir",
    "atomic_dir",
    "atomic_path",
    "atomic_write_bytes",
    "atomic_write_text",
    "check_output_dir",
]

FILE_MODE = 0o644


@contextmanager
def atomic_path(path: str | os.PathLike[str], suffix: str = ".tmp") -> Iterator[Path]:
    """Yield a temporary path beside ``path``; when the block ends without error it becomes ``path``.

    ``suffix`` is the temporary file's ending (writers that infer a format from it need the
    target's). The caller writes the file by name; the folder must exist.
    """
    target = Path(path)
    fd, name = tempfile.mkstemp(prefix=f".{target.name}.", suffix=suffix, dir=target.parent)
    os.close(fd)
    tmp = Path(name)
    try:
        yield tmp
        os.chmod(tmp, FILE_MODE)
        os.replace(tmp, target)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise


def atomic_write_bytes(path: str | os.PathLike[str], *chunks: bytes, fsync: bool = False) -> Path:
    """Write ``chunks`` one after the other to ``path`` atomically; ``fsync`` flushes to disk first."""
    with atomic_path(path) as tmp, tmp.open("wb") as fh:
        for chunk in chunks:
            fh.write(chunk)
        if fsync:
            fh.flush()
            os.fsync(fh.fileno())
    return Path(path)


def atomic_write_text(path: str | os.PathLike[str], text: str) -> Path:
    """Write UTF-8 ``text`` to ``path`` atomically (newlines as given)."""
    return atomic_write_bytes(path, text.encode("utf-8"))


def check_output_dir(path: str | os.PathLike[str], *, force: bool, empty_ok: bool = False) -> None:
    """Raise :class:`OutputExistsError` when ``path`` exists and ``force`` is not given.

    With ``empty_ok`` an empty directory at ``path`` counts as absent. Callers that read their
    inputs for a while before writing call this first, so a refusal comes before the work.
    """
    target = Path(path)
    if force or not (target.exists() or target.is_symlink()):
        return
    if empty_ok and target.is_dir() and not target.is_symlink() and not any(target.iterdir()):
        return
    if empty_ok and target.is_dir():
        raise OutputExistsError(f"{target} exists and is not empty (use --force to overwrite)")
    raise OutputExistsError(f"{target} exists (use --force to overwrite)")


def _make_sibling(target: Path, suffix: str) -> Path:
    """A new, uniquely named directory beside ``target``, made with the umask's mode like ``mkdir``.

    Not ``tempfile.mkdtemp``: that makes the folder 0700, and the temporary becomes the output.
    """
    while True:
        candidate = target.parent / f".{target.name}.{secrets.token_hex(4)}{suffix}"
        try:
            candidate.mkdir(mode=0o777)
        except FileExistsError:
            continue
        return candidate


class AtomicDir:
    """A directory built under a temporary name beside ``path`` and renamed into place.

    Use it through :func:`atomic_dir` as a context manager, or call :meth:`open`, then
    :meth:`commit` or :meth:`discard` (for writers with their own open/close life cycle).
    """

    def __init__(self, path: str | os.PathLike[str], *, force: bool = False, empty_ok: bool = False):
        """Raise :class:`OutputExistsError` for an existing ``path`` unless ``force``; see atomic_dir."""
        self.path = Path(path)
        self.force = force
        self.empty_ok = empty_ok
        self.tmp: Path | None = None
        check_output_dir(self.path, force=force, empty_ok=empty_ok)

    def open(self) -> Path:
        """Create the parent folders and the empty temporary directory; return the temporary path."""
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self.tmp = _make_sibling(self.path, ".partial")
        return self.tmp

    def commit(self) -> Path:
        """Put the temporary directory in place of ``path`` and return ``path``.

        An output that appeared at ``path`` while writing is refused like one that was there
        before, unless ``force``. On any failure the temporary is removed and an old ``path`` stays.
        """
        if self.tmp is None:
            raise RuntimeError("AtomicDir.commit() before open()")
        tmp, target = self.tmp, self.path
        try:
            check_output_dir(target, force=self.force, empty_ok=self.empty_ok)
            if target.exists() or target.is_symlink():
                trash = _make_sibling(target, ".old")
                old = trash / "old"
                try:
                    os.replace(target, old)
                except BaseException:
                    trash.rmdir()
                    raise
                try:
                    os.replace(tmp, target)
                except BaseException:
                    os.replace(old, target)
                    shutil.rmtree(trash, ignore_errors=True)
                    raise
                self.tmp = None
                shutil.rmtree(trash, ignore_errors=True)
            else:
                os.replace(tmp, target)
                self.tmp = None
        except BaseException:
            self.discard()
            raise
        return target

    def discard(self) -> None:
        """Remove the temporary directory and everything in it; ``path`` is left as it was."""
        if self.tmp is not None:
            shutil.rmtree(self.tmp, ignore_errors=True)
            self.tmp = None

    def __enter__(self) -> Path:
        return self.open()

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        if exc_type is None:
            self.commit()
        else:
            self.discard()


def atomic_dir(path: str | os.PathLike[str], *, force: bool = False, empty_ok: bool = False) -> AtomicDir:
    """Build the directory ``path`` atomically: ``with atomic_dir(out, force=f) as tmp:`` write into ``tmp``.

    ``tmp`` is a new empty directory beside ``path`` (same file system, so the final rename is
    atomic) with the permissions a plain ``mkdir`` gives. When the block ends without error,
    ``tmp`` becomes ``path``; an existing ``path`` is moved aside first and removed only after the
    new one is in place. When the block raises (``KeyboardInterrupt`` included), ``tmp`` is removed
    and nothing under ``path`` changes.

    An existing ``path`` raises :class:`OutputExistsError` here, before any work, unless ``force``;
    with ``empty_ok`` an empty directory does not count. Checks on what an existing output may be
    (a file, a foreign directory) are the caller's.
    """
    return AtomicDir(path, force=force, empty_ok=empty_ok)
