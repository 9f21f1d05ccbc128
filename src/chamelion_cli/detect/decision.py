"""From a frame's detector outputs to labels and map evidence: the pure half of the loop.

:func:`decide` takes what :meth:`~chamelion_cli.detect.processor.FrameProcessor.infer` returned
for one frame (:class:`FrameOutputs`), a resolved :class:`~chamelion_cli.detect.config.DetectConfig`
and the log-odds filter, and applies the scan decision (:func:`decide_scan`), evidence fusion,
the free-space gate and the map folds. It reads no file and runs no detector, so the same outputs
can be decided again under other thresholds (``chamelion tune`` does, see
:mod:`chamelion_cli.detect.tune`) with exactly what ``detect`` would have written.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import TYPE_CHECKING

import numpy as np

from chamelion_cli.detect.config import DetectConfig
from chamelion_cli.detect.evidence import FreeSpaceLookup, fold_fused_map, fuse_p_change, gate_unobserved
from chamelion_cli.types import Label

if TYPE_CHECKING:
    from chamelion_cli.detect.detectors.base import DetectionOutput
    from chamelion_cli.detect.map_update import LogOddsMap

__all__ = ["Decision", "FrameOutputs", "decide", "decide_scan"]


def decide_scan(
    p_change: np.ndarray, confidence: np.ndarray, valid: np.ndarray, tau_scan: float, tau_change: float
) -> np.ndarray:
    """The paper's scan rule: 1 where p_change > tau_change and confidence < tau_scan, else 0;
    255 where not ``valid``."""
    is_new = (p_change > tau_change) & (confidence < tau_scan)
    change = np.where(is_new, Label.POSITIVE, Label.STATIC).astype(np.uint8)
    change[~np.asarray(valid, dtype=bool)] = Label.UNKNOWN
    return change


@dataclass
class FrameOutputs:
    """One frame's evidence, as inference left it: what :func:`decide` needs and nothing else.

    ``valid``: the judged scan points. ``map_indices``: the local crop, indices into the work map
    (the prior map without non-finite points). ``output``: the main detector's, checked.
    ``fused``: the fused (visibility) detector's on the same frame, or None; its
    ``map_confidence`` is already limited to ``fused_reach`` metres from the sensor
    (:func:`~chamelion_cli.detect.evidence.fused_map_confidence`). ``free_space``: where the scan
    points lie in the mapping session's free space (None: no gate). ``dynamic``: the scan points
    on moving things (:mod:`~chamelion_cli.detect.dynamic`), labelled 251 where judged (None:
    none).
    """

    valid: np.ndarray
    map_indices: np.ndarray
    output: DetectionOutput | None
    fused: DetectionOutput | None = None
    fused_reach: float = 0.0
    free_space: FreeSpaceLookup | None = None
    dynamic: np.ndarray | None = None
    near_dynamic: np.ndarray | None = None


@dataclass
class Decision:
    """What :func:`decide` made of one frame: labels, the values written beside them, and counts.

    ``change``: per scan point 0 static, 1 positive change, 251 on a moving thing, 255 not judged.
    ``p_change``: the (fused) P(change), ``confidence``: the main detector's, both 0 where not
    judged.
    ``num_observed``: map points the main detector's evidence moved; ``num_unseen``: points
    called new outside the mapping session's free space and so kept static. ``seconds``: time of
    the scan side ("decide") and the map folds ("update").
    """

    change: np.ndarray
    p_change: np.ndarray
    confidence: np.ndarray
    num_observed: int
    num_unseen: int
    seconds: dict[str, float] = field(default_factory=dict)


def decide(outputs: FrameOutputs, config: DetectConfig, map_state: LogOddsMap) -> Decision:
    """Scan decision, evidence fusion, free-space gate and map folds for one frame.

    ``config`` must be resolved (:meth:`DetectConfig.resolved`); ``map_state`` is the filter built
    from ``config.map_update()``, updated in place. Fusion applies where ``outputs`` carries the
    fused detector's evidence. Raises ValueError for a config the outputs cannot answer.
    """
    tau_scan, tau_change = config.resolved_value("tau_scan"), config.resolved_value("tau_change")
    fuse_scan, fuse_map = config.resolved_value("fuse_scan"), config.resolved_value("fuse_map")
    out, aux = outputs.output, outputs.fused
    if out is None:
        raise ValueError(
            "a scan between keyframes has no detector output: FrameProcessor.conclude carries it"
        )
    if aux is not None and fuse_map and outputs.fused_reach != config.fuse_map_range:
        raise ValueError(
            f"the fused map evidence was limited to {outputs.fused_reach} m, the config asks for "
            f"{config.fuse_map_range} m: infer again"
        )
    t0 = time.perf_counter()
    p_fused = out.p_change if aux is None else fuse_p_change(out.p_change, aux.p_change, fuse_scan)
    change = decide_scan(p_fused, out.confidence, outputs.valid, tau_scan, tau_change)
    unseen = 0
    if outputs.free_space is not None:
        new = change == Label.POSITIVE  # looked up for the points called new only
        inside = np.ones(len(change), dtype=bool)
        inside[new] = outputs.free_space.contains(new)
        unseen = gate_unobserved(change, inside)
    if outputs.dynamic is not None:
        change[outputs.dynamic & outputs.valid] = Label.HIGH_DYNAMIC
    p_change = np.where(outputs.valid, p_fused, 0.0).astype(np.float32)
    confidence = np.where(outputs.valid, out.confidence, 0.0).astype(np.float32)
    t1 = time.perf_counter()
    observed = map_state.update(outputs.map_indices, out.p_removed, out.map_confidence)
    if aux is not None:
        fold_fused_map(map_state, outputs.map_indices, aux.p_removed, aux.map_confidence, fuse_map)
    t2 = time.perf_counter()
    return Decision(
        change=change,
        p_change=p_change,
        confidence=confidence,
        num_observed=observed,
        num_unseen=unseen,
        seconds={"decide": t1 - t0, "update": t2 - t1},
    )
