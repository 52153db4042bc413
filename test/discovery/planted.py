"""Descriptors with planted structure for the clustering tests and ``bench/bench_clustering.py``.

Synthetic stand-ins for the descriptors of a scene: known classes, novel groups and noise, where each
descriptor confuses class pairs another one separates, so the fusion of descriptors matters.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np


def planted_descriptors(n: int, dims: Sequence[int] = (256, 33, 24), n_classes: int = 12, n_novel: int = 3,
                        noise_fraction: float = 0.05, spread: float = 0.55, seed: int = 0) -> dict:
    """Descriptors with planted structure (no pipeline data needed).

    ``n_classes`` known classes (ids 1..) and ``n_novel`` novel groups (truth ids 41..), plus uniform
    noise (truth -1). Each descriptor confuses some class pairs (shared centres) that another one
    separates, so the fusion matters. Known samples are confident with p = 0.8 and predicted right with
    p = 0.95; novel and noise samples are unconfident and predicted as a random known class.
    Returns ``{"descs", "labels" (prediction), "confident", "truth"}``, L2-normalised float32 descriptors.
    """
    rng = np.random.default_rng(seed)
    n_groups = n_classes + n_novel
    sizes = rng.dirichlet(np.full(n_groups, 3.0))
    n_noise = int(round(noise_fraction * n))
    group = rng.choice(n_groups, size=n - n_noise, p=sizes)
    group = np.concatenate([group, np.full(n_noise, -1)])
    group = group[rng.permutation(n)]
    descs: dict[str, np.ndarray] = {}
    for di, d in enumerate(dims):
        centres = rng.normal(size=(n_groups, d))
        centres /= np.linalg.norm(centres, axis=1, keepdims=True)
        perm = rng.permutation(n_groups)  # this descriptor merges these pairs of groups
        for a, b in zip(perm[0:n_groups // 3:2], perm[1:n_groups // 3:2]):
            centres[b] = centres[a]
        x = centres[np.maximum(group, 0)] + spread / np.sqrt(d) * rng.normal(size=(n, d)) * (1 + rng.random((n, 1)))
        x[group < 0] = rng.normal(size=(int((group < 0).sum()), d))
        descs[f"desc{di}_{d}"] = (x / np.linalg.norm(x, axis=1, keepdims=True)).astype(np.float32)
    truth = np.where(group < 0, -1, np.where(group < n_classes, group + 1, 41 + group - n_classes))
    known = (group >= 0) & (group < n_classes)
    confident = known & (rng.random(n) < 0.8)
    labels = np.where(known, group + 1, rng.integers(1, n_classes + 1, n))
    wrong = known & (rng.random(n) < 0.05)
    labels[wrong] = rng.integers(1, n_classes + 1, int(wrong.sum()))
    return {"descs": descs, "labels": labels.astype(np.int64), "confident": confident, "truth": truth}
