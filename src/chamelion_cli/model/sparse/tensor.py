"""The sparse tensor (coordinates + features) and quantization of points into voxels."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from chamelion_cli.model.sparse.coords import Coords, pack, unpack

__all__ = ["SparseTensor", "quantize", "quantize_points"]


@dataclass
class SparseTensor:
    """Features ``feats`` (N, C) on the coordinate set ``coords`` (N rows, one stride).

    Operations return new tensors; tensors that share a ``Coords`` object share its kernel-map
    cache, so build every tensor of one forward pass from the same input.
    """

    feats: torch.Tensor
    coords: Coords

    def __post_init__(self) -> None:
        if self.feats.ndim != 2 or self.feats.shape[0] != len(self.coords):
            raise ValueError(
                f"features must be (N, C) with N = {len(self.coords)} coordinates, "
                f"got {tuple(self.feats.shape)}"
            )

    @property
    def stride(self) -> int:
        """Spatial stride (in finest voxels) of the coordinates."""
        return self.coords.stride

    @property
    def num_channels(self) -> int:
        """Feature channels."""
        return int(self.feats.shape[1])

    def __len__(self) -> int:
        return int(self.feats.shape[0])

    def replace(self, feats: torch.Tensor) -> SparseTensor:
        """A tensor with new features on the same coordinates."""
        return SparseTensor(feats, self.coords)

    def to_dense(self, shape: tuple[int, ...] | None = None) -> torch.Tensor:
        """Dense (B, C, X, Y, Z, T) array over non-negative coordinates (divided by the stride); for tests."""
        c = self.coords.coords.clone()
        c[:, 1:4] = torch.div(c[:, 1:4], self.stride, rounding_mode="floor")
        if shape is None:
            hi = (c.amax(0) + 1).tolist() if len(c) else [1] * 5
            shape = (hi[0], self.num_channels, hi[1], hi[2], hi[3], hi[4])
        out = self.feats.new_zeros(shape)
        out[c[:, 0], :, c[:, 1], c[:, 2], c[:, 3], c[:, 4]] = self.feats
        return out


def quantize(coords: torch.Tensor) -> tuple[Coords, torch.Tensor]:
    """Unique voxels of integer rows (N, 5) and the row -> voxel index (sorted by key)."""
    keys = pack(coords)
    ukeys, inverse = torch.unique(keys, sorted=True, return_inverse=True)
    c = Coords(unpack(ukeys), 1, keys=ukeys)
    c.mark_sorted()
    return c, inverse


def quantize_points(
    points: np.ndarray | torch.Tensor,
    voxel: float,
    t: int | np.ndarray | torch.Tensor = 0,
    batch: int | np.ndarray | torch.Tensor = 0,
    origin: np.ndarray | None = None,
    device: torch.device | str = "cpu",
) -> tuple[Coords, torch.Tensor]:
    """Voxelize (N, 3) points at ``voxel`` metres: the unique voxels and each point's voxel index.

    ``t`` and ``batch`` are scalars or per-point arrays. ``origin`` (3,) metres is subtracted first
    (keep coordinates within the packable range, about +-6.5 km at 0.1 m).
    """
    pts = torch.as_tensor(np.asarray(points, dtype=np.float64) if not torch.is_tensor(points) else points)
    pts = pts.to(torch.float64)
    if pts.ndim != 2 or pts.shape[1] != 3:
        raise ValueError(f"points must be (N, 3), got {tuple(pts.shape)}")
    if origin is not None:
        pts = pts - torch.as_tensor(np.asarray(origin, dtype=np.float64))
    n = pts.shape[0]
    rows = torch.empty((n, 5), dtype=torch.int64)
    rows[:, 0] = torch.as_tensor(batch, dtype=torch.int64)
    rows[:, 1:4] = torch.floor(pts / voxel).to(torch.int64)
    rows[:, 4] = torch.as_tensor(t, dtype=torch.int64)
    coords, inverse = quantize(rows.to(device))
    return coords, inverse
