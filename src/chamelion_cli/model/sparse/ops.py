"""Sparse convolution as gather -> per-offset matmul -> scatter, with a custom autograd backward.

Forward, for offset ``k`` with pairs ``(in_p, out_p)``: ``Y_p = X[in_p] @ W_k``; then
``out = S_out @ Y`` with ``S_out`` the (n_out x P) CSR 0/1 scatter matrix. The backward never
keeps ``Y``: ``dY = dOut[out_p]`` (a gather), ``dW_k = X[in_p]^T dY_p`` and
``dX = S_in @ (dY_p W_k^T)``. That is measured 1.5-2x faster than letting autograd trace the
gathers and scatters, and it needs less memory.

Determinism: gathers, the row-split GEMMs and the CSR products (one thread per output row) give
the same bits for any thread count. The weight gradient is a long reduction that MKL's GEMM splits
across threads (measured: different bits with 1 and 2 threads), so it is computed as a batched
GEMM over fixed 256-row chunks (one chunk per thread, never split) and the chunks are summed by a
reduction that parallelizes over output elements only.
"""

from __future__ import annotations

import os
import threading

import torch

from chamelion_cli.model.sparse.kernel_map import KernelMap

__all__ = ["get_backend", "set_backend", "sparse_conv", "sparse_conv_naive"]

_CHUNK = 256
_local = threading.local()
_BACKENDS = ("auto", "torch", "numba")
_backend = os.environ.get("CHAMELION_SPARSE_BACKEND", "auto")
# The fused kernel does the arithmetic with plain vector loops; it wins where the torch path is
# memory-bound (few channels) and loses to MKL's GEMM at wide layers (see docs/benchmarks.md).
_FUSED_MAX_WEIGHT = 24 * 16


def set_backend(name: str) -> None:
    """Inference backend for CPU float32 convolutions without autograd.

    ``"auto"`` (default): the fused Numba kernel (:mod:`.fused`) where it is faster (up to
    ``Cin x Cout`` = 384) and Numba is installed, else the torch path; ``"torch"``: always the
    torch path; ``"numba"``: always the fused kernel. Training (autograd) and CUDA always use torch.
    The environment variable ``CHAMELION_SPARSE_BACKEND`` sets the initial value.
    """
    global _backend
    if name not in _BACKENDS:
        raise ValueError(f"backend must be one of {_BACKENDS}, got {name!r}")
    _backend = name


def get_backend() -> str:
    """The current inference backend name."""
    return _backend


def _use_fused(x: torch.Tensor, weight: torch.Tensor) -> bool:
    if _backend == "torch" or x.device.type != "cpu" or x.dtype != torch.float32:
        return False
    if _backend == "auto" and weight.shape[1] * weight.shape[2] > _FUSED_MAX_WEIGHT:
        return False
    from chamelion_cli.model.sparse import fused

    return fused.available()


def _workspace(name: str, rows: int, cols: int, like: torch.Tensor) -> torch.Tensor:
    """A reusable (rows, cols) scratch matrix.

    Fresh multi-megabyte allocations page-fault on every call on this VM (measured ~3x the cost of
    filling the buffer), and the per-pair products are transient, so they live in a buffer that
    grows and is reused. Thread-local, one per name.
    """
    store = getattr(_local, "store", None)
    if store is None:
        store = _local.store = {}
    # A buffer made under inference_mode is an inference tensor: reusing it outside (training after a
    # detect run in the same process) raises "Inplace update to inference tensor", so keep them apart.
    key = (name, like.device, like.dtype, torch.is_inference_mode_enabled())
    buf = store.get(key)
    need = rows * cols
    if buf is None or buf.numel() < need:
        buf = torch.empty(max(need, 1), dtype=like.dtype, device=like.device)
        store[key] = buf
    return buf[:need].view(rows, cols)


def release_workspace() -> None:
    """Free the scratch buffers of this thread (they are kept between calls for speed)."""
    _local.store = {}


def _gather_mm(x: torch.Tensor, weight: torch.Tensor, kmap: KernelMap, name: str) -> torch.Tensor:
    """Per-pair products (P, Cout): row p is ``x[in_p] @ weight[k(p)]``."""
    y = _workspace(name, kmap.num_pairs, weight.shape[2], x)
    b = kmap.bounds
    idx = kmap.in_idx
    for k in range(kmap.volume):
        s, e = b[k], b[k + 1]
        if e > s:
            torch.mm(x.index_select(0, idx[s:e]), weight[k], out=y[s:e])
    return y


def _conv_forward(x: torch.Tensor, weight: torch.Tensor, kmap: KernelMap) -> torch.Tensor:
    if kmap.parts is not None:
        out = x.new_empty((kmap.n_out, weight.shape[2]))
        # Blocks cover equal or disjoint row ranges: the first block on a range writes it,
        # later ones add (saves a zero fill and an add per block).
        written: set[tuple[int, int]] = set()
        for part, i0, o0 in kmap.parts:
            rng = (o0, part.n_out)
            if rng in written:
                if part.num_pairs:
                    out[o0 : o0 + part.n_out] += _conv_forward(x[i0 : i0 + part.n_in], weight, part)
            else:
                out[o0 : o0 + part.n_out] = _conv_forward(x[i0 : i0 + part.n_in], weight, part)
                written.add(rng)
        covered = sum(n for _, n in written)
        if covered != kmap.n_out:
            raise ValueError("composite kernel map: blocks do not tile the output rows")
        return out
    if kmap.num_pairs == 0:
        return x.new_zeros((kmap.n_out, weight.shape[2]))
    return kmap.scatter_out(_gather_mm(x, weight, kmap, "fwd"))


def _weight_grad(x: torch.Tensor, grad_out: torch.Tensor, kmap: KernelMap) -> torch.Tensor:
    """dW (K, Cin, Cout), summed in an order independent of the thread count."""
    vol, cin, cout = kmap.volume, x.shape[1], grad_out.shape[1]
    dev = x.device
    counts = torch.tensor([kmap.bounds[k + 1] - kmap.bounds[k] for k in range(vol)])
    chunks = (counts + _CHUNK - 1) // _CHUNK
    n_chunks = int(chunks.sum())
    if n_chunks == 0:
        return x.new_zeros((vol, cin, cout))
    # Never a single chunk: MKL threads a lone GEMM along its reduction axis.
    total = max(n_chunks, 2) * _CHUNK
    # Padded pair layout: each offset's pairs start on a chunk boundary; padding points at an
    # appended zero row so padded products are exact zeros.
    pad_start = torch.cumsum(chunks, 0) - chunks
    src = torch.arange(kmap.num_pairs, device=dev)
    kid = torch.repeat_interleave(torch.arange(vol), counts).to(dev)
    start = torch.tensor(kmap.bounds[:-1], device=dev)
    dst = (pad_start.to(dev) * _CHUNK)[kid] + (src - start[kid])
    in_pad = torch.full((total,), x.shape[0], dtype=torch.int64, device=dev)
    out_pad = torch.full((total,), grad_out.shape[0], dtype=torch.int64, device=dev)
    in_pad[dst] = kmap.in_idx
    out_pad[dst] = kmap.out_idx
    xe = torch.cat([x, x.new_zeros((1, cin))])
    ge = torch.cat([grad_out, grad_out.new_zeros((1, cout))])
    a = xe.index_select(0, in_pad).view(-1, _CHUNK, cin)
    g = ge.index_select(0, out_pad).view(-1, _CHUNK, cout)
    per_chunk = torch.bmm(a.transpose(1, 2), g)
    dw = x.new_zeros((vol, cin, cout))
    c0 = pad_start.tolist()
    for k, n in enumerate(chunks.tolist()):
        if n:
            dw[k] = per_chunk[c0[k] : c0[k] + n].sum(0)
    return dw


class _SparseConvFunction(torch.autograd.Function):
    @staticmethod
    def forward(ctx, x: torch.Tensor, weight: torch.Tensor, kmap: KernelMap) -> torch.Tensor:
        ctx.save_for_backward(x, weight)
        ctx.kmap = kmap
        return _conv_forward(x, weight, kmap)

    @staticmethod
    def backward(ctx, grad_out: torch.Tensor):
        x, weight = ctx.saved_tensors
        kmap: KernelMap = ctx.kmap
        gx, gw = _conv_backward(
            x, weight, grad_out.contiguous(), kmap, ctx.needs_input_grad[0], ctx.needs_input_grad[1]
        )
        return gx, gw, None


def _conv_backward(
    x: torch.Tensor, weight: torch.Tensor, grad_out: torch.Tensor, kmap: KernelMap, need_x: bool, need_w: bool
) -> tuple[torch.Tensor | None, torch.Tensor | None]:
    gx = torch.zeros_like(x) if need_x else None
    gw = torch.zeros_like(weight) if need_w else None
    if kmap.parts is not None:
        # Blocks are accumulated in their fixed list order: still deterministic.
        for part, i0, o0 in kmap.parts:
            if not part.num_pairs:
                continue
            px, pw = _conv_backward(
                x[i0 : i0 + part.n_in], weight, grad_out[o0 : o0 + part.n_out], part, need_x, need_w
            )
            if gx is not None and px is not None:
                gx[i0 : i0 + part.n_in] += px
            if gw is not None and pw is not None:
                gw += pw
        return gx, gw
    if kmap.num_pairs == 0:
        return gx, gw
    if need_w:
        gw = _weight_grad(x, grad_out, kmap)
    if need_x:
        z = _workspace("bwd", kmap.num_pairs, x.shape[1], x)
        b = kmap.bounds
        oi = kmap.out_idx
        for k in range(kmap.volume):
            s, e = b[k], b[k + 1]
            if e > s:
                torch.mm(grad_out.index_select(0, oi[s:e]), weight[k].t(), out=z[s:e])
        gx = kmap.scatter_in(z)
    return gx, gw


def sparse_conv(
    x: torch.Tensor, weight: torch.Tensor, kmap: KernelMap, bias: torch.Tensor | None = None
) -> torch.Tensor:
    """Sparse convolution of features ``x`` (n_in, Cin) by ``weight`` (K, Cin, Cout) over ``kmap``.

    Returns (n_out, Cout). Under CPU/CUDA autocast the convolution itself runs in float32 (the
    sparse product is float32-only) and returns float32.
    """
    if weight.shape[0] != kmap.volume:
        raise ValueError(f"weight has {weight.shape[0]} offsets, the kernel map {kmap.volume}")
    if torch.is_autocast_enabled(x.device.type):
        x, weight = x.float(), weight.float()
        bias = None if bias is None else bias.float()
        with torch.autocast(x.device.type, enabled=False):
            return sparse_conv(x, weight, kmap, bias)
    if weight.dtype != x.dtype:
        weight = weight.to(x.dtype)
    x = x.contiguous()
    if torch.is_grad_enabled() and (x.requires_grad or weight.requires_grad):
        out = _SparseConvFunction.apply(x, weight, kmap)
    elif _use_fused(x, weight):
        from chamelion_cli.model.sparse.fused import fused_conv

        return fused_conv(x, weight, kmap, bias)
    else:
        out = _conv_forward(x, weight, kmap)
        if bias is not None:
            return out.add_(bias)  # a fresh tensor: in place is safe and saves a pass
        return out
    if bias is not None:
        out = out + bias
    return out


def sparse_conv_naive(
    x: torch.Tensor, weight: torch.Tensor, kmap: KernelMap, bias: torch.Tensor | None = None
) -> torch.Tensor:
    """The straightforward variant: plain autograd over gather, matmul and ``index_add_``.

    Kept as the benchmark baseline and as an independent check of the custom backward.
    """
    if kmap.parts is not None:
        raise NotImplementedError("sparse_conv_naive: composite kernel maps are not supported")
    out = x.new_zeros((kmap.n_out, weight.shape[2]))
    b = kmap.bounds
    for k in range(kmap.volume):
        s, e = b[k], b[k + 1]
        if e > s:
            out = out.index_add(0, kmap.out_idx[s:e], x[kmap.in_idx[s:e]] @ weight[k])
    if bias is not None:
        out = out + bias
    return out
