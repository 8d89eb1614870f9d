"""Compiled ray casting and distance queries for indoor scenes.

A scene is the union of

* an analytic **floor** (``z = 0``) and **ceiling** (``z = H``), both clipped to the
  apartment's bounding rectangle (rays leaving through a window opening see nothing);
* oriented **primitives** (boxes, capped cylinders, ellipsoids; any rotation, in practice
  yaw plus a few tilted parts) intersected by :func:`umereg.sim.raycast._intersect`, the
  same analytic routine as the outdoor simulator. They are binned into a uniform 2-D grid
  of primitive lists (:func:`umereg.sim.raycast.build_grid`) that each ray walks with a
  2-D DDA, front to back; the floor / ceiling hit bounds the walk from the start.

Everything runs in ``numba``; :func:`render_rays` is parallel (``prange``) over image rows.
"""

from __future__ import annotations

import math

import numba as nb
import numpy as np

from umereg.sim.raycast import PRIM_BOX, PRIM_CYLINDER, _dda_axis, _intersect, _slab, _to_local

INF = np.inf
HIT_FLOOR = -1
HIT_CEILING = -2
HIT_NONE = -3


@nb.njit(cache=True)
def _room_of(x, y, rooms):
    """Index of the room rectangle (``rooms`` (R, 4): xmin, xmax, ymin, ymax) holding (x, y),
    else the nearest one (points under a wall)."""
    best = 0
    bd = INF
    for r in range(rooms.shape[0]):
        dx = max(rooms[r, 0] - x, 0.0, x - rooms[r, 1])
        dy = max(rooms[r, 2] - y, 0.0, y - rooms[r, 3])
        d = dx * dx + dy * dy
        if d < bd:
            bd = d
            best = r
            if d == 0.0:
                break
    return best


@nb.njit(cache=True, inline="always")
def pixel_ray(R, xc, yc):
    """World-frame unit direction of the pixel at normalised image coordinates ``(xc, yc)``
    of a camera with rotation ``R`` (camera z forward), and ``|(xc, yc, 1)|`` (depth z of a
    point at range r along it: ``z = r / nrm``). Returns ``(dx, dy, dz, nrm)``."""
    nrm = math.sqrt(xc * xc + yc * yc + 1.0)
    ex = xc / nrm
    ey = yc / nrm
    ez = 1.0 / nrm
    return (R[0, 0] * ex + R[0, 1] * ey + R[0, 2] * ez,
            R[1, 0] * ex + R[1, 1] * ey + R[1, 2] * ez,
            R[2, 0] * ex + R[2, 1] * ey + R[2, 2] * ez, nrm)


@nb.njit(cache=True, inline="always")
def _hit_t(p, ox, oy, oz, dx, dy, dz, tmin, tmax, ptype, center, rot, half):
    """Entry distance of the ray into primitive ``p`` if in ``[tmin, tmax)``, else inf (no
    normal: the closest primitive's normal comes from ``_intersect`` once)."""
    cx = ox - center[p, 0]
    cy = oy - center[p, 1]
    cz = oz - center[p, 2]
    R = rot[p]
    olx, oly, olz = _to_local(R, cx, cy, cz)
    dlx, dly, dlz = _to_local(R, dx, dy, dz)
    hx = half[p, 0]
    hy = half[p, 1]
    hz = half[p, 2]
    typ = ptype[p]
    if typ == PRIM_BOX:
        t0, t1, axis, sgn, miss = _slab(olx, dlx, hx, -INF, INF, -1, 0, 0.0)
        if miss:
            return INF
        t0, t1, axis, sgn, miss = _slab(oly, dly, hy, t0, t1, axis, 1, sgn)
        if miss:
            return INF
        t0, t1, axis, sgn, miss = _slab(olz, dlz, hz, t0, t1, axis, 2, sgn)
        if miss:
            return INF
        if t0 > t1 or t0 < tmin or t0 >= tmax:
            return INF
        return t0
    if typ == PRIM_CYLINDER:
        aa = dlx * dlx + dly * dly
        ts0 = -INF
        ts1 = INF
        if aa < 1e-14:
            if olx * olx + oly * oly > hx * hx:
                return INF
        else:
            b = olx * dlx + oly * dly
            c = olx * olx + oly * oly - hx * hx
            disc = b * b - aa * c
            if disc < 0.0:
                return INF
            sq = math.sqrt(disc)
            ts0 = (-b - sq) / aa
            ts1 = (-b + sq) / aa
        if abs(dlz) < 1e-12:
            if olz < -hz or olz > hz:
                return INF
            tz0 = -INF
            tz1 = INF
        else:
            tz0 = (-hz - olz) / dlz
            tz1 = (hz - olz) / dlz
            if tz0 > tz1:
                tz0, tz1 = tz1, tz0
        t0 = max(ts0, tz0)
        t1 = min(ts1, tz1)
        if t0 > t1 or t0 < tmin or t0 >= tmax:
            return INF
        return t0
    sx = olx / hx
    sy = oly / hy
    sz = olz / hz
    ex = dlx / hx
    ey = dly / hy
    ez = dlz / hz
    aa = ex * ex + ey * ey + ez * ez
    b = sx * ex + sy * ey + sz * ez
    c = sx * sx + sy * sy + sz * sz - 1.0
    disc = b * b - aa * c
    if disc < 0.0:
        return INF
    t0 = (-b - math.sqrt(disc)) / aa
    if t0 < tmin or t0 >= tmax:
        return INF
    return t0


@nb.njit(cache=True)
def trace(ox, oy, oz, dx, dy, dz, tmax, sc, rooms, floor_alb, ceil_alb, ptype, center, rot, half, albedo,
          fparams, gg, cell_start, cell_items, cell_z):
    """Closest hit of one ray (unit direction). Returns ``(t, nx, ny, nz, albedo, id)``;
    ``id`` is the primitive index, ``HIT_FLOOR`` / ``HIT_CEILING``, or ``HIT_NONE`` (t = inf).

    ``sc`` = [xmin, xmax, ymin, ymax, H] (apartment bounds and ceiling height, m);
    ``gg`` = [x0, y0, cell, nx, ny] (the primitive grid); ``cell_z`` (cells, 2) the lowest
    and highest z of the primitives of each cell (cells the ray passes above or below are
    skipped).
    """
    t_lim = tmax
    hit = HIT_NONE
    hnx = 0.0
    hny = 0.0
    hnz = 0.0
    # floor and ceiling planes
    if dz < -1e-12:
        t = -oz / dz
        if 0.0 < t < t_lim:
            x = ox + t * dx
            y = oy + t * dy
            if sc[0] <= x <= sc[1] and sc[2] <= y <= sc[3]:
                t_lim = t
                hit = HIT_FLOOR
                hnz = 1.0
    elif dz > 1e-12:
        t = (sc[4] - oz) / dz
        if 0.0 < t < t_lim:
            x = ox + t * dx
            y = oy + t * dy
            if sc[0] <= x <= sc[1] and sc[2] <= y <= sc[3]:
                t_lim = t
                hit = HIT_CEILING
                hnz = -1.0
    # 2-D DDA over the primitive grid
    x0 = gg[0]
    y0 = gg[1]
    cs = gg[2]
    gnx = int(gg[3])
    gny = int(gg[4])
    ix = int(math.floor((ox - x0) / cs))
    iy = int(math.floor((oy - y0) / cs))
    if 0 <= ix < gnx and 0 <= iy < gny:
        sx, tdx, tmx = _dda_axis(ox, dx, ix, cs, x0)
        sy, tdy, tmy = _dda_axis(oy, dy, iy, cs, y0)
        t_cur = 0.0
        while True:
            t_next = tmx if tmx < tmy else tmy
            c = iy * gnx + ix
            t_end = t_next if t_next < t_lim else t_lim
            za = oz + t_cur * dz
            zb = oz + t_end * dz
            if za > zb:
                za, zb = zb, za
            if zb < cell_z[c, 0] or za > cell_z[c, 1]:
                k0 = cell_start[c + 1]  # the ray passes above / below everything in this cell
            else:
                k0 = cell_start[c]
            for k in range(k0, cell_start[c + 1]):
                p = cell_items[k]
                th = _hit_t(p, ox, oy, oz, dx, dy, dz, 1e-4, t_lim, ptype, center, rot, half)
                if th < t_lim:
                    t_lim = th
                    hit = p
            if t_lim <= t_next:
                break
            if tmx < tmy:
                ix += sx
                t_cur = tmx
                tmx += tdx
            else:
                iy += sy
                t_cur = tmy
                tmy += tdy
            if ix < 0 or ix >= gnx or iy < 0 or iy >= gny:
                break
    if hit == HIT_NONE:
        return INF, 0.0, 0.0, 0.0, 0.0, HIT_NONE
    if hit >= 0:
        th, hnx, hny, hnz, gl = _intersect(hit, ox, oy, oz, dx, dy, dz, 1e-4, INF, ptype, center, rot, half,
                                           fparams)
        return t_lim, hnx, hny, hnz, albedo[hit], hit
    r = _room_of(ox + t_lim * dx, oy + t_lim * dy, rooms)
    a = floor_alb[r] if hit == HIT_FLOOR else ceil_alb[r]
    return t_lim, hnx, hny, hnz, a, hit


@nb.njit(cache=True, parallel=True)
def render_rays(R, o, fx, fy, cx, cy, us, vs, tmax, sc, rooms, floor_alb, ceil_alb, ptype, center, rot, half,
                albedo, fparams, gg, cell_start, cell_items, cell_z):
    """Cast the rays of pixels ``(us[j], vs[i])`` of a pinhole camera at ``o`` with rotation
    ``R`` (camera -> world; camera x right, y down, z forward).

    Returns per pixel (h, w): depth along the optical axis ``z`` (float64 m, inf = no hit
    within ``tmax`` along the ray), ``cos`` of the incidence angle (float32), albedo
    (float32) and the id of the surface hit (int32, see :func:`trace`).
    """
    h = vs.shape[0]
    w = us.shape[0]
    z_out = np.empty((h, w))
    c_out = np.empty((h, w), dtype=np.float32)
    a_out = np.empty((h, w), dtype=np.float32)
    id_out = np.empty((h, w), dtype=np.int32)
    for i in nb.prange(h):
        yc = (vs[i] - cy) / fy
        for j in range(w):
            xc = (us[j] - cx) / fx
            dx, dy, dz, nrm = pixel_ray(R, xc, yc)
            ez = 1.0 / nrm
            t, nx, ny, nz, a, pid = trace(o[0], o[1], o[2], dx, dy, dz, tmax, sc, rooms, floor_alb, ceil_alb,
                                          ptype, center, rot, half, albedo, fparams, gg, cell_start, cell_items, cell_z)
            z_out[i, j] = t * ez
            c_out[i, j] = abs(nx * dx + ny * dy + nz * dz)
            a_out[i, j] = a
            id_out[i, j] = pid
    return z_out, c_out, a_out, id_out


@nb.njit(cache=True, parallel=True)
def cast_many(origins, dirs, tmax, sc, rooms, floor_alb, ceil_alb, ptype, center, rot, half, albedo, fparams, gg,
              cell_start, cell_items, cell_z):
    """Cast ``n`` arbitrary rays (``origins``, unit ``dirs``: (n, 3)). Returns ``t`` (n,)
    (inf = miss), normals (n, 3) float32, albedo (n,) float32 and surface ids (n,) int32."""
    n = dirs.shape[0]
    t_out = np.empty(n)
    n_out = np.empty((n, 3), dtype=np.float32)
    a_out = np.empty(n, dtype=np.float32)
    id_out = np.empty(n, dtype=np.int32)
    for i in nb.prange(n):
        t, nx, ny, nz, a, pid = trace(origins[i, 0], origins[i, 1], origins[i, 2], dirs[i, 0], dirs[i, 1],
                                      dirs[i, 2], tmax, sc, rooms, floor_alb, ceil_alb, ptype, center, rot, half,
                                      albedo, fparams, gg, cell_start, cell_items, cell_z)
        t_out[i] = t
        n_out[i, 0] = nx
        n_out[i, 1] = ny
        n_out[i, 2] = nz
        a_out[i] = a
        id_out[i] = pid
    return t_out, n_out, a_out, id_out


@nb.njit(cache=True)
def cell_z_range(bounds, cell_start, cell_items):
    """(cells, 2) lowest / highest z of the primitives listed in each grid cell (empty
    cells: +inf / -inf)."""
    nc = cell_start.shape[0] - 1
    out = np.empty((nc, 2))
    for c in range(nc):
        lo = INF
        hi = -INF
        for k in range(cell_start[c], cell_start[c + 1]):
            p = cell_items[k]
            lo = min(lo, bounds[p, 4])
            hi = max(hi, bounds[p, 5])
        out[c, 0] = lo
        out[c, 1] = hi
    return out


@nb.njit(cache=True)
def _prim_sdf(p, x, y, z, ptype, center, rot, half):
    """Signed distance (m, negative inside; approximate for ellipsoids) from a point to
    primitive ``p``."""
    cx = x - center[p, 0]
    cy = y - center[p, 1]
    cz = z - center[p, 2]
    lx, ly, lz = _to_local(rot[p], cx, cy, cz)
    hx = half[p, 0]
    hy = half[p, 1]
    hz = half[p, 2]
    typ = ptype[p]
    if typ == PRIM_BOX:
        qx = abs(lx) - hx
        qy = abs(ly) - hy
        qz = abs(lz) - hz
        ox_ = max(qx, 0.0)
        oy_ = max(qy, 0.0)
        oz_ = max(qz, 0.0)
        return math.sqrt(ox_ * ox_ + oy_ * oy_ + oz_ * oz_) + min(max(qx, max(qy, qz)), 0.0)
    if typ == PRIM_CYLINDER:
        qr = math.sqrt(lx * lx + ly * ly) - hx
        qz = abs(lz) - hz
        a = max(qr, 0.0)
        b = max(qz, 0.0)
        return math.sqrt(a * a + b * b) + min(max(qr, qz), 0.0)
    # ellipsoid: first-order distance estimate k0 (k0 - 1) / k1
    k0 = math.sqrt((lx / hx) ** 2 + (ly / hy) ** 2 + (lz / hz) ** 2)
    k1 = math.sqrt((lx / (hx * hx)) ** 2 + (ly / (hy * hy)) ** 2 + (lz / (hz * hz)) ** 2)
    if k1 < 1e-12:
        return -min(hx, min(hy, hz))
    return k0 * (k0 - 1.0) / k1


@nb.njit(cache=True, parallel=True)
def surface_distance(points, sc, ptype, center, rot, half):
    """Unsigned distance (m) from each point (n, 3) to the nearest scene surface (floor,
    ceiling or primitive boundary); brute force over the primitives."""
    n = points.shape[0]
    out = np.empty(n)
    for i in nb.prange(n):
        x = points[i, 0]
        y = points[i, 1]
        z = points[i, 2]
        best = INF
        if sc[0] <= x <= sc[1] and sc[2] <= y <= sc[3]:
            best = min(abs(z), abs(z - sc[4]))
        for p in range(ptype.shape[0]):
            d = abs(_prim_sdf(p, x, y, z, ptype, center, rot, half))
            if d < best:
                best = d
        out[i] = best
    return out


@nb.njit(cache=True)
def inside_any(points, ptype, center, rot, half, margin):
    """Whether each point lies inside (or within ``margin`` m of) any primitive."""
    n = points.shape[0]
    out = np.zeros(n, dtype=np.bool_)
    for i in range(n):
        for p in range(ptype.shape[0]):
            if _prim_sdf(p, points[i, 0], points[i, 1], points[i, 2], ptype, center, rot, half) < margin:
                out[i] = True
                break
    return out


__all__ = ["HIT_CEILING", "HIT_FLOOR", "HIT_NONE", "PRIM_BOX", "PRIM_CYLINDER", "cast_many", "inside_any",
           "render_rays", "surface_distance", "trace"]
