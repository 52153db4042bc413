"""The room model shared by layout, rendering and camera paths: parts (boxes and prisms), the room record
and the triangle mesh of a part.

A room is nothing but a list of :class:`Part` plus what the camera planner needs (free-space footprints,
look-at targets, lights); keeping it in plain dataclasses lets the furniture builders, the renderer and the
trajectory planner work on it without knowing about each other.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np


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


def yaw_rotation(yaw: float) -> np.ndarray:
    """Rotation matrix (3 x 3) about the world z axis by ``yaw`` radians."""
    c, s = math.cos(yaw), math.sin(yaw)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def part_mesh(p: Part) -> tuple[np.ndarray, np.ndarray]:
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
    return v @ yaw_rotation(p.yaw).T + p.center, t

