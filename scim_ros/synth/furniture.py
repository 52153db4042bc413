"""Furnishing a room: one builder per kind of object (shell, door, windows, cabinets, bed, sofa, tables and
chairs, desks, shelves, lamps, television, books, towels, props) and :func:`build_room`, which lays out a
whole room for a seed.

Each builder draws its size, colours and material parameters from the layout's generator, asks the
:class:`~scim_ros.synth.layout.Layout` for free space and adds boxes/prisms with a NYU40 class, an
instance id and a procedural material. The novel classes (television, books, towel) are placed first so
that a room always holds the ones asked for.
"""

from __future__ import annotations

import colorsys
import math
from collections.abc import Sequence

import numpy as np

from scim_ros.data.classes import NOVEL_CLASS_IDS
from scim_ros.synth.layout import Layout
from scim_ros.synth.materials import (
    M_BEZEL,
    M_BOOK,
    M_BOXBOARD,
    M_CABINET,
    M_CARPET,
    M_CEIL,
    M_CURTAIN,
    M_DOOR,
    M_FABRIC,
    M_GRANITE,
    M_LAMINATE,
    M_METAL,
    M_PAINT,
    M_PICTURE,
    M_PILLOW,
    M_PLANKS,
    M_PLASTIC,
    M_SCREEN,
    M_SHADE,
    M_SHEET,
    M_TILES,
    M_TOWEL,
    M_WHITEBOARD,
    M_WINDOW,
    M_WOOD,
)
from scim_ros.synth.room import Room, yaw_rotation

# NYU40 class ids of the parts
WALL, FLOOR, CABINET, BED, CHAIR, SOFA, TABLE, DOOR, WINDOW, BOOKSHELF = 1, 2, 3, 4, 5, 6, 7, 8, 9, 10
PICTURE, COUNTER, DESK, SHELVES, CURTAIN, PILLOW, CEILING, BOOKS = 11, 12, 14, 15, 16, 18, 22, 23
TELEVISION, TOWEL, WHITEBOARD, NIGHTSTAND, LAMP, OTHERPROP, BOX = 25, 27, 30, 32, 35, 40, 29


def _hsv(h: float, s: float, v: float) -> np.ndarray:
    return np.array(colorsys.hsv_to_rgb(h % 1.0, min(max(s, 0), 1), min(max(v, 0), 1)))


_WOODS = [(0.08, 0.55, 0.75), (0.07, 0.6, 0.55), (0.06, 0.65, 0.38), (0.09, 0.45, 0.85), (0.05, 0.55, 0.3)]


def _wood(rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    h, s, v = _WOODS[rng.integers(len(_WOODS))]
    h += rng.uniform(-0.01, 0.01)
    s *= rng.uniform(0.85, 1.1)
    v *= rng.uniform(0.85, 1.1)
    return _hsv(h, s, v), _hsv(h - 0.01, s * 1.1, v * 0.7)


def _fabric_colour(rng: np.random.Generator) -> np.ndarray:
    return _hsv(rng.uniform(0, 1), rng.uniform(0.25, 0.7), rng.uniform(0.3, 0.7))


def _shell(lay: Layout, wall_colour: np.ndarray, floor_mat: int) -> None:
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


def _door(lay: Layout) -> None:
    rng = lay.rng
    wdt, hgt = rng.uniform(0.8, 0.95), rng.uniform(2.0, 2.1)
    got = lay.place_on_wall(wdt + 0.2, 0.05, hgt + 0.1, floor_object=False)
    if got is None:
        return
    w, s, pose = got
    lay.footprints.append((*lay.footprint_of(pose, wdt + 0.3, 1.0, 0.5), 2.1))  # keep the swing area free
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


def _window(lay: Layout, curtains: bool) -> None:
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


def _wall_item(lay: Layout, cls: int) -> None:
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


def _cabinet(lay: Layout, tall: bool | None = None, width: float | None = None, height: float | None = None,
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


def _bookshelf(lay: Layout, books: bool) -> None:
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


def _shelves(lay: Layout) -> None:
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


def _sofa(lay: Layout) -> None:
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


def _bed(lay: Layout) -> None:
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
            fp = lay.footprint_of(pose2, 0.45, 0.4, 0.2)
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


def _props(lay: Layout, pose: tuple, top_z: float, half: tuple[float, float], n_max: int = 3) -> None:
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


def _boxes(lay: Layout) -> None:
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


def _table(lay: Layout, pose: tuple | None = None, size: tuple | None = None, chairs: bool = True,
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
            fp = lay.footprint_of((x, y, yaw), wdt + (1.0 if chairs else 0.0), dep + (1.0 if chairs else 0.0), 0.0)
            if lay.fp_free(fp, margin=0.2):
                pose = (x, y, yaw)
                break
        else:
            return
    fp = lay.footprint_of(pose, wdt, dep, 0.0)
    if not lay.fp_free(fp, margin=0.02):
        return
    inst = lay.b.new_instance(cls)
    lay.footprints.append((*lay.footprint_of(pose, wdt + (1.0 if chairs else 0.0), dep + (1.0 if chairs else 0.0), 0.0),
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
        cx, cy = np.array(pose[:2]) + yaw_rotation(pose[2])[:2, :2] @ np.array([lx, ly])
        _chair(lay, (float(cx), float(cy), pose[2] + a + rng.uniform(-0.3, 0.3)), chair_c)


def _chair(lay: Layout, pose: tuple, colour: np.ndarray) -> None:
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


def _desk(lay: Layout) -> None:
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


def _counter(lay: Layout) -> None:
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


def _lamp(lay: Layout, pose: tuple, table: bool, base_z: float = 0.0, local: tuple = (0.0, 0.0)) -> None:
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


def _floor_lamp(lay: Layout) -> None:
    rng = lay.rng
    for _ in range(30):
        x, y = rng.uniform(0.35, lay.L - 0.35), rng.uniform(0.35, lay.W - 0.35)
        fp = (x - 0.2, y - 0.2, x + 0.2, y + 0.2)
        if lay.fp_free(fp):
            lay.footprints.append((*fp, 1.7))
            _lamp(lay, (x, y, 0.0), table=False)
            return


def _television(lay: Layout) -> None:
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


def _towel(lay: Layout) -> None:
    rng, b = lay.rng, lay.b
    wdt, hgt = rng.uniform(0.5, 0.7), rng.uniform(0.75, 1.0)
    door = lay.door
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
    lay = Layout(rng, L, W, H)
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

