"""Sparse layers (``torch.nn.Module``s over :class:`SparseTensor`).

Weights of a convolution are (K, Cin, Cout), K the kernel volume in the offset order of
:func:`~chamelion_cli.model.sparse.kernel_map.kernel_offsets`. A layer's ``fold_bn(bn)`` merges a
following batch norm (eval statistics) into its weight and bias for inference.
"""

from __future__ import annotations

import math

import torch
from torch import nn

from chamelion_cli.model.sparse.kernel_map import (
    KernelSize,
    down_kernel_map,
    submanifold_kernel_map,
    up_kernel_map,
)
from chamelion_cli.model.sparse.ops import sparse_conv
from chamelion_cli.model.sparse.reduce import batch_norm_train, linear
from chamelion_cli.model.sparse.tensor import SparseTensor

__all__ = [
    "BatchNorm",
    "DownConv",
    "Linear",
    "ReLU",
    "SubmConv",
    "UpConv",
    "cat",
]


def _as_kernel(kernel: int | tuple[int, ...]) -> KernelSize:
    if isinstance(kernel, int):
        return (kernel, kernel, kernel, kernel)
    k = tuple(int(v) for v in kernel)
    if len(k) == 3:
        k = (*k, 1)
    if len(k) != 4 or min(k) < 1:
        raise ValueError(f"kernel size must be an int or 3/4 positive ints, got {kernel}")
    return k


class _ConvBase(nn.Module):
    def __init__(self, in_channels: int, out_channels: int, kernel: KernelSize, bias: bool) -> None:
        super().__init__()
        self.in_channels, self.out_channels, self.kernel = in_channels, out_channels, kernel
        volume = math.prod(kernel)
        self.weight = nn.Parameter(torch.empty(volume, in_channels, out_channels))
        self.bias = nn.Parameter(torch.zeros(out_channels)) if bias else None
        # He initialization over the true fan-in (kernel volume x input channels).
        nn.init.normal_(self.weight, 0.0, math.sqrt(2.0 / (volume * in_channels)))

    @torch.no_grad()
    def fold_bn(self, bn: nn.BatchNorm1d) -> None:
        """Merge an eval-mode batch norm that follows this layer into weight and bias."""
        assert bn.running_mean is not None and bn.running_var is not None  # track_running_stats
        scale = bn.weight / torch.sqrt(bn.running_var + bn.eps)
        shift = bn.bias - bn.running_mean * scale
        self.weight.mul_(scale.view(1, 1, -1))
        b = shift if self.bias is None else self.bias * scale + shift
        self.bias = nn.Parameter(b.clone())

    def extra_repr(self) -> str:
        return f"{self.in_channels}, {self.out_channels}, kernel={self.kernel}, bias={self.bias is not None}"


class SubmConv(_ConvBase):
    """Submanifold convolution: outputs on the input's coordinates; per-axis kernel (x, y, z, t)."""

    def __init__(
        self, in_channels: int, out_channels: int, kernel: int | tuple[int, ...] = 3, bias: bool = False
    ) -> None:
        super().__init__(in_channels, out_channels, _as_kernel(kernel), bias)

    def forward(self, x: SparseTensor) -> SparseTensor:
        km = submanifold_kernel_map(x.coords, self.kernel)
        return x.replace(sparse_conv(x.feats, self.weight, km, self.bias))


class DownConv(_ConvBase):
    """Strided convolution (stride ``factor`` in x, y, z only) onto the coarser coordinates."""

    def __init__(
        self,
        in_channels: int,
        out_channels: int,
        kernel: int | tuple[int, ...] = (2, 2, 2, 1),
        factor: int = 2,
        bias: bool = False,
    ) -> None:
        super().__init__(in_channels, out_channels, _as_kernel(kernel), bias)
        self.factor = factor

    def forward(self, x: SparseTensor) -> SparseTensor:
        coarse, km = down_kernel_map(x.coords, self.kernel, self.factor)
        return SparseTensor(sparse_conv(x.feats, self.weight, km, self.bias), coarse)


class UpConv(_ConvBase):
    """Transposed convolution from a coarse tensor back onto the finer coordinates it came from.

    ``target`` is the fine tensor (or its coordinates) whose down-sampling produced ``x``.
    Weight offset ``k`` maps coarse features to the fine voxel at offset ``k`` inside the block.
    """

    def __init__(
        self,
        in_channels: int,
        out_channels: int,
        kernel: int | tuple[int, ...] = (2, 2, 2, 1),
        factor: int = 2,
        bias: bool = False,
    ) -> None:
        super().__init__(in_channels, out_channels, _as_kernel(kernel), bias)
        self.factor = factor

    def forward(self, x: SparseTensor, target: SparseTensor) -> SparseTensor:
        coarse, km = up_kernel_map(target.coords, self.kernel, self.factor)
        if coarse is not x.coords:
            raise ValueError("UpConv: x does not live on the down-sampled coordinates of target")
        return SparseTensor(sparse_conv(x.feats, self.weight, km, self.bias), target.coords)


class Linear(nn.Linear):
    """1x1 convolution: a linear map of each voxel's features (thread-count-independent backward)."""

    def forward(self, x: SparseTensor) -> SparseTensor:  # type: ignore[override]
        return x.replace(linear(x.feats, self.weight, self.bias))

    @torch.no_grad()
    def fold_bn(self, bn: nn.BatchNorm1d) -> None:
        """Merge an eval-mode batch norm that follows this layer into weight and bias."""
        assert bn.running_mean is not None and bn.running_var is not None  # track_running_stats
        scale = bn.weight / torch.sqrt(bn.running_var + bn.eps)
        shift = bn.bias - bn.running_mean * scale
        self.weight.mul_(scale.view(-1, 1))
        b = shift if self.bias is None else self.bias * scale + shift
        self.bias = nn.Parameter(b.clone())


class BatchNorm(nn.BatchNorm1d):
    """Batch norm over the voxels' features; training statistics are summed in a fixed order
    (:mod:`.reduce`), so results do not depend on the thread count."""

    def forward(self, x: SparseTensor) -> SparseTensor:  # type: ignore[override]
        if self.training and x.feats.dtype in (torch.float32, torch.float64):
            return x.replace(batch_norm_train(x.feats, self))
        return x.replace(super().forward(x.feats))


class ReLU(nn.Module):
    """ReLU on the features."""

    def forward(self, x: SparseTensor) -> SparseTensor:
        return x.replace(torch.relu(x.feats))


def cat(*tensors: SparseTensor) -> SparseTensor:
    """Concatenate the channels of tensors on the same coordinates."""
    first = tensors[0]
    for t in tensors[1:]:
        if t.coords is not first.coords:
            raise ValueError("cat: tensors must share one coordinate set")
    return first.replace(torch.cat([t.feats for t in tensors], dim=1))
