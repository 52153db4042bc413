"""Surface depth by marching cubes + Embree (render method ``"mesh"``, the default).

The map's zero-level surface is extracted once per map state by marching cubes
(``extract_triangle_mesh``, cached on the volume until it changes) and every pixel ray is
intersected with it in an Open3D ``RaycastingScene``.  Rays start at the camera, or at
``depth_min`` when a surface is that close, so the ray caster's near limit holds.
"""

from __future__ import annotations

import numpy as np
import open3d as o3d
import open3d.core as o3c
import torch

from scim_ros.mapping.volume import TsdfVolume

__all__ = ["mesh_cast", "pixel_rays"]


def _surface_scene(volume: TsdfVolume, wt: float) -> o3d.t.geometry.RaycastingScene | None:
    """The map's zero-level surface (marching cubes over voxels of weight >= ``wt``, in world
    coordinates) in an Embree scene; cached on the volume until the grid changes (``revision``),
    so rendering every pose of a finished map extracts it once.  None: no surface."""
    key = (volume.revision, wt)
    cache = volume.mesh_cache
    if cache is not None and cache[0] == key:
        return cache[1]
    # open3d keeps voxels of weight > threshold; ours are weight >= wt, and always observed (> 0)
    below = float(np.nextafter(np.float32(wt), np.float32(-np.inf))) if wt > 0 else 0.0
    with o3d.utility.VerbosityContextManager(o3d.utility.VerbosityLevel.Error):
        mesh = volume.grid.extract_triangle_mesh(below).to(o3c.Device("CPU:0"))
    scene = None
    if mesh.triangle.indices.shape[0] > 0:
        # the grid frame puts voxel i at i * voxel_size; the world has it at the cell centre
        verts = mesh.vertex.positions.to(o3c.float32) + 0.5 * volume.voxel_size
        scene = o3d.t.geometry.RaycastingScene()
        scene.add_triangles(verts, mesh.triangle.indices.to(o3c.uint32))
    volume.mesh_cache = (key, scene)
    return scene


def pixel_rays(K: np.ndarray, pose: np.ndarray, width: int, height: int) -> o3c.Tensor:
    """(H, W, 6) float32 world rays (origin, direction with camera z = 1, so t_hit is the depth)
    through the integer pixel centres, as ``pixel_voxels`` has them; open3d's helper puts
    pixel centres at ``u + 0.5``, hence the shifted principal point."""
    Kc = np.array(K, dtype=np.float64)
    Kc[0, 2] += 0.5
    Kc[1, 2] += 0.5
    return o3d.t.geometry.RaycastingScene.create_rays_pinhole(o3c.Tensor(Kc), o3c.Tensor(np.linalg.inv(pose)),
                                                              width, height)


def mesh_cast(volume: TsdfVolume, K: np.ndarray, pose: np.ndarray, width: int, height: int, wt: float,
              normals: bool) -> dict[str, torch.Tensor]:
    """First hit of each pixel ray (integer pixel centres, as ``pixel_voxels``) with the map's
    surface mesh within [depth_min, depth_max]: the same dict as ``raycast.raycast`` (depth = z)."""
    tdev = volume.tdev
    out = {"depth": torch.zeros((height, width), dtype=torch.float32, device=tdev),
           "normal": torch.zeros((height, width, 3) if normals else (height, width, 0), dtype=torch.float32,
                                 device=tdev)}
    scene = _surface_scene(volume, wt)
    if scene is None:
        return out
    rays = pixel_rays(K, pose, width, height)
    r = rays.numpy()  # a view
    # the ray caster starts at depth_min: surfaces closer are not seen.  A point at depth z lies
    # within z * max|direction| of the camera, so when the surface is farther than that for
    # z = depth_min no ray can hit it that close and the rays may start at the camera.
    reach = volume.depth_min * float(np.sqrt(1.0 + ((max(K[0, 2], width - 1 - K[0, 2]) / K[0, 0]) ** 2)
                                                  + ((max(K[1, 2], height - 1 - K[1, 2]) / K[1, 1]) ** 2)))
    near = float(scene.compute_distance(o3c.Tensor(pose[None, :3, 3].astype(np.float32))).numpy()[0])
    shift = 0.0
    if volume.depth_min > 0 and near < reach:
        r[..., :3] += volume.depth_min * r[..., 3:]
        shift = volume.depth_min
    ans = scene.cast_rays(rays, nthreads=int(o3d.utility.get_max_threads()))  # the call's thread limit
    z = torch.from_numpy(ans["t_hit"].numpy())
    if shift:
        z += shift
    z = torch.where((z >= volume.depth_min) & (z <= volume.depth_max), z, 0.0)  # inf: no hit
    out["depth"].copy_(z)
    if normals:
        R = torch.as_tensor(pose[:3, :3], dtype=torch.float32)
        n = torch.from_numpy(ans["primitive_normals"].numpy()) @ R  # world -> camera
        dirs = torch.from_numpy(r[..., 3:]) @ R  # camera frame
        flip = (n * dirs).sum(-1, keepdim=True) < 0  # open3d's convention: pointing into the surface
        out["normal"].copy_(torch.where(flip, -n, n) * (z > 0)[..., None])
    return out
