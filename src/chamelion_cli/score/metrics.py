"""The data contract's metrics: scan-wise IoU_PC (micro average over frames) and map-wise PR/RR/F1.

Scan side: only points whose ground truth is 0 (static) or 1 (positive change) count; a prediction
of 1 is a change, anything else (0, 255, ...) is static. TC = GT 1 & pred 1, FC = GT 0 & pred 1,
FS = GT 1 & pred not 1; IoU_PC = TC / (TC + FC + FS), with counts summed over all frames.

Map side: only prior points whose ground truth is 0 or 2 count; a prediction of 2 is "removed",
anything else is "kept". PR = kept static / all static, RR = removed NC / all NC,
F1 = 2 PR RR / (PR + RR). Every other ground-truth value (251 high-dynamic, anything unknown) is
unlabelled and left out.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np

__all__ = ["MapCounts", "ScanCounts", "map_counts", "scan_counts"]


def _ratio(num: int, den: int) -> float:
    # NaN, not 0, when undefined: "no positive change in this frame" is not a zero score.
    return float(num) / float(den) if den else float("nan")


@dataclass
class ScanCounts:
    """Confusion counts of positive-change detection over scan points (GT 0/1 only)."""

    tc: int = 0  # true change
    fc: int = 0  # false change
    fs: int = 0  # false static (missed change)
    ts: int = 0  # true static
    ignored: int = 0  # points with ground truth other than 0/1

    def __add__(self, other: ScanCounts) -> ScanCounts:
        return ScanCounts(*(a + b for a, b in zip(self.as_tuple(), other.as_tuple(), strict=True)))

    def as_tuple(self) -> tuple[int, int, int, int, int]:
        """(tc, fc, fs, ts, ignored)."""
        return (self.tc, self.fc, self.fs, self.ts, self.ignored)

    @property
    def iou(self) -> float:
        """IoU_PC = TC / (TC + FC + FS) (NaN when there is neither a change nor a predicted one)."""
        return _ratio(self.tc, self.tc + self.fc + self.fs)

    @property
    def precision(self) -> float:
        """TC / (TC + FC)."""
        return _ratio(self.tc, self.tc + self.fc)

    @property
    def recall(self) -> float:
        """TC / (TC + FS)."""
        return _ratio(self.tc, self.tc + self.fs)

    def to_dict(self) -> dict[str, float]:
        """Counts and rates, JSON-ready."""
        return {**asdict(self), "iou": self.iou, "precision": self.precision, "recall": self.recall}


@dataclass
class MapCounts:
    """Counts of the map-wise evaluation over prior points (GT 0/2 only)."""

    kept_static: int = 0
    removed_static: int = 0  # false removals
    removed_nc: int = 0  # true removals
    kept_nc: int = 0  # missed removals
    ignored: int = 0

    def __add__(self, other: MapCounts) -> MapCounts:
        return MapCounts(*(a + b for a, b in zip(self.as_tuple(), other.as_tuple(), strict=True)))

    def as_tuple(self) -> tuple[int, int, int, int, int]:
        """(kept_static, removed_static, removed_nc, kept_nc, ignored)."""
        return (self.kept_static, self.removed_static, self.removed_nc, self.kept_nc, self.ignored)

    @property
    def pr(self) -> float:
        """Preservation rate: kept static / all static."""
        return _ratio(self.kept_static, self.kept_static + self.removed_static)

    @property
    def rr(self) -> float:
        """Rejection rate: removed NC / all NC."""
        return _ratio(self.removed_nc, self.removed_nc + self.kept_nc)

    @property
    def f1(self) -> float:
        """Harmonic mean of PR and RR."""
        pr, rr = self.pr, self.rr
        if np.isnan(pr) or np.isnan(rr):
            return float("nan")
        return 0.0 if pr + rr == 0 else 2.0 * pr * rr / (pr + rr)

    def to_dict(self) -> dict[str, float]:
        """Counts and rates, JSON-ready."""
        return {**asdict(self), "pr": self.pr, "rr": self.rr, "f1": self.f1}


def scan_counts(gt: np.ndarray, pred: np.ndarray) -> ScanCounts:
    """Confusion counts of one frame (arrays of per-point label codes, same length)."""
    g = np.asarray(gt).reshape(-1)
    p = np.asarray(pred).reshape(-1)
    if g.shape != p.shape:
        raise ValueError(f"ground truth has {g.size} points, prediction {p.size}")
    g = g.astype(np.int64)
    labelled = (g == 0) | (g == 1)
    is_change = p.astype(np.int64) == 1
    gt1 = labelled & (g == 1)
    gt0 = labelled & (g == 0)
    return ScanCounts(
        tc=int(np.count_nonzero(gt1 & is_change)),
        fc=int(np.count_nonzero(gt0 & is_change)),
        fs=int(np.count_nonzero(gt1 & ~is_change)),
        ts=int(np.count_nonzero(gt0 & ~is_change)),
        ignored=int(np.count_nonzero(~labelled)),
    )


def map_counts(gt: np.ndarray, pred: np.ndarray) -> MapCounts:
    """Map-wise counts from per-prior-point ground truth and the run's ``change`` field."""
    g = np.asarray(gt).reshape(-1).astype(np.int64)
    p = np.asarray(pred).reshape(-1).astype(np.int64)
    if g.shape != p.shape:
        raise ValueError(f"map ground truth has {g.size} points, prediction {p.size}")
    removed = p == 2
    st = g == 0
    nc = g == 2
    return MapCounts(
        kept_static=int(np.count_nonzero(st & ~removed)),
        removed_static=int(np.count_nonzero(st & removed)),
        removed_nc=int(np.count_nonzero(nc & removed)),
        kept_nc=int(np.count_nonzero(nc & ~removed)),
        ignored=int(np.count_nonzero(~(st | nc))),
    )
