"""The dual-head 4D change network (paper Sec. III-B/C): its modules and its input.

Input: the scan and the local prior map voxelized together (0.1 m by default) on a 4D grid
``(batch, x, y, z, t)`` whose fourth axis marks the domain: scan voxels at ``t = 0``, map voxels at
``t = -1`` (the authors' convention). The input feature is a one-hot domain flag
``[is_scan, is_map]`` per voxel (the authors used one constant per domain; with a one-hot flag the
stem learns separate scan and map filters at no extra cost, since the stem's kernel is 1 along t).

Backbone: a residual sparse UNet. Stem 5x5x5x1; per encoder stage a 2x2x2x1 stride-2 convolution
(stride in space only) and one BasicBlock of 3x3x3x3 convolutions; per decoder stage a transposed
2x2x2x1 convolution back onto the finer coordinates, the concatenated skip and ``decoder_convs``
convolutions. Only the 3x3x3x3 kernels span t: that is where scan and map features meet. Widths
are the authors' (8-16-32-64 down, 64-32-16-8 up), and so is the default decoder: a BasicBlock
in every stage (``decoder_convs=(2, 2, 2, 2)``, 1.85 M parameters). Lighter decoders (one
convolution per stage, a domain-axis convolution at the finest, e.g. ``(1, 1, 1, 0)``: 1.39 M
parameters, a shorter forward) are an option for experiments; trained with the shipped recipe
they learned no positive changes (docs/model-card.md, "Experiments that were not shipped").

Heads: the class head (1x1, 3 classes: 0 static, 1 positive change, 2 negative change) reads the
last decoder features; the confidence head (1x1 + sigmoid) reads the stride-2 encoder features
(the paper's low-level features) and is sliced back to the finest voxels and then to points.

Use (training)::

    net = ChangeNet(ChangeNetConfig())
    inp = build_input(scan_points, map_points, voxel=0.1)   # NetInput
    # or build_batch([(scan_a, map_a), (scan_b, map_b)]) for a batch of samples
    out = net(inp)                                           # ChangeNetOutput per voxel
    logits_scan = out.logits[inp.scan_index]                 # per scan point (slice back)

Inference on one frame at a time, with the prior map's half of the work cached per map crop
(``MapCache``, ``predict_points``), is in :mod:`chamelion_cli.model.inference`; it builds its inputs
with the helpers here (``as_points``, ``aligned_origin``, ``quantize_domain``, ``domain_feats``).
"""

from __future__ import annotations

import copy
from dataclasses import asdict, dataclass
from typing import Any

import numpy as np
import torch
from torch import nn

from chamelion_cli.errors import InputError
from chamelion_cli.model.sparse import (
    BatchNorm,
    Coords,
    DownConv,
    Linear,
    SparseTensor,
    SubmConv,
    UpConv,
    cat,
    quantize_points,
)

__all__ = [
    "ChangeNet",
    "ChangeNetConfig",
    "ChangeNetOutput",
    "NetInput",
    "build_batch",
    "build_input",
]

SCAN_T = 0
"""The t coordinate of scan voxels."""
MAP_T = -1
"""The t coordinate of map voxels."""


@dataclass(frozen=True)
class ChangeNetConfig:
    """Architecture and input settings (stored in checkpoints)."""

    widths_down: tuple[int, ...] = (8, 16, 32, 64)
    widths_up: tuple[int, ...] = (64, 32, 16, 8)
    stem_width: int = 8
    stem_kernel: tuple[int, int, int, int] = (5, 5, 5, 1)
    block_kernel: tuple[int, int, int, int] = (3, 3, 3, 3)
    down_kernel: tuple[int, int, int, int] = (2, 2, 2, 1)
    in_features: int = 2
    num_classes: int = 3
    confidence_level: int = 1
    voxel_size: float = 0.1
    # Convolutions per decoder stage (coarse to fine): 2 a residual block (the authors' design, the
    # default), 1 one convolution with a 1x1 shortcut, 0 one domain-axis (1x1x1x3) convolution with
    # the shortcut. None: 2 everywhere. The lighter stages are cheaper, but a network without a
    # 3x3x3x3 block at the finest stride learned no positive changes with the shipped recipe
    # (docs/model-card.md, "Experiments that were not shipped"); they stay an option for experiments.
    decoder_convs: tuple[int, ...] | None = None

    def __post_init__(self) -> None:
        if len(self.widths_down) != len(self.widths_up) or not self.widths_down:
            raise ValueError("widths_down and widths_up need the same, non-zero number of stages")
        dc = (2,) * len(self.widths_up) if self.decoder_convs is None else tuple(self.decoder_convs)
        object.__setattr__(self, "decoder_convs", dc)  # frozen dataclass: resolved once, here
        if len(dc) != len(self.widths_up) or any(c not in (0, 1, 2) for c in dc):
            raise ValueError("decoder_convs needs one entry per decoder stage, each 0, 1 or 2")
        if not 0 <= self.confidence_level <= len(self.widths_down):
            raise ValueError("confidence_level must be a stage index 0..len(widths_down)")
        if self.in_features != 2:
            raise ValueError("in_features must be 2 (one-hot scan/map flag)")
        if self.voxel_size <= 0:
            raise ValueError("voxel_size must be positive")

    def to_dict(self) -> dict:
        """JSON-friendly dict."""
        return {k: list(v) if isinstance(v, tuple) else v for k, v in asdict(self).items()}

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> ChangeNetConfig:
        """Inverse of :meth:`to_dict`; unknown keys are an error."""
        names = {f for f in cls.__dataclass_fields__}
        extra = set(d) - names
        if extra:
            raise ValueError(f"unknown config keys: {sorted(extra)}")
        if "decoder_convs" not in d and "widths_up" in d:
            # Checkpoints written before the knob existed had a residual block in every stage.
            d = {**d, "decoder_convs": [2] * len(d["widths_up"])}
        fields: dict[str, Any] = {k: tuple(v) if isinstance(v, list) else v for k, v in d.items()}
        return cls(**fields)

    @property
    def levels(self) -> int:
        """Number of down-sampling stages."""
        return len(self.widths_down)


class _ConvBN(nn.Module):
    """conv -> batch norm (-> ReLU); the batch norm folds into the conv for inference."""

    def __init__(self, conv: SubmConv | DownConv | UpConv | Linear, channels: int, relu: bool = True) -> None:
        super().__init__()
        self.conv = conv
        self.bn: nn.Module = BatchNorm(channels)
        self.relu = relu

    def forward(self, x: SparseTensor, *args: SparseTensor) -> SparseTensor:
        y = self.bn(self.conv(x, *args))
        if not self.relu:
            return y
        if torch.is_grad_enabled():
            return y.replace(torch.relu(y.feats))
        # Inference: the conv output is a fresh tensor, so ReLU in place saves a memory pass.
        return y.replace(y.feats.relu_())

    def fold(self) -> None:
        if isinstance(self.bn, BatchNorm):
            self.conv.fold_bn(self.bn)
            self.bn = nn.Identity()


class _Single(nn.Module):
    """A light residual stage: one convolution plus a 1x1 shortcut, then ReLU.

    Decoders built from these stages learned no positive changes with the shipped recipe, with or
    without the shortcut, where the authors' blocks did (docs/benchmarks.md, "What was tried and did
    not work").
    """

    def __init__(self, cin: int, cout: int, kernel: tuple[int, int, int, int]) -> None:
        super().__init__()
        self.conv1 = _ConvBN(SubmConv(cin, cout, kernel), cout, relu=False)
        self.proj = _ConvBN(Linear(cin, cout, bias=False), cout, relu=False) if cin != cout else None

    def forward(self, x: SparseTensor) -> SparseTensor:
        y = self.conv1(x)
        skip = x if self.proj is None else self.proj(x)
        if torch.is_grad_enabled():
            return y.replace(torch.relu(y.feats + skip.feats))
        return y.replace(y.feats.add_(skip.feats).relu_())


DOMAIN_KERNEL = (1, 1, 1, 3)
"""Kernel of a ``decoder_convs`` 0 stage: only along t, i.e. a voxel and its twin in the other domain."""


def decoder_stage(cin: int, cout: int, kernel: tuple[int, int, int, int], convs: int) -> nn.Module:
    """A decoder stage: ``convs`` 2 a residual block, 1 one convolution, 0 one domain-axis convolution.

    The domain-axis (1x1x1x3) convolution connects each voxel only to the voxel at the same place in
    the other domain (whether the map occupies a scan voxel's very cell), for a tiny fraction of a
    3x3x3x3's pairs and without the finest-stride scan-map kernel map.
    """
    if convs == 2:
        return BasicBlock(cin, cout, kernel)
    return _Single(cin, cout, kernel if convs == 1 else DOMAIN_KERNEL)


class BasicBlock(nn.Module):
    """Residual block: two convolutions (kernel ``kernel``), 1x1 projection when widths differ."""

    def __init__(self, cin: int, cout: int, kernel: tuple[int, int, int, int]) -> None:
        super().__init__()
        self.conv1 = _ConvBN(SubmConv(cin, cout, kernel), cout)
        self.conv2 = _ConvBN(SubmConv(cout, cout, kernel), cout, relu=False)
        self.proj = _ConvBN(Linear(cin, cout, bias=False), cout, relu=False) if cin != cout else None

    def forward(self, x: SparseTensor) -> SparseTensor:
        y = self.conv2(self.conv1(x))
        skip = x if self.proj is None else self.proj(x)
        if torch.is_grad_enabled():
            return y.replace(torch.relu(y.feats + skip.feats))
        return y.replace(y.feats.add_(skip.feats).relu_())


@dataclass
class NetInput:
    """One network input: the union of map and scan voxels and the point -> voxel indices.

    Rows ``0 .. n_map-1`` of ``tensor`` are map voxels (t = -1), the rest scan voxels (t = 0).
    ``scan_index[i]`` / ``map_index[j]`` are the voxel rows of scan point ``i`` / map point ``j``.
    ``map_stem`` and ``scan_coords`` are set by :class:`chamelion_cli.model.inference.MapCache` (the
    cached map half of the stem).
    """

    tensor: SparseTensor
    n_map: int
    scan_index: torch.Tensor
    map_index: torch.Tensor
    origin: np.ndarray
    map_stem: torch.Tensor | None = None
    scan_coords: Coords | None = None

    @property
    def num_voxels(self) -> int:
        """Active voxels (map + scan) at the finest stride."""
        return len(self.tensor)


@dataclass
class ChangeNetOutput:
    """Per finest-voxel outputs: class logits (N, num_classes) and confidence (N,) in [0, 1]."""

    logits: torch.Tensor
    confidence: torch.Tensor


def aligned_origin(points: np.ndarray, voxel: float, stride: int) -> np.ndarray:
    """A centre of the points rounded to the coarsest voxel grid, so every stride tiles alike."""
    if len(points) == 0:
        return np.zeros(3)
    cell = voxel * stride
    lo, hi = np.nanmin(points, 0), np.nanmax(points, 0)
    return np.floor((lo + hi) / 2.0 / cell) * cell


def domain_feats(n_map: int, n_scan: int, device: torch.device) -> torch.Tensor:
    """The one-hot domain flags ``[is_scan, is_map]``: ``n_map`` map rows, then ``n_scan`` scan rows."""
    f = torch.zeros((n_map + n_scan, 2), device=device)
    f[:n_map, 1] = 1.0
    f[n_map:, 0] = 1.0
    return f


def as_points(points: np.ndarray | torch.Tensor, what: str) -> np.ndarray:
    """``points`` as an (N, 3) finite numpy array; :class:`InputError` naming ``what`` otherwise."""
    p = points.detach().cpu().numpy() if torch.is_tensor(points) else np.asarray(points)
    if p.ndim != 2 or p.shape[1] != 3:
        raise InputError(f"{what} must be an (N, 3) array, got shape {p.shape}")
    if len(p) and not np.isfinite(p).all():
        raise InputError(f"{what} contain NaN or Inf; drop invalid points first")
    return p


def quantize_domain(
    points: np.ndarray, voxel: float, t: int, origin: np.ndarray, device: torch.device | str, what: str
) -> tuple[Coords, torch.Tensor]:
    """:func:`quantize_points` at domain ``t``, with a range error as an :class:`InputError`."""
    try:
        return quantize_points(points, voxel, t=t, origin=origin, device=device)
    except ValueError as exc:
        raise InputError(f"{what}: {exc}") from exc


def build_input(
    scan_points: np.ndarray | torch.Tensor,
    map_points: np.ndarray | torch.Tensor,
    voxel: float = 0.1,
    origin: np.ndarray | None = None,
    device: torch.device | str = "cpu",
) -> NetInput:
    """Voxelize a scan and a map crop (same frame, metres) into one network input.

    ``origin`` (3,) is subtracted first; by default a centre aligned to the coarsest stride.
    """
    scan = as_points(scan_points, "scan points")
    mp = as_points(map_points, "map points")
    if origin is None:
        both = np.concatenate([scan, mp]) if len(scan) + len(mp) else np.zeros((0, 3))
        origin = aligned_origin(both, voxel, 16)
    origin = np.asarray(origin, dtype=np.float64)
    mc, mi = quantize_domain(mp, voxel, MAP_T, origin, device, "map points")
    sc, si = quantize_domain(scan, voxel, SCAN_T, origin, device, "scan points")
    coords = Coords(torch.cat([mc.coords, sc.coords]), 1, keys=torch.cat([mc.keys, sc.keys]))
    feats = domain_feats(len(mc), len(sc), coords.device)
    return NetInput(SparseTensor(feats, coords), len(mc), si + len(mc), mi, origin)


def build_batch(
    samples: list[tuple[np.ndarray | torch.Tensor, np.ndarray | torch.Tensor]],
    voxel: float = 0.1,
    device: torch.device | str = "cpu",
) -> NetInput:
    """Several (scan, map crop) samples in one input, told apart by the batch coordinate.

    Rows: all samples' map voxels (sample by sample), then all scan voxels. ``scan_index`` /
    ``map_index`` follow the samples' points concatenated in order, so per-point labels are
    concatenated the same way. Each sample is re-centred on its own aligned origin
    (``origin`` of the result is the first sample's). Kernels never cross samples.
    """
    if not samples:
        raise InputError("build_batch needs at least one sample")
    maps, scans = [], []
    origins = []
    for b, (scan_points, map_points) in enumerate(samples):
        scan = as_points(scan_points, "scan points")
        mp = as_points(map_points, "map points")
        both = np.concatenate([scan, mp]) if len(scan) + len(mp) else np.zeros((0, 3))
        origin = aligned_origin(both, voxel, 16)
        origins.append(origin)
        try:
            maps.append(quantize_points(mp, voxel, t=MAP_T, batch=b, origin=origin, device=device))
            scans.append(quantize_points(scan, voxel, t=SCAN_T, batch=b, origin=origin, device=device))
        except ValueError as exc:
            raise InputError(f"sample {b}: {exc}") from exc
    n_map = sum(len(c) for c, _ in maps)
    map_index, scan_index = [], []
    off = 0
    for c, inv in maps:
        map_index.append(inv + off)
        off += len(c)
    for c, inv in scans:
        scan_index.append(inv + off)
        off += len(c)
    parts = [c for c, _ in maps] + [c for c, _ in scans]
    coords = Coords(torch.cat([c.coords for c in parts]), 1, keys=torch.cat([c.keys for c in parts]))
    feats = domain_feats(n_map, off - n_map, coords.device)
    return NetInput(
        SparseTensor(feats, coords), n_map, torch.cat(scan_index), torch.cat(map_index), origins[0]
    )


class ChangeNet(nn.Module):
    """Residual sparse 4D UNet with a class head and a cross-visibility confidence head."""

    def __init__(self, config: ChangeNetConfig | None = None) -> None:
        super().__init__()
        cfg = config or ChangeNetConfig()
        self.config = cfg
        self.is_fused = False
        self.stem = _ConvBN(SubmConv(cfg.in_features, cfg.stem_width, cfg.stem_kernel), cfg.stem_width)
        self.down = nn.ModuleList()
        self.enc = nn.ModuleList()
        enc_widths = [cfg.stem_width]
        prev = cfg.stem_width
        for w in cfg.widths_down:
            self.down.append(_ConvBN(DownConv(prev, prev, cfg.down_kernel), prev))
            self.enc.append(BasicBlock(prev, w, cfg.block_kernel))
            prev = w
            enc_widths.append(w)
        self.up = nn.ModuleList()
        self.dec = nn.ModuleList()
        assert cfg.decoder_convs is not None  # resolved in ChangeNetConfig.__post_init__
        for i, w in enumerate(cfg.widths_up):
            skip = enc_widths[cfg.levels - 1 - i]
            self.up.append(_ConvBN(UpConv(prev, w, cfg.down_kernel), w))
            self.dec.append(decoder_stage(w + skip, w, cfg.block_kernel, cfg.decoder_convs[i]))
            prev = w
        self.class_head = Linear(prev, cfg.num_classes)
        self.conf_head = Linear(enc_widths[cfg.confidence_level], 1)

    def stem_forward(self, inp: NetInput) -> SparseTensor:
        """Stem features on all voxels, from the cache for the map rows where there is one."""
        if inp.map_stem is None:
            return self.stem(inp.tensor)
        if inp.scan_coords is None:
            raise ValueError("NetInput.map_stem needs scan_coords")
        scan = SparseTensor(inp.tensor.feats[inp.n_map :], inp.scan_coords)
        return inp.tensor.replace(torch.cat([inp.map_stem, self.stem(scan).feats]))

    def forward(self, inp: NetInput) -> ChangeNetOutput:
        """Class logits and confidence per finest voxel of ``inp``."""
        x = self.stem_forward(inp)
        skips = [x]
        for down, block in zip(self.down, self.enc, strict=True):
            x = block(down(x))
            skips.append(x)
        conf_t = skips[self.config.confidence_level]
        for i, (up, block) in enumerate(zip(self.up, self.dec, strict=True)):
            skip = skips[self.config.levels - 1 - i]
            x = block(cat(up(x, skip), skip))
        logits = self.class_head(x).feats
        conf = torch.sigmoid(self.conf_head(conf_t).feats[:, 0])
        # Slice the coarse confidence back to the finest voxels.
        conf = conf[_inverse_to_level(inp.tensor.coords, self.config.confidence_level)]
        return ChangeNetOutput(logits, conf)

    @torch.no_grad()
    def fused(self) -> ChangeNet:
        """An eval-mode copy with every batch norm folded into the preceding convolution."""
        net = copy.deepcopy(self).eval()
        for m in net.modules():
            if isinstance(m, _ConvBN):
                m.fold()
        net.is_fused = True
        return net

    def num_parameters(self) -> int:
        """Trainable parameter count."""
        return sum(p.numel() for p in self.parameters())


def _inverse_to_level(coords: Coords, level: int) -> torch.Tensor:
    """Row at stride 2**level of every finest-voxel row."""
    idx = torch.arange(len(coords), device=coords.device)
    c = coords
    for _ in range(level):
        c, inv = c.downsample(2)
        idx = inv[idx]
    return idx
