"""Writing alignment results: TUM poses and the per-scan report (CSV), both atomically."""

from __future__ import annotations

import csv
import io
import os

import numpy as np

from chamelion_cli.geometry.transforms import quat_from_matrix
from chamelion_cli.io.atomic import atomic_write_text

__all__ = ["REPORT_COLUMNS", "atomic_write_text", "tum_text", "write_report", "write_tum"]

REPORT_COLUMNS = [
    "index",
    "stamp_ns",
    "fitness",
    "rmse_m",
    "correction_m",
    "correction_deg",
    "fallback",
    "reason",
    "seconds",
    "refined",
]


def tum_text(stamps_ns: np.ndarray, poses: np.ndarray) -> str:
    """TUM lines ``stamp x y z qx qy qz qw`` (stamp in seconds, 9 decimals: exact nanoseconds)."""
    lines = ["# timestamp tx ty tz qx qy qz qw"]
    for stamp, pose in zip(np.asarray(stamps_ns, dtype=np.int64), poses, strict=True):
        q = quat_from_matrix(pose)
        sec, nsec = divmod(int(stamp), 1_000_000_000)
        t = pose[:3, 3]
        lines.append(
            f"{sec}.{nsec:09d} {t[0]:.6f} {t[1]:.6f} {t[2]:.6f} {q[0]:.9f} {q[1]:.9f} {q[2]:.9f} {q[3]:.9f}"
        )
    return "\n".join(lines) + "\n"


def write_tum(path: str | os.PathLike[str], stamps_ns: np.ndarray, poses: np.ndarray) -> None:
    """Write poses (N, 4, 4) with their stamps as a TUM file, atomically."""
    atomic_write_text(path, tum_text(stamps_ns, poses))


def write_report(path: str | os.PathLike[str], result) -> None:  # result: AlignmentResult
    """Per-scan fitness, RMSE, correction, fallback and whether ICP ran to convergence (``refined``;
    0: carried along the odometry, one Gauss-Newton step) of an alignment as CSV, atomically."""
    buf = io.StringIO()
    writer = csv.writer(buf, lineterminator="\n")
    writer.writerow(REPORT_COLUMNS)
    for k in range(len(result)):
        writer.writerow(
            [
                int(result.indices[k]),
                int(result.stamps_ns[k]),
                f"{result.fitness[k]:.4f}",
                f"{result.rmse[k]:.4f}",
                f"{result.corrections[k, 0]:.4f}",
                f"{result.corrections[k, 1]:.4f}",
                int(result.fallback_mask[k]),
                result.reasons[k],
                f"{result.seconds_per_scan[k]:.4f}",
                int(result.refined_mask[k]) if len(result.refined_mask) else 1,
            ]
        )
    atomic_write_text(path, buf.getvalue())
