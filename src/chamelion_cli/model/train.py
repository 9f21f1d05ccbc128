"""Training of the dual-head change network on composed pseudo-change samples.

Data (``chamelion augment`` output, :mod:`chamelion_cli.augment.dataset`) is turned into network
examples in a *local frame*: map axes, origin at the sensor (scan points are rotated by the pose,
map points shifted by the sensor position). The learned detector builds its input the same way,
with :func:`to_local`, so training and inference see identical geometry.

Targets per point:

- class: "changed" = scan label 1 (positive change) or map label 2 (negative change); 255 ignored;
- confidence, scan side: the paper's c(d) (Eq. 8) with d the distance to the nearest map point,
  c = 1 for d <= voxel, exp(-lambda (d - voxel)) below tau_ocl, 0 beyond (lambda 10,
  tau_ocl 3 m: the paper's values, not the reference code's hidden 0.3 m cut-off). The pipeline
  calls a scan point new only where this confidence is low, i.e. where the map does not explain it;
- confidence, map side: whether this scan observed the map point's place (some beam near its
  direction reached at least its range), 1 or 0, from the scan's range image. That is what the
  log-odds update gates on (``detect/detectors/base.py``): a gone object whose place the scan saw
  through must count, an occluded map point must not. The paper's c(d) would give a gone
  object's points a low confidence and so never remove them.

Augmentation: crop a box around the sensor (jittered), random yaw, x/y flips, per-axis scale,
scan and map point dropout, and a small scan-to-map pose perturbation (registration noise).
"""

from __future__ import annotations

import copy
import json
import math
import time
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from chamelion_cli.augment.dataset import StoredSample, TrainingSet
from chamelion_cli.errors import InputError
from chamelion_cli.geometry.neighbors import NearestNeighbors
from chamelion_cli.io.atomic import atomic_path

__all__ = [
    "Counts",
    "Example",
    "ExampleConfig",
    "TrainConfig",
    "TrainData",
    "TrainResult",
    "last_path",
    "make_example",
    "map_visibility",
    "pick_device",
    "to_local",
    "train",
    "validate",
]


def to_local(points: np.ndarray, pose: np.ndarray, sensor_frame: bool) -> np.ndarray:
    """Points in the local frame (map axes, origin at the sensor), float32.

    ``sensor_frame`` True: ``points`` are in the sensor frame (rotate by the pose); False: they are
    in the map frame (subtract the sensor position).
    """
    p = np.asarray(points, dtype=np.float64)
    if sensor_frame:
        return (p @ np.asarray(pose)[:3, :3].T).astype(np.float32)
    return (p - np.asarray(pose)[:3, 3]).astype(np.float32)


def map_visibility(
    map_sensor: np.ndarray,
    scan_sensor: np.ndarray,
    h_res_deg: float = 0.4,
    v_window_deg: float | None = None,
    margin: float = 0.3,
) -> np.ndarray:
    """1 where a scan beam near the map point's direction reached at least its range, else 0.

    Both inputs are in the sensor frame. The window is +-one azimuth bin and +-half the scan's ring
    spacing in elevation, so a map point between two rings is judged by the rings around it.
    """
    from chamelion_cli.augment.occlusion import beam_spacing_deg
    from chamelion_cli.geometry.range_image import RangeImage, RangeImageSpec

    out = np.zeros(len(map_sensor), np.float32)
    if len(map_sensor) == 0 or len(scan_sensor) == 0:
        return out
    spacing = beam_spacing_deg(scan_sensor)
    v_res = min(0.5, spacing / 2)
    spec = RangeImageSpec.fit(scan_sensor, h_res_deg=h_res_deg, v_res_deg=v_res, margin_deg=spacing)
    img = RangeImage.from_points(scan_sensor, spec)
    far = img.max_filter(h_res_deg, spacing / 2 if v_window_deg is None else v_window_deg)
    row, col, rng, inside = img.lookup(map_sensor)
    reach = far[row, col]
    out[inside & (reach >= rng - margin)] = 1.0
    return out


@dataclass(frozen=True)
class ExampleConfig:
    """How a stored sample becomes a network example."""

    voxel: float = 0.2  # network voxel; 0.1 m (the paper's) trains ~6x slower on 2 CPU cores
    crop: float = 12.0  # half side of the square crop (m), around the sensor
    crop_jitter: float = 3.0  # the crop centre moves this far from the sensor at most
    z_min: float = -4.0  # height window of both domains relative to the sensor (m)
    z_max: float = 6.0
    augment: bool = True
    scale: tuple[float, float] = (0.9, 1.1)  # per axis
    scan_keep: tuple[float, float] = (0.6, 1.0)  # fraction of scan points kept
    map_keep: tuple[float, float] = (0.8, 1.0)
    # Regional map thinning: up to this many discs of the map crop keep only a small share of their
    # points (labels unchanged). Real prior maps are thin where the mapping session saw a surface
    # from far or obliquely; composed samples never are (their map comes from the same session), and
    # the first shipped model called such thinly mapped static points new. 0: off.
    map_thin_regions: int = 0
    map_thin_radius: tuple[float, float] = (2.0, 6.0)  # disc radius (m)
    map_thin_keep: tuple[float, float] = (0.05, 0.4)  # share of the disc's map points kept
    # Map hold-out: map points seen only by scans within K positions of the sample's own scan leave
    # its map, K drawn from 0..map_holdout per example (validation: always map_holdout). A composed
    # sample's map otherwise contains the very scan being checked, with the same rays and noise; a
    # real prior map was built from other viewpoints. Needs augment's first_scan/last_scan. 0: off.
    map_holdout: int = 0
    # Footprint carving: each map-inserted (negative-change) object has, with this probability, the
    # map's ground under it removed (cells of ``carve_cell`` m its points cover, up to ``carve_above``
    # m above its lowest point). The mapping session of a real prior map never saw the floor beneath
    # an object standing on it, so a real gone object leaves a hole there that the scan now fills;
    # composed samples put the object over mapped floor, and a model trained only on those called
    # gone objects over such holes "still here" (office/vlp16). 0: off.
    nc_carve: float = 0.0
    carve_cell: float = 0.2
    carve_above: float = 0.1
    pose_sigma_xyz: float = 0.05  # metres: registration noise between scan and map
    pose_sigma_yaw_deg: float = 0.5
    pose_sigma_rp_deg: float = 0.3


@dataclass
class Example:
    """One network example in the local frame (see the module docstring).

    Labels use the data-contract codes (scan 0/1, 255 ignored; map 0/2). ``scan_dist`` is each
    scan point's distance to the nearest map point (the paper's d); ``map_dist`` encodes the map
    side's visibility target as a distance for :func:`chamelion_cli.model.losses.change_loss`:
    0 where the scan observed the point's place (target 1), ``inf`` where it did not (target 0).
    """

    scan_xyz: np.ndarray  # (N, 3) float32
    scan_labels: np.ndarray  # (N,) uint8
    scan_dist: np.ndarray  # (N,) float32
    map_xyz: np.ndarray  # (M, 3) float32
    map_labels: np.ndarray  # (M,) uint8
    map_dist: np.ndarray  # (M,) float32


def _rot_z(a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


class _SortedMap:
    """A map sorted by x for fast box crops (one searchsorted, then a y/z mask).

    ``span`` (optional): per point the first and last scan that observed it, for the hold-out.
    """

    def __init__(self, points: np.ndarray, span: tuple[np.ndarray, np.ndarray] | None = None) -> None:
        order = np.argsort(points[:, 0], kind="stable")
        self.points = np.ascontiguousarray(points[order])
        self.x = self.points[:, 0]
        self.span = None if span is None else (span[0][order], span[1][order])

    def box(self, lo: np.ndarray, hi: np.ndarray, holdout: tuple[int, int] | None = None) -> np.ndarray:
        """Points inside [lo, hi]; ``holdout=(k, K)`` drops those seen only by scans k-K..k+K."""
        a, b = np.searchsorted(self.x, [lo[0], hi[0]])
        p = self.points[a:b]
        m = (p[:, 1] >= lo[1]) & (p[:, 1] <= hi[1]) & (p[:, 2] >= lo[2]) & (p[:, 2] <= hi[2])
        if holdout is not None:
            if self.span is None:
                raise ValueError("a hold-out needs the map's first/last observing scans")
            k, half = holdout
            first, last = self.span[0][a:b], self.span[1][a:b]
            # Never-observed points (-1) stay: nothing says they came from the held-out scans.
            m &= ~((first >= k - half) & (last <= k + half) & (first >= 0))
        return p[m]


def carve_footprints(
    map_points: np.ndarray,
    nc_points: np.ndarray,
    probability: float,
    cell: float,
    above: float,
    rng: np.random.Generator,
) -> np.ndarray:
    """Remove the map's points under inserted objects (see ``ExampleConfig.nc_carve``).

    The objects are the 8-connected groups of ``cell``-sized xy cells ``nc_points`` occupy (augment
    keeps inserted objects >= its clearance apart, so groups are objects); each is carved with
    ``probability``: map points in its cells from 0.3 m below to ``above`` over its lowest point go.
    Returns the kept map points.
    """
    from scipy.ndimage import label as connected

    ij = np.floor(nc_points[:, :2] / cell).astype(np.int64)
    lo = ij.min(axis=0)
    ij -= lo
    grid = np.zeros(tuple(ij.max(axis=0) + 1), np.int32)
    grid[ij[:, 0], ij[:, 1]] = 1
    comp, n = connected(grid, structure=np.ones((3, 3), int))
    obj = comp[ij[:, 0], ij[:, 1]]  # 1..n per inserted point
    carve = np.concatenate([[False], rng.random(n) < probability])
    if not carve.any():
        return map_points
    zmin = np.full(n + 1, np.inf)
    np.minimum.at(zmin, obj, nc_points[:, 2])
    mij = np.floor(map_points[:, :2] / cell).astype(np.int64) - lo
    inside = np.all((mij >= 0) & (mij < grid.shape), axis=1)
    which = np.zeros(len(map_points), np.int64)
    which[inside] = comp[mij[inside, 0], mij[inside, 1]]
    z = map_points[:, 2]
    # Only the layer the object stood on: an object found above the floor (a desk top whose legs
    # the sensor missed) stands over floor its mapping session did see.
    gone = carve[which] & (z <= zmin[which] + above) & (z >= zmin[which] - 0.3)
    return map_points[~gone]


def make_example(
    sample: StoredSample,
    base_map: _SortedMap,
    cfg: ExampleConfig,
    rng: np.random.Generator,
) -> Example:
    """Crop, augment and label one stored sample (see the module docstring)."""
    pose = np.asarray(sample.pose, np.float64)
    origin = pose[:3, 3]
    scan_pts = np.asarray(sample.scan_points, np.float64)
    scan_lab = np.asarray(sample.scan_labels)
    if cfg.augment and cfg.pose_sigma_xyz > 0:
        # Registration noise: move the scan a little relative to the map (labels stay with points).
        jitter = np.eye(4)
        roll, pitch = np.radians(rng.normal(0, cfg.pose_sigma_rp_deg, 2))
        yaw = math.radians(rng.normal(0, cfg.pose_sigma_yaw_deg))
        cr, sr, cp, sp = math.cos(roll), math.sin(roll), math.cos(pitch), math.sin(pitch)
        rx = np.array([[1, 0, 0], [0, cr, -sr], [0, sr, cr]])
        ry = np.array([[cp, 0, sp], [0, 1, 0], [-sp, 0, cp]])
        jitter[:3, :3] = _rot_z(yaw) @ ry @ rx
        jitter[:3, 3] = rng.normal(0, cfg.pose_sigma_xyz, 3) * [1, 1, 0.5]
        pose_used = pose @ jitter
    else:
        pose_used = pose
    scan_local = (scan_pts @ pose_used[:3, :3].T + (pose_used[:3, 3] - origin)).astype(np.float32)
    full_scan_sensor_view = scan_local @ pose_used[:3, :3]  # whole scan: beams beyond the crop count

    centre = np.zeros(3)
    if cfg.augment and cfg.crop_jitter > 0:
        centre[:2] = rng.uniform(-cfg.crop_jitter, cfg.crop_jitter, 2)
    lo = centre + np.array([-cfg.crop, -cfg.crop, cfg.z_min])
    hi = centre + np.array([cfg.crop, cfg.crop, cfg.z_max])
    holdout = None
    if cfg.map_holdout > 0:
        if base_map.span is None or sample.scan_index < 0:
            raise InputError(
                f"{sample.source}: --map-holdout needs a training set written with first_scan/last_scan "
                "(rerun `chamelion augment`)"
            )
        half = int(rng.integers(0, cfg.map_holdout + 1)) if cfg.augment else cfg.map_holdout
        holdout = (sample.scan_index, half)
    mp = base_map.box(lo + origin, hi + origin, holdout)
    nc = np.asarray(sample.nc_points, np.float64)
    nc = nc[np.all((nc >= lo + origin) & (nc <= hi + origin), axis=1)] if len(nc) else nc.reshape(0, 3)
    if cfg.augment and cfg.nc_carve > 0 and len(nc) and len(mp):
        mp = carve_footprints(mp, nc, cfg.nc_carve, cfg.carve_cell, cfg.carve_above, rng)
    map_local = np.concatenate([mp - origin, nc - origin]).astype(np.float32)
    map_lab = np.concatenate([np.zeros(len(mp), np.uint8), np.full(len(nc), 2, np.uint8)])
    in_box = np.all((scan_local >= lo) & (scan_local <= hi), axis=1)
    scan_local, scan_lab = scan_local[in_box], scan_lab[in_box]

    if cfg.augment:
        keep = rng.random(len(scan_local)) < rng.uniform(*cfg.scan_keep)
        scan_local, scan_lab = scan_local[keep], scan_lab[keep]
        keep = rng.random(len(map_local)) < rng.uniform(*cfg.map_keep)
        map_local, map_lab = map_local[keep], map_lab[keep]
        # No draw at all when off, so runs without thinning keep their random stream.
        n_thin = int(rng.integers(0, cfg.map_thin_regions + 1)) if cfg.map_thin_regions > 0 else 0
        for _ in range(n_thin):
            c = rng.uniform(lo[:2], hi[:2])
            rad = rng.uniform(*cfg.map_thin_radius)
            inside = ((map_local[:, :2] - c) ** 2).sum(1) < rad * rad
            keep = ~inside | (rng.random(len(map_local)) < rng.uniform(*cfg.map_thin_keep))
            map_local, map_lab = map_local[keep], map_lab[keep]

    # Targets are computed before the geometric augmentation (yaw, flips, scale change no distance
    # that matters at voxel scale, and visibility is a property of the real sensor geometry).
    scan_dist, _ = NearestNeighbors(map_local).query(scan_local, k=1)
    # Visibility uses the whole scan (before crop and dropout): a beam that passed through a gone
    # object and ended beyond the crop still observed its place.
    rot_s = pose_used[:3, :3]
    visible = map_visibility(map_local @ rot_s, full_scan_sensor_view) > 0.5
    map_dist = np.where(visible, 0.0, np.inf).astype(np.float32)

    if cfg.augment:
        r = _rot_z(rng.uniform(-math.pi, math.pi))
        flip = np.diag([rng.choice([-1.0, 1.0]), rng.choice([-1.0, 1.0]), 1.0])
        scale = np.diag(rng.uniform(*cfg.scale, 3))
        m = (scale @ flip @ r).T
        scan_local = (scan_local @ m).astype(np.float32)
        map_local = (map_local @ m).astype(np.float32)
    return Example(scan_local, scan_lab.astype(np.uint8), scan_dist, map_local, map_lab, map_dist)


@dataclass
class TrainConfig:
    """Options of ``chamelion train`` (the effective values are stored in the checkpoint)."""

    epochs: int = 10
    epoch_size: int = 0  # samples per epoch (0: every training sample once)
    lr: float = 2e-3
    weight_decay: float = 1e-4
    lr_gamma: float = 0.9  # per epoch
    alpha: float = 0.5  # weight of the confidence loss (the paper's 0.01 assumes 50 GPU epochs)
    class_weights: tuple[float, float, float] = (1.0, 4.0, 2.0)  # changed points are rare
    val_fraction: float = 0.1
    val_max: int = 16  # validate on at most this many of the held-out samples (0: all)
    seed: int = 0
    device: str = "auto"
    threads: int = 0  # torch CPU threads (0: leave torch's default)
    widths: tuple[int, ...] = (8, 16, 32, 64)
    decoder_convs: tuple[int, ...] | None = None  # per decoder stage; None: ChangeNetConfig's default
    init: str = ""  # start from this checkpoint's weights (fine-tuning); same architecture needed
    max_steps: int = 0  # stop after this many optimizer steps in total (0: no limit)
    max_minutes: float = 0.0  # stop this run after this much wall time (0: no limit)
    select: str = "best"  # which epoch's weights the model file holds: "best" validation score, or "last"
    tau_scan: float = 0.5  # thresholds for the validation metrics
    tau_map: float = 0.5
    example: ExampleConfig = field(default_factory=ExampleConfig)

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready dict."""
        d = asdict(self)
        d["widths"] = list(self.widths)
        d["decoder_convs"] = None if self.decoder_convs is None else list(self.decoder_convs)
        d["class_weights"] = list(self.class_weights)
        return d


class TrainData:
    """Samples of one or more training directories, split into train / validation by a seed."""

    def __init__(self, roots: Sequence[Path], val_fraction: float, seed: int) -> None:
        if not roots:
            raise InputError("no training directory given")
        # Sorted, so the split and order do not depend on how the directories were listed.
        self.sets = [TrainingSet(Path(r)) for r in sorted({str(Path(r)) for r in roots})]
        self.maps: list[_SortedMap | None] = [None] * len(self.sets)
        pairs = [(s, i) for s, ts in enumerate(self.sets) for i in range(len(ts))]
        if len(pairs) < 2:
            raise InputError("need at least 2 training samples (one for validation)")
        rng = np.random.default_rng(seed)
        order = rng.permutation(len(pairs))
        n_val = max(1, round(val_fraction * len(pairs))) if val_fraction > 0 else 0
        self.val = [pairs[i] for i in sorted(order[:n_val])]
        self.train = [pairs[i] for i in order[n_val:]]

    def _map(self, s: int) -> _SortedMap:
        m = self.maps[s]
        if m is None:
            ts = self.sets[s]
            m = self.maps[s] = _SortedMap(ts.map_points, ts.map_span)
        return m

    def example(self, pair: tuple[int, int], cfg: ExampleConfig, rng: np.random.Generator) -> Example:
        """Example for (set, sample)."""
        s, i = pair
        return make_example(self.sets[s][i], self._map(s), cfg, rng)

    def describe(self) -> dict[str, Any]:
        """Sources and split sizes (stored in the checkpoint metadata)."""
        return {
            "sources": [
                {
                    "path": str(ts.root),
                    "seed": ts.manifest.get("seed"),
                    "samples": len(ts),
                    "source": ts.manifest.get("source"),
                }
                for ts in self.sets
            ],
            "train_samples": len(self.train),
            "val_samples": len(self.val),
        }


def pick_device(name: str) -> Any:
    """``auto`` (CUDA when present), ``cpu`` or ``cuda``; raises InputError for CUDA without a GPU."""
    import torch

    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    if name == "cuda" and not torch.cuda.is_available():
        raise InputError("--device cuda: no CUDA device is available here")
    if name not in ("cpu", "cuda"):
        raise InputError(f"--device must be auto, cpu or cuda, got {name!r}")
    return torch.device(name)


@dataclass
class Counts:
    """Confusion counts of the data contract's metrics (summed over frames: micro average)."""

    tc: int = 0
    fc: int = 0
    fs: int = 0
    kept_static: int = 0
    static: int = 0
    removed_nc: int = 0
    nc: int = 0

    def add_scan(self, pred_pc: np.ndarray, labels: np.ndarray) -> None:
        ok = (labels == 0) | (labels == 1)
        p, t = pred_pc[ok], labels[ok] == 1
        self.tc += int((p & t).sum())
        self.fc += int((p & ~t).sum())
        self.fs += int((~p & t).sum())

    def add_map(self, pred_removed: np.ndarray, labels: np.ndarray) -> None:
        st, nc = labels == 0, labels == 2
        self.static += int(st.sum())
        self.kept_static += int((~pred_removed & st).sum())
        self.nc += int(nc.sum())
        self.removed_nc += int((pred_removed & nc).sum())

    def metrics(self) -> dict[str, float]:
        iou = self.tc / max(1, self.tc + self.fc + self.fs)
        pr = self.kept_static / max(1, self.static)
        rr = self.removed_nc / max(1, self.nc)
        f1 = 2 * pr * rr / (pr + rr) if pr + rr > 0 else 0.0
        return {"iou_pc": iou, "pr": pr, "rr": rr, "f1": f1}


def _forward(net: Any, ex: Example, voxel: float, device: Any) -> tuple[Any, Any]:
    from chamelion_cli.model.network import build_input

    inp = build_input(ex.scan_xyz, ex.map_xyz, voxel, device=device)
    return inp, net(inp)


def validate(net: Any, data: TrainData, cfg: TrainConfig, device: Any) -> dict[str, float]:
    """Single-frame metrics on the validation samples (no augmentation, fixed crops).

    Scan: a point is a positive change where P(PC) > 0.5 and confidence < tau_scan (the pipeline's
    rule). Map: a point is removed where P(NC) > 0.5 and confidence > tau_map (one frame of the
    log-odds filter with the default prior).
    """
    import torch

    from chamelion_cli.model.sparse import release_workspace

    ecfg = _replace(cfg.example, augment=False)
    counts = Counts()
    was_training = net.training
    net.eval()
    pairs = data.val[: cfg.val_max] if cfg.val_max > 0 else data.val
    # no_grad, not inference_mode: the engine's reusable work buffers must stay ordinary tensors,
    # or the training steps after validation write into inference tensors (measured ~10x slower).
    with torch.no_grad():
        for k, pair in enumerate(pairs):
            ex = data.example(pair, ecfg, np.random.default_rng(k))
            if len(ex.scan_xyz) == 0 or len(ex.map_xyz) == 0:
                continue
            inp, out = _forward(net, ex, ecfg.voxel, device)
            probs = torch.softmax(out.logits.float(), 1)
            conf = out.confidence.float()
            s_p = probs[inp.scan_index].cpu().numpy()
            s_c = conf[inp.scan_index].cpu().numpy()
            m_p = probs[inp.map_index].cpu().numpy()
            m_c = conf[inp.map_index].cpu().numpy()
            counts.add_scan((s_p[:, 1] > 0.5) & (s_c < cfg.tau_scan), ex.scan_labels)
            counts.add_map((m_p[:, 2] > 0.5) & (m_c > cfg.tau_map), ex.map_labels)
    release_workspace()
    net.train(was_training)
    return counts.metrics()


def _replace(cfg: ExampleConfig, **changes: Any) -> ExampleConfig:
    import dataclasses

    return dataclasses.replace(cfg, **changes)


def last_path(output: Path) -> Path:
    """Where the resumable training state of ``output`` lives."""
    return Path(output).with_name(Path(output).stem + ".last.pt")


def _save_state(path: Path, state: dict[str, Any]) -> None:
    import torch

    with atomic_path(path) as tmp:
        torch.save(state, tmp)


@dataclass
class TrainResult:
    """Summary of a training run."""

    output: Path
    steps: int
    epochs_done: int
    best: dict[str, float]
    history: list[dict[str, Any]]
    seconds: float


def train(
    roots: Sequence[Path],
    output: Path,
    config: TrainConfig | None = None,
    resume: bool = False,
    progress: Callable[[dict[str, Any]], None] | None = None,
) -> TrainResult:
    """Train a ChangeNet on the samples under ``roots``; write ``output`` (best) and ``*.last.pt``.

    ``output`` (with its ``.json``) is the best checkpoint by validation score (mean of IoU_PC and
    map F1), in :mod:`chamelion_cli.model.checkpoint` format. ``<stem>.last.pt`` holds the full
    training state (weights, optimizer, scheduler, step, epoch, RNG) so ``resume=True`` continues
    where a run stopped: same step count, same data order. ``progress`` receives a dict after
    every step (step, epoch, loss, samples_per_s) and after every validation.
    """
    import torch

    from chamelion_cli.model.checkpoint import load_checkpoint, save_checkpoint
    from chamelion_cli.model.losses import LossConfig, change_loss
    from chamelion_cli.model.network import ChangeNet, ChangeNetConfig

    cfg = config or TrainConfig()
    output = Path(output)
    if output.suffix != ".pt":
        raise InputError(f"the model path must end in .pt: {output}")
    output.parent.mkdir(parents=True, exist_ok=True)
    state_path = last_path(output)
    if cfg.threads > 0:
        torch.set_num_threads(cfg.threads)
    device = pick_device(cfg.device)

    saved: dict[str, Any] | None = None
    if resume:
        if not state_path.is_file():
            raise InputError(f"--resume: no training state at {state_path}")
        saved = torch.load(state_path, map_location="cpu", weights_only=True)
        cfg = _config_from(saved["config"], cfg)
    data = TrainData(roots, cfg.val_fraction, cfg.seed)
    torch.manual_seed(cfg.seed)
    w = tuple(cfg.widths)
    net_cfg = ChangeNetConfig(
        widths_down=w,
        widths_up=w[::-1],
        stem_width=w[0],
        voxel_size=cfg.example.voxel,
        decoder_convs=cfg.decoder_convs,
    )
    net = ChangeNet(net_cfg).to(device)
    if cfg.init and saved is None:
        init_net, _ = load_checkpoint(cfg.init)
        if init_net.config != net_cfg:
            raise InputError(
                f"--init {cfg.init}: its architecture ({init_net.config.to_dict()}) differs from this run's"
                f" ({net_cfg.to_dict()}); give the same --voxel/--widths/--decoder-convs"
            )
        net.load_state_dict(init_net.state_dict())
    opt = torch.optim.Adam(net.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)
    sched = torch.optim.lr_scheduler.StepLR(opt, step_size=1, gamma=cfg.lr_gamma)
    loss_cfg = LossConfig(alpha=cfg.alpha, class_weights=tuple(cfg.class_weights), tau_vox=cfg.example.voxel)
    step, epoch, history = 0, 0, []
    best: dict[str, Any] = {"score": -1.0}
    if saved is not None:
        net.load_state_dict(saved["model"])
        opt.load_state_dict(saved["optimizer"])
        sched.load_state_dict(saved["scheduler"])
        step, epoch = int(saved["step"]), int(saved["epoch"])
        history = json.loads(saved["history"])
        best = json.loads(saved["best"])
    best_net: ChangeNet | None = None
    if saved is not None and output.is_file():
        best_net = load_checkpoint(output)[0]

    t_start = time.perf_counter()
    gen = torch.Generator().manual_seed(cfg.seed + 1)
    if saved is not None and "loss_rng" in saved:
        gen.set_state(saved["loss_rng"])
    stop = False
    while epoch < cfg.epochs and not stop:
        # The data order of epoch e depends only on (seed, e): a resumed run sees the same order.
        rng = np.random.default_rng([cfg.seed, epoch])
        order = rng.permutation(len(data.train))
        if cfg.epoch_size > 0:
            order = order[: cfg.epoch_size]
        done_in_epoch = int(saved["in_epoch"]) if saved is not None and int(saved["epoch"]) == epoch else 0
        saved = None
        net.train()
        losses: list[float] = []
        t_epoch = time.perf_counter()
        for j in range(done_in_epoch, len(order)):
            ex_rng = np.random.default_rng([cfg.seed, epoch, j])
            ex = data.example(data.train[int(order[j])], cfg.example, ex_rng)
            if len(ex.scan_xyz) == 0 or len(ex.map_xyz) == 0:
                continue
            inp, out = _forward(net, ex, cfg.example.voxel, device)
            terms = change_loss(
                out,
                inp,
                ex.scan_labels,
                ex.map_labels,
                ex.scan_dist,
                ex.map_dist,
                loss_cfg,
                voxel=cfg.example.voxel,
                generator=gen,
            )
            opt.zero_grad(set_to_none=True)
            terms.total.backward()
            opt.step()
            step += 1
            losses.append(float(terms.total.detach()))
            if progress is not None:
                el = time.perf_counter() - t_epoch
                progress(
                    {
                        "event": "step",
                        "step": step,
                        "epoch": epoch,
                        "done": j + 1,
                        "total": len(order),
                        "loss": float(np.mean(losses[-20:])),
                        "cls": terms.cls,
                        "conf": terms.conf,
                        "samples_per_s": (j + 1 - done_in_epoch) / max(el, 1e-9),
                    }
                )
            out_of_time = cfg.max_minutes > 0 and (time.perf_counter() - t_start) > cfg.max_minutes * 60
            if (cfg.max_steps > 0 and step >= cfg.max_steps) or out_of_time:
                stop = True
                _save_state(state_path, _state(net, opt, sched, step, epoch, j + 1, history, best, cfg, gen))
                break
        if stop:
            break
        sched.step()
        metrics = validate(net, data, cfg, device)
        score = 0.5 * (metrics["iou_pc"] + metrics["f1"])
        entry = {
            "epoch": epoch,
            "step": step,
            "loss": float(np.mean(losses)) if losses else None,
            **{k: round(v, 4) for k, v in metrics.items()},
            "score": round(score, 4),
            "seconds": round(time.perf_counter() - t_epoch, 1),
        }
        history.append(entry)
        epoch += 1
        summary = {"config": cfg.to_dict(), "data": data.describe(), "history": history, "steps": step}
        # "last": every epoch replaces the model (validation sets of a few composed samples are too
        # small to pick an epoch reliably; measured: the last epoch beat the "best" on held-out seeds).
        if score > best["score"] or cfg.select == "last":
            best = {"score": score, "epoch": epoch - 1, "step": step, **metrics}
            best_net = copy.deepcopy(net).cpu()
        if best_net is not None:
            # Rewritten every epoch so the best model's metadata carries the whole history.
            save_checkpoint(output, best_net, {**summary, "best": best})
        _save_state(state_path, _state(net, opt, sched, step, epoch, 0, history, best, cfg, gen))
        if progress is not None:
            progress({"event": "epoch", **entry})
    if not output.is_file():
        # No completed epoch (a step or time limit hit first): the current weights are the best we have.
        metrics = validate(net, data, cfg, device)
        best = {"score": 0.5 * (metrics["iou_pc"] + metrics["f1"]), "epoch": epoch, "step": step, **metrics}
        save_checkpoint(
            output,
            net,
            {
                "config": cfg.to_dict(),
                "data": data.describe(),
                "history": history,
                "steps": step,
                "best": best,
            },
        )
    return TrainResult(output, step, epoch, best, history, time.perf_counter() - t_start)


def _state(
    net: Any,
    opt: Any,
    sched: Any,
    step: int,
    epoch: int,
    in_epoch: int,
    history: list,
    best: dict,
    cfg: TrainConfig,
    gen: Any,
) -> dict[str, Any]:
    # Only tensors, numbers, strings and plain containers: loadable with weights_only=True.
    return {
        "model": net.state_dict(),
        "optimizer": opt.state_dict(),
        "scheduler": sched.state_dict(),
        "step": step,
        "epoch": epoch,
        "in_epoch": in_epoch,
        "history": json.dumps(history),
        "best": json.dumps(best),
        "config": json.dumps(cfg.to_dict()),
        "loss_rng": gen.get_state(),
    }


def _config_from(text: str, current: TrainConfig) -> TrainConfig:
    """The saved run's configuration, keeping this call's epoch / step / time limits and device."""
    d = json.loads(text)
    ex = ExampleConfig(**{k: tuple(v) if isinstance(v, list) else v for k, v in d.pop("example").items()})
    d["widths"] = tuple(d["widths"])
    # Runs saved before the option existed used residual blocks in every decoder stage.
    dc = d.get("decoder_convs", [2] * len(d["widths"]))
    d["decoder_convs"] = None if dc is None else tuple(dc)
    d["class_weights"] = tuple(d["class_weights"])
    cfg = TrainConfig(**d, example=ex)
    import dataclasses

    return dataclasses.replace(
        cfg,
        epochs=current.epochs,
        max_steps=current.max_steps,
        max_minutes=current.max_minutes,
        device=current.device,
        threads=current.threads,
    )


def _int_list(text: str, flag: str) -> tuple[int, ...]:
    try:
        return tuple(int(v) for v in text.split(","))
    except ValueError:
        raise InputError(f"{flag} must be comma-separated integers, got {text!r}") from None


def run_train(
    train_dirs: Sequence[Path],
    output: Path,
    epochs: int,
    epoch_size: int,
    lr: float,
    alpha: float,
    voxel: float,
    crop: float,
    widths: str,
    val_fraction: float,
    seed: int,
    device: str,
    threads: int,
    max_steps: int,
    max_minutes: float,
    resume: bool,
    force: bool,
    decoder_convs: str = "",
    init: Path | None = None,
    map_thin: int = 0,
    map_holdout: int = 0,
    select: str = "best",
    nc_carve: float = 0.0,
) -> TrainResult:
    """The body of ``chamelion train``: a progress bar with loss and samples/s, a table per epoch."""
    from rich.console import Console
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn
    from rich.table import Table

    from chamelion_cli.errors import OutputExistsError

    output = Path(output)
    if output.exists() and not (force or resume):
        raise OutputExistsError(f"{output} exists (use --force to overwrite or --resume to continue)")
    w = _int_list(widths, "--widths")
    if not w or min(w) < 1:
        raise InputError(f"--widths must be positive integers, got {widths!r}")
    dconvs = _int_list(decoder_convs, "--decoder-convs") if decoder_convs else None
    if dconvs is not None and (len(dconvs) != len(w) or any(c not in (0, 1, 2) for c in dconvs)):
        raise InputError(f"--decoder-convs needs {len(w)} values, each 0, 1 or 2, got {decoder_convs!r}")
    if voxel <= 0 or crop <= 0:
        raise InputError("--voxel and --crop must be positive")
    if map_thin < 0:
        raise InputError("--map-thin must be >= 0")
    if map_holdout < 0:
        raise InputError("--map-holdout must be >= 0")
    if not 0.0 <= nc_carve <= 1.0:
        raise InputError(f"--nc-carve must be in [0, 1], got {nc_carve}")
    if select not in ("best", "last"):
        raise InputError(f"--select must be best or last, got {select!r}")
    if init is not None and not Path(init).is_file():
        raise InputError(f"--init: no checkpoint at {init}")
    if not 0.0 <= val_fraction < 1.0:
        raise InputError("--val-fraction must be in [0, 1)")
    cfg = TrainConfig(
        epochs=epochs,
        epoch_size=epoch_size,
        lr=lr,
        alpha=alpha,
        val_fraction=val_fraction,
        seed=seed,
        device=device,
        threads=threads,
        widths=w,
        decoder_convs=dconvs,
        init=str(init) if init is not None else "",
        max_steps=max_steps,
        max_minutes=max_minutes,
        select=select,
        example=ExampleConfig(
            voxel=voxel, crop=crop, map_thin_regions=map_thin, map_holdout=map_holdout, nc_carve=nc_carve
        ),
    )
    console = Console(stderr=True)
    table = Table(title=f"train → {output}")
    for col in ("epoch", "step", "loss", "IoU_PC", "PR", "RR", "F1", "time"):
        table.add_column(col, justify="right")
    with Progress(
        TextColumn("epoch {task.fields[epoch]}"),
        BarColumn(),
        MofNCompleteColumn(),
        TextColumn(
            "loss {task.fields[loss]:.4f}  {task.fields[rate]:.2f} samples/s  step {task.fields[step]}"
        ),
        TimeElapsedColumn(),
        console=console,
    ) as bar:
        task = bar.add_task("train", total=None, epoch=0, loss=0.0, rate=0.0, step=0)

        def on(ev: dict[str, Any]) -> None:
            if ev["event"] == "step":
                if not console.is_terminal and ev["step"] % 25 == 0:
                    # No live bar in a log file: a plain line now and then instead.
                    console.print(
                        f"step {ev['step']} epoch {ev['epoch'] + 1} {ev['done']}/{ev['total']} "
                        f"loss {ev['loss']:.4f} (cls {ev['cls']:.4f} conf {ev['conf']:.4f}) "
                        f"{ev['samples_per_s']:.2f} samples/s"
                    )
                bar.update(
                    task,
                    completed=ev["done"],
                    total=ev["total"],
                    epoch=ev["epoch"] + 1,
                    loss=ev["loss"],
                    rate=ev["samples_per_s"],
                    step=ev["step"],
                )
            else:
                table.add_row(
                    str(ev["epoch"] + 1),
                    str(ev["step"]),
                    f"{ev['loss']:.4f}" if ev["loss"] is not None else "-",
                    f"{ev['iou_pc']:.3f}",
                    f"{ev['pr']:.3f}",
                    f"{ev['rr']:.3f}",
                    f"{ev['f1']:.3f}",
                    f"{ev['seconds']:.0f} s",
                )
                bar.console.print(
                    f"epoch {ev['epoch'] + 1}: loss {ev['loss'] or 0:.4f}  IoU_PC {ev['iou_pc']:.3f}  "
                    f"PR {ev['pr']:.3f}  RR {ev['rr']:.3f}  F1 {ev['f1']:.3f}"
                )

        result = train(train_dirs, output, cfg, resume=resume, progress=on)
    Console().print(table)
    b = result.best
    Console().print(
        f"best: epoch {b.get('epoch', 0) + 1}, IoU_PC {b.get('iou_pc', 0):.3f}, F1 {b.get('f1', 0):.3f} → {output}; "
        f"resumable state: {last_path(output)} ({result.steps} steps, {result.seconds / 60:.1f} min)"
    )
    return result
