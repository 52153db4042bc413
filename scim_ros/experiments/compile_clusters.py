"""Pseudo-labels from any dense clustering with SCIM's pseudo-label rules.

Why: the comparison gives a baseline's clusters (Nakajima) the same compilation as SCIM's, so that
only the clustering differs; the beyond-the-paper uncertain-cluster rule recompiles SCIM's own
clusters with one extra rule and no new optimisation.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np

from scim_ros.discovery import pipeline as discovery
from scim_ros.discovery import pseudolabels as pl


def compile_from_clusters(records: Sequence[Any], clusters: Sequence[np.ndarray], delta: float,
                          min_novel_pixels: int = 1000, max_novel: int = 10, iou_threshold: float = 0.5,
                          keep_uncertain_novel: float | None = None, n_clusters: int | None = None
                          ) -> tuple[list[np.ndarray], dict[int, dict[str, Any]]]:
    """Pseudo-labels and their class table from any dense clustering with SCIM's rules.

    Used for Nakajima (its clusters get SCIM's rules: a fair comparison) and for the beyond-the-paper
    variant (SCIM's own clusters recompiled with ``keep_uncertain_novel``: a cluster with at least this
    share of uncertain pixels never merges). With ``keep_uncertain_novel=None`` and SCIM's clusters it
    gives ``run_discovery``'s pseudo-labels (same labeler, same ids: novel ids after the rendered ones).
    """
    out, labeler = compile_labeler(records, clusters, delta, min_novel_pixels, max_novel, iou_threshold,
                                   keep_uncertain_novel, n_clusters)
    return out, labeler.classes()


def compile_labeler(records: Sequence[Any], clusters: Sequence[np.ndarray], delta: float,
                    min_novel_pixels: int = 1000, max_novel: int = 10, iou_threshold: float = 0.5,
                    keep_uncertain_novel: float | None = None, n_clusters: int | None = None
                    ) -> tuple[list[np.ndarray], pl.PseudoLabeler]:
    """:func:`compile_from_clusters` returning the fitted ``PseudoLabeler`` (its merges and novel ids)."""
    if len(records) != len(clusters):
        raise ValueError(f"compile_from_clusters: {len(records)} records but {len(clusters)} cluster frames")
    top = max((int(np.max(c)) for c in clusters if np.size(c)), default=-1) + 1
    n_clusters = max(top, int(n_clusters or 0), 0)
    labeler = discovery.new_labeler(records, n_clusters, delta, iou_threshold, max_novel, min_novel_pixels,
                                    keep_uncertain_novel)
    hits = []
    for rec, cl in zip(records, clusters):
        r = rec.rendering
        hit = pl.hit_mask(r.labels, r.uncertainty, r.voxel_ids)
        hits.append(hit)
        labeler.update(r.labels, r.uncertainty, cl, hit)
    labeler.fit()
    out = [labeler.label(rec.rendering.labels, rec.rendering.uncertainty, cl, hit)
           for rec, cl, hit in zip(records, clusters, hits)]
    return out, labeler


def same_pseudolabels(a: Sequence[np.ndarray], table_a: dict[int, Any], b: Sequence[np.ndarray],
                      table_b: dict[int, Any]) -> bool:
    """Whether two compilations are identical (then fine-tuning on either gives the same model)."""
    return (len(a) == len(b) and {int(k): v for k, v in table_a.items()} == {int(k): v for k, v in table_b.items()}
            and all(np.array_equal(x, y) for x, y in zip(a, b)))
