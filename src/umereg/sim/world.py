"""Procedural outdoor worlds: road network, terrain, buildings, vegetation, street furniture.

A world is generated from one integer seed. The seed draws a *style* (block sizes, grid
rotation, road widths, district mix, building heights and facade styles, vegetation and
parking densities, terrain relief, material reflectivities) and then the layout, so two
seeds differ both in layout and in the statistics of what is in it.

Layout:

1. a perturbed, rotated grid of junctions (some links removed, some diagonals, some
   links bent by a mid node); each link is a straight road segment 8-12 m wide with
   sidewalks; arterials are wider and carry edge lines;
2. districts (Voronoi cells of random centres) typed downtown, residential, suburban,
   industrial or park;
3. the ground: smooth terrain (a few long waves, 0-5 % slopes) plus a 0.1 m raster of
   road crown, 0.15 m curbs, sidewalks, lane markings, crosswalks and lot surfaces;
4. objects placed along both sides of every road (buildings facing the road, front
   fences / walls / hedges, street trees, lights, signs, traffic lights, furniture,
   parked cars) and then scattered inside the blocks (trees, bushes, sheds, containers),
   with a 0.5 m occupancy grid preventing overlaps.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass, field

import numpy as np

from umereg.errors import InputError
from umereg.sim import _shapes as S
from umereg.sim._raster import (
    G_CROSSWALK,
    G_CURB,
    G_GRASS,
    G_GRAVEL,
    G_LOT_ASPHALT,
    G_MARKING,
    G_PAVED,
    G_ROAD,
    G_SIDEWALK,
    N_GROUND_CODES,
    N_SEG_COLS,
    S_AX,
    S_AY,
    S_BX,
    S_BY,
    S_FLAGS,
    S_HW,
    S_LEN,
    S_RA,
    S_RB,
    S_SW,
    S_UX,
    S_UY,
    SF_CENTER_DASHED,
    SF_CENTER_SOLID,
    SF_CROSS_A,
    SF_CROSS_B,
    SF_EDGE_LINES,
    rasterize_ground,
)
from umereg.sim.raycast import build_grid, cast_rays, ground_height_many, local_slope_bound, prim_bounds

GENERATOR_VERSION = "1.0"

DISTRICTS = ("downtown", "residential", "suburban", "industrial", "park")
D_DOWNTOWN, D_RESIDENTIAL, D_SUBURBAN, D_INDUSTRIAL, D_PARK = range(5)

HALF_SIZE = 200.0  # the world spans [-200, 200] m in x and y
RASTER_RES = 0.1
BASE_RES = 2.0
OCC_RES = 0.5
GRID_CELL = 2.0
LIP_CELL = 1.0


@dataclass(eq=False, repr=False)
class World:
    """A generated world: ground rasters, primitives, their grid and the road graph."""

    seed: int
    style: dict
    bounds: tuple[float, float, float, float]
    # ground
    base: np.ndarray
    raise_mm: np.ndarray
    lip: np.ndarray
    code: np.ndarray
    gp: np.ndarray
    ground_refl: np.ndarray
    ground_cls: np.ndarray
    # primitives and their grid
    prims: dict[str, np.ndarray]
    gg: np.ndarray
    cell_start: np.ndarray
    cell_items: np.ndarray
    cell_zmax: np.ndarray
    cell_gmin: np.ndarray
    # road graph
    nodes: np.ndarray
    edges: np.ndarray
    edge_hw: np.ndarray
    edge_sw: np.ndarray
    node_radius: np.ndarray
    node_hw: np.ndarray
    # districts
    district_centers: np.ndarray
    district_types: np.ndarray
    counts: dict = field(default_factory=dict)

    # ------------------------------------------------------------------ queries
    @property
    def n_prims(self) -> int:
        return int(len(self.prims["ptype"]))

    def ground_height(self, xy: np.ndarray) -> np.ndarray:
        """Ground height (m) at points ``xy`` (n, 2)."""
        xy = np.ascontiguousarray(np.asarray(xy, dtype=np.float64).reshape(-1, 2))
        return ground_height_many(xy, self.base, self.raise_mm, self.gp)

    def ground_code(self, xy: np.ndarray) -> np.ndarray:
        """Ground material code (see ``umereg.sim._raster``) at points ``xy`` (n, 2)."""
        xy = np.asarray(xy, dtype=np.float64).reshape(-1, 2)
        ix = np.clip(np.rint((xy[:, 0] - self.gp[3]) / self.gp[5]).astype(np.int64), 0, self.code.shape[1] - 1)
        iy = np.clip(np.rint((xy[:, 1] - self.gp[4]) / self.gp[5]).astype(np.int64), 0, self.code.shape[0] - 1)
        return self.code[iy, ix]

    def district_at(self, xy: np.ndarray) -> np.ndarray:
        """District type index (see ``DISTRICTS``) at points ``xy`` (n, 2)."""
        xy = np.asarray(xy, dtype=np.float64).reshape(-1, 2)
        d2 = ((xy[:, None, :] - self.district_centers[None, :, :]) ** 2).sum(-1)
        return self.district_types[np.argmin(d2, axis=1)]

    def cast(self, origins: np.ndarray, dirs: np.ndarray, max_range: float, salt: int = 0):
        """Cast rays; see :func:`umereg.sim.raycast.cast_rays`."""
        p = self.prims
        return cast_rays(
            np.ascontiguousarray(origins, dtype=np.float64), np.ascontiguousarray(dirs, dtype=np.float64),
            float(max_range), int(salt), self.base, self.raise_mm, self.lip, self.code, self.gp, self.ground_refl,
            self.ground_cls, p["ptype"], p["center"], p["rot"], p["half"], p["refl"], p["cls"], p["poros"], p["pen"],
            p["fparams"], self.gg, self.cell_start, self.cell_items, self.cell_zmax, self.cell_gmin,
        )

    def __repr__(self) -> str:
        return f"<World seed={self.seed}: {len(self.edges)} road segments, {self.n_prims} primitives>"

    def summary(self) -> str:
        s = self.style
        kinds = ", ".join(f"{DISTRICTS[k]}" for k in sorted(set(self.district_types.tolist())))
        objs = ", ".join(f"{k} {v}" for k, v in sorted(self.counts.items()))
        return (f"world {self.seed}: {len(self.nodes)} junctions, {len(self.edges)} road segments, blocks "
                f"{s['block_x']:.0f}x{s['block_y']:.0f} m; districts: {kinds}; {self.n_prims} primitives ({objs})")


# ====================================================================== style


def _draw_style(rng: np.random.Generator) -> dict:
    w = rng.dirichlet([1.6, 1.3, 1.0, 0.7, 0.5])
    return dict(
        block_x=float(rng.uniform(60, 115)),
        block_y=float(rng.uniform(60, 115)),
        grid_rot=float(rng.uniform(0, math.pi / 2)),
        node_jitter=float(rng.uniform(0.02, 0.1)),
        p_remove=float(rng.uniform(0.0, 0.2)),
        p_diag=float(rng.uniform(0.0, 0.15)),
        p_bend=float(rng.uniform(0.0, 0.35)),
        arterial_every=int(rng.integers(2, 5)),
        hw_local=(float(rng.uniform(3.9, 4.4)), float(rng.uniform(4.5, 5.1))),
        hw_arterial=float(rng.uniform(5.3, 6.0)),
        crown=float(rng.uniform(0.01, 0.025)),
        curb_h=float(rng.uniform(0.12, 0.17)),
        crosswalk_prob=float(rng.uniform(0.2, 0.9)),
        district_weights=w.tolist(),
        n_districts=int(rng.integers(4, 10)),
        terrain_slope=float(rng.uniform(0.0, 0.045)),
        floor_h=float(rng.uniform(2.8, 3.8)),
        floors_downtown=(int(rng.integers(3, 6)), int(rng.integers(6, 13))),
        floors_residential=(int(rng.integers(2, 4)), int(rng.integers(4, 7))),
        win_spacing=float(rng.uniform(2.3, 4.2)),
        win_fill=float(rng.uniform(0.35, 0.7)),
        win_hfrac=float(rng.uniform(0.4, 0.65)),
        win_depth=float(rng.uniform(0.08, 0.35)),
        facade_refl=float(rng.uniform(0.2, 0.55)),
        shop_prob=float(rng.uniform(0.2, 0.8)),
        setback_prob=float(rng.uniform(0.0, 0.6)),
        lshape_prob=float(rng.uniform(0.1, 0.5)),
        cornice_prob=float(rng.uniform(0.2, 0.9)),
        pilaster_prob=float(rng.uniform(0.0, 0.7)),
        band_prob=float(rng.uniform(0.0, 0.7)),
        balcony_prob=float(rng.uniform(0.1, 0.8)),
        attached_prob=float(rng.uniform(0.3, 0.9)),
        front_barrier_prob=float(rng.uniform(0.3, 0.9)),
        wall_h=(float(rng.uniform(0.6, 1.2)), float(rng.uniform(1.4, 2.4))),
        street_tree_prob=float(rng.uniform(0.3, 0.95)),
        tree_spacing=float(rng.uniform(6.0, 16.0)),
        tree_scale=float(rng.uniform(0.75, 1.3)),
        conifer_frac=float(rng.uniform(0.0, 0.6)),
        crown_porosity=float(rng.uniform(0.2, 0.45)),
        veg_refl=float(rng.uniform(0.35, 0.55)),
        park_tree_density=float(rng.uniform(1 / 250, 1 / 80)),
        yard_density=float(rng.uniform(1 / 900, 1 / 250)),
        light_spacing=float(rng.uniform(22, 40)),
        light_h=float(rng.uniform(6.0, 9.5)),
        car_density=float(rng.uniform(0.4, 0.95)),
        parking_lots_per_ha=float(rng.uniform(0.15, 0.8)),
        car_mix=rng.dirichlet([3, 2, 2, 1, 0.7, 0.3]).tolist(),
        furniture_rate=float(rng.uniform(0.02, 0.1)),
        asphalt_refl=float(rng.uniform(0.08, 0.2)),
        sidewalk_refl=float(rng.uniform(0.22, 0.4)),
        grass_refl=float(rng.uniform(0.35, 0.55)),
    )


# ====================================================================== roads


def _road_graph(rng, st):
    sx, sy = st["block_x"], st["block_y"]
    c, s = math.cos(st["grid_rot"]), math.sin(st["grid_rot"])
    lim = HALF_SIZE - 14.0
    n = int(math.ceil(HALF_SIZE * 1.5 / min(sx, sy))) + 1
    off = rng.uniform(0, 1, 2) * np.array([sx, sy])
    jit = st["node_jitter"] * min(sx, sy)
    idx: dict[tuple[int, int], int] = {}
    pts = []
    for i in range(-n, n + 1):
        for j in range(-n, n + 1):
            gx, gy = i * sx + off[0] - sx / 2, j * sy + off[1] - sy / 2
            p = np.array([c * gx - s * gy, s * gx + c * gy]) + rng.normal(0, jit, 2)
            if abs(p[0]) < lim and abs(p[1]) < lim:
                idx[(i, j)] = len(pts)
                pts.append(p)
    art_i = {i for i in range(-n, n + 1) if i % st["arterial_every"] == 0}
    edges: list[tuple[int, int, bool]] = []
    for (i, j), a in idx.items():
        if (i + 1, j) in idx:
            edges.append((a, idx[(i + 1, j)], j in art_i))
        if (i, j + 1) in idx:
            edges.append((a, idx[(i, j + 1)], i in art_i))
    # diagonals
    for (i, j), a in idx.items():
        if rng.random() < st["p_diag"] and all(k in idx for k in ((i + 1, j), (i, j + 1), (i + 1, j + 1))):
            if rng.random() < 0.5:
                edges.append((a, idx[(i + 1, j + 1)], False))
            else:
                edges.append((idx[(i + 1, j)], idx[(i, j + 1)], False))
    # random removals that keep the network connected (arterials are never removed)
    order = rng.permutation(len(edges))
    alive = np.ones(len(edges), bool)
    for k in order:
        if rng.random() >= st["p_remove"] or edges[k][2]:
            continue
        alive[k] = False
        if not _connected(len(pts), [e for e, a in zip(edges, alive) if a]):
            alive[k] = True
    edges = [e for e, a in zip(edges, alive) if a]
    nodes = np.array(pts)
    # keep the largest component
    comp = _components(len(nodes), edges)
    big = np.bincount(comp).argmax()
    keep = np.flatnonzero(comp == big)
    remap = -np.ones(len(nodes), int)
    remap[keep] = np.arange(len(keep))
    nodes = nodes[keep]
    edges = [(remap[a], remap[b], art) for a, b, art in edges if comp[a] == big]
    # bends: split some long links with a displaced middle node
    out = []
    nodes = list(nodes)
    for a, b, art in edges:
        pa, pb = nodes[a], nodes[b]
        L = float(np.linalg.norm(pb - pa))
        if L > 50 and rng.random() < st["p_bend"]:
            u = (pb - pa) / L
            m = 0.5 * (pa + pb) + np.array([-u[1], u[0]]) * rng.uniform(0.05, 0.12) * L * rng.choice([-1, 1])
            if abs(m[0]) < lim and abs(m[1]) < lim:
                nodes.append(m)
                k = len(nodes) - 1
                out += [(a, k, art), (k, b, art)]
                continue
        out.append((a, b, art))
    nodes = np.array(nodes)
    E = np.array([(a, b) for a, b, _ in out], dtype=np.int64)
    art = np.array([x for _, _, x in out], dtype=bool)
    return nodes, E, art


def _value_noise(rng, n, cells):
    """Smooth noise in [0, 1) on an n x n raster (bilinear value noise, ``cells`` lattice cells)."""
    lat = rng.random((cells + 2, cells + 2))
    f = np.linspace(0, cells, n, endpoint=False) + 0.5
    i = f.astype(int)
    t = f - i
    t = t * t * (3 - 2 * t)
    a = lat[np.ix_(i, i)] * (1 - t)[None, :] + lat[np.ix_(i, i + 1)] * t[None, :]
    b = lat[np.ix_(i + 1, i)] * (1 - t)[None, :] + lat[np.ix_(i + 1, i + 1)] * t[None, :]
    v = a * (1 - t)[:, None] + b * t[:, None]
    r = np.argsort(np.argsort(v.ravel())).reshape(v.shape)  # equalise to uniform ranks
    return r / v.size


def _components(n, edges):
    parent = list(range(n))

    def find(x):
        while parent[x] != x:
            parent[x] = parent[parent[x]]
            x = parent[x]
        return x

    for a, b, *_ in edges:
        ra, rb = find(a), find(b)
        if ra != rb:
            parent[ra] = rb
    return np.array([find(i) for i in range(n)])


def _connected(n, edges):
    comp = _components(n, edges)
    used = {a for a, b, *_ in edges} | {b for a, b, *_ in edges}
    return len({comp[i] for i in used}) <= 1


# ====================================================================== placement helpers


class _Occupancy:
    """0.5 m grids: which cells are free lot (not road / sidewalk) and which hold objects."""

    def __init__(self, code: np.ndarray, district_at):
        f = int(round(OCC_RES / RASTER_RES))
        ny, nx = (code.shape[0] - 1) // f, (code.shape[1] - 1) // f
        c = code[: ny * f, : nx * f].reshape(ny, f, nx, f)
        street = np.isin(c, [G_ROAD, G_MARKING, G_CROSSWALK, G_CURB, G_SIDEWALK]).any(axis=(1, 3))
        self.lot = ~street
        self.obj = np.zeros_like(self.lot)
        self.x0 = -HALF_SIZE
        self.n = self.lot.shape
        g = self.x0 + (np.arange(self.n[1]) + 0.5) * OCC_RES
        X, Y = np.meshgrid(g, g)
        self.district = district_at(np.stack([X.ravel(), Y.ravel()], 1)).reshape(self.n)

    def _cells(self, cx, cy, yaw, hl, hw, margin):
        r = math.hypot(hl, hw) + margin
        i0 = max(int((cx - r - self.x0) / OCC_RES), 0)
        i1 = min(int((cx + r - self.x0) / OCC_RES) + 1, self.n[1])
        j0 = max(int((cy - r - self.x0) / OCC_RES), 0)
        j1 = min(int((cy + r - self.x0) / OCC_RES) + 1, self.n[0])
        if i1 <= i0 or j1 <= j0:
            return None
        xs = self.x0 + (np.arange(i0, i1) + 0.5) * OCC_RES - cx
        ys = self.x0 + (np.arange(j0, j1) + 0.5) * OCC_RES - cy
        X, Y = np.meshgrid(xs, ys)
        c, s = math.cos(yaw), math.sin(yaw)
        u = c * X + s * Y
        v = -s * X + c * Y
        m = (np.abs(u) <= hl + margin) & (np.abs(v) <= hw + margin)
        return (slice(j0, j1), slice(i0, i1)), m

    def fits(self, cx, cy, yaw, hl, hw, *, need_lot=True, margin=0.0) -> bool:
        """Free of objects within ``margin``; with ``need_lot`` also entirely off the street
        (tested on the footprint shrunk by one cell, so it may touch the sidewalk edge)."""
        if abs(cx) > HALF_SIZE - hl or abs(cy) > HALF_SIZE - hl:
            return False
        r = self._cells(cx, cy, yaw, hl, hw, margin)
        if r is None:
            return False
        sl, m = r
        if m.any() and self.obj[sl][m].any():
            return False
        if need_lot:
            r = self._cells(cx, cy, yaw, max(hl - OCC_RES, 0.1), max(hw - OCC_RES, 0.1), 0.0)
            if r is None:
                return False
            sl, m = r
            if m.any() and not self.lot[sl][m].all():
                return False
        return True

    def mark(self, cx, cy, yaw, hl, hw, margin=0.0) -> None:
        r = self._cells(cx, cy, yaw, hl, hw, margin)
        if r is not None:
            sl, m = r
            self.obj[sl] |= m

    def free_cells(self):
        """Centres (n, 2) of the free lot cells and their district types (n,)."""
        j, i = np.nonzero(self.lot & ~self.obj)
        return np.stack([self.x0 + (i + 0.5) * OCC_RES, self.x0 + (j + 0.5) * OCC_RES], axis=1), self.district[j, i]


# ====================================================================== generation


@functools.lru_cache(maxsize=2)
def cached_world(seed: int) -> World:
    """``generate_world(seed)``, kept for the two most recent seeds (treat it as read-only)."""
    return generate_world(int(seed))


def generate_world(seed: int, *, half_size: float = HALF_SIZE) -> World:
    """Generate the world of ``seed`` (deterministic). ``half_size`` is fixed at 200 m."""
    if not isinstance(seed, (int, np.integer)) or isinstance(seed, bool) or seed < 0:
        raise InputError(f"world seed must be a non-negative integer, got {seed!r}")
    if half_size != HALF_SIZE:
        raise InputError(f"only half_size={HALF_SIZE:g} m is supported")
    seed = int(seed)
    rng = np.random.default_rng([seed, 0x5EED])
    st = _draw_style(rng)

    # ---- roads
    nodes, edges, art = _road_graph(rng, st)
    E = len(edges)
    hw = np.where(art, st["hw_arterial"], rng.uniform(*st["hw_local"], size=E))
    deg = np.bincount(edges.ravel(), minlength=len(nodes))
    node_radius = np.zeros(len(nodes))
    node_hw = np.zeros(len(nodes))  # widest road at each junction (half width)
    for v in range(len(nodes)):
        inc = np.flatnonzero((edges[:, 0] == v) | (edges[:, 1] == v))
        if deg[v] < 2:
            continue
        dirs = []
        for e in inc:
            o = edges[e, 1] if edges[e, 0] == v else edges[e, 0]
            d = nodes[o] - nodes[v]
            dirs.append(d / np.linalg.norm(d))
        dirs = np.array(dirs)
        node_hw[v] = hw[inc].max()
        ang = np.arccos(np.clip(dirs @ dirs.T, -1, 1))[np.triu_indices(len(dirs), 1)].min()
        # the junction area grows as the roads meet at a sharper angle
        grow = min(1.0 / math.tan(max(ang, 0.3) / 2), 4.0)
        if deg[v] >= 3:
            node_radius[v] = hw[inc].max() * max(grow, 1.0) + 2.5
        elif ang < math.pi * 0.86:  # a real bend of a single road
            node_radius[v] = hw[inc].max() * max(grow, 1.0) + 2.0

    # ---- districts
    K = st["n_districts"]
    dcent = rng.uniform(-HALF_SIZE, HALF_SIZE, (K, 2))
    dtypes = rng.choice(5, size=K, p=np.asarray(st["district_weights"]))
    dtypes[int(np.argmin(np.linalg.norm(dcent, axis=1)))] = rng.choice([D_DOWNTOWN, D_RESIDENTIAL])  # built-up centre

    def district_at(xy):
        xy = np.asarray(xy, float).reshape(-1, 2)
        return dtypes[np.argmin(((xy[:, None] - dcent[None]) ** 2).sum(-1), axis=1)]

    mids = 0.5 * (nodes[edges[:, 0]] + nodes[edges[:, 1]])
    edist = district_at(mids)
    sw = np.empty(E)
    for k in range(E):
        lo, hi = {D_DOWNTOWN: (3.0, 4.5), D_RESIDENTIAL: (2.2, 3.2), D_SUBURBAN: (1.5, 2.5), D_INDUSTRIAL: (1.5, 2.5),
                  D_PARK: (2.0, 3.0)}[int(edist[k])]
        sw[k] = rng.uniform(lo, hi)

    segs = np.zeros((E, N_SEG_COLS))
    pa, pb = nodes[edges[:, 0]], nodes[edges[:, 1]]
    L = np.linalg.norm(pb - pa, axis=1)
    segs[:, S_AX], segs[:, S_AY] = pa[:, 0], pa[:, 1]
    segs[:, S_BX], segs[:, S_BY] = pb[:, 0], pb[:, 1]
    segs[:, S_UX], segs[:, S_UY] = (pb - pa).T / L
    segs[:, S_LEN], segs[:, S_HW], segs[:, S_SW] = L, hw, sw
    segs[:, S_RA], segs[:, S_RB] = node_radius[edges[:, 0]], node_radius[edges[:, 1]]
    for k in range(E):
        fl = SF_CENTER_SOLID if (art[k] and rng.random() < 0.5) else SF_CENTER_DASHED
        if art[k]:
            fl |= SF_EDGE_LINES
        if segs[k, S_RA] > 0 and rng.random() < st["crosswalk_prob"]:
            fl |= SF_CROSS_A
        if segs[k, S_RB] > 0 and rng.random() < st["crosswalk_prob"]:
            fl |= SF_CROSS_B
        if rng.random() < 0.1:
            fl &= ~(SF_CENTER_DASHED | SF_CENTER_SOLID)  # unmarked street
        segs[k, S_FLAGS] = fl

    # ---- terrain (smooth waves)
    nb_ = int(round(2 * HALF_SIZE / BASE_RES)) + 1
    g = -HALF_SIZE + np.arange(nb_) * BASE_RES
    X, Y = np.meshgrid(g, g)
    base = np.zeros_like(X)
    for _ in range(5):
        lam = rng.uniform(150, 600)
        ang = rng.uniform(0, 2 * math.pi)
        slope = st["terrain_slope"] * rng.uniform(0.3, 1.0) / math.sqrt(2.5)
        A = slope * lam / (2 * math.pi)
        base += A * np.cos(2 * math.pi * (X * math.cos(ang) + Y * math.sin(ang)) / lam + rng.uniform(0, 2 * math.pi))
    base -= base[nb_ // 2, nb_ // 2]
    base = base.astype(np.float32)
    gx = np.abs(np.diff(base, axis=1)).max() / BASE_RES
    gy = np.abs(np.diff(base, axis=0)).max() / BASE_RES
    lip = 1.05 * math.hypot(gx, gy) + 1e-3

    # ---- lot surfaces (2 m raster of codes)
    nl = int(2 * HALF_SIZE / 2.0)
    lg = -HALF_SIZE + (np.arange(nl) + 0.5) * 2.0
    LX, LY = np.meshgrid(lg, lg)
    ld = district_at(np.stack([LX.ravel(), LY.ravel()], 1)).reshape(nl, nl)
    noise = _value_noise(rng, nl, 12)
    lot = np.full((nl, nl), G_GRASS, np.uint8)
    lot[(ld == D_DOWNTOWN) & (noise < 0.75)] = G_PAVED
    lot[(ld == D_RESIDENTIAL) & (noise < 0.3)] = G_PAVED
    lot[(ld == D_INDUSTRIAL)] = G_GRAVEL
    lot[(ld == D_INDUSTRIAL) & (noise < 0.45)] = G_LOT_ASPHALT
    lot[(ld == D_SUBURBAN) & (noise < 0.1)] = G_GRAVEL

    # ---- ground raster
    seg_b = np.zeros((E, 6))
    ext = hw + sw + 1.0
    seg_b[:, 0] = np.minimum(pa[:, 0], pb[:, 0]) - ext
    seg_b[:, 1] = np.maximum(pa[:, 0], pb[:, 0]) + ext
    seg_b[:, 2] = np.minimum(pa[:, 1], pb[:, 1]) - ext
    seg_b[:, 3] = np.maximum(pa[:, 1], pb[:, 1]) + ext
    scs = 8.0
    snx = int(2 * HALF_SIZE / scs)
    s_start, s_items, _ = build_grid(seg_b, -HALF_SIZE, -HALF_SIZE, scs, snx, snx)
    nr = int(round(2 * HALF_SIZE / RASTER_RES)) + 1
    prm = np.array([st["crown"], st["curb_h"], 0.01, 25.0, float(seed % 1000003)])
    raise_mm, code = rasterize_ground(segs, s_start, s_items, np.array([-HALF_SIZE, -HALF_SIZE, scs, snx, snx]),
                                      -HALF_SIZE, -HALF_SIZE, RASTER_RES, nr, nr, lot,
                                      np.array([-HALF_SIZE, -HALF_SIZE, 2.0]), prm)
    rmax = float(raise_mm.max()) * 0.001
    gp = np.array([-HALF_SIZE, -HALF_SIZE, BASE_RES, -HALF_SIZE, -HALF_SIZE, RASTER_RES, lip, rmax,
                   -HALF_SIZE, HALF_SIZE, -HALF_SIZE, HALF_SIZE, LIP_CELL])
    lip_raster = local_slope_bound(raise_mm, RASTER_RES, LIP_CELL)
    ground_refl = np.zeros(N_GROUND_CODES, np.float32)
    ground_cls = np.zeros(N_GROUND_CODES, np.uint8)
    for k, (rf, cl) in {
        G_ROAD: (st["asphalt_refl"], S.C_ROAD), G_MARKING: (0.7, S.C_MARKING),
        G_SIDEWALK: (st["sidewalk_refl"], S.C_SIDEWALK),
        G_CURB: (st["sidewalk_refl"] + 0.05, S.C_SIDEWALK), G_GRASS: (st["grass_refl"], S.C_TERRAIN),
        G_GRAVEL: (0.27, S.C_TERRAIN), G_LOT_ASPHALT: (st["asphalt_refl"] + 0.03, S.C_ROAD),
        G_CROSSWALK: (0.75, S.C_MARKING),
        G_PAVED: (st["sidewalk_refl"] * 0.9, S.C_SIDEWALK),
    }.items():
        ground_refl[k] = rf
        ground_cls[k] = cl

    def gh(xy):
        xy = np.ascontiguousarray(np.asarray(xy, np.float64).reshape(-1, 2))
        return ground_height_many(xy, base, raise_mm, gp)

    # ---- objects
    b = S.PrimBuilder()
    occ = _Occupancy(code, district_at)
    _place_roadside(b, rng, st, occ, nodes, edges, art, hw, sw, node_radius, district_at, gh)
    _place_parking_lots(b, rng, st, occ, district_at, gh, code)
    _place_interior(b, rng, st, occ, district_at, gh)
    prims = b.arrays()

    bounds = prim_bounds(prims["center"], prims["rot"], prims["half"])
    gnx = int(round(2 * HALF_SIZE / GRID_CELL))
    cell_start, cell_items, cell_zmax = build_grid(bounds, -HALF_SIZE, -HALF_SIZE, GRID_CELL, gnx, gnx)
    ztop = float(max(bounds[:, 5].max(), base.max() + rmax)) + 0.5
    gg = np.array([-HALF_SIZE, -HALF_SIZE, GRID_CELL, gnx, gnx, ztop])
    # lowest ground in each grid cell (the bilinear base is >= its lowest corner; raise >= 0)
    assert GRID_CELL == BASE_RES
    cell_gmin = np.minimum.reduce([base[:-1, :-1], base[1:, :-1], base[:-1, 1:], base[1:, 1:]]).astype(np.float64)
    cell_gmin = (cell_gmin - 1e-3).ravel()
    counts = dict(b.counts)
    counts["primitives"] = len(b)
    return World(
        seed=seed, style=st, bounds=(-HALF_SIZE, HALF_SIZE, -HALF_SIZE, HALF_SIZE), base=base, raise_mm=raise_mm,
        lip=lip_raster, code=code, gp=gp, ground_refl=ground_refl, ground_cls=ground_cls, prims=prims, gg=gg,
        cell_start=cell_start, cell_items=cell_items, cell_zmax=cell_zmax, cell_gmin=cell_gmin, nodes=nodes,
        edges=edges, edge_hw=hw,
        edge_sw=sw, node_radius=node_radius, node_hw=node_hw, district_centers=dcent, district_types=dtypes, counts=counts,
    )


def _place_roadside(b, rng, st, occ, nodes, edges, art, hw, sw, node_radius, district_at, gh):
    floors_rng = {D_DOWNTOWN: st["floors_downtown"], D_RESIDENTIAL: st["floors_residential"]}
    car_kinds = np.array(S.CAR_KINDS)
    car_mix = np.asarray(st["car_mix"])
    for e in range(len(edges)):
        a, c = edges[e]
        pa, pc = nodes[a], nodes[c]
        Lr = float(np.linalg.norm(pc - pa))
        u = (pc - pa) / Lr
        nl = np.array([-u[1], u[0]])
        yaw_u = math.atan2(u[1], u[0])
        ra, rc = node_radius[a], node_radius[c]
        prop = hw[e] + sw[e]  # property line offset from the centreline
        for side in (1.0, -1.0):
            n = side * nl
            dist = int(district_at(0.5 * (pa + pc) + n * 25.0)[0])
            # facing: building local -y must face the road -> local +y = n
            b_yaw = math.atan2(n[1], n[0]) - math.pi / 2

            # ---------- buildings and front barriers
            s = -8.0
            while s < Lr + 8.0 and dist != D_PARK:
                if dist == D_DOWNTOWN:
                    w, d = rng.uniform(10, 34), rng.uniform(12, 24)
                    setback = rng.uniform(0.0, 1.0)
                    gap = 0.0 if rng.random() < st["attached_prob"] else rng.uniform(1.5, 8.0)
                    kind = "downtown"
                elif dist == D_RESIDENTIAL:
                    w, d = rng.uniform(13, 30), rng.uniform(10, 16)
                    setback = rng.uniform(2.0, 7.0)
                    gap = rng.uniform(3.0, 12.0)
                    kind = "residential"
                elif dist == D_SUBURBAN:
                    w, d = rng.uniform(8, 13), rng.uniform(8, 12)
                    setback = rng.uniform(4.0, 10.0)
                    gap = rng.uniform(4.0, 14.0)
                    kind = "house"
                else:
                    w, d = rng.uniform(18, 60), rng.uniform(14, 40)
                    setback = rng.uniform(4.0, 15.0)
                    gap = rng.uniform(6.0, 25.0)
                    kind = "industrial"
                off = prop + setback + d / 2
                cxy = pa + u * (s + w / 2) + n * off
                if occ.fits(cxy[0], cxy[1], b_yaw, w / 2, d / 2, margin=0.3):
                    corners = cxy + np.array([[sx * w / 2, sy * d / 2] for sx in (-1, 1) for sy in (-1, 1)]) @ np.array(
                        [[math.cos(b_yaw), math.sin(b_yaw)], [-math.sin(b_yaw), math.cos(b_yaw)]])
                    z = float(gh(np.vstack([corners, cxy[None]])).min())
                    if kind == "house":
                        floors, fh = int(rng.integers(1, 3)), rng.uniform(2.7, 3.1)
                    elif kind == "industrial":
                        floors, fh = 1, rng.uniform(5.0, 12.0)
                    else:
                        lo, hi = floors_rng[dist]
                        floors, fh = int(rng.integers(lo, hi + 1)), st["floor_h"] * rng.uniform(0.95, 1.05)
                    S.building(b, rng, st, kind, cxy[0], cxy[1], z, b_yaw, w, d, floors, fh)
                    occ.mark(cxy[0], cxy[1], b_yaw, w / 2, d / 2)
                    if setback > 1.5 and rng.random() < st["front_barrier_prob"]:
                        _front_barrier(b, rng, st, occ, pa, u, n, prop, s, s + w + gap - 0.8, kind, gh, b_yaw)
                    if gap > 2.5 and kind != "downtown" and rng.random() < st["front_barrier_prob"]:
                        # side fence / wall between this lot and the next, perpendicular to the road
                        Ls = setback + d
                        sp_ = pa + u * (s + w + gap / 2) + n * (prop + 0.6 + Ls / 2)
                        p_yaw = math.atan2(n[1], n[0])
                        if occ.fits(sp_[0], sp_[1], p_yaw, Ls / 2, 0.6, need_lot=True):
                            zz = float(gh(sp_)[0])
                            if kind == "industrial" or rng.random() < 0.5:
                                S.fence(b, rng, sp_[0], sp_[1], zz, p_yaw, Ls, rng.uniform(1.2, 2.0))
                            else:
                                S.wall(b, rng, sp_[0], sp_[1], zz, p_yaw, Ls, rng.uniform(*st["wall_h"]))
                            occ.mark(sp_[0], sp_[1], p_yaw, Ls / 2, 0.3)
                    if kind in ("house", "residential") and setback > 3 and rng.random() < 0.6:
                        p = pa + u * (s + rng.uniform(0, w)) + n * (prop + rng.uniform(1.5, setback - 1.0))
                        if occ.fits(p[0], p[1], 0.0, 0.8, 0.8):
                            if rng.random() < 0.5:
                                S.tree(b, rng, st, p[0], p[1], float(gh(p)[0]), scale=0.8)
                            else:
                                S.bush(b, rng, st, p[0], p[1], float(gh(p)[0]))
                            occ.mark(p[0], p[1], 0.0, 0.8, 0.8)
                    s += w + gap
                else:
                    s += 2.0

            # ---------- low walls along parks
            if dist == D_PARK and rng.random() < 0.35:
                s0, s1 = ra + 1.0, Lr - rc - 1.0
                if s1 - s0 > 6:
                    c = pa + u * (0.5 * (s0 + s1)) + n * (prop + 0.6)
                    if occ.fits(c[0], c[1], yaw_u, (s1 - s0) / 2, 0.6, need_lot=True):
                        S.wall(b, rng, c[0], c[1], float(gh(c)[0]), yaw_u, s1 - s0, rng.uniform(0.4, 1.0))
                        occ.mark(c[0], c[1], yaw_u, (s1 - s0) / 2, 0.3)

            # ---------- street trees on the sidewalk (or just behind it when it is narrow)
            if dist != D_INDUSTRIAL and rng.random() < st["street_tree_prob"] * (1.3 if dist == D_PARK else 1.0):
                spacing = st["tree_spacing"] * rng.uniform(0.8, 1.2)
                lat = hw[e] + sw[e] * 0.55 if sw[e] >= 2.2 else prop + 1.2
                s = ra + rng.uniform(2, spacing)
                while s < Lr - rc - 2:
                    p = pa + u * (s + rng.normal(0, 0.3)) + n * lat
                    if occ.fits(p[0], p[1], 0.0, 0.5, 0.5, need_lot=False):
                        S.tree(b, rng, st, p[0], p[1], float(gh(p)[0]), street=True)
                        occ.mark(p[0], p[1], 0.0, 0.5, 0.5)
                    s += spacing * rng.uniform(0.85, 1.15)

            # ---------- street lights (arm over the road) / utility poles
            lat = hw[e] + 0.45
            s = ra + rng.uniform(1, st["light_spacing"])
            while s < Lr - rc - 1:
                p = pa + u * s + n * lat
                if occ.fits(p[0], p[1], 0.0, 0.25, 0.25, need_lot=False):
                    if dist == D_SUBURBAN and rng.random() < 0.6:
                        S.utility_pole(b, rng, p[0], p[1], float(gh(p)[0]), yaw_u)
                    else:
                        S.street_light(b, rng, p[0], p[1], float(gh(p)[0]), math.atan2(-n[1], -n[0]), st)
                    occ.mark(p[0], p[1], 0.0, 0.25, 0.25)
                s += st["light_spacing"] * rng.uniform(0.9, 1.1) * (2.0 if side < 0 and rng.random() < 0.5 else 1.0)

            # ---------- signs / traffic lights near the junction ahead of the traffic on this side
            # traffic on side -1 (right of u) drives a -> c; on side +1 it drives c -> a
            end_r, end_node_s, facing = (rc, Lr - rc - 1.0, yaw_u + math.pi) if side < 0 else (ra, ra + 1.0, yaw_u)
            if end_r > 0:
                p = pa + u * end_node_s + n * (hw[e] + 0.6)
                if occ.fits(p[0], p[1], 0.0, 0.3, 0.3, need_lot=False):
                    if art[e] and rng.random() < 0.6:
                        S.traffic_light(b, rng, p[0], p[1], float(gh(p)[0]), facing)
                    elif rng.random() < 0.7:
                        S.sign(b, rng, p[0], p[1], float(gh(p)[0]), facing)
                    occ.mark(p[0], p[1], 0.0, 0.3, 0.3)
            for _ in range(rng.poisson(0.4 * Lr / 30.0)):
                ss = rng.uniform(ra + 2, max(Lr - rc - 2, ra + 2.5))
                p = pa + u * ss + n * (hw[e] + rng.uniform(0.4, 0.7))
                if occ.fits(p[0], p[1], 0.0, 0.3, 0.3, need_lot=False):
                    S.sign(b, rng, p[0], p[1], float(gh(p)[0]), facing)
                    occ.mark(p[0], p[1], 0.0, 0.3, 0.3)

            # ---------- furniture on the sidewalk
            n_f = rng.poisson(st["furniture_rate"] * Lr * (2.0 if dist == D_DOWNTOWN else 1.0))
            for _ in range(n_f):
                ss = rng.uniform(ra + 1, max(Lr - rc - 1, ra + 1.5))
                lat = hw[e] + (rng.uniform(0.4, 0.7) if rng.random() < 0.5 else max(sw[e] - 0.5, 0.5))
                p = pa + u * ss + n * lat
                if occ.fits(p[0], p[1], yaw_u, 0.6, 0.4, need_lot=False):
                    S.small_object(b, rng, p[0], p[1], float(gh(p)[0]), yaw_u)
                    occ.mark(p[0], p[1], yaw_u, 0.6, 0.4)

            # ---------- parked cars along the curb (room for a driving lane beside them)
            dens = st["car_density"] * {D_DOWNTOWN: 1.0, D_RESIDENTIAL: 0.9, D_SUBURBAN: 0.5, D_INDUSTRIAL: 0.4,
                                        D_PARK: 0.3}[dist]
            if hw[e] >= 4.9 and rng.random() < 0.85:
                car_yaw = yaw_u if side < 0 else yaw_u + math.pi
                s = ra + 3.0 + rng.uniform(0, 6)
                while s < Lr - rc - 4.0:
                    kind = str(rng.choice(car_kinds, p=car_mix))
                    if kind == "truck":  # trucks only stand in yards: too wide for the curb lane
                        kind = "van"
                    Lc, Wc = S.car_size(kind, rng)
                    if s + Lc > Lr - rc - 4.0:
                        break
                    if rng.random() < dens:
                        lat = hw[e] - 0.2 - Wc / 2 - rng.uniform(0.0, 0.15)
                        p = pa + u * (s + Lc / 2) + n * lat
                        if occ.fits(p[0], p[1], yaw_u, Lc / 2, Wc / 2, need_lot=False):
                            S.car(b, rng, kind, p[0], p[1], float(gh(p)[0]), car_yaw + rng.normal(0, 0.015), Lc, Wc)
                            occ.mark(p[0], p[1], yaw_u, Lc / 2, Wc / 2)
                        s += Lc + rng.uniform(0.6, 2.5)
                    else:
                        s += Lc + rng.uniform(1.0, 6.0)


def _front_barrier(b, rng, st, occ, pa, u, n, prop, s0, s1, kind, gh, yaw):
    L = s1 - s0
    if L < 3:
        return
    off = prop + 0.6  # just inside the lot; the gap to the next lot's barrier is a gate
    c = pa + u * (0.5 * (s0 + s1)) + n * off
    yaw_u = math.atan2(u[1], u[0])
    if not occ.fits(c[0], c[1], yaw_u, L / 2, 0.6, need_lot=True):  # must not cross a street
        return
    z = float(gh(c)[0])
    r = rng.random()
    if kind == "industrial" or r < 0.35:
        S.fence(b, rng, c[0], c[1], z, yaw_u, L, rng.uniform(1.2, 2.2))
    elif r < 0.7:
        S.wall(b, rng, c[0], c[1], z, yaw_u, L, rng.uniform(*st["wall_h"]))
    else:
        S.hedge(b, rng, st, c[0], c[1], z, yaw_u, L, rng.uniform(0.9, 1.8), rng.uniform(0.6, 1.1))
    occ.mark(c[0], c[1], yaw_u, L / 2, 0.3)


def _place_parking_lots(b, rng, st, occ, district_at, gh, code):
    """Rows of parked cars on asphalt lots inside built-up blocks (paints the lot into ``code``)."""
    free, dist = occ.free_cells()
    if len(free) == 0:
        return
    share = {D_DOWNTOWN: 1.0, D_RESIDENTIAL: 1.0, D_INDUSTRIAL: 1.3, D_SUBURBAN: 0.3, D_PARK: 0.15}
    car_kinds = np.array(S.CAR_KINDS[:5])
    mix = np.asarray(st["car_mix"][:5])
    mix = mix / mix.sum()
    for dk, f in share.items():
        cand = free[dist == dk]
        if len(cand) == 0:
            continue
        area_ha = len(cand) * OCC_RES * OCC_RES / 1e4
        for _ in range(rng.poisson(st["parking_lots_per_ha"] * f * area_ha)):
            slots, rows = int(rng.integers(3, 11)), int(rng.integers(1, 4))
            sw, rd = rng.uniform(2.5, 2.8), 5.2
            aisle = 6.0
            hl = slots * sw / 2 + 0.5
            hd = (rows * rd + (rows - 1) // 2 * aisle) / 2 + 0.5
            for _try in range(12):
                c = cand[rng.integers(len(cand))]
                yaw = st["grid_rot"] + rng.integers(0, 4) * math.pi / 2 + rng.normal(0, 0.02)
                if occ.fits(c[0], c[1], yaw, hl, hd, margin=0.8):
                    break
            else:
                continue
            ex = np.array([math.cos(yaw), math.sin(yaw)])
            ey = np.array([-ex[1], ex[0]])
            # paint asphalt under the lot
            r = math.hypot(hl, hd)
            i0, i1 = int((c[0] - r + HALF_SIZE) / RASTER_RES), int((c[0] + r + HALF_SIZE) / RASTER_RES) + 1
            j0, j1 = int((c[1] - r + HALF_SIZE) / RASTER_RES), int((c[1] + r + HALF_SIZE) / RASTER_RES) + 1
            i0, j0 = max(i0, 0), max(j0, 0)
            i1, j1 = min(i1, code.shape[1]), min(j1, code.shape[0])
            X, Y = np.meshgrid(-HALF_SIZE + np.arange(i0, i1) * RASTER_RES - c[0],
                               -HALF_SIZE + np.arange(j0, j1) * RASTER_RES - c[1])
            inside = (np.abs(X * ex[0] + Y * ex[1]) <= hl) & (np.abs(X * ey[0] + Y * ey[1]) <= hd)
            code[j0:j1, i0:i1][inside] = G_LOT_ASPHALT
            fill = rng.uniform(0.45, 0.95)
            y0 = -hd + 0.5 + rd / 2
            for row in range(rows):
                oy = y0 + row * rd + (row + 1) // 2 * aisle
                facing = yaw + math.pi / 2 + (math.pi if row % 2 else 0.0)
                for k in range(slots):
                    if rng.random() > fill:
                        continue
                    ox = -hl + 0.5 + (k + 0.5) * sw
                    p = c + ex * ox + ey * oy
                    kind = str(rng.choice(car_kinds, p=mix))
                    L, W = S.car_size(kind, rng)
                    S.car(b, rng, kind, p[0], p[1], float(gh(p)[0]), facing + rng.normal(0, 0.04), min(L, 5.0), W)
            occ.mark(c[0], c[1], yaw, hl, hd, margin=0.5)
            b.count("parking_lots")


def _place_interior(b, rng, st, occ, district_at, gh):
    free, dist = occ.free_cells()
    if len(free) == 0:
        return
    area = OCC_RES * OCC_RES
    for dk, kind_density in (
        (D_PARK, st["park_tree_density"]),
        (D_SUBURBAN, st["yard_density"] * 1.5),
        (D_RESIDENTIAL, st["yard_density"]),
        (D_DOWNTOWN, st["yard_density"] * 0.4),
        (D_INDUSTRIAL, st["yard_density"] * 0.8),
    ):
        cand = free[dist == dk]
        if len(cand) == 0:
            continue
        n = rng.poisson(len(cand) * area * kind_density)
        for p in cand[rng.choice(len(cand), size=min(n, len(cand)), replace=False)]:
            p = p + rng.uniform(-0.25, 0.25, 2)
            r = rng.random()
            if dk == D_INDUSTRIAL and r < 0.6:
                yaw = rng.uniform(0, math.pi)
                if occ.fits(p[0], p[1], yaw, 6.2, 1.3):
                    if r < 0.3:
                        S.container(b, rng, p[0], p[1], float(gh(p)[0]), yaw)
                    else:
                        kind = str(rng.choice(["truck", "van", "pickup"]))
                        L, W = S.car_size(kind, rng)
                        S.car(b, rng, kind, p[0], p[1], float(gh(p)[0]), yaw, L, W)
                    occ.mark(p[0], p[1], yaw, 6.2, 1.3)
                continue
            if dk in (D_SUBURBAN, D_RESIDENTIAL) and r < 0.08:
                yaw = rng.uniform(0, math.pi)
                w, d = rng.uniform(2.5, 4.5), rng.uniform(2.0, 3.5)
                if occ.fits(p[0], p[1], yaw, w / 2, d / 2, margin=0.5):
                    S.building(b, rng, st, "house", p[0], p[1], float(gh(p)[0]), yaw, w, d, 1, rng.uniform(2.2, 2.6))
                    occ.mark(p[0], p[1], yaw, w / 2, d / 2)
                continue
            if r < 0.65:
                # conifers keep low branches: keep the whole crown off the street
                if occ.fits(p[0], p[1], 0.0, 1.0, 1.0) and occ.fits(p[0], p[1], 0.0, 3.5, 3.5, need_lot=True,
                                                                   margin=-3.5 + 1.0):
                    S.tree(b, rng, st, p[0], p[1], float(gh(p)[0]))
                    occ.mark(p[0], p[1], 0.0, 1.2, 1.2)
            elif occ.fits(p[0], p[1], 0.0, 0.9, 0.9):
                S.bush(b, rng, st, p[0], p[1], float(gh(p)[0]), scale=rng.uniform(0.7, 1.4))
                occ.mark(p[0], p[1], 0.0, 0.9, 0.9)
