"""Voxel index arithmetic shared by integration, look-ups, the surface and rendering.

A voxel has integer coordinates ``c`` (its centre at ``(c + 0.5) * voxel_size``, see
``semantic_map``); it lies in block ``floor(c / res)`` at local coordinates ``c - block * res``,
and inside a block its linear index is ``(z * res + y) * res + x``.  A *flat index* addresses the
grid's attribute arrays: ``buffer index * res^3 + linear index``.  A *global id* replaces the
buffer index by the block's uid (``MAX_VOXEL_ID`` bounds it so ids fit a 32SC1 image).
"""

from __future__ import annotations

import torch

__all__ = ["CUBE_CORNERS", "MAX_VOXEL_ID", "block_code", "block_of_code", "flat_index", "local_coords",
           "split_cells"]

MAX_VOXEL_ID = 2**31 - 1  # ids must fit the 32SC1 render topic
CUBE_CORNERS = [[i & 1, (i >> 1) & 1, (i >> 2) & 1] for i in range(8)]  # unit-cube corners, x fastest


def local_coords(r: int, device: torch.device) -> torch.Tensor:
    """(r^3, 3) local x, y, z of a block's voxels; row = linear index ``(z * r + y) * r + x``."""
    zz, yy, xx = torch.meshgrid(torch.arange(r), torch.arange(r), torch.arange(r), indexing="ij")
    return torch.stack([xx, yy, zz], -1).reshape(-1, 3).to(device)


def block_code(blk: torch.Tensor) -> torch.Tensor:
    """One int64 per block coordinate triple (|coordinate| < 2^20), for sorting and look-ups."""
    return ((blk[:, 0] + 2**20) << 42) | ((blk[:, 1] + 2**20) << 21) | (blk[:, 2] + 2**20)


def block_of_code(code: torch.Tensor) -> torch.Tensor:
    """Block coordinates (N, 3) of :func:`block_code` values."""
    return torch.stack([(code >> 42) - 2**20, ((code >> 21) & (2**21 - 1)) - 2**20,
                        (code & (2**21 - 1)) - 2**20], 1)


def split_cells(coords: torch.Tensor, r: int) -> tuple[torch.Tensor, torch.Tensor]:
    """Integer voxel coords (N, 3) -> (block coords, local coords in the block) for blocks of ``r``^3."""
    blk = torch.div(coords, r, rounding_mode="floor")
    return blk, coords - blk * r


def flat_index(buf: torch.Tensor, loc: torch.Tensor, r: int) -> torch.Tensor:
    """Flat voxel index ``buf * r^3 + local`` (x fastest); -1 where ``buf < 0`` (no block)."""
    lin = buf * r**3 + (loc[:, 2] * r + loc[:, 1]) * r + loc[:, 0]
    return torch.where(buf >= 0, lin, torch.full_like(lin, -1))
