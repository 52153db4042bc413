"""Process-wide allocator thresholds, so that per-frame temporaries reuse freed memory.

glibc serves an allocation above its mmap threshold (128 KB at first, raised on its own up to 32 MB) with a
fresh ``mmap`` and returns a freed heap top above 128 KB to the kernel.  A map integration or a network pass
allocates and frees dozens of tensors of that size every frame, and each then comes back zero-filled, one page
fault per 4 KB: about 1,400 faults per 640x480 integration, a quarter of its time.  With both thresholds raised
the memory stays in the process and is reused.  Where the C library is not glibc nothing changes.

Every node process and every ``scim`` command call :func:`keep_freed_memory` once at start-up; a program that
embeds the core may do the same.
"""

from __future__ import annotations

import ctypes

__all__ = ["MMAP_THRESHOLD_BYTES", "TRIM_THRESHOLD_BYTES", "keep_freed_memory"]

# glibc's mallopt parameters (malloc.h)
_M_TRIM_THRESHOLD = -1
_M_MMAP_THRESHOLD = -3
MMAP_THRESHOLD_BYTES = 32 << 20   # the largest mmap threshold glibc accepts on 64-bit systems
TRIM_THRESHOLD_BYTES = 256 << 20  # freed memory a process keeps at its heap top before returning it

_applied: bool | None = None


def keep_freed_memory() -> bool:
    """Raise glibc's mmap and trim thresholds for this process (once; later calls return the first result).

    Returns whether both were set; False where there is no glibc ``mallopt`` or it refused a value."""
    global _applied
    if _applied is None:
        _applied = _set_thresholds()
    return _applied


def _set_thresholds() -> bool:
    try:
        mallopt = ctypes.CDLL(None).mallopt  # the C library the interpreter runs on
    except (OSError, AttributeError):
        return False
    mallopt.argtypes = (ctypes.c_int, ctypes.c_int)
    mallopt.restype = ctypes.c_int
    ok_mmap = mallopt(_M_MMAP_THRESHOLD, MMAP_THRESHOLD_BYTES) == 1
    ok_trim = mallopt(_M_TRIM_THRESHOLD, TRIM_THRESHOLD_BYTES) == 1
    return ok_mmap and ok_trim
