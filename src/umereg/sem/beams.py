"""Beam (laser ring) recovery for spinning-LiDAR scans.

A spinning LiDAR measures along a fixed set of elevation angles ("beams", "rings") while it
turns about its vertical axis. The range-image SEM needs, for every point, which beam it
came from; three sources are tried, best first:

1. ``ring`` given by the file (nuScenes ``.pcd.bin`` column 4, PCD ``ring`` fields).
2. **Scan order.** Drivers write points beam after beam, each beam one revolution in
   azimuth (KITTI ``.bin`` files are written this way). Counting completed revolutions of
   the azimuth along the file order gives the beam; the result is accepted only when it
   looks like a scan (a plausible number of rows, each sweeping most of a turn with small
   steps, row elevations well separated).
3. **Elevation clustering** for clouds in no particular order. Each beam is a cone
   ``tan(elevation) = tan(theta_b) + h_b / d`` (``d`` the horizontal distance, ``h_b`` the
   laser's vertical offset from the frame origin: ~0.21 m on KITTI's HDL-64, which smears a
   beam over ~1 degree at 10 m when ignored) plus small azimuth-periodic terms from
   imperfect intrinsics. One global offset is found first (the one that makes the
   elevation histogram sharpest), beams are the histogram peaks, then each beam's model
   (offset, 1/d and two azimuth harmonics) is fitted and points are re-assigned to the
   nearest model a few times.

Beam ids are returned ordered by elevation, 0 = the highest beam.
"""

from __future__ import annotations

from dataclasses import dataclass

import numba as nb
import numpy as np

from umereg.errors import InputError

MIN_BEAMS = 8
MAX_BEAMS = 256


@dataclass
class BeamInfo:
    """Result of beam recovery.

    ``beam``: (N,) int64 beam id per input point, 0 = highest elevation; -1 for points that
    could not be assigned (too close to the sensor, or off every beam).
    ``n_beams``: number of beams. ``source``: "ring", "order" or "elevation".
    ``quality``: share of (non-rejected) points explained by their beam model (1.0 for
    ring / order).
    """

    beam: np.ndarray
    n_beams: int
    source: str
    quality: float
    azimuth: np.ndarray | None = None  # (N,) radians, when computed on the way


# --------------------------------------------------------------------------- helpers


def _spherical(points: np.ndarray):
    x, y, z = points[:, 0], points[:, 1], points[:, 2]
    d = np.hypot(x, y)
    az = np.arctan2(y, x)
    el = np.arctan2(z, d)
    return d, az, el


def _relabel_by_elevation(beam: np.ndarray, el: np.ndarray) -> tuple[np.ndarray, int]:
    """Relabel beam ids 0..B-1 so that 0 is the highest mean elevation."""
    valid = beam >= 0
    if not valid.any():
        return beam, 0
    counts = np.bincount(beam[valid])
    ids = np.flatnonzero(counts)
    lut = np.full(len(counts), -1, dtype=np.int64)
    lut[ids] = np.arange(len(ids))
    dense = lut[beam[valid]]
    mean = np.bincount(dense, weights=el[valid], minlength=len(ids)) / counts[ids]
    rank = np.empty(len(ids), dtype=np.int64)
    rank[np.argsort(-mean, kind="stable")] = np.arange(len(ids))
    out = np.full_like(beam, -1)
    out[valid] = rank[dense]
    return out, len(ids)


# --------------------------------------------------------------------------- from ring


def beams_from_ring(points: np.ndarray, ring: np.ndarray) -> BeamInfo:
    ring = np.asarray(ring)
    if ring.shape != (len(points),):
        raise InputError(f"ring must have one entry per point: got shape {ring.shape} for {len(points)} points")
    if not np.all(np.isfinite(ring)):
        raise InputError("ring contains non-finite values")
    r = np.rint(ring).astype(np.int64)
    if r.min() < 0:
        raise InputError("ring ids must be non-negative")
    _, _, el = _spherical(points)
    beam, n = _relabel_by_elevation(r, el)
    if n > MAX_BEAMS:
        raise InputError(f"ring field has {n} distinct values; at most {MAX_BEAMS} beams are supported")
    return BeamInfo(beam, n, "ring", 1.0)


# --------------------------------------------------------------------------- from scan order


@nb.njit(cache=True, nogil=True)
def _order_rows(P, tol_jitter, tol_back, seam_margin):
    """Azimuth and revolution count along the file order.

    Returns (azimuth, row, share of small forward steps, direction). ``row`` counts full
    turns of the unwrapped azimuth from just before the first point.
    """
    n = P.shape[0]
    az = np.empty(n)
    for i in range(n):
        az[i] = np.arctan2(P[i, 1], P[i, 0])
    pos = 0
    for i in range(1, n):
        d = az[i] - az[i - 1]
        if d > np.pi:
            d -= 2 * np.pi
        elif d < -np.pi:
            d += 2 * np.pi
        if d > 0:
            pos += 1
    direction = 1.0 if 2 * pos >= n - 1 else -1.0
    row = np.empty(n, np.int64)
    row[0] = 0
    u = 0.0
    small = 0
    two_pi = 2 * np.pi
    lim = np.radians(2.0)
    for i in range(1, n):
        d = az[i] - az[i - 1]
        if d > np.pi:
            d -= two_pi
        elif d < -np.pi:
            d += two_pi
        d *= direction
        if d >= -tol_jitter and d < lim:
            small += 1
        if d < -tol_back:
            d += two_pi  # a forward jump over a gap of missing returns
        u += d
        row[i] = np.int64(np.floor((u + seam_margin) / two_pi))
    return az, row, small / max(n - 1, 1), direction


def beams_from_order(points: np.ndarray) -> BeamInfo | None:
    """Beams from the file order (one revolution per beam), or None when the order is not a scan."""
    n = len(points)
    if n < 200:
        return None
    P = np.ascontiguousarray(points, dtype=np.float64)
    az, row, small, _ = _order_rows(P, np.radians(0.05), np.radians(20.0), np.radians(1.0))
    # a scan in beam order advances by small forward steps almost everywhere
    if small < 0.9 or row.min() < 0:
        return None
    n_rows = int(row.max()) + 1
    if not (MIN_BEAMS <= n_rows <= MAX_BEAMS):
        return None
    counts = np.bincount(row, minlength=n_rows)
    # rows that are slivers (a few points across a seam) join the previous row
    tiny = counts < max(5, 0.02 * np.median(counts))
    if tiny.any():
        keep_rows = np.flatnonzero(~tiny)
        if len(keep_rows) < MIN_BEAMS:
            return None
        lut = np.clip(np.searchsorted(keep_rows, np.arange(n_rows), side="right") - 1, 0, None)
        row = lut[row]
        n_rows = len(keep_rows)
        counts = np.bincount(row, minlength=n_rows)
    # rows must be distinct elevation bands
    d = np.hypot(P[:, 0], P[:, 1])
    t = P[:, 2] / np.maximum(d, 1e-9)
    mean_t = np.bincount(row, weights=t, minlength=n_rows) / np.maximum(counts, 1)
    var_t = np.bincount(row, weights=t * t, minlength=n_rows) / np.maximum(counts, 1) - mean_t**2
    sep = np.min(np.abs(np.diff(np.sort(mean_t))))
    if sep < np.tan(np.radians(0.05)):
        return None
    # each row a band: its spread well below the spacing of the bands
    if np.median(np.sqrt(np.maximum(var_t, 0))) > 2.0 * np.median(np.abs(np.diff(np.sort(mean_t)))):
        return None
    rank = np.empty(n_rows, dtype=np.int64)
    rank[np.argsort(-mean_t, kind="stable")] = np.arange(n_rows)
    return BeamInfo(rank[row], n_rows, "order", 1.0, azimuth=az)


# --------------------------------------------------------------------------- elevation clustering


def _smooth(h: np.ndarray, width: int) -> np.ndarray:
    k = np.exp(-0.5 * (np.arange(-3 * width, 3 * width + 1) / width) ** 2)
    return np.convolve(h, k / k.sum(), mode="same")


def _find_peaks(h: np.ndarray, min_sep: int) -> np.ndarray:
    """Local maxima of h, greedily kept from the tallest, at least min_sep bins apart."""
    interior = (h[1:-1] > h[:-2]) & (h[1:-1] >= h[2:]) & (h[1:-1] > 0)
    cand = np.flatnonzero(interior) + 1
    cand = cand[np.argsort(-h[cand], kind="stable")]
    taken = np.zeros(len(h), dtype=bool)
    keep = []
    for c in cand:
        lo, hi = max(0, c - min_sep + 1), min(len(h), c + min_sep)
        if not taken[lo:hi].any():
            keep.append(c)
            taken[c] = True
    return np.sort(np.array(keep, dtype=np.int64))


@nb.njit(cache=True, nogil=True)
def _assign_nearest_model(t, invd, caz, saz, c2az, s2az, coef, init, out_beam, out_res):
    # coef: (B, 6) model tan(el) = c0 + c1/d + c2 cos az + c3 sin az + c4 cos 2az + c5 sin 2az
    n = t.shape[0]
    nb_ = coef.shape[0]
    for i in range(n):
        b0 = init[i]
        if b0 < 0:
            out_beam[i] = -1
            out_res[i] = np.inf
            continue
        best = -1
        bestr = np.inf
        for b in range(max(0, b0 - 2), min(nb_, b0 + 3)):
            m = (coef[b, 0] + coef[b, 1] * invd[i] + coef[b, 2] * caz[i] + coef[b, 3] * saz[i]
                 + coef[b, 4] * c2az[i] + coef[b, 5] * s2az[i])
            r = abs(t[i] - m)
            if r < bestr:
                bestr = r
                best = b
        out_beam[i] = best
        out_res[i] = bestr


def _sector_peaks(v: np.ndarray, sector: np.ndarray, n_sec: int, lo: float, bin_w: float, nbins: int):
    """Beam centres (elevation units of ``v``) per azimuth sector: list of sorted arrays."""
    b = np.clip(((v - lo) / bin_w).astype(np.int64), 0, nbins - 1)
    hist = np.bincount(sector * nbins + b, minlength=n_sec * nbins).reshape(n_sec, nbins).astype(np.float64)
    k = np.exp(-0.5 * (np.arange(-4, 5) / 1.5) ** 2)
    k /= k.sum()
    hs = np.apply_along_axis(lambda h: np.convolve(h, k, mode="same"), 1, hist)
    out = []
    for s in range(n_sec):
        h = hs[s]
        pk = _find_peaks(h, min_sep=7)
        if len(pk) == 0:
            out.append(np.zeros(0))
            continue
        pk = pk[h[pk] >= 1.0]
        keep = []
        for i, p in enumerate(pk):
            # a beam is a peak with a valley below half its height on both sides
            left = h[pk[i - 1]:p + 1].min() if i > 0 else h[max(0, p - 12):p + 1].min()
            right = h[p:pk[i + 1] + 1].min() if i + 1 < len(pk) else h[p:p + 13].min()
            if max(left, right) <= 0.6 * h[p]:
                keep.append(p)
        pk = np.array(keep, dtype=np.int64)
        # sub-bin centre: mean of the smoothed histogram around the peak
        cen = []
        for p in pk:
            a, c = max(0, p - 3), min(nbins, p + 4)
            w = h[a:c]
            cen.append(lo + (np.sum(w * np.arange(a, c)) / max(w.sum(), 1e-12) + 0.5) * bin_w)
        out.append(np.array(cen))
    return out


def _track_beams(peaks: list[np.ndarray], tol: float):
    """Link per-sector beam centres around the circle into beams.

    Starts from the sector that shows the most beams (taken as all of them) and walks once
    around in both directions, matching each sector's centres to the running beam
    positions (nearest, within ``tol``). Returns the (n_sec, B) centre table (NaN where a
    beam was not seen in a sector) or None.
    """
    n_sec = len(peaks)
    counts = np.array([len(p) for p in peaks])
    ref = int(np.argmax(counts))
    nb_ = counts[ref]
    if nb_ < MIN_BEAMS:
        return None
    table = np.full((n_sec, nb_), np.nan)
    table[ref] = peaks[ref]
    for direction in (1, -1):
        pos = peaks[ref].copy()
        for step in range(1, n_sec // 2 + 1):
            s = (ref + direction * step) % n_sec
            c = peaks[s]
            if len(c) == 0:
                continue
            j = np.clip(np.searchsorted(pos, c), 1, nb_ - 1)
            near = np.where(np.abs(c - pos[j - 1]) < np.abs(c - pos[j]), j - 1, j)
            dist = np.abs(c - pos[near])
            ok = dist < tol
            # one centre per beam: keep the closest when two claim the same beam
            order = np.argsort(dist)
            used = np.zeros(nb_, dtype=bool)
            for q in order:
                if ok[q] and not used[near[q]]:
                    used[near[q]] = True
                    table[s, near[q]] = c[q]
            seen = ~np.isnan(table[s])
            pos[seen] = table[s, seen]
            pos = np.maximum.accumulate(pos)  # keep the running positions ordered
    return table


def _fill_circular(table: np.ndarray) -> np.ndarray:
    """Interpolate NaNs of each column circularly over sectors."""
    n_sec, nb_ = table.shape
    out = table.copy()
    x = np.arange(n_sec)
    for b in range(nb_):
        col = table[:, b]
        m = ~np.isnan(col)
        if m.sum() == 0:
            continue
        xs = np.concatenate([x[m] - n_sec, x[m], x[m] + n_sec])
        ys = np.tile(col[m], 3)
        out[:, b] = np.interp(x, xs, ys)
    return out


@nb.njit(cache=True, nogil=True)
def _h_scores(tt, iv, sector, pt_band, hs, lo, bin_w, nbins, n_sectors, nband):
    """For each trial offset h: per elevation band, the number of points that sit within
    +-1 bin of a local maximum (>= 2 counts) of their sector's smoothed histogram."""
    n = tt.shape[0]
    scores = np.zeros((hs.shape[0], nband))
    cnt = np.zeros(n_sectors * nbins)
    sm = np.zeros(n_sectors * nbins)
    near = np.zeros(n_sectors * nbins, np.bool_)
    bins = np.empty(n, np.int64)
    for k in range(hs.shape[0]):
        h = hs[k]
        cnt[:] = 0.0
        for i in range(n):
            b = np.int64((tt[i] - h * iv[i] - lo) / bin_w)
            b = min(max(b, 0), nbins - 1)
            bins[i] = sector[i] * nbins + b
            cnt[bins[i]] += 1.0
        for s in range(n_sectors):
            o = s * nbins
            sm[o] = cnt[o]
            sm[o + nbins - 1] = cnt[o + nbins - 1]
            for b in range(1, nbins - 1):
                sm[o + b] = 0.25 * cnt[o + b - 1] + 0.5 * cnt[o + b] + 0.25 * cnt[o + b + 1]
            near[o:o + nbins] = False
            for b in range(1, nbins - 1):
                if sm[o + b] > sm[o + b - 1] and sm[o + b] >= sm[o + b + 1] and sm[o + b] >= 2.0:
                    near[o + b - 1] = True
                    near[o + b] = True
                    near[o + b + 1] = True
        for i in range(n):
            if near[bins[i]]:
                scores[k, pt_band[i]] += 1.0
    return scores


@nb.njit(cache=True, nogil=True)
def _assign_beams(v, iv, s0, s1, w1, table, eb, hb, xb):
    """Nearest beam model per point: centre interpolated between sectors + own offset."""
    n = v.shape[0]
    nbeam = table.shape[1]
    best = np.empty(n, np.int64)
    res = np.empty(n)
    for i in range(n):
        bb, br = 0, np.inf
        for b in range(nbeam):
            pred = table[s0[i], b] * (1.0 - w1[i]) + table[s1[i], b] * w1[i] + eb[b] + hb[b] * (iv[i] - xb[b])
            r = abs(v[i] - pred)
            if r < br:
                br, bb = r, b
        best[i] = bb
        res[i] = br
    return best, res


def beams_from_elevation(points: np.ndarray, *, min_range: float = 1.0, n_sectors: int = 72) -> BeamInfo | None:
    """Beams by clustering elevation angles (any point order), or None when no beams show.

    Works per azimuth sector (a beam's elevation drifts smoothly with azimuth on imperfectly
    calibrated sensors, by up to ~1 degree on KITTI's lower block), after removing a
    vertical offset per 2-degree elevation band; the sectors' beam centres are linked
    around the circle, then each beam gets its own offset and points are re-assigned.
    """
    n = len(points)
    if n < 500:
        return None
    d, az, el = _spherical(points)
    r = np.hypot(d, points[:, 2])
    ok = (r > min_range) & (d > 1e-6)
    if ok.sum() < 500:
        return None
    idx = np.flatnonzero(ok)
    tt = points[idx, 2] / d[idx]
    iv = 1.0 / d[idx]
    lo, hi = np.percentile(tt, [0.05, 99.95])
    if hi - lo <= 0:
        return None
    bin_w = np.tan(np.radians(0.02))
    lo, hi = lo - 20 * bin_w, hi + 20 * bin_w  # room for the outermost beams' peaks
    nbins = int(np.ceil((hi - lo) / bin_w)) + 1
    if nbins > 20_000:
        return None
    # 1) per elevation band (2 deg), the vertical offset h that makes the per-sector
    #    elevation histograms sharpest (a laser block shares one offset)
    sector = np.minimum(((az[idx] + np.pi) / (2 * np.pi) * n_sectors).astype(np.int64), n_sectors - 1)
    band_w = np.tan(np.radians(2.0))
    nband = int((hi - lo) / band_w) + 1
    # score of an offset: the share of points that sit on a sharp peak (within +-1 bin of a
    # local maximum of their sector's histogram). Unlike the sum of squared counts it does
    # not reward an offset that happens to slide one beam's far points onto the next
    # beam's near ones.
    hs = np.arange(-0.5, 0.5001, 0.025)
    pt_band = np.minimum(((tt - lo) / band_w).astype(np.int64), nband - 1)
    scores = _h_scores(tt, iv, sector, pt_band, hs, float(lo), float(bin_w), int(nbins), int(n_sectors), int(nband))
    # ties (a band whose points all lie at one distance cannot tell h) go to h = 0: take
    # the smallest |h| whose score is within 1 % of the band's best
    def pick(hs, scores, tol):
        near_best = scores >= (1.0 - tol) * scores.max(axis=0, keepdims=True)
        return np.array([hs[np.flatnonzero(near_best[:, k])[np.argmin(np.abs(hs[near_best[:, k]]))]]
                         for k in range(scores.shape[1])])

    h_band = pick(hs, scores, 0.01)
    # refine on a 5 mm grid around each band's pick
    fine = np.unique(np.round((h_band[:, None] + np.arange(-0.02, 0.0201, 0.005)[None, :]) / 0.005).astype(np.int64)) * 0.005
    fs = _h_scores(tt, iv, sector, pt_band, fine, float(lo), float(bin_w), int(nbins), int(n_sectors), int(nband))
    for k in range(nband):
        cand = np.abs(fine - h_band[k]) <= 0.0201
        h_band[k] = pick(fine[cand], fs[cand][:, k:k + 1], 0.002)[0]
    band_c = lo + (np.arange(nband) + 0.5) * band_w
    h_pt = np.interp(tt, band_c, h_band)
    v = tt - h_pt * iv
    # 2) beam centres per azimuth sector, linked around the circle
    peaks = _sector_peaks(v, sector, n_sectors, lo, bin_w, nbins)
    ref = peaks[int(np.argmax([len(p) for p in peaks]))]
    if len(ref) < MIN_BEAMS or len(ref) > MAX_BEAMS:
        return None
    spacing = float(np.median(np.diff(ref)))
    table = _track_beams(peaks, tol=0.45 * spacing)
    if table is None:
        return None
    seen = ~np.isnan(table)
    if np.mean(seen.sum(axis=0) >= 3) < 0.8:  # most beams must show in several sectors
        return None
    table = _fill_circular(table)
    nbeam = table.shape[1]
    # 3) assign each point to the nearest beam centre, interpolated in azimuth; then fit
    #    each beam's own vertical offset (1/d term) and re-assign
    fpos = (az[idx] + np.pi) / (2 * np.pi) * n_sectors - 0.5
    s0 = np.floor(fpos).astype(np.int64)
    w1 = fpos - s0
    s0 %= n_sectors
    s1 = (s0 + 1) % n_sectors
    hb = np.zeros(nbeam)   # per-beam vertical offset beyond the band's (the 1/d slope)
    xb = np.zeros(nbeam)   # per-beam mean 1/d
    eb = np.zeros(nbeam)   # per-beam mean residual
    beam_ok = np.zeros(len(idx), dtype=np.int64)
    res = np.zeros(len(idx))
    for _it in range(3):
        beam_ok, res = _assign_beams(v, iv, s0, s1, w1, table, eb, hb, xb)
        inl = res < 0.3 * spacing
        # per-beam straight-line fit of the residual against 1/d among inliers
        e = v - (table[s0, beam_ok] * (1 - w1) + table[s1, beam_ok] * w1)
        bi, xi, ei = beam_ok[inl], iv[inl], e[inl]
        cnt = np.maximum(np.bincount(bi, minlength=nbeam), 1)
        xb = np.bincount(bi, weights=xi, minlength=nbeam) / cnt
        eb = np.bincount(bi, weights=ei, minlength=nbeam) / cnt
        sxx = np.bincount(bi, weights=(xi - xb[bi]) ** 2, minlength=nbeam)
        sxy = np.bincount(bi, weights=(xi - xb[bi]) * (ei - eb[bi]), minlength=nbeam)
        enough = sxx > cnt * 0.005**2  # 1/d must vary for the slope to be known
        hb = np.where(enough, sxy / np.maximum(sxx, 1e-12), 0.0)
    quality = float(np.mean(res < 0.3 * spacing))
    if quality < 0.8:
        return None
    beam = np.full(n, -1, dtype=np.int64)
    good = res < 0.5 * spacing
    beam[idx[good]] = beam_ok[good]
    beam, n_b = _relabel_by_elevation(beam, el)
    if n_b < MIN_BEAMS:
        return None
    return BeamInfo(beam, n_b, "elevation", quality, azimuth=az)


# clouds above LARGE points (maps, merged scans) get cheap necessary tests before the full
# recovery, so that rejecting a map costs little: the scan order must show in the first
# ORDER_PREFIX points, and the elevation beams in a strided sample of ELEVATION_SAMPLE
# points (a 64-beam KITTI scan keeps its 64 beams at half its points, ~62 k, and 61 of them
# at a quarter). A shuffled 128-beam scan of more than LARGE points (dual return) could miss
# its beams there and go to the MLS, which works on any cloud.
LARGE = 300_000
ORDER_PREFIX = 20_000
ELEVATION_SAMPLE = 60_000
FAR_M = 1000.0  # a sensor-frame scan has its median point within this range


def _far_from_origin(points: np.ndarray, n_sample: int = 20_000) -> bool:
    """True when the cloud lies far from the origin (median range > FAR_M): not a scan in
    its sensor frame (a map in UTM coordinates, a scan moved into a world frame)."""
    sub = points[:: max(1, len(points) // n_sample)]
    return bool(np.median(np.einsum("ij,ij->i", sub[:, :3], sub[:, :3])) > FAR_M**2)


def _order_prefix_ok(points: np.ndarray) -> bool:
    P = np.ascontiguousarray(points[:ORDER_PREFIX, :3], dtype=np.float64)
    _, _, small, _ = _order_rows(P, np.radians(0.05), np.radians(20.0), np.radians(1.0))
    return small >= 0.5


def recover_beams(points: np.ndarray, ring: np.ndarray | None = None) -> BeamInfo | None:
    """Beam id per point from ``ring``, else the scan order, else elevation clustering.

    Returns None when the cloud shows no beam structure (not a spinning-LiDAR scan in its
    sensor frame). Clouds far from the origin are rejected at once; clouds of more than
    ``LARGE`` points are tried on a prefix / a sample first (see above), the full recovery
    runs only when those show beams.
    """
    points = np.asarray(points, dtype=np.float64)
    if ring is not None:
        return beams_from_ring(points, ring)
    if len(points) >= 500 and _far_from_origin(points):
        return None
    large = len(points) > LARGE
    if not large or _order_prefix_ok(points):
        info = beams_from_order(points)
        if info is not None:
            return info
    if large:
        step = -(-len(points) // ELEVATION_SAMPLE)
        if beams_from_elevation(points[::step]) is None:
            return None
    return beams_from_elevation(points)
