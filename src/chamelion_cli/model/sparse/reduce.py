"""Thread-count-independent reductions and the layers that need them in training.

ATen and MKL split long reductions across threads (a column sum over many rows, the K axis of a
GEMM computing a weight gradient), so batch-norm statistics and linear-layer weight gradients
came out with different bits for 1 and 2 threads (checked). These versions fix the order: rows are
summed in 1024-row chunks (parallel over chunks x columns, one thread per output element), then
the chunk sums are combined sequentially in float64 (``cumsum``), so every thread count gives the
same bits.
"""

from __future__ import annotations

import torch

__all__ = ["batch_norm_train", "colsum", "linear"]

_ROWS = 1024


def colsum(x: torch.Tensor) -> torch.Tensor:
    """Column sums (C,) of a (N, C) matrix in a fixed order, in the input dtype."""
    n, c = x.shape
    if n == 0:
        return x.new_zeros(c)
    chunks = (n + _ROWS - 1) // _ROWS
    pad = chunks * _ROWS - n
    xp = torch.cat([x, x.new_zeros((pad, c))]) if pad else x
    part = xp.reshape(chunks, _ROWS, c).sum(1)
    return part.double().cumsum(0)[-1].to(x.dtype)


def _weight_grad(g: torch.Tensor, x: torch.Tensor) -> torch.Tensor:
    """g^T x (Cout, Cin) over rows, chunked like :func:`colsum` (batched GEMM, then a fixed sum)."""
    n = x.shape[0]
    chunks = max(2, (n + _ROWS - 1) // _ROWS)  # never one chunk: MKL would split its K axis
    pad = chunks * _ROWS - n
    if pad:
        x = torch.cat([x, x.new_zeros((pad, x.shape[1]))])
        g = torch.cat([g, g.new_zeros((pad, g.shape[1]))])
    per = torch.bmm(g.reshape(chunks, _ROWS, -1).transpose(1, 2), x.reshape(chunks, _ROWS, -1))
    return per.double().cumsum(0)[-1].to(x.dtype)


def _rows_times(x: torch.Tensor, weight: torch.Tensor) -> torch.Tensor:
    """``x @ weight.T``. A single output column is a matrix-vector product, whose per-row result
    was seen to depend on how rows fall on threads; a row-wise reduction does not."""
    if weight.shape[0] == 1:
        return (x * weight[0]).sum(1, keepdim=True)
    return x @ weight.t()


class _Linear(torch.autograd.Function):
    @staticmethod
    def forward(ctx, x, weight, bias):
        ctx.save_for_backward(x, weight)
        ctx.has_bias = bias is not None
        out = _rows_times(x, weight)
        return out + bias if bias is not None else out

    @staticmethod
    def backward(ctx, g):
        x, weight = ctx.saved_tensors
        g = g.contiguous()
        gx = g @ weight if ctx.needs_input_grad[0] else None
        gw = _weight_grad(g, x) if ctx.needs_input_grad[1] else None
        gb = colsum(g) if ctx.has_bias and ctx.needs_input_grad[2] else None
        return gx, gw, gb


def linear(x: torch.Tensor, weight: torch.Tensor, bias: torch.Tensor | None) -> torch.Tensor:
    """``x @ weight.T + bias`` with a thread-count-independent backward."""
    if torch.is_grad_enabled() and (x.requires_grad or weight.requires_grad):
        return _Linear.apply(x, weight, bias)
    out = _rows_times(x, weight)
    return out + bias if bias is not None else out


class _BatchNorm(torch.autograd.Function):
    @staticmethod
    def forward(ctx, x, weight, bias, eps):
        n = x.shape[0]
        mean = colsum(x) / n
        xc = x - mean
        var = colsum(xc * xc) / n
        invstd = torch.rsqrt(var + eps)
        xhat = xc * invstd
        ctx.save_for_backward(xhat, invstd, weight)
        return xhat * weight + bias, mean, var

    @staticmethod
    def backward(ctx, g, _gm, _gv):
        xhat, invstd, weight = ctx.saved_tensors
        n = xhat.shape[0]
        g = g.contiguous()
        sg = colsum(g)
        sgx = colsum(g * xhat)
        gx = (weight * invstd / n) * (n * g - sg - xhat * sgx)
        return gx, sgx, sg, None


def batch_norm_train(x: torch.Tensor, bn: torch.nn.BatchNorm1d) -> torch.Tensor:
    """Training-mode batch norm with deterministic statistics; updates ``bn``'s running stats."""
    n = x.shape[0]
    if n < 2:
        raise ValueError(f"batch norm in training needs more than 1 voxel, got {n}")
    y, mean, var = _BatchNorm.apply(x, bn.weight, bn.bias, bn.eps)
    # BatchNorm1d built with track_running_stats (the default) has all three buffers.
    assert bn.running_mean is not None and bn.running_var is not None and bn.num_batches_tracked is not None
    with torch.no_grad():
        m = bn.momentum if bn.momentum is not None else 0.1
        bn.running_mean.mul_(1 - m).add_(mean.detach(), alpha=m)
        bn.running_var.mul_(1 - m).add_(var.detach() * (n / (n - 1)), alpha=m)
        bn.num_batches_tracked += 1
    return y
