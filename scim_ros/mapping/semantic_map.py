"""Paper step 2: volumetric semantic map (TSDF + per-voxel class counts + mean uncertainty).

The map is an Open3D tensor ``VoxelBlockGrid`` (sparse hash of dense ``res^3`` voxel blocks) with
the attributes ``tsdf``, ``weight``, ``color``, ``counts`` (one vote counter per class),
``unc_mean`` and ``unc_weight`` (running mean of the pixel uncertainty).  Integration (TSDF and
semantics) is one vectorised torch pass on the grid's own memory (zero-copy through dlpack), so
it runs on the grid's device; rendering uses Open3D's ``ray_cast`` (see ``rendering``).

Conventions that matter to users:

* **Voxel centres.** Open3D's ray caster samples voxel ``floor(x / voxel_size)`` for a point
  ``x`` (it treats voxel ``i`` as the cell ``[i, i+1) * voxel_size``) while its integrator stores
  voxel ``i`` at ``i * voxel_size``; together that biases rendered depth by half a voxel.  We
  integrate in a frame shifted by half a voxel, so voxel ``i`` holds the field at the *cell
  centre* ``(i + 0.5) * voxel_size`` (world) and both kernels agree.  Open3D also truncates the
  projected pixel coordinate; integration uses ``K`` shifted by half a pixel so it rounds.
* **Global voxel ids.** Every block gets a serial number (``uid``) when it is first allocated;
  a voxel's id is ``uid * res^3 + (z * res + y) * res + x`` (local coordinates in the block).
  Ids are unique over the map's whole life (never reused after clearing), survive save/load
  and device moves, and fit in int32 (``MAX_VOXEL_ID``), so ``/scim/render/voxel_ids`` (32SC1)
  carries them losslessly.  ``Surface.voxel_ids`` and rendered ids are the same id space.
* **Semantics.** A voxel of the frame's blocks receives a vote when it projects into the image
  onto a valid depth ``d`` with ``|d - z| < band`` (band = truncation unless
  ``semantic_band_voxels`` says otherwise), the pixel label is ``1..num_classes`` and the pixel
  uncertainty is finite (when given).  Label 0 pixels do not vote; non-finite uncertainty
  pixels are **dropped and counted** (``stats()['dropped_nonfinite_uncertainty']``).
* **Bad input** (shapes, dtypes, K, pose, label range) raises ``MapInputError`` before the
  grid is touched.  Non-finite / negative / out-of-range depth is invalid depth (counted).
* **Memory** is bounded by ``block_count`` blocks; the grid starts smaller and doubles up to
  it.  A frame that would need more raises ``MapFullError`` (the map is left unchanged).
"""

from __future__ import annotations

import contextlib
import json
import math
import os
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import open3d as o3d
import open3d.core as o3c
import torch
import torch.utils.dlpack as tdl

__all__ = [
    "MAX_VOXEL_ID", "MapError", "MapFullError", "MapInputError", "SemanticMap", "Surface", "SurfaceSnapshot",
]

MAX_VOXEL_ID = 2**31 - 1  # ids must fit the 32SC1 render topic
RENDER_METHODS = ("mesh", "raycast")  # see scim_ros.mapping.rendering
_FORMAT = "scim_ros.semantic_map/1"
_ATTRS = ("tsdf", "weight", "color", "counts", "unc_mean", "unc_weight")
_U16_MAX = 65535


class MapError(Exception):
    """Base class of the mapping errors."""


class MapInputError(MapError, ValueError):
    """An input frame (or a render request) is malformed; the map was not touched."""


class MapFullError(MapError, RuntimeError):
    """The frame needs more voxel blocks than ``block_count`` allows; the map was not touched."""


# ----------------------------------------------------------------------------------------------
# small helpers
# ----------------------------------------------------------------------------------------------

def _to_torch(t: o3c.Tensor) -> torch.Tensor:
    """Zero-copy torch view of an Open3D tensor (same device)."""
    return tdl.from_dlpack(t.to_dlpack())


def _writable(t: torch.Tensor) -> torch.Tensor:
    """Same memory, a dtype torch can write (uint16 -> int16 bit view)."""
    return t.view(torch.int16) if t.dtype == torch.uint16 else t


def _to_o3d(t: torch.Tensor) -> o3c.Tensor:
    """Zero-copy Open3D view of a contiguous torch tensor."""
    return o3c.Tensor.from_dlpack(tdl.to_dlpack(t.contiguous()))


def o3d_device(device: str | o3c.Device) -> o3c.Device:
    """Open3D device from either spelling, Open3D's ('CUDA:0') or torch's ('cuda', 'cuda:1'): one
    ``device`` setting serves the network and the map, whichever library's names a user writes."""
    if isinstance(device, o3c.Device):
        return device
    typ, _, idx = str(device).strip().partition(":")
    if typ.upper() not in ("CPU", "CUDA") or not (idx == "" or idx.isdigit()):
        raise MapInputError(f"device must be 'CPU:0', 'CUDA:<n>', 'cpu', 'cuda' or 'cuda:<n>', got {device!r}")
    return o3c.Device(f"{typ.upper()}:{int(idx or 0)}")


def _torch_device(device: o3c.Device) -> torch.device:
    if device.get_type() == o3c.Device.DeviceType.CUDA:
        return torch.device("cuda", device.get_id())
    return torch.device("cpu")


def _from_numpy(a: np.ndarray, dtype: Any = None) -> torch.Tensor:
    """torch view of a numpy array (copied when read-only or non-contiguous, or to convert)."""
    a = np.asarray(a) if dtype is None else np.asarray(a, dtype=dtype)
    if not (a.flags.writeable and a.flags.c_contiguous):
        a = np.array(a, order="C")
    return torch.from_numpy(a)


def _u16_inc(x: torch.Tensor) -> torch.Tensor:
    """Saturating +1 on uint16 values held in an int16 view (torch cannot write uint16)."""
    v = x.to(torch.int32) & 0xFFFF
    v = torch.clamp(v + 1, max=_U16_MAX)
    return torch.where(v > 32767, v - 65536, v).to(torch.int16)


def _counts_int32(raw: torch.Tensor) -> torch.Tensor:
    """Stored class counts (int16 view of uint16, or float32) as int32."""
    return raw.to(torch.int32) & 0xFFFF if raw.dtype == torch.int16 else raw.to(torch.int32)


def _voxel_semantics(cnt: torch.Tensor, unc_mean: torch.Tensor, unc_weight: torch.Tensor
                     ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """(labels int64, votes int64, uncertainty float32) of voxels from their int32 class counts and
    uncertainty mean / weight: the label is the argmax (ties -> lowest id; torch returns the first
    maximum), 0 without votes; the uncertainty NaN without any."""
    best, arg = cnt.max(dim=1)
    labels = torch.where(best > 0, arg + 1, torch.zeros_like(arg))
    votes = cnt.sum(dim=1, dtype=torch.int64)
    return labels, votes, torch.where(unc_weight > 0, unc_mean, torch.full_like(unc_mean, float("nan")))


def _local_coords(r: int, device: torch.device) -> torch.Tensor:
    """(r^3, 3) local x, y, z of a block's voxels; row = linear index ``(z * r + y) * r + x``."""
    zz, yy, xx = torch.meshgrid(torch.arange(r), torch.arange(r), torch.arange(r), indexing="ij")
    return torch.stack([xx, yy, zz], -1).reshape(-1, 3).to(device)


def _block_code(blk: torch.Tensor) -> torch.Tensor:
    """One int64 per block coordinate triple (|coordinate| < 2^20), for sorting and look-ups."""
    return ((blk[:, 0] + 2**20) << 42) | ((blk[:, 1] + 2**20) << 21) | (blk[:, 2] + 2**20)


@contextlib.contextmanager
def thread_limits(torch_threads: int | None, o3d_threads: int | None):
    """Scoped torch / Open3D (TBB) thread counts: both pools are process-wide, and on a small
    shared CPU an oversubscribed torch pool is many times slower than one thread."""
    prev_t = torch.get_num_threads()
    prev_o = o3d.utility.get_max_threads()
    try:
        if torch_threads is not None and torch_threads != prev_t:
            torch.set_num_threads(int(torch_threads))
        if o3d_threads is not None and o3d_threads != prev_o:
            o3d.utility.set_max_threads(int(o3d_threads))
        yield
    finally:
        if torch_threads is not None and torch.get_num_threads() != prev_t:
            torch.set_num_threads(prev_t)
        if o3d_threads is not None and o3d.utility.get_max_threads() != prev_o:
            o3d.utility.set_max_threads(prev_o)


def check_intrinsics(K: Any, what: str = "K") -> np.ndarray:
    """3x3 finite pinhole intrinsics with positive focal lengths, as float64."""
    if K is None:
        raise MapInputError(f"{what} is missing (need a 3x3 intrinsic matrix)")
    K = np.asarray(K, dtype=np.float64)
    if K.shape != (3, 3):
        raise MapInputError(f"{what} must be 3x3, got shape {K.shape}")
    if not np.all(np.isfinite(K)):
        raise MapInputError(f"{what} has non-finite entries")
    if K[0, 0] <= 0 or K[1, 1] <= 0 or not np.allclose(K[2], [0, 0, 1]) or K[1, 0] != 0 or abs(K[0, 1]) > 1e-9:
        raise MapInputError(f"{what} is not a pinhole matrix [[fx,0,cx],[0,fy,cy],[0,0,1]] with fx,fy>0: {K.tolist()}")
    return K


def check_pose(T: Any, what: str = "pose", tol: float = 1e-3) -> np.ndarray:
    """4x4 finite rigid camera-to-world transform (orthonormal rotation, det +1), as float64."""
    if T is None:
        raise MapInputError(f"{what} is missing (need a 4x4 camera-to-world matrix)")
    T = np.asarray(T, dtype=np.float64)
    if T.shape != (4, 4):
        raise MapInputError(f"{what} must be 4x4, got shape {T.shape}")
    if not np.all(np.isfinite(T)):
        raise MapInputError(f"{what} has non-finite entries (NaN/inf pose)")
    if not np.allclose(T[3], [0, 0, 0, 1], atol=tol):
        raise MapInputError(f"{what} last row must be [0,0,0,1], got {T[3].tolist()}")
    R = T[:3, :3]
    err = float(np.abs(R.T @ R - np.eye(3)).max())
    if err > tol or np.linalg.det(R) < 0:
        raise MapInputError(f"{what} rotation is not orthonormal with det +1 (max |R^T R - I| = {err:.2e})")
    return T


def _atomic_path(path: Path, suffix: str) -> tuple[int, str]:
    return tempfile.mkstemp(prefix=f".{path.name}.", suffix=f".tmp{suffix}", dir=path.parent)


# ----------------------------------------------------------------------------------------------
# surface
# ----------------------------------------------------------------------------------------------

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

    def pointcloud_fields(self) -> dict[str, np.ndarray]:
        """Fields of the ``/scim/map/voxels`` PointCloud2 (for ``conversions.arrays_to_pointcloud2``)."""
        return {
            "x": self.points[:, 0].astype(np.float32), "y": self.points[:, 1].astype(np.float32),
            "z": self.points[:, 2].astype(np.float32), "label": self.labels.astype(np.uint16),
            "uncertainty": self.uncertainty.astype(np.float32), "weight": self.weight.astype(np.float32),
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
            self._sorted = torch.sort(_block_code(self.keys))
        codes, order = self._sorted
        q = _block_code(blk)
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
        local = _local_coords(r, dev)[k % res3]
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
        labels, votes, unc = _voxel_semantics(_counts_int32(self.counts[sel]), self.unc_mean[sel], self.unc_weight[sel])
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


# ----------------------------------------------------------------------------------------------
# the map
# ----------------------------------------------------------------------------------------------

@dataclass
class _Counters:
    frames_integrated: int = 0
    frames_rejected: int = 0
    invalid_depth_pixels: int = 0
    dropped_nonfinite_uncertainty: int = 0
    label_votes: int = 0
    blocks_cleared: int = 0
    last_integrate_ms: float = 0.0
    last_semantic_ms: float = 0.0
    extra: dict = field(default_factory=dict)


class SemanticMap:
    """Semantic TSDF map: integrate RGB-D + labels + uncertainty, ray-cast it into any pose.

    Parameters follow the paper's setup: 3 cm voxels, truncation ``trunc_voxels`` voxels,
    depth range ``[depth_min, depth_max]`` m.  ``block_count`` bounds memory (blocks of
    ``block_resolution^3`` voxels); ``initial_block_count`` is the first allocation, doubled on
    demand.  ``clear_radius`` (m) drops blocks whose centre is further than that from the
    camera before each frame.  ``o3d_threads`` / ``torch_threads`` are the thread counts of
    Open3D (TBB, ``o3d.utility.set_max_threads``) and torch while the map works (set for the
    call, restored after; None = leave as is).  torch defaults to 1 thread: the update runs on
    ~1e5-1e6 element tensors, and a 2-thread pool on a loaded 2-core machine was ~15x slower.
    """

    def __init__(
        self,
        voxel_size: float = 0.03,
        trunc_voxels: float = 3.0,
        depth_min: float = 0.1,
        depth_max: float = 5.0,
        block_resolution: int = 8,
        block_count: int = 50000,
        num_classes: int = 40,
        device: str = "CPU:0",
        clear_radius: float | None = None,
        o3d_threads: int | None = None,
        *,
        torch_threads: int | None = 1,
        initial_block_count: int = 1024,
        counts_dtype: str = "uint16",
        semantic_band_voxels: float | None = None,
        render_weight_threshold: float = 1.0,
        render_method: str = "mesh",
    ) -> None:
        if not (voxel_size > 0 and math.isfinite(voxel_size)):
            raise MapInputError(f"voxel_size must be > 0, got {voxel_size}")
        if not (trunc_voxels >= 1.0):
            raise MapInputError(f"trunc_voxels must be >= 1, got {trunc_voxels}")
        if not (0 <= depth_min < depth_max):
            raise MapInputError(f"need 0 <= depth_min < depth_max, got {depth_min}, {depth_max}")
        if block_resolution not in (4, 8, 16):
            raise MapInputError(f"block_resolution must be 4, 8 or 16, got {block_resolution}")
        if int(num_classes) < 1:
            raise MapInputError(f"num_classes must be >= 1, got {num_classes}")
        if render_method not in RENDER_METHODS:
            raise MapInputError(f"render_method must be one of {RENDER_METHODS}, got {render_method!r}")
        if counts_dtype not in ("uint16", "float32"):
            raise MapInputError(f"counts_dtype must be 'uint16' or 'float32', got {counts_dtype!r}")
        res3 = block_resolution**3
        max_blocks = (MAX_VOXEL_ID + 1) // res3
        if not (1 <= block_count <= max_blocks):
            raise MapInputError(f"block_count must be in [1, {max_blocks}] (int32 voxel ids), got {block_count}")
        if clear_radius is not None and not clear_radius > 0:
            raise MapInputError(f"clear_radius must be > 0 or None, got {clear_radius}")
        self.voxel_size = float(voxel_size)
        self.trunc_voxels = float(trunc_voxels)
        self.depth_min = float(depth_min)
        self.depth_max = float(depth_max)
        self.block_resolution = int(block_resolution)
        self.block_count = int(block_count)
        self.num_classes = int(num_classes)
        self.clear_radius = None if clear_radius is None else float(clear_radius)
        self.counts_dtype = counts_dtype
        self.semantic_band_voxels = None if semantic_band_voxels is None else float(semantic_band_voxels)
        self.render_weight_threshold = float(render_weight_threshold)
        self.render_method = render_method
        for name, n in (("o3d_threads", o3d_threads), ("torch_threads", torch_threads)):
            if n is not None and int(n) < 1:
                raise MapInputError(f"{name} must be >= 1 or None, got {n}")
        self.o3d_threads = o3d_threads
        self.torch_threads = torch_threads

        self.device = o3d_device(device)
        self._tdev = _torch_device(self.device)
        if self._tdev.type == "cuda" and not (o3c.cuda.is_available() and torch.cuda.is_available()):
            raise MapInputError(f"device {device} needs CUDA builds of open3d and torch (available: "
                                f"open3d {o3c.cuda.is_available()}, torch {torch.cuda.is_available()})")
        self._res3 = res3
        cap = int(min(self.block_count, max(16, initial_block_count)))
        cdt = o3c.uint16 if counts_dtype == "uint16" else o3c.float32
        self._vbg = o3d.t.geometry.VoxelBlockGrid(
            _ATTRS, (o3c.float32, o3c.float32, o3c.float32, cdt, o3c.float32, o3c.float32),
            (1, 1, 3, self.num_classes, 1, 1), self.voxel_size, self.block_resolution, cap, self.device)
        self._uid = torch.full((cap,), -1, dtype=torch.int64, device=self._tdev)  # buf index -> block uid
        self._uid_keys = torch.zeros((max(cap, 16), 3), dtype=torch.int32, device=self._tdev)  # uid -> key
        self._next_uid = 0
        self._local = _local_coords(self.block_resolution, self._tdev)  # (res3, 3) x,y,z; row = linear idx
        self._c = _Counters()
        self._frag_capacity: int | None = None  # open3d range-map buffer, sized by rendering on first use
        self._revision = 0  # bumped by every change of the grid: keys rendering's cached surface mesh
        self._mesh_cache: Any = None

    # ------------------------------------------------------------------ properties
    @property
    def frames_integrated(self) -> int:
        return self._c.frames_integrated

    @property
    def trunc(self) -> float:
        """Truncation distance in metres."""
        return self.trunc_voxels * self.voxel_size

    @property
    def grid(self) -> o3d.t.geometry.VoxelBlockGrid:
        """The underlying Open3D grid (voxel ``i`` sits at world ``(i + 0.5) * voxel_size``)."""
        return self._vbg

    def config(self) -> dict:
        """Constructor arguments (what ``save`` records)."""
        return dict(voxel_size=self.voxel_size, trunc_voxels=self.trunc_voxels, depth_min=self.depth_min,
                    depth_max=self.depth_max, block_resolution=self.block_resolution,
                    block_count=self.block_count, num_classes=self.num_classes, clear_radius=self.clear_radius,
                    counts_dtype=self.counts_dtype, semantic_band_voxels=self.semantic_band_voxels,
                    render_weight_threshold=self.render_weight_threshold, render_method=self.render_method)

    # ------------------------------------------------------------------ memory
    def _bytes_per_block(self) -> int:
        return sum(int(np.prod(self._vbg.attribute(a).shape[1:])) * self._vbg.attribute(a).dtype.byte_size()
                   for a in _ATTRS) + 12 + 8  # + key + uid

    def memory_bytes(self) -> int:
        """Bytes allocated for the voxel blocks (capacity, not just the used blocks)."""
        return self._vbg.hashmap().capacity() * self._bytes_per_block()

    def stats(self) -> dict:
        """Blocks used / allocated / allowed, bytes, counters."""
        hm = self._vbg.hashmap()
        bpb = self._bytes_per_block()
        c = self._c
        return {
            "blocks_used": int(hm.size()), "blocks_allocated": int(hm.capacity()), "block_count": self.block_count,
            "bytes_per_block": bpb, "bytes_used": int(hm.size()) * bpb, "bytes_allocated": self.memory_bytes(),
            "bytes_max": self.block_count * bpb, "voxel_size": self.voxel_size,
            "block_resolution": self.block_resolution, "frames_integrated": c.frames_integrated,
            "frames_rejected": c.frames_rejected, "invalid_depth_pixels": c.invalid_depth_pixels,
            "dropped_nonfinite_uncertainty": c.dropped_nonfinite_uncertainty, "label_votes": c.label_votes,
            "blocks_cleared": c.blocks_cleared, "blocks_ever": self._next_uid,
            "last_integrate_ms": c.last_integrate_ms, "last_semantic_ms": c.last_semantic_ms,
            "device": str(self.device),
        }

    # ------------------------------------------------------------------ frames
    def _shifted(self, K: np.ndarray, pose: np.ndarray) -> tuple[o3c.Tensor, o3c.Tensor, np.ndarray]:
        """Intrinsic and grid-frame extrinsic: grid coordinate ``i * voxel_size`` is world
        ``(i + 0.5) * voxel_size`` (cell centres, as the ray caster samples them)."""
        shift = np.eye(4)
        shift[:3, 3] = 0.5 * self.voxel_size
        E = np.linalg.inv(pose) @ shift  # grid frame -> camera
        return o3c.Tensor(K), o3c.Tensor(E), E

    def _validate_frame(self, depth, K, pose, labels, uncertainty, color):
        if depth is None:
            raise MapInputError("depth is missing")
        depth = np.asarray(depth)
        if depth.ndim != 2 or depth.shape[0] < 1 or depth.shape[1] < 1:
            raise MapInputError(f"depth must be an H x W image, got shape {depth.shape}")
        if not np.issubdtype(depth.dtype, np.floating):
            raise MapInputError(f"depth must be float metres (convert mm first), got dtype {depth.dtype}")
        H, W = depth.shape
        K = check_intrinsics(K)
        pose = check_pose(pose)
        if labels is not None:
            labels = np.asarray(labels)
            if labels.shape != (H, W):
                raise MapInputError(f"labels shape {labels.shape} != depth shape {(H, W)}")
            if not np.issubdtype(labels.dtype, np.integer):
                raise MapInputError(f"labels must be integer ids, got dtype {labels.dtype}")
            if labels.size:
                lo, hi = int(labels.min()), int(labels.max())
                if lo < 0 or hi > self.num_classes:
                    raise MapInputError(f"labels out of range [0, {self.num_classes}] (got min {lo}, max {hi}); "
                                        "construct the map with a larger num_classes")
        if uncertainty is not None:
            uncertainty = np.asarray(uncertainty)
            if uncertainty.shape != (H, W):
                raise MapInputError(f"uncertainty shape {uncertainty.shape} != depth shape {(H, W)}")
            if not np.issubdtype(uncertainty.dtype, np.floating):
                raise MapInputError(f"uncertainty must be float, got dtype {uncertainty.dtype}")
        if color is not None:
            color = np.asarray(color)
            if color.shape != (H, W, 3):
                raise MapInputError(f"color shape {color.shape} != {(H, W, 3)} (must match depth)")
            if color.dtype != np.uint8:
                raise MapInputError(f"color must be uint8 RGB, got dtype {color.dtype}")
        d = depth.astype(np.float32, copy=True)
        bad = ~np.isfinite(d) | (d < self.depth_min) | (d > self.depth_max)
        d[bad] = 0.0
        return d, K, pose, labels, uncertainty, color, int(bad.sum())

    def integrate(self, depth: np.ndarray, K: np.ndarray, pose: np.ndarray, labels: np.ndarray | None = None,
                  uncertainty: np.ndarray | None = None, color: np.ndarray | None = None) -> None:
        """Fuse one frame (depth m, 3x3 K, 4x4 camera-to-world pose, optional labels/uncertainty/colour).

        Raises ``MapInputError`` / ``MapFullError`` without touching the map.
        """
        with thread_limits(self.torch_threads, self.o3d_threads):
            self._integrate(depth, K, pose, labels, uncertainty, color)

    def _integrate(self, depth, K, pose, labels, uncertainty, color) -> None:
        t0 = time.perf_counter()
        try:
            d, K, pose, labels, uncertainty, color, n_bad = self._validate_frame(
                depth, K, pose, labels, uncertainty, color)
            Kt, E, E_np = self._shifted(K, pose)
            dev = self.device
            dimg = o3d.t.geometry.Image(o3c.Tensor(d).to(dev))
            hm = self._vbg.hashmap()
            bc = self._vbg.compute_unique_block_coordinates(dimg, Kt, E, 1.0, self.depth_max, self.trunc_voxels)
            far = None
            if self.clear_radius is not None:
                # the map keeps only blocks within the radius: drop the others, integrate none beyond
                bc = self._within_radius(bc, pose)
                far = self._far_blocks(pose)
            n_far = 0 if far is None else int(far.shape[0])
            n_new = 0
            if bc.shape[0] > 0:
                _, found = hm.find(bc)
                new_keys = bc[found.logical_not()]
                n_new = int(new_keys.shape[0])
            need = int(hm.size()) - n_far + n_new
            if need > self.block_count:
                raise MapFullError(
                    f"semantic map is full: this frame needs {need} voxel blocks but block_count = "
                    f"{self.block_count} ({self.block_count * self._bytes_per_block() / 1e6:.0f} MB); "
                    "construct SemanticMap with a larger block_count or set clear_radius")
            if self._next_uid + n_new > (MAX_VOXEL_ID + 1) // self._res3:
                raise MapFullError("voxel id space (int32) exhausted: too many blocks allocated over the map's life")
        except MapError:
            self._c.frames_rejected += 1
            raise
        # ---- from here on the frame is accepted and the grid is modified
        if n_far:
            hm.erase(far)
            self._c.blocks_cleared += n_far
        if n_new:
            self._ensure_capacity(int(hm.size()) + n_new)
            hm = self._vbg.hashmap()
            buf_new, ok = hm.activate(new_keys)
            buf_new_t = _to_torch(buf_new).to(torch.int64)
            ok_t = _to_torch(ok)
            if not bool(ok_t.all()):  # cannot happen: keys were checked absent and unique
                raise RuntimeError("open3d failed to activate new voxel blocks")
            self._init_blocks(buf_new_t, _to_torch(new_keys))
        if int(self._vbg.hashmap().capacity()) != int(self._uid.shape[0]):  # open3d grew the map by itself
            self._rebuild_uids()
        sem_s = 0.0
        if bc.shape[0] > 0:
            sem_s = self._integrate_frame(bc, d, K, E_np, labels, uncertainty, color)
        t2 = time.perf_counter()
        c = self._c
        self._revision += 1
        c.frames_integrated += 1
        c.invalid_depth_pixels += n_bad
        c.last_integrate_ms = (t2 - t0) * 1e3
        c.last_semantic_ms = sem_s * 1e3

    def _within_radius(self, bc: o3c.Tensor, pose: np.ndarray) -> o3c.Tensor:
        if bc.shape[0] == 0:
            return bc
        keys = _to_torch(bc).to(torch.float64)
        bsize = self.voxel_size * self.block_resolution
        cam = torch.as_tensor(pose[:3, 3], dtype=torch.float64, device=self._tdev)
        near = torch.linalg.norm((keys + 0.5) * bsize - cam, dim=1) <= self.clear_radius
        return _to_o3d(_to_torch(bc)[near].clone())

    def _far_blocks(self, pose: np.ndarray) -> o3c.Tensor | None:
        hm = self._vbg.hashmap()
        if hm.size() == 0:
            return None
        keys = _to_torch(hm.key_tensor()[hm.active_buf_indices().to(o3c.int64)]).to(torch.float64)
        bsize = self.voxel_size * self.block_resolution
        centres = (keys + 0.5) * bsize
        cam = torch.as_tensor(pose[:3, 3], dtype=torch.float64, device=self._tdev)
        far = torch.linalg.norm(centres - cam, dim=1) > self.clear_radius
        if not bool(far.any()):
            return None
        return _to_o3d(keys[far].round().to(torch.int32))

    def _ensure_capacity(self, n: int) -> None:
        """Grow the hash map (doubling, capped at block_count) and carry the block uids along."""
        hm = self._vbg.hashmap()
        cap = int(hm.capacity())
        if n <= cap:
            return
        new_cap = min(self.block_count, max(n, 2 * cap))
        if hm.size() == 0:
            hm.reserve(new_cap)
            self._uid = torch.full((int(hm.capacity()),), -1, dtype=torch.int64, device=self._tdev)
            return
        active = hm.active_buf_indices().to(o3c.int64)
        keys = hm.key_tensor()[active].clone()
        uids = self._uid[_to_torch(active)].clone()
        hm.reserve(new_cap)
        buf, ok = hm.find(keys)
        if not bool(_to_torch(ok).all()):
            raise RuntimeError("open3d lost voxel blocks while growing the hash map")
        self._uid = torch.full((int(hm.capacity()),), -1, dtype=torch.int64, device=self._tdev)
        self._uid[_to_torch(buf).to(torch.int64)] = uids

    def _init_blocks(self, buf: torch.Tensor, keys: torch.Tensor) -> None:
        """Zero new blocks (Open3D reuses freed slots without clearing) and give them uids."""
        for a in _ATTRS:
            # unobserved tsdf = +1 (free): the ray caster then strides a truncation per step
            # through unobserved voxels instead of one voxel (weight 0 keeps them out of everything)
            _writable(_to_torch(self._vbg.attribute(a)))[buf] = 1 if a == "tsdf" else 0
        n = int(buf.shape[0])
        uids = torch.arange(self._next_uid, self._next_uid + n, dtype=torch.int64, device=self._tdev)
        self._uid[buf] = uids
        if self._next_uid + n > self._uid_keys.shape[0]:
            grown = torch.zeros((max(2 * self._uid_keys.shape[0], self._next_uid + n), 3), dtype=torch.int32,
                                device=self._tdev)
            grown[: self._next_uid] = self._uid_keys[: self._next_uid]
            self._uid_keys = grown
        self._uid_keys[self._next_uid: self._next_uid + n] = keys.to(torch.int32)
        self._next_uid += n

    def _rebuild_uids(self) -> None:
        """Recover buf index -> uid after open3d re-hashed the map on its own (a safety net:
        every activation is sized beforehand); the newest uid of a key is the live one."""
        hm = self._vbg.hashmap()
        uid = torch.full((int(hm.capacity()),), -1, dtype=torch.int64, device=self._tdev)
        if self._next_uid:
            keys = self._uid_keys[: self._next_uid]
            buf, ok = hm.find(_to_o3d(keys))
            ok_t = _to_torch(ok)
            uid.scatter_reduce_(0, _to_torch(buf).to(torch.int64)[ok_t],
                                torch.arange(self._next_uid, device=self._tdev)[ok_t], reduce="amax")
        self._uid = uid

    def _integrate_frame(self, bc: o3c.Tensor, d: np.ndarray, K: np.ndarray, E: np.ndarray,
                         labels: np.ndarray | None, uncertainty: np.ndarray | None,
                         color: np.ndarray | None) -> float:
        """One vectorised pass over the voxels of the frame's blocks: TSDF, weight and colour
        (as Open3D's integrator: projective sdf, truncated, running mean) and the semantic votes.
        Returns the seconds spent on the semantic part."""
        tdev = self._tdev
        hm = self._vbg.hashmap()
        buf, found = hm.find(bc)
        found_t = _to_torch(found)
        buf_t = _to_torch(buf).to(torch.int64)
        keys = _to_torch(bc).to(torch.float32)
        if not bool(found_t.all()):  # cannot happen (all frame blocks were activated); never write blindly
            buf_t, keys = buf_t[found_t], keys[found_t]
        r, vs, res3 = self.block_resolution, self.voxel_size, self._res3
        R = torch.as_tensor(E[:3, :3], dtype=torch.float32, device=tdev)
        t = torch.as_tensor(E[:3, 3], dtype=torch.float32, device=tdev)
        # camera coordinates = R (key * r * vs) + t  +  R (local * vs): per block + per local offset
        blk = (keys * (r * vs)) @ R.T + t                                   # (M, 3)
        loc = (self._local.to(torch.float32) * vs) @ R.T                    # (res3, 3)
        cam = (blk[:, None, :] + loc[None, :, :]).reshape(-1, 3)           # (M * res3, 3)
        z = cam[:, 2]
        H, W = d.shape
        fx, fy, cx, cy = float(K[0, 0]), float(K[1, 1]), float(K[0, 2]), float(K[1, 2])
        front = z > 1e-6
        inv_z = torch.where(front, 1.0 / z, torch.zeros_like(z))
        u = torch.floor(cam[:, 0] * inv_z * fx + (cx + 0.5))  # nearest pixel (pixel centres at integers)
        v = torch.floor(cam[:, 1] * inv_z * fy + (cy + 0.5))
        inb = front & (u >= 0) & (u < W) & (v >= 0) & (v < H)
        sel = inb.nonzero().squeeze(1)                                      # flat voxel rows in view
        pix = v[sel].to(torch.int64) * W + u[sel].to(torch.int64)
        depth_t = torch.from_numpy(d).to(tdev).reshape(-1)
        dz = depth_t[pix]
        sdf = dz - z[sel]
        trunc = self.trunc
        upd = (dz > 0) & (sdf >= -trunc)
        k = upd.nonzero().squeeze(1)
        sel, pix, sdf = sel[k], pix[k], sdf[k]
        lin = buf_t[torch.div(sel, res3, rounding_mode="floor")] * res3 + sel % res3
        # TSDF + colour (weight 1 per observation)
        tsdf_a = _to_torch(self._vbg.attribute("tsdf")).reshape(-1)
        w_a = _to_torch(self._vbg.attribute("weight")).reshape(-1)
        w = w_a[lin]
        inv = 1.0 / (w + 1.0)
        tsdf_a[lin] = (tsdf_a[lin] * w + torch.clamp(sdf, max=trunc) / trunc) * inv
        if color is not None:
            col_a = _to_torch(self._vbg.attribute("color")).reshape(-1, 3)
            cin = _from_numpy(color).reshape(-1, 3).to(tdev)[pix].to(torch.float32)
            col_a[lin] = (col_a[lin] * w[:, None] + cin) * inv[:, None]
        w_a[lin] = w + 1.0
        if labels is None and uncertainty is None:
            return 0.0
        t_sem = time.perf_counter()
        band = (self.semantic_band_voxels if self.semantic_band_voxels is not None else self.trunc_voxels) * vs
        vote = sdf.abs() < band
        if labels is not None:
            lab = _from_numpy(labels).reshape(-1).to(tdev)[pix].to(torch.int64)  # gather first, convert the few
            vote &= lab > 0
        if uncertainty is not None:
            unc = _from_numpy(uncertainty, np.float32).to(tdev).reshape(-1)[pix]
            fin = torch.isfinite(unc)
            self._c.dropped_nonfinite_uncertainty += int((vote & ~fin).sum())
            vote &= fin
        idx = vote.nonzero().squeeze(1)
        lin = lin[idx]
        if labels is not None and idx.numel():
            cls = lab[idx] - 1
            counts = _to_torch(self._vbg.attribute("counts")).reshape(-1, self.num_classes)
            if self.counts_dtype == "uint16":
                c16 = counts.view(torch.int16)
                c16[lin, cls] = _u16_inc(c16[lin, cls])
            else:
                counts[lin, cls] += 1.0
            self._c.label_votes += int(idx.numel())
        if uncertainty is not None and idx.numel():
            um = _to_torch(self._vbg.attribute("unc_mean")).reshape(-1)
            uw = _to_torch(self._vbg.attribute("unc_weight")).reshape(-1)
            wu = uw[lin]
            um[lin] = (um[lin] * wu + unc[idx]) / (wu + 1.0)
            uw[lin] = wu + 1.0
        return time.perf_counter() - t_sem

    # ------------------------------------------------------------------ lookups
    def _active(self) -> tuple[torch.Tensor, torch.Tensor]:
        """(buf indices int64, keys int64) of the active blocks."""
        hm = self._vbg.hashmap()
        if hm.size() == 0:
            z = torch.zeros((0,), dtype=torch.int64, device=self._tdev)
            return z, torch.zeros((0, 3), dtype=torch.int64, device=self._tdev)
        act = hm.active_buf_indices().to(o3c.int64)
        return _to_torch(act).clone(), _to_torch(hm.key_tensor()[act]).to(torch.int64)

    def active_block_keys(self) -> np.ndarray:
        """(n, 3) int32 block coordinates of the allocated blocks."""
        return self._active()[1].cpu().numpy().astype(np.int32)

    def _split_cells(self, coords: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Integer voxel coords (N, 3) -> (block coords, local coords in the block)."""
        blk = torch.div(coords, self.block_resolution, rounding_mode="floor")
        return blk, coords - blk * self.block_resolution

    def _flat_index(self, buf: torch.Tensor, loc: torch.Tensor) -> torch.Tensor:
        """Flat voxel index ``buf * res3 + local`` (x fastest); -1 where ``buf < 0`` (no block)."""
        r = self.block_resolution
        lin = buf * self._res3 + (loc[:, 2] * r + loc[:, 1]) * r + loc[:, 0]
        return torch.where(buf >= 0, lin, torch.full_like(lin, -1))

    def _find_blocks(self, blk: torch.Tensor) -> torch.Tensor:
        """Buffer index (int64) of block coords (N, 3) in the hash map, -1 where unallocated."""
        buf, ok = self._vbg.hashmap().find(_to_o3d(blk.to(torch.int32)))
        buf_t = _to_torch(buf).to(torch.int64)
        return torch.where(_to_torch(ok), buf_t, torch.full_like(buf_t, -1))

    def _linear_of_coords(self, coords: torch.Tensor) -> torch.Tensor:
        """Flat voxel index (buf * res3 + local) of integer voxel coords (N, 3), -1 where unallocated."""
        if coords.shape[0] == 0:
            return torch.zeros((0,), dtype=torch.int64, device=self._tdev)
        blk, loc = self._split_cells(coords)
        return self._flat_index(self._find_blocks(blk), loc)

    def linear_to_ids(self, lin: torch.Tensor) -> torch.Tensor:
        """Global voxel ids of flat voxel indices (buf * res3 + local); -1 stays -1."""
        ok = lin >= 0
        linc = torch.where(ok, lin, torch.zeros_like(lin))
        ids = self._uid[torch.div(linc, self._res3, rounding_mode="floor")] * self._res3 + linc % self._res3
        return torch.where(ok, ids, torch.full_like(ids, -1))

    def voxel_coords_of(self, voxel_ids: np.ndarray) -> np.ndarray:
        """Integer voxel coordinates (N, 3) int64 of global ids (also for cleared blocks); -1 ids raise."""
        ids = torch.as_tensor(np.asarray(voxel_ids, dtype=np.int64), device=self._tdev).reshape(-1)
        if ids.numel() and (int(ids.min()) < 0 or int(ids.max()) >= self._next_uid * self._res3):
            raise MapInputError("voxel id out of range of this map")
        r = self.block_resolution
        uid = torch.div(ids, self._res3, rounding_mode="floor")
        loc = ids % self._res3
        key = self._uid_keys[uid].to(torch.int64)
        xyz = torch.stack([loc % r, (loc // r) % r, loc // (r * r)], 1)
        return (key * r + xyz).cpu().numpy()

    def class_counts(self, voxel_ids: np.ndarray) -> np.ndarray:
        """(N, num_classes) vote counts of voxels by global id (zeros for ids not in the map now)."""
        ids = np.asarray(voxel_ids, dtype=np.int64).reshape(-1)
        out = np.zeros((ids.shape[0], self.num_classes), dtype=np.int64)
        ok = ids >= 0
        if not ok.any():
            return out
        coords = torch.as_tensor(self.voxel_coords_of(ids[ok]), device=self._tdev)
        lin = self._linear_of_coords(coords)
        # a slot may have been cleared and reused by another block: check the uid too
        lin = torch.where(self.linear_to_ids(lin) == torch.as_tensor(ids[ok], device=self._tdev), lin, -1)
        good = lin >= 0
        cnt = self._gather_counts(lin[good])
        sub = np.zeros((int(ok.sum()), self.num_classes), dtype=np.int64)
        sub[good.cpu().numpy()] = cnt.cpu().numpy()
        out[ok] = sub
        return out

    def _raw_counts(self) -> torch.Tensor:
        """(voxels, num_classes) class counts as stored (uint16 seen as int16: torch indexes no uint16)."""
        counts = _to_torch(self._vbg.attribute("counts")).reshape(-1, self.num_classes)
        return counts.view(torch.int16) if self.counts_dtype == "uint16" else counts

    def _gather_counts(self, lin: torch.Tensor) -> torch.Tensor:
        return _counts_int32(self._raw_counts()[lin])

    def lookup(self, lin: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """(labels int64, votes int64, uncertainty float32 NaN=none) of flat voxel indices (all >= 0).

        Many pixels share a voxel: the class counts are read once per distinct voxel."""
        if lin.shape[0] == 0:
            e = torch.zeros((0,), dtype=torch.int64, device=self._tdev)
            return e, e, torch.zeros((0,), dtype=torch.float32, device=self._tdev)
        uniq, inv = torch.unique(lin, return_inverse=True)
        labels, votes, unc = _voxel_semantics(self._gather_counts(uniq),
                                              _to_torch(self._vbg.attribute("unc_mean")).reshape(-1)[uniq],
                                              _to_torch(self._vbg.attribute("unc_weight")).reshape(-1)[uniq])
        return labels[inv], votes[inv], unc[inv]

    def _linear_of_cells(self, cells: torch.Tensor) -> torch.Tensor:
        """Like ``_linear_of_coords`` for many points in few blocks: one hash look-up per block."""
        if cells.shape[0] == 0:
            return torch.zeros((0,), dtype=torch.int64, device=self._tdev)
        blk, loc = self._split_cells(cells)
        ucode, inv = torch.unique(_block_code(blk), return_inverse=True)
        ublk = torch.stack([(ucode >> 42) - 2**20, ((ucode >> 21) & (2**21 - 1)) - 2**20,
                            (ucode & (2**21 - 1)) - 2**20], 1)
        return self._flat_index(self._find_blocks(ublk)[inv], loc)

    # ------------------------------------------------------------------ outputs
    def render(self, K: np.ndarray, pose: np.ndarray, width: int, height: int, **kwargs: Any):
        """Ray-cast the map into a camera (see ``scim_ros.mapping.rendering.render``)."""
        from scim_ros.mapping.rendering import render

        return render(self, K, pose, width, height, **kwargs)

    def surface(self, weight_threshold: float = 1.0, band_voxels: float | None = None) -> Surface:
        """Zero-crossing voxels (see :class:`SurfaceSnapshot`), with the map's thread counts."""
        with thread_limits(self.torch_threads, self.o3d_threads):
            return self.surface_snapshot(weight_threshold, band_voxels).surface()

    def surface_snapshot(self, weight_threshold: float = 1.0, band_voxels: float | None = None) -> SurfaceSnapshot:
        """Copy what the surface needs out of the grid: the TSDF and weight of the allocated blocks
        and the semantics of the candidate voxels (weight >= threshold, ``|sdf|`` within
        ``band_voxels``, default the truncation).  This is the only part that reads the grid, so a
        caller sharing the map between threads holds its lock for the copy alone and runs
        :meth:`SurfaceSnapshot.surface` (the expensive part) while the map integrates on."""
        band_voxels = self.trunc_voxels if band_voxels is None else float(band_voxels)
        with thread_limits(self.torch_threads, self.o3d_threads):
            buf, keys = self._active()
            res3 = self._res3
            lin = (buf[:, None] * res3 + torch.arange(res3, device=self._tdev)[None]).reshape(-1)
            tsdf = _to_torch(self._vbg.attribute("tsdf")).reshape(-1)[lin]  # indexing copies
            wgt = _to_torch(self._vbg.attribute("weight")).reshape(-1)[lin]
            keep = (wgt >= weight_threshold) & (wgt > 0) & ((tsdf * self.trunc).abs() <= band_voxels * self.voxel_size)
            cand = keep.nonzero().squeeze(1)
            lc = lin[cand]
            return SurfaceSnapshot(
                voxel_size=self.voxel_size, trunc=self.trunc, block_resolution=self.block_resolution,
                keys=keys, uid=self._uid[buf], tsdf=tsdf, weight=wgt,
                candidates=cand, counts=self._raw_counts()[lc],
                unc_mean=_to_torch(self._vbg.attribute("unc_mean")).reshape(-1)[lc],
                unc_weight=_to_torch(self._vbg.attribute("unc_weight")).reshape(-1)[lc],
                color=_to_torch(self._vbg.attribute("color")).reshape(-1, 3)[lc])

    def export_ply(self, path: str | os.PathLike, weight_threshold: float = 1.0) -> Path:
        """Surface points coloured by class (``classes.palette``) with label/uncertainty/id fields."""
        from scim_ros.data.classes import palette

        path = Path(path)
        s = self.surface(weight_threshold)
        pal = palette(max(256, self.num_classes + 1))
        pc = o3d.t.geometry.PointCloud(o3c.Tensor(s.points))
        pc.point.normals = o3c.Tensor(s.normals)
        pc.point.colors = o3c.Tensor(pal[s.labels.astype(np.int64)].astype(np.float32) / 255.0)
        pc.point.label = o3c.Tensor(s.labels.astype(np.int32)[:, None])
        pc.point.uncertainty = o3c.Tensor(s.uncertainty[:, None])
        pc.point.weight = o3c.Tensor(s.weight[:, None])
        pc.point.voxel_id = o3c.Tensor(s.voxel_ids.astype(np.int32)[:, None])  # PLY has no int64; ids < 2**31
        fd, tmp = _atomic_path(path, ".ply")
        os.close(fd)
        try:
            if not o3d.t.io.write_point_cloud(tmp, pc, write_ascii=False):
                raise OSError(f"open3d could not write {path}")
            os.replace(tmp, path)
        finally:
            if os.path.exists(tmp):
                os.unlink(tmp)
        return path

    # ------------------------------------------------------------------ persistence
    def save(self, path: str | os.PathLike, compress: bool = True) -> Path:
        """Write the whole map to one .npz (atomically: temp file in the same folder + os.replace)."""
        path = Path(path)
        buf, keys = self._active()
        order = np.lexsort(keys.cpu().numpy().T[::-1]) if keys.shape[0] else np.zeros(0, np.int64)
        order_t = torch.as_tensor(order, device=self._tdev)
        buf, keys = buf[order_t], keys[order_t]
        arrays: dict[str, np.ndarray] = {
            "format": np.array(_FORMAT),
            "config": np.array(json.dumps(self.config())),
            "counters": np.array(json.dumps({k: v for k, v in vars(self._c).items() if k != "extra"})),
            "keys": keys.cpu().numpy().astype(np.int32),
            "uids": self._uid[buf].cpu().numpy(),
            "uid_keys": self._uid_keys[: self._next_uid].cpu().numpy(),
        }
        for a in _ATTRS:
            arrays[f"attr_{a}"] = _to_torch(self._vbg.attribute(a))[buf].cpu().numpy()
        fd, tmp = _atomic_path(path, ".npz")
        try:
            with os.fdopen(fd, "wb") as f:
                (np.savez_compressed if compress else np.savez)(f, **arrays)
            os.replace(tmp, path)
        finally:
            if os.path.exists(tmp):
                os.unlink(tmp)
        return path

    @classmethod
    def load(cls, path: str | os.PathLike, device: str = "CPU:0", **overrides: Any) -> SemanticMap:
        """Restore a map written by ``save`` (same blocks, values, ids and counters)."""
        with np.load(Path(path), allow_pickle=False) as z:
            if "format" not in z or str(z["format"]) != _FORMAT:
                raise MapInputError(f"{path} is not a scim_ros semantic map ({_FORMAT})")
            cfg = json.loads(str(z["config"]))
            cfg.update(overrides)
            keys = z["keys"]
            n = int(keys.shape[0])
            cfg["block_count"] = max(int(cfg["block_count"]), n)
            m = cls(device=device, initial_block_count=max(n, 16), **cfg)
            cnt = json.loads(str(z["counters"]))
            uid_keys = z["uid_keys"]
            m._uid_keys = torch.zeros((max(16, uid_keys.shape[0]), 3), dtype=torch.int32, device=m._tdev)
            m._uid_keys[: uid_keys.shape[0]] = torch.from_numpy(uid_keys).to(m._tdev)
            m._next_uid = int(uid_keys.shape[0])
            for k, v in cnt.items():
                setattr(m._c, k, v)
            if n:
                hm = m._vbg.hashmap()
                buf, ok = hm.activate(o3c.Tensor(keys).to(m.device))
                if not bool(_to_torch(ok).all()):
                    raise MapInputError(f"{path}: duplicate block keys")
                buf_t = _to_torch(buf).to(torch.int64)
                for a in _ATTRS:
                    _writable(_to_torch(m._vbg.attribute(a)))[buf_t] = _writable(
                        torch.from_numpy(z[f"attr_{a}"])).to(m._tdev)
                m._uid[buf_t] = torch.from_numpy(z["uids"]).to(m._tdev)
            m._revision += 1
        return m
