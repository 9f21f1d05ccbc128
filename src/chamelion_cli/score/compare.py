"""Score detect runs against ground truth, one run or several side by side (``chamelion score``).

Predictions come only from what the data contract defines — the run bag's annotated-scan
PointCloud2 ``change`` field and ``map_labels.pcd`` — so runs of other tools score too. Ground truth
comes from the inputs: the session's per-point ``label`` field and the prior map's ``label`` field.
Scans are matched by stamp, in order; a session scan the run has no prediction for (e.g. skipped
for lack of a pose) counts as predicted all static and is reported as missing.

What cannot be scored is refused (:class:`InputError`), never scored as if it were a poor run: a
run none of whose scans matches a scan of the session by stamp (a run of another session), change
codes the contract does not define, and ``p_removed`` outside [0, 1].
"""

from __future__ import annotations

import csv
import json
import math
import os
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from chamelion_cli.errors import InputError
from chamelion_cli.score.metrics import MapCounts, ScanCounts, map_counts, scan_counts
from chamelion_cli.types import Label

__all__ = ["RunScore", "score_run", "score_runs", "transfer_labels"]

# Points kept per frame for the bird's-eye scan picture: enough to see the pattern, bounded memory.
_BEV_CHANGE_PER_FRAME = 4000
_BEV_STATIC_PER_FRAME = 600


@dataclass
class RunScore:
    """The scores of one run; :meth:`to_dict` is score.json."""

    run_dir: Path
    method: str
    scan: ScanCounts
    map: MapCounts
    frames: list[dict[str, Any]]
    missing_frames: int
    extra_frames: int
    timings: dict[str, Any]
    map_gt: str = ""
    # bird's-eye material (map frame): not serialized
    map_xy: np.ndarray | None = field(default=None, repr=False)
    map_outcome: np.ndarray | None = field(default=None, repr=False)
    scan_xy: np.ndarray | None = field(default=None, repr=False)
    scan_outcome: np.ndarray | None = field(default=None, repr=False)

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready dict (NaN written as null)."""
        return _nan_to_none(
            {
                "run": str(self.run_dir),
                "method": self.method,
                "scan": self.scan.to_dict(),
                "map": self.map.to_dict(),
                "map_ground_truth": self.map_gt,
                "missing_frames": self.missing_frames,
                "extra_frames": self.extra_frames,
                "timings": self.timings,
                "frames": self.frames,
            }
        )

    def headline(self) -> dict[str, float]:
        """The comparison-table numbers."""
        return {
            "iou_pc": self.scan.iou,
            "precision_pc": self.scan.precision,
            "recall_pc": self.scan.recall,
            "pr": self.map.pr,
            "rr": self.map.rr,
            "f1": self.map.f1,
            "scans_per_second": float(self.timings.get("scans_per_second", float("nan"))),
        }


def _nan_to_none(obj: Any) -> Any:
    if isinstance(obj, float):
        return None if math.isnan(obj) else obj
    if isinstance(obj, dict):
        return {k: _nan_to_none(v) for k, v in obj.items()}
    if isinstance(obj, list):
        return [_nan_to_none(v) for v in obj]
    return obj


def _run_info(run: Path) -> dict[str, Any]:
    info_path = run / "run.json"
    if info_path.is_file():
        try:
            return json.loads(info_path.read_text())
        except (OSError, json.JSONDecodeError):
            return {}
    return {}


def _timings(run: Path, info: dict[str, Any]) -> dict[str, Any]:
    """scans/s and mean ms per stage, from run.json or frames.csv when present (optional for other tools)."""
    out: dict[str, Any] = {}
    summary = info.get("summary") or {}
    if "scans_per_second" in summary:
        out["scans_per_second"] = summary["scans_per_second"]
    frames = run / "frames.csv"
    if frames.is_file():
        with frames.open() as fh:
            rows = list(csv.DictReader(fh))
        if rows:
            for key in rows[0]:
                if key.startswith("t_"):
                    vals = [float(r[key]) for r in rows if r.get(key)]
                    out[f"ms_{key[2:]}"] = 1000.0 * float(np.mean(vals)) if vals else float("nan")
    return out


_UNLABELLED = 65535
# The change codes a run may write (docs/data-contract.md): scans 0 static, 1 new, 251 on a moving
# thing, 255 not judged; maps 0 kept, 2 removed, 255 not judged.
SCAN_CHANGE_CODES = (int(Label.STATIC), int(Label.POSITIVE), int(Label.HIGH_DYNAMIC), int(Label.UNKNOWN))
MAP_CHANGE_CODES = (int(Label.STATIC), int(Label.NEGATIVE), int(Label.UNKNOWN))


def _check_codes(change: np.ndarray, allowed: tuple[int, ...], where: str) -> None:
    """:class:`InputError` naming the first few codes of ``change`` outside ``allowed``."""
    codes = np.unique(change)
    bad = codes[~np.isin(codes, allowed)]
    if len(bad):
        shown = ", ".join(str(int(c)) for c in bad[:5]) + (", ..." if len(bad) > 5 else "")
        n = int(np.count_nonzero(~np.isin(change, allowed)))
        raise InputError(
            f"{where}: {n:,} points have a change code outside the data contract ({shown}; "
            f"allowed: {', '.join(map(str, allowed))})"
        )


def _check_probability(values: np.ndarray, where: str) -> None:
    """:class:`InputError` unless every value is a probability (finite, within [0, 1])."""
    v = np.asarray(values, dtype=np.float64).reshape(-1)
    bad = ~((v >= 0.0) & (v <= 1.0))  # NaN fails both comparisons
    if bad.any():
        raise InputError(
            f"{where}: {int(bad.sum()):,} values outside [0, 1] (first: {v[bad][0]:g}); it is a probability"
        )


def transfer_labels(
    src_points: np.ndarray, src_labels: np.ndarray, dst_points: np.ndarray, radius: float
) -> np.ndarray:
    """Label of the nearest source point within ``radius`` for each destination point (65535: none).

    Both clouds are moved into one local frame first, the source's
    (:func:`~chamelion_cli.geometry.local_frame.choose_origin`, subtracted in float64): the search
    runs in float32, which spaces georeferenced coordinates (10^6 m) half a metre apart, more than
    any ``radius``; a local cloud keeps the origin 0 and its float32 numbers. Points that are not
    finite or lie farther than :data:`~chamelion_cli.geometry.local_frame.MAX_EXTENT` from the
    origin take no part: such a destination point stays unlabelled.
    """
    from chamelion_cli.geometry.local_frame import choose_origin, within_extent
    from chamelion_cli.geometry.neighbors import NearestNeighbors

    src = np.asarray(src_points).reshape(-1, 3)
    dst = np.asarray(dst_points).reshape(-1, 3)
    origin = choose_origin(src)
    keep_src, keep_dst = within_extent(src, origin), within_extent(dst, origin)
    nn = NearestNeighbors(_local(src[keep_src], origin))
    dist, idx = nn.query(_local(dst[keep_dst], origin), k=1, max_distance=radius)
    lab = np.asarray(src_labels).reshape(-1)[keep_src]
    hit = np.isfinite(dist) & (idx < len(lab))
    out = np.full(len(dst), _UNLABELLED, dtype=np.int64)
    out[np.flatnonzero(keep_dst)[hit]] = lab[idx[hit]]
    return out


def _local(points: np.ndarray, origin: np.ndarray) -> np.ndarray:
    """``points - origin`` as float32, the subtraction in float64 (unchanged where ``origin`` is 0)."""
    return (np.asarray(points, dtype=np.float64) - origin).astype(np.float32)


def _sample(rng: np.random.Generator, idx: np.ndarray, n: int) -> np.ndarray:
    return idx if idx.size <= n else rng.choice(idx, n, replace=False)


def score_run(
    run_dir: str | os.PathLike[str],
    session: str | os.PathLike[str],
    prior_map: str | os.PathLike[str],
    *,
    topic: str | None = None,
    poses: str | os.PathLike[str] | None = None,
    pose_topic: str | None = None,
    map_frame: str = "map",
    run_topic: str | None = None,
    keep_bev: bool = True,
    label_radius: float = 0.2,
) -> RunScore:
    """Score one run directory against the ground truth of ``session`` and ``prior_map``."""
    from chamelion_cli.io.pcd import read_pcd
    from chamelion_cli.io.runbag import read_run_scans
    from chamelion_cli.io.session import open_session

    run = Path(run_dir)
    info = _run_info(run)
    method = str(info.get("method") or run.name)

    # --- map side
    labels_path = run / "map_labels.pcd"
    if not labels_path.is_file():
        raise InputError(f"{run}: no map_labels.pcd (the data contract's per-prior-point prediction)")
    # float64: a georeferenced map's coordinates exact, for the comparison and the label transfer
    prior = read_pcd(prior_map, frame_id=map_frame, points_dtype=np.float64)
    if "label" not in prior.fields:
        raise InputError(f"{prior_map}: the prior map has no `label` field (ground truth) to score against")
    pred_map = read_pcd(labels_path, frame_id=map_frame, points_dtype=np.float64)
    if "change" not in pred_map.fields:
        raise InputError(f"{labels_path}: no `change` field")
    gt_map = np.asarray(prior.fields["label"]).reshape(-1)
    map_gt_note = f"labels of {prior_map}, point for point"
    same = pred_map.num_points == prior.num_points and np.array_equal(
        np.nan_to_num(pred_map.points), np.nan_to_num(prior.points)
    )
    if not same:
        # The run used another map (e.g. one built by build-map) than the ground-truth map: carry each
        # ground-truth label to the run's map points by nearest neighbour; points with no labelled
        # neighbour within label_radius are unlabelled and left out.
        gt_map = transfer_labels(prior.points, gt_map, pred_map.points, label_radius)
        labelled = int(np.count_nonzero(gt_map != _UNLABELLED))
        map_gt_note = (
            f"labels of {prior_map} carried to the run's {pred_map.num_points:,} map points "
            f"by nearest neighbour within {label_radius} m ({labelled:,} labelled)"
        )
    pm = np.asarray(pred_map.fields["change"]).reshape(-1)
    _check_codes(pm, MAP_CHANGE_CODES, f"{labels_path}: `change`")
    if "p_removed" in pred_map.fields:
        _check_probability(pred_map.fields["p_removed"], f"{labels_path}: `p_removed`")
    mcounts = map_counts(gt_map, pm)
    map_xy = map_outcome = None
    if keep_bev:
        map_xy = pred_map.points[:, :2].copy()
        map_outcome = _map_outcome(gt_map, pm)

    # --- scan side: stream both, match by stamp
    gt_session = open_session(session, topic=topic, poses=poses, pose_topic=pose_topic, map_frame=map_frame)
    run_stamps: list[int] = []  # of every prediction read: what the run covers, for a refusal

    def recorded(items: Iterator[tuple[int, int, np.ndarray]]) -> Iterator[tuple[int, int, np.ndarray]]:
        for item in items:
            run_stamps.append(item[1])
            yield item

    preds = recorded(read_run_scans(run, map_frame=map_frame, topic=run_topic))
    pending = next(preds, None)
    total = ScanCounts()
    frames: list[dict[str, Any]] = []
    missing = extra = 0
    rng = np.random.default_rng(0)
    bev_xy: list[np.ndarray] = []
    bev_out: list[np.ndarray] = []
    try:
        for gt_scan in gt_session:
            label = gt_scan.fields.get("label")
            if label is None:
                raise InputError(
                    f"{session}: scan {gt_scan.index} has no `label` field (ground truth) to score"
                )
            label = np.asarray(label).reshape(-1)
            # predictions for scans the session no longer has (other stamps) are skipped over
            while pending is not None and pending[1] < gt_scan.stamp_ns:
                extra += 1
                pending = next(preds, None)
            if pending is not None and pending[1] == gt_scan.stamp_ns:
                pred = pending[2]
                _check_codes(pred, SCAN_CHANGE_CODES, f"{run}: the prediction for scan {gt_scan.index}")
                if pred.size != label.size:
                    raise InputError(
                        f"{run}: the prediction for scan {gt_scan.index} has {pred.size} points, the input "
                        f"{label.size}: annotated scans must hold exactly the input points in input order"
                    )
                pending = next(preds, None)
                is_missing = False
            else:
                pred = np.zeros(label.size, dtype=np.uint8)
                missing += 1
                is_missing = True
            c = scan_counts(label, pred)
            total = total + c
            frames.append(
                {
                    "index": gt_scan.index,
                    "stamp_ns": gt_scan.stamp_ns,
                    "iou": c.iou,
                    "tc": c.tc,
                    "fc": c.fc,
                    "fs": c.fs,
                    "missing": is_missing,
                }
            )
            if keep_bev and gt_scan.pose is not None:
                xy, out = _scan_bev(gt_scan, label, pred, rng)
                bev_xy.append(xy)
                bev_out.append(out)
        while pending is not None:
            extra += 1
            pending = next(preds, None)
    finally:
        gt_session.close()
    if not frames:
        raise InputError(f"{session}: no scans to score")
    if missing == len(frames):
        raise InputError(_no_match_message(run, session, run_stamps, [int(f["stamp_ns"]) for f in frames]))
    return RunScore(
        run_dir=run,
        method=method,
        scan=total,
        map=mcounts,
        frames=frames,
        missing_frames=missing,
        extra_frames=extra,
        timings=_timings(run, info),
        map_gt=map_gt_note,
        map_xy=map_xy,
        map_outcome=map_outcome,
        scan_xy=np.concatenate(bev_xy) if bev_xy else None,
        scan_outcome=np.concatenate(bev_out) if bev_out else None,
    )


def _no_match_message(run: Path, session: Any, run_stamps: list[int], session_stamps: list[int]) -> str:
    def span(stamps: list[int]) -> str:
        return f"{min(stamps) / 1e9:.3f} .. {max(stamps) / 1e9:.3f} s"

    if not run_stamps:
        return f"{run}: the run holds no annotated scans, nothing to score against {session}"
    return (
        f"{run}: none of its {len(run_stamps):,} annotated scans ({span(run_stamps)}) "
        f"has the stamp of a scan of {session} ({len(session_stamps):,} scans, {span(session_stamps)}): "
        "a run of another session?"
    )


# outcome codes for the pictures
MAP_OUTCOMES = {0: "kept static", 1: "true removal", 2: "false removal", 3: "missed removal", 4: "unlabelled"}
SCAN_OUTCOMES = {0: "static", 1: "true change", 2: "false change", 3: "missed change"}


def _map_outcome(gt: np.ndarray, pred: np.ndarray) -> np.ndarray:
    g = gt.astype(np.int64)
    removed = pred.astype(np.int64) == Label.NEGATIVE
    out = np.full(g.shape, 4, dtype=np.uint8)
    out[(g == 0) & ~removed] = 0
    out[(g == 2) & removed] = 1
    out[(g == 0) & removed] = 2
    out[(g == 2) & ~removed] = 3
    return out


def _scan_bev(
    scan: Any, label: np.ndarray, pred: np.ndarray, rng: np.random.Generator
) -> tuple[np.ndarray, np.ndarray]:
    g = label.astype(np.int64)
    is_pc = pred.astype(np.int64) == Label.POSITIVE
    valid = np.asarray(scan.valid, dtype=bool)
    codes = np.full(g.shape, -1, dtype=np.int8)
    codes[(g == 0) & ~is_pc] = 0
    codes[(g == 1) & is_pc] = 1
    codes[(g == 0) & is_pc] = 2
    codes[(g == 1) & ~is_pc] = 3
    codes[~valid] = -1
    keep = [_sample(rng, np.flatnonzero(codes == 0), _BEV_STATIC_PER_FRAME)]
    keep.append(_sample(rng, np.flatnonzero(codes > 0), _BEV_CHANGE_PER_FRAME))
    idx = np.concatenate(keep)
    pts = scan.points[idx].astype(np.float64)
    pose = scan.pose
    xy = ((pose[:3, :3] @ pts.T).T + pose[:3, 3])[:, :2].astype(np.float32)
    return xy, codes[idx].astype(np.uint8)


def score_runs(
    run_dirs: list[str | os.PathLike[str]],
    session: str | os.PathLike[str],
    prior_map: str | os.PathLike[str],
    **kwargs: Any,
) -> list[RunScore]:
    """Score several runs of the same inputs (see :func:`score_run` for the keywords)."""
    if not run_dirs:
        raise InputError("no run directories given")
    return [score_run(r, session, prior_map, **kwargs) for r in run_dirs]
