"""A tiny exact test scene shared by the map and rendering tests: a box room with a table-sized box,
rendered with Open3D's ray caster, and a map integrated from an orbit around it."""

from __future__ import annotations

import numpy as np
import open3d as o3d

from scim_ros.mapping.semantic_map import SemanticMap

# ----------------------------------------------------------------------------------------------
# a tiny exact test scene: box room with a table-sized box, rendered with Open3D's ray caster
# ----------------------------------------------------------------------------------------------
ROOM = (4.0, 3.0, 2.5)  # x, y, z extent (m), floor at z = 0
LABEL_WALL, LABEL_FLOOR, LABEL_CEILING, LABEL_BOX = 1, 2, 22, 7


def _box_mesh(lo, hi, inward: bool) -> o3d.geometry.TriangleMesh:
    m = o3d.geometry.TriangleMesh.create_box(*(np.subtract(hi, lo)))
    m.translate(lo)
    if inward:
        m.triangles = o3d.utility.Vector3iVector(np.asarray(m.triangles)[:, ::-1].copy())
    return m


class BoxScene:
    """Room + box; ``frame(pose)`` gives exact z-depth and per-face labels."""

    def __init__(self) -> None:
        room = _box_mesh((0, 0, 0), ROOM, inward=True)
        box = _box_mesh((1.6, 1.1, 0.0), (2.4, 1.9, 0.75), inward=False)
        self.scene = o3d.t.geometry.RaycastingScene()
        self.room_id = self.scene.add_triangles(o3d.t.geometry.TriangleMesh.from_legacy(room))
        self.box_id = self.scene.add_triangles(o3d.t.geometry.TriangleMesh.from_legacy(box))
        tri = np.asarray(room.triangles)
        v = np.asarray(room.vertices)
        cz = v[tri][:, :, 2].mean(1)
        self.room_labels = np.where(cz < 1e-6, LABEL_FLOOR, np.where(cz > ROOM[2] - 1e-6, LABEL_CEILING, LABEL_WALL))

    def frame(self, pose: np.ndarray, K: np.ndarray, w: int, h: int) -> tuple[np.ndarray, np.ndarray]:
        u, v = np.meshgrid(np.arange(w), np.arange(h))
        dirs = np.stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], np.ones_like(u, float)], -1)
        dw = dirs.reshape(-1, 3) @ pose[:3, :3].T
        rays = np.concatenate([np.broadcast_to(pose[:3, 3], dw.shape), dw], 1).astype(np.float32)
        ans = self.scene.cast_rays(o3d.core.Tensor(rays))
        t = ans["t_hit"].numpy()
        geo = ans["geometry_ids"].numpy()
        prim = ans["primitive_ids"].numpy()
        ok = np.isfinite(t)
        depth = np.where(ok, t, 0).astype(np.float32).reshape(h, w)  # direction has z = 1: t is z-depth
        lab = np.zeros(t.shape, np.uint16)
        room = ok & (geo == self.room_id)
        lab[room] = self.room_labels[prim[room]]
        lab[ok & (geo == self.box_id)] = LABEL_BOX
        return depth, lab.reshape(h, w)


def look_at(eye, target, up=(0, 0, 1)) -> np.ndarray:
    """Camera-to-world pose of an optical frame (z forward, x right, y down)."""
    eye, target = np.asarray(eye, float), np.asarray(target, float)
    z = target - eye
    z /= np.linalg.norm(z)
    x = np.cross(z, up)
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    T = np.eye(4)
    T[:3, :3] = np.stack([x, y, z], 1)
    T[:3, 3] = eye
    return T


W, H = 160, 120
K_SMALL = np.array([[120.0, 0, 79.5], [0, 120.0, 59.5], [0, 0, 1]])


def orbit_poses(n: int = 12) -> list[np.ndarray]:
    poses = []
    for i in range(n):
        a = 2 * np.pi * i / n
        eye = (2.0 + 0.9 * np.cos(a), 1.5 + 0.7 * np.sin(a), 1.4 + 0.1 * np.sin(3 * a))
        poses.append(look_at(eye, (2.0 + 0.3 * np.cos(a + 2.5), 1.5 + 0.3 * np.sin(a + 2.5), 0.6)))
    return poses


_CACHE: dict = {}


def box_map(**kw) -> tuple[SemanticMap, BoxScene, list[np.ndarray]]:
    """A map of the box room integrated from ``orbit_poses`` with exact labels and uncertainty."""
    scene = BoxScene()
    poses = orbit_poses()
    m = SemanticMap(voxel_size=kw.pop("voxel_size", 0.05), **kw)
    for T in poses:
        d, lab = scene.frame(T, K_SMALL, W, H)
        unc = (lab.astype(np.float32) / 10.0)
        col = np.stack([lab * 9 % 255, lab * 31 % 255, lab * 57 % 255], -1).astype(np.uint8)
        m.integrate(d, K_SMALL, T, lab, unc, col)
    return m, scene, poses


def same_render(a, b) -> bool:
    return (np.array_equal(a.depth, b.depth) and np.array_equal(a.labels, b.labels)
            and np.array_equal(a.uncertainty, b.uncertainty, equal_nan=True)
            and np.array_equal(a.voxel_ids, b.voxel_ids))
