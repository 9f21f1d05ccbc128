"""Coordinate sets of sparse tensors: packed int64 keys, sorted lookup, down-sampling.

A coordinate row is ``(batch, x, y, z, t)`` (int64). ``x, y, z`` are voxel indices at the finest
resolution; a set at spatial stride ``s`` holds only multiples of ``s`` in ``x, y, z`` (``t`` and
``batch`` are never strided: the fourth axis is the scan/map domain and is never pooled).

Keys pack a row into one int64 with the fields ordered batch, x, y, z, t from most to least
significant. Within the packable range the packing is linear, so ``key(c + o) = key(c) + key(o)``
for a small offset ``o``: a whole offset search is one vector addition, and all offsets that differ
only in ``z`` and ``t`` land in one contiguous key range (one "column" search instead of one search
per offset).
"""

from __future__ import annotations

from typing import Any

import torch

__all__ = [
    "COORD_LIMIT",
    "Coords",
    "key_delta",
    "pack",
    "unpack",
]

# Field widths (bits), most significant first: batch 7, x/y/z 17 each, t 4 -> 62 bits, so packed
# keys and keys plus any kernel offset stay positive and never overflow int64.
_B_BITS, _S_BITS, _T_BITS = 7, 17, 4
_S_OFF = 1 << (_S_BITS - 1)
_T_OFF = 1 << (_T_BITS - 1)
_SHIFT_T = 0
_SHIFT_Z = _T_BITS
_SHIFT_Y = _SHIFT_Z + _S_BITS
_SHIFT_X = _SHIFT_Y + _S_BITS
_SHIFT_B = _SHIFT_X + _S_BITS
_MULT = (1 << _SHIFT_B, 1 << _SHIFT_X, 1 << _SHIFT_Y, 1 << _SHIFT_Z, 1 << _SHIFT_T)
# Spatial coordinates must stay this far inside the field so that coordinates plus kernel offsets
# (at most 64 voxels at any stride used here) never carry into a neighbouring field.
_MARGIN = 64
COORD_LIMIT = _S_OFF - _MARGIN
"""Largest allowed |x|, |y|, |z| voxel index (about +-6.5 km at 0.1 m voxels)."""
_T_LIMIT = _T_OFF - 2
_B_LIMIT = (1 << _B_BITS) - 1


def _check_range(coords: torch.Tensor) -> None:
    if coords.shape[0] == 0:
        return
    lo = coords.amin(0).tolist()
    hi = coords.amax(0).tolist()
    if lo[0] < 0 or hi[0] > _B_LIMIT:
        raise ValueError(f"batch index out of range 0..{_B_LIMIT}")
    if min(lo[1:4]) < -COORD_LIMIT or max(hi[1:4]) > COORD_LIMIT:
        raise ValueError(
            f"voxel coordinates exceed +-{COORD_LIMIT}; re-centre the points (subtract an origin) first"
        )
    if lo[4] < -_T_LIMIT or hi[4] > _T_LIMIT:
        raise ValueError(f"t coordinate out of range +-{_T_LIMIT}")


def pack(coords: torch.Tensor) -> torch.Tensor:
    """Pack (N, 5) int64 coordinates (batch, x, y, z, t) into (N,) int64 keys; raises if out of range."""
    _check_range(coords)
    c = coords.to(torch.int64)
    return (
        (c[:, 0] << _SHIFT_B)
        | ((c[:, 1] + _S_OFF) << _SHIFT_X)
        | ((c[:, 2] + _S_OFF) << _SHIFT_Y)
        | ((c[:, 3] + _S_OFF) << _SHIFT_Z)
        | (c[:, 4] + _T_OFF)
    )


def unpack(keys: torch.Tensor) -> torch.Tensor:
    """Inverse of :func:`pack`."""
    k = keys.to(torch.int64)
    smask = (1 << _S_BITS) - 1
    out = torch.empty((k.shape[0], 5), dtype=torch.int64, device=k.device)
    out[:, 0] = k >> _SHIFT_B
    out[:, 1] = ((k >> _SHIFT_X) & smask) - _S_OFF
    out[:, 2] = ((k >> _SHIFT_Y) & smask) - _S_OFF
    out[:, 3] = ((k >> _SHIFT_Z) & smask) - _S_OFF
    out[:, 4] = (k & ((1 << _T_BITS) - 1)) - _T_OFF
    return out


def key_delta(offsets: torch.Tensor) -> torch.Tensor:
    """Key increments (K,) of (K, 5) coordinate offsets (linear part of :func:`pack`)."""
    mult = torch.tensor(_MULT, dtype=torch.int64, device=offsets.device)
    return (offsets.to(torch.int64) * mult).sum(1)


class Coords:
    """An immutable set of unique coordinates at one spatial stride, with lookup and caches.

    Every :class:`~chamelion_cli.model.sparse.tensor.SparseTensor` holds one; tensors on the same
    ``Coords`` object share its caches (kernel maps, down-sampled sets) for the life of a forward
    pass and its backward, so each map is built once.
    """

    def __init__(self, coords: torch.Tensor, stride: int = 1, keys: torch.Tensor | None = None) -> None:
        if coords.ndim != 2 or coords.shape[1] != 5:
            raise ValueError(f"coordinates must be (N, 5) (batch, x, y, z, t), got {tuple(coords.shape)}")
        self.coords = coords.to(torch.int64).contiguous()
        self.stride = int(stride)
        self.keys = pack(self.coords) if keys is None else keys
        self._sorted: tuple[torch.Tensor, torch.Tensor] | None = None
        self.sorted_is_identity = False
        self.cache: dict[Any, Any] = {}

    def __len__(self) -> int:
        return int(self.coords.shape[0])

    @property
    def device(self) -> torch.device:
        """Device of the coordinates."""
        return self.coords.device

    def sorted_keys(self) -> tuple[torch.Tensor, torch.Tensor]:
        """Sorted keys and the permutation ``order`` with ``keys[order] == sorted``."""
        if self._sorted is None:
            if len(self) <= 1 or bool((self.keys[1:] > self.keys[:-1]).all()):
                order = torch.arange(len(self), device=self.device)
                self._sorted = (self.keys, order)
                self.sorted_is_identity = True
            else:
                sk, order = torch.sort(self.keys)
                self._sorted = (sk, order)
        return self._sorted

    @property
    def num_t_values(self) -> int:
        """Number of distinct t coordinates in the set (cached)."""
        n = self.cache.get("num_t")
        if n is None:
            n = int(torch.unique(self.coords[:, 4]).numel()) if len(self) else 0
            self.cache["num_t"] = n
        return n

    def mark_sorted(self) -> None:
        """Declare the keys sorted ascending (the caller guarantees it; skips a check)."""
        self._sorted = (self.keys, torch.arange(len(self), device=self.device))
        self.sorted_is_identity = True

    def lookup(self, query_keys: torch.Tensor) -> torch.Tensor:
        """Row index of each query key in this set, -1 where absent."""
        sk, order = self.sorted_keys()
        if len(self) == 0:
            return torch.full_like(query_keys, -1)
        pos = torch.searchsorted(sk, query_keys).clamp_(max=len(self) - 1)
        hit = sk[pos] == query_keys
        return torch.where(hit, order[pos], torch.full_like(pos, -1))

    def downsample(self, factor: int = 2) -> tuple[Coords, torch.Tensor]:
        """The coarser set at ``stride * factor`` (x, y, z floored) and each row's coarse index.

        Cached: calling it twice returns the same ``Coords`` object, so the coarse tensors of a
        network share their kernel maps.
        """
        ck = ("down", factor)
        if ck not in self.cache:
            s = self.stride * factor
            c = self.coords.clone()
            c[:, 1:4] = torch.div(c[:, 1:4], s, rounding_mode="floor") * s
            keys = pack(c)
            ukeys, inverse = torch.unique(keys, sorted=True, return_inverse=True)
            coarse = Coords(unpack(ukeys), s, keys=ukeys)
            coarse.mark_sorted()
            self.cache[ck] = (coarse, inverse)
        return self.cache[ck]
