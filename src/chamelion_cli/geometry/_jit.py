"""``numba.njit`` with the on-disk cache where one can be written, and without it where none can.

Why: every kernel of the package is compiled with ``cache=True`` so that a run loads the machine
code the previous run compiled (about 0.5 s) instead of compiling it again (several seconds at
start-up). Numba keeps that cache in ``__pycache__`` beside the source, or, where the package
directory is read-only (a system-wide or container install), in ``NUMBA_CACHE_DIR`` or the user's
cache directory (``~/.cache/numba``). Where none of them is writable, ``njit(cache=True)`` raises
``RuntimeError: cannot cache function ...: no locator available`` when the function is decorated,
i.e. on import, and the detectors would not load at all. :func:`njit_cached` compiles without the
cache there instead: the same machine code, paid again in each process.

Importing this module does not import Numba; the decorator does.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

__all__ = ["njit_cached"]

# The message numba raises when no cache locator accepts the function's source file.
_NO_LOCATOR = "no locator available"


def njit_cached(**options: Any) -> Callable[[Callable[..., Any]], Any]:
    """Decorator: ``numba.njit(cache=True, **options)``, or ``cache=False`` where no cache
    directory can be written (see the module docstring)."""
    import numba

    def decorate(fn: Callable[..., Any]) -> Any:
        try:
            return numba.njit(cache=True, **options)(fn)
        except RuntimeError as exc:
            if _NO_LOCATOR not in str(exc):
                raise
            return numba.njit(cache=False, **options)(fn)

    return decorate
