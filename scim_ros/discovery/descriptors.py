"""Descriptor registry: the per-observation features f_d(v) fused in the clustering distance.

The paper fuses segmentation-network features, geometric 3D descriptors of the map surface and
(optionally) foundation-model features (DINO ViT-S/16, ImageNet ResNet ``layer4``), each
L2-normalised (paper, "Method Implementation"). Each descriptor here is a named
:class:`DescriptorSpec`; :func:`compute_descriptors` evaluates any of them for a set of
:class:`~scim_ros.discovery.samples.Cells` over many frames -- the same code for the subsampled
observations and for the dense assignment of every cell of every frame, so both live in one space.

- ``segmentation``: the network's features at the cell (``classifier.2``, 1/8 grid).
- ``geometric``: FPFH (Open3D) of the map's surface point cloud, looked up by **global** voxel id
  (falling back to the nearest surface point when a voxel is not on the extracted surface). We use
  FPFH instead of the paper's learned 3DSmoothNet descriptor because it needs no weights.
- ``visual``: colour and texture statistics of the image patch around the cell: CIE-Lab mean and
  std, magnitude-weighted gradient-orientation histogram, rotation-invariant uniform LBP histogram.
  Needs no weights.
- ``dino`` / ``imagenet``: foundation-model features from a state dict the user provides
  (``DescriptorSettings.dino_weights`` / ``resnet_weights``); plain torch, nothing is downloaded.
"""

from __future__ import annotations

import math
import os
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from scim_ros.discovery.samples import Cells, FrameRecord
from scim_ros.errors import DescriptorError

IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)


def l2_normalise(x: np.ndarray, eps: float = 1e-12) -> np.ndarray:
    """Rows scaled to unit L2 norm (all-zero rows stay zero)."""
    x = np.asarray(x, dtype=np.float32)
    n = np.linalg.norm(x, axis=1, keepdims=True)
    return x / np.maximum(n, eps)


@dataclass
class DescriptorSettings:
    """Parameters of the descriptors (documented defaults; every field is a config key)."""

    visual_patch: int = 16              # side of the image patch (pixels) for the visual descriptor
    visual_orientation_bins: int = 8
    geometric_radius: float | None = None   # FPFH radius in metres; None: radius_voxels x surface spacing
    geometric_radius_voxels: float = 5.0
    geometric_max_nn: int = 100
    dino_weights: str | None = None     # state dict of DINO ViT-S/16 (facebookresearch/dino key names)
    resnet_weights: str | None = None   # state dict of a torchvision ImageNet ResNet (fc.* ignored)
    resnet_arch: str = "resnet101"      # resnet50 | resnet101
    device: str = "cpu"


@dataclass
class DescriptorContext:
    """What descriptors share across frames: the map surface, settings, lazily built caches.

    ``features_fn(record) -> F x h x w`` recomputes segmentation features for a frame that has
    none (e.g. ``segmenter.predict(record.color).features[0]``).
    """

    surface: Any = None
    settings: DescriptorSettings = field(default_factory=DescriptorSettings)
    features_fn: Callable[[FrameRecord], np.ndarray] | None = None
    cache: dict[str, Any] = field(default_factory=dict)


@dataclass(frozen=True)
class DescriptorSpec:
    """A named descriptor: ``compute(ctx, record, cells_of_that_frame) -> (n, d)`` float32, unit rows."""

    name: str
    compute: Callable[[DescriptorContext, FrameRecord, Cells], np.ndarray]
    description: str
    uses_weights: bool = False


# ------------------------------------------------------------------------------------------------
# segmentation features
# ------------------------------------------------------------------------------------------------


def frame_features(ctx: DescriptorContext, record: FrameRecord) -> np.ndarray:
    """The frame's segmentation features, recomputed with ``ctx.features_fn`` when absent."""
    if record.features is not None:
        return np.asarray(record.features)
    if ctx.features_fn is None:
        raise DescriptorError(f"descriptor 'segmentation': frame {record.index} has no features and no "
                              "features_fn was given to recompute them")
    f = np.asarray(ctx.features_fn(record))
    if f.ndim != 3:
        raise DescriptorError(f"features_fn returned shape {f.shape} for frame {record.index}, expected F x h x w")
    return f


def _segmentation(ctx: DescriptorContext, record: FrameRecord, cells: Cells) -> np.ndarray:
    f = frame_features(ctx, record)
    h, w = f.shape[1:]
    if len(cells) and (cells.row.max() >= h or cells.col.max() >= w):
        raise DescriptorError(f"descriptor 'segmentation': cell outside the {h}x{w} feature grid of frame "
                              f"{record.index}")
    return l2_normalise(f[:, cells.row, cells.col].T)


# ------------------------------------------------------------------------------------------------
# geometric: FPFH of the map surface, by global voxel id
# ------------------------------------------------------------------------------------------------


@dataclass
class GeometricIndex:
    """FPFH per surface point, addressable by global voxel id and by position."""

    ids: np.ndarray          # sorted global voxel ids of the surface points
    rows: np.ndarray         # row of each sorted id in ``features``
    features: np.ndarray     # (n_points, 33) unit rows
    tree: Any                # scipy cKDTree over the surface points
    radius: float

    def lookup(self, voxel_ids: np.ndarray, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(descriptors (n, 33), found-by-id mask). Unknown ids use the nearest surface point."""
        voxel_ids = np.asarray(voxel_ids, dtype=np.int64)
        out = np.zeros((voxel_ids.size, self.features.shape[1]), np.float32)
        if self.ids.size == 0 or voxel_ids.size == 0:
            return out, np.zeros(voxel_ids.size, bool)
        pos = np.clip(np.searchsorted(self.ids, voxel_ids), 0, self.ids.size - 1)
        found = (self.ids[pos] == voxel_ids) & (voxel_ids >= 0)
        out[found] = self.features[self.rows[pos[found]]]
        rest = np.flatnonzero(~found & np.all(np.isfinite(points), axis=1))
        if rest.size:
            _, nn = self.tree.query(np.asarray(points)[rest])
            out[rest] = self.features[nn]
        return out, found


def surface_spacing(points: np.ndarray) -> float:
    """Median distance of a surface point to its nearest neighbour (~ the voxel size)."""
    from scipy.spatial import cKDTree

    pts = np.asarray(points, dtype=np.float64)
    if len(pts) < 2:
        return 0.05
    sub = pts[:: max(1, len(pts) // 20000)]
    d, _ = cKDTree(pts).query(sub, k=2)
    s = float(np.median(d[:, 1]))
    return s if s > 0 else 0.05


def build_geometric_index(surface: Any, settings: DescriptorSettings | None = None) -> GeometricIndex:
    """FPFH (``o3d.pipelines.registration.compute_fpfh_feature``) on the surface point cloud."""
    import open3d as o3d
    from scipy.spatial import cKDTree

    settings = settings or DescriptorSettings()
    if surface is None:
        raise DescriptorError("descriptor 'geometric' needs the map surface (got None)")
    points = np.asarray(surface.points, dtype=np.float64).reshape(-1, 3)
    ids = np.asarray(surface.voxel_ids, dtype=np.int64).ravel()
    if ids.shape[0] != points.shape[0]:
        raise DescriptorError(f"surface has {points.shape[0]} points but {ids.shape[0]} voxel ids")
    if len(np.unique(ids)) != len(ids):
        raise DescriptorError("surface voxel ids repeat: they must be global (unique over the map)")
    radius = settings.geometric_radius or settings.geometric_radius_voxels * surface_spacing(points)
    pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points))
    normals = getattr(surface, "normals", None)
    normals = None if normals is None else np.asarray(normals, dtype=np.float64)
    if normals is None or normals.shape != points.shape:
        normals = np.zeros_like(points)
    undetermined = ~(np.isfinite(normals).all(1) & (np.linalg.norm(np.nan_to_num(normals), axis=1) > 0.5))
    if undetermined.any() and len(points):  # the map leaves some normals zero: estimate those from neighbours
        est = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points))
        est.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=radius, max_nn=30))
        normals[undetermined] = np.asarray(est.normals)[undetermined]
    pcd.normals = o3d.utility.Vector3dVector(normals)
    if len(points):
        fpfh = o3d.pipelines.registration.compute_fpfh_feature(
            pcd, o3d.geometry.KDTreeSearchParamHybrid(radius=radius, max_nn=settings.geometric_max_nn))
        feats = l2_normalise(np.asarray(fpfh.data).T)
    else:
        feats = np.zeros((0, 33), np.float32)
    order = np.argsort(ids, kind="stable")
    tree = cKDTree(points if len(points) else np.zeros((1, 3)))
    return GeometricIndex(ids=ids[order], rows=order, features=feats, tree=tree, radius=float(radius))


def _geometric(ctx: DescriptorContext, record: FrameRecord, cells: Cells) -> np.ndarray:
    index = ctx.cache.get("geometric")
    if index is None:
        index = ctx.cache["geometric"] = build_geometric_index(ctx.surface, ctx.settings)
    desc, _ = index.lookup(cells.voxel_id, cells.point)
    return desc


# ------------------------------------------------------------------------------------------------
# visual: colour + texture statistics of the patch
# ------------------------------------------------------------------------------------------------


def _srgb_to_linear(c: np.ndarray) -> np.ndarray:
    return np.where(c > 0.04045, ((c + 0.055) / 1.055) ** 2.4, c / 12.92)


_SRGB_LINEAR_LUT = _srgb_to_linear(np.arange(256, dtype=np.float32) / 255.0)  # float32, one per uint8 value


def rgb_to_lab(rgb: np.ndarray) -> np.ndarray:
    """sRGB uint8 (..., 3) -> CIE-Lab (D65) float32 (uint8 through a table of the same float32 values)."""
    rgb = np.asarray(rgb)
    c = _SRGB_LINEAR_LUT[rgb] if rgb.dtype == np.uint8 else _srgb_to_linear(rgb.astype(np.float32) / 255.0)
    m = np.array([[0.4124564, 0.3575761, 0.1804375], [0.2126729, 0.7151522, 0.0721750],
                  [0.0193339, 0.1191920, 0.9503041]], np.float32)
    xyz = c @ m.T / np.array([0.95047, 1.0, 1.08883], np.float32)
    f = np.where(xyz > (6 / 29) ** 3, np.cbrt(xyz), xyz / (3 * (6 / 29) ** 2) + 4 / 29)
    L = 116 * f[..., 1] - 16
    a = 500 * (f[..., 0] - f[..., 1])
    b = 200 * (f[..., 1] - f[..., 2])
    return np.stack([L, a, b], -1).astype(np.float32)


def lbp_codes(gray: np.ndarray) -> np.ndarray:
    """Rotation-invariant uniform LBP (8 neighbours, radius 1): 0..8 = number of set bits, 9 = non-uniform."""
    g = np.pad(np.asarray(gray, np.float32), 1, mode="edge")
    H, W = gray.shape
    c = g[1:-1, 1:-1]
    offs = [(-1, -1), (-1, 0), (-1, 1), (0, 1), (1, 1), (1, 0), (1, -1), (0, -1)]  # circular order
    bits = np.stack([g[1 + dy:1 + dy + H, 1 + dx:1 + dx + W] >= c for dy, dx in offs], 0).astype(np.int8)
    transitions = np.abs(bits - np.roll(bits, 1, axis=0)).sum(0)
    ones = bits.sum(0)
    return np.where(transitions <= 2, ones, 9).astype(np.int64)


def _box_means(maps: np.ndarray, v: np.ndarray, u: np.ndarray, half: int) -> np.ndarray:
    """Mean of each channel of ``maps`` (H, W, C) over the patch [v-half, v+half) x [u-half, u+half).

    An integral image, float64, but only at the rows and columns where a patch starts or ends: the
    patches of a frame's cells share a few dozen of them, so one pass of band sums over the maps
    replaces two full cumulative sums (less than half the time)."""
    H, W, C = maps.shape
    y0, y1 = np.clip(v - half, 0, H), np.clip(v + half, 1, H)
    x0, x1 = np.clip(u - half, 0, W), np.clip(u + half, 1, W)
    rows = np.unique(np.concatenate([[0, H], y0, y1]))
    cols = np.unique(np.concatenate([[0, W], x0, x1]))
    row_prefix = np.zeros((rows.size, W, C), np.float64)                     # sum of maps[:rows[i]]
    np.cumsum(np.add.reduceat(maps, rows[:-1], axis=0, dtype=np.float64), 0, out=row_prefix[1:])
    ii = np.zeros((rows.size, cols.size, C), np.float64)                     # ... and [:, :cols[j]]
    np.cumsum(np.add.reduceat(row_prefix, cols[:-1], axis=1), 1, out=ii[:, 1:])
    r0, r1 = np.searchsorted(rows, y0), np.searchsorted(rows, y1)
    c0, c1 = np.searchsorted(cols, x0), np.searchsorted(cols, x1)
    s = ii[r1, c1] - ii[r0, c1] - ii[r1, c0] + ii[r0, c0]
    area = ((y1 - y0) * (x1 - x0)).astype(np.float64)[:, None]
    return s / np.maximum(area, 1)


def visual_maps(rgb: np.ndarray, orientation_bins: int = 8) -> np.ndarray:
    """Per-pixel channels whose patch means give the visual descriptor (H, W, 6 + bins + 1 + 10)."""
    lab = rgb_to_lab(rgb)
    lab_n = lab / np.array([100.0, 100.0, 100.0], np.float32)
    gray = lab[..., 0]
    gy, gx = np.gradient(gray)
    mag = np.hypot(gx, gy)
    ang = np.mod(np.arctan2(gy, gx), math.pi)
    b = np.minimum((ang / math.pi * orientation_bins).astype(np.int64), orientation_bins - 1)
    hog = np.zeros(gray.shape + (orientation_bins,), np.float32)
    np.put_along_axis(hog, b[..., None], mag[..., None], axis=-1)
    lbp = np.eye(10, dtype=np.float32)[lbp_codes(gray)]
    return np.concatenate([lab_n, lab_n ** 2, hog, mag[..., None], lbp], axis=-1)


def visual_descriptor(rgb: np.ndarray, v: np.ndarray, u: np.ndarray, patch: int = 16,
                      orientation_bins: int = 8) -> np.ndarray:
    """Lab mean/std + sqrt of the normalised orientation and LBP histograms, then L2-normalised."""
    maps = visual_maps(rgb, orientation_bins)
    m = _box_means(maps, np.asarray(v), np.asarray(u), max(1, patch // 2))
    mean = m[:, 0:3]
    std = np.sqrt(np.maximum(m[:, 3:6] - mean ** 2, 0.0))
    hog = m[:, 6:6 + orientation_bins]
    mag = m[:, 6 + orientation_bins:7 + orientation_bins]
    lbp = m[:, 7 + orientation_bins:]
    hog_n = np.sqrt(hog / np.maximum(hog.sum(1, keepdims=True), 1e-9))
    # texture strength: a flat patch has no orientation; scale the histogram by how much gradient there is
    hog_n = hog_n * np.tanh(mag / 2.0)
    lbp_n = np.sqrt(lbp / np.maximum(lbp.sum(1, keepdims=True), 1e-9))
    return l2_normalise(np.concatenate([mean, 2.0 * std, 0.5 * hog_n, 0.5 * lbp_n], axis=1))


def _visual(ctx: DescriptorContext, record: FrameRecord, cells: Cells) -> np.ndarray:
    return visual_descriptor(record.color, cells.v, cells.u, ctx.settings.visual_patch,
                             ctx.settings.visual_orientation_bins)


# ------------------------------------------------------------------------------------------------
# foundation models (plain torch, user-provided weights)
# ------------------------------------------------------------------------------------------------


def imagenet_normalise(rgb: np.ndarray, device: str = "cpu") -> Any:
    """uint8 RGB (H, W, 3) or (N, H, W, 3) -> float tensor N x 3 x H x W, (RGB/255 - mean) / std."""
    import torch

    x = torch.as_tensor(np.asarray(rgb), device=device)
    if x.ndim == 3:
        x = x[None]
    x = x.permute(0, 3, 1, 2).float() / 255.0
    mean = torch.tensor(IMAGENET_MEAN, device=device).view(1, 3, 1, 1)
    std = torch.tensor(IMAGENET_STD, device=device).view(1, 3, 1, 1)
    return (x - mean) / std


def _pad_to(x: Any, multiple: int) -> Any:
    import torch.nn.functional as F

    H, W = x.shape[-2:]
    ph, pw = (-H) % multiple, (-W) % multiple
    return F.pad(x, (0, pw, 0, ph)) if (ph or pw) else x


def sample_feature_map(fmap: Any, v: np.ndarray, u: np.ndarray, height: int, width: int) -> np.ndarray:
    """Bilinear sample of a 1 x C x h x w map (covering a ``height x width`` input) at pixels (v, u)."""
    import torch
    import torch.nn.functional as F

    gx = (torch.as_tensor(np.asarray(u), dtype=torch.float32) + 0.5) / width * 2 - 1
    gy = (torch.as_tensor(np.asarray(v), dtype=torch.float32) + 0.5) / height * 2 - 1
    grid = torch.stack([gx, gy], -1).view(1, 1, -1, 2).to(fmap.device)
    out = F.grid_sample(fmap.float(), grid, mode="bilinear", padding_mode="border", align_corners=False)
    return out[0, :, 0].T.cpu().numpy()


def _build_vit_small(patch_size: int = 16) -> Any:
    import torch
    from torch import nn

    class Attention(nn.Module):
        def __init__(self, dim: int, heads: int) -> None:
            super().__init__()
            self.num_heads = heads
            self.qkv = nn.Linear(dim, dim * 3, bias=True)
            self.proj = nn.Linear(dim, dim)

        def forward(self, x: torch.Tensor) -> torch.Tensor:
            B, N, C = x.shape
            qkv = self.qkv(x).reshape(B, N, 3, self.num_heads, C // self.num_heads).permute(2, 0, 3, 1, 4)
            y = nn.functional.scaled_dot_product_attention(qkv[0], qkv[1], qkv[2])
            return self.proj(y.transpose(1, 2).reshape(B, N, C))

    class Mlp(nn.Module):
        def __init__(self, dim: int, hidden: int) -> None:
            super().__init__()
            self.fc1 = nn.Linear(dim, hidden)
            self.act = nn.GELU()
            self.fc2 = nn.Linear(hidden, dim)

        def forward(self, x: torch.Tensor) -> torch.Tensor:
            return self.fc2(self.act(self.fc1(x)))

    class Block(nn.Module):
        def __init__(self, dim: int, heads: int) -> None:
            super().__init__()
            self.norm1 = nn.LayerNorm(dim, eps=1e-6)
            self.attn = Attention(dim, heads)
            self.norm2 = nn.LayerNorm(dim, eps=1e-6)
            self.mlp = Mlp(dim, 4 * dim)

        def forward(self, x: torch.Tensor) -> torch.Tensor:
            x = x + self.attn(self.norm1(x))
            return x + self.mlp(self.norm2(x))

    class PatchEmbed(nn.Module):
        def __init__(self, dim: int) -> None:
            super().__init__()
            self.patch_size = patch_size
            self.proj = nn.Conv2d(3, dim, kernel_size=patch_size, stride=patch_size)

        def forward(self, x: torch.Tensor) -> torch.Tensor:
            return self.proj(x)

    class VisionTransformer(nn.Module):
        """DINO's ViT (facebookresearch/dino ``vision_transformer.py`` key names), head removed."""

        def __init__(self, dim: int = 384, depth: int = 12, heads: int = 6, img_size: int = 224) -> None:
            super().__init__()
            self.patch_embed = PatchEmbed(dim)
            n = (img_size // patch_size) ** 2
            self.cls_token = nn.Parameter(torch.zeros(1, 1, dim))
            self.pos_embed = nn.Parameter(torch.randn(1, n + 1, dim) * 0.02)
            self.blocks = nn.ModuleList([Block(dim, heads) for _ in range(depth)])
            self.norm = nn.LayerNorm(dim, eps=1e-6)

        def interpolate_pos_encoding(self, h: int, w: int) -> torch.Tensor:
            pos = self.pos_embed
            n = pos.shape[1] - 1
            if n == h * w:
                return pos
            s = int(math.sqrt(n))
            patch = pos[:, 1:].reshape(1, s, s, -1).permute(0, 3, 1, 2)
            patch = nn.functional.interpolate(patch, size=(h, w), mode="bicubic", align_corners=False)
            return torch.cat([pos[:, :1], patch.permute(0, 2, 3, 1).reshape(1, h * w, -1)], 1)

        def forward(self, x: torch.Tensor) -> torch.Tensor:
            """Patch tokens of the last block (after ``norm``) as a map B x dim x h x w."""
            t = self.patch_embed(x)
            B, C, h, w = t.shape
            t = t.flatten(2).transpose(1, 2)
            t = torch.cat([self.cls_token.expand(B, -1, -1), t], 1) + self.interpolate_pos_encoding(h, w)
            for blk in self.blocks:
                t = blk(t)
            t = self.norm(t)
            return t[:, 1:].transpose(1, 2).reshape(B, C, h, w)

    return VisionTransformer()


def build_dino_vits16(weights: str | os.PathLike[str] | None = None) -> Any:
    """DINO ViT-S/16 in plain torch; ``weights`` = its state dict (``dino_deitsmall16_pretrain.pth``)."""
    model = _build_vit_small(16)
    if weights is not None:
        _load_state(model, weights, drop_prefixes=("head.",))
    return model.eval()


def build_imagenet_resnet(arch: str = "resnet101", weights: str | os.PathLike[str] | None = None) -> Any:
    """torchvision-layout ResNet (``perception.segmentation.ResNetBackbone``, stride 32) returning ``layer4``."""
    from scim_ros.perception.segmentation import ResNetBackbone

    if arch not in ("resnet50", "resnet101", "resnet18", "resnet34"):
        raise DescriptorError(f"resnet_arch must be resnet18/34/50/101, got {arch!r}")
    model = ResNetBackbone(arch, output_stride=32)
    if weights is not None:
        _load_state(model, weights, drop_prefixes=("fc.",))
    return model.eval()


def _load_state(model: Any, path: str | os.PathLike[str], drop_prefixes: tuple[str, ...] = ()) -> None:
    import torch

    if not os.path.isfile(path):
        raise DescriptorError(f"foundation-model weights {str(path)!r} do not exist")
    sd = torch.load(path, map_location="cpu", weights_only=True)
    for key in ("state_dict", "model", "teacher"):
        if isinstance(sd, dict) and key in sd and isinstance(sd[key], dict):
            sd = sd[key]
    sd = {k.removeprefix("module.").removeprefix("backbone."): v for k, v in sd.items()}
    sd = {k: v for k, v in sd.items() if not k.startswith(drop_prefixes)}
    try:
        model.load_state_dict(sd, strict=True)
    except RuntimeError as e:
        raise DescriptorError(f"weights {str(path)!r} do not fit the model: {str(e)[:500]}") from None


def foundation_feature_map(model: Any, rgb: np.ndarray, multiple: int, device: str = "cpu") -> tuple[Any, int, int]:
    """(1 x C x h x w map, padded height, padded width) of an ImageNet-normalised, padded image."""
    import torch

    x = _pad_to(imagenet_normalise(rgb, device), multiple)
    model = model.to(device)  # outside inference mode: moved parameters made inside it could never train again
    with torch.inference_mode():
        out = model(x)
    if isinstance(out, dict):
        out = out["out"]
    return out, int(x.shape[-2]), int(x.shape[-1])


def _foundation(kind: str) -> Callable[[DescriptorContext, FrameRecord, Cells], np.ndarray]:
    def compute(ctx: DescriptorContext, record: FrameRecord, cells: Cells) -> np.ndarray:
        s = ctx.settings
        model = ctx.cache.get(kind)
        if model is None:
            if kind == "dino":
                if not s.dino_weights:
                    raise DescriptorError("descriptor 'dino' needs settings.dino_weights (a DINO ViT-S/16 state dict)")
                model = build_dino_vits16(s.dino_weights)
            else:
                if not s.resnet_weights:
                    raise DescriptorError("descriptor 'imagenet' needs settings.resnet_weights (an ImageNet ResNet)")
                model = build_imagenet_resnet(s.resnet_arch, s.resnet_weights)
            ctx.cache[kind] = model
        fmap, Hp, Wp = foundation_feature_map(model, record.color, 16 if kind == "dino" else 32, s.device)
        return l2_normalise(sample_feature_map(fmap, cells.v, cells.u, Hp, Wp))

    return compute


DESCRIPTORS: dict[str, DescriptorSpec] = {
    "segmentation": DescriptorSpec("segmentation", _segmentation,
                                   "segmentation-network features at the cell (classifier.2, 1/8), L2-normalised"),
    "geometric": DescriptorSpec("geometric", _geometric,
                                "FPFH of the map surface at the cell's global voxel id, L2-normalised"),
    "visual": DescriptorSpec("visual", _visual,
                             "Lab mean/std + gradient-orientation + LBP histograms of the patch, L2-normalised"),
    "dino": DescriptorSpec("dino", _foundation("dino"),
                           "DINO ViT-S/16 last-layer patch tokens (user weights), L2-normalised", uses_weights=True),
    "imagenet": DescriptorSpec("imagenet", _foundation("imagenet"),
                               "ImageNet ResNet layer4 (user weights), L2-normalised", uses_weights=True),
}


def check_names(names: Sequence[str]) -> list[str]:
    names = list(names)
    if not names:
        raise DescriptorError("no descriptors requested")
    unknown = [n for n in names if n not in DESCRIPTORS]
    if unknown:
        raise DescriptorError(f"unknown descriptor(s) {unknown}; known: {sorted(DESCRIPTORS)}")
    if len(set(names)) != len(names):
        raise DescriptorError(f"descriptor names repeat: {names}")
    return names


def check_finite(name: str, desc: np.ndarray) -> None:
    """Raise naming the descriptor when it holds NaN / inf."""
    bad = ~np.isfinite(desc)
    if bad.any():
        rows = int(bad.any(axis=1).sum()) if desc.ndim == 2 else int(bad.sum())
        raise DescriptorError(f"descriptor {name!r} has non-finite values in {rows} of {len(desc)} rows")


def compute_descriptors(names: Sequence[str], records: Sequence[FrameRecord], cells: Cells,
                        map_surface: Any = None, context: DescriptorContext | None = None) -> dict[str, np.ndarray]:
    """``{name: (len(cells), d) float32}`` for the cells (grouped by frame, one model pass per frame).

    ``map_surface`` is the map's ``Surface`` (only ``geometric`` needs it); pass a
    :class:`DescriptorContext` instead to reuse caches (FPFH, models) across calls.
    """
    names = check_names(names)
    ctx = context if context is not None else DescriptorContext(surface=map_surface)
    if ctx.surface is None and map_surface is not None:
        ctx.surface = map_surface
    n = len(cells)
    out: dict[str, np.ndarray] = {}
    frames = np.unique(cells.record) if n else np.zeros(0, np.int64)
    groups = [np.flatnonzero(cells.record == p) for p in frames]
    for name in names:
        spec = DESCRIPTORS[name]
        parts: list[np.ndarray] = []
        for pos, sel in zip(frames, groups):
            d = np.asarray(spec.compute(ctx, records[int(pos)], cells.subset(sel)), dtype=np.float32)
            if d.ndim != 2 or d.shape[0] != sel.size:
                raise DescriptorError(f"descriptor {name!r} returned shape {d.shape} for {sel.size} cells")
            parts.append(d)
        if parts:
            dim = parts[0].shape[1]
            arr = np.zeros((n, dim), np.float32)
            for sel, d in zip(groups, parts):
                if d.shape[1] != dim:
                    raise DescriptorError(f"descriptor {name!r} changes dimension between frames ({dim} vs {d.shape[1]})")
                arr[sel] = d
        else:
            arr = np.zeros((0, 0), np.float32)
        check_finite(name, arr)
        out[name] = arr
    return out
