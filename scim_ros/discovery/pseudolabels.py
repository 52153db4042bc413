"""Paper step 5: compile pseudo-labels from the map rendering and the clustering.

Rules (paper, "Self-Supervised Class-Incremental Training", and the released SCIM code):

1. The contingency between rendered map classes and clusters is counted **over pixels** of every
   frame where the rendering has a class (label != 0); noise / unassigned pixels (cluster -1)
   count in a class's total but form no cluster.
2. A cluster whose IoU with a class is > ``iou_threshold`` (0.5) merges into that class. (IoU > 0.5
   makes the match unique both ways.)
3. Every other cluster is a candidate novel class. Candidates are ranked by the number of pixels
   that would carry them (pixels whose rendered uncertainty is >= delta); the largest
   ``max_novel`` with at least ``min_novel_pixels`` such pixels get ids 41, 42, ... (c1 = largest);
   the rest are dropped (their pixels are ignored).
4. Per pixel: a map hit with uncertainty < delta keeps the rendered class; a map hit with
   uncertainty >= delta takes its cluster's label (merged class or novel id); no map hit,
   noise, a dropped cluster or a confident pixel without a class -> 0 (ignore).

All functions are pure numpy; :class:`PseudoLabeler` accumulates over frames.
"""

from __future__ import annotations

import json
from collections.abc import Iterable
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from scim_ros.data.classes import FIRST_NOVEL_ID, IGNORE_ID, NUM_CLASSES, class_name
from scim_ros.errors import PseudoLabelError

__all__ = [
    "PseudoLabelError", "hit_mask", "contingency", "iou_table", "match_clusters", "select_novel",
    "cluster_label_lut", "pseudolabel_image", "class_table", "classes_json", "PseudoLabeler",
    "compile_pseudolabels", "IGNORE_ID", "FIRST_NOVEL_ID",
]


def hit_mask(labels: np.ndarray, uncertainty: np.ndarray, voxel_ids: np.ndarray | None = None) -> np.ndarray:
    """Pixels where the rendering hit the map: a valid voxel id (when given) and a finite uncertainty."""
    m = np.isfinite(uncertainty)
    if voxel_ids is not None:
        m &= np.asarray(voxel_ids) >= 0
    return m


def contingency(labels: np.ndarray, clusters: np.ndarray, n_clusters: int,
                n_labels: int = NUM_CLASSES + 1) -> np.ndarray:
    """Counts ``(n_labels, n_clusters + 1)``: row = rendered class id, column = cluster + 1 (col 0 = noise).

    Pixels with label 0 (no class) are not counted; labels >= ``n_labels`` raise.
    """
    labels = np.asarray(labels).ravel().astype(np.int64)
    clusters = np.asarray(clusters).ravel().astype(np.int64)
    if labels.shape != clusters.shape:
        raise PseudoLabelError(f"labels ({labels.size}) and clusters ({clusters.size}) differ in size")
    keep = labels > 0
    labels, clusters = labels[keep], clusters[keep]
    if labels.size and labels.max() >= n_labels:
        raise PseudoLabelError(f"rendered label {labels.max()} >= n_labels={n_labels}")
    if clusters.size and (clusters.max() >= n_clusters or clusters.min() < -1):
        raise PseudoLabelError(f"cluster ids must be in -1..{n_clusters - 1}, got {clusters.min()}..{clusters.max()}")
    flat = labels * (n_clusters + 1) + (clusters + 1)
    return np.bincount(flat, minlength=n_labels * (n_clusters + 1)).reshape(n_labels, n_clusters + 1)


def iou_table(cont: np.ndarray) -> np.ndarray:
    """IoU ``(n_labels, n_clusters)`` of each class with each real cluster (noise column dropped)."""
    cont = np.asarray(cont, dtype=np.float64)
    inter = cont[:, 1:]
    union = cont.sum(1, keepdims=True) + cont[:, 1:].sum(0, keepdims=True) - inter
    with np.errstate(invalid="ignore", divide="ignore"):
        iou = np.where(union > 0, inter / union, 0.0)
    return iou


def match_clusters(cont: np.ndarray, iou_threshold: float = 0.5) -> dict[int, int]:
    """``{cluster: class id}`` for clusters whose IoU with a class exceeds ``iou_threshold``."""
    iou = iou_table(cont)
    iou[0] = 0.0  # class 0 is "no class", never a merge target
    out: dict[int, int] = {}
    for k in range(iou.shape[1]):
        c = int(np.argmax(iou[:, k])) if iou.shape[0] else 0
        if iou.shape[0] and iou[c, k] > iou_threshold:
            out[k] = c
    return out


def cluster_label_lut(n_clusters: int, merged: dict[int, int], novel: dict[int, int]) -> np.ndarray:
    """Look-up ``cluster + 1 -> pseudo-label id`` (index 0 = noise -> ignore)."""
    lut = np.zeros(n_clusters + 1, np.uint16)
    for k, c in merged.items():
        lut[k + 1] = c
    for k, i in novel.items():
        lut[k + 1] = i
    return lut


def select_novel(candidate_pixels: np.ndarray, merged: dict[int, int], max_novel: int = 10,
                 min_novel_pixels: int = 1, first_novel_id: int = FIRST_NOVEL_ID) -> dict[int, int]:
    """``{cluster: novel id}`` for the largest unmerged clusters (41 = largest, at most ``max_novel``)."""
    counts = np.asarray(candidate_pixels, dtype=np.int64)
    cand = [k for k in range(counts.size) if k not in merged and counts[k] >= max(1, min_novel_pixels)]
    cand.sort(key=lambda k: (-counts[k], k))
    return {k: first_novel_id + i for i, k in enumerate(cand[:max(0, max_novel)])}


def pseudolabel_image(labels: np.ndarray, uncertainty: np.ndarray, clusters: np.ndarray, lut: np.ndarray,
                      delta: float, hit: np.ndarray | None = None) -> np.ndarray:
    """Pseudo-label of one frame (uint16) from the rendered classes, uncertainty and the clusters."""
    labels = np.asarray(labels)
    uncertainty = np.asarray(uncertainty, dtype=np.float64)
    clusters = np.asarray(clusters)
    if not (labels.shape == uncertainty.shape == clusters.shape):
        raise PseudoLabelError(f"labels {labels.shape}, uncertainty {uncertainty.shape} and clusters "
                               f"{clusters.shape} must have one shape")
    if hit is None:
        hit = np.isfinite(uncertainty)
    confident = hit & (uncertainty < delta)
    uncertain = hit & ~confident
    out = np.zeros(labels.shape, np.uint16)
    out[confident] = labels[confident]
    cl = clusters[uncertain].astype(np.int64)
    if cl.size and cl.max() + 1 >= lut.size:
        raise PseudoLabelError(f"cluster id {cl.max()} is outside the look-up table ({lut.size - 1} clusters)")
    out[uncertain] = lut[np.clip(cl + 1, 0, None)]
    return out


def class_table(merged: dict[int, int], novel: dict[int, int], pixel_counts: np.ndarray) -> dict[int, dict[str, Any]]:
    """``{id: {"name", "kind", "cluster(s)", "pixels"}}`` for every id that occurs in the pseudo-labels."""
    counts = np.asarray(pixel_counts, dtype=np.int64)
    table: dict[int, dict[str, Any]] = {}
    novel_ids = set(novel.values())
    for i in range(1, counts.size):
        if i in novel_ids:
            continue
        if counts[i] > 0:
            table[i] = {"name": class_name(i), "kind": "known", "pixels": int(counts[i]),
                        "clusters": sorted(int(k) for k, c in merged.items() if c == i)}
    for k, i in sorted(novel.items(), key=lambda kv: kv[1]):
        table[i] = {"name": class_name(i), "kind": "novel", "cluster": int(k),
                    "pixels": int(counts[i]) if i < counts.size else 0}
    return table


def classes_json(table: dict[int, dict[str, Any]]) -> str:
    """JSON of a class table (keys become strings), as published on ``/scim/pseudolabels/classes``."""
    return json.dumps({str(k): v for k, v in sorted(table.items())}, sort_keys=True)


@dataclass
class PseudoLabeler:
    """Accumulates the contingency over frames, decides merges / novel ids, then labels frames.

    Use: ``update(...)`` for every frame, ``fit()``, then ``label(...)`` for every frame.
    """

    n_clusters: int
    delta: float
    iou_threshold: float = 0.5
    max_novel: int = 10
    min_novel_pixels: int = 1
    n_labels: int = NUM_CLASSES + 1      # rendered ids are < n_labels (more after class-incremental rounds)
    first_novel_id: int = FIRST_NOVEL_ID  # novel ids start here (after the ids the model already has)
    # Beyond the paper (off by default): a cluster whose pixels are at least this uncertain (share of
    # its pixels with uncertainty >= delta) is never merged into a known class. Why: a novel object that
    # the model confidently-enough calls an absent known class (a TV "bookshelf") renders as that class
    # and its cluster passes the IoU > 0.5 merge, so the paper's rule drops exactly what we look for.
    keep_uncertain_novel: float | None = None
    cont: np.ndarray = field(init=False)
    candidate_pixels: np.ndarray = field(init=False)
    merged: dict[int, int] = field(init=False, default_factory=dict)
    novel: dict[int, int] = field(init=False, default_factory=dict)
    lut: np.ndarray | None = field(init=False, default=None)
    pixel_counts: np.ndarray = field(init=False)

    def __post_init__(self) -> None:
        if self.n_clusters < 0:
            raise PseudoLabelError(f"n_clusters must be >= 0, got {self.n_clusters}")
        if not np.isfinite(self.delta):
            raise PseudoLabelError(f"delta must be finite, got {self.delta}")
        if self.first_novel_id < FIRST_NOVEL_ID or self.n_labels > self.first_novel_id:
            raise PseudoLabelError(f"first_novel_id ({self.first_novel_id}) must be >= {FIRST_NOVEL_ID} and >= "
                                   f"n_labels ({self.n_labels})")
        self.cont = np.zeros((self.n_labels, self.n_clusters + 1), np.int64)
        self.candidate_pixels = np.zeros(self.n_clusters, np.int64)
        self.pixel_counts = np.zeros(self.first_novel_id + self.max_novel, np.int64)

    def update(self, labels: np.ndarray, uncertainty: np.ndarray, clusters: np.ndarray,
               hit: np.ndarray | None = None) -> None:
        """Count one frame: class/cluster contingency and per-cluster uncertain (novel-candidate) pixels."""
        uncertainty = np.asarray(uncertainty, dtype=np.float64)
        if hit is None:
            hit = np.isfinite(uncertainty)
        labels = np.where(hit, labels, 0)
        self.cont += contingency(labels, clusters, self.n_clusters, self.n_labels)
        unc = hit & ~(uncertainty < self.delta)
        cl = np.asarray(clusters)[unc].astype(np.int64)
        cl = cl[cl >= 0]
        if cl.size:
            if cl.max() >= self.n_clusters:
                raise PseudoLabelError(f"cluster id {cl.max()} >= n_clusters={self.n_clusters}")
            self.candidate_pixels += np.bincount(cl, minlength=self.n_clusters)

    def fit(self) -> PseudoLabeler:
        self.merged = match_clusters(self.cont, self.iou_threshold)
        if self.keep_uncertain_novel is not None:
            totals = self.cont[:, 1:].sum(0)
            share = self.candidate_pixels / np.maximum(totals, 1)
            self.merged = {k: c for k, c in self.merged.items() if share[k] < self.keep_uncertain_novel}
        self.novel = select_novel(self.candidate_pixels, self.merged, self.max_novel, self.min_novel_pixels,
                                  self.first_novel_id)
        self.lut = cluster_label_lut(self.n_clusters, self.merged, self.novel)
        return self

    def label(self, labels: np.ndarray, uncertainty: np.ndarray, clusters: np.ndarray,
              hit: np.ndarray | None = None) -> np.ndarray:
        if self.lut is None:
            raise PseudoLabelError("PseudoLabeler.label called before fit()")
        out = pseudolabel_image(labels, uncertainty, clusters, self.lut, self.delta, hit)
        self.pixel_counts += np.bincount(out.ravel(), minlength=self.pixel_counts.size)[:self.pixel_counts.size]
        return out

    def classes(self) -> dict[int, dict[str, Any]]:
        return class_table(self.merged, self.novel, self.pixel_counts)


def compile_pseudolabels(frames: Iterable[tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray | None]],
                         n_clusters: int, delta: float, iou_threshold: float = 0.5, max_novel: int = 10,
                         min_novel_pixels: int = 1) -> tuple[list[np.ndarray], dict[int, dict[str, Any]]]:
    """All rules at once over ``(labels, uncertainty, clusters, hit-or-None)`` per frame (kept in memory)."""
    frames = list(frames)
    pl = PseudoLabeler(n_clusters, delta, iou_threshold, max_novel, min_novel_pixels)
    for f in frames:
        pl.update(*f)
    pl.fit()
    out = [pl.label(*f) for f in frames]
    return out, pl.classes()
