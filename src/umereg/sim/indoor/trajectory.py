"""Hand-held RGB-D scanning trajectories through the free space of an indoor scene.

The walker moves between random goals (preferring goals in other rooms and away from
earlier goals, so it explores the apartment), on shortest
paths of a 5 cm free-space grid that keep a clearance of at least ``plan_clearance``
(0.4 m) from every obstacle a person would bump into (walls, furniture, anything with a
part between 5 cm and 1.9 m above the floor; rugs are walkable). The grid path is
smoothed (Gaussian, the widest of 0.45 / 0.3 / 0.2 / 0.1 m that keeps the clearance) and
walked at ``step_m`` per frame (default 1.5 cm, 0.45 m/s at 30 Hz) with smooth speed-ups
and slow-downs; at some goals the walker stops and looks around.

The camera is held at 1.2-1.7 m (a per-walk height plus slow bobbing), looks along the
walking direction plus a slow look-around offset (up to about +-75 deg, yaw rate limited to
``max_yaw_step_deg``, 1.2 deg per frame), pitched down by 5-30 deg with slow nodding, and
rolled by a few degrees; small smooth hand shake (a few mm) is added to the position.
Every camera position keeps at least ``min_clearance`` (0.3 m) from the obstacles.

All the time-varying terms are sums of sinusoids and the goals are drawn one after
another from one generator, so a walk is *prefix-stable*: the first ``n`` poses of a
longer walk equal the poses of a walk of ``n`` frames with the same seeds.

Poses are ``T_world_camera`` (4x4, camera -> world), camera frame x right, y down,
z forward.
"""

from __future__ import annotations

import heapq
import math

import numba as nb
import numpy as np
from scipy import ndimage

from umereg.errors import InputError

FREE_RES = 0.05  # free-space grid resolution (m)
BODY_ZMIN, BODY_ZMAX = 0.05, 1.9  # parts between these heights block walking (m)


def free_space(scene, res: float = FREE_RES, z_min: float = BODY_ZMIN, z_max: float = BODY_ZMAX):
    """Walkable free space of ``scene`` on a ``res`` grid over the apartment.

    Returns ``(clearance, origin)``: clearance (ny, nx) float64 in metres from each cell
    centre to the nearest blocked cell (0 in blocked cells), and ``(x0, y0)`` of cell
    ``[0, 0]``'s corner. Free = inside a room or an interior door passage, outside the
    footprint of every primitive that has a part between ``z_min`` and ``z_max``.
    """
    x0, x1, y0, y1 = scene.bounds
    nx = int(math.ceil((x1 - x0) / res))
    ny = int(math.ceil((y1 - y0) / res))
    xs = x0 + (np.arange(nx) + 0.5) * res
    ys = y0 + (np.arange(ny) + 0.5) * res
    free = np.zeros((ny, nx), dtype=bool)

    def rect(a0, a1, b0, b1, value):
        i0, i1 = np.searchsorted(xs, a0), np.searchsorted(xs, a1, side="right")
        j0, j1 = np.searchsorted(ys, b0), np.searchsorted(ys, b1, side="right")
        free[j0:j1, i0:i1] = value

    for r in scene.rooms:
        rect(r[0], r[1], r[2], r[3], True)
    for d in scene.doors:
        if d["outer"]:
            continue
        t, u, w = d["thickness"] / 2 + res, d["u"], d["width"] / 2
        if d["axis"] == 0:
            rect(d["c"] - t, d["c"] + t, u - w, u + w, True)
        else:
            rect(u - w, u + w, d["c"] - t, d["c"] + t, True)
    p = scene.prims
    R, h, c = p["rot"], p["half"], p["center"]
    ez = np.einsum("nj,nj->n", np.abs(R[:, 2, :]), h)
    zlo, zhi = c[:, 2] - ez, c[:, 2] + ez
    block = (zhi > z_min) & (zlo < z_max)
    for k in np.flatnonzero(block):
        Rk = R[k]
        if abs(Rk[2, 2]) > 1 - 1e-9:  # yawed: rotated rectangle footprint
            ax, ay, hx, hy = Rk[0, 0], Rk[1, 0], h[k, 0], h[k, 1]
            ex = abs(ax) * hx + abs(ay) * hy
            ey = abs(ay) * hx + abs(ax) * hy
        else:
            e = np.abs(Rk) @ h[k]
            ax, ay, hx, hy, ex, ey = 1.0, 0.0, e[0], e[1], e[0], e[1]
        i0, i1 = np.searchsorted(xs, c[k, 0] - ex - res), np.searchsorted(xs, c[k, 0] + ex + res)
        j0, j1 = np.searchsorted(ys, c[k, 1] - ey - res), np.searchsorted(ys, c[k, 1] + ey + res)
        if i1 <= i0 or j1 <= j0:
            continue
        X, Y = np.meshgrid(xs[i0:i1] - c[k, 0], ys[j0:j1] - c[k, 1])
        lx = ax * X + ay * Y
        ly = -ay * X + ax * Y
        m = (np.abs(lx) <= hx + 0.71 * res) & (np.abs(ly) <= hy + 0.71 * res)
        free[j0:j1, i0:i1] &= ~m
    clearance = ndimage.distance_transform_edt(free) * res - 0.5 * res
    clearance[~free] = 0.0
    return np.maximum(clearance, 0.0), (x0, y0)


_STEPS = np.array([[0, 1], [0, -1], [1, 0], [-1, 0], [1, 1], [1, -1], [-1, 1], [-1, -1]], dtype=np.int64)


@nb.njit(cache=True)
def _dijkstra(allowed, penalty, start, steps):
    """Single-source shortest paths on an 8-connected grid (cell costs ``1 + penalty``)."""
    ny, nx = allowed.shape
    dist = np.full(ny * nx, np.inf)
    prev = np.full(ny * nx, -1, dtype=np.int64)
    dist[start] = 0.0
    heap = [(0.0, start)]
    while len(heap) > 0:
        d, c = heapq.heappop(heap)
        if d > dist[c]:
            continue
        cy = c // nx
        cx = c - cy * nx
        for k in range(8):
            yy = cy + steps[k, 0]
            xx = cx + steps[k, 1]
            if yy < 0 or yy >= ny or xx < 0 or xx >= nx or not allowed[yy, xx]:
                continue
            if k >= 4 and not (allowed[cy, xx] and allowed[yy, cx]):
                continue
            n = yy * nx + xx
            nd = d + (1.4142135623730951 if k >= 4 else 1.0) * (1.0 + penalty[yy, xx])
            if nd < dist[n]:
                dist[n] = nd
                prev[n] = c
                heapq.heappush(heap, (nd, n))
    return dist, prev


def _smooth(path, sigma, step):
    if sigma <= 0:
        return path
    k = max(1, int(round(sigma / step)))
    pad = np.concatenate([np.repeat(path[:1], 3 * k, 0), path, np.repeat(path[-1:], 3 * k, 0)])
    return np.stack([ndimage.gaussian_filter1d(pad[:, a], k, mode="nearest")[3 * k:-3 * k] for a in range(2)], 1)


def _resample(poly, step):
    seg = np.linalg.norm(np.diff(poly, axis=0), axis=1)
    keep = np.concatenate([[True], seg > 1e-9])
    poly = poly[keep]
    s = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(poly, axis=0), axis=1))])
    if s[-1] < step:
        return poly[:1].copy(), s[-1]
    q = np.arange(0.0, s[-1], step)
    return np.stack([np.interp(q, s, poly[:, 0]), np.interp(q, s, poly[:, 1])], 1), s[-1]


def _sines(rng, n_terms, amp, period_lo, period_hi):
    """A random smooth signal of time (frames): a sum of sinusoids, std about ``amp``."""
    periods = rng.uniform(period_lo, period_hi, n_terms)
    phases = rng.uniform(0, 2 * math.pi, n_terms)
    w = rng.uniform(0.5, 1.0, n_terms)
    w *= amp * math.sqrt(2.0) / math.sqrt((w ** 2).sum())
    return lambda t: (w[None, :] * np.sin(2 * math.pi * np.asarray(t, float)[:, None] / periods[None, :]
                                          + phases[None, :])).sum(1)


def _check_int(name, v, lo, hi):
    if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or not lo <= v <= hi:
        raise InputError(f"{name} must be an integer in [{lo}, {hi}], got {v!r}")
    return int(v)


def _check_float(name, v, lo, hi):
    if isinstance(v, bool) or not isinstance(v, (int, float, np.integer, np.floating)) or not (
            math.isfinite(v) and lo <= v <= hi):
        raise InputError(f"{name} must be a number in [{lo}, {hi}], got {v!r}")
    return float(v)


def generate_walk(scene, n_frames: int, seed: int = 0, *, step_m: float = 0.015, max_yaw_step_deg: float = 1.2,
                  height_range: tuple[float, float] = (1.2, 1.7), min_clearance: float = 0.3,
                  plan_clearance: float = 0.4, return_info: bool = False):
    """``n_frames`` hand-held camera poses ``T_world_camera`` (n, 4, 4) walking through
    ``scene`` (see the module docstring). Deterministic in ``(scene.seed, n_rooms, seed,
    arguments)`` and prefix-stable in ``n_frames``.

    ``step_m``: walking distance per frame at full speed (m); ``max_yaw_step_deg``: the yaw
    rate limit (deg per frame); ``height_range``: camera heights (m); ``min_clearance``:
    guaranteed distance (m) of every camera position from the walking obstacles;
    ``plan_clearance``: clearance (m) the planned paths keep where the room allows.
    With ``return_info`` also a dict (clearance map, path, goals).
    """
    n_frames = _check_int("n_frames", n_frames, 1, 1_000_000)
    seed = _check_int("seed", seed, 0, 2**63 - 1)
    step_m = _check_float("step_m", step_m, 0.001, 0.2)
    max_yaw = math.radians(_check_float("max_yaw_step_deg", max_yaw_step_deg, 0.05, 20.0))
    if len(height_range) != 2:
        raise InputError(f"height_range must be (low, high) in metres, got {height_range!r}")
    h_lo = _check_float("height_range[0]", height_range[0], 0.3, 3.0)
    h_hi = _check_float("height_range[1]", height_range[1], h_lo, 3.0)
    if h_hi > scene.height - 0.3:
        raise InputError(f"height_range {height_range} leaves less than 0.3 m to the {scene.height:.2f} m ceiling")
    min_clearance = _check_float("min_clearance", min_clearance, 0.0, 2.0)
    plan_clearance = _check_float("plan_clearance", plan_clearance, min_clearance, 3.0)

    rng = np.random.default_rng([int(scene.seed), int(scene.n_rooms), seed, 0x7A11])  # start and goals
    rng_m = np.random.default_rng([int(scene.seed), int(scene.n_rooms), seed, 0x30E5])  # motion terms
    clr, (gx0, gy0) = free_space(scene)
    ny, nx = clr.shape
    need = min_clearance + 0.02
    # paths may pass anywhere with the minimum clearance (narrow doors), preferring open
    # space (cost); goals and the start keep the planning clearance where the room allows
    passable = clr >= need + 0.005
    c_plan = plan_clearance
    if (clr >= c_plan).sum() < 50:
        c_plan = max(need + 0.03, float(np.quantile(clr[clr > 0], 0.9)) if (clr > 0).any() else 0.0)
    roomy = clr >= c_plan
    if roomy.sum() < 10 or c_plan < need:
        raise InputError(f"scene {scene.seed} has no free space with {min_clearance} m clearance for a walk")
    penalty = np.clip((0.8 - clr) / 0.8, 0.0, 1.0) * 4.0
    # start in the largest connected passable component, well clear of everything
    lab, n_lab = ndimage.label(passable, structure=np.ones((3, 3)))
    sizes = ndimage.sum(roomy, lab, index=np.arange(1, n_lab + 1))
    comp = lab == (1 + int(np.argmax(sizes)))
    cand = np.flatnonzero(comp.ravel() & (clr.ravel() >= min(0.6, clr[comp & roomy].max())))
    cur = int(cand[int(rng.integers(len(cand)))])

    def cell_xy(c):
        c = np.asarray(c)
        return np.stack([gx0 + (c % nx + 0.5) * FREE_RES, gy0 + (c // nx + 0.5) * FREE_RES], -1)

    def clr_at(xy):
        return ndimage.map_coordinates(clr, [(xy[:, 1] - gy0) / FREE_RES - 0.5, (xy[:, 0] - gx0) / FREE_RES - 0.5],
                                       order=1, mode="nearest")

    # ---- legs one after another until the walk is long enough (plus a margin); each leg is
    # a shortest grid path to a random goal, smoothed with its end points pinned
    ds = 0.01  # path sampling (m)
    legs = [cell_xy(cur)[None]]
    stops: list[tuple[float, int]] = []  # (arc length, dwell frames) at every goal
    goals = [cur]
    s_total = 0.0
    frames_est = 0.0
    while frames_est < n_frames + 300:
        dist, prev = _dijkstra(passable, penalty, cur, _STEPS)
        L = dist * FREE_RES
        ok = np.isfinite(L) & (L > 1.5) & (L < 9.0) & roomy.ravel()
        if not ok.any():
            ok = np.isfinite(L) & (L > 0.3) & roomy.ravel()
        if not ok.any():
            raise InputError(f"scene {scene.seed}: the free space around the start is too small for a walk")
        idx = np.flatnonzero(ok.ravel())
        r_cur = int(scene.room_at(cell_xy(cur)[None])[0])
        cxy = cell_xy(idx)
        seen = cell_xy(np.array(goals))
        novelty = np.sqrt(((cxy[:, None, :] - seen[None, :, :]) ** 2).sum(-1)).min(1)  # m to the nearest old goal
        w = np.where(scene.room_at(cxy) != r_cur, 3.0, 1.0) * (0.5 + clr.ravel()[idx]) * (0.3 + novelty)
        goal = int(idx[int(rng.choice(len(idx), p=w / w.sum()))])
        chain = [goal]
        while chain[-1] != cur:
            chain.append(int(prev[chain[-1]]))
        poly = cell_xy(np.array(chain[::-1]))
        dense, length = _resample(poly, ds)
        dense = np.concatenate([dense, poly[-1:]])
        leg = dense
        for sigma in (0.45, 0.3, 0.2, 0.1):
            sm = _smooth(dense, sigma, ds)
            a = np.linspace(0.0, 1.0, len(sm))[:, None]
            sm = sm + (1 - a) * (dense[0] - sm[0]) + a * (dense[-1] - sm[-1])
            if clr_at(sm).min() >= need:
                leg = sm
                break
        legs.append(leg[1:])
        s_total += (len(leg) - 1) * ds
        nd = int(rng.integers(20, 120)) if rng.random() < 0.5 else 0
        stops.append((s_total, nd))
        frames_est += length / step_m * 1.3 + nd
        goals.append(goal)
        cur = goal
    path = np.concatenate(legs)
    total = (len(path) - 1) * ds

    # ---- time parametrisation: slow down into every goal, stand still for the dwell
    speed_mod = _sines(rng_m, 3, 0.18, 60, 240)(np.arange(n_frames, dtype=np.float64))
    accel = 0.35  # m to speed up / slow down around a goal
    s_frames = np.empty(n_frames)
    s = 0.0
    k = 0
    q = 0  # next stop
    while k < n_frames:
        d_stop = stops[q][0] - s if q < len(stops) else np.inf
        prev_stop = stops[q - 1][0] if q > 0 else -np.inf
        f = min(1.0, (d_stop + 0.03) / accel, (s - prev_stop + 0.03) / accel)
        v = step_m * max(0.15, f) * (1.0 + speed_mod[k])
        if q < len(stops) and d_stop <= v:
            s = stops[q][0]
            for _ in range(1 + stops[q][1]):
                if k >= n_frames:
                    break
                s_frames[k] = s
                k += 1
            q += 1
            continue
        s = min(s + v, total)
        s_frames[k] = s
        k += 1
    fi = np.clip(s_frames / ds, 0, len(path) - 1)
    i0 = np.floor(fi).astype(int)
    i1 = np.minimum(i0 + 1, len(path) - 1)
    a = (fi - i0)[:, None]
    xy = path[i0] * (1 - a) + path[i1] * a
    # heading: direction of the path around the current arc length
    look = max(1, int(round(0.15 / ds)))
    j0 = np.clip(np.round(fi).astype(int) - look, 0, len(path) - 1)
    j1 = np.clip(np.round(fi).astype(int) + look, 0, len(path) - 1)
    dvec = path[j1] - path[j0]
    heading = np.arctan2(dvec[:, 1], dvec[:, 0])

    t = np.arange(n_frames, dtype=np.float64)
    look_off = _sines(rng_m, 3, math.radians(rng_m.uniform(30, 50)), 150, 450)(t)
    pitch0 = math.radians(rng_m.uniform(-30, -5))
    pitch = pitch0 + _sines(rng_m, 3, math.radians(rng_m.uniform(4, 10)), 90, 300)(t)
    roll = _sines(rng_m, 2, math.radians(rng_m.uniform(1, 3)), 60, 240)(t)
    h0 = rng_m.uniform(h_lo + 0.08, h_hi - 0.08) if h_hi - h_lo > 0.16 else (h_lo + h_hi) / 2
    height = np.clip(h0 + _sines(rng_m, 2, 0.04, 60, 200)(t), h_lo, h_hi)
    shake = np.stack([_sines(rng_m, 3, 0.003, 8, 40)(t) for _ in range(3)], 1)
    # yaw: rate- and acceleration-limited pursuit of heading + look-around offset
    yaw = np.empty(n_frames)
    y_cur = heading[0] + look_off[0]
    rate = 0.0
    acc = max_yaw / 8.0
    for k in range(n_frames):
        err = (heading[k] + look_off[k] - y_cur + math.pi) % (2 * math.pi) - math.pi
        want = float(np.clip(0.06 * err, -max_yaw, max_yaw))
        rate += float(np.clip(want - rate, -acc, acc))
        y_cur += rate
        yaw[k] = y_cur
    pos = np.concatenate([xy, height[:, None]], 1) + shake
    # hand shake must not eat into the clearance
    pos[:, :2] = np.where((clr_at(pos[:, :2]) >= min_clearance)[:, None], pos[:, :2], xy)

    cy, sy = np.cos(yaw), np.sin(yaw)
    cp, sp = np.cos(pitch), np.sin(pitch)
    cr, sr = np.cos(roll), np.sin(roll)
    fwd = np.stack([cp * cy, cp * sy, sp], 1)  # camera z
    left = np.stack([-sy, cy, np.zeros_like(cy)], 1)
    up = np.cross(fwd, left)
    # roll about the optical axis
    left_r = cr[:, None] * left + sr[:, None] * up
    up_r = np.cross(fwd, left_r)
    T = np.zeros((n_frames, 4, 4))
    T[:, :3, 0] = -left_r  # camera x: right
    T[:, :3, 1] = -up_r  # camera y: down
    T[:, :3, 2] = fwd
    T[:, :3, 3] = pos
    T[:, 3, 3] = 1.0
    if return_info:
        return T, dict(clearance=clr, origin=(gx0, gy0), res=FREE_RES, path=path, goals=goals,
                       plan_clearance=c_plan, passable=passable)
    return T
