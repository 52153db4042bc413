"""The surface voxels as a PLY point cloud for viewers: colour by class (``classes.palette``),
normals, and label / uncertainty / weight / voxel id fields.

Written atomically (temp file in the same folder, then ``os.replace``).
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import open3d as o3d
import open3d.core as o3c

from scim_ros.data.atomic import atomic_path
from scim_ros.data.classes import palette
from scim_ros.mapping.surface import Surface

__all__ = ["write_ply"]


def write_ply(surface: Surface, path: str | os.PathLike, num_classes: int) -> Path:
    """Write ``surface`` to ``path`` (binary PLY); the palette covers ids ``0..num_classes``."""
    path = Path(path)
    s = surface
    pal = palette(max(256, num_classes + 1))
    pc = o3d.t.geometry.PointCloud(o3c.Tensor(s.points))
    pc.point.normals = o3c.Tensor(s.normals)
    pc.point.colors = o3c.Tensor(pal[s.labels.astype(np.int64)].astype(np.float32) / 255.0)
    pc.point.label = o3c.Tensor(s.labels.astype(np.int32)[:, None])
    pc.point.uncertainty = o3c.Tensor(s.uncertainty[:, None])
    pc.point.weight = o3c.Tensor(s.weight[:, None])
    pc.point.voxel_id = o3c.Tensor(s.voxel_ids.astype(np.int32)[:, None])  # PLY has no int64; ids < 2**31
    with atomic_path(path, ".tmp.ply") as tmp:
        if not o3d.t.io.write_point_cloud(str(tmp), pc, write_ascii=False):
            raise OSError(f"open3d could not write {path}")
    return path
