"""Score a chain of sessions (``chamelion score SITE/ --truth SCENARIO/``) against a simulated scenario.

SITE is ``chamelion track``'s output: ``site.json`` lists the sessions, ``session_K/`` is the detect
run of session K against ``map_{K-1}.pcd``, ``map_K.pcd`` the map after session K. SCENARIO is
``simulate --sessions N``'s: ``session_K/`` (labels relative to the world of session K - 1),
``world_K.pcd`` (the true static world of session K). Per session K >= 2 this gives the existing
scores of the run (:func:`~chamelion_cli.score.compare.score_run` against session K's labels and
``world_{K-1}.pcd``), the high-dynamic counts (251 in the run against 251 in the truth), and per
session K >= 1 the accuracy of ``map_K.pcd`` against ``world_K.pcd``.
"""

from __future__ import annotations

import json
import math
import os
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from chamelion_cli.errors import InputError
from chamelion_cli.score.compare import RunScore, _nan_to_none, score_run
from chamelion_cli.types import Label

__all__ = [
    "ChainScore",
    "HighDynamicCounts",
    "MapAccuracy",
    "map_tolerance",
    "score_chain",
    "write_chain_report",
]

# How far a map point may lie from the true world's points and still be on its surface: the true
# world is one centroid per voxel, so a point on a sampled surface is within half a voxel diagonal
# of a sample; a session may be placed up to 5 cm off (issue 22's alignment target).
POSE_TOLERANCE_M = 0.05


def map_tolerance(voxel: float) -> float:
    """The map-accuracy tolerance (m) for a true world voxelized at ``voxel``."""
    return voxel * math.sqrt(3.0) / 2.0 + POSE_TOLERANCE_M


def _ratio(num: int, den: int) -> float:
    return float(num) / float(den) if den else float("nan")


@dataclass
class HighDynamicCounts:
    """Points flagged high-dynamic (251) by a run against the truth's 251, over every session point."""

    tp: int = 0  # truth 251, run 251
    fp: int = 0  # truth not 251, run 251
    fn: int = 0  # truth 251, run not 251
    static: int = 0  # truth 0 (static) points
    static_flagged: int = 0  # of those, run 251

    @property
    def recall(self) -> float:
        """TP / (TP + FN): the share of the moving things' points flagged 251."""
        return _ratio(self.tp, self.tp + self.fn)

    @property
    def precision(self) -> float:
        """TP / (TP + FP): the share of 251 flags on moving things."""
        return _ratio(self.tp, self.tp + self.fp)

    @property
    def static_rate(self) -> float:
        """The share of static points flagged 251."""
        return _ratio(self.static_flagged, self.static)

    def to_dict(self) -> dict[str, Any]:
        """Counts and rates, JSON-ready."""
        return {
            **asdict(self),
            "recall": self.recall,
            "precision": self.precision,
            "static_rate": self.static_rate,
        }


@dataclass
class ReflagCounts:
    """Session K's static points on objects added in session K - 1: already in the world, so not new."""

    points: int = 0  # truth 0 points of session K on an object that session K - 1 added
    flagged: int = 0  # of those, called new (1) by the run

    @property
    def rate(self) -> float:
        """The share of those points the run called new again."""
        return _ratio(self.flagged, self.points)

    def to_dict(self) -> dict[str, Any]:
        """Counts and rate, JSON-ready."""
        return {**asdict(self), "rate": self.rate}


@dataclass
class MapAccuracy:
    """``map_K`` against ``world_K``: precision over the map's points, recall over what session K saw."""

    map_points: int
    on_surface: int  # map points within the tolerance of a true world point
    seen: int  # true world points session K's scans hit
    covered: int  # of those, with a map point within the tolerance
    tolerance_m: float

    @property
    def precision(self) -> float:
        """The share of map points on the true static surfaces."""
        return _ratio(self.on_surface, self.map_points)

    @property
    def recall(self) -> float:
        """The share of the true surfaces session K saw that the map covers."""
        return _ratio(self.covered, self.seen)

    def to_dict(self) -> dict[str, Any]:
        """Counts and rates, JSON-ready."""
        return {**asdict(self), "precision": self.precision, "recall": self.recall}


@dataclass
class SessionScore:
    """One session of the chain: the run's scores (K >= 2), its high-dynamic counts, the map's accuracy."""

    index: int
    map_accuracy: MapAccuracy
    run: RunScore | None = None
    high_dynamic: HighDynamicCounts | None = None
    reflagged: ReflagCounts | None = None

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready (the run's per-frame rows left out: they are in the run's own score)."""
        out: dict[str, Any] = {"session": self.index, "map_accuracy": self.map_accuracy.to_dict()}
        if self.run is not None:
            out["scan"] = self.run.scan.to_dict()
            out["map"] = self.run.map.to_dict()
            out["map_ground_truth"] = self.run.map_gt
            out["missing_frames"] = self.run.missing_frames
        if self.high_dynamic is not None:
            out["high_dynamic"] = self.high_dynamic.to_dict()
        if self.reflagged is not None:
            out["reflagged"] = self.reflagged.to_dict()
        return out


@dataclass
class ChainScore:
    """The scores of a site, session by session; :meth:`to_dict` is ``SITE/score.json``."""

    site: Path
    truth: Path
    sessions: list[SessionScore] = field(default_factory=list)
    not_scored: list[dict[str, Any]] = field(default_factory=list)

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready dict (NaN written as null)."""
        return _nan_to_none(
            {
                "site": str(self.site),
                "truth": str(self.truth),
                "sessions": [s.to_dict() for s in self.sessions],
                "not_scored": self.not_scored,
            }
        )


def _read_json(path: Path, what: str) -> dict[str, Any]:
    try:
        data = json.loads(path.read_text())
    except (OSError, ValueError) as exc:
        raise InputError(f"cannot read {path} ({what}): {exc}") from None
    if not isinstance(data, dict):
        raise InputError(f"{path} is not a {what}")
    return data


def _site_sessions(site: Path) -> list[int]:
    if not (site / "site.json").is_file():
        raise InputError(f"{site} is not a chamelion site (no site.json)")
    data = _read_json(site / "site.json", "site manifest")
    entries = data.get("sessions")
    if not isinstance(entries, list) or not entries:
        raise InputError(f"{site / 'site.json'} lists no sessions")
    try:
        return [int(e["index"]) for e in entries]
    except (TypeError, KeyError, ValueError):
        raise InputError(f"{site / 'site.json'}: a session without an index") from None


def _truth_sessions(truth: Path) -> dict[int, dict[str, Any]]:
    if not (truth / "scenario.json").is_file():
        raise InputError(f"{truth} is not a chamelion simulate scenario (no scenario.json)")
    data = _read_json(truth / "scenario.json", "scenario summary")
    entries = data.get("sessions")
    if not isinstance(entries, list):
        raise InputError(
            f"{truth} is a two-session scenario (no sessions list in scenario.json): "
            "a chain is scored against `chamelion simulate --sessions N` with N >= 3"
        )
    added: dict[int, list[int]] = {}
    for obj in data.get("objects", []):
        life = obj.get("sessions")
        if obj.get("category") == "object" and life and life[0] > 1:
            added.setdefault(int(life[0]), []).append(int(obj["id"]))
    return {
        int(e["index"]): {**e, "voxel_m": float(data["voxel_m"]), "added": added.get(int(e["index"]), [])}
        for e in entries
    }


@dataclass
class _Reflag:
    """What the re-flag count needs: session K's true poses, world K and the objects K - 1 added."""

    poses: Path
    world: Path
    added: list[int]
    tolerance: float


def high_dynamic_counts(
    run: str | os.PathLike[str],
    session: str | os.PathLike[str],
    map_frame: str = "map",
    reflag: _Reflag | None = None,
) -> tuple[HighDynamicCounts, ReflagCounts | None]:
    """Count 251 in a run's annotated scans against 251 in the session's labels (scans matched by stamp).

    A session scan the run has no prediction for counts as flagged nowhere. With ``reflag``, also
    count the session's static points on objects the session before added (a point is on the
    object of its nearest true-world point within the tolerance) and how many the run called new.
    """
    from chamelion_cli.io.runbag import read_run_scans
    from chamelion_cli.io.session import open_session

    preds = {stamp: change for _, stamp, change in read_run_scans(run, map_frame=map_frame)}
    counts = HighDynamicCounts()
    again = None
    nn = inst = None
    if reflag is not None and reflag.added:
        from chamelion_cli.geometry.neighbors import NearestNeighbors
        from chamelion_cli.io.pcd import read_pcd

        world = read_pcd(reflag.world, frame_id=map_frame)
        if "instance" not in world.fields:
            raise InputError(f"{reflag.world}: no `instance` field (a true world of `simulate --sessions N`)")
        nn = NearestNeighbors(np.asarray(world.points, np.float64))
        inst = np.r_[np.asarray(world.fields["instance"]).reshape(-1), -1]  # -1: no world point near
        again = ReflagCounts()
    poses = reflag.poses if again is not None and reflag is not None else None
    gt_session = open_session(session, poses=poses, map_frame=map_frame, require_poses=poses is not None)
    try:
        for scan in gt_session:
            label = np.asarray(scan.fields["label"]).reshape(-1)
            pred = preds.get(scan.stamp_ns)
            change = np.zeros(label.size, np.uint8) if pred is None else np.asarray(pred).reshape(-1)
            flagged = change == Label.HIGH_DYNAMIC
            if flagged.size != label.size:
                raise InputError(f"{run}: the prediction for scan {scan.index} has another number of points")
            if again is not None and nn is not None and inst is not None and reflag is not None:
                static = np.flatnonzero(label == Label.STATIC)
                _, idx = nn.query(scan.points_in_map()[static], k=1, max_distance=reflag.tolerance)
                on = static[np.isin(inst[np.minimum(idx, len(inst) - 1)], reflag.added)]
                again.points += len(on)
                again.flagged += int(np.count_nonzero(change[on] == Label.POSITIVE))
            moving = label == Label.HIGH_DYNAMIC
            counts.tp += int(np.count_nonzero(moving & flagged))
            counts.fp += int(np.count_nonzero(~moving & flagged))
            counts.fn += int(np.count_nonzero(moving & ~flagged))
            static = label == Label.STATIC
            counts.static += int(np.count_nonzero(static))
            counts.static_flagged += int(np.count_nonzero(static & flagged))
    finally:
        gt_session.close()
    return counts, again


def map_accuracy(
    map_path: str | os.PathLike[str],
    world_path: str | os.PathLike[str],
    tolerance: float,
    map_frame: str = "map",
) -> MapAccuracy:
    """``map_path`` against the true world ``world_path`` (its ``seen`` field marks what the session saw)."""
    from chamelion_cli.geometry.neighbors import NearestNeighbors
    from chamelion_cli.io.pcd import read_pcd

    world = read_pcd(world_path, frame_id=map_frame)
    if "seen" not in world.fields:
        raise InputError(f"{world_path}: no `seen` field (a true world of `simulate --sessions N`)")
    mp = read_pcd(map_path, frame_id=map_frame)
    wpts = np.asarray(world.points, np.float64)
    mpts = np.asarray(mp.points, np.float64)
    mpts = mpts[np.isfinite(mpts).all(axis=1)]
    seen = np.asarray(world.fields["seen"]).reshape(-1) > 0
    on = covered = 0
    if len(wpts) and len(mpts):
        d_map, _ = NearestNeighbors(wpts).query(mpts, k=1, max_distance=tolerance)
        on = int(np.count_nonzero(np.isfinite(d_map) & (d_map <= tolerance)))
        d_w, _ = NearestNeighbors(mpts).query(wpts[seen], k=1, max_distance=tolerance)
        covered = int(np.count_nonzero(np.isfinite(d_w) & (d_w <= tolerance)))
    return MapAccuracy(len(mpts), on, int(seen.sum()), covered, float(tolerance))


def score_chain(
    site: str | os.PathLike[str], truth: str | os.PathLike[str], *, map_frame: str = "map"
) -> ChainScore:
    """Score every session of ``site`` against the scenario ``truth`` (see the module docstring).

    A session whose run or map is not (yet) in the site is listed in ``not_scored``. Raises
    :class:`InputError` for a site without ``site.json``, a scenario without a sessions list, or a
    site of more sessions than the scenario holds.
    """
    site_dir, truth_dir = Path(site), Path(truth)
    indices = _site_sessions(site_dir)
    truth_sessions = _truth_sessions(truth_dir)
    extra = sorted(set(indices) - set(truth_sessions))
    if extra:
        raise InputError(
            f"{site_dir} has session {extra[0]}, the scenario {truth_dir} only {len(truth_sessions)} sessions"
        )
    out = ChainScore(site_dir, truth_dir)
    for k in sorted(indices):
        rec = truth_sessions[k]
        map_k = site_dir / f"map_{k}.pcd"
        run_k = site_dir / f"session_{k}"
        missing = [p.name for p in ([map_k] + ([run_k / "run.json"] if k > 1 else [])) if not p.exists()]
        if missing:
            out.not_scored.append({"session": k, "missing": missing})
            continue
        tol = map_tolerance(rec["voxel_m"])
        acc = map_accuracy(map_k, truth_dir / rec["world"], tol, map_frame)
        entry = SessionScore(k, acc)
        if k > 1:
            bag = truth_dir / rec["bag"]
            prev_world = truth_dir / truth_sessions[k - 1]["world"]
            entry.run = score_run(run_k, bag, prev_world, map_frame=map_frame, keep_bev=False)
            before = truth_sessions[k - 1]["added"]
            reflag = (
                _Reflag(truth_dir / rec["poses"], truth_dir / rec["world"], before, tol) if before else None
            )
            entry.high_dynamic, entry.reflagged = high_dynamic_counts(run_k, bag, map_frame, reflag)
        out.sessions.append(entry)
    return out


def _pct(x: float) -> str:
    return "–" if x is None or math.isnan(x) else f"{100 * x:.1f} %"


def chain_markdown(score: ChainScore) -> str:
    """``SITE/score.md``: one row per session."""
    lines = [
        f"# Chain score: {score.site}",
        "",
        f"Truth: `{score.truth}`. Session K's run is scored against session K's labels and "
        "`world_{K-1}.pcd`; `map_K.pcd` against `world_K.pcd` "
        f"(within {score.sessions[0].map_accuracy.tolerance_m:.3f} m)."
        if score.sessions
        else "",
        "",
        "| session | IoU_PC | PR | RR | F1 | 251 recall | 251 precision | static as 251 | new again | "
        "map precision | map recall |",
        "|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for s in score.sessions:
        r, h, a = s.run, s.high_dynamic, s.map_accuracy
        cells = [str(s.index)]
        cells += [_pct(v) for v in ((r.scan.iou, r.map.pr, r.map.rr, r.map.f1) if r else (math.nan,) * 4)]
        cells += [_pct(v) for v in ((h.recall, h.precision, h.static_rate) if h else (math.nan,) * 3)]
        cells += [_pct(s.reflagged.rate if s.reflagged else math.nan), _pct(a.precision), _pct(a.recall)]
        lines.append("| " + " | ".join(cells) + " |")
    for n in score.not_scored:
        lines.append(f"\nSession {n['session']} not scored: {', '.join(n['missing'])} missing.")
    return "\n".join(lines) + "\n"


def write_chain_report(score: ChainScore, out_dir: str | os.PathLike[str]) -> dict[str, Path]:
    """Write ``score.json`` and ``score.md`` into ``out_dir``, each atomically.

    Not ``report.md``: in a site that is ``chamelion track``'s timeline.
    """
    from chamelion_cli.io.atomic import atomic_write_text
    from chamelion_cli.io.write_errors import make_parent

    dest = Path(out_dir)
    make_parent(dest / "score.json")
    files = {
        "score.json": atomic_write_text(dest / "score.json", json.dumps(score.to_dict(), indent=2) + "\n"),
        "score.md": atomic_write_text(dest / "score.md", chain_markdown(score)),
    }
    return files
