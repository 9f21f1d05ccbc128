"""The compiled kernels load where Numba can write no cache (read-only install, no writable home).

Numba's ``njit(cache=True)`` raises on decoration when no cache locator accepts the source file;
``chamelion_cli.geometry._jit.njit_cached`` then compiles without the cache. The condition is
made real in a fresh interpreter by leaving Numba no locator at all, which is what it finds when
the package directory, NUMBA_CACHE_DIR and the user's cache directory are all read-only.
"""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np

from chamelion_cli.geometry._jit import njit_cached

NO_LOCATOR = r"""
import json
import numpy as np
from numba.core import caching
impl = getattr(caching, "CacheImpl", None) or caching._CacheImpl  # renamed in numba 0.59
impl._locator_classes = []  # no directory Numba could write its cache to

import numba
from chamelion_cli.detect.detectors import _kernels
from chamelion_cli.geometry import raymarch
from chamelion_cli.model.sparse import fused, search_numba

try:  # the same source file, decorated the plain way
    numba.njit(cache=True)(raymarch._walk.py_func)
    plain_failed = False
except RuntimeError as exc:
    plain_failed = "no locator available" in str(exc)

flat = np.array([0, 2, 2, -1, 0], np.int64)
rng = np.array([5.0, 3.0, 1.0, 0.5, 7.0], np.float32)
img = _kernels.zbuffer(flat, rng, 1, 3)
print(json.dumps({
    "plain_failed": plain_failed,
    "img": [float(v) for v in img.ravel()],
    "caches": sorted({type(k._cache).__name__ for k in (
        _kernels._map_ray_pass, _kernels._observation, _kernels._zbuffer, raymarch._walk,
        fused._KERNEL.get(), search_numba._KERNEL.get())}),
}))
"""


def test_kernels_compile_without_a_writable_cache() -> None:
    res = subprocess.run([sys.executable, "-c", NO_LOCATOR], capture_output=True, text=True, timeout=300)
    assert res.returncode == 0, res.stderr[-3000:]
    out = json.loads(res.stdout.strip().splitlines()[-1])
    assert out["plain_failed"], "the condition was not made: plain njit(cache=True) did not refuse"
    # every kernel fell back to no on-disk cache, and the one run computes the right thing
    assert out["caches"] == ["NullCache"]
    assert out["img"] == [5.0, np.inf, 1.0]


def test_kernels_keep_the_disk_cache_where_one_is_writable() -> None:
    def double(x):  # pragma: no cover - compiled
        return 2 * x

    # decorating only (no call): nothing is compiled or written
    kernel = njit_cached()(double)
    assert type(kernel._cache).__name__ == "FunctionCache"
    assert kernel.targetoptions.get("boundscheck") is None
    assert njit_cached(boundscheck=False)(double).targetoptions["boundscheck"] is False
