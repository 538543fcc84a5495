"""Vectorised ray casting against the simulator's world (numba, parallel over rays).

The world (see :mod:`.world`) is a height-field ground on a regular grid plus a list of
primitives, one row each in a (P, 12) float64 array::

    0 kind (KIND_BOX | KIND_CYLINDER | KIND_SPHERE; their ray intersections: :mod:`.primitives`)
    1 cx, 2 cy          centre in the world xy plane (m)
    3 z0, 4 z1          bottom and top (m); sphere: 3 = centre z
    5 hx (box half length along its own x) | radius (cylinder, sphere)
    6 hy (box half width)
    7 cos(yaw), 8 sin(yaw)   box orientation about z
    9 albedo (LiDAR reflectance of the bare surface, 0..1)
    10 texture (0 plain, 1 facade with windows, 2 foliage)
    11 bounding radius of the footprint in xy (m), used for culling

Each call culls the primitives to those within range and sorts them into azimuth bins
around the ray origin (a primitive's bin range covers its bounding circle), so a ray only
tests the few primitives in its own bin. The ground is found by ray marching over a block
pyramid (blocks whose highest point lies below the ray are skipped; inside the others the
step is bounded by the local slope so it does not pass the surface) and bisection. Every ray is independent, so the result does not depend on
the number of threads.
"""

from __future__ import annotations

import math

import numba as nb
import numpy as np

from transfusionodom.sim.primitives import hash3, ray_box, ray_cylinder, ray_sphere

KIND_MISS, KIND_GROUND, KIND_BOX, KIND_CYLINDER, KIND_SPHERE = 0, 1, 2, 3, 4
N_BINS = 720


@nb.njit(cache=True)
def _bins(prims, ox, oy, max_range, nbins, pad):
    """CSR lists (start (nbins+1,), items) of the primitives whose footprint may meet each azimuth bin.

    ``pad`` (m) widens every footprint's bounding circle: a ray that leaves from within ``pad`` of
    (ox, oy) in xy then still finds every primitive it can meet in the bin of its direction.
    """
    n = prims.shape[0]
    lo = np.zeros(n, np.int64)
    hi = np.full(n, -1, np.int64)
    two_pi = 2.0 * math.pi
    for i in range(n):
        dx = prims[i, 1] - ox
        dy = prims[i, 2] - oy
        r = prims[i, 11] + pad
        d = math.sqrt(dx * dx + dy * dy)
        if d - r > max_range:
            continue
        if d <= r + 1e-3:
            lo[i] = 0
            hi[i] = nbins - 1
            continue
        a = math.atan2(dy, dx)
        h = math.asin(r / d)
        b0 = int(math.floor((a - h + math.pi) / two_pi * nbins)) - 1
        b1 = int(math.floor((a + h + math.pi) / two_pi * nbins)) + 1
        if b1 - b0 >= nbins - 1:
            b0 = 0
            b1 = nbins - 1
        lo[i] = b0
        hi[i] = b1
    counts = np.zeros(nbins + 1, np.int64)
    for i in range(n):
        for b in range(lo[i], hi[i] + 1):
            counts[(b % nbins) + 1] += 1
    start = np.cumsum(counts)
    fill = start[:-1].copy()
    items = np.empty(start[-1], np.int64)
    for i in range(n):
        for b in range(lo[i], hi[i] + 1):
            bb = b % nbins
            items[fill[bb]] = i
            fill[bb] += 1
    return start, items


@nb.njit(cache=True, inline="always")
def _height(h, x, y, gx0, gy0, cell):
    ny, nx = h.shape
    fx = (x - gx0) / cell
    fy = (y - gy0) / cell
    if fx < 0.0:
        fx = 0.0
    if fy < 0.0:
        fy = 0.0
    if fx > nx - 1.000001:
        fx = nx - 1.000001
    if fy > ny - 1.000001:
        fy = ny - 1.000001
    ix = int(fx)
    iy = int(fy)
    ax = fx - ix
    ay = fy - iy
    h00 = h[iy, ix]
    h01 = h[iy, ix + 1]
    h10 = h[iy + 1, ix]
    h11 = h[iy + 1, ix + 1]
    return (h00 * (1.0 - ax) + h01 * ax) * (1.0 - ay) + (h10 * (1.0 - ax) + h11 * ax) * ay


@nb.njit(cache=True, inline="always")
def _refine(ox, oy, oz, dx, dy, dz, a, b, fa, fb, h, gx0, gy0, cell):
    """Root of f(t) = z_ray - h in [a, b] with f(a) > 0 >= f(b): Illinois false position."""
    side = 0
    m = b
    for _ in range(12):
        m = (a * fb - b * fa) / (fb - fa)
        fm = oz + m * dz - _height(h, ox + m * dx, oy + m * dy, gx0, gy0, cell)
        if abs(fm) < 2e-5 or b - a < 1e-4:
            return m
        if fm > 0.0:
            a, fa = m, fm
            if side == 1:
                fb *= 0.5
            side = 1
        else:
            b, fb = m, fm
            if side == -1:
                fa *= 0.5
            side = -1
    return m


@nb.njit(cache=True, inline="always")
def _slope(h, x, y, gx0, gy0, cell):
    """(dh/dx, dh/dy) of the bilinear height field at (x, y)."""
    ny, nx = h.shape
    fx = min(max((x - gx0) / cell, 0.0), nx - 1.000001)
    fy = min(max((y - gy0) / cell, 0.0), ny - 1.000001)
    ix = int(fx)
    iy = int(fy)
    ax = fx - ix
    ay = fy - iy
    h00 = h[iy, ix]
    h01 = h[iy, ix + 1]
    h10 = h[iy + 1, ix]
    h11 = h[iy + 1, ix + 1]
    gx = ((h01 - h00) * (1.0 - ay) + (h11 - h10) * ay) / cell
    gy = ((h10 - h00) * (1.0 - ax) + (h11 - h01) * ax) / cell
    return gx, gy


@nb.njit(cache=True)
def _ground(ox, oy, oz, dx, dy, dz, tmax, h, gx0, gy0, cell, bmax, blip, bsize):
    """First t in (0, tmax] where the ray meets the height field, or -1.

    The ray is walked in segments whose xy length is at most one block (``bsize`` cells);
    every point of such a segment lies in the 3 x 3 blocks around its start, whose highest
    ground ``bmax`` and steepest slope ``blip`` bound the terrain. A segment that stays above
    ``bmax`` is skipped; otherwise it is marched with steps that cannot pass the surface
    (``f / (L |d_xy| - d_z)``, at least a few cm growing with range) and the crossing is
    refined by bisection.
    """
    dxy = math.sqrt(dx * dx + dy * dy)
    nby, nbx = bmax.shape
    blen = bsize * cell
    t = 0.0
    seg = blen / dxy if dxy > 1e-9 else 1e30
    for _ in range(10000):
        if t >= tmax:
            return -1.0
        x = ox + t * dx
        y = oy + t * dy
        bx = int((x - gx0) / blen)
        by = int((y - gy0) / blen)
        bx = min(max(bx, 0), nbx - 1)
        by = min(max(by, 0), nby - 1)
        tb = min(t + seg, tmax)
        za = oz + t * dz
        zb = oz + tb * dz
        top = bmax[by, bx]
        if za > top and zb > top:
            if dz >= 0.0 and za > top + 1e3:
                return -1.0
            t = tb
            continue
        denom = blip[by, bx] * dxy - dz
        if denom <= 1e-9:
            t = tb  # the ray climbs faster than this terrain can
            continue
        f = za - _height(h, x, y, gx0, gy0, cell)
        if f <= 0.0:
            return t if t > 0.0 else -1.0
        while True:
            step = f / denom
            mn = 0.05 + 0.005 * t
            if step < mn:
                step = mn
            tn = t + step
            if tn > tb:
                tn = tb
            fn = oz + tn * dz - _height(h, ox + tn * dx, oy + tn * dy, gx0, gy0, cell)
            if fn <= 0.0:
                return _refine(ox, oy, oz, dx, dy, dz, t, tn, f, fn, h, gx0, gy0, cell)
            t, f = tn, fn
            if t >= tb:
                break
    return -1.0


@nb.njit(parallel=True, cache=True)
def _cast_kernel(origins, dirs, prims, start, items, nbins, hgrid, rgrid, gx0, gy0, cell, bmax, blip, bsize,
                 max_range, out_t, out_n, out_alb, out_kind, out_idx):
    two_pi = 2.0 * math.pi
    stride = 1 if origins.shape[0] > 1 else 0
    for i in nb.prange(dirs.shape[0]):
        o = i * stride
        ox, oy, oz = origins[o, 0], origins[o, 1], origins[o, 2]
        dx, dy, dz = dirs[i, 0], dirs[i, 1], dirs[i, 2]
        b = int(math.floor((math.atan2(dy, dx) + math.pi) / two_pi * nbins))
        if b < 0:
            b = 0
        if b >= nbins:
            b = nbins - 1
        tbest = max_range
        kind = KIND_MISS
        idx = -1
        nx = 0.0
        ny = 0.0
        nz = 0.0
        alb = 0.0
        for k in range(start[b], start[b + 1]):
            j = items[k]
            p = prims[j]
            pk = int(p[0])
            if pk == KIND_BOX:
                t, a1, a2, a3, u, w = ray_box(p, ox, oy, oz, dx, dy, dz)
                if t > 0.0 and t < tbest:
                    tbest, kind, idx, nx, ny, nz = t, KIND_BOX, j, a1, a2, a3
                    alb = p[9]
                    if p[10] == 1.0 and w >= 0.0:  # facade: dark glass windows on a grid
                        fu = (u + 100.0) % 3.0
                        fw = w % 3.2
                        if 0.7 < fu < 2.3 and 1.0 < fw < 2.5 and w > 0.8:
                            alb = 0.06
            elif pk == KIND_CYLINDER:
                t, a1, a2, a3 = ray_cylinder(p, ox, oy, oz, dx, dy, dz)
                if t > 0.0 and t < tbest:
                    tbest, kind, idx, nx, ny, nz = t, KIND_CYLINDER, j, a1, a2, a3
                    alb = p[9]
            else:
                t, a1, a2, a3 = ray_sphere(p, ox, oy, oz, dx, dy, dz)
                if t > 0.0 and t < tbest:
                    tbest, kind, idx, nx, ny, nz = t, KIND_SPHERE, j, a1, a2, a3
                    alb = p[9]
                    if p[10] == 2.0:
                        hx = ox + t * dx
                        hy = oy + t * dy
                        hz = oz + t * dz
                        alb = p[9] * (0.6 + 0.8 * hash3(math.floor(hx * 3.0), math.floor(hy * 3.0),
                                                         math.floor(hz * 3.0)))
        tg = _ground(ox, oy, oz, dx, dy, dz, tbest, hgrid, gx0, gy0, cell, bmax, blip, bsize)
        if tg > 0.0:
            tbest = tg
            kind = KIND_GROUND
            idx = -1
            x = ox + tg * dx
            y = oy + tg * dy
            gxd, gyd = _slope(hgrid, x, y, gx0, gy0, cell)
            nn = math.sqrt(gxd * gxd + gyd * gyd + 1.0)
            nx, ny, nz = -gxd / nn, -gyd / nn, 1.0 / nn
            alb = _height(rgrid, x, y, gx0, gy0, cell)
        if kind == KIND_MISS:
            tbest = np.inf
        out_t[i] = tbest
        out_n[i, 0] = nx
        out_n[i, 1] = ny
        out_n[i, 2] = nz
        out_alb[i] = alb
        out_kind[i] = kind
        out_idx[i] = idx


def cast_rays(world, origin: np.ndarray, dirs: np.ndarray, max_range: float) -> dict[str, np.ndarray]:
    """Cast rays from ``origin`` along unit ``dirs`` (N, 3), both in the world frame.

    ``origin`` is one point (3,) for every ray, or one per ray (N, 3) (a rotating sweep: each
    column leaves from the sensor's position at its own time). Per-ray origins are binned around
    their mean with every footprint widened by their largest xy distance from it, so the result
    is exact either way.

    Returns ``t`` (N,) distance in metres (inf: no hit within ``max_range``), ``normal`` (N, 3)
    world-frame surface normal, ``albedo`` (N,) bare reflectance 0..1, ``kind`` (N,) int8
    (KIND_*), ``index`` (N,) primitive row (-1 for ground and misses).
    """
    origins = np.ascontiguousarray(np.atleast_2d(origin), dtype=np.float64)
    dirs = np.ascontiguousarray(dirs, dtype=np.float64)
    n = dirs.shape[0]
    if origins.shape[0] not in (1, n) or origins.shape[1] != 3:
        raise ValueError(f"cast_rays: origin must be (3,) or ({n}, 3), got {np.shape(origin)}")
    if origins.shape[0] > 1:
        c = origins.mean(axis=0)
        pad = float(np.sqrt(np.max(np.sum((origins[:, :2] - c[:2]) ** 2, axis=1)))) + 1e-6
    else:
        c, pad = origins[0], 0.0
    start, items = _bins(world.prims, c[0], c[1], float(max_range), N_BINS, pad)
    out_t = np.empty(n)
    out_n = np.empty((n, 3))
    out_alb = np.empty(n)
    out_kind = np.empty(n, np.int8)
    out_idx = np.empty(n, np.int64)
    g = world.grid
    _cast_kernel(origins, dirs, world.prims, start, items, N_BINS, g.height, g.albedo, g.x0, g.y0, g.cell,
                 g.block_max, g.block_slope, g.block, float(max_range), out_t, out_n, out_alb, out_kind, out_idx)
    return {"t": out_t, "normal": out_n, "albedo": out_alb, "kind": out_kind, "index": out_idx}
