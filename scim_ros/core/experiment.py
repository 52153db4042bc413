"""Shared steps of the demo and the benchmark: run a model over a scene, evaluate, draw pictures.

Why here: ``scim demo`` (through the ROS graph) and ``scim benchmark`` (offline, many methods)
evaluate and picture results the same way; one implementation keeps their numbers comparable.
"""

from __future__ import annotations

import os
import tempfile
from collections.abc import Callable, Iterable, Iterator, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from scim_ros.core import classes
from scim_ros.core.evaluation import Evaluator
from scim_ros.core.scene import Frame, Scene


def scene_frames(scene: str | os.PathLike | Scene, every: int = 1) -> Iterator[Frame]:
    """Frames of a scene folder (every ``every``-th)."""
    sc = scene if isinstance(scene, Scene) else Scene.open(scene)
    for i, fr in enumerate(sc.frames()):
        if i % every == 0:
            yield fr


def evaluate_predictions(pairs: Iterable[tuple[np.ndarray, np.ndarray]], supervised: bool = True,
                         novel_ids: Sequence[int] = classes.NOVEL_CLASS_IDS) -> dict[str, Any]:
    """Paper metrics over ``(gt, pred)`` pairs; ``supervised=False`` for clusterings (ids 1.. = clusters)."""
    ev = Evaluator(num_pred_ids=200, supervised_ids=range(1, classes.NUM_CLASSES + 1) if supervised else ())
    for gt, pred in pairs:
        ev.update(gt, np.minimum(pred, 199))
    if ev.frames == 0:
        raise ValueError("no frames with ground truth to evaluate")
    return ev.result(novel_class_ids=novel_ids)


def predict_scene(segmenter: Any, scene: str | os.PathLike, every: int = 1, batch_size: int = 4
                  ) -> Iterator[tuple[Frame, np.ndarray, np.ndarray]]:
    """``(frame, labels, uncertainty)`` of a model over a scene, batched."""
    batch: list[Frame] = []

    def flush() -> Iterator[tuple[Frame, np.ndarray, np.ndarray]]:
        res = segmenter.predict(np.stack([f.color for f in batch]), batch_size=batch_size, return_logits=False)
        for k, f in enumerate(batch):
            yield f, res.labels[k], res.uncertainty[k]

    for fr in scene_frames(scene, every):
        batch.append(fr)
        if len(batch) == batch_size:
            yield from flush()
            batch = []
    if batch:
        yield from flush()


def evaluate_model(segmenter: Any, scene: str | os.PathLike, every: int = 1,
                   novel_ids: Sequence[int] = classes.NOVEL_CLASS_IDS) -> dict[str, Any]:
    """mIoU / out IoU / V-measure of a segmentation model on a labelled scene."""
    def pairs() -> Iterator[tuple[np.ndarray, np.ndarray]]:
        for fr, lab, _ in predict_scene(segmenter, scene, every):
            if fr.labels is None:
                raise ValueError(f"scene {scene} has no ground-truth labels to evaluate against")
            yield fr.labels, lab
    return evaluate_predictions(pairs(), supervised=True, novel_ids=novel_ids)


def colorize(labels: np.ndarray) -> np.ndarray:
    """Label ids to RGB with the fixed palette (0 black)."""
    return classes.palette()[np.clip(labels, 0, 255)]


def heat(values: np.ndarray, lo: float | None = None, hi: float | None = None) -> np.ndarray:
    """Scalar map to RGB (matplotlib's magma); NaN black."""
    import matplotlib

    v = np.asarray(values, dtype=np.float64)
    ok = np.isfinite(v)
    lo = float(np.nanpercentile(v[ok], 2)) if lo is None and ok.any() else (lo or 0.0)
    hi = float(np.nanpercentile(v[ok], 98)) if hi is None and ok.any() else (hi or 1.0)
    t = np.clip((np.where(ok, v, lo) - lo) / max(hi - lo, 1e-9), 0, 1)
    rgb = (matplotlib.colormaps["magma"](t)[..., :3] * 255).astype(np.uint8)
    rgb[~ok] = 0
    return rgb


def save_png(path: str | os.PathLike, rgb: np.ndarray) -> Path:
    """Write an RGB image atomically."""
    from PIL import Image

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(suffix=".png", dir=path.parent)
    os.close(fd)
    try:
        Image.fromarray(np.ascontiguousarray(rgb)).save(tmp, format="PNG")
        os.replace(tmp, path)
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)
    return path


def side_by_side(rows: Sequence[Sequence[np.ndarray]], titles: Sequence[str] | None = None) -> np.ndarray:
    """Tile images (all the same size) into a grid; optional column titles drawn on a header strip."""
    tiles = [np.concatenate([np.asarray(t)[..., :3] for t in row], axis=1) for row in rows]
    grid = np.concatenate(tiles, axis=0)
    if titles:
        from PIL import Image, ImageDraw

        w = rows[0][0].shape[1]
        head = Image.new("RGB", (grid.shape[1], 16), (255, 255, 255))
        draw = ImageDraw.Draw(head)
        for k, t in enumerate(titles):
            draw.text((k * w + 3, 2), t, fill=(0, 0, 0))
        grid = np.concatenate([np.asarray(head), grid], axis=0)
    return grid


def comparison_picture(path: str | os.PathLike, scene: str | os.PathLike,
                       models: dict[str, Any], n_frames: int = 3,
                       progress: Callable[[str], None] | None = None) -> Path:
    """RGB / ground truth / each model's prediction / the first model's uncertainty, a few frames."""
    sc = Scene.open(scene)
    picks = set(np.linspace(0, len(sc) - 1, n_frames).round().astype(int).tolist())
    rows = []
    for i, fr in enumerate(sc.frames()):
        if i not in picks:
            continue
        row = [fr.color, colorize(fr.labels if fr.labels is not None else np.zeros(fr.depth.shape, np.uint16))]
        unc_img = None
        for seg in models.values():
            res = seg.predict(fr.color[None], return_logits=False)
            row.append(colorize(res.labels[0]))
            if unc_img is None:
                unc_img = heat(res.uncertainty[0])
        row.append(unc_img)
        rows.append(row)
    titles = ["rgb", "ground truth", *models, f"uncertainty ({next(iter(models))})"]
    return save_png(path, side_by_side(rows, titles))


def pct(v: float | None) -> str:
    """A fraction as a percentage for tables ('-' for missing)."""
    return "-" if v is None or v != v else f"{100 * v:.0f}"
