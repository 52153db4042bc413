"""Surface depth by Open3D's TSDF ray caster (``VoxelBlockGrid.ray_cast``, render method ``"raycast"``).

Two defects of this open3d build shape the code.  Its kernel reads the range map at ``(x/8, y/8)``
whatever ``range_map_down_factor`` says, so other factors crash or hang: the factor is always 8
and views are cast at sizes padded to multiples of 8.  And a cast whose range-map fragments do
not fit the grid's fragment buffer reallocates it and then reads the freed buffer, so the buffer
is sized once by a large empty first cast (``TsdfVolume.fragment_capacity``) and never
overflowed: a view that needs more fragments is split into tiles.
"""

from __future__ import annotations

import numpy as np
import open3d as o3d
import open3d.core as o3c
import torch

from scim_ros.mapping.tensors import to_torch
from scim_ros.mapping.volume import TsdfVolume
from scim_ros.mapping.voxels import CUBE_CORNERS

__all__ = ["ensure_fragment_buffer", "raycast"]

_FRAG = 16  # open3d's range-map fragment size (range-map pixels)
_DOWN = 8   # range_map_down_factor


def _needed_fragments(volume: TsdfVolume, keys: torch.Tensor, K: np.ndarray, E: np.ndarray, w: int, h: int) -> int:
    """Range-map fragments open3d's ray_cast will need for these blocks (mirrors its pass 0)."""
    if keys.shape[0] == 0:
        return 0
    tdev = keys.device
    bsize = volume.voxel_size * volume.block_resolution
    off = torch.tensor(CUBE_CORNERS, dtype=torch.float64, device=tdev)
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
    z_min = torch.minimum(torch.where(front, zc, big).amin(1), torch.tensor(volume.depth_max))
    z_max = torch.maximum(torch.where(front, zc, -big).amax(1), torch.tensor(volume.depth_min))
    ok = (v_min < v_max) & (u_min < u_max) & (z_min < z_max)
    f = torch.ceil((v_max - v_min + 1) / _FRAG) * torch.ceil((u_max - u_min + 1) / _FRAG)
    return int(f[ok].sum())


_INIT_SIZE = 1024  # image side of the first (empty) ray cast on a grid: sizes the fragment buffer


def ensure_fragment_buffer(volume: TsdfVolume) -> int:
    """Size open3d's range-map fragment buffer once, safely, and return its capacity.

    In this open3d build a ray cast whose fragments do not fit the grid's (persistent) fragment
    buffer reallocates it and then reads the freed buffer (incomplete range maps, renders that
    depend on the call history, crashes under MALLOC_PERTURB_).  The buffer is only sized on
    the grid's first ray cast, as ``(h/8 * w/8 // 256) / voxel_size`` fragments, so we make that
    first cast a large empty one and keep every later cast below the capacity (tiling if needed).
    """
    cap = volume.fragment_capacity
    if cap is None:
        S = _INIT_SIZE
        keys = o3c.Tensor(np.zeros((0, 3), np.int32)).to(volume.device)
        Kf = o3c.Tensor(np.array([[S, 0, S / 2], [0, S, S / 2], [0, 0, 1.0]]))
        with o3d.utility.VerbosityContextManager(o3d.utility.VerbosityLevel.Error):
            volume.grid.ray_cast(keys, Kf, o3c.Tensor(np.eye(4)), S, S, ["depth"], 1.0, volume.depth_min,
                                 volume.depth_max, 1.0, volume.trunc_voxels, _DOWN)
        cap = int(((S // _DOWN) * (S // _DOWN) // (_FRAG * _FRAG)) / volume.voxel_size)
        volume.fragment_capacity = cap
    return cap


def _cast(volume: TsdfVolume, blocks: o3c.Tensor, K: np.ndarray, E: np.ndarray, x0: int, y0: int, w: int, h: int,
          attrs: list[str], wt: float, cap: int, out: dict[str, torch.Tensor]) -> None:
    """Ray-cast the window [y0:y0+h, x0:x0+w] (multiples of 8) into ``out``; split it while it
    would need more range-map fragments than the buffer holds."""
    Kt = K.copy()
    Kt[0, 2] -= x0
    Kt[1, 2] -= y0
    # open3d drops a block whose clipped footprint is a single range-map column/row, which
    # happens at the right/bottom border: cast one range-map pixel more and crop it
    cw, ch = w + _DOWN, h + _DOWN
    need = _needed_fragments(volume, to_torch(blocks), Kt, E, cw, ch)
    if need >= cap - 1:
        if w <= _DOWN and h <= _DOWN:
            raise RuntimeError(f"ray cast needs {need} range-map fragments for one 8x8 tile (capacity {cap})")
        if h >= w:
            hh = (h // 2 + _DOWN - 1) // _DOWN * _DOWN
            _cast(volume, blocks, K, E, x0, y0, w, hh, attrs, wt, cap, out)
            _cast(volume, blocks, K, E, x0, y0 + hh, w, h - hh, attrs, wt, cap, out)
        else:
            ww = (w // 2 + _DOWN - 1) // _DOWN * _DOWN
            _cast(volume, blocks, K, E, x0, y0, ww, h, attrs, wt, cap, out)
            _cast(volume, blocks, K, E, x0 + ww, y0, w - ww, h, attrs, wt, cap, out)
        return
    if need == 0:
        return  # nothing projects here: the window stays invalid
    with o3d.utility.VerbosityContextManager(o3d.utility.VerbosityLevel.Error):
        res = volume.grid.ray_cast(blocks, o3c.Tensor(Kt), o3c.Tensor(E), cw, ch, attrs, 1.0, volume.depth_min,
                                   volume.depth_max, wt, volume.trunc_voxels, _DOWN)
    for a in attrs:
        t = to_torch(res[a]).reshape(ch, cw, -1)[:h, :w]
        out[a][y0:y0 + h, x0:x0 + w] = t.reshape(out[a][y0:y0 + h, x0:x0 + w].shape)


def raycast(volume: TsdfVolume, blocks: o3c.Tensor, K: np.ndarray, pose: np.ndarray, width: int, height: int,
            wt: float, normals: bool) -> dict[str, torch.Tensor]:
    """Open3D's ray cast of ``blocks`` into a size padded to multiples of 8: {"depth": (H8, W8),
    "normal": (H8, W8, 3) (zeros unless ``normals``)} float32, depth 0 where nothing was hit."""
    E = np.linalg.inv(pose)
    cap = ensure_fragment_buffer(volume)
    attrs = ["depth"] + (["normal"] if normals else [])
    # open3d reads the range map at (x/8, y/8): render a size padded to multiples of 8, then crop
    W8, H8 = -(-width // _DOWN) * _DOWN, -(-height // _DOWN) * _DOWN
    tdev = volume.tdev
    full = {"depth": torch.zeros((H8, W8), dtype=torch.float32, device=tdev),
            "normal": torch.zeros((H8, W8, 3) if normals else (H8, W8, 0), dtype=torch.float32, device=tdev)}
    _cast(volume, blocks, K, E, 0, 0, W8, H8, attrs, wt, cap, full)
    return full
