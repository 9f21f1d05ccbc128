"""Change detection: the streaming loop behind ``chamelion detect`` (see :mod:`.pipeline`).

The package is callable as :func:`chamelion_cli.detect.pipeline.detect`. Why: ``chamelion_cli``
exports the function ``detect`` lazily, and the first import of this package binds the package
itself to that same name on ``chamelion_cli`` (Python sets a subpackage as an attribute of its
parent), so ``from chamelion_cli import detect`` may hand out this package instead of the
function; calling either does the same.
"""

from __future__ import annotations

import sys
import types
from typing import Any


class _DetectPackage(types.ModuleType):
    def __call__(self, *args: Any, **kwargs: Any) -> Any:
        from chamelion_cli.detect.pipeline import detect

        return detect(*args, **kwargs)


sys.modules[__name__].__class__ = _DetectPackage
