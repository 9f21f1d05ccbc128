"""Plain dataset folders: KITTI-style ``*.bin`` (float32 x, y, z, intensity) or ``*.pcd`` scans.

Scans are taken in natural name order (``2.bin`` before ``10.bin``). Stamps come from, in order:
a KITTI ``times.txt`` (one time in seconds per scan), file names that are stamps (integer
nanoseconds with 16+ digits such as ``315966265259836000.pcd``, or decimal seconds such as
``1700000000.100000.bin``), else they are synthetic (scan index x 100 ms) and
:attr:`ScanFolder.synthetic_stamps` is True. A poses file is ``--poses`` or a ``poses.txt`` /
``poses.tum`` inside the folder.
"""

from __future__ import annotations

import re
from collections.abc import Iterator
from pathlib import Path

import numpy as np

from chamelion_cli.errors import InputError

__all__ = ["ScanFolder", "read_bin_scan"]

_STAMP_NS = re.compile(r"^\d{16,20}$")
_STAMP_S = re.compile(r"^\d{1,11}\.\d{1,9}$")
POSE_FILE_NAMES = ("poses.txt", "poses.tum")


def _natural_key(p: Path) -> list[object]:
    return [int(t) if t.isdigit() else t for t in re.split(r"(\d+)", p.name)]


def read_bin_scan(path: Path) -> tuple[np.ndarray, dict[str, np.ndarray]]:
    """A KITTI Velodyne ``.bin``: float32 rows of x, y, z, intensity -> points and ``intensity``."""
    try:
        raw = np.fromfile(path, dtype="<f4")
    except OSError as exc:
        raise InputError(f"{path}: cannot read ({exc.strerror})") from None
    if raw.size % 4:
        raise InputError(
            f"{path}: size {raw.size * 4} bytes is not a whole number of KITTI points (16 bytes each)"
        )
    rows = raw.reshape(-1, 4)
    return np.ascontiguousarray(rows[:, :3]), {"intensity": np.ascontiguousarray(rows[:, 3])}


def _seconds_to_ns(text: str) -> int:
    whole, _, frac = text.strip().partition(".")
    return int(whole) * 1_000_000_000 + int((frac + "000000000")[:9])


class ScanFolder:
    """The scans of a folder, listed at construction and read one at a time."""

    def __init__(self, path: Path):
        self.path = Path(path)
        bins = sorted(self.path.glob("*.bin"), key=_natural_key)
        pcds = sorted(self.path.glob("*.pcd"), key=_natural_key)
        if bins and pcds:
            raise InputError(f"{self.path}: holds both *.bin and *.pcd scans; keep one kind per folder")
        self.files: list[Path] = bins or pcds
        if not self.files:
            raise InputError(f"{self.path}: no *.bin or *.pcd scans")
        self.format = "KITTI .bin" if bins else "PCD"
        self.stamps_ns, self.stamp_origin = self._stamps()
        self.synthetic_stamps = self.stamp_origin == "synthetic"

    def _stamps(self) -> tuple[np.ndarray, str]:
        n = len(self.files)
        times = self.path / "times.txt"
        if times.is_file():
            lines = [
                s
                for s in (ln.strip() for ln in times.read_text().splitlines())
                if s and not s.startswith("#")
            ]
            if len(lines) < n:
                raise InputError(f"{times}: {len(lines)} times for {n} scans")
            try:
                return np.array([round(float(s) * 1e9) for s in lines[:n]], dtype=np.int64), "times.txt"
            except ValueError:
                raise InputError(f"{times}: times must be numbers in seconds") from None
        stems = [f.stem for f in self.files]
        if all(_STAMP_NS.match(s) for s in stems):
            return np.array([int(s) for s in stems], dtype=np.int64), "file names (ns)"
        if all(_STAMP_S.match(s) for s in stems):
            return np.array([_seconds_to_ns(s) for s in stems], dtype=np.int64), "file names (s)"
        return np.arange(n, dtype=np.int64) * 100_000_000, "synthetic"

    def pose_file(self) -> Path | None:
        """The poses file inside the folder, if there is one."""
        for name in POSE_FILE_NAMES:
            if (self.path / name).is_file():
                return self.path / name
        return None

    def __len__(self) -> int:
        return len(self.files)

    def read(self, index: int) -> tuple[np.ndarray, dict[str, np.ndarray]]:
        """Points (N, 3) float32 and fields of scan ``index``."""
        f = self.files[index]
        if f.suffix == ".bin":
            return read_bin_scan(f)
        from chamelion_cli.io.pcd import read_pcd

        m = read_pcd(f)
        return m.points, m.fields

    def __iter__(self) -> Iterator[tuple[int, int, Path]]:
        for i, f in enumerate(self.files):
            yield i, int(self.stamps_ns[i]), f
