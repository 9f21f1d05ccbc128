"""Write a multi-session scenario (``simulate --sessions N``, N >= 3): bags, true worlds, poses, summary.

Session ``k``'s scans are labelled against ``world_{k-1}``, the true static world of the session
before; ``world_k.pcd`` is every point sessions 1..k saw on a surface that exists in session ``k``,
voxelized, with label 2 on what is gone in session ``k + 1``. The layout is in ``docs/simulate.md``.
"""

from __future__ import annotations

import json
import os
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from chamelion_cli.io.atomic import atomic_dir, check_output
from chamelion_cli.sim import object_library as lib
from chamelion_cli.sim.scenario import Frame, Scenario, simulate_session
from chamelion_cli.sim.sessions import Chain, ChainOptions, build_chain
from chamelion_cli.sim.world import RayCaster
from chamelion_cli.sim.writer import (
    FORMAT_VERSION,
    MAP_FRAME,
    SCENARIO_MARKER,
    SENSOR_FRAME,
    TOPIC_ODOM,
    TOPIC_POINTS,
    _label_counts,
    _reduce,
    _write_session,
    _write_tum,
)
from chamelion_cli.types import Label

if TYPE_CHECKING:  # Python 3.10's typing has no Unpack; annotations are not evaluated
    from typing_extensions import Unpack

__all__ = ["simulate_chain"]

# One session's voxel entries: keys, instance ids, [x y z sums | hits from the session the world is
# of], intensity sums, hit counts (as writer._reduce groups them, by voxel key and instance).
_Entries = tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]


class _SessionVoxels:
    """Static points of one session, reduced per (voxel, instance) as the frames come in."""

    def __init__(self, voxel: float) -> None:
        self.voxel = voxel
        self.parts: list[_Entries] = []

    def add(self, points: np.ndarray, instance: np.ndarray, intensity: np.ndarray) -> None:
        from chamelion_cli.geometry.voxels import pack_keys, voxel_coords

        if len(points):
            keys = pack_keys(voxel_coords(points, self.voxel))
            sums = np.c_[points, np.ones(len(points))]
            ones = np.ones(len(points), np.int64)
            self.parts.append(
                _reduce(keys, instance.astype(np.int64), sums, intensity.astype(np.float64), ones)
            )
            if len(self.parts) > 16:
                self.parts = [self.result()]

    def result(self) -> _Entries:
        """The entries; the fourth column of the sums counts this session's hits."""
        if not self.parts:
            z = np.zeros(0, np.int64)
            return z, z, np.zeros((0, 4)), np.zeros(0), z
        return _reduce(*(np.concatenate([p[i] for p in self.parts]) for i in range(5)))


def _world(
    parts: list[_Entries], k: int, present: np.ndarray, caster: RayCaster, voxel: float
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """The true static world of session ``k`` from sessions 1..k's entries (``parts[j - 1]``).

    Returns (points (M, 3), intensity (M,), instance (M,), seen in session ``k`` (M,) bool). An
    entry on an instance gone by session ``k`` is kept only within one voxel of a surface of ``k``
    (the ground under a removed barrel's rim), as the two-session prior map's labels do.
    """
    rows = []
    for j, (keys, inst, sums, isum, cnt) in enumerate(parts[:k], start=1):
        keep = present[inst]
        gone = np.flatnonzero(~keep)
        if len(gone):
            cen = sums[gone, :3] / cnt[gone, None]
            keep[gone[caster.surface_distance(cen, cutoff=2 * voxel) <= voxel]] = True
        s = sums[keep].copy()
        if j != k:
            s[:, 3] = 0.0
        rows.append((keys[keep], inst[keep], s, isum[keep], cnt[keep]))
    keys, inst, sums, isum, cnt = _reduce(*(np.concatenate([r[i] for r in rows]) for i in range(5)))
    return sums[:, :3] / cnt[:, None], (isum / cnt).astype(np.float32), inst, sums[:, 3] > 0


def _world_labels(
    points: np.ndarray,
    inst: np.ndarray,
    present_next: np.ndarray | None,
    caster_next: RayCaster | None,
    voxel: float,
) -> np.ndarray:
    """Label 2 on world points whose object is gone in the next session and no surface of it is near."""
    lab = np.zeros(len(points), np.uint8)
    if present_next is None or caster_next is None:
        return lab
    cand = np.flatnonzero(~present_next[inst])
    if len(cand):
        d = caster_next.surface_distance(points[cand], cutoff=2 * voxel)
        lab[cand[d > voxel]] = Label.NEGATIVE
    return lab


def simulate_chain(
    out_dir: str | os.PathLike[str],
    sessions: int,
    *,
    force: bool = False,
    progress: Callable[[str, int, int], None] | None = None,
    **options: Unpack[ChainOptions],
) -> dict:
    """Generate a scenario of ``sessions`` (>= 3) sessions into ``out_dir``; returns ``scenario.json``.

    ``options`` are :func:`~chamelion_cli.sim.sessions.build_chain`'s, with its defaults.

    Written atomically and refused over anything but an earlier scenario, as
    :func:`~chamelion_cli.sim.writer.simulate_scenario`.
    """
    out = Path(out_dir)
    check_output(out, force=force, marker=SCENARIO_MARKER, empty_ok=True)
    t_start = time.perf_counter()
    chain = build_chain(sessions, **options)
    t_plan = time.perf_counter() - t_start
    with atomic_dir(out, marker=SCENARIO_MARKER, force=force, empty_ok=True) as tmp:
        summary = _run(chain, tmp, progress)
        summary["timing"]["plan_s"] = round(t_plan, 3)
        (tmp / "scenario.json").write_text(json.dumps(summary, indent=2) + "\n")
    return summary


def _run(chain: Chain, tmp: Path, progress: Callable[[str, int, int], None] | None) -> dict:
    from scipy.spatial import cKDTree

    from chamelion_cli.io.pcd import write_pcd

    world = chain.world
    voxel = chain.voxel
    n = len(chain.sessions)
    meta = {"generator": "chamelion simulate", "seed": chain.seed, **chain.options}
    presence = [np.array([i.present_in(k) for i in world.instances], bool) for k in range(1, n + 1)]
    agent = np.array([i.category == "agent" for i in world.instances], bool)
    casters: dict[int, RayCaster] = {}
    parts: list[_Entries] = []
    prev: tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray] | None = None
    records: list[dict] = []
    timing: dict[str, float] = {}

    def write_world(k: int, w: tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]) -> dict[str, int]:
        pts, inten, inst, seen = w
        nxt = k + 1 <= n
        lab = _world_labels(pts, inst, presence[k] if nxt else None, casters.get(k + 1), voxel)
        # instance: the world object each point is on (0 the ground), as scenario.json's objects
        fields = {
            "intensity": inten,
            "label": lab,
            "seen": seen.astype(np.uint8),
            "instance": inst.astype(np.int32),
        }
        write_pcd(tmp / f"world_{k}.pcd", pts, fields)
        return _label_counts(lab)

    for k, plan in enumerate(chain.sessions, start=1):
        t0 = time.perf_counter()
        casters[k] = world.caster(mask=world.present_mask(k))
        casters.pop(k - 2, None)
        if prev is not None:
            records[-1]["world_labels"] = write_world(k - 1, prev)
        tree = cKDTree(prev[0]) if prev is not None and len(prev[0]) else None
        sc = Scenario(chain.scene, chain.sensor, chain.seed, {plan.name: plan}, {}, 0.0, np.eye(4), voxel)
        acc = _SessionVoxels(voxel)
        tally = np.zeros(256, np.int64)
        unseen = np.zeros(2, np.int64)  # static points sampled, of those farther than 3 voxels

        def labelled(
            plan=plan, sc=sc, acc=acc, tally=tally, tree=tree, k=k, unseen=unseen
        ) -> Iterator[Frame]:
            for fr in simulate_session(sc, plan.name, casters[k]):
                pm = fr.points_in_map()
                cand = np.flatnonzero(fr.label == Label.POSITIVE)
                if tree is not None:
                    # new since the session before only where farther than a voxel from its world
                    dist, _ = tree.query(pm[cand], k=1, distance_upper_bound=3 * voxel)
                    fr.label[cand[dist <= voxel]] = Label.STATIC
                    # static points the sessions before never saw, estimated on every 8th one
                    stat = np.flatnonzero(fr.label == Label.STATIC)[::8]
                    ds, _ = tree.query(pm[stat], k=1, distance_upper_bound=3 * voxel)
                    unseen += (len(stat), int((ds > 3 * voxel).sum()))
                st = ~agent[fr.instance]
                acc.add(pm[st], fr.instance[st], fr.intensity[st])
                tally[:] += np.bincount(fr.label, minlength=256)
                if progress is not None:
                    progress(f"session {k}", fr.index + 1, len(plan.poses))
                yield fr

        _write_session(tmp / plan.name, labelled(), plan, {**meta, "session": k}, lambda fr: None)
        parts.append(acc.result())
        _write_tum(tmp / f"poses_{k}.tum", plan.stamps_ns, plan.poses)
        if chain.options["own_frames"]:
            _write_tum(tmp / f"poses_{k}_published.tum", plan.stamps_ns, plan.published)
        prev = _world(parts, k, presence[k - 1], casters[k], voxel)
        records.append(
            {
                "index": k,
                "bag": plan.name,
                "world": f"world_{k}.pcd",
                "poses": f"poses_{k}.tum",
                "published_poses": f"poses_{k}_published.tum" if chain.options["own_frames"] else None,
                "frames": len(plan.poses),
                "stamps_ns": [int(plan.stamps_ns[0]), int(plan.stamps_ns[-1])],
                "odom_offset_matrix": np.round(chain.offsets[k - 1], 9).tolist(),
                "agents": [
                    {"id": a.instance, "kind": a.kind, "speed_mps": round(a.speed, 3)} for a in plan.agents
                ],
                "labels": {str(i): int(c) for i, c in enumerate(tally) if c},
                "points": int(tally.sum()),
                "world_points": len(prev[0]),
                "world_seen_points": int(prev[3].sum()),
                "static_unseen_before_fraction": round(unseen[1] / unseen[0], 5) if unseen[0] else None,
            }
        )
        timing[f"session_{k}_s"] = time.perf_counter() - t0
    assert prev is not None
    records[-1]["world_labels"] = write_world(n, prev)

    objects = []
    for inst in world.instances[1:]:
        if inst.category == "structure" and inst.kind in ("hoarding", "exterior_wall", "ceiling"):
            continue
        objects.append(inst.to_json())
    files = [r["bag"] for r in records] + [r["world"] for r in records] + [r["poses"] for r in records]
    files += [r["published_poses"] for r in records if r["published_poses"]] + ["scenario.json"]
    pairs = [
        {"from_session": k - 1, "to_session": k, "added": ch["added"], "removed": ch["removed"],
         "moved": ch["moved"]}
        for k, ch in enumerate(chain.changes, start=2)
    ]  # fmt: skip
    cast_s = sum(timing.values())
    return {
        "format_version": FORMAT_VERSION,
        "generator": "chamelion simulate",
        "seed": chain.seed,
        "scene": chain.options["scene"],
        "size": chain.options["size"],
        "sensor": chain.sensor.to_json(),
        "platform": chain.options["platform"],
        "voxel_m": voxel,
        "own_frames": chain.options["own_frames"],
        "rate_hz": chain.sensor.rate_hz,
        "topics": {"points": TOPIC_POINTS, "odometry": TOPIC_ODOM, "tf": "/tf"},
        "frames_id": {"map": MAP_FRAME, "sensor": SENSOR_FRAME},
        "sessions": records,
        "changes": pairs,
        "changes_requested": dict(
            zip(("added", "removed", "moved"), chain.options["requested"], strict=True)
        ),
        "changes_options": {
            "count": chain.options["changes"],
            "mix_added_removed_moved": chain.options["mix"],
        },
        "objects": objects,
        "materials": lib.MATERIALS,
        "files": files,
        "timing": {k: round(v, 3) for k, v in timing.items()},
        "scans_per_s": round(n * chain.options["frames"] / cast_s, 2) if cast_s > 0 else None,
    }
