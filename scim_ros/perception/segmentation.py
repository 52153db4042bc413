"""Paper step 1: DeepLabv3 / DeepLabv3+ segmentation in plain torch, checkpoints, batch inference.

Why plain torch: torchvision does not import beside our torch, yet the released SCIM checkpoints
are torchvision ``deeplabv3_resnet50/101`` state dicts. The modules below reproduce torchvision's
module tree (``backbone.conv1/bn1/layer1..4``, ``classifier.0..4``, ``aux_classifier.0..4``) so
those state dicts load with strict key matching; ``test/fixtures/torchvision_deeplabv3_*_keys.json``
pin the expected names and shapes.

Public API (used by mapping, descriptors and the trainer):

- :func:`build_model` ``(arch, backbone, num_classes, aux=False, ...) -> SegmentationModel``;
  ``model(x) -> {"out": logits at input resolution, "aux": aux logits (if aux), "features": ...}``.
- ``SegmentationModel.last_layer_name`` (``"classifier.4"`` for DeepLabv3, ``"classifier.cls"``
  for v3+), :meth:`SegmentationModel.get_last_layer`, :meth:`SegmentationModel.set_last_layer`
  (class-incremental extension C -> C + C').
- :func:`preprocess` ``(rgb uint8 batch, meta) -> float tensor`` -- the normalisation of a
  checkpoint comes from its meta, never guessed.
- :func:`load_checkpoint` / :func:`save_checkpoint` / :class:`Segmenter` / :func:`default_checkpoint_path`.

Features for clustering (paper: "features ... at the `classifier.2` layer, one layer before the
logits"): DeepLabv3 -> output of ``classifier.2`` (BatchNorm, before the last ReLU), 256-d at the
backbone's output stride (1/8 for the torchvision layout). DeepLabv3+ -> output of the decoder's
last BatchNorm (``classifier.fuse.4``, before the final ReLU), computed at 1/4 resolution and
average-pooled to the 1/8 grid so both archs give ``N x F x ceil(H/8) x ceil(W/8)``.
``F = model.feature_dim``: 256 for DeepLabv3, ``decoder_channels`` for v3+ (96 in the default model).

Default model (:data:`DEFAULT_MODEL_CONFIG`): the light layout (:data:`LIGHT_CONFIG`, ResNet-18 DeepLabv3+
at output stride 16, backbone width 32, 96-channel ASPP and decoder) without dilation, at output stride 32.
Why these widths: a training step took 0.51 vs 1.23 CPU-s and inference 77 vs 169 CPU-ms
per 320x240 frame against the width-64 / 128-channel layout (:mod:`scim_ros.adaptation.pretrain` has the recipe).
Inference of the light layout at 320x240, batch 1, 1 thread: 102-122 ms per frame on the shared machine
(``bench/bench_segmentation.py``). Under contention channels_last and 2 threads got slower, so
inference stays NCHW by default.
"""

from __future__ import annotations

import os
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from scim_ros.data import classes
from scim_ros.data.atomic import atomic_path
from scim_ros.errors import CheckpointError
from scim_ros.perception import manifest

ARCHS: tuple[str, ...] = ("deeplabv3", "deeplabv3plus")
# block type and number of blocks per stage, as torchvision's resnet18/50/101
BACKBONES: dict[str, tuple[str, tuple[int, int, int, int]]] = {
    "resnet18": ("basic", (2, 2, 2, 2)),
    "resnet34": ("basic", (3, 4, 6, 3)),
    "resnet50": ("bottleneck", (3, 4, 6, 3)),
    "resnet101": ("bottleneck", (3, 4, 23, 3)),
}
# released SCIM convention: RGB / 256, no mean/std
SCIM_INPUT: dict[str, Any] = {"scale": 1.0 / 256.0, "mean": [0.0, 0.0, 0.0], "std": [1.0, 1.0, 1.0]}
DEFAULT_MODEL_FILE = manifest.SHIPPED_MODEL_FILE


# ---------------------------------------------------------------------------------------------
# ResNet backbone (torchvision layout; IntermediateLayerGetter keeps conv1..layer4, drops fc)
# ---------------------------------------------------------------------------------------------


def _conv3x3(cin: int, cout: int, stride: int = 1, dilation: int = 1) -> nn.Conv2d:
    return nn.Conv2d(cin, cout, 3, stride=stride, padding=dilation, dilation=dilation, bias=False)


class BasicBlock(nn.Module):
    """ResNet-18/34 block. Unlike torchvision it accepts dilation (both 3x3 convs dilated)."""

    expansion = 1

    def __init__(self, inplanes: int, planes: int, stride: int = 1, downsample: nn.Module | None = None,
                 dilation: int = 1, first_dilation: int | None = None) -> None:
        super().__init__()
        fd = dilation if first_dilation is None else first_dilation
        self.conv1 = _conv3x3(inplanes, planes, stride, fd)
        self.bn1 = nn.BatchNorm2d(planes)
        self.relu = nn.ReLU(inplace=True)
        self.conv2 = _conv3x3(planes, planes, 1, dilation)
        self.bn2 = nn.BatchNorm2d(planes)
        self.downsample = downsample

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        identity = x if self.downsample is None else self.downsample(x)
        out = self.relu(self.bn1(self.conv1(x)))
        out = self.bn2(self.conv2(out))
        return self.relu(out + identity)


class Bottleneck(nn.Module):
    """ResNet-50/101 block (torchvision v1.5: stride on the 3x3 conv)."""

    expansion = 4

    def __init__(self, inplanes: int, planes: int, stride: int = 1, downsample: nn.Module | None = None,
                 dilation: int = 1, first_dilation: int | None = None) -> None:
        super().__init__()
        fd = dilation if first_dilation is None else first_dilation
        self.conv1 = nn.Conv2d(inplanes, planes, 1, bias=False)
        self.bn1 = nn.BatchNorm2d(planes)
        self.conv2 = _conv3x3(planes, planes, stride, fd)
        self.bn2 = nn.BatchNorm2d(planes)
        self.conv3 = nn.Conv2d(planes, planes * 4, 1, bias=False)
        self.bn3 = nn.BatchNorm2d(planes * 4)
        self.relu = nn.ReLU(inplace=True)
        self.downsample = downsample

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        identity = x if self.downsample is None else self.downsample(x)
        out = self.relu(self.bn1(self.conv1(x)))
        out = self.relu(self.bn2(self.conv2(out)))
        out = self.bn3(self.conv3(out))
        return self.relu(out + identity)


class ResNetBackbone(nn.Module):
    """Dilated ResNet returning ``low`` (layer1, 1/4), ``aux`` (layer3) and ``out`` (layer4).

    ``output_stride=8`` is torchvision's ``replace_stride_with_dilation=[False, True, True]``
    (layer3 dilation 2, layer4 dilation 4); ``16`` dilates only layer4 (dilation 2).
    ``base_width`` (64 = torchvision) scales every stage's channels, for tiny test models.
    """

    def __init__(self, name: str = "resnet50", output_stride: int = 8, base_width: int = 64) -> None:
        super().__init__()
        if name not in BACKBONES:
            raise ValueError(f"backbone {name!r} unknown; choose one of {sorted(BACKBONES)}")
        if output_stride not in (8, 16, 32):
            raise ValueError(f"output_stride must be 8, 16 or 32, got {output_stride}")
        kind, layers = BACKBONES[name]
        block: type[BasicBlock] | type[Bottleneck] = BasicBlock if kind == "basic" else Bottleneck
        replace = {8: (False, True, True), 16: (False, False, True), 32: (False, False, False)}[output_stride]
        if base_width < 4:
            raise ValueError(f"base_width must be >= 4, got {base_width}")
        w = int(base_width)
        self.inplanes = w
        self.dilation = 1
        self.conv1 = nn.Conv2d(3, w, kernel_size=7, stride=2, padding=3, bias=False)
        self.bn1 = nn.BatchNorm2d(w)
        self.relu = nn.ReLU(inplace=True)
        self.maxpool = nn.MaxPool2d(kernel_size=3, stride=2, padding=1)
        self.layer1 = self._make_layer(block, w, layers[0])
        self.layer2 = self._make_layer(block, 2 * w, layers[1], stride=2, dilate=replace[0])
        self.layer3 = self._make_layer(block, 4 * w, layers[2], stride=2, dilate=replace[1])
        self.layer4 = self._make_layer(block, 8 * w, layers[3], stride=2, dilate=replace[2])
        self.low_channels = w * block.expansion
        self.aux_channels = 4 * w * block.expansion
        self.out_channels = 8 * w * block.expansion
        del self.inplanes, self.dilation
        for m in self.modules():
            if isinstance(m, nn.Conv2d):
                nn.init.kaiming_normal_(m.weight, mode="fan_out", nonlinearity="relu")
            elif isinstance(m, nn.BatchNorm2d):
                nn.init.ones_(m.weight)
                nn.init.zeros_(m.bias)

    def _make_layer(self, block: type[BasicBlock] | type[Bottleneck], planes: int, blocks: int,
                    stride: int = 1, dilate: bool = False) -> nn.Sequential:
        previous_dilation = self.dilation
        if dilate:
            self.dilation *= stride
            stride = 1
        downsample = None
        if stride != 1 or self.inplanes != planes * block.expansion:
            downsample = nn.Sequential(
                nn.Conv2d(self.inplanes, planes * block.expansion, 1, stride=stride, bias=False),
                nn.BatchNorm2d(planes * block.expansion),
            )
        mods = [block(self.inplanes, planes, stride, downsample, dilation=self.dilation,
                      first_dilation=previous_dilation)]
        self.inplanes = planes * block.expansion
        mods += [block(self.inplanes, planes, dilation=self.dilation) for _ in range(1, blocks)]
        return nn.Sequential(*mods)

    def forward(self, x: torch.Tensor) -> dict[str, torch.Tensor]:
        x = self.maxpool(self.relu(self.bn1(self.conv1(x))))
        low = self.layer1(x)
        aux = self.layer3(self.layer2(low))
        return {"low": low, "aux": aux, "out": self.layer4(aux)}


# ---------------------------------------------------------------------------------------------
# Heads (torchvision DeepLabHead / ASPP / FCNHead layouts) and the v3+ decoder
# ---------------------------------------------------------------------------------------------


class ASPPPooling(nn.Sequential):
    def __init__(self, cin: int, cout: int) -> None:
        super().__init__(nn.AdaptiveAvgPool2d(1), nn.Conv2d(cin, cout, 1, bias=False), nn.BatchNorm2d(cout), nn.ReLU())

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        size = x.shape[-2:]
        for mod in self:
            x = mod(x)
        return F.interpolate(x, size=size, mode="bilinear", align_corners=False)


class ASPP(nn.Module):
    """``convs.0`` 1x1, ``convs.1..3`` atrous 3x3, ``convs.4`` image pooling, ``project`` 1x1 + dropout."""

    def __init__(self, cin: int, rates: Sequence[int], cout: int = 256) -> None:
        super().__init__()
        mods: list[nn.Module] = [nn.Sequential(nn.Conv2d(cin, cout, 1, bias=False), nn.BatchNorm2d(cout), nn.ReLU())]
        for r in rates:
            mods.append(nn.Sequential(nn.Conv2d(cin, cout, 3, padding=r, dilation=r, bias=False),
                                      nn.BatchNorm2d(cout), nn.ReLU()))
        mods.append(ASPPPooling(cin, cout))
        self.convs = nn.ModuleList(mods)
        self.project = nn.Sequential(nn.Conv2d(len(mods) * cout, cout, 1, bias=False), nn.BatchNorm2d(cout),
                                     nn.ReLU(), nn.Dropout(0.5))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.project(torch.cat([c(x) for c in self.convs], dim=1))


class DeepLabHead(nn.Sequential):
    """torchvision's DeepLabHead: ``0`` ASPP, ``1`` 3x3 conv 256, ``2`` BN, ``3`` ReLU, ``4`` 1x1 conv."""

    def __init__(self, cin: int, num_classes: int, rates: Sequence[int] = (12, 24, 36), channels: int = 256) -> None:
        super().__init__(ASPP(cin, rates, channels), nn.Conv2d(channels, 256, 3, padding=1, bias=False),
                         nn.BatchNorm2d(256), nn.ReLU(), nn.Conv2d(256, num_classes, 1))

    def forward_features(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """(features = output of ``classifier.2``, logits at the feature resolution)."""
        f = self[2](self[1](self[0](x)))
        return f, self[4](self[3](f))


class DeepLabV3PlusHead(nn.Module):
    """DeepLabv3+ decoder: ASPP on layer4, 48-ch projection of layer1, concat, two 3x3 convs, 1x1."""

    def __init__(self, cin: int, low_channels: int, num_classes: int, rates: Sequence[int] = (12, 24, 36),
                 aspp_channels: int = 256, decoder_channels: int = 256, low_proj_channels: int = 48) -> None:
        super().__init__()
        self.aspp = ASPP(cin, rates, aspp_channels)
        self.low_proj = nn.Sequential(nn.Conv2d(low_channels, low_proj_channels, 1, bias=False),
                                      nn.BatchNorm2d(low_proj_channels), nn.ReLU())
        self.fuse = nn.Sequential(
            nn.Conv2d(aspp_channels + low_proj_channels, decoder_channels, 3, padding=1, bias=False),
            nn.BatchNorm2d(decoder_channels), nn.ReLU(),
            nn.Conv2d(decoder_channels, decoder_channels, 3, padding=1, bias=False),
            nn.BatchNorm2d(decoder_channels),
        )
        self.relu = nn.ReLU()
        self.cls = nn.Conv2d(decoder_channels, num_classes, 1)

    def forward_features(self, x: torch.Tensor, low: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """(features = output of ``fuse.4`` before the last ReLU at 1/4, logits at 1/4)."""
        a = F.interpolate(self.aspp(x), size=low.shape[-2:], mode="bilinear", align_corners=False)
        f = self.fuse(torch.cat([a, self.low_proj(low)], dim=1))
        return f, self.cls(self.relu(f))


class FCNHead(nn.Sequential):
    """torchvision's FCNHead (aux classifier on layer3): conv 3x3 C/4, BN, ReLU, Dropout(0.1), 1x1."""

    def __init__(self, cin: int, num_classes: int) -> None:
        inter = cin // 4
        super().__init__(nn.Conv2d(cin, inter, 3, padding=1, bias=False), nn.BatchNorm2d(inter), nn.ReLU(),
                         nn.Dropout(0.1), nn.Conv2d(inter, num_classes, 1))


@dataclass(frozen=True)
class ModelConfig:
    """Everything needed to rebuild a model; stored in ``meta`` of a checkpoint (see :func:`model_meta`)."""

    arch: str = "deeplabv3"
    backbone: str = "resnet50"
    num_classes: int = 40
    aux: bool = False
    output_stride: int = 8
    aspp_channels: int = 256
    decoder_channels: int = 256  # v3+ only
    base_width: int = 64         # backbone width (64 = torchvision)

    @property
    def rates(self) -> tuple[int, int, int]:
        # torchvision's DeepLabHead uses 12/24/36 at OS 8; halve per doubling of the stride
        f = self.output_stride // 8
        return (12 // f, 24 // f, 36 // f) if f <= 2 else (3, 6, 9)


class SegmentationModel(nn.Module):
    """DeepLabv3 / v3+; ``forward(x) -> {"out", "aux" (if aux), "features"}``.

    ``out`` are logits at the input resolution (bilinear), channel ``i`` = id ``class_ids[i]``;
    ``features``: DeepLabv3 at the backbone's output-stride grid, v3+ on the 1/8 grid (module docstring).
    """

    def __init__(self, config: ModelConfig) -> None:
        super().__init__()
        if config.arch not in ARCHS:
            raise ValueError(f"arch {config.arch!r} unknown; choose one of {ARCHS}")
        if config.num_classes < 1:
            raise ValueError(f"num_classes must be >= 1, got {config.num_classes}")
        self.config = config
        self.backbone = ResNetBackbone(config.backbone, config.output_stride, config.base_width)
        b = self.backbone
        if config.arch == "deeplabv3":
            self.classifier: nn.Module = DeepLabHead(b.out_channels, config.num_classes, config.rates,
                                                     config.aspp_channels)
            self.last_layer_name = "classifier.4"
        else:
            self.classifier = DeepLabV3PlusHead(b.out_channels, b.low_channels, config.num_classes, config.rates,
                                                config.aspp_channels, config.decoder_channels)
            self.last_layer_name = "classifier.cls"
        self.aux_classifier = FCNHead(b.aux_channels, config.num_classes) if config.aux else None
        for m in list(self.classifier.modules()) + (list(self.aux_classifier.modules()) if config.aux else []):
            if isinstance(m, nn.Conv2d):
                nn.init.kaiming_normal_(m.weight, mode="fan_out", nonlinearity="relu")
                if m.bias is not None:
                    nn.init.zeros_(m.bias)

    @property
    def feature_dim(self) -> int:
        return 256 if self.config.arch == "deeplabv3" else self.config.decoder_channels

    def get_last_layer(self) -> nn.Conv2d:
        """The 1x1 conv producing the logits (to extend C -> C + C' outputs)."""
        return self.get_submodule(self.last_layer_name)  # type: ignore[return-value]

    def set_last_layer(self, conv: nn.Conv2d) -> None:
        """Replace the logits conv (e.g. by one with more output channels); keeps the config in sync."""
        parent_name, _, child = self.last_layer_name.rpartition(".")
        parent = self.get_submodule(parent_name)
        if isinstance(parent, nn.Sequential):
            parent[int(child)] = conv
        else:
            setattr(parent, child, conv)
        self.config = ModelConfig(**{**self.config.__dict__, "num_classes": conv.out_channels})

    def forward(self, x: torch.Tensor, out_size: tuple[int, int] | None = None,
                backbone_out: dict[str, torch.Tensor] | None = None) -> dict[str, torch.Tensor]:
        """Logits ("out", "aux") at ``out_size`` (default: the input's size) and the 1/8 features.
        Training may ask for a coarser ``out_size``: the loss at half resolution costs a quarter.
        ``backbone_out``: ``self.backbone(x)`` computed already (two models sharing one frozen backbone)."""
        size = x.shape[-2:]
        feats = self.backbone(x) if backbone_out is None else backbone_out
        if self.config.arch == "deeplabv3":
            f, logits = self.classifier.forward_features(feats["out"])
        else:
            f, logits = self.classifier.forward_features(feats["out"], feats["low"])
            f = F.adaptive_avg_pool2d(f, (-(-size[0] // 8), -(-size[1] // 8)))  # 1/4 -> the 1/8 grid
        osize = tuple(size) if out_size is None else tuple(out_size)
        result = {"out": F.interpolate(logits, size=osize, mode="bilinear", align_corners=False), "features": f}
        if self.aux_classifier is not None:
            aux = self.aux_classifier(feats["aux"])
            result["aux"] = F.interpolate(aux, size=osize, mode="bilinear", align_corners=False)
        return result


def build_model(arch: str = "deeplabv3", backbone: str = "resnet50", num_classes: int = 40, aux: bool = False,
                *, output_stride: int = 8, aspp_channels: int = 256, decoder_channels: int = 256,
                base_width: int = 64) -> SegmentationModel:
    """A freshly initialised model. Defaults give torchvision's ``deeplabv3_resnet50`` layout."""
    return SegmentationModel(ModelConfig(arch, backbone, int(num_classes), bool(aux), int(output_stride),
                                         int(aspp_channels), int(decoder_channels), int(base_width)))


# a light layout for CPU robots (bench/bench_segmentation.py): base_width 32 / 96 channels took 0.51 vs 1.23
# CPU-s per training iteration (batch 8, 160x120 crops) and 77 vs 169 CPU-ms per 320x240 frame at inference
# against width 64 / 128 channels, so about twice the iterations fit a 2-core training budget
LIGHT_CONFIG: dict[str, Any] = {"arch": "deeplabv3plus", "backbone": "resnet18", "output_stride": 16,
                                "aspp_channels": 96, "decoder_channels": 96, "base_width": 32}


# the shipped base model's layout: the light layout without dilation (output stride 32), an iteration 1.5x
# cheaper to train; features stay on the 1/8 grid (the decoder works at 1/4)
DEFAULT_MODEL_CONFIG: dict[str, Any] = {**LIGHT_CONFIG, "output_stride": 32}


def build_default_model(num_classes: int = 40, aux: bool = False) -> SegmentationModel:
    """The light ResNet-18 DeepLabv3+ used as the base model on CPU robots (:data:`DEFAULT_MODEL_CONFIG`)."""
    return build_model(num_classes=num_classes, aux=aux, **DEFAULT_MODEL_CONFIG)


# ---------------------------------------------------------------------------------------------
# Meta, normalisation, checkpoints
# ---------------------------------------------------------------------------------------------


def model_meta(model: SegmentationModel, class_ids: Sequence[int] | None = None,
               class_names: Sequence[str] | None = None, input_norm: Mapping[str, Any] | None = None,
               **extra: Any) -> dict[str, Any]:
    """Checkpoint meta for ``model`` (architecture, classes, input normalisation + ``extra`` keys)."""
    c = model.config
    ids = list(range(1, c.num_classes + 1)) if class_ids is None else [int(i) for i in class_ids]
    names = [classes.class_name(i) for i in ids] if class_names is None else [str(n) for n in class_names]
    meta: dict[str, Any] = {
        "arch": c.arch, "backbone": c.backbone, "num_classes": c.num_classes, "aux": c.aux,
        "output_stride": c.output_stride, "aspp_channels": c.aspp_channels, "decoder_channels": c.decoder_channels,
        "base_width": c.base_width, "class_ids": ids, "class_names": names, "input": dict(SCIM_INPUT if input_norm is None else input_norm),
    }
    meta.update(extra)
    validate_meta(meta)
    return meta


def validate_meta(meta: Mapping[str, Any]) -> None:
    """Raise :class:`CheckpointError` naming the first problem of a checkpoint meta."""
    for key in ("arch", "backbone", "num_classes", "class_ids", "input"):
        if key not in meta:
            raise CheckpointError(f"checkpoint meta lacks {key!r} (has {sorted(meta)})")
    if meta["arch"] not in ARCHS:
        raise CheckpointError(f"checkpoint meta arch {meta['arch']!r} not one of {ARCHS}")
    if meta["backbone"] not in BACKBONES:
        raise CheckpointError(f"checkpoint meta backbone {meta['backbone']!r} not one of {sorted(BACKBONES)}")
    n = int(meta["num_classes"])
    if len(meta["class_ids"]) != n:
        raise CheckpointError(f"checkpoint meta has {len(meta['class_ids'])} class_ids for num_classes={n}")
    if "class_names" in meta and len(meta["class_names"]) != n:
        raise CheckpointError(f"checkpoint meta has {len(meta['class_names'])} class_names for num_classes={n}")
    inp = meta["input"]
    if "scale" not in inp or float(inp["scale"]) <= 0:
        raise CheckpointError(f"checkpoint meta input needs a positive 'scale', got {inp!r}")
    for k in ("mean", "std"):
        if inp.get(k) is not None and len(inp[k]) != 3:
            raise CheckpointError(f"checkpoint meta input {k!r} must have 3 values, got {inp[k]!r}")
    if inp.get("std") is not None and min(float(s) for s in inp["std"]) <= 0:
        raise CheckpointError(f"checkpoint meta input std must be positive, got {inp['std']!r}")


def config_from_meta(meta: Mapping[str, Any]) -> ModelConfig:
    validate_meta(meta)
    return ModelConfig(arch=meta["arch"], backbone=meta["backbone"], num_classes=int(meta["num_classes"]),
                       aux=bool(meta.get("aux", False)), output_stride=int(meta.get("output_stride", 8)),
                       aspp_channels=int(meta.get("aspp_channels", 256)),
                       decoder_channels=int(meta.get("decoder_channels", 256)),
                       base_width=int(meta.get("base_width", 64)))


def preprocess(rgb: np.ndarray | torch.Tensor, meta: Mapping[str, Any], device: str | torch.device = "cpu",
               channels_last: bool = False) -> torch.Tensor:
    """uint8 RGB ``N x H x W x 3`` (or one ``H x W x 3``) -> float ``N x 3 x H x W`` per ``meta["input"]``."""
    t = torch.from_numpy(np.ascontiguousarray(rgb)) if isinstance(rgb, np.ndarray) else rgb
    if t.ndim == 3:
        t = t.unsqueeze(0)
    if t.ndim != 4 or t.shape[-1] != 3:
        raise ValueError(f"rgb must be N x H x W x 3 (or H x W x 3), got shape {tuple(t.shape)}")
    if t.dtype != torch.uint8:
        raise ValueError(f"rgb must be uint8, got {t.dtype}")
    inp = meta["input"]
    x = t.to(device).permute(0, 3, 1, 2).float() * float(inp["scale"])
    if inp.get("mean") is not None and any(float(m) != 0.0 for m in inp["mean"]):
        x = x - torch.tensor([float(m) for m in inp["mean"]], device=x.device).view(1, 3, 1, 1)
    if inp.get("std") is not None and any(float(s) != 1.0 for s in inp["std"]):
        x = x / torch.tensor([float(s) for s in inp["std"]], device=x.device).view(1, 3, 1, 1)
    x = x.contiguous(memory_format=torch.channels_last) if channels_last else x.contiguous()
    return x


def scim_convention_meta(num_classes: int, backbone: str, aux: bool) -> dict[str, Any]:
    """Meta of a bare torchvision state dict (released SCIM convention: NYU40, RGB / 256)."""
    ids = list(range(1, num_classes + 1))
    return {"arch": "deeplabv3", "backbone": backbone, "num_classes": num_classes, "aux": aux, "output_stride": 8,
            "aspp_channels": 256, "decoder_channels": 256, "base_width": 64, "class_ids": ids,
            "class_names": [classes.class_name(i) for i in ids], "input": dict(SCIM_INPUT),
            "source": "torchvision state dict (SCIM release convention)"}


def _infer_torchvision_meta(sd: Mapping[str, torch.Tensor]) -> dict[str, Any]:
    if "classifier.4.weight" not in sd or "backbone.conv1.weight" not in sd:
        some = sorted(sd)[:5]
        raise CheckpointError(f"not a torchvision deeplabv3 state dict (no classifier.4.weight / backbone.conv1.weight;"
                              f" first keys {some})")
    n3 = len({k.split(".")[2] for k in sd if k.startswith("backbone.layer3.")})
    bottleneck = "backbone.layer1.0.conv3.weight" in sd
    by_blocks = {(True, 6): "resnet50", (True, 23): "resnet101", (False, 2): "resnet18", (False, 6): "resnet34"}
    if (bottleneck, n3) not in by_blocks:
        raise CheckpointError(f"unrecognised ResNet depth: {n3} blocks in layer3, bottleneck={bottleneck}")
    num_classes = int(sd["classifier.4.weight"].shape[0])
    aux = any(k.startswith("aux_classifier.") for k in sd)
    return scim_convention_meta(num_classes, by_blocks[(bottleneck, n3)], aux)


def state_dict_differences(expected: Mapping[str, Any], got: Mapping[str, Any], limit: int = 10) -> list[str]:
    """Human lines for missing / unexpected keys and shape mismatches (first ``limit`` of each)."""

    def shape(v: Any) -> tuple[int, ...]:
        return tuple(v.shape) if hasattr(v, "shape") else tuple(v)

    missing = [k for k in expected if k not in got and not k.endswith("num_batches_tracked")]
    unexpected = [k for k in got if k not in expected]
    mism = [f"{k}: expected {shape(expected[k])}, checkpoint {shape(got[k])}" for k in expected
            if k in got and shape(expected[k]) != shape(got[k])]
    lines = []
    for title, items in (("missing", missing), ("unexpected", unexpected), ("shape mismatch", mism)):
        if items:
            more = f" (+{len(items) - limit} more)" if len(items) > limit else ""
            lines.append(f"{len(items)} {title}: " + ", ".join(items[:limit]) + more)
    return lines


def _unwrap_state(obj: Any, path: Path) -> tuple[dict[str, torch.Tensor], dict[str, Any]]:
    if not isinstance(obj, Mapping):
        raise CheckpointError(f"{path}: expected a dict, got {type(obj).__name__}")
    if "state_dict" in obj and "meta" in obj:
        sd, meta = dict(obj["state_dict"]), dict(obj["meta"])
    else:
        sd = dict(obj.get("state_dict", obj.get("model", obj)))
        if not all(isinstance(v, torch.Tensor) for v in sd.values()):
            raise CheckpointError(f"{path}: neither a scim checkpoint ({{state_dict, meta}}) nor a state dict")
        if sd and all(k.startswith("module.") for k in sd):
            sd = {k[len("module."):]: v for k, v in sd.items()}
        meta = _infer_torchvision_meta(sd)
    return sd, meta


def load_model(path: str | os.PathLike[str], device: str | torch.device = "cpu") -> tuple[SegmentationModel, dict]:
    """(model in eval mode on ``device``, meta). Raises :class:`CheckpointError` on any mismatch."""
    path = Path(path)
    if not path.is_file():
        hint = ""
        if path.resolve() == manifest.shipped_model_path().resolve():
            hint = ("; it is the default base model shipped in the package: reinstall the package, or make it "
                    "with `scim pretrain --overwrite`, or give a checkpoint (the nodes' model_path, or $SCIM_MODEL)")
        elif os.environ.get("SCIM_MODEL") and path == Path(os.environ["SCIM_MODEL"]):
            hint = " ($SCIM_MODEL names it)"
        raise CheckpointError(f"checkpoint {path} does not exist{hint}")
    try:
        manifest.verify(path)
    except manifest.ManifestError as e:
        raise CheckpointError(str(e)) from e
    try:
        obj = torch.load(path, map_location="cpu", weights_only=True)  # never executes code
    except Exception as e:  # noqa: BLE001 - any unpickling failure is a bad checkpoint
        raise CheckpointError(f"checkpoint {path} cannot be read with weights_only=True: {e}") from e
    sd, meta = _unwrap_state(obj, path)
    try:
        model = SegmentationModel(config_from_meta(meta))
    except ValueError as e:
        raise CheckpointError(f"{path}: {e}") from e
    expected = model.state_dict()
    diffs = state_dict_differences(expected, sd)
    if diffs:
        raise CheckpointError(f"checkpoint {path} does not match {meta['arch']}/{meta['backbone']} "
                              f"({meta['num_classes']} classes, aux={meta.get('aux', False)}): " + "; ".join(diffs))
    for k, v in expected.items():  # checkpoints from older torch may lack BN counters
        if k.endswith("num_batches_tracked") and k not in sd:
            sd[k] = torch.zeros_like(v)
    bad = first_nonfinite(sd)
    if bad is not None:
        raise CheckpointError(f"checkpoint {path} has non-finite weights: {bad} (a diverged or damaged training run; "
                              "it would predict garbage)")
    model.load_state_dict(sd, strict=True)
    return model.to(device).eval(), meta


def first_nonfinite(state_dict: Mapping[str, torch.Tensor]) -> str | None:
    """``"<name>: n of m values NaN/inf"`` for the first floating-point tensor with a NaN or inf, else None."""
    for name, t in state_dict.items():
        if isinstance(t, torch.Tensor) and t.is_floating_point():
            ok = torch.isfinite(t)
            if not bool(ok.all()):
                return f"{name}: {int((~ok).sum())} of {t.numel()} values NaN/inf"
    return None


def plain(obj: Any) -> Any:
    """Meta -> only dict / list / str / int / float / bool / None, so ``weights_only`` loading accepts it."""
    if isinstance(obj, Mapping):
        return {str(k): plain(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple, set)):
        return [plain(v) for v in obj]
    if isinstance(obj, (bool, type(None))):
        return obj
    if isinstance(obj, (int, np.integer)):
        return int(obj)
    if isinstance(obj, (float, np.floating)):
        return float(obj)
    if isinstance(obj, np.ndarray):
        return plain(obj.tolist())
    if isinstance(obj, torch.Tensor):
        return plain(obj.tolist())
    return str(obj)


def save_checkpoint(path: str | os.PathLike[str], model: SegmentationModel, meta: Mapping[str, Any]) -> Path:
    """Atomically write ``{"state_dict", "meta"}`` (temp file in the same folder + ``os.replace``)."""
    path = Path(path)
    meta = plain(meta)
    c = model.config
    for key, val in (("arch", c.arch), ("backbone", c.backbone), ("num_classes", c.num_classes)):
        if meta.get(key, val) != val:
            raise CheckpointError(f"meta {key}={meta[key]!r} does not match the model ({val!r})")
    meta.update({"arch": c.arch, "backbone": c.backbone, "num_classes": c.num_classes, "aux": c.aux,
                 "output_stride": c.output_stride, "aspp_channels": c.aspp_channels,
                 "decoder_channels": c.decoder_channels, "base_width": c.base_width})
    validate_meta(meta)
    sd = {k: v.detach().cpu() for k, v in model.state_dict().items()}
    return atomic_torch_save({"state_dict": sd, "meta": meta}, path)


def torch_rng_state() -> dict[str, Any]:
    """torch's generators for a resumable state: the CPU one, and the CUDA ones once CUDA is in use
    (dropout on a GPU draws from those, so a resume that restored only the CPU's would diverge)."""
    st: dict[str, Any] = {"cpu": torch.get_rng_state()}
    if torch.cuda.is_available() and torch.cuda.is_initialized():
        st["cuda"] = torch.cuda.get_rng_state_all()
    return st


def set_torch_rng_state(st: Any) -> None:
    """Restore :func:`torch_rng_state`; a bare tensor is the CPU-only form of older states."""
    if isinstance(st, torch.Tensor):
        st = {"cpu": st}
    torch.set_rng_state(st["cpu"])
    if st.get("cuda") and torch.cuda.is_available():
        torch.cuda.set_rng_state_all(st["cuda"][:torch.cuda.device_count()])


def atomic_torch_save(obj: Any, path: str | os.PathLike[str]) -> Path:
    """``torch.save`` to a temp file in the same folder, then rename: a killed run leaves no half file."""
    with atomic_path(path) as tmp:
        torch.save(obj, tmp)
    return Path(path)


def default_checkpoint_path() -> Path:
    """``$SCIM_MODEL`` or the default base model shipped in the package (:func:`manifest.shipped_model_path`)."""
    env = os.environ.get("SCIM_MODEL")
    return Path(env) if env else manifest.shipped_model_path()


# ---------------------------------------------------------------------------------------------
# Inference wrapper
# ---------------------------------------------------------------------------------------------


@dataclass
class SegmentationResult:
    """Per batch: logits ``N x C x H x W`` float32, features ``N x F x h x w`` (1/8), labels ``N x H x W``
    uint16 ids, uncertainty ``N x H x W`` float32 (higher = more uncertain), entropy ``N x H x W`` float32."""

    logits: np.ndarray | None
    features: np.ndarray
    labels: np.ndarray
    uncertainty: np.ndarray
    entropy: np.ndarray


class Segmenter:
    """A model + its meta: batch inference with labels (ids), features and uncertainty.

    ``uncertainty`` method (``"sml"`` max logit + boundary suppression + dilated smoothing, ``"maxlogit"``,
    ``"entropy"``) and its parameters default to ``meta["uncertainty"]`` of the checkpoint.
    """

    def __init__(self, model: SegmentationModel, meta: Mapping[str, Any], device: str | torch.device = "cpu",
                 uncertainty: str | None = None, uncertainty_params: Mapping[str, Any] | None = None,
                 channels_last: bool = False) -> None:
        validate_meta(meta)
        self.meta = dict(meta)
        self.device = torch.device(device)
        self.model = model.to(self.device).eval()
        self.channels_last = channels_last
        if channels_last:
            self.model = self.model.to(memory_format=torch.channels_last)
        ucfg = dict(self.meta.get("uncertainty", {}))
        self.uncertainty_method = uncertainty or ucfg.get("method", "sml")
        self.uncertainty_params = dict(ucfg.get("params", {})) if uncertainty_params is None else dict(uncertainty_params)
        from scim_ros.perception import uncertainty as unc  # local: uncertainty imports nothing from here

        unc.check_method(self.uncertainty_method)
        self._ids = torch.tensor(self.class_ids, dtype=torch.int32, device=self.device)

    @property
    def class_ids(self) -> list[int]:
        return [int(i) for i in self.meta["class_ids"]]

    @property
    def class_names(self) -> list[str]:
        return list(self.meta.get("class_names", [classes.class_name(i) for i in self.class_ids]))

    @property
    def num_classes(self) -> int:
        return int(self.meta["num_classes"])

    @property
    def delta(self) -> float | None:
        """Calibrated inlier threshold: a pixel is confident when ``uncertainty < delta``."""
        d = self.meta.get("uncertainty", {}).get("delta")
        return None if d is None else float(d)

    def to(self, device: str | torch.device) -> Segmenter:
        self.device = torch.device(device)
        self.model.to(self.device)
        self._ids = self._ids.to(self.device)
        return self

    def forward_tensors(self, rgb: np.ndarray | torch.Tensor) -> dict[str, torch.Tensor]:
        """One batch on the model's device: ``logits, features, labels (int32 ids), uncertainty, entropy``."""
        from scim_ros.perception import uncertainty as unc

        with torch.inference_mode():
            x = preprocess(rgb, self.meta, self.device, self.channels_last)
            out = self.model(x)
            logits = out["out"].float()
            ml, pred = logits.max(1)  # one reduction for label and max logit (argmax alone cost 9 ms at 320x240)
            u = unc.compute_uncertainty(logits, self.uncertainty_method, prediction=pred, max_logits=ml,
                                        **self.uncertainty_params)
            ent = u if self.uncertainty_method == "entropy" else unc.softmax_entropy(logits)
            return {"logits": logits, "features": out["features"].float().contiguous(), "labels": self._ids[pred],
                    "uncertainty": u, "entropy": ent}

    def predict_labels(self, rgb: np.ndarray, batch_size: int = 4) -> np.ndarray:
        """uint8 RGB ``N x H x W x 3`` -> label ids ``N x H x W`` uint16: the network and the argmax
        only, without uncertainty and entropy (less than half the time of :meth:`predict`)."""
        rgb = np.asarray(rgb)
        if rgb.ndim != 4 or rgb.shape[-1] != 3 or rgb.dtype != np.uint8 or len(rgb) == 0:
            raise ValueError(f"rgb must be uint8 N x H x W x 3 with N >= 1, got {rgb.dtype} {rgb.shape}")
        out, bs = [], max(1, int(batch_size))
        with torch.inference_mode():
            for s in range(0, len(rgb), bs):
                x = preprocess(rgb[s:s + bs], self.meta, self.device, self.channels_last)
                out.append(self._ids[self.model(x)["out"].argmax(1)].cpu().numpy().astype(np.uint16))
        return np.concatenate(out)

    def predict(self, rgb: np.ndarray, batch_size: int = 4, return_logits: bool = True,
                progress: Callable[[int], None] | None = None) -> SegmentationResult:
        """uint8 RGB ``N x H x W x 3`` (or ``H x W x 3``) -> :class:`SegmentationResult` (numpy, on CPU)."""
        rgb = np.asarray(rgb)
        if rgb.ndim == 3:
            rgb = rgb[None]
        if rgb.ndim != 4 or rgb.shape[-1] != 3 or rgb.dtype != np.uint8:
            raise ValueError(f"rgb must be uint8 N x H x W x 3, got {rgb.dtype} {rgb.shape}")
        if batch_size < 1:
            raise ValueError(f"batch_size must be >= 1, got {batch_size}")
        parts: dict[str, list[np.ndarray]] = {k: [] for k in ("logits", "features", "labels", "uncertainty", "entropy")}
        for s in range(0, len(rgb), batch_size):
            t = self.forward_tensors(rgb[s:s + batch_size])
            for k in parts:
                if k == "logits" and not return_logits:
                    continue
                v = t[k].cpu()
                parts[k].append(v.numpy().astype(np.uint16) if k == "labels" else v.numpy().astype(np.float32, copy=False))
            if progress is not None:
                progress(min(s + batch_size, len(rgb)))
        if len(rgb) == 0:
            raise ValueError("rgb batch is empty")
        cat = {k: (np.concatenate(v) if v else None) for k, v in parts.items()}
        return SegmentationResult(**cat)


def load_checkpoint(path: str | os.PathLike[str] | None = None, device: str | torch.device = "cpu",
                    **segmenter_kwargs: Any) -> Segmenter:
    """:class:`Segmenter` from a checkpoint (default: :func:`default_checkpoint_path`); strict keys and shapes."""
    model, meta = load_model(default_checkpoint_path() if path is None else path, device)
    return Segmenter(model, meta, device=device, **segmenter_kwargs)


def set_threads(n: int | None) -> None:
    """Limit torch's intra-op threads (the robot / test machine has few shared cores)."""
    if n is not None and n > 0:
        torch.set_num_threads(int(n))


def count_parameters(model: nn.Module) -> int:
    return int(sum(p.numel() for p in model.parameters()))

