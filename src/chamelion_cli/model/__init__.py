"""The learned change detector: sparse-convolution engine, dual-head 4D network, losses, checkpoints.

High-level API (the network is described in :mod:`chamelion_cli.model.network`, inference in
:mod:`chamelion_cli.model.inference`)::

    from chamelion_cli.model import ChangeNet, ChangeNetConfig, MapCache, predict_points
    from chamelion_cli.model import build_input, build_batch, change_loss, LossConfig
    from chamelion_cli.model import save_checkpoint, load_checkpoint

    net, meta = load_checkpoint("model.pt", map_location="cpu")   # or ChangeNet(ChangeNetConfig())
    net = net.fused()                                             # eval + batch norm folded
    cache = MapCache(net, map_crop_points)                        # once per prior-map crop
    pred = predict_points(net, scan_points_in_map_frame, cache)   # PointPredictions
    pred.scan_p_change, pred.scan_confidence, pred.map_p_removed, pred.map_confidence

Imports are lazy so that ``import chamelion_cli.model`` does not pull in torch.
"""

from __future__ import annotations

import importlib
from typing import Any

__all__ = [
    "ChangeNet",
    "ChangeNetConfig",
    "ChangeNetOutput",
    "LossConfig",
    "LossTerms",
    "MapCache",
    "NetInput",
    "PointPredictions",
    "build_batch",
    "build_input",
    "change_loss",
    "confidence_target",
    "cross_domain_distances",
    "load_checkpoint",
    "predict_points",
    "read_metadata",
    "save_checkpoint",
]

_WHERE = {
    "ChangeNet": "network",
    "ChangeNetConfig": "network",
    "ChangeNetOutput": "network",
    "MapCache": "inference",
    "NetInput": "network",
    "PointPredictions": "inference",
    "build_batch": "network",
    "build_input": "network",
    "predict_points": "inference",
    "LossConfig": "losses",
    "LossTerms": "losses",
    "change_loss": "losses",
    "confidence_target": "losses",
    "cross_domain_distances": "losses",
    "load_checkpoint": "checkpoint",
    "read_metadata": "checkpoint",
    "save_checkpoint": "checkpoint",
}


def __getattr__(name: str) -> Any:
    if name in _WHERE:
        return getattr(importlib.import_module(f"chamelion_cli.model.{_WHERE[name]}"), name)
    raise AttributeError(f"module 'chamelion_cli.model' has no attribute {name!r}")
