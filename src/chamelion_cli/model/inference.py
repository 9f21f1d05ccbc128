"""Inference with the change network, one frame at a time: the map-side cache and per-point outputs.

Use::

    from chamelion_cli.model import ChangeNet, ChangeNetConfig, MapCache, predict_points
    net = ChangeNet(ChangeNetConfig()).fused()       # eval mode, batch norm folded
    cache = MapCache(net, map_points)                 # once per prior-map crop (map frame, float)
    pred = predict_points(net, scan_points_in_map_frame, cache)
    pred.scan_p_change, pred.map_p_removed, pred.scan_confidence, pred.map_confidence

``MapCache`` holds everything that depends only on the prior map: its voxels at every stride, the
map-to-map kernel maps with their scatter matrices, and the map half of the stem output (the stem
kernel is 1 along t, so it never sees the scan). Rebuild it when the map crop changes; its origin
(aligned to the coarsest stride) is shared by every frame that uses it. The network, its input
and the input helpers used here are in :mod:`chamelion_cli.model.network`.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import torch

from chamelion_cli.model.network import (
    MAP_T,
    SCAN_T,
    ChangeNet,
    NetInput,
    aligned_origin,
    as_points,
    build_input,
    domain_feats,
    quantize_domain,
)
from chamelion_cli.model.sparse import (
    Coords,
    KernelMap,
    SparseTensor,
    down_kernel_map,
    kernel_offsets,
    submanifold_kernel_map,
)
from chamelion_cli.model.sparse.kernel_map import _mirror_index, assemble, mirrored, search_pieces

__all__ = ["MapCache", "PointPredictions", "predict_points"]


class MapCache:
    """Everything about one prior-map crop that does not depend on the scan, for fast inference.

    Built once per map crop with the (eval, preferably :meth:`ChangeNet.fused`) network that will
    use it: the map voxels at every stride, the map-to-map kernel maps (with their scatter
    matrices) of every block, the map down-sampling maps, and the stem output on the map voxels.
    :meth:`input` then builds a frame's :class:`NetInput` from the scan alone, rebuilding only the
    scan-side and scan-to-map parts. The cache is tied to the network's current weights.
    """

    def __init__(
        self,
        model: ChangeNet,
        map_points: np.ndarray | torch.Tensor,
        origin: np.ndarray | None = None,
        device: torch.device | str | None = None,
    ) -> None:
        if model.training:
            raise ValueError("MapCache needs an eval-mode network (call .eval() or .fused() first)")
        cfg = model.config
        self.config = cfg
        self.device = torch.device(device) if device is not None else next(model.parameters()).device
        mp = as_points(map_points, "map points")
        self.origin = (
            aligned_origin(mp, cfg.voxel_size, 2**cfg.levels)
            if origin is None
            else np.asarray(origin, dtype=np.float64)
        )
        coords, self.map_index = quantize_domain(
            mp, cfg.voxel_size, MAP_T, self.origin, self.device, "map points"
        )
        self.levels: list[Coords] = [coords]
        self.down_maps: list[KernelMap] = []
        for _ in range(cfg.levels):
            coarse, km = down_kernel_map(self.levels[-1], cfg.down_kernel)
            self.levels.append(coarse)
            self.down_maps.append(km)
        vol = int(np.prod(cfg.block_kernel))
        self._cross_select = kernel_offsets(cfg.block_kernel)[:, 4] == (MAP_T - SCAN_T)
        self._mirror = _mirror_index(kernel_offsets(cfg.block_kernel)).tolist()
        self._volume = vol
        # Level 0 (the finest) is convolved with the block kernel only by a last decoder stage
        # that has convolutions; skipping its map is most of the per-frame input cost.
        assert cfg.decoder_convs is not None  # resolved in ChangeNetConfig.__post_init__
        self._sub_levels = [lvl for lvl in range(cfg.levels + 1) if lvl > 0 or cfg.decoder_convs[-1] > 0]
        for c in (self.levels[lvl] for lvl in self._sub_levels):
            km = submanifold_kernel_map(c, cfg.block_kernel)
            km._matrix("out", torch.float32)
            if model.training:
                km._matrix("in", torch.float32)
        for km in self.down_maps:
            km._matrix("out", torch.float32)
            km.transposed()._matrix("out", torch.float32)
        with torch.no_grad():
            feats = domain_feats(len(coords), 0, self.device)
            self.map_stem = model.stem(SparseTensor(feats, coords)).feats

    @property
    def num_map_voxels(self) -> int:
        """Map voxels at the finest stride."""
        return len(self.levels[0])

    def input(self, scan_points: np.ndarray | torch.Tensor) -> NetInput:
        """The network input for one scan (map frame, metres) against this map crop."""
        cfg = self.config
        scan = as_points(scan_points, "scan points")
        sc, si = quantize_domain(scan, cfg.voxel_size, SCAN_T, self.origin, self.device, "scan points")
        scan_levels = [sc]
        scan_down: list[KernelMap] = []
        for _ in range(cfg.levels):
            coarse, km = down_kernel_map(scan_levels[-1], cfg.down_kernel)
            scan_levels.append(coarse)
            scan_down.append(km)
        unions: list[Coords] = []
        for lvl, (m, s) in enumerate(zip(self.levels, scan_levels, strict=True)):
            u = Coords(torch.cat([m.coords, s.coords]), m.stride, keys=torch.cat([m.keys, s.keys]))
            unions.append(u)
            if lvl not in self._sub_levels:
                continue
            nm, ns = len(m), len(s)
            mm = submanifold_kernel_map(m, cfg.block_kernel)
            ss = submanifold_kernel_map(s, cfg.block_kernel)
            offsets = kernel_offsets(cfg.block_kernel, m.stride, device=self.device)
            pieces = search_pieces(s.keys, m, offsets, select=self._cross_select)
            sm = assemble(pieces, self._volume, nm, ns, self.device)  # map in -> scan out
            ms = assemble(
                mirrored(pieces, self._mirror), self._volume, ns, nm, self.device
            )  # scan in -> map out
            u.cache[("sub", tuple(cfg.block_kernel))] = KernelMap.compose(
                [(mm, 0, 0), (ms, nm, 0), (ss, nm, nm), (sm, 0, nm)], nm + ns, nm + ns
            )
        for lvl in range(cfg.levels):
            fine, coarse = unions[lvl], unions[lvl + 1]
            nm_f, nm_c = len(self.levels[lvl]), len(self.levels[lvl + 1])
            inv = torch.cat([self.levels[lvl].downsample(2)[1], scan_levels[lvl].downsample(2)[1] + nm_c])
            fine.cache[("down", 2)] = (coarse, inv)
            km = KernelMap.compose(
                [(self.down_maps[lvl], 0, 0), (scan_down[lvl], nm_f, nm_c)], len(fine), len(coarse)
            )
            fine.cache[("down", tuple(cfg.down_kernel), 2)] = (coarse, km)
        nm = len(self.levels[0])
        feats = domain_feats(nm, len(sc), self.device)
        return NetInput(
            SparseTensor(feats, unions[0]),
            nm,
            si + nm,
            self.map_index,
            self.origin,
            map_stem=self.map_stem,
            scan_coords=sc,
        )


@dataclass
class PointPredictions:
    """Per-point outputs for one frame (numpy, float32), in input point order.

    ``*_probs`` are softmax class probabilities (N, 3): static, positive change, negative change.
    """

    scan_probs: np.ndarray
    scan_confidence: np.ndarray
    map_probs: np.ndarray
    map_confidence: np.ndarray
    num_voxels: int = 0
    extra: dict = field(default_factory=dict)

    @property
    def scan_p_change(self) -> np.ndarray:
        """Probability that each scan point is a positive change (new)."""
        return self.scan_probs[:, 1]

    @property
    def map_p_removed(self) -> np.ndarray:
        """Probability that each map point is a negative change (gone)."""
        return self.map_probs[:, 2]


def predict_points(
    model: ChangeNet,
    scan_points: np.ndarray | torch.Tensor,
    map_points: np.ndarray | torch.Tensor | MapCache,
) -> PointPredictions:
    """Run the network on one scan and a map crop (or its :class:`MapCache`); per-point outputs.

    Use an eval-mode network (``net.fused()`` is fastest). Points are in the map frame, metres.
    """
    if model.training:
        raise ValueError("predict_points needs an eval-mode network (call .eval() or .fused() first)")
    with torch.inference_mode():
        if isinstance(map_points, MapCache):
            inp = map_points.input(scan_points)
        else:
            dev = next(model.parameters()).device
            inp = build_input(scan_points, map_points, model.config.voxel_size, device=dev)
        out = model(inp)
        probs = torch.softmax(out.logits.float(), dim=1)
        conf = out.confidence.float()
        return PointPredictions(
            scan_probs=probs[inp.scan_index].cpu().numpy(),
            scan_confidence=conf[inp.scan_index].cpu().numpy(),
            map_probs=probs[inp.map_index].cpu().numpy(),
            map_confidence=conf[inp.map_index].cpu().numpy(),
            num_voxels=inp.num_voxels,
        )
