"""The run directory of ``chamelion detect``: bag, frames.csv, map files and run.json.

Layout (the data contract, ``docs/data-contract.md``; the bag's topics in
:mod:`chamelion_cli.io.runbag`)::

    RUN_DIR/
      bag/               annotated scans, the updated map, /tf, the effective configuration
      frames.csv         one row per scan: counts and seconds per stage (:data:`STAGES`)
      map_updated.pcd    the prior map without the points found gone, plus the points inserted
      map_updated.free.npz  its free space (only where the run had the prior's)
      map_labels.pcd     every prior point with change (0 kept, 2 removed) and p_removed
      run.json           method, effective config, inputs, pose source, versions, summary
      poses_aligned.tum  with alignment only: the poses the run used

:class:`RunDirWriter` builds it in a temp directory beside the final name and renames it into
place only when the run ends cleanly (:func:`chamelion_cli.io.atomic.atomic_dir`), so a run that
fails midway leaves nothing under that name.
"""

from __future__ import annotations

import csv
import os
import platform
from collections.abc import Iterable, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from types import TracebackType
from typing import Any, ClassVar

import numpy as np

from chamelion_cli.detect.map_insert import Inserted
from chamelion_cli.io.atomic import AtomicDir, atomic_dir, dir_marker
from chamelion_cli.mapping.free_space import FreeSpace
from chamelion_cli.types import Label, PriorMap, Scan

__all__ = [
    "FRAME_COLUMNS",
    "RUN_MARKER",
    "SOURCE_FIELD",
    "STAGES",
    "RunDirWriter",
    "RunInputs",
    "RunSummary",
    "versions",
]

# map_updated.pcd's field that tells a kept prior point (0) from one this run inserted (1).
SOURCE_FIELD = "source"

# What ``detect --force`` may replace: a previous run directory.
RUN_MARKER = dir_marker("a chamelion detect run", "run.json")

STAGES = ("read", "dynamic", "crop", "detect", "decide", "update", "write")
# frames.csv's columns before the per-stage seconds (t_<stage>) and any alignment columns.
FRAME_COLUMNS = (
    "index",
    "stamp_ns",
    "num_points",
    "num_valid",
    "num_pc",
    "num_pc_unseen",
    "num_map_local",
    "num_map_observed",
)


@dataclass(frozen=True)
class RunInputs:
    """What a run read, as run.json's ``inputs`` records it."""

    session: Path
    map: Path
    free_space: Path | None
    topic: str | None
    poses: str | os.PathLike[str] | None
    pose_topic: str | None
    map_frame: str

    def to_dict(self) -> dict[str, Any]:
        """run.json's ``inputs``: absolute paths."""
        return {
            "session": str(Path(self.session).resolve()),
            "map": str(Path(self.map).resolve()),
            "free_space": None if self.free_space is None else str(self.free_space.resolve()),
            "topic": self.topic,
            "poses": str(self.poses) if self.poses else None,
            "pose_topic": self.pose_topic,
            "map_frame": self.map_frame,
        }


@dataclass
class RunSummary:
    """What a detect run did; ``to_dict`` is what run.json holds under ``summary``."""

    run_dir: Path
    method: str
    num_scans: int
    num_points: int
    num_valid: int
    num_pc: int
    num_pc_unseen: int  # called new outside the mapping session's free space: kept static
    free_space: str | None  # the free-space file used (None: no gate)
    num_map_points: int
    num_map_observed: int
    num_removed: int
    skipped_no_pose: int
    pose_source: str
    seconds: float
    stage_seconds: dict[str, float]
    # What the run moved and skipped; run.json holds these at its top level, beside
    # skipped_no_pose, so that ``summary`` keeps the keys readers already know.
    local_origin: list[float] = field(default_factory=lambda: [0.0, 0.0, 0.0])
    skipped_map_points: dict[str, int] = field(default_factory=dict)  # non_finite, far
    skipped_bad_pose: int = 0  # scans whose pose is not finite or lies far from the map
    skipped_scan_points: dict[str, int] = field(default_factory=dict)  # non_finite, out_of_range

    _TOP_LEVEL: ClassVar[tuple[str, ...]] = (
        "local_origin",
        "skipped_map_points",
        "skipped_bad_pose",
        "skipped_scan_points",
    )

    @property
    def scans_per_second(self) -> float:
        """End-to-end throughput."""
        return self.num_scans / self.seconds if self.seconds > 0 else float("nan")

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready dict (run.json's ``summary``)."""
        d = asdict(self)
        for key in self._TOP_LEVEL:
            del d[key]
        d["run_dir"] = str(self.run_dir)
        d["scans_per_second"] = self.scans_per_second
        return d


def _inserted_field(name: str, prior_values: np.ndarray, inserted: Inserted) -> np.ndarray:
    """The values of the prior map's field ``name`` for the inserted points: the number of scans
    that saw each one for ``observations`` (build-map's meaning), else zeros of the field's type."""
    shape = (len(inserted), *prior_values.shape[1:])
    if name == "observations" and prior_values.ndim == 1:
        return inserted.observations.astype(prior_values.dtype)
    return np.zeros(shape, prior_values.dtype)


def versions() -> dict[str, str]:
    """The versions run.json records."""
    import numpy
    import rosbags
    import scipy

    from chamelion_cli import __version__

    return {
        "chamelion": __version__,
        "python": platform.python_version(),
        "numpy": numpy.__version__,
        "scipy": scipy.__version__,
        "rosbags": getattr(rosbags, "__version__", "?"),
    }


class RunDirWriter:
    """Writes one run directory; a context manager (see the module docstring).

    ``extra_columns``: frames.csv columns after the stage times (the alignment's). Inside the
    block the files are written under :attr:`path` (the temp directory); a clean exit closes the
    bag and renames the directory to ``out``, an error removes it. An existing run is refused
    with OutputExistsError, or replaced with ``force``; anything else at ``out``, or ``out``
    touching one of ``inputs`` (the run's session, map, ...), is refused
    (:func:`chamelion_cli.io.atomic.check_output` with :data:`RUN_MARKER`).
    """

    def __init__(
        self,
        out: Path,
        *,
        force: bool,
        map_frame: str,
        extra_columns: Sequence[str] = (),
        inputs: Iterable[str | os.PathLike[str] | None] = (),
        origin: np.ndarray | None = None,
    ) -> None:
        self.out = Path(out)
        # the run's local origin in the map frame: poses come in local, /tf goes out in the map frame
        self.origin = None if origin is None or not np.any(origin) else np.asarray(origin, dtype=np.float64)
        self.force = force
        self.inputs = list(inputs)
        self.map_frame = map_frame
        self.extra_columns = list(extra_columns)
        self.path = self.out
        self._dir: AtomicDir | None = None
        self._bag: Any = None
        self._csv: Any = None
        self._rows: Any = None

    def __enter__(self) -> RunDirWriter:
        from chamelion_cli.io.runbag import BAG_DIRNAME, RunBagWriter

        self._dir = atomic_dir(self.out, marker=RUN_MARKER, force=self.force, inputs=self.inputs)
        self.path = self._dir.open()
        try:
            self._bag = RunBagWriter(self.path / BAG_DIRNAME, map_frame=self.map_frame).__enter__()
            self._csv = (self.path / "frames.csv").open("w", newline="")
            self._rows = csv.writer(self._csv)
            self._rows.writerow([*FRAME_COLUMNS, *(f"t_{s}" for s in STAGES), *self.extra_columns])
        except BaseException as exc:
            self.__exit__(type(exc), exc, exc.__traceback__)
            raise
        return self

    def __exit__(
        self, exc_type: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None
    ) -> None:
        assert self._dir is not None
        try:
            self._close((exc_type, exc, tb))
        except BaseException as err:
            typed = self._dir.output_error(err)  # closing failed, e.g. the disk filled up: one line
            if typed is not None:
                raise typed from err
            raise
        typed = self._dir.output_error(exc)  # an error of the block, e.g. writing a scan
        if typed is not None:
            raise typed from exc

    def _close(self, exc_info: tuple[Any, Any, Any]) -> None:
        """Close the bag and frames.csv, then put the directory in place (or, after an error, remove it)."""
        assert self._dir is not None
        try:
            if self._csv is not None:
                self._csv.close()
            if self._bag is not None:
                self._bag.__exit__(*exc_info)
        except BaseException:
            self._dir.discard()
            raise
        finally:
            self._csv = self._bag = None
        if exc_info[0] is None:
            self._dir.commit()
        else:
            self._dir.discard()

    def write_scan(
        self, scan: Scan, change: np.ndarray, confidence: np.ndarray, p_change: np.ndarray
    ) -> None:
        """One annotated scan and its pose (local frame: written in the map frame), into the bag."""
        intensity = scan.fields.get("intensity")
        self._bag.write_scan(
            scan.stamp_ns, scan.frame_id, scan.points, change, confidence, p_change, intensity
        )
        pose = scan.pose
        if self.origin is not None and pose is not None:
            pose = np.array(pose, dtype=np.float64)
            pose[:3, 3] += self.origin
        self._bag.write_pose(scan.stamp_ns, scan.frame_id, pose)

    def write_map(self, stamp_ns: int, points: np.ndarray, change: np.ndarray, p_removed: np.ndarray) -> None:
        """The updated map, into the bag."""
        self._bag.write_map(stamp_ns, points, change, p_removed)

    def write_row(self, values: Sequence[Any]) -> None:
        """One row of frames.csv (:data:`FRAME_COLUMNS`, the stage times, the extra columns)."""
        self._rows.writerow(values)

    def set_config(self, config: dict[str, Any]) -> None:
        """The effective configuration, as the bag's metadata."""
        self._bag.set_config(config)

    def write_map_files(
        self,
        prior: PriorMap,
        change: np.ndarray,
        p_removed: np.ndarray,
        inserted: Inserted | None = None,
        free: FreeSpace | None = None,
    ) -> None:
        """map_updated.pcd (the points kept, then the ``inserted`` ones, told apart by ``source``),
        map_labels.pcd (every prior point, labelled) and, with ``free``, map_updated.free.npz (the
        updated map's free space, naming map_updated.pcd's bytes), in the prior's frame; float64
        coordinates where ``prior``'s points are float64 (a georeferenced map's), else float32."""
        from chamelion_cli.io.pcd import write_pcd
        from chamelion_cli.mapping.free_space import free_space_path, map_sha256, write_free_space

        xyz = np.float64 if prior.points.dtype == np.float64 else np.float32
        keep = change != Label.NEGATIVE
        # ``source`` says where a point comes from in this run: a prior map that is itself an
        # updated map brings its own, which this run's replaces
        kept_fields = {k: v[keep] for k, v in prior.fields.items() if k not in ("label", SOURCE_FIELD)}
        points = prior.points[keep]
        grown = inserted if inserted is not None else Inserted(np.zeros((0, 3)), np.zeros(0, np.uint32))
        fields = {
            name: np.concatenate([values, _inserted_field(name, values, grown)])
            for name, values in kept_fields.items()
        }
        fields[SOURCE_FIELD] = np.r_[np.zeros(len(points), np.uint8), np.ones(len(grown), np.uint8)]
        updated = self.path / "map_updated.pcd"
        write_pcd(updated, np.concatenate([points, grown.points.astype(points.dtype)]), fields, xyz_dtype=xyz)
        if free is not None:  # the map first, then the free space that names its bytes
            write_free_space(free_space_path(updated), free, map_sha256(updated))
        labels = {"change": change, "p_removed": p_removed}
        write_pcd(self.path / "map_labels.pcd", prior.points, labels, xyz_dtype=xyz)

    def write_run_json(self, info: dict[str, Any]) -> None:
        """run.json."""
        import json

        (self.path / "run.json").write_text(json.dumps(info, indent=2, default=str) + "\n")
