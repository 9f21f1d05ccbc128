"""Write-then-rename, and what ``--force`` may replace: the tool's outputs appear whole or not at all.

A file is written to a temporary name in its own folder (so the rename cannot cross file
systems), made readable like any data file (``mkstemp`` creates it 0600), and renamed over the
target with :func:`os.replace`. If anything fails, the temporary file is removed and an existing
target is left as it was.

A directory (:func:`atomic_dir`) is built the same way: in a temporary folder beside the target,
created like a normal ``mkdir``, then renamed into place. An existing target is swapped with the
new one in one step where the system can (Linux ``renameat2``), else moved aside first, and
removed only once the new one is in place, so the final name never holds a half-written
directory and a failure at any point leaves the old output as it was.

What may be replaced (:func:`check_output`, the one place of the rule): only a previous output
of the same command, recognised by its :class:`Marker` (``run.json`` in a detect run, a PCD
header in a map file, ...), and never an input of the same call, a folder that holds one, or the
current directory or a folder above it.

Temporary names carry the writer's process id (``.NAME.<pid>.<hex>.partial``, ``.old`` for an
output moved aside, ``.NAME.<pid>.<random><suffix>`` for a file). A process killed outright
(SIGKILL, power loss) leaves them behind; the next writer of the same target removes the ones
whose process is gone (:func:`clean_stale`), never those of a live process. Removing and
swapping happen with SIGINT and SIGTERM held back, so an interrupt cannot leave half of either.
"""

from __future__ import annotations

import contextlib
import errno
import functools
import os
import re
import secrets
import shutil
import signal
import tempfile
import threading
from collections.abc import Callable, Iterable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from types import TracebackType
from typing import Any

from chamelion_cli.errors import OutputError, OutputExistsError, ReplaceRefusedError
from chamelion_cli.io.write_errors import output_error

__all__ = [
    "AtomicDir",
    "Marker",
    "atomic_dir",
    "atomic_path",
    "atomic_write_bytes",
    "atomic_write_text",
    "check_output",
    "clean_stale",
    "dir_marker",
    "file_marker",
    "read_head",
]

FILE_MODE = 0o644

PathArg = str | os.PathLike[str]

# Temporaries this process made and has not finished: a temporary named with this process's id
# that is not here was left by an earlier holder of the same id (a container's PID 1, say).
_LIVE: set[Path] = set()


def _key(path: Path) -> Path:
    """``path`` with its folder resolved, as :data:`_LIVE` holds it (however the caller spelled it)."""
    return Path(os.path.realpath(path.parent)) / path.name


# -- what --force may replace ----------------------------------------------------------------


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


def _exists(path: Path) -> bool:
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
    if not _exists(target):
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


# -- temporaries and their clean-up ----------------------------------------------------------


def _stale_pattern(target: Path) -> re.Pattern[str]:
    """What follows ``.NAME.`` in the temporaries of ``target``: ``<pid>.<hex>.partial|.old`` for a
    folder, ``<pid>.<random>`` and ``.tmp`` or the target's suffix for a file; group 1 is the pid."""
    file_suffix = "|".join(re.escape(s) for s in {".tmp", target.suffix})
    return re.compile(rf"(\d+)\.(?:[0-9a-f]{{8}}(\.partial|\.old)|[0-9a-z_]{{8}}(?:{file_suffix}))")


def _owner_alive(pid: int, entry: Path) -> bool:
    """Whether the process named in temporary ``entry`` may still be writing it."""
    if pid == os.getpid():
        return _key(entry) in _LIVE
    if pid <= 0:
        return False
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except OSError:  # someone else's process (EPERM) or no way to tell: leave it
        return True
    started = _process_start(pid)
    if started is None:
        return True
    state, start_s = started
    if state == "Z":  # exited, not yet reaped by its parent
        return False
    # A process that started after the temporary last changed did not make it (a recycled id);
    # the boot time is known to the second only, hence the margin.
    try:
        changed = entry.lstat().st_mtime
    except OSError:
        return True
    return start_s <= changed + 2.0


def _process_start(pid: int) -> tuple[str, float] | None:
    """(state letter, start time in seconds since the epoch) of process ``pid`` from /proc, or None."""
    try:
        stat = Path(f"/proc/{pid}/stat").read_text()
        boot = next(
            float(line.split()[1])
            for line in Path("/proc/stat").read_text().splitlines()
            if line.startswith("btime")
        )
        fields = stat[stat.rindex(")") + 2 :].split()
        return fields[0], boot + int(fields[19]) / os.sysconf("SC_CLK_TCK")
    except (OSError, ValueError, IndexError, StopIteration):
        return None


def _remove(path: Path) -> None:
    """Remove the file, link or folder ``path`` (whatever is there)."""
    if path.is_dir() and not path.is_symlink():
        shutil.rmtree(path, ignore_errors=True)
    else:
        with contextlib.suppress(FileNotFoundError):
            path.unlink()


def clean_stale(path: PathArg) -> list[Path]:
    """Remove the temporaries of ``path`` whose writer is gone; return what was removed.

    They are the ``.NAME.<pid>.*`` entries beside ``path`` this module makes. An output that
    was moved aside (``.old``) while the final name is empty is put back instead of removed:
    the writer died between the two renames.
    """
    target = Path(path)
    prefix = f".{target.name}."
    pattern = _stale_pattern(target)
    try:
        names = [name for name in os.listdir(target.parent) if name.startswith(prefix)]
    except OSError:
        return []
    removed = []
    for name in names:
        found = pattern.fullmatch(name[len(prefix) :])
        temp = target.parent / name
        if found is None or _owner_alive(int(found.group(1)), temp):
            continue
        with _signals_held():
            old = temp / "old"
            if found.group(2) == ".old" and _exists(old) and not _exists(target):
                os.replace(old, target)
            _remove(temp)
        removed.append(temp)
    return removed


def _inside_live_temp(folder: Path) -> bool:
    """Whether ``folder`` is, or lies inside, a temporary this process is writing (nothing stale there)."""
    real = Path(os.path.realpath(folder))
    return any(p in _LIVE for p in (real, *real.parents))


@contextmanager
def _signals_held() -> Iterator[None]:
    """Hold SIGINT and SIGTERM back for the block and deliver them after it.

    Removing a temporary or swapping an output in place must not stop halfway. Python runs
    signal handlers in the main thread only, so elsewhere this does nothing.
    """
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    caught: list[int] = []
    previous: dict[int, Any] = {}
    for held in (signal.SIGINT, signal.SIGTERM):
        handler = signal.getsignal(held)
        if handler is not None:  # None: set outside Python, and it could not be put back
            previous[held] = handler
            signal.signal(held, lambda signum, frame: caught.append(signum))
    try:
        yield
    finally:
        for number, handler in previous.items():
            signal.signal(number, handler)
        for signum in caught:
            handler = previous[signum]
            if callable(handler):
                handler(signum, None)
            elif handler == signal.SIG_DFL:
                signal.raise_signal(signum)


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
    if not _inside_live_temp(target.parent):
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
    _LIVE.add(_key(tmp))
    try:
        yield tmp
        os.chmod(tmp, FILE_MODE)
        os.replace(tmp, target)
    except BaseException as exc:
        with _signals_held():
            tmp.unlink(missing_ok=True)
        typed = output_error(exc, target, tmp)  # no space, read-only, ...: one line naming the output
        if typed is not None:
            raise typed from exc
        raise
    finally:
        _LIVE.discard(_key(tmp))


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
        _LIVE.add(_key(candidate))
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
    """A directory built under a temporary name beside ``path`` and renamed into place.

    Use it through :func:`atomic_dir` as a context manager, or call :meth:`open`, then
    :meth:`commit` or :meth:`discard` (for writers with their own open/close life cycle).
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
        """Check ``path`` with :func:`check_output` (same arguments); see :func:`atomic_dir`."""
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
            if not _inside_live_temp(self.path.parent):
                clean_stale(self.path)
            self.tmp = self._made = _make_sibling(self.path, ".partial")
        except OSError as exc:
            typed = output_error(exc, self.path, parents=True)
            if typed is None:
                raise
            raise typed from exc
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
            with _signals_held():
                if not _exists(target):
                    os.replace(tmp, target)
                elif _exchange(tmp, target):
                    _remove(tmp)  # now the old output
                else:
                    self._replace_in_two_steps(tmp, target)
                _LIVE.discard(_key(tmp))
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
            if _exists(target) or not _exists(old):  # else the trash holds the only copy: keep it
                _remove(trash)
            _LIVE.discard(_key(trash))

    def discard(self) -> None:
        """Remove the temporary directory and everything in it; ``path`` is left as it was."""
        if self.tmp is not None:
            with _signals_held():
                shutil.rmtree(self.tmp, ignore_errors=True)
                _LIVE.discard(_key(self.tmp))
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


def atomic_dir(
    path: PathArg,
    *,
    marker: Marker,
    force: bool = False,
    empty_ok: bool = False,
    inputs: Iterable[PathArg | None] = (),
) -> AtomicDir:
    """Build the directory ``path`` atomically: ``with atomic_dir(out, marker=M) as tmp:`` write into ``tmp``.

    ``tmp`` is a new empty directory beside ``path`` (same file system, so the final rename is
    atomic) with the permissions a plain ``mkdir`` gives. When the block ends without error,
    ``tmp`` becomes ``path``; an existing ``path`` is swapped out in the same step (or moved
    aside first) and removed only after the new one is in place. When the block raises
    (``KeyboardInterrupt`` included), ``tmp`` is removed and nothing under ``path`` changes.

    Whether ``path`` may be written is checked here, before any work, and again before the
    rename, by :func:`check_output` with ``marker`` (what a previous output of the caller looks
    like), ``force``, ``inputs`` (the paths the call reads) and ``empty_ok``.
    """
    return AtomicDir(path, marker=marker, force=force, empty_ok=empty_ok, inputs=inputs)
