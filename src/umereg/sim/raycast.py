"""Compiled ray caster for simulated worlds.

The world is the union of

* a **ground** height function ``g(x, y) = base(x, y) + raise(x, y)``: ``base`` is a smooth
  terrain height sampled on a coarse grid (bilinear), ``raise`` a fine raster (0.1 m,
  bilinear, millimetres in ``uint8``) holding curbs, sidewalks and the road crown. Rays are
  marched against it with Lipschitz-bounded steps (large steps far above the ground, fine
  steps inside the thin slab where curbs live) and the crossing is refined by bisection;
* **analytic primitives** in arbitrary orientation: boxes, capped cylinders, ellipsoids
  and *facade boxes* (boxes whose four side faces carry a grid of recessed windows with
  jambs, computed analytically at hit time). They are binned into a uniform 2-D grid of
  primitive lists that each ray walks with a 2-D DDA, front to back, stopping at the
  first cell that holds the closest hit.

Porous primitives (crowns, hedges, fence mesh) let a deterministic, hashed fraction of
rays through; vegetation returns are pushed a hashed distance into the crown. No Python
loop over rays: :func:`cast_rays` is a ``numba`` ``prange`` kernel.
"""

from __future__ import annotations

import math

import numba as nb
import numpy as np

PRIM_BOX = 0
PRIM_CYLINDER = 1  # axis = local z, radius = half[0] (half[1] must equal it), half height = half[2]
PRIM_ELLIPSOID = 2
PRIM_FACADE = 3  # box with recessed windows on its local +-x / +-y faces
PRIM_GABLE = 4  # triangular prism: |x| <= hx, z >= -hz, 2 hz |y| / hy + z <= hz (ridge along x)

# facade parameter slots (per primitive, float32)
F_SPACING, F_WIN_W, F_WIN_H, F_SILL, F_FLOOR_H, F_Z0, F_DEPTH, F_FACES, F_TOP, F_SHOP, F_GLASS = range(11)
N_FPARAMS = 12

INF = np.inf


@nb.njit(cache=True)
def _hash01(a, b, salt):
    """Deterministic uniform number in [0, 1) from two integers and a salt (splitmix64)."""
    z = np.uint64(a) * np.uint64(0x9E3779B97F4A7C15) + np.uint64(b) * np.uint64(0xC2B2AE3D27D4EB4F)
    z = z + np.uint64(salt)
    z = (z ^ (z >> np.uint64(30))) * np.uint64(0xBF58476D1CE4E5B9)
    z = (z ^ (z >> np.uint64(27))) * np.uint64(0x94D049BB133111EB)
    z = z ^ (z >> np.uint64(31))
    return float(z >> np.uint64(11)) * (1.0 / 9007199254740992.0)


# --------------------------------------------------------------------------- ground


@nb.njit(cache=True)
def _bilinear_f(a, x0, y0, res, x, y):
    ny, nx = a.shape
    fx = (x - x0) / res
    fy = (y - y0) / res
    ix = int(math.floor(fx))
    iy = int(math.floor(fy))
    if ix < 0:
        ix = 0
    elif ix > nx - 2:
        ix = nx - 2
    if iy < 0:
        iy = 0
    elif iy > ny - 2:
        iy = ny - 2
    tx = fx - ix
    ty = fy - iy
    if tx < 0.0:
        tx = 0.0
    elif tx > 1.0:
        tx = 1.0
    if ty < 0.0:
        ty = 0.0
    elif ty > 1.0:
        ty = 1.0
    a00 = float(a[iy, ix])
    a01 = float(a[iy, ix + 1])
    a10 = float(a[iy + 1, ix])
    a11 = float(a[iy + 1, ix + 1])
    return (a00 * (1.0 - tx) + a01 * tx) * (1.0 - ty) + (a10 * (1.0 - tx) + a11 * tx) * ty


@nb.njit(cache=True)
def ground_height(x, y, base, raise_mm, gp):
    """Ground height at (x, y).

    ``gp`` = [bx0, by0, bres, rx0, ry0, rres, L, rmax, xmin, xmax, ymin, ymax, lip_res].
    """
    b = _bilinear_f(base, gp[0], gp[1], gp[2], x, y)
    r = _bilinear_f(raise_mm, gp[3], gp[4], gp[5], x, y) * 0.001
    return b + r


@nb.njit(cache=True)
def _ground_height_serial(xy, base, raise_mm, gp):
    n = xy.shape[0]
    out = np.empty(n)
    for i in range(n):
        out[i] = ground_height(xy[i, 0], xy[i, 1], base, raise_mm, gp)
    return out


def ground_height_many(xy, base, raise_mm, gp):
    """Ground heights at ``xy`` (n, 2) float64."""
    return _ground_height_serial(xy, base, raise_mm, gp)


@nb.njit(cache=True)
def _ground_code(x, y, code, gp):
    ny, nx = code.shape
    ix = int(math.floor((x - gp[3]) / gp[5] + 0.5))
    iy = int(math.floor((y - gp[4]) / gp[5] + 0.5))
    if ix < 0:
        ix = 0
    elif ix > nx - 1:
        ix = nx - 1
    if iy < 0:
        iy = 0
    elif iy > ny - 1:
        iy = ny - 1
    return code[iy, ix]


@nb.njit(cache=True)
def _march_ground(ox, oy, oz, dx, dy, dz, tmax, base, raise_mm, lip, gp):
    """First t where the ray goes below the ground, or inf.

    Far above the ground the ray steps against the upper bound ``base + rmax`` with the
    global terrain slope bound; inside the thin slab it steps against the true ground with
    the local slope bound ``lip`` (1 m cells, dilated by one cell, so steps are capped at
    1 m horizontally); a crossing is refined by bisection.
    """
    L = gp[6]
    R = gp[7] + 0.005
    hxy = math.sqrt(dx * dx + dy * dy)
    denom = -dz + L * hxy
    if denom <= 1e-9:
        return INF
    lres = gp[12]
    lny, lnx = lip.shape
    smax = 1.0 / hxy if hxy > 1e-9 else INF
    t = 0.0
    t_prev = 0.0
    first = True
    while t <= tmax:
        x = ox + t * dx
        y = oy + t * dy
        z = oz + t * dz
        if x < gp[8] or x > gp[9] or y < gp[10] or y > gp[11]:
            return INF
        b = _bilinear_f(base, gp[0], gp[1], gp[2], x, y)
        gap_u = z - (b + R)
        if gap_u > 0.02:
            step = gap_u / denom
            if step < 0.02:
                step = 0.02
            t_prev = t
            t += step
            first = False
            continue
        gap = z - (b + _bilinear_f(raise_mm, gp[3], gp[4], gp[5], x, y) * 0.001)
        if gap <= 0.0:
            if first:
                return INF  # origin below the ground
            lo = t_prev
            hi = t
            for _ in range(22):
                mid = 0.5 * (lo + hi)
                if oz + mid * dz <= ground_height(ox + mid * dx, oy + mid * dy, base, raise_mm, gp):
                    hi = mid
                else:
                    lo = mid
            return 0.5 * (lo + hi)
        ci = int((x - gp[8]) / lres)
        cj = int((y - gp[10]) / lres)
        if ci > lnx - 1:
            ci = lnx - 1
        if cj > lny - 1:
            cj = lny - 1
        den = -dz + (L + lip[cj, ci]) * hxy
        step = gap / den if den > 1e-9 else smax
        if step > smax:
            step = smax
        if step < 0.02:
            step = 0.02
        t_prev = t
        t += step
        first = False
    return INF


@nb.njit(cache=True)
def _cell_slopes(raise_mm, f, n):
    g = np.zeros((n, n), dtype=np.float32)
    for cj in range(n):
        for ci in range(n):
            mx = 0.0
            my = 0.0
            for j in range(cj * f, cj * f + f + 1):
                for i in range(ci * f, ci * f + f + 1):
                    a = float(raise_mm[j, i])
                    if i + 1 < raise_mm.shape[1] and i < ci * f + f:
                        d = abs(float(raise_mm[j, i + 1]) - a)
                        if d > mx:
                            mx = d
                    if j + 1 < raise_mm.shape[0] and j < cj * f + f:
                        d = abs(float(raise_mm[j + 1, i]) - a)
                        if d > my:
                            my = d
            g[cj, ci] = math.sqrt(mx * mx + my * my)
    return g


def local_slope_bound(raise_mm, res, cell):
    """Per ``cell``-metre cell: bound on the slope of the bilinear ``raise`` raster (mm) over
    the cell and its 8 neighbours."""
    f = int(round(cell / res))
    n = (raise_mm.shape[0] - 1) // f
    g = _cell_slopes(raise_mm, f, n) * (0.001 / res)
    p = np.pad(g, 1, mode="edge")
    out = np.zeros_like(g)
    for di in (0, 1, 2):
        for dj in (0, 1, 2):
            out = np.maximum(out, p[di:di + n, dj:dj + n])
    return (out * 1.05 + 1e-3).astype(np.float32)


# --------------------------------------------------------------------------- primitives


@nb.njit(cache=True, inline="always")
def _to_local(R, x, y, z):
    """``R^T (x, y, z)``: a world-frame vector in the frame of a primitive with rotation ``R``."""
    return (R[0, 0] * x + R[1, 0] * y + R[2, 0] * z,
            R[0, 1] * x + R[1, 1] * y + R[2, 1] * z,
            R[0, 2] * x + R[1, 2] * y + R[2, 2] * z)


@nb.njit(cache=True)
def _slab(o, d, h, t0, t1, axis, ax, sgn):
    """One axis of the slab test. Returns updated (t0, t1, axis, sgn, miss)."""
    if abs(d) < 1e-12:
        if o < -h or o > h:
            return t0, t1, axis, sgn, True
        return t0, t1, axis, sgn, False
    inv = 1.0 / d
    ta = (-h - o) * inv
    tb = (h - o) * inv
    s = -1.0
    if ta > tb:
        ta, tb = tb, ta
        s = 1.0
    if ta > t0:
        t0 = ta
        axis = ax
        sgn = s
    if tb < t1:
        t1 = tb
    return t0, t1, axis, sgn, t0 > t1


@nb.njit(cache=True)
def _facade_windows(olx, oly, olz, dlx, dly, dlz, t0, axis, sgn, hx, hy, hz, fp):
    """Window recess on a side face of a facade box.

    Returns (t, nlx, nly, nlz, glass); t < 0 means "no window here, plain wall".
    """
    faces = int(fp[F_FACES])
    # face bit: 0 +x, 1 -x, 2 +y, 3 -y
    bit = 0
    if axis == 0:
        bit = 0 if sgn > 0 else 1
    else:
        bit = 2 if sgn > 0 else 3
    if (faces >> bit) & 1 == 0:
        return -1.0, 0.0, 0.0, 0.0, False
    px = olx + t0 * dlx
    py = oly + t0 * dly
    pz = olz + t0 * dlz
    if axis == 0:
        u = py + hy
        du = dly
        U = 2.0 * hy
        dw = -sgn * dlx
    else:
        u = px + hx
        du = dlx
        U = 2.0 * hx
        dw = -sgn * dly
    if dw <= 1e-9:
        return -1.0, 0.0, 0.0, 0.0, False
    v = pz + hz - fp[F_Z0]
    dv = dlz
    fh = fp[F_FLOOR_H]
    if v < 0.0 or v > 2.0 * hz - fp[F_Z0] - fp[F_TOP]:
        return -1.0, 0.0, 0.0, 0.0, False
    fl = math.floor(v / fh)
    sp = fp[F_SPACING]
    ww = fp[F_WIN_W]
    va = fl * fh + fp[F_SILL]
    vb = va + fp[F_WIN_H]
    if fl == 0 and fp[F_SHOP] > 0.5:  # shop front on the ground floor
        ww = sp - 0.5
        va = 0.45
        vb = fh - 0.45
    n = math.floor(U / sp)
    if n < 1.0:
        return -1.0, 0.0, 0.0, 0.0, False
    m = 0.5 * (U - n * sp)
    c = math.floor((u - m) / sp)
    if c < 0.0 or c >= n:
        return -1.0, 0.0, 0.0, 0.0, False
    uc = m + (c + 0.5) * sp
    ua = uc - 0.5 * ww
    ub = uc + 0.5 * ww
    if u < ua or u > ub or v < va or v > vb:
        return -1.0, 0.0, 0.0, 0.0, False
    t_back = t0 + fp[F_DEPTH] / dw
    tu = INF
    if du > 1e-12:
        tu = t0 + (ub - u) / du
    elif du < -1e-12:
        tu = t0 + (ua - u) / du
    tv = INF
    if dv > 1e-12:
        tv = t0 + (vb - v) / dv
    elif dv < -1e-12:
        tv = t0 + (va - v) / dv
    if t_back <= tu and t_back <= tv:
        if axis == 0:
            return t_back, sgn, 0.0, 0.0, True
        return t_back, 0.0, sgn, 0.0, True
    if tu < tv:  # jamb at a window side
        s = -1.0 if du > 0 else 1.0
        if axis == 0:
            return tu, 0.0, s, 0.0, False
        return tu, s, 0.0, 0.0, False
    s = -1.0 if dv > 0 else 1.0  # sill or lintel
    return tv, 0.0, 0.0, s, False


@nb.njit(cache=True)
def _intersect(p, ox, oy, oz, dx, dy, dz, tmin, tmax, ptype, center, rot, half, fparams):
    """Ray / primitive. Returns (t, nx, ny, nz, glass) with t = inf on a miss."""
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
    t = INF
    nlx = 0.0
    nly = 0.0
    nlz = 0.0
    glass = False
    if typ == PRIM_BOX or typ == PRIM_FACADE:
        t0 = -INF
        t1 = INF
        axis = -1
        sgn = 0.0
        t0, t1, axis, sgn, miss = _slab(olx, dlx, hx, t0, t1, axis, 0, sgn)
        if miss:
            return INF, 0.0, 0.0, 0.0, False
        t0, t1, axis, sgn, miss = _slab(oly, dly, hy, t0, t1, axis, 1, sgn)
        if miss:
            return INF, 0.0, 0.0, 0.0, False
        t0, t1, axis, sgn, miss = _slab(olz, dlz, hz, t0, t1, axis, 2, sgn)
        if miss or t0 < tmin or t0 > tmax or axis < 0:
            return INF, 0.0, 0.0, 0.0, False
        t = t0
        if axis == 0:
            nlx = sgn
        elif axis == 1:
            nly = sgn
        else:
            nlz = sgn
        if typ == PRIM_FACADE and axis < 2:
            tw, wx, wy, wz, gl = _facade_windows(olx, oly, olz, dlx, dly, dlz, t0, axis, sgn, hx, hy, hz, fparams[p])
            if tw >= 0.0:
                t = tw
                nlx = wx
                nly = wy
                nlz = wz
                glass = gl
    elif typ == PRIM_CYLINDER:
        a = dlx * dlx + dly * dly
        ts0 = -INF
        ts1 = INF
        if a < 1e-14:
            if olx * olx + oly * oly > hx * hx:
                return INF, 0.0, 0.0, 0.0, False
        else:
            b = olx * dlx + oly * dly
            c = olx * olx + oly * oly - hx * hx
            disc = b * b - a * c
            if disc < 0.0:
                return INF, 0.0, 0.0, 0.0, False
            sq = math.sqrt(disc)
            ts0 = (-b - sq) / a
            ts1 = (-b + sq) / a
        tz0 = -INF
        tz1 = INF
        if abs(dlz) < 1e-12:
            if olz < -hz or olz > hz:
                return INF, 0.0, 0.0, 0.0, False
        else:
            tz0 = (-hz - olz) / dlz
            tz1 = (hz - olz) / dlz
            if tz0 > tz1:
                tz0, tz1 = tz1, tz0
        t0 = ts0 if ts0 > tz0 else tz0
        t1 = ts1 if ts1 < tz1 else tz1
        if t0 > t1 or t0 < tmin or t0 > tmax:
            return INF, 0.0, 0.0, 0.0, False
        t = t0
        if ts0 >= tz0:
            nlx = (olx + t * dlx) / hx
            nly = (oly + t * dly) / hx
        else:
            nlz = -1.0 if dlz > 0 else 1.0
    elif typ == PRIM_GABLE:
        k = 2.0 * hz / hy
        t0 = -INF
        t1 = INF
        face = -1
        # five half-spaces n . p <= h
        for f in range(5):
            if f == 0:
                nx_, ny_, nz_, hh = 1.0, 0.0, 0.0, hx
            elif f == 1:
                nx_, ny_, nz_, hh = -1.0, 0.0, 0.0, hx
            elif f == 2:
                nx_, ny_, nz_, hh = 0.0, 0.0, -1.0, hz
            elif f == 3:
                nx_, ny_, nz_, hh = 0.0, k, 1.0, hz
            else:
                nx_, ny_, nz_, hh = 0.0, -k, 1.0, hz
            den = nx_ * dlx + ny_ * dly + nz_ * dlz
            dist = hh - (nx_ * olx + ny_ * oly + nz_ * olz)
            if abs(den) < 1e-12:
                if dist < 0.0:
                    return INF, 0.0, 0.0, 0.0, False
                continue
            tt = dist / den
            if den < 0.0:
                if tt > t0:
                    t0 = tt
                    face = f
            elif tt < t1:
                t1 = tt
            if t0 > t1:
                return INF, 0.0, 0.0, 0.0, False
        if face < 0 or t0 < tmin or t0 > tmax:
            return INF, 0.0, 0.0, 0.0, False
        t = t0
        if face == 0:
            nlx = 1.0
        elif face == 1:
            nlx = -1.0
        elif face == 2:
            nlz = -1.0
        else:
            nn = math.sqrt(k * k + 1.0)
            nly = (k if face == 3 else -k) / nn
            nlz = 1.0 / nn
    else:  # ellipsoid
        sx = olx / hx
        sy = oly / hy
        sz = olz / hz
        ex = dlx / hx
        ey = dly / hy
        ez = dlz / hz
        a = ex * ex + ey * ey + ez * ez
        b = sx * ex + sy * ey + sz * ez
        c = sx * sx + sy * sy + sz * sz - 1.0
        disc = b * b - a * c
        if disc < 0.0:
            return INF, 0.0, 0.0, 0.0, False
        t0 = (-b - math.sqrt(disc)) / a
        if t0 < tmin or t0 > tmax:
            return INF, 0.0, 0.0, 0.0, False
        t = t0
        nlx = (olx + t * dlx) / (hx * hx)
        nly = (oly + t * dly) / (hy * hy)
        nlz = (olz + t * dlz) / (hz * hz)
        nn = math.sqrt(nlx * nlx + nly * nly + nlz * nlz)
        nlx /= nn
        nly /= nn
        nlz /= nn
    nx = R[0, 0] * nlx + R[0, 1] * nly + R[0, 2] * nlz
    ny = R[1, 0] * nlx + R[1, 1] * nly + R[1, 2] * nlz
    nz = R[2, 0] * nlx + R[2, 1] * nly + R[2, 2] * nlz
    return t, nx, ny, nz, glass


# --------------------------------------------------------------------------- grid


@nb.njit(cache=True)
def prim_bounds(center, rot, half):
    """Axis-aligned bounds (n, 6) = xmin, xmax, ymin, ymax, zmin, zmax of every primitive."""
    n = center.shape[0]
    out = np.empty((n, 6))
    for p in range(n):
        for a in range(3):
            e = 0.0
            for j in range(3):
                e += abs(rot[p, a, j]) * half[p, j]
            out[p, 2 * a] = center[p, a] - e
            out[p, 2 * a + 1] = center[p, a] + e
    return out


@nb.njit(cache=True)
def build_grid(bounds, x0, y0, cs, nx, ny):
    """CSR lists of the primitives overlapping each cell, and each cell's top z."""
    n = bounds.shape[0]
    counts = np.zeros(nx * ny + 1, dtype=np.int64)
    zmax = np.full(nx * ny, -1e9, dtype=np.float64)
    for pass_ in range(2):
        if pass_ == 1:
            for c in range(nx * ny):
                counts[c + 1] += counts[c]
            items = np.empty(counts[nx * ny], dtype=np.int32)
            fill = counts[:-1].copy()
        for p in range(n):
            i0 = int(math.floor((bounds[p, 0] - x0) / cs))
            i1 = int(math.floor((bounds[p, 1] - x0) / cs))
            j0 = int(math.floor((bounds[p, 2] - y0) / cs))
            j1 = int(math.floor((bounds[p, 3] - y0) / cs))
            i0 = max(i0, 0)
            j0 = max(j0, 0)
            i1 = min(i1, nx - 1)
            j1 = min(j1, ny - 1)
            for j in range(j0, j1 + 1):
                for i in range(i0, i1 + 1):
                    c = j * nx + i
                    if pass_ == 0:
                        counts[c + 1] += 1
                        if bounds[p, 5] > zmax[c]:
                            zmax[c] = bounds[p, 5]
                    else:
                        items[fill[c]] = p
                        fill[c] += 1
    return counts, items, zmax


# --------------------------------------------------------------------------- tracing


@nb.njit(cache=True, inline="always")
def _dda_axis(o, d, i, cs, lo):
    """Grid walk set-up along one axis for a ray from ``o`` with direction ``d`` in cell ``i``
    of size ``cs`` starting at ``lo``: (step, t per cell, t of the first cell boundary)."""
    if d > 1e-12:
        return 1, cs / d, ((i + 1) * cs + lo - o) / d
    if d < -1e-12:
        return -1, -cs / d, (i * cs + lo - o) / d
    return 0, INF, INF


@nb.njit(cache=True)
def _trace(ray, ox, oy, oz, dx, dy, dz, tmax, salt, base, raise_mm, lip, code, gp, ground_refl, ground_cls,
           ptype, center, rot, half, refl, cls, poros, pen, fparams, gg, cell_start, cell_items, cell_zmax,
           cell_gmin):
    """Closest hit of one ray. Returns (t, nx, ny, nz, reflectivity, class).

    Primitives first (DDA, stopped once the ray is below the lowest ground of a cell), then
    the ground up to the closest primitive hit.
    """
    hit_p = -1
    hnx = 0.0
    hny = 0.0
    hnz = 1.0
    hglass = False
    # 2-D DDA over the primitive grid; gg = [x0, y0, cs, nx, ny, ztop]
    x0 = gg[0]
    y0 = gg[1]
    cs = gg[2]
    gnx = int(gg[3])
    gny = int(gg[4])
    ztop = gg[5]
    fx = (ox - x0) / cs
    fy = (oy - y0) / cs
    ix = int(math.floor(fx))
    iy = int(math.floor(fy))
    t_lim = tmax
    if 0 <= ix < gnx and 0 <= iy < gny:
        sx, tdx, tmx = _dda_axis(ox, dx, ix, cs, x0)
        sy, tdy, tmy = _dda_axis(oy, dy, iy, cs, y0)
        t_cur = 0.0
        while True:
            t_next = tmx if tmx < tmy else tmy
            t_exit = t_next if t_next < t_lim else t_lim
            c = iy * gnx + ix
            z_a = oz + t_cur * dz
            z_b = oz + t_exit * dz
            zlow = z_a if z_a < z_b else z_b
            if zlow <= cell_zmax[c]:
                for k in range(cell_start[c], cell_start[c + 1]):
                    p = cell_items[k]
                    th, nx_, ny_, nz_, gl = _intersect(p, ox, oy, oz, dx, dy, dz, 1e-4, t_lim, ptype, center, rot,
                                                       half, fparams)
                    if th < t_lim:
                        if poros[p] > 0.0:
                            if _hash01(ray, p, salt) < poros[p]:
                                continue
                        if pen[p] > 0.0:
                            th += pen[p] * _hash01(ray, p, salt + 7919)
                            if th >= t_lim:
                                continue
                        t_lim = th
                        hit_p = p
                        hnx = nx_
                        hny = ny_
                        hnz = nz_
                        hglass = gl
            if t_lim <= t_next:
                break
            if dz >= 0.0 and z_b > ztop:
                break
            if dz < 0.0 and z_b < cell_gmin[c]:
                break  # under the ground: anything further is hidden
            if tmx < tmy:
                ix += sx
                t_cur = tmx
                tmx += tdx
            else:
                iy += sy
                t_cur = tmy
                tmy += tdy
            if ix < 0 or ix >= gnx or iy < 0 or iy >= gny or t_cur >= t_lim:
                break
    t_best = _march_ground(ox, oy, oz, dx, dy, dz, t_lim, base, raise_mm, lip, gp)
    if hit_p >= 0 and t_lim <= t_best:
        if hglass:
            return t_lim, hnx, hny, hnz, fparams[hit_p, F_GLASS], 6
        return t_lim, hnx, hny, hnz, refl[hit_p], cls[hit_p]
    if t_best < INF and t_best <= tmax:
        x = ox + t_best * dx
        y = oy + t_best * dy
        e = 0.03
        gx = (ground_height(x + e, y, base, raise_mm, gp) - ground_height(x - e, y, base, raise_mm, gp)) / (2 * e)
        gy = (ground_height(x, y + e, base, raise_mm, gp) - ground_height(x, y - e, base, raise_mm, gp)) / (2 * e)
        nn = math.sqrt(gx * gx + gy * gy + 1.0)
        k = _ground_code(x, y, code, gp)
        return t_best, -gx / nn, -gy / nn, 1.0 / nn, ground_refl[k], ground_cls[k]
    return INF, 0.0, 0.0, 0.0, 0.0, 0


@nb.njit(cache=True, parallel=True)
def cast_rays(origins, dirs, tmax, salt, base, raise_mm, lip, code, gp, ground_refl, ground_cls,
              ptype, center, rot, half, refl, cls, poros, pen, fparams, gg, cell_start, cell_items, cell_zmax,
              cell_gmin):
    """Cast ``n`` rays (``origins``, unit ``dirs``: (n, 3) float64).

    Returns ``t`` (n,) float64 (inf = no return within ``tmax``), normals (n, 3) float32,
    reflectivity (n,) float32 and class id (n,) uint8 of the surface hit.
    """
    n = dirs.shape[0]
    t_out = np.empty(n)
    n_out = np.empty((n, 3), dtype=np.float32)
    r_out = np.empty(n, dtype=np.float32)
    c_out = np.empty(n, dtype=np.uint8)
    for i in nb.prange(n):
        t, nx, ny, nz, rf, cl = _trace(i, origins[i, 0], origins[i, 1], origins[i, 2], dirs[i, 0], dirs[i, 1],
                                       dirs[i, 2], tmax, salt, base, raise_mm, lip, code, gp, ground_refl, ground_cls,
                                       ptype, center, rot, half, refl, cls, poros, pen, fparams, gg, cell_start,
                                       cell_items, cell_zmax, cell_gmin)
        t_out[i] = t
        n_out[i, 0] = nx
        n_out[i, 1] = ny
        n_out[i, 2] = nz
        r_out[i] = rf
        c_out[i] = cl
    return t_out, n_out, r_out, c_out
