"""Procedural indoor scenes: a single room or a small apartment of 1-4 rooms.

A scene is generated from one integer seed (and optionally a room count). The seed draws
the apartment footprint (9-20 m^2 per room, 2.4-3.0 m ceiling), splits it into rooms with
guillotine cuts (interior walls 8-14 cm thick, outer walls 20 cm), joins the rooms by door
openings (one per cut, 0.85-1.1 m wide), cuts windows into the outer walls (open holes:
a depth camera sees nothing through them, as on real glass) and adds a closed entrance
door, architraves and baseboards. Every room then gets a type (living room, bedroom,
office, kitchen, storage) and furniture from a catalogue of parametric objects built from
primitives:

* boxes, in any yaw (some parts tilted): tables and desks with legs, trestles or drawer
  units, chairs (legs or office pedestal, backrest, armrests), cabinets, wardrobes and
  dressers (plinth or legs, handles), beds (frame, mattress, headboard, pillows),
  bookcases with boards and books, sofas and armchairs, kitchen counter runs with wall
  cabinets, fridges, radiators with fins, rugs, pictures / posters / whiteboards / TVs
  (thin planes on walls), cardboard box stacks, laptops, monitors, books;
* capped cylinders: round tables, stools, bins, pots, lamps (floor, desk, ceiling),
  cups, bottles, vases, wall clocks;
* ellipsoids and spheres: pillows, foliage, balls, fruit, bowls, lamp heads.

Placement uses a 5 cm 2.5-D occupancy grid (per cell the lowest and highest z of what
occupies it, with conservative cell cover), so objects never interpenetrate: they stand
on the floor, against walls (back 2-5 cm off the wall, clear of the baseboard), on the
top surfaces of other objects (clutter) or hang on walls / from the ceiling. Door
passages (1 m deep on both sides) and 0.8 m walkways from every door to a hub point of
its room stay free, so all rooms stay reachable on foot; floor objects cover at most
~45 % of a room.

Frames: the world frame has z up, the floor at z = 0, the apartment interior spanning
``[0, W] x [0, D]`` in x, y (metres). Units are metres throughout.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass, field

import numpy as np

from umereg.errors import InputError
from umereg.sim.indoor import _raycast as rc
from umereg.sim.raycast import N_FPARAMS, PRIM_BOX, PRIM_CYLINDER, PRIM_ELLIPSOID, build_grid, prim_bounds

GENERATOR_VERSION = "1.0"

KIND_NAMES = ("wall", "door", "baseboard", "frame", "table", "chair", "cabinet", "bed", "shelf", "book", "sofa",
              "lamp", "plant", "picture", "screen", "clutter", "rug", "radiator", "bin", "box", "ball", "counter",
              "appliance", "floor", "ceiling")
K = {name: i for i, name in enumerate(KIND_NAMES)}
ROOM_TYPES = ("living", "bedroom", "office", "kitchen", "storage")

GRID_CELL = 0.25  # primitive grid of the ray caster (m)
OCC_RES = 0.05  # placement occupancy grid (m)
OUTER_WALL = 0.20  # outer wall thickness (m)


def _rz(yaw: float) -> np.ndarray:
    c, s = math.cos(yaw), math.sin(yaw)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def _rx(a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])


@dataclass(eq=False, repr=False)
class IndoorScene:
    """A generated indoor scene: rooms, openings and the primitives of walls and objects.

    Attributes:
        seed: the generator seed.
        style: the drawn style parameters (dimensions in m, albedos in [0, 1]).
        height: ceiling height (m); the floor is at z = 0.
        bounds: apartment interior ``(xmin, xmax, ymin, ymax)`` (m).
        rooms: ``(R, 4)`` interior rectangles ``xmin, xmax, ymin, ymax`` of the rooms (m).
        room_types: type of each room (see ``ROOM_TYPES``).
        floor_albedo, ceiling_albedo: ``(R,)`` albedo of each room's floor / ceiling.
        doors, windows: one dict per opening (centre, axis, width, height, rooms ...).
        prims: primitive arrays ``ptype`` (int32, ``umereg.sim.raycast.PRIM_*``),
            ``center`` (n, 3), ``rot`` (n, 3, 3, local -> world), ``half`` (n, 3) half
            extents (cylinders: radius, radius, half height), ``albedo`` (n,) float32,
            ``kind`` (n,) uint8 (see ``KIND_NAMES``) and ``obj`` (n,) int32 object id.
        counts: objects placed per kind name.
    """

    seed: int
    n_rooms: int
    style: dict
    height: float
    bounds: tuple[float, float, float, float]
    rooms: np.ndarray
    room_types: list[str]
    floor_albedo: np.ndarray
    ceiling_albedo: np.ndarray
    doors: list[dict]
    windows: list[dict]
    prims: dict[str, np.ndarray]
    gg: np.ndarray
    cell_start: np.ndarray
    cell_items: np.ndarray
    cell_z: np.ndarray
    counts: dict = field(default_factory=dict)

    @property
    def n_prims(self) -> int:
        return int(len(self.prims["ptype"]))

    @property
    def sc(self) -> np.ndarray:
        """``[xmin, xmax, ymin, ymax, H]`` for the compiled kernels."""
        return np.array([*self.bounds, self.height], dtype=np.float64)

    def kernel_args(self) -> tuple:
        """Scene arrays in the argument order of the ``_raycast`` kernels (after ``tmax``)."""
        p = self.prims
        return (self.sc, self.rooms, self.floor_albedo, self.ceiling_albedo, p["ptype"], p["center"], p["rot"],
                p["half"], p["albedo"], p["fparams"], self.gg, self.cell_start, self.cell_items, self.cell_z)

    def cast(self, origins: np.ndarray, dirs: np.ndarray, max_range: float = 20.0):
        """Cast rays (world frame, unit ``dirs``). Returns ``(t, normals, albedo, ids)``:
        range (m, inf = miss), unit surface normals (float32), albedo and the surface id
        (primitive index, -1 floor, -2 ceiling, -3 none)."""
        o = np.ascontiguousarray(np.asarray(origins, dtype=np.float64).reshape(-1, 3))
        d = np.ascontiguousarray(np.asarray(dirs, dtype=np.float64).reshape(-1, 3))
        if len(o) != len(d):
            o = np.ascontiguousarray(np.broadcast_to(o[0], d.shape))
        return rc.cast_many(o, d, float(max_range), *self.kernel_args())

    def surface_distance(self, points: np.ndarray) -> np.ndarray:
        """Distance (m) of world points (n, 3) to the nearest scene surface (floor, ceiling,
        any primitive; ellipsoids to first order)."""
        pts = np.ascontiguousarray(np.asarray(points, dtype=np.float64).reshape(-1, 3))
        p = self.prims
        return rc.surface_distance(pts, self.sc, p["ptype"], p["center"], p["rot"], p["half"])

    def kind_of(self, ids: np.ndarray) -> np.ndarray:
        """Kind index (see ``KIND_NAMES``) of surface ids returned by :meth:`cast`."""
        ids = np.asarray(ids)
        out = np.full(ids.shape, 255, dtype=np.uint8)
        ok = ids >= 0
        out[ok] = self.prims["kind"][ids[ok]]
        out[ids == rc.HIT_FLOOR] = K["floor"]
        out[ids == rc.HIT_CEILING] = K["ceiling"]
        return out

    def room_at(self, xy: np.ndarray) -> np.ndarray:
        """Index of the room holding each point ``xy`` (n, 2), -1 outside every room."""
        xy = np.asarray(xy, dtype=np.float64).reshape(-1, 2)
        r = self.rooms
        inside = ((xy[:, None, 0] >= r[None, :, 0]) & (xy[:, None, 0] <= r[None, :, 1])
                  & (xy[:, None, 1] >= r[None, :, 2]) & (xy[:, None, 1] <= r[None, :, 3]))
        return np.where(inside.any(1), inside.argmax(1), -1)

    def __repr__(self) -> str:
        return f"<IndoorScene seed={self.seed}: {self.n_rooms} room(s), {self.n_prims} primitives>"

    def summary(self) -> str:
        x0, x1, y0, y1 = self.bounds
        objs = ", ".join(f"{k} {v}" for k, v in sorted(self.counts.items()))
        return (f"indoor scene {self.seed}: {self.n_rooms} room(s) ({', '.join(self.room_types)}), "
                f"{x1 - x0:.1f} x {y1 - y0:.1f} x {self.height:.2f} m, {len(self.doors)} doors, "
                f"{len(self.windows)} windows, {self.n_prims} primitives ({objs})")


# ====================================================================== layout


def _split(rng, rect, k, min_dim, cuts):
    """Guillotine split of ``rect`` into ``k`` leaves; appends (axis, c, lo, hi, leftrect, rightrect)."""
    if k == 1:
        return [rect]
    x0, x1, y0, y1 = rect
    W, D = x1 - x0, y1 - y0
    axis = 0 if (W > D * 1.15 or (W > D / 1.15 and rng.random() < 0.5)) else 1  # 0: cut at x = c
    k1 = int(rng.integers(1, k))
    L = W if axis == 0 else D
    a = x0 if axis == 0 else y0
    frac = k1 / k + rng.uniform(-0.12, 0.12)
    lo_c, hi_c = a + k1 * min_dim, a + L - (k - k1) * min_dim
    c = float(np.clip(a + frac * L, lo_c, hi_c)) if lo_c <= hi_c else a + L * k1 / k
    if axis == 0:
        ra, rb = (x0, c, y0, y1), (c, x1, y0, y1)
        cuts.append((0, c, y0, y1))
    else:
        ra, rb = (x0, x1, y0, c), (x0, x1, c, y1)
        cuts.append((1, c, x0, x1))
    return _split(rng, ra, k1, min_dim, cuts) + _split(rng, rb, k - k1, min_dim, cuts)


class _Walls:
    """Wall segments with openings, turned into boxes."""

    def __init__(self):
        self.segs = []  # dict(axis, c, t, a, b, openings=[(u0, u1, z0, z1)], albedo)

    def add(self, axis, c, t, a, b, albedo):
        # axis 0: wall at x = c running along y from a to b; axis 1: at y = c along x
        self.segs.append(dict(axis=axis, c=c, t=t, a=a, b=b, openings=[], albedo=albedo))
        return len(self.segs) - 1

    def free_interval(self, s, u0, u1, margin=0.25):
        seg = self.segs[s]
        if u0 < seg["a"] + margin or u1 > seg["b"] - margin:
            return False
        return all(u1 + margin <= o[0] or u0 - margin >= o[1] for o in seg["openings"])


# ====================================================================== objects


@dataclass
class _Obj:
    """An object in its local frame (x width, y depth with the back at -y, z up, origin at
    the centre of its footprint on its base plane)."""

    kind: int
    hw: float
    hd: float
    h: float
    parts: list = field(default_factory=list)  # (ptype, c(3), half(3), R_local | None, albedo, kind)
    supports: list = field(default_factory=list)  # (x, y, hx, hy, ztop) local

    def box(self, c, half, alb, kind=None, R=None):
        self.parts.append((PRIM_BOX, c, half, R, alb, self.kind if kind is None else kind))

    def cyl(self, c, r, hz, alb, kind=None, R=None):
        self.parts.append((PRIM_CYLINDER, c, (r, r, hz), R, alb, self.kind if kind is None else kind))

    def ell(self, c, half, alb, kind=None, R=None):
        self.parts.append((PRIM_ELLIPSOID, c, half, R, alb, self.kind if kind is None else kind))


def _alb(rng, style, family="paint"):
    """Albedo of a surface: a 'dark' material (2-8 %) with the style's dark share, else by family."""
    if rng.random() < style["dark_share"]:
        return float(rng.uniform(0.02, 0.08))
    lo, hi = {"paint": (0.45, 0.9), "wood": (0.2, 0.6), "fabric": (0.15, 0.6), "metal": (0.25, 0.7),
              "plastic": (0.2, 0.85), "paper": (0.4, 0.85)}[family]
    return float(rng.uniform(lo, hi))


def _legs(o, rng, hw, hd, h_leg, alb, inset=None, z0=0.0):
    inset = rng.uniform(0.02, 0.08) if inset is None else inset
    if rng.random() < 0.6:
        s = rng.uniform(0.02, 0.035)
        for sx in (-1, 1):
            for sy in (-1, 1):
                o.box((sx * (hw - inset - s), sy * (hd - inset - s), z0 + h_leg / 2), (s, s, h_leg / 2), alb)
    else:
        r = rng.uniform(0.015, 0.03)
        for sx in (-1, 1):
            for sy in (-1, 1):
                o.cyl((sx * (hw - inset - r), sy * (hd - inset - r), z0 + h_leg / 2), r, h_leg / 2, alb)


def _table(rng, st, desk=False, round_=False, height=None):
    H = rng.uniform(0.70, 0.78) if height is None else height
    tt = rng.uniform(0.025, 0.05)
    alb = _alb(rng, st, "wood")
    if round_:
        r = rng.uniform(0.35, 0.6)
        o = _Obj(K["table"], r, r, H)
        o.cyl((0, 0, H - tt / 2), r, tt / 2, alb)
        o.cyl((0, 0, (H - tt) / 2), rng.uniform(0.03, 0.06), (H - tt) / 2, alb)
        o.cyl((0, 0, 0.015), rng.uniform(0.2, 0.3), 0.015, alb)
        o.supports.append((0.0, 0.0, r * 0.68, r * 0.68, H))
        return o
    hw = rng.uniform(0.5, 0.8) if desk else rng.uniform(0.4, 0.9)
    hd = rng.uniform(0.3, 0.4) if desk else rng.uniform(0.3, 0.5)
    o = _Obj(K["table"], hw, hd, H)
    o.box((0, 0, H - tt / 2), (hw, hd, tt / 2), alb)
    kind = rng.random()
    if desk and kind < 0.5:  # drawer unit under one side, legs on the other
        dw = rng.uniform(0.18, 0.25)
        sx = 1 if rng.random() < 0.5 else -1
        o.box((sx * (hw - dw - 0.01), 0, (H - tt) / 2), (dw, hd - 0.03, (H - tt) / 2), _alb(rng, st, "wood"))
        s = 0.025
        for sy in (-1, 1):
            o.box((-sx * (hw - 0.05), sy * (hd - 0.05), (H - tt) / 2), (s, s, (H - tt) / 2), alb)
    elif kind < 0.8:
        _legs(o, rng, hw, hd, H - tt, alb)
    else:  # trestle: two panel ends and a stretcher
        t = rng.uniform(0.02, 0.04)
        for sx in (-1, 1):
            o.box((sx * (hw - 0.08), 0, (H - tt) / 2), (t, hd - 0.06, (H - tt) / 2), alb)
        o.box((0, 0, 0.25), (hw - 0.1, 0.015, 0.05), alb)
    o.supports.append((0.0, 0.0, hw - 0.03, hd - 0.03, H))
    return o


def _chair(rng, st, office=None):
    office = rng.random() < 0.35 if office is None else office
    hs = rng.uniform(0.2, 0.25)
    Hs = rng.uniform(0.42, 0.48)
    ts = rng.uniform(0.03, 0.06)
    alb = _alb(rng, st, "fabric" if office else "wood")
    o = _Obj(K["chair"], max(hs + 0.06, 0.3) if office else hs, 0.3 if office else hs, Hs + 0.45)
    o.box((0, 0, Hs - ts / 2), (hs, hs, ts / 2), alb)
    hb = rng.uniform(0.15, 0.25)
    tb = rng.uniform(0.015, 0.04)
    o.box((0, -hs + tb, Hs + hb + 0.05), (hs, tb, hb), alb)
    if office:
        mal = _alb(rng, st, "metal")
        o.cyl((0, 0, (Hs - ts) / 2), 0.025, (Hs - ts) / 2, mal)
        o.cyl((0, 0, 0.04), 0.3, 0.03, mal)
        if rng.random() < 0.6:
            for sx in (-1, 1):
                o.box((sx * (hs + 0.03), 0, Hs + 0.12), (0.025, hs * 0.8, 0.02), mal)
                o.box((sx * (hs + 0.03), 0, Hs + 0.05), (0.015, 0.02, 0.05), mal)
        o.h = Hs + 2 * hb + 0.05
    else:
        _legs(o, rng, hs, hs, Hs - ts, alb, inset=0.01)
        if rng.random() < 0.5:  # back posts down to the floor look the same from far; add a stretcher
            o.box((0, 0, 0.18), (hs - 0.03, 0.01, 0.01), alb)
        o.h = Hs + 2 * hb + 0.05
    return o


def _stool(rng, st):
    r = rng.uniform(0.15, 0.2)
    H = rng.uniform(0.45, 0.75)
    alb = _alb(rng, st, "wood")
    o = _Obj(K["chair"], r, r, H)
    o.cyl((0, 0, H - 0.02), r, 0.02, alb)
    if rng.random() < 0.5:
        o.cyl((0, 0, (H - 0.04) / 2), 0.025, (H - 0.04) / 2, alb)
        o.cyl((0, 0, 0.01), r * 0.9, 0.01, alb)
    else:
        for k in range(3):
            a = 2 * math.pi * k / 3
            o.cyl((0.7 * r * math.cos(a), 0.7 * r * math.sin(a), (H - 0.04) / 2), 0.015, (H - 0.04) / 2, alb)
    return o


def _cabinet(rng, st, tall=None, w=None):
    tall = rng.random() < 0.4 if tall is None else tall
    hw = w / 2 if w else rng.uniform(0.2, 0.6)
    hd = rng.uniform(0.18, 0.3)
    H = rng.uniform(1.5, 2.15) if tall else rng.uniform(0.45, 1.1)
    alb = _alb(rng, st, rng.choice(["wood", "paint", "metal"]))
    o = _Obj(K["cabinet"], hw, hd, H)
    z0 = 0.0
    if rng.random() < 0.4:
        z0 = rng.uniform(0.08, 0.15)
        _legs(o, rng, hw, hd, z0, alb, inset=0.02)
    elif rng.random() < 0.5:
        z0 = rng.uniform(0.06, 0.1)
        o.box((0, -0.04, z0 / 2), (hw - 0.02, hd - 0.04, z0 / 2), alb)  # recessed plinth
    o.box((0, 0, (H + z0) / 2), (hw, hd, (H - z0) / 2), alb)
    n_doors = max(1, int(round(2 * hw / rng.uniform(0.35, 0.6))))
    hal = _alb(rng, st, "metal")
    if rng.random() < 0.8:
        for k in range(n_doors):
            x = -hw + (k + 0.5) * 2 * hw / n_doors + (0.35 if k % 2 == 0 else -0.35) * hw / n_doors
            zc = z0 + (H - z0) * (0.5 if tall else 0.8)
            o.box((x, hd + 0.012, zc), (0.008, 0.012, 0.06), hal)
    if H < 1.3:
        o.supports.append((0.0, 0.0, hw - 0.02, hd - 0.02, H))
    return o


def _bed(rng, st):
    hw = rng.choice([0.45, 0.7, 0.8, 0.9]) + rng.uniform(0.0, 0.05)
    hd = rng.uniform(0.98, 1.08)
    zf = rng.uniform(0.05, 0.15)
    hf = rng.uniform(0.2, 0.3)
    hm = rng.uniform(0.15, 0.25)
    alb = _alb(rng, st, "wood")
    o = _Obj(K["bed"], hw, hd, zf + hf + hm)
    if zf > 0.08:
        _legs(o, rng, hw, hd, zf, alb, inset=0.02)
    else:
        zf = 0.0
    o.box((0, 0, zf + hf / 2), (hw, hd, hf / 2), alb)
    malb = _alb(rng, st, "fabric")
    top = zf + hf + hm
    o.box((0, 0.01, zf + hf + hm / 2), (hw - 0.03, hd - 0.05, hm / 2), malb)
    hh = rng.uniform(0.8, 1.2)
    th = rng.uniform(0.03, 0.07)
    o.box((0, -hd + th, hh / 2), (hw, th, hh / 2), alb)
    o.h = max(top + 0.12, hh)
    palb = _alb(rng, st, "fabric")
    n_p = 1 if hw < 0.6 else 2
    for k in range(n_p):
        x = 0.0 if n_p == 1 else (k - 0.5) * hw
        o.ell((x, -hd + 2 * th + 0.22, top + 0.06), (min(0.3, hw / n_p - 0.05), 0.18, 0.07), palb)
    if rng.random() < 0.4:  # footboard, a solid board at the foot end
        hfb = top + rng.uniform(0.05, 0.25)
        o.box((0, hd - th, hfb / 2), (hw, th, hfb / 2), alb)
        o.h = max(o.h, hfb)
    return o


def _bookcase(rng, st):
    hw = rng.uniform(0.3, 0.6)
    hd = rng.uniform(0.13, 0.2)
    H = rng.uniform(1.0, 2.1)
    t = rng.uniform(0.015, 0.025)
    alb = _alb(rng, st, "wood")
    o = _Obj(K["shelf"], hw, hd, H)
    for sx in (-1, 1):
        o.box((sx * (hw - t), 0, H / 2), (t, hd, H / 2), alb)
    if rng.random() < 0.7:
        o.box((0, -hd + 0.005, H / 2), (hw - 2 * t, 0.005, H / 2), alb)
    n = max(2, int(H / rng.uniform(0.3, 0.4)))
    zs = np.linspace(0.04, H - t, n + 1)
    for z in zs:
        o.box((0, 0, z), (hw - 2 * t, hd, t), alb)
    for a, b in zip(zs[:-1], zs[1:]):
        gap = b - a - 2 * t
        if rng.random() < 0.15:
            continue  # an empty shelf
        x = -hw + 2 * t + rng.uniform(0.0, 0.08)
        n_books = 0
        while n_books < 12:
            bw = rng.uniform(0.01, 0.035)
            if x + 2 * bw > hw - 2 * t:
                break
            bh = gap * rng.uniform(0.55, 0.92) / 2
            bd = rng.uniform(0.7, 0.95) * (hd - 0.01)
            o.box((x + bw, hd - bd, a + t + bh + 0.001), (bw, bd, bh), _alb(rng, st, "paper"), K["book"])
            x += 2 * bw + (rng.uniform(0.05, 0.2) if rng.random() < 0.12 else 0.0005)
            n_books += 1
    return o


def _sofa(rng, st, arm=False):
    hw = rng.uniform(0.35, 0.45) if arm else rng.uniform(0.7, 1.1)
    hd = rng.uniform(0.38, 0.47)
    Hs = rng.uniform(0.38, 0.46)
    Hb = rng.uniform(0.75, 0.9)
    Ha = rng.uniform(0.55, 0.65)
    tb = rng.uniform(0.08, 0.12)
    ta = rng.uniform(0.05, 0.1)
    alb = _alb(rng, st, "fabric")
    o = _Obj(K["sofa"], hw, hd, Hb)
    o.box((0, tb, (Hs - 0.1) / 2 + 0.02), (hw - 2 * ta, hd - tb, (Hs - 0.1) / 2), alb)
    o.box((0, -hd + tb, Hb / 2 + 0.01), (hw, tb, Hb / 2 - 0.01), alb)
    for sx in (-1, 1):
        o.box((sx * (hw - ta), tb, Ha / 2 + 0.01), (ta, hd - tb, Ha / 2 - 0.01), alb)
    n_c = 1 if arm else int(rng.integers(2, 4))
    cw = (hw - 2 * ta) / n_c
    calb = alb if rng.random() < 0.6 else _alb(rng, st, "fabric")
    for k in range(n_c):
        o.box((-hw + 2 * ta + (2 * k + 1) * cw, tb, Hs - 0.05 + 0.02), (cw - 0.008, hd - tb - 0.01, 0.05), calb)
    for sx in (-1, 1):  # feet
        for sy in (-1, 1):
            o.cyl((sx * (hw - 0.06), sy * (hd - 0.06), 0.01), 0.025, 0.01, _alb(rng, st, "wood"))
    return o


def _floor_lamp(rng, st):
    rb = rng.uniform(0.12, 0.18)
    rs = rng.uniform(0.15, 0.25)
    H = rng.uniform(1.4, 1.75)
    hs = rng.uniform(0.1, 0.15)
    alb = _alb(rng, st, "metal")
    o = _Obj(K["lamp"], max(rb, rs), max(rb, rs), H)
    o.cyl((0, 0, 0.015), rb, 0.015, alb)
    o.cyl((0, 0, (H - 2 * hs) / 2 + 0.03), 0.012, (H - 2 * hs) / 2, alb)
    o.cyl((0, 0, H - hs), rs, hs, _alb(rng, st, "paper"))
    return o


def _plant(rng, st):
    rp = rng.uniform(0.1, 0.22)
    hp = rng.uniform(0.2, 0.45)
    rf = rng.uniform(0.2, 0.45)
    hf = rng.uniform(0.25, 0.6)
    o = _Obj(K["plant"], max(rp, rf), max(rp, rf), hp + 2 * hf)
    o.cyl((0, 0, hp / 2), rp, hp / 2, _alb(rng, st, "plastic"))
    falb = float(rng.uniform(0.1, 0.3))
    o.ell((0, 0, hp + hf * 0.9), (rf, rf * rng.uniform(0.8, 1.0), hf), falb)
    if rng.random() < 0.5:
        o.ell((rf * 0.35, -rf * 0.2, hp + hf * 1.4), (rf * 0.55, rf * 0.55, hf * 0.55), falb)
    return o


def _bin(rng, st):
    r = rng.uniform(0.12, 0.2)
    H = rng.uniform(0.3, 0.6)
    o = _Obj(K["bin"], r, r, H)
    o.cyl((0, 0, H / 2), r, H / 2, _alb(rng, st, "plastic"))
    return o


def _boxes(rng, st):
    hw = rng.uniform(0.15, 0.35)
    hd = rng.uniform(0.12, 0.3)
    o = _Obj(K["box"], hw, hd, 0.0)
    z = 0.0
    alb = _alb(rng, st, "paper")
    for k in range(int(rng.integers(1, 4))):
        s = 1.0 - 0.15 * k * rng.random()
        h = rng.uniform(0.1, 0.3)
        shrink = 0.03 if k else 0.0  # boxes stacked on top are a little smaller and turned
        c = (rng.uniform(-0.03, 0.03) * k, rng.uniform(-0.03, 0.03) * k, z + h / 2)
        o.box(c, (hw * s - shrink, hd * s - shrink, h / 2), alb, R=_rz(rng.normal(0, 0.05)) if k else None)
        z += h
    o.h = z
    o.supports.append((0.0, 0.0, hw * 0.6, hd * 0.6, z))
    return o


def _ball(rng, st):
    r = rng.uniform(0.08, 0.15)
    o = _Obj(K["ball"], r, r, 2 * r)
    o.ell((0, 0, r), (r, r, r), _alb(rng, st, "plastic"))
    return o


def _rug(rng, st):
    hw = rng.uniform(0.5, 1.2)
    hd = rng.uniform(0.35, 0.9)
    o = _Obj(K["rug"], hw, hd, 0.01)
    o.box((0, 0, 0.005), (hw, hd, 0.005), _alb(rng, st, "fabric"))
    return o


def _radiator(rng, st, w=None):
    hw = w / 2 if w else rng.uniform(0.3, 0.6)
    hd = rng.uniform(0.04, 0.06)
    z0 = rng.uniform(0.1, 0.15)
    H = rng.uniform(0.35, 0.6)
    alb = _alb(rng, st, "paint")
    o = _Obj(K["radiator"], hw, hd, z0 + H)
    o.box((0, -hd / 2, z0 + H / 2), (hw, hd / 2, H / 2), alb)
    n = int(2 * hw / 0.12)
    for k in range(n):
        x = -hw + (k + 0.5) * 2 * hw / n
        o.box((x, hd / 2, z0 + H / 2), (0.02, hd / 2, H / 2 - 0.02), alb)
    return o


def _counter(rng, st, length):
    hw = length / 2
    hd = rng.uniform(0.29, 0.31)
    H = rng.uniform(0.88, 0.92)
    alb = _alb(rng, st, rng.choice(["paint", "wood"]))
    wt = _alb(rng, st, rng.choice(["wood", "metal", "paint"]))
    o = _Obj(K["counter"], hw, hd, H)
    zp = rng.uniform(0.08, 0.12)
    o.box((0, -0.04, zp / 2), (hw - 0.01, hd - 0.05, zp / 2), alb)
    o.box((0, -0.015, (H - 0.04 + zp) / 2), (hw, hd - 0.025, (H - 0.04 - zp) / 2), alb)
    o.box((0, 0, H - 0.02), (hw, hd, 0.02), wt)
    n = max(1, int(round(length / 0.6)))
    hal = _alb(rng, st, "metal")
    for k in range(n):
        x = -hw + (k + 0.5) * length / n
        o.box((x, hd - 0.025 + 0.01, H - 0.12), (0.06, 0.01, 0.008), hal)
    if rng.random() < 0.6:  # a sink
        x = rng.uniform(-hw + 0.35, hw - 0.35) if hw > 0.4 else 0.0
        o.box((x, 0.0, H + 0.001), (0.25, 0.2, 0.002), _alb(rng, st, "metal"))
        o.cyl((x, -hd + 0.08, H + 0.13), 0.015, 0.13, _alb(rng, st, "metal"))
        o.h = H + 0.26
    o.supports.append((0.0, 0.02, hw - 0.03, hd - 0.05, H))
    return o


def _wall_cabinet(rng, st, length):
    hw = length / 2
    hd = rng.uniform(0.15, 0.18)
    H = rng.uniform(0.55, 0.75)
    o = _Obj(K["cabinet"], hw, hd, H)
    alb = _alb(rng, st, "paint")
    o.box((0, 0, H / 2), (hw, hd, H / 2), alb)
    n = max(1, int(round(length / 0.6)))
    for k in range(n):
        o.box((-hw + (k + 0.5) * length / n, hd + 0.008, 0.08), (0.05, 0.008, 0.008), _alb(rng, st, "metal"))
    return o


def _fridge(rng, st):
    hw = rng.uniform(0.29, 0.35)
    hd = rng.uniform(0.3, 0.34)
    H = rng.uniform(1.5, 1.95)
    o = _Obj(K["appliance"], hw, hd, H)
    alb = float(rng.uniform(0.55, 0.9)) if rng.random() < 0.8 else _alb(rng, st, "metal")
    o.box((0, 0, H / 2 + 0.01), (hw, hd, H / 2 - 0.01), alb)
    o.box((hw - 0.05, hd + 0.015, H * 0.6), (0.01, 0.015, 0.25), _alb(rng, st, "metal"))
    return o


# ---------------------------------------------------------------- wall items (flush on the wall)


def _picture(rng, st, kind=None):
    r = rng.random() if kind is None else {"picture": 0.0, "board": 0.6, "tv": 0.85, "clock": 0.95}[kind]
    if r < 0.55:  # picture / poster / mirror
        hw, hh = rng.uniform(0.12, 0.6), rng.uniform(0.12, 0.5)
        hd = rng.uniform(0.005, 0.025)
        o = _Obj(K["picture"], hw, hd, 2 * hh)
        o.box((0, 0, hh), (hw, hd, hh), _alb(rng, st, "paper"))
        if rng.random() < 0.4:  # frame
            fal = _alb(rng, st, "wood")
            f = rng.uniform(0.015, 0.04)
            for sz in (-1, 1):
                o.box((0, hd * 0.5, hh + sz * (hh - f)), (hw, hd * 1.5, f), fal)
    elif r < 0.8:  # whiteboard / pin board
        hw, hh = rng.uniform(0.5, 1.0), rng.uniform(0.4, 0.6)
        o = _Obj(K["picture"], hw, 0.03, 2 * hh)
        o.box((0, 0, hh), (hw, 0.01, hh), float(rng.uniform(0.6, 0.9)))
        o.box((0, 0.03, 0.012), (hw * 0.8, 0.02, 0.012), _alb(rng, st, "metal"))  # pen tray
    elif r < 0.93:  # flat screen
        hw = rng.uniform(0.4, 0.75)
        hh = hw * 0.58
        o = _Obj(K["screen"], hw, 0.03, 2 * hh)
        dark = rng.random() < 0.7
        o.box((0, 0, hh), (hw, 0.03, hh), float(rng.uniform(0.02, 0.06)) if dark else _alb(rng, st, "plastic"))
    else:  # clock: cylinder with its axis along the wall normal
        r_ = rng.uniform(0.12, 0.2)
        o = _Obj(K["picture"], r_, 0.025, 2 * r_)
        o.cyl((0, 0, r_), r_, 0.025, _alb(rng, st, "plastic"), R=_rx(math.pi / 2))
    return _recenter_y(o)


def _recenter_y(o: _Obj) -> _Obj:
    """Shift the parts along local y so the object's depth extent is ``[-hd, hd]`` (its back
    flush with a wall when placed with zero offset)."""
    lo, hi = np.inf, -np.inf
    for _, c, half, R, _, _ in o.parts:
        e = float((np.abs(R) @ np.asarray(half, float))[1]) if R is not None else float(half[1])
        lo, hi = min(lo, c[1] - e), max(hi, c[1] + e)
    sh = -(lo + hi) / 2
    o.parts = [(p, (c[0], c[1] + sh, c[2]), h, R, a, k) for p, c, h, R, a, k in o.parts]
    o.hd = (hi - lo) / 2
    return o


def _ceiling_lamp(rng, st, H):
    if rng.random() < 0.5:  # pendant
        r = rng.uniform(0.12, 0.3)
        hs = rng.uniform(0.08, 0.18)
        bottom = max(2.1, H - rng.uniform(0.45, 0.8))
        o = _Obj(K["lamp"], r, r, H - bottom)
        cord = H - bottom - 2 * hs
        if rng.random() < 0.5:
            o.cyl((0, 0, hs), r, hs, _alb(rng, st, "metal"))
        else:
            o.ell((0, 0, hs), (r, r, hs), _alb(rng, st, "paper"))
        o.cyl((0, 0, 2 * hs + cord / 2), 0.006, cord / 2 + 0.01, _alb(rng, st, "plastic"))
        return o, bottom
    r = rng.uniform(0.15, 0.3)
    h = rng.uniform(0.04, 0.1)
    o = _Obj(K["lamp"], r, r, h)
    o.cyl((0, 0, h / 2), r, h / 2 + 0.005, float(rng.uniform(0.5, 0.9)))
    return o, H - h


# ---------------------------------------------------------------- clutter on support surfaces


def _clutter(rng, st, room_type):
    r = rng.random()
    a = _alb(rng, st, "plastic")
    if room_type == "office" and r < 0.3:  # monitor
        hw = rng.uniform(0.22, 0.32)
        hh = hw * 0.6
        o = _Obj(K["screen"], hw, 0.1, 0.12 + 2 * hh)
        o.box((0, 0, 0.008), (0.11, 0.09, 0.008), a)
        o.box((0, -0.04, 0.08), (0.025, 0.015, 0.07), a)
        o.box((0, -0.02, 0.1 + hh), (hw, 0.015, hh), float(rng.uniform(0.02, 0.08)) if rng.random() < 0.6 else a,
              K["screen"])
        return o
    if r < 0.2:  # book stack
        hw, hd = rng.uniform(0.08, 0.15), rng.uniform(0.06, 0.11)
        o = _Obj(K["book"], hw + 0.02, hd + 0.02, 0.0)
        z = 0.0
        for _ in range(int(rng.integers(1, 5))):
            h = rng.uniform(0.01, 0.03)
            o.box((0, 0, z + h), (hw, hd, h), _alb(rng, st, "paper"), R=_rz(rng.normal(0, 0.08)))
            z += 2 * h
        o.h = z
        return o
    if r < 0.32:  # laptop, open
        hw, hd = rng.uniform(0.15, 0.19), rng.uniform(0.11, 0.13)
        o = _Obj(K["screen"], hw, hd * 1.9, 2 * hd + 0.02)
        o.box((0, 0, 0.01), (hw, hd, 0.01), a)
        ang = math.radians(rng.uniform(95, 120))  # screen hinged at the back edge, leaning back
        c = (0.0, -hd + 0.005 + math.cos(ang) * hd, 0.02 + math.sin(ang) * hd)
        o.box(c, (hw, hd, 0.004), float(rng.uniform(0.02, 0.1)), R=_rx(ang))
        o.h = 0.02 + 2 * hd
        return o
    if r < 0.5:  # cup / mug / tin
        rr = rng.uniform(0.035, 0.05)
        h = rng.uniform(0.08, 0.12)
        o = _Obj(K["clutter"], rr, rr, h)
        o.cyl((0, 0, h / 2), rr, h / 2, a)
        return o
    if r < 0.62:  # bottle
        rr = rng.uniform(0.03, 0.045)
        h = rng.uniform(0.15, 0.25)
        o = _Obj(K["clutter"], rr, rr, h + 0.07)
        o.cyl((0, 0, h / 2), rr, h / 2, a)
        o.cyl((0, 0, h + 0.035), 0.013, 0.035, a)
        return o
    if r < 0.72:  # bowl with fruit
        rr = rng.uniform(0.09, 0.14)
        o = _Obj(K["clutter"], rr, rr, 0.14)
        o.ell((0, 0, 0.03), (rr, rr, 0.03), a)
        for k in range(int(rng.integers(0, 3))):
            ang = rng.uniform(0, 2 * math.pi)
            rf = rng.uniform(0.03, 0.045)
            o.ell((0.4 * rr * math.cos(ang), 0.4 * rr * math.sin(ang), 0.06 + rf * 0.6), (rf, rf, rf),
                  float(rng.uniform(0.2, 0.7)))
        return o
    if r < 0.82:  # desk lamp
        rb = rng.uniform(0.06, 0.09)
        h = rng.uniform(0.3, 0.45)
        o = _Obj(K["lamp"], max(rb, 0.1), max(rb, 0.1), h + 0.05)
        o.cyl((0, 0, 0.012), rb, 0.012, a)
        o.cyl((0, 0, h / 2), 0.01, h / 2 - 0.01, a)
        o.ell((0, 0.0, h), (0.1, 0.07, 0.05), a)
        return o
    if r < 0.9:  # vase
        rr = rng.uniform(0.05, 0.08)
        h = rng.uniform(0.18, 0.35)
        o = _Obj(K["clutter"], rr, rr, h)
        o.cyl((0, 0, h / 2), rr, h / 2, a)
        return o
    hw, hd = rng.uniform(0.05, 0.15), rng.uniform(0.05, 0.12)  # small box
    h = rng.uniform(0.03, 0.15)
    o = _Obj(K["box"], hw, hd, h)
    o.box((0, 0, h / 2), (hw, hd, h / 2), _alb(rng, st, "paper"))
    return o


# ====================================================================== placement


class _Placer:
    """Primitive lists plus the 2.5-D occupancy grid (lowest / highest occupied z per cell)."""

    def __init__(self, bounds, H):
        self.x0, self.x1, self.y0, self.y1 = bounds
        self.H = H
        self.nx = int(math.ceil((self.x1 - self.x0) / OCC_RES))
        self.ny = int(math.ceil((self.y1 - self.y0) / OCC_RES))
        self.bot = np.full((self.ny, self.nx), np.inf)
        self.top = np.full((self.ny, self.nx), -np.inf)
        self.floor_used = np.zeros((self.ny, self.nx), dtype=bool)
        self.ptype, self.center, self.rot, self.half, self.albedo, self.kind, self.obj = [], [], [], [], [], [], []
        self.n_obj = 0
        self.counts: dict[str, int] = {}

    def prim(self, ptype, c, half, R, albedo, kind, obj=-1):
        self.ptype.append(ptype)
        self.center.append(np.asarray(c, dtype=np.float64))
        self.rot.append(np.eye(3) if R is None else np.asarray(R, dtype=np.float64))
        self.half.append(np.asarray(half, dtype=np.float64))
        self.albedo.append(float(albedo))
        self.kind.append(int(kind))
        self.obj.append(int(obj))

    def _cells(self, cx, cy, yaw, hw, hd, e):
        c, s = math.cos(yaw), math.sin(yaw)
        ex = abs(c) * (hw + e) + abs(s) * (hd + e)
        ey = abs(s) * (hw + e) + abs(c) * (hd + e)
        i0 = max(int(math.floor((cx - ex - self.x0) / OCC_RES)), 0)
        i1 = min(int(math.floor((cx + ex - self.x0) / OCC_RES)), self.nx - 1)
        j0 = max(int(math.floor((cy - ey - self.y0) / OCC_RES)), 0)
        j1 = min(int(math.floor((cy + ey - self.y0) / OCC_RES)), self.ny - 1)
        if i1 < i0 or j1 < j0:
            return np.zeros(0, np.int64), np.zeros(0, np.int64)
        ii, jj = np.meshgrid(np.arange(i0, i1 + 1), np.arange(j0, j1 + 1))
        px = self.x0 + (ii + 0.5) * OCC_RES - cx
        py = self.y0 + (jj + 0.5) * OCC_RES - cy
        lx = c * px + s * py
        ly = -s * px + c * py
        m = (np.abs(lx) <= hw + e) & (np.abs(ly) <= hd + e)
        return jj[m], ii[m]

    def fits(self, room, cx, cy, yaw, hw, hd, z0, z1, gap=0.03, inset=None, floor_cap=None):
        x0, x1, y0, y1 = room
        inset = (0.02 if z0 < 0.1 else 0.0) if inset is None else inset
        c, s = math.cos(yaw), math.sin(yaw)
        for sx, sy in ((-1, -1), (-1, 1), (1, -1), (1, 1)):
            px = cx + c * sx * hw - s * sy * hd
            py = cy + s * sx * hw + c * sy * hd
            if px < x0 + inset - 1e-9 or px > x1 - inset + 1e-9 or py < y0 + inset - 1e-9 or py > y1 - inset + 1e-9:
                return False
        if z1 > self.H - 0.002:
            return False
        jj, ii = self._cells(cx, cy, yaw, hw, hd, 0.71 * OCC_RES + gap)
        ok = (self.top[jj, ii] <= z0 + 1e-6) | (self.bot[jj, ii] >= z1 + min(gap, 0.02))
        if not ok.all():
            return False
        if floor_cap is not None and z0 < 0.05:
            area = (room[1] - room[0]) * (room[3] - room[2])
            used = self._room_floor_used(room)
            if used + 4 * hw * hd > floor_cap * area:
                return False
        return True

    def _room_floor_used(self, room):
        i0, i1 = int((room[0] - self.x0) / OCC_RES), int(math.ceil((room[1] - self.x0) / OCC_RES))
        j0, j1 = int((room[2] - self.y0) / OCC_RES), int(math.ceil((room[3] - self.y0) / OCC_RES))
        return float(self.floor_used[j0:j1, i0:i1].sum()) * OCC_RES * OCC_RES

    def mark(self, cx, cy, yaw, hw, hd, z0, z1):
        """Record a (yawed) footprint occupied from ``z0`` to ``z1`` (conservative cell cover)."""
        jj, ii = self._cells(cx, cy, yaw, hw, hd, 0.71 * OCC_RES)
        self.bot[jj, ii] = np.minimum(self.bot[jj, ii], z0)
        self.top[jj, ii] = np.maximum(self.top[jj, ii], z1)

    def add(self, o: _Obj, cx, cy, zb, yaw, name=None):
        """Emit the object's primitives at (cx, cy, zb) with heading ``yaw``; returns its
        support surfaces in world coordinates ``(x, y, yaw, hx, hy, ztop)``."""
        Rz = _rz(yaw)
        base = np.array([cx, cy, zb])
        oid = self.n_obj
        self.n_obj += 1
        for ptype, c, half, R, alb, kind in o.parts:
            Rw = Rz if R is None else Rz @ R
            cw = base + Rz @ np.asarray(c, float)
            self.prim(ptype, cw, half, Rw, alb, kind, oid)
            h = np.asarray(half, float)
            if R is None:  # yawed part: its own rotated footprint
                self.mark(cw[0], cw[1], yaw, h[0], h[1], cw[2] - h[2], cw[2] + h[2])
            else:  # tilted part: its axis-aligned bounds
                e = np.abs(Rw) @ h
                self.mark(cw[0], cw[1], 0.0, e[0], e[1], cw[2] - e[2], cw[2] + e[2])
        if zb < 0.05 and o.kind != K["rug"]:
            jj, ii = self._cells(cx, cy, yaw, o.hw, o.hd, 0.0)
            self.floor_used[jj, ii] = True
        name = name or KIND_NAMES[o.kind]
        self.counts[name] = self.counts.get(name, 0) + 1
        out = []
        for x, y, hx, hy, zt in o.supports:
            w = base + Rz @ np.array([x, y, 0.0])
            out.append((float(w[0]), float(w[1]), yaw, hx, hy, zb + zt))
        return out


def _wall_pose(room, side, u, hd, off):
    """Centre and yaw of an object with its back ``off`` m off wall ``side`` of ``room``
    (0: y = ymin, 1: y = ymax, 2: x = xmin, 3: x = xmax) at coordinate ``u`` along it."""
    x0, x1, y0, y1 = room
    if side == 0:
        return u, y0 + off + hd, 0.0
    if side == 1:
        return u, y1 - off - hd, math.pi
    if side == 2:
        return x0 + off + hd, u, -math.pi / 2
    return x1 - off - hd, u, math.pi / 2


def _side_range(room, side):
    x0, x1, y0, y1 = room
    return (x0, x1) if side < 2 else (y0, y1)


def _place_wall(P, rng, room, o, z0=0.0, off=None, side=None, u=None, tries=25, floor_cap=0.45):
    for _ in range(tries):
        s = int(rng.integers(4)) if side is None else side
        a, b = _side_range(room, s)
        if b - a < 2 * o.hw + 0.04:
            continue
        uu = rng.uniform(a + o.hw + 0.02, b - o.hw - 0.02) if u is None else u
        of = rng.uniform(0.02, 0.05) if off is None else off
        cx, cy, yaw = _wall_pose(room, s, uu, o.hd, of)
        if P.fits(room, cx, cy, yaw, o.hw, o.hd, z0, z0 + o.h, inset=0.0 if z0 >= 0.1 else 0.015,
                  floor_cap=floor_cap):
            return P.add(o, cx, cy, z0, yaw), (cx, cy, yaw, s)
    return None, None


def _place_free(P, rng, room, o, tries=25, floor_cap=0.45, center=None, yaw=None, gap=0.03):
    x0, x1, y0, y1 = room
    r = math.hypot(o.hw, o.hd)
    for _ in range(tries):
        if center is None:
            if x1 - x0 < 2 * r + 0.1 or y1 - y0 < 2 * r + 0.1:
                lo_x, hi_x, lo_y, hi_y = x0 + o.hw, x1 - o.hw, y0 + o.hd, y1 - o.hd
                if lo_x > hi_x or lo_y > hi_y:
                    return None, None
            else:
                lo_x, hi_x, lo_y, hi_y = x0 + r, x1 - r, y0 + r, y1 - r
            cx, cy = rng.uniform(lo_x, hi_x), rng.uniform(lo_y, hi_y)
        else:
            cx, cy = center
        if yaw is not None:
            yw = yaw
        elif rng.random() < 0.7:  # aligned with the room, roughly
            yw = rng.integers(4) * math.pi / 2 + rng.normal(0, 0.05)
        else:
            yw = rng.uniform(-math.pi, math.pi)
        if P.fits(room, cx, cy, yw, o.hw, o.hd, 0.0, o.h, gap=gap, floor_cap=floor_cap):
            return P.add(o, cx, cy, 0.0, yw), (cx, cy, yw)
        if center is not None:
            return None, None
    return None, None


def _place_on(P, rng, room, o, supports, tries=12):
    """Put ``o`` on one of the support surfaces (world ``(x, y, yaw, hx, hy, ztop)``)."""
    if not supports:
        return None
    for _ in range(tries):
        sx, sy, syaw, hx, hy, zt = supports[int(rng.integers(len(supports)))]
        if hx < o.hw + 0.01 or hy < o.hd + 0.01:
            continue
        lx = rng.uniform(-hx + o.hw, hx - o.hw)
        ly = rng.uniform(-hy + o.hd, hy - o.hd)
        c, s = math.cos(syaw), math.sin(syaw)
        cx, cy = sx + c * lx - s * ly, sy + s * lx + c * ly
        yaw = syaw + rng.normal(0, 0.3)
        # the rotated item must stay on the surface: require its bounding circle inside
        rr = math.hypot(o.hw, o.hd)
        if abs(lx) + rr > hx or abs(ly) + rr > hy:
            yaw = syaw
        zb = zt + 0.0005
        if P.fits(room, cx, cy, yaw, o.hw, o.hd, zb, zb + o.h, gap=0.01, inset=0.0):
            return P.add(o, cx, cy, zb, yaw)
    return None


def _chairs_around(P, rng, room, table_pose, table, st):
    tx, ty, tyaw = table_pose
    c, s = math.cos(tyaw), math.sin(tyaw)
    sides = [(0, 1, table.hw), (0, -1, table.hw), (1, 0, table.hd), (-1, 0, table.hd)]
    rng.shuffle(sides)
    office = rng.random() < 0.3
    n = 0
    for ax, ay, half_len in sides:
        k = max(1, int(2 * half_len / 0.6))
        for m in range(k):
            if rng.random() < 0.35:
                continue
            ch = _chair(rng, st, office=office)
            along = (-half_len + (m + 0.5) * 2 * half_len / k)
            dist = (table.hd if ay else table.hw) + ch.hd + rng.uniform(0.03, 0.2)
            lx = ax * dist + (along if ay else 0.0)
            ly = ay * dist + (along if ax else 0.0)
            cx, cy = tx + c * lx - s * ly, ty + s * lx + c * ly
            yaw = math.atan2(ty - cy, tx - cx) - math.pi / 2 + rng.normal(0, 0.15)
            if _place_free(P, rng, room, ch, center=(cx, cy), yaw=yaw, gap=0.02, floor_cap=0.6)[0] is not None:
                n += 1
    return n


# ====================================================================== the generator


def _check_seed(seed) -> int:
    if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or seed < 0:
        raise InputError(f"scene seed must be a non-negative integer, got {seed!r}")
    return int(seed)


def _draw_style(rng) -> dict:
    return dict(
        height=float(rng.uniform(2.4, 3.0)),
        room_area=(float(rng.uniform(9.0, 13.0)), float(rng.uniform(14.0, 20.0))),
        wall_t=float(rng.uniform(0.08, 0.14)),
        wall_albedo=float(rng.uniform(0.5, 0.9)) if rng.random() < 0.93 else float(rng.uniform(0.12, 0.3)),
        dark_share=float(rng.uniform(0.03, 0.15)),
        window_prob=float(rng.uniform(0.4, 0.9)),
        baseboard=bool(rng.random() < 0.7),
        baseboard_h=float(rng.uniform(0.05, 0.1)),
        architrave=bool(rng.random() < 0.6),
        clutter=float(rng.uniform(0.3, 1.0)),
        fill=float(rng.uniform(0.6, 1.0)),
    )


def generate_scene(seed: int, n_rooms: int | None = None) -> IndoorScene:
    """A procedural room (``n_rooms=1``) or apartment of ``n_rooms`` (1-4) rooms joined by
    door openings; ``n_rooms=None`` draws 1-4 from the seed. Deterministic in
    ``(seed, n_rooms)``; about 0.1-0.3 s."""
    seed = _check_seed(seed)
    rng = np.random.default_rng([seed, 0x1D00])
    if n_rooms is None:
        n_rooms = int(rng.choice([1, 2, 3, 4], p=[0.3, 0.3, 0.25, 0.15]))
    if isinstance(n_rooms, bool) or not isinstance(n_rooms, (int, np.integer)) or not 1 <= n_rooms <= 4:
        raise InputError(f"n_rooms must be an integer in [1, 4] or None, got {n_rooms!r}")
    n_rooms = int(n_rooms)
    st = _draw_style(rng)
    H = st["height"]
    t_in = st["wall_t"]

    # ---- footprint and rooms
    areas = rng.uniform(st["room_area"][0], st["room_area"][1], n_rooms)
    A = float(areas.sum())
    ar = rng.uniform(1.0, 1.3 + 0.25 * (n_rooms - 1))
    W = math.sqrt(A * ar)
    D = A / W
    min_dim = 2.6
    W = max(W, min_dim * (n_rooms if n_rooms < 3 else 2)) if n_rooms > 1 else float(np.clip(W, 2.8, 7.0))
    D = max(D, min_dim * (1 if n_rooms < 3 else 2)) if n_rooms > 1 else float(np.clip(D, 2.6, 6.0))
    if rng.random() < 0.5:
        W, D = D, W
    cuts: list = []
    leaves = _split(rng, (0.0, W, 0.0, D), n_rooms, min_dim, cuts)

    walls = _Walls()
    wa = st["wall_albedo"]
    T = OUTER_WALL
    outer = [walls.add(1, -T / 2, T, -T, W + T, wa), walls.add(1, D + T / 2, T, -T, W + T, wa),
             walls.add(0, -T / 2, T, 0.0, D, wa), walls.add(0, W + T / 2, T, 0.0, D, wa)]
    cut_walls = [walls.add(ax, c, t_in, lo, hi, wa * float(rng.uniform(0.95, 1.05))) for ax, c, lo, hi in cuts]

    def interior(leaf):
        x0, x1, y0, y1 = leaf
        e = t_in / 2
        return (x0 + (e if x0 > 1e-9 else 0.0), x1 - (e if x1 < W - 1e-9 else 0.0),
                y0 + (e if y0 > 1e-9 else 0.0), y1 - (e if y1 < D - 1e-9 else 0.0))

    rooms = np.array([interior(lf) for lf in leaves], dtype=np.float64)
    doors: list[dict] = []
    for (ax, c, lo, hi), s in zip(cuts, cut_walls):
        # rooms touching the cut on both sides, with their overlap along it
        best = []
        for ia, la in enumerate(leaves):
            for ib, lb in enumerate(leaves):
                if ax == 0 and abs(la[1] - c) < 1e-9 and abs(lb[0] - c) < 1e-9:
                    u0, u1 = max(la[2], lb[2], lo), min(la[3], lb[3], hi)
                elif ax == 1 and abs(la[3] - c) < 1e-9 and abs(lb[2] - c) < 1e-9:
                    u0, u1 = max(la[0], lb[0], lo), min(la[1], lb[1], hi)
                else:
                    continue
                if u1 - u0 > 0:
                    best.append((u1 - u0, u0, u1, ia, ib))
        if not best:
            continue
        best.sort(reverse=True)
        good = [b for b in best if b[0] >= 1.6]
        L, u0, u1, ia, ib = good[int(rng.integers(len(good)))] if good else best[0]
        dw = float(min(rng.uniform(0.85, 1.1), L - 2 * t_in - 0.2))
        dh = float(min(rng.uniform(2.0, 2.15), H - 0.15))
        m = 0.15 + t_in / 2
        uc = float(rng.uniform(u0 + m + dw / 2, u1 - m - dw / 2)) if u1 - u0 > 2 * m + dw else (u0 + u1) / 2
        walls.segs[s]["openings"].append((uc - dw / 2, uc + dw / 2, 0.0, dh))
        doors.append(dict(axis=ax, c=c, u=uc, width=dw, height=dh, rooms=(ia, ib), thickness=t_in, outer=False))

    # entrance door (closed) and windows on the outer walls
    def outer_sides(ir):
        x0, x1, y0, y1 = leaves[ir]
        out = []
        if y0 < 1e-9:
            out.append((0, outer[0], x0, x1))
        if y1 > D - 1e-9:
            out.append((1, outer[1], x0, x1))
        if x0 < 1e-9:
            out.append((2, outer[2], y0, y1))
        if x1 > W - 1e-9:
            out.append((3, outer[3], y0, y1))
        return out

    ir = int(rng.integers(n_rooms))
    sides = outer_sides(ir)
    side, s, a, b = sides[int(rng.integers(len(sides)))]
    dw = float(rng.uniform(0.85, 1.0))
    if b - a > dw + 0.8:
        uc = float(rng.uniform(a + 0.4 + dw / 2, b - 0.4 - dw / 2))
        dh = float(min(rng.uniform(2.0, 2.15), H - 0.15))
        walls.segs[s]["openings"].append((uc - dw / 2, uc + dw / 2, 0.0, dh))
        doors.append(dict(axis=walls.segs[s]["axis"], c=walls.segs[s]["c"], u=uc, width=dw, height=dh,
                          rooms=(ir, -1), thickness=T, outer=True, side=side))
    windows: list[dict] = []
    for ir in range(n_rooms):
        for side, s, a, b in outer_sides(ir):
            if rng.random() > st["window_prob"]:
                continue
            for _ in range(int(rng.integers(1, 3))):
                ww = float(rng.uniform(0.6, min(1.8, max(0.7, b - a - 0.8))))
                sill = float(rng.uniform(0.6, 1.0))
                wh = float(min(rng.uniform(0.9, 1.5), H - 0.2 - sill))
                if b - a < ww + 0.7 or wh < 0.5:
                    continue
                uc = float(rng.uniform(a + 0.35 + ww / 2, b - 0.35 - ww / 2))
                if not walls.free_interval(s, uc - ww / 2, uc + ww / 2, margin=0.3):
                    continue
                walls.segs[s]["openings"].append((uc - ww / 2, uc + ww / 2, sill, sill + wh))
                windows.append(dict(axis=walls.segs[s]["axis"], c=walls.segs[s]["c"], u=uc, width=ww, sill=sill,
                                    height=wh, room=ir, side=side))

    P = _Placer((-T, W + T, -T, D + T), H)
    # ---- wall boxes
    for seg in walls.segs:
        ops = sorted(seg["openings"])
        pieces = []
        cur = seg["a"]
        for u0, u1, z0, z1 in ops:
            if u0 > cur:
                pieces.append((cur, u0, -0.01, H + 0.01))
            if z0 > 0.01:
                pieces.append((u0, u1, -0.01, z0))
            if z1 < H - 0.005:
                pieces.append((u0, u1, z1, H + 0.01))
            cur = u1
        if cur < seg["b"]:
            pieces.append((cur, seg["b"], -0.01, H + 0.01))
        for u0, u1, z0, z1 in pieces:
            uc, hu = (u0 + u1) / 2, (u1 - u0) / 2
            zc, hz = (z0 + z1) / 2, (z1 - z0) / 2
            if seg["axis"] == 0:
                P.prim(PRIM_BOX, (seg["c"], uc, zc), (seg["t"] / 2, hu, hz), None, seg["albedo"], K["wall"])
            else:
                P.prim(PRIM_BOX, (uc, seg["c"], zc), (hu, seg["t"] / 2, hz), None, seg["albedo"], K["wall"])

    def along(axis, c, u, z, off=0.0):
        """World point on a wall line: axis 0 is x = c (u along y), axis 1 y = c."""
        return (c + off, u, z) if axis == 0 else (u, c + off, z)

    def ahalf(axis, hu, ht, hz):
        return (ht, hu, hz) if axis == 0 else (hu, ht, hz)

    # entrance door panel, architraves, window sills; keep passages and openings clear
    door_alb = _alb(rng, st, "wood")
    for d in doors:
        ax, c, u, dw, dh, t = d["axis"], d["c"], d["u"], d["width"], d["height"], d["thickness"]
        if d["outer"]:
            P.prim(PRIM_BOX, along(ax, c, u, dh / 2), ahalf(ax, dw / 2, 0.02, dh / 2), None, door_alb, K["door"])
            P.prim(PRIM_BOX, along(ax, c, u + dw / 2 - 0.08, 1.0, (-1 if d["side"] in (1, 3) else 1) * 0.045),
                   ahalf(ax, 0.06, 0.025, 0.012), None, _alb(rng, st, "metal"), K["door"])
        if st["architrave"]:
            fa = float(rng.uniform(0.5, 0.9))
            for sgn in (-1.0, 1.0):
                if d["outer"] and sgn == (-1.0 if d["side"] in (0, 2) else 1.0):
                    continue  # outside face
                off = sgn * (t / 2 + 0.008)
                for su in (-1, 1):
                    P.prim(PRIM_BOX, along(ax, c, u + su * (dw / 2 + 0.03), (dh + 0.06) / 2, off),
                           ahalf(ax, 0.03, 0.008, (dh + 0.06) / 2), None, fa, K["frame"])
                P.prim(PRIM_BOX, along(ax, c, u, dh + 0.03, off), ahalf(ax, dw / 2 + 0.06, 0.008, 0.03), None, fa,
                       K["frame"])
        # keep a passage 1 m deep on both sides (and the architraves) clear of everything
        for sgn in (-1.0, 1.0):
            cx, cy, _ = along(ax, c, u, 0.0, sgn * (t / 2 + 0.5))
            hw_, hd_ = (0.5, dw / 2 + 0.12) if ax == 0 else (dw / 2 + 0.12, 0.5)
            P.mark(cx, cy, 0.0, hw_, hd_, 0.0, H)
    for wdw in windows:
        ax, c, u, ww, sill, wh = wdw["axis"], wdw["c"], wdw["u"], wdw["width"], wdw["sill"], wdw["height"]
        inward = 1.0 if wdw["side"] in (0, 2) else -1.0
        face = c + inward * T / 2
        if rng.random() < 0.6:
            P.prim(PRIM_BOX, along(ax, face, u, sill - 0.015, inward * 0.01), ahalf(ax, ww / 2 + 0.05, 0.045, 0.015),
                   None, float(rng.uniform(0.4, 0.9)), K["frame"])
        cx, cy, _ = along(ax, face, u, 0.0, inward * 0.06)
        hw_, hd_ = (0.06, ww / 2 + 0.06) if ax == 0 else (ww / 2 + 0.06, 0.06)
        P.mark(cx, cy, 0.0, hw_, hd_, sill - 0.05, sill + wh + 0.02)

    # baseboards along every room side, interrupted at doors
    if st["baseboard"]:
        bh = st["baseboard_h"]
        ba = float(rng.uniform(0.4, 0.9))
        for room in rooms:
            x0, x1, y0, y1 = room
            for side in range(4):
                a, b = _side_range(room, side)
                line = (y0, 1) if side == 0 else (y1, 1) if side == 1 else (x0, 0) if side == 2 else (x1, 0)
                gaps = sorted((d["u"] - d["width"] / 2 - 0.06, d["u"] + d["width"] / 2 + 0.06) for d in doors
                              if d["axis"] == line[1] and abs(abs(d["c"] - line[0]) - d["thickness"] / 2) < 1e-6)
                cur = a
                segs = []
                for g0, g1 in gaps:
                    if g0 > cur:
                        segs.append((cur, min(g0, b)))
                    cur = max(cur, g1)
                if cur < b:
                    segs.append((cur, b))
                for u0, u1 in segs:
                    if u1 - u0 < 0.05:
                        continue
                    off = 0.006 if side in (0, 2) else -0.006
                    P.prim(PRIM_BOX, along(line[1], line[0], (u0 + u1) / 2, bh / 2, off),
                           ahalf(line[1], (u1 - u0) / 2, 0.006, bh / 2), None, ba, K["baseboard"])

    # walkways: L-shaped corridors (0.8 m wide, up to 1.95 m) from every door of a room to
    # a random hub point in it, so furniture never cuts a room's doors off from each other
    for ir, room in enumerate(rooms):
        x0, x1, y0, y1 = room
        hx = float(rng.uniform(x0 + 0.7, x1 - 0.7)) if x1 - x0 > 1.4 else (x0 + x1) / 2
        hy = float(rng.uniform(y0 + 0.7, y1 - 0.7)) if y1 - y0 > 1.4 else (y0 + y1) / 2
        for d in doors:
            if ir not in d["rooms"]:
                continue
            ax, c, u, t = d["axis"], d["c"], d["u"], d["thickness"]
            if d["outer"]:
                sgn = 1.0 if d["side"] in (0, 2) else -1.0
            else:
                sgn = -1.0 if d["rooms"][0] == ir else 1.0  # rooms[0] lies on the low side of the wall
            face = c + sgn * t / 2
            a0, a1 = sorted((face, hx if ax == 0 else hy))
            b0, b1 = sorted((u, hy if ax == 0 else hx))
            if ax == 0:  # along x from the door to the hub's x, then along y to the hub
                P.mark((a0 + a1) / 2, u, 0.0, (a1 - a0) / 2 + 0.4, 0.4, 0.0, 1.95)
                P.mark(hx, (b0 + b1) / 2, 0.0, 0.4, (b1 - b0) / 2 + 0.4, 0.0, 1.95)
            else:
                P.mark(u, (a0 + a1) / 2, 0.0, 0.4, (a1 - a0) / 2 + 0.4, 0.0, 1.95)
                P.mark((b0 + b1) / 2, hy, 0.0, (b1 - b0) / 2 + 0.4, 0.4, 0.0, 1.95)

    # ---- furniture per room
    types = []
    for ir, room in enumerate(rooms):
        area = (room[1] - room[0]) * (room[3] - room[2])
        if n_rooms == 1:
            rt = str(rng.choice(ROOM_TYPES, p=[0.3, 0.2, 0.3, 0.1, 0.1]))
        else:
            rt = str(rng.choice(ROOM_TYPES, p=[0.28, 0.26, 0.2, 0.16, 0.1]))
        types.append(rt)
        _furnish(P, rng, st, room, rt, area, H, [w for w in windows if w["room"] == ir])

    fa = np.array([_floor_albedo(rng) for _ in range(n_rooms)], dtype=np.float32)
    ca = np.array([float(rng.uniform(0.6, 0.9)) for _ in range(n_rooms)], dtype=np.float32)
    return _assemble(P, seed=seed, n_rooms=n_rooms, style=st, height=H, W=W, D=D, rooms=rooms, room_types=types,
                     floor_albedo=fa, ceiling_albedo=ca, doors=doors, windows=windows)


def _assemble(P: _Placer, *, seed, n_rooms, style, height, W, D, rooms, room_types, floor_albedo, ceiling_albedo,
              doors, windows) -> IndoorScene:
    """Primitive arrays and the ray-casting grid of a placed scene."""
    T = OUTER_WALL
    ptype = np.array(P.ptype, dtype=np.int32)
    center = np.array(P.center, dtype=np.float64).reshape(-1, 3)
    rot = np.array(P.rot, dtype=np.float64).reshape(-1, 3, 3)
    half = np.array(P.half, dtype=np.float64).reshape(-1, 3)
    prims = dict(ptype=ptype, center=center, rot=rot, half=half, albedo=np.array(P.albedo, dtype=np.float32),
                 kind=np.array(P.kind, dtype=np.uint8), obj=np.array(P.obj, dtype=np.int32),
                 fparams=np.zeros((len(ptype), N_FPARAMS), dtype=np.float32))
    bnd = prim_bounds(center, rot, half)
    gx0, gy0 = -T - GRID_CELL, -T - GRID_CELL
    gnx = int(math.ceil((W + 2 * T + 2 * GRID_CELL) / GRID_CELL))
    gny = int(math.ceil((D + 2 * T + 2 * GRID_CELL) / GRID_CELL))
    cell_start, cell_items, _ = build_grid(bnd, gx0, gy0, GRID_CELL, gnx, gny)
    cell_z = rc.cell_z_range(bnd, cell_start, cell_items)
    return IndoorScene(seed=seed, n_rooms=n_rooms, style=style, height=height, bounds=(0.0, W, 0.0, D),
                       rooms=np.asarray(rooms, dtype=np.float64).reshape(-1, 4), room_types=room_types,
                       floor_albedo=np.asarray(floor_albedo, dtype=np.float32),
                       ceiling_albedo=np.asarray(ceiling_albedo, dtype=np.float32), doors=doors, windows=windows,
                       prims=prims, gg=np.array([gx0, gy0, GRID_CELL, gnx, gny], dtype=np.float64),
                       cell_start=cell_start, cell_items=cell_items, cell_z=cell_z, counts=dict(P.counts))


def empty_room(width: float = 6.0, depth: float = 4.0, height: float = 2.6, *, wall_albedo: float = 0.7,
               floor_albedo: float = 0.5, ceiling_albedo: float = 0.8, boxes=()) -> IndoorScene:
    """A closed box room ``[0, width] x [0, depth] x [0, height]`` (m) with 20 cm walls and
    no openings, plus optional axis-aligned ``boxes`` given as ``(center (3,), half (3,),
    albedo)``: a scene of known geometry for tests and calibration (seed 0, one room)."""
    for name, v, lo, hi in (("width", width, 1.0, 100.0), ("depth", depth, 1.0, 100.0), ("height", height, 1.0, 20.0)):
        if isinstance(v, bool) or not isinstance(v, (int, float, np.integer, np.floating)) or not lo <= v <= hi:
            raise InputError(f"{name} must be a number of metres in [{lo}, {hi}], got {v!r}")
    for name, v in (("wall_albedo", wall_albedo), ("floor_albedo", floor_albedo), ("ceiling_albedo", ceiling_albedo)):
        if isinstance(v, bool) or not isinstance(v, (int, float, np.integer, np.floating)) or not 0 <= v <= 1:
            raise InputError(f"{name} must be in [0, 1], got {v!r}")
    W, D, H = float(width), float(depth), float(height)
    T = OUTER_WALL
    P = _Placer((-T, W + T, -T, D + T), H)
    for c, h in (((W / 2, -T / 2, H / 2), (W / 2 + T, T / 2, H / 2 + 0.01)),
                 ((W / 2, D + T / 2, H / 2), (W / 2 + T, T / 2, H / 2 + 0.01)),
                 ((-T / 2, D / 2, H / 2), (T / 2, D / 2, H / 2 + 0.01)),
                 ((W + T / 2, D / 2, H / 2), (T / 2, D / 2, H / 2 + 0.01))):
        P.prim(PRIM_BOX, c, h, None, wall_albedo, K["wall"])
    for k, b in enumerate(boxes):
        try:
            c, h, a = np.asarray(b[0], float).reshape(3), np.asarray(b[1], float).reshape(3), float(b[2])
        except (TypeError, ValueError, IndexError) as exc:
            raise InputError(f"boxes[{k}] must be (center (3,), half (3,), albedo): {exc}") from None
        if not (np.all(np.isfinite(c)) and np.all(h > 0) and 0 <= a <= 1):
            raise InputError(f"boxes[{k}]: need finite centre, positive half extents and albedo in [0, 1]")
        P.prim(PRIM_BOX, c, h, None, a, K["box"], obj=k)
    return _assemble(P, seed=0, n_rooms=1, style={}, height=H, W=W, D=D, rooms=[(0.0, W, 0.0, D)],
                     room_types=["empty"], floor_albedo=[floor_albedo], ceiling_albedo=[ceiling_albedo], doors=[],
                     windows=[])


def _floor_albedo(rng) -> float:
    r = rng.random()
    if r < 0.5:
        return float(rng.uniform(0.2, 0.55))  # wood
    if r < 0.8:
        return float(rng.uniform(0.4, 0.8))  # tiles / linoleum
    return float(rng.uniform(0.12, 0.45))  # carpet


def _furnish(P, rng, st, room, rt, area, H, windows):
    fill = st["fill"]
    supports: list = []
    x0, x1, y0, y1 = room
    short = min(x1 - x0, y1 - y0)

    def n(lo, hi):
        return int(rng.integers(lo, hi + 1))

    def wall(o, **kw):
        sup, pose = _place_wall(P, rng, room, o, **kw)
        if sup is not None:
            supports.extend(sup)
        return pose

    def free(o, **kw):
        sup, pose = _place_free(P, rng, room, o, **kw)
        if sup is not None:
            supports.extend(sup)
        return pose

    # radiators under some windows
    for w in windows:
        if rng.random() < 0.6:
            side = w["side"]
            wall(_radiator(rng, st, w=min(w["width"], 1.2)), z0=0.0, side=side, u=w["u"], off=0.06, tries=1)
    if rt == "living":
        wall(_sofa(rng, st))
        for _ in range(n(0, 2)):
            free(_sofa(rng, st, arm=True))
        n_sup = len(supports)
        if wall(_cabinet(rng, st, tall=False, w=rng.uniform(0.8, 1.6))) is not None and len(supports) > n_sup:
            _place_on(P, rng, room, _tv_on_stand(rng, st), supports[-1:])
        free(_table(rng, st, round_=rng.random() < 0.3,
                    height=rng.uniform(0.4, 0.5) if rng.random() < 0.6 else None))
        for _ in range(n(1, 3)):
            wall(_bookcase(rng, st) if rng.random() < 0.6 else _cabinet(rng, st))
        for _ in range(n(0, 2)):
            (wall if rng.random() < 0.6 else free)(_floor_lamp(rng, st))
    elif rt == "bedroom":
        wall(_bed(rng, st), floor_cap=0.6)
        for _ in range(n(1, 2)):
            wall(_cabinet(rng, st, tall=False, w=rng.uniform(0.4, 0.6)))
        wall(_cabinet(rng, st, tall=True, w=rng.uniform(0.8, 1.8)))
        if rng.random() < 0.5:
            wall(_cabinet(rng, st, tall=False, w=rng.uniform(0.8, 1.4)))
        if rng.random() < 0.5:
            free(_chair(rng, st))
    elif rt == "office":
        for _ in range(n(1, 3)):
            d = _table(rng, st, desk=True)
            pose = wall(d)
            if pose is not None:
                cx, cy, yaw, _s = pose
                ch = _chair(rng, st, office=rng.random() < 0.7)
                c, s = math.cos(yaw), math.sin(yaw)
                dd = d.hd + ch.hd + rng.uniform(0.02, 0.25)
                _place_free(P, rng, room, ch, center=(cx - s * dd, cy + c * dd), yaw=yaw + math.pi + rng.normal(0, 0.3),
                            floor_cap=0.6, gap=0.02)
        for _ in range(n(1, 3)):
            wall(_bookcase(rng, st) if rng.random() < 0.5 else _cabinet(rng, st))
        if rng.random() < 0.5:
            t = _table(rng, st)
            pose = free(t)
            if pose is not None:
                _chairs_around(P, rng, room, pose, t, st)
    elif rt == "kitchen":
        side = int(rng.integers(4))
        a, b = _side_range(room, side)
        L = float(min(b - a - 0.1, rng.uniform(1.2, 3.2)))
        if L > 0.6:
            pose = wall(_counter(rng, st, L), side=side)
            if pose is not None:
                cx, cy, yaw, _s = pose
                u = cx if side < 2 else cy
                wc = _wall_cabinet(rng, st, L * rng.uniform(0.6, 1.0))
                _place_wall(P, rng, room, wc, z0=rng.uniform(1.45, 1.6), side=side, u=u, off=0.0, tries=3)
        wall(_fridge(rng, st))
        t = _table(rng, st, round_=rng.random() < 0.3)
        pose = free(t)
        if pose is not None:
            _chairs_around(P, rng, room, pose, t, st)
        for _ in range(n(0, 2)):
            free(_stool(rng, st))
    else:  # storage / utility
        for _ in range(n(2, 4)):
            wall(_bookcase(rng, st) if rng.random() < 0.5 else _cabinet(rng, st, tall=True))
        for _ in range(n(2, 6)):
            free(_boxes(rng, st), floor_cap=0.5)
    # small floor objects
    for _ in range(int(round(n(2, 6) * fill))):
        r = rng.random()
        o = _plant(rng, st) if r < 0.35 else _bin(rng, st) if r < 0.6 else _boxes(rng, st) if r < 0.8 else \
            _ball(rng, st) if r < 0.88 else _stool(rng, st)
        (wall if rng.random() < 0.5 and o.kind != K["ball"] else free)(o)
    # wall items
    for _ in range(int(round(n(2, 5) * fill))):
        o = _picture(rng, st, "board" if rt == "office" and rng.random() < 0.4 else None)
        z0 = float(rng.uniform(1.0, 1.9)) - o.h / 2
        z0 = float(np.clip(z0, 0.5, H - 0.2 - o.h))
        _place_wall(P, rng, room, o, z0=z0, off=0.0, tries=15, floor_cap=None)
    # ceiling lamps
    for _ in range(n(0, 2) if area < 14 else n(1, 2)):
        o, bottom = _ceiling_lamp(rng, st, H)
        if short > 1.2:
            cx = rng.uniform(x0 + 0.5, x1 - 0.5)
            cy = rng.uniform(y0 + 0.5, y1 - 0.5)
            if P.fits(room, cx, cy, 0.0, o.hw, o.hd, bottom, H - 0.002 - 1e-6, gap=0.05):
                o.h = H - bottom - 0.002
                P.add(o, cx, cy, bottom, 0.0)
    # clutter on tables, cabinets, counters, box stacks
    for _ in range(int(round(len(supports) * rng.uniform(1.5, 4.0) * st["clutter"]))):
        _place_on(P, rng, room, _clutter(rng, st, rt), supports)
    # rugs last (walkable; only on free floor)
    if rt in ("living", "bedroom", "office") and rng.random() < 0.5:
        free(_rug(rng, st), floor_cap=None, gap=0.05)


def _tv_on_stand(rng, st):
    hw = rng.uniform(0.35, 0.6)
    hh = hw * 0.58
    o = _Obj(K["screen"], hw, 0.12, 0.08 + 2 * hh)
    a = _alb(rng, st, "plastic")
    o.box((0, 0, 0.01), (0.2, 0.1, 0.01), a)
    o.box((0, -0.02, 0.05), (0.04, 0.02, 0.04), a)
    o.box((0, -0.02, 0.08 + hh), (hw, 0.03, hh), float(rng.uniform(0.02, 0.06)) if rng.random() < 0.7 else a)
    return o


@functools.lru_cache(maxsize=8)
def cached_scene(seed: int, n_rooms: int | None = None) -> IndoorScene:
    """:func:`generate_scene` with a small in-process cache."""
    return generate_scene(seed, n_rooms)
