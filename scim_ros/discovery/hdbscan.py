"""HDBSCAN (excess of mass) from a mutual-reachability MST, vectorised, and the plain reference.

Why our own: the search condenses the same single-linkage tree for many ``min_cluster_size`` values and
builds a new tree for every (weights, min_samples); :func:`eom_labels` (condensing + EoM selection)
takes milliseconds and :func:`single_linkage_from_mst` is ~10x faster than hdbscan's union-find.
:func:`labels_from_tree` (hdbscan's own tree code) and :func:`plain_hdbscan`
(``hdbscan.HDBSCAN(metric="precomputed")`` on the dense fused matrix) are the references the fast
path is checked against.

Noise convention (ONE convention everywhere): HDBSCAN noise is label ``-1``, cluster ids are
``0..K-1``; they are numbered differently from hdbscan's, the partition is the same
(:func:`same_partition`).
"""

from __future__ import annotations

from collections.abc import Mapping

import numpy as np

from scim_ros.discovery.distance import FusedDistance

__all__ = [
    "eom_labels",
    "labels_from_tree",
    "plain_hdbscan",
    "prim_mst",
    "same_partition",
    "single_linkage_from_mst",
]


def labels_from_tree(slt: np.ndarray, min_cluster_size: int) -> np.ndarray:
    """EoM selection on a single-linkage tree with hdbscan's own ``condense_tree``/``get_clusters``."""
    from hdbscan._hdbscan_tree import compute_stability, condense_tree, get_clusters

    condensed = condense_tree(slt, int(min_cluster_size))
    stability = compute_stability(condensed)
    labels, _, _ = get_clusters(condensed, stability, "eom", False, False, 0.0, 0, float("inf"))
    return np.asarray(labels, dtype=np.int64)


def single_linkage_from_mst(a: np.ndarray, b: np.ndarray, w: np.ndarray) -> np.ndarray:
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


def prim_mst(mr: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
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


def eom_labels(slt: np.ndarray, min_cluster_size: int) -> np.ndarray:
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


def plain_hdbscan(descs: Mapping[str, np.ndarray], fused: FusedDistance, min_cluster_size: int,
                  min_samples: int) -> np.ndarray:
    """The reference: dense fused matrix + ``hdbscan.HDBSCAN(metric="precomputed")`` from scratch."""
    import hdbscan

    d = fused.pairwise(descs)
    model = hdbscan.HDBSCAN(min_cluster_size=int(min_cluster_size), min_samples=int(min_samples),
                            metric="precomputed", cluster_selection_method="eom")
    return np.asarray(model.fit(d).labels_, dtype=np.int64)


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
