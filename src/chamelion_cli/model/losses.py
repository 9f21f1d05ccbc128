"""Training losses: class cross-entropy (optional class weights / focal term) + alpha * confidence MSE.

Paper Sec. III-C: ``L = L_cls + alpha * L_conf``. The confidence target of a point is
``c(d) = 1`` for ``d <= tau_vox``, ``exp(-lambda (d - tau_vox))`` for ``tau_vox < d < tau_ocl`` and
``0`` beyond, with ``d`` the distance to the nearest point of the *other* domain (scan <-> map).
Defaults follow the paper: ``lambda = 10``, ``tau_ocl = 3.0 m``, ``alpha = 0.01``, ``tau_vox`` the
voxel size. Unlike the authors' code (a fixed set of points sampled once and reused every epoch,
and an effective cutoff of 0.3 m), the confidence points are sampled afresh at every step and the
cutoff is the paper's ``tau_ocl``.

Labels per point: 0 static, 1 positive change (scan), 2 negative change (map); any other code
(251 high-dynamic, 255 unknown, -1) is ignored by both terms.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
import torch.nn.functional as F

from chamelion_cli.geometry.neighbors import NearestNeighbors
from chamelion_cli.model.network import ChangeNetOutput, NetInput

__all__ = ["LossConfig", "LossTerms", "change_loss", "confidence_target", "cross_domain_distances"]

IGNORE = -100


@dataclass(frozen=True)
class LossConfig:
    """Loss settings. ``class_weights`` (3,) weights static/positive/negative; ``focal_gamma`` > 0
    adds the focal factor ``(1 - p_t) ** gamma``. ``conf_samples`` points per (domain, static /
    changed) group enter the confidence term at each step (None: all points)."""

    alpha: float = 0.01
    decay: float = 10.0
    tau_ocl: float = 3.0
    tau_vox: float | None = None
    class_weights: tuple[float, float, float] | None = None
    focal_gamma: float = 0.0
    conf_samples: int | None = 2048


@dataclass
class LossTerms:
    """The total loss (a scalar tensor with grad) and its detached parts."""

    total: torch.Tensor
    cls: float
    conf: float


def confidence_target(
    d: torch.Tensor, tau_vox: float = 0.1, decay: float = 10.0, tau_ocl: float = 3.0
) -> torch.Tensor:
    """The paper's cross-visibility target c(d) (its Eq. for the confidence head)."""
    c = torch.exp(-decay * (d - tau_vox))
    c = torch.where(d <= tau_vox, torch.ones_like(c), c)
    return torch.where(d >= tau_ocl, torch.zeros_like(c), c)


def cross_domain_distances(
    scan_points: np.ndarray, map_points: np.ndarray, max_distance: float | None = None
) -> tuple[np.ndarray, np.ndarray]:
    """Distance (float32) of each scan point to the nearest map point and of each map point to the
    nearest scan point; ``inf`` where the other domain is empty (or beyond ``max_distance``)."""
    d_scan, _ = NearestNeighbors(map_points).query(scan_points, max_distance=max_distance)
    d_map, _ = NearestNeighbors(scan_points).query(map_points, max_distance=max_distance)
    return d_scan, d_map


def _class_targets(labels: torch.Tensor) -> torch.Tensor:
    lab = labels.to(torch.int64)
    ok = (lab >= 0) & (lab <= 2)
    return torch.where(ok, lab, torch.full_like(lab, IGNORE))


def _sample(idx_groups: list[torch.Tensor], n: int | None, generator: torch.Generator | None) -> torch.Tensor:
    picked = []
    for g in idx_groups:
        if n is not None and g.numel() > n:
            g = g[torch.randperm(g.numel(), generator=generator)[:n].to(g.device)]
        picked.append(g)
    return torch.cat(picked) if picked else torch.zeros(0, dtype=torch.int64)


def change_loss(
    out: ChangeNetOutput,
    inp: NetInput,
    scan_labels: np.ndarray | torch.Tensor,
    map_labels: np.ndarray | torch.Tensor,
    scan_distance: np.ndarray | torch.Tensor,
    map_distance: np.ndarray | torch.Tensor,
    config: LossConfig | None = None,
    voxel: float = 0.1,
    generator: torch.Generator | None = None,
) -> LossTerms:
    """Loss of one network output against per-point labels and cross-domain distances.

    Voxel outputs are sliced back to the points (``inp.scan_index`` / ``inp.map_index``), so
    every point counts, as in the paper's sum over all m + n points.
    """
    cfg = config or LossConfig()
    dev = out.logits.device
    s_lab = _class_targets(torch.as_tensor(np.asarray(scan_labels)).to(dev))
    m_lab = _class_targets(torch.as_tensor(np.asarray(map_labels)).to(dev))
    if s_lab.shape[0] != inp.scan_index.shape[0] or m_lab.shape[0] != inp.map_index.shape[0]:
        raise ValueError("labels must have one entry per scan / map point of the input")
    logits = torch.cat([out.logits[inp.scan_index], out.logits[inp.map_index]]).float()
    target = torch.cat([s_lab, m_lab])
    weight = None if cfg.class_weights is None else torch.tensor(cfg.class_weights, device=dev)
    valid = target != IGNORE
    if valid.any():
        logp = F.log_softmax(logits[valid], dim=1)
        t = target[valid]
        lp_t = logp.gather(1, t[:, None])[:, 0]
        per = -lp_t
        if cfg.focal_gamma > 0:
            per = per * (1.0 - lp_t.exp()).clamp(min=0.0) ** cfg.focal_gamma
        if weight is not None:
            w = weight[t]
            cls = (per * w).sum() / w.sum()
        else:
            cls = per.mean()
    else:
        cls = logits.sum() * 0.0

    tau_vox = voxel if cfg.tau_vox is None else cfg.tau_vox
    conf_pts = torch.cat([out.confidence[inp.scan_index], out.confidence[inp.map_index]]).float()
    dist = torch.cat(
        [torch.as_tensor(np.asarray(scan_distance)), torch.as_tensor(np.asarray(map_distance))]
    ).to(dev, torch.float32)
    n_scan = inp.scan_index.shape[0]
    dom = torch.zeros_like(target, dtype=torch.bool)
    dom[:n_scan] = True
    groups = [
        torch.nonzero(valid & (dom == d) & ((target == 0) == st))[:, 0]
        for d in (True, False)
        for st in (True, False)
    ]
    sel = _sample(groups, cfg.conf_samples, generator).to(dev)
    if sel.numel():
        tgt = confidence_target(dist[sel], tau_vox, cfg.decay, cfg.tau_ocl)
        conf = F.mse_loss(conf_pts[sel], tgt)
    else:
        conf = conf_pts.sum() * 0.0
    total = cls + cfg.alpha * conf
    return LossTerms(total, float(cls.detach()), float(conf.detach()))
