"""Vehicle trajectories on a world's road network.

A route is a random walk over the junction graph that drives in the right-hand lane,
prefers to keep turning to the same side (so it circles blocks and comes back to
junctions from other directions), sometimes turns around at a junction or mid-block
(driving back on the opposite lane) and turns around at dead ends. The route is
turned into a smooth path (straight lane pieces joined by cubic Hermite curves inside
junctions), sampled every ~1 m (slower in curves, like a car at 10 Hz), and every
sample gets the full 6-DoF pose of the sensor: heading from the path, pitch and roll
from the terrain under the four wheels, plus a little suspension jitter.

Poses are ``T_world_sensor`` (4x4, sensor -> world) with x forward, y left, z up.
"""

from __future__ import annotations

import math

import numpy as np

from umereg.errors import InputError

WHEELBASE_HALF = 1.35
TRACK_HALF = 0.78


def lane_offset(hw: float) -> float:
    """Distance of the right-hand lane centre from the road centreline (m)."""
    if hw >= 4.9:  # parked cars at the curb: keep ~0.6 m between the ego car and them
        return float(min(hw / 2, hw - 3.9))
    return float(min(hw / 2, 2.4))


def pose_on_ground(world, x: float, y: float, yaw: float, mount_height: float,
                   pitch_jitter: float = 0.0, roll_jitter: float = 0.0) -> np.ndarray:
    """``T_world_sensor`` of a car standing at (x, y) heading ``yaw`` on the terrain."""
    return poses_on_ground(world, np.array([[x, y]]), np.array([yaw]), mount_height,
                           np.array([pitch_jitter]), np.array([roll_jitter]))[0]


def poses_on_ground(world, xy, yaw, mount_height, pitch_jitter=None, roll_jitter=None) -> np.ndarray:
    xy = np.asarray(xy, float).reshape(-1, 2)
    yaw = np.asarray(yaw, float).reshape(-1)
    n = len(xy)
    f = np.stack([np.cos(yaw), np.sin(yaw)], 1)
    left = np.stack([-f[:, 1], f[:, 0]], 1)
    wheels = []
    for sf in (1.0, -1.0):
        for sl in (1.0, -1.0):
            wheels.append(xy + sf * WHEELBASE_HALF * f + sl * TRACK_HALF * left)
    z = world.ground_height(np.concatenate(wheels)).reshape(4, n)  # FL, FR, RL, RR
    zf, zr = 0.5 * (z[0] + z[1]), 0.5 * (z[2] + z[3])
    zl, zrt = 0.5 * (z[0] + z[2]), 0.5 * (z[1] + z[3])
    slope_f = (zf - zr) / (2 * WHEELBASE_HALF)
    slope_l = (zl - zrt) / (2 * TRACK_HALF)
    if pitch_jitter is not None:
        slope_f = slope_f + np.tan(pitch_jitter)
    if roll_jitter is not None:
        slope_l = slope_l + np.tan(roll_jitter)
    F = np.concatenate([f, slope_f[:, None]], 1)
    F /= np.linalg.norm(F, axis=1, keepdims=True)
    Lv = np.concatenate([left, slope_l[:, None]], 1)
    Lv -= np.einsum("ij,ij->i", Lv, F)[:, None] * F
    Lv /= np.linalg.norm(Lv, axis=1, keepdims=True)
    U = np.cross(F, Lv)
    z0 = z.mean(0)
    T = np.zeros((n, 4, 4))
    T[:, :3, 0], T[:, :3, 1], T[:, :3, 2] = F, Lv, U
    T[:, :3, 3] = np.concatenate([xy, z0[:, None]], 1) + mount_height * U
    T[:, 3, 3] = 1.0
    return T


# ---------------------------------------------------------------------------- routing


def _trim(world, v: int) -> float:
    """Where the straight lane stops before node ``v``: at least 3 m, and in a junction about
    the widest road's half width + 3 m (sharp-angled junctions have a larger marking-free
    radius, but turning from further out would cut across the sidewalk between the roads)."""
    r = float(world.node_radius[v])
    if r > 0:
        r = min(r, float(world.node_hw[v]) + 3.0)
    return max(r, 3.0)


def _trims(world, a: int, b: int, L: float) -> tuple[float, float]:
    """Lengths cut off a link a-b at both ends for the junctions, leaving at least 2 m of
    straight lane."""
    ra, rb = _trim(world, a), _trim(world, b)
    if ra + rb > L - 2.0:
        f = max(L - 2.0, 0.5) / (ra + rb)
        ra, rb = ra * f, rb * f
    return ra, rb


def _adjacency(world):
    adj: dict[int, list[tuple[int, int]]] = {i: [] for i in range(len(world.nodes))}
    for e, (a, b) in enumerate(world.edges):
        adj[int(a)].append((int(b), e))
        adj[int(b)].append((int(a), e))
    return adj


def _route(world, rng, length_needed):
    """List of legs (a, b, e, s_uturn): drive a -> b on edge e (or turn at s_uturn, back to a)."""
    adj = _adjacency(world)
    nodes = world.nodes
    mids = 0.5 * (nodes[world.edges[:, 0]] + nodes[world.edges[:, 1]])
    lens = np.linalg.norm(nodes[world.edges[:, 1]] - nodes[world.edges[:, 0]], axis=1)
    near = np.flatnonzero(np.linalg.norm(mids, axis=1) < 110.0)
    if len(near) == 0:
        near = np.arange(len(world.edges))
    e = int(rng.choice(near))
    a, b = (int(world.edges[e, 0]), int(world.edges[e, 1])) if rng.random() < 0.5 else (
        int(world.edges[e, 1]), int(world.edges[e, 0]))
    pref = 1.0 if rng.random() < 0.5 else -1.0  # +1: keep turning left, -1: right
    legs = []
    total = 0.0
    while total < length_needed:
        L = float(lens[e])
        r_a, r_b = _trims(world, a, b, L)
        if L - r_a - r_b > 30.0 and rng.random() < 0.15:
            s_u = float(rng.uniform(r_a + 8.0, L - r_b - 12.0))
            legs.append((a, b, e, s_u))
            total += 2 * s_u
            nxt_from, at = b, a  # back at a, arriving along edge e from b's side
        else:
            legs.append((a, b, e, None))
            total += L
            nxt_from, at = a, b
        # choose the next leg at node `at`, arriving from `nxt_from`
        d_in = nodes[at] - nodes[nxt_from]
        d_in /= np.linalg.norm(d_in)
        opts = [(o, ee) for o, ee in adj[at] if o != nxt_from]
        if not opts:
            a, b, e = at, nxt_from, [ee for o, ee in adj[at] if o == nxt_from][0]
            continue
        if rng.random() < 0.07:  # turn around at the junction
            e = [ee for o, ee in adj[at] if o == nxt_from][0]
            a, b = at, nxt_from
            continue
        w = []
        for o, ee in opts:
            d = nodes[o] - nodes[at]
            d /= np.linalg.norm(d)
            cross = d_in[0] * d[1] - d_in[1] * d[0]
            dot = float(np.dot(d_in, d))
            if dot > 0.8:
                w.append(1.2)  # straight on
            elif cross * pref > 0:
                w.append(6.0)  # turn to the preferred side
            else:
                w.append(0.8)
        w = np.asarray(w) / np.sum(w)
        k = int(rng.choice(len(opts), p=w))
        if rng.random() < 0.08:
            pref = -pref
        a, (b, e) = at, opts[k]
    return legs


# ---------------------------------------------------------------------------- geometry


def _hermite(P, m0, Q, m1, n):
    t = np.linspace(0.0, 1.0, n)[:, None]
    h00 = 2 * t**3 - 3 * t**2 + 1
    h10 = t**3 - 2 * t**2 + t
    h01 = -2 * t**3 + 3 * t**2
    h11 = t**3 - t**2
    return h00 * P + h10 * m0 + h01 * Q + h11 * m1


def _line(P, Q, step=0.25):
    L = float(np.linalg.norm(Q - P))
    n = max(int(L / step), 1) + 1
    return P + (Q - P) * np.linspace(0, 1, n)[:, None]


def _path_points(world, legs):
    """Dense 2-D polyline of the route (right-hand traffic)."""
    nodes = world.nodes
    pieces = []  # list of (start, end, direction) straight lane pieces and "uturn" markers

    def lane(a, b, e):
        pa, pb = nodes[a], nodes[b]
        u = (pb - pa) / np.linalg.norm(pb - pa)
        right = np.array([u[1], -u[0]])
        lo = lane_offset(world.edge_hw[e])
        return pa, pb, u, right, lo

    for a, b, e, s_u in legs:
        pa, pb, u, right, lo = lane(a, b, e)
        L = float(np.linalg.norm(pb - pa))
        r_a, r_b = _trims(world, a, b, L)
        if s_u is None:
            pieces.append((pa + u * r_a + right * lo, pa + u * (L - r_b) + right * lo, u, lo, r_b, e))
        else:
            pieces.append((pa + u * r_a + right * lo, pa + u * s_u + right * lo, u, lo, 0.0, e))
            pieces.append((pa + u * s_u - right * lo, pa + u * r_a - right * lo, -u, lo, r_a, e))
    out = []
    for k, (P0, P1, u, lo, r_end, e) in enumerate(pieces):
        out.append(_line(P0, P1))
        if k + 1 < len(pieces):
            Q0, _, u2, lo2, _, e2 = pieces[k + 1]
            dist = float(np.linalg.norm(Q0 - P1))
            if float(np.dot(u, u2)) < -0.9:  # turn around: drive on, then a half circle of radius lo
                # at a node the half circle's apex is the node itself (the junction area or the
                # dead end's round cap holds the car broadside); mid-block it is 1.5 m further
                ext = max(r_end - lo, 0.0) if r_end > 0 else 1.5
                P1e, Q0e = P1 + u * ext, Q0 + u * ext
                seg = np.concatenate([_line(P1, P1e), _hermite(P1e, 4.0 * lo * u, Q0e, 4.0 * lo * u2, 60)[1:-1],
                                      _line(Q0e, Q0)])
            else:
                k_t = max(dist, 2.0) * 1.1
                seg = _hermite(P1, k_t * u, Q0, k_t * u2, max(int(dist / 0.2), 8))
            out.append(seg[1:-1])
    pts = np.concatenate(out)
    # drop duplicates, resample at 0.1 m
    d = np.linalg.norm(np.diff(pts, axis=0), axis=1)
    keep = np.concatenate([[True], d > 1e-6])
    pts = pts[keep]
    s = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(pts, axis=0), axis=1))])
    ss = np.arange(0.0, s[-1], 0.1)
    return np.stack([np.interp(ss, s, pts[:, 0]), np.interp(ss, s, pts[:, 1])], 1)


def _smooth_noise(rng, n, corr, amp):
    """Smooth random sequence: white noise low-passed with a Gaussian of ``corr`` samples."""
    if n == 0:
        return np.zeros(0)
    k = int(max(3 * corr, 1))
    x = rng.normal(0, 1, n + 2 * k)
    g = np.exp(-0.5 * (np.arange(-k, k + 1) / max(corr, 1e-6)) ** 2)
    y = np.convolve(x, g / np.sqrt((g**2).sum()), mode="valid")[:n]
    return amp * y


def generate_trajectory(world, n_frames: int, seed: int = 0, *, mount_height: float = 1.73,
                        step: float | None = None) -> np.ndarray:
    """``n_frames`` sensor poses ``T_world_sensor`` (n, 4, 4) driving the roads of ``world``.

    Consecutive poses are ``step`` metres apart on straight road (drawn in 0.9-1.4 m when
    None, like KITTI at 10 Hz) and closer in curves. Deterministic in (world, seed), and a
    shorter trajectory is a prefix of a longer one with the same seed.
    """
    if not isinstance(n_frames, (int, np.integer)) or n_frames < 1:
        raise InputError(f"n_frames must be a positive integer, got {n_frames!r}")
    # one independent stream per random component, so that n_frames only changes the length
    ss = np.random.SeedSequence([int(seed), int(world.seed), 0x7247]).spawn(5)
    rng0 = np.random.default_rng(ss[0])
    drawn_step, start = float(rng0.uniform(0.9, 1.4)), float(rng0.uniform(5.0, 20.0))
    base_step = drawn_step if step is None else float(step)
    if not (0.05 <= base_step <= 10.0):
        raise InputError(f"step must be in [0.05, 10] m, got {base_step}")
    need = n_frames * base_step * 1.2 + 60.0
    f = 1.0
    while True:  # trimming at junctions shortens the path: ask for more until it is long enough
        path = _path_points(world, _route(world, np.random.default_rng(ss[1]), need * f))
        if len(path) * 0.1 >= need:
            break
        f *= 1.5
    # lateral wander
    tang = np.gradient(path, axis=0)
    tang /= np.linalg.norm(tang, axis=1, keepdims=True) + 1e-12
    normal = np.stack([-tang[:, 1], tang[:, 0]], 1)
    path = path + normal * _smooth_noise(np.random.default_rng(ss[2]), len(path), 150, 0.12)[:, None]
    s = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(path, axis=0), axis=1))])
    heading = np.unwrap(np.arctan2(np.gradient(path[:, 1]), np.gradient(path[:, 0])))
    # curvature (rad / m), smoothed over ~2 m
    ds = np.maximum(np.gradient(s), 1e-6)
    kappa = np.abs(np.gradient(heading) / ds)
    g = np.exp(-0.5 * (np.arange(-30, 31) / 10.0) ** 2)
    kappa = np.convolve(kappa, g / g.sum(), mode="same")
    speed_var = 1.0 + _smooth_noise(np.random.default_rng(ss[3]), len(path), 400, 0.08)
    # frame arc lengths: step shrinks in curves (radius 5 m -> about 45 %)
    s_frames = np.empty(n_frames)
    cur = start
    for i in range(n_frames):
        s_frames[i] = cur
        j = min(int(cur / 0.1), len(path) - 1)
        fac = float(np.clip(1.0 - 2.5 * kappa[j], 0.4, 1.0)) * float(speed_var[j])
        cur += min(base_step * fac, 1.5)
    if s_frames[-1] > s[-1]:
        raise InputError("the road network is too small for this many frames")  # pragma: no cover
    x = np.interp(s_frames, s, path[:, 0])
    y = np.interp(s_frames, s, path[:, 1])
    yaw = np.interp(s_frames, s, heading)
    pj = np.deg2rad(_smooth_noise(np.random.default_rng(ss[4]), n_frames, 3, 0.15))
    rj = np.deg2rad(_smooth_noise(np.random.default_rng(ss[4].spawn(1)[0]), n_frames, 3, 0.1))
    return poses_on_ground(world, np.stack([x, y], 1), yaw, mount_height, pj, rj)


def relative_yaw_deg(T_a: np.ndarray, T_b: np.ndarray) -> float:
    """Heading difference in degrees (0..180) between two poses."""
    ya = math.atan2(T_a[1, 0], T_a[0, 0])
    yb = math.atan2(T_b[1, 0], T_b[0, 0])
    d = (yb - ya + math.pi) % (2 * math.pi) - math.pi
    return abs(math.degrees(d))
