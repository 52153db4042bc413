"""Paper step 6: class-incremental fine-tuning of the segmentation network on pseudo-labels.

The last layer is extended from ``C`` to ``C + C'`` outputs (``C'`` = novel classes kept in the
pseudo-labels): the old rows are copied from the base model, the new rows get PyTorch's standard
initialisation, so before training the adapted model predicts exactly like the base model on the
old classes (the auxiliary head is extended the same way). The network (by default its heads
only, see below) is then fine-tuned with cross-entropy (pseudo-label 0 = ignore), augmentation
(horizontal flip, random crop, brightness / hue jitter), Adam and a poly schedule sized to the
real number of iterations. A fixed held-out split of frames (contiguous blocks spread over the
trajectory, fixed before the first epoch and stored in the resume state, so no frame moves
between the splits) selects the checkpoint with the best pseudo-label mIoU.

Inputs: a recorded rosbag2 with ``/scim/pseudolabels`` (mono16) and ``/camera/color/image_raw``
matched by header stamp (pseudo-labels without a colour frame are counted and reported, never
guessed), plus the class table (``/scim/pseudolabels/classes`` JSON in the bag or a
``classes.json`` beside it); or an in-memory list of ``(rgb, pseudolabel)`` pairs.

Defaults. The paper fine-tunes with Adam, lr 1e-5, batch 10, 30 epochs, 256x256 crops
(:data:`PAPER_CONFIG`). Our base models are small ResNet-18 DeepLabv3+ trained from scratch on
synthetic scenes, on CPU, and the paper's lr does not move them within a CPU budget (with
``bench/bench_training.py``, lr 1e-4 leaves the novel class at out IoU 0, lr 1e-3 reaches 76).
Hence :class:`TrainConfig` defaults to lr 1e-3, 8 epochs, batch 8, 192 px crops (capped to the
image size); :data:`CPU_SMALL_CONFIG` is that setting. The losses are computed on the decoder's own
1/4 grid of a crop (``TrainConfig.loss_stride`` 4: the label of the pixel nearest each cell's
centre, no upsampling of the logits), which halves the time of an iteration; 1 is every pixel, as
the paper.

Beyond the paper, two changes against forgetting (both switchable back to the paper):

- Distillation where the pseudo-labels are silent (``TrainConfig.distill``, default 1; 0 = the
  paper's fine-tuning). Pixels with pseudo-label 0 (no map hit, noise, dropped clusters) get no
  cross-entropy, so with lr 1e-3 the model would forget there what the base model knew (e.g. an
  uncertain floor whose pixels land in dropped or novel clusters). The added loss is the KL
  divergence of the frozen base model's softmax to the adapted model's softmax over the old
  classes (as in Learning without Forgetting), averaged over the unlabelled pixels of the batch;
  the novel outputs stay free. It costs one forward pass of the base model's heads per batch; a
  :class:`TeacherCache` shared by trainers on the same frames (the benchmark's methods) computes it
  once for all of them.
- Heads only (``TrainConfig.train_backbone`` False, the default; the paper fine-tunes
  everything): ASPP, decoder and classifiers are trained, the backbone keeps the base model's
  weights and BatchNorm statistics. Full fine-tuning of the default base model on one short
  trajectory forgets classes that only the new trajectory shows and known objects the
  pseudo-labels relabel; the heads alone still learn the novel class.
"""

from __future__ import annotations

import copy
import hashlib
import json
import math
import os
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from scim_ros.data.classes import FIRST_NOVEL_ID, class_name
from scim_ros.errors import TrainingError
from scim_ros.evaluation.metrics import Evaluator, mean_iou
from scim_ros.perception import segmentation as seg
from scim_ros.settings import setting

__all__ = [
    "TrainingError", "TrainConfig", "PAPER_CONFIG", "CPU_SMALL_CONFIG", "PseudoLabelDataset",
    "load_pseudolabel_bag", "parse_classes", "extend_last_layer", "extend_model", "heldout_split",
    "augment", "Trainer", "TrainResult", "train", "TeacherCache", "weights_digest", "LABEL_TOPIC", "COLOR_TOPIC", "CLASSES_TOPIC",
]

LABEL_TOPIC = "/scim/pseudolabels"
COLOR_TOPIC = "/camera/color/image_raw"
CLASSES_TOPIC = "/scim/pseudolabels/classes"
IGNORE_INDEX = -1
MAX_LABEL_ID = 199   # pseudo-label ids 0..199 (the evaluation's 200 prediction columns)


# =============================================================================================
# Configuration
# =============================================================================================
@dataclass
class TrainConfig:
    """Fine-tuning settings (defaults for the small CPU model)."""

    epochs: int = setting(8, "fine-tuning epochs")
    lr: float = setting(1e-3, "learning rate (Adam); 1e-3 for the small CPU model, which did not learn the novel "
                              "class at the paper's 1e-4 / 1e-5")
    batch_size: int = setting(8, "frames per batch")
    crop: int = setting(192, "square random crop in pixels (capped to the image size)")
    weight_decay: float = setting(0.0, "Adam weight decay")
    poly_power: float = setting(0.9, "power of the polynomial learning-rate decay")
    aux_weight: float = setting(0.4, "weight of the auxiliary head's loss (if the model has one)")
    flip: bool = setting(True, "random horizontal flips")
    brightness: float = setting(0.2, "multiplicative brightness jitter range +-brightness")
    hue: float = setting(0.05, "hue rotation range +-hue (fraction of a full turn)")
    val_block: int = setting(5, "held-out split: blocks of val_block consecutive frames ...")
    val_every: int = setting(10, "... every val_every-th block is held out (10 %)")
    min_val_frames: int = setting(1, "fewest held-out frames")
    seed: int = setting(0, "seed of the new layer, augmentation and batch order")
    device: str = setting("cpu", "torch device")
    threads: int = setting(0, "torch threads (0 = torch's default)")
    freeze_bn: bool = setting(False, "keep the BatchNorm statistics of the base model")
    train_backbone: bool = setting(False, "fine-tune the backbone too, as the paper (beyond the paper: false, the "
                                          "heads only; the backbone keeps the base model's weights, which forgets "
                                          "less of the classes the new trajectory shows)")
    max_iters_per_epoch: int = setting(0, "cap iterations per epoch (0 = one pass over the data)")
    distill: float = setting(1.0, "beyond the paper: weight of a distillation loss (KL of the base model's class "
                                  "distribution to the adapted model's over the old classes) on the pixels the "
                                  "pseudo-labels leave unlabelled (0 = off, the paper)")
    loss_stride: int = setting(4, "the losses are computed on every loss_stride-th pixel of a crop in each "
                                  "direction, where the logits are not upsampled: 4 is the decoder's own 1/4 grid "
                                  "(half the time of an iteration against 1, every pixel)")

    def __post_init__(self) -> None:
        if self.epochs < 1:
            raise TrainingError(f"epochs must be >= 1, got {self.epochs}")
        if self.batch_size < 1:
            raise TrainingError(f"batch_size must be >= 1, got {self.batch_size}")
        if self.lr <= 0:
            raise TrainingError(f"lr must be > 0, got {self.lr}")
        if self.crop < 16:
            raise TrainingError(f"crop must be >= 16 pixels, got {self.crop}")
        if not self.distill >= 0:
            raise TrainingError(f"distill must be >= 0, got {self.distill}")
        if self.loss_stride < 1:
            raise TrainingError(f"loss_stride must be >= 1, got {self.loss_stride}")
        if self.val_block < 1 or self.val_every < 2:
            raise TrainingError(f"val_block must be >= 1 and val_every >= 2 (got {self.val_block}, {self.val_every})")


PAPER_CONFIG = dict(epochs=30, lr=1e-5, batch_size=10, crop=256, distill=0.0, train_backbone=True, loss_stride=1)
CPU_SMALL_CONFIG = dict(epochs=8, lr=1e-3, batch_size=8, crop=192, distill=1.0, train_backbone=False,
                        loss_stride=4)


# =============================================================================================
# Data
# =============================================================================================
@dataclass
class PseudoLabelDataset:
    """Frames ``(rgb uint8 H x W x 3, pseudo-label uint16 H x W)`` in trajectory order + class table."""

    frames: list[tuple[np.ndarray, np.ndarray]]
    classes: dict[int, dict[str, Any]] = field(default_factory=dict)
    stamps: list[int] = field(default_factory=list)
    report: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        if not self.frames:
            raise TrainingError("the pseudo-label dataset is empty (no frames)")
        for i, (rgb, lab) in enumerate(self.frames):
            rgb, lab = np.asarray(rgb), np.asarray(lab)
            if rgb.ndim != 3 or rgb.shape[2] != 3 or rgb.dtype != np.uint8:
                raise TrainingError(f"frame {i}: colour must be H x W x 3 uint8, got {rgb.dtype} {rgb.shape}")
            if lab.shape != rgb.shape[:2]:
                raise TrainingError(f"frame {i}: pseudo-label {lab.shape} and colour {rgb.shape[:2]} differ in size")
            if not np.issubdtype(lab.dtype, np.integer) or (lab.size and lab.min() < 0):
                raise TrainingError(f"frame {i}: pseudo-labels must be non-negative integers, got {lab.dtype}")
        if not self.stamps:
            self.stamps = list(range(len(self.frames)))

    def __len__(self) -> int:
        return len(self.frames)

    def label_ids(self) -> list[int]:
        """Ids that occur in the pseudo-labels (0 = ignore excluded)."""
        seen = np.zeros(1, bool)
        for _, lab in self.frames:
            c = np.bincount(np.asarray(lab, np.int64).ravel())
            if c.size > seen.size:
                seen = np.pad(seen, (0, c.size - seen.size))
            seen[: c.size] |= c > 0
        return [int(i) for i in np.flatnonzero(seen) if i > 0]

    def novel_ids(self) -> list[int]:
        """Novel ids (>= 41) of the class table, plus any that occur in the labels."""
        ids = {i for i in self.classes if i >= FIRST_NOVEL_ID}
        ids |= {i for i in self.label_ids() if i >= FIRST_NOVEL_ID}
        return sorted(ids)


def parse_classes(text: str | bytes | Mapping[str, Any], source: str = "class table") -> dict[int, dict[str, Any]]:
    """Class table JSON (``{"41": {"name": "c1", "kind": "novel", ...}, ...}``) -> ``{id: entry}``.

    Also accepts ``{"41": "c1"}``, ``{"classes": ...}`` and a list of ``{"id", "name"}``.
    """
    try:
        obj = json.loads(text) if isinstance(text, (str, bytes)) else dict(text)
    except (json.JSONDecodeError, TypeError, ValueError) as e:
        raise TrainingError(f"{source} is not valid JSON: {e}") from e
    if isinstance(obj, dict) and "classes" in obj and not str(next(iter(obj))).isdigit():
        obj = obj["classes"]
    out: dict[int, dict[str, Any]] = {}
    items = obj.items() if isinstance(obj, dict) else ((e.get("id"), e) for e in obj if isinstance(e, dict))
    for k, v in items:
        try:
            i = int(k)
        except (TypeError, ValueError):
            raise TrainingError(f"{source}: class id {k!r} is not an integer") from None
        entry = dict(v) if isinstance(v, dict) else {"name": str(v)}
        entry.setdefault("name", class_name(i))
        entry.setdefault("kind", "novel" if i >= FIRST_NOVEL_ID else "known")
        out[i] = entry
    return out


def load_pseudolabel_bag(bag: str | os.PathLike, label_topic: str = LABEL_TOPIC, color_topic: str = COLOR_TOPIC,
                         classes_topic: str = CLASSES_TOPIC, classes_file: str | os.PathLike | None = None,
                         max_frames: int | None = None) -> PseudoLabelDataset:
    """Read pseudo-labels and the colour frames with the same header stamp from a rosbag2.

    Colour frames are matched by header stamp; pseudo-labels without a colour frame are reported
    in ``report["unmatched_labels"]`` (stamps) and left out. A pseudo-label or colour frame whose stamp
    an earlier one has is left out (the first is kept) and counted in ``report["duplicate_labels"]`` /
    ``report["duplicate_colour"]``. Raises :class:`TrainingError` when the bag has no pseudo-labels, no
    colour frames or nothing matches. ``max_frames``: the first N matched frames (None: all).
    """
    from scim_ros.data import bag as bagio
    from scim_ros.data import conversions as cv

    path = Path(bag)
    try:
        info = bagio.bag_info(path)
    except bagio.BagError as e:
        raise TrainingError(str(e)) from e
    counts = {t: n for t, (_typ, n) in info.topics.items()}
    if counts.get(label_topic, 0) == 0:
        raise TrainingError(f"bag {path} has no pseudo-labels on {label_topic} (topics: {sorted(counts)})")
    if counts.get(color_topic, 0) == 0:
        raise TrainingError(f"bag {path} has no colour frames on {color_topic} to match the pseudo-labels "
                            f"(topics: {sorted(counts)})")
    labels: dict[int, np.ndarray] = {}
    classes: dict[int, dict[str, Any]] = {}
    duplicates = 0
    topics = [label_topic] + ([classes_topic] if counts.get(classes_topic, 0) else [])
    for topic, _typ, _t, msg in bagio.read_messages(path, topics):
        if topic == classes_topic:
            classes = parse_classes(msg.data, f"{path}:{classes_topic}")   # the last table wins
            continue
        stamp = cv.stamp_to_ns(msg.header.stamp)
        try:
            lab = cv.image_to_numpy(msg, expect=("mono16", "16UC1"))
        except cv.ConversionError as e:
            raise TrainingError(f"bag {path}: pseudo-label at stamp {stamp}: {e}") from e
        if stamp in labels:  # the first pseudo-label of a stamp is kept
            duplicates += 1
            continue
        labels[stamp] = lab
    if not classes:
        cf = Path(classes_file) if classes_file is not None else path / "classes.json"
        if not cf.is_file():
            cf = path.parent / "classes.json"
        if cf.is_file():
            classes = parse_classes(cf.read_text(), str(cf))
    colours: dict[int, np.ndarray] = {}
    colour_stamps: set[int] = set()
    duplicate_colour = 0
    for _topic, _typ, _t, raw in bagio.read_raw(path, [color_topic]):
        stamp = bagio.header_stamp_ns(raw)
        if stamp in colour_stamps:
            duplicate_colour += 1
            continue
        colour_stamps.add(stamp)
        if stamp in labels:
            msg = bagio.typestore().deserialize_cdr(raw, "sensor_msgs/msg/Image")
            try:
                rgb = cv.image_to_rgb(msg)
            except cv.ConversionError as e:
                raise TrainingError(f"bag {path}: colour frame at stamp {stamp}: {e}") from e
            colours[stamp] = rgb
    matched = sorted(s for s in labels if s in colours)
    unmatched = sorted(s for s in labels if s not in colours)
    if not matched:
        raise TrainingError(f"bag {path}: none of the {len(labels)} pseudo-labels has a colour frame with the same "
                            f"header stamp on {color_topic} ({counts[color_topic]} colour frames)")
    if max_frames is not None:
        if int(max_frames) < 1:
            raise TrainingError(f"max_frames must be >= 1 (None: all frames), got {max_frames}")
        matched = matched[:max_frames]
    frames = []
    for s in matched:
        if labels[s].shape != colours[s].shape[:2]:
            raise TrainingError(f"bag {path}: pseudo-label at stamp {s} is {labels[s].shape[::-1]} (w x h) but its "
                                f"colour frame is {colours[s].shape[1::-1]}")
        frames.append((colours[s], labels[s]))
    report = {"bag": str(path), "labels": len(labels), "colour_frames": counts[color_topic],
              "matched": len(matched), "unmatched_labels": unmatched, "duplicate_labels": int(duplicates),
              "duplicate_colour": int(duplicate_colour),
              "colour_without_label": int(len(colour_stamps) - len(colours)),
              "classes_source": "bag" if counts.get(classes_topic, 0) else ("file" if classes else "none")}
    return PseudoLabelDataset(frames, classes, matched, report)


def heldout_split(n: int, block: int = 5, every: int = 10, min_val: int = 1) -> tuple[list[int], list[int]]:
    """(train, val) frame positions: blocks of ``block`` consecutive frames, every ``every``-th held out.

    Contiguous blocks limit leakage through near-identical neighbouring frames; spreading them over
    the trajectory keeps the held-out set representative. The held-out block of each group of
    ``every`` blocks is the middle one. With too few frames for one block, the split is
    ``n // every`` frames (at least ``min_val``) from the middle; with ``n < 2`` nothing is held out.
    """
    if n < 2:
        return list(range(n)), []
    idx = np.arange(n)
    blocks = idx // block
    val = (blocks % every) == (every // 2)
    if val.sum() < min_val or val.all():
        k = max(min_val, n // every)
        start = max(0, (n - k) // 2)
        val = (idx >= start) & (idx < start + k)
    if val.all():
        val[:] = False
    return [int(i) for i in idx[~val]], [int(i) for i in idx[val]]


# =============================================================================================
# Model extension
# =============================================================================================
def _extended_conv(old: nn.Conv2d, n_new: int, generator: torch.Generator | None) -> nn.Conv2d:
    """A conv with ``n_new`` more output channels: old rows copied, new rows PyTorch-default-initialised."""
    conv = nn.Conv2d(old.in_channels, old.out_channels + n_new, old.kernel_size, old.stride, old.padding,
                     old.dilation, old.groups, bias=old.bias is not None)
    fresh = nn.Conv2d(old.in_channels, n_new, old.kernel_size, old.stride, old.padding, old.dilation,
                      old.groups, bias=old.bias is not None)
    if generator is not None:   # the standard init (kaiming_uniform a=sqrt(5), bias U(+-1/sqrt(fan_in))), seeded
        fan_in = fresh.weight[0].numel()
        bound_w = math.sqrt(6.0 / ((1 + 5.0) * fan_in))
        bound_b = 1.0 / math.sqrt(fan_in)
        with torch.no_grad():
            fresh.weight.copy_((torch.rand(fresh.weight.shape, generator=generator) * 2 - 1) * bound_w)
            if fresh.bias is not None:
                fresh.bias.copy_((torch.rand(fresh.bias.shape, generator=generator) * 2 - 1) * bound_b)
    with torch.no_grad():
        conv.weight[: old.out_channels] = old.weight.detach()
        conv.weight[old.out_channels:] = fresh.weight
        if conv.bias is not None:
            conv.bias[: old.out_channels] = old.bias.detach()
            conv.bias[old.out_channels:] = fresh.bias
    return conv.to(device=old.weight.device, dtype=old.weight.dtype)


def extend_last_layer(model: seg.SegmentationModel, n_new: int, seed: int = 0) -> seg.SegmentationModel:
    """Extend the logits conv (and the aux head's, if present) by ``n_new`` outputs, in place."""
    if n_new < 0:
        raise TrainingError(f"cannot extend by {n_new} outputs")
    if n_new == 0:
        return model
    g = torch.Generator().manual_seed(int(seed))
    model.set_last_layer(_extended_conv(model.get_last_layer(), n_new, g))
    aux = getattr(model, "aux_classifier", None)
    if aux is not None:
        last = aux[len(aux) - 1]
        if not isinstance(last, nn.Conv2d):
            raise TrainingError(f"aux classifier ends in {type(last).__name__}, expected a Conv2d")
        aux[len(aux) - 1] = _extended_conv(last, n_new, g)
    return model


def extend_model(model: seg.SegmentationModel, meta: Mapping[str, Any], novel_ids: Sequence[int],
                 seed: int = 0) -> tuple[seg.SegmentationModel, dict[str, Any]]:
    """Add outputs for ``novel_ids`` not yet in ``meta["class_ids"]``; returns (model, new meta).

    The new meta lists ``class_ids`` extended with the novel ids and ``class_names`` with
    ``c1, c2, ...`` (``class_name(id)``).
    """
    ids = [int(i) for i in meta["class_ids"]]
    names = list(meta.get("class_names", [class_name(i) for i in ids]))
    new = [int(i) for i in sorted(set(int(x) for x in novel_ids)) if int(i) not in ids]
    if new and max(new) > MAX_LABEL_ID:
        raise TrainingError(f"novel ids {[i for i in new if i > MAX_LABEL_ID]} are outside 41..{MAX_LABEL_ID}")
    bad = [i for i in new if i < FIRST_NOVEL_ID]
    if bad:
        raise TrainingError(f"pseudo-labels use known ids {bad} that the base model has no output for "
                            f"(its class ids: {ids[:5]}...{ids[-3:]})")
    extend_last_layer(model, len(new), seed)
    out = copy.deepcopy(dict(meta))
    out["class_ids"] = ids + new
    out["class_names"] = names + [class_name(i) for i in new]
    out["num_classes"] = len(out["class_ids"])
    return model, out


# =============================================================================================
# Augmentation
# =============================================================================================
_YIQ = np.array([[0.299, 0.587, 0.114], [0.596, -0.274, -0.322], [0.211, -0.523, 0.312]])
_YIQ_INV = np.linalg.inv(_YIQ)


def augment(rgb: np.ndarray, label: np.ndarray, rng: np.random.Generator, crop: int, flip: bool = True,
            brightness: float = 0.2, hue: float = 0.05) -> tuple[np.ndarray, np.ndarray]:
    """Random crop (``crop`` px square, capped to the image), flip, brightness and hue jitter.

    Hue is rotated in YIQ space (cheap and close to an HSV hue shift). Returns copies.
    """
    H, W = label.shape
    ch, cw = min(crop, H), min(crop, W)
    y = int(rng.integers(0, H - ch + 1))
    x = int(rng.integers(0, W - cw + 1))
    rgb = rgb[y:y + ch, x:x + cw]
    label = label[y:y + ch, x:x + cw]
    if flip and rng.random() < 0.5:
        rgb, label = rgb[:, ::-1], label[:, ::-1]
    if brightness > 0 or hue > 0:
        b = 1.0 + rng.uniform(-brightness, brightness) if brightness > 0 else 1.0
        a = 2 * np.pi * rng.uniform(-hue, hue) if hue > 0 else 0.0
        rot = np.array([[1, 0, 0], [0, np.cos(a), -np.sin(a)], [0, np.sin(a), np.cos(a)]])
        m = b * (_YIQ_INV @ rot @ _YIQ)
        rgb = np.clip(rgb.astype(np.float32) @ m.T.astype(np.float32), 0, 255).round().astype(np.uint8)
    return np.ascontiguousarray(rgb), np.ascontiguousarray(label)


# =============================================================================================
# Training
# =============================================================================================
@dataclass
class TrainResult:
    checkpoint: Path
    best_epoch: int
    best_score: float
    history: list[dict[str, float]]
    meta: dict[str, Any]
    split: dict[str, list[int]]
    seconds: float



class TeacherCache:
    """What the frozen parts of a base model give for a batch of crops, kept for the next trainer.

    Trainers of one base model on the same frames with the same seed (one scene's pseudo-labels from
    several methods) draw the same crops, and with the heads only trained, the backbone's output and
    the base model's class distribution on a crop are the same for all of them. Entries are keyed by
    the base model's weights and the crops' bytes, so a trainer fed other crops or another model
    computes its own; the oldest entries go beyond ``max_bytes``.
    """

    def __init__(self, max_bytes: int = 2 << 30) -> None:
        self.max_bytes = int(max_bytes)
        self.entries: dict[tuple[str, str], tuple[Any, torch.Tensor | None]] = {}
        self.nbytes = 0
        self.hits = 0
        self.misses = 0

    @staticmethod
    def _size(value: tuple[Any, torch.Tensor | None]) -> int:
        shared, target = value
        n = sum(t.numel() * t.element_size() for t in (shared or {}).values())
        return n + (target.numel() * target.element_size() if target is not None else 0)

    def get(self, key: tuple[str, str]) -> tuple[Any, torch.Tensor | None] | None:
        value = self.entries.get(key)
        if value is None:
            self.misses += 1
        else:
            self.hits += 1
        return value

    def put(self, key: tuple[str, str], value: tuple[Any, torch.Tensor | None]) -> None:
        size = self._size(value)
        if size > self.max_bytes:
            return
        while self.entries and self.nbytes + size > self.max_bytes:
            self.nbytes -= self._size(self.entries.pop(next(iter(self.entries))))
        self.entries[key] = value
        self.nbytes += size


def weights_digest(model: nn.Module) -> str:
    """A digest of a model's weights and buffers (which base model a cached result belongs to)."""
    h = hashlib.blake2b(digest_size=16)
    for name, t in model.state_dict().items():
        h.update(name.encode())
        h.update(t.detach().cpu().contiguous().numpy().tobytes())
    return h.hexdigest()


def state_path(checkpoint: str | os.PathLike) -> Path:
    """Where the resume state of a training writing ``checkpoint`` lives."""
    p = Path(checkpoint)
    return p.with_name(p.name + ".state")


class Trainer:
    """Fine-tunes an extended copy of a base model on a :class:`PseudoLabelDataset`.

    ``base`` is a checkpoint path or ``(model, meta)``; ``out`` the adapted checkpoint (written
    atomically whenever the held-out pseudo-label mIoU improves); ``<out>.state`` holds the
    resume state (model, optimiser, scheduler, RNGs, split, history) after every epoch.
    ``cache``: a :class:`TeacherCache` shared with other trainers of the same base model (the same
    numbers, less time).
    """

    def __init__(self, base: str | os.PathLike | tuple[seg.SegmentationModel, Mapping[str, Any]],
                 dataset: PseudoLabelDataset, out: str | os.PathLike, config: TrainConfig | None = None,
                 progress: bool = True, log: Callable[[str], None] | None = print,
                 cache: TeacherCache | None = None) -> None:
        self.config = config or TrainConfig()
        self.cache = cache
        self.dataset = dataset
        self.out = Path(out)
        self.progress = progress
        self.log = log or (lambda s: None)
        c = self.config
        seg.set_threads(c.threads)
        self.device = torch.device(c.device)
        if isinstance(base, (str, os.PathLike)):
            try:
                model, meta = seg.load_model(base, "cpu")
            except seg.CheckpointError as e:
                raise TrainingError(f"base model: {e}") from e
            self.base_source = str(base)
        else:
            model, meta = copy.deepcopy(base[0]).cpu(), dict(base[1])
            self.base_source = "in-memory model"
        if not isinstance(model, seg.SegmentationModel):
            raise TrainingError(f"base model is a {type(model).__name__}, expected a SegmentationModel")
        self.base_meta = dict(meta)
        self.novel_ids = dataset.novel_ids()
        self.teacher: seg.SegmentationModel | None = None
        if c.distill > 0:   # a frozen copy of the base model, before its last layer is extended
            self.teacher = copy.deepcopy(model).to(self.device).eval()
            for p in self.teacher.parameters():
                p.requires_grad_(False)
        # the cache key of this base model (and of this loss grid): entries of another one never match
        self.cache_tag = (f"{weights_digest(model)}/{c.loss_stride}/{c.train_backbone}"
                          if cache is not None else "")
        self.model, self.meta = extend_model(model, meta, self.novel_ids, seed=c.seed)
        self.model.to(self.device)
        ids = [int(i) for i in self.meta["class_ids"]]
        unknown = [i for i in dataset.label_ids() if i not in ids]
        if unknown:
            raise TrainingError(f"pseudo-labels contain ids {unknown} the model has no output for")
        lut = np.full(max(max(ids), max(dataset.label_ids() or [0])) + 1, IGNORE_INDEX, np.int64)
        lut[ids] = np.arange(len(ids))
        lut[0] = IGNORE_INDEX
        self.lut = lut
        self.train_idx, self.val_idx = heldout_split(len(dataset), c.val_block, c.val_every, c.min_val_frames)
        if len(self.train_idx) < 2 and not c.freeze_bn:
            raise TrainingError(f"{len(dataset)} pseudo-labelled frame(s) leave {len(self.train_idx)} to train on; "
                                "BatchNorm needs at least 2 (record more frames, or freeze_bn)")
        self.iters_per_epoch = self._iters_per_epoch()
        self.total_iters = self.iters_per_epoch * c.epochs
        if not c.train_backbone:
            for p in self.model.backbone.parameters():
                p.requires_grad_(False)
        params = [p for p in self.model.parameters() if p.requires_grad]
        self.optimizer = torch.optim.Adam(params, lr=c.lr, weight_decay=c.weight_decay)
        total = max(1, self.total_iters)
        self.scheduler = torch.optim.lr_scheduler.LambdaLR(
            self.optimizer, lambda it: max(0.0, 1.0 - it / total) ** c.poly_power)
        self.rng = np.random.default_rng(c.seed)
        torch.manual_seed(c.seed)
        self.epoch = 0
        self.history: list[dict[str, float]] = []
        self.best_score = -math.inf
        self.best_epoch = -1

    # -- bookkeeping
    def _batches(self, order: np.ndarray) -> list[np.ndarray]:
        b = self.config.batch_size
        batches = [order[s:s + b] for s in range(0, len(order), b)]
        if len(batches) > 1 and len(batches[-1]) == 1:   # BatchNorm cannot train on a single crop
            batches[-2] = np.concatenate(batches[-2:])
            batches.pop()
        cap = self.config.max_iters_per_epoch
        return batches[:cap] if cap else batches

    def _iters_per_epoch(self) -> int:
        return len(self._batches(np.arange(len(self.train_idx))))

    def resume_state(self) -> dict[str, Any]:
        """What ``OUT.state`` holds: weights, optimiser, schedule, epoch, history and RNG states."""
        return {"model": self.model.state_dict(), "optimizer": self.optimizer.state_dict(),
                "scheduler": self.scheduler.state_dict(), "epoch": self.epoch, "history": self.history,
                "best_score": self.best_score, "best_epoch": self.best_epoch,
                "rng": {"numpy": self.rng.bit_generator.state, "torch": seg.torch_rng_state()},
                "split": {"train": self.train_idx, "val": self.val_idx},
                "config": asdict(self.config), "meta": self.meta, "n_frames": len(self.dataset)}

    def save_state(self) -> Path:
        p = state_path(self.out)
        seg.atomic_torch_save(self.resume_state(), p)
        return p

    def resume(self) -> bool:
        """Load ``<out>.state`` if it exists (same data, classes and split); True when resumed."""
        p = state_path(self.out)
        if not p.is_file():
            return False
        try:
            st = torch.load(p, map_location="cpu", weights_only=True)
        except Exception as e:  # noqa: BLE001 - any unreadable state is a bad state
            raise TrainingError(f"resume state {p} is unreadable: {e}") from e
        if st.get("n_frames") != len(self.dataset) or st["meta"]["class_ids"] != self.meta["class_ids"]:
            raise TrainingError(f"resume state {p} was made for other data ({st.get('n_frames')} frames, "
                                f"classes {st['meta']['class_ids'][-3:]}) than this run ({len(self.dataset)} "
                                f"frames, classes {self.meta['class_ids'][-3:]})")
        if st["split"]["val"] != self.val_idx:
            raise TrainingError(f"resume state {p} has another held-out split; delete it or use the same settings")
        try:
            self.model.load_state_dict(st["model"])
            self.optimizer.load_state_dict(st["optimizer"])
            self.scheduler.load_state_dict(st["scheduler"])
        except (RuntimeError, ValueError, KeyError) as e:
            raise TrainingError(f"resume state {p} does not fit this model ({self.meta['arch']}/"
                                f"{self.meta['backbone']}): {str(e).splitlines()[0]}") from e
        self.epoch, self.history = int(st["epoch"]), list(st["history"])
        self.best_score, self.best_epoch = float(st["best_score"]), int(st["best_epoch"])
        self.rng.bit_generator.state = st["rng"]["numpy"]
        seg.set_torch_rng_state(st["rng"]["torch"])
        self.log(f"resumed from {p} after epoch {self.epoch} (best held-out mIoU {self.best_score:.3f})")
        return True

    # -- steps
    def _target(self, lab: np.ndarray) -> np.ndarray:
        lab = np.asarray(lab, np.int64)
        return self.lut[np.minimum(lab, self.lut.size - 1)]

    def _frozen(self, x: torch.Tensor, rgb: np.ndarray, size: tuple[int, int],
                need_target: bool) -> tuple[dict[str, torch.Tensor] | None, torch.Tensor | None]:
        """The frozen backbone's output (heads only) and the base model's softmax at ``size`` (distillation).

        Heads only, the frozen backbone (eval BatchNorm, the base model's weights) is the teacher's too, so
        one pass serves both; with a :class:`TeacherCache`, another trainer's pass on the same crops does.
        """
        c = self.config
        key = None
        if self.cache is not None:
            h = hashlib.blake2b(rgb.tobytes(), digest_size=16)
            key = (self.cache_tag, f"{h.hexdigest()}/{rgb.shape}")
            hit = self.cache.get(key)
            if hit is not None and (hit[1] is not None or not need_target):
                return hit
        shared = None
        with torch.no_grad():
            if not c.train_backbone and (self.teacher is not None or self.cache is not None):
                shared = self.model.backbone(x)
            target = None
            if need_target and self.teacher is not None:
                target = F.softmax(self.teacher(x, out_size=size, backbone_out=shared)["out"].float(), 1)
        if key is not None:
            assert self.cache is not None
            self.cache.put(key, (shared, target))
        return shared, target

    def _distill_loss(self, logits: torch.Tensor, y: torch.Tensor, target: torch.Tensor | None) -> torch.Tensor:
        """Mean KL(base || adapted over the old classes) on the unlabelled pixels (0 when there are none)."""
        mask = (y == IGNORE_INDEX).unsqueeze(1).to(logits.dtype)
        if target is None or not mask.any():
            return logits.new_zeros(())
        n_old = target.shape[1]
        kl = F.kl_div(F.log_softmax(logits[:, :n_old].float(), 1), target, reduction="none").sum(1, keepdim=True)
        return (kl * mask).sum() / mask.sum().clamp_min(1.0)

    def _train_bn_mode(self) -> None:
        self.model.train()
        if not self.config.train_backbone:
            self.model.backbone.eval()
        if self.config.freeze_bn:
            for m in self.model.modules():
                if isinstance(m, nn.modules.batchnorm._BatchNorm):
                    m.eval()

    def train_epoch(self) -> float:
        c = self.config
        self._train_bn_mode()
        order = self.rng.permutation(np.asarray(self.train_idx))
        batches = self._batches(order)
        losses = []
        bar = None
        if self.progress:
            from tqdm import tqdm

            bar = tqdm(total=len(batches), desc=f"epoch {self.epoch + 1}/{c.epochs}", leave=False)
        for b in batches:
            crops = [augment(*self.dataset.frames[i], self.rng, c.crop, c.flip, c.brightness, c.hue) for i in b]
            hs = {x[0].shape[:2] for x in crops}
            if len(hs) > 1:      # frames of different sizes: crop all to the smallest
                h = min(s[0] for s in hs)
                w = min(s[1] for s in hs)
                crops = [(r[:h, :w], t[:h, :w]) for r, t in crops]
            rgb = np.stack([r for r, _ in crops])
            x = seg.preprocess(rgb, self.meta, self.device)
            target_np = np.stack([self._target(t) for _, t in crops])
            s = c.loss_stride
            if s > 1:   # the pixel nearest each cell centre of the coarse grid
                target_np = np.ascontiguousarray(target_np[:, s // 2::s, s // 2::s])
            y = torch.from_numpy(target_np).to(self.device)
            size = (int(y.shape[1]), int(y.shape[2]))
            need_target = self.teacher is not None and bool((y == IGNORE_INDEX).any())
            shared, teacher_p = self._frozen(x, rgb, size, need_target)
            out = self.model(x, out_size=size, backbone_out=shared)
            loss = F.cross_entropy(out["out"], y, ignore_index=IGNORE_INDEX)
            if "aux" in out and c.aux_weight > 0:
                loss = loss + c.aux_weight * F.cross_entropy(out["aux"], y, ignore_index=IGNORE_INDEX)
            if self.teacher is not None:
                kd = c.distill * self._distill_loss(out["out"], y, teacher_p)
                loss = kd if (y == IGNORE_INDEX).all() else loss + kd   # all ignored: the CE is NaN
            if not torch.isfinite(loss):
                if (y == IGNORE_INDEX).all():
                    continue   # a batch of crops with only ignored pixels
                raise TrainingError(f"loss became {loss.item()} in epoch {self.epoch + 1}; lower the lr")
            self.optimizer.zero_grad(set_to_none=True)
            loss.backward()
            self.optimizer.step()
            self.scheduler.step()
            losses.append(float(loss.item()))
            if bar is not None:
                bar.update(1)
                bar.set_postfix(loss=f"{losses[-1]:.3f}", lr=f"{self.scheduler.get_last_lr()[0]:.2e}")
        if bar is not None:
            bar.close()
        return float(np.mean(losses)) if losses else float("nan")

    @torch.no_grad()
    def evaluate(self, idx: Sequence[int], batch_size: int = 4) -> dict[str, float]:
        """Pseudo-label mIoU (standard confusion matrix, all ids supervised) and loss on frames ``idx``."""
        self.model.eval()
        ids = np.asarray(self.meta["class_ids"], np.int64)
        n_ids = int(max(ids.max(), max(self.dataset.label_ids() or [0]))) + 1
        ev = Evaluator(num_pred_ids=n_ids, supervised_ids=range(n_ids), num_gt_ids=n_ids)
        losses = []
        for s in range(0, len(idx), batch_size):
            chunk = [self.dataset.frames[i] for i in idx[s:s + batch_size]]
            shapes = {r.shape for r, _ in chunk}
            groups = [chunk] if len(shapes) == 1 else [[f] for f in chunk]
            for g in groups:
                x = seg.preprocess(np.stack([r for r, _ in g]), self.meta, self.device)
                logits = self.model(x)["out"]
                y = torch.from_numpy(np.stack([self._target(t) for _, t in g])).to(self.device)
                if (y != IGNORE_INDEX).any():
                    losses.append(float(F.cross_entropy(logits, y, ignore_index=IGNORE_INDEX).item()))
                pred = ids[logits.argmax(1).cpu().numpy()]
                for (_, t), p in zip(g, pred):
                    ev.update(np.asarray(t, np.int64), p)
        res = ev.result(novel_class_ids=self.novel_ids)
        return {"miou": mean_iou(res["per_class_iou"], empty=0.0),
                "novel_iou": res["out_iou"] if res["out_iou"] is not None else float("nan"),
                "loss": float(np.mean(losses)) if losses else float("nan")}

    def _save_best(self) -> None:
        meta = dict(self.meta)
        meta["train"] = {"base": self.base_source, "novel_ids": self.novel_ids, "epoch": self.epoch,
                         "heldout_miou": self.best_score, "config": asdict(self.config),
                         "frames": len(self.dataset), "heldout_frames": len(self.val_idx),
                         "base_train": self.base_meta.get("train"),
                         "report": {k: v for k, v in self.dataset.report.items() if k != "unmatched_labels"}}
        model = self.model
        if self.device.type != "cpu":
            model = copy.deepcopy(self.model).cpu()
        seg.save_checkpoint(self.out, model, meta)

    def fit(self, max_epochs: int | None = None) -> TrainResult:
        """Train up to ``config.epochs`` (at most ``max_epochs`` more in this call: an interruption
        point for tests / time budgets; :meth:`resume` continues from the state file)."""
        c = self.config
        t0 = time.perf_counter()
        stop = c.epochs if max_epochs is None else min(c.epochs, self.epoch + int(max_epochs))
        self.log(f"training on {len(self.train_idx)} frames, holding out {len(self.val_idx)}; "
                 f"novel ids {self.novel_ids}; {self.iters_per_epoch} iterations x {c.epochs} epochs")
        while self.epoch < stop:
            loss = self.train_epoch()
            self.epoch += 1
            val = self.evaluate(self.val_idx) if self.val_idx else {"miou": float("nan"), "loss": float("nan"),
                                                                    "novel_iou": float("nan")}
            score = val["miou"] if self.val_idx else float(self.epoch)   # no held-out frames: keep the last
            rec = {"epoch": self.epoch, "train_loss": loss, "val_loss": val["loss"], "val_miou": val["miou"],
                   "val_novel_iou": val["novel_iou"], "lr": float(self.scheduler.get_last_lr()[0])}
            self.history.append(rec)
            improved = score > self.best_score
            if improved:
                self.best_score, self.best_epoch = score, self.epoch
                self._save_best()
            self.save_state()
            self.log(f"epoch {self.epoch}/{c.epochs}: train loss {loss:.4f}, held-out loss {val['loss']:.4f}, "
                     f"held-out pseudo-label mIoU {val['miou']:.3f}" + (" (best, saved)" if improved else ""))
        if not self.out.is_file():
            self._save_best()
        return TrainResult(self.out, self.best_epoch, self.best_score, self.history, self.meta,
                           {"train": self.train_idx, "val": self.val_idx}, time.perf_counter() - t0)


def train(dataset: PseudoLabelDataset | Sequence[tuple[np.ndarray, np.ndarray]] | str | os.PathLike,
          base: str | os.PathLike | tuple[seg.SegmentationModel, Mapping[str, Any]], out: str | os.PathLike,
          config: TrainConfig | None = None, resume: bool = False, progress: bool = True,
          classes: Mapping[int, Any] | None = None, log: Callable[[str], None] | None = print,
          cache: TeacherCache | None = None) -> TrainResult:
    """Fine-tune ``base`` on pseudo-labels (a bag path, a dataset or a list of ``(rgb, label)``).

    ``cache``: see :class:`Trainer`."""
    if isinstance(dataset, (str, os.PathLike)):
        ds = load_pseudolabel_bag(dataset)
    elif isinstance(dataset, PseudoLabelDataset):
        ds = dataset
    else:
        ds = PseudoLabelDataset([(np.asarray(r), np.asarray(t)) for r, t in dataset],
                                parse_classes({str(k): v for k, v in (classes or {}).items()}))
    trainer = Trainer(base, ds, out, config, progress=progress, log=log, cache=cache)
    if resume:
        trainer.resume()
    return trainer.fit()

