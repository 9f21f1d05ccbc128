"""detect's automatic alignment (issue #22): what the fit check decides and how well the session is placed.

    .venv/bin/python bench/align_auto.py --seeds 201,202,203,204,205,206,207,208 [--workdir DIR]
    .venv/bin/python bench/align_auto.py --seeds 301,401,402,403 [--workdir DIR]

Per seed (odd: site, even: office; 201-204, 301, 401: os1-32, the others vlp16), 20-scan
scenarios at ``--pose-noise`` 0, 0.5, 1 and 2, plus the noise-free session with its poses moved
into "that day's odometry frame" (35 degrees and 7 m off the map frame, passed as a TUM file).
For each, detect's own decision (:func:`chamelion_cli.align.hook.plan_alignment`, no flag): the
fit check's correction (the poses' estimated error) and ICP fitness, whether it aligns, the cost of
the decision, and the median per-scan error of the poses detect then uses (aligned or as given)
against the true ``poses_b.tum``. Prints one markdown table.

``--offsets``: the fit check's basis instead, on each seed's noise-free session. Its first five
scans at the true poses moved by rigid offsets of growing size (about the first sensor position,
random directions, 4 draws each): the correction ICP finds against the offset, the error left
after it, and the share of the scans' points (0.5 m subsample) within 0.1 / 0.3 / 0.5 m of the
map, the measure the check does not use.
"""

from __future__ import annotations

import argparse
import itertools
import time
from pathlib import Path

import numpy as np

OWN_FRAME = "own frame"


def _rows(workdir: Path, seed: int) -> list[dict[str, object]]:
    from chamelion_cli.align.hook import plan_alignment
    from chamelion_cli.align.output import write_tum
    from chamelion_cli.errors import AlignmentError
    from chamelion_cli.geometry.transforms import invert, matrix_from_xyz_rpy, rotation_angle_deg
    from chamelion_cli.io.pcd import read_pcd
    from chamelion_cli.io.poses import load_pose_file
    from chamelion_cli.io.session import open_session
    from chamelion_cli.sim import simulate_scenario

    scene = "site" if seed % 2 else "office"
    sensor = "os1-32" if seed in (201, 202, 203, 204, 301, 401) else "vlp16"
    out = []
    for level in (0.0, 0.5, 1.0, 2.0, OWN_FRAME):
        noise = 0.0 if level == OWN_FRAME else float(level)
        d = workdir / f"{scene}_{sensor}_seed{seed}_noise{noise:g}"
        if not (d / "scenario.json").is_file():
            simulate_scenario(d, scene=scene, sensor=sensor, seed=seed, frames=20, pose_noise=noise)
        truth = load_pose_file(d / "poses_b.tum")
        poses = None
        if level == OWN_FRAME:
            frame = matrix_from_xyz_rpy(7.0, 0.0, 0.0, 0.0, 0.0, np.radians(35.0))
            poses = d / "own_frame.tum"
            write_tum(poses, truth.stamps_ns, np.array([frame @ p for p in truth.poses]))
        prior = read_pcd(d / "prior_map.pcd")  # a local map already (the simulator's origin is 0)
        session = open_session(d / "session_b", poses=poses)
        row: dict[str, object] = {"seed": seed, "scene": f"{scene} {sensor}", "poses": level}
        try:
            t0 = time.perf_counter()
            plan = plan_alignment(session, prior)
            row["decide_s"] = time.perf_counter() - t0
            used = plan.aligner.wrap(session) if plan.aligner is not None else iter(session)
            err = [invert(truth.at(int(s.stamp_ns))) @ s.pose for s in used]
        except AlignmentError as exc:
            row["error"] = str(exc)
            out.append(row)
            continue
        finally:
            session.close()
        fit = plan.fit_before
        row |= {
            "aligned": plan.aligner is not None,
            "before": "—"
            if fit is None
            else f"{fit.correction_m:.3f} m / {fit.correction_deg:.2f}° ({fit.icp_fitness:.0%})",
            "err_m": float(np.median([np.linalg.norm(e[:3, 3]) for e in err])),
            "err_deg": float(np.median([rotation_angle_deg(e) for e in err])),
        }
        out.append(row)
    return out


def _offsets(workdir: Path, seed: int) -> list[str]:
    from scipy.spatial.transform import Rotation

    from chamelion_cli.align.cloud import MapIndex, cap_points, range_filter, subsample
    from chamelion_cli.align.icp import FINE_SCHEDULE, icp
    from chamelion_cli.align.pipeline import AlignConfig
    from chamelion_cli.geometry.neighbors import NearestNeighbors
    from chamelion_cli.geometry.transforms import invert, rotation_angle_deg
    from chamelion_cli.io.pcd import read_pcd
    from chamelion_cli.io.session import open_session
    from chamelion_cli.sim import simulate_scenario

    scene = "site" if seed % 2 else "office"
    sensor = "os1-32" if seed in (201, 202, 203, 204, 301, 401) else "vlp16"
    d = workdir / f"{scene}_{sensor}_seed{seed}_noise0"
    if not (d / "scenario.json").is_file():
        simulate_scenario(d, scene=scene, sensor=sensor, seed=seed, frames=20)
    cfg = AlignConfig()
    prior = read_pcd(d / "prior_map.pcd").points
    index, tree = MapIndex(prior, voxel=cfg.map_voxel), NearestNeighbors(prior)
    session = open_session(d / "session_b")
    scans = list(itertools.islice(session, cfg.fit_scans))
    session.close()
    first = scans[0].pose
    fine = [range_filter(s.points, s.valid, cfg.min_range, cfg.max_range) for s in scans]
    rel = [invert(first) @ s.pose for s in scans]
    submap = np.concatenate(
        [subsample(p, cfg.submap_voxel) @ r[:3, :3].T + r[:3, 3] for p, r in zip(fine, rel, strict=True)]
    )
    submap = cap_points(subsample(submap, cfg.submap_voxel), cfg.max_submap_points)
    coarse = np.concatenate(
        [subsample(p, 0.5) @ r[:3, :3].T + r[:3, 3] for p, r in zip(fine, rel, strict=True)]
    )
    rng = np.random.default_rng(seed)
    lines = []
    for size_m, size_deg in ((0.0, 0.0), (0.05, 0.5), (0.1, 1.0), (0.3, 3.0), (1.0, 5.0)):
        corr, left, share = [], [], []
        for _ in range(4 if size_m else 1):
            axis, shift = rng.normal(size=3), rng.normal(size=3)
            offset = np.eye(4)
            offset[:3, :3] = Rotation.from_rotvec(
                axis / np.linalg.norm(axis) * np.radians(size_deg)
            ).as_matrix()
            offset[:3, 3] = (
                first[:3, 3] - offset[:3, :3] @ first[:3, 3] + shift / np.linalg.norm(shift) * size_m
            )
            given = offset @ first
            res = icp(submap, index, given, FINE_SCHEDULE, cfg.fitness_distance)
            c, e = invert(given) @ res.transform, invert(first) @ res.transform
            corr.append((np.linalg.norm(c[:3, 3]), rotation_angle_deg(c)))
            left.append((np.linalg.norm(e[:3, 3]), rotation_angle_deg(e)))
            dist, _ = tree.query(coarse @ given[:3, :3].T + given[:3, 3], k=1, max_distance=0.5)
            share.append([float(np.mean(dist < r)) for r in (0.1, 0.3, 0.5)])
        c, e, sh = np.mean(corr, axis=0), np.max(left, axis=0), np.mean(share, axis=0)
        lines.append(
            f"| {seed} | {scene} {sensor} | {100 * size_m:.0f} cm / {size_deg:g}° | "
            f"{100 * c[0]:.1f} cm / {c[1]:.2f}° | {100 * e[0]:.1f} cm / {e[1]:.3f}° | "
            + " / ".join(f"{v:.2f}" for v in sh)
            + " |"
        )
    return lines


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", default="201,202,203,204,205,206,207,208")
    ap.add_argument("--workdir", type=Path, default=Path("/tmp/align_auto_bench"))
    ap.add_argument("--offsets", action="store_true", help="the fit check's basis (see the docstring)")
    args = ap.parse_args()
    if args.offsets:
        print(
            "| seed | scene | offset | ICP correction (mean) | error left (max) "
            "| share within 0.1 / 0.3 / 0.5 m |"
        )
        print("|---|---|---|---|---|---|")
        for s in args.seeds.split(","):
            print("\n".join(_offsets(args.workdir, int(s))), flush=True)
        return
    rows = [r for s in args.seeds.split(",") for r in _rows(args.workdir, int(s))]
    print(
        "| seed | scene | poses | fit check: correction (ICP fitness) | aligned | decision s | median error |"
    )
    print("|---|---|---|---|---|---:|---|")
    for r in rows:
        poses = r["poses"] if r["poses"] == OWN_FRAME else f"noise {r['poses']:g}"
        if "error" in r:
            print(f"| {r['seed']} | {r['scene']} | {poses} | — | failed: {r['error']} | | |")
            continue
        print(
            f"| {r['seed']} | {r['scene']} | {poses} | {r['before']} | {'yes' if r['aligned'] else 'no'} | "
            f"{r['decide_s']:.2f} | {100 * r['err_m']:.1f} cm / {r['err_deg']:.2f}° |"
        )


if __name__ == "__main__":
    main()
