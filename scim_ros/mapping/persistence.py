"""Saving the map to one ``.npz`` file and reading it back: settings, counters, the allocated
blocks (sorted by key) with all attributes, and the uid tables, so ids survive a reload.

Writes are atomic (a temp file in the same folder, then ``os.replace``): a run killed mid-save
never leaves a file that looks complete.
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import open3d.core as o3c
import torch

from scim_ros.data.atomic import atomic_write
from scim_ros.errors import MapInputError
from scim_ros.mapping.tensors import to_torch, writable
from scim_ros.mapping.volume import ATTRIBUTES, TsdfVolume

__all__ = ["SavedMap", "read_map", "restore_blocks", "save_map"]

_FORMAT = "scim_ros.semantic_map/1"


def save_map(path: str | os.PathLike, volume: TsdfVolume, config: dict, counters: dict, compress: bool = True
             ) -> Path:
    """Write ``volume`` with the map's constructor arguments ``config`` and ``counters`` to ``path``."""
    path = Path(path)
    buf, keys = volume.active()
    order = np.lexsort(keys.cpu().numpy().T[::-1]) if keys.shape[0] else np.zeros(0, np.int64)
    order_t = torch.as_tensor(order, device=volume.tdev)
    buf, keys = buf[order_t], keys[order_t]
    arrays: dict[str, np.ndarray] = {
        "format": np.array(_FORMAT),
        "config": np.array(json.dumps(config)),
        "counters": np.array(json.dumps(counters)),
        "keys": keys.cpu().numpy().astype(np.int32),
        "uids": volume.uid[buf].cpu().numpy(),
        "uid_keys": volume.uid_keys[: volume.next_uid].cpu().numpy(),
    }
    for a in ATTRIBUTES:
        arrays[f"attr_{a}"] = volume.attr(a)[buf].cpu().numpy()
    atomic_write(path, lambda f: (np.savez_compressed if compress else np.savez)(f, **arrays), mode="wb",
                 suffix=".tmp.npz")
    return path


@dataclass
class SavedMap:
    """The contents of a saved map file."""

    path: str | os.PathLike           # where it was read from
    config: dict                      # constructor arguments
    counters: dict                    # integration counters
    keys: np.ndarray                  # (n, 3) int32 block coordinates, sorted
    uids: np.ndarray                  # (n,) int64 uid of each block
    uid_keys: np.ndarray              # (blocks ever, 3) int32 block coordinates of every uid
    attributes: dict[str, np.ndarray]  # per attribute (n, res^3, channels)

    @property
    def block_count(self) -> int:
        """Number of saved blocks."""
        return int(self.keys.shape[0])


def read_map(path: str | os.PathLike) -> SavedMap:
    """Read a file written by :func:`save_map` (``MapInputError`` for any other file)."""
    with np.load(Path(path), allow_pickle=False) as z:
        if "format" not in z or str(z["format"]) != _FORMAT:
            raise MapInputError(f"{path} is not a scim_ros semantic map ({_FORMAT})")
        return SavedMap(path=path, config=json.loads(str(z["config"])),
                        counters=json.loads(str(z["counters"])), keys=z["keys"], uids=z["uids"],
                        uid_keys=z["uid_keys"], attributes={a: z[f"attr_{a}"] for a in ATTRIBUTES})


def restore_blocks(volume: TsdfVolume, saved: SavedMap) -> None:
    """Put the saved blocks, values and uid tables into a fresh ``volume`` (capacity for them reserved)."""
    uid_keys = saved.uid_keys
    volume.uid_keys = torch.zeros((max(16, uid_keys.shape[0]), 3), dtype=torch.int32, device=volume.tdev)
    volume.uid_keys[: uid_keys.shape[0]] = torch.from_numpy(uid_keys).to(volume.tdev)
    volume.next_uid = int(uid_keys.shape[0])
    if saved.block_count:
        hm = volume.grid.hashmap()
        buf, ok = hm.activate(o3c.Tensor(saved.keys).to(volume.device))
        if not bool(to_torch(ok).all()):
            raise MapInputError(f"{saved.path}: duplicate block keys")
        buf_t = to_torch(buf).to(torch.int64)
        for a in ATTRIBUTES:
            writable(volume.attr(a))[buf_t] = writable(torch.from_numpy(saved.attributes[a])).to(volume.tdev)
        volume.uid[buf_t] = torch.from_numpy(saved.uids).to(volume.tdev)
    volume.revision += 1
