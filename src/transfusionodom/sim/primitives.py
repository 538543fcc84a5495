"""Ray / primitive intersections of the simulator's world (numba, inlined into :mod:`.raycast`'s kernel).

``p`` is one primitive row of the (P, 12) array described in :mod:`.raycast`; the ray starts at
(ox, oy, oz) with unit direction (dx, dy, dz). Hits closer than :data:`EPS` are misses.
"""

from __future__ import annotations

import math

import numba as nb

EPS = 1e-6


@nb.njit(cache=True, inline="always")
def hash3(x, y, z):
    """A pseudo-random number in [0, 1) of three numbers (the foliage texture)."""
    v = math.sin(x * 12.9898 + y * 78.233 + z * 37.719) * 43758.5453
    return v - math.floor(v)


@nb.njit(cache=True, inline="always")
def ray_box(p, ox, oy, oz, dx, dy, dz):
    """(t, nx, ny, nz, u, w): entry distance, world normal, face coordinates; t = -1 on a miss."""
    c, s = p[7], p[8]
    lx = c * (ox - p[1]) + s * (oy - p[2])
    ly = -s * (ox - p[1]) + c * (oy - p[2])
    ldx = c * dx + s * dy
    ldy = -s * dx + c * dy
    tmin = -1e30
    tmax = 1e30
    axis = -1
    sign = 0.0
    # x slab
    if abs(ldx) < 1e-12:
        if lx < -p[5] or lx > p[5]:
            return -1.0, 0.0, 0.0, 0.0, 0.0, 0.0
    else:
        t1 = (-p[5] - lx) / ldx
        t2 = (p[5] - lx) / ldx
        sg = -1.0
        if t1 > t2:
            t1, t2 = t2, t1
            sg = 1.0
        if t1 > tmin:
            tmin, axis, sign = t1, 0, sg
        if t2 < tmax:
            tmax = t2
    if abs(ldy) < 1e-12:
        if ly < -p[6] or ly > p[6]:
            return -1.0, 0.0, 0.0, 0.0, 0.0, 0.0
    else:
        t1 = (-p[6] - ly) / ldy
        t2 = (p[6] - ly) / ldy
        sg = -1.0
        if t1 > t2:
            t1, t2 = t2, t1
            sg = 1.0
        if t1 > tmin:
            tmin, axis, sign = t1, 1, sg
        if t2 < tmax:
            tmax = t2
    if abs(dz) < 1e-12:
        if oz < p[3] or oz > p[4]:
            return -1.0, 0.0, 0.0, 0.0, 0.0, 0.0
    else:
        t1 = (p[3] - oz) / dz
        t2 = (p[4] - oz) / dz
        sg = -1.0
        if t1 > t2:
            t1, t2 = t2, t1
            sg = 1.0
        if t1 > tmin:
            tmin, axis, sign = t1, 2, sg
        if t2 < tmax:
            tmax = t2
    if tmin > tmax or tmin <= EPS:
        return -1.0, 0.0, 0.0, 0.0, 0.0, 0.0
    hz = oz + tmin * dz - p[3]
    if axis == 0:
        return tmin, sign * c, sign * s, 0.0, ly + tmin * ldy, hz
    if axis == 1:
        return tmin, -sign * s, sign * c, 0.0, lx + tmin * ldx, hz
    return tmin, 0.0, 0.0, sign, lx + tmin * ldx, -1.0  # roof


@nb.njit(cache=True, inline="always")
def ray_cylinder(p, ox, oy, oz, dx, dy, dz):
    """(t, nx, ny, nz): entry distance through the side or the top disc and the world normal; t = -1 on a miss."""
    lx = ox - p[1]
    ly = oy - p[2]
    r = p[5]
    a = dx * dx + dy * dy
    best = -1.0
    nx = 0.0
    ny = 0.0
    nz = 0.0
    if a > 1e-12:
        b = lx * dx + ly * dy
        cc = lx * lx + ly * ly - r * r
        disc = b * b - a * cc
        if disc >= 0.0:
            t = (-b - math.sqrt(disc)) / a
            if t > EPS:
                z = oz + t * dz
                if p[3] <= z <= p[4]:
                    best = t
                    nx = (lx + t * dx) / r
                    ny = (ly + t * dy) / r
    if dz < -1e-12 and oz > p[4]:
        t = (p[4] - oz) / dz
        if best < 0.0 or t < best:
            hx = lx + t * dx
            hy = ly + t * dy
            if hx * hx + hy * hy <= r * r:
                best = t
                nx, ny, nz = 0.0, 0.0, 1.0
    return best, nx, ny, nz


@nb.njit(cache=True, inline="always")
def ray_sphere(p, ox, oy, oz, dx, dy, dz):
    """(t, nx, ny, nz): entry distance and the world normal; t = -1 on a miss."""
    lx = ox - p[1]
    ly = oy - p[2]
    lz = oz - p[3]
    r = p[5]
    b = lx * dx + ly * dy + lz * dz
    cc = lx * lx + ly * ly + lz * lz - r * r
    disc = b * b - cc
    if disc < 0.0:
        return -1.0, 0.0, 0.0, 0.0
    t = -b - math.sqrt(disc)
    if t <= EPS:
        return -1.0, 0.0, 0.0, 0.0
    return t, (lx + t * dx) / r, (ly + t * dy) / r, (lz + t * dz) / r
