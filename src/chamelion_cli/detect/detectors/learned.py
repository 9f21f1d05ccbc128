"""``chamelion``: the learned detector (the paper's dual-head 4D network) in the detect pipeline.

Per frame the valid scan points and the pipeline's local map crop are moved into the local frame
the network was trained in (map axes, origin at the sensor: :mod:`chamelion_cli.model.frames`, which
training uses too), voxelized together and run through the network; voxel outputs are sliced back
to points.

* scan side — ``p_change`` = P(positive change) from the class head, ``confidence`` = the
  confidence head (trained on the paper's c(d): how far the map explains the point). The
  pipeline calls a point new iff ``p_change > tau_change`` (0.5 unless the checkpoint recommends
  another value) and ``confidence < tau_scan``.
* map side — ``p_removed`` = P(negative change), ``map_confidence`` = the confidence head
  (trained as "this scan observed the map point's place"); the log-odds update folds a frame in
  only where it exceeds ``tau_map``. Map points outside the scan's reach get confidence 0.

Where the network cannot judge: training maps are built from the very session the scans come
from, so the network never saw a scan point in a place the map does not cover, and it was trained
on crops of +-12 m (+-3 m jitter) around the sensor. A scan point whose map column
(``known_cell`` x ``known_cell`` m) holds no map point at all, or that lies beyond
``pc_max_range`` (25 m: about twice the reach of the training crops), therefore gets
``p_change`` 0: never a change, whatever ``tau_change`` (the classical detectors treat unknown
places the same way). On the map side, points beyond ``map_max_range``
(20 m) get confidence 0: the network's "still there" calls on gone points, all but absent within
10 m, become frequent beyond it (docs/benchmarks.md, "Decision rule and map update, re-chosen").
Nor are map points outside the sensor's view (``fov_res``: the bins this frame's returns fall in,
see :meth:`LearnedDetector._in_view`): on a solid-state sensor (70° cone) the network called
much of the static map beside the cone gone (docs/model-card.md, "Inference gates";
docs/benchmarks.md, "Evidence fusion").

Map-side caching: everything of the network that depends only on the map (voxels at every
stride, map-to-map kernel maps, the map half of the stem) is built once for a crop of radius
``max_range + cache_margin`` around the sensor (:class:`chamelion_cli.model.inference.MapCache`)
and reused until the sensor has moved ``cache_margin`` away; the frame's crop always lies inside.
Where the cache is centred (its anchor, :meth:`LearnedDetector.next_anchor`) depends on the sensor
positions before; the pipeline advances it per scan in order and hands each frame its anchor
(``FrameInput.anchor``), so a frame gives the same outputs on any detector of the same map.

Weights: ``model=PATH`` (``chamelion detect --model``), else the shipped default
``chamelion_cli/model/weights/chamelion_default.pt`` with its metadata, which also records the
thresholds chosen by the held-out sweep (``recommended_thresholds``).
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from chamelion_cli.detect.detectors.base import DetectionOutput, FrameInput, build_options, register_detector
from chamelion_cli.errors import CheckpointError, InputError

__all__ = [
    "DEFAULT_WEIGHTS",
    "LearnedDetector",
    "LearnedOptions",
    "default_weights_path",
    "recommended_thresholds",
]

DEFAULT_WEIGHTS = "chamelion_default.pt"


def default_weights_path() -> Path:
    """The shipped default model inside the installed package."""
    from importlib.resources import files

    return Path(str(files("chamelion_cli") / "model" / "weights" / DEFAULT_WEIGHTS))


def recommended_thresholds(model: str | Path | None = None) -> dict[str, float]:
    """The decision values a checkpoint's metadata recommends (those of ``RECOMMENDABLE`` it has)."""
    from chamelion_cli.detect.config import RECOMMENDABLE
    from chamelion_cli.model.checkpoint import read_metadata

    path = Path(model) if model else default_weights_path()
    try:
        meta = read_metadata(path)
    except CheckpointError:
        return {}
    rec = meta.get("training", {}).get("recommended_thresholds", {})
    return {k: float(v) for k, v in rec.items() if k in RECOMMENDABLE}


@dataclass(frozen=True)
class LearnedOptions:
    """Options of the learned detector (``--opt key=value``; ``--model`` sets ``model``)."""

    model: str = ""  # checkpoint path; empty: the shipped default
    device: str = "auto"  # auto (CUDA when present), cpu or cuda
    threads: int = 0  # torch CPU threads (0: torch's default)
    cache_margin: float = 5.0  # metres the sensor may move before the map-side cache is rebuilt (0: no cache)
    known_cell: float = 2.0  # a scan point can be new only where the map has points in its column (m; 0: off)
    pc_max_range: float = 25.0  # scan points beyond this range are not called new (m; 0: no limit)
    map_max_range: float = 20.0  # map points beyond this range are no evidence for the update (m; 0: off)
    fov_res: float = 1.0  # field-of-view bin (deg); map points outside the view: no evidence (0: off)

    def __post_init__(self) -> None:
        if self.device not in ("auto", "cpu", "cuda"):
            raise ValueError(f"device must be auto, cpu or cuda, got {self.device!r}")
        if self.threads < 0:
            raise ValueError("threads must be >= 0")
        if min(self.cache_margin, self.known_cell, self.pc_max_range, self.map_max_range) < 0:
            raise ValueError("cache_margin, known_cell, pc_max_range and map_max_range must be >= 0")
        if not 0.0 <= self.fov_res <= 10.0:
            raise ValueError("fov_res must be in [0, 10] degrees")
        if self.fov_res > 0:
            from chamelion_cli.geometry.range_image import RangeImageSpec

            RangeImageSpec(self.fov_res, self.fov_res, -90.0, 90.0)  # refuses a grid of gigabytes


@register_detector
class LearnedDetector:
    """The paper's network behind the detector protocol (see the module docstring)."""

    name = "chamelion"

    def __init__(self, **options: Any) -> None:
        self.options: LearnedOptions = build_options(LearnedOptions, options, self.name)
        self.net: Any = None
        self.meta: dict[str, Any] = {}
        self.voxel = 0.2
        self.timings: dict[str, float] = {"voxelize": 0.0, "network": 0.0, "slice": 0.0}

    def recommended_thresholds(self) -> dict[str, float]:
        """The checkpoint's recommended thresholds and bounds (used where the caller gave none)."""
        return recommended_thresholds(self.options.model or None)

    def prepare(self, prior_map: Any, config: Any) -> None:
        """Load the weights once (fused for inference) and pick the device."""
        import torch

        from chamelion_cli.model.checkpoint import load_checkpoint
        from chamelion_cli.model.device import pick_device

        opts = self.options
        if opts.threads > 0:
            torch.set_num_threads(opts.threads)
        path = Path(opts.model) if opts.model else default_weights_path()
        if not path.is_file():
            what = "model" if opts.model else "shipped default model"
            raise CheckpointError(f"{what} not found: {path}")
        self.device = pick_device(opts.device)
        net, meta = load_checkpoint(path, map_location=self.device)
        self.net = net if net.is_fused else net.fused()
        self.meta = meta
        self.model_path = str(path)
        self.voxel = float(net.config.voxel_size)
        self._prior = np.asarray(prior_map.points, dtype=np.float32)
        self._range = float(config.max_range)
        self._z = (float(config.crop_z_min), float(config.crop_z_max))
        self._cache: Any = None
        self._built = False  # whether _cache is the cache centred at _centre (None when that crop is empty)
        self._centre = np.full(3, np.inf)
        self._anchor: np.ndarray | None = None  # advanced here for callers that give frames no anchor
        self._lookup = np.full(len(self._prior), -1, dtype=np.int64)
        self._cached_idx = np.zeros(0, dtype=np.int64)
        self.cache_builds = 0
        if opts.cache_margin > 0 and len(self._prior):
            from chamelion_cli.detect.local_map import LocalMapIndex

            self._index = LocalMapIndex(self._prior)
        self._known: np.ndarray | None = None
        if opts.known_cell > 0 and len(self._prior):
            self._known = np.unique(self._cell_keys(self._prior[:, :2]))
        self._fov_spec: Any = None
        if opts.fov_res > 0:
            from chamelion_cli.geometry.range_image import RangeImageSpec

            self._fov_spec = RangeImageSpec(opts.fov_res, opts.fov_res, -90.0, 90.0)

    def _in_view(self, frame: FrameInput, valid: np.ndarray, which: np.ndarray) -> np.ndarray:
        """Per local-map point of ``which``: does its direction from the sensor lie where this
        frame's returns are?

        The view is this frame's own: every (elevation, azimuth) bin of the sensor frame that one
        of its returns fell in, grown by one bin. The network has no notion of where the sensor
        cannot look; without this a solid-state sensor's narrow cone left every map point beside
        it looking unobserved-and-empty, i.e. gone. Per frame rather than accumulated over the
        session: a rosette covers its cone only partly in one frame (the pattern never repeats).
        An accumulated view still let the network erase part of the static map of a solid-state
        sensor; a spinning sensor covers its whole view every frame, so there the gate changes
        little (docs/model-card.md, "Inference gates (where the network cannot judge)").
        """
        from scipy.ndimage import binary_dilation

        from chamelion_cli.geometry.range_image import project

        # float32 trigonometry: a 1-degree bin needs no more, and it halves the cost
        row, col, _, inside = project(frame.points[valid].astype(np.float32), self._fov_spec)
        hit = np.zeros((self._fov_spec.height, self._fov_spec.width), bool)
        hit[row[inside], col[inside]] = True
        # a one-bin margin; azimuth wraps around (columns padded from the other side), elevation does not
        padded = np.pad(np.pad(hit, ((0, 0), (1, 1)), mode="wrap"), ((1, 1), (0, 0)))
        seen = binary_dilation(padded, np.ones((3, 3), bool))[1:-1, 1:-1]
        rot, origin = frame.pose[:3, :3], frame.pose[:3, 3]
        rel = (frame.map_points[which, :3] - origin.astype(np.float32)) @ rot.astype(np.float32)
        row, col, _, inside = project(rel, self._fov_spec)  # map -> sensor frame, then bins
        return inside & seen[row, col]

    def _cell_keys(self, xy: np.ndarray) -> np.ndarray:
        ij = np.floor(np.asarray(xy, dtype=np.float64) / self.options.known_cell).astype(np.int64)
        return ij[:, 0] * np.int64(1 << 32) + ij[:, 1]

    def _judgeable(self, frame: FrameInput, valid: np.ndarray) -> np.ndarray:
        """Per valid scan point: may the network call it new (see the module docstring)?"""
        ok = np.ones(len(valid), bool)
        if self.options.pc_max_range > 0:
            ok &= np.linalg.norm(frame.points[valid].astype(np.float64), axis=1) <= self.options.pc_max_range
        if self._known is not None:
            keys = self._cell_keys(frame.points_map[valid, :2])
            pos = np.clip(np.searchsorted(self._known, keys), 0, len(self._known) - 1)
            ok &= self._known[pos] == keys
        return ok

    def next_anchor(self, anchor: np.ndarray | None, position: np.ndarray) -> np.ndarray | None:
        """The cache centre for a frame at sensor ``position`` after one centred at ``anchor``: kept
        while the sensor is within ``cache_margin`` of it on every axis, else moved to the sensor
        (None: no cache)."""
        if self.options.cache_margin <= 0:
            return None
        if anchor is not None and np.all(np.abs(position - anchor) <= self.options.cache_margin):
            return anchor
        return np.asarray(position, dtype=np.float64).copy()

    def _ensure_cache(self, centre: np.ndarray) -> None:
        """The map-side cache centred at ``centre`` (kept when it is the one built last)."""
        from chamelion_cli.model.frames import map_to_local
        from chamelion_cli.model.inference import MapCache

        if self._built and np.array_equal(centre, self._centre):
            return
        m = self.options.cache_margin
        self._lookup[self._cached_idx] = -1
        idx = self._index.crop(centre, self._range + m * np.sqrt(2.0), self._z[0] - m, self._z[1] + m)
        idx = np.sort(idx)
        self._cached_idx = idx
        self._lookup[idx] = np.arange(len(idx))
        self._centre = np.asarray(centre, dtype=np.float64).copy()
        local = map_to_local(self._prior[idx], self._centre)
        import torch

        # Built in inference mode like every frame's forward: the engine's reusable work buffers
        # are inference tensors after the first frame, and may not be written outside that mode.
        with torch.inference_mode():
            self._cache = MapCache(self.net, local, device=self.device) if len(idx) else None
        self._built = True
        self.cache_builds += 1

    def detect(self, frame: FrameInput) -> DetectionOutput:
        """Network outputs sliced to every scan point and every local-map point."""
        import torch

        from chamelion_cli.model.frames import map_to_local, sensor_to_local
        from chamelion_cli.model.network import build_input

        if self.net is None:
            raise InputError("the chamelion detector was not prepared (call prepare first)")
        n, k = frame.num_points, frame.num_map_points
        p_change = np.zeros(n, np.float32)
        conf = np.zeros(n, np.float32)
        p_removed = np.zeros(k, np.float32)
        map_conf = np.zeros(k, np.float32)
        valid = np.flatnonzero(frame.valid)
        if len(valid) == 0 or k == 0:
            # Nothing to compare with: no change called, no map evidence.
            return DetectionOutput(p_change, np.ones(n, np.float32) if k == 0 else conf, p_removed, map_conf)
        t0 = time.perf_counter()
        origin = frame.pose[:3, 3]
        anchor = frame.anchor
        if anchor is None and self.options.cache_margin > 0:
            anchor = self._anchor = self.next_anchor(self._anchor, origin)
        if anchor is not None:
            self._ensure_cache(anchor)
        if anchor is not None and self._cache is not None:
            # The cache's frame: map axes, origin at the cache centre (a sensor position).
            scan_local = sensor_to_local(frame.points[valid], frame.pose, self._centre)
            inp = self._cache.input(scan_local)
            pos = self._lookup[frame.map_indices]
            if (pos < 0).any():
                raise RuntimeError("map crop outside the cached region")  # a bug, not bad input
            map_rows = inp.map_index[torch.as_tensor(pos, device=inp.map_index.device)]
        else:
            scan_local = sensor_to_local(frame.points[valid], frame.pose)
            map_local = map_to_local(frame.map_points, origin)
            inp = build_input(scan_local, map_local, self.voxel, device=self.device)
            map_rows = inp.map_index
        t1 = time.perf_counter()
        with torch.inference_mode():
            out = self.net(inp)
            probs = torch.softmax(out.logits.float(), dim=1)
            c = out.confidence.float()
            t2 = time.perf_counter()
            p_change[valid] = np.where(
                self._judgeable(frame, valid), probs[inp.scan_index, 1].cpu().numpy(), 0.0
            )
            conf[valid] = c[inp.scan_index].cpu().numpy()
            p_removed[:] = probs[map_rows, 2].cpu().numpy()
            map_conf[:] = c[map_rows].cpu().numpy()
        if self.options.map_max_range > 0:
            rel = frame.map_points[:, :3].astype(np.float64) - origin
            map_conf[np.einsum("ij,ij->i", rel, rel) > self.options.map_max_range**2] = 0.0
        if self._fov_spec is not None:
            judged = np.flatnonzero(map_conf > 0)  # only these can still count as evidence
            map_conf[judged[~self._in_view(frame, valid, judged)]] = 0.0
        t3 = time.perf_counter()
        self.timings["voxelize"] += t1 - t0
        self.timings["network"] += t2 - t1
        self.timings["slice"] += t3 - t2
        return DetectionOutput(p_change, conf, p_removed, map_conf)
