"""Paper step 3: render the semantic map back into camera poses.

Open3D's ``VoxelBlockGrid.ray_cast`` finds the first zero crossing along each pixel ray
(depth).  The voxel of a pixel is the one whose *cell* contains the hit point (the map stores
voxel ``i`` at the cell centre, see ``mapping``), i.e. the nearest voxel, found with one hash
look-up per distinct block; if it was never observed, the first observed voxel of the 8 nearest
centres is used.  Label (argmax of its class counts), uncertainty (its running mean) and the
global voxel id come from that voxel.  (Asking ``ray_cast`` for ``index``/``mask`` gives the
same voxel but made the cast ~40% slower.)

Invalid pixels (no surface hit): depth 0, label 0, uncertainty NaN, voxel id -1.
``range_map_down_factor`` is always 8: this open3d build's kernel reads the range map at
``(x/8, y/8)`` whatever the factor, so other factors crash or hang; for the same reason we
render sizes padded to multiples of 8.  The range-map fragment buffer is sized once by a
large empty first cast and never overflowed (``_fragment_capacity``; an overflow makes this
build read freed memory), splitting a view into tiles when it needs more fragments.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Iterator
from dataclasses import dataclass

import numpy as np
import open3d as o3d
import open3d.core as o3c
import torch

from scim_ros.core.mapping import (
    MapInputError,
    SemanticMap,
    _to_o3d,
    _to_torch,
    check_intrinsics,
    check_pose,
    thread_limits,
)

__all__ = ["Rendering", "render", "render_many", "frustum_blocks"]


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


_INIT_SIZE = 1024  # image side of the first (empty) ray cast on a grid: sizes the fragment buffer


def _fragment_capacity(smap: SemanticMap) -> int:
    """Size open3d's range-map fragment buffer once, safely, and return its capacity.

    In this open3d build a ray cast whose fragments do not fit the grid's (persistent) fragment
    buffer reallocates it and then reads the freed buffer (incomplete range maps, renders that
    depend on the call history, crashes under MALLOC_PERTURB_).  The buffer is only sized on
    the grid's first ray cast, as ``(h/8 * w/8 // 256) / voxel_size`` fragments, so we make that
    first cast a large empty one and keep every later cast below the capacity (tiling if needed).
    """
    cap = getattr(smap, "_frag_capacity", None)
    if cap is None:
        S = _INIT_SIZE
        keys = o3c.Tensor(np.zeros((0, 3), np.int32)).to(smap.device)
        Kf = o3c.Tensor(np.array([[S, 0, S / 2], [0, S, S / 2], [0, 0, 1.0]]))
        with o3d.utility.VerbosityContextManager(o3d.utility.VerbosityLevel.Error):
            smap.grid.ray_cast(keys, Kf, o3c.Tensor(np.eye(4)), S, S, ["depth"], 1.0, smap.depth_min,
                               smap.depth_max, 1.0, smap.trunc_voxels, _DOWN)
        cap = int(((S // _DOWN) * (S // _DOWN) // (_FRAG * _FRAG)) / smap.voxel_size)
        smap._frag_capacity = cap
    return cap


def _cast(smap: SemanticMap, blocks: o3c.Tensor, K: np.ndarray, E: np.ndarray, x0: int, y0: int, w: int, h: int,
          attrs: list[str], wt: float, cap: int, out: dict[str, torch.Tensor]) -> None:
    """Ray-cast the window [y0:y0+h, x0:x0+w] (multiples of 8) into ``out``; split it while it
    would need more range-map fragments than the buffer holds."""
    Kt = K.copy()
    Kt[0, 2] -= x0
    Kt[1, 2] -= y0
    # open3d drops a block whose clipped footprint is a single range-map column/row, which
    # happens at the right/bottom border: cast one range-map pixel more and crop it
    cw, ch = w + _DOWN, h + _DOWN
    need = _needed_fragments(smap, _to_torch(blocks), Kt, E, cw, ch)
    if need >= cap - 1:
        if w <= _DOWN and h <= _DOWN:
            raise RuntimeError(f"ray cast needs {need} range-map fragments for one 8x8 tile (capacity {cap})")
        if h >= w:
            hh = (h // 2 + _DOWN - 1) // _DOWN * _DOWN
            _cast(smap, blocks, K, E, x0, y0, w, hh, attrs, wt, cap, out)
            _cast(smap, blocks, K, E, x0, y0 + hh, w, h - hh, attrs, wt, cap, out)
        else:
            ww = (w // 2 + _DOWN - 1) // _DOWN * _DOWN
            _cast(smap, blocks, K, E, x0, y0, ww, h, attrs, wt, cap, out)
            _cast(smap, blocks, K, E, x0 + ww, y0, w - ww, h, attrs, wt, cap, out)
        return
    if need == 0:
        return  # nothing projects here: the window stays invalid
    with o3d.utility.VerbosityContextManager(o3d.utility.VerbosityLevel.Error):
        res = smap.grid.ray_cast(blocks, o3c.Tensor(Kt), o3c.Tensor(E), cw, ch, attrs, 1.0, smap.depth_min,
                                 smap.depth_max, wt, smap.trunc_voxels, _DOWN)
    for a in attrs:
        t = _to_torch(res[a]).reshape(ch, cw, -1)[:h, :w]
        out[a][y0:y0 + h, x0:x0 + w] = t.reshape(out[a][y0:y0 + h, x0:x0 + w].shape)


class _BlockTable:
    """Dense block -> buffer-index table over the bounding box of the view's blocks: voxel
    look-ups for ~1e5 hit points without sorting or hashing them (others fall back to hashing)."""

    def __init__(self, smap: SemanticMap, blocks: o3c.Tensor) -> None:
        self.smap = smap
        keys = _to_torch(blocks).to(torch.int64)
        self.lo = keys.min(0).values
        self.dims = keys.max(0).values - self.lo + 1
        self.table = None
        if int(torch.prod(self.dims)) <= 20_000_000:
            buf, ok = smap.grid.hashmap().find(blocks)
            buf_t = torch.where(_to_torch(ok), _to_torch(buf).to(torch.int64), torch.full_like(keys[:, 0], -1))
            rel = keys - self.lo
            self.table = torch.full((int(torch.prod(self.dims)),), -1, dtype=torch.int64, device=keys.device)
            self.table[(rel[:, 0] * self.dims[1] + rel[:, 1]) * self.dims[2] + rel[:, 2]] = buf_t

    def linear(self, cells: torch.Tensor) -> torch.Tensor:
        """Flat voxel index of integer cells (N, 3); -1 where unallocated."""
        if self.table is None or cells.shape[0] == 0:
            return self.smap._linear_of_cells(cells)
        r = self.smap.block_resolution
        blk = torch.div(cells, r, rounding_mode="floor")
        loc = cells - blk * r
        rel = blk - self.lo
        inside = ((rel >= 0) & (rel < self.dims)).all(1)
        rel = torch.where(inside[:, None], rel, torch.zeros_like(rel))
        buf = torch.where(inside, self.table[(rel[:, 0] * self.dims[1] + rel[:, 1]) * self.dims[2] + rel[:, 2]],
                          torch.full_like(rel[:, 0], -1))
        lin = torch.where(buf >= 0, buf * self.smap._res3 + (loc[:, 2] * r + loc[:, 1]) * r + loc[:, 0],
                          torch.full_like(buf, -1))
        miss = (~inside).nonzero().squeeze(1)
        if miss.numel():
            lin[miss] = self.smap._linear_of_cells(cells[miss])
        return lin


def _hit_voxels(smap: SemanticMap, table: _BlockTable, pix: torch.Tensor, depth: torch.Tensor, K: np.ndarray,
                pose: np.ndarray, width: int) -> torch.Tensor:
    """Flat index of the voxel hit at each pixel (-1 if none): the cell containing the hit point
    (voxel ``i`` is centred in cell ``[i, i+1) * voxel_size``), i.e. the nearest voxel; if that
    one was never observed, the first observed of the 8 nearest voxel centres."""
    tdev = pix.device
    if pix.numel() == 0:
        return torch.zeros((0,), dtype=torch.int64, device=tdev)
    u = (pix % width).to(torch.float64)
    v = torch.div(pix, width, rounding_mode="floor").to(torch.float64)
    z = depth.to(torch.float64)
    pc = torch.stack([(u - K[0, 2]) / K[0, 0] * z, (v - K[1, 2]) / K[1, 1] * z, z], 1)
    pw = pc @ torch.as_tensor(pose[:3, :3], device=tdev).T + torch.as_tensor(pose[:3, 3], device=tdev)
    xv = pw / smap.voxel_size
    lin = table.linear(torch.floor(xv).to(torch.int64))
    w = _to_torch(smap.grid.attribute("weight")).reshape(-1)
    bad = (lin < 0) | (w[lin.clamp(min=0)] <= 0)
    if bool(bad.any()):
        bi = bad.nonzero().squeeze(1)
        base = torch.floor(xv[bi] - 0.5).to(torch.int64)  # stencil of the 8 nearest voxel centres
        off = torch.tensor([[i & 1, (i >> 1) & 1, (i >> 2) & 1] for i in range(8)], dtype=torch.int64, device=tdev)
        cand = table.linear((base[:, None, :] + off[None]).reshape(-1, 3)).reshape(-1, 8)
        good = (cand >= 0) & (w[cand.clamp(min=0)] > 0)
        first = torch.argmax(good.to(torch.uint8), dim=1)
        pick = torch.gather(cand, 1, first[:, None]).squeeze(1)
        lin[bi] = torch.where(good.any(dim=1), pick, torch.full_like(pick, -1))
    return lin


def render(smap: SemanticMap, K: np.ndarray, pose: np.ndarray, width: int, height: int, *,
           weight_threshold: float | None = None, normals: bool = False) -> Rendering:
    """Ray-cast ``smap`` into the camera ``K`` (3x3) at ``pose`` (4x4 camera-to-world)."""
    with thread_limits(smap.torch_threads, smap.o3d_threads):
        return _render(smap, K, pose, width, height, weight_threshold, normals)


def _render(smap: SemanticMap, K: np.ndarray, pose: np.ndarray, width: int, height: int,
            weight_threshold: float | None, normals: bool) -> Rendering:
    K = check_intrinsics(K)
    pose = check_pose(pose)
    if int(width) != width or int(height) != height or width < 1 or height < 1:
        raise MapInputError(f"render size must be positive integers, got {width} x {height}")
    width, height = int(width), int(height)
    blocks = frustum_blocks(smap, K, pose, width, height)
    if blocks.shape[0] == 0:
        return _empty(width, height, normals)
    E = np.linalg.inv(pose)
    cap = _fragment_capacity(smap)
    wt = smap.render_weight_threshold if weight_threshold is None else float(weight_threshold)
    attrs = ["depth"] + (["normal"] if normals else [])
    # open3d reads the range map at (x/8, y/8): render a size padded to multiples of 8, then crop
    W8, H8 = -(-width // _DOWN) * _DOWN, -(-height // _DOWN) * _DOWN
    tdev = smap._tdev
    full = {"depth": torch.zeros((H8, W8), dtype=torch.float32, device=tdev),
            "normal": torch.zeros((H8, W8, 3), dtype=torch.float32, device=tdev)}
    _cast(smap, blocks, K, E, 0, 0, W8, H8, attrs, wt, cap, full)
    depth = full["depth"][:height, :width].contiguous()
    hit_idx = (depth.reshape(-1) > 0).nonzero().squeeze(1)
    lin_hit = _hit_voxels(smap, _BlockTable(smap, blocks), hit_idx, depth.reshape(-1)[hit_idx], K, pose, width)
    ok = lin_hit >= 0
    hit_idx, lin_hit = hit_idx[ok], lin_hit[ok]
    hit = torch.zeros(height * width, dtype=torch.bool, device=tdev)
    hit[hit_idx] = True
    labels_hit, _, unc_hit = smap.lookup(lin_hit)
    ids_hit = smap.linear_to_ids(lin_hit)
    n = height * width
    labels = torch.zeros(n, dtype=torch.int64, device=tdev)
    unc = torch.full((n,), float("nan"), dtype=torch.float32, device=tdev)
    ids = torch.full((n,), -1, dtype=torch.int64, device=tdev)
    labels[hit_idx] = labels_hit
    unc[hit_idx] = unc_hit
    ids[hit_idx] = ids_hit
    depth = torch.where(hit.reshape(height, width), depth, torch.zeros_like(depth))
    nrm = None
    if normals:
        nt = -full["normal"][:height, :width]  # open3d's point into the surface; ours face the camera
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
