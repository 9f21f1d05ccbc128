"""A fused gather-GEMM-scatter convolution kernel for CPU inference (Numba).

Why: on CPU the torch path materializes every pair's product (P x Cout) and its gathered input
(P x Cin) and then scatters them with a sparse product; at the 8-16 channels of the network's fine
levels these passes are memory-bound and cost several times the arithmetic. This kernel walks the
output rows in CSR order and accumulates ``x[in_p] @ W[k_p]`` straight into each output row: no
intermediates, one pass over the pairs.

Deterministic: each output row is summed by one thread in the fixed CSR pair order, whatever the
thread count. Used only for float32 CPU tensors without autograd (inference); training keeps the
torch path and its custom backward. Numba is imported lazily, and the kernel is compiled on first
use (cached on disk by Numba).
"""

from __future__ import annotations

from typing import cast

import numpy as np
import torch

from chamelion_cli.model.sparse._lazy import LazyKernel
from chamelion_cli.model.sparse.kernel_map import KernelMap

__all__ = ["available", "fused_conv"]


def _build():
    import os

    import numba

    from chamelion_cli.geometry._jit import njit_cached

    if "NUMBA_THREADING_LAYER" not in os.environ:
        # Numba's "omp" layer brings a second OpenMP runtime next to torch's; the two pools
        # spinning against each other were measured several times slower here.
        numba.config.THREADING_LAYER = "workqueue"  # type: ignore[attr-defined]  # set at import time

    @njit_cached(parallel=True, nogil=True, boundscheck=False)
    def conv_rows(x, w, crow, src, koff, out):  # pragma: no cover - compiled
        n_out = crow.shape[0] - 1
        cin = x.shape[1]
        cout = w.shape[2]
        # Rows in blocks so each thread gets a contiguous run of output rows.
        block = 64
        n_blocks = (n_out + block - 1) // block
        for bi in numba.prange(n_blocks):
            r0 = bi * block
            r1 = min(r0 + block, n_out)
            for i in range(r0, r1):
                for p in range(crow[i], crow[i + 1]):
                    j = src[p]
                    k = koff[p]
                    for a in range(cin):
                        xv = x[j, a]
                        for b in range(cout):
                            out[i, b] += xv * w[k, a, b]

    return conv_rows


_KERNEL = LazyKernel(_build)


def available() -> bool:
    """Whether Numba imports (the fused kernel can be used)."""
    return _KERNEL.get() is not None


def _csr_arrays(km: KernelMap) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """CSR over output rows: row pointers, input row and offset of each pair (cached on the map)."""
    arrs = cast("tuple[np.ndarray, np.ndarray, np.ndarray] | None", km._csr.get(("fused", torch.int64)))
    if arrs is None:
        crow, order = km.row_order("out")
        counts = torch.tensor([km.bounds[k + 1] - km.bounds[k] for k in range(km.volume)])
        kid = torch.repeat_interleave(torch.arange(km.volume, dtype=torch.int32), counts)
        arrs = (crow.numpy(), km.in_idx[order].to(torch.int32).numpy(), kid[order].numpy())
        km._csr[("fused", torch.int64)] = arrs
    return arrs


def _run(x: np.ndarray, w: np.ndarray, km: KernelMap, out: np.ndarray) -> None:
    if km.parts is not None:
        for part, i0, o0 in km.parts:
            if part.num_pairs:
                _run(x[i0 : i0 + part.n_in], w, part, out[o0 : o0 + part.n_out])
        return
    if km.num_pairs == 0:
        return
    crow, src, koff = _csr_arrays(km)
    _KERNEL.get()(x, w, crow, src, koff, out)


def fused_conv(
    x: torch.Tensor, weight: torch.Tensor, kmap: KernelMap, bias: torch.Tensor | None = None
) -> torch.Tensor:
    """Same result as :func:`~chamelion_cli.model.sparse.ops.sparse_conv` (float32, CPU, no grad)."""
    import numba

    if not available():
        raise RuntimeError("numba is not installed")
    ceiling = numba.config.NUMBA_NUM_THREADS  # type: ignore[attr-defined]  # set at import time
    numba.set_num_threads(max(1, min(torch.get_num_threads(), ceiling)))
    if bias is not None:
        out = bias.detach().to(torch.float32).expand(kmap.n_out, -1).contiguous()
    else:
        out = torch.zeros((kmap.n_out, weight.shape[2]), dtype=torch.float32)
    _run(
        x.detach().contiguous().numpy(),
        weight.detach().contiguous().numpy(),
        kmap,
        out.numpy(),
    )
    return out
