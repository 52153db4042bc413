"""Prediction sources evaluated against ground truth with the paper's protocol, on the same frames.

Ground truth is a scene folder / ``.sens`` (labels of the scene) or a bag with ``/scim/gt/labels``.
Sources: a segmentation checkpoint run on the colour frames of the ground truth, a folder of PNG
label images (by header stamp or frame index), or a bag topic of label images matched by header
stamp (``32SC1`` images are clusterings, -1 = noise, evaluated unsupervised). Frames without a
prediction are counted and reported, never guessed. Used by ``scim evaluate``.
"""

from __future__ import annotations

import json
import os
import re
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from PIL import Image

from scim_ros.data import bag as bagio
from scim_ros.data import conversions as cv
from scim_ros.data.classes import NOVEL_CLASS_IDS
from scim_ros.data.scene import Scene
from scim_ros.errors import EvaluateError
from scim_ros.evaluation.metrics import Evaluator, result_to_json

GT_TOPIC = "/scim/gt/labels"
COLOR_TOPIC = "/camera/color/image_raw"


@dataclass
class GTFrame:
    """One ground-truth frame: its index and stamp (to find its prediction), labels, colour (for a model)."""

    index: int
    stamp_ns: int
    labels: np.ndarray
    color: np.ndarray | None


@dataclass
class Source:
    """A prediction source to evaluate; ``missing`` collects the stamps of GT frames it has no prediction for."""

    name: str
    kind: str          # "model" | "pred" | "pred-bag"
    path: str
    topic: str | None = None
    unsupervised: bool = False
    missing: list[int] = field(default_factory=list)


def iter_gt(path: str | os.PathLike, every: int = 1, need_color: bool = False,
            max_frames: int | None = None, label_map: str | os.PathLike | None = None) -> Iterator[GTFrame]:
    """Ground-truth frames of a scene folder / .sens file or a bag (``/scim/gt/labels``); ``label_map``:
    the ScanNet tsv of a scene folder (see ``Scene.open``)."""
    p = Path(path)
    if (p / "metadata.yaml").is_file() or p.with_name(p.name + ".partial").exists():
        yield from _iter_gt_bag(p, every, need_color, max_frames)
        return
    try:
        scene = Scene.open(p, label_map=label_map)
    except (FileNotFoundError, ValueError) as e:
        raise EvaluateError(f"ground truth {p}: {e}") from e
    n = 0
    for k, fr in enumerate(scene.frames()):
        if k % every:
            continue
        if fr.labels is None:
            raise EvaluateError(f"scene {p} has no labels (frame {fr.index}); evaluation needs ground truth")
        yield GTFrame(fr.index, int(fr.stamp_ns), np.asarray(fr.labels), fr.color)
        n += 1
        if max_frames is not None and n >= max_frames:
            return


def _iter_gt_bag(p: Path, every: int, need_color: bool, max_frames: int | None) -> Iterator[GTFrame]:
    info = bagio.bag_info(p)
    if info.topics.get(GT_TOPIC, ("", 0))[1] == 0:
        raise EvaluateError(f"bag {p} has no ground truth on {GT_TOPIC} (topics: {sorted(info.topics)})")
    labels: list[tuple[int, np.ndarray]] = []
    for k, (_t, _ty, _s, msg) in enumerate(bagio.read_messages(p, [GT_TOPIC])):
        if k % every:
            continue
        labels.append((cv.stamp_to_ns(msg.header.stamp), cv.image_to_numpy(msg, expect=("mono16", "16UC1"))))
        if max_frames is not None and len(labels) >= max_frames:
            break
    colours: dict[int, np.ndarray] = {}
    if need_color:
        if info.topics.get(COLOR_TOPIC, ("", 0))[1] == 0:
            raise EvaluateError(f"bag {p} has no colour frames on {COLOR_TOPIC} to run a model on")
        want = {s for s, _ in labels}
        for _t, _ty, _s, raw in bagio.read_raw(p, [COLOR_TOPIC]):
            s = bagio.header_stamp_ns(raw)
            if s in want:
                msg = bagio.typestore().deserialize_cdr(raw, "sensor_msgs/msg/Image")
                colours[s] = cv.image_to_numpy(msg, expect=("rgb8",))
    for i, (s, lab) in enumerate(labels):
        if need_color and s not in colours:
            raise EvaluateError(f"bag {p}: ground truth at stamp {s} has no colour frame with the same stamp")
        yield GTFrame(i, s, lab, colours.get(s))


def _read_png(path: Path) -> np.ndarray:
    try:
        with Image.open(path) as im:
            a = np.asarray(im)
    except (OSError, SyntaxError, ValueError) as e:  # PIL: unidentified, truncated or broken PNG data
        raise EvaluateError(f"prediction {path} is not a readable PNG image: {e}") from None
    if a.ndim != 2:
        raise EvaluateError(f"prediction {path} is not a single-channel label image (shape {a.shape})")
    return a.astype(np.int64)


class PngPredictions:
    """PNG predictions by stamp or index in a folder."""

    def __init__(self, folder: str | os.PathLike) -> None:
        self.folder = Path(folder)
        if not self.folder.is_dir():
            raise EvaluateError(f"prediction folder {self.folder} does not exist")
        self.files: dict[int, Path] = {}
        for f in self.folder.glob("*.png"):
            m = re.fullmatch(r"(?:frame[-_])?(\d+)(?:\.labels?)?", f.stem)
            if m:
                self.files[int(m.group(1))] = f
        if not self.files:
            raise EvaluateError(f"prediction folder {self.folder} has no <stamp|index>.png files")

    def get(self, fr: GTFrame) -> np.ndarray | None:
        f = self.files.get(fr.stamp_ns) or self.files.get(fr.index)
        return None if f is None else _read_png(f)


class BagPredictions:
    """Label images of one bag topic keyed by header stamp (clusterings: -1 -> 0, c -> c + 1)."""

    def __init__(self, bag: str, topic: str) -> None:
        p = Path(bag)
        info = bagio.bag_info(p)
        if info.topics.get(topic, ("", 0))[1] == 0:
            raise EvaluateError(f"bag {p} has no messages on {topic} (topics: {sorted(info.topics)})")
        self.by_stamp: dict[int, np.ndarray] = {}
        self.clustering = False
        for _t, _ty, _s, msg in bagio.read_messages(p, [topic]):
            a = cv.image_to_numpy(msg, expect=("mono16", "16UC1", "32SC1", "mono8", "8UC1"))
            if msg.encoding == "32SC1":
                self.clustering = True
                a = np.where(a < 0, 0, a.astype(np.int64) + 1)
            self.by_stamp[cv.stamp_to_ns(msg.header.stamp)] = a.astype(np.int64)

    def get(self, fr: GTFrame) -> np.ndarray | None:
        return self.by_stamp.get(fr.stamp_ns)


def evaluate_sources(gt: str, sources: list[Source], every: int = 1, max_frames: int | None = None,
                     novel: list[int] | None = None, device: str = "cpu", batch_size: int = 4,
                     num_pred_ids: int = 200, ignore_gt: tuple[int, ...] = (0,),
                     label_map: str | os.PathLike | None = None) -> dict[str, dict[str, Any]]:
    """Evaluate every source on the same GT frames; returns ``{name: result}`` (JSON-safe)."""
    readers: dict[str, Any] = {}
    evaluators: dict[str, Any] = {}
    for s in sources:
        if s.kind == "model":
            from scim_ros.perception.segmentation import load_checkpoint

            readers[s.name] = load_checkpoint(s.path, device=device)
        elif s.kind == "pred":
            readers[s.name] = PngPredictions(s.path)
        else:
            readers[s.name] = BagPredictions(s.path, s.topic or "/scim/pseudolabels")
            s.unsupervised = s.unsupervised or readers[s.name].clustering
    for s in sources:
        evaluators[s.name] = Evaluator(num_pred_ids=num_pred_ids, supervised_ids=() if s.unsupervised else range(1, 41),
                                       ignore_gt=ignore_gt)
    need_color = any(s.kind == "model" for s in sources)
    pending: list[GTFrame] = []
    n_frames = 0

    def flush() -> None:
        for s in sources:
            r = readers[s.name]
            if s.kind == "model":
                preds = list(r.predict(np.stack([f.color for f in pending]), batch_size=batch_size,
                                       return_logits=False).labels)
            else:
                preds = [r.get(f) for f in pending]
            for f, p in zip(pending, preds):
                if p is None:
                    s.missing.append(f.stamp_ns)
                    continue
                if p.shape != f.labels.shape:
                    raise EvaluateError(f"{s.name}: prediction of frame {f.index} (stamp {f.stamp_ns}) is "
                                        f"{p.shape}, ground truth {f.labels.shape}")
                evaluators[s.name].update(f.labels, p)
        pending.clear()

    for fr in iter_gt(gt, every, need_color, max_frames, label_map):
        if need_color and fr.color is not None and fr.color.shape[:2] != fr.labels.shape:
            raise EvaluateError(f"frame {fr.index}: colour {fr.color.shape[:2]} and labels {fr.labels.shape} differ")
        pending.append(fr)
        n_frames += 1
        if len(pending) >= batch_size:
            flush()
    if pending:
        flush()
    if n_frames == 0:
        raise EvaluateError(f"ground truth {gt} has no frames")
    if novel is None:
        novel = novel_from_meta(gt)
    out = {}
    for s in sources:
        res = result_to_json(evaluators[s.name].result(novel_class_ids=novel))
        res.update(source=s.kind, path=s.path, topic=s.topic, unsupervised=s.unsupervised,
                   frames_without_prediction=len(s.missing), gt_frames=n_frames)
        if s.missing and not res["frames"]:
            raise EvaluateError(f"{s.name}: none of the {n_frames} ground-truth frames has a prediction")
        out[s.name] = res
    return out


def novel_from_meta(gt: str) -> list[int]:
    """The novel classes a scene's ``scene_meta.json`` says are present, else every outlier class."""
    p = Path(gt)
    meta = p / "scene_meta.json" if p.is_dir() else p.with_name("scene_meta.json")
    if meta.is_file():
        try:
            m = json.loads(meta.read_text())
            if m.get("novel_present"):
                return [int(c) for c in m["novel_present"]]
        except (json.JSONDecodeError, ValueError, TypeError):
            pass
    return list(NOVEL_CLASS_IDS)
