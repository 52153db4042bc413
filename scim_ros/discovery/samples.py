"""Subsampling of the clustering graph (paper, "Subsampling of the Clustering Graph").

Every observed pixel is a vertex of the clustering graph; that graph is far too large, so the
paper clusters ``N`` random observations on every ``k``-th frame (100 on every 5th) and assigns all
other observations to the cluster of their nearest sample afterwards. Observations live on the
*feature grid* of the segmentation network (1/8 of the image), because the network's features
only exist there.

A feature cell is represented by one image pixel: its centre if the rendered map has a surface
there, else the pixel of the cell nearest to the centre that does (see :func:`frame_cells`).
Cells without any map hit have no 3D point and no voxel; they are **never sampled** (and in the
dense assignment they stay unassigned, i.e. their pixels are ignored in the pseudo-labels).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from scim_ros.errors import SamplingError

FEATURE_STRIDE = 8  # the DeepLab output stride: features are at 1/8 of the image


@dataclass
class FrameRecord:
    """What the finalize step knows about one frame of the finished trajectory.

    ``rendering`` is the map rendered into ``pose`` (``mapping.rendering.Rendering``: depth, labels,
    uncertainty, voxel ids, all at image resolution). ``features`` (F x h x w, the segmentation
    network's features at 1/8 resolution) may be ``None``: the segmentation node publishes them
    only every k-th frame.
    """

    index: int
    stamp_ns: int
    color: np.ndarray           # H x W x 3 uint8 RGB
    pose: np.ndarray            # 4x4 camera-to-world
    K: np.ndarray               # 3x3 intrinsics
    rendering: Any              # mapping.rendering.Rendering (duck-typed)
    pred_labels: np.ndarray | None = None   # H x W uint16 single-frame prediction
    entropy: np.ndarray | None = None       # H x W or h x w softmax entropy
    features: np.ndarray | None = None      # F x h x w segmentation features
    frame_id: str = "camera"

    @property
    def height(self) -> int:
        return int(self.color.shape[0])

    @property
    def width(self) -> int:
        return int(self.color.shape[1])

    def grid_shape(self, stride: int = FEATURE_STRIDE) -> tuple[int, int]:
        """Feature-grid size: the features' own when present, else ceil(image / stride)."""
        if self.features is not None:
            return int(self.features.shape[1]), int(self.features.shape[2])
        return -(-self.height // stride), -(-self.width // stride)


@dataclass
class Cells:
    """A set of feature cells over several frames (the vertices descriptors are computed for).

    ``record`` is the position in the record list (not the frame index), ``row``/``col`` the cell
    on the frame's feature grid, ``u``/``v`` the representative pixel at image resolution.
    """

    record: np.ndarray      # (n,) int64 position in the record list
    row: np.ndarray         # (n,) int64 feature-grid row
    col: np.ndarray         # (n,) int64 feature-grid column
    u: np.ndarray           # (n,) int64 pixel column at image resolution
    v: np.ndarray           # (n,) int64 pixel row at image resolution
    voxel_id: np.ndarray    # (n,) int64 global voxel id, -1 = no map hit
    point: np.ndarray       # (n, 3) float64 world point (NaN where no hit)

    def __len__(self) -> int:
        return int(self.record.shape[0])

    def subset(self, idx: np.ndarray) -> Cells:
        return Cells(**{k: getattr(self, k)[idx] for k in _CELL_FIELDS})


_CELL_FIELDS = ("record", "row", "col", "u", "v", "voxel_id", "point")


@dataclass
class Samples(Cells):
    """The subsampled observations that are clustered, with everything the method uses of them."""

    frame: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int64))        # FrameRecord.index
    rendered_label: np.ndarray = field(default_factory=lambda: np.zeros(0, np.uint16))
    rendered_uncertainty: np.ndarray = field(default_factory=lambda: np.zeros(0, np.float32))
    pred_label: np.ndarray = field(default_factory=lambda: np.zeros(0, np.uint16))  # 0 if unknown
    entropy: np.ndarray = field(default_factory=lambda: np.zeros(0, np.float32))    # NaN if unknown
    descriptors: dict[str, np.ndarray] = field(default_factory=dict)

    def cells(self) -> Cells:
        return Cells(**{k: getattr(self, k) for k in _CELL_FIELDS})


def cell_centres(grid: tuple[int, int], height: int, width: int) -> tuple[np.ndarray, np.ndarray]:
    """Pixel (v, u) of every cell centre of an ``h x w`` grid over an ``height x width`` image."""
    h, w = grid
    v = np.minimum(((np.arange(h) + 0.5) * height / h).astype(np.int64), height - 1)
    u = np.minimum(((np.arange(w) + 0.5) * width / w).astype(np.int64), width - 1)
    return v, u


def pixel_cells(grid: tuple[int, int], height: int, width: int) -> tuple[np.ndarray, np.ndarray]:
    """Feature-grid (row, col) of every image row / column (the nearest-neighbour upsampling)."""
    h, w = grid
    rows = np.minimum(np.arange(height) * h // height, h - 1)
    cols = np.minimum(np.arange(width) * w // width, w - 1)
    return rows, cols


def frame_cells(record: FrameRecord, record_pos: int = 0, stride: int = FEATURE_STRIDE) -> Cells:
    """All cells of one frame that have a map hit, each with its representative pixel.

    The representative pixel is the cell centre when the rendered voxel id there is valid, else the
    valid pixel of the cell closest to the centre; cells with no valid pixel are left out.
    """
    vox = np.asarray(record.rendering.voxel_ids)
    H, W = record.height, record.width
    if vox.shape != (H, W):
        raise SamplingError(f"frame {record.index}: rendering.voxel_ids has shape {vox.shape}, "
                            f"expected the image size {(H, W)}")
    h, w = record.grid_shape(stride)
    rows, cols = pixel_cells((h, w), H, W)
    cv, cu = cell_centres((h, w), H, W)
    vv, uu = np.nonzero(vox >= 0)
    if vv.size == 0:
        return _empty_cells()
    r, c = rows[vv], cols[uu]
    cell = r * w + c
    d2 = (vv - cv[r]) ** 2 + (uu - cu[c]) ** 2
    order = np.lexsort((d2, cell))
    _, first = np.unique(cell[order], return_index=True)
    pick = order[first]
    v, u = vv[pick], uu[pick]
    return Cells(record=np.full(pick.size, record_pos, np.int64), row=r[pick].astype(np.int64),
                 col=c[pick].astype(np.int64), u=u.astype(np.int64), v=v.astype(np.int64),
                 voxel_id=vox[v, u].astype(np.int64), point=backproject(record, u, v))


def _empty_cells() -> Cells:
    z = np.zeros(0, np.int64)
    return Cells(record=z, row=z, col=z, u=z, v=z, voxel_id=z, point=np.zeros((0, 3)))


def backproject(record: FrameRecord, u: np.ndarray, v: np.ndarray) -> np.ndarray:
    """World points of pixels from the *rendered* depth (NaN where the depth is 0)."""
    depth = np.asarray(record.rendering.depth, dtype=np.float64)[v, u]
    K = np.asarray(record.K, dtype=np.float64)
    x = (u - K[0, 2]) / K[0, 0] * depth
    y = (v - K[1, 2]) / K[1, 1] * depth
    cam = np.stack([x, y, depth, np.ones_like(depth)], axis=1)
    world = cam @ np.asarray(record.pose, dtype=np.float64).T
    pts = world[:, :3]
    pts[~(depth > 0)] = np.nan
    return pts


def select_sample_frames(records: Sequence[FrameRecord], frame_step: int) -> list[int]:
    """Positions of the frames that are subsampled.

    Every ``frame_step``-th record when all records or none have features; when only some have
    features (the segmentation node publishes them every k-th frame), exactly those.
    """
    if frame_step < 1:
        raise SamplingError(f"frame_step must be >= 1, got {frame_step}")
    has = [r.features is not None for r in records]
    if any(has) and not all(has):
        return [i for i, h in enumerate(has) if h]
    return list(range(0, len(records), frame_step))


def values_at(arr: np.ndarray | None, v: np.ndarray, u: np.ndarray, H: int, W: int, fill: float) -> np.ndarray:
    """Values of an image-like array at image pixels (v, u), whatever its resolution."""
    if arr is None:
        return np.full(v.shape, fill)
    a = np.asarray(arr)
    h, w = a.shape[:2]
    if (h, w) != (H, W):
        v = np.minimum(v * h // H, h - 1)
        u = np.minimum(u * w // W, w - 1)
    return a[v, u]


def draw_samples(records: Sequence[FrameRecord], frame_step: int = 5, samples_per_frame: int = 100,
                 seed: int = 0, stride: int = FEATURE_STRIDE) -> Samples:
    """``samples_per_frame`` random cells with a map hit on every ``frame_step``-th frame.

    Each frame draws from its own generator seeded by ``(seed, frame index)``, so a frame's samples
    do not depend on the other frames. Frames with fewer valid cells contribute all of them.
    """
    if not records:
        raise SamplingError("no frame records to sample from")
    if samples_per_frame < 1:
        raise SamplingError(f"samples_per_frame must be >= 1, got {samples_per_frame}")
    parts: list[Cells] = []
    for pos in select_sample_frames(records, frame_step):
        rec = records[pos]
        cells = frame_cells(rec, pos, stride)
        if len(cells) == 0:
            continue
        rng = np.random.default_rng([int(seed) & 0xFFFFFFFF, int(rec.index) & 0xFFFFFFFF])
        n = min(samples_per_frame, len(cells))
        idx = np.sort(rng.choice(len(cells), size=n, replace=False))
        parts.append(cells.subset(idx))
    if not parts:
        cells = _empty_cells()
    else:
        cells = Cells(**{k: np.concatenate([getattr(p, k) for p in parts]) for k in _CELL_FIELDS})
    return annotate(records, cells)


def annotate(records: Sequence[FrameRecord], cells: Cells) -> Samples:
    """Attach rendered class / uncertainty, single-frame prediction and entropy to cells."""
    n = len(cells)
    out = Samples(**{k: getattr(cells, k) for k in _CELL_FIELDS},
                  frame=np.zeros(n, np.int64), rendered_label=np.zeros(n, np.uint16),
                  rendered_uncertainty=np.full(n, np.nan, np.float32), pred_label=np.zeros(n, np.uint16),
                  entropy=np.full(n, np.nan, np.float32))
    for pos in np.unique(cells.record):
        sel = np.flatnonzero(cells.record == pos)
        rec = records[int(pos)]
        v, u = cells.v[sel], cells.u[sel]
        H, W = rec.height, rec.width
        out.frame[sel] = rec.index
        out.rendered_label[sel] = np.asarray(rec.rendering.labels)[v, u]
        out.rendered_uncertainty[sel] = np.asarray(rec.rendering.uncertainty)[v, u]
        out.pred_label[sel] = values_at(rec.pred_labels, v, u, H, W, 0)
        out.entropy[sel] = values_at(rec.entropy, v, u, H, W, np.nan)
    return out
