"""Benchmark of `chamelion simulate`: ray-casting speed per sensor, whole-session and end-to-end rates.

Baseline, in the same process: Open3D's RaycastingScene (Embree) on a triangle tessellation of the
same scene (boxes: 12 triangles, cylinders / cones: 24-gon sides and caps, ground: 2 triangles a
cell), casting the same rays. Its distances are compared with ours as a correctness cross-check
(tessellated round things differ by up to a few millimetres).

    .venv/bin/python bench/simulate.py [--frames 30] [--scene site]
"""

from __future__ import annotations

import argparse
import math
import platform
import tempfile
import time
from pathlib import Path

import numpy as np

from chamelion_cli.sim import build_scenario, get_sensor, simulate_scenario, simulate_session
from chamelion_cli.sim.codes import BOX
from chamelion_cli.sim.world import RayCaster


def tessellate(rc: RayCaster, segments: int = 24) -> tuple[np.ndarray, np.ndarray]:
    """Triangles (vertices, faces) of every primitive of a caster plus its ground."""
    verts: list[np.ndarray] = []
    faces: list[np.ndarray] = []
    n = 0
    cube = np.array([[x, y, z] for x in (-1, 1) for y in (-1, 1) for z in (-1, 1)], float)
    cube_f = np.array(
        [[0, 1, 3], [0, 3, 2], [4, 6, 7], [4, 7, 5], [0, 4, 5], [0, 5, 1],
         [2, 3, 7], [2, 7, 6], [0, 2, 6], [0, 6, 4], [1, 5, 7], [1, 7, 3]]
    )  # fmt: skip
    ang = 2 * math.pi * np.arange(segments) / segments
    for kind, p in zip(rc.kinds, rc.params, strict=True):
        if kind == BOX:
            rot = p[6:15].reshape(3, 3)
            v = (cube * p[3:6]) @ rot.T + p[:3]
            f = cube_f
        else:
            cx, cy, z0, z1, r0, r1 = p[:6]
            ring0 = np.c_[cx + r0 * np.cos(ang), cy + r0 * np.sin(ang), np.full(segments, z0)]
            ring1 = np.c_[cx + r1 * np.cos(ang), cy + r1 * np.sin(ang), np.full(segments, z1)]
            v = np.vstack([ring0, ring1, [[cx, cy, z0], [cx, cy, z1]]])
            i = np.arange(segments)
            j = (i + 1) % segments
            f = np.vstack(
                [
                    np.c_[i, j, segments + j],
                    np.c_[i, segments + j, segments + i],
                    np.c_[np.full(segments, 2 * segments), j, i],
                    np.c_[np.full(segments, 2 * segments + 1), segments + i, segments + j],
                ]
            )
        verts.append(v)
        faces.append(f + n)
        n += len(v)
    g = rc.ground
    nx, ny = g.shape
    gx, gy = np.meshgrid(g.x0 + np.arange(nx + 1) * g.cell, g.y0 + np.arange(ny + 1) * g.cell, indexing="ij")
    verts.append(np.c_[gx.ravel(), gy.ravel(), g.heights.ravel()])
    idx = np.arange((nx + 1) * (ny + 1)).reshape(nx + 1, ny + 1)
    a, b, c, d = idx[:-1, :-1].ravel(), idx[1:, :-1].ravel(), idx[1:, 1:].ravel(), idx[:-1, 1:].ravel()
    faces.append(np.vstack([np.c_[a, b, c], np.c_[a, c, d]]) + n)
    return np.vstack(verts).astype(np.float32), np.vstack(faces).astype(np.uint32)


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--frames", type=int, default=30)
    ap.add_argument("--scene", default="site")
    args = ap.parse_args()
    import numba

    print(
        f"# {platform.node()} {platform.processor() or platform.machine()}, "
        f"numba threads {numba.get_num_threads()}"
    )
    print(f"# {time.strftime('%Y-%m-%d %H:%M UTC', time.gmtime())}, scene {args.scene}, {args.frames} frames")
    import open3d as o3d

    rows = []
    for name in ("vlp16", "os1-32", "hdl32", "os1-64", "hdl64", "livox"):
        sensor = get_sensor(name)
        sc = build_scenario(scene=args.scene, sensor=name, seed=0, frames=args.frames)
        rc = sc.caster("a")
        plan = sc.sessions["a"]
        rays = []
        for k in range(args.frames):
            pose = plan.poses[k]
            rays.append((pose[:3, 3], sensor.directions(k) @ pose[:3, :3].T))
        rc.cast(rays[0][0], rays[0][1], sensor.max_range)  # compile / warm up
        t0, c0 = time.perf_counter(), time.process_time()
        ours = [rc.cast(o, d, sensor.max_range)[0] for o, d in rays]
        t_ours = (time.perf_counter() - t0) / args.frames
        cpu_ours = (time.process_time() - c0) / args.frames

        v, f = tessellate(rc)
        scene = o3d.t.geometry.RaycastingScene()
        scene.add_triangles(o3d.core.Tensor(v), o3d.core.Tensor(f))
        o3d_rays = [
            o3d.core.Tensor(np.c_[np.broadcast_to(o, d.shape), d].astype(np.float32)) for o, d in rays
        ]
        scene.cast_rays(o3d_rays[0])
        t0, c0 = time.perf_counter(), time.process_time()
        theirs = [scene.cast_rays(r)["t_hit"].numpy() for r in o3d_rays]
        t_o3d = (time.perf_counter() - t0) / args.frames
        cpu_o3d = (time.process_time() - c0) / args.frames
        a = np.concatenate(ours)
        b = np.concatenate(theirs).astype(np.float64)
        b[b > sensor.max_range] = np.inf
        both = np.isfinite(a) & np.isfinite(b)
        agree = float(np.mean(np.abs(a[both] - b[both]) < 0.01)) if both.any() else float("nan")
        hit_agree = float(np.mean(np.isfinite(a) == np.isfinite(b)))
        rows.append(
            (name, sensor.rays_per_frame, len(rc.kinds), t_ours, cpu_ours, t_o3d, cpu_o3d, agree, hit_agree)
        )

    print(
        "\n| sensor | rays/scan | primitives | ours ms/scan | ours scans/s | ours CPU ms/scan "
        "| Open3D ms/scan | Open3D CPU ms/scan | Open3D/ours time | |d|<1cm | hit/miss agree |"
    )
    print("|---|---|---|---|---|---|---|---|---|---|---|")
    for name, nr, npr, to, co, tb, cb, ag, ha in rows:
        print(
            f"| {name} | {nr} | {npr} | {to * 1e3:.1f} | {1 / to:.1f} | {co * 1e3:.1f} | {tb * 1e3:.1f} "
            f"| {cb * 1e3:.1f} | {tb / to:.2f} | {ag:.4f} | {ha:.4f} |"
        )

    # the whole session loop (agents, noise, labels) and the end-to-end command (with bag writing)
    sc = build_scenario(scene=args.scene, sensor="os1-32", seed=0, frames=args.frames)
    next(iter(simulate_session(sc, "a")))
    t0, c0 = time.perf_counter(), time.process_time()
    n = sum(1 for _ in simulate_session(sc, "a"))
    t_sess = (time.perf_counter() - t0) / n
    cpu_sess = (time.process_time() - c0) / n
    with tempfile.TemporaryDirectory() as tmp:
        t0, c0 = time.perf_counter(), time.process_time()
        summary = simulate_scenario(
            Path(tmp) / "s", scene=args.scene, sensor="os1-32", seed=0, frames=args.frames
        )
        t_all = time.perf_counter() - t0
        cpu_all = time.process_time() - c0
    print(
        f"\nos1-32 session loop (cast + agents + noise + labels): {t_sess * 1e3:.1f} ms/scan, "
        f"{1 / t_sess:.1f} scans/s, CPU {cpu_sess * 1e3:.1f} ms/scan"
    )
    print(
        f"os1-32 end to end ({2 * args.frames} scans, both bags, maps, json): {t_all:.2f} s, "
        f"{2 * args.frames / t_all:.1f} scans/s, CPU {cpu_all:.2f} s "
        f"(session stages alone: {summary['scans_per_s']} scans/s)"
    )


if __name__ == "__main__":
    main()
