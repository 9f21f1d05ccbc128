"""A small sparse-convolution engine in plain PyTorch (CPU and CUDA).

Why its own: MinkowskiEngine has no release since 2021 and no CPU wheels; spconv's CPU build gave
wrong, run-to-run different results with more than one thread here and has no CPU backward.

Pieces: :class:`Coords` (coordinate sets, packed keys, caches), :class:`SparseTensor`,
:func:`quantize_points`, kernel maps (:mod:`.kernel_map`), the gather-matmul-scatter convolution
with a custom backward (:func:`sparse_conv`), and layers (:mod:`.nn`).
"""

from chamelion_cli.model.sparse.coords import Coords, pack, unpack
from chamelion_cli.model.sparse.kernel_map import (
    KernelMap,
    down_kernel_map,
    kernel_offsets,
    submanifold_kernel_map,
    up_kernel_map,
)
from chamelion_cli.model.sparse.nn import BatchNorm, DownConv, Linear, ReLU, SubmConv, UpConv, cat
from chamelion_cli.model.sparse.ops import release_workspace, sparse_conv, sparse_conv_naive
from chamelion_cli.model.sparse.tensor import SparseTensor, quantize, quantize_points

__all__ = [
    "BatchNorm",
    "Coords",
    "DownConv",
    "KernelMap",
    "Linear",
    "ReLU",
    "SparseTensor",
    "SubmConv",
    "UpConv",
    "cat",
    "down_kernel_map",
    "kernel_offsets",
    "pack",
    "quantize",
    "quantize_points",
    "release_workspace",
    "sparse_conv",
    "sparse_conv_naive",
    "submanifold_kernel_map",
    "unpack",
    "up_kernel_map",
]
