"""The map's surface voxels: one point per voxel near the TSDF zero crossing, with its global id,
normal, label, votes, uncertainty, weight and colour (the geometric descriptors and the
``/scim/map/voxels`` cloud use it).

Extraction runs on a :class:`SurfaceSnapshot`, a copy of what it reads of the grid, so a caller that
shares the map between threads holds the map's lock only for the copy.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import torch

from scim_ros.data.classes import palette
from scim_ros.data.conversions import pack_rgb
from scim_ros.mapping.semantics import counts_int32, voxel_semantics
from scim_ros.mapping.volume import TsdfVolume
from scim_ros.mapping.voxels import block_code, local_coords

__all__ = ["Surface", "SurfaceSnapshot", "take_snapshot"]


@dataclass
class Surface:
    """Surface voxels of the map (one point per voxel near the zero crossing), sorted by id.

    ``points`` are the voxel centres moved onto the zero crossing along the TSDF gradient;
    ``normals`` are unit TSDF gradients in the world frame (zero where undetermined).
    ``uncertainty`` is NaN and ``labels`` 0 where a voxel never got a vote.
    """

    points: np.ndarray        # (N, 3) float32, world, metres
    normals: np.ndarray       # (N, 3) float32
    voxel_ids: np.ndarray     # (N,) int64, global, ascending
    voxel_coords: np.ndarray  # (N, 3) int64 integer voxel coordinates (centre = (c + .5) * voxel_size)
    labels: np.ndarray        # (N,) uint16, argmax of the class counts, 0 = no votes
    votes: np.ndarray         # (N,) int32, total label votes
    uncertainty: np.ndarray   # (N,) float32, mean pixel uncertainty, NaN = none
    weight: np.ndarray        # (N,) float32, TSDF weight
    colors: np.ndarray        # (N, 3) uint8

    def __len__(self) -> int:
        return int(self.voxel_ids.shape[0])

    def index_of(self, voxel_ids: np.ndarray) -> np.ndarray:
        """Row of each id in this surface, -1 where absent (e.g. -1 render pixels)."""
        ids = np.asarray(voxel_ids, dtype=np.int64)
        pos = np.searchsorted(self.voxel_ids, ids)
        pos = np.clip(pos, 0, max(len(self) - 1, 0))
        ok = (len(self) > 0) & (self.voxel_ids[pos] == ids) if len(self) else np.zeros(ids.shape, bool)
        return np.where(ok, pos, -1)

    def pointcloud_fields(self, map_colors: bool = False) -> dict[str, np.ndarray]:
        """Fields of the ``/scim/map/voxels`` PointCloud2, in their order (for
        ``conversions.arrays_to_pointcloud2``, which aligns each to its size): ``x, y, z`` float32 at
        0/4/8, ``rgb`` float32 at 12 (the packed ``0x00RRGGBB`` of RViz's "RGB8" and PCL), ``label``
        uint32 at 16 (PCL's type for ``label``), ``uncertainty`` and ``weight`` float32 at 20/24;
        ``point_step`` 28.

        ``rgb`` is the integrated colour with ``map_colors`` (a map fed colour frames), else the class
        palette of ``label`` (``classes.palette``; id 0, no votes, is black)."""
        if map_colors:
            colors = self.colors
        else:
            pal = palette(max(256, int(self.labels.max(initial=0)) + 1))
            colors = pal[self.labels.astype(np.int64)]
        return {
            "x": self.points[:, 0].astype(np.float32), "y": self.points[:, 1].astype(np.float32),
            "z": self.points[:, 2].astype(np.float32), "rgb": pack_rgb(colors),
            "label": self.labels.astype(np.uint32), "uncertainty": self.uncertainty.astype(np.float32),
            "weight": self.weight.astype(np.float32),
        }


@dataclass
class SurfaceSnapshot:
    """What :meth:`SemanticMap.surface` reads of the grid, copied (``SemanticMap.surface_snapshot``).

    Why: done on the grid, the extraction (neighbour look-ups, normals, labels) held the map lock
    for all of it (0.2-1.3 s per message on a 300-frame map while the graph ran); on a copy it runs
    while the map integrates, and the lock covers the copy alone (15 of 75 ms on the 7-Scenes map).
    Rows are compact: voxel ``v`` of the ``i``-th copied block is row ``i * res^3 + v``.
    """

    voxel_size: float
    trunc: float
    block_resolution: int
    keys: torch.Tensor        # (n, 3) int64 block coordinates
    uid: torch.Tensor         # (n,) int64 block uids (global voxel ids)
    tsdf: torch.Tensor        # (n * res^3,) float32, normalised by the truncation
    weight: torch.Tensor      # (n * res^3,) float32
    candidates: torch.Tensor  # (m,) int64 rows that may be surface voxels (weight, band)
    counts: torch.Tensor      # (m, classes) counts of the candidates as stored
    unc_mean: torch.Tensor    # (m,) float32
    unc_weight: torch.Tensor  # (m,) float32
    color: torch.Tensor       # (m, 3) float32
    _sorted: tuple[torch.Tensor, torch.Tensor] | None = field(default=None, init=False, repr=False)

    def _rows_of_blocks(self, blk: torch.Tensor) -> torch.Tensor:
        """Copied-block row of block coordinates (N, 3), -1 where the block was not copied."""
        if self._sorted is None:  # the block-code table, built once per snapshot, outside any lock
            self._sorted = torch.sort(block_code(self.keys))
        codes, order = self._sorted
        q = block_code(blk)
        if codes.shape[0] == 0:
            return torch.full_like(q, -1)
        pos = torch.searchsorted(codes, q).clamp(max=codes.shape[0] - 1)
        return torch.where(codes[pos] == q, order[pos], torch.full_like(q, -1))

    def _neighbour(self, rows: torch.Tensor, bi: torch.Tensor, local: torch.Tensor, ax: int, sgn: int) -> torch.Tensor:
        """Row of the 6-neighbour ``sgn`` along axis ``ax`` of the voxels at ``rows`` (block row ``bi``,
        local coords ``local``); -1 where its block was not copied."""
        r = self.block_resolution
        stride = r**ax  # linear index = (z * r + y) * r + x
        out = local[:, ax] == (r - 1 if sgn > 0 else 0)  # the neighbour lies in the next block
        nb = rows + sgn * stride
        if bool(out.any()):
            oi = out.nonzero().squeeze(1)
            key = self.keys[bi[oi]].clone()
            key[:, ax] += sgn
            blk = self._rows_of_blocks(key)
            wrapped = nb[oi] - bi[oi] * r**3 - sgn * r * stride  # local index in the next block
            nb = nb.clone()
            nb[oi] = torch.where(blk >= 0, blk * r**3 + wrapped, torch.full_like(blk, -1))
        return nb

    def surface(self) -> Surface:
        """Zero-crossing voxels: a candidate with ``|sdf| <= half a voxel`` or a sign change to an
        observed 6-neighbour.  These are the cells a ray-cast hit can land in, so rendered voxel
        ids are (nearly always) found here.  Runs with the process's torch threads as they are: it
        may run beside the map's own calls, and thread counts are process-wide."""
        r, vs = self.block_resolution, self.voxel_size
        res3 = r**3
        dev = self.tsdf.device
        k = self.candidates
        tsdf, wgt = self.tsdf, self.weight
        t0 = tsdf[k]
        sdf_m = t0 * self.trunc
        bi = torch.div(k, res3, rounding_mode="floor")
        local = local_coords(r, dev)[k % res3]
        coords = self.keys[bi] * r + local
        # normals: central differences of the TSDF (one-sided at unobserved neighbours)
        grad = torch.zeros((k.shape[0], 3), dtype=torch.float32, device=dev)
        crossing = sdf_m.abs() <= 0.5 * vs
        for ax in range(3):
            vals = []
            for sgn in (1, -1):
                ln = self._neighbour(k, bi, local, ax, sgn)
                ok = ln >= 0
                lc = ln.clamp(min=0)
                ok &= wgt[lc] > 0
                tn = torch.where(ok, tsdf[lc], t0)
                crossing |= ok & (tn * t0 <= 0)
                vals.append((tn, ok))
            (tp, okp), (tm, okm) = vals
            span = okp.to(torch.float32) + okm.to(torch.float32)
            grad[:, ax] = torch.where(span > 0, (tp - tm) / span.clamp(min=1), torch.zeros_like(tp))
        sel = crossing.nonzero().squeeze(1)
        rows, sdf_m, coords, grad = k[sel], sdf_m[sel], coords[sel], grad[sel]
        norm = torch.linalg.norm(grad, dim=1, keepdim=True)
        normals = torch.where(norm > 1e-9, grad / norm.clamp(min=1e-9), torch.zeros_like(grad))
        # projective TSDF overestimates distances by 1/cos(view angle); the gradient magnitude
        # (1 for a true SDF) measures that factor, so divide it out before projecting
        gmag = (norm.squeeze(1) * (self.trunc / vs)).clamp(min=1.0, max=4.0)
        centre = (coords.to(torch.float32) + 0.5) * vs
        points = centre - (sdf_m / gmag)[:, None] * normals
        labels, votes, unc = voxel_semantics(counts_int32(self.counts[sel]), self.unc_mean[sel], self.unc_weight[sel])
        ids = self.uid[torch.div(rows, res3, rounding_mode="floor")] * res3 + rows % res3
        order = torch.argsort(ids)
        return Surface(
            points=points[order].cpu().numpy().astype(np.float32),
            normals=normals[order].cpu().numpy().astype(np.float32),
            voxel_ids=ids[order].cpu().numpy(),
            voxel_coords=coords[order].cpu().numpy(),
            labels=labels[order].cpu().numpy().astype(np.uint16),
            votes=votes[order].cpu().numpy().astype(np.int32),
            uncertainty=unc[order].cpu().numpy().astype(np.float32),
            weight=wgt[rows][order].cpu().numpy().astype(np.float32),
            colors=np.clip(self.color[sel][order].cpu().numpy() + 0.5, 0, 255).astype(np.uint8),
        )


def take_snapshot(volume: TsdfVolume, weight_threshold: float, band_voxels: float) -> SurfaceSnapshot:
    """Copy what the surface needs out of the grid: the TSDF and weight of the allocated blocks
    and the semantics of the candidate voxels (weight >= threshold, ``|sdf|`` within
    ``band_voxels``).  This is the only part that reads the grid."""
    buf, keys = volume.active()
    res3 = volume.res3
    lin = (buf[:, None] * res3 + torch.arange(res3, device=volume.tdev)[None]).reshape(-1)
    tsdf = volume.attr("tsdf").reshape(-1)[lin]  # indexing copies
    wgt = volume.attr("weight").reshape(-1)[lin]
    keep = (wgt >= weight_threshold) & (wgt > 0) & ((tsdf * volume.trunc).abs() <= band_voxels * volume.voxel_size)
    cand = keep.nonzero().squeeze(1)
    lc = lin[cand]
    return SurfaceSnapshot(
        voxel_size=volume.voxel_size, trunc=volume.trunc, block_resolution=volume.block_resolution,
        keys=keys, uid=volume.uid[buf], tsdf=tsdf, weight=wgt,
        candidates=cand, counts=volume.raw_counts()[lc],
        unc_mean=volume.attr("unc_mean").reshape(-1)[lc],
        unc_weight=volume.attr("unc_weight").reshape(-1)[lc],
        color=volume.attr("color").reshape(-1, 3)[lc])
