"""Validation of what callers hand the map: intrinsics, camera poses and whole RGB-D frames.

Bad input raises ``MapInputError`` here, before the grid is touched, so a rejected frame or render
request never leaves the map half-updated.
"""

from __future__ import annotations

from typing import Any, NamedTuple

import numpy as np

from scim_ros.errors import MapInputError, NoValidDepthError

__all__ = ["CheckedFrame", "check_frame", "check_intrinsics", "check_pose"]


_K_ROW = np.array([0.0, 0.0, 1.0])
_T_ROW = np.array([0.0, 0.0, 0.0, 1.0])


def _close(a: np.ndarray, b: np.ndarray, atol: float = 1e-8) -> bool:
    """``np.allclose(a, b, atol=atol)`` for the few entries of one row, without its per-call overhead
    (the map checks every frame's K and pose)."""
    return bool(np.all(np.abs(a - b) <= atol + 1e-5 * np.abs(b)))


def check_intrinsics(K: Any, what: str = "K") -> np.ndarray:
    """3x3 finite pinhole intrinsics with positive focal lengths, as float64."""
    if K is None:
        raise MapInputError(f"{what} is missing (need a 3x3 intrinsic matrix)")
    K = np.asarray(K, dtype=np.float64)
    if K.shape != (3, 3):
        raise MapInputError(f"{what} must be 3x3, got shape {K.shape}")
    if not np.all(np.isfinite(K)):
        raise MapInputError(f"{what} has non-finite entries")
    if K[0, 0] <= 0 or K[1, 1] <= 0 or not _close(K[2], _K_ROW) or K[1, 0] != 0 or abs(K[0, 1]) > 1e-9:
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
    if not _close(T[3], _T_ROW, atol=tol):
        raise MapInputError(f"{what} last row must be [0,0,0,1], got {T[3].tolist()}")
    R = T[:3, :3]
    err = float(np.abs(R.T @ R - np.eye(3)).max())
    if err > tol or np.linalg.det(R) < 0:
        raise MapInputError(f"{what} rotation is not orthonormal with det +1 (max |R^T R - I| = {err:.2e})")
    return T


class CheckedFrame(NamedTuple):
    """A frame that passed :func:`check_frame`."""

    depth: np.ndarray               # (H, W) float32 metres, invalid depth set to 0
    K: np.ndarray                   # 3x3 float64
    pose: np.ndarray                # 4x4 float64 camera-to-world
    labels: np.ndarray | None       # (H, W) integer ids in [0, num_classes]
    uncertainty: np.ndarray | None  # (H, W) float
    color: np.ndarray | None        # (H, W, 3) uint8
    invalid_depth: int              # pixels whose depth was non-finite or outside [depth_min, depth_max]


def check_frame(depth: Any, K: Any, pose: Any, labels: Any, uncertainty: Any, color: Any, *, num_classes: int,
                depth_min: float, depth_max: float) -> CheckedFrame:
    """Check shapes, dtypes, intrinsics, pose and label range of one frame (``MapInputError`` if
    anything is wrong); non-finite or out-of-range depth is invalid depth (set to 0, counted), and a
    frame with no valid depth pixel at all raises :class:`NoValidDepthError`."""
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
            if lo < 0 or hi > num_classes:
                raise MapInputError(f"labels out of range [0, {num_classes}] (got min {lo}, max {hi}); "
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
    ok = (d >= depth_min) & (d <= depth_max)  # False for NaN and +-inf too
    n_bad = d.size - int(np.count_nonzero(ok))
    if n_bad:
        np.copyto(d, 0.0, where=~ok)
    if not np.any(d > 0):
        raise NoValidDepthError(f"depth frame has no valid depth: all {d.size} pixels are 0, non-finite or outside "
                                f"[{depth_min:g}, {depth_max:g}] m")
    return CheckedFrame(d, K, pose, labels, uncertainty, color, n_bad)
