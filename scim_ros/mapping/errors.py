"""The mapping errors: what callers catch to tell a bad frame or render request from a full map.

Both are raised before the grid is touched, so a caller that catches them (the mapping node
counts and drops the frame) keeps using the map as it was.
"""

from __future__ import annotations

__all__ = ["MapError", "MapFullError", "MapInputError"]


class MapError(Exception):
    """Base class of the mapping errors."""


class MapInputError(MapError, ValueError):
    """An input frame (or a render request) is malformed; the map was not touched."""


class MapFullError(MapError, RuntimeError):
    """The frame needs more voxel blocks than ``block_count`` allows; the map was not touched."""
