"""Primitive builder and the procedural objects of a world (buildings, cars, trees, ...).

Every constructor takes a ``numpy.random.Generator`` and appends analytic primitives to
a :class:`PrimBuilder`; all sizes are in metres, ``yaw`` in radians about +z, and ``z``
is the height of the ground under the object.
"""

from __future__ import annotations

import math

import numpy as np

from umereg.sim.raycast import (
    F_DEPTH,
    F_FACES,
    F_FLOOR_H,
    F_GLASS,
    F_SHOP,
    F_SILL,
    F_SPACING,
    F_TOP,
    F_WIN_H,
    F_WIN_W,
    F_Z0,
    N_FPARAMS,
    PRIM_BOX,
    PRIM_CYLINDER,
    PRIM_ELLIPSOID,
    PRIM_FACADE,
    PRIM_GABLE,
)

# semantic classes (ids stored per primitive / ground code; 0 = nothing)
CLASS_NAMES = (
    "none", "road", "lane-marking", "sidewalk", "terrain", "building", "window", "wall", "fence",
    "vegetation", "trunk", "pole", "traffic-sign", "car", "car-glass", "other-object",
)
C_ROAD, C_MARKING, C_SIDEWALK, C_TERRAIN, C_BUILDING, C_WINDOW, C_WALL, C_FENCE = 1, 2, 3, 4, 5, 6, 7, 8
C_VEG, C_TRUNK, C_POLE, C_SIGN, C_CAR, C_CAR_GLASS, C_OTHER = 9, 10, 11, 12, 13, 14, 15


def rot_z(yaw: float) -> np.ndarray:
    c, s = math.cos(yaw), math.sin(yaw)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def rot_x(a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])


def rot_y(a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


class PrimBuilder:
    """Accumulates primitives; :meth:`arrays` packs them for the ray caster."""

    def __init__(self) -> None:
        self.ptype: list[int] = []
        self.center: list[np.ndarray] = []
        self.rot: list[np.ndarray] = []
        self.half: list[tuple[float, float, float]] = []
        self.refl: list[float] = []
        self.cls: list[int] = []
        self.poros: list[float] = []
        self.pen: list[float] = []
        self.fparams: list[np.ndarray | None] = []
        self.counts: dict[str, int] = {}

    def count(self, key: str, n: int = 1) -> None:
        self.counts[key] = self.counts.get(key, 0) + n

    def __len__(self) -> int:
        return len(self.ptype)

    def add(self, typ, center, half, R, refl, cls, poros=0.0, pen=0.0, fparams=None) -> None:
        self.ptype.append(int(typ))
        self.center.append(np.asarray(center, dtype=np.float64))
        self.rot.append(np.asarray(R, dtype=np.float64))
        self.half.append((float(half[0]), float(half[1]), float(half[2])))
        self.refl.append(float(refl))
        self.cls.append(int(cls))
        self.poros.append(float(poros))
        self.pen.append(float(pen))
        self.fparams.append(fparams)

    # convenience constructors --------------------------------------------------------
    def box(self, center, half, yaw=0.0, refl=0.3, cls=C_OTHER, R=None, poros=0.0, pen=0.0):
        self.add(PRIM_BOX, center, half, rot_z(yaw) if R is None else R, refl, cls, poros, pen)

    def cyl(self, center, radius, half_h, yaw=0.0, refl=0.3, cls=C_POLE, R=None, poros=0.0):
        self.add(PRIM_CYLINDER, center, (radius, radius, half_h), rot_z(yaw) if R is None else R, refl, cls, poros)

    def ell(self, center, radii, yaw=0.0, refl=0.4, cls=C_VEG, poros=0.0, pen=0.0, R=None):
        self.add(PRIM_ELLIPSOID, center, radii, rot_z(yaw) if R is None else R, refl, cls, poros, pen)

    def gable(self, center, half, yaw=0.0, refl=0.2, cls=C_BUILDING):
        self.add(PRIM_GABLE, center, half, rot_z(yaw), refl, cls)

    def facade(self, center, half, yaw, refl, fp):
        self.add(PRIM_FACADE, center, half, rot_z(yaw), refl, C_BUILDING, fparams=fp)

    def arrays(self) -> dict[str, np.ndarray]:
        n = len(self.ptype)
        fp = np.zeros((max(n, 1), N_FPARAMS), dtype=np.float32)
        for i, f in enumerate(self.fparams):
            if f is not None:
                fp[i] = f
        if n == 0:  # keep the kernels' shapes valid
            return dict(
                ptype=np.zeros(1, np.int8), center=np.full((1, 3), -1e6), rot=np.eye(3)[None].copy(),
                half=np.full((1, 3), 1e-3), refl=np.zeros(1, np.float32), cls=np.zeros(1, np.uint8),
                poros=np.zeros(1, np.float32), pen=np.zeros(1, np.float32), fparams=fp,
            )
        return dict(
            ptype=np.asarray(self.ptype, dtype=np.int8),
            center=np.asarray(self.center, dtype=np.float64).reshape(n, 3),
            rot=np.asarray(self.rot, dtype=np.float64).reshape(n, 3, 3),
            half=np.asarray(self.half, dtype=np.float64).reshape(n, 3),
            refl=np.asarray(self.refl, dtype=np.float32),
            cls=np.asarray(self.cls, dtype=np.uint8),
            poros=np.asarray(self.poros, dtype=np.float32),
            pen=np.asarray(self.pen, dtype=np.float32),
            fparams=fp,
        )


def facade_params(rng, style, *, floor_h, faces=0b1111, shop=False, top=0.6, z0=0.0) -> np.ndarray:
    fp = np.zeros(N_FPARAMS, dtype=np.float32)
    sp = style["win_spacing"] * rng.uniform(0.85, 1.15)
    fp[F_SPACING] = sp
    fp[F_WIN_W] = sp * float(np.clip(style["win_fill"] * rng.uniform(0.8, 1.2), 0.25, 0.85))
    fp[F_WIN_H] = floor_h * float(np.clip(style["win_hfrac"] * rng.uniform(0.85, 1.15), 0.3, 0.75))
    fp[F_SILL] = 0.5 * (floor_h - fp[F_WIN_H]) + rng.uniform(-0.1, 0.15)
    fp[F_FLOOR_H] = floor_h
    fp[F_Z0] = z0
    fp[F_DEPTH] = style["win_depth"] * rng.uniform(0.7, 1.3)
    fp[F_FACES] = faces
    fp[F_TOP] = top
    fp[F_SHOP] = 1.0 if shop else 0.0
    fp[F_GLASS] = rng.uniform(0.04, 0.12)
    return fp


# ------------------------------------------------------------------------ buildings


def building(b: PrimBuilder, rng, style, kind, cx, cy, z, yaw, w, d, floors, floor_h):
    """A building whose street face is the local -y face (the road lies at -y).

    ``w`` = frontage along the road, ``d`` = depth; ``z`` = lowest ground under the footprint.
    """
    R = rot_z(yaw)
    ex, ey = R[:2, 0], R[:2, 1]
    refl = float(np.clip(rng.normal(style["facade_refl"], 0.08), 0.08, 0.8))
    bury = 0.6
    H = floors * floor_h
    shop = kind == "downtown" and rng.random() < style["shop_prob"]
    faces = 0b1111
    z0 = bury + 0.0
    b.count("buildings")

    def body(ox, oy, hw, hd, z_bot, height, fpar, faces_=faces):
        c = (cx + ex[0] * ox + ey[0] * oy, cy + ex[1] * ox + ey[1] * oy, z_bot + height / 2)
        fp = facade_params(rng, style, floor_h=floor_h, faces=faces_, shop=fpar, z0=z0 if z_bot <= z else 0.0)
        b.facade(c, (hw, hd, height / 2), yaw, refl, fp)

    if kind == "house":
        hw, hd = w / 2, d / 2
        body(0, 0, hw, hd, z - bury, H + bury, False)
        # gable roof, ridge along the frontage or along the depth
        pitch_h = rng.uniform(0.35, 0.75) * min(hw, hd)
        over = rng.uniform(0.2, 0.5)
        roof_refl = float(rng.uniform(0.08, 0.35))
        top = z + H
        if rng.random() < 0.6:
            b.gable((cx, cy, top + pitch_h / 2), (hw + over, hd + over, pitch_h / 2), yaw, roof_refl)
        else:
            b.gable((cx, cy, top + pitch_h / 2), (hd + over, hw + over, pitch_h / 2), yaw + math.pi / 2, roof_refl)
        if rng.random() < 0.5:  # chimney
            ox, oy = rng.uniform(-0.6, 0.6) * hw, rng.uniform(-0.5, 0.5) * hd
            b.box((cx + ex[0] * ox + ey[0] * oy, cy + ex[1] * ox + ey[1] * oy, top + pitch_h * 0.8),
                  (0.35, 0.35, pitch_h * 0.6), yaw, refl * 0.8, C_BUILDING)
        if rng.random() < 0.4:  # porch roof on the street side
            pw = min(hw * 0.8, rng.uniform(1.5, 3.0))
            b.box((cx - ey[0] * (hd + 0.8), cy - ey[1] * (hd + 0.8), z + 2.6), (pw, 0.8, 0.08), yaw, 0.25, C_BUILDING)
            for s in (-1, 1):
                b.cyl((cx - ey[0] * (hd + 1.4) + ex[0] * s * pw * 0.9, cy - ey[1] * (hd + 1.4) + ex[1] * s * pw * 0.9,
                       z + 1.3), 0.08, 1.3, refl=0.4, cls=C_BUILDING)
        return

    if kind == "industrial":
        hw, hd = w / 2, d / 2
        faces_ = int(rng.choice([0b0100, 0b1100, 0b1111, 0b1000]))  # few windowed sides
        fp = facade_params(rng, style, floor_h=H + bury, faces=faces_, top=0.3, z0=0.0)
        fp[F_SPACING] = rng.uniform(4.0, 8.0)
        fp[F_WIN_W] = fp[F_SPACING] * rng.uniform(0.3, 0.6)
        fp[F_WIN_H] = rng.uniform(0.8, 1.6)
        fp[F_SILL] = H + bury - fp[F_WIN_H] - rng.uniform(0.6, 1.5)
        b.facade((cx, cy, z - bury + (H + bury) / 2), (hw, hd, (H + bury) / 2), yaw, refl, fp)
        # loading doors: shallow boxes proud of the street face, roof rim
        for _ in range(int(rng.integers(0, 4))):
            ox = rng.uniform(-hw + 3, hw - 3) if hw > 4 else 0.0
            b.box((cx + ex[0] * ox - ey[0] * (hd + 0.05), cy + ex[1] * ox - ey[1] * (hd + 0.05), z + 2.2),
                  (rng.uniform(1.5, 2.5), 0.1, 2.2), yaw, float(rng.uniform(0.2, 0.6)), C_BUILDING)
        if rng.random() < 0.5:
            b.box((cx, cy, z + H + 0.4), (hw + 0.1, hd + 0.1, 0.4), yaw, refl * 0.9, C_BUILDING)
        for _ in range(int(rng.integers(0, 4))):  # rooftop units
            ox, oy = rng.uniform(-0.7, 0.7) * hw, rng.uniform(-0.7, 0.7) * hd
            b.box((cx + ex[0] * ox + ey[0] * oy, cy + ex[1] * ox + ey[1] * oy, z + H + 0.8), (1.2, 0.9, 0.8), yaw,
                  0.35, C_BUILDING)
        return

    # downtown / residential blocks: main body, optional wing (L shape), setback, details
    hw, hd = w / 2, d / 2
    lower = floors
    upper = 0
    if floors >= 4 and rng.random() < style["setback_prob"]:
        upper = int(rng.integers(1, max(2, floors // 3) + 1))
        lower = floors - upper
    body(0, 0, hw, hd, z - bury, lower * floor_h + bury, shop)
    if upper:
        inset = rng.uniform(1.5, 3.5)
        inset = min(inset, hd * 0.6)
        side = rng.uniform(0.0, 1.5)
        body(0, inset / 2, max(hw - side, 2.0), hd - inset / 2, z + lower * floor_h, upper * floor_h, False)
    if rng.random() < style["lshape_prob"] and d > 8:
        ww = rng.uniform(0.3, 0.5) * w
        wd = rng.uniform(0.6, 1.4) * d
        s = rng.choice([-1.0, 1.0])
        ox = s * (hw - ww / 2)
        oy = hd + wd / 2 - 0.5
        body(ox, oy, ww / 2, wd / 2, z - bury, max(lower - int(rng.integers(0, 2)), 1) * floor_h + bury, False)
    top = z + lower * floor_h
    # cornice / parapet
    if rng.random() < style["cornice_prob"]:
        b.box((cx, cy, top + 0.3), (hw + 0.25, hd + 0.25, 0.3), yaw, refl * 0.9, C_BUILDING)
    # pilasters on the street face and the back face
    if rng.random() < style["pilaster_prob"]:
        sp = rng.uniform(2.5, 5.0)
        n = int(w // sp)
        depth = rng.uniform(0.15, 0.35)
        pw = rng.uniform(0.2, 0.35)
        m = (w - n * sp) / 2
        for k in range(n + 1):
            ox = -hw + m + k * sp
            for sgn in (-1.0, 1.0):
                oy = sgn * (hd + depth / 2)
                b.box((cx + ex[0] * ox + ey[0] * oy, cy + ex[1] * ox + ey[1] * oy, z + lower * floor_h / 2),
                      (pw, depth / 2, lower * floor_h / 2), yaw, refl * 1.05, C_BUILDING)
    # horizontal floor bands
    if rng.random() < style["band_prob"]:
        depth = rng.uniform(0.08, 0.2)
        for f in range(1, lower):
            zz = z + f * floor_h
            b.box((cx, cy, zz), (hw + depth, hd + depth, 0.12), yaw, refl * 0.95, C_BUILDING)
    # balconies on the street face
    if floors >= 2 and rng.random() < style["balcony_prob"]:
        bw = rng.uniform(1.0, 1.7)
        bd = rng.uniform(0.9, 1.5)
        cols = max(int(w // rng.uniform(4.0, 7.0)), 1)
        m = w / cols
        rail_p = float(rng.choice([0.0, 0.5, 0.75]))
        for f in range(1, lower):
            if rng.random() < 0.15:
                continue
            zz = z + f * floor_h
            for k in range(cols):
                ox = -hw + (k + 0.5) * m
                oy = -(hd + bd / 2)
                c0 = (cx + ex[0] * ox + ey[0] * oy, cy + ex[1] * ox + ey[1] * oy)
                b.box((c0[0], c0[1], zz + 0.08), (bw, bd / 2, 0.08), yaw, refl, C_BUILDING)
                oy2 = -(hd + bd - 0.03)
                b.box((cx + ex[0] * ox + ey[0] * oy2, cy + ex[1] * ox + ey[1] * oy2, zz + 0.6), (bw, 0.03, 0.45),
                      yaw, 0.3, C_BUILDING, poros=rail_p)
    # rooftop units
    for _ in range(int(rng.integers(0, 3))):
        ox, oy = rng.uniform(-0.6, 0.6) * hw, rng.uniform(-0.6, 0.6) * hd
        b.box((cx + ex[0] * ox + ey[0] * oy, cy + ex[1] * ox + ey[1] * oy, top + 1.0), (1.0, 1.0, 1.0), yaw, 0.35,
              C_BUILDING)
    # entrance canopy
    if rng.random() < 0.3:
        b.box((cx - ey[0] * (hd + 0.9), cy - ey[1] * (hd + 0.9), z + 3.0), (rng.uniform(1.2, 3.0), 0.9, 0.08), yaw,
              0.3, C_BUILDING)


# ------------------------------------------------------------------------ vegetation


def tree(b: PrimBuilder, rng, style, x, y, z, *, street=False, scale=1.0):
    s = style["tree_scale"] * scale * rng.uniform(0.75, 1.25)
    conifer = rng.random() < style["conifer_frac"] and not street
    trunk_h = (rng.uniform(2.6, 4.0) if street else rng.uniform(1.5, 3.5)) * max(s, 0.8)
    r_t = float(np.clip(0.09 * s + rng.uniform(0.0, 0.12), 0.07, 0.4))
    veg_refl = float(np.clip(rng.normal(style["veg_refl"], 0.05), 0.2, 0.7))
    b.count("trees")
    if conifer:
        H = rng.uniform(6, 14) * s
        b.cyl((x, y, z + H * 0.45), r_t, H * 0.45, refl=0.25, cls=C_TRUNK)
        n = int(rng.integers(3, 6))
        base = z + rng.uniform(0.8, 2.0)
        for k in range(n):
            f = k / n
            rr = (1.0 - f) * rng.uniform(1.6, 2.6) * s + 0.3
            zz = base + f * (H - base + z) * 0.9
            b.ell((x + rng.normal(0, 0.15), y + rng.normal(0, 0.15), zz + rr * 0.6), (rr, rr * rng.uniform(0.85, 1.0),
                  rr * 0.9), rng.uniform(0, math.pi), veg_refl, C_VEG, poros=0.2, pen=0.35)
        return
    Rc = rng.uniform(1.6, 3.6) * s
    b.cyl((x, y, z + trunk_h / 2), r_t, trunk_h / 2, refl=0.25, cls=C_TRUNK)
    cz = z + trunk_h + Rc * 0.75
    n = int(rng.integers(3, 8))
    for _ in range(n):
        off = rng.normal(0, 0.38, 3) * Rc
        off[2] *= 0.6
        rr = Rc * rng.uniform(0.5, 0.85)
        radii = (rr * rng.uniform(0.8, 1.2), rr * rng.uniform(0.8, 1.2), rr * rng.uniform(0.6, 0.95))
        # crown base at least 2.4 m up, so crowns over sidewalks and roads clear the sensor
        zc = max(cz + off[2], z + trunk_h + radii[2] * 0.4, z + 2.4 + radii[2])
        b.ell((x + off[0], y + off[1], zc), radii, rng.uniform(0, math.pi), veg_refl, C_VEG,
              poros=style["crown_porosity"] * rng.uniform(0.7, 1.3), pen=0.5)
    for _ in range(int(rng.integers(0, 4))):  # branches
        a = rng.uniform(0, 2 * math.pi)
        tilt = rng.uniform(0.5, 1.0)
        L = Rc * rng.uniform(0.5, 0.9)
        R = rot_z(a) @ rot_y(tilt)
        c = np.array([x, y, z + trunk_h]) + R[:, 2] * L / 2
        b.cyl(c, r_t * 0.5, L / 2, R=R, refl=0.25, cls=C_TRUNK)


def bush(b: PrimBuilder, rng, style, x, y, z, scale=1.0):
    veg_refl = float(np.clip(rng.normal(style["veg_refl"], 0.05), 0.2, 0.7))
    b.count("bushes")
    for _ in range(int(rng.integers(1, 5))):
        r = rng.uniform(0.35, 1.1) * scale
        b.ell((x + rng.normal(0, 0.5 * scale), y + rng.normal(0, 0.5 * scale), z + r * rng.uniform(0.3, 0.7)),
              (r * rng.uniform(0.8, 1.4), r * rng.uniform(0.8, 1.4), r * rng.uniform(0.6, 1.0)),
              rng.uniform(0, math.pi),
              veg_refl, C_VEG, poros=0.15, pen=0.25)


def hedge(b: PrimBuilder, rng, style, cx, cy, z, yaw, length, height, width):
    veg_refl = float(np.clip(rng.normal(style["veg_refl"], 0.05), 0.2, 0.7))
    b.box((cx, cy, z + height / 2), (length / 2, width / 2, height / 2), yaw, veg_refl, C_VEG, poros=0.15, pen=0.3)
    b.count("hedges")


# ------------------------------------------------------------------------ barriers


def wall(b: PrimBuilder, rng, cx, cy, z, yaw, length, height):
    b.box((cx, cy, z + height / 2 - 0.2), (length / 2, 0.13, height / 2 + 0.2), yaw, float(rng.uniform(0.2, 0.55)),
          C_WALL)
    b.count("walls")


def fence(b: PrimBuilder, rng, cx, cy, z, yaw, length, height):
    ex = np.array([math.cos(yaw), math.sin(yaw)])
    n = max(int(length // 2.5), 1)
    for k in range(n + 1):
        o = -length / 2 + k * length / n
        b.cyl((cx + ex[0] * o, cy + ex[1] * o, z + height / 2), 0.04, height / 2, refl=0.45, cls=C_FENCE)
    b.box((cx, cy, z + height - 0.03), (length / 2, 0.03, 0.03), yaw, 0.45, C_FENCE)
    b.box((cx, cy, z + height / 2), (length / 2, 0.01, height / 2), yaw, 0.35, C_FENCE,
          poros=float(rng.uniform(0.55, 0.85)))
    b.count("fences")


# ------------------------------------------------------------------------ street furniture


def street_light(b: PrimBuilder, rng, x, y, z, yaw_to_road, style):
    h = style["light_h"] * rng.uniform(0.95, 1.05)
    r = 0.08 + rng.uniform(0.0, 0.04)
    b.cyl((x, y, z + h / 2), r, h / 2, refl=0.4, cls=C_POLE)
    arm = rng.uniform(1.2, 2.2)
    ex = (math.cos(yaw_to_road), math.sin(yaw_to_road))
    b.box((x + ex[0] * arm / 2, y + ex[1] * arm / 2, z + h - 0.1), (arm / 2, 0.05, 0.05), yaw_to_road, 0.4, C_POLE)
    b.box((x + ex[0] * arm, y + ex[1] * arm, z + h - 0.2), (0.35, 0.15, 0.08), yaw_to_road, 0.5, C_POLE)
    b.count("poles")


def sign(b: PrimBuilder, rng, x, y, z, facing_yaw):
    h = rng.uniform(2.2, 3.0)
    b.cyl((x, y, z + h / 2), 0.035, h / 2, refl=0.45, cls=C_POLE)
    kind = rng.integers(0, 3)
    zz = z + h - 0.25
    if kind == 0:  # round plate: cylinder whose axis points along the facing direction
        R = rot_z(facing_yaw) @ rot_y(math.pi / 2)
        b.cyl((x, y, zz), 0.32, 0.012, R=R, refl=0.9, cls=C_SIGN)
    elif kind == 1:
        b.box((x, y, zz), (0.012, 0.32, 0.32), facing_yaw, 0.9, C_SIGN)
    else:  # diamond
        R = rot_z(facing_yaw) @ rot_x(math.pi / 4)
        b.box((x, y, zz), (0.012, 0.26, 0.26), R=R, refl=0.9, cls=C_SIGN)
    b.count("signs")


def traffic_light(b: PrimBuilder, rng, x, y, z, facing_yaw):
    h = rng.uniform(3.2, 4.2)
    b.cyl((x, y, z + h / 2), 0.07, h / 2, refl=0.4, cls=C_POLE)
    b.box((x, y, z + h + 0.45), (0.18, 0.18, 0.5), facing_yaw, 0.2, C_POLE)
    b.count("traffic_lights")


def utility_pole(b: PrimBuilder, rng, x, y, z, yaw):
    h = rng.uniform(8.5, 11.0)
    b.cyl((x, y, z + h / 2), 0.14, h / 2, refl=0.3, cls=C_POLE)
    b.box((x, y, z + h - 0.6), (0.06, 0.9, 0.06), yaw, 0.3, C_POLE)
    b.count("poles")


def small_object(b: PrimBuilder, rng, x, y, z, yaw):
    k = rng.integers(0, 5)
    if k == 0:  # bin
        b.cyl((x, y, z + 0.5), 0.3, 0.5, refl=0.3, cls=C_OTHER)
    elif k == 1:  # bench
        b.box((x, y, z + 0.45), (0.9, 0.25, 0.04), yaw, 0.35, C_OTHER)
        b.box((x + 0.22 * math.sin(yaw), y - 0.22 * math.cos(yaw), z + 0.75), (0.9, 0.03, 0.25), yaw, 0.35, C_OTHER)
        for s in (-0.8, 0.8):
            b.box((x + s * math.cos(yaw), y + s * math.sin(yaw), z + 0.22), (0.04, 0.22, 0.22), yaw, 0.35, C_OTHER)
    elif k == 2:  # bollard
        b.cyl((x, y, z + 0.45), 0.1, 0.45, refl=0.5, cls=C_OTHER)
    elif k == 3:  # electrical cabinet
        b.box((x, y, z + 0.65), (0.5, 0.25, 0.65), yaw, 0.4, C_OTHER)
    else:  # hydrant
        b.cyl((x, y, z + 0.35), 0.12, 0.35, refl=0.6, cls=C_OTHER)
    b.count("small_objects")


# ------------------------------------------------------------------------ vehicles

CAR_KINDS = ("sedan", "hatchback", "suv", "van", "pickup", "truck")


def car_size(kind: str, rng) -> tuple[float, float]:
    L = {"sedan": (4.3, 4.9), "hatchback": (3.7, 4.2), "suv": (4.4, 4.9), "van": (4.8, 5.6),
         "pickup": (5.0, 5.6), "truck": (7.5, 10.0)}[kind]
    W = {"sedan": (1.72, 1.85), "hatchback": (1.65, 1.78), "suv": (1.85, 1.98), "van": (1.9, 2.05),
         "pickup": (1.85, 2.0), "truck": (2.4, 2.55)}[kind]
    return float(rng.uniform(*L)), float(rng.uniform(*W))


def car(b: PrimBuilder, rng, kind, x, y, z, yaw, L, W):
    """A parked vehicle centred at (x, y) on the ground at height z, facing ``yaw``."""
    R = rot_z(yaw)
    ex, ey = R[:, 0], R[:, 1]
    paint = float(np.clip(rng.lognormal(math.log(0.3), 0.5), 0.05, 0.9))
    glass = 0.08

    def at(ox, oy, oz):
        return (x + ex[0] * ox + ey[0] * oy, y + ex[1] * ox + ey[1] * oy, z + oz)

    b.count("cars")
    if kind == "truck":
        cab = 2.2
        b.box(at(L / 2 - cab / 2, 0, 1.6), (cab / 2, W / 2, 1.25), yaw, paint, C_CAR)
        b.box(at(L / 2 - 0.35, 0, 2.1), (0.05, W / 2 - 0.1, 0.45), yaw, glass, C_CAR_GLASS)
        b.box(at(-cab / 2 + 0.1, 0, 2.2), ((L - cab - 0.2) / 2, W / 2, 1.6), yaw, float(rng.uniform(0.3, 0.8)), C_CAR)
        for ox in (L / 2 - 1.2, -L / 2 + 1.3, -L / 2 + 2.5):
            for s in (-1, 1):
                b.cyl(at(ox, s * (W / 2 - 0.2), 0.5), 0.5, 0.15, R=R @ rot_x(math.pi / 2), refl=0.05, cls=C_CAR)
        return
    wheel_r = {"suv": 0.37, "van": 0.35, "pickup": 0.38}.get(kind, 0.32)
    clear = wheel_r * 0.95
    body_top = {"sedan": 0.95, "hatchback": 0.95, "suv": 1.15, "van": 1.05, "pickup": 1.1}[kind]
    b.box(at(0, 0, (clear + body_top) / 2), (L / 2, W / 2, (body_top - clear) / 2), yaw, paint, C_CAR)
    if kind == "van":
        b.box(at(-0.45, 0, (body_top + 2.0) / 2), (L / 2 - 0.45, W / 2 - 0.02, (2.0 - body_top) / 2), yaw, paint, C_CAR)
        R2 = R @ rot_y(-0.55)
        b.box(at(L / 2 - 0.95, 0, body_top + 0.35), (0.03, W / 2 - 0.08, 0.45), R=R2, refl=glass, cls=C_CAR_GLASS)
    elif kind == "pickup":
        b.box(at(0.55, 0, body_top + 0.32), (0.75, W / 2 - 0.07, 0.32), yaw, glass, C_CAR_GLASS)
        for s in (-1, 1):
            b.box(at(-L / 4 - 0.2, s * (W / 2 - 0.04), body_top + 0.22), (L / 4 - 0.1, 0.04, 0.22), yaw, paint, C_CAR)
    else:
        cab_h = {"sedan": 0.48, "hatchback": 0.55, "suv": 0.6}[kind]
        cab_l = {"sedan": 0.46, "hatchback": 0.55, "suv": 0.6}[kind] * L
        off = {"sedan": -0.05, "hatchback": -0.16, "suv": -0.1}[kind] * L
        b.box(at(off, 0, body_top + cab_h / 2), (cab_l / 2, W / 2 - 0.08, cab_h / 2), yaw, glass, C_CAR_GLASS)
        b.box(at(off, 0, body_top + cab_h + 0.02), (cab_l / 2 - 0.05, W / 2 - 0.1, 0.03), yaw, paint, C_CAR)
        R2 = R @ rot_y(0.9)  # raked windscreen
        b.box(at(off + cab_l / 2 + 0.25, 0, body_top + cab_h * 0.45), (0.02, W / 2 - 0.12, cab_h * 0.55), R=R2,
              refl=glass, cls=C_CAR_GLASS)
    wx = L / 2 - min(0.95, L * 0.2)
    for ox in (wx, -wx):
        for s in (-1, 1):
            b.cyl(at(ox, s * (W / 2 - 0.14), wheel_r), wheel_r, 0.11, R=R @ rot_x(math.pi / 2), refl=0.05, cls=C_CAR)


def container(b: PrimBuilder, rng, x, y, z, yaw):
    L = float(rng.choice([6.06, 12.19]))
    b.box((x, y, z + 1.3), (L / 2, 1.22, 1.3), yaw, float(rng.uniform(0.2, 0.6)), C_OTHER)
    b.count("containers")
