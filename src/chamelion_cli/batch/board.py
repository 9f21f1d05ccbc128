"""What the driver shows while a batch runs: one line per site (sessions done of all, and its state).

:class:`SiteBoard` is the display (rich, on stderr). :class:`BoardActor` is where the site tasks
on Ray post their progress and the driver reads it; a run in this process posts to the display
directly.
"""

from __future__ import annotations

from collections.abc import Sequence
from types import TracebackType
from typing import Any

__all__ = ["STATES", "BoardActor", "SiteBoard"]

# A site's state: waiting for a worker, running, done (all its sessions), failed (one of them).
STATES = ("waiting", "running", "done", "failed")
_STYLE = {"waiting": "dim", "running": "cyan", "done": "green", "failed": "bold red"}


class SiteBoard:
    """The per-site progress display; does nothing when not ``enabled``.

    ``sites``: (name, number of sessions) in manifest order. Use as a context manager.
    """

    def __init__(self, sites: Sequence[tuple[str, int]], enabled: bool = True) -> None:
        self._enabled = enabled
        self._totals = dict(sites)
        self._progress: Any = None
        self._ids: dict[str, Any] = {}
        self.states: dict[str, tuple[str, int]] = {name: ("waiting", 0) for name, _ in sites}

    def __enter__(self) -> SiteBoard:
        if self._enabled:
            from rich.console import Console
            from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

            self._progress = Progress(
                TextColumn("{task.description}"),
                BarColumn(bar_width=24),
                MofNCompleteColumn(),
                TextColumn("sessions"),
                TextColumn("{task.fields[state]}"),
                TimeElapsedColumn(),
                console=Console(stderr=True),
            )
            width = max((len(n) for n in self._totals), default=4)
            for name, total in self._totals.items():
                self._ids[name] = self._progress.add_task(
                    name.ljust(width), total=total, state=self._label("waiting"), start=False
                )
            self._progress.start()
        return self

    def __exit__(
        self, kind: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None
    ) -> None:
        if self._progress is not None:
            self._progress.stop()
            self._progress = None

    def set(self, name: str, state: str, done: int) -> None:
        """Show ``name`` in ``state`` with ``done`` of its sessions done."""
        if self.states.get(name) == (state, done):
            return
        self.states[name] = (state, done)
        if self._progress is None:
            return
        task = self._ids[name]
        if state != "waiting":
            self._progress.start_task(task)
        self._progress.update(task, completed=done, state=self._label(state))
        if state in ("done", "failed"):
            self._progress.stop_task(task)

    @staticmethod
    def _label(state: str) -> str:
        return f"[{_STYLE[state]}]{state}[/]"


class BoardActor:
    """Held by a Ray actor: the site tasks post ``(state, sessions done)`` and the driver reads them."""

    def __init__(self) -> None:
        self._states: dict[str, tuple[str, int]] = {}

    def post(self, name: str, state: str, done: int) -> None:
        """Record that site ``name`` is in ``state`` with ``done`` sessions done."""
        self._states[name] = (state, done)

    def snapshot(self) -> dict[str, tuple[str, int]]:
        """Every site's last post."""
        return dict(self._states)
