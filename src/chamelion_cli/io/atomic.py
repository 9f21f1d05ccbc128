"""Write-then-rename: the tool's outputs appear whole or not at all.

A file is written to a temporary name in its own folder (so the rename cannot cross file
systems), made readable like any data file (``mkstemp`` creates it 0600), and renamed over the
target with :func:`os.replace`. If anything fails, the temporary file is removed and an existing
target is left as it was.

A directory (:func:`atomic_dir`) is built the same way: in a temporary folder beside the target,
created like a normal ``mkdir``, then renamed into place. An existing target is swapped with the
new one in one step where the system can (Linux ``renameat2``), else moved aside first, and
removed only once the new one is in place, so the final name never holds a half-written
directory and a failure at any point leaves the old output as it was.

What may be replaced is checked first by :func:`check_output` (:mod:`chamelion_cli.io.replace_rules`,
re-exported here with the markers, as every writer needs both); the temporaries of killed writers
are removed by :func:`~chamelion_cli.io.stale.clean_stale` before each write.
"""

from __future__ import annotations

import errno
import functools
import os
import secrets
import shutil
import tempfile
from collections.abc import Callable, Iterable, Iterator
from contextlib import contextmanager
from pathlib import Path
from types import TracebackType

from chamelion_cli.errors import OutputError
from chamelion_cli.io.replace_rules import (
    Marker,
    PathArg,
    check_output,
    dir_marker,
    entry_exists,
    file_marker,
    read_head,
)
from chamelion_cli.io.stale import (
    clean_stale,
    inside_live_temp,
    mark_done,
    mark_live,
    remove_entry,
    signals_held,
)
from chamelion_cli.io.write_errors import output_error

__all__ = [
    "AtomicDir",
    "Marker",
    "atomic_dir",
    "atomic_path",
    "atomic_write_bytes",
    "atomic_write_text",
    "check_output",
    "dir_marker",
    "file_marker",
    "read_head",
]

FILE_MODE = 0o644


# -- files -----------------------------------------------------------------------------------


@contextmanager
def atomic_path(path: PathArg, suffix: str = ".tmp") -> Iterator[Path]:
    """Yield a temporary path beside ``path``; when the block ends without error it becomes ``path``.

    ``suffix`` is the temporary file's ending (writers that infer a format from it need the
    target's). The caller writes the file by name; the folder must exist. Whether ``path`` may
    be replaced is the caller's to check first (:func:`check_output`). Stale temporaries of
    ``path`` (:func:`clean_stale`) are removed first.
    """
    target = Path(path)
    if not inside_live_temp(target.parent):
        clean_stale(target)
    try:
        fd, name = tempfile.mkstemp(prefix=f".{target.name}.{os.getpid()}.", suffix=suffix, dir=target.parent)
    except OSError as exc:
        typed = output_error(exc, target, parents=True)
        if typed is None:
            raise
        raise typed from exc
    os.close(fd)
    tmp = Path(name)
    mark_live(tmp)
    try:
        yield tmp
        os.chmod(tmp, FILE_MODE)
        os.replace(tmp, target)
    except BaseException as exc:
        with signals_held():
            tmp.unlink(missing_ok=True)
        typed = output_error(exc, target, tmp)  # no space, read-only, ...: one line naming the output
        if typed is not None:
            raise typed from exc
        raise
    finally:
        mark_done(tmp)


def atomic_write_bytes(path: PathArg, *chunks: bytes, fsync: bool = False) -> Path:
    """Write ``chunks`` one after the other to ``path`` atomically; ``fsync`` flushes to disk first."""
    with atomic_path(path) as tmp, tmp.open("wb") as fh:
        for chunk in chunks:
            fh.write(chunk)
        if fsync:
            fh.flush()
            os.fsync(fh.fileno())
    return Path(path)


def atomic_write_text(path: PathArg, text: str) -> Path:
    """Write UTF-8 ``text`` to ``path`` atomically (newlines as given)."""
    return atomic_write_bytes(path, text.encode("utf-8"))


# -- directories -----------------------------------------------------------------------------


def _make_sibling(target: Path, suffix: str) -> Path:
    """A new, uniquely named directory beside ``target``, made with the umask's mode like ``mkdir``.

    Not ``tempfile.mkdtemp``: that makes the folder 0700, and the temporary becomes the output.
    """
    while True:
        candidate = target.parent / f".{target.name}.{os.getpid()}.{secrets.token_hex(4)}{suffix}"
        try:
            candidate.mkdir(mode=0o777)
        except FileExistsError:
            continue
        mark_live(candidate)
        return candidate


_RENAME_EXCHANGE = 2  # renameat2 flag (linux/fs.h)
_AT_FDCWD = -100


@functools.cache
def _renameat2() -> Callable[..., int] | None:
    """libc's ``renameat2``, or None where the C library has none."""
    import ctypes

    try:
        libc = ctypes.CDLL(None, use_errno=True)
    except OSError:
        return None
    return getattr(libc, "renameat2", None)


def _exchange(a: Path, b: Path) -> bool:
    """Swap the entries ``a`` and ``b`` in one step (Linux ``renameat2``); False where unsupported."""
    rename = _renameat2()
    if rename is None:
        return False
    if rename(_AT_FDCWD, os.fsencode(a), _AT_FDCWD, os.fsencode(b), _RENAME_EXCHANGE) == 0:
        return True
    import ctypes

    err = ctypes.get_errno()
    if err in (errno.ENOSYS, errno.EINVAL, errno.ENOTSUP, errno.EOPNOTSUPP, errno.EXDEV):
        return False  # this kernel or file system cannot: the caller goes the two-step way
    raise OSError(err, os.strerror(err), str(a), None, str(b))


class AtomicDir:
    """Build the directory ``path`` atomically: ``with atomic_dir(out, marker=M) as tmp:`` write into ``tmp``.

    ``tmp`` is a new empty directory beside ``path`` (same file system, so the final rename is
    atomic) with the permissions a plain ``mkdir`` gives. When the block ends without error,
    ``tmp`` becomes ``path``; an existing ``path`` is swapped out in the same step (or moved
    aside first) and removed only after the new one is in place. When the block raises
    (``KeyboardInterrupt`` included), ``tmp`` is removed and nothing under ``path`` changes.

    Whether ``path`` may be written is checked here, before any work, and again before the
    rename, by :func:`check_output` with ``marker`` (what a previous output of the caller looks
    like), ``force``, ``inputs`` (the paths the call reads) and ``empty_ok``.

    Writers with their own open/close life cycle call :meth:`open`, then :meth:`commit` or
    :meth:`discard`, instead of ``with``.
    """

    def __init__(
        self,
        path: PathArg,
        *,
        marker: Marker,
        force: bool = False,
        empty_ok: bool = False,
        inputs: Iterable[PathArg | None] = (),
    ) -> None:
        """Check ``path`` with :func:`check_output` (same arguments)."""
        self.path = Path(path)
        self.marker = marker
        self.force = force
        self.empty_ok = empty_ok
        self.inputs = list(inputs)
        self.tmp: Path | None = None
        self._made: Path | None = None  # the temporary, remembered after discard() for output_error()
        self._check()

    def _check(self) -> None:
        check_output(
            self.path, force=self.force, marker=self.marker, inputs=self.inputs, empty_ok=self.empty_ok
        )

    def open(self) -> Path:
        """Create the parent folders and the empty temporary directory; return the temporary path.

        Stale temporaries of ``path`` left by killed writers are removed first (:func:`clean_stale`).
        """
        try:
            self.path.parent.mkdir(parents=True, exist_ok=True)
            if not inside_live_temp(self.path.parent):
                clean_stale(self.path)
            # A signal between making the folder and recording it would leave it behind: hold
            # SIGINT/SIGTERM until it is recorded, and remove it if one arrives then.
            with signals_held():
                self.tmp = self._made = _make_sibling(self.path, ".partial")
        except OSError as exc:
            self.discard()
            typed = output_error(exc, self.path, parents=True)
            if typed is None:
                raise
            raise typed from exc
        except BaseException:
            self.discard()
            raise
        return self.tmp

    def commit(self) -> Path:
        """Put the temporary directory in place of ``path`` and return ``path``.

        An output that appeared at ``path`` while writing is checked like one that was there
        before. On any failure the temporary is removed and an old ``path`` stays.
        """
        if self.tmp is None:
            raise RuntimeError("AtomicDir.commit() before open()")
        tmp, target = self.tmp, self.path
        try:
            self._check()
            with signals_held():
                if not entry_exists(target):
                    os.replace(tmp, target)
                elif _exchange(tmp, target):
                    remove_entry(tmp)  # now the old output
                else:
                    self._replace_in_two_steps(tmp, target)
                mark_done(tmp)
                self.tmp = None
        except BaseException as exc:
            self.discard()
            typed = self.output_error(exc)
            if typed is not None:
                raise typed from exc
            raise
        return target

    @staticmethod
    def _replace_in_two_steps(tmp: Path, target: Path) -> None:
        """Move ``target`` aside, put ``tmp`` in its place, then remove the old one."""
        trash = _make_sibling(target, ".old")
        old = trash / "old"
        try:
            os.replace(target, old)
            try:
                os.replace(tmp, target)
            except BaseException:
                os.replace(old, target)
                raise
        finally:
            if entry_exists(target) or not entry_exists(old):  # else the trash holds the only copy: keep it
                remove_entry(trash)
            mark_done(trash)

    def discard(self) -> None:
        """Remove the temporary directory and everything in it; ``path`` is left as it was."""
        if self.tmp is not None:
            with signals_held():
                shutil.rmtree(self.tmp, ignore_errors=True)
                mark_done(self.tmp)
                self.tmp = None

    def output_error(self, exc: BaseException | None) -> OutputError | None:
        """The :class:`OutputError` for ``exc`` if it came from writing this directory, else None.

        For writers with their own life cycle (:meth:`open`, :meth:`commit`) that must report an
        ``OSError`` of their block (no space left, ...) the way ``with atomic_dir(...)`` does;
        see :func:`chamelion_cli.io.write_errors.output_error`.
        """
        return None if exc is None else output_error(exc, self.path, self._made)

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
            typed = self.output_error(exc)
            if typed is not None:
                raise typed from exc


# The name the writers use: ``with atomic_dir(...) as tmp`` reads as the action it is.
atomic_dir = AtomicDir
