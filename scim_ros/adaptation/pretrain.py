"""The base segmentation model: trained from scratch on synthetic scenes without the novel classes.

Why from scratch: no ImageNet / COCO weights may be downloaded. The synthetic scenes
(:mod:`scim_ros.synth.generator`) use seeds disjoint from evaluation (evaluation 0..99, validation
900+, training 1000+). Novel classes (television, books, towel: ``classes.NOVEL_CLASS_IDS``) are
mapped to ignore; a share of the training scenes contain them (so the model sees them only as
"don't care") and the rest do not.

Training: random scale + crop, horizontal flip, brightness / contrast / hue jitter; AdamW with a
linear warm-up and a poly schedule sized to the real number of iterations; a fixed validation
split evaluated every ``val_every`` iterations (labels only); the best state by validation mIoU over
known classes is kept; a last-state file (model, optimiser, scheduler, RNG, best) makes ``resume``
exact. At the end the best state is calibrated (uncertainty ``delta``, see
:func:`scim_ros.perception.uncertainty.calibrate_delta`) and saved atomically with its metadata and a
manifest (:mod:`scim_ros.perception.manifest`).

The ``default`` recipe makes the base model shipped in the package (``scim_ros/models``; its manifest
holds the figures: val mIoU, AUROC, delta, training time, CPU, precision): a width-32 ResNet-18
DeepLabv3+ without dilation (output stride 32, :data:`segmentation.DEFAULT_MODEL_CONFIG`), 192 training
scenes x 4 frames at 320x240 rescaled by 0.5..1.2 and cropped to 160x120, batch 8, AdamW 3e-3, 50
warm-up + poly, 5400 iterations, the loss at half resolution, half the crops with a pasted procedural
outlier (:func:`paste_outliers`), an exponential moving average of the weights (0.998) that is validated
and saved, 2 torch threads, and precision ``auto`` (:mod:`scim_ros.perception.precision`: bfloat16 autocast
where the CPU computes it natively, float32 elsewhere). Why these choices:

- many scenes with few frames each: scene diversity is worth more than frames per scene (a model
  trained on 48 scenes x 16 frames fits its own scenes far better than held-out ones);
- output stride 32 and the loss at half resolution make an iteration about 1.5x cheaper than output
  stride 16 with a full-resolution loss, so more iterations fit the same time;
- pasted outliers (outlier exposure with procedural objects, never the novel classes; the energy loss
  of Liu et al. 2020) keep unfamiliar surfaces uncertain: without them the novel-vs-known AUROC of the
  uncertainty falls from about 0.95 to about 0.85 at the same mIoU;
- the weight average smooths the noisy iterates of a short high-learning-rate schedule.

Rare-class crops (``rare_crop``) and class weighting (``class_weighting``) are available but off: they
did not lift mIoU beyond noise and cost uncertainty quality. ``os16`` is the light layout at output
stride 16 without outliers (96 scenes x 8 frames, 3300 iterations): a cheaper, weaker alternative.
The same recipe and seed give other weights on another CPU (kernels differ), which is why the default
model is shipped rather than trained on first use; ``scim pretrain --overwrite`` retrains it in place.
"""

from __future__ import annotations

import contextlib
import fcntl
import json
import math
import os
import pickle
import platform
import time
from collections.abc import Callable, Iterator, Sequence
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F

from scim_ros.data import classes
from scim_ros.errors import TrainingError
from scim_ros.evaluation import metrics
from scim_ros.perception import manifest, precision
from scim_ros.perception import segmentation as seg
from scim_ros.perception import uncertainty as unc

IGNORE_INDEX = 255
TRAIN_SEED_BASE = 1000
VAL_SEED_BASE = 900


@dataclass(frozen=True)
class PretrainConfig:
    """All knobs of one pretraining run (stored in the checkpoint meta)."""

    name: str = "default"
    train_seeds: tuple[int, ...] = tuple(range(TRAIN_SEED_BASE, TRAIN_SEED_BASE + 32))
    val_seeds: tuple[int, ...] = tuple(range(VAL_SEED_BASE, VAL_SEED_BASE + 4))
    frames_per_scene: int = 16     # frames taken from each training scene
    val_frames_per_scene: int = 8
    width: int = 320               # scene resolution
    height: int = 240
    crop: tuple[int, int] = (160, 120)   # (w, h) training crop
    scale_range: tuple[float, float] = (0.5, 1.0)  # random rescale of the frame before cropping
    batch_size: int = 8
    iterations: int = 900          # ~15 min on 2 idle cores (about 1 s per iteration)
    lr: float = 2e-3
    weight_decay: float = 1e-4
    warmup: int = 30
    poly_power: float = 0.9
    val_every: int = 150
    seed: int = 0
    model: dict[str, Any] = field(default_factory=lambda: dict(seg.DEFAULT_MODEL_CONFIG))
    file_name: str = seg.DEFAULT_MODEL_FILE
    num_threads: int = 2
    # per-class loss weights from the training label frequencies: "none" or "sqrt_inv"
    # (w_c ~ f_c^-1/2, normalised to mean 1 over labelled pixels, clipped to [0.1, 10])
    class_weighting: str = "none"
    # exponential moving average of the weights (0: off); validation, the best state and the saved
    # model use the average, which smooths the noisy high-learning-rate iterates of a short schedule
    ema: float = 0.0
    # autocast of forward / loss (weights, optimiser and BatchNorm stay float32): "auto" takes bfloat16
    # where the device computes it natively and float32 elsewhere (:mod:`precision`), "bf16", "none"
    amp: str = "auto"
    channels_last: bool = False
    # the loss on logits upsampled to 1 / loss_stride of the crop (targets subsampled to match):
    # the full-resolution upsampling, softmax and their backward were 23 % of an iteration
    loss_stride: int = 1
    # share of the crops centred on a pixel of a class drawn with probability ~ f_c^-1/2 among the
    # frame's known classes (f_c: pixel share in the training set): rare small objects (boxes,
    # pillows, props) fall into more crops, without weighting the loss
    rare_crop: float = 0.0
    # share of the training scenes that contain novel objects (their pixels ignored): 0 trains on
    # scenes without any, as the paper's data, which drops the images of its outlier classes
    novel_share: float = 0.5
    # outlier exposure with procedural objects (never the novel classes): the share of the training crops
    # that get one pasted patch of random shape, colours and pattern (:func:`paste_outliers`), its pixels
    # ignored by the cross-entropy and their logsumexp pushed under ``outlier_margin`` by a squared hinge
    # weighted ``outlier_weight`` (the energy loss of Liu et al. 2020; the logsumexp bounds the max logit
    # that the uncertainty reads): a confident model learns that an unfamiliar surface is no known class
    outlier_paste: float = 0.0
    outlier_weight: float = 0.1
    outlier_margin: float = 4.0

    def validate(self) -> None:
        """Reject knobs out of range before any data is generated or loaded."""
        if self.amp not in precision.AMP_CHOICES:
            raise ValueError(f"pretrain config amp={self.amp!r}: choose one of {', '.join(precision.AMP_CHOICES)}")
        if int(self.loss_stride) < 1 or not 0.0 <= self.rare_crop <= 1.0:
            raise ValueError(f"pretrain config loss_stride={self.loss_stride} (>= 1), rare_crop={self.rare_crop} (0..1)")
        if not 0.0 <= self.novel_share <= 1.0:
            raise ValueError(f"pretrain config novel_share={self.novel_share}: must be in [0, 1]")
        if not 0.0 <= self.outlier_paste <= 1.0 or self.outlier_weight < 0:
            raise ValueError(f"pretrain config outlier_paste={self.outlier_paste} (0..1), "
                             f"outlier_weight={self.outlier_weight} (>= 0)")
        if not 0.0 <= self.ema < 1.0:
            raise ValueError(f"pretrain config ema={self.ema}: must be in [0, 1)")

    def to_meta(self) -> dict[str, Any]:
        d = asdict(self)
        d["train_seeds"], d["val_seeds"] = list(self.train_seeds), list(self.val_seeds)
        d["crop"], d["scale_range"] = list(self.crop), list(self.scale_range)
        return d


# the light layout at output stride 16 without outliers: cheaper, weaker (see the module docstring)
_OS16 = PretrainConfig(
    name="os16", train_seeds=tuple(range(TRAIN_SEED_BASE, TRAIN_SEED_BASE + 96)),
    val_seeds=tuple(range(VAL_SEED_BASE, VAL_SEED_BASE + 4)),
    frames_per_scene=8, val_frames_per_scene=8, width=320, height=240, crop=(160, 120), scale_range=(0.5, 1.2),
    batch_size=8, iterations=3300, lr=3e-3, warmup=50, val_every=300, model=dict(seg.LIGHT_CONFIG),
    ema=0.998, amp="auto", channels_last=True,
    # 2 threads on an idle machine are about twice as fast as 1; on a busy machine spinning OpenMP threads
    # can make 2 threads slower than 1: pass --threads 1
    num_threads=2, file_name="base_resnet18os16_v3plus.pt",
)

# the shipped base model (scim_ros/models/base_resnet18_v3plus.pt): see the module docstring
_DEFAULT = replace(
    _OS16, name="default", train_seeds=tuple(range(TRAIN_SEED_BASE, TRAIN_SEED_BASE + 192)), frames_per_scene=4,
    iterations=5400, val_every=400, model=dict(seg.DEFAULT_MODEL_CONFIG), loss_stride=2, outlier_paste=0.5,
    file_name=seg.DEFAULT_MODEL_FILE,
)

CONFIGS: dict[str, PretrainConfig] = {
    "default": _DEFAULT,
    "os16": _OS16,
    # fast model for tests and pipeline checks (well under 2 minutes on 2 cores)
    "test": PretrainConfig(
        # many scenes with few frames each: scene diversity matters more than frames (val mIoU .35 vs .21)
        name="test", train_seeds=tuple(range(TRAIN_SEED_BASE, TRAIN_SEED_BASE + 48)),
        val_seeds=(VAL_SEED_BASE, VAL_SEED_BASE + 1), frames_per_scene=4, val_frames_per_scene=6,
        width=160, height=120, crop=(128, 96), scale_range=(0.8, 1.2), batch_size=8, iterations=600, lr=4e-3,
        warmup=15, val_every=100, model={**seg.LIGHT_CONFIG, "base_width": 16, "aspp_channels": 64,
                                        "decoder_channels": 64},
        file_name="test_resnet18w16_v3plus_v3.pt", num_threads=1, amp="none",
    ),
    # a few seconds: checks that training (and its resume) runs at all, in the suite and on a lent device
    # (tools/check_device.py); the model learns nothing useful
    "smoke": PretrainConfig(
        name="smoke", train_seeds=(TRAIN_SEED_BASE, TRAIN_SEED_BASE + 1), val_seeds=(VAL_SEED_BASE,),
        frames_per_scene=3, val_frames_per_scene=2, width=64, height=48, crop=(48, 32), scale_range=(0.8, 1.2),
        batch_size=2, iterations=4, lr=1e-3, warmup=1, val_every=2,
        model={**seg.LIGHT_CONFIG, "base_width": 4, "aspp_channels": 8, "decoder_channels": 8},
        file_name="smoke.pt", num_threads=1, amp="none",
    ),
}


def get_config(config: str | PretrainConfig, **overrides: Any) -> PretrainConfig:
    if isinstance(config, str):
        if config not in CONFIGS:
            raise ValueError(f"pretrain config {config!r} unknown; choose one of {sorted(CONFIGS)}")
        config = CONFIGS[config]
    overrides = {k: v for k, v in overrides.items() if v is not None}
    return replace(config, **overrides) if overrides else config


# ---------------------------------------------------------------------------------------------
# data
# ---------------------------------------------------------------------------------------------


def labels_to_targets(labels: np.ndarray, num_classes: int = classes.NUM_CLASSES,
                      ignore_ids: Sequence[int] = classes.NOVEL_CLASS_IDS) -> np.ndarray:
    """NYU40 ids -> training targets: channel ``id - 1``; 0, novel ids and ids > C -> :data:`IGNORE_INDEX`."""
    lut = np.full(65536, IGNORE_INDEX, np.uint8)
    lut[1:num_classes + 1] = np.arange(num_classes, dtype=np.uint8)
    for i in ignore_ids:
        lut[int(i)] = IGNORE_INDEX
    return lut[np.asarray(labels, dtype=np.uint16)]


@dataclass
class FrameSet:
    """Frames in memory: ``rgb`` N x H x W x 3 uint8, ``labels`` N x H x W uint16 NYU40 ids."""

    rgb: np.ndarray
    labels: np.ndarray
    scenes: list[dict[str, Any]]  # per scene: seed, frames, novel classes present

    def __len__(self) -> int:
        return len(self.rgb)


def novel_for_seed(seed: int, share: float = 0.5) -> tuple[int, ...]:
    """Novel classes placed in training scene ``seed``: about ``share`` of the scenes get 1-3 of
    them (so the model sees them only as ignore), the others none. Deterministic in the seed."""
    rng = np.random.default_rng(int(seed) * 7919 + 17)
    if rng.random() >= share:
        return ()
    k = int(rng.integers(1, len(classes.NOVEL_CLASS_IDS) + 1))
    return tuple(sorted(int(i) for i in rng.choice(classes.NOVEL_CLASS_IDS, size=k, replace=False)))


def _scene_path(seed: int, n_frames: int, width: int, height: int, novel: Sequence[int],
                threads: int | None = None) -> Path:
    """The cached training trajectory of synthetic scene ``seed`` (generated on first use)."""
    from scim_ros.synth.cache import cached_scene

    return cached_scene(int(seed), novel=tuple(novel), n_frames=n_frames, width=width, height=height,
                        trajectories=1, threads=threads)[0]


def _scene_frames(seed: int, n_frames: int, width: int, height: int, novel: Sequence[int]
                  ) -> tuple[list[np.ndarray], list[np.ndarray], dict[str, Any]]:
    """(rgb list, label list, info) of the first trajectory of synthetic scene ``seed``."""
    from scim_ros.data import scene as scene_mod

    path = _scene_path(seed, n_frames, width, height, novel)
    sc = scene_mod.Scene.open(path)
    rgb, lab = [], []
    for fr in sc.frames():
        if fr.labels is None:
            raise ValueError(f"synthetic scene {path} has no labels")
        rgb.append(fr.color)
        lab.append(fr.labels)
    info: dict[str, Any] = {"seed": int(seed), "frames": len(rgb), "novel_requested": list(novel)}
    meta_path = Path(path) / "scene_meta.json"
    if meta_path.is_file():
        m = json.loads(meta_path.read_text())
        info["novel_present"] = m.get("novel_present")
        info["generator_version"] = m.get("generator_version")
    return rgb, lab, info


def validation_frames(cfg: PretrainConfig, progress: bool = False) -> FrameSet:
    """The recipe's validation split. Every validation scene contains all novel classes: the calibration of
    delta and the AUROC need them."""
    return load_frames(cfg.val_seeds, cfg.val_frames_per_scene, cfg.width, cfg.height,
                       novel=lambda s: classes.NOVEL_CLASS_IDS, progress=progress, workers=cfg.num_threads)


def load_frames(seeds: Sequence[int], frames_per_scene: int, width: int, height: int,
                novel: Callable[[int], Sequence[int]] = novel_for_seed, progress: bool = False,
                workers: int = 1) -> FrameSet:
    """All frames of the given synthetic scenes (generated / cached by :mod:`scim_ros.synth.cache`);
    ``novel(seed)`` gives the novel classes placed in each scene.

    With ``workers`` > 1 the scenes are generated in that many threads first. Why: a 4-frame scene costs
    about 0.3 s, much of it in Open3D's ray casting and numpy, which release the GIL: 20 scenes take about
    0.6x the time with 2 threads, the same files (:func:`~scim_ros.synth.cache.cached_scene` is seeded and safe
    for parallel callers).
    """
    if workers > 1 and len(seeds) > 1:
        from concurrent.futures import ThreadPoolExecutor

        with ThreadPoolExecutor(max_workers=workers) as pool:
            list(pool.map(lambda s: _scene_path(s, frames_per_scene, width, height, novel(int(s)), threads=1), seeds))
    rgbs, labs, infos = [], [], []
    it: Any = seeds
    if progress:
        from tqdm import tqdm

        it = tqdm(seeds, desc="scenes", unit="scene", leave=False)
    for s in it:
        r, lab, info = _scene_frames(int(s), frames_per_scene, width, height, novel(int(s)))
        rgbs += r
        labs += lab
        infos.append(info)
    if not rgbs:
        raise ValueError(f"no frames in scenes {list(seeds)}")
    return FrameSet(np.stack(rgbs), np.stack(labs).astype(np.uint16), infos)


# ---------------------------------------------------------------------------------------------
# augmentation (torch, with an explicit generator so resume is exact)
# ---------------------------------------------------------------------------------------------


def _hue_matrix(theta: torch.Tensor) -> torch.Tensor:
    """B x 3 x 3 rotation of RGB about the grey axis (a hue shift by ``theta`` radians)."""
    c, s = torch.cos(theta), torch.sin(theta)
    k = 1.0 / 3.0
    sq = math.sqrt(1.0 / 3.0)
    a = c + (1 - c) * k
    b = (1 - c) * k - sq * s
    d = (1 - c) * k + sq * s
    row0 = torch.stack([a, b, d], -1)
    row1 = torch.stack([d, a, b], -1)
    row2 = torch.stack([b, d, a], -1)
    return torch.stack([row0, row1, row2], 1)


def augment_batch(rgb: np.ndarray, targets: np.ndarray, crop: tuple[int, int], scale_range: tuple[float, float],
                  gen: torch.Generator, rare_crop: float = 0.0, class_draw: torch.Tensor | None = None,
                  ) -> tuple[torch.Tensor, torch.Tensor]:
    """uint8 frames + targets -> (float RGB in 0..255, B x 3 x h x w; long targets B x h x w).

    Random rescale, random crop (padding with ignore when the scaled frame is smaller), flip,
    brightness / contrast / hue jitter. Normalisation (meta input) is applied by the caller.
    With probability ``rare_crop`` a crop is placed around a pixel of a class drawn among the
    frame's classes with the weights ``class_draw`` (one per target channel).
    """
    cw, ch = crop
    xs, ys = [], []
    for i in range(len(rgb)):
        x = torch.from_numpy(rgb[i]).permute(2, 0, 1).float()[None]
        y = torch.from_numpy(targets[i].astype(np.int64))[None, None].float()
        s = float(scale_range[0] + (scale_range[1] - scale_range[0]) * torch.rand(1, generator=gen))
        h, w = x.shape[-2:]
        nh, nw = max(8, round(h * s)), max(8, round(w * s))
        x = F.interpolate(x, size=(nh, nw), mode="bilinear", align_corners=False)
        y = F.interpolate(y, size=(nh, nw), mode="nearest")
        ph, pw = max(0, ch - nh), max(0, cw - nw)
        if ph or pw:
            x = F.pad(x, (0, pw, 0, ph), value=0.0)
            y = F.pad(y, (0, pw, 0, ph), value=float(IGNORE_INDEX))
        h, w = x.shape[-2:]
        top = int(torch.randint(0, h - ch + 1, (1,), generator=gen))
        left = int(torch.randint(0, w - cw + 1, (1,), generator=gen))
        if rare_crop > 0 and class_draw is not None and float(torch.rand(1, generator=gen)) < rare_crop:
            yy = y[0, 0].long()
            present = torch.unique(yy)
            present = present[present != IGNORE_INDEX]
            if len(present):
                c = present[torch.multinomial(class_draw[present], 1, generator=gen)]
                pix = (yy == c).nonzero()
                py, px = (int(v) for v in pix[int(torch.randint(0, len(pix), (1,), generator=gen))])
                t0, t1 = max(0, py - ch + 1), min(py, h - ch)  # crops that hold the pixel
                l0, l1 = max(0, px - cw + 1), min(px, w - cw)
                top = int(torch.randint(t0, t1 + 1, (1,), generator=gen))
                left = int(torch.randint(l0, l1 + 1, (1,), generator=gen))
        x, y = x[..., top:top + ch, left:left + cw], y[..., top:top + ch, left:left + cw]
        if torch.rand(1, generator=gen) < 0.5:
            x, y = x.flip(-1), y.flip(-1)
        xs.append(x)
        ys.append(y)
    x = torch.cat(xs)
    y = torch.cat(ys)[:, 0].long()
    b = len(x)
    bright = 1.0 + 0.5 * (torch.rand(b, generator=gen) - 0.5)
    contrast = 1.0 + 0.5 * (torch.rand(b, generator=gen) - 0.5)
    hue = (torch.rand(b, generator=gen) - 0.5) * (2 * math.pi * 0.1)  # +-0.05 turn
    mean = x.mean(dim=(1, 2, 3), keepdim=True)
    x = (x - mean) * contrast.view(b, 1, 1, 1) + mean
    x = torch.einsum("bij,bjhw->bihw", _hue_matrix(hue), x) * bright.view(b, 1, 1, 1)
    return x.clamp(0, 255), y


def paste_outliers(x: torch.Tensor, y: torch.Tensor, gen: torch.Generator, share: float
                   ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Paste one procedural object into about ``share`` of the crops: (RGB, targets, outlier mask).

    Why: a model trained only on known classes is as sure of its label on an unfamiliar surface as on a
    familiar one (the more accurate, the surer). The patches are generic, drawn from no class: a rectangle,
    an ellipse or a noise blob covering 10 to 45 % of each side, two random colours (faint to strong contrast)
    mixed by smooth noise, stripes or checks at a random scale and angle, with fine grain and a shading ramp.
    Their targets become ignore; the mask marks them for the outlier loss. ``x``: float RGB 0..255, B x 3 x h x w.
    """
    b, _, h, w = x.shape
    mask = torch.zeros(b, h, w, dtype=torch.bool)
    yy, xx = torch.meshgrid(torch.arange(h, dtype=torch.float32), torch.arange(w, dtype=torch.float32), indexing="ij")

    def u(lo: float = 0.0, hi: float = 1.0, n: int = 1) -> torch.Tensor:
        return lo + (hi - lo) * torch.rand(n, generator=gen)

    def noise(cells: int) -> torch.Tensor:
        g = torch.rand(1, 1, cells + 1, cells + 1, generator=gen)
        return F.interpolate(g, size=(h, w), mode="bicubic", align_corners=True)[0, 0].clamp(0, 1)

    x, y = x.clone(), y.clone()
    for i in range(b):
        if float(u()) >= share:
            continue
        ph, pw = float(u(0.1, 0.45)) * h, float(u(0.1, 0.45)) * w
        cy, cx = float(u(0, h)), float(u(0, w))
        dy, dx = (yy - cy) / (ph / 2), (xx - cx) / (pw / 2)
        shape = int(torch.randint(0, 3, (1,), generator=gen))
        m = (dy.abs() <= 1) & (dx.abs() <= 1) if shape == 0 else dy ** 2 + dx ** 2 <= 1
        if shape == 2:  # a blob inside the ellipse (the ellipse itself if the noise leaves nothing)
            blob = m & (noise(int(torch.randint(3, 7, (1,), generator=gen))) > 0.45)
            m = blob if blob.any() else m
        pattern = int(torch.randint(0, 3, (1,), generator=gen))
        if pattern == 0:
            t = noise(int(torch.randint(2, 9, (1,), generator=gen)))
        else:
            ang, period = float(u(0, math.pi)), float(u(3, 20))
            a = (xx * math.cos(ang) + yy * math.sin(ang)) / period
            if pattern == 1:
                t = (torch.sin(2 * math.pi * a) > 0).float()
            else:
                bb = (-xx * math.sin(ang) + yy * math.cos(ang)) / period
                t = ((torch.floor(a) + torch.floor(bb)) % 2).float()
        c1 = u(0, 255, 3)
        c2 = (c1 + float(u(0.1, 1.0)) * u(80, 176, 3)) % 256  # contrast from faint to strong
        c1, c2 = c1.view(3, 1, 1), c2.view(3, 1, 1)
        tex = c1 * (1 - t) + c2 * t
        tex = tex * (1 + float(u(0, 0.3)) * (torch.rand(1, h, w, generator=gen) - 0.5))
        tex = tex * (1 + float(u(-0.3, 0.3)) * dy.clamp(-1, 1))
        x[i] = torch.where(m, tex.clamp(0, 255), x[i])
        y[i][m] = IGNORE_INDEX
        mask[i] = m
    return x, y, mask


def outlier_loss(logits: torch.Tensor, mask: torch.Tensor, margin: float) -> torch.Tensor:
    """Squared hinge on the logsumexp of the outlier pixels over ``margin`` (0 without any)."""
    if not mask.any():
        return logits.new_zeros(())
    lse = torch.logsumexp(logits.float(), dim=1)[mask]
    return F.relu(lse - margin).pow(2).mean()


def normalise_float(x255: torch.Tensor, meta: dict[str, Any]) -> torch.Tensor:
    """Float RGB in 0..255 -> network input per ``meta["input"]`` (same as :func:`seg.preprocess`)."""
    inp = meta["input"]
    x = x255 * float(inp["scale"])
    if inp.get("mean") is not None:
        x = x - torch.tensor(inp["mean"], dtype=x.dtype, device=x.device).view(1, 3, 1, 1)
    if inp.get("std") is not None:
        x = x / torch.tensor(inp["std"], dtype=x.dtype, device=x.device).view(1, 3, 1, 1)
    return x


# ---------------------------------------------------------------------------------------------
# evaluation
# ---------------------------------------------------------------------------------------------


def confusion(pred: np.ndarray, target: np.ndarray, num_classes: int) -> np.ndarray:
    """C x C confusion (rows = target channel) over pixels whose target is not ignored."""
    m = target != IGNORE_INDEX
    idx = target[m].astype(np.int64) * num_classes + pred[m].astype(np.int64)
    return np.bincount(idx, minlength=num_classes * num_classes).reshape(num_classes, num_classes)


def miou_known(conf: np.ndarray) -> dict[str, Any]:
    """mIoU over known classes present in the ground truth (novel channels are ignored targets)."""
    tp = np.diag(conf).astype(np.float64)
    gt = conf.sum(1).astype(np.float64)
    iou = metrics.class_iou(conf)
    present = ~np.isnan(iou)
    return {"miou": metrics.mean_iou(iou, empty=0.0),
            "pixel_acc": float(tp.sum() / max(gt.sum(), 1)), "classes_present": int(present.sum()),
            "iou": {int(i + 1): round(float(v), 4) for i, v in enumerate(iou) if present[i]}}


def evaluate(segmenter: seg.Segmenter, frames: FrameSet, batch_size: int = 8, uncertainty: bool = True
             ) -> dict[str, Any]:
    """Validation mIoU on known classes plus (``uncertainty``) the uncertainty's AUROC novel vs known
    pixels. Without it only labels are computed: the validations during training need the mIoU
    alone, and the uncertainty took more than half of each one's time."""
    lut = np.zeros(65536, np.int64)
    lut[np.asarray(segmenter.class_ids)] = np.arange(segmenter.num_classes)
    target = labels_to_targets(frames.labels, segmenter.num_classes)
    if not uncertainty:
        return miou_known(confusion(lut[segmenter.predict_labels(frames.rgb, batch_size)], target,
                                    segmenter.num_classes))
    res = segmenter.predict(frames.rgb, batch_size=batch_size, return_logits=False)
    pred = lut[res.labels]
    out = miou_known(confusion(pred, target, segmenter.num_classes))
    novel = np.isin(frames.labels, classes.NOVEL_CLASS_IDS)
    known = target != IGNORE_INDEX
    out["novel_pixels"] = int(novel.sum())
    if novel.any():
        out["auroc_sml"] = unc.auroc(res.uncertainty[novel], res.uncertainty[known])
        out["auroc_entropy"] = unc.auroc(res.entropy[novel], res.entropy[known])
    out["_uncertainty"] = res.uncertainty  # for calibration (dropped before storing)
    out["_known"], out["_novel"] = known, novel
    out["_correct"] = known & (pred == target)
    return out


# ---------------------------------------------------------------------------------------------
# training
# ---------------------------------------------------------------------------------------------


def class_weights(targets: np.ndarray, num_classes: int, method: str) -> torch.Tensor | None:
    """Loss weights per channel from the label frequencies of the training targets (None: unweighted).

    Why: mIoU averages classes, and the small ones (boxes, pillows, lamps) cover a few percent of
    the pixels that walls and floors cover; ``sqrt_inv`` lifts them without the noise that full
    inverse-frequency weights give the rarest classes.
    """
    if method == "none":
        return None
    if method != "sqrt_inv":
        raise ValueError(f"class_weighting must be 'none' or 'sqrt_inv', not {method!r}")
    t = np.asarray(targets).ravel()
    counts = np.bincount(t[t != IGNORE_INDEX].astype(np.int64), minlength=num_classes)[:num_classes].astype(np.float64)
    if counts.sum() == 0:
        raise ValueError("class_weighting needs labelled training pixels; every target is ignore")
    freq = counts / counts.sum()
    w = np.where(counts > 0, 1.0 / np.sqrt(np.maximum(freq, 1e-12)), 0.0)
    w /= float((w * freq).sum())  # mean weight 1 per labelled pixel
    w = np.where(counts > 0, np.clip(w, 0.1, 10.0), 0.0)
    return torch.tensor(w, dtype=torch.float32)


def poly_lr(it: int, total: int, warmup: int, power: float) -> float:
    """LR factor: linear warm-up for ``warmup`` iterations, then ``(1 - t)^power`` to 0 at ``total``."""
    if it < warmup:
        return (it + 1) / warmup
    t = min(1.0, (it - warmup) / max(1, total - warmup))
    return max(0.0, 1.0 - t) ** power



class EMA:
    """Exponential moving average of a model's parameters; buffers (BatchNorm statistics) are
    averaged too, so the averaged weights are evaluated with statistics of the same horizon."""

    def __init__(self, model: torch.nn.Module, decay: float):
        self.decay = float(decay)
        self.shadow = {k: v.detach().clone() for k, v in model.state_dict().items()}
        self.updates = 0

    @torch.no_grad()
    def update(self, model: torch.nn.Module) -> None:
        self.updates += 1
        d = min(self.decay, (1 + self.updates) / (10 + self.updates))  # warm start: early iterates count less long
        for k, v in model.state_dict().items():
            s = self.shadow[k]
            if v.dtype.is_floating_point:
                s.mul_(d).add_(v.detach(), alpha=1 - d)
            else:
                s.copy_(v)

    def averaged(self, model: torch.nn.Module) -> torch.nn.Module:
        """A copy of ``model`` holding the averaged state (the training model is left as it is)."""
        import copy

        net = copy.deepcopy(model)
        net.load_state_dict(self.shadow)
        return net.eval()

    def state_dict(self) -> dict[str, Any]:
        return {"decay": self.decay, "updates": self.updates, "shadow": self.shadow}

    def load_state_dict(self, st: dict[str, Any]) -> None:
        self.decay, self.updates = float(st["decay"]), int(st["updates"])
        # a state is loaded onto the CPU: each average goes back to the device of the model it follows
        self.shadow = {k: v.to(self.shadow[k].device).clone() for k, v in st["shadow"].items()}


def last_state_path(out: Path) -> Path:
    return out.with_name(out.name + ".last")


class _Interrupted(Exception):
    pass


LAST_STATE_KEYS = ("config", "model", "optimizer", "scheduler", "gen", "torch_rng", "iteration", "best",
                   "best_state", "history", "train_time")


def _first_line(e: BaseException) -> str:
    return (str(e).strip().splitlines() or [type(e).__name__])[0][:200]


def read_last_state(last: Path, cfg: PretrainConfig) -> dict[str, Any]:
    """The resumable state in ``last``, checked: readable, complete and of the same recipe as ``cfg``
    (:class:`TrainingError` naming the file otherwise)."""
    try:
        st = torch.load(last, map_location="cpu", weights_only=True)
    except Exception as e:  # noqa: BLE001 - any unpickling failure is a damaged state
        why = ("not a torch.save file of tensors and plain values" if isinstance(e, pickle.UnpicklingError)
               else _first_line(e))
        raise TrainingError(f"resume state {last} is damaged or unreadable ({why}); delete it or drop --resume") from e
    if not isinstance(st, dict):
        raise TrainingError(f"resume state {last} holds a {type(st).__name__}, not a training state; delete it or "
                            "drop --resume")
    missing = [k for k in LAST_STATE_KEYS if k not in st]
    if missing:
        raise TrainingError(f"resume state {last} lacks {missing}; delete it or drop --resume")
    if not isinstance(st["config"], dict) or not same_recipe(st["config"], seg.plain(cfg.to_meta())):
        raise TrainingError(f"{last} was written by a different config; delete it or drop --resume")
    return st


def train_interrupted(config: str | PretrainConfig, out: str | os.PathLike[str], iteration: int,
                      device: str = "cpu") -> Path:
    """Run :func:`train` and break it off right after the validation at ``iteration``, as a kill would:
    the resumable ``.last`` state is left and no checkpoint. For checks that a resume goes on exactly
    (the suite, ``tools/check_device.py``); returns the state's path."""
    mark = f" it {int(iteration)} "

    def stop(msg: str) -> None:
        if mark in msg:
            raise _Interrupted

    try:
        train(config, out, device=device, progress=False, log=stop)
    except _Interrupted:
        return last_state_path(Path(out))
    raise ValueError(f"training {out} ended without a validation at iteration {iteration}")


def model_dir() -> Path:
    """Where base models of recipes other than the shipped default are cached (``<cache>/models``)."""
    from scim_ros.synth.cache import cache_root

    return cache_root() / "models"


def default_out(cfg: PretrainConfig) -> Path:
    """Where :func:`train` writes without ``out``: the package's own file for the default recipe (which
    it reproduces), the cache for the others."""
    return manifest.shipped_model_path() if cfg.name == "default" else model_dir() / cfg.file_name


def train(config: str | PretrainConfig = "default", out: str | os.PathLike[str] | None = None,
          resume: bool = False, device: str = "cpu", progress: bool = True,
          log: Callable[[str], None] | None = print, **overrides: Any) -> Path:
    """Train the base model; returns the checkpoint path (written atomically, with meta, and a manifest
    beside it)."""
    cfg = get_config(config, **overrides)
    cfg.validate()
    out = Path(out) if out is not None else default_out(cfg)
    say = log or (lambda s: None)
    seg.set_threads(cfg.num_threads)
    prec = precision.resolve(cfg.amp, device)
    say(f"pretrain[{cfg.name}]: precision {'bfloat16 autocast' if prec.amp == 'bf16' else 'float32'} ({prec.reason})")
    torch.manual_seed(cfg.seed)
    gen = torch.Generator().manual_seed(cfg.seed)
    last = last_state_path(out)
    st = read_last_state(last, cfg) if resume and last.is_file() else None  # before the data: fail fast

    load_start = os.getloadavg()
    t_data, c_data = time.perf_counter(), time.process_time()
    train_set = load_frames(cfg.train_seeds, cfg.frames_per_scene, cfg.width, cfg.height,
                            novel=lambda s: novel_for_seed(s, cfg.novel_share), progress=progress,
                            workers=cfg.num_threads)
    val_set = validation_frames(cfg, progress)
    t_data, c_data = time.perf_counter() - t_data, time.process_time() - c_data
    train_targets = labels_to_targets(train_set.labels)
    weights = class_weights(train_targets, classes.NUM_CLASSES, cfg.class_weighting)
    # rare-class crops draw a class ~ f_c^-1/2 (sqrt_inv weights, as for the loss weighting)
    class_draw = None
    if cfg.rare_crop > 0:
        class_draw = torch.zeros(256)
        class_draw[:classes.NUM_CLASSES] = class_weights(train_targets, classes.NUM_CLASSES, "sqrt_inv")
    if weights is not None:
        weights = weights.to(device)
    say(f"pretrain[{cfg.name}]: {len(train_set)} train frames from {len(cfg.train_seeds)} scenes, "
        f"{len(val_set)} val frames, data {t_data:.0f}s")

    model = seg.build_model(num_classes=classes.NUM_CLASSES, **cfg.model).to(device)
    if cfg.channels_last:
        model = model.to(memory_format=torch.channels_last)
    meta = seg.model_meta(model)
    ema = EMA(model, cfg.ema) if cfg.ema > 0 else None
    opt = torch.optim.AdamW(model.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)
    sched = torch.optim.lr_scheduler.LambdaLR(
        opt, lambda it: poly_lr(it, cfg.iterations, cfg.warmup, cfg.poly_power))
    start, best, best_state, history, train_time, train_cpu = 0, -1.0, None, [], 0.0, 0.0
    n = len(train_set)
    order, pos = torch.randperm(n, generator=gen), 0  # epoch order; part of the resumable state
    if st is not None:
        try:
            model.load_state_dict(st["model"])
            opt.load_state_dict(st["optimizer"])
            sched.load_state_dict(st["scheduler"])
            gen.set_state(st["gen"])
            if ema is not None:
                ema.load_state_dict(st["ema"])
            seg.set_torch_rng_state(st["torch_rng"])
            start, best, best_state = int(st["iteration"]), float(st["best"]), st["best_state"]
            history, train_time = list(st["history"]), float(st["train_time"])
            train_cpu = float(st.get("train_cpu", 0.0))
            if "order" in st:
                order, pos = st["order"], int(st["pos"])
        except (RuntimeError, ValueError, KeyError, TypeError, AttributeError) as e:
            raise TrainingError(f"resume state {last} does not fit this run ({_first_line(e)}); delete it "
                                "or drop --resume") from e
        say(f"pretrain[{cfg.name}]: resumed at iteration {start}/{cfg.iterations} (best mIoU {best:.3f})")

    def validate(it: int, loss: float | None = None) -> float:
        nonlocal best, best_state
        model.eval()
        net = model if ema is None else ema.averaged(model)
        # labels only: the AUROC and the calibration come from the full evaluation of the best state
        r = evaluate(seg.Segmenter(net, meta, device=device), val_set, uncertainty=False)
        score = r["miou"]
        # the training loss of that iteration too: a resumed run must reproduce it, whether or not the
        # best state (what the checkpoint keeps) changed after the cut
        history.append({"iteration": it, "loss": None if loss is None else round(loss, 6),
                        "miou": round(score, 4), "pixel_acc": round(r["pixel_acc"], 4),
                        "train_s": round(train_time, 1), "cpu_s": round(train_cpu, 1),
                        "loadavg": round(os.getloadavg()[0], 2)})
        if score > best:
            best = score
            best_state = {k: v.detach().cpu().clone() for k, v in net.state_dict().items()}
        model.train()
        return score

    def save_last(it: int) -> None:
        seg.atomic_torch_save({"config": cfg.to_meta(), "model": model.state_dict(), "optimizer": opt.state_dict(),
                            "scheduler": sched.state_dict(), "gen": gen.get_state(),
                            "torch_rng": seg.torch_rng_state(), "iteration": it, "best": best,
                            "best_state": best_state, "history": history, "train_time": train_time, "train_cpu": train_cpu,
                            "order": order, "pos": pos, "ema": None if ema is None else ema.state_dict()}, last)

    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=cfg.iterations, initial=start, desc=f"pretrain[{cfg.name}]", unit="it")
    model.train()
    t0, c0 = time.perf_counter(), time.process_time()
    it = start
    try:
        for it in range(start, cfg.iterations):
            if pos + cfg.batch_size > n:
                order, pos = torch.randperm(n, generator=gen), 0
            idx = order[pos:pos + cfg.batch_size].numpy()
            pos += cfg.batch_size
            x, y = augment_batch(train_set.rgb[idx], train_targets[idx], cfg.crop, cfg.scale_range, gen,
                                 cfg.rare_crop, class_draw)
            omask = None
            if cfg.outlier_paste > 0:
                x, y, omask = paste_outliers(x, y, gen, cfg.outlier_paste)
            x, y = normalise_float(x, meta).to(device), y.to(device)
            if cfg.channels_last:
                x = x.contiguous(memory_format=torch.channels_last)
            out_size = None
            if cfg.loss_stride > 1:
                out_size = (-(-y.shape[1] // cfg.loss_stride), -(-y.shape[2] // cfg.loss_stride))
                y = F.interpolate(y[:, None].float(), size=out_size, mode="nearest")[:, 0].long()
                if omask is not None:
                    omask = F.interpolate(omask[:, None].float(), size=out_size, mode="nearest")[:, 0] > 0.5
            with torch.autocast(torch.device(device).type, dtype=torch.bfloat16, enabled=prec.amp == "bf16"):
                outd = model(x, out_size=out_size)
            loss = F.cross_entropy(outd["out"].float(), y, weight=weights, ignore_index=IGNORE_INDEX)
            if "aux" in outd:
                loss = loss + 0.4 * F.cross_entropy(outd["aux"].float(), y, weight=weights, ignore_index=IGNORE_INDEX)
            if omask is not None and cfg.outlier_weight > 0:
                loss = loss + cfg.outlier_weight * outlier_loss(outd["out"], omask.to(device), cfg.outlier_margin)
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
            sched.step()
            if ema is not None:
                ema.update(model)
            if bar is not None:
                bar.update(1)
                bar.set_postfix(loss=f"{float(loss.detach()):.3f}", best=f"{max(best, 0):.3f}")
            done = it + 1
            if done % cfg.val_every == 0 or done == cfg.iterations:
                train_time += time.perf_counter() - t0
                train_cpu += time.process_time() - c0
                score = validate(done, float(loss.detach()))
                save_last(done)
                say(f"pretrain[{cfg.name}]: it {done} loss {float(loss.detach()):.3f} val mIoU {score:.3f} best {best:.3f}")
                t0, c0 = time.perf_counter(), time.process_time()
    finally:
        if bar is not None:
            bar.close()
    if best_state is None:  # e.g. iterations == 0
        validate(cfg.iterations)
    iters_run = cfg.iterations - start

    model.load_state_dict(best_state)
    model = model.to(memory_format=torch.contiguous_format)
    model.eval()
    segm = seg.Segmenter(model, meta, device=device)
    r = evaluate(segm, val_set)
    if r["_novel"].any():
        cal = unc.calibrate_delta(r["_uncertainty"][r["_known"]], r["_uncertainty"][r["_novel"]])
    else:
        cal = unc.calibrate_delta(r["_uncertainty"][r["_known"]], known_correct=r["_correct"][r["_known"]],
                                  percentile=80.0)
    cal["calibration_data"] = f"validation scenes {list(cfg.val_seeds)} ({len(val_set)} frames)"
    meta["uncertainty"] = {"method": "sml", "params": dict(unc.SML_DEFAULTS), **cal}
    meta["train"] = {
        "config": cfg.to_meta(), "seed": cfg.seed, "device": device, "torch": str(torch.__version__),
        "precision": prec.to_meta(), "cpu": precision.cpu_name(),
        "host": platform.node(), "data": {"train": train_set.scenes, "val": val_set.scenes,
                                          "train_frames": len(train_set), "val_frames": len(val_set)},
        "iterations": cfg.iterations, "iterations_this_run": iters_run, "train_time_s": round(train_time, 1),
        "it_per_s": round(iters_run / max(train_time, 1e-9), 3) if iters_run else None,
        "data_time_s": round(t_data, 1), "data_cpu_s": round(c_data, 1), "train_cpu_s": round(train_cpu, 3),
        "threads": torch.get_num_threads(), "loadavg_start": [round(v, 2) for v in load_start],
        "loadavg_end": [round(v, 2) for v in os.getloadavg()], "history": history,
        "val": {k: v for k, v in r.items() if not k.startswith("_")},
        "novel_class_ids": list(classes.NOVEL_CLASS_IDS), "ignore": "0 and novel ids mapped to ignore",
    }
    manifest.remove(out)   # no stale hash beside the new file, even if the run dies between the two writes
    seg.save_checkpoint(out, model, meta)
    manifest.write(out, manifest.from_meta(out, meta))
    say(f"pretrain[{cfg.name}]: wrote {out} (val mIoU {r['miou']:.3f}, AUROC {r.get('auroc_sml', float('nan')):.3f},"
        f" delta {cal['delta']:.3f}, {train_time:.0f}s training)")
    with contextlib.suppress(FileNotFoundError):
        last.unlink()
    return out


@contextlib.contextmanager
def _file_lock(path: Path) -> Iterator[None]:
    path.parent.mkdir(parents=True, exist_ok=True)
    with open(path, "a+") as f:
        fcntl.flock(f.fileno(), fcntl.LOCK_EX)
        try:
            yield
        finally:
            fcntl.flock(f.fileno(), fcntl.LOCK_UN)


def cached_base_model(config: str = "default", progress: bool = False) -> Path:
    """Path of the base model of ``config`` (a :data:`CONFIGS` name).

    ``default`` is the model shipped in the package, never trained on first use (the same recipe gives
    other weights on another CPU, and the figures in the docs are the shipped model's). The other recipes
    train once into :func:`model_dir` under a file lock, so parallel callers (pytest workers, nodes) wait
    for one training run.
    """
    cfg = get_config(config)
    if cfg.name == "default":
        path = manifest.shipped_model_path()
        if not path.is_file():
            raise seg.CheckpointError(f"the shipped default base model {path} is missing: reinstall the package or "
                                      "run `scim pretrain --overwrite` (about 25 min on 2 cores without bfloat16)")
        return path
    out = model_dir() / cfg.file_name
    if out.is_file() and trained_with(out, cfg):
        return out
    with _file_lock(out.with_name(out.name + ".lock")):
        if not (out.is_file() and trained_with(out, cfg)):
            if out.is_file():
                print(f"pretrain[{cfg.name}]: {out} was trained with another recipe; training the current one")
            train(cfg, out, resume=True, progress=progress, log=None)
    return out


def check_checkpoint(path: str | os.PathLike[str], config: str | PretrainConfig = "default",
                     device: str = "cpu") -> dict[str, Any]:
    """Evaluate a base model on its recipe's validation scenes: ``miou``, ``auroc`` and, from its manifest,
    ``manifest_miou`` / ``manifest_auroc`` (None without one). Why: a shipped file must still give the
    figures it was shipped with (a changed renderer, model code or loader would show here first)."""
    cfg = get_config(config)
    val = validation_frames(cfg)
    r = evaluate(seg.load_checkpoint(path, device=device), val)
    m = manifest.read(path) or {}
    return {"miou": r["miou"], "auroc": r.get("auroc_sml"), "frames": len(val),
            "manifest_miou": m.get("val_miou"), "manifest_auroc": m.get("val_auroc")}


def same_recipe(a: dict[str, Any], b: dict[str, Any]) -> bool:
    """Two config metas describe the same training: the thread count changes speed, not the result, the
    config's name and file are labels (``os32`` was the default's name), and a knob missing from an older
    meta had its default (which kept the older behaviour)."""
    # knobs whose default changed: an older meta without them was trained with the old default
    defaults = {**seg.plain(PretrainConfig().to_meta()), "amp": "none"}

    def norm(d: dict[str, Any]) -> dict[str, Any]:   # a config's name and file name are labels, not training
        return {k: v for k, v in {**defaults, **d}.items() if k not in ("num_threads", "name", "file_name")}

    return norm(a) == norm(b)


def trained_with(path: Path, cfg: PretrainConfig) -> bool:
    """Whether the cached checkpoint at ``path`` was trained by ``cfg`` (a file from an older recipe is stale)."""
    try:
        meta = torch.load(path, map_location="cpu", weights_only=True).get("meta", {})
    except Exception:  # an unreadable file is as good as none: train anew (written atomically)
        return False
    done = meta.get("train", {}).get("config")
    return isinstance(done, dict) and same_recipe(done, seg.plain(cfg.to_meta()))


