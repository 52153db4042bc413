"""Shared steps of the demo and the benchmark: run a model over a scene, evaluate, draw pictures.

Why here: ``scim demo`` (through the ROS graph) and ``scim benchmark`` (offline, many methods)
evaluate and picture results the same way; one implementation keeps their numbers comparable.
"""

from __future__ import annotations

import os
from collections.abc import Callable, Iterable, Iterator, Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from scim_ros.data import classes
from scim_ros.data.atomic import atomic_save_figure, atomic_save_png
from scim_ros.data.scene import Frame, Scene
from scim_ros.evaluation.metrics import Evaluator


def scene_frames(scene: str | os.PathLike | Scene, every: int = 1) -> Iterator[Frame]:
    """Frames of a scene folder (every ``every``-th)."""
    sc = scene if isinstance(scene, Scene) else Scene.open(scene)
    for i, fr in enumerate(sc.frames()):
        if i % every == 0:
            yield fr


def evaluate_predictions(pairs: Iterable[tuple[np.ndarray, np.ndarray]], supervised: bool = True,
                         novel_ids: Sequence[int] = classes.NOVEL_CLASS_IDS, num_pred_ids: int = 200
                         ) -> dict[str, Any]:
    """Paper metrics over ``(gt, pred)`` pairs; ``supervised=False`` for clusterings (ids 1.. = clusters).

    Prediction ids >= ``num_pred_ids`` are folded into the last id (raise it for clusterings with
    many clusters, see :func:`cluster_ids`).
    """
    ev = Evaluator(num_pred_ids=num_pred_ids,
                   supervised_ids=range(1, classes.NUM_CLASSES + 1) if supervised else ())
    for gt, pred in pairs:
        ev.update(gt, np.minimum(pred, num_pred_ids - 1))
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


def predict_labels(segmenter: Any, rgb: np.ndarray, batch_size: int = 4) -> np.ndarray:
    """Label ids ``N x H x W`` (uint16) of a segmenter on uint8 RGB ``N x H x W x 3`` (or one ``H x W x 3``).

    Why not ``predict``: evaluation needs the argmax only; the uncertainty (SML boundary suppression)
    costs more than the network itself on a CPU, so a :class:`~scim_ros.perception.segmentation.Segmenter`
    runs :meth:`~scim_ros.perception.segmentation.Segmenter.predict_labels`. Duck-typed segmenters without
    it fall back to ``predict``.
    """
    rgb = np.asarray(rgb)
    if rgb.ndim == 3:
        rgb = rgb[None]
    if rgb.ndim != 4 or rgb.shape[-1] != 3 or rgb.dtype != np.uint8:
        raise ValueError(f"rgb must be uint8 N x H x W x 3, got {rgb.dtype} {rgb.shape}")
    if len(rgb) == 0:
        return np.zeros((0,) + rgb.shape[1:3], np.uint16)
    if not hasattr(segmenter, "predict_labels"):
        return np.asarray(segmenter.predict(rgb, batch_size=batch_size, return_logits=False).labels, np.uint16)
    return segmenter.predict_labels(rgb, batch_size=batch_size)


def evaluate_arrays(segmenter: Any, colors: Sequence[np.ndarray], gts: Sequence[np.ndarray],
                    novel_ids: Sequence[int] = classes.NOVEL_CLASS_IDS, batch_size: int = 4) -> dict[str, Any]:
    """mIoU / out IoU / V-measure of a segmentation model on frames already in memory."""
    if len(colors) != len(gts):
        raise ValueError(f"evaluate_arrays: {len(colors)} colour frames but {len(gts)} ground-truth frames")

    def pairs() -> Iterator[tuple[np.ndarray, np.ndarray]]:
        for s in range(0, len(colors), batch_size):
            lab = predict_labels(segmenter, np.stack(colors[s:s + batch_size]), batch_size)
            for k in range(len(lab)):
                yield gts[s + k], lab[k]
    return evaluate_predictions(pairs(), supervised=True, novel_ids=novel_ids)


def evaluate_model(segmenter: Any, scene: str | os.PathLike | Scene, every: int = 1,
                   novel_ids: Sequence[int] = classes.NOVEL_CLASS_IDS) -> dict[str, Any]:
    """mIoU / out IoU / V-measure of a segmentation model on a labelled scene."""
    def pairs() -> Iterator[tuple[np.ndarray, np.ndarray]]:
        batch: list[Frame] = []

        def flush() -> Iterator[tuple[np.ndarray, np.ndarray]]:
            lab = predict_labels(segmenter, np.stack([f.color for f in batch]))
            for f, p in zip(batch, lab):
                yield f.labels, p

        for fr in scene_frames(scene, every):
            if fr.labels is None:
                raise ValueError(f"scene {scene} has no ground-truth labels to evaluate against")
            batch.append(fr)
            if len(batch) == 4:
                yield from flush()
                batch = []
        if batch:
            yield from flush()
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
    return atomic_save_png(path, rgb)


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
            if unc_img is None:   # the uncertainty is costly: only the first model's is shown
                res = seg.predict(fr.color[None], return_logits=False)
                row.append(colorize(res.labels[0]))
                unc_img = heat(res.uncertainty[0])
            else:
                row.append(colorize(predict_labels(seg, fr.color[None])[0]))
        row.append(unc_img)
        rows.append(row)
    titles = ["rgb", "ground truth", *models, f"uncertainty ({next(iter(models))})"]
    return save_png(path, side_by_side(rows, titles))


def pct(v: float | None) -> str:
    """A fraction as a percentage for tables ('-' for missing)."""
    return "-" if v is None or v != v else f"{100 * v:.0f}"


# ------------------------------------------------------------------------------------------------
# shared by demo and benchmark: evaluation of in-memory records, tables, plots
# ------------------------------------------------------------------------------------------------


def cluster_ids(clusters: np.ndarray, max_id: int = 199) -> np.ndarray:
    """Cluster ids (-1 noise, 0..K-1) as prediction ids for the unsupervised evaluation: c -> c + 1, noise 0.

    Clusters beyond ``max_id - 1`` are folded into ``max_id`` (by default the evaluator has 200
    prediction ids; :func:`evaluate_clusters` sizes it to the clustering instead).
    """
    c = np.asarray(clusters).astype(np.int64)
    if max_id < 1 or max_id > np.iinfo(np.uint16).max:
        raise ValueError(f"cluster_ids: max_id must be in 1..65535, got {max_id}")
    return np.clip(c + 1, 0, max_id).astype(np.uint16)


def evaluate_clusters(gts: Sequence[np.ndarray], clusters: Sequence[np.ndarray],
                      novel_ids: Sequence[int] = classes.NOVEL_CLASS_IDS) -> dict[str, Any]:
    """Unsupervised evaluation (plain Hungarian) of dense clusterings (-1 = noise / no prediction).

    The evaluator gets one prediction id per cluster, however many there are (MCL can make hundreds).
    """
    if len(gts) != len(clusters):
        raise ValueError(f"evaluate_clusters: {len(gts)} ground-truth frames but {len(clusters)} cluster frames")
    top = max((int(np.max(c)) for c in clusters if np.size(c)), default=-1)
    n_ids = max(200, top + 2)
    return evaluate_predictions(((g, cluster_ids(c, n_ids - 1)) for g, c in zip(gts, clusters)),
                                supervised=False, novel_ids=novel_ids, num_pred_ids=n_ids)


def records_to_eval_pairs(records: Sequence[Any], gts: Sequence[np.ndarray],
                          source: str | Sequence[np.ndarray] = "pred") -> Iterator[tuple[np.ndarray, np.ndarray]]:
    """``(ground truth, prediction)`` per frame of ``core.samples.FrameRecord`` s.

    ``source``: ``"pred"`` (the single-frame network prediction), ``"render"`` (the map rendered into the
    pose), or one array per record (pseudo-labels; cluster images must go through :func:`cluster_ids`).
    Why: the benchmark builds the map once per scene and evaluates every stage on the same frames.
    """
    if len(records) != len(gts):
        raise ValueError(f"records_to_eval_pairs: {len(records)} records but {len(gts)} ground-truth frames")
    if isinstance(source, str):
        if source not in ("pred", "render"):
            raise ValueError(f"records_to_eval_pairs: source must be 'pred', 'render' or arrays, got {source!r}")
        arrays = None
    else:
        arrays = list(source)
        if len(arrays) != len(records):
            raise ValueError(f"records_to_eval_pairs: {len(records)} records but {len(arrays)} prediction frames")
    for k, (rec, gt) in enumerate(zip(records, gts)):
        if gt is None:
            raise ValueError(f"records_to_eval_pairs: frame {k} has no ground truth")
        if arrays is not None:
            pred = arrays[k]
        elif source == "pred":
            if rec.pred_labels is None:
                raise ValueError(f"records_to_eval_pairs: record {k} has no single-frame prediction")
            pred = rec.pred_labels
        else:
            pred = rec.rendering.labels
        yield np.asarray(gt), np.asarray(pred)


def summary_of(res: Mapping[str, Any] | None) -> dict[str, Any] | None:
    """The headline numbers of an :meth:`Evaluator.result` (JSON-safe)."""
    if res is None:
        return None
    return {"miou": res.get("miou"), "out_iou": res.get("out_iou"), "v_measure": res.get("v_measure")}


def mean_of(values: Iterable[float | None]) -> float | None:
    """Mean over the values that exist (None / NaN skipped); None when none does."""
    vals = [float(v) for v in values if v is not None and v == v]
    return float(np.mean(vals)) if vals else None


def markdown_table(header: Sequence[str], rows: Sequence[Sequence[Any]], align: str | None = None) -> str:
    """A GitHub markdown table; ``align`` one of ``l``/``r``/``c`` per column (default: first left, rest right).

    Cells are converted with ``str`` (None -> '-'); ``|`` inside cells is escaped.
    """
    n = len(header)
    if n == 0:
        raise ValueError("markdown_table: no columns")
    align = align or ("l" + "r" * (n - 1))
    if len(align) != n or set(align) - set("lrc"):
        raise ValueError(f"markdown_table: align {align!r} must have one of l/r/c per column ({n})")
    for i, r in enumerate(rows):
        if len(r) != n:
            raise ValueError(f"markdown_table: row {i} has {len(r)} cells, the header {n}")
    sep = {"l": ":---", "r": "---:", "c": ":---:"}

    def cell(v: Any) -> str:
        return "-" if v is None else str(v).replace("|", "\\|").replace("\n", " ")

    lines = ["| " + " | ".join(cell(h) for h in header) + " |", "|" + "|".join(sep[a] for a in align) + "|"]
    lines += ["| " + " | ".join(cell(v) for v in r) + " |" for r in rows]
    return "\n".join(lines)


TRAJECTORIES = ("training", "new")


def adaptation_rows(results: Mapping[str, Mapping[str, Mapping[str, Any] | None]],
                    trajectories: Sequence[str] = TRAJECTORIES) -> list[list[str]]:
    """Rows ``[method, out IoU, mIoU] * trajectories`` (percent) of ``{method: {trajectory: result}}``."""
    rows = []
    for method, per in results.items():
        row = [method]
        for t in trajectories:
            r = per.get(t) if per else None
            row += [pct(r.get("out_iou")) if r else "-", pct(r.get("miou")) if r else "-"]
        rows.append(row)
    return rows


def adaptation_table(sections: Mapping[str, Mapping[str, Mapping[str, Mapping[str, Any] | None]]],
                     trajectories: Sequence[str] = TRAJECTORIES) -> str:
    """The paper's Table 1: ``{section (outlier / scene): {method: {trajectory: result}}}`` -> markdown.

    Columns: outlier/scene, method, then out IoU and mIoU per trajectory (percent).
    """
    header = ["scene", "method"]
    for t in trajectories:
        header += [f"out IoU ({t})", f"mIoU ({t})"]
    rows = []
    for section, results in sections.items():
        for k, r in enumerate(adaptation_rows(results, trajectories)):
            rows.append([section if k == 0 else "", *r])
    return markdown_table(header, rows, "ll" + "r" * (len(header) - 2))


def average_results(per_scene: Sequence[Mapping[str, Mapping[str, Mapping[str, Any] | None]]],
                    trajectories: Sequence[str] = TRAJECTORIES) -> dict[str, dict[str, dict[str, float | None]]]:
    """Mean out IoU / mIoU / V per method and trajectory over scenes (methods in first-seen order)."""
    methods: list[str] = []
    for sc in per_scene:
        methods += [m for m in sc if m not in methods]
    out: dict[str, dict[str, dict[str, float | None]]] = {}
    for m in methods:
        out[m] = {}
        for t in trajectories:
            rs = [sc[m][t] for sc in per_scene if m in sc and sc[m] and sc[m].get(t)]
            out[m][t] = {k: mean_of(r.get(k) for r in rs) for k in ("out_iou", "miou", "v_measure")}
    return out


def ablation_table(rows: Mapping[str, Mapping[str, Any]], class_ids: Sequence[int],
                   novel_ids: Sequence[int] = (), info_columns: Sequence[str] = ()) -> str:
    """The paper's Tables 2/3: one row per variant with info columns, per-class IoU, mIoU and V-measure.

    ``rows``: ``{variant: {"result": Evaluator.result (str or int class keys), "info": {column: text}}}``;
    ``class_ids`` the per-class columns (novel ones marked ``*``).
    """
    novel = {int(i) for i in novel_ids}
    header = ["variant", *info_columns] + [classes.class_name(int(c)) + ("*" if int(c) in novel else "")
                                           for c in class_ids] + ["mIoU", "V"]
    body = []
    for name, row in rows.items():
        res = row.get("result") or {}
        pc = {int(k): v for k, v in (res.get("per_class_iou") or {}).items()}
        info = row.get("info") or {}
        body.append([name, *[info.get(c, "-") for c in info_columns], *[pct(pc.get(int(c))) for c in class_ids],
                     pct(res.get("miou")), pct(res.get("v_measure"))])
    return markdown_table(header, body, "l" + "c" * len(info_columns) + "r" * (len(class_ids) + 2))


def plot_objective_vs_truth(calls: Sequence[int], objective: Sequence[float], truth: Sequence[float],
                            path: str | os.PathLike, title: str = "") -> Path:
    """The paper's optimisation figure: objective and true clustering mIoU over calls, and one against the other."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig, (a, b) = plt.subplots(1, 2, figsize=(10, 3.4), gridspec_kw={"width_ratios": [1.7, 1]})
    a.plot(calls, objective, ".-", label="objective (confident map labels)")
    a.plot(calls, truth, ".-", label="true clustering mIoU")
    a.set_xlabel("optimisation call")
    a.set_ylabel("mIoU")
    a.legend(loc="lower right", fontsize=8)
    b.scatter(objective, truth, s=10)
    b.set_xlabel("objective")
    b.set_ylabel("true mIoU")
    if title:
        fig.suptitle(title, fontsize=9)
    fig.tight_layout()
    return atomic_save_figure(fig, path, dpi=110)


def oracle_predict_fn(novel_id: int = 25, F: int = 32, seed: int = 0, confuse: int = 1) -> Callable[[Any], Any]:
    """Ground-truth-derived "network" for tests and benchmarks of the discovery logic.

    Known classes are predicted right and confidently; the novel object (``novel_id``) is predicted
    as ``confuse`` (wall) with high uncertainty. Features: a class embedding of what is *seen* + noise
    (a network's features differ on an unknown object even when its label is wrong). Plugs into
    ``discovery.build_records(..., predict_fn=...)``.
    """
    from types import SimpleNamespace

    emb = np.random.default_rng(seed).normal(size=(41, F)).astype(np.float32)

    def fn(frames: Sequence[Frame]) -> SimpleNamespace:
        labs, uncs, feats, ents = [], [], [], []
        for f in frames:
            gt = np.asarray(f.labels).astype(np.uint16)
            H, W = gt.shape
            novel = gt == novel_id
            pred = gt.copy()
            pred[novel] = confuse
            r = np.random.default_rng([seed, int(f.index)])
            unc = np.where(novel, 3.0, -3.0).astype(np.float32) + r.normal(0, 0.5, gt.shape).astype(np.float32)
            unc[gt == 0] = 2.0
            g8 = gt[4::8, 4::8][:-(-H // 8), :-(-W // 8)]
            feats.append((emb[g8] + 0.3 * r.normal(size=g8.shape + (F,))).transpose(2, 0, 1).astype(np.float32))
            labs.append(pred)
            uncs.append(unc)
            ents.append(np.where(novel, 1.5, 0.1).astype(np.float32))
        return SimpleNamespace(labels=np.stack(labs), uncertainty=np.stack(uncs), features=np.stack(feats),
                               entropy=np.stack(ents))

    return fn
