"""A compiled (Numba) kernel built on first use, so importing the engine never imports Numba."""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

__all__ = ["LazyKernel"]


class LazyKernel:
    """Holds ``build()``'s kernel once asked for; None for good where Numba does not import."""

    def __init__(self, build: Callable[[], Any]) -> None:
        self._build = build
        self._built = False
        self._kernel: Any = None

    def get(self) -> Any:
        """The kernel (built now if not yet), or None when Numba is missing."""
        if not self._built:
            self._built = True
            try:
                self._kernel = self._build()
            except ImportError:
                self._kernel = None
        return self._kernel
