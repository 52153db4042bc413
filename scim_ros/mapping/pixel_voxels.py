"""The voxel behind each rendered pixel, and its label, global id and uncertainty.

A pixel's voxel is the one whose *cell* contains the hit point (the map stores voxel ``i`` at the
cell centre, see ``semantic_map``), i.e. the nearest voxel; if it is unallocated or was never
observed, the first observed voxel of the 8 nearest centres is used.  Label (argmax of its class
counts, ties to the lowest id), uncertainty (its running mean) and the global voxel id come from
that voxel.

The work is vectorised torch on the CPU budget of a 2-core machine: cells in float32 with an
a-priori error bound (pixels within it of a cell face, and the 8-neighbour cases, are redone in
float64, so the result is exactly the float64 one), a dense table over the view's blocks instead
of hashing, the distinct voxels read once through a flag array instead of ``torch.unique``,
in-place ops and ``index_select`` (advanced indexing and fresh full-image tensors cost more than
the arithmetic).  ``pixel_values(..., fast=False)`` runs every pixel through the float64 path (the
reference; same result).
"""

from __future__ import annotations

import numpy as np
import open3d.core as o3c
import torch

from scim_ros.mapping.semantics import gather_counts, lookup
from scim_ros.mapping.tensors import to_torch
from scim_ros.mapping.volume import TsdfVolume
from scim_ros.mapping.voxels import CUBE_CORNERS, flat_index, split_cells

__all__ = ["ViewBlocks", "fast_values", "pixel_values"]

_TABLE_MAX = 2**22  # dense block-table entries (32 MB of int64 at most; exact in the float32 index maths)
_EPS32 = 2.0**-21   # bound on the relative error of the float32 cell maths (needs ~3 * 2**-24; margin x 2.7)
_MISSING = -(2**30)  # table value of a block that is not a view block (slot * res3 + local stays < 0)


class ViewBlocks:
    """The view's blocks: a dense key -> ``slot * res3`` table over their bounding box padded by
    one block (slot = row of ``blocks``) and each slot's buffer index.  Voxel ``local`` of slot
    ``j`` has the compact view index ``j * res3 + local``: the pixels' voxels are deduplicated
    with a flag array over these indices instead of sorting (``torch.unique``)."""

    def __init__(self, volume: TsdfVolume, blocks: o3c.Tensor) -> None:
        self.volume = volume
        keys = to_torch(blocks).to(torch.int64)
        tdev = keys.device
        self.n = int(keys.shape[0])
        self.buf = volume.find_blocks(keys)
        lo = keys.min(0).values - 1
        dims = keys.max(0).values - lo + 2
        self.lo = [int(v) for v in lo]
        self.dims = [int(v) for v in dims]
        self.table = None
        size = self.dims[0] * self.dims[1] * self.dims[2]
        if size <= _TABLE_MAX and self.n * volume.res3 + 2 < 2**30:
            rel = keys - lo
            self.table = torch.full((size,), _MISSING, dtype=torch.int64, device=tdev)
            self.table[(rel[:, 0] * self.dims[1] + rel[:, 1]) * self.dims[2] + rel[:, 2]] = torch.arange(
                0, self.n * volume.res3, volume.res3, dtype=torch.int64, device=tdev)

    def linear(self, cells: torch.Tensor) -> torch.Tensor:
        """Flat voxel index (buf * res3 + local) of integer cells (N, 3), -1 where the block is not
        allocated: the table for the view's blocks, the hash map for any other block."""
        volume = self.volume
        if self.table is None or cells.shape[0] == 0:
            return volume.linear_of_cells(cells)
        res3 = volume.res3
        blk, loc = split_cells(cells, volume.block_resolution)
        rel = (blk - torch.tensor(self.lo, device=cells.device)).clamp(min=0)
        rel = torch.minimum(rel, torch.tensor(self.dims, device=cells.device) - 1)  # the padding: not a view block
        base = self.table.index_select(0, (rel[:, 0] * self.dims[1] + rel[:, 1]) * self.dims[2] + rel[:, 2])
        slot = torch.div(base, res3, rounding_mode="floor").clamp(min=0)
        lin = flat_index(torch.where(base >= 0, self.buf.index_select(0, slot), -1), loc, volume.block_resolution)
        miss = (lin < 0).nonzero().squeeze(1)
        if miss.numel():  # not a view block: ask the hash map (unallocated stays -1)
            lin[miss] = volume.linear_of_cells(cells[miss])
        return lin


def _exact_voxels(volume: TsdfVolume, vb: ViewBlocks, pix: torch.Tensor, z: torch.Tensor, K: np.ndarray,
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
    xv = pw / volume.voxel_size
    lin = vb.linear(torch.floor(xv).to(torch.int64))
    w = to_torch(volume.grid.attribute("weight")).reshape(-1)
    bad = (lin < 0) | (w.index_select(0, lin.clamp(min=0)) <= 0)
    bi = bad.nonzero().squeeze(1)
    if bi.numel():
        base = torch.floor(xv[bi] - 0.5).to(torch.int64)  # stencil of the 8 nearest voxel centres
        off = torch.tensor(CUBE_CORNERS, dtype=torch.int64, device=tdev)
        cand = vb.linear((base[:, None, :] + off[None]).reshape(-1, 3)).reshape(-1, 8)
        good = (cand >= 0) & (w.index_select(0, cand.clamp(min=0).reshape(-1)).reshape(-1, 8) > 0)
        first = torch.argmax(good.to(torch.uint8), dim=1)
        pick = torch.gather(cand, 1, first[:, None]).squeeze(1)
        lin[bi] = torch.where(good.any(dim=1), pick, torch.full_like(pick, -1))
    return lin


def _voxel_values(volume: TsdfVolume, lin: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """(labels int16, global ids int64, uncertainty float32) of flat voxel indices >= 0: the label
    is the argmax of the class counts (ties to the lowest id, 0 without votes), the uncertainty
    NaN without any, as ``semantics.lookup`` / ``TsdfVolume.linear_to_ids`` (no deduplication here)."""
    attr = volume.grid.attribute
    if volume.counts_dtype == "uint16" and volume.num_classes < 2**15:
        # one amax over (count << bits | (mask - class)): the largest count, ties to the first class
        bits = max(1, int(volume.num_classes).bit_length())
        mask = (1 << bits) - 1
        cnt = to_torch(attr("counts")).reshape(-1, volume.num_classes).view(torch.int16).index_select(0, lin)
        key = (cnt.to(torch.int32) & 0xFFFF).bitwise_left_shift_(bits)
        key |= mask - torch.arange(volume.num_classes, dtype=torch.int32, device=lin.device)
        best = key.amax(dim=1)
        labels = torch.where(best > mask, mask - (best & mask) + 1, 0)
    else:
        cnt = gather_counts(volume, lin)
        best, arg = cnt.max(dim=1)
        labels = torch.where(best > 0, arg + 1, 0)
    um = to_torch(attr("unc_mean")).reshape(-1).index_select(0, lin)
    uw = to_torch(attr("unc_weight")).reshape(-1).index_select(0, lin)
    unc = torch.where(uw > 0, um, float("nan"))
    return labels.to(torch.int16), volume.linear_to_ids(lin), unc


def fast_values(volume: TsdfVolume, vb: ViewBlocks, depth: torch.Tensor, K: np.ndarray, pose: np.ndarray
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
    vs, r, res3 = volume.voxel_size, volume.block_resolution, volume.res3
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
    lab_u, ids_u, unc_u = _voxel_values(volume, lin)
    unobserved = to_torch(volume.grid.attribute("weight")).reshape(-1).index_select(0, lin) <= 0
    lab_u.masked_fill_(unobserved, -1)
    lab_t = torch.empty(n_slots + 2, dtype=torch.int16, device=tdev).index_copy_(0, uniq, lab_u)
    ids_t = torch.empty(n_slots + 2, dtype=torch.int64, device=tdev).index_copy_(0, uniq, ids_u)
    unc_t = torch.empty(n_slots + 2, dtype=torch.float32, device=tdev).index_copy_(0, uniq, unc_u)
    lab_t[S_NONE], ids_t[S_NONE], unc_t[S_NONE] = 0, -1, float("nan")
    lab_t[S_EXACT], ids_t[S_EXACT], unc_t[S_EXACT] = -1, -1, float("nan")
    return lab_t.index_select(0, cv), ids_t.index_select(0, cv), unc_t.index_select(0, cv)


def pixel_values(volume: TsdfVolume, blocks: o3c.Tensor, depth: torch.Tensor, K: np.ndarray, pose: np.ndarray,
                 fast: bool) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Per pixel (flat) label int16, global voxel id int64, uncertainty float32; no hit or no
    voxel: 0, -1, NaN.  ``fast=False``: every pixel on the float64 path (the reference)."""
    vb = ViewBlocks(volume, blocks)
    n = depth.numel()
    flat = depth.view(-1)
    tdev = depth.device
    if fast and vb.table is not None:
        labels, ids, unc = fast_values(volume, vb, depth, K, pose)
        todo = (labels < 0).nonzero().squeeze(1)
    else:
        labels = torch.zeros(n, dtype=torch.int16, device=tdev)
        ids = torch.full((n,), -1, dtype=torch.int64, device=tdev)
        unc = torch.full((n,), float("nan"), dtype=torch.float32, device=tdev)
        todo = (flat > 0).nonzero().squeeze(1)
    if todo.numel():
        lin = _exact_voxels(volume, vb, todo, flat.index_select(0, todo), K, pose, depth.shape[1])
        labels[todo], ids[todo], unc[todo] = 0, -1, float("nan")
        ok = lin >= 0
        if bool(ok.any()):
            sel = todo[ok]
            if fast:
                lv, iv, uv = _voxel_values(volume, lin[ok])
            else:  # the reference reads each distinct voxel once, as semantics.lookup
                lab64, _, uv = lookup(volume, lin[ok])
                lv, iv = lab64.to(torch.int16), volume.linear_to_ids(lin[ok])
            labels.index_copy_(0, sel, lv)
            ids.index_copy_(0, sel, iv)
            unc.index_copy_(0, sel, uv)
    return labels, ids, unc
