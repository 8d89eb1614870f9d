"""Free-space violations: does the answer put surfaces of one scan where the other saw nothing?

A LiDAR return at range R along a ray means the space along that ray up to R was empty
when the scan was taken. Under a *right* transform the points of the other scan lie on
those surfaces or behind them (occluded); under a *wrong* one, walls and cars of one scan
land in what the other saw as open road or sky. For a transform ``T_target_source``::

    from umereg.freespace import free_space
    s = free_space(src_pts, tgt_pts, T_target_source, src_sensor, tgt_sensor, d=0.2)
    s["freespace_violation"]          # share of source points lying in the target's free space
    s["freespace_violation_reverse"]  # share of target points lying in the source's free space

How (each side the same way, here the target's free space):

* the target's *range image*: its points as seen from its sensor, binned by azimuth and
  elevation (``az_deg`` x ``el_deg`` pixels over the whole sphere), each pixel keeping the
  nearest return; then each pixel takes the nearest return of its (2w+1)^2 neighbourhood
  (``window`` = w; azimuth wraps), so that the free space is *shrunk* at depth edges and
  across the gaps between beams (a VLP-16's 2 deg rows, the range spread of the ground
  at grazing angles) - a violation has to be clear;
* a subsample of the source points (a stride, at most ``max_points``) moved by T into the
  target's frame: a point whose pixel neighbourhood has no return is *unseen* (sky, a
  dropout, outside the field of view: no evidence either way) and so is one nearer to the
  sensor than ``min_range`` (its blind zone); a seen point is a *violation* when its range
  r < R - margin(R), margin(R) = ``margin`` * d + ``margin_rel`` * R (d: the preset's ICP
  distance, so the margin scales with the preset);
* ``freespace_violation`` = violations / seen, ``freespace_seen`` = seen / tested (NaN
  when there is nothing to test, or no point is seen).

The test is blind to one kind of wrong answer: one that turns a scan *upside down* onto
the other's ground (a roll of ~180 deg: both ground planes coincide, and everything the
turned scan saw above its ground now lies below the other's, where neither sensor can
see - no point is in front of a surface, from either side). A mirror image is matched
that way, and a few wrong answers of the training rows are such flips. So the result also
carries ``tilt_deg``, the angle between the two sensors' up (z) axes under the answer:
a few degrees for cars on a road (tilted mounts: tens), > 90 deg for a flip.

It needs each cloud's sensor position (the pipeline: the origin of the input frame, i.e.
``-PreparedCloud.origin`` in its local frame) and is meaningful only for single-viewpoint
scans - not for fused depth fragments or object scans, where the pipeline leaves it out.
Pure numpy + numba, single-threaded; ~3 ms per pair for voxelised KITTI scans (~20 000 points each).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numba as nb
import numpy as np

__all__ = ["FreeSpaceConfig", "SIGNALS", "free_space", "range_image", "tilt_deg", "violations"]

SIGNALS = ("freespace_violation", "freespace_violation_reverse", "freespace_seen", "freespace_seen_reverse", "tilt_deg")

# ``pipeline._signals`` adds these signals when ``RegistrationConfig.sensor_frame`` says the
# clouds are single-viewpoint scans with the sensor at the origin of the input frame and z up
# (the outdoor preset; depth fragments and object scans have no single sensor origin).


@dataclass(frozen=True)
class FreeSpaceConfig:
    """The range images' pixels and the margin (lengths in units of the ICP distance d)."""

    az_deg: float = 1.0  # azimuth bin
    el_deg: float = 1.0  # elevation bin (the image covers -90 .. 90 deg)
    window: int = 1  # each pixel takes the nearest return within +- window pixels
    margin: float = 3.0  # violation: r < R - (margin * d + margin_rel * R)
    margin_rel: float = 0.05
    min_range: float = 5.0  # in units of d: nearer points (the sensor's blind zone) are not tested
    max_points: int = 20000  # points tested per side (a stride subsample)


DEFAULT = FreeSpaceConfig()


@nb.njit(cache=True)
def _range_image(points, sensor, n_az, n_el, min_range):
    """Nearest range per (elevation, azimuth) pixel of ``points`` seen from ``sensor`` (inf: no return)."""
    img = np.full((n_el, n_az), np.inf, dtype=np.float32)
    sa = n_az / (2.0 * math.pi)
    se = n_el / math.pi
    for i in range(points.shape[0]):
        x = points[i, 0] - sensor[0]
        y = points[i, 1] - sensor[1]
        z = points[i, 2] - sensor[2]
        r = math.sqrt(x * x + y * y + z * z)
        if not (r >= min_range) or not math.isfinite(r):
            continue
        a = int((math.atan2(y, x) + math.pi) * sa)
        e = int((math.asin(min(max(z / r, -1.0), 1.0)) + 0.5 * math.pi) * se)
        a = min(max(a, 0), n_az - 1)
        e = min(max(e, 0), n_el - 1)
        if r < img[e, a]:
            img[e, a] = r
    return img


@nb.njit(cache=True)
def _erode(img, w):
    """Min over the (2w+1)^2 neighbourhood; azimuth (columns) wraps, elevation does not."""
    n_el, n_az = img.shape
    if w <= 0:
        return img.copy()
    tmp = np.full_like(img, np.inf)
    for e in range(n_el):  # along azimuth, wrapping
        for a in range(n_az):
            m = img[e, a]
            for k in range(-w, w + 1):
                v = img[e, (a + k) % n_az]
                if v < m:
                    m = v
            tmp[e, a] = m
    out = np.full_like(img, np.inf)
    for e in range(n_el):  # along elevation
        lo, hi = max(0, e - w), min(n_el - 1, e + w)
        for a in range(n_az):
            m = tmp[e, a]
            for k in range(lo, hi + 1):
                v = tmp[k, a]
                if v < m:
                    m = v
            out[e, a] = m
    return out


@nb.njit(cache=True)
def _violations(points, T, sensor, img, min_range, margin_abs, margin_rel, stride):
    """(tested, seen, violations) of ``points`` moved by ``T`` against ``img`` (seen from ``sensor``)."""
    n_el, n_az = img.shape
    sa = n_az / (2.0 * math.pi)
    se = n_el / math.pi
    tested = 0
    seen = 0
    viol = 0
    for i in range(0, points.shape[0], stride):
        px, py, pz = points[i, 0], points[i, 1], points[i, 2]
        x = T[0, 0] * px + T[0, 1] * py + T[0, 2] * pz + T[0, 3] - sensor[0]
        y = T[1, 0] * px + T[1, 1] * py + T[1, 2] * pz + T[1, 3] - sensor[1]
        z = T[2, 0] * px + T[2, 1] * py + T[2, 2] * pz + T[2, 3] - sensor[2]
        r = math.sqrt(x * x + y * y + z * z)
        if not math.isfinite(r):
            continue
        tested += 1
        if r < min_range:
            continue
        a = int((math.atan2(y, x) + math.pi) * sa)
        e = int((math.asin(min(max(z / r, -1.0), 1.0)) + 0.5 * math.pi) * se)
        a = min(max(a, 0), n_az - 1)
        e = min(max(e, 0), n_el - 1)
        R = img[e, a]
        if not math.isfinite(R):
            continue
        seen += 1
        if r < R - (margin_abs + margin_rel * R):
            viol += 1
    return tested, seen, viol


def _as_points(points) -> np.ndarray:
    p = np.ascontiguousarray(np.asarray(points, dtype=np.float64))
    if p.ndim != 2 or (p.size and p.shape[1] != 3):
        raise ValueError(f"points must be (N, 3), got shape {p.shape}")
    return p.reshape(-1, 3)


def _shape(config: FreeSpaceConfig) -> tuple[int, int]:
    return max(1, int(round(360.0 / config.az_deg))), max(1, int(round(180.0 / config.el_deg)))


def range_image(points, sensor, d: float, config: FreeSpaceConfig = DEFAULT) -> np.ndarray:
    """The (eroded) nearest-range image of ``points`` seen from ``sensor``: (n_el, n_az)
    float32, rows from elevation -90 deg up, columns from azimuth -180 deg; inf = no return."""
    n_az, n_el = _shape(config)
    img = _range_image(_as_points(points), np.asarray(sensor, dtype=np.float64).reshape(3), n_az, n_el,
                       float(config.min_range * d))
    return _erode(img, int(config.window))


def violations(points, T, sensor, image: np.ndarray, d: float, config: FreeSpaceConfig = DEFAULT
               ) -> tuple[float, float]:
    """``(violation share, seen share)`` of ``points`` moved by ``T`` into the frame of
    ``image`` (a :func:`range_image` seen from ``sensor``); NaN where undefined."""
    p = _as_points(points)
    if len(p) == 0:
        return float("nan"), float("nan")
    stride = max(1, -(-len(p) // max(1, int(config.max_points))))
    tested, seen, viol = _violations(p, np.ascontiguousarray(T, dtype=np.float64),
                                     np.asarray(sensor, dtype=np.float64).reshape(3), image,
                                     float(config.min_range * d), float(config.margin * d), float(config.margin_rel),
                                     stride)
    if tested == 0:
        return float("nan"), float("nan")
    return (viol / seen if seen else float("nan")), seen / tested


def tilt_deg(T_target_source) -> float:
    """Angle (deg) between the target's z axis and the source's z axis moved by T (NaN if not finite)."""
    T = np.asarray(T_target_source, dtype=np.float64)
    if T.shape not in ((4, 4), (3, 3)) or not np.all(np.isfinite(T[:3, :3])):
        return float("nan")
    z = T[:3, 2]
    n = float(np.linalg.norm(z))
    return float(np.degrees(np.arccos(np.clip(z[2] / n, -1.0, 1.0)))) if n > 0 else float("nan")


def free_space(source, target, T_target_source, source_sensor, target_sensor, d: float,
               config: FreeSpaceConfig = DEFAULT) -> dict[str, float]:
    """Free-space violation and seen shares of both sides, and the tilt (``SIGNALS``), for
    ``T_target_source``.

    ``source`` / ``target``: (N, 3) points, each in its own frame; ``*_sensor``: the sensor
    position in that frame; ``d``: the length unit of the margins (the ICP distance).
    Every value is NaN when it is undefined (an empty cloud, a non-finite transform).
    """
    nan = float("nan")
    out = dict.fromkeys(SIGNALS, nan)
    T = np.asarray(T_target_source, dtype=np.float64)
    src, tgt = _as_points(source), _as_points(target)
    if T.shape != (4, 4) or not np.all(np.isfinite(T)):
        return out
    out["tilt_deg"] = tilt_deg(T)
    if not (d > 0) or len(src) == 0 or len(tgt) == 0:
        return out
    s_sensor = np.asarray(source_sensor, dtype=np.float64).reshape(3)
    t_sensor = np.asarray(target_sensor, dtype=np.float64).reshape(3)
    img_t = range_image(tgt, t_sensor, d, config)
    img_s = range_image(src, s_sensor, d, config)
    out["freespace_violation"], out["freespace_seen"] = violations(src, T, t_sensor, img_t, d, config)
    Ti = np.linalg.inv(T)
    out["freespace_violation_reverse"], out["freespace_seen_reverse"] = violations(tgt, Ti, s_sensor, img_s, d, config)
    return out
