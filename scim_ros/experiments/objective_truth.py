"""How well discovery's objective follows the true clustering quality (the paper's optimisation figure).

Why: the search only sees confident rendered labels; re-scoring its traced calls against the ground
truth shows whether maximising the objective also improves the clustering.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np
from scipy import stats

from scim_ros.discovery.graph import FusedGraph
from scim_ros.discovery.search import matched_miou


def objective_vs_truth(result: Any, gts: Sequence[np.ndarray], points: int = 40, seed: int = 0,
                       n_neighbors: int | None = 16, mst_neighbors: int | None = 10) -> dict[str, list[float]]:
    """Re-cluster every k-th traced call of a discovery search; objective and true sample mIoU per call.

    The search's fast HDBSCAN path is rebuilt with the same graph parameters (``FusedGraph``), so the
    labels are the ones the search scored; the truth is the Hungarian mIoU against the ground truth
    of the sample pixels (all samples with a label, not only the confident ones).
    """
    s = result.samples
    gt_s = np.array([gts[int(r)][int(v), int(u)] for r, v, u in zip(s.record, s.v, s.u)], np.int64)
    lab = np.asarray(s.rendered_label, np.int64)
    unc = np.asarray(s.rendered_uncertainty, np.float64)
    confident = np.isfinite(unc) & (unc < result.delta) & (lab > 0)
    graph = FusedGraph(s.descriptors, result.alphas, n_neighbors=n_neighbors, seed=seed)
    names = list(s.descriptors)
    trace = result.trace
    every = max(1, len(trace) // max(1, points))
    calls, obj, truth, recorded = [], [], [], []
    for row in trace[::every]:
        w = {k: float(row[f"w_{k}"]) for k in names}
        tot = sum(w.values())
        w = {k: v / tot for k, v in w.items()}
        c = graph.cluster(w, int(row["min_cluster_size"]), int(row["min_samples"]), mst_neighbors)
        calls.append(int(row["call"]))
        obj.append(float(matched_miou(c, lab, confident)))
        truth.append(float(matched_miou(c, gt_s, gt_s > 0)))
        recorded.append(float(row["objective"]))
    return {"call": calls, "objective": obj, "true_miou": truth, "traced_objective": recorded}


def correlation(a: Sequence[float], b: Sequence[float]) -> dict[str, float | None]:
    """Pearson and Spearman correlation of two series (None for fewer than 3 points or a constant one)."""
    a, b = np.asarray(a, float), np.asarray(b, float)
    if a.size < 3 or np.std(a) == 0 or np.std(b) == 0:
        return {"pearson": None, "spearman": None}
    return {"pearson": float(np.corrcoef(a, b)[0, 1]), "spearman": float(stats.spearmanr(a, b).statistic)}
