"""Fusing one RGB-D frame into the volume: block allocation (bounded by ``block_count``, optionally
clearing blocks beyond ``clear_radius``), then one vectorised torch pass over the frame's voxels
for TSDF, weight and colour and for the semantic votes (``semantics.fuse``).

Open3D's own ``VoxelBlockGrid.integrate`` is not used: it grows the hash map behind the uid table
and would put voxel ``i`` at ``i * voxel_size``; here the frame is integrated in a frame shifted by
half a voxel, so voxel ``i`` holds the field at its cell centre (see ``semantic_map``).
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np
import open3d as o3d
import open3d.core as o3c
import torch

from scim_ros.errors import MapError, MapFullError
from scim_ros.mapping import semantics
from scim_ros.mapping.inputs import check_frame
from scim_ros.mapping.tensors import from_numpy, gather, scatter_, to_o3d, to_torch
from scim_ros.mapping.volume import TsdfVolume
from scim_ros.mapping.voxels import MAX_VOXEL_ID

__all__ = ["MapCounters", "integrate"]


@dataclass
class MapCounters:
    """What integration counted over the map's life (saved with the map, ``extra`` excepted)."""

    frames_integrated: int = 0
    frames_rejected: int = 0
    invalid_depth_pixels: int = 0
    dropped_nonfinite_uncertainty: int = 0
    label_votes: int = 0
    blocks_cleared: int = 0
    last_integrate_ms: float = 0.0
    last_semantic_ms: float = 0.0
    extra: dict = field(default_factory=dict)


def integrate(volume: TsdfVolume, counters: MapCounters, depth: np.ndarray, K: np.ndarray, pose: np.ndarray,
              labels: np.ndarray | None, uncertainty: np.ndarray | None, color: np.ndarray | None, *,
              clear_radius: float | None, semantic_band_voxels: float | None) -> None:
    """Fuse one frame (depth m, 3x3 K, 4x4 camera-to-world pose, optional labels/uncertainty/colour).

    Raises ``MapInputError`` / ``MapFullError`` (counted as rejected) without touching the volume."""
    t0 = time.perf_counter()
    try:
        d, K, pose, labels, uncertainty, color, n_bad = check_frame(
            depth, K, pose, labels, uncertainty, color, num_classes=volume.num_classes,
            depth_min=volume.depth_min, depth_max=volume.depth_max)
        Kt, E, E_np = _shifted(volume, K, pose)
        dev = volume.device
        dimg = o3d.t.geometry.Image(o3c.Tensor(d).to(dev))
        hm = volume.grid.hashmap()
        bc = _frame_blocks(volume, dimg, Kt, E, d, K, E_np)
        far = None
        if clear_radius is not None:
            # the map keeps only blocks within the radius: drop the others, integrate none beyond
            bc = _within_radius(volume, bc, pose, clear_radius)
            far = _far_blocks(volume, pose, clear_radius)
        n_far = 0 if far is None else int(far.shape[0])
        n_new = 0
        if bc.shape[0] > 0:
            _, found = hm.find(bc)
            new_keys = bc[found.logical_not()]
            n_new = int(new_keys.shape[0])
        need = int(hm.size()) - n_far + n_new
        if need > volume.block_count:
            raise MapFullError(
                f"semantic map is full: this frame needs {need} voxel blocks but block_count = "
                f"{volume.block_count} ({volume.block_count * volume.bytes_per_block() / 1e6:.0f} MB); "
                "construct SemanticMap with a larger block_count or set clear_radius")
        if volume.next_uid + n_new > (MAX_VOXEL_ID + 1) // volume.res3:
            raise MapFullError("voxel id space (int32) exhausted: too many blocks allocated over the map's life")
    except MapError:
        counters.frames_rejected += 1
        raise
    # ---- from here on the frame is accepted and the grid is modified
    if n_far:
        hm.erase(far)
        counters.blocks_cleared += n_far
    if n_new:
        volume.ensure_capacity(int(hm.size()) + n_new)
        volume.activate(new_keys)
    volume.sync_uids()  # open3d may have grown the map by itself
    sem_s = 0.0
    if bc.shape[0] > 0:
        sem_s = _fuse_frame(volume, counters, bc, d, K, E_np, labels, uncertainty, color, semantic_band_voxels)
    t2 = time.perf_counter()
    volume.revision += 1
    counters.frames_integrated += 1
    counters.invalid_depth_pixels += n_bad
    counters.last_integrate_ms = (t2 - t0) * 1e3
    counters.last_semantic_ms = sem_s * 1e3


def _shifted(volume: TsdfVolume, K: np.ndarray, pose: np.ndarray) -> tuple[o3c.Tensor, o3c.Tensor, np.ndarray]:
    """Intrinsic and grid-frame extrinsic: grid coordinate ``i * voxel_size`` is world
    ``(i + 0.5) * voxel_size`` (cell centres, as the ray caster samples them)."""
    shift = np.eye(4)
    shift[:3, 3] = 0.5 * volume.voxel_size
    E = np.linalg.inv(pose) @ shift  # grid frame -> camera
    return o3c.Tensor(K), o3c.Tensor(E), E


def _frame_blocks(volume: TsdfVolume, dimg: o3d.t.geometry.Image, Kt: o3c.Tensor, E: o3c.Tensor, d: np.ndarray,
                  K: np.ndarray, E_np: np.ndarray) -> o3c.Tensor:
    """Block coordinates within the truncation band of the frame's depth. Open3D looks at every 4th pixel
    of every 4th row only and aborts when none of those is valid (depth valid on alternate rows or
    columns, NaN rows of a 32FC1 image): then the blocks come from every valid pixel instead."""
    try:
        return volume.grid.compute_unique_block_coordinates(dimg, Kt, E, 1.0, volume.depth_max, volume.trunc_voxels)
    except RuntimeError as exc:
        if "No block is touched" not in str(exc):
            raise
    return _blocks_of_valid_pixels(volume, d, K, E_np)


def _blocks_of_valid_pixels(volume: TsdfVolume, d: np.ndarray, K: np.ndarray, E: np.ndarray) -> o3c.Tensor:
    """Unique block coordinates (int32, N x 3) of points along the ray of every valid pixel, from
    depth - truncation to depth + truncation in steps of half a block (grid frame, as Open3D's)."""
    tdev = volume.tdev
    v, u = np.nonzero(d > 0)
    z = torch.from_numpy(d[v, u].astype(np.float64)).to(tdev)
    fx, fy, cx, cy = float(K[0, 0]), float(K[1, 1]), float(K[0, 2]), float(K[1, 2])
    ray = torch.stack([(torch.from_numpy(u.astype(np.float64)).to(tdev) - cx) / fx,
                       (torch.from_numpy(v.astype(np.float64)).to(tdev) - cy) / fy,
                       torch.ones_like(z)], dim=1)                                    # (P, 3), z = 1
    bsize = volume.voxel_size * volume.block_resolution
    lo = torch.clamp(z - volume.trunc, min=1e-6)
    hi = torch.clamp(z + volume.trunc, max=volume.depth_max)
    steps = int(np.ceil(2 * volume.trunc / (0.5 * bsize))) + 1
    frac = torch.linspace(0.0, 1.0, steps, dtype=torch.float64, device=tdev)
    t = lo[:, None] + (hi - lo)[:, None] * frac[None, :]                                 # (P, S)
    cam = (ray[:, None, :] * t[:, :, None]).reshape(-1, 3)
    R = torch.as_tensor(E[:3, :3], dtype=torch.float64, device=tdev)
    tr = torch.as_tensor(E[:3, 3], dtype=torch.float64, device=tdev)
    grid = (cam - tr) @ R                                                               # R^T (cam - t), row-wise
    keys = torch.unique(torch.floor(grid / bsize).to(torch.int32), dim=0)
    return to_o3d(keys.contiguous())


def _within_radius(volume: TsdfVolume, bc: o3c.Tensor, pose: np.ndarray, radius: float) -> o3c.Tensor:
    if bc.shape[0] == 0:
        return bc
    keys = to_torch(bc).to(torch.float64)
    bsize = volume.voxel_size * volume.block_resolution
    cam = torch.as_tensor(pose[:3, 3], dtype=torch.float64, device=volume.tdev)
    near = torch.linalg.norm((keys + 0.5) * bsize - cam, dim=1) <= radius
    return to_o3d(to_torch(bc)[near].clone())


def _far_blocks(volume: TsdfVolume, pose: np.ndarray, radius: float) -> o3c.Tensor | None:
    hm = volume.grid.hashmap()
    if hm.size() == 0:
        return None
    keys = to_torch(hm.key_tensor()[hm.active_buf_indices().to(o3c.int64)]).to(torch.float64)
    bsize = volume.voxel_size * volume.block_resolution
    centres = (keys + 0.5) * bsize
    cam = torch.as_tensor(pose[:3, 3], dtype=torch.float64, device=volume.tdev)
    far = torch.linalg.norm(centres - cam, dim=1) > radius
    if not bool(far.any()):
        return None
    return to_o3d(keys[far].round().to(torch.int32))


def _fuse_frame(volume: TsdfVolume, counters: MapCounters, bc: o3c.Tensor, d: np.ndarray, K: np.ndarray,
                E: np.ndarray, labels: np.ndarray | None, uncertainty: np.ndarray | None,
                color: np.ndarray | None, semantic_band_voxels: float | None) -> float:
    """One vectorised pass over the voxels of the frame's blocks: TSDF, weight and colour
    (as Open3D's integrator: projective sdf, truncated, running mean) and the semantic votes.
    Returns the seconds spent on the semantic part.

    Vectors of three are held channel-major, (3, n): torch's element-wise kernels run their inner
    loop along the last dimension, and an inner dimension of 3 costs several times the arithmetic."""
    tdev = volume.tdev
    hm = volume.grid.hashmap()
    buf, found = hm.find(bc)
    found_t = to_torch(found)
    buf_t = to_torch(buf).to(torch.int64)
    keys = to_torch(bc).to(torch.float32)
    if not bool(found_t.all()):  # cannot happen (all frame blocks were activated); never write blindly
        buf_t, keys = buf_t[found_t], keys[found_t]
    # gathers and scatters below go through index_select / scatter_ (tensors.gather / scatter_): the same
    # values as x[i] and x[i] = y, in a third of the time; every index set is free of repeats
    r, vs, res3 = volume.block_resolution, volume.voxel_size, volume.res3
    H, W = d.shape
    # image coordinates = P (key * r * vs) + p  +  P (local * vs), P = K' R, p = K' t: per block + per local
    # offset.  K' has the principal point moved by half a pixel, so floor(x / z) is the nearest pixel (pixel
    # centres at integers); its last row is (0, 0, 1), so the third coordinate is the camera z exactly.
    Kp = np.array(K, dtype=np.float64)
    Kp[:2, 2] += 0.5
    P = torch.as_tensor(Kp @ E[:3, :3], dtype=torch.float32, device=tdev)
    p = torch.as_tensor(Kp @ E[:3, 3], dtype=torch.float32, device=tdev)
    blk = torch.addmm(p[:, None], P, keys.T * (r * vs))                 # (3, M)
    loc = P @ (volume.local.T.to(torch.float32) * vs)                   # (3, res3)
    x, y, z = (blk[:, :, None] + loc[:, None, :]).reshape(3, -1)        # each (M * res3,), row = k
    # pixels are looked up in the depth image with a border of zeros, every voxel's pixel clamped onto that
    # border: a voxel out of view reads depth 0 and is not updated, with no bounds test of its own; behind
    # the camera (z <= 0) the clamped z only keeps the projection finite, z > 0 rejects those voxels
    inv_z = z.clamp(min=1e-6).reciprocal()
    u = torch.floor(x * inv_z).clamp_(-1, W)
    v = torch.floor(y * inv_z).clamp_(-1, H)
    Wp = W + 2
    if (H + 2) * Wp < 2**24:  # float32 holds every pixel index exactly
        pixp = torch.add(u, v, alpha=Wp).add_(Wp + 1).to(torch.int64)   # (v + 1) * Wp + (u + 1)
    else:
        pixp = (v.to(torch.int64) + 1) * Wp + u.to(torch.int64) + 1
    dpad = torch.zeros((H + 2, Wp), dtype=torch.float32, device=tdev)
    dpad[1:-1, 1:-1] = torch.from_numpy(d).to(tdev)
    dz = gather(dpad.reshape(-1), pixp)
    sdf = dz - z
    trunc = volume.trunc
    upd = (dz > 0) & (sdf >= -trunc) & (z > 1e-6)
    k = upd.nonzero().squeeze(1)                                        # flat voxel rows to update
    pixp, sdf = gather(pixp, k), gather(sdf, k)
    row = torch.div(pixp, Wp, rounding_mode="floor")                    # v + 1, in [1, H]
    pix = pixp - (Wp + 1) - 2 * (row - 1)                               # v * W + u
    if res3 & (res3 - 1) == 0:  # a power of two: shift and mask
        lin = gather(buf_t, k >> (res3.bit_length() - 1)) * res3 + (k & (res3 - 1))
    else:
        lin = gather(buf_t, torch.div(k, res3, rounding_mode="floor")) * res3 + k % res3
    # TSDF + colour (weight 1 per observation)
    tsdf_a = volume.attr("tsdf").reshape(-1)
    w_a = volume.attr("weight").reshape(-1)
    w = gather(w_a, lin)
    inv = 1.0 / (w + 1.0)
    scatter_(tsdf_a, lin, (gather(tsdf_a, lin) * w + torch.clamp(sdf, max=trunc) / trunc) * inv)
    if color is not None:
        _fuse_colour(volume, lin, pix, w, inv, color)
    scatter_(w_a, lin, w + 1.0)
    if labels is None and uncertainty is None:
        return 0.0
    t_sem = time.perf_counter()
    band = (semantic_band_voxels if semantic_band_voxels is not None else volume.trunc_voxels) * vs
    dropped, votes = semantics.fuse(volume, lin, pix, sdf, band, labels, uncertainty)
    counters.dropped_nonfinite_uncertainty += dropped
    counters.label_votes += votes
    return time.perf_counter() - t_sem


def _fuse_colour(volume: TsdfVolume, lin: torch.Tensor, pix: torch.Tensor, w: torch.Tensor, inv: torch.Tensor,
                 color: np.ndarray) -> None:
    """Running mean of the voxels' colour (weights ``w`` before this frame, ``inv`` = 1 / (w + 1)),
    through flat channel-major indices: ``(3, n)`` rows of the (voxels, 3) colour array."""
    tdev = volume.tdev
    col_a = volume.attr("color").reshape(-1)
    ch = torch.arange(3, device=tdev)[:, None]
    lin3 = (lin * 3 + ch).reshape(-1)
    cin = gather(from_numpy(color).reshape(-1).to(tdev), (pix * 3 + ch).reshape(-1)).to(torch.float32)
    new = (gather(col_a, lin3).reshape(3, -1) * w + cin.reshape(3, -1)) * inv
    scatter_(col_a, lin3, new.reshape(-1))
