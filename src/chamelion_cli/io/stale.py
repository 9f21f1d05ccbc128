"""The temporaries of the atomic writers (:mod:`chamelion_cli.io.atomic`) and their clean-up.

Temporary names carry the writer's process id (``.NAME.<pid>.<hex>.partial``, ``.old`` for an
output moved aside, ``.NAME.<pid>.<random><suffix>`` for a file). A process killed outright
(SIGKILL, power loss) leaves them behind; the next writer of the same target removes the ones
whose process is gone (:func:`clean_stale`), never those of a live process. Removing and
swapping happen with SIGINT and SIGTERM held back (:func:`signals_held`), so an interrupt cannot
leave half of either.
"""

from __future__ import annotations

import contextlib
import os
import re
import shutil
import signal
import threading
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

from chamelion_cli.io.replace_rules import PathArg, entry_exists

__all__ = ["clean_stale", "inside_live_temp", "mark_done", "mark_live", "remove_entry", "signals_held"]

# Temporaries this process made and has not finished: a temporary named with this process's id
# that is not here was left by an earlier holder of the same id (a container's PID 1, say).
_LIVE: set[Path] = set()


def _key(path: Path) -> Path:
    """``path`` with its folder resolved, as :data:`_LIVE` holds it (however the caller spelled it)."""
    return Path(os.path.realpath(path.parent)) / path.name


def mark_live(path: Path) -> None:
    """Record ``path`` as a temporary this process is writing (no clean-up may remove it)."""
    _LIVE.add(_key(path))


def mark_done(path: Path) -> None:
    """Forget the temporary ``path``: it was renamed into place or removed."""
    _LIVE.discard(_key(path))


def inside_live_temp(folder: Path) -> bool:
    """Whether ``folder`` is, or lies inside, a temporary this process is writing (nothing stale there)."""
    real = Path(os.path.realpath(folder))
    return any(p in _LIVE for p in (real, *real.parents))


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


def remove_entry(path: Path) -> None:
    """Remove the file, link or folder ``path`` (whatever is there)."""
    if path.is_dir() and not path.is_symlink():
        shutil.rmtree(path, ignore_errors=True)
    else:
        with contextlib.suppress(FileNotFoundError):
            path.unlink()


def clean_stale(path: PathArg) -> list[Path]:
    """Remove the temporaries of ``path`` whose writer is gone; return what was removed.

    They are the ``.NAME.<pid>.*`` entries beside ``path`` that :mod:`chamelion_cli.io.atomic`
    makes. An output that was moved aside (``.old``) while the final name is empty is put back
    instead of removed: the writer died between the two renames.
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
        with signals_held():
            old = temp / "old"
            if found.group(2) == ".old" and entry_exists(old) and not entry_exists(target):
                os.replace(old, target)
            remove_entry(temp)
        removed.append(temp)
    return removed


@contextmanager
def signals_held() -> Iterator[None]:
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
