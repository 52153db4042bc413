"""Thread counts of torch and Open3D while the map works.

Both libraries keep one process-wide pool, and on a small shared CPU an oversubscribed torch pool
is many times slower than one thread, so every map call sets the counts it wants for its duration.
"""

from __future__ import annotations

import contextlib
from collections.abc import Iterator

import open3d as o3d
import torch

from scim_ros.errors import MapInputError

__all__ = ["check_thread_counts", "thread_limits"]


def check_thread_counts(o3d_threads: int | None, torch_threads: int | None) -> None:
    """``MapInputError`` unless each count is None (leave the pool as it is) or >= 1."""
    for name, n in (("o3d_threads", o3d_threads), ("torch_threads", torch_threads)):
        if n is not None and int(n) < 1:
            raise MapInputError(f"{name} must be >= 1 or None, got {n}")


@contextlib.contextmanager
def thread_limits(torch_threads: int | None, o3d_threads: int | None) -> Iterator[None]:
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
