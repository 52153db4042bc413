"""Synthetic indoor RGB-D scenes with ground truth, written as ScanNet export folders.

Why: the project has no labelled real data, yet every stage (segmentation, mapping, clustering,
evaluation) needs scenes with exact per-pixel NYU40 labels, instances, depth and poses, plus
*novel* objects (television 25, books 23, towel 27) that the base model never trains on.

A room is built from boxes and prisms (walls, floor, ceiling, doors, windows, furniture ...),
ray-cast with Open3D's ``RaycastingScene``; each hit triangle maps to a part with a class, an
instance and a procedural material (wood grain, planks/tiles, fabric, paint, ...) evaluated from
the hit point in the part's own frame, so textures stick to surfaces across views. Colour gets
Lambertian shading from ceiling lights, slow auto-exposure drift and sensor noise; depth gets
Kinect-like noise (sigma ~ z^2), holes (random, grazing angles, edges, glass) and mm quantisation.

Each scene ``synth_<seed>`` has two camera trajectories in the same room: ``_00`` (training, an
orbit) and ``_01`` (a new path). Everything is drawn from ``numpy`` generators seeded by ``seed``
so the same arguments give byte-identical files.
"""

from __future__ import annotations

import colorsys
import fcntl
import functools
import json
import math
import os
import shutil
import tempfile
from collections.abc import Sequence
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from scim_ros.data.classes import NOVEL_CLASS_IDS, class_name, nyu40_id
from scim_ros.data.scene import Frame, begin_export, finish_export, write_frame_files

__all__ = ["GENERATOR_VERSION", "generate_scene", "cached_scene", "cache_root", "intrinsics", "parse_novel",
           "build_room", "Room", "Renderer"]

GENERATOR_VERSION = 4
MAX_RANGE_M = 5.0
MIN_RANGE_M = 0.35

# class ids used by the generator
WALL, FLOOR, CABINET, BED, CHAIR, SOFA, TABLE, DOOR, WINDOW, BOOKSHELF = 1, 2, 3, 4, 5, 6, 7, 8, 9, 10
PICTURE, COUNTER, DESK, SHELVES, CURTAIN, PILLOW, CEILING, BOOKS = 11, 12, 14, 15, 16, 18, 22, 23
TELEVISION, TOWEL, WHITEBOARD, NIGHTSTAND, LAMP, OTHERPROP, BOX = 25, 27, 30, 32, 35, 40, 29

# materials (procedural albedo functions in Renderer._albedo)
(M_PAINT, M_CEIL, M_PLANKS, M_TILES, M_CARPET, M_WOOD, M_LAMINATE, M_FABRIC, M_PLASTIC, M_METAL, M_CABINET,
 M_WHITEBOARD, M_PICTURE, M_GRANITE, M_DOOR, M_WINDOW, M_CURTAIN, M_SHADE, M_BEZEL, M_SCREEN, M_BOOK, M_TOWEL,
 M_SHEET, M_PILLOW, M_BOXBOARD) = range(25)
EMISSIVE = {M_WINDOW: 0.9, M_SHADE: 0.6, M_SCREEN: 1.0}  # share of colour that ignores shading


# ------------------------------------------------------------------------------------------ geometry

@dataclass
class Part:
    """One box/prism: world centre, yaw about z, size in its local frame (x along, y front, z up)."""

    cls: int
    inst: int
    mat: int
    center: np.ndarray
    size: np.ndarray
    yaw: float
    c1: np.ndarray
    c2: np.ndarray
    seed: int
    prm: np.ndarray = field(default_factory=lambda: np.zeros(4))
    sides: int = 4  # 4 = box, >4 = prism with that many sides


@dataclass
class Room:
    """A generated room: parts, object records, light positions and free-space footprints."""

    size: np.ndarray
    parts: list[Part]
    objects: list[dict]
    lights: np.ndarray
    footprints: list[tuple[float, float, float, float, float]]  # xmin, ymin, xmax, ymax, top z
    focus: list[tuple[np.ndarray, int]]  # (point, class) camera targets
    novel: list[int]
    tint: np.ndarray = field(default_factory=lambda: np.ones(3))  # light colour (white balance) of the room


def _hsv(h: float, s: float, v: float) -> np.ndarray:
    return np.array(colorsys.hsv_to_rgb(h % 1.0, min(max(s, 0), 1), min(max(v, 0), 1)))


def _rot(yaw: float) -> np.ndarray:
    c, s = math.cos(yaw), math.sin(yaw)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


class _Builder:
    """Accumulates parts of objects placed by a pose (x, y, yaw) in the room."""

    def __init__(self, rng: np.random.Generator):
        self.rng = rng
        self.parts: list[Part] = []
        self.objects: list[dict] = []
        self.next_inst = 1

    def new_instance(self, cls: int, **info) -> int:
        inst = self.next_inst
        self.next_inst += 1
        self.objects.append({"instance": inst, "class": cls, "name": class_name(cls), **info})
        return inst

    def box(self, cls: int, inst: int, mat: int, pose: tuple[float, float, float], local: Sequence[float],
            size: Sequence[float], c1: np.ndarray, c2: np.ndarray | None = None,
            prm: Sequence[float] = (0, 0, 0, 0), sides: int = 4, yaw_offset: float = 0.0) -> Part:
        x, y, yaw = pose
        center = np.array([x, y, 0.0]) + _rot(yaw) @ np.asarray(local, dtype=float)
        p = Part(cls, inst, mat, center, np.asarray(size, dtype=float), yaw + yaw_offset, np.asarray(c1, float),
                 np.asarray(c1 if c2 is None else c2, float), int(self.rng.integers(1, 2**31 - 1)),
                 np.asarray(prm, dtype=float), sides)
        self.parts.append(p)
        return p


def _part_mesh(p: Part) -> tuple[np.ndarray, np.ndarray]:
    """Vertices (world) and triangles of a part (box or n-sided prism inscribed in its size)."""
    sx, sy, sz = p.size / 2
    if p.sides == 4:
        v = np.array([[x, y, z] for x in (-sx, sx) for y in (-sy, sy) for z in (-sz, sz)])
        t = np.array([[0, 1, 3], [0, 3, 2], [4, 6, 7], [4, 7, 5], [0, 4, 5], [0, 5, 1],
                      [2, 3, 7], [2, 7, 6], [0, 2, 6], [0, 6, 4], [1, 5, 7], [1, 7, 3]])
    else:
        n = p.sides
        a = np.arange(n) * 2 * np.pi / n
        ring = np.stack([np.cos(a) * sx, np.sin(a) * sy], 1)
        v = np.concatenate([np.c_[ring, np.full(n, -sz)], np.c_[ring, np.full(n, sz)], [[0, 0, -sz], [0, 0, sz]]])
        t = []
        for i in range(n):
            j = (i + 1) % n
            t += [[i, j, n + j], [i, n + j, n + i], [2 * n, j, i], [2 * n + 1, n + i, n + j]]
        t = np.array(t)
    return v @ _rot(p.yaw).T + p.center, t


# ------------------------------------------------------------------------------------------ room layout

_WOODS = [(0.08, 0.55, 0.75), (0.07, 0.6, 0.55), (0.06, 0.65, 0.38), (0.09, 0.45, 0.85), (0.05, 0.55, 0.3)]


def _wood(rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    h, s, v = _WOODS[rng.integers(len(_WOODS))]
    h += rng.uniform(-0.01, 0.01)
    s *= rng.uniform(0.85, 1.1)
    v *= rng.uniform(0.85, 1.1)
    return _hsv(h, s, v), _hsv(h - 0.01, s * 1.1, v * 0.7)


def _fabric_colour(rng: np.random.Generator) -> np.ndarray:
    return _hsv(rng.uniform(0, 1), rng.uniform(0.25, 0.7), rng.uniform(0.3, 0.7))


class _Walls:
    """Wall w: origin, running direction t and inward normal n; items occupy (s0, s1, z0, z1) slots."""

    def __init__(self, L: float, W: float):
        self.origin = [np.array([0.0, 0.0]), np.array([L, 0.0]), np.array([L, W]), np.array([0.0, W])]
        self.t = [np.array([1.0, 0]), np.array([0, 1.0]), np.array([-1.0, 0]), np.array([0, -1.0])]
        self.n = [np.array([0, 1.0]), np.array([-1.0, 0]), np.array([0, -1.0]), np.array([1.0, 0])]
        self.length = [L, W, L, W]
        self.slots: list[list[tuple[float, float, float, float]]] = [[], [], [], []]

    def pose(self, w: int, s: float, d: float) -> tuple[float, float, float]:
        xy = self.origin[w] + s * self.t[w] + d * self.n[w]
        return float(xy[0]), float(xy[1]), math.atan2(self.n[w][1], self.n[w][0]) - math.pi / 2

    def free(self, w: int, s0: float, s1: float, z0: float, z1: float, margin: float = 0.08) -> bool:
        if s0 < 0.05 or s1 > self.length[w] - 0.05:
            return False
        return all(s1 + margin <= a0 or s0 - margin >= a1 or z1 + margin <= b0 or z0 - margin >= b1
                   for a0, a1, b0, b1 in self.slots[w])


class _Layout:
    def __init__(self, rng: np.random.Generator, L: float, W: float, H: float):
        self.rng, self.L, self.W, self.H = rng, L, W, H
        self.walls = _Walls(L, W)
        self.footprints: list[tuple[float, float, float, float, float]] = []
        self.b = _Builder(rng)
        self.focus: list[tuple[np.ndarray, int]] = []

    def _fp_of(self, pose: tuple[float, float, float], sx: float, sy: float, local_y: float) -> tuple:
        x, y, yaw = pose
        c = np.array([x, y]) + _rot(yaw)[:2, :2] @ np.array([0.0, local_y])
        R = np.abs(_rot(yaw)[:2, :2])
        ex = R @ np.array([sx / 2, sy / 2])
        return c[0] - ex[0], c[1] - ex[1], c[0] + ex[0], c[1] + ex[1]

    def fp_free(self, fp: tuple, margin: float = 0.1) -> bool:
        x0, y0, x1, y1 = fp[:4]
        if x0 < -0.01 or y0 < -0.01 or x1 > self.L + 0.01 or y1 > self.W + 0.01:
            return False
        return all(x1 + margin <= a0 or x0 - margin >= a1 or y1 + margin <= b0 or y0 - margin >= b1
                   for a0, b0, a1, b1, _ in self.footprints)

    def place_on_wall(self, width: float, depth: float, height: float, z0: float = 0.0,
                      walls: Sequence[int] | None = None, tries: int = 40, floor_object: bool = True,
                      s_range: tuple[float, float] | None = None) -> tuple[int, float, tuple] | None:
        """Find a wall slot; floor objects also need a free footprint. Returns (wall, s, pose)."""
        walls = list(range(4)) if walls is None else list(walls)
        for _ in range(tries):
            w = int(walls[self.rng.integers(len(walls))])
            Lw = self.walls.length[w]
            lo, hi = (0.1, Lw - 0.1) if s_range is None else s_range
            if hi - lo < width:
                continue
            s = float(self.rng.uniform(lo + width / 2, hi - width / 2))
            if not self.walls.free(w, s - width / 2, s + width / 2, z0, z0 + height):
                continue
            pose = self.walls.pose(w, s, 0.0)
            if floor_object:
                fp = self._fp_of(pose, width, depth, depth / 2)
                if not self.fp_free(fp):
                    continue
                self.footprints.append((*fp, z0 + height))
            self.walls.slots[w].append((s - width / 2, s + width / 2, z0, z0 + height))
            return w, s, pose
        return None

    def focus_at(self, pose: tuple, local: Sequence[float], cls: int) -> None:
        x, y, yaw = pose
        self.focus.append((np.array([x, y, 0.0]) + _rot(yaw) @ np.asarray(local, float), cls))


def _shell(lay: _Layout, wall_colour: np.ndarray, floor_mat: int) -> None:
    b, rng, L, W, H = lay.b, lay.rng, lay.L, lay.W, lay.H
    th = 0.1
    fi = b.new_instance(FLOOR)
    fc1, fc2 = _wood(rng) if floor_mat == M_PLANKS else (
        _hsv(rng.uniform(0, 1), rng.uniform(0.0, 0.25), rng.uniform(0.55, 0.85)),
        _hsv(rng.uniform(0, 1), rng.uniform(0.0, 0.2), rng.uniform(0.3, 0.5)))
    if floor_mat == M_CARPET:
        fc1 = _hsv(rng.uniform(0, 1), rng.uniform(0.2, 0.5), rng.uniform(0.3, 0.55))
    b.box(FLOOR, fi, floor_mat, (L / 2, W / 2, 0.0), (0, 0, -th / 2), (L + 2 * th, W + 2 * th, th), fc1, fc2,
          prm=(rng.uniform(0.12, 0.2), rng.uniform(0.3, 0.6), rng.uniform(0, 1), 0))
    ci = b.new_instance(CEILING)
    b.box(CEILING, ci, M_CEIL, (L / 2, W / 2, 0.0), (0, 0, H + th / 2), (L + 2 * th, W + 2 * th, th),
          _hsv(rng.uniform(0, 1), rng.uniform(0, 0.06), rng.uniform(0.82, 0.95)), prm=(rng.uniform(0.5, 0.7), 0, 0, 0))
    for w in range(4):
        inst = b.new_instance(WALL, wall=w)
        c = np.clip(wall_colour * rng.uniform(0.93, 1.07, 3), 0, 1)
        Lw = lay.walls.length[w]
        pose = lay.walls.pose(w, Lw / 2, 0.0)
        b.box(WALL, inst, M_PAINT, pose, (0, -th / 2, H / 2), (Lw + 2 * th, th, H + 0.01), c)


def _door(lay: _Layout) -> None:
    rng = lay.rng
    wdt, hgt = rng.uniform(0.8, 0.95), rng.uniform(2.0, 2.1)
    got = lay.place_on_wall(wdt + 0.2, 0.05, hgt + 0.1, floor_object=False)
    if got is None:
        return
    w, s, pose = got
    lay.footprints.append((*lay._fp_of(pose, wdt + 0.3, 1.0, 0.5), 2.1))  # keep the swing area free
    b = lay.b
    inst = b.new_instance(DOOR)
    c1 = _wood(rng)[0] if rng.random() < 0.5 else _hsv(rng.uniform(0, 1), rng.uniform(0, 0.3), rng.uniform(0.6, 0.92))
    b.box(DOOR, inst, M_DOOR, pose, (0, 0.02, hgt / 2), (wdt, 0.04, hgt), c1, c1 * 0.75,
          prm=(rng.integers(1, 4), 0, 0, 0))
    frame = np.clip(c1 * 0.85, 0, 1)
    for side in (-1, 1):
        b.box(DOOR, inst, M_PAINT, pose, (side * (wdt / 2 + 0.04), 0.025, hgt / 2 + 0.02), (0.08, 0.05, hgt + 0.04),
              frame)
    b.box(DOOR, inst, M_PAINT, pose, (0, 0.025, hgt + 0.06), (wdt + 0.16, 0.05, 0.08), frame)
    b.box(DOOR, inst, M_METAL, pose, (wdt / 2 - 0.1, 0.07, 1.0), (0.12, 0.04, 0.03), np.array([0.75, 0.75, 0.72]))
    lay.focus_at(pose, (0, 0.1, 1.2), DOOR)
    lay.door = (w, s, pose, wdt, hgt)


def _window(lay: _Layout, curtains: bool) -> None:
    rng, b = lay.rng, lay.b
    wdt, hgt = rng.uniform(0.9, 1.6), rng.uniform(1.0, 1.4)
    z0 = rng.uniform(0.8, 1.0)
    extra = 0.5 if curtains else 0.1
    got = lay.place_on_wall(wdt + 2 * extra, 0.1, hgt + 0.2, z0=z0 - 0.1, floor_object=False)
    if got is None:
        return
    w, s, pose = got
    inst = b.new_instance(WINDOW)
    sky = _hsv(rng.uniform(0.53, 0.62), rng.uniform(0.15, 0.45), rng.uniform(0.85, 1.0))
    b.box(WINDOW, inst, M_WINDOW, pose, (0, 0.01, z0 + hgt / 2), (wdt, 0.02, hgt), sky,
          _hsv(rng.uniform(0.2, 0.35), rng.uniform(0.2, 0.5), rng.uniform(0.5, 0.8)),
          prm=(rng.integers(1, 3), rng.integers(1, 3), 0, 0))
    fr = _hsv(0, 0, rng.uniform(0.85, 0.97))
    for dz in (0, hgt):
        b.box(WINDOW, inst, M_PLASTIC, pose, (0, 0.04, z0 + dz), (wdt + 0.1, 0.08, 0.06), fr)
    for dx in (-wdt / 2, wdt / 2):
        b.box(WINDOW, inst, M_PLASTIC, pose, (dx, 0.04, z0 + hgt / 2), (0.06, 0.08, hgt), fr)
    lay.focus_at(pose, (0, 0.1, z0 + hgt / 2), WINDOW)
    if curtains:
        c = _fabric_colour(rng)
        for side in (-1, 1):
            ci = b.new_instance(CURTAIN)
            b.box(CURTAIN, ci, M_CURTAIN, pose, (side * (wdt / 2 + 0.2), 0.12, (z0 + hgt + 0.25) / 2 + 0.02),
                  (0.45, 0.06, z0 + hgt + 0.25), c, prm=(rng.uniform(0.1, 0.16), 0, 0, 0))
            b.box(OTHERPROP, ci, M_METAL, pose, (side * (wdt / 2 + 0.2), 0.12, z0 + hgt + 0.3), (0.5, 0.03, 0.03),
                  np.array([0.5, 0.5, 0.5]))


def _wall_item(lay: _Layout, cls: int) -> None:
    """Pictures and whiteboards on free wall space."""
    rng, b = lay.rng, lay.b
    if cls == WHITEBOARD:
        wdt, hgt, z0 = rng.uniform(1.2, 2.0), rng.uniform(0.9, 1.2), rng.uniform(0.85, 1.0)
    else:
        wdt, hgt = rng.uniform(0.35, 0.9), rng.uniform(0.3, 0.7)
        z0 = rng.uniform(1.25, 1.75) - hgt / 2
    got = lay.place_on_wall(wdt, 0.03, hgt, z0=z0, floor_object=False)
    if got is None:
        return
    w, s, pose = got
    inst = b.new_instance(cls)
    if cls == WHITEBOARD:
        b.box(cls, inst, M_WHITEBOARD, pose, (0, 0.015, z0 + hgt / 2), (wdt, 0.03, hgt),
              _hsv(0, 0, rng.uniform(0.9, 0.98)), np.array([0.62, 0.64, 0.66]), prm=(rng.integers(0, 5), 0, 0, 0))
        b.box(cls, inst, M_METAL, pose, (0, 0.06, z0 + 0.02), (wdt * 0.6, 0.08, 0.03), np.array([0.6, 0.6, 0.62]))
    else:
        # light frames only: a dark frame around a colourful image would look like a television
        frame = [_wood(rng)[0], _hsv(0.12, 0.6, 0.75), _hsv(0, 0, 0.95), _hsv(0, 0, 0.7)][rng.integers(4)]
        b.box(cls, inst, M_PICTURE, pose, (0, 0.015, z0 + hgt / 2), (wdt, 0.03, hgt), frame,
              _hsv(rng.uniform(0, 1), rng.uniform(0.2, 0.6), rng.uniform(0.4, 0.9)),
              prm=(rng.uniform(0.04, 0.08), rng.uniform(0, 1), rng.uniform(0, 1), rng.integers(0, 3)))
    lay.focus_at(pose, (0, 0.05, z0 + hgt / 2), cls)


def _cabinet(lay: _Layout, tall: bool | None = None, width: float | None = None, height: float | None = None,
             walls: Sequence[int] | None = None, cls: int = CABINET) -> tuple | None:
    rng, b = lay.rng, lay.b
    tall = bool(rng.random() < 0.35) if tall is None else tall
    wdt = width or (rng.uniform(0.6, 1.2) if tall else rng.uniform(0.8, 1.8))
    hgt = height or (rng.uniform(1.7, 2.1) if tall else rng.uniform(0.5, 0.95))
    dep = rng.uniform(0.4, 0.6)
    got = lay.place_on_wall(wdt, dep, hgt, walls=walls)
    if got is None:
        return None
    w, s, pose = got
    inst = b.new_instance(cls)
    if rng.random() < 0.35:
        c1, _ = _wood(rng)
    else:
        c1 = _hsv(rng.uniform(0, 1), rng.uniform(0.0, 0.35), rng.uniform(0.45, 0.92))
    n_doors = max(1, int(round(wdt / rng.uniform(0.4, 0.6))))
    b.box(cls, inst, M_CABINET, pose, (0, dep / 2, hgt / 2 + 0.04), (wdt, dep, hgt - 0.08), c1, c1 * 0.55,
          prm=(n_doors, 2 if tall else int(rng.integers(1, 3)), 0, 0))
    b.box(cls, inst, M_PAINT, pose, (0, dep / 2 - 0.03, 0.04), (wdt - 0.04, dep - 0.06, 0.08), c1 * 0.5)
    lay.focus_at(pose, (0, dep, hgt * 0.6), cls)
    return w, s, pose, wdt, dep, hgt, inst


def _bookshelf(lay: _Layout, books: bool) -> None:
    rng, b = lay.rng, lay.b
    wdt, hgt, dep = rng.uniform(0.8, 1.3), rng.uniform(1.5, 2.0), rng.uniform(0.3, 0.38)
    got = lay.place_on_wall(wdt, dep, hgt)
    if got is None:
        return
    w, s, pose = got
    inst = b.new_instance(BOOKSHELF)
    c1, c2 = _wood(rng)
    if rng.random() < 0.3:
        c1 = c2 = _hsv(0, 0, rng.uniform(0.15, 0.9))
    th = 0.025
    b.box(BOOKSHELF, inst, M_WOOD, pose, (0, th / 2, hgt / 2), (wdt, th, hgt), c1 * 0.8, c2 * 0.8)  # back
    for side in (-1, 1):
        b.box(BOOKSHELF, inst, M_WOOD, pose, (side * (wdt / 2 - th / 2), dep / 2, hgt / 2), (th, dep, hgt), c1, c2)
    n_boards = int(rng.integers(4, 6))
    zs = np.linspace(0.06, hgt - th / 2, n_boards)
    for z in zs:
        b.box(BOOKSHELF, inst, M_WOOD, pose, (0, dep / 2, z), (wdt - 2 * th, dep, th), c1, c2)
    lay.focus_at(pose, (0, dep, hgt * 0.55), BOOKS if books else BOOKSHELF)
    if not books:
        return
    gap = zs[1] - zs[0]
    rows = rng.permutation(n_boards - 1)[: max(2, int(rng.integers(2, n_boards)))]
    for r in sorted(rows):
        bi = b.new_instance(BOOKS)
        x = -wdt / 2 + th + rng.uniform(0.0, 0.05)
        x_end = wdt / 2 - th - rng.uniform(0.0, 0.2)
        while x < x_end - 0.02:
            bw = rng.uniform(0.02, 0.05)
            bh = min(gap - th - 0.02, rng.uniform(0.17, 0.3))
            bd = min(dep - 0.03, rng.uniform(0.15, 0.24))
            col = _hsv(rng.uniform(0, 1), rng.uniform(0.45, 0.95), rng.uniform(0.3, 0.9))
            b.box(BOOKS, bi, M_BOOK, pose, (x + bw / 2, 0.02 + bd / 2 + rng.uniform(0, 0.03), zs[r] + th / 2 + bh / 2),
                  (bw, bd, bh), col, _hsv(rng.uniform(0, 1), rng.uniform(0, 0.3), rng.uniform(0.7, 1.0)),
                  prm=(rng.uniform(0.1, 0.3), rng.uniform(0.6, 0.9), rng.integers(0, 3), 0))
            x += bw + rng.uniform(0.0, 0.006)


def _shelves(lay: _Layout) -> None:
    rng, b = lay.rng, lay.b
    wdt, dep = rng.uniform(0.6, 1.2), rng.uniform(0.22, 0.3)
    z0 = rng.uniform(1.1, 1.4)
    n = int(rng.integers(2, 4))
    hgt = 0.32 * (n - 1) + 0.03
    got = lay.place_on_wall(wdt, dep, hgt, z0=z0, floor_object=False)
    if got is None:
        return
    w, s, pose = got
    inst = b.new_instance(SHELVES)
    c = _hsv(0, 0, rng.uniform(0.8, 0.97)) if rng.random() < 0.5 else _wood(rng)[0]
    for k in range(n):
        b.box(SHELVES, inst, M_LAMINATE, pose, (0, dep / 2, z0 + 0.32 * k), (wdt, dep, 0.03), c)
        for side in (-1, 1):
            b.box(SHELVES, inst, M_METAL, pose, (side * wdt * 0.35, 0.06, z0 + 0.32 * k - 0.07), (0.02, 0.12, 0.12),
                  np.array([0.35, 0.35, 0.37]))
    lay.focus_at(pose, (0, dep, z0 + hgt / 2), SHELVES)


def _sofa(lay: _Layout) -> None:
    rng, b = lay.rng, lay.b
    wdt, dep = rng.uniform(1.6, 2.4), rng.uniform(0.85, 1.0)
    got = lay.place_on_wall(wdt, dep, 0.85)
    if got is None:
        return
    w, s, pose = got
    inst = b.new_instance(SOFA)
    c = _fabric_colour(rng)
    c2 = c * 0.8
    seat_h = rng.uniform(0.4, 0.48)
    b.box(SOFA, inst, M_FABRIC, pose, (0, dep / 2 + 0.1, seat_h / 2), (wdt - 0.3, dep - 0.2, seat_h), c, c2)
    b.box(SOFA, inst, M_FABRIC, pose, (0, 0.12, 0.45), (wdt, 0.24, 0.9), c, c2)
    for side in (-1, 1):
        b.box(SOFA, inst, M_FABRIC, pose, (side * (wdt / 2 - 0.08), dep / 2, 0.3), (0.16, dep, 0.6), c, c2)
    lay.focus_at(pose, (0, dep / 2, 0.5), SOFA)
    for k in range(int(rng.integers(0, 3))):
        pi = b.new_instance(PILLOW)
        pc = _hsv(rng.uniform(0, 1), rng.uniform(0.1, 0.8), rng.uniform(0.5, 0.95))
        xs = (-wdt / 2 + 0.45, wdt / 2 - 0.45)[k]
        b.box(PILLOW, pi, M_PILLOW, pose, (xs, 0.32, seat_h + 0.2), (0.42, 0.14, 0.4), pc, yaw_offset=0.0)
    # coffee table in front
    tp = lay.walls.pose(w, s, dep + 0.55)
    _table(lay, pose=tp, size=(min(1.1, wdt * 0.6), 0.55, 0.42), chairs=False)


def _bed(lay: _Layout) -> None:
    rng, b = lay.rng, lay.b
    wdt, dep = rng.uniform(1.0, 1.7), rng.uniform(1.95, 2.1)
    got = lay.place_on_wall(wdt, dep, 1.0)
    if got is None:
        return
    w, s, pose = got
    inst = b.new_instance(BED)
    fc1, fc2 = _wood(rng)
    sheet = _hsv(rng.uniform(0, 1), rng.uniform(0.0, 0.25), rng.uniform(0.8, 0.97))
    blanket = _hsv(rng.uniform(0, 1), rng.uniform(0.3, 0.7), rng.uniform(0.35, 0.75))
    b.box(BED, inst, M_WOOD, pose, (0, dep / 2, 0.15), (wdt, dep, 0.3), fc1, fc2)
    b.box(BED, inst, M_WOOD, pose, (0, 0.03, 0.5), (wdt, 0.06, 1.0), fc1, fc2)
    b.box(BED, inst, M_SHEET, pose, (0, dep / 2 + 0.02, 0.4), (wdt - 0.04, dep - 0.08, 0.2), sheet, blanket,
          prm=(rng.uniform(0.35, 0.6), rng.integers(0, 3), rng.uniform(0.05, 0.15), 0))
    n = 1 if wdt < 1.3 else 2
    for k in range(n):
        pi = b.new_instance(PILLOW)
        pc = np.clip(sheet * rng.uniform(0.85, 1.0), 0, 1) if rng.random() < 0.6 else _fabric_colour(rng) * 1.3
        x = 0 if n == 1 else (k - 0.5) * wdt / 2
        b.box(PILLOW, pi, M_PILLOW, pose, (x, 0.3, 0.58), (min(0.6, wdt / n - 0.1), 0.38, 0.16), np.clip(pc, 0, 1))
    lay.focus_at(pose, (0, dep / 2, 0.5), BED)
    # night stand with lamp
    for side in (-1, 1):
        ns = wdt / 2 + 0.3
        got2 = None
        sp = s + side * ns * (1 if w in (0, 1) else 1)
        if lay.walls.free(w, sp - 0.25, sp + 0.25, 0, 0.6):
            pose2 = lay.walls.pose(w, sp, 0.0)
            fp = lay._fp_of(pose2, 0.45, 0.4, 0.2)
            if lay.fp_free(fp):
                lay.footprints.append((*fp, 0.6))
                lay.walls.slots[w].append((sp - 0.25, sp + 0.25, 0, 0.6))
                got2 = pose2
        if got2 is not None:
            ni = b.new_instance(NIGHTSTAND)
            b.box(NIGHTSTAND, ni, M_CABINET, got2, (0, 0.2, 0.27), (0.45, 0.4, 0.54), fc1, fc1 * 0.6, prm=(1, 1, 0, 0))
            if rng.random() < 0.7:
                _lamp(lay, (got2[0], got2[1], got2[2]), table=True, base_z=0.54, local=(0, 0.2))
            break


def _props(lay: _Layout, pose: tuple, top_z: float, half: tuple[float, float], n_max: int = 3) -> None:
    """A few small things (cups, bottles, boxes: otherprop) standing on a surface of half-size ``half``."""
    rng, b = lay.rng, lay.b
    spots: list[tuple[float, float]] = []
    for _ in range(int(rng.integers(0, n_max + 1))):
        x, y = rng.uniform(-half[0] + 0.1, half[0] - 0.1), rng.uniform(-half[1] + 0.1, half[1] - 0.1)
        if any(abs(x - a) < 0.15 and abs(y - c) < 0.15 for a, c in spots):
            continue
        spots.append((x, y))
        inst = b.new_instance(OTHERPROP)
        col = _hsv(rng.uniform(0, 1), rng.uniform(0.0, 0.8), rng.uniform(0.3, 0.95))
        if rng.random() < 0.6:  # cup / bottle
            r, h = rng.uniform(0.03, 0.05), rng.uniform(0.08, 0.25)
            b.box(OTHERPROP, inst, M_PLASTIC, pose, (x, y, top_z + h / 2), (2 * r, 2 * r, h), col, sides=10)
        else:
            w, d, h = rng.uniform(0.08, 0.25), rng.uniform(0.06, 0.2), rng.uniform(0.03, 0.12)
            b.box(OTHERPROP, inst, M_PLASTIC, pose, (x, y, top_z + h / 2), (w, d, h), col,
                  yaw_offset=float(rng.uniform(-0.5, 0.5)))


def _boxes(lay: _Layout) -> None:
    """Cardboard boxes (class box) stacked against a wall."""
    rng, b = lay.rng, lay.b
    w, d, h = rng.uniform(0.3, 0.6), rng.uniform(0.3, 0.5), rng.uniform(0.25, 0.45)
    got = lay.place_on_wall(w, d, h * 2)
    if got is None:
        return
    _, _, pose = got
    col = _hsv(rng.uniform(0.07, 0.1), rng.uniform(0.35, 0.55), rng.uniform(0.5, 0.75))
    z = 0.0
    for _ in range(int(rng.integers(1, 3))):
        inst = b.new_instance(BOX)
        ww, dd = w * rng.uniform(0.8, 1.0), d * rng.uniform(0.8, 1.0)
        b.box(BOX, inst, M_BOXBOARD, pose, (rng.uniform(-0.03, 0.03), d / 2, z + h / 2), (ww, dd, h), col,
              np.clip(col * 1.25, 0, 1), yaw_offset=float(rng.uniform(-0.1, 0.1)))
        z += h
        h *= rng.uniform(0.6, 0.9)


def _table(lay: _Layout, pose: tuple | None = None, size: tuple | None = None, chairs: bool = True,
           cls: int = TABLE) -> None:
    rng, b = lay.rng, lay.b
    if size is None:
        size = (rng.uniform(1.0, 1.8), rng.uniform(0.7, 1.0), rng.uniform(0.72, 0.78))
    wdt, dep, hgt = size
    if pose is None:
        for _ in range(40):
            x = rng.uniform(1.2, lay.L - 1.2)
            y = rng.uniform(1.2, lay.W - 1.2)
            yaw = float(rng.choice([0.0, math.pi / 2]) + rng.uniform(-0.25, 0.25))
            fp = lay._fp_of((x, y, yaw), wdt + (1.0 if chairs else 0.0), dep + (1.0 if chairs else 0.0), 0.0)
            if lay.fp_free(fp, margin=0.2):
                pose = (x, y, yaw)
                break
        else:
            return
    fp = lay._fp_of(pose, wdt, dep, 0.0)
    if not lay.fp_free(fp, margin=0.02):
        return
    inst = lay.b.new_instance(cls)
    lay.footprints.append((*lay._fp_of(pose, wdt + (1.0 if chairs else 0.0), dep + (1.0 if chairs else 0.0), 0.0),
                           hgt))
    c1, c2 = _wood(rng)
    if cls == TABLE and rng.random() < 0.2:
        c1 = c2 = _hsv(0, 0, rng.uniform(0.2, 0.9))
    leg = rng.uniform(0.04, 0.07)
    b.box(cls, inst, M_WOOD, pose, (0, 0, hgt - 0.02), (wdt, dep, 0.04), c1, c2, prm=(rng.uniform(0, 1), 0, 0, 0))
    for sx in (-1, 1):
        for sy in (-1, 1):
            b.box(cls, inst, M_WOOD, pose, (sx * (wdt / 2 - leg), sy * (dep / 2 - leg), (hgt - 0.04) / 2),
                  (leg, leg, hgt - 0.04), c2, c2)
    lay.focus_at(pose, (0, 0, hgt), cls)
    _props(lay, pose, hgt, (wdt / 2, dep / 2), n_max=2 if chairs else 1)
    if not chairs:
        return
    chair_c = _hsv(rng.uniform(0, 1), rng.uniform(0.3, 0.85), rng.uniform(0.25, 0.8))
    if rng.random() < 0.3:
        chair_c = _hsv(0, 0, rng.uniform(0.1, 0.3))
    spots = [(0, -(dep / 2 + 0.3), 0.0), (0, dep / 2 + 0.3, math.pi)]
    if wdt > 1.3:
        spots = [(dx, y, a) for dx in (-wdt / 4, wdt / 4) for (_, y, a) in spots]
    spots += [(-(wdt / 2 + 0.3), 0, -math.pi / 2), (wdt / 2 + 0.3, 0, math.pi / 2)]
    k = int(rng.integers(2, len(spots) + 1))
    for j in rng.permutation(len(spots))[:k]:
        lx, ly, a = spots[j]
        cx, cy = np.array(pose[:2]) + _rot(pose[2])[:2, :2] @ np.array([lx, ly])
        _chair(lay, (float(cx), float(cy), pose[2] + a + rng.uniform(-0.3, 0.3)), chair_c)


def _chair(lay: _Layout, pose: tuple, colour: np.ndarray) -> None:
    rng, b = lay.rng, lay.b
    inst = b.new_instance(CHAIR)
    w, d, sh = rng.uniform(0.42, 0.5), rng.uniform(0.42, 0.5), rng.uniform(0.43, 0.48)
    mat = M_FABRIC if rng.random() < 0.5 else M_PLASTIC
    legc = np.array([0.2, 0.2, 0.22]) if rng.random() < 0.6 else _wood(rng)[1]
    b.box(CHAIR, inst, mat, pose, (0, 0, sh - 0.03), (w, d, 0.06), colour, colour * 0.8)
    # the back is on the side away from the table (local -y)
    b.box(CHAIR, inst, mat, pose, (0, -d / 2 + 0.03, sh + 0.25), (w, 0.05, 0.44), colour, colour * 0.8)
    for sx in (-1, 1):
        for sy in (-1, 1):
            b.box(CHAIR, inst, M_METAL, pose, (sx * (w / 2 - 0.03), sy * (d / 2 - 0.03), (sh - 0.06) / 2),
                  (0.035, 0.035, sh - 0.06), legc)


def _desk(lay: _Layout) -> None:
    rng, b = lay.rng, lay.b
    wdt, dep, hgt = rng.uniform(1.1, 1.6), rng.uniform(0.6, 0.75), rng.uniform(0.72, 0.76)
    got = lay.place_on_wall(wdt, dep + 0.6, hgt)
    if got is None:
        return
    w, s, pose = got
    inst = b.new_instance(DESK)
    c = [_hsv(0, 0, 0.93), _hsv(0, 0, 0.6), _hsv(0, 0, 0.18), _hsv(0.09, 0.3, 0.85)][rng.integers(4)]
    b.box(DESK, inst, M_LAMINATE, pose, (0, dep / 2, hgt - 0.015), (wdt, dep, 0.03), c)
    for side in (-1, 1):
        b.box(DESK, inst, M_LAMINATE, pose, (side * (wdt / 2 - 0.015), dep / 2, (hgt - 0.03) / 2),
              (0.03, dep, hgt - 0.03), c * 0.92)
    b.box(DESK, inst, M_LAMINATE, pose, (0, 0.1, hgt * 0.6), (wdt - 0.06, 0.02, hgt * 0.5), c * 0.9)
    lay.focus_at(pose, (0, dep / 2, hgt), DESK)
    _props(lay, lay.walls.pose(w, s - 0.1 * wdt, dep / 2), hgt, (wdt / 3, dep / 2 - 0.05), n_max=2)
    cc = _hsv(rng.uniform(0, 1), rng.uniform(0.2, 0.8), rng.uniform(0.15, 0.6))
    x, y, yaw = lay.walls.pose(w, s + rng.uniform(-0.2, 0.2), dep + 0.15)
    _chair(lay, (x, y, yaw + math.pi + rng.uniform(-0.4, 0.4)), cc)
    if rng.random() < 0.6:
        _lamp(lay, pose, table=True, base_z=hgt, local=(wdt / 2 - 0.2, dep - 0.2))


def _counter(lay: _Layout) -> None:
    rng, b = lay.rng, lay.b
    wdt, dep, hgt = rng.uniform(1.5, 3.0), rng.uniform(0.6, 0.65), rng.uniform(0.88, 0.92)
    got = lay.place_on_wall(wdt, dep, hgt)
    if got is None:
        return
    w, s, pose = got
    inst = b.new_instance(COUNTER)
    top = _hsv(rng.uniform(0, 1), rng.uniform(0, 0.2), rng.uniform(0.25, 0.8))
    b.box(COUNTER, inst, M_GRANITE, pose, (0, dep / 2, hgt - 0.02), (wdt, dep, 0.04), top, top * 0.5)
    ci = b.new_instance(CABINET)
    c1 = _hsv(rng.uniform(0, 1), rng.uniform(0.0, 0.3), rng.uniform(0.5, 0.95))
    b.box(CABINET, ci, M_CABINET, pose, (0, dep / 2 - 0.03, (hgt - 0.04) / 2 + 0.05), (wdt - 0.04, dep - 0.06,
          hgt - 0.14), c1, c1 * 0.55, prm=(max(1, round(wdt / 0.5)), 1, 0, 0))
    lay.focus_at(pose, (0, dep / 2, hgt), COUNTER)
    _props(lay, lay.walls.pose(w, s, dep / 2), hgt, (wdt / 2, dep / 2 - 0.05), n_max=3)


def _lamp(lay: _Layout, pose: tuple, table: bool, base_z: float = 0.0, local: tuple = (0.0, 0.0)) -> None:
    rng, b = lay.rng, lay.b
    inst = b.new_instance(LAMP)
    shade = _hsv(rng.uniform(0.05, 0.15), rng.uniform(0.1, 0.5), rng.uniform(0.85, 1.0))
    pole = np.array([0.3, 0.3, 0.3]) if rng.random() < 0.5 else np.array([0.75, 0.7, 0.6])
    h = rng.uniform(0.3, 0.45) if table else rng.uniform(1.4, 1.7)
    r = rng.uniform(0.1, 0.15) if table else rng.uniform(0.18, 0.25)
    lx, ly = local
    b.box(LAMP, inst, M_METAL, pose, (lx, ly, base_z + 0.01), (0.16, 0.16, 0.02), pole, sides=8)
    b.box(LAMP, inst, M_METAL, pose, (lx, ly, base_z + h / 2), (0.025, 0.025, h), pole, sides=6)
    b.box(LAMP, inst, M_SHADE, pose, (lx, ly, base_z + h), (2 * r, 2 * r, r * 1.3), shade, shade * 0.8, sides=12)
    lay.focus_at(pose, (lx, ly, base_z + h), LAMP)


def _floor_lamp(lay: _Layout) -> None:
    rng = lay.rng
    for _ in range(30):
        x, y = rng.uniform(0.35, lay.L - 0.35), rng.uniform(0.35, lay.W - 0.35)
        fp = (x - 0.2, y - 0.2, x + 0.2, y + 0.2)
        if lay.fp_free(fp):
            lay.footprints.append((*fp, 1.7))
            _lamp(lay, (x, y, 0.0), table=False)
            return


def _television(lay: _Layout) -> None:
    rng, b = lay.rng, lay.b
    wdt = rng.uniform(0.9, 1.4)
    hgt = wdt * 9 / 16
    base_z = None
    if rng.random() < 0.6:  # on a low cabinet (TV stand)
        got = _cabinet(lay, tall=False, width=max(wdt + 0.2, rng.uniform(1.2, 1.8)), height=rng.uniform(0.45, 0.6))
        if got is not None:
            w, s, pose, cw, dep, ch, _ = got
            base_z = ch
            y = dep * 0.5
            if not lay.walls.free(w, s - wdt / 2, s + wdt / 2, ch + 0.01, ch + hgt + 0.1, margin=0.0):
                base_z = None
            else:
                lay.walls.slots[w].append((s - wdt / 2, s + wdt / 2, ch, ch + hgt + 0.12))
    if base_z is None:
        z0 = rng.uniform(1.0, 1.3)
        got = lay.place_on_wall(wdt + 0.1, 0.08, hgt + 0.1, z0=z0 - 0.05, floor_object=False)
        if got is None:
            got = lay.place_on_wall(wdt + 0.1, 0.08, hgt + 0.1, z0=z0 - 0.05, floor_object=False, tries=200)
        if got is None:
            return
        w, s, pose = got
        y, zc = 0.04, z0 + hgt / 2
    else:
        zc = base_z + 0.08 + hgt / 2
    inst = b.new_instance(TELEVISION)
    bezel = _hsv(0, 0, rng.uniform(0.03, 0.12))
    b.box(TELEVISION, inst, M_BEZEL, pose, (0, y, zc), (wdt, 0.05, hgt), bezel)
    b.box(TELEVISION, inst, M_SCREEN, pose, (0, y + 0.026, zc), (wdt - 0.05, 0.004, hgt - 0.05),
          _hsv(rng.uniform(0, 1), rng.uniform(0.6, 1.0), 1.0), _hsv(rng.uniform(0, 1), rng.uniform(0.5, 1.0), 0.9),
          prm=(rng.integers(0, 3), rng.uniform(0, 1), rng.uniform(2, 6), 0))
    if base_z is not None:
        b.box(TELEVISION, inst, M_BEZEL, pose, (0, y, base_z + 0.04), (0.08, 0.04, 0.08), bezel)
        b.box(TELEVISION, inst, M_BEZEL, pose, (0, y, base_z + 0.005), (0.35, 0.2, 0.01), bezel)
    lay.focus_at(pose, (0, y + 0.05, zc), TELEVISION)


def _towel(lay: _Layout) -> None:
    rng, b = lay.rng, lay.b
    wdt, hgt = rng.uniform(0.5, 0.7), rng.uniform(0.75, 1.0)
    door = getattr(lay, "door", None)
    pose = None
    if door is not None and rng.random() < 0.4:  # over the door, on a hook rail
        w, s, dpose, dw, dh = door
        pose, y0, top = dpose, 0.05, min(dh - 0.15, 1.75)
    else:
        n = int(rng.integers(1, 3))
        top = rng.uniform(1.5, 1.75)
        got = lay.place_on_wall(n * (wdt + 0.08) + 0.1, 0.1, hgt + 0.1, z0=top - hgt - 0.02, floor_object=False,
                                tries=200)
        if got is None:
            return
        w, s, pose = got
        y0 = 0.035
    n = 1 if door is not None and pose is door[2] else n
    b.box(OTHERPROP, b.new_instance(OTHERPROP), M_METAL, pose, (0, y0 + 0.01, top + 0.02),
          (n * (wdt + 0.08) + 0.05, 0.025, 0.025), np.array([0.7, 0.7, 0.72]))
    for k in range(n):
        inst = b.new_instance(TOWEL)
        c = _hsv(rng.uniform(0, 1), rng.uniform(0.15, 0.5), rng.uniform(0.7, 0.97))
        x = (k - (n - 1) / 2) * (wdt + 0.08)
        b.box(TOWEL, inst, M_TOWEL, pose, (x, y0 + 0.01, top - hgt / 2), (wdt, 0.02, hgt), c,
              _hsv(rng.uniform(0, 1), rng.uniform(0.3, 0.7), rng.uniform(0.4, 0.8)),
              prm=(rng.uniform(0.05, 0.2), rng.uniform(0.03, 0.06), rng.integers(0, 3), 0))
        b.box(TOWEL, inst, M_TOWEL, pose, (x, y0 + 0.035, top - 0.1), (wdt, 0.02, 0.2), c, c, prm=(0, 0, 0, 0))
        lay.focus_at(pose, (x, y0 + 0.05, top - hgt / 2), TOWEL)


def build_room(seed: int, novel: Sequence[int] = (TELEVISION,)) -> Room:
    """Lay out a random room for ``seed`` containing exactly the novel classes in ``novel``."""
    rng = np.random.default_rng([int(seed), 0xC0FFEE])
    L, W, H = rng.uniform(4.5, 7.0), rng.uniform(4.0, 6.0), rng.uniform(2.6, 3.0)
    lay = _Layout(rng, L, W, H)
    wall_colour = _hsv(rng.uniform(0, 1), rng.uniform(0.03, 0.3), rng.uniform(0.6, 0.92))
    _shell(lay, wall_colour, int(rng.choice([M_PLANKS, M_PLANKS, M_TILES, M_CARPET])))
    _door(lay)
    for _ in range(int(rng.integers(1, 3))):
        _window(lay, curtains=bool(rng.random() < 0.6))
    # novel objects first so they always find space
    if TELEVISION in novel:
        _television(lay)
    if BOOKS in novel:
        _bookshelf(lay, books=True)
    if TOWEL in novel:
        _towel(lay)
    kind = rng.choice(["living", "bedroom", "office", "kitchen"])
    if kind == "living":
        _sofa(lay)
        if rng.random() < 0.5:
            _cabinet(lay)
        _floor_lamp(lay)
    elif kind == "bedroom":
        _bed(lay)
        _cabinet(lay, tall=True)
        if rng.random() < 0.5:
            _desk(lay)
    elif kind == "office":
        _desk(lay)
        if rng.random() < 0.6:
            _desk(lay)
        _wall_item(lay, WHITEBOARD)
        _cabinet(lay)
    else:
        _counter(lay)
        _cabinet(lay, tall=True)
    if BOOKS not in novel and rng.random() < 0.6:
        _bookshelf(lay, books=False)
    # a mix of everything else so that every room shows many classes
    extras = [_table, _cabinet, _shelves, _sofa, _desk, _counter, _bed, _floor_lamp, _boxes]
    for f in rng.permutation(len(extras))[: int(rng.integers(2, 5))]:
        extras[f](lay)
    if rng.random() < 0.5:
        _wall_item(lay, WHITEBOARD)
    for _ in range(int(rng.integers(1, 4))):
        _wall_item(lay, PICTURE)
    if rng.random() < 0.5:
        _shelves(lay)
    lights = np.array([[L * rng.uniform(0.3, 0.7), W * rng.uniform(0.3, 0.7), H - 0.2]])
    if L > 5.5:
        lights = np.array([[L * 0.3, W * rng.uniform(0.35, 0.65), H - 0.2], [L * 0.7, W * rng.uniform(0.35, 0.65),
                                                                              H - 0.2]])
    present = sorted({p.cls for p in lay.b.parts} & set(NOVEL_CLASS_IDS))
    warm = rng.random() < 0.6
    tint = _hsv(rng.uniform(0.07, 0.12) if warm else rng.uniform(0.55, 0.62), rng.uniform(0.0, 0.12), 1.0)
    return Room(np.array([L, W, H]), lay.b.parts, lay.b.objects, lights, lay.footprints, lay.focus, present,
                tint / tint.mean())


# ------------------------------------------------------------------------------------------ noise

def _hash(ix: np.ndarray, iy: np.ndarray, seed: np.ndarray) -> np.ndarray:
    """Integer lattice hash -> float32 in [0, 1) (wrapping uint32 arithmetic, deterministic)."""
    h = (ix.astype(np.uint32) * np.uint32(0x27D4EB2D)) ^ (iy.astype(np.uint32) * np.uint32(0x165667B1))
    h = h ^ (np.asarray(seed).astype(np.uint32) * np.uint32(0x9E3779B1))
    h ^= h >> np.uint32(15)
    h *= np.uint32(0x85EBCA77)
    h ^= h >> np.uint32(13)
    h *= np.uint32(0xC2B2AE3D)
    h ^= h >> np.uint32(16)
    return (h >> np.uint32(8)).astype(np.float32) * np.float32(1.0 / (1 << 24))


def _vnoise_exact(x: np.ndarray, y: np.ndarray, seed: np.ndarray, period: int = 0) -> np.ndarray:
    """Smooth value noise in [0, 1) on an integer lattice (periodic with ``period`` cells if > 0)."""
    fx, fy = np.floor(x), np.floor(y)
    tx, ty = (x - fx).astype(np.float32), (y - fy).astype(np.float32)
    tx = tx * tx * (3 - 2 * tx)
    ty = ty * ty * (3 - 2 * ty)
    ix, iy = fx.astype(np.int64), fy.astype(np.int64)
    ix1, iy1 = ix + 1, iy + 1
    if period:
        ix, iy, ix1, iy1 = ix % period, iy % period, ix1 % period, iy1 % period
    a, b2 = _hash(ix, iy, seed), _hash(ix1, iy, seed)
    c, d = _hash(ix, iy1, seed), _hash(ix1, iy1, seed)
    return (a + (b2 - a) * tx) * (1 - ty) + (c + (d - c) * tx) * ty


# Noise is looked up in precomputed periodic tables (TEX texels per lattice cell, PERIOD cells):
# one gather per call instead of four hashes, which makes texturing several times cheaper.
_TEX, _PERIOD = 32, 32
_SIZE = _TEX * _PERIOD
_TABLES: dict[int, np.ndarray] = {}


def _noise_table(octaves: int) -> np.ndarray:
    if octaves not in _TABLES:
        g = ((np.arange(_SIZE, dtype=np.float32) + 0.5) / _TEX).astype(np.float32)
        x, y = np.meshgrid(g, g)
        layers = [_vnoise_exact(x * 2**o, y * 2**o, np.int64(12345 + 7919 * o), _PERIOD * 2**o) for o in range(3)]
        for n in (1, 2, 3):
            amps = [0.5**o for o in range(n)]
            _TABLES[n] = (sum(a * lay for a, lay in zip(amps, layers)) / np.float32(sum(amps))).astype(np.float32).ravel()
    return _TABLES[octaves]


def _lookup(x: np.ndarray, y: np.ndarray, seed: np.ndarray, octaves: int) -> np.ndarray:
    s = np.asarray(seed, np.int64)
    ox = (s * 0x9E3779B1 >> 7) & (_SIZE - 1)
    oy = (s * 0x85EBCA77 >> 11) & (_SIZE - 1)
    ix = (np.floor(x * np.float32(_TEX)).astype(np.int64) + ox) & (_SIZE - 1)
    iy = (np.floor(y * np.float32(_TEX)).astype(np.int64) + oy) & (_SIZE - 1)
    return _noise_table(octaves)[iy * _SIZE + ix]


def _vnoise(x: np.ndarray, y: np.ndarray, seed: np.ndarray) -> np.ndarray:
    """Smooth value noise in [0, 1), about one cycle per unit (seeded, table lookup)."""
    return _lookup(x, y, seed, 1)


def _fbm(x: np.ndarray, y: np.ndarray, seed: np.ndarray, octaves: int = 3) -> np.ndarray:
    """Fractal (octave-summed) value noise in [0, 1), seeded, table lookup."""
    return _lookup(x, y, seed, octaves)


# ------------------------------------------------------------------------------------------ rendering

def intrinsics(width: int, height: int) -> np.ndarray:
    """ScanNet-like pinhole (fx = fy = 0.9 W, about 58 degrees horizontal field of view)."""
    f = 0.9 * width
    return np.array([[f, 0.0, (width - 1) / 2], [0.0, f, (height - 1) / 2], [0.0, 0.0, 1.0]])


class Renderer:
    """Ray-casts a :class:`Room`: labels, instances, depth (clean) and colour (shaded, noisy)."""

    def __init__(self, room: Room, width: int, height: int, threads: int = 0):
        import open3d as o3d

        self.room, self.width, self.height, self.threads = room, width, height, threads
        self.K = intrinsics(width, height)
        verts, tris, owner = [], [], []
        off = 0
        for i, p in enumerate(room.parts):
            v, t = _part_mesh(p)
            verts.append(v)
            tris.append(t + off)
            owner.append(np.full(len(t), i))
            off += len(v)
        self._o3d = o3d
        self.scene = o3d.t.geometry.RaycastingScene(nthreads=threads) if _accepts_nthreads(o3d) else \
            o3d.t.geometry.RaycastingScene()
        self.scene.add_triangles(o3d.core.Tensor(np.concatenate(verts).astype(np.float32)),
                                 o3d.core.Tensor(np.concatenate(tris).astype(np.uint32)))
        self.tri_part = np.concatenate(owner).astype(np.int32)
        P = room.parts
        self.p_cls = np.array([p.cls for p in P], np.uint16)
        self.p_inst = np.array([p.inst for p in P], np.uint16)
        self.p_mat = np.array([p.mat for p in P], np.int16)
        # packed per-part arrays so that each pixel needs one gather: geometry and material parameters
        self.p_geo = np.array([[*p.center, math.cos(p.yaw), math.sin(p.yaw), *p.size] for p in P], np.float32)
        look = np.array([[*p.c1, *p.c2, *p.prm] for p in P], np.float32)
        self.p_look_cols = [np.ascontiguousarray(look[:, k]) for k in range(look.shape[1])]
        self.p_geo_cols = [np.ascontiguousarray(self.p_geo[:, k]) for k in range(self.p_geo.shape[1])]
        self.p_seed = np.array([p.seed for p in P], np.int64)
        self.p_emit = np.array([EMISSIVE.get(p.mat, 0.0) for p in P], np.float32)
        self.p_glass = np.array([p.mat == M_WINDOW for p in P], bool)
        u, v = np.meshgrid(np.arange(width, dtype=np.float64), np.arange(height, dtype=np.float64))
        Kinv = np.linalg.inv(self.K)
        dc = np.stack([u.ravel(), v.ravel(), np.ones(u.size)], 1) @ Kinv.T
        self.dirs_cam = dc.astype(np.float32)
        self.inv_dir_norm = (1.0 / np.linalg.norm(dc, axis=1)).astype(np.float32)
        yy, xx = np.mgrid[0:height, 0:width]
        r2 = ((xx - width / 2) ** 2 + (yy - height / 2) ** 2) / ((width / 2) ** 2 + (height / 2) ** 2)
        self.vignette = (1.0 - 0.25 * r2).astype(np.float32).ravel()
        # display gamma as a lookup table on 12-bit linear values (cheaper than pow per pixel)
        cell = 6.0 * width / 320.0  # dropout blobs of ~6 px at 320x240
        self._px, self._py = xx / cell, yy / cell
        self.gamma_lut = (np.linspace(0, 1, 4096) ** (1 / 1.1) * 255 + 0.5).astype(np.uint8)

    # ---- geometry
    def cast(self, poses: np.ndarray) -> dict[str, np.ndarray]:
        """Cast all pixels of a batch of camera-to-world poses; arrays flattened per frame (B, H*W)."""
        B, N = len(poses), self.dirs_cam.shape[0]
        R = poses[:, :3, :3].astype(np.float32)
        rays = np.empty((B, N, 6), np.float32)
        np.matmul(self.dirs_cam[None], R.transpose(0, 2, 1), out=rays[:, :, 3:])
        rays[:, :, :3] = poses[:, None, :3, 3].astype(np.float32)
        ans = self.scene.cast_rays(self._o3d.core.Tensor.from_numpy(rays.reshape(-1, 6)), nthreads=self.threads)
        t = ans["t_hit"].numpy()
        prim = ans["primitive_ids"].numpy()
        nrm = ans["primitive_normals"].numpy()
        hit = np.isfinite(t)
        if hit.all():
            part = self.tri_part[prim]
        else:
            part = np.where(hit, self.tri_part[np.where(hit, prim, 0)], -1)
            t = np.where(hit, t, 0)
        return {"t": t.reshape(B, N), "part": part.reshape(B, N), "normal": nrm.reshape(B, N, 3),
                "dirs": rays[:, :, 3:].reshape(B, N, 3), "origin": poses[:, :3, 3]}

    # ---- appearance
    def _albedo(self, part: np.ndarray, pts: np.ndarray, nrm: np.ndarray) -> np.ndarray:
        """Albedo (N, 3) from per-part procedural materials evaluated in the part's own frame.

        Pixels are sorted by material once so that every material works on contiguous slices
        (fancy-index gathers/scatters per material were the dominant cost).
        """
        N = len(part)
        mats = self.p_mat[part]
        order = np.argsort(mats, kind="stable")
        ms = mats[order]
        part = part[order]
        pts = np.take(pts, order, axis=0)
        nrm = np.take(nrm, order, axis=0)
        gc = self.p_geo_cols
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
                _Ctx(self, part[sl], u[sl], v[sl], su[sl], sv[sl], front[sl], top[sl], ax[sl], lx[sl], ly[sl], lz[sl]))
        np.clip(out, 0, 1, out=out)
        rgb = np.empty_like(out)
        rgb[order] = out
        return rgb

    def render(self, poses: np.ndarray, rngs: Sequence[np.random.Generator], exposure: Sequence[float]) -> list[dict]:
        """Render a batch of frames; ``rngs`` (one per frame) drive the sensor noise."""
        g = self.cast(poses)
        B, N = g["t"].shape
        part = g["part"].reshape(-1)
        t = g["t"].reshape(-1)
        dirs = g["dirs"].reshape(-1, 3)
        nrm = g["normal"].reshape(-1, 3)
        dot = np.einsum("ij,ij->i", nrm, dirs)
        nrm = nrm * np.where(dot > 0, np.float32(-1), np.float32(1))[:, None]
        cos_inc = (np.abs(dot).reshape(B, N) * self.inv_dir_norm[None]).reshape(B, N)
        pts = dirs * t[:, None]
        pts.reshape(B, N, 3)[:] += g["origin"].astype(np.float32)[:, None, :]
        hit = part >= 0
        all_hit = bool(hit.all())
        hi = slice(None) if all_hit else np.nonzero(hit)[0]
        ph, nh, pp = (pts, nrm, part) if all_hit else (pts[hi], nrm[hi], part[hi])
        alb = self._albedo(pp, ph, nh)
        # Lambertian shading from the ceiling lights + ambient, mild distance falloff
        shade = np.full(len(pp), 0.38, np.float32)
        k = np.float32(0.75 / len(self.room.lights) ** 0.5)
        for lp in self.room.lights.astype(np.float32):
            ldir = lp - ph
            dist2 = np.einsum("ij,ij->i", ldir, ldir)
            lam = np.einsum("ij,ij->i", nh, ldir) / np.sqrt(dist2)
            shade += k * np.maximum(lam, 0) / (1.0 + 0.06 * dist2)
        # glossy bezel highlight (Blinn-Phong towards the camera)
        bez = np.nonzero(self.p_mat[pp] == M_BEZEL)[0]
        if len(bez):
            lp = self.room.lights[0].astype(np.float32)
            db = (dirs if all_hit else dirs[hi])[bez]
            vdir = -db / np.linalg.norm(db, axis=1, keepdims=True)
            ldir = lp - ph[bez]
            ldir /= np.linalg.norm(ldir, axis=1, keepdims=True)
            h = vdir + ldir
            h /= np.linalg.norm(h, axis=1, keepdims=True)
            spec = np.maximum(0, np.einsum("ij,ij->i", nh[bez], h)) ** 30
            alb[bez] += 0.5 * spec[:, None]
        emit = self.p_emit[pp]
        alb *= (shade * (1 - emit) + emit)[:, None]
        if all_hit:
            rgb = alb
        else:
            rgb = np.zeros((B * N, 3), np.float32)
            rgb[hi] = alb
        rgb = rgb.reshape(B, N, 3)
        rgb *= self.vignette[None, :, None]
        rgb *= self.room.tint.astype(np.float32)
        depth_z = t.reshape(B, N)
        pb_all = part.reshape(B, N)
        safe = np.maximum(pb_all, 0)
        glass = self.p_glass[safe] & (pb_all >= 0)
        labels_all = np.where(pb_all >= 0, self.p_cls[safe], 0).astype(np.uint16)
        inst_all = np.where(pb_all >= 0, self.p_inst[safe], 0).astype(np.uint16)
        out = []
        for b in range(B):
            rng = rngs[b]
            img = rgb[b] * np.float32(exposure[b] * 4095)
            img += rng.standard_normal(img.shape, dtype=np.float32) * np.float32(0.012 * 4095)
            np.clip(img, 0, 4095, out=img)
            color = self.gamma_lut[img.astype(np.int16)].reshape(self.height, self.width, 3)
            depth = self._depth_noise(depth_z[b], cos_inc[b], glass[b], rng)
            out.append({"color": color, "depth": depth,
                        "labels": labels_all[b].reshape(self.height, self.width),
                        "instances": inst_all[b].reshape(self.height, self.width)})
        return out

    def _depth_noise(self, z: np.ndarray, cos_inc: np.ndarray, glass: np.ndarray, rng: np.random.Generator
                     ) -> np.ndarray:
        """Kinect-like depth: sigma = 1.2 mm + 1.9 mm (z - 0.4)^2, holes, mm quantisation, range limits."""
        H, W = self.height, self.width
        z = z.reshape(H, W).astype(np.float32)
        sigma = 0.0012 + 0.0019 * (z - 0.4) ** 2
        d = z + rng.normal(0, 1, z.shape).astype(np.float32) * sigma
        bad = (z < MIN_RANGE_M) | (z > MAX_RANGE_M) | ~np.isfinite(z)
        # grazing angles: dropout probability rising below ~15 degrees incidence
        cinc = cos_inc.reshape(H, W)
        bad |= rng.random(z.shape) < np.clip((0.22 - cinc) / 0.15, 0, 1)
        # depth edges: the far side of a discontinuity loses its measurement (IR shadow) with p = 0.6
        dz = np.zeros_like(z)
        dz[:, 1:] = np.maximum(dz[:, 1:], z[:, 1:] - z[:, :-1])
        dz[:, :-1] = np.maximum(dz[:, :-1], z[:, :-1] - z[:, 1:])
        dz[1:, :] = np.maximum(dz[1:, :], z[1:, :] - z[:-1, :])
        dz[:-1, :] = np.maximum(dz[:-1, :], z[:-1, :] - z[1:, :])
        bad |= (dz > 0.04 + 0.03 * z) & (rng.random(z.shape) < 0.6)
        # glass lets the IR through: mostly invalid
        bad |= glass.reshape(H, W) & (rng.random(z.shape) < 0.7)
        # random blob dropouts (upsampled coarse noise), about 1-2 % of pixels
        off = rng.integers(0, 1 << 20, 3)
        blob = _vnoise_exact(self._px + off[0], self._py + off[1], np.int64(off[2]))
        bad |= blob > 0.93
        bad |= rng.random(z.shape) < 0.003
        d = np.round(d * 1000.0) / 1000.0
        bad |= (d < MIN_RANGE_M) | (d > MAX_RANGE_M)
        d[bad] = 0.0
        return d.astype(np.float32)


def _accepts_nthreads(o3d) -> bool:
    try:
        o3d.t.geometry.RaycastingScene(nthreads=1)
        return True
    except TypeError:
        return False


# ------------------------------------------------------------------------------------------ materials

class _Ctx:
    """Per-pixel inputs of one material: face coordinates plus per-part colours/parameters.

    Part parameters (``c1``, ``c2``, ``prm``, ``seed``) are gathered lazily, column by column, because
    most materials need only some of them and row gathers of wide arrays are slow.
    """

    def __init__(self, r: Renderer, part: np.ndarray, u, v, su, sv, front, top, ax, lx, ly, lz):
        self._r, self._part = r, part
        self.u, self.v, self.su, self.sv, self.front, self.top, self.ax = u, v, su, sv, front, top, ax
        self.lx, self.ly, self.lz = lx, ly, lz

    def _cols(self, lo: int, hi: int) -> np.ndarray:
        return np.stack([self._r.p_look_cols[k][self._part] for k in range(lo, hi)], 1)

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
        return self._r.p_seed[self._part]


def _mix(a: np.ndarray, b: np.ndarray, t: np.ndarray) -> np.ndarray:
    t = np.asarray(t, np.float32)[:, None]
    return a * (1 - t) + b * t



def _col(a: np.ndarray) -> np.ndarray:
    return np.asarray(a, np.float32)[:, None]


def _frac(x: np.ndarray) -> np.ndarray:
    return x - np.floor(x)


def _m_paint(c: _Ctx) -> np.ndarray:
    return c.c1 * _col(0.96 + 0.07 * _fbm(c.u * 2.5, c.v * 2.5, c.seed, 2))


def _m_ceil(c: _Ctx) -> np.ndarray:
    t = c.prm[:, 0]
    gu, gv = _frac(c.u / t), _frac(c.v / t)
    line = (np.minimum(gu, 1 - gu) * t < 0.006) | (np.minimum(gv, 1 - gv) * t < 0.006)
    return c.c1 * _col((0.97 + 0.04 * _vnoise(c.u * 30, c.v * 30, c.seed)) * np.where(line, 0.82, 1.0))


def _m_planks(c: _Ctx) -> np.ndarray:
    pw = c.prm[:, 0]
    swap = c.prm[:, 2] > 0.5
    a, b = np.where(swap, c.v, c.u), np.where(swap, c.u, c.v)
    k = np.floor(a / pw)
    bb = b + _hash(k.astype(np.int64), np.zeros_like(k, np.int64), c.seed) * 1.7
    plank_len = 1.2
    seg = np.floor(bb / plank_len)
    var = _hash(k.astype(np.int64), seg.astype(np.int64), c.seed + 3)
    grain = 0.5 + 0.5 * np.sin(a * 90.0 + 5.0 * _fbm(a * 3.0, bb * 0.6, c.seed, 2) * 6.0)
    base = _mix(c.c1, c.c2, 0.45 * var + 0.25 * grain)
    fa, fb = _frac(a / pw), _frac(bb / plank_len)
    seam = (np.minimum(fa, 1 - fa) * pw < 0.004) | (np.minimum(fb, 1 - fb) * plank_len < 0.003)
    return base * _col(np.where(seam, 0.5, 1.0))


def _m_tiles(c: _Ctx) -> np.ndarray:
    t = c.prm[:, 1]
    gu, gv = _frac(c.u / t), _frac(c.v / t)
    iu, iv = np.floor(c.u / t).astype(np.int64), np.floor(c.v / t).astype(np.int64)
    grout = (np.minimum(gu, 1 - gu) * t < 0.005) | (np.minimum(gv, 1 - gv) * t < 0.005)
    var = 0.92 + 0.1 * _hash(iu, iv, c.seed) + 0.06 * _vnoise(c.u * 25, c.v * 25, c.seed + 1)
    return np.where(grout[:, None], c.c2, c.c1 * _col(var))


def _m_carpet(c: _Ctx) -> np.ndarray:
    n = 0.82 + 0.3 * _vnoise(c.u * 120, c.v * 120, c.seed) + 0.12 * _fbm(c.u * 1.5, c.v * 1.5, c.seed + 5, 2)
    return c.c1 * _col(n)


def _m_wood(c: _Ctx) -> np.ndarray:
    w = _fbm(c.u * 1.2, c.v * 6.0, c.seed, 3)
    rings = _frac(c.v * 14.0 + c.u * 0.5 + 5.0 * w)
    t = np.clip(np.abs(rings - 0.5) * 2.2, 0, 1) ** 2
    base = _mix(c.c1, c.c2, 0.65 * t + 0.15 * _vnoise(c.u * 40, c.v * 200, c.seed + 2))
    return base


def _m_laminate(c: _Ctx) -> np.ndarray:
    return c.c1 * _col(0.97 + 0.05 * _vnoise(c.u * 40, c.v * 40, c.seed))


def _m_fabric(c: _Ctx) -> np.ndarray:
    fine = _vnoise(c.u * 140, c.v * 140, c.seed)
    weave = 0.5 + 0.5 * np.sin(c.u * 2 * np.pi * 60) * np.sin(c.v * 2 * np.pi * 60)
    mott = _fbm(c.u * 3, c.v * 3, c.seed + 9, 2)
    return _mix(c.c1, c.c2, 0.6 * mott) * _col(0.78 + 0.22 * fine + 0.1 * weave)


def _m_plastic(c: _Ctx) -> np.ndarray:
    return c.c1 * _col(0.97 + 0.04 * _vnoise(c.u * 15, c.v * 15, c.seed))


def _m_metal(c: _Ctx) -> np.ndarray:
    return c.c1 * _col(0.82 + 0.2 * _vnoise(c.u * 4, c.v * 80, c.seed))


def _m_cabinet(c: _Ctx) -> np.ndarray:
    n, rows = np.maximum(c.prm[:, 0], 1), np.maximum(c.prm[:, 1], 1)
    du, dv = c.u / c.su * n, c.v / c.sv * rows
    fu, fv = _frac(du), _frac(dv)
    wu, wv = c.su / n, c.sv / rows
    seam = (np.minimum(fu, 1 - fu) * wu < 0.006) | (np.minimum(fv, 1 - fv) * wv < 0.006)
    # a bar handle near the top of each door, on the side of the door nearer the middle
    hx = np.abs(fu - 0.5) * wu
    handle = (hx > wu * 0.5 - 0.07) & (hx < wu * 0.5 - 0.05) & (np.abs(fv - 0.8) * wv < 0.06)
    base = c.c1 * _col(0.96 + 0.05 * _vnoise(c.u * 20, c.v * 20, c.seed))
    base = np.where((seam & c.front)[:, None], c.c2, base)
    return np.where((handle & c.front)[:, None], np.float32([0.55, 0.55, 0.57]), base)


def _m_whiteboard(c: _Ctx) -> np.ndarray:
    edge = np.minimum(np.minimum(c.u, c.su - c.u), np.minimum(c.v, c.sv - c.v))
    out = c.c1 * _col(0.98 + 0.03 * _vnoise(c.u * 8, c.v * 8, c.seed))
    ink_cols = np.float32([[0.1, 0.2, 0.7], [0.75, 0.12, 0.1], [0.1, 0.1, 0.1], [0.1, 0.5, 0.2]])
    n = c.prm[:, 0]
    for k in range(4):
        kk = np.full(len(c.u), k, np.int64)
        y0 = 0.15 + 0.7 * _hash(kk, kk + 1, c.seed)
        x0, x1 = 0.1 + 0.35 * _hash(kk, kk + 2, c.seed), 0.5 + 0.4 * _hash(kk, kk + 3, c.seed)
        fr = 20 + 40 * _hash(kk, kk + 4, c.seed)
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
    n = _fbm(x * 3, y * 3, c.seed, 3)
    sky = _mix(np.stack([0.55 + 0.3 * h0, 0.7 + 0 * h0, 0.85 + 0 * h0], 1).astype(np.float32),
               np.float32([[0.95, 0.9, 0.8]]), y)
    ground = c.c2 * _col(0.6 + 0.6 * n)
    horizon = 0.35 + 0.25 * c.prm[:, 2] + 0.12 * (_fbm(x * 4, y * 0 + 3, c.seed + 1, 2) - 0.5)
    land = np.where((y < horizon)[:, None], ground, sky)
    blobs = _mix(c.c2, np.clip(1.0 - c.c2 * 0.8, 0, 1), (n > 0.5).astype(np.float32) * 0.8 + 0.2 * n)
    soft = _mix(c.c2 * 0.6, np.float32([[0.9, 0.85, 0.75]]), _fbm(x * 2, y * 2, c.seed + 4, 2))
    art = np.where((kind < 0.5)[:, None], land, np.where((kind < 1.5)[:, None], blobs, soft))
    inner = (edge > fw) & c.front
    return np.where(inner[:, None], art, c.c1 * _col(0.9 + 0.15 * _vnoise(c.u * 30, c.v * 30, c.seed)))


def _m_granite(c: _Ctx) -> np.ndarray:
    sp = _vnoise(c.u * 260, c.v * 260, c.seed)
    base = c.c1 * _col(0.85 + 0.25 * _fbm(c.u * 5, c.v * 5, c.seed + 1, 2))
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
    base = c.c1 * _col(0.94 + 0.08 * _fbm(c.u * 1.0, c.v * 12.0, c.seed, 2))
    return np.where(((groove_x | groove_y) & c.front)[:, None], c.c2, base)


def _m_window(c: _Ctx) -> np.ndarray:
    x, y = c.u / c.su, c.v / c.sv
    nv, nh = np.maximum(c.prm[:, 0], 1), np.maximum(c.prm[:, 1], 1)
    trees = y < 0.25 + 0.25 * _fbm(x * 6, y * 0 + 1, c.seed, 3)
    sky = _mix(c.c1, np.float32([[1.0, 1.0, 1.0]]), 1 - y)
    out = np.where(trees[:, None], c.c2 * _col(0.6 + 0.5 * _vnoise(c.u * 30, c.v * 30, c.seed)), sky)
    fu, fv = _frac(x * (nv + 1)), _frac(y * (nh + 1))
    bar = ((np.minimum(fu, 1 - fu) * c.su / (nv + 1) < 0.02) & (nv > 1)) | \
          ((np.minimum(fv, 1 - fv) * c.sv / (nh + 1) < 0.02) & (nh > 1))
    return np.where(bar[:, None], np.float32([0.93, 0.93, 0.93]), out)


def _m_curtain(c: _Ctx) -> np.ndarray:
    fold = np.sin(2 * np.pi * c.u / np.maximum(c.prm[:, 0], 0.05) + 2.0 * _fbm(c.u * 2, c.v * 0.5, c.seed, 2))
    fine = _vnoise(c.u * 100, c.v * 100, c.seed + 1)
    return c.c1 * _col(0.72 + 0.22 * fold * np.abs(fold) + 0.12 * fine)


def _m_shade(c: _Ctx) -> np.ndarray:
    return c.c1 * _col(0.9 + 0.12 * _vnoise(c.u * 30, c.v * 30, c.seed))


def _m_bezel(c: _Ctx) -> np.ndarray:
    return c.c1 * _col(0.9 + 0.2 * _vnoise(c.u * 10, c.v * 10, c.seed))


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
    n = _fbm(x * fr, y * fr * 0.6, c.seed, 3)
    hue = _frac(ph[:, None] + n[:, None] * 0.8 + np.float32([[0.0, 0.33, 0.66]]))
    movie = 0.5 + 0.5 * np.cos(2 * np.pi * hue)
    movie = movie * _col(0.5 + 0.7 * _vnoise(x * fr * 3, y * fr * 3, c.seed + 3))
    out = np.where((kind < 0.5)[:, None], shapes, np.where((kind < 1.5)[:, None], bars, movie))
    return np.clip(out, 0, 1)


def _m_book(c: _Ctx) -> np.ndarray:
    y = c.v / np.maximum(c.sv, 1e-3)
    band = (np.abs(y - c.prm[:, 0]) < 0.03) | (np.abs(y - c.prm[:, 1]) < 0.03)
    title = (c.prm[:, 2] > 0.5) & (np.abs(y - 0.5) < 0.12) & (np.abs(c.u / np.maximum(c.su, 1e-3) - 0.5) < 0.3)
    spine = np.where((band | title)[:, None], c.c2, c.c1 * _col(0.9 + 0.12 * _vnoise(c.u * 60, c.v * 60, c.seed)))
    pages = np.float32([0.92, 0.9, 0.82]) * _col(0.85 + 0.15 * (np.sin(c.lz * 3000) > 0))
    return np.where(c.front[:, None], spine, np.where((c.ax == 2)[:, None], pages, c.c1 * 0.85))


def _m_towel(c: _Ctx) -> np.ndarray:
    terry = 0.82 + 0.26 * _vnoise(c.u * 180, c.v * 180, c.seed)
    fold = 0.93 + 0.07 * np.sin(2 * np.pi * c.u / 0.12 + 2 * _fbm(c.u, c.v, c.seed + 1, 2))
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
    soft = _col(0.9 + 0.12 * _fbm(c.u * 4, c.v * 4, c.seed, 2))
    return np.where(blanket[:, None], pcol, c.c1) * soft


def _m_pillow(c: _Ctx) -> np.ndarray:
    x, y = c.u / np.maximum(c.su, 1e-3), c.v / np.maximum(c.sv, 1e-3)
    puff = 1.0 - 0.35 * ((x - 0.5) ** 2 + (y - 0.5) ** 2)
    return c.c1 * _col(puff * (0.92 + 0.1 * _vnoise(c.u * 90, c.v * 90, c.seed)))


def _m_boxboard(c: _Ctx) -> np.ndarray:
    """Cardboard: corrugation noise and a strip of tape over the top and front."""
    base = c.c1 * _col(0.9 + 0.12 * _vnoise(c.u * 60, c.v * 8, c.seed))
    tape = (np.abs(c.u - c.su / 2) < 0.025) & (c.top | (c.front & (c.v > c.sv - 0.08)))
    return np.where(tape[:, None], c.c2, base)


_MATERIALS = {
    M_PAINT: _m_paint, M_CEIL: _m_ceil, M_PLANKS: _m_planks, M_TILES: _m_tiles, M_CARPET: _m_carpet, M_WOOD: _m_wood,
    M_LAMINATE: _m_laminate, M_FABRIC: _m_fabric, M_PLASTIC: _m_plastic, M_METAL: _m_metal, M_CABINET: _m_cabinet,
    M_WHITEBOARD: _m_whiteboard, M_PICTURE: _m_picture, M_GRANITE: _m_granite, M_DOOR: _m_door,
    M_WINDOW: _m_window, M_CURTAIN: _m_curtain, M_SHADE: _m_shade, M_BEZEL: _m_bezel, M_SCREEN: _m_screen,
    M_BOOK: _m_book, M_TOWEL: _m_towel, M_SHEET: _m_sheet, M_PILLOW: _m_pillow, M_BOXBOARD: _m_boxboard,
}


# ------------------------------------------------------------------------------------------ trajectories

def _catmull(P: np.ndarray, s: np.ndarray, closed: bool) -> np.ndarray:
    """Uniform Catmull-Rom spline through the rows of P evaluated at parameters s (segment units)."""
    n = len(P)
    i = np.floor(s).astype(np.int64)
    t = (s - i)[:, None]
    if closed:
        idx = [(i - 1) % n, i % n, (i + 1) % n, (i + 2) % n]
    else:
        i = np.minimum(i, n - 2)
        t = (s - i)[:, None]
        idx = [np.clip(i - 1, 0, n - 1), i, np.clip(i + 1, 0, n - 1), np.clip(i + 2, 0, n - 1)]
    p0, p1, p2, p3 = (P[k] for k in idx)
    return 0.5 * (2 * p1 + (-p0 + p2) * t + (2 * p0 - 5 * p1 + 4 * p2 - p3) * t**2 + (-p0 + 3 * p1 - 3 * p2 + p3) * t**3)


def _spline_angle(a: np.ndarray, s: np.ndarray, closed: bool) -> np.ndarray:
    """Catmull-Rom through angles, each step taken the short way round (no seam for closed loops)."""
    steps = (np.diff(a) + np.pi) % (2 * np.pi) - np.pi
    u = np.concatenate([[a[0]], a[0] + np.cumsum(steps)])
    if not closed:
        return _catmull(u[:, None], s, False)[:, 0]
    close = (a[0] - u[-1] + np.pi) % (2 * np.pi) - np.pi
    turn = u[-1] + close - u[0]  # whole turns made by the loop
    ext = np.concatenate([[u[-1] - turn], u, [u[0] + turn, u[1] + turn]])
    return _catmull(ext[:, None], s + 1.0, False)[:, 0]


def look_at(position: np.ndarray, target: np.ndarray, roll: float = 0.0) -> np.ndarray:
    """Camera-to-world pose in the optical frame (z forward, x right, y down), world z up."""
    f = target - position
    f = f / np.linalg.norm(f)
    r = np.cross(f, [0.0, 0.0, 1.0])
    if np.linalg.norm(r) < 1e-6:
        r = np.array([1.0, 0.0, 0.0])
    r /= np.linalg.norm(r)
    d = np.cross(f, r)
    if roll:
        c, s = math.cos(roll), math.sin(roll)
        r, d = c * r + s * d, -s * r + c * d
    T = np.eye(4)
    T[:3, 0], T[:3, 1], T[:3, 2], T[:3, 3] = r, d, f, position
    return T


def _free(room: Room, p: np.ndarray, margin: float = 0.3) -> bool:
    L, W, _ = room.size
    if not (0.45 <= p[0] <= L - 0.45 and 0.45 <= p[1] <= W - 0.45):
        return False
    for x0, y0, x1, y1, top in room.footprints:
        if top > p[2] - 0.55 and x0 - margin < p[0] < x1 + margin and y0 - margin < p[1] < y1 + margin:
            return False
    return True


def make_trajectory(room: Room, rng: np.random.Generator, n_frames: int, kind: str) -> np.ndarray:
    """Smooth camera path (n x 4 x 4 camera-to-world) through free space looking at room content.

    ``orbit``: a closed loop around the room centre; ``wander``: an open path through random free spots.
    About half of the look-at targets are novel objects (when present) so they are seen often.
    """
    L, W, H = room.size
    best, best_bad = None, None
    for _attempt in range(12):
        if kind == "orbit":
            K = int(rng.integers(7, 11))
            th0, sense = rng.uniform(0, 2 * np.pi), rng.choice([-1.0, 1.0])
            pts = []
            for k in range(K):
                th = th0 + sense * 2 * np.pi * k / K + rng.uniform(-0.15, 0.15)
                for r in rng.permutation(np.linspace(0.35, 0.9, 8)):
                    p = np.array([L / 2 + r * (L / 2 - 0.45) * math.cos(th), W / 2 + r * (W / 2 - 0.45) * math.sin(th),
                                  rng.uniform(1.25, 1.6)])
                    if _free(room, p):
                        pts.append(p)
                        break
            closed = True
        else:
            K = int(rng.integers(6, 9))
            cand = []
            for _ in range(400):
                p = np.array([rng.uniform(0.45, L - 0.45), rng.uniform(0.45, W - 0.45), rng.uniform(1.2, 1.65)])
                if _free(room, p) and all(np.linalg.norm(p[:2] - q[:2]) > 1.0 for q in cand):
                    cand.append(p)
                if len(cand) >= K:
                    break
            pts = [cand.pop(int(rng.integers(len(cand))))] if cand else []
            while cand:  # greedy nearest-neighbour tour
                j = int(np.argmin([np.linalg.norm(q - pts[-1]) for q in cand]))
                pts.append(cand.pop(j))
            closed = False
        if len(pts) < 3:
            continue
        P = np.array(pts)
        nseg = len(P) if closed else len(P) - 1
        dense_s = np.linspace(0, nseg, 40 * nseg, endpoint=not closed)
        dense = _catmull(P, dense_s, closed)
        bad = sum(not _free(room, q, margin=0.15) for q in dense[::4])
        if best is None or bad < best_bad:
            best, best_bad = (P, closed, dense_s, dense), bad
        if bad == 0:
            break
    if best is None:  # degenerate room: a small circle in the middle
        a = np.linspace(0, 2 * np.pi, 8, endpoint=False)
        P = np.c_[L / 2 + 0.5 * np.cos(a), W / 2 + 0.5 * np.sin(a), np.full(8, 1.4)]
        closed, nseg = True, 8
        dense_s = np.linspace(0, nseg, 40 * nseg, endpoint=False)
        best = (P, closed, dense_s, _catmull(P, dense_s, closed))
    P, closed, dense_s, dense = best
    # arc-length parameterisation -> n frames at constant speed
    seg = np.linalg.norm(np.diff(dense, axis=0), axis=1)
    arc = np.concatenate([[0], np.cumsum(seg)])
    s_frames = np.interp(np.linspace(0, arc[-1], n_frames, endpoint=not closed), arc, dense_s)
    pos = _catmull(P, s_frames, closed)
    # targets: one per waypoint; novel objects get half of them (70 % with several novel classes),
    # cycling through the classes so that each is seen from several viewpoints
    novel_focus = [f for f in room.focus if f[1] in room.novel]
    other_focus = [f for f in room.focus if f[1] not in room.novel]
    novel_classes = sorted({c for _, c in novel_focus})
    pattern = (True, False) if len(novel_classes) <= 1 else (True, True, False)
    yaws, pitches, used = [], [], 0
    prev_yaw: float | None = None
    for k, p in enumerate(P):
        want_novel = bool(novel_focus) and (pattern[k % len(pattern)] or not other_focus)
        if want_novel:
            cls = novel_classes[used % len(novel_classes)]
            used += 1
            pool = [f for f in novel_focus if f[1] == cls]
        else:
            pool = other_focus
        # among targets at a sensible distance prefer small turns (hand-held scans pan smoothly)
        best_q, best_cost = None, np.inf
        for _, (q, _c) in enumerate(pool):
            dist = float(np.linalg.norm(q[:2] - p[:2]))
            if not 1.0 < dist < 4.5:
                continue
            yaw = math.atan2(q[1] - p[1], q[0] - p[0])
            turn = 0.0 if prev_yaw is None else abs((yaw - prev_yaw + math.pi) % (2 * math.pi) - math.pi)
            cost = turn + rng.uniform(0, 0.8)
            if cost < best_cost:
                best_q, best_cost = q, cost
        if best_q is None:
            best_q = pool[int(rng.integers(len(pool)))][0] if pool else np.array([L / 2, W / 2, 0.9])
            if np.linalg.norm(best_q[:2] - p[:2]) < 0.6:
                best_q = np.array([L - p[0], W - p[1], 0.9])
        q = best_q + rng.normal(0, 0.08, 3)
        h = max(float(np.linalg.norm(q[:2] - p[:2])), 0.3)
        yaw = math.atan2(q[1] - p[1], q[0] - p[0])
        yaws.append(yaw)
        # pitch between 50 degrees down and 25 degrees up, like a hand-held scan
        pitches.append(float(np.clip(math.atan2(q[2] - p[2], h), math.radians(-50), math.radians(25))))
        prev_yaw = yaw
    # view angles are splined (unwrapped yaw; the loop closes on a whole number of turns): smooth
    # turns, and the view never swings through the camera as interpolated target points can
    yaw_f = _spline_angle(np.array(yaws), s_frames, closed)
    pitch_f = _catmull(np.array(pitches)[:, None], s_frames, closed)[:, 0]
    fwd = np.c_[np.cos(pitch_f) * np.cos(yaw_f), np.cos(pitch_f) * np.sin(yaw_f), np.sin(pitch_f)]
    roll_ph, roll_f = rng.uniform(0, 2 * np.pi), rng.uniform(1, 3)
    poses = np.empty((n_frames, 4, 4))
    for i in range(n_frames):
        roll = 0.04 * math.sin(roll_ph + 2 * np.pi * roll_f * i / max(n_frames, 1))
        poses[i] = look_at(pos[i], pos[i] + fwd[i], roll)
    return poses


# ------------------------------------------------------------------------------------------ generation

def parse_novel(novel: Sequence[str | int] | str | int | None) -> list[int]:
    """Novel class names or ids -> sorted unique ids among television 25, books 23, towel 27."""
    if novel is None:
        return []
    if isinstance(novel, (str, int)):
        novel = [novel]
    out = set()
    for n in novel:
        i = int(n) if isinstance(n, int) or str(n).isdigit() else nyu40_id(str(n))
        if i not in NOVEL_CLASS_IDS:
            raise ValueError(f"novel class {n!r} is not one of "
                             + ", ".join(f"{class_name(k)} ({k})" for k in NOVEL_CLASS_IDS))
        out.add(i)
    return sorted(out)


def _threads(threads: int | None) -> int:
    if threads is not None:
        return int(threads)
    try:
        return int(os.environ.get("OMP_NUM_THREADS", "0"))
    except ValueError:
        return 0


def generate_scene(out_root: str | os.PathLike, seed: int, novel: Sequence[str | int] = ("television",),
                   n_frames: int = 300, width: int = 320, height: int = 240, trajectories: int = 2,
                   threads: int | None = None, batch: int = 8, jpeg_quality: int = 92,
                   overwrite: bool = False, pipeline: bool = True, workers: int | None = None) -> list[Path]:
    """Generate room ``seed`` and its trajectories as ScanNet export folders ``synth_<seed>_<kk>``.

    Returns the trajectory folders. Each is built under a temporary name and renamed when complete.
    ``threads``: Open3D ray-casting threads (default ``OMP_NUM_THREADS``, 0 = all). ``pipeline``
    encodes/writes frames in a background thread while the next batch renders. ``workers``: processes
    rendering trajectories in parallel (default: up to 2 for scenes big enough to repay the start-up).
    Output does not depend on ``threads``, ``batch``, ``pipeline`` or ``workers``.
    """
    out_root = Path(out_root)
    ids = parse_novel(novel)
    if n_frames < 1 or width < 8 or height < 8 or trajectories < 1 or batch < 1:
        raise ValueError(f"bad scene size: n_frames={n_frames} width={width} height={height} "
                         f"trajectories={trajectories} batch={batch}")
    room = build_room(seed, ids)
    missing = sorted(set(ids) - set(room.novel))
    if missing:
        raise RuntimeError(f"synth seed {seed}: could not place novel classes {missing} in the room")
    folders = [out_root / f"synth_{seed}_{traj:02d}" for traj in range(trajectories)]
    for folder in folders:
        if folder.exists() and not overwrite:
            raise FileExistsError(f"{folder} exists (pass overwrite=True / --overwrite to replace it)")
    nthreads = _threads(threads)
    if workers is None:
        big = n_frames * width * height >= 60 * 320 * 240
        workers = min(trajectories, 2, os.cpu_count() or 1) if big else 1
    jobs = [(folder, int(seed), ids, traj, n_frames, width, height, nthreads, batch, jpeg_quality, pipeline)
            for traj, folder in enumerate(folders)]
    if workers <= 1:
        for job in jobs:
            _render_trajectory(*job, room=room)
    else:
        import multiprocessing as mp
        from concurrent.futures import ProcessPoolExecutor

        per = max(1, (nthreads or (os.cpu_count() or 1)) // workers)
        jobs = [(*job[:7], per, *job[8:]) for job in jobs]
        with ProcessPoolExecutor(workers, mp_context=mp.get_context("spawn")) as ex:
            for f in [ex.submit(_render_trajectory, *job) for job in jobs]:
                f.result()
    return folders


def _render_trajectory(folder: Path, seed: int, ids: list[int], traj: int, n_frames: int, width: int, height: int,
                       threads: int, batch: int, jpeg_quality: int, pipeline: bool, room: Room | None = None) -> Path:
    """Render one trajectory of room ``seed`` into ``folder`` (a worker-process entry point too)."""
    room = build_room(seed, ids) if room is None else room
    renderer = Renderer(room, width, height, threads=threads)
    kind = "orbit" if traj % 2 == 0 else "wander"
    rng = np.random.default_rng([int(seed), 1, traj])
    poses = make_trajectory(room, rng, n_frames, kind)
    e_ph, e_f = rng.uniform(0, 2 * np.pi, 2), rng.uniform(0.5, 2.0, 2)
    tt = np.arange(n_frames) / max(n_frames, 1)
    exposure = 1.0 + 0.07 * np.sin(e_ph[0] + 2 * np.pi * e_f[0] * tt) + 0.04 * np.sin(e_ph[1] + 6 * np.pi * e_f[1] * tt)
    if folder.exists():
        shutil.rmtree(folder)
    tmp = begin_export(folder)
    stats = {c: [0, 0.0] for c in ids}
    hist = np.zeros(NUM_LABELS, np.int64)
    try:
        with ThreadPoolExecutor(1) as pool:
            pending = []
            for b0 in range(0, n_frames, batch):
                idx = list(range(b0, min(n_frames, b0 + batch)))
                rngs = [np.random.default_rng([int(seed), 2, traj, i]) for i in idx]
                outs = renderer.render(poses[idx], rngs, exposure[idx])
                for i, o in zip(idx, outs):
                    fr = Frame(index=i, stamp_ns=int(round(i * 1e9 / 30.0)), color=o["color"], depth=o["depth"],
                               pose=poses[i], K=renderer.K, labels=o["labels"], instances=o["instances"])
                    counts = np.bincount(o["labels"].ravel(), minlength=NUM_LABELS)[:NUM_LABELS]
                    hist += counts
                    for c in ids:
                        share = counts[c] / o["labels"].size
                        stats[c][0] += int(share >= 0.02)
                        stats[c][1] += float(share)
                    if pipeline:
                        pending.append(pool.submit(write_frame_files, tmp, fr, jpeg_quality))
                    else:
                        write_frame_files(tmp, fr, jpeg_quality)
                while len(pending) > 2 * batch:  # bounded queue: memory stays flat
                    pending.pop(0).result()
            for f in pending:
                f.result()
        meta = {
            "generator": "scim_ros.synth.generator", "generator_version": GENERATOR_VERSION, "seed": int(seed),
            "trajectory": traj, "trajectory_kind": kind, "role": "train" if traj == 0 else "new",
            "n_frames": n_frames, "width": width, "height": height,
            "novel_requested": ids, "novel_present": room.novel,
            "novel_names": [class_name(c) for c in room.novel],
            "novel_visibility": {str(c): {"frames_ge_2pct": stats[c][0] / n_frames,
                                          "mean_pixel_share": stats[c][1] / n_frames} for c in ids},
            "classes_present": [int(c) for c in np.nonzero(hist)[0] if c > 0],
            "pixel_share": {str(c): float(hist[c] / hist.sum()) for c in np.nonzero(hist)[0]},
            "room_size": [float(x) for x in room.size],
            "objects": room.objects,
        }
        (tmp / "scene_meta.json").write_text(json.dumps(meta, indent=1, default=_json_default))
        finish_export(tmp, folder, renderer.K, renderer.K, identity_label_map=True)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return folder


NUM_LABELS = 41


def _json_default(o):
    if isinstance(o, np.generic):
        return o.item()
    if isinstance(o, np.ndarray):
        return o.tolist()
    raise TypeError(f"not JSON serialisable: {type(o)}")


def cache_root() -> Path:
    """Root of the project cache: ``$SCIM_CACHE`` or ``<repo>/cache`` (gitignored)."""
    env = os.environ.get("SCIM_CACHE")
    return Path(env) if env else Path(__file__).resolve().parents[2] / "cache"


def cache_key(seed: int, novel: Sequence[str | int], n_frames: int, width: int, height: int,
              trajectories: int) -> str:
    ids = parse_novel(novel)
    nv = "-".join(str(i) for i in ids) or "none"
    return f"v{GENERATOR_VERSION}_s{int(seed)}_n{nv}_f{n_frames}_{width}x{height}_t{trajectories}"


def cached_scene(seed: int, novel: Sequence[str | int] = ("television",), n_frames: int = 300, width: int = 320,
                 height: int = 240, trajectories: int = 2, cache_dir: str | os.PathLike | None = None,
                 threads: int | None = None) -> list[Path]:
    """Trajectory folders of a synthetic scene, generated once into ``<cache>/synth/<key>``.

    ``cache_dir`` replaces ``<cache>/synth`` (default ``$SCIM_CACHE/synth`` or ``<repo>/cache/synth``).
    Safe for parallel callers: one generates under a lock into a temporary folder that is renamed
    when complete; the others wait on the lock and reuse it. A killed run leaves only a ``.tmp`` folder.
    """
    base = Path(cache_dir) if cache_dir is not None else cache_root() / "synth"
    key = cache_key(seed, novel, n_frames, width, height, trajectories)
    dest = base / key
    paths = [dest / f"synth_{int(seed)}_{t:02d}" for t in range(trajectories)]
    if (dest / "COMPLETE").is_file():
        return paths
    base.mkdir(parents=True, exist_ok=True)
    with open(base / f".{key}.lock", "a+") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)
        try:
            if (dest / "COMPLETE").is_file():
                return paths
            if dest.exists():  # left by an interrupted, older layout: not complete, rebuild
                shutil.rmtree(dest)
            tmp = Path(tempfile.mkdtemp(prefix=f".{key}.", suffix=".tmp", dir=base))
            try:
                generate_scene(tmp, seed, novel=novel, n_frames=n_frames, width=width, height=height,
                               trajectories=trajectories, threads=threads)
                (tmp / "COMPLETE").write_text(json.dumps({"key": key, "files": sum(1 for _ in tmp.rglob("*"))}))
                os.rename(tmp, dest)
            except BaseException:
                shutil.rmtree(tmp, ignore_errors=True)
                raise
        finally:
            fcntl.flock(lock, fcntl.LOCK_UN)
    return paths

