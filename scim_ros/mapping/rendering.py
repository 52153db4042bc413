"""Paper step 3: render the semantic map back into camera poses.

The depth of each pixel is the first zero crossing of the TSDF along its ray, found one of two
ways (``method``, default the map's ``render_method``):

* ``"mesh"`` (default): the map's zero-level surface is extracted once by marching cubes
  (``extract_triangle_mesh``, cached until the map changes) and every ray is intersected with
  it by Embree (``RaycastingScene``).  Measured on 300 real 7-Scenes frames at 3 cm, 640x480,
  2 threads (``bench/bench_mapping.py``): 39.8 ms per rendering in all (~23 ms of it the cast) vs
  63.1 ms with Open3D's ray caster, median depth error against the measured depth 0.92 vs 1.26 cm,
  98.6 % vs 99.85 % of the pixels hit (marching cubes needs all 8 corners of a cell observed); the
  first rendering of a map state, marching cubes included, 80-126 ms.  Rays start at the camera,
  or at ``depth_min`` when a surface is that close, so the ray caster's near limit holds.
* ``"raycast"``: Open3D's ``VoxelBlockGrid.ray_cast`` marching the TSDF directly.

The voxel of a pixel is the one whose *cell* contains the hit point (the map stores
voxel ``i`` at the cell centre, see ``mapping``), i.e. the nearest voxel; if it is unallocated
or was never observed, the first observed voxel of the 8 nearest centres is used.  Label
(argmax of its class counts, ties to the lowest id), uncertainty (its running mean) and the
global voxel id come from that voxel.  (Asking ``ray_cast`` for ``index``/``mask`` gives the
same voxel but made the cast ~40% slower.)

The per-pixel work is vectorised torch on the CPU budget of a 2-core machine: cells in float32
with an a-priori error bound (pixels within it of a cell face, and the 8-neighbour cases, are
redone in float64, so the result is exactly the float64 one), a dense table over the view's
blocks instead of hashing, the distinct voxels read once through a flag array instead of
``torch.unique``, in-place ops and ``index_select`` (advanced indexing and fresh full-image
tensors cost more than the arithmetic).  ``render(..., fast=False)`` runs every pixel through
the float64 path (the reference; same result).  The cast itself is most of the time left.

Invalid pixels (no surface hit): depth 0, label 0, uncertainty NaN, voxel id -1.
For the ``raycast`` method ``range_map_down_factor`` is always 8: this open3d build's kernel reads the range map at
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

from scim_ros.mapping.semantic_map import (
    RENDER_METHODS,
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


_CORNERS = [[i & 1, (i >> 1) & 1, (i >> 2) & 1] for i in range(8)]  # unit-cube corners, x fastest

_FRAG = 16  # open3d's range-map fragment size (range-map pixels)
_DOWN = 8   # range_map_down_factor


def _needed_fragments(smap: SemanticMap, keys: torch.Tensor, K: np.ndarray, E: np.ndarray, w: int, h: int) -> int:
    """Range-map fragments open3d's ray_cast will need for these blocks (mirrors its pass 0)."""
    if keys.shape[0] == 0:
        return 0
    tdev = keys.device
    bsize = smap.voxel_size * smap.block_resolution
    off = torch.tensor(_CORNERS, dtype=torch.float64, device=tdev)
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


_TABLE_MAX = 2**22  # dense block-table entries (32 MB of int64 at most; exact in the float32 index maths)
_EPS32 = 2.0**-21   # bound on the relative error of the float32 cell maths (needs ~3 * 2**-24; margin x 2.7)
_MISSING = -(2**30)  # table value of a block that is not a view block (slot * res3 + local stays < 0)


class _ViewBlocks:
    """The view's blocks: a dense key -> ``slot * res3`` table over their bounding box padded by
    one block (slot = row of ``blocks``) and each slot's buffer index.  Voxel ``local`` of slot
    ``j`` has the compact view index ``j * res3 + local``: the pixels' voxels are deduplicated
    with a flag array over these indices instead of sorting (``torch.unique``)."""

    def __init__(self, smap: SemanticMap, blocks: o3c.Tensor) -> None:
        self.smap = smap
        keys = _to_torch(blocks).to(torch.int64)
        tdev = keys.device
        self.n = int(keys.shape[0])
        self.buf = smap._find_blocks(keys)
        lo = keys.min(0).values - 1
        dims = keys.max(0).values - lo + 2
        self.lo = [int(v) for v in lo]
        self.dims = [int(v) for v in dims]
        self.table = None
        size = self.dims[0] * self.dims[1] * self.dims[2]
        if size <= _TABLE_MAX and self.n * smap._res3 + 2 < 2**30:
            rel = keys - lo
            self.table = torch.full((size,), _MISSING, dtype=torch.int64, device=tdev)
            self.table[(rel[:, 0] * self.dims[1] + rel[:, 1]) * self.dims[2] + rel[:, 2]] = torch.arange(
                0, self.n * smap._res3, smap._res3, dtype=torch.int64, device=tdev)

    def linear(self, cells: torch.Tensor) -> torch.Tensor:
        """Flat voxel index (buf * res3 + local) of integer cells (N, 3), -1 where the block is not
        allocated: the table for the view's blocks, the hash map for any other block."""
        smap = self.smap
        if self.table is None or cells.shape[0] == 0:
            return smap._linear_of_cells(cells)
        res3 = smap._res3
        blk, loc = smap._split_cells(cells)
        rel = (blk - torch.tensor(self.lo, device=cells.device)).clamp(min=0)
        rel = torch.minimum(rel, torch.tensor(self.dims, device=cells.device) - 1)  # the padding: not a view block
        base = self.table.index_select(0, (rel[:, 0] * self.dims[1] + rel[:, 1]) * self.dims[2] + rel[:, 2])
        slot = torch.div(base, res3, rounding_mode="floor").clamp(min=0)
        lin = smap._flat_index(torch.where(base >= 0, self.buf.index_select(0, slot), -1), loc)
        miss = (lin < 0).nonzero().squeeze(1)
        if miss.numel():  # not a view block: ask the hash map (unallocated stays -1)
            lin[miss] = smap._linear_of_cells(cells[miss])
        return lin


def _exact_voxels(smap: SemanticMap, vb: _ViewBlocks, pix: torch.Tensor, z: torch.Tensor, K: np.ndarray,
                  pose: np.ndarray, width: int) -> torch.Tensor:
    """Flat index of the voxel hit at pixels ``pix`` (flat, row-major) with depth ``z`` (-1 if
    none), in float64: the cell containing the hit point (voxel ``i`` is centred in cell
    ``[i, i+1) * voxel_size``), i.e. the nearest voxel; if that one is unallocated or was never
    observed, the first observed of the 8 nearest voxel centres (x fastest, then y, z)."""
    tdev = pix.device
    if pix.numel() == 0:
        return torch.zeros((0,), dtype=torch.int64, device=tdev)
    u = (pix % width).to(torch.float64)
    v = torch.div(pix, width, rounding_mode="floor").to(torch.float64)
    z = z.to(torch.float64)
    pc = torch.stack([(u - K[0, 2]) / K[0, 0] * z, (v - K[1, 2]) / K[1, 1] * z, z], 1)
    pw = pc @ torch.as_tensor(pose[:3, :3], device=tdev).T + torch.as_tensor(pose[:3, 3], device=tdev)
    xv = pw / smap.voxel_size
    lin = vb.linear(torch.floor(xv).to(torch.int64))
    w = _to_torch(smap.grid.attribute("weight")).reshape(-1)
    bad = (lin < 0) | (w.index_select(0, lin.clamp(min=0)) <= 0)
    bi = bad.nonzero().squeeze(1)
    if bi.numel():
        base = torch.floor(xv[bi] - 0.5).to(torch.int64)  # stencil of the 8 nearest voxel centres
        off = torch.tensor(_CORNERS, dtype=torch.int64, device=tdev)
        cand = vb.linear((base[:, None, :] + off[None]).reshape(-1, 3)).reshape(-1, 8)
        good = (cand >= 0) & (w.index_select(0, cand.clamp(min=0).reshape(-1)).reshape(-1, 8) > 0)
        first = torch.argmax(good.to(torch.uint8), dim=1)
        pick = torch.gather(cand, 1, first[:, None]).squeeze(1)
        lin[bi] = torch.where(good.any(dim=1), pick, torch.full_like(pick, -1))
    return lin


def _voxel_values(smap: SemanticMap, lin: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """(labels int16, global ids int64, uncertainty float32) of flat voxel indices >= 0: the label
    is the argmax of the class counts (ties to the lowest id, 0 without votes), the uncertainty
    NaN without any, as ``SemanticMap.lookup`` / ``linear_to_ids`` (no deduplication here)."""
    attr = smap.grid.attribute
    if smap.counts_dtype == "uint16" and smap.num_classes < 2**15:
        # one amax over (count << bits | (mask - class)): the largest count, ties to the first class
        bits = max(1, int(smap.num_classes).bit_length())
        mask = (1 << bits) - 1
        cnt = _to_torch(attr("counts")).reshape(-1, smap.num_classes).view(torch.int16).index_select(0, lin)
        key = (cnt.to(torch.int32) & 0xFFFF).bitwise_left_shift_(bits)
        key |= mask - torch.arange(smap.num_classes, dtype=torch.int32, device=lin.device)
        best = key.amax(dim=1)
        labels = torch.where(best > mask, mask - (best & mask) + 1, 0)
    else:
        cnt = smap._gather_counts(lin)
        best, arg = cnt.max(dim=1)
        labels = torch.where(best > 0, arg + 1, 0)
    um = _to_torch(attr("unc_mean")).reshape(-1).index_select(0, lin)
    uw = _to_torch(attr("unc_weight")).reshape(-1).index_select(0, lin)
    unc = torch.where(uw > 0, um, float("nan"))
    return labels.to(torch.int16), smap.linear_to_ids(lin), unc


def _fast_values(smap: SemanticMap, vb: _ViewBlocks, depth: torch.Tensor, K: np.ndarray, pose: np.ndarray
                 ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Per pixel (flat) label int16, id int64, uncertainty float32 of the voxel whose cell holds
    the hit point.  Label -1 marks pixels this float32 path does not decide (a coordinate
    within the error bound of a cell face, a block that is not a view block, or an unobserved
    voxel: the 8-neighbour case): they must go through ``_exact_voxels``.  No hit: 0, -1, NaN.

    Cells: ``floor(x / voxel_size)`` with ``x = z * ray(u, v) + t`` in float32, the ray split into
    a per-column and a per-row term; the float32 value is within ``eps`` (an a-priori bound) of
    the float64 one, so every cell decided here is the float64 cell.  In-place ops and
    ``index_select`` throughout: fresh full-image tensors and advanced indexing cost more than
    the arithmetic."""
    tdev = depth.device
    H, W = depth.shape
    vs, r, res3 = smap.voxel_size, smap.block_resolution, smap._res3
    zmax = float(depth.max())
    au = (torch.arange(W, dtype=torch.float64, device=tdev) - K[0, 2]) / K[0, 0]
    bv = (torch.arange(H, dtype=torch.float64, device=tdev) - K[1, 2]) / K[1, 1]
    undecided = torch.zeros((H, W), dtype=torch.bool, device=tdev)
    near = torch.empty((H, W), dtype=torch.bool, device=tdev)
    xv = torch.empty((H, W), dtype=torch.float32, device=tdev)
    fl = torch.empty((H, W), dtype=torch.float32, device=tdev)
    tidx = torch.empty((H, W), dtype=torch.float32, device=tdev)
    local = torch.empty((H, W), dtype=torch.float32, device=tdev)
    for k in range(3):
        a = (pose[k, 0] / vs) * au                              # (W,) column term of the ray / voxel
        b = (pose[k, 1] / vs) * bv + pose[k, 2] / vs            # (H,) row term
        tk = float(pose[k, 3] / vs)
        eps = _EPS32 * (zmax * (float(a.abs().max()) + float(b.abs().max())) + abs(tk) + 1.0)
        torch.add(a.to(torch.float32)[None, :], b.to(torch.float32)[:, None], out=xv)
        xv.mul_(depth).add_(tk)
        torch.floor(xv, out=fl)
        xv.sub_(fl).sub_(0.5).abs_()                            # |frac - 0.5|, frac exact in [0, 1)
        undecided |= torch.gt(xv, 0.5 - eps, out=near)
        fl.mul_(1.0 / r)                                        # exact: r is a power of two
        torch.floor(fl, out=xv)                                 # block coordinate
        fl.sub_(xv).mul_(r)                                     # local coordinate, exact
        xv.sub_(vb.lo[k]).clamp_(0, vb.dims[k] - 1)             # table coordinate (padding: not a view block)
        if k == 0:
            tidx.copy_(xv)
            local.copy_(fl)
        else:
            tidx.mul_(vb.dims[k]).add_(xv)                      # exact below 2**24
            local.add_(fl, alpha=r**k)
    cv = vb.table.index_select(0, tidx.view(-1).to(torch.int32))
    cv += local.view(-1).to(torch.int64)
    undecided = undecided.view(-1)
    undecided |= cv < 0
    n_slots = vb.n * res3
    S_NONE, S_EXACT = n_slots, n_slots + 1
    cv.masked_fill_(undecided, S_EXACT).masked_fill_((depth <= 0).view(-1), S_NONE)
    # the distinct voxels, read once each
    flag = torch.zeros(n_slots + 2, dtype=torch.bool, device=tdev)
    flag.index_fill_(0, cv, True)
    flag[n_slots:] = False
    uniq = flag.nonzero().squeeze(1)
    j = torch.div(uniq, res3, rounding_mode="floor")
    lin = vb.buf.index_select(0, j) * res3 + (uniq - j * res3)
    lab_u, ids_u, unc_u = _voxel_values(smap, lin)
    unobserved = _to_torch(smap.grid.attribute("weight")).reshape(-1).index_select(0, lin) <= 0
    lab_u.masked_fill_(unobserved, -1)
    lab_t = torch.empty(n_slots + 2, dtype=torch.int16, device=tdev).index_copy_(0, uniq, lab_u)
    ids_t = torch.empty(n_slots + 2, dtype=torch.int64, device=tdev).index_copy_(0, uniq, ids_u)
    unc_t = torch.empty(n_slots + 2, dtype=torch.float32, device=tdev).index_copy_(0, uniq, unc_u)
    lab_t[S_NONE], ids_t[S_NONE], unc_t[S_NONE] = 0, -1, float("nan")
    lab_t[S_EXACT], ids_t[S_EXACT], unc_t[S_EXACT] = -1, -1, float("nan")
    return lab_t.index_select(0, cv), ids_t.index_select(0, cv), unc_t.index_select(0, cv)


def _pixel_values(smap: SemanticMap, blocks: o3c.Tensor, depth: torch.Tensor, K: np.ndarray, pose: np.ndarray,
                  fast: bool) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Per pixel (flat) label int16, global voxel id int64, uncertainty float32; no hit or no
    voxel: 0, -1, NaN.  ``fast=False``: every pixel on the float64 path (the reference)."""
    vb = _ViewBlocks(smap, blocks)
    n = depth.numel()
    flat = depth.view(-1)
    tdev = depth.device
    if fast and vb.table is not None:
        labels, ids, unc = _fast_values(smap, vb, depth, K, pose)
        todo = (labels < 0).nonzero().squeeze(1)
    else:
        labels = torch.zeros(n, dtype=torch.int16, device=tdev)
        ids = torch.full((n,), -1, dtype=torch.int64, device=tdev)
        unc = torch.full((n,), float("nan"), dtype=torch.float32, device=tdev)
        todo = (flat > 0).nonzero().squeeze(1)
    if todo.numel():
        lin = _exact_voxels(smap, vb, todo, flat.index_select(0, todo), K, pose, depth.shape[1])
        labels[todo], ids[todo], unc[todo] = 0, -1, float("nan")
        ok = lin >= 0
        if bool(ok.any()):
            sel = todo[ok]
            if fast:
                lv, iv, uv = _voxel_values(smap, lin[ok])
            else:  # the reference reads each distinct voxel once, as SemanticMap.lookup
                lab64, _, uv = smap.lookup(lin[ok])
                lv, iv = lab64.to(torch.int16), smap.linear_to_ids(lin[ok])
            labels.index_copy_(0, sel, lv)
            ids.index_copy_(0, sel, iv)
            unc.index_copy_(0, sel, uv)
    return labels, ids, unc


def render(smap: SemanticMap, K: np.ndarray, pose: np.ndarray, width: int, height: int, *,
           weight_threshold: float | None = None, normals: bool = False, o3d_threads: int | None = None,
           torch_threads: int | None = None, fast: bool = True, method: str | None = None) -> Rendering:
    """Ray-cast ``smap`` into the camera ``K`` (3x3) at ``pose`` (4x4 camera-to-world).

    ``o3d_threads`` / ``torch_threads`` override the map's thread counts for this call (rendering
    at finalize runs alone, so it may use more threads than integration).  ``fast=False``
    computes every pixel's voxel on the straightforward float64 path (same result; kept for
    checks and benchmarks).  ``method`` ("mesh" or "raycast", default the map's
    ``render_method``) picks how the surface depth is found, see the module docstring."""
    method = smap.render_method if method is None else method
    if method not in RENDER_METHODS:
        raise MapInputError(f"render method must be one of {RENDER_METHODS}, got {method!r}")
    for name, n in (("o3d_threads", o3d_threads), ("torch_threads", torch_threads)):
        if n is not None and int(n) < 1:
            raise MapInputError(f"{name} must be >= 1 or None, got {n}")
    with thread_limits(smap.torch_threads if torch_threads is None else torch_threads,
                       smap.o3d_threads if o3d_threads is None else o3d_threads):
        return _render(smap, K, pose, width, height, weight_threshold, normals, fast, method)


def _render(smap: SemanticMap, K: np.ndarray, pose: np.ndarray, width: int, height: int,
            weight_threshold: float | None, normals: bool, fast: bool, method: str) -> Rendering:
    K = check_intrinsics(K)
    pose = check_pose(pose)
    if int(width) != width or int(height) != height or width < 1 or height < 1:
        raise MapInputError(f"render size must be positive integers, got {width} x {height}")
    width, height = int(width), int(height)
    blocks = frustum_blocks(smap, K, pose, width, height)
    if blocks.shape[0] == 0:
        return _empty(width, height, normals)
    wt = smap.render_weight_threshold if weight_threshold is None else float(weight_threshold)
    if method == "mesh":
        full = _mesh_cast(smap, K, pose, width, height, wt, normals)
    else:
        full = _raycast(smap, blocks, K, pose, width, height, wt, normals)
    depth = full["depth"][:height, :width].contiguous()
    labels, ids, unc = _pixel_values(smap, blocks, depth, K, pose, fast)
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


def _surface_scene(smap: SemanticMap, wt: float) -> o3d.t.geometry.RaycastingScene | None:
    """The map's zero-level surface (marching cubes over voxels of weight >= ``wt``, in world
    coordinates) in an Embree scene; cached on the map until the grid changes (``_revision``),
    so rendering every pose of a finished map extracts it once.  None: no surface."""
    key = (smap._revision, wt)
    cache = smap._mesh_cache
    if cache is not None and cache[0] == key:
        return cache[1]
    # open3d keeps voxels of weight > threshold; ours are weight >= wt, and always observed (> 0)
    below = float(np.nextafter(np.float32(wt), np.float32(-np.inf))) if wt > 0 else 0.0
    with o3d.utility.VerbosityContextManager(o3d.utility.VerbosityLevel.Error):
        mesh = smap.grid.extract_triangle_mesh(below).to(o3c.Device("CPU:0"))
    scene = None
    if mesh.triangle.indices.shape[0] > 0:
        # the grid frame puts voxel i at i * voxel_size; the world has it at the cell centre
        verts = mesh.vertex.positions.to(o3c.float32) + 0.5 * smap.voxel_size
        scene = o3d.t.geometry.RaycastingScene()
        scene.add_triangles(verts, mesh.triangle.indices.to(o3c.uint32))
    smap._mesh_cache = (key, scene)
    return scene


def _pixel_rays(K: np.ndarray, pose: np.ndarray, width: int, height: int) -> o3c.Tensor:
    """(H, W, 6) float32 world rays (origin, direction with camera z = 1, so t_hit is the depth)
    through the integer pixel centres, as ``_exact_voxels`` has them; open3d's helper puts
    pixel centres at ``u + 0.5``, hence the shifted principal point."""
    Kc = np.array(K, dtype=np.float64)
    Kc[0, 2] += 0.5
    Kc[1, 2] += 0.5
    return o3d.t.geometry.RaycastingScene.create_rays_pinhole(o3c.Tensor(Kc), o3c.Tensor(np.linalg.inv(pose)),
                                                              width, height)


def _mesh_cast(smap: SemanticMap, K: np.ndarray, pose: np.ndarray, width: int, height: int, wt: float,
               normals: bool) -> dict[str, torch.Tensor]:
    """First hit of each pixel ray (integer pixel centres, as ``_exact_voxels``) with the map's
    surface mesh within [depth_min, depth_max]: the same dict as ``_raycast`` (depth = z)."""
    tdev = smap._tdev
    out = {"depth": torch.zeros((height, width), dtype=torch.float32, device=tdev),
           "normal": torch.zeros((height, width, 3) if normals else (height, width, 0), dtype=torch.float32,
                                 device=tdev)}
    scene = _surface_scene(smap, wt)
    if scene is None:
        return out
    rays = _pixel_rays(K, pose, width, height)
    r = rays.numpy()  # a view
    # the ray caster starts at depth_min: surfaces closer are not seen.  A point at depth z lies
    # within z * max|direction| of the camera, so when the surface is farther than that for
    # z = depth_min no ray can hit it that close and the rays may start at the camera.
    reach = smap.depth_min * float(np.sqrt(1.0 + ((max(K[0, 2], width - 1 - K[0, 2]) / K[0, 0]) ** 2)
                                                + ((max(K[1, 2], height - 1 - K[1, 2]) / K[1, 1]) ** 2)))
    near = float(scene.compute_distance(o3c.Tensor(pose[None, :3, 3].astype(np.float32))).numpy()[0])
    shift = 0.0
    if smap.depth_min > 0 and near < reach:
        r[..., :3] += smap.depth_min * r[..., 3:]
        shift = smap.depth_min
    ans = scene.cast_rays(rays, nthreads=int(o3d.utility.get_max_threads()))  # the call's thread limit
    z = torch.from_numpy(ans["t_hit"].numpy())
    if shift:
        z += shift
    z = torch.where((z >= smap.depth_min) & (z <= smap.depth_max), z, 0.0)  # inf: no hit
    out["depth"].copy_(z)
    if normals:
        R = torch.as_tensor(pose[:3, :3], dtype=torch.float32)
        n = torch.from_numpy(ans["primitive_normals"].numpy()) @ R  # world -> camera
        dirs = torch.from_numpy(r[..., 3:]) @ R  # camera frame
        flip = (n * dirs).sum(-1, keepdim=True) < 0  # open3d's convention: pointing into the surface
        out["normal"].copy_(torch.where(flip, -n, n) * (z > 0)[..., None])
    return out


def _raycast(smap: SemanticMap, blocks: o3c.Tensor, K: np.ndarray, pose: np.ndarray, width: int, height: int,
             wt: float, normals: bool) -> dict[str, torch.Tensor]:
    """Open3D's ray cast of ``blocks`` into a size padded to multiples of 8: {"depth": (H8, W8),
    "normal": (H8, W8, 3) (zeros unless ``normals``)} float32, depth 0 where nothing was hit."""
    E = np.linalg.inv(pose)
    cap = _fragment_capacity(smap)
    attrs = ["depth"] + (["normal"] if normals else [])
    # open3d reads the range map at (x/8, y/8): render a size padded to multiples of 8, then crop
    W8, H8 = -(-width // _DOWN) * _DOWN, -(-height // _DOWN) * _DOWN
    tdev = smap._tdev
    full = {"depth": torch.zeros((H8, W8), dtype=torch.float32, device=tdev),
            "normal": torch.zeros((H8, W8, 3) if normals else (H8, W8, 0), dtype=torch.float32, device=tdev)}
    _cast(smap, blocks, K, E, 0, 0, W8, H8, attrs, wt, cap, full)
    return full


def render_many(smap: SemanticMap, K: np.ndarray, poses: Iterable[np.ndarray], width: int, height: int,
                **kwargs) -> Iterator[Rendering]:
    """Render every pose in turn (the finalize step: one rendering per recorded frame); ``kwargs``
    as ``render`` (e.g. ``o3d_threads=2, torch_threads=2``)."""
    for pose in poses:
        yield render(smap, K, pose, width, height, **kwargs)
