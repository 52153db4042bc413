"""Procedural materials: the albedo of a surface point from its part's material (paint, wood grain,
planks, tiles, carpet, fabric, screens, books, ...) evaluated in the part's own frame.

Textures are functions of the point's face coordinates (metres on the hit face) and the part's colours,
parameters and seed, so they stick to surfaces across views and need no texture images.
"""

from __future__ import annotations

import functools
from collections.abc import Sequence

import numpy as np

from scim_ros.synth.noise import fbm, lattice_hash, vnoise

# material ids of the parts (their albedo functions are in _MATERIALS)
(M_PAINT, M_CEIL, M_PLANKS, M_TILES, M_CARPET, M_WOOD, M_LAMINATE, M_FABRIC, M_PLASTIC, M_METAL, M_CABINET,
 M_WHITEBOARD, M_PICTURE, M_GRANITE, M_DOOR, M_WINDOW, M_CURTAIN, M_SHADE, M_BEZEL, M_SCREEN, M_BOOK, M_TOWEL,
 M_SHEET, M_PILLOW, M_BOXBOARD) = range(25)
EMISSIVE = {M_WINDOW: 0.9, M_SHADE: 0.6, M_SCREEN: 1.0}  # share of colour that ignores shading


class _Ctx:
    """Per-pixel inputs of one material: face coordinates plus per-part colours/parameters.

    Part parameters (``c1``, ``c2``, ``prm``, ``seed``) are gathered lazily, column by column, because
    most materials need only some of them and row gathers of wide arrays are slow.
    """

    def __init__(self, look_cols: Sequence[np.ndarray], seeds: np.ndarray, part: np.ndarray, u, v, su, sv, front,
                 top, ax, lx, ly, lz):
        self._look_cols, self._seeds, self._part = look_cols, seeds, part
        self.u, self.v, self.su, self.sv, self.front, self.top, self.ax = u, v, su, sv, front, top, ax
        self.lx, self.ly, self.lz = lx, ly, lz

    def _cols(self, lo: int, hi: int) -> np.ndarray:
        return np.stack([self._look_cols[k][self._part] for k in range(lo, hi)], 1)

    @functools.cached_property
    def c1(self) -> np.ndarray:
        return self._cols(0, 3)

    @functools.cached_property
    def c2(self) -> np.ndarray:
        return self._cols(3, 6)

    @functools.cached_property
    def prm(self) -> np.ndarray:
        return self._cols(6, 10)

    @functools.cached_property
    def seed(self) -> np.ndarray:
        return self._seeds[self._part]


def _mix(a: np.ndarray, b: np.ndarray, t: np.ndarray) -> np.ndarray:
    t = np.asarray(t, np.float32)[:, None]
    return a * (1 - t) + b * t


def _col(a: np.ndarray) -> np.ndarray:
    return np.asarray(a, np.float32)[:, None]


def _frac(x: np.ndarray) -> np.ndarray:
    return x - np.floor(x)


def _m_paint(c: _Ctx) -> np.ndarray:
    return c.c1 * _col(0.96 + 0.07 * fbm(c.u * 2.5, c.v * 2.5, c.seed, 2))


def _m_ceil(c: _Ctx) -> np.ndarray:
    t = c.prm[:, 0]
    gu, gv = _frac(c.u / t), _frac(c.v / t)
    line = (np.minimum(gu, 1 - gu) * t < 0.006) | (np.minimum(gv, 1 - gv) * t < 0.006)
    return c.c1 * _col((0.97 + 0.04 * vnoise(c.u * 30, c.v * 30, c.seed)) * np.where(line, 0.82, 1.0))


def _m_planks(c: _Ctx) -> np.ndarray:
    pw = c.prm[:, 0]
    swap = c.prm[:, 2] > 0.5
    a, b = np.where(swap, c.v, c.u), np.where(swap, c.u, c.v)
    k = np.floor(a / pw)
    bb = b + lattice_hash(k.astype(np.int64), np.zeros_like(k, np.int64), c.seed) * 1.7
    plank_len = 1.2
    seg = np.floor(bb / plank_len)
    var = lattice_hash(k.astype(np.int64), seg.astype(np.int64), c.seed + 3)
    grain = 0.5 + 0.5 * np.sin(a * 90.0 + 5.0 * fbm(a * 3.0, bb * 0.6, c.seed, 2) * 6.0)
    base = _mix(c.c1, c.c2, 0.45 * var + 0.25 * grain)
    fa, fb = _frac(a / pw), _frac(bb / plank_len)
    seam = (np.minimum(fa, 1 - fa) * pw < 0.004) | (np.minimum(fb, 1 - fb) * plank_len < 0.003)
    return base * _col(np.where(seam, 0.5, 1.0))


def _m_tiles(c: _Ctx) -> np.ndarray:
    t = c.prm[:, 1]
    gu, gv = _frac(c.u / t), _frac(c.v / t)
    iu, iv = np.floor(c.u / t).astype(np.int64), np.floor(c.v / t).astype(np.int64)
    grout = (np.minimum(gu, 1 - gu) * t < 0.005) | (np.minimum(gv, 1 - gv) * t < 0.005)
    var = 0.92 + 0.1 * lattice_hash(iu, iv, c.seed) + 0.06 * vnoise(c.u * 25, c.v * 25, c.seed + 1)
    return np.where(grout[:, None], c.c2, c.c1 * _col(var))


def _m_carpet(c: _Ctx) -> np.ndarray:
    n = 0.82 + 0.3 * vnoise(c.u * 120, c.v * 120, c.seed) + 0.12 * fbm(c.u * 1.5, c.v * 1.5, c.seed + 5, 2)
    return c.c1 * _col(n)


def _m_wood(c: _Ctx) -> np.ndarray:
    w = fbm(c.u * 1.2, c.v * 6.0, c.seed, 3)
    rings = _frac(c.v * 14.0 + c.u * 0.5 + 5.0 * w)
    t = np.clip(np.abs(rings - 0.5) * 2.2, 0, 1) ** 2
    base = _mix(c.c1, c.c2, 0.65 * t + 0.15 * vnoise(c.u * 40, c.v * 200, c.seed + 2))
    return base


def _m_laminate(c: _Ctx) -> np.ndarray:
    return c.c1 * _col(0.97 + 0.05 * vnoise(c.u * 40, c.v * 40, c.seed))


def _m_fabric(c: _Ctx) -> np.ndarray:
    fine = vnoise(c.u * 140, c.v * 140, c.seed)
    weave = 0.5 + 0.5 * np.sin(c.u * 2 * np.pi * 60) * np.sin(c.v * 2 * np.pi * 60)
    mott = fbm(c.u * 3, c.v * 3, c.seed + 9, 2)
    return _mix(c.c1, c.c2, 0.6 * mott) * _col(0.78 + 0.22 * fine + 0.1 * weave)


def _m_plastic(c: _Ctx) -> np.ndarray:
    return c.c1 * _col(0.97 + 0.04 * vnoise(c.u * 15, c.v * 15, c.seed))


def _m_metal(c: _Ctx) -> np.ndarray:
    return c.c1 * _col(0.82 + 0.2 * vnoise(c.u * 4, c.v * 80, c.seed))


def _m_cabinet(c: _Ctx) -> np.ndarray:
    n, rows = np.maximum(c.prm[:, 0], 1), np.maximum(c.prm[:, 1], 1)
    du, dv = c.u / c.su * n, c.v / c.sv * rows
    fu, fv = _frac(du), _frac(dv)
    wu, wv = c.su / n, c.sv / rows
    seam = (np.minimum(fu, 1 - fu) * wu < 0.006) | (np.minimum(fv, 1 - fv) * wv < 0.006)
    # a bar handle near the top of each door, on the side of the door nearer the middle
    hx = np.abs(fu - 0.5) * wu
    handle = (hx > wu * 0.5 - 0.07) & (hx < wu * 0.5 - 0.05) & (np.abs(fv - 0.8) * wv < 0.06)
    base = c.c1 * _col(0.96 + 0.05 * vnoise(c.u * 20, c.v * 20, c.seed))
    base = np.where((seam & c.front)[:, None], c.c2, base)
    return np.where((handle & c.front)[:, None], np.float32([0.55, 0.55, 0.57]), base)


def _m_whiteboard(c: _Ctx) -> np.ndarray:
    edge = np.minimum(np.minimum(c.u, c.su - c.u), np.minimum(c.v, c.sv - c.v))
    out = c.c1 * _col(0.98 + 0.03 * vnoise(c.u * 8, c.v * 8, c.seed))
    ink_cols = np.float32([[0.1, 0.2, 0.7], [0.75, 0.12, 0.1], [0.1, 0.1, 0.1], [0.1, 0.5, 0.2]])
    n = c.prm[:, 0]
    for k in range(4):
        kk = np.full(len(c.u), k, np.int64)
        y0 = 0.15 + 0.7 * lattice_hash(kk, kk + 1, c.seed)
        x0, x1 = 0.1 + 0.35 * lattice_hash(kk, kk + 2, c.seed), 0.5 + 0.4 * lattice_hash(kk, kk + 3, c.seed)
        fr = 20 + 40 * lattice_hash(kk, kk + 4, c.seed)
        yy = y0 * c.sv + 0.03 * np.sin(c.u * fr) + 0.02 * np.sin(c.u * fr * 2.7)
        ink = (np.abs(c.v - yy) < 0.005) & (c.u > x0 * c.su) & (c.u < x1 * c.su) & (k < n)
        out = np.where((ink & c.front)[:, None], ink_cols[k], out)
    return np.where((edge < 0.025)[:, None], c.c2, out)


def _m_picture(c: _Ctx) -> np.ndarray:
    fw = c.prm[:, 0]
    edge = np.minimum(np.minimum(c.u, c.su - c.u), np.minimum(c.v, c.sv - c.v))
    x, y = c.u / c.su, c.v / c.sv
    kind = c.prm[:, 3]
    h0 = c.prm[:, 1]
    n = fbm(x * 3, y * 3, c.seed, 3)
    sky = _mix(np.stack([0.55 + 0.3 * h0, 0.7 + 0 * h0, 0.85 + 0 * h0], 1).astype(np.float32),
               np.float32([[0.95, 0.9, 0.8]]), y)
    ground = c.c2 * _col(0.6 + 0.6 * n)
    horizon = 0.35 + 0.25 * c.prm[:, 2] + 0.12 * (fbm(x * 4, y * 0 + 3, c.seed + 1, 2) - 0.5)
    land = np.where((y < horizon)[:, None], ground, sky)
    blobs = _mix(c.c2, np.clip(1.0 - c.c2 * 0.8, 0, 1), (n > 0.5).astype(np.float32) * 0.8 + 0.2 * n)
    soft = _mix(c.c2 * 0.6, np.float32([[0.9, 0.85, 0.75]]), fbm(x * 2, y * 2, c.seed + 4, 2))
    art = np.where((kind < 0.5)[:, None], land, np.where((kind < 1.5)[:, None], blobs, soft))
    inner = (edge > fw) & c.front
    return np.where(inner[:, None], art, c.c1 * _col(0.9 + 0.15 * vnoise(c.u * 30, c.v * 30, c.seed)))


def _m_granite(c: _Ctx) -> np.ndarray:
    sp = vnoise(c.u * 260, c.v * 260, c.seed)
    base = c.c1 * _col(0.85 + 0.25 * fbm(c.u * 5, c.v * 5, c.seed + 1, 2))
    base = np.where((sp > 0.78)[:, None], c.c2, base)
    return np.where((sp < 0.12)[:, None], np.clip(c.c1 * 1.4, 0, 1), base)


def _m_door(c: _Ctx) -> np.ndarray:
    n = np.maximum(c.prm[:, 0], 1)
    inset = 0.1
    x = c.u
    y = c.v
    pv = (c.sv - 2 * inset) / n
    fy = _frac((y - inset) / pv)
    in_x = (x > inset) & (x < c.su - inset)
    in_y = (y > inset) & (y < c.sv - inset)
    groove_x = in_y & ((np.abs(x - inset) < 0.01) | (np.abs(x - (c.su - inset)) < 0.01))
    groove_y = in_x & in_y & (np.minimum(fy, 1 - fy) * pv < 0.012)
    groove_y |= in_x & ((np.abs(y - inset) < 0.01) | (np.abs(y - (c.sv - inset)) < 0.01))
    base = c.c1 * _col(0.94 + 0.08 * fbm(c.u * 1.0, c.v * 12.0, c.seed, 2))
    return np.where(((groove_x | groove_y) & c.front)[:, None], c.c2, base)


def _m_window(c: _Ctx) -> np.ndarray:
    x, y = c.u / c.su, c.v / c.sv
    nv, nh = np.maximum(c.prm[:, 0], 1), np.maximum(c.prm[:, 1], 1)
    trees = y < 0.25 + 0.25 * fbm(x * 6, y * 0 + 1, c.seed, 3)
    sky = _mix(c.c1, np.float32([[1.0, 1.0, 1.0]]), 1 - y)
    out = np.where(trees[:, None], c.c2 * _col(0.6 + 0.5 * vnoise(c.u * 30, c.v * 30, c.seed)), sky)
    fu, fv = _frac(x * (nv + 1)), _frac(y * (nh + 1))
    bar = ((np.minimum(fu, 1 - fu) * c.su / (nv + 1) < 0.02) & (nv > 1)) | \
          ((np.minimum(fv, 1 - fv) * c.sv / (nh + 1) < 0.02) & (nh > 1))
    return np.where(bar[:, None], np.float32([0.93, 0.93, 0.93]), out)


def _m_curtain(c: _Ctx) -> np.ndarray:
    fold = np.sin(2 * np.pi * c.u / np.maximum(c.prm[:, 0], 0.05) + 2.0 * fbm(c.u * 2, c.v * 0.5, c.seed, 2))
    fine = vnoise(c.u * 100, c.v * 100, c.seed + 1)
    return c.c1 * _col(0.72 + 0.22 * fold * np.abs(fold) + 0.12 * fine)


def _m_shade(c: _Ctx) -> np.ndarray:
    return c.c1 * _col(0.9 + 0.12 * vnoise(c.u * 30, c.v * 30, c.seed))


def _m_bezel(c: _Ctx) -> np.ndarray:
    return c.c1 * _col(0.9 + 0.2 * vnoise(c.u * 10, c.v * 10, c.seed))


def _m_screen(c: _Ctx) -> np.ndarray:
    """A bright, saturated TV picture: gradients and shapes, colour bars, or a vivid 'movie' frame."""
    x, y = c.u / c.su, c.v / c.sv
    kind = c.prm[:, 0]
    ph, fr = c.prm[:, 1], c.prm[:, 2]
    grad = _mix(c.c1, c.c2, x)
    cx, cy = 0.3 + 0.4 * ph, 0.5
    circ = ((x - cx) ** 2 * 2.5 + (y - cy) ** 2) < 0.06
    shapes = np.where(circ[:, None], np.clip(1.0 - c.c1 + 0.2, 0, 1), grad)
    bars_i = np.floor(x * 7).astype(np.int64)
    bar_cols = np.float32([[0.9, 0.9, 0.9], [0.9, 0.9, 0.1], [0.1, 0.9, 0.9], [0.1, 0.9, 0.1],
                           [0.9, 0.1, 0.9], [0.9, 0.1, 0.1], [0.1, 0.1, 0.9]])
    bars = bar_cols[np.clip(bars_i, 0, 6)]
    bars = np.where((y < 0.25)[:, None], bar_cols[np.clip(6 - bars_i, 0, 6)] * 0.6, bars)
    n = fbm(x * fr, y * fr * 0.6, c.seed, 3)
    hue = _frac(ph[:, None] + n[:, None] * 0.8 + np.float32([[0.0, 0.33, 0.66]]))
    movie = 0.5 + 0.5 * np.cos(2 * np.pi * hue)
    movie = movie * _col(0.5 + 0.7 * vnoise(x * fr * 3, y * fr * 3, c.seed + 3))
    out = np.where((kind < 0.5)[:, None], shapes, np.where((kind < 1.5)[:, None], bars, movie))
    return np.clip(out, 0, 1)


def _m_book(c: _Ctx) -> np.ndarray:
    y = c.v / np.maximum(c.sv, 1e-3)
    band = (np.abs(y - c.prm[:, 0]) < 0.03) | (np.abs(y - c.prm[:, 1]) < 0.03)
    title = (c.prm[:, 2] > 0.5) & (np.abs(y - 0.5) < 0.12) & (np.abs(c.u / np.maximum(c.su, 1e-3) - 0.5) < 0.3)
    spine = np.where((band | title)[:, None], c.c2, c.c1 * _col(0.9 + 0.12 * vnoise(c.u * 60, c.v * 60, c.seed)))
    pages = np.float32([0.92, 0.9, 0.82]) * _col(0.85 + 0.15 * (np.sin(c.lz * 3000) > 0))
    return np.where(c.front[:, None], spine, np.where((c.ax == 2)[:, None], pages, c.c1 * 0.85))


def _m_towel(c: _Ctx) -> np.ndarray:
    terry = 0.82 + 0.26 * vnoise(c.u * 180, c.v * 180, c.seed)
    fold = 0.93 + 0.07 * np.sin(2 * np.pi * c.u / 0.12 + 2 * fbm(c.u, c.v, c.seed + 1, 2))
    y = c.v
    band = (c.prm[:, 2] > 0.5) & (np.abs(y - c.prm[:, 0]) < c.prm[:, 1])
    band2 = (c.prm[:, 2] > 1.5) & (np.abs(y - c.prm[:, 0] - 2.5 * c.prm[:, 1]) < c.prm[:, 1] * 0.5)
    base = np.where((band | band2)[:, None], c.c2, c.c1)
    return base * _col(terry * fold)


def _m_sheet(c: _Ctx) -> np.ndarray:
    # blanket covers the foot end (local y > prm0 * depth) and the sides
    depth = np.where(c.ax == 2, c.sv, c.su)
    yy = np.where(c.ax == 2, c.v, np.where(c.ax == 0, c.u, depth))
    blanket = (yy > c.prm[:, 0] * depth) | ~c.top
    pat = c.prm[:, 1]
    stripes = _frac(c.u / 0.12) < 0.5
    checks = (_frac(c.u / 0.15) < 0.5) ^ (_frac(c.v / 0.15) < 0.5)
    pcol = np.where(((pat == 1) & stripes | (pat == 2) & checks)[:, None], c.c2 * 0.8, c.c2)
    soft = _col(0.9 + 0.12 * fbm(c.u * 4, c.v * 4, c.seed, 2))
    return np.where(blanket[:, None], pcol, c.c1) * soft


def _m_pillow(c: _Ctx) -> np.ndarray:
    x, y = c.u / np.maximum(c.su, 1e-3), c.v / np.maximum(c.sv, 1e-3)
    puff = 1.0 - 0.35 * ((x - 0.5) ** 2 + (y - 0.5) ** 2)
    return c.c1 * _col(puff * (0.92 + 0.1 * vnoise(c.u * 90, c.v * 90, c.seed)))


def _m_boxboard(c: _Ctx) -> np.ndarray:
    """Cardboard: corrugation noise and a strip of tape over the top and front."""
    base = c.c1 * _col(0.9 + 0.12 * vnoise(c.u * 60, c.v * 8, c.seed))
    tape = (np.abs(c.u - c.su / 2) < 0.025) & (c.top | (c.front & (c.v > c.sv - 0.08)))
    return np.where(tape[:, None], c.c2, base)


_MATERIALS = {
    M_PAINT: _m_paint, M_CEIL: _m_ceil, M_PLANKS: _m_planks, M_TILES: _m_tiles, M_CARPET: _m_carpet, M_WOOD: _m_wood,
    M_LAMINATE: _m_laminate, M_FABRIC: _m_fabric, M_PLASTIC: _m_plastic, M_METAL: _m_metal, M_CABINET: _m_cabinet,
    M_WHITEBOARD: _m_whiteboard, M_PICTURE: _m_picture, M_GRANITE: _m_granite, M_DOOR: _m_door,
    M_WINDOW: _m_window, M_CURTAIN: _m_curtain, M_SHADE: _m_shade, M_BEZEL: _m_bezel, M_SCREEN: _m_screen,
    M_BOOK: _m_book, M_TOWEL: _m_towel, M_SHEET: _m_sheet, M_PILLOW: _m_pillow, M_BOXBOARD: _m_boxboard,
}


def albedo(part: np.ndarray, pts: np.ndarray, nrm: np.ndarray, part_mat: np.ndarray,
           geo_cols: Sequence[np.ndarray], look_cols: Sequence[np.ndarray], seeds: np.ndarray) -> np.ndarray:
    """Albedo (N, 3) of N hit points on parts ``part`` from per-part procedural materials evaluated in the
    part's own frame.

    Per-part inputs, indexed by part: ``part_mat`` material ids; ``geo_cols`` the columns centre x, y, z,
    cos yaw, sin yaw, size x, y, z; ``look_cols`` the columns c1 (3), c2 (3), prm (4); ``seeds``.

    Pixels are sorted by material once so that every material works on contiguous slices
    (per-material fancy-index gathers/scatters would dominate the cost).
    """
    N = len(part)
    mats = part_mat[part]
    order = np.argsort(mats, kind="stable")
    ms = mats[order]
    part = part[order]
    pts = np.take(pts, order, axis=0)
    nrm = np.take(nrm, order, axis=0)
    gc = geo_cols
    d0, d1, lz = pts[:, 0] - gc[0][part], pts[:, 1] - gc[1][part], pts[:, 2] - gc[2][part]
    c, s = gc[3][part], gc[4][part]
    lx = c * d0 + s * d1
    ly = c * d1 - s * d0
    nx = np.abs(c * nrm[:, 0] + s * nrm[:, 1])
    nys = c * nrm[:, 1] - s * nrm[:, 0]
    ny = np.abs(nys)
    nz = nrm[:, 2]
    anz = np.abs(nz)
    ax0 = (nx >= ny) & (nx >= anz)
    ax2 = ~ax0 & (anz > ny)
    ax = np.where(ax0, 0, np.where(ax2, 2, 1)).astype(np.int8)
    sx, sy, sz = gc[5][part], gc[6][part], gc[7][part]
    # face coordinates (metres from the face's lower-left corner) and face extents
    u = np.where(ax0, ly + sy / 2, lx + sx / 2)
    v = np.where(ax2, ly + sy / 2, lz + sz / 2)
    su = np.where(ax0, sy, sx)
    sv = np.where(ax2, sy, sz)
    front = (ax == 1) & (nys > 0)
    top = ax2 & (nz > 0)
    out = np.empty((N, 3), np.float32)
    cuts = np.flatnonzero(np.diff(ms)) + 1
    for lo, hi in zip(np.r_[0, cuts], np.r_[cuts, N]):
        sl = slice(int(lo), int(hi))
        out[sl] = _MATERIALS[int(ms[lo])](
            _Ctx(look_cols, seeds, part[sl], u[sl], v[sl], su[sl], sv[sl], front[sl], top[sl], ax[sl], lx[sl],
                 ly[sl], lz[sl]))
    np.clip(out, 0, 1, out=out)
    rgb = np.empty_like(out)
    rgb[order] = out
    return rgb
