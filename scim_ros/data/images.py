"""The one depth and colour decoding rule, for scene folders, bags and live topics alike.

Depth: ``16UC1`` / ``mono16`` (and 16-bit PNGs) hold millimetres (``shift`` units per metre), ``32FC1`` metres.
**Invalid depth is 0.0 m** ("no measurement"), whatever the source said: 0, 65535 (the 16-bit sensors' "no
return"), negative and non-finite values. Encoding depth back to millimetres maps invalid and out-of-range
values to 0, never clipping to a wrong distance.

Colour: ``rgb8``, ``bgr8``, ``rgba8`` and ``bgra8`` are accepted and returned as contiguous H x W x 3 RGB uint8
(alpha dropped).
"""

from __future__ import annotations

import numpy as np

INVALID_DEPTH_MM = 65535
DEPTH_ENCODINGS = ("16UC1", "mono16", "32FC1")
COLOR_ENCODINGS = ("rgb8", "bgr8", "rgba8", "bgra8")


def depth_to_metres(raw: np.ndarray, shift: float = 1000.0) -> np.ndarray:
    """Integer depth in 1/``shift`` m, or float depth in metres (``shift`` ignored), -> float32 metres."""
    if np.issubdtype(raw.dtype, np.integer):
        d = raw.astype(np.float32) / np.float32(shift)
        d[(raw <= 0) | (raw == INVALID_DEPTH_MM)] = 0.0
        return d
    d = raw.astype(np.float32, copy=True)
    d[~np.isfinite(d) | (d < 0)] = 0.0
    return d


def depth_to_mm(depth: np.ndarray, shift: float = 1000.0) -> np.ndarray:
    """float metres -> uint16 in 1/``shift`` m; invalid values and those beyond the 16-bit range become 0."""
    d = np.asarray(depth, dtype=np.float64)
    mm = np.where(np.isfinite(d) & (d > 0), np.round(d * shift), 0)
    mm[mm >= INVALID_DEPTH_MM] = 0
    return mm.astype(np.uint16)


def color_to_rgb(img: np.ndarray, encoding: str) -> np.ndarray:
    """An image of one of :data:`COLOR_ENCODINGS` -> contiguous H x W x 3 RGB uint8."""
    if encoding not in COLOR_ENCODINGS:
        raise ValueError(f"colour encoding {encoding!r} is not supported (supported: {', '.join(COLOR_ENCODINGS)})")
    rgb = img[..., 2::-1] if encoding.startswith("bgr") else img[..., :3]
    return np.ascontiguousarray(rgb)
