"""Placement bookkeeping for furnishing a room: which wall spans and floor areas are taken, the parts
placed so far, and the points the camera should look at.

The furniture builders ask :class:`Layout` for a free wall slot (``place_on_wall``) or check a floor
footprint (``fp_free``) before adding parts through :class:`PartBuilder`, so objects never overlap and
the camera planner later knows where the free space is.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np

from scim_ros.data.classes import class_name
from scim_ros.synth.room import Part, yaw_rotation


class PartBuilder:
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
        center = np.array([x, y, 0.0]) + yaw_rotation(yaw) @ np.asarray(local, dtype=float)
        p = Part(cls, inst, mat, center, np.asarray(size, dtype=float), yaw + yaw_offset, np.asarray(c1, float),
                 np.asarray(c1 if c2 is None else c2, float), int(self.rng.integers(1, 2**31 - 1)),
                 np.asarray(prm, dtype=float), sides)
        self.parts.append(p)
        return p


class Walls:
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


class Layout:
    """The room being furnished (size L x W x H): its walls, floor footprints, parts and camera targets."""

    def __init__(self, rng: np.random.Generator, L: float, W: float, H: float):
        self.rng, self.L, self.W, self.H = rng, L, W, H
        self.walls = Walls(L, W)
        self.footprints: list[tuple[float, float, float, float, float]] = []
        self.b = PartBuilder(rng)
        self.focus: list[tuple[np.ndarray, int]] = []
        self.door: tuple[int, float, tuple[float, float, float], float, float] | None = None  # wall, s, pose, w, h

    def footprint_of(self, pose: tuple[float, float, float], sx: float, sy: float, local_y: float) -> tuple:
        """Axis-aligned floor box (xmin, ymin, xmax, ymax) of an sx x sy object at ``local_y`` in front of ``pose``."""
        x, y, yaw = pose
        c = np.array([x, y]) + yaw_rotation(yaw)[:2, :2] @ np.array([0.0, local_y])
        R = np.abs(yaw_rotation(yaw)[:2, :2])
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
                fp = self.footprint_of(pose, width, depth, depth / 2)
                if not self.fp_free(fp):
                    continue
                self.footprints.append((*fp, z0 + height))
            self.walls.slots[w].append((s - width / 2, s + width / 2, z0, z0 + height))
            return w, s, pose
        return None

    def focus_at(self, pose: tuple, local: Sequence[float], cls: int) -> None:
        x, y, yaw = pose
        self.focus.append((np.array([x, y, 0.0]) + yaw_rotation(yaw) @ np.asarray(local, float), cls))

