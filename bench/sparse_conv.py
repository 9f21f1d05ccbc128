"""Benchmark of the sparse-convolution engine and the change network (issue #6).

Run: ``.venv/bin/python bench/sparse_conv.py [--threads 2] [--quick]``. Prints a markdown report.

1. One submanifold 3x3x3 convolution, 32 -> 32 channels, at ~20k / 60k / 150k voxels: kernel-map
   time, forward, forward + backward; against a naive variant in the same process (one
   ``searchsorted`` per offset for the map; plain autograd over gather, matmul and ``index_add_``).
2. The default network's forward on a realistic detect input: a simulated 32-beam scan and the
   50 m crop of a 0.1 m map accumulated from 16 simulated scans along a street (ground, building
   faces, parked cars, poles), with and without the prior-map cache, and at a ~100k-voxel crop.
"""

from __future__ import annotations

import argparse
import datetime
import os
import platform
import statistics
import time

import numpy as np
import torch

from chamelion_cli.model.inference import MapCache
from chamelion_cli.model.network import ChangeNet, ChangeNetConfig, build_input
from chamelion_cli.model.sparse import (
    Coords,
    KernelMap,
    kernel_offsets,
    quantize_points,
    sparse_conv,
    sparse_conv_naive,
    submanifold_kernel_map,
)
from chamelion_cli.model.sparse.coords import key_delta
from chamelion_cli.model.sparse.ops import set_backend

# ----------------------------------------------------------------------------- synthetic street


def _street(rng: np.random.Generator) -> np.ndarray:
    """Axis-aligned boxes (xmin, ymin, zmin, xmax, ymax, zmax): buildings, cars, poles."""
    boxes = []
    for side in (-1, 1):
        x = -120.0
        while x < 120.0:
            w = rng.uniform(8, 25)
            depth = rng.uniform(8, 15)
            y0 = side * rng.uniform(9, 12)
            y1 = y0 + side * depth
            boxes.append((x, min(y0, y1), 0.0, x + w, max(y0, y1), rng.uniform(6, 20)))
            x += w + rng.uniform(0, 6)
    for _ in range(50):  # parked cars
        x = rng.uniform(-120, 120)
        y = rng.choice([-1, 1]) * rng.uniform(4.5, 6.5)
        boxes.append((x, y - 0.9, 0.0, x + 4.5, y + 0.9, 1.5))
    for _ in range(60):  # poles and trunks
        x = rng.uniform(-120, 120)
        y = rng.choice([-1, 1]) * rng.uniform(7, 8.5)
        boxes.append((x, y, 0.0, x + 0.3, y + 0.3, rng.uniform(3, 8)))
    return np.array(boxes)


def _raycast(origin: np.ndarray, boxes: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """A 32-beam spinning LiDAR (HDL-32E-like: -30.7..+10.7 deg, 720 azimuths, 100 m)."""
    elev = np.deg2rad(np.linspace(-30.67, 10.67, 32))
    az = np.linspace(-np.pi, np.pi, 720, endpoint=False)
    e, a = np.meshgrid(elev, az, indexing="ij")
    d = np.stack([np.cos(e) * np.cos(a), np.cos(e) * np.sin(a), np.sin(e)], -1).reshape(-1, 3)
    t = np.full(len(d), 100.0)
    down = d[:, 2] < -1e-6
    t[down] = np.minimum(t[down], -origin[2] / d[down, 2])  # ground z = 0
    inv = 1.0 / np.where(np.abs(d) < 1e-9, 1e-9, d)
    for chunk in np.array_split(boxes, 8):
        lo = (chunk[None, :, :3] - origin) * inv[:, None, :]
        hi = (chunk[None, :, 3:] - origin) * inv[:, None, :]
        tn = np.minimum(lo, hi).max(-1)
        tf = np.maximum(lo, hi).min(-1)
        hit = (tn <= tf) & (tn > 0.5)
        tb = np.where(hit, tn, np.inf).min(1)
        t = np.minimum(t, tb)
    keep = t < 99.9
    pts = origin + d[keep] * (t[keep, None] + rng.normal(0, 0.01, (keep.sum(), 1)))
    return pts.astype(np.float32)


def synthetic_frame(seed: int = 0, crop: float = 50.0) -> tuple[np.ndarray, np.ndarray]:
    """(scan points, map crop points) in the map frame: a 0.1 m map of 16 scans, one new scan."""
    rng = np.random.default_rng(seed)
    boxes = _street(rng)
    scans = [_raycast(np.array([x, 0.0, 1.8]), boxes, rng) for x in np.linspace(-60, 60, 16)]
    acc = np.concatenate(scans)
    vk = np.floor(acc / 0.1).astype(np.int64)
    _, first = np.unique(vk, axis=0, return_index=True)
    map_points = acc[first]
    sensor = np.array([1.0, 0.5, 1.8])
    scan = _raycast(sensor, boxes, rng)
    near = np.linalg.norm(map_points[:, :2] - sensor[:2], axis=1) < crop
    return scan, map_points[near]


# ----------------------------------------------------------------------------- timing helpers


def _time(fn, repeat: int) -> tuple[float, float]:
    """(median wall ms, minimum process-CPU ms) of ``repeat`` calls after one warm-up call.

    On a machine shared with other jobs, single-thread CPU time is the steadier number.
    """
    fn()
    ts, cs = [], []
    for _ in range(repeat):
        c0 = time.process_time()
        t0 = time.perf_counter()
        fn()
        ts.append(time.perf_counter() - t0)
        cs.append(time.process_time() - c0)
    return statistics.median(ts) * 1000.0, min(cs) * 1000.0


def _naive_kernel_map(coords, kernel) -> KernelMap:
    """One exact lookup (searchsorted) per kernel offset, no mirroring: the baseline."""
    offsets = kernel_offsets(kernel, coords.stride)
    ins, outs, bounds = [], [], [0]
    for d in key_delta(offsets).tolist():
        j = coords.lookup(coords.keys + d)
        hit = j >= 0
        outs.append(torch.nonzero(hit)[:, 0])
        ins.append(j[hit])
        bounds.append(bounds[-1] + int(hit.sum()))
    return KernelMap(torch.cat(ins), torch.cat(outs), bounds, len(coords), len(coords))


def _bench_one(sub: torch.Tensor, repeat: int) -> dict:
    """Kernel map, forward and forward+backward of one 3x3x3 32->32 conv on coordinates ``sub``."""
    kernel = (3, 3, 3, 1)
    t_km = _time(lambda: submanifold_kernel_map(Coords(sub.clone(), 1), kernel), repeat)
    t_km_naive = _time(lambda: _naive_kernel_map(Coords(sub.clone(), 1), kernel), repeat)
    coords = Coords(sub.clone(), 1)
    km = submanifold_kernel_map(coords, kernel)
    km._matrix("out", torch.float32)
    km._matrix("in", torch.float32)
    g = torch.Generator().manual_seed(1)
    x = torch.randn(len(coords), 32, generator=g)
    w = torch.randn(27, 32, 32, generator=g) * 0.05
    with torch.no_grad():
        t_fwd = _time(lambda: sparse_conv(x, w, km), repeat)
        t_fwd_naive = _time(lambda: sparse_conv_naive(x, w, km), repeat)
    xg = x.clone().requires_grad_(True)
    wg = w.clone().requires_grad_(True)

    def fb(fn) -> None:
        xg.grad = None
        wg.grad = None
        fn(xg, wg, km).sum().backward()

    return dict(
        voxels=len(coords),
        pairs=km.num_pairs,
        km=t_km,
        km_naive=t_km_naive,
        fwd=t_fwd,
        fwd_naive=t_fwd_naive,
        fb=_time(lambda: fb(sparse_conv), repeat),
        fb_naive=_time(lambda: fb(sparse_conv_naive), repeat),
    )


def bench_conv(points: np.ndarray, targets: list[int], repeat: int) -> list[dict]:
    """One conv at several voxel counts: the voxels nearest the centre of the scene (a contiguous,
    real-looking set; the whole scene when it has fewer)."""
    c_all, _ = quantize_points(points, 0.1)
    rows = []
    for target in targets:
        if target < len(c_all):
            xy = c_all.coords[:, 1:3].double()
            idx = torch.argsort(xy.norm(dim=1))[:target].sort().values
            sub = c_all.coords[idx]
        else:
            sub = c_all.coords
        rows.append(_bench_one(sub, repeat))
    return rows


CONFIGS = {
    "default": {},  # the authors' design: a residual block in every decoder stage
    "light": {"decoder_convs": (1, 1, 1, 0)},  # one conv per decoder stage, a domain-axis conv at the finest
}


def bench_network(scan: np.ndarray, map_points: np.ndarray, voxel: float, repeat: int) -> dict:
    """Per-frame costs of the default network and the light-decoder variant on one input, interleaved."""
    res: dict = {}
    nets = {}
    for name, kw in CONFIGS.items():
        torch.manual_seed(0)
        net = ChangeNet(ChangeNetConfig(voxel_size=voxel, **kw)).eval()
        nets[name] = (net, net.fused())
    inp = build_input(scan, map_points, voxel)
    res["voxels"] = inp.num_voxels
    res["map_voxels"] = inp.n_map
    res["scan_voxels"] = inp.num_voxels - inp.n_map
    res["scan_points"] = len(scan)
    with torch.inference_mode():
        net, fused = nets["default"]
        res["build_input"] = _time(lambda: build_input(scan, map_points, voxel), repeat)
        # Uncached: a new input each call, so kernel maps are rebuilt (the whole per-frame cost).
        res["uncached_fused"] = _time(lambda: fused(build_input(scan, map_points, voxel)), repeat)
        caches = {}
        for name, (_, f) in nets.items():
            t0 = time.perf_counter()
            caches[name] = MapCache(f, map_points)
            res[f"{name}_cache_build"] = ((time.perf_counter() - t0) * 1000.0, float("nan"))
        # Interleave the variants, so load changes on this shared machine hit them alike.
        for backend in ("torch", "auto"):
            set_backend(backend)
            try:
                runs: dict[str, list] = {}
                for _ in range(repeat):
                    for name, (_, f) in nets.items():
                        prepared = caches[name].input(scan)
                        f(prepared)
                        runs.setdefault(f"{name}_{backend}_input", []).append(
                            _time(lambda c=caches[name]: c.input(scan), 1)
                        )
                        runs.setdefault(f"{name}_{backend}_forward", []).append(
                            _time(lambda f=f, p=prepared: f(p), 1)
                        )
                for key, vals in runs.items():
                    res[key] = (float(np.median([v[0] for v in vals])), float(min(v[1] for v in vals)))
            finally:
                set_backend("auto")
        with torch.autocast("cpu", dtype=torch.bfloat16):
            prepared = caches["default"].input(scan)
            res["default_bf16_autocast_forward"] = _time(lambda: fused(prepared), max(2, repeat // 2))
    return res


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--repeat", type=int, default=5)
    ap.add_argument("--quick", action="store_true", help="smaller sizes, fewer repeats")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    scan, map_points = synthetic_frame(0, 50.0)
    print(f"# sparse_conv benchmark — {datetime.date.today()} — {platform.processor() or platform.machine()}")
    load = os.getloadavg()[0]
    print(f"torch {torch.__version__}, threads {torch.get_num_threads()}, load average at start {load:.1f}\n")
    targets = [20_000, 60_000] if args.quick else [20_000, 60_000, 150_000]
    rows = bench_conv(np.concatenate([map_points, scan]), targets, args.repeat)
    print("wall ms (median); in brackets process CPU ms (best); naive = baseline, x = naive / ours (wall)\n")
    print("| voxels | pairs | kernel map | naive map | forward | naive fwd | fwd+bwd | naive fwd+bwd |")
    print("|---:|---:|---:|---:|---:|---:|---:|---:|")

    def cell(v: tuple[float, float]) -> str:
        return f"{v[0]:.1f} [{v[1]:.0f}]"

    for r in rows:
        print(
            f"| {r['voxels']:,} | {r['pairs']:,} | {cell(r['km'])} | {cell(r['km_naive'])} "
            f"({r['km_naive'][0] / r['km'][0]:.1f}x) | {cell(r['fwd'])} | {cell(r['fwd_naive'])} "
            f"({r['fwd_naive'][0] / r['fwd'][0]:.1f}x) | {cell(r['fb'])} | {cell(r['fb_naive'])} "
            f"({r['fb_naive'][0] / r['fb'][0]:.1f}x) |"
        )
    crops = {
        "0.1 m voxels, 50 m crop": (0.1, scan, map_points),
        "0.1 m voxels, 30 m crop": (
            0.1,
            scan,
            map_points[np.linalg.norm(map_points[:, :2] - [1.0, 0.5], axis=1) < 30],
        ),
        "0.2 m voxels (the shipped model's), 50 m crop": (0.2, scan, map_points),
    }
    for title, (voxel, s, m) in crops.items():
        r = bench_network(s, m, voxel, args.repeat)
        print(
            f"\nnetwork, {title}: {r['scan_points']:,} scan points -> {r['scan_voxels']:,} scan voxels + "
            f"{r['map_voxels']:,} map voxels = {r['voxels']:,}"
        )
        print(
            f"- default, build_input {cell(r['build_input'])}; "
            f"uncached (build_input + forward) {cell(r['uncached_fused'])}"
        )
        for name in CONFIGS:
            print(f"- {name}: MapCache build {r[name + '_cache_build'][0]:.0f} ms")
        print(
            "\n| network | backend | forward ms | per 100k voxels | scan-side input ms | per frame ms "
            "| forward vs default |"
        )
        print("|---|---|---:|---:|---:|---:|---:|")
        for backend in ("torch", "auto"):
            base = r[f"default_{backend}_forward"][0]
            for name in CONFIGS:
                fw, inp = r[f"{name}_{backend}_forward"], r[f"{name}_{backend}_input"]
                print(
                    f"| {name} | {backend} | {cell(fw)} | {fw[0] * 1e5 / r['voxels']:.1f} | {cell(inp)} | "
                    f"{fw[0] + inp[0]:.1f} | {fw[0] / base:.2f} |"
                )
        print(f"- default, bf16 autocast forward (torch path): {cell(r['default_bf16_autocast_forward'])}")


if __name__ == "__main__":
    main()
