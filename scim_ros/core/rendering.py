"""Paper step 3: render the semantic map back into camera poses.

Open3D's ``VoxelBlockGrid.ray_cast`` finds the first zero crossing along each pixel ray
(depth) and reports, for the hit point, the 8 voxels around it (``index`` / ``mask``).  Corner
0 of those is the voxel whose *cell* contains the hit point (the map stores voxel ``i`` at the
cell centre, see ``mapping``), i.e. the nearest voxel; label (argmax of its class counts),
uncertainty (its running mean) and the global voxel id come from that voxel.  Where corner 0
was never observed, the first observed corner is used.

Invalid pixels (no surface hit): depth 0, label 0, uncertainty NaN, voxel id -1.
``range_map_down_factor`` is always 8: this open3d build's kernel reads the range map at
``(x/8, y/8)`` whatever the factor, so other factors crash or hang.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Iterator
from dataclasses import dataclass

import numpy as np
import open3d as o3d
import open3d.core as o3c
import torch

from scim_ros.core.mapping import MapInputError, SemanticMap, _to_o3d, _to_torch, check_intrinsics, check_pose

__all__ = ["Rendering", "render", "render_many", "frustum_blocks"]


@dataclass
class Rendering:
    """The map seen from one camera (all H x W)."""

    depth: np.ndarray        # float32 metres (z), 0 = no hit
    labels: np.ndarray       # uint16 ids, 0 = no hit / no votes
    uncertainty: np.ndarray  # float32 voxel mean, NaN = no hit / no uncertainty
    voxel_ids: np.ndarray    # int64 global voxel ids (< 2**31, fits 32SC1), -1 = no hit
    normals: np.ndarray | None = None  # (H, W, 3) float32 camera frame, zeros = no hit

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


def frustum_blocks(smap: SemanticMap, K: np.ndarray, pose: np.ndarray, width: int, height: int) -> o3c.Tensor:
    """Keys (n, 3) int32 of the allocated blocks whose bounding sphere touches the view frustum."""
    _, keys = smap._active()
    tdev = keys.device
    if keys.shape[0] == 0:
        return o3c.Tensor(np.zeros((0, 3), np.int32)).to(smap.device)
    bsize = smap.voxel_size * smap.block_resolution
    rad = bsize * math.sqrt(3) / 2
    E = np.linalg.inv(pose)
    R = torch.as_tensor(E[:3, :3], dtype=torch.float64, device=tdev)
    t = torch.as_tensor(E[:3, 3], dtype=torch.float64, device=tdev)
    c = ((keys.to(torch.float64) + 0.5) * bsize) @ R.T + t
    x, y, z = c[:, 0], c[:, 1], c[:, 2]
    keep = (z + rad > smap.depth_min) & (z - rad < smap.depth_max)
    fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
    for a, coord, sign in (((-0.5 - cx) / fx, x, 1.0), ((width - 0.5 - cx) / fx, x, -1.0),
                           ((-0.5 - cy) / fy, y, 1.0), ((height - 0.5 - cy) / fy, y, -1.0)):
        # inside half-space: sign * (coord - a z) >= 0, plane normal length sqrt(1 + a^2)
        keep &= sign * (coord - a * z) / math.sqrt(1 + a * a) >= -rad
    return _to_o3d(keys[keep].to(torch.int32))


_FRAG = 16  # open3d's range-map fragment size (range-map pixels)
_DOWN = 8   # range_map_down_factor


def _needed_fragments(smap: SemanticMap, keys: torch.Tensor, K: np.ndarray, E: np.ndarray, w: int, h: int) -> int:
    """Range-map fragments open3d's ray_cast will need for these blocks (mirrors its pass 0)."""
    if keys.shape[0] == 0:
        return 0
    tdev = keys.device
    bsize = smap.voxel_size * smap.block_resolution
    off = torch.tensor([[i & 1, (i >> 1) & 1, (i >> 2) & 1] for i in range(8)], dtype=torch.float64, device=tdev)
    corners = (keys.to(torch.float64)[:, None, :] + off[None]) * bsize                     # (n, 8, 3)
    c = corners @ torch.as_tensor(E[:3, :3], dtype=torch.float64, device=tdev).T + torch.as_tensor(
        E[:3, 3], dtype=torch.float64, device=tdev)
    zc = c[..., 2]
    front = zc > 0
    zs = torch.where(front, zc, torch.ones_like(zc))
    u = (K[0, 0] * c[..., 0] / zs + K[0, 2]) / _DOWN
    v = (K[1, 1] * c[..., 1] / zs + K[1, 2]) / _DOWN
    hd, wd = h // _DOWN, w // _DOWN
    big = torch.full_like(u, 1e9)
    u_min = torch.minimum(torch.where(front, torch.floor(u), big).amin(1), torch.tensor(wd - 1.0)).clamp(min=0)
    v_min = torch.minimum(torch.where(front, torch.floor(v), big).amin(1), torch.tensor(hd - 1.0)).clamp(min=0)
    u_max = torch.maximum(torch.where(front, torch.ceil(u), -big).amax(1), torch.tensor(0.0)).clamp(max=wd - 1)
    v_max = torch.maximum(torch.where(front, torch.ceil(v), -big).amax(1), torch.tensor(0.0)).clamp(max=hd - 1)
    z_min = torch.minimum(torch.where(front, zc, big).amin(1), torch.tensor(smap.depth_max))
    z_max = torch.maximum(torch.where(front, zc, -big).amax(1), torch.tensor(smap.depth_min))
    ok = (v_min < v_max) & (u_min < u_max) & (z_min < z_max)
    f = torch.ceil((v_max - v_min + 1) / _FRAG) * torch.ceil((u_max - u_min + 1) / _FRAG)
    return int(f[ok].sum())


def _ensure_fragments(smap: SemanticMap, needed: int) -> None:
    """Grow open3d's range-map fragment buffer *before* a ray cast needs it.

    In this open3d build a ray cast whose fragments overflow the grid's (persistent) buffer
    reallocates it but renders an incomplete range map that one time (holes in the depth, and
    renders that depend on the call history).  A throw-away ray cast of many copies of one block
    (4 fragments each) grows the buffer; later casts that fit are complete and deterministic.
    """
    have = getattr(smap, "_frag_capacity", 0)
    if needed < 0.8 * have:
        return
    target = 2 * needed + 4096
    copies = -(-target // 4)
    S = 256  # 32 x 32 range-map pixels: 2 x 2 fragments per copy of block (0, 0, 1)
    keys = o3c.Tensor(np.tile(np.array([[0, 0, 1]], np.int32), (copies, 1))).to(smap.device)
    Kf = o3c.Tensor(np.array([[S, 0, 0], [0, S, 0], [0, 0, 1.0]]))
    with o3d.utility.VerbosityContextManager(o3d.utility.VerbosityLevel.Error):
        smap.grid.ray_cast(keys, Kf, o3c.Tensor(np.eye(4)), S, S, ["depth"], 1.0, 0.01, 100.0, 1.0, 1.0, _DOWN)
    smap._frag_capacity = copies * 4


def render(smap: SemanticMap, K: np.ndarray, pose: np.ndarray, width: int, height: int, *,
           weight_threshold: float | None = None, normals: bool = False) -> Rendering:
    """Ray-cast ``smap`` into the camera ``K`` (3x3) at ``pose`` (4x4 camera-to-world)."""
    K = check_intrinsics(K)
    pose = check_pose(pose)
    if int(width) != width or int(height) != height or width < 1 or height < 1:
        raise MapInputError(f"render size must be positive integers, got {width} x {height}")
    width, height = int(width), int(height)
    blocks = frustum_blocks(smap, K, pose, width, height)
    if blocks.shape[0] == 0:
        return _empty(width, height, normals)
    E = np.linalg.inv(pose)
    _ensure_fragments(smap, _needed_fragments(smap, _to_torch(blocks), K, E, width, height))
    wt = smap.render_weight_threshold if weight_threshold is None else float(weight_threshold)
    attrs = ["depth", "index", "mask"] + (["normal"] if normals else [])
    with o3d.utility.VerbosityContextManager(o3d.utility.VerbosityLevel.Error):
        out = smap.grid.ray_cast(blocks, o3c.Tensor(K), o3c.Tensor(E), width, height, attrs,
                                 1.0, smap.depth_min, smap.depth_max, wt, smap.trunc_voxels, 8)
    depth = _to_torch(out["depth"]).reshape(height, width).clone()
    index = _to_torch(out["index"]).reshape(-1, 8)
    mask = _to_torch(out["mask"]).reshape(-1, 8)
    hit = (depth.reshape(-1) > 0) & mask.any(dim=1)
    corner = torch.argmax(mask.to(torch.uint8), dim=1)  # first observed corner; 0 = the nearest voxel
    lin = torch.gather(index, 1, corner[:, None]).squeeze(1)
    hit_idx = hit.nonzero().squeeze(1)
    lin_hit = lin[hit_idx]
    labels_hit, _, unc_hit = smap.lookup(lin_hit)
    ids_hit = smap.linear_to_ids(lin_hit)
    n = height * width
    tdev = depth.device
    labels = torch.zeros(n, dtype=torch.int64, device=tdev)
    unc = torch.full((n,), float("nan"), dtype=torch.float32, device=tdev)
    ids = torch.full((n,), -1, dtype=torch.int64, device=tdev)
    labels[hit_idx] = labels_hit
    unc[hit_idx] = unc_hit
    ids[hit_idx] = ids_hit
    depth = torch.where(hit.reshape(height, width), depth, torch.zeros_like(depth))
    nrm = None
    if normals:
        nt = _to_torch(out["normal"]).reshape(height, width, 3)
        nrm = torch.where(hit.reshape(height, width, 1), nt, torch.zeros_like(nt)).cpu().numpy().astype(np.float32)
    return Rendering(
        depth=depth.cpu().numpy().astype(np.float32),
        labels=labels.reshape(height, width).cpu().numpy().astype(np.uint16),
        uncertainty=unc.reshape(height, width).cpu().numpy(),
        voxel_ids=ids.reshape(height, width).cpu().numpy(),
        normals=nrm,
    )


def render_many(smap: SemanticMap, K: np.ndarray, poses: Iterable[np.ndarray], width: int, height: int,
                **kwargs) -> Iterator[Rendering]:
    """Render every pose in turn (the finalize step: one rendering per recorded frame)."""
    for pose in poses:
        yield render(smap, K, pose, width, height, **kwargs)
