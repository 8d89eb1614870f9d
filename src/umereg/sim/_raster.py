"""Ground rasterisation: roads, markings, curbs, sidewalks and lots at 0.1 m (numba)."""

from __future__ import annotations

import math

import numba as nb
import numpy as np

# ground codes (index into the world's ground material tables)
G_ROAD, G_MARKING, G_SIDEWALK, G_CURB, G_GRASS, G_GRAVEL, G_LOT_ASPHALT, G_CROSSWALK, G_PAVED = range(9)
N_GROUND_CODES = 9

# segment table columns
S_AX, S_AY, S_BX, S_BY, S_UX, S_UY, S_LEN, S_HW, S_SW, S_RA, S_RB, S_FLAGS = range(12)
N_SEG_COLS = 12
# segment flags
SF_CENTER_DASHED = 1
SF_CENTER_SOLID = 2
SF_EDGE_LINES = 4
SF_CROSS_A = 8
SF_CROSS_B = 16


@nb.njit(cache=True)
def _pix_hash(i, j, salt):
    z = np.uint64(i) * np.uint64(0x9E3779B97F4A7C15) + np.uint64(j) * np.uint64(0xD1B54A32D192ED03) + np.uint64(salt)
    z = (z ^ (z >> np.uint64(30))) * np.uint64(0xBF58476D1CE4E5B9)
    z = (z ^ (z >> np.uint64(27))) * np.uint64(0x94D049BB133111EB)
    z = z ^ (z >> np.uint64(31))
    return float(z >> np.uint64(11)) * (1.0 / 9007199254740992.0)


@nb.njit(cache=True)
def rasterize_ground(segs, seg_start, seg_items, sgrid, x0, y0, res, nx, ny, lot_codes, lgrid, prm):
    """Raise (mm, uint8) and ground code (uint8) rasters of shape (ny, nx).

    ``sgrid`` = [x0, y0, cs, nx, ny] of the segment lookup grid, ``lgrid`` = [x0, y0, res] of
    the coarse lot-code raster, ``prm`` = [crown_slope, curb_h, walk_slope, rough_mm, salt].
    """
    raise_mm = np.zeros((ny, nx), dtype=np.uint8)
    code = np.zeros((ny, nx), dtype=np.uint8)
    crown = prm[0]
    curb_h = prm[1]
    walk_slope = prm[2]
    rough = prm[3]
    salt = int(prm[4])
    sx0 = sgrid[0]
    sy0 = sgrid[1]
    scs = sgrid[2]
    snx = int(sgrid[3])
    sny = int(sgrid[4])
    lny, lnx = lot_codes.shape
    for j in range(ny):
        y = y0 + j * res
        cj = int(math.floor((y - sy0) / scs))
        for i in range(nx):
            x = x0 + i * res
            ci = int(math.floor((x - sx0) / scs))
            best_rd = 1e9
            rd_sw = 0.0
            best_d = 1e9
            bk = -1
            bs = 0.0
            blat = 0.0
            if 0 <= ci < snx and 0 <= cj < sny:
                c = cj * snx + ci
                for q in range(seg_start[c], seg_start[c + 1]):
                    k = seg_items[q]
                    ax = segs[k, S_AX]
                    ay = segs[k, S_AY]
                    ux = segs[k, S_UX]
                    uy = segs[k, S_UY]
                    L = segs[k, S_LEN]
                    rx = x - ax
                    ry = y - ay
                    s = rx * ux + ry * uy
                    lat = -rx * uy + ry * ux
                    if s < 0.0:
                        d = math.sqrt(rx * rx + ry * ry)
                    elif s > L:
                        ex = x - segs[k, S_BX]
                        ey = y - segs[k, S_BY]
                        d = math.sqrt(ex * ex + ey * ey)
                    else:
                        d = abs(lat)
                    rd = d - segs[k, S_HW]
                    if rd < best_rd:
                        best_rd = rd
                        rd_sw = segs[k, S_SW]
                    if d < best_d:
                        best_d = d
                        bk = k
                        bs = s
                        blat = lat
            if best_rd < 0.0:
                r = -best_rd * crown
                if r > 0.12:
                    r = 0.12
                raise_mm[j, i] = np.uint8(int(r * 1000.0 + 0.5))
                cd = G_ROAD
                if bk >= 0:
                    L = segs[bk, S_LEN]
                    hw = segs[bk, S_HW]
                    ra = segs[bk, S_RA]
                    rb = segs[bk, S_RB]
                    fl = int(segs[bk, S_FLAGS])
                    al = abs(blat)
                    if ra + 0.5 < bs < L - rb - 0.5:
                        if al < 0.06:
                            if fl & SF_CENTER_SOLID:
                                cd = G_MARKING
                            elif fl & SF_CENTER_DASHED:
                                if ((bs - ra) % 9.0) < 3.0:
                                    cd = G_MARKING
                        if (fl & SF_EDGE_LINES) and hw - 0.45 < al < hw - 0.3:
                            cd = G_MARKING
                    if al < hw - 0.5:
                        if (fl & SF_CROSS_A) and ra + 0.5 <= bs <= ra + 3.5 and ((blat + 50.0) % 1.0) < 0.5:
                            cd = G_CROSSWALK
                        if (fl & SF_CROSS_B) and L - rb - 3.5 <= bs <= L - rb - 0.5 and ((blat + 50.0) % 1.0) < 0.5:
                            cd = G_CROSSWALK
                code[j, i] = cd
            elif best_rd < 0.15:
                raise_mm[j, i] = np.uint8(int(curb_h * 1000.0 + 0.5))
                code[j, i] = G_CURB
            elif best_rd < rd_sw:
                raise_mm[j, i] = np.uint8(int((curb_h + walk_slope * best_rd) * 1000.0 + 0.5))
                code[j, i] = G_SIDEWALK
            else:
                li = int(math.floor((x - lgrid[0]) / lgrid[2]))
                lj = int(math.floor((y - lgrid[1]) / lgrid[2]))
                li = min(max(li, 0), lnx - 1)
                lj = min(max(lj, 0), lny - 1)
                lc = lot_codes[lj, li]
                r = curb_h + walk_slope * rd_sw
                if lc == G_GRASS or lc == G_GRAVEL:
                    r += rough * 0.001 * _pix_hash(i, j, salt)
                raise_mm[j, i] = np.uint8(int(r * 1000.0 + 0.5))
                code[j, i] = lc
    return raise_mm, code
