"""Write a scenario directory: both sessions' bags, the prior maps with ground truth, poses, summary.

:func:`simulate_scenario` builds the scenario (:mod:`chamelion_cli.sim.scenario`), casts session A
while accumulating the prior map and its free space, labels session B against that map, and
writes everything through :func:`~chamelion_cli.io.atomic.atomic_dir` (``docs/simulate.md``
describes the files).
"""

from __future__ import annotations

import json
import os
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from chamelion_cli.geometry.transforms import quat_from_matrix
from chamelion_cli.io.atomic import atomic_dir, check_output, dir_marker
from chamelion_cli.sim import object_library as lib
from chamelion_cli.sim.scenario import (
    Frame,
    Scenario,
    ScenarioOptions,
    SessionPlan,
    build_scenario,
    simulate_session,
)
from chamelion_cli.types import Label

if TYPE_CHECKING:  # Python 3.10's typing has no Unpack; annotations are not evaluated
    from typing_extensions import Unpack

__all__ = ["MAP_FRAME", "SCENARIO_MARKER", "SENSOR_FRAME", "TOPIC_ODOM", "TOPIC_POINTS", "simulate_scenario"]

# What ``simulate --force`` may replace: a previous scenario directory.
SCENARIO_MARKER = dir_marker("a chamelion simulate scenario", "scenario.json")

FORMAT_VERSION = 1
TOPIC_POINTS = "/lidar/points"
TOPIC_ODOM = "/odom"
MAP_FRAME = "map"
SENSOR_FRAME = "lidar"


def _reduce(keys, labels, sums, isum, counts):
    """Sum rows that share (voxel key, label); output sorted by (key, label)."""
    order = np.lexsort((labels, keys))
    k, lab = keys[order], labels[order]
    start = np.flatnonzero(np.r_[True, (k[1:] != k[:-1]) | (lab[1:] != lab[:-1])])
    return (
        k[start],
        lab[start],
        np.add.reduceat(sums[order], start, axis=0),
        np.add.reduceat(isum[order], start),
        np.add.reduceat(counts[order], start),
    )


class _MapAccumulator:
    """Centroid per (voxel, label), accumulated scan by scan so long sessions stay small in memory.

    Mixed voxels keep one point per label, so the ground truth stays exact.
    """

    def __init__(self, voxel: float) -> None:
        self.voxel = voxel
        self.parts: list[tuple] = []
        self.rows = 0

    def add(self, points: np.ndarray, labels: np.ndarray, intensity: np.ndarray) -> None:
        from chamelion_cli.geometry.voxels import pack_keys, voxel_coords

        if len(points) == 0:
            return
        keys = pack_keys(voxel_coords(points, self.voxel))
        part = _reduce(keys, labels, points, intensity.astype(np.float64), np.ones(len(keys), np.int64))
        self.parts.append(part)
        self.rows += len(part[0])
        if self.rows > 1_500_000 and len(self.parts) > 1:
            self._compact()

    def _compact(self) -> None:
        merged = _reduce(*(np.concatenate([p[i] for p in self.parts]) for i in range(5)))
        self.parts = [merged]
        self.rows = len(merged[0])

    def result(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(centroids (M, 3) float64, labels (M,), mean intensity (M,) float32)."""
        if not self.parts:
            return np.zeros((0, 3)), np.zeros(0, np.uint8), np.zeros(0, np.float32)
        self._compact()
        _, lab, sums, isum, counts = self.parts[0]
        return sums / counts[:, None], lab, (isum / counts).astype(np.float32)


def _write_tum(path: Path, stamps_ns: np.ndarray, poses: np.ndarray) -> None:
    lines = []
    for s, p in zip(stamps_ns, poses, strict=True):
        q = quat_from_matrix(p[:3, :3])
        sec, ns = divmod(int(s), 1_000_000_000)
        lines.append(
            f"{sec}.{ns:09d} {p[0, 3]:.6f} {p[1, 3]:.6f} {p[2, 3]:.6f} "
            f"{q[0]:.9f} {q[1]:.9f} {q[2]:.9f} {q[3]:.9f}"
        )
    path.write_text("# timestamp tx ty tz qx qy qz qw (sensor 'lidar' in 'map')\n" + "\n".join(lines) + "\n")


def _write_session(
    bag_dir: Path, frames_iter: Iterator[Frame], plan: SessionPlan, meta: dict, on_frame
) -> int:
    from chamelion_cli.io.bagwriter import BagWriter

    written = 0
    with BagWriter(bag_dir) as bag:
        bag.set_metadata("chamelion_simulate", json.dumps(meta, sort_keys=True))
        for fr in frames_iter:
            pub = plan.published[fr.index]
            bag.write_pointcloud2(
                TOPIC_POINTS,
                fr.stamp_ns,
                SENSOR_FRAME,
                {
                    "x": fr.points[:, 0],
                    "y": fr.points[:, 1],
                    "z": fr.points[:, 2],
                    "intensity": fr.intensity,
                    "label": fr.label,
                },
            )
            bag.write_odometry(TOPIC_ODOM, fr.stamp_ns, MAP_FRAME, SENSOR_FRAME, pub)
            bag.write_tf(fr.stamp_ns, [(MAP_FRAME, SENSOR_FRAME, pub)])
            written += 1
            on_frame(fr)
    return written


def _label_counts(labels: np.ndarray) -> dict[str, int]:
    vals, cnt = np.unique(labels, return_counts=True)
    return {str(int(v)): int(c) for v, c in zip(vals, cnt, strict=True)}


def simulate_scenario(
    out_dir: str | os.PathLike[str],
    *,
    force: bool = False,
    progress: Callable[[str, int, int], None] | None = None,
    **options: Unpack[ScenarioOptions],
) -> dict:
    """Generate a scenario into ``out_dir`` and return its summary (the ``scenario.json`` content).

    ``options`` are :func:`~chamelion_cli.sim.scenario.build_scenario`'s (scene, sensor, seed,
    frames, ...), with its defaults. ``progress(stage, done, total)`` is called after each frame.
    The directory is assembled under a temporary name beside ``out_dir`` and renamed at the end,
    so a failed run leaves nothing behind. Raises :class:`OutputExistsError` when ``out_dir``
    exists and is not empty, unless ``force``; even with ``force`` only a previous scenario is
    replaced (:data:`SCENARIO_MARKER`), never the current directory or a folder above it
    (:func:`~chamelion_cli.io.atomic.check_output`).
    """
    out = Path(out_dir)
    check_output(out, force=force, marker=SCENARIO_MARKER, empty_ok=True)
    t_start = time.perf_counter()
    sc = build_scenario(**options)
    t_plan = time.perf_counter() - t_start
    with atomic_dir(out, marker=SCENARIO_MARKER, force=force, empty_ok=True) as tmp:
        summary = _run(sc, tmp, progress)
        summary["timing"]["plan_s"] = round(t_plan, 3)
        (tmp / "scenario.json").write_text(json.dumps(summary, indent=2, sort_keys=False) + "\n")
    return summary


def _run(sc: Scenario, tmp: Path, progress: Callable[[str, int, int], None] | None) -> dict:
    from scipy.spatial import cKDTree

    from chamelion_cli.io.pcd import write_pcd
    from chamelion_cli.mapping.free_space import (
        FreeSpaceBuilder,
        free_space_path,
        map_sha256,
        write_free_space,
    )

    world = sc.world
    voxel = sc.voxel
    timing: dict[str, float] = {}
    meta = {"generator": "chamelion simulate", "seed": sc.seed, **sc.options}

    def tick(stage: str, total: int):
        def f(fr: Frame) -> None:
            if progress is not None:
                progress(stage, fr.index + 1, total)

        return f

    # -- session A and the prior map -----------------------------------------------------------
    plan_a = sc.sessions["a"]
    caster_a = sc.caster("a")
    gone = np.array([not i.in_b and i.category == "object" for i in world.instances], bool)
    if "b" not in sc.sessions:
        gone[:] = False
    acc = _MapAccumulator(voxel)
    # the free space of session A beside the prior map, as build-map writes it (detect gates with it)
    free = FreeSpaceBuilder()
    per_obj_a = np.zeros(len(world.instances), np.int64)
    tally_a = np.zeros(256, np.int64)
    tick_a = tick("session A", len(plan_a.poses))

    def on_a(fr: Frame) -> None:
        # map classes: 0 static, 2 on objects gone in B (checked against B's world below), 251
        cls = fr.label.copy()
        cls[(cls == Label.STATIC) & gone[fr.instance]] = Label.NEGATIVE
        pm = fr.points_in_map()
        acc.add(pm, cls, fr.intensity)
        free.add(fr.pose[:3, 3], pm)
        per_obj_a[:] += np.bincount(fr.instance, minlength=len(per_obj_a))
        tally_a[:] += np.bincount(fr.label, minlength=256)
        tick_a(fr)

    t0 = time.perf_counter()
    _write_session(
        tmp / "session_a", simulate_session(sc, "a", caster_a), plan_a, {**meta, "session": "a"}, on_a
    )
    timing["session_a_s"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    mpts, mlab, mint = acc.result()
    if "b" in sc.sessions and (mlab == Label.NEGATIVE).any():
        # a point on a removed object that is within one voxel of a surface still there in B
        # (the ground under a barrel's rim) is not a change at this resolution
        caster_b = sc.caster("b")
        neg = np.flatnonzero(mlab == Label.NEGATIVE)
        d = caster_b.surface_distance(mpts[neg], cutoff=2 * voxel)
        mlab[neg[d <= voxel]] = Label.STATIC
    static = mlab != Label.HIGH_DYNAMIC
    write_pcd(tmp / "prior_map_raw.pcd", mpts, {"intensity": mint, "label": mlab.astype(np.uint8)})
    prior_pts, prior_lab = mpts[static], mlab[static]
    write_pcd(
        tmp / "prior_map.pcd", prior_pts, {"intensity": mint[static], "label": prior_lab.astype(np.uint8)}
    )
    # names the map's bytes, as build-map's does (detect refuses a free space of another map)
    write_free_space(free_space_path(tmp / "prior_map.pcd"), free.result(), map_sha256(tmp / "prior_map.pcd"))
    timing["maps_s"] = time.perf_counter() - t0
    _write_tum(tmp / "poses_a.tum", plan_a.stamps_ns, plan_a.poses)

    per_obj_b = np.zeros(len(world.instances), np.int64)
    counts_b: dict[str, int] = {}
    unseen = 0
    n_static_b = 0
    n_b = 0
    # -- session B, labelled against the prior map ---------------------------------------------
    if "b" in sc.sessions:
        plan_b = sc.sessions["b"]
        # scipy's tree: exact in float64 (the labels sit on a distance threshold) and
        # single-threaded, which is faster here than an OpenMP tree for a few thousand queries
        tree = cKDTree(prior_pts.astype(np.float64)) if len(prior_pts) else None
        tally = np.zeros(256, np.int64)

        def labelled() -> Iterator[Frame]:
            nonlocal unseen, n_b, n_static_b
            for fr in simulate_session(sc, "b"):
                if len(fr.points) and tree is not None:
                    pm = fr.points_in_map()
                    cand = np.flatnonzero(fr.label == Label.POSITIVE)
                    # searches stop at 3 voxels (all we need to know), which keeps them fast
                    dist, _ = tree.query(pm[cand], k=1, distance_upper_bound=3 * voxel)
                    fr.label[cand[dist <= voxel]] = Label.STATIC
                    # static points that A never saw, estimated on every 8th static point
                    stat = np.flatnonzero(fr.label == Label.STATIC)[::8]
                    ds, _ = tree.query(pm[stat], k=1, distance_upper_bound=3 * voxel)
                    unseen += int((ds > 3 * voxel).sum())
                    n_static_b += len(stat)
                np.add.at(per_obj_b, fr.instance, 1)
                tally[:] += np.bincount(fr.label, minlength=256)
                n_b += len(fr.label)
                yield fr

        t0 = time.perf_counter()
        _write_session(tmp / "session_b", labelled(), plan_b, {**meta, "session": "b"},
                       tick("session B", len(plan_b.poses)))  # fmt: skip
        timing["session_b_s"] = time.perf_counter() - t0
        counts_b = {str(i): int(c) for i, c in enumerate(tally) if c}
        _write_tum(tmp / "poses_b.tum", plan_b.stamps_ns, plan_b.poses)
        if sc.pose_noise > 0:
            _write_tum(tmp / "poses_b_published.tum", plan_b.stamps_ns, plan_b.published)

    n_frames = sum(len(p.poses) for p in sc.sessions.values())
    cast_s = timing.get("session_a_s", 0.0) + timing.get("session_b_s", 0.0)
    objects = []
    for inst in world.instances[1:]:
        if inst.category == "structure" and inst.kind in ("hoarding", "exterior_wall", "ceiling"):
            continue
        j = inst.to_json()
        j["points_a"] = int(per_obj_a[inst.id])
        if "b" in sc.sessions:
            j["points_b"] = int(per_obj_b[inst.id])
        objects.append(j)
    files = [
        "session_a",
        "prior_map.pcd",
        "prior_map.free.npz",
        "prior_map_raw.pcd",
        "poses_a.tum",
        "scenario.json",
    ]
    if "b" in sc.sessions:
        files += ["session_b", "poses_b.tum"] + (["poses_b_published.tum"] if sc.pose_noise > 0 else [])
    summary = {
        "format_version": FORMAT_VERSION,
        "generator": "chamelion simulate",
        "seed": sc.seed,
        "scene": sc.options["scene"],
        "size": sc.options["size"],
        "sensor": sc.sensor.to_json(),
        "platform": sc.options["platform"],
        "voxel_m": voxel,
        "single_session": "b" not in sc.sessions,
        "frames": {s: len(p.poses) for s, p in sc.sessions.items()},
        "rate_hz": sc.sensor.rate_hz,
        "topics": {"points": TOPIC_POINTS, "odometry": TOPIC_ODOM, "tf": "/tf"},
        "frames_id": {"map": MAP_FRAME, "sensor": SENSOR_FRAME},
        "stamps_ns": {s: [int(p.stamps_ns[0]), int(p.stamps_ns[-1])] for s, p in sc.sessions.items()},
        "pose_noise": {
            "level": sc.pose_noise,
            "offset_matrix": np.round(sc.pose_offset, 9).tolist(),
            "sigma": {
                "translation_m": 0.05 * sc.pose_noise,
                "roll_pitch_deg": 1.0 * sc.pose_noise,
                "yaw_deg": 2.0 * sc.pose_noise,
            },
        },
        "changes": {
            "added": sc.changes["added"],
            "removed": sc.changes["removed"],
            "moved": sc.changes["moved"],
            "requested": dict(zip(("added", "removed", "moved"), sc.options["requested"], strict=True)),
            "options": {"count": sc.options["changes"], "mix_added_removed_moved": sc.options["mix"]},
        },
        "agents": {
            s: [{"id": a.instance, "kind": a.kind, "speed_mps": round(a.speed, 3)} for a in p.agents]
            for s, p in sc.sessions.items()
        },
        "objects": objects,
        "labels": {
            "session_a": {str(i): int(c) for i, c in enumerate(tally_a) if c},
            **({"session_b": counts_b} if "b" in sc.sessions else {}),
            "prior_map": _label_counts(prior_lab),
            "prior_map_raw": _label_counts(mlab),
        },
        "points": {
            "session_a": int(tally_a.sum()),
            **({"session_b": int(n_b)} if "b" in sc.sessions else {}),
            "prior_map": len(prior_pts),
            "prior_map_raw": len(mpts),
        },
        "b_static_unseen_in_a_fraction": round(unseen / n_static_b, 5) if n_static_b else 0.0,
        "materials": lib.MATERIALS,
        "files": files,
        "timing": {k: round(v, 3) for k, v in timing.items()},
        "scans_per_s": round(n_frames / cast_s, 2) if cast_s > 0 else None,
    }
    return summary
