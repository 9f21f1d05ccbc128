"""The kernel-map search of :func:`~chamelion_cli.model.sparse.kernel_map.search_pieces` as one
compiled loop (Numba, CPU).

Why: the torch search runs one ``searchsorted`` per column and a handful of small element-wise
ops per candidate slot; at ~18 k scan voxels that is hundreds of tiny tensor calls a frame, and on
two cores their call overhead, not the arithmetic, was most of the per-frame input cost (about
three quarters of ``MapCache.input``, measured with cProfile). Here each query walks each column's
key range once: a binary search for the column's lowest key, then the few sorted keys up to its
highest, each mapped back to its offset by a small table.

Exact: the same pairs in the same order as the torch path (per offset, ascending query index;
keys are unique, so a query has at most one partner per offset). Serial, so deterministic; Numba
is imported lazily and the loop is compiled on first use (cached on disk by Numba).
"""

from __future__ import annotations

import numpy as np

from chamelion_cli.model.sparse._lazy import LazyKernel

__all__ = ["available", "search_columns"]


def _build():
    # ImportError (no Numba) comes from the decorator; LazyKernel then reports None
    from chamelion_cli.geometry._jit import njit_cached

    @njit_cached(nogil=True, boundscheck=False)
    def search(sk, q, col_lo, col_span, col_tab, tab, n_slots):  # pragma: no cover - compiled
        n_ref = sk.shape[0]
        n_q = q.shape[0]
        out_pos = np.empty((n_slots, n_q), np.int64)
        out_q = np.empty((n_slots, n_q), np.int64)
        cnt = np.zeros(n_slots, np.int64)
        for c in range(col_lo.shape[0]):
            base = col_lo[c]
            span = col_span[c]
            t0 = col_tab[c]
            prev_t = sk[0] - 1
            prev_p = 0
            for i in range(n_q):
                target = q[i] + base
                lo = 0
                hi = n_ref
                if target >= prev_t:
                    # Queries mostly come sorted: gallop forward from the last answer instead of
                    # a search over all keys (the same first key >= target either way).
                    lo = prev_p
                    step = 1
                    while lo + step < n_ref and sk[lo + step] < target:
                        lo += step
                        step *= 2
                    hi = min(lo + step, n_ref)
                while lo < hi:  # first sorted key >= target
                    mid = (lo + hi) >> 1
                    if sk[mid] < target:
                        lo = mid + 1
                    else:
                        hi = mid
                p = lo
                prev_t = target
                prev_p = lo
                while p < n_ref:
                    d = sk[p] - target
                    if d > span:
                        break
                    m = tab[t0 + d]
                    if m >= 0:
                        j = cnt[m]
                        out_pos[m, j] = p
                        out_q[m, j] = i
                        cnt[m] = j + 1
                    p += 1
        return out_pos, out_q, cnt

    return search


_KERNEL = LazyKernel(_build)


def available() -> bool:
    """Whether Numba imports (the compiled search can be used)."""
    return _KERNEL.get() is not None


def search_columns(
    sorted_keys: np.ndarray,
    queries: np.ndarray,
    col_lo: np.ndarray,
    col_span: np.ndarray,
    col_table: np.ndarray,
    table: np.ndarray,
    n_slots: int,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Every (sorted position, query) pair with ``sorted_keys[pos] - queries[q] - col_lo[c]`` in
    ``0 .. col_span[c]`` and ``table[col_table[c] + that difference]`` a slot ``m >= 0``.

    All arrays int64. Returns ``(pos, q, count)``: slot ``m``'s pairs are
    ``pos[m, :count[m]]`` and ``q[m, :count[m]]``, in ascending query order.
    """
    if not available():
        raise RuntimeError("numba is not available")
    return _KERNEL.get()(sorted_keys, queries, col_lo, col_span, col_table, table, int(n_slots))
