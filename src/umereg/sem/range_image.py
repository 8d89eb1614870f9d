"""Range-image SEM for spinning-LiDAR scans (the organised path).

1. Beams: ``beams.recover_beams`` (ring field, scan order or elevation clustering).
2. Rows: each beam's points sorted by azimuth; rows ordered by elevation.
3. Triangles: every pair of adjacent rows is stitched by a zipper walk in azimuth (each
   step advances the row whose next point comes first, closing the ring at the seam), so
   uneven azimuth steps, missing returns and interleaved firing need no fixed grid.
4. Edge tests — a triangle is kept only when all three edges pass:
   * length <= ``max_edge_rho * rho`` (so no sample is farther than half that from a raw
     point) and the angular gap is a few nominal steps at most (missing returns over a
     long stretch are not bridged);
   * incidence: ``beta`` = angle between the edge and the line of sight at its nearer end.
     ``beta >= steep_incidence_deg``: ordinary surface, kept. ``beta < min_incidence_deg``:
     grazing / depth discontinuity, rejected. In between — the ambiguous zone where a far
     ground strip between two rings and the gap between a car and the wall behind it look
     alike — the edge is kept only when the range step is *predicted* by the surface on one
     side of it: the inverse range 1/r (linear in the angle for a plane) extrapolated from
     the next point beyond either end must land within ``consistency`` of the step. A car
     edge followed by a wall fails from both sides; a ground strip passes.
5. Samples: raw points plus a lattice of spacing ``sample_spacing * rho`` on each kept
   triangle, one point per rho-voxel, snapped to the voxel centre.
"""

from __future__ import annotations

import numba as nb
import numpy as np

from umereg.errors import InputError
from umereg.sem.beams import BeamInfo, recover_beams
from umereg.sem.surface import VoxelGrid, voxelise_surface


class Organised:
    """Points sorted into rows (beams by elevation, then azimuth)."""

    def __init__(self, points: np.ndarray, beam: np.ndarray, n_beams: int, min_range: float,
                 azimuth: np.ndarray | None = None):
        ph = np.arctan2(points[:, 1], points[:, 0]) if azimuth is None else azimuth
        order, row_start = _organise(points, beam, ph, float(min_range), int(n_beams))
        self.index = order  # rows of the input
        self.P = np.ascontiguousarray(points[order])
        self.ph = ph[order]
        self.r, self.th = _range_elev(self.P)
        self.row_start = row_start
        self.n_rows = int(n_beams)


@nb.njit(cache=True, nogil=True)
def _range_elev(P):
    n = P.shape[0]
    r = np.empty(n)
    th = np.empty(n)
    for i in range(n):
        d = np.sqrt(P[i, 0] * P[i, 0] + P[i, 1] * P[i, 1])
        r[i] = np.sqrt(d * d + P[i, 2] * P[i, 2])
        th[i] = np.arctan2(P[i, 2], d)
    return r, th


@nb.njit(cache=True, nogil=True)
def _organise(P, beam, ph, min_range, n_rows):
    """Counting sort by beam (points off every beam or nearer than min_range dropped), then
    an argsort by azimuth inside each row (cheap: rows come nearly sorted from drivers)."""
    n = beam.shape[0]
    mr2 = min_range * min_range
    keep = np.zeros(n, np.bool_)
    for i in range(n):
        keep[i] = beam[i] >= 0 and P[i, 0] ** 2 + P[i, 1] ** 2 + P[i, 2] ** 2 >= mr2
    cnt = np.zeros(n_rows + 1, np.int64)
    for i in range(n):
        b = beam[i]
        if keep[i]:
            cnt[b + 1] += 1
    for b in range(n_rows):
        cnt[b + 1] += cnt[b]
    row_start = cnt.copy()
    fill = cnt[:n_rows].copy()
    order = np.empty(cnt[n_rows], np.int64)
    for i in range(n):
        b = beam[i]
        if keep[i]:
            order[fill[b]] = i
            fill[b] += 1
    for b in range(n_rows):
        lo, hi = row_start[b], row_start[b + 1]
        if hi - lo > 1:
            seg = order[lo:hi].copy()
            o = np.argsort(ph[seg], kind="mergesort")
            for k in range(hi - lo):
                order[lo + k] = seg[o[k]]
    return order, row_start


# --------------------------------------------------------------------------- numba kernels


@nb.njit(cache=True, nogil=True)
def _nearest_into(ph, alo, ahi, blo, bhi, out):
    """For each point of row a, the index of the azimuth-nearest point of row b (circular)."""
    nb_ = bhi - blo
    if nb_ == 0:
        return
    j = blo
    for i in range(alo, ahi):
        while j + 1 < bhi and ph[j + 1] <= ph[i]:
            j += 1
        best, bd = -1, 1e9
        for c in (j, j + 1 if j + 1 < bhi else blo, blo, bhi - 1):
            d = abs(ph[c] - ph[i])
            d = min(d, 2 * np.pi - d)
            if d < bd:
                bd, best = d, c
        out[i] = best


@nb.njit(cache=True, nogil=True)
def _vertical_neighbours(ph, row_start, n_rows):
    m = ph.shape[0]
    up = np.full(m, -1, np.int64)
    dn = np.full(m, -1, np.int64)
    for b in range(n_rows):
        lo, hi = row_start[b], row_start[b + 1]
        if b > 0:
            _nearest_into(ph, lo, hi, row_start[b - 1], row_start[b], up)
        if b + 1 < n_rows:
            _nearest_into(ph, lo, hi, row_start[b + 1], row_start[b + 2], dn)
    return up, dn


@nb.njit(cache=True, inline="always")
def _wrap(a):
    if a > np.pi:
        return a - 2 * np.pi
    if a < -np.pi:
        return a + 2 * np.pi
    return a


@nb.njit(cache=True, nogil=True)
def _consistent(q_sup, t_sup, q_b, t_b, q_c, t_c, kappa, eta):
    """Does the surface through (sup, b) predict the step b -> c (1/r linear in angle t)?"""
    d_sb = t_b - t_sup
    d_bc = t_c - t_b
    if abs(d_sb) < 1e-9:
        return False
    ratio = d_bc / d_sb
    if ratio <= 0.0 or ratio > 3.0:
        return False
    pred = q_b + (q_b - q_sup) * ratio
    return abs(q_c - pred) <= kappa * abs(q_c - q_b) + eta * q_c


@nb.njit(cache=True, nogil=True)
def _edge_ok(i, j, si, sj, cross, P, r, th, ph, max_edge, max_dphi, max_dth,
             cos_steep, cos_min, kappa, eta):
    """Edge test. si / sj: the supporting point beyond i (away from j) / beyond j (-1: none).
    cross: True for an edge between rows (parameter = elevation), else along a row."""
    dx = P[i, 0] - P[j, 0]
    dy = P[i, 1] - P[j, 1]
    dz = P[i, 2] - P[j, 2]
    L2 = dx * dx + dy * dy + dz * dz
    if L2 > max_edge * max_edge:
        return False
    dphi = abs(_wrap(ph[j] - ph[i]))
    if dphi > max_dphi:
        return False
    if cross and abs(th[j] - th[i]) > max_dth:
        return False
    # incidence at the nearer end: angle between the edge and the outward line of sight
    if r[i] <= r[j]:
        n_, f_ = i, j
    else:
        n_, f_ = j, i
    L = np.sqrt(L2)
    if L < 1e-12:
        return True
    ex = (P[f_, 0] - P[n_, 0]) / L
    ey = (P[f_, 1] - P[n_, 1]) / L
    ez = (P[f_, 2] - P[n_, 2]) / L
    c = (ex * P[n_, 0] + ey * P[n_, 1] + ez * P[n_, 2]) / r[n_]  # cos(beta)
    if c <= cos_steep:
        return True
    if c > cos_min:
        return False
    # ambiguous: keep when the range step continues the surface on either side
    qi, qj = 1.0 / r[i], 1.0 / r[j]
    if cross:
        ti, tj = th[i], th[j]
        if si >= 0 and _consistent(1.0 / r[si], th[si], qi, ti, qj, tj, kappa, eta):
            return True
        if sj >= 0 and _consistent(1.0 / r[sj], th[sj], qj, tj, qi, ti, kappa, eta):
            return True
    else:
        if si >= 0 and _consistent(1.0 / r[si], ph[i] + _wrap(ph[si] - ph[i]), qi, ph[i], qj,
                                   ph[i] + _wrap(ph[j] - ph[i]), kappa, eta):
            return True
        if sj >= 0 and _consistent(1.0 / r[sj], ph[j] + _wrap(ph[sj] - ph[j]), qj, ph[j], qi,
                                   ph[j] + _wrap(ph[i] - ph[j]), kappa, eta):
            return True
    return False


@nb.njit(cache=True, inline="always")
def _row_idx(lo, n, k):
    # k-th point of a row seen as a cycle (-n <= k < 2n)
    if k >= n:
        k -= n
    elif k < 0:
        k += n
    return lo + k


@nb.njit(cache=True, nogil=True)
def _triangulate(P, r, th, ph, row_start, n_rows, up, dn, max_edge, max_dphi, dth_factor,
                 cos_steep, cos_min, kappa, eta, min_row):
    # per row pair b, at most n_b + n_{b+1} triangles
    offs = np.zeros(n_rows, np.int64)
    for b in range(n_rows - 1):
        offs[b + 1] = offs[b] + (row_start[b + 1] - row_start[b]) + (row_start[b + 2] - row_start[b + 1])
    total = offs[n_rows - 1] if n_rows > 1 else 0
    tri = np.empty((max(total, 1), 3), np.int64)
    cnt = np.zeros(n_rows, np.int64)
    # median elevation per row for the row-spacing limit
    rowth = np.zeros(n_rows)
    for b in range(n_rows):
        lo, hi = row_start[b], row_start[b + 1]
        if hi > lo:
            rowth[b] = np.median(th[lo:hi])
    for b in range(n_rows - 1):
        alo, ahi = row_start[b], row_start[b + 1]
        blo, bhi = row_start[b + 1], row_start[b + 2]
        na, nb_ = ahi - alo, bhi - blo
        if na < min_row or nb_ < min_row:
            continue
        max_dth = dth_factor * abs(rowth[b] - rowth[b + 1])
        # start both rows at their smallest azimuth; walk until both wrapped once. Each
        # step adds one triangle: the current cross edge (ai, bj), one row edge and one new
        # cross edge, which becomes the current one of the next step.
        i, j = 0, 0
        out = offs[b]
        c = 0
        cur_ok = _edge_ok(alo, blo, up[alo], dn[blo], True, P, r, th, ph, max_edge, max_dphi,
                          max_dth, cos_steep, cos_min, kappa, eta)
        while i < na or j < nb_:
            ai, bj = _row_idx(alo, na, i), _row_idx(blo, nb_, j)
            if i >= na:
                adv_a = False
            elif j >= nb_:
                adv_a = True
            else:
                pa = ph[_row_idx(alo, na, i + 1)] + (2 * np.pi if i + 1 >= na else 0.0)
                pb = ph[_row_idx(blo, nb_, j + 1)] + (2 * np.pi if j + 1 >= nb_ else 0.0)
                adv_a = pa <= pb
            if adv_a:
                a2 = _row_idx(alo, na, i + 1)
                new_ok = _edge_ok(a2, bj, up[a2], dn[bj], True, P, r, th, ph, max_edge, max_dphi,
                                  max_dth, cos_steep, cos_min, kappa, eta)
                if cur_ok and new_ok and _edge_ok(ai, a2, _row_idx(alo, na, i - 1), _row_idx(alo, na, i + 2),
                                                  False, P, r, th, ph, max_edge, max_dphi, max_dth,
                                                  cos_steep, cos_min, kappa, eta):
                    tri[out + c, 0] = ai
                    tri[out + c, 1] = a2
                    tri[out + c, 2] = bj
                    c += 1
                i += 1
            else:
                b2 = _row_idx(blo, nb_, j + 1)
                new_ok = _edge_ok(ai, b2, up[ai], dn[b2], True, P, r, th, ph, max_edge, max_dphi,
                                  max_dth, cos_steep, cos_min, kappa, eta)
                if cur_ok and new_ok and _edge_ok(bj, b2, _row_idx(blo, nb_, j - 1), _row_idx(blo, nb_, j + 2),
                                                  False, P, r, th, ph, max_edge, max_dphi, max_dth,
                                                  cos_steep, cos_min, kappa, eta):
                    tri[out + c, 0] = ai
                    tri[out + c, 1] = b2
                    tri[out + c, 2] = bj
                    c += 1
                j += 1
            cur_ok = new_ok
        cnt[b] = c
    # compact
    n_out = 0
    for b in range(n_rows - 1):
        n_out += cnt[b]
    res = np.empty((n_out, 3), np.int64)
    w = 0
    for b in range(n_rows - 1):
        for k in range(cnt[b]):
            res[w, 0] = tri[offs[b] + k, 0]
            res[w, 1] = tri[offs[b] + k, 1]
            res[w, 2] = tri[offs[b] + k, 2]
            w += 1
    return res


# --------------------------------------------------------------------------- driver


def nominal_azimuth_step(org: Organised) -> float:
    """Median azimuth step within rows (radians)."""
    d = np.diff(org.ph)
    ends = org.row_start[1:-1] - 1  # last point of each row but the final one
    d[ends[(ends >= 0) & (ends < len(d))]] = -1.0
    d = d[d > 0]
    if len(d) == 0:
        return float(np.radians(0.2))
    sub = d[:: max(1, len(d) // 20000)]
    return float(np.median(sub))


def triangulate(points: np.ndarray, info: BeamInfo, config) -> tuple[Organised, np.ndarray]:
    """Organise the scan and return (organised rows, kept triangles as row-sorted indices)."""
    rho = config.voxel_size
    org = Organised(points, info.beam, info.n_beams, config.min_range, info.azimuth)
    if len(org.P) < 100:
        raise InputError("range_image SEM: fewer than 100 points could be put on beams")
    up, dn = _vertical_neighbours(org.ph, org.row_start, org.n_rows)
    step = nominal_azimuth_step(org)
    tri = _triangulate(
        org.P, org.r, org.th, org.ph, org.row_start, org.n_rows, up, dn,
        float(config.max_edge_rho * rho),
        float(config.max_azimuth_gap * step),
        float(config.max_row_gap),
        float(np.cos(np.radians(config.steep_incidence_deg))),
        float(np.cos(np.radians(config.min_incidence_deg))),
        float(config.consistency),
        float(config.range_noise),
        4,
    )
    return org, tri


def range_image_equalize(points: np.ndarray, config, *, ring: np.ndarray | None = None,
                         info: BeamInfo | None = None) -> np.ndarray:
    """Range-image SEM of a spinning-LiDAR scan in its sensor frame."""
    points = np.ascontiguousarray(points, dtype=np.float64)
    if info is None:
        info = recover_beams(points, ring)
    if info is None:
        raise InputError(
            "range_image SEM needs a spinning-LiDAR scan in its sensor frame (or a ring field): "
            "no beam structure found in this cloud; use sem.method=auto, mls or poisson"
        )
    org, tri = triangulate(points, info, config)
    rho = config.voxel_size
    grid = VoxelGrid(points, rho)
    return voxelise_surface(points, tri, org.P, rho, config.sample_spacing * rho, grid=grid)
