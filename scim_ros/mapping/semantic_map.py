"""Paper step 2: volumetric semantic map (TSDF + per-voxel class counts + mean uncertainty).

The map is an Open3D tensor ``VoxelBlockGrid`` (sparse hash of dense ``res^3`` voxel blocks) with
the attributes ``tsdf``, ``weight``, ``color``, ``counts`` (one vote counter per class),
``unc_mean`` and ``unc_weight`` (running mean of the pixel uncertainty).  Integration (TSDF and
semantics) is one vectorised torch pass on the grid's own memory (zero-copy through dlpack), so
it runs on the grid's device; rendering casts rays against the map's surface (see ``rendering``).

:class:`SemanticMap` is the facade; each job lives in its own module: ``volume`` (the grid and
the global block ids), ``integration`` (fusing a frame), ``semantics`` (class counts and
uncertainty), ``surface`` (surface voxels), ``rendering`` (views), ``persistence`` (save/load),
``ply`` (PLY export), ``inputs`` (input checks).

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

import math
import os
from collections.abc import Iterable, Iterator
from pathlib import Path
from typing import Any

import numpy as np
import open3d as o3d
import open3d.core as o3c
import torch

from scim_ros.errors import MapInputError
from scim_ros.mapping import integration, persistence, rendering, semantics
from scim_ros.mapping.config import DEFAULTS
from scim_ros.mapping.integration import MapCounters
from scim_ros.mapping.ply import write_ply
from scim_ros.mapping.rendering import RENDER_METHODS, Rendering
from scim_ros.mapping.surface import Surface, SurfaceSnapshot, take_snapshot
from scim_ros.mapping.tensors import o3d_device, torch_device
from scim_ros.mapping.threads import check_thread_counts, thread_limits
from scim_ros.mapping.volume import TsdfVolume
from scim_ros.mapping.voxels import MAX_VOXEL_ID

__all__ = ["SemanticMap"]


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

    ``volume`` (:class:`~scim_ros.mapping.volume.TsdfVolume`) holds the voxels and ids;
    ``counters`` (:class:`~scim_ros.mapping.integration.MapCounters`) what integration counted.
    """

    def __init__(
        self,
        voxel_size: float = DEFAULTS.voxel_size,
        trunc_voxels: float = DEFAULTS.trunc_voxels,
        depth_min: float = DEFAULTS.depth_min,
        depth_max: float = DEFAULTS.depth_max,
        block_resolution: int = DEFAULTS.block_resolution,
        block_count: int = DEFAULTS.block_count,
        num_classes: int = DEFAULTS.num_classes,
        device: str = DEFAULTS.map_device,
        clear_radius: float | None = None,
        o3d_threads: int | None = None,
        *,
        torch_threads: int | None = 1,
        initial_block_count: int = 1024,
        counts_dtype: str = "uint16",
        semantic_band_voxels: float | None = None,
        render_weight_threshold: float = 1.0,
        render_method: str = DEFAULTS.render_method,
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
        self.clear_radius = None if clear_radius is None else float(clear_radius)
        self.semantic_band_voxels = None if semantic_band_voxels is None else float(semantic_band_voxels)
        self.render_weight_threshold = float(render_weight_threshold)
        self.render_method = render_method
        check_thread_counts(o3d_threads, torch_threads)
        self.o3d_threads = o3d_threads
        self.torch_threads = torch_threads

        dev = o3d_device(device)
        if torch_device(dev).type == "cuda" and not (o3c.cuda.is_available() and torch.cuda.is_available()):
            raise MapInputError(f"device {device} needs CUDA builds of open3d and torch (available: "
                                f"open3d {o3c.cuda.is_available()}, torch {torch.cuda.is_available()})")
        self.volume = TsdfVolume(float(voxel_size), float(trunc_voxels), float(depth_min), float(depth_max),
                                 int(block_resolution), int(block_count), int(num_classes), counts_dtype, dev,
                                 initial_block_count)
        self.counters = MapCounters()

    # ------------------------------------------------------------------ properties
    @property
    def voxel_size(self) -> float:
        return self.volume.voxel_size

    @property
    def trunc_voxels(self) -> float:
        return self.volume.trunc_voxels

    @property
    def depth_min(self) -> float:
        return self.volume.depth_min

    @property
    def depth_max(self) -> float:
        return self.volume.depth_max

    @property
    def block_resolution(self) -> int:
        return self.volume.block_resolution

    @property
    def block_count(self) -> int:
        return self.volume.block_count

    @property
    def num_classes(self) -> int:
        return self.volume.num_classes

    @property
    def counts_dtype(self) -> str:
        return self.volume.counts_dtype

    @property
    def device(self) -> o3c.Device:
        return self.volume.device

    @property
    def frames_integrated(self) -> int:
        return self.counters.frames_integrated

    @property
    def trunc(self) -> float:
        """Truncation distance in metres."""
        return self.volume.trunc

    @property
    def grid(self) -> o3d.t.geometry.VoxelBlockGrid:
        """The underlying Open3D grid (voxel ``i`` sits at world ``(i + 0.5) * voxel_size``)."""
        return self.volume.grid

    def config(self) -> dict:
        """Constructor arguments (what ``save`` records)."""
        return dict(voxel_size=self.voxel_size, trunc_voxels=self.trunc_voxels, depth_min=self.depth_min,
                    depth_max=self.depth_max, block_resolution=self.block_resolution,
                    block_count=self.block_count, num_classes=self.num_classes, clear_radius=self.clear_radius,
                    counts_dtype=self.counts_dtype, semantic_band_voxels=self.semantic_band_voxels,
                    render_weight_threshold=self.render_weight_threshold, render_method=self.render_method)

    # ------------------------------------------------------------------ memory
    def memory_bytes(self) -> int:
        """Bytes allocated for the voxel blocks (capacity, not just the used blocks)."""
        return self.volume.memory_bytes()

    def stats(self) -> dict:
        """Blocks used / allocated / allowed, bytes, counters."""
        hm = self.grid.hashmap()
        bpb = self.volume.bytes_per_block()
        c = self.counters
        return {
            "blocks_used": int(hm.size()), "blocks_allocated": int(hm.capacity()), "block_count": self.block_count,
            "bytes_per_block": bpb, "bytes_used": int(hm.size()) * bpb, "bytes_allocated": self.memory_bytes(),
            "bytes_max": self.block_count * bpb, "voxel_size": self.voxel_size,
            "block_resolution": self.block_resolution, "frames_integrated": c.frames_integrated,
            "frames_rejected": c.frames_rejected, "invalid_depth_pixels": c.invalid_depth_pixels,
            "dropped_nonfinite_uncertainty": c.dropped_nonfinite_uncertainty, "label_votes": c.label_votes,
            "blocks_cleared": c.blocks_cleared, "blocks_ever": self.volume.next_uid,
            "last_integrate_ms": c.last_integrate_ms, "last_semantic_ms": c.last_semantic_ms,
            "device": str(self.device),
        }

    # ------------------------------------------------------------------ frames
    def integrate(self, depth: np.ndarray, K: np.ndarray, pose: np.ndarray, labels: np.ndarray | None = None,
                  uncertainty: np.ndarray | None = None, color: np.ndarray | None = None) -> None:
        """Fuse one frame (depth m, 3x3 K, 4x4 camera-to-world pose, optional labels/uncertainty/colour).

        Raises ``MapInputError`` / ``MapFullError`` without touching the map.
        """
        with thread_limits(self.torch_threads, self.o3d_threads):
            integration.integrate(self.volume, self.counters, depth, K, pose, labels, uncertainty, color,
                                  clear_radius=self.clear_radius, semantic_band_voxels=self.semantic_band_voxels)

    # ------------------------------------------------------------------ lookups
    def active_block_keys(self) -> np.ndarray:
        """(n, 3) int32 block coordinates of the allocated blocks."""
        return self.volume.active_block_keys()

    def linear_to_ids(self, lin: torch.Tensor) -> torch.Tensor:
        """Global voxel ids of flat voxel indices (buf * res3 + local); -1 stays -1."""
        return self.volume.linear_to_ids(lin)

    def voxel_coords_of(self, voxel_ids: np.ndarray) -> np.ndarray:
        """Integer voxel coordinates (N, 3) int64 of global ids (also for cleared blocks); -1 ids raise."""
        return self.volume.voxel_coords_of(voxel_ids)

    def class_counts(self, voxel_ids: np.ndarray) -> np.ndarray:
        """(N, num_classes) vote counts of voxels by global id (zeros for ids not in the map now)."""
        return semantics.class_counts(self.volume, voxel_ids)

    def lookup(self, lin: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """(labels int64, votes int64, uncertainty float32 NaN=none) of flat voxel indices (all >= 0)."""
        return semantics.lookup(self.volume, lin)

    # ------------------------------------------------------------------ outputs
    def render(self, K: np.ndarray, pose: np.ndarray, width: int, height: int, *,
               weight_threshold: float | None = None, normals: bool = False, o3d_threads: int | None = None,
               torch_threads: int | None = None, fast: bool = True, method: str | None = None) -> Rendering:
        """Ray-cast the map into the camera ``K`` (3x3) at ``pose`` (4x4 camera-to-world).

        ``o3d_threads`` / ``torch_threads`` override the map's thread counts for this call (rendering
        at finalize runs alone, so it may use more threads than integration); ``weight_threshold``
        and ``method`` ("mesh" or "raycast") default to ``render_weight_threshold`` and
        ``render_method``; ``fast=False`` is the float64 reference path (same result).  See
        :func:`scim_ros.mapping.rendering.render`."""
        return rendering.render(
            self.volume, K, pose, width, height,
            method=self.render_method if method is None else method,
            weight_threshold=self.render_weight_threshold if weight_threshold is None else weight_threshold,
            normals=normals, fast=fast,
            o3d_threads=self.o3d_threads if o3d_threads is None else o3d_threads,
            torch_threads=self.torch_threads if torch_threads is None else torch_threads)

    def render_many(self, K: np.ndarray, poses: Iterable[np.ndarray], width: int, height: int,
                    **kwargs: Any) -> Iterator[Rendering]:
        """Render every pose in turn (the finalize step: one rendering per recorded frame); ``kwargs``
        as :meth:`render` (e.g. ``o3d_threads=2, torch_threads=2``)."""
        for pose in poses:
            yield self.render(K, pose, width, height, **kwargs)

    def surface(self, weight_threshold: float = 1.0, band_voxels: float | None = None) -> Surface:
        """Zero-crossing voxels (see :class:`~scim_ros.mapping.surface.SurfaceSnapshot`), with the
        map's thread counts."""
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
            return take_snapshot(self.volume, weight_threshold, band_voxels)

    def export_ply(self, path: str | os.PathLike, weight_threshold: float = 1.0) -> Path:
        """Surface points coloured by class (``classes.palette``) with label/uncertainty/id fields."""
        return write_ply(self.surface(weight_threshold), path, self.num_classes)

    # ------------------------------------------------------------------ persistence
    def save(self, path: str | os.PathLike, compress: bool = True) -> Path:
        """Write the whole map to one .npz (atomically: temp file in the same folder + os.replace)."""
        counters = {k: v for k, v in vars(self.counters).items() if k != "extra"}
        return persistence.save_map(path, self.volume, self.config(), counters, compress)

    @classmethod
    def load(cls, path: str | os.PathLike, device: str = "CPU:0", **overrides: Any) -> SemanticMap:
        """Restore a map written by ``save`` (same blocks, values, ids and counters)."""
        saved = persistence.read_map(path)
        cfg = dict(saved.config)
        cfg.update(overrides)
        n = saved.block_count
        cfg["block_count"] = max(int(cfg["block_count"]), n)
        m = cls(device=device, initial_block_count=max(n, 16), **cfg)
        for k, v in saved.counters.items():
            setattr(m.counters, k, v)
        persistence.restore_blocks(m.volume, saved)
        return m
