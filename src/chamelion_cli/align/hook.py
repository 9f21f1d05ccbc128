"""Alignment inside ``chamelion detect``: decide whether the session needs it, then feed aligned poses.

``detect`` calls :func:`plan_alignment` once before its loop. It returns None when the session's
poses can be used as they are, else a :class:`DetectAlignment` whose :meth:`~DetectAlignment.wrap`
turns the session's scan stream into the same stream with poses aligned to the prior map
(streaming: only the first few scans are held, for the initial alignment). Alignment is used

- when asked for (``--align``),
- unless ``--no-align``: when the session has no poses, or when its poses are clearly not in the
  map frame (few of the first scans' points land on the map at the given poses: another day's
  odometry frame, a different origin).
"""

from __future__ import annotations

import itertools
from collections.abc import Callable, Iterable, Iterator
from typing import Any

import numpy as np

from chamelion_cli.align.cloud import MapIndex, range_filter, subsample
from chamelion_cli.align.pipeline import AlignConfig, ScanAlignment, SessionAligner
from chamelion_cli.types import PriorMap, Scan

__all__ = ["ALIGN_COLUMNS", "DetectAlignment", "plan_alignment", "quick_overlap"]

ALIGN_COLUMNS = [
    "align_fitness",
    "align_rmse_m",
    "align_correction_m",
    "align_correction_deg",
    "align_fallback",
]


def quick_overlap(
    scans: Iterable[Scan], prior_points: np.ndarray, max_scans: int = 5, distance: float = 0.5
) -> float | None:
    """Fraction of the first scans' points within ``distance`` of the map at their own poses.

    None when one of them has no pose. Cheap (one k-d tree over the map, a few thousand queries):
    it is run on every ``detect`` to catch poses that are not in the map frame at all.
    """
    from chamelion_cli.geometry.neighbors import NearestNeighbors

    parts = []
    for scan in itertools.islice(scans, max_scans):
        if scan.pose is None:
            return None
        pts = subsample(range_filter(scan.points, scan.valid, 0.5, 80.0), 0.5)
        parts.append(pts @ scan.pose[:3, :3].T + scan.pose[:3, 3])
    if not parts:
        return None
    pts = np.concatenate(parts)
    if len(pts) == 0:
        return 0.0
    dist, _ = NearestNeighbors(prior_points).query(pts, k=1, max_distance=distance)
    return float(np.mean(np.isfinite(dist)))


class DetectAlignment:
    """Aligns the scans streamed through :meth:`wrap` and keeps per-scan diagnostics for frames.csv."""

    def __init__(
        self,
        prior_map: PriorMap | MapIndex,
        reason: str,
        initial_pose: np.ndarray | None = None,
        config: AlignConfig | None = None,
    ) -> None:
        self.reason = reason
        self.aligner = SessionAligner(prior_map, initial_pose, config)
        self._rows: dict[int, ScanAlignment] = {}
        self.stamps_ns: list[int] = []
        self.poses: list[np.ndarray] = []
        self.fallbacks = 0
        self.fitness: list[float] = []
        self.corrections: list[tuple[float, float]] = []

    def wrap(self, scans: Iterable[Scan]) -> Iterator[Scan]:
        """The scans of ``scans`` with ``pose`` replaced by the aligned pose (sensor -> map)."""
        for scan, row in self.aligner.align_scans(scans):
            scan.pose = row.pose
            self._rows[scan.index] = row
            self.stamps_ns.append(int(scan.stamp_ns))
            self.poses.append(row.pose)
            self.fallbacks += int(row.fallback)
            self.fitness.append(row.fitness)
            self.corrections.append((row.correction_m, row.correction_deg))
            yield scan

    def columns(self, index: int) -> list[str]:
        """The :data:`ALIGN_COLUMNS` values of scan ``index`` (each scan's row is handed out once)."""
        row = self._rows.pop(index, None)
        if row is None:
            return [""] * len(ALIGN_COLUMNS)
        return [
            f"{row.fitness:.4f}",
            f"{row.rmse:.4f}",
            f"{row.correction_m:.4f}",
            f"{row.correction_deg:.4f}",
            str(int(row.fallback)),
        ]

    @property
    def pose_source(self) -> str:
        """How the poses were obtained, for the run summary."""
        init = self.aligner.initial
        how = f", initial alignment: {init.method}" if init is not None else ""
        return f"aligned to the prior map (odometry: {self.aligner.odometry_name or 'pending'}{how})"

    def summary(self) -> dict[str, Any]:
        """Diagnostics for run.json."""
        init = self.aligner.initial
        corr = np.array(self.corrections) if self.corrections else np.zeros((0, 2))
        return {
            "reason": self.reason,
            "odometry": self.aligner.odometry_name,
            "initial_method": init.method if init else None,
            "initial_fitness": round(init.fitness, 4) if init else None,
            "initial_seconds": round(init.seconds, 3) if init else None,
            "scans": len(self.poses),
            "fallbacks": self.fallbacks,
            "median_fitness": round(float(np.median(self.fitness)), 4) if self.fitness else None,
            "max_correction_m": round(float(corr[:, 0].max()), 4) if len(corr) else None,
            "max_correction_deg": round(float(corr[:, 1].max()), 4) if len(corr) else None,
        }

    def write_poses(self, path, origin: np.ndarray | None = None) -> None:
        """The aligned poses as a TUM file (atomic); ``origin``: where the frame the scans were
        aligned in lies in the map frame (the poses are written in the map frame)."""
        from chamelion_cli.align.output import write_tum

        poses = np.array(self.poses, dtype=np.float64).reshape(-1, 4, 4)
        if origin is not None and np.any(origin):
            poses[:, :3, 3] += np.asarray(origin, dtype=np.float64)
        write_tum(path, np.array(self.stamps_ns, dtype=np.int64), poses)


def plan_alignment(
    session: Any,
    prior: PriorMap,
    align: bool | None = None,
    initial_pose: np.ndarray | str | None = None,
    notice: Callable[[str], None] | None = None,
    min_overlap: float = 0.3,
    config: AlignConfig | None = None,
    hint_overlap: float = 0.8,
) -> DetectAlignment | None:
    """A :class:`DetectAlignment` when the session must be aligned to the map, else None.

    ``align``: True always aligns, False never, None (auto) aligns when the session has no poses
    or fewer than ``min_overlap`` of the first scans' points land on the map (and only suggests
    ``--align`` below ``hint_overlap``). ``session`` must be re-iterable (a
    :class:`~chamelion_cli.io.session.Session` is): the check reads its first scans, and detect
    then iterates it from the start.
    """
    from chamelion_cli.align.pipeline import parse_initial_pose

    seed = parse_initial_pose(initial_pose) if isinstance(initial_pose, str) else initial_pose
    if align is False:
        return None
    if align or seed is not None:
        reason = "asked for (--align)"
    elif str(getattr(session, "pose_source", "none") or "none") == "none":
        reason = "the session has no poses"
    else:
        frac = quick_overlap(iter(session), prior.points)
        if frac is not None and frac >= min_overlap:
            # Measured: true poses put ~97 % of the first scans' points on the map (simulated
            # site and office); a ~0.5 m / 5 degree offset 40-70 %. Say so, but do not second-guess.
            if frac < hint_overlap and notice is not None:
                notice(
                    f"only {frac:.0%} of the first scans' points land on the map at the session's poses; "
                    "if the poses are not exactly in the map frame, rerun with --align"
                )
            return None
        share = "no" if frac is None else f"only {frac:.0%} of the"
        reason = f"{share} first scans' points land on the map at the session's poses (not in the map frame?)"
    if notice is not None:
        notice(f"aligning the session to the prior map: {reason}")
    return DetectAlignment(prior, reason, initial_pose=seed, config=config)
