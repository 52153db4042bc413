"""Paper step 3: render the semantic map back into camera poses.

The depth of each pixel is the first zero crossing of the TSDF along its ray, found one of two
ways (``method``, default the map's ``render_method``):

* ``"mesh"`` (default, ``mesh_cast``): the map's zero-level surface is extracted once by marching
  cubes (cached until the map changes) and every ray is intersected with it by Embree.  Measured
  on 300 real 7-Scenes frames at 3 cm, 640x480, 2 threads (``bench/bench_mapping.py``): 39.8 ms
  per rendering in all (~23 ms of it the cast) vs 63.1 ms with Open3D's ray caster, median depth
  error against the measured depth 0.92 vs 1.26 cm, 98.6 % vs 99.85 % of the pixels hit
  (marching cubes needs all 8 corners of a cell observed); the first rendering of a map state,
  marching cubes included, 80-126 ms.
* ``"raycast"`` (``raycast``): Open3D's ``VoxelBlockGrid.ray_cast`` marching the TSDF directly.

Both feed the same voxel look-up (``pixel_voxels``: the cell that holds the hit point), so labels,
uncertainty and global voxel ids follow the same rules.  (Asking ``ray_cast`` for
``index``/``mask`` gives the same voxel but made the cast ~40% slower.)  The cast itself is most
of the time.

Invalid pixels (no surface hit): depth 0, label 0, uncertainty NaN, voxel id -1.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import open3d.core as o3c
import torch

from scim_ros.errors import MapInputError
from scim_ros.mapping.inputs import check_intrinsics, check_pose
from scim_ros.mapping.mesh_cast import mesh_cast
from scim_ros.mapping.pixel_voxels import pixel_values
from scim_ros.mapping.raycast import raycast
from scim_ros.mapping.tensors import to_o3d
from scim_ros.mapping.threads import check_thread_counts, thread_limits
from scim_ros.mapping.volume import TsdfVolume

__all__ = ["RENDER_METHODS", "Rendering", "frustum_blocks", "render"]

RENDER_METHODS = ("mesh", "raycast")


@dataclass
class Rendering:
    """The map seen from one camera (all H x W)."""

    depth: np.ndarray        # float32 metres (z), 0 = no hit
    labels: np.ndarray       # uint16 ids, 0 = no hit / no votes
    uncertainty: np.ndarray  # float32 voxel mean, NaN = no hit / no uncertainty
    voxel_ids: np.ndarray    # int64 global voxel ids (< 2**31, fits 32SC1), -1 = no hit
    normals: np.ndarray | None = None  # (H, W, 3) float32 camera frame, facing the camera; zeros = no hit

    @property
    def valid(self) -> np.ndarray:
        """Pixels where a surface was hit."""
        return self.voxel_ids >= 0

    def voxel_ids_int32(self) -> np.ndarray:
        """Ids as int32 for the ``/scim/render/voxel_ids`` 32SC1 image (lossless, see MAX_VOXEL_ID)."""
        return self.voxel_ids.astype(np.int32)


def _empty(width: int, height: int, normals: bool) -> Rendering:
    return Rendering(
        depth=np.zeros((height, width), np.float32), labels=np.zeros((height, width), np.uint16),
        uncertainty=np.full((height, width), np.nan, np.float32), voxel_ids=np.full((height, width), -1, np.int64),
        normals=np.zeros((height, width, 3), np.float32) if normals else None)


def frustum_blocks(volume: TsdfVolume, K: np.ndarray, pose: np.ndarray, width: int, height: int) -> o3c.Tensor:
    """Keys (n, 3) int32 of the allocated blocks whose bounding sphere touches the view frustum."""
    _, keys = volume.active()
    tdev = keys.device
    if keys.shape[0] == 0:
        return o3c.Tensor(np.zeros((0, 3), np.int32)).to(volume.device)
    bsize = volume.voxel_size * volume.block_resolution
    rad = bsize * math.sqrt(3) / 2
    E = np.linalg.inv(pose)
    R = torch.as_tensor(E[:3, :3], dtype=torch.float64, device=tdev)
    t = torch.as_tensor(E[:3, 3], dtype=torch.float64, device=tdev)
    c = ((keys.to(torch.float64) + 0.5) * bsize) @ R.T + t
    x, y, z = c[:, 0], c[:, 1], c[:, 2]
    keep = (z + rad > volume.depth_min) & (z - rad < volume.depth_max)
    fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
    for a, coord, sign in (((-0.5 - cx) / fx, x, 1.0), ((width - 0.5 - cx) / fx, x, -1.0),
                           ((-0.5 - cy) / fy, y, 1.0), ((height - 0.5 - cy) / fy, y, -1.0)):
        # inside half-space: sign * (coord - a z) >= 0, plane normal length sqrt(1 + a^2)
        keep &= sign * (coord - a * z) / math.sqrt(1 + a * a) >= -rad
    return to_o3d(keys[keep].to(torch.int32))


def render(volume: TsdfVolume, K: np.ndarray, pose: np.ndarray, width: int, height: int, *, method: str,
           weight_threshold: float, normals: bool = False, o3d_threads: int | None = None,
           torch_threads: int | None = None, fast: bool = True) -> Rendering:
    """Ray-cast ``volume`` into the camera ``K`` (3x3) at ``pose`` (4x4 camera-to-world).

    ``method`` ("mesh" or "raycast") picks how the surface depth is found (see the module
    docstring); the surface is the voxels of weight >= ``weight_threshold``.  ``o3d_threads`` /
    ``torch_threads`` are the thread counts for this call (None = leave the pools as they are).
    ``fast=False`` computes every pixel's voxel on the straightforward float64 path (same result;
    kept for checks and benchmarks).  ``SemanticMap.render`` fills these from the map's settings."""
    if method not in RENDER_METHODS:
        raise MapInputError(f"render method must be one of {RENDER_METHODS}, got {method!r}")
    check_thread_counts(o3d_threads, torch_threads)
    with thread_limits(torch_threads, o3d_threads):
        return _render(volume, K, pose, width, height, weight_threshold, normals, fast, method)


def _render(volume: TsdfVolume, K: np.ndarray, pose: np.ndarray, width: int, height: int,
            weight_threshold: float, normals: bool, fast: bool, method: str) -> Rendering:
    K = check_intrinsics(K)
    pose = check_pose(pose)
    if int(width) != width or int(height) != height or width < 1 or height < 1:
        raise MapInputError(f"render size must be positive integers, got {width} x {height}")
    width, height = int(width), int(height)
    blocks = frustum_blocks(volume, K, pose, width, height)
    if blocks.shape[0] == 0:
        return _empty(width, height, normals)
    wt = float(weight_threshold)
    if method == "mesh":
        full = mesh_cast(volume, K, pose, width, height, wt, normals)
    else:
        full = raycast(volume, blocks, K, pose, width, height, wt, normals)
    depth = full["depth"][:height, :width].contiguous()
    labels, ids, unc = pixel_values(volume, blocks, depth, K, pose, fast)
    ids = ids.view(height, width)
    invalid = ids < 0
    depth.masked_fill_(invalid, 0.0)
    nrm = None
    if normals:
        nt = -full["normal"][:height, :width]  # open3d's point into the surface; ours face the camera
        nrm = nt.masked_fill_(invalid[..., None], 0.0).cpu().numpy()
    return Rendering(
        depth=depth.cpu().numpy(),
        labels=labels.view(height, width).cpu().numpy().view(np.uint16),
        uncertainty=unc.view(height, width).cpu().numpy(),
        voxel_ids=ids.cpu().numpy(),
        normals=nrm,
    )
