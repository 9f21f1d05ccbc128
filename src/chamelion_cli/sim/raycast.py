# ruff: noqa: RUF046  (explicit int() keeps the numba kernels typed the same under any numba version)
"""Numba kernels: ray casting against primitives through a uniform 2D grid, and point-to-surface distance.

Why not a library: Open3D's RaycastingScene (Embree) casts faster per ray (about 3x on the same
scene, ``bench/simulate.py``), but it takes triangle meshes only (every cylinder and cone
tessellated: millimetre errors on drums and poles), needs a BVH rebuild to move the pedestrians
each scan, and its multi-threaded BVH build gives no bit-for-bit promise for rays that graze shared
triangle edges. These kernels are exact for our three primitive kinds, per-ray independent (so
``prange`` gives the same bits for any thread count), share their grid with the point-to-surface
distances that the ground-truth rules need, and meet the speed target (>= 20 scans/s for 32k rays).

Primitive layout (one float64 row of ``PARAM_WIDTH`` per primitive; the codes are in
:mod:`chamelion_cli.sim.codes`):

- ``BOX`` (oriented box): ``cx cy cz hx hy hz`` then the 3x3 rotation (local -> world) row-major.
- ``REV`` (vertical solid of revolution, capped cylinder or cone frustum):
  ``cx cy z0 z1 r0 r1`` (radius ``r0`` at ``z0``, ``r1`` at ``z1``).

The ground is a height field on the grid's own cells (two triangles per cell).
One module on purpose, though long: the kernels call and inline one another and are read
together. This module imports numba at import time; :mod:`chamelion_cli.sim.world` imports it
lazily. Only the box test and the dispatch are force-inlined (numba IR inlining): measured 25 % less CPU per
scan for ~10 s more compile time; inlining every helper cost ~50 s more compile for ~15 % more.
"""

from __future__ import annotations

import math

import numpy as np
from numba import prange

from chamelion_cli.geometry._jit import njit_cached
from chamelion_cli.sim.codes import BOX, GROUND, MISS

SUPER = 8  # cells per side of the coarse blocks that rays skip when passing above them

_EPS = 1e-9


@njit_cached(inline="always")
def _hit_box(ox, oy, oz, dx, dy, dz, p, tmax):
    """Nearest hit in (eps, tmax) of a ray with an oriented box: (t, |cos incidence|); t=inf on miss."""
    rx = ox - p[0]
    ry = oy - p[1]
    rz = oz - p[2]
    # local = R^T (o - c); R row-major at p[6:15]
    lo0 = p[6] * rx + p[9] * ry + p[12] * rz
    lo1 = p[7] * rx + p[10] * ry + p[13] * rz
    lo2 = p[8] * rx + p[11] * ry + p[14] * rz
    ld0 = p[6] * dx + p[9] * dy + p[12] * dz
    ld1 = p[7] * dx + p[10] * dy + p[13] * dz
    ld2 = p[8] * dx + p[11] * dy + p[14] * dz
    t0 = -math.inf
    t1 = math.inf
    c0 = 0.0
    c1 = 0.0
    for a in range(3):
        if a == 0:
            lo, ld, h = lo0, ld0, p[3]
        elif a == 1:
            lo, ld, h = lo1, ld1, p[4]
        else:
            lo, ld, h = lo2, ld2, p[5]
        if abs(ld) < 1e-12:
            if abs(lo) > h:
                return math.inf, 0.0
            continue
        inv = 1.0 / ld
        ta = (-h - lo) * inv
        tb = (h - lo) * inv
        if ta > tb:
            ta, tb = tb, ta
        if ta > t0:
            t0 = ta
            c0 = abs(ld)
        if tb < t1:
            t1 = tb
            c1 = abs(ld)
        if t0 > t1:
            return math.inf, 0.0
    if t0 > _EPS:
        if t0 < tmax:
            return t0, c0
        return math.inf, 0.0
    # origin inside the box: the surface is met on the way out
    if _EPS < t1 < tmax:
        return t1, c1
    return math.inf, 0.0


@njit_cached()
def _hit_rev(ox, oy, oz, dx, dy, dz, p, tmax):
    """Nearest hit in (eps, tmax) of a ray with a capped vertical cone frustum / cylinder."""
    px = ox - p[0]
    py = oy - p[1]
    pz = oz - p[2]
    hgt = p[3] - p[2]
    r0 = p[4]
    r1 = p[5]
    k = (r1 - r0) / hgt
    q = r0 + k * pz
    a = dx * dx + dy * dy - k * k * dz * dz
    b = 2.0 * (px * dx + py * dy - k * dz * q)
    c = px * px + py * py - q * q
    best = tmax
    cosv = 0.0
    found = False
    if abs(a) > 1e-12:
        disc = b * b - 4.0 * a * c
        if disc >= 0.0:
            s = math.sqrt(disc)
            for sgn in (-1.0, 1.0):
                t = (-b + sgn * s) / (2.0 * a)
                if _EPS < t < best:
                    z = pz + t * dz
                    if 0.0 <= z <= hgt and q + k * t * dz >= 0.0:
                        hx = px + t * dx
                        hy = py + t * dy
                        rr = math.sqrt(hx * hx + hy * hy)
                        if rr > 1e-12:
                            nd = (hx * dx + hy * dy) / rr - k * dz
                            cosv = abs(nd) / math.sqrt(1.0 + k * k)
                        else:
                            cosv = abs(dz)
                        best = t
                        found = True
    elif abs(b) > 1e-12:
        t = -c / b
        if _EPS < t < best:
            z = pz + t * dz
            if 0.0 <= z <= hgt and q + k * t * dz >= 0.0:
                best = t
                cosv = 0.5
                found = True
    if abs(dz) > 1e-12:
        for cap in range(2):
            zc = 0.0 if cap == 0 else hgt
            rc = r0 if cap == 0 else r1
            if rc <= 0.0:
                continue
            t = (zc - pz) / dz
            if _EPS < t < best:
                hx = px + t * dx
                hy = py + t * dy
                if hx * hx + hy * hy <= rc * rc:
                    best = t
                    cosv = abs(dz)
                    found = True
    if found:
        return best, cosv
    return math.inf, 0.0


@njit_cached(inline="always")
def _hit_prim(kind, ox, oy, oz, dx, dy, dz, p, tmax):
    if kind == BOX:
        return _hit_box(ox, oy, oz, dx, dy, dz, p, tmax)
    return _hit_rev(ox, oy, oz, dx, dy, dz, p, tmax)


@njit_cached()
def _hit_tri(ox, oy, oz, dx, dy, dz, ax, ay, az, bx, by, bz, cx, cy, cz, tmax):
    """Moeller-Trumbore ray/triangle: (t, |cos incidence|), t=inf on miss."""
    e1x = bx - ax
    e1y = by - ay
    e1z = bz - az
    e2x = cx - ax
    e2y = cy - ay
    e2z = cz - az
    pvx = dy * e2z - dz * e2y
    pvy = dz * e2x - dx * e2z
    pvz = dx * e2y - dy * e2x
    det = e1x * pvx + e1y * pvy + e1z * pvz
    if abs(det) < 1e-14:
        return math.inf, 0.0
    inv = 1.0 / det
    tx = ox - ax
    ty = oy - ay
    tz = oz - az
    u = (tx * pvx + ty * pvy + tz * pvz) * inv
    if u < 0.0 or u > 1.0:
        return math.inf, 0.0
    qx = ty * e1z - tz * e1y
    qy = tz * e1x - tx * e1z
    qz = tx * e1y - ty * e1x
    v = (dx * qx + dy * qy + dz * qz) * inv
    if v < 0.0 or u + v > 1.0:
        return math.inf, 0.0
    t = (e2x * qx + e2y * qy + e2z * qz) * inv
    if t <= _EPS or t >= tmax:
        return math.inf, 0.0
    nx = e1y * e2z - e1z * e2y
    ny = e1z * e2x - e1x * e2z
    nz = e1x * e2y - e1y * e2x
    nn = math.sqrt(nx * nx + ny * ny + nz * nz)
    return t, abs(nx * dx + ny * dy + nz * dz) / nn


@njit_cached()
def _hit_ground_cell(ox, oy, oz, dx, dy, dz, ix, iy, gx0, gy0, cs, gh, tmax):
    x0 = gx0 + ix * cs
    y0 = gy0 + iy * cs
    x1 = x0 + cs
    y1 = y0 + cs
    h00 = gh[ix, iy]
    h10 = gh[ix + 1, iy]
    h01 = gh[ix, iy + 1]
    h11 = gh[ix + 1, iy + 1]
    t, c = _hit_tri(ox, oy, oz, dx, dy, dz, x0, y0, h00, x1, y0, h10, x1, y1, h11, tmax)
    if t < tmax:
        tmax = t
    t2, c2 = _hit_tri(ox, oy, oz, dx, dy, dz, x0, y0, h00, x1, y1, h11, x0, y1, h01, tmax)
    if t2 < t:
        return t2, c2
    return t, c


@njit_cached()
def _meets_aabb(ox, oy, oz, dx, dy, dz, b, tmax):
    """Whether the ray meets the box ``b`` = (xmin, ymin, zmin, xmax, ymax, zmax) before ``tmax``."""
    t0 = 0.0
    t1 = tmax
    for a in range(3):
        if a == 0:
            o, d = ox, dx
        elif a == 1:
            o, d = oy, dy
        else:
            o, d = oz, dz
        lo = b[a]
        hi = b[a + 3]
        if abs(d) < 1e-12:
            if o < lo or o > hi:
                return False
            continue
        ta = (lo - o) / d
        tb = (hi - o) / d
        if ta > tb:
            ta, tb = tb, ta
        t0 = max(t0, ta)
        t1 = min(t1, tb)
        if t0 > t1:
            return False
    return True


@njit_cached(parallel=True)
def cast_rays(
    origins,
    dirs,
    tmax,
    gx0,
    gy0,
    cs,
    nx,
    ny,
    zlo,
    zhi,
    cell_start,
    cell_items,
    cell_zmax,
    ground_zmax,
    sb_zmax,
    kinds,
    params,
    ground,
    has_ground,
    dyn_kinds,
    dyn_params,
    dyn_box,
    dyn_start,
    out_t,
    out_hit,
    out_cos,
):
    """Cast every ray (unit ``dirs``) from ``origins`` up to ``tmax``.

    Writes per ray the hit distance (inf on miss), the hit code (static primitive index,
    ``n_static + k`` for dynamic primitive ``k``, ``GROUND``, or ``MISS``) and |cos incidence|.
    Static primitives are found through the grid. The few dynamic ones come in groups (one per
    agent: rows ``dyn_start[g]:dyn_start[g+1]`` inside the axis-aligned box ``dyn_box[g]``); a
    ray tests a group's rows only when it meets the group's box before its current nearest hit.
    """
    n = origins.shape[0]
    n_static = kinds.shape[0]
    gx1 = gx0 + nx * cs
    gy1 = gy0 + ny * cs
    for r in prange(n):
        ox = origins[r, 0]
        oy = origins[r, 1]
        oz = origins[r, 2]
        dx = dirs[r, 0]
        dy = dirs[r, 1]
        dz = dirs[r, 2]
        best = tmax
        hit = MISS
        bcos = 0.0
        # clip the ray to the grid box (xy) and the world's z slab
        te = 0.0
        tx = tmax
        ok = True
        for a in range(3):
            if a == 0:
                o, d, lo, hi = ox, dx, gx0, gx1
            elif a == 1:
                o, d, lo, hi = oy, dy, gy0, gy1
            else:
                o, d, lo, hi = oz, dz, zlo, zhi
            if abs(d) < 1e-12:
                if o < lo or o > hi:
                    ok = False
            else:
                ta = (lo - o) / d
                tb = (hi - o) / d
                if ta > tb:
                    ta, tb = tb, ta
                if ta > te:
                    te = ta
                if tb < tx:
                    tx = tb
        if ok and te < tx:
            sx = ox + dx * te
            sy = oy + dy * te
            ix = int(math.floor((sx - gx0) / cs))
            iy = int(math.floor((sy - gy0) / cs))
            ix = min(max(ix, 0), nx - 1)
            iy = min(max(iy, 0), ny - 1)
            if dx > 1e-12:
                stx = 1
                tnx = (gx0 + (ix + 1) * cs - ox) / dx
                tdx = cs / dx
            elif dx < -1e-12:
                stx = -1
                tnx = (gx0 + ix * cs - ox) / dx
                tdx = -cs / dx
            else:
                stx = 0
                tnx = math.inf
                tdx = math.inf
            if dy > 1e-12:
                sty = 1
                tny = (gy0 + (iy + 1) * cs - oy) / dy
                tdy = cs / dy
            elif dy < -1e-12:
                sty = -1
                tny = (gy0 + iy * cs - oy) / dy
                tdy = -cs / dy
            else:
                sty = 0
                tny = math.inf
                tdy = math.inf
            tcur = te
            sb_seen = -1
            while True:
                tce = min(tnx, tny, tx)
                za = oz + dz * tcur
                sbx = ix // SUPER
                sby = iy // SUPER
                sb = sbx * sb_zmax.shape[1] + sby
                if sb != sb_seen:
                    # entering a superblock of SUPER x SUPER cells: if the ray stays above all
                    # its contents, jump straight to where it leaves the superblock
                    sb_seen = sb
                    if dx > 1e-12:
                        tsx = (gx0 + min((sbx + 1) * SUPER, nx) * cs - ox) / dx
                    elif dx < -1e-12:
                        tsx = (gx0 + sbx * SUPER * cs - ox) / dx
                    else:
                        tsx = math.inf
                    if dy > 1e-12:
                        tsy = (gy0 + min((sby + 1) * SUPER, ny) * cs - oy) / dy
                    elif dy < -1e-12:
                        tsy = (gy0 + sby * SUPER * cs - oy) / dy
                    else:
                        tsy = math.inf
                    tsb = min(tsx, tsy, tx)
                    if min(za, oz + dz * tsb) > sb_zmax[sbx, sby]:
                        if tsb >= tx:
                            break
                        tcur = tsb
                        px = ox + dx * (tsb + 1e-9)
                        py = oy + dy * (tsb + 1e-9)
                        ix = int(math.floor((px - gx0) / cs))
                        iy = int(math.floor((py - gy0) / cs))
                        if ix < 0 or ix >= nx or iy < 0 or iy >= ny:
                            break
                        if dx > 1e-12:
                            tnx = (gx0 + (ix + 1) * cs - ox) / dx
                        elif dx < -1e-12:
                            tnx = (gx0 + ix * cs - ox) / dx
                        if dy > 1e-12:
                            tny = (gy0 + (iy + 1) * cs - oy) / dy
                        elif dy < -1e-12:
                            tny = (gy0 + iy * cs - oy) / dy
                        continue
                zb = oz + dz * tce
                zmin = min(za, zb)
                if zmin <= cell_zmax[ix, iy]:
                    if has_ground and zmin <= ground_zmax[ix, iy]:
                        t, c = _hit_ground_cell(ox, oy, oz, dx, dy, dz, ix, iy, gx0, gy0, cs, ground, best)
                        if t < best:
                            best = t
                            hit = GROUND
                            bcos = c
                    cell = ix * ny + iy
                    for j in range(cell_start[cell], cell_start[cell + 1]):
                        pi = cell_items[j]
                        t, c = _hit_prim(kinds[pi], ox, oy, oz, dx, dy, dz, params[pi], best)
                        if t < best:
                            best = t
                            hit = pi
                            bcos = c
                if best <= tce or tce >= tx:
                    break
                if tnx < tny:
                    ix += stx
                    tcur = tnx
                    tnx += tdx
                    if ix < 0 or ix >= nx:
                        break
                else:
                    iy += sty
                    tcur = tny
                    tny += tdy
                    if iy < 0 or iy >= ny:
                        break
        for g in range(dyn_box.shape[0]):
            if not _meets_aabb(ox, oy, oz, dx, dy, dz, dyn_box[g], best):
                continue
            for k in range(dyn_start[g], dyn_start[g + 1]):
                t, c = _hit_prim(dyn_kinds[k], ox, oy, oz, dx, dy, dz, dyn_params[k], best)
                if t < best:
                    best = t
                    hit = n_static + k
                    bcos = c
        if hit == MISS:
            out_t[r] = math.inf
        else:
            out_t[r] = best
        out_hit[r] = hit
        out_cos[r] = bcos


@njit_cached()
def _seg_dist(px, pz, ax, az, bx, bz):
    """Distance in 2D from (px, pz) to the segment (a, b)."""
    ux = bx - ax
    uz = bz - az
    ll = ux * ux + uz * uz
    s = 0.0
    if ll > 0.0:
        s = ((px - ax) * ux + (pz - az) * uz) / ll
        s = min(max(s, 0.0), 1.0)
    ex = px - (ax + s * ux)
    ez = pz - (az + s * uz)
    return math.sqrt(ex * ex + ez * ez)


@njit_cached()
def _dist_prim(kind, x, y, z, p):
    """Unsigned distance from a point to the surface of one primitive."""
    if kind == BOX:
        rx = x - p[0]
        ry = y - p[1]
        rz = z - p[2]
        q0 = abs(p[6] * rx + p[9] * ry + p[12] * rz) - p[3]
        q1 = abs(p[7] * rx + p[10] * ry + p[13] * rz) - p[4]
        q2 = abs(p[8] * rx + p[11] * ry + p[14] * rz) - p[5]
        m0 = max(q0, 0.0)
        m1 = max(q1, 0.0)
        m2 = max(q2, 0.0)
        outside = math.sqrt(m0 * m0 + m1 * m1 + m2 * m2)
        inside = min(max(q0, max(q1, q2)), 0.0)
        return abs(outside + inside)
    # a solid of revolution: the distance to its surface is the 2D distance from (rho, z) to
    # the profile polyline (bottom cap, side, top cap) in the half plane through the axis
    rx = x - p[0]
    ry = y - p[1]
    rho = math.sqrt(rx * rx + ry * ry)
    z0 = p[2]
    z1 = p[3]
    r0 = p[4]
    r1 = p[5]
    d = _seg_dist(rho, z, r0, z0, r1, z1)
    if r0 > 0.0:
        d = min(d, _seg_dist(rho, z, 0.0, z0, r0, z0))
    if r1 > 0.0:
        d = min(d, _seg_dist(rho, z, 0.0, z1, r1, z1))
    return d


@njit_cached()
def ground_height(xs, ys, gx0, gy0, cs, nx, ny, gh):
    """Height of the ground triangles under each (x, y); clamped to the grid's border cells."""
    out = np.empty(xs.shape[0])
    for i in range(xs.shape[0]):
        fx = (xs[i] - gx0) / cs
        fy = (ys[i] - gy0) / cs
        ix = min(max(int(math.floor(fx)), 0), nx - 1)
        iy = min(max(int(math.floor(fy)), 0), ny - 1)
        u = min(max(fx - ix, 0.0), 1.0)
        v = min(max(fy - iy, 0.0), 1.0)
        h00 = gh[ix, iy]
        h10 = gh[ix + 1, iy]
        h01 = gh[ix, iy + 1]
        h11 = gh[ix + 1, iy + 1]
        # the same split as the ray caster: triangle (00, 10, 11) where u >= v, else (00, 11, 01)
        if u >= v:
            out[i] = h00 + u * (h10 - h00) + v * (h11 - h10)
        else:
            out[i] = h00 + v * (h01 - h00) + u * (h11 - h01)
    return out


@njit_cached(parallel=True)
def surface_distance(
    points, cutoff, gx0, gy0, cs, nx, ny, cell_start, cell_items, kinds, params, ground, has_ground, out
):
    """Distance of each point to the nearest surface (ground: vertical distance), capped at ``cutoff``."""
    reach = int(math.ceil(cutoff / cs))
    for i in prange(points.shape[0]):
        x = points[i, 0]
        y = points[i, 1]
        z = points[i, 2]
        best = cutoff
        fx = (x - gx0) / cs
        fy = (y - gy0) / cs
        cx = int(math.floor(fx))
        cy = int(math.floor(fy))
        # the ground: points up to one cell outside the field (a noisy return at its very edge)
        # use the border cell's plane
        if has_ground and -1 <= cx <= nx and -1 <= cy <= ny:
            gxc = min(max(cx, 0), nx - 1)
            gyc = min(max(cy, 0), ny - 1)
            u = fx - gxc
            v = fy - gyc
            h00 = ground[gxc, gyc]
            h10 = ground[gxc + 1, gyc]
            h01 = ground[gxc, gyc + 1]
            h11 = ground[gxc + 1, gyc + 1]
            if u >= v:
                h = h00 + u * (h10 - h00) + v * (h11 - h10)
            else:
                h = h00 + v * (h01 - h00) + u * (h11 - h01)
            best = min(best, abs(z - h))
        for ix in range(max(cx - reach, 0), min(cx + reach + 1, nx)):
            for iy in range(max(cy - reach, 0), min(cy + reach + 1, ny)):
                cell = ix * ny + iy
                for j in range(cell_start[cell], cell_start[cell + 1]):
                    pi = cell_items[j]
                    d = _dist_prim(kinds[pi], x, y, z, params[pi])
                    if d < best:
                        best = d
        out[i] = best
