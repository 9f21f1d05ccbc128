"""Alignment inside ``chamelion detect``: decide whether the session needs it, then feed aligned poses.

``detect`` calls :func:`plan_alignment` once before its loop. It returns an :class:`AlignmentPlan`:
what was decided and why, the fit of the first scans at the session's poses
(:func:`chamelion_cli.align.fit.pose_fit`), and, when aligning, a :class:`DetectAlignment` whose
:meth:`~DetectAlignment.wrap` turns the session's scan stream into the same stream with poses
aligned to the prior map (streaming: only the first few scans are held, for the initial
alignment). The modes:

- ``forced`` (``--align``, or ``--initial-pose``): always aligned;
- ``off`` (``--no-align``): the session's poses are used as they are, unchecked;
- ``auto`` (the default): aligned when the session has no poses, or when its first scans do not
  fit the map at its poses (:func:`chamelion_cli.align.fit.judge_fit`: another day's odometry
  frame, a small offset of a few centimetres or tenths of a degree); else the poses are used.
"""

from __future__ import annotations

import itertools
from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass
from typing import Any, Literal

import numpy as np

from chamelion_cli.align.cloud import MapIndex
from chamelion_cli.align.fit import MIN_FIT_POINTS, PoseFit, fit_points, judge_fit, pose_fit
from chamelion_cli.align.pipeline import AlignConfig, ScanAlignment, SessionAligner
from chamelion_cli.types import PriorMap, Scan

__all__ = ["ALIGN_COLUMNS", "AlignmentPlan", "DetectAlignment", "plan_alignment"]

ALIGN_COLUMNS = [
    "align_fitness",
    "align_rmse_m",
    "align_correction_m",
    "align_correction_deg",
    "align_fallback",
    "align_refined",
]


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
        self._fit_clouds: list[tuple[np.ndarray, np.ndarray]] = []  # the first scans, for fit_after
        self._rows: dict[int, ScanAlignment] = {}
        self.stamps_ns: list[int] = []
        self.poses: list[np.ndarray] = []
        self.fallbacks = 0
        self.refined = 0
        self.fitness: list[float] = []
        self.corrections: list[tuple[float, float]] = []

    def wrap(self, scans: Iterable[Scan]) -> Iterator[Scan]:
        """The scans of ``scans`` with ``pose`` replaced by the aligned pose (sensor -> map)."""
        for scan, row in self.aligner.align_scans(scans):
            scan.pose = row.pose
            self._rows[scan.index] = row
            if len(self._fit_clouds) < self.aligner.config.fit_scans:
                self._fit_clouds.append((fit_points(scan, self.aligner.config), row.pose))
            self.stamps_ns.append(int(scan.stamp_ns))
            self.poses.append(row.pose)
            self.fallbacks += int(row.fallback)
            self.refined += int(row.refined)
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
            str(int(row.refined)),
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
            "refined": self.refined,
            "median_fitness": round(float(np.median(self.fitness)), 4) if self.fitness else None,
            "max_correction_m": round(float(corr[:, 0].max()), 4) if len(corr) else None,
            "max_correction_deg": round(float(corr[:, 1].max()), 4) if len(corr) else None,
        }

    def fit_after(self) -> PoseFit | None:
        """The fit of the first scans at their aligned poses (None before any scan was aligned)."""
        return pose_fit(self._fit_clouds, self.aligner.index, self.aligner.config)

    def write_poses(self, path, origin: np.ndarray | None = None) -> None:
        """The aligned poses as a TUM file (atomic); ``origin``: where the frame the scans were
        aligned in lies in the map frame (the poses are written in the map frame)."""
        from chamelion_cli.align.output import write_tum

        poses = np.array(self.poses, dtype=np.float64).reshape(-1, 4, 4)
        if origin is not None and np.any(origin):
            poses[:, :3, 3] += np.asarray(origin, dtype=np.float64)
        write_tum(path, np.array(self.stamps_ns, dtype=np.int64), poses)


Mode = Literal["auto", "forced", "off"]


@dataclass
class AlignmentPlan:
    """What ``detect`` does about alignment: ``mode``, why (``reason``), the fit of the first scans
    at the session's poses (``fit_before``; None when not measured) and the aligner (None: the
    session's poses are used)."""

    mode: Mode
    reason: str
    fit_before: PoseFit | None
    aligner: DetectAlignment | None

    def record(self) -> dict[str, Any]:
        """run.json's ``alignment`` block (docs/data-contract.md)."""
        fit_after = self.aligner.fit_after() if self.aligner is not None else None
        out: dict[str, Any] = {
            "mode": self.mode,
            "done": self.aligner is not None,
            "reason": self.reason,
            "fit_before": None if self.fit_before is None else self.fit_before.to_dict(),
            "fit_after": None if fit_after is None else fit_after.to_dict(),
        }
        if self.aligner is not None:
            out |= {k: v for k, v in self.aligner.summary().items() if k != "reason"}
        return out


def first_fit(scans: Iterable[Scan], index: MapIndex, config: AlignConfig) -> PoseFit | None:
    """The fit of the first ``config.fit_scans`` scans of ``scans`` at their own poses (those without
    a pose are left out; None when none has one)."""
    clouds = [
        (fit_points(scan, config), np.asarray(scan.pose, dtype=np.float64))
        for scan in itertools.islice(scans, config.fit_scans)
        if scan.pose is not None
    ]
    return pose_fit(clouds, index, config)


def plan_alignment(
    session: Any,
    prior: PriorMap,
    align: bool | None = None,
    initial_pose: np.ndarray | str | None = None,
    notice: Callable[[str], None] | None = None,
    config: AlignConfig | None = None,
) -> AlignmentPlan:
    """Decide whether ``session`` is aligned to ``prior`` (see the module docstring for the modes).

    ``align``: True forces it (as does ``initial_pose``), False turns it off, None is auto.
    ``notice`` is told when and why it aligns. ``session`` must be re-iterable (a
    :class:`~chamelion_cli.io.session.Session` is): the check reads its first scans, and detect
    then iterates it from the start.
    """
    from chamelion_cli.align.pipeline import parse_initial_pose

    cfg = config or AlignConfig()
    seed = parse_initial_pose(initial_pose) if isinstance(initial_pose, str) else initial_pose
    if align is False:
        return AlignmentPlan("off", "--no-align: the session's poses are used as they are", None, None)
    has_poses = str(getattr(session, "pose_source", "none") or "none") != "none"
    index = MapIndex(prior.points, voxel=cfg.map_voxel)  # built once: the aligner reuses it
    fit = first_fit(iter(session), index, cfg) if has_poses else None
    mode: Mode = "forced" if align or seed is not None else "auto"
    if mode == "forced":
        reason = "asked for (--align)" if align else "asked for (--initial-pose)"
    elif not has_poses:
        reason = "the session has no poses"
    elif fit is None:
        reason = f"none of the first {cfg.fit_scans} scans has a pose"
    else:
        why = judge_fit(fit, cfg)
        if why is None:
            if fit.points < MIN_FIT_POINTS:
                reason = f"the first {fit.scans} scans hold too few points ({fit.points}) to check the fit"
            else:
                reason = (
                    f"the session's poses fit the map ({fit.correction_m:.3f} m / {fit.correction_deg:.2f}° "
                    f"at the first {fit.scans} scans, tolerated: {cfg.fit_max_m:g} m / {cfg.fit_max_deg:g}°)"
                )
            return AlignmentPlan("auto", reason, fit, None)
        reason = why
    if notice is not None:
        notice(f"aligning the session to the prior map: {reason}")
    return AlignmentPlan(mode, reason, fit, DetectAlignment(index, reason, initial_pose=seed, config=cfg))
