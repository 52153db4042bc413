"""Evaluation as in the paper: contingency matrix, locked Hungarian matching, mIoU, out IoU, V-measure.

Why a *locked* matching: part of the predicted ids are trained with supervision (NYU40 ids
1..40) and part are discovered without it (novel ids 41.., or raw cluster ids). A supervised
column may only be matched to its own ground-truth class (or be left unmatched when a novel
column is the better match for that class); novel columns are matched freely. The matrix is
padded with zeros to a square so that every column may also stay unmatched. With only
supervised columns this reduces to the standard confusion matrix, with only novel columns to
the Hungarian matching of unsupervised representation learning.

Rows are ground-truth ids ``0..num_gt_ids-1`` (ids in ``ignore_gt``, by default 0 =
unlabelled, are not counted); columns are prediction ids ``0..num_pred_ids-1``. Prediction
id 0 means "no prediction": it is never matched, so such pixels count as misses.
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field

import numpy as np
from scipy.optimize import linear_sum_assignment

from scim_ros.data.classes import NOVEL_CLASS_IDS, NUM_CLASSES, class_name
from scim_ros.errors import EvaluationError

__all__ = [
    "EvaluationError", "Evaluator", "confusion_matrix", "locked_hungarian", "iou_from_matching", "class_iou",
    "mean_iou", "v_measure_from_contingency", "format_table",
]


def confusion_matrix(gt: np.ndarray, pred: np.ndarray, num_gt_ids: int = NUM_CLASSES + 1,
                     num_pred_ids: int = 200) -> np.ndarray:
    """Contingency counts ``num_gt_ids x num_pred_ids`` (int64) of one frame or a stack of frames."""
    gt = np.asarray(gt)
    pred = np.asarray(pred)
    if gt.shape != pred.shape:
        raise EvaluationError(f"ground truth has shape {gt.shape} but prediction has shape {pred.shape}")
    g = gt.reshape(-1).astype(np.int64)
    p = pred.reshape(-1).astype(np.int64)
    if g.size and (g.min() < 0 or g.max() >= num_gt_ids):
        raise EvaluationError(f"ground-truth ids {g.min()}..{g.max()} outside 0..{num_gt_ids - 1}")
    if p.size and (p.min() < 0 or p.max() >= num_pred_ids):
        raise EvaluationError(f"prediction ids {p.min()}..{p.max()} outside 0..{num_pred_ids - 1} "
                              f"(raise num_pred_ids or remap cluster ids)")
    return np.bincount(g * num_pred_ids + p, minlength=num_gt_ids * num_pred_ids).reshape(num_gt_ids, num_pred_ids)


def locked_hungarian(conf: np.ndarray, supervised_ids: Iterable[int] = range(1, NUM_CLASSES + 1),
                     ignore_gt: Iterable[int] = (0,), ignore_pred: Iterable[int] = (0,)) -> dict[int, int]:
    """Match prediction columns to ground-truth rows maximising the matched pixel count.

    ``conf[g, p]`` counts pixels of ground truth ``g`` predicted as ``p``. Column ``p`` in
    ``supervised_ids`` may only be matched to row ``p``. Rows in ``ignore_gt`` and columns in
    ``ignore_pred`` take no part. Returns ``{pred_id: gt_id}``; pairs without overlap are dropped
    (they would add false positives without a true positive).
    """
    conf = np.asarray(conf, dtype=np.float64)
    n_gt, n_pred = conf.shape
    sup = np.zeros(n_pred, dtype=bool)
    for s in supervised_ids:
        if 0 <= s < n_pred:
            sup[s] = True
    rows = np.array([g for g in range(n_gt) if g not in set(ignore_gt)], dtype=np.int64)
    ign_p = set(ignore_pred)
    cols = np.array([p for p in range(n_pred) if p not in ign_p and conf[rows, p].sum() > 0], dtype=np.int64)
    if rows.size == 0 or cols.size == 0:
        return {}
    gain = conf[np.ix_(rows, cols)].copy()
    # Forbidden pairs get a penalty larger than any achievable gain, so they are only taken
    # when nothing else is possible (never with the zero padding) and are dropped afterwards.
    penalty = gain.sum() + 1.0
    locked = sup[cols][None, :] & (rows[:, None] != cols[None, :])
    gain[locked] = -penalty
    n = max(gain.shape)
    square = np.zeros((n, n))
    square[: gain.shape[0], : gain.shape[1]] = gain
    r, c = linear_sum_assignment(square, maximize=True)
    match: dict[int, int] = {}
    for i, j in zip(r, c):
        if i < rows.size and j < cols.size and not locked[i, j] and gain[i, j] > 0:
            match[int(cols[j])] = int(rows[i])
    return match


def iou_from_matching(conf: np.ndarray, matching: dict[int, int],
                      ignore_gt: Iterable[int] = (0,)) -> dict[int, float]:
    """IoU per ground-truth id present in the labelled pixels (``{gt_id: iou}``).

    Columns not matched count as misses of their ground-truth row; a matched column's pixels on
    other labelled classes are false positives of the class it is matched to.
    """
    conf = np.asarray(conf, dtype=np.float64)
    ign = set(ignore_gt)
    rows = [g for g in range(conf.shape[0]) if g not in ign]
    labelled = conf[rows]                         # only labelled pixels count (ignore = unlabelled)
    row_sum = labelled.sum(axis=1)
    col_sum = labelled.sum(axis=0)
    tp = np.zeros(len(rows))
    fp = np.zeros(len(rows))
    index = {g: k for k, g in enumerate(rows)}
    for p, g in matching.items():
        k = index[g]
        tp[k] += conf[g, p]
        fp[k] += col_sum[p] - conf[g, p]
    out: dict[int, float] = {}
    for k, g in enumerate(rows):
        if row_sum[k] > 0:
            out[g] = float(tp[k] / (row_sum[k] + fp[k]))   # = tp / (tp + fn + fp)
    return out


def class_iou(conf: np.ndarray) -> np.ndarray:
    """IoU per class of a square confusion matrix (column ``c`` predicts class ``c``); NaN where a class is
    absent from the ground truth (an empty row). Every row counts: leave ignored pixels out of ``conf``."""
    conf = np.asarray(conf)
    if conf.ndim != 2 or conf.shape[0] != conf.shape[1]:
        raise EvaluationError(f"class_iou needs a square confusion matrix, got shape {conf.shape}")
    n = conf.shape[0]
    out = np.full(n, np.nan)
    for g, v in iou_from_matching(conf, {c: c for c in range(n)}, ignore_gt=()).items():
        out[g] = v
    return out


def mean_iou(iou: Mapping[int, float] | Iterable[float], empty: float = float("nan")) -> float:
    """mIoU: the mean IoU over the classes present.

    ``iou`` is ``{class: iou}`` of the classes present (:func:`iou_from_matching`) or IoUs with NaN for
    absent classes (:func:`class_iou`); NaN entries are skipped. ``empty`` is the value when no class is
    present: NaN for the paper's evaluation (nothing to score), 0.0 where the value is a score that is
    maximised (held-out mIoU of training, clustering objectives).
    """
    values = iou.values() if isinstance(iou, Mapping) else iou
    v = np.asarray(values if isinstance(values, np.ndarray) else list(values), dtype=np.float64)
    if not (~np.isnan(v)).any():
        return float(empty)
    return float(np.nanmean(v))


def _entropy(counts: np.ndarray) -> float:
    total = counts.sum()
    if total <= 0:
        return 0.0
    p = counts[counts > 0] / total
    return float(-(p * np.log(p)).sum())


def v_measure_from_contingency(cont: np.ndarray, beta: float = 1.0) -> dict[str, float]:
    """Homogeneity, completeness and V-measure (Rosenberg & Hirschberg 2007) of a contingency table.

    Same conventions as ``sklearn.metrics.v_measure_score`` (natural log, 1.0 for empty entropies).
    """
    cont = np.asarray(cont, dtype=np.float64)
    n = cont.sum()
    if n <= 0:
        return {"homogeneity": 1.0, "completeness": 1.0, "v_measure": 1.0}
    h_c = _entropy(cont.sum(axis=1))
    h_k = _entropy(cont.sum(axis=0))
    nz = cont > 0
    ck = cont[nz]
    row = np.broadcast_to(cont.sum(axis=1, keepdims=True), cont.shape)[nz]
    col = np.broadcast_to(cont.sum(axis=0, keepdims=True), cont.shape)[nz]
    h_c_given_k = float(-(ck / n * np.log(ck / col)).sum())
    h_k_given_c = float(-(ck / n * np.log(ck / row)).sum())
    hom = 1.0 if h_c == 0 else 1.0 - h_c_given_k / h_c
    com = 1.0 if h_k == 0 else 1.0 - h_k_given_c / h_k
    v = 0.0 if hom + com == 0 else (1 + beta) * hom * com / (beta * hom + com)
    return {"homogeneity": hom, "completeness": com, "v_measure": float(v)}


@dataclass
class Evaluator:
    """Accumulates the contingency matrix over frames and computes the paper's metrics.

    ``supervised_ids``: prediction ids that are supervised classes (locked to their own class).
    Use ``supervised_ids=()`` for a pure clustering (plain Hungarian matching).
    """

    num_pred_ids: int = 200
    supervised_ids: Iterable[int] = range(1, NUM_CLASSES + 1)
    ignore_gt: Iterable[int] = (0,)
    num_gt_ids: int = NUM_CLASSES + 1
    conf: np.ndarray = field(init=False, repr=False)
    frames: int = field(init=False, default=0)

    def __post_init__(self) -> None:
        self.supervised_ids = tuple(int(s) for s in self.supervised_ids)
        self.ignore_gt = tuple(int(s) for s in self.ignore_gt)
        self.conf = np.zeros((self.num_gt_ids, self.num_pred_ids), dtype=np.int64)

    def update(self, gt: np.ndarray, pred: np.ndarray, valid: np.ndarray | None = None) -> None:
        """Add one frame (or a stack); ``valid`` (bool, same shape) restricts the counted pixels."""
        gt = np.asarray(gt)
        pred = np.asarray(pred)
        if gt.shape != pred.shape:
            raise EvaluationError(f"ground truth has shape {gt.shape} but prediction has shape {pred.shape}")
        if valid is not None:
            valid = np.asarray(valid, dtype=bool)
            if valid.shape != gt.shape:
                raise EvaluationError(f"valid mask has shape {valid.shape}, ground truth {gt.shape}")
            gt, pred = gt[valid], pred[valid]
        self.conf += confusion_matrix(gt, pred, self.num_gt_ids, self.num_pred_ids)
        self.frames += 1

    def merge(self, other: Evaluator) -> None:
        """Add the counts of another evaluator (e.g. one per worker)."""
        if other.conf.shape != self.conf.shape:
            raise EvaluationError(f"cannot merge evaluators of shapes {other.conf.shape} and {self.conf.shape}")
        self.conf += other.conf
        self.frames += other.frames

    def result(self, novel_class_ids: Iterable[int] = NOVEL_CLASS_IDS) -> dict:
        """Metrics over everything accumulated so far.

        Returns ``dict(miou, out_iou, per_class_iou, v_measure, matching, ...)``: ``miou`` over the
        ground-truth classes present, ``out_iou`` the mean IoU of the present ``novel_class_ids``
        (None when none is present), ``per_class_iou`` ``{gt_id: iou}``, ``matching``
        ``{pred_id: gt_id}``. IoUs are fractions (0..1).
        """
        matching = locked_hungarian(self.conf, self.supervised_ids, self.ignore_gt)
        per_class = iou_from_matching(self.conf, matching, self.ignore_gt)
        novel = [g for g in novel_class_ids if g in per_class]
        labelled = self.conf[[g for g in range(self.num_gt_ids) if g not in set(self.ignore_gt)]]
        used = labelled.sum(axis=0) > 0
        vm = v_measure_from_contingency(labelled[:, used] if used.any() else labelled)
        return {
            "miou": mean_iou(per_class),
            "out_iou": float(np.mean([per_class[g] for g in novel])) if novel else None,
            "per_class_iou": per_class,
            "v_measure": vm["v_measure"],
            "homogeneity": vm["homogeneity"],
            "completeness": vm["completeness"],
            "matching": matching,
            "novel_class_ids": novel,
            "labelled_pixels": int(labelled.sum()),
            "frames": self.frames,
        }


def result_to_json(res: dict) -> dict:
    """JSON-safe copy of :meth:`Evaluator.result` (string keys, class names added)."""
    out = dict(res)
    out["per_class_iou"] = {str(g): v for g, v in res["per_class_iou"].items()}
    out["class_names"] = {str(g): class_name(g) for g in res["per_class_iou"]}
    out["matching"] = {str(p): g for p, g in res["matching"].items()}
    return out


def format_table(rows: dict[str, dict], novel_class_ids: Iterable[int] = NOVEL_CLASS_IDS) -> str:
    """Plain-text table like the paper's: one line per evaluated method, values in percent."""
    names = list(rows)
    classes = sorted({g for r in rows.values() for g in r["per_class_iou"]})
    novel = set(novel_class_ids)
    head = ["method", "out IoU", "mIoU", "V"] + [class_name(g)[:9] + ("*" if g in novel else "") for g in classes]
    width = max([len(n) for n in names] + [6])
    lines = [f"{head[0]:<{width}} " + " ".join(f"{h[:10]:>10}" for h in head[1:])]

    def pct(v: float | None) -> str:
        return "-" if v is None or v != v else f"{100 * v:.1f}"

    for n in names:
        r = rows[n]
        vals = [pct(r["out_iou"]), pct(r["miou"]), pct(r["v_measure"])]
        vals += [pct(r["per_class_iou"].get(g)) for g in classes]
        lines.append(f"{n:<{width}} " + " ".join(f"{v:>10}" for v in vals))
    return "\n".join(lines)
