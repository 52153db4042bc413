"""Paper step 4: descriptor scales, fused distance, HDBSCAN (fast path) and GP parameter search.

The fused edge weight of SCIM is ``D(i, j) = sum_d w_d * alpha_d * ||f_d(i) - f_d(j)||_2`` (unsquared
Euclidean per descriptor, ``w`` on the simplex, ``alpha_d`` such that ``P(alpha_d * d < 1) = 0.9`` over
confident same-class pairs). HDBSCAN (excess of mass) runs on ``D``; ``min_cluster_size``,
``min_samples`` and ``w`` are chosen by scikit-optimize's Gaussian process against the
Hungarian-matched mIoU of the clusters with the confident predictions.

Why a fast path: recomputing the dense ``n x n`` fused matrix and running HDBSCAN from scratch costs
tens of seconds per call at 20k samples, i.e. hours for 200 calls. The work splits by what it
depends on (see :class:`FusedGraph`):

* once per scene: per-descriptor candidate neighbours (union of the kNN under each descriptor and
  under the uniform fusion), exact per-descriptor distances on those candidate edges, edges that
  make the candidate graph connected;
* once per (weights, min_samples): fused edge weights (a ``(E, n_desc) @ coef`` product), core
  distances, the mutual-reachability MST (Kruskal on the sparse graph) and the single-linkage tree;
* once per min_cluster_size: condensing the tree and the EoM selection (milliseconds), reusing the
  same single-linkage tree for every ``min_cluster_size``.

When the candidate graph is complete (``n_neighbors >= n - 1``) the fast path is exact: it builds the
same mutual-reachability graph as ``hdbscan.HDBSCAN(metric="precomputed")`` on the dense matrix.

Noise convention (ONE convention everywhere): HDBSCAN noise is label ``-1``. In the objective noise
is never a cluster: it cannot be matched to a class, so a noise sample of class ``k`` counts in the
union of ``k`` but never in an intersection (a miss). Cluster ids are ``0..K-1``.
"""

from __future__ import annotations

import copy
import csv
import math
import os
import tempfile
import time
import typing
from collections import OrderedDict
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field

import numpy as np
from scipy.optimize import linear_sum_assignment
from scipy.sparse import csr_matrix
from scipy.sparse.csgraph import connected_components, minimum_spanning_tree

__all__ = [
    "ClusteringInputError",
    "FusedDistance",
    "FusedGraph",
    "ClusterSearch",
    "compute_scales",
    "cluster_once",
    "matched_miou",
    "assign_nearest",
    "plot_trace",
    "simplex_from_unit",
    "unit_from_simplex",
    "same_partition",
    "planted_descriptors",
]

_BLOCK = 512  # rows per block of dense distance computations (memory: _BLOCK * n * 8 bytes per descriptor)


class ClusteringInputError(ValueError):
    """Bad input to the clustering stage (names the input and what is wrong)."""


# --------------------------------------------------------------------------------------------- inputs
def _check_descs(descs: Mapping[str, np.ndarray], name: str = "descs", n: int | None = None) -> dict[str, np.ndarray]:
    """Validate a descriptor dict and return C-contiguous float32 copies-or-views in a fixed order."""
    if not isinstance(descs, Mapping) or len(descs) == 0:
        raise ClusteringInputError(f"{name} must be a non-empty dict name -> (n, d) array")
    out: dict[str, np.ndarray] = {}
    for key, arr in descs.items():
        a = np.asarray(arr)
        if a.ndim != 2:
            raise ClusteringInputError(f"{name}[{key!r}] must be 2-D (n, d), got shape {a.shape}")
        if a.shape[1] == 0:
            raise ClusteringInputError(f"{name}[{key!r}] has zero feature dimensions")
        if not np.issubdtype(a.dtype, np.number):
            raise ClusteringInputError(f"{name}[{key!r}] must be numeric, got dtype {a.dtype}")
        a = np.ascontiguousarray(a, dtype=np.float32)
        if not np.isfinite(a).all():
            bad = int((~np.isfinite(a)).any(axis=1).sum())
            raise ClusteringInputError(f"{name}[{key!r}] has NaN/inf values in {bad} rows")
        if n is None:
            n = a.shape[0]
        elif a.shape[0] != n:
            raise ClusteringInputError(
                f"{name}[{key!r}] has {a.shape[0]} rows but {n} were expected (mismatched lengths)")
        out[str(key)] = a
    return out


def _check_mask_labels(confident: np.ndarray, labels: np.ndarray, n: int) -> tuple[np.ndarray, np.ndarray]:
    conf = np.asarray(confident)
    lab = np.asarray(labels)
    if conf.shape != (n,):
        raise ClusteringInputError(f"confident must have shape ({n},), got {conf.shape} (mismatched lengths)")
    if lab.shape != (n,):
        raise ClusteringInputError(f"labels must have shape ({n},), got {lab.shape} (mismatched lengths)")
    if not np.issubdtype(lab.dtype, np.integer):
        if not np.issubdtype(lab.dtype, np.number) or not np.all(np.isfinite(lab)) or np.any(lab != np.round(lab)):
            raise ClusteringInputError("labels must be integer class ids (0 = none)")
    lab = lab.astype(np.int64)
    if (lab < 0).any():
        raise ClusteringInputError("labels must be >= 0 (0 = none, 1..40 NYU40, 41.. novel)")
    return conf.astype(bool), lab


# --------------------------------------------------------------------------------------------- distances
def _sqnorm64(x: np.ndarray) -> np.ndarray:
    return np.einsum("ij,ij->i", x, x, dtype=np.float64)


def _dist_block(a: np.ndarray, b: np.ndarray, na: np.ndarray, nb: np.ndarray) -> np.ndarray:
    """Euclidean distances (float64) of rows ``a`` to rows ``b`` via the Gram expansion."""
    g = a.astype(np.float64) @ b.astype(np.float64).T
    g *= -2.0
    g += na[:, None]
    g += nb[None, :]
    np.maximum(g, 0.0, out=g)
    return np.sqrt(g, out=g)


def _iter_self_blocks(x: np.ndarray, block: int = _BLOCK):
    """Yield ``(r0, r1, D[r0:r1, r0:])`` for the upper part of the self-distance matrix of ``x``.

    Shared by :meth:`FusedDistance.pairwise` and the complete :class:`FusedGraph` so both see bitwise
    identical distances (the diagonal is exactly 0, the matrix exactly symmetric after mirroring).
    """
    n = x.shape[0]
    nx = _sqnorm64(x)
    for r0 in range(0, n, block):
        r1 = min(n, r0 + block)
        d = _dist_block(x[r0:r1], x[r0:], nx[r0:r1], nx[r0:])
        d[np.arange(r1 - r0), np.arange(r1 - r0)] = 0.0
        yield r0, r1, d


def _pair_distances(x: np.ndarray, i: np.ndarray, j: np.ndarray, chunk: int = 1 << 15) -> np.ndarray:
    """``||x[i] - x[j]||`` per pair from direct differences (no Gram cancellation), symmetric in (i, j)."""
    out = np.empty(i.shape[0], dtype=np.float64)
    for s in range(0, i.shape[0], chunk):
        diff = x[i[s:s + chunk]] - x[j[s:s + chunk]]
        out[s:s + chunk] = np.einsum("ij,ij->i", diff, diff)
    return np.sqrt(out, out=out)


def _project(x: np.ndarray, dims: int | None) -> np.ndarray:
    """PCA projection to ``dims`` components (float32) for neighbour search; ``x`` itself if narrow."""
    if dims is None or x.shape[1] <= dims:
        return x
    mu = x.mean(0, dtype=np.float64)
    xc = (x - mu.astype(np.float32))
    cov = (xc.T @ xc).astype(np.float64)
    _, vec = np.linalg.eigh(cov)
    return np.ascontiguousarray(xc @ vec[:, ::-1][:, :dims].astype(np.float32))


@dataclass
class FusedDistance:
    """``D(a, b) = sum_d weights[d] * alphas[d] * ||a_d - b_d||_2`` (weights on the simplex)."""

    alphas: dict[str, float]
    weights: dict[str, float]

    def __post_init__(self) -> None:
        if set(self.alphas) != set(self.weights):
            raise ClusteringInputError(
                f"alphas {sorted(self.alphas)} and weights {sorted(self.weights)} name different descriptors")
        for k, a in self.alphas.items():
            if not (math.isfinite(float(a)) and float(a) > 0):
                raise ClusteringInputError(f"alphas[{k!r}] must be finite and > 0, got {a}")
        w = np.array([float(self.weights[k]) for k in self.alphas])
        if not np.all(np.isfinite(w)) or (w < 0).any() or abs(w.sum() - 1.0) > 1e-6:
            raise ClusteringInputError(f"weights must be >= 0 and sum to 1, got {dict(self.weights)}")
        self.alphas = {k: float(v) for k, v in self.alphas.items()}
        self.weights = {k: float(self.weights[k]) for k in self.alphas}

    @property
    def names(self) -> list[str]:
        return list(self.alphas)

    @property
    def coefficients(self) -> dict[str, float]:
        """``w_d * alpha_d``: the linear factor of each descriptor's distance."""
        return {k: self.weights[k] * self.alphas[k] for k in self.alphas}

    @classmethod
    def from_scales(cls, descs: Mapping[str, np.ndarray], confident: np.ndarray, labels: np.ndarray,
                    weights: Mapping[str, float] | None = None, **scale_kwargs) -> FusedDistance:
        """Scales from :func:`compute_scales`; uniform weights unless given."""
        alphas = compute_scales(descs, confident, labels, **scale_kwargs)
        if weights is None:
            weights = {k: 1.0 / len(alphas) for k in alphas}
        return cls(alphas, dict(weights))

    def _check(self, d: Mapping[str, np.ndarray], name: str) -> dict[str, np.ndarray]:
        d = _check_descs(d, name)
        if set(d) != set(self.alphas):
            raise ClusteringInputError(f"{name} has descriptors {sorted(d)}, expected {sorted(self.alphas)}")
        return d

    def pairwise(self, a: Mapping[str, np.ndarray], b: Mapping[str, np.ndarray] | None = None) -> np.ndarray:
        """Dense fused distances (float64). ``b=None``: self distances, exactly symmetric, zero diagonal."""
        a = self._check(a, "a")
        coef = self.coefficients
        na = next(iter(a.values())).shape[0]
        if b is None:
            out = np.empty((na, na), dtype=np.float64)
            for i, k in enumerate(self.names):
                for r0, r1, d in _iter_self_blocks(a[k]):
                    if i == 0:
                        np.multiply(d, coef[k], out=out[r0:r1, r0:])
                    else:
                        out[r0:r1, r0:] += coef[k] * d
            for r0 in range(0, na, _BLOCK):  # mirror the upper part: exact symmetry
                r1 = min(na, r0 + _BLOCK)
                out[r1:, r0:r1] = out[r0:r1, r1:].T
                blk = out[r0:r1, r0:r1]
                iu = np.triu_indices(r1 - r0, 1)
                blk[iu[1], iu[0]] = blk[iu]
            return out
        b = self._check(b, "b")
        nb = next(iter(b.values())).shape[0]
        out = np.zeros((na, nb), dtype=np.float64)
        for k in self.names:
            out += coef[k] * _dist_block(a[k], b[k], _sqnorm64(a[k]), _sqnorm64(b[k]))
        return out


# --------------------------------------------------------------------------------------------- scales
def compute_scales(descs: Mapping[str, np.ndarray], confident: np.ndarray, labels: np.ndarray,
                   quantile: float = 0.9, max_pairs: int = 200_000, min_pairs: int = 10,
                   seed: int = 0) -> dict[str, float]:
    """``alpha_d = 1 / quantile_q(d)`` over pairs that are both confident and of the same class (> 0).

    Up to ``max_pairs`` pairs all are used (per-class ``triu`` indices); beyond, ``max_pairs`` pairs are
    drawn uniformly over all same-class pairs with ``seed`` (class by its pair count, then two distinct
    members) -- vectorised, no loop over pairs.
    """
    descs = _check_descs(descs)
    n = next(iter(descs.values())).shape[0]
    conf, lab = _check_mask_labels(confident, labels, n)
    if not 0.0 < quantile < 1.0:
        raise ClusteringInputError(f"quantile must be in (0, 1), got {quantile}")
    sel = np.flatnonzero(conf & (lab > 0))
    classes, inv, counts = np.unique(lab[sel], return_inverse=True, return_counts=True)
    pair_counts = counts.astype(np.int64) * (counts - 1) // 2
    total = int(pair_counts.sum())
    if total < min_pairs:
        raise ClusteringInputError(
            f"too few confident same-class sample pairs to compute descriptor scales: {total} < {min_pairs} "
            f"({sel.size} confident labelled samples in {classes.size} classes)")
    order = np.argsort(inv, kind="stable")
    members = sel[order]  # samples grouped by class
    starts = np.concatenate([[0], np.cumsum(counts)[:-1]])
    if total <= max_pairs:
        ii, jj = [], []
        for c in range(classes.size):
            if counts[c] < 2:
                continue
            a, b = np.triu_indices(int(counts[c]), 1)
            ii.append(members[starts[c] + a])
            jj.append(members[starts[c] + b])
        i = np.concatenate(ii)
        j = np.concatenate(jj)
    else:
        rng = np.random.default_rng(seed)
        c = rng.choice(classes.size, size=max_pairs, p=pair_counts / total)
        cnt = counts[c]
        a = (rng.random(max_pairs) * cnt).astype(np.int64)
        b = (rng.random(max_pairs) * (cnt - 1)).astype(np.int64)
        b += b >= a
        i = members[starts[c] + a]
        j = members[starts[c] + b]
    alphas: dict[str, float] = {}
    for k, x in descs.items():
        q = float(np.quantile(_pair_distances(x, i, j), quantile))
        if not q > 0:
            raise ClusteringInputError(
                f"descriptor {k!r}: the {quantile} quantile of same-class distances is 0 (identical descriptors)")
        alphas[k] = 1.0 / q
    return alphas


# --------------------------------------------------------------------------------------------- simplex
def simplex_from_unit(u: Sequence[float] | np.ndarray) -> np.ndarray:
    """Map ``u in [0, 1]^(k-1)`` onto the k-simplex (stick-breaking with Beta inverse CDFs).

    ``v_i = 1 - (1 - u_i)^(1 / (k - 1 - i))`` is the fraction of the remaining stick taken by weight
    ``i``. Every point of the box is a valid weight vector (no optimisation call is wasted), the map is a
    smooth bijection of the open box onto the open simplex (unlike sorted uniforms, which fold the box
    (k-1)! times, or a softmax of k logits, which has a redundant direction and cannot reach the
    vertices in a bounded box), and uniform ``u`` gives uniform (Dirichlet(1)) weights, so the
    optimiser's random initial points cover the simplex evenly.
    """
    u = np.clip(np.asarray(u, dtype=np.float64).ravel(), 0.0, 1.0)
    k = u.size + 1
    w = np.empty(k)
    rest = 1.0
    for i in range(k - 1):
        v = 1.0 - (1.0 - u[i]) ** (1.0 / (k - 1 - i))
        w[i] = rest * v
        rest -= w[i]
    w[-1] = max(rest, 0.0)
    return w / w.sum()


def unit_from_simplex(w: Sequence[float] | np.ndarray) -> np.ndarray:
    """Inverse of :func:`simplex_from_unit` (for seeding the optimiser with known weights)."""
    w = np.asarray(w, dtype=np.float64).ravel()
    k = w.size
    u = np.empty(k - 1)
    rest = 1.0
    for i in range(k - 1):
        v = 0.0 if rest <= 0 else min(1.0, w[i] / rest)
        u[i] = 1.0 - (1.0 - v) ** (k - 1 - i)
        rest -= w[i]
    return np.clip(u, 0.0, 1.0)


def _quantise_simplex(w: np.ndarray, step: float) -> np.ndarray:
    """Round weights to multiples of ``step`` keeping the sum 1 (largest remainder)."""
    if step <= 0:
        return w
    m = int(round(1.0 / step))
    scaled = w * m
    q = np.floor(scaled).astype(np.int64)
    short = m - int(q.sum())
    if short > 0:
        q[np.argsort(-(scaled - q), kind="stable")[:short]] += 1
    return q / m


# --------------------------------------------------------------------------------------------- objective
def matched_miou(clusters: np.ndarray, labels: np.ndarray, mask: np.ndarray | None = None) -> float:
    """Hungarian-matched mIoU of ``clusters`` against ``labels`` over samples in ``mask`` with label > 0.

    Averaged over the classes present there. Noise (``-1``) is never a cluster: it cannot be matched,
    so noise samples count as misses of their class. Unmatched classes score 0.
    """
    c = np.asarray(clusters)
    lab = np.asarray(labels)
    if c.shape != lab.shape or c.ndim != 1:
        raise ClusteringInputError(f"clusters {c.shape} and labels {lab.shape} must be 1-D of equal length")
    m = np.ones(c.shape, bool) if mask is None else np.asarray(mask, bool)
    if m.shape != c.shape:
        raise ClusteringInputError(f"mask {m.shape} must match clusters {c.shape}")
    m = m & (lab > 0)
    if not m.any():
        raise ClusteringInputError("matched_miou: no samples with a class (label > 0) inside the mask")
    c = c[m].astype(np.int64)
    lab = lab[m].astype(np.int64)
    classes, li = np.unique(lab, return_inverse=True)
    class_size = np.bincount(li, minlength=classes.size)
    keep = c >= 0
    if not keep.any():
        return 0.0
    cids, ci = np.unique(c[keep], return_inverse=True)
    cluster_size = np.bincount(ci, minlength=cids.size)
    inter = np.bincount(li[keep] * cids.size + ci, minlength=classes.size * cids.size)
    inter = inter.reshape(classes.size, cids.size).astype(np.float64)
    iou = inter / (class_size[:, None] + cluster_size[None, :] - inter)
    r, s = linear_sum_assignment(iou, maximize=True)
    return float(iou[r, s].sum() / classes.size)


def same_partition(a: np.ndarray, b: np.ndarray) -> bool:
    """True when two labelings are the same partition up to renaming, with noise (-1) kept as noise."""
    a = np.asarray(a)
    b = np.asarray(b)
    if a.shape != b.shape:
        return False
    if not np.array_equal(a < 0, b < 0):
        return False
    k = a >= 0
    pairs = np.unique(np.stack([a[k], b[k]], 1), axis=0)
    return len(np.unique(pairs[:, 0])) == len(pairs) == len(np.unique(pairs[:, 1]))


# --------------------------------------------------------------------------------------------- HDBSCAN
def _labels_from_tree(slt: np.ndarray, min_cluster_size: int) -> np.ndarray:
    """EoM selection on a single-linkage tree with hdbscan's own ``condense_tree``/``get_clusters``."""
    from hdbscan._hdbscan_tree import compute_stability, condense_tree, get_clusters

    condensed = condense_tree(slt, int(min_cluster_size))
    stability = compute_stability(condensed)
    labels, _, _ = get_clusters(condensed, stability, "eom", False, False, 0.0, 0, float("inf"))
    return np.asarray(labels, dtype=np.int64)


def _single_linkage_from_mst(a: np.ndarray, b: np.ndarray, w: np.ndarray) -> np.ndarray:
    """scipy-format single-linkage tree from MST edges (what ``hdbscan._hdbscan_linkage.label`` does
    after sorting, but ~10x faster: hdbscan's union-find indexes a numpy array per step)."""
    order = np.argsort(w, kind="stable")
    a, b, w = a[order], b[order], w[order]
    n = a.size + 1
    parent = list(range(2 * n - 1))
    size = [1] * n + [0] * (n - 1)
    ra = np.empty(n - 1, dtype=np.int64)
    rb = np.empty(n - 1, dtype=np.int64)
    rs = np.empty(n - 1, dtype=np.int64)
    al, bl = a.tolist(), b.tolist()
    for k in range(n - 1):
        x = al[k]
        while parent[x] != x:
            parent[x] = parent[parent[x]]
            x = parent[x]
        y = bl[k]
        while parent[y] != y:
            parent[y] = parent[parent[y]]
            y = parent[y]
        new = n + k
        parent[x] = new
        parent[y] = new
        sz = size[x] + size[y]
        size[new] = sz
        ra[k], rb[k], rs[k] = x, y, sz
    return np.stack([ra.astype(np.float64), rb.astype(np.float64), w, rs.astype(np.float64)], 1)


def _prim_mst(mr: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Prim's MST on a dense matrix with hdbscan's ``mst_linkage_core`` tie-breaking (strict updates,
    first minimum), vectorised per step. MST ties are a genuine ambiguity of HDBSCAN; matching its order
    makes the complete fast path reproduce hdbscan's labels exactly, ties included."""
    n = mr.shape[0]
    in_tree = np.zeros(n, dtype=bool)
    cur_d = np.full(n, np.finfo(np.float64).max)
    cur_s = np.zeros(n, dtype=np.int64)
    a = np.empty(n - 1, dtype=np.int64)
    b = np.empty(n - 1, dtype=np.int64)
    w = np.empty(n - 1, dtype=np.float64)
    current = 0
    for i in range(n - 1):
        in_tree[current] = True
        row = mr[current]
        upd = (row < cur_d) & ~in_tree
        cur_d[upd] = row[upd]
        cur_s[upd] = current
        masked = np.where(in_tree, np.inf, cur_d)
        new = int(np.argmin(masked))
        a[i], b[i], w[i] = cur_s[new], new, cur_d[new]
        current = new
    return a, b, w


def _pointer_jump(nxt: np.ndarray) -> np.ndarray:
    """Follow ``nxt`` to its fixed points (log-depth doubling)."""
    while True:
        nn = nxt[nxt]
        if np.array_equal(nn, nxt):
            return nxt
        nxt = nn


def _eom_labels(slt: np.ndarray, min_cluster_size: int) -> np.ndarray:
    """HDBSCAN condensed tree + excess-of-mass selection + labelling, vectorised.

    Same semantics as hdbscan 0.8.44 ``condense_tree`` -> ``compute_stability`` -> ``get_clusters``
    (eom, allow_single_cluster=False, no epsilon): a node whose two children both have
    ``>= min_cluster_size`` points splits into two clusters; points of a smaller child leave their
    cluster at the parent's lambda = 1/distance; the EoM pass runs bottom-up with hdbscan's float32
    subtree sums. Cluster ids are numbered differently (the partition is the same).
    """
    mcs = int(min_cluster_size)
    n = slt.shape[0] + 1
    root = 2 * n - 2
    left = slt[:, 0].astype(np.int64)
    right = slt[:, 1].astype(np.int64)
    dist = slt[:, 2]
    with np.errstate(divide="ignore"):
        lam_node = np.where(dist > 0, 1.0 / np.where(dist > 0, dist, 1.0), np.inf)  # lambda of node n + k
    size = np.ones(2 * n - 1, dtype=np.int64)
    size[n:] = slt[:, 3].astype(np.int64)
    parent = np.full(2 * n - 1, root, dtype=np.int64)
    internal = np.arange(n, 2 * n - 1)
    parent[left] = internal
    parent[right] = internal
    big = size >= mcs
    big[root] = True
    split = big[left] & big[right]  # per internal node
    new_cluster = np.zeros(2 * n - 1, dtype=bool)
    new_cluster[left[split]] = True
    new_cluster[right[split]] = True
    # condensed ids: root = n, new clusters n+1.. in descending hierarchy id (topological: parents first)
    nodes_new = np.flatnonzero(new_cluster)[::-1]
    cid = np.full(2 * n - 1, -1, dtype=np.int64)
    cid[root] = n
    cid[nodes_new] = n + 1 + np.arange(nodes_new.size)
    # big nodes inherit the id of their nearest new-cluster ancestor-or-self
    anc = np.where(new_cluster | (np.arange(2 * n - 1) == root), np.arange(2 * n - 1), parent)
    anc[~big] = np.arange(2 * n - 1)[~big]
    anc = _pointer_jump(anc)
    label_of = cid[anc]  # valid for big nodes
    # points: the highest small ancestor-or-self s(p); they leave at parent(s(p))
    small = ~big
    up = np.where(small & small[parent], parent, np.arange(2 * n - 1))
    up[root] = root
    up = _pointer_jump(up)
    fall = parent[up[:n]]  # big node (or root) where point p leaves
    p_parent = label_of[fall]
    p_lambda = lam_node[fall - n]
    # cluster rows: each new cluster c (hierarchy node) is child of label_of[parent[c]] at lam of parent
    c_parent = label_of[parent[nodes_new]]
    c_child = cid[nodes_new]
    c_lambda = lam_node[parent[nodes_new] - n]
    c_size = size[nodes_new]
    n_cl = nodes_new.size + 1
    # stability: sum over rows with parent c of (lambda - birth(c)) * child_size
    birth = np.zeros(n_cl)
    birth[c_child - n] = c_lambda
    with np.errstate(invalid="ignore"):
        contrib_p = p_lambda - birth[p_parent - n]
        contrib_c = (c_lambda - birth[c_parent - n]) * c_size
    stability = np.bincount(p_parent - n, weights=contrib_p, minlength=n_cl)
    stability += np.bincount(c_parent - n, weights=contrib_c, minlength=n_cl)
    if n_cl == 1:
        return np.full(n, -1, dtype=np.int64)
    # EoM bottom-up (descending id), hdbscan's float32 subtree sums
    par_cl = np.full(n_cl, -1, dtype=np.int64)
    par_cl[c_child - n] = c_parent - n
    order = np.argsort(c_parent - n, kind="stable")
    kids_p = (c_parent - n)[order]
    kids_c = (c_child - n)[order]
    starts = np.searchsorted(kids_p, np.arange(n_cl + 1))
    stab = stability.tolist()
    keep = [False] * n_cl
    kc = kids_c.tolist()
    st = starts.tolist()
    f32 = np.float32
    for c in range(n_cl - 1, 0, -1):
        sub = f32(0.0)
        for j in range(st[c], st[c + 1]):
            sub = f32(float(sub) + stab[kc[j]])
        if float(sub) > stab[c]:
            stab[c] = float(sub)
        else:
            keep[c] = True
    keep_arr = np.array(keep)
    # selected = kept with no kept proper ancestor below the root (top-down: ids ascending)
    selected = keep_arr.copy()
    blocked = np.zeros(n_cl, dtype=bool)
    pc = par_cl.tolist()
    for c in range(1, n_cl):
        p = pc[c]
        if p > 0 and (blocked[p] or keep_arr[p]):
            blocked[c] = True
            selected[c] = False
    # point label: nearest selected ancestor-or-self of its leaving cluster; root -> noise
    hop = np.where(selected, np.arange(n_cl), np.maximum(par_cl, 0))
    hop[0] = 0
    top = _pointer_jump(hop)
    cl_top = top[p_parent - n]
    sel_ids = np.flatnonzero(selected)
    remap = np.full(n_cl, -1, dtype=np.int64)
    remap[sel_ids] = np.arange(sel_ids.size)
    out = remap[cl_top]
    out[cl_top == 0] = -1
    return out


def _plain_hdbscan(descs: Mapping[str, np.ndarray], fused: FusedDistance, min_cluster_size: int,
                   min_samples: int) -> np.ndarray:
    """The reference: dense fused matrix + ``hdbscan.HDBSCAN(metric="precomputed")`` from scratch."""
    import hdbscan

    d = fused.pairwise(descs)
    model = hdbscan.HDBSCAN(min_cluster_size=int(min_cluster_size), min_samples=int(min_samples),
                            metric="precomputed", cluster_selection_method="eom")
    return np.asarray(model.fit(d).labels_, dtype=np.int64)


class FusedGraph:
    """Per-scene sparse candidate graph of the fused distance; HDBSCAN hierarchies for any weights.

    ``n_neighbors``: neighbours per *anchor* fusion (each single descriptor and the uniform fusion);
    the candidate set of a sample is their union (exact per-descriptor distances on every candidate
    edge). ``None`` or ``>= n - 1``: the complete graph, i.e. exact HDBSCAN.
    """

    def __init__(self, descs: Mapping[str, np.ndarray], alphas: Mapping[str, float],
                 n_neighbors: int | None = 16, link_points: int = 256, seed: int = 0,
                 candidate_dims: int | None = None, exact_ties: bool = True,
                 progress: Callable[[str], None] | None = None) -> None:
        self.descs = _check_descs(descs)
        self.names = list(self.descs)
        if set(alphas) != set(self.names):
            raise ClusteringInputError(f"alphas {sorted(alphas)} do not match descriptors {self.names}")
        self.alphas = np.array([float(alphas[k]) for k in self.names])
        self.n = next(iter(self.descs.values())).shape[0]
        if self.n < 2:
            raise ClusteringInputError(f"need at least 2 samples to cluster, got {self.n}")
        self.complete = n_neighbors is None or n_neighbors >= self.n - 1
        if not self.complete and n_neighbors < 1:
            raise ClusteringInputError(f"n_neighbors must be >= 1, got {n_neighbors}")
        self.n_neighbors = self.n - 1 if self.complete else int(n_neighbors)
        self._log = progress or (lambda s: None)
        self.candidate_dims = candidate_dims
        self.exact_ties = exact_ties
        t0 = time.perf_counter()
        if self.complete:
            self._build_complete()
        else:
            self._build_knn()
        self._finish_edges(link_points, seed)
        self.build_seconds = time.perf_counter() - t0

    # -- construction ----------------------------------------------------------------------------
    def _build_complete(self) -> None:
        n, nd = self.n, len(self.names)
        full = np.empty((nd, n, n), dtype=np.float64)
        for d, k in enumerate(self.names):
            for r0, r1, blk in _iter_self_blocks(self.descs[k]):
                full[d, r0:r1, r0:] = blk
                full[d, r0:, r0:r1] = blk.T
        off = ~np.eye(n, dtype=bool)
        self.cand_idx = np.broadcast_to(np.arange(n), (n, n))[off].reshape(n, n - 1).astype(np.int64)
        self.cand_d = np.ascontiguousarray(full[:, off].reshape(nd, n, n - 1))
        self.cand_valid = np.ones((n, n - 1), dtype=bool)

    def _build_knn(self) -> None:
        """Blocked exact kNN per anchor fusion (torch addmm + topk), union per row (no distances yet)."""
        import torch

        n, nd, k = self.n, len(self.names), self.n_neighbors
        xs = [torch.from_numpy(_project(self.descs[name], self.candidate_dims)) for name in self.names]
        norms = [(x * x).sum(1) for x in xs]
        n_anchor = nd + (1 if nd > 1 else 0)
        block = max(64, min(1024, (1 << 24) // max(n, 1)))
        idx = np.empty((n, n_anchor * k), dtype=np.int64)
        centre = torch.from_numpy((self.alphas / nd).astype(np.float32))
        with torch.no_grad():
            for r0 in range(0, n, block):
                r1 = min(n, r0 + block)
                acc = None
                for d, (x, nx) in enumerate(zip(xs, norms)):
                    # ||x_j||^2 - 2 x_i.x_j orders row i like the distance (||x_i||^2 is constant per row)
                    s = torch.addmm(nx[None, :], x[r0:r1], x.T, beta=1.0, alpha=-2.0)
                    s[:, r0:r1].fill_diagonal_(float("inf"))
                    idx[r0:r1, d * k:(d + 1) * k] = torch.topk(s, k, dim=1, largest=False, sorted=False).indices.numpy()
                    if nd > 1:  # uniform-fusion anchor: sum of alpha-scaled unsquared distances
                        s.add_(nx[r0:r1, None]).clamp_(min=0).sqrt_().mul_(centre[d])
                        acc = s if acc is None else acc.add_(s)
                if nd > 1:
                    idx[r0:r1, nd * k:] = torch.topk(acc, k, dim=1, largest=False, sorted=False).indices.numpy()
                self._log(f"knn {r1}/{n}")
        idx.sort(axis=1)
        valid = np.ones(idx.shape, dtype=bool)
        valid[:, 1:] = idx[:, 1:] != idx[:, :-1]
        order = np.argsort(~valid, axis=1, kind="stable")  # valid entries first, trim all-invalid columns
        idx = np.take_along_axis(idx, order, 1)
        valid = np.take_along_axis(valid, order, 1)
        width = int(valid.sum(1).max())
        idx, valid = idx[:, :width], valid[:, :width]
        idx[~valid] = np.broadcast_to(np.arange(n)[:, None], idx.shape)[~valid]  # padding -> self, masked
        self.cand_idx, self.cand_valid, self.cand_d = idx, valid, None

    def _finish_edges(self, link_points: int, seed: int) -> None:
        """Unique undirected edges (i < j) in CSR order with exact per-descriptor distances, plus edges
        that make the graph connected; per-row candidate distances looked up from the edges."""
        n, nd = self.n, len(self.names)
        rows = np.broadcast_to(np.arange(n)[:, None], self.cand_idx.shape)
        i = rows[self.cand_valid]
        j = self.cand_idx[self.cand_valid]
        lo, hi = np.minimum(i, j), np.maximum(i, j)
        key, first = np.unique(lo * n + hi, return_index=True)
        ei, ej = lo[first], hi[first]
        if self.cand_d is not None:  # complete graph: distances from the shared dense blocks
            ed = self.cand_d[:, self.cand_valid][:, first]
        else:
            ed = np.stack([_pair_distances(self.descs[k], ei, ej) for k in self.names])
        self.n_link_edges = 0
        self.n_components = int(connected_components(
            csr_matrix((np.ones(ei.size), (ei, ej)), shape=(n, n)), directed=False)[0])
        self.link_i = self.link_j = np.zeros(0, dtype=np.int64)
        if self.n_components > 1:
            li, lj, ld = self._link_components(ei, ej, link_points, seed)
            llo, lhi = np.minimum(li, lj), np.maximum(li, lj)
            lkey, lfirst = np.unique(llo * n + lhi, return_index=True)
            new = ~np.isin(lkey, key)
            self.link_i, self.link_j = llo[lfirst][new], lhi[lfirst][new]
            self.n_link_edges = int(new.sum())
            ei = np.concatenate([ei, self.link_i])
            ej = np.concatenate([ej, self.link_j])
            ed = np.concatenate([ed, ld[:, lfirst][:, new]], axis=1)
            order = np.argsort(ei * n + ej, kind="stable")
            ei, ej, ed = ei[order], ej[order], ed[:, order]
        self.edge_i, self.edge_j, self.edge_d = ei, ej, np.ascontiguousarray(ed)
        self.edge_key = ei * n + ej  # sorted: CSR order
        self.indptr = np.searchsorted(ei, np.arange(n + 1)).astype(np.int64)
        self.n_edges = ei.size
        if self.cand_d is None:
            pos = np.searchsorted(self.edge_key, lo * n + hi)
            cand_d = np.zeros((nd,) + self.cand_idx.shape, dtype=np.float64)
            for d in range(nd):
                cand_d[d][self.cand_valid] = self.edge_d[d][pos]
            self.cand_d = cand_d

    def _link_components(self, ei: np.ndarray, ej: np.ndarray, link_points: int,
                         seed: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Connect the candidate graph: from up to ``link_points`` points of each component, add edges to
        their nearest points outside it (under every anchor fusion); repeat until connected."""
        n, nd = self.n, len(self.names)
        rng = np.random.default_rng(seed)
        anchors = [np.eye(nd)[d] * self.alphas for d in range(nd)] + ([self.alphas / nd] if nd > 1 else [])
        norms = {k: _sqnorm64(x) for k, x in self.descs.items()}
        li: list[np.ndarray] = []
        lj: list[np.ndarray] = []
        gi, gj = ei, ej
        for _ in range(64):
            ncomp, comp = connected_components(csr_matrix((np.ones(gi.size), (gi, gj)), shape=(n, n)),
                                               directed=False)
            if ncomp == 1:
                break
            self._log(f"linking {ncomp} components")
            new_i, new_j = [], []
            for c in range(ncomp):
                members = np.flatnonzero(comp == c)
                outside = np.flatnonzero(comp != c)
                q = members if members.size <= link_points else np.sort(
                    rng.choice(members, link_points, replace=False))
                kk = min(3, outside.size)
                for q0 in range(0, q.size, _BLOCK):
                    qb = q[q0:q0 + _BLOCK]
                    ds = [_dist_block(self.descs[k][qb], self.descs[k][outside], norms[k][qb], norms[k][outside])
                          for k in self.names]
                    for a in anchors:
                        f = sum(float(a[d]) * ds[d] for d in range(nd) if a[d] != 0)
                        best = np.argpartition(f, kk - 1, axis=1)[:, :kk] if kk < outside.size else \
                            np.broadcast_to(np.arange(outside.size), (qb.size, outside.size))
                        new_i.append(np.repeat(qb, best.shape[1]))
                        new_j.append(outside[best.ravel()])
            ni, nj = np.concatenate(new_i), np.concatenate(new_j)
            li.append(ni)
            lj.append(nj)
            gi, gj = np.concatenate([gi, ni]), np.concatenate([gj, nj])
        i, j = np.concatenate(li), np.concatenate(lj)
        ld = np.stack([_pair_distances(self.descs[k], i, j) for k in self.names])
        return i, j, ld

    # -- per call --------------------------------------------------------------------------------
    def _coef(self, weights: Mapping[str, float] | Sequence[float] | np.ndarray) -> np.ndarray:
        if isinstance(weights, Mapping):
            if set(weights) != set(self.names):
                raise ClusteringInputError(f"weights {sorted(weights)} do not match descriptors {self.names}")
            w = np.array([float(weights[k]) for k in self.names])
        else:
            w = np.asarray(weights, dtype=np.float64)
        if w.shape != (len(self.names),) or (w < 0).any() or abs(w.sum() - 1) > 1e-6:
            raise ClusteringInputError(f"weights must be {len(self.names)} values >= 0 summing to 1, got {w}")
        return w * self.alphas

    def _row_fused(self, coef: np.ndarray) -> np.ndarray:
        """Fused distance to every candidate of every row (inf on padding)."""
        f = np.multiply(self.cand_d[0], coef[0])
        for d in range(1, coef.size):  # same accumulation order as FusedDistance.pairwise
            f += coef[d] * self.cand_d[d]
        f[~self.cand_valid] = np.inf
        return f

    def core_distances(self, coef: np.ndarray, min_samples: int, rows: np.ndarray | None = None) -> np.ndarray:
        """Distance to the ``min_samples``-th nearest other sample (hdbscan's convention)."""
        m = max(1, min(int(min_samples), self.n - 1))
        f = self._row_fused(coef) if rows is None else rows
        if m > f.shape[1]:
            return np.full(self.n, np.inf)
        return np.partition(f, m - 1, axis=1)[:, m - 1]

    def single_linkage(self, weights, min_samples: int, mst_neighbors: int | None = None) -> np.ndarray:
        """Single-linkage tree (scipy format, as hdbscan's ``label``) of the mutual-reachability MST.

        ``mst_neighbors``: build the MST only from each sample's ``mst_neighbors`` fused-nearest candidates
        (plus the linking edges; if that graph falls apart, every candidate edge between its pieces is
        added) -- about ``K / mst_neighbors`` times fewer edges to sort. ``None``: all candidate edges.
        """
        coef = self._coef(weights)
        n = self.n
        rows = self._row_fused(coef)
        core = self.core_distances(coef, min_samples, rows=rows)
        tiny = np.nextafter(0.0, 1.0)  # scipy drops zero-weight edges; 0 -> tiny keeps them (and is undone)
        if self.complete and self.exact_ties:
            a, b, w = _prim_mst(self._dense_mr(rows, core))
            order = np.argsort(w)  # hdbscan's (default-kind) sort of its Prim edges; ties keep that order
            return _single_linkage_from_mst(a[order], b[order], w[order])
        if mst_neighbors is None or self.complete or mst_neighbors >= rows.shape[1]:
            f = coef[0] * self.edge_d[0]
            for d in range(1, coef.size):
                f = f + coef[d] * self.edge_d[d]
            mr = np.maximum(np.maximum(f, core[self.edge_i]), core[self.edge_j])
            mr[mr == 0] = tiny
            g = csr_matrix((mr, self.edge_j, self.indptr), shape=(n, n))
            mst = minimum_spanning_tree(g, overwrite=True).tocoo()
        else:
            m = int(mst_neighbors)
            top = np.argpartition(rows, m - 1, axis=1)[:, :m]
            fj = np.take_along_axis(rows, top, 1)
            cj = np.take_along_axis(self.cand_idx, top, 1)
            mr = np.maximum(np.maximum(fj, core[:, None]), core[cj])
            ok = np.isfinite(mr)
            ri = np.broadcast_to(np.arange(n)[:, None], cj.shape)[ok]
            ci, w = cj[ok], mr[ok]
            if self.link_i.size:
                pos = np.searchsorted(self.edge_key, self.link_i * n + self.link_j)
                lf = coef[0] * self.edge_d[0][pos]
                for d in range(1, coef.size):
                    lf = lf + coef[d] * self.edge_d[d][pos]
                ri = np.concatenate([ri, self.link_i])
                ci = np.concatenate([ci, self.link_j])
                w = np.concatenate([w, np.maximum(np.maximum(lf, core[self.link_i]), core[self.link_j])])
            mst = self._mst_coo(ri, ci, w, tiny)
            if mst.row.size < n - 1:  # the restricted graph fell apart: add all candidate edges between pieces
                _, comp = connected_components(mst, directed=False)
                cross = comp[self.edge_i] != comp[self.edge_j]
                ei, ej = self.edge_i[cross], self.edge_j[cross]
                pos = np.flatnonzero(cross)
                f = coef[0] * self.edge_d[0][pos]
                for d in range(1, coef.size):
                    f = f + coef[d] * self.edge_d[d][pos]
                wc = np.maximum(np.maximum(f, core[ei]), core[ej])
                mdata = np.where(mst.data == tiny, 0.0, mst.data)
                mst = self._mst_coo(np.concatenate([mst.row, ei]), np.concatenate([mst.col, ej]),
                                    np.concatenate([mdata, wc]), tiny)
        if mst.row.size != n - 1:
            raise RuntimeError(f"mutual-reachability graph is not connected ({mst.row.size} MST edges for {n})")
        w = np.where(mst.data == tiny, 0.0, mst.data)
        return _single_linkage_from_mst(mst.row.astype(np.int64), mst.col.astype(np.int64), w)

    def _dense_mr(self, rows: np.ndarray, core: np.ndarray) -> np.ndarray:
        """Dense mutual-reachability matrix of the complete graph (diagonal: the core distance)."""
        n = self.n
        full = np.empty((n, n), dtype=np.float64)
        off = ~np.eye(n, dtype=bool)
        full[off] = rows.ravel()
        full[np.arange(n), np.arange(n)] = 0.0
        np.maximum(full, core[None, :], out=full)
        np.maximum(full, core[:, None], out=full)
        return full

    def _mst_coo(self, ri: np.ndarray, ci: np.ndarray, w: np.ndarray, tiny: float):
        """MST of an edge list (duplicates of an undirected edge carry equal weights; keep one)."""
        n = self.n
        lo, hi = np.minimum(ri, ci), np.maximum(ri, ci)
        key, first = np.unique(lo * n + hi, return_index=True)
        w = w[first].copy()
        w[w == 0] = tiny
        g = csr_matrix((w, hi[first], np.searchsorted(lo[first], np.arange(n + 1))), shape=(n, n))
        return minimum_spanning_tree(g, overwrite=True).tocoo()

    def cluster(self, weights, min_cluster_size: int, min_samples: int,
                mst_neighbors: int | None = None) -> np.ndarray:
        """HDBSCAN (EoM) labels, ``-1`` = noise."""
        return _eom_labels(self.single_linkage(weights, min_samples, mst_neighbors), min_cluster_size)


def cluster_once(descs: Mapping[str, np.ndarray], alphas: Mapping[str, float], weights: Mapping[str, float],
                 min_cluster_size: int, min_samples: int, fast: bool = True,
                 n_neighbors: int | None = 16, mst_neighbors: int | None = 10) -> np.ndarray:
    """HDBSCAN (EoM) labels (``-1`` noise) on the fused distance; ``fast=False`` is plain hdbscan.

    ``n_neighbors=None`` (or ``>= n - 1``) makes the fast path exact (complete candidate graph)."""
    descs = _check_descs(descs)
    n = next(iter(descs.values())).shape[0]
    _check_params(n, min_cluster_size, min_samples)
    fused = FusedDistance(dict(alphas), dict(weights))
    if not fast:
        return _plain_hdbscan(descs, fused, min_cluster_size, min_samples)
    graph = FusedGraph(descs, fused.alphas, n_neighbors=n_neighbors)
    return graph.cluster(fused.weights, min_cluster_size, min_samples, mst_neighbors)


def _check_params(n: int, min_cluster_size: int, min_samples: int) -> None:
    if n < 3:
        raise ClusteringInputError(f"too few samples to cluster: {n} (need >= 3)")
    if int(min_cluster_size) < 2:
        raise ClusteringInputError(f"min_cluster_size must be >= 2, got {min_cluster_size}")
    if int(min_samples) < 1:
        raise ClusteringInputError(f"min_samples must be >= 1, got {min_samples}")


# --------------------------------------------------------------------------------------------- search
def _gp_estimator(space, n_restarts: int):
    from skopt.utils import cook_estimator

    return cook_estimator("GP", space=space, n_restarts_optimizer=n_restarts)


def _frozen_gp(model):
    """A GP with the hyper-parameters of a fitted ``model`` and no hyper-parameter optimisation.

    Refitting then only costs a Cholesky; used between full refits (``gp_refit_every``)."""
    from skopt.learning import GaussianProcessRegressor
    from skopt.learning.gaussian_process.gpr import _param_for_white_kernel_in_Sum
    from skopt.learning.gaussian_process.kernels import WhiteKernel

    kernel = copy.deepcopy(model.kernel_)
    present, param = _param_for_white_kernel_in_Sum(kernel)
    if present and model.noise_ is not None:
        kernel.set_params(**{param: WhiteKernel(noise_level=float(model.noise_), noise_level_bounds="fixed")})
    return GaussianProcessRegressor(kernel=kernel, normalize_y=True, noise="gaussian", optimizer=None)


@dataclass
class ClusterSearch:
    """GP search (scikit-optimize) of HDBSCAN parameters and descriptor weights (paper Eq. 2).

    Search space: ``min_cluster_size`` and ``min_samples`` (integers, inclusive ranges) and
    ``n_desc - 1`` unit coordinates mapped onto the weight simplex (:func:`simplex_from_unit`).
    Objective: :func:`matched_miou` of the clusters with ``labels`` over ``confident`` samples.

    Speed (``fast=True``): one :class:`FusedGraph` per scene, single-linkage trees cached per
    (weights quantised to ``weight_step``, min_samples), labels per min_cluster_size from the cached
    tree. Optimiser: ``skopt.Optimizer`` ask/tell (what ``gp_minimize`` runs inside, same GP
    ``cook_estimator("GP")``) with the GP hyper-parameters re-optimised every ``gp_refit_every`` calls
    (frozen in between: a refit is then one Cholesky), EI maximised over ``n_points`` random samples,
    single-threaded BLAS for the tiny GP matrices (threaded BLAS under contention was 4x slower).
    ``Optimizer.ask(n_points=k)`` batches were not used: skopt's constant liar refits the GP once per
    lie, so a batch costs as many fits as sequential asks.
    """

    n_calls: int = 200
    min_cluster_size: tuple[int, int] = (2, 100)
    min_samples: tuple[int, int] = (1, 5)
    seed: int = 0
    n_neighbors: int | None = 16
    mst_neighbors: int | None = 10
    final_mst_neighbors: int | None = None
    trace_csv: str | os.PathLike | None = None
    progress: Callable[[int, int, float], None] | None = None
    fast: bool = True
    quantile: float = 0.9
    max_pairs: int = 200_000
    alphas: dict[str, float] | None = None
    weight_step: float = 0.01
    n_initial_points: int = 10
    acq_func: str = "EI"
    acq_optimizer: str = "sampling"
    n_points: int = 1000
    gp_restarts: int = 0
    gp_refit_every: int = 10
    cache_size: int = 48
    fixed_weights: dict[str, float] | None = None
    select_tolerance: float = 0.0
    trace_: list[dict] = field(default_factory=list, init=False, repr=False)

    # -- public --------------------------------------------------------------------------------------
    def fit(self, descs: Mapping[str, np.ndarray], confident: np.ndarray, labels: np.ndarray) -> ClusterSearch:
        """Search the parameters; sets ``best_params_``, ``weights_``, ``alphas_``, ``labels_``, ``trace_``,
        ``best_objective_`` (of the search), ``final_objective_`` (of ``labels_``, clustered with
        ``final_mst_neighbors``), ``timing_`` (seconds: scales, graph, evaluations, optimiser)."""
        from skopt import Optimizer
        from skopt.space import Integer, Real
        from threadpoolctl import threadpool_limits

        t_start = time.perf_counter()
        descs = _check_descs(descs)
        self.names_ = list(descs)
        n = next(iter(descs.values())).shape[0]
        conf, lab = _check_mask_labels(confident, labels, n)
        self._mask = conf & (lab > 0)
        self._labels = lab
        lo_c, hi_c = (int(v) for v in self.min_cluster_size)
        lo_s, hi_s = (int(v) for v in self.min_samples)
        if n < max(10, 2 * lo_c):
            raise ClusteringInputError(f"too few samples for the search: {n} (need >= {max(10, 2 * lo_c)})")
        if not (2 <= lo_c <= hi_c and 1 <= lo_s <= hi_s):
            raise ClusteringInputError(
                f"bad ranges: min_cluster_size {self.min_cluster_size} (>= 2), min_samples {self.min_samples} (>= 1)")
        hi_c = min(hi_c, n - 1)
        hi_s = min(hi_s, n - 1)
        n_classes = np.unique(lab[self._mask]).size
        if n_classes == 0:
            raise ClusteringInputError("no confident samples with a class (label > 0): nothing to optimise against")
        if self.n_calls < 1:
            raise ClusteringInputError(f"n_calls must be >= 1, got {self.n_calls}")
        if not (self.select_tolerance >= 0 and math.isfinite(self.select_tolerance)):
            raise ClusteringInputError(f"select_tolerance must be finite and >= 0, got {self.select_tolerance}")
        self.alphas_ = dict(self.alphas) if self.alphas is not None else compute_scales(
            descs, conf, lab, quantile=self.quantile, max_pairs=self.max_pairs, seed=self.seed)
        t_scales = time.perf_counter() - t_start
        self._descs = descs
        self._graph = None
        t0 = time.perf_counter()
        if self.fast:
            self._graph = FusedGraph(descs, self.alphas_, n_neighbors=self.n_neighbors, seed=self.seed)
        t_graph = time.perf_counter() - t0
        self._trees: OrderedDict = OrderedDict()
        self._objectives: dict = {}

        nd = len(self.names_)
        if self.fixed_weights is not None:
            FusedDistance(self.alphas_, dict(self.fixed_weights))  # validates names, >= 0, sum 1
        free_w = self.fixed_weights is None and nd > 1
        dims = [Integer(lo_c, hi_c, name="min_cluster_size"), Integer(lo_s, hi_s, name="min_samples")]
        if free_w:
            dims += [Real(0.0, 1.0, name=f"u{i}") for i in range(nd - 1)]
        est = _gp_estimator(dims, self.gp_restarts)
        opt = Optimizer(dims, base_estimator=est, n_initial_points=self.n_initial_points,
                        acq_func=self.acq_func, acq_optimizer=self.acq_optimizer, random_state=self.seed,
                        model_queue_size=1, acq_optimizer_kwargs={"n_points": self.n_points, "n_jobs": 1})
        self.trace_ = []
        best = -np.inf
        t_eval = t_opt = 0.0
        for call in range(self.n_calls):
            t0 = time.perf_counter()
            with threadpool_limits(limits=1):  # tiny GP matrices: threaded BLAS only adds contention
                x = opt.ask()
            t_ask = time.perf_counter() - t0
            mcs, ms = int(x[0]), int(x[1])
            if free_w:
                w = _quantise_simplex(simplex_from_unit(x[2:]), self.weight_step)
            elif self.fixed_weights is not None:
                w = np.array([float(self.fixed_weights[k]) for k in self.names_])
            else:
                w = np.ones(1)
            t0 = time.perf_counter()
            obj, info = self._evaluate(w, mcs, ms)
            sec = time.perf_counter() - t0
            t_eval += sec
            t0 = time.perf_counter()
            told = call + 1
            if told >= self.n_initial_points and self.gp_refit_every > 1:
                full = (told - self.n_initial_points) % self.gp_refit_every == 0
                opt.base_estimator_ = est if full or not opt.models else _frozen_gp(opt.models[-1])
            with threadpool_limits(limits=1):
                opt.tell(list(x), -obj)
            t_tell = time.perf_counter() - t0
            t_opt += t_ask + t_tell
            best = max(best, obj)
            row = {"call": call, "min_cluster_size": mcs, "min_samples": ms}
            row.update({f"w_{k}": float(w[i]) for i, k in enumerate(self.names_)})
            row.update({"objective": obj, "best": best, "seconds": sec, "opt_seconds": t_ask + t_tell, **info})
            self.trace_.append(row)
            if self.progress is not None:
                self.progress(call + 1, self.n_calls, best)
            if self.trace_csv is not None and ((call + 1) % 20 == 0 or call + 1 == self.n_calls):
                _write_csv(self.trace_, self.trace_csv)
        objs = np.array([r["objective"] for r in self.trace_])
        i_best = int(np.argmax(objs))
        if self.select_tolerance > 0:
            # beyond the paper: among calls within the tolerance of the best objective, the coarsest
            # clustering (fewest clusters, then the higher objective). The objective only sees confident
            # samples: settings that split uncertain objects into many small clusters cost it nothing.
            near = np.flatnonzero(objs >= objs[i_best] - self.select_tolerance)
            i_best = int(min(near, key=lambda i: (self.trace_[i]["n_clusters"], -objs[i], i)))
        rb = self.trace_[i_best]
        self.selected_call_ = i_best
        self.best_objective_ = float(rb["objective"])
        self.best_params_ = {"min_cluster_size": rb["min_cluster_size"], "min_samples": rb["min_samples"]}
        self.weights_ = {k: rb[f"w_{k}"] for k in self.names_}
        wb = np.array([self.weights_[k] for k in self.names_])
        if self.fast and self.final_mst_neighbors != self.mst_neighbors:
            # the final clustering uses every candidate edge (closer to plain hdbscan than the search's
            # restricted MST: bench ARI ~0.999 vs ~0.93 at 5k); one extra tree, ~0.5 s at 20k
            slt = self._graph.single_linkage(wb, rb["min_samples"], self.final_mst_neighbors)
            self.labels_ = _eom_labels(slt, rb["min_cluster_size"])
        else:
            self.labels_ = self._cluster(wb, rb["min_cluster_size"], rb["min_samples"])
        self.final_objective_ = matched_miou(self.labels_, self._labels, self._mask)
        self.fused_ = FusedDistance(self.alphas_, self.weights_)
        self.timing_ = {"scales": t_scales, "graph": t_graph, "evaluations": t_eval, "optimiser": t_opt,
                        "total": time.perf_counter() - t_start}
        del self._descs, self._graph, self._trees
        return self

    def objective(self, clusters: np.ndarray) -> float:
        """The search objective for an arbitrary labelling of the fitted samples."""
        return matched_miou(clusters, self._labels, self._mask)

    # -- internals -----------------------------------------------------------------------------------
    def _cluster(self, w: np.ndarray, mcs: int, ms: int) -> np.ndarray:
        if not self.fast:
            return _plain_hdbscan(self._descs, FusedDistance(self.alphas_, dict(zip(self.names_, w))), mcs, ms)
        key = (tuple(np.round(w, 12)), ms)
        slt = self._trees.get(key)
        if slt is None:
            slt = self._graph.single_linkage(w, ms, self.mst_neighbors)
            self._trees[key] = slt
            if len(self._trees) > self.cache_size:
                self._trees.popitem(last=False)
        else:
            self._trees.move_to_end(key)
        return _eom_labels(slt, mcs)

    def _evaluate(self, w: np.ndarray, mcs: int, ms: int) -> tuple[float, dict]:
        key = (tuple(np.round(w, 12)), ms, mcs)
        if key in self._objectives:
            obj, info = self._objectives[key]
            return obj, {**info, "cached": True}
        cached_tree = (tuple(np.round(w, 12)), ms) in self._trees
        lab = self._cluster(w, mcs, ms)
        obj = matched_miou(lab, self._labels, self._mask)
        info = {"n_clusters": int(lab.max() + 1), "noise_fraction": float((lab < 0).mean()),
                "cached": bool(cached_tree)}
        self._objectives[key] = (obj, info)
        return obj, info


def _write_csv(rows: list[dict], path: str | os.PathLike) -> None:
    """Atomic CSV write (temp file in the same folder + ``os.replace``)."""
    from scim_ros.data.atomic import atomic_write

    def write(fh: typing.IO[str]) -> None:
        w = csv.DictWriter(fh, fieldnames=list(rows[0]))
        w.writeheader()
        w.writerows(rows)

    atomic_write(path, write, suffix=".csv", newline="")


# --------------------------------------------------------------------------------------------- assignment
def assign_nearest(query: Mapping[str, np.ndarray], samples: Mapping[str, np.ndarray], sample_labels: np.ndarray,
                   weights: Mapping[str, float], alphas: Mapping[str, float], batch: int = 2048,
                   max_block_elems: int = 1 << 23, include_noise: bool = True,
                   dtype: type = np.float32) -> np.ndarray:
    """Label of the nearest sample under the fused distance (exact search over all samples).

    The fused distance is a sum of *unsquared* Euclidean distances, so each descriptor's distance block
    is computed, square-rooted, scaled and summed before the argmin (no per-cluster index, no squared
    shortcuts). Blocked over queries (``batch``) and samples so at most ``max_block_elems`` distances
    per descriptor are held. ``include_noise=True`` (paper): noise samples take part, a query whose
    nearest sample is noise gets ``-1`` (ignored later); ``False``: only clustered samples are searched.
    ``dtype=np.float64`` for bitwise-careful callers (float32 may flip exact near-ties).
    """
    fused = FusedDistance(dict(alphas), dict(weights))
    samples = _check_descs(samples, "samples")
    if set(samples) != set(fused.names):
        raise ClusteringInputError(f"samples have descriptors {sorted(samples)}, expected {fused.names}")
    n = next(iter(samples.values())).shape[0]
    lab = np.asarray(sample_labels)
    if lab.shape != (n,):
        raise ClusteringInputError(f"sample_labels must have shape ({n},), got {lab.shape} (mismatched lengths)")
    query = _check_descs(query, "query")
    if set(query) != set(fused.names):
        raise ClusteringInputError(f"query has descriptors {sorted(query)}, expected {fused.names}")
    for k in fused.names:
        if query[k].shape[1] != samples[k].shape[1]:
            raise ClusteringInputError(
                f"query[{k!r}] has {query[k].shape[1]} dims, samples[{k!r}] {samples[k].shape[1]}")
    m = next(iter(query.values())).shape[0]
    keep = np.arange(n) if include_noise else np.flatnonzero(lab >= 0)
    out = np.full(m, -1, dtype=lab.dtype if np.issubdtype(lab.dtype, np.integer) else np.int64)
    if m == 0 or keep.size == 0:
        return out
    coef = {k: dtype(v) for k, v in fused.coefficients.items()}
    sx = {k: np.ascontiguousarray(samples[k][keep], dtype=dtype) for k in fused.names}
    sn = {k: np.einsum("ij,ij->i", v, v) for k, v in sx.items()}
    ns = keep.size
    sblock = min(ns, max(1, max_block_elems // max(1, min(batch, m))))
    qblock = max(1, min(batch, max_block_elems // sblock))
    for q0 in range(0, m, qblock):
        q1 = min(m, q0 + qblock)
        qx = {k: np.ascontiguousarray(query[k][q0:q1], dtype=dtype) for k in fused.names}
        qn = {k: np.einsum("ij,ij->i", v, v) for k, v in qx.items()}
        best_d = np.full(q1 - q0, np.inf, dtype=dtype)
        best_i = np.zeros(q1 - q0, dtype=np.int64)
        for s0 in range(0, ns, sblock):
            s1 = min(ns, s0 + sblock)
            acc = None
            for k in fused.names:
                g = qx[k] @ sx[k][s0:s1].T
                g *= -2
                g += qn[k][:, None]
                g += sn[k][None, s0:s1]
                np.maximum(g, 0, out=g)
                np.sqrt(g, out=g)
                g *= coef[k]
                if acc is None:
                    acc = g
                else:
                    acc += g
            j = np.argmin(acc, axis=1)
            dj = acc[np.arange(q1 - q0), j]
            better = dj < best_d
            best_d[better] = dj[better]
            best_i[better] = j[better] + s0
        out[q0:q1] = lab[keep[best_i]]
    return out


# --------------------------------------------------------------------------------------------- synthetic data
def planted_descriptors(n: int, dims: Sequence[int] = (256, 33, 24), n_classes: int = 12, n_novel: int = 3,
                        noise_fraction: float = 0.05, spread: float = 0.55, seed: int = 0) -> dict:
    """Descriptors with planted structure, for tests and benchmarks (no pipeline data needed).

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


# --------------------------------------------------------------------------------------------- plotting
def plot_trace(trace: Sequence[Mapping], path: str | os.PathLike) -> None:
    """Objective per call and best so far (the paper's optimisation figure); atomic PNG/PDF write."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    if len(trace) == 0:
        raise ClusteringInputError("plot_trace: empty trace")
    obj = np.array([float(r["objective"]) for r in trace])
    calls = np.arange(1, obj.size + 1)
    fig, ax = plt.subplots(figsize=(6, 3.2))
    ax.scatter(calls, obj, s=8, label="objective (matched mIoU)")
    ax.plot(calls, np.maximum.accumulate(obj), color="C1", label="best so far")
    ax.set_xlabel("optimisation call")
    ax.set_ylabel("mIoU vs confident predictions")
    ax.legend(loc="lower right")
    fig.tight_layout()
    path = os.fspath(path)
    folder = os.path.dirname(os.path.abspath(path))
    os.makedirs(folder, exist_ok=True)
    ext = os.path.splitext(path)[1] or ".png"
    fd, tmp = tempfile.mkstemp(prefix=".plot-", suffix=ext, dir=folder)
    os.close(fd)
    try:
        fig.savefig(tmp)
        os.replace(tmp, path)
    finally:
        plt.close(fig)
        if os.path.exists(tmp):
            os.unlink(tmp)
