"""Open3D <-> torch interop for the map: zero-copy views and device names.

The map keeps its voxels in an Open3D ``VoxelBlockGrid`` and does all arithmetic in torch on the
grid's own memory; these helpers are the one place that crosses between the two libraries.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import open3d.core as o3c
import torch
import torch.utils.dlpack as tdl

from scim_ros.errors import MapInputError

__all__ = ["from_numpy", "gather", "o3d_device", "scatter_", "to_o3d", "to_torch", "torch_device", "writable"]


def to_torch(t: o3c.Tensor) -> torch.Tensor:
    """Zero-copy torch view of an Open3D tensor (same device)."""
    return tdl.from_dlpack(t.to_dlpack())


def writable(t: torch.Tensor) -> torch.Tensor:
    """Same memory, a dtype torch can write (uint16 -> int16 bit view)."""
    return t.view(torch.int16) if t.dtype == torch.uint16 else t


def to_o3d(t: torch.Tensor) -> o3c.Tensor:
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


def torch_device(device: o3c.Device) -> torch.device:
    """The torch device of an Open3D device."""
    if device.get_type() == o3c.Device.DeviceType.CUDA:
        return torch.device("cuda", device.get_id())
    return torch.device("cpu")


def from_numpy(a: np.ndarray, dtype: Any = None) -> torch.Tensor:
    """torch view of a numpy array (copied when read-only or non-contiguous, or to convert)."""
    a = np.asarray(a) if dtype is None else np.asarray(a, dtype=dtype)
    if not (a.flags.writeable and a.flags.c_contiguous):
        a = np.array(a, order="C")
    return torch.from_numpy(a)


def gather(x: torch.Tensor, idx: torch.Tensor) -> torch.Tensor:
    """``x[idx]`` for a 1-D int64 ``idx`` along dim 0, by ``index_select``: the same values, about 3x faster
    on CPU than advanced indexing, which the per-frame voxel passes do dozens of times (uint16 via int16)."""
    if x.dtype == torch.uint16:
        return x.view(torch.int16).index_select(0, idx).view(torch.uint16)
    return x.index_select(0, idx)


def scatter_(x: torch.Tensor, idx: torch.Tensor, values: torch.Tensor) -> None:
    """``x[idx] = values`` in place for 1-D int64 ``idx`` without repeats: ``scatter_`` for a 1-D ``x``
    (about 3x faster on CPU than ``index_copy_``, which stays for rows)."""
    if x.dim() == 1:
        x.scatter_(0, idx, values)
    else:
        x.index_copy_(0, idx, values)
