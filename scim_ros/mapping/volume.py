"""The map's voxel storage: an Open3D ``VoxelBlockGrid`` plus the global block ids.

Why a class of its own: integration, the semantic look-ups, the surface, saving and rendering all
address the same voxels, and they must agree on how a voxel is found (hash look-up of its block,
flat index into the attribute arrays) and named (global ids, unique over the map's life and
across save/load and device moves).  This class owns that bookkeeping: the grid, the
buffer-index -> uid and uid -> block-key tables, growing the hash map without losing them, and
the caches rendering keeps per grid.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import open3d as o3d
import open3d.core as o3c
import torch

from scim_ros.errors import MapInputError
from scim_ros.mapping.tensors import to_o3d, to_torch, torch_device, writable
from scim_ros.mapping.voxels import block_code, block_of_code, flat_index, local_coords, split_cells

__all__ = ["ATTRIBUTES", "TsdfVolume"]

ATTRIBUTES = ("tsdf", "weight", "color", "counts", "unc_mean", "unc_weight")


class TsdfVolume:
    """Sparse TSDF volume of ``block_resolution^3`` voxel blocks with the attributes
    :data:`ATTRIBUTES` (``counts``: one ``counts_dtype`` vote counter per class).

    The settings are validated by :class:`~scim_ros.mapping.semantic_map.SemanticMap`.  Public
    state besides the settings: ``grid`` (the Open3D grid; voxel ``i`` sits at world
    ``(i + 0.5) * voxel_size``), ``uid`` (buffer index -> block uid, -1 = free slot),
    ``uid_keys`` (uid -> block coordinates, also of cleared blocks), ``next_uid``, ``revision``
    (bumped by every change of the voxels), ``fragment_capacity`` (Open3D's range-map fragment
    buffer, sized by the first ray cast; None before) and ``mesh_cache`` (rendering's surface
    scene of the current revision).
    """

    def __init__(self, voxel_size: float, trunc_voxels: float, depth_min: float, depth_max: float,
                 block_resolution: int, block_count: int, num_classes: int, counts_dtype: str, device: o3c.Device,
                 initial_block_count: int) -> None:
        self.voxel_size = voxel_size
        self.trunc_voxels = trunc_voxels
        self.depth_min = depth_min
        self.depth_max = depth_max
        self.block_resolution = block_resolution
        self.block_count = block_count
        self.num_classes = num_classes
        self.counts_dtype = counts_dtype
        self.device = device
        self.tdev = torch_device(device)
        self.res3 = block_resolution**3
        cap = int(min(self.block_count, max(16, initial_block_count)))
        self.grid = self._new_grid(cap)
        self.uid = torch.full((cap,), -1, dtype=torch.int64, device=self.tdev)  # buf index -> block uid
        self.uid_keys = torch.zeros((max(cap, 16), 3), dtype=torch.int32, device=self.tdev)  # uid -> key
        self.next_uid = 0
        self.local = local_coords(self.block_resolution, self.tdev)  # (res3, 3) x,y,z; row = linear idx
        self.fragment_capacity: int | None = None
        self.revision = 0
        self.mesh_cache: Any = None

    @property
    def trunc(self) -> float:
        """Truncation distance in metres."""
        return self.trunc_voxels * self.voxel_size

    def attr(self, name: str) -> torch.Tensor:
        """Zero-copy torch view of the grid attribute ``name`` (shape: buffer slots x res^3 x channels)."""
        return to_torch(self.grid.attribute(name))

    # ------------------------------------------------------------------ memory
    def bytes_per_block(self) -> int:
        """Bytes of one block's attributes, key and uid."""
        return sum(int(np.prod(self.grid.attribute(a).shape[1:])) * self.grid.attribute(a).dtype.byte_size()
                   for a in ATTRIBUTES) + 12 + 8  # + key + uid

    def memory_bytes(self) -> int:
        """Bytes allocated for the voxel blocks (capacity, not just the used blocks)."""
        return self.grid.hashmap().capacity() * self.bytes_per_block()

    def _new_grid(self, capacity: int) -> o3d.t.geometry.VoxelBlockGrid:
        cdt = o3c.uint16 if self.counts_dtype == "uint16" else o3c.float32
        return o3d.t.geometry.VoxelBlockGrid(
            ATTRIBUTES, (o3c.float32, o3c.float32, o3c.float32, cdt, o3c.float32, o3c.float32),
            (1, 1, 3, self.num_classes, 1, 1), self.voxel_size, self.block_resolution, capacity, self.device)

    def ensure_capacity(self, n: int) -> None:
        """Grow the map (doubling, capped at block_count) by moving its blocks into a new grid with one bulk
        tensor copy per attribute, carrying the block uids along.

        Why not Open3D's ``hashmap().reserve``: it copies the blocks (55 KB each with 40 uint16 class counts)
        at about 20 MB/s, seconds per doubling of a large map, while the camera keeps sending frames."""
        hm = self.grid.hashmap()
        cap = int(hm.capacity())
        if n <= cap:
            return
        new_cap = min(self.block_count, max(n, 2 * cap))
        grid = self._new_grid(new_cap)
        if hm.size() > 0:
            active = hm.active_buf_indices().to(o3c.int64)
            old_buf = to_torch(active)
            keys = hm.key_tensor()[active]
            buf, ok = grid.hashmap().activate(keys)
            if not bool(to_torch(ok).all()):
                raise RuntimeError("open3d could not place the voxel blocks in the grown map")
            new_buf = to_torch(buf).to(torch.int64)
            for a in ATTRIBUTES:
                writable(to_torch(grid.attribute(a)))[new_buf] = writable(self.attr(a)).index_select(0, old_buf)
            uids = self.uid[old_buf]
        self.grid = grid
        self.uid = torch.full((int(grid.hashmap().capacity()),), -1, dtype=torch.int64, device=self.tdev)
        if hm.size() > 0:
            self.uid[new_buf] = uids
        self.revision += 1
        self.fragment_capacity = None

    # ------------------------------------------------------------------ blocks
    def activate(self, keys: o3c.Tensor) -> None:
        """Allocate the (absent, unique) blocks ``keys`` (capacity reserved beforehand), zeroed, with new uids."""
        buf_new, ok = self.grid.hashmap().activate(keys)
        buf_new_t = to_torch(buf_new).to(torch.int64)
        ok_t = to_torch(ok)
        if not bool(ok_t.all()):  # cannot happen: keys were checked absent and unique
            raise RuntimeError("open3d failed to activate new voxel blocks")
        self._init_blocks(buf_new_t, to_torch(keys))

    def _init_blocks(self, buf: torch.Tensor, keys: torch.Tensor) -> None:
        """Zero new blocks (Open3D reuses freed slots without clearing) and give them uids."""
        for a in ATTRIBUTES:
            # unobserved tsdf = +1 (free): the ray caster then strides a truncation per step
            # through unobserved voxels instead of one voxel (weight 0 keeps them out of everything)
            writable(self.attr(a)).index_fill_(0, buf, 1 if a == "tsdf" else 0)
        n = int(buf.shape[0])
        uids = torch.arange(self.next_uid, self.next_uid + n, dtype=torch.int64, device=self.tdev)
        self.uid[buf] = uids
        if self.next_uid + n > self.uid_keys.shape[0]:
            grown = torch.zeros((max(2 * self.uid_keys.shape[0], self.next_uid + n), 3), dtype=torch.int32,
                                device=self.tdev)
            grown[: self.next_uid] = self.uid_keys[: self.next_uid]
            self.uid_keys = grown
        self.uid_keys[self.next_uid: self.next_uid + n] = keys.to(torch.int32)
        self.next_uid += n

    def sync_uids(self) -> None:
        """Recover buf index -> uid if open3d re-hashed the map on its own (a safety net: every
        activation is sized beforehand); the newest uid of a key is the live one."""
        hm = self.grid.hashmap()
        if int(hm.capacity()) == int(self.uid.shape[0]):
            return
        uid = torch.full((int(hm.capacity()),), -1, dtype=torch.int64, device=self.tdev)
        if self.next_uid:
            keys = self.uid_keys[: self.next_uid]
            buf, ok = hm.find(to_o3d(keys))
            ok_t = to_torch(ok)
            uid.scatter_reduce_(0, to_torch(buf).to(torch.int64)[ok_t],
                                torch.arange(self.next_uid, device=self.tdev)[ok_t], reduce="amax")
        self.uid = uid

    def active(self) -> tuple[torch.Tensor, torch.Tensor]:
        """(buf indices int64, keys int64) of the active blocks."""
        hm = self.grid.hashmap()
        if hm.size() == 0:
            z = torch.zeros((0,), dtype=torch.int64, device=self.tdev)
            return z, torch.zeros((0, 3), dtype=torch.int64, device=self.tdev)
        act = hm.active_buf_indices().to(o3c.int64)
        return to_torch(act).clone(), to_torch(hm.key_tensor()[act]).to(torch.int64)

    def active_block_keys(self) -> np.ndarray:
        """(n, 3) int32 block coordinates of the allocated blocks."""
        return self.active()[1].cpu().numpy().astype(np.int32)

    # ------------------------------------------------------------------ look-ups
    def find_blocks(self, blk: torch.Tensor) -> torch.Tensor:
        """Buffer index (int64) of block coords (N, 3) in the hash map, -1 where unallocated."""
        buf, ok = self.grid.hashmap().find(to_o3d(blk.to(torch.int32)))
        buf_t = to_torch(buf).to(torch.int64)
        return torch.where(to_torch(ok), buf_t, torch.full_like(buf_t, -1))

    def linear_of_coords(self, coords: torch.Tensor) -> torch.Tensor:
        """Flat voxel index (buf * res3 + local) of integer voxel coords (N, 3), -1 where unallocated."""
        if coords.shape[0] == 0:
            return torch.zeros((0,), dtype=torch.int64, device=self.tdev)
        blk, loc = split_cells(coords, self.block_resolution)
        return flat_index(self.find_blocks(blk), loc, self.block_resolution)

    def linear_of_cells(self, cells: torch.Tensor) -> torch.Tensor:
        """Like :meth:`linear_of_coords` for many points in few blocks: one hash look-up per block."""
        if cells.shape[0] == 0:
            return torch.zeros((0,), dtype=torch.int64, device=self.tdev)
        blk, loc = split_cells(cells, self.block_resolution)
        ucode, inv = torch.unique(block_code(blk), return_inverse=True)
        return flat_index(self.find_blocks(block_of_code(ucode))[inv], loc, self.block_resolution)

    def linear_to_ids(self, lin: torch.Tensor) -> torch.Tensor:
        """Global voxel ids of flat voxel indices (buf * res3 + local); -1 stays -1."""
        ok = lin >= 0
        linc = torch.where(ok, lin, torch.zeros_like(lin))
        ids = self.uid[torch.div(linc, self.res3, rounding_mode="floor")] * self.res3 + linc % self.res3
        return torch.where(ok, ids, torch.full_like(ids, -1))

    def voxel_coords_of(self, voxel_ids: np.ndarray) -> np.ndarray:
        """Integer voxel coordinates (N, 3) int64 of global ids (also for cleared blocks); -1 ids raise."""
        ids = torch.as_tensor(np.asarray(voxel_ids, dtype=np.int64), device=self.tdev).reshape(-1)
        if ids.numel() and (int(ids.min()) < 0 or int(ids.max()) >= self.next_uid * self.res3):
            raise MapInputError("voxel id out of range of this map")
        r = self.block_resolution
        uid = torch.div(ids, self.res3, rounding_mode="floor")
        loc = ids % self.res3
        key = self.uid_keys[uid].to(torch.int64)
        xyz = torch.stack([loc % r, (loc // r) % r, loc // (r * r)], 1)
        return (key * r + xyz).cpu().numpy()

    def raw_counts(self) -> torch.Tensor:
        """(voxels, num_classes) class counts as stored (uint16 seen as int16: torch indexes no uint16)."""
        counts = self.attr("counts").reshape(-1, self.num_classes)
        return counts.view(torch.int16) if self.counts_dtype == "uint16" else counts
