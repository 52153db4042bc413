"""The per-scene sparse graph of the fused distance: HDBSCAN hierarchies for any weights, fast.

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
"""

from __future__ import annotations

import time
from collections.abc import Callable, Mapping, Sequence

import numpy as np
from scipy.sparse import coo_matrix, csr_matrix
from scipy.sparse.csgraph import connected_components, minimum_spanning_tree

from scim_ros.discovery.distance import (
    BLOCK,
    ClusteringInputError,
    FusedDistance,
    check_descs,
    dist_block,
    iter_self_blocks,
    pair_distances,
    sqnorm64,
)
from scim_ros.discovery.hdbscan import eom_labels, plain_hdbscan, prim_mst, single_linkage_from_mst

__all__ = ["FusedGraph", "Weights", "cluster_once"]

Weights = Mapping[str, float] | Sequence[float] | np.ndarray  # by descriptor name, or in the graph's name order


def _project(x: np.ndarray, dims: int | None) -> np.ndarray:
    """PCA projection to ``dims`` components (float32) for neighbour search; ``x`` itself if narrow."""
    if dims is None or x.shape[1] <= dims:
        return x
    mu = x.mean(0, dtype=np.float64)
    xc = (x - mu.astype(np.float32))
    cov = (xc.T @ xc).astype(np.float64)
    _, vec = np.linalg.eigh(cov)
    return np.ascontiguousarray(xc @ vec[:, ::-1][:, :dims].astype(np.float32))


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
        self.descs = check_descs(descs)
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
            for r0, r1, blk in iter_self_blocks(self.descs[k]):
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
            ed = np.stack([pair_distances(self.descs[k], ei, ej) for k in self.names])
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
        norms = {k: sqnorm64(x) for k, x in self.descs.items()}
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
                for q0 in range(0, q.size, BLOCK):
                    qb = q[q0:q0 + BLOCK]
                    ds = [dist_block(self.descs[k][qb], self.descs[k][outside], norms[k][qb], norms[k][outside])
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
        ld = np.stack([pair_distances(self.descs[k], i, j) for k in self.names])
        return i, j, ld

    # -- per call --------------------------------------------------------------------------------
    def _coef(self, weights: Weights) -> np.ndarray:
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

    def single_linkage(self, weights: Weights, min_samples: int, mst_neighbors: int | None = None) -> np.ndarray:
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
            a, b, w = prim_mst(self._dense_mr(rows, core))
            order = np.argsort(w)  # hdbscan's (default-kind) sort of its Prim edges; ties keep that order
            return single_linkage_from_mst(a[order], b[order], w[order])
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
        return single_linkage_from_mst(mst.row.astype(np.int64), mst.col.astype(np.int64), w)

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

    def _mst_coo(self, ri: np.ndarray, ci: np.ndarray, w: np.ndarray, tiny: float) -> coo_matrix:
        """MST of an edge list (duplicates of an undirected edge carry equal weights; keep one)."""
        n = self.n
        lo, hi = np.minimum(ri, ci), np.maximum(ri, ci)
        key, first = np.unique(lo * n + hi, return_index=True)
        w = w[first].copy()
        w[w == 0] = tiny
        g = csr_matrix((w, hi[first], np.searchsorted(lo[first], np.arange(n + 1))), shape=(n, n))
        return minimum_spanning_tree(g, overwrite=True).tocoo()

    def cluster(self, weights: Weights, min_cluster_size: int, min_samples: int,
                mst_neighbors: int | None = None) -> np.ndarray:
        """HDBSCAN (EoM) labels, ``-1`` = noise."""
        return eom_labels(self.single_linkage(weights, min_samples, mst_neighbors), min_cluster_size)


def cluster_once(descs: Mapping[str, np.ndarray], alphas: Mapping[str, float], weights: Mapping[str, float],
                 min_cluster_size: int, min_samples: int, fast: bool = True,
                 n_neighbors: int | None = 16, mst_neighbors: int | None = 10) -> np.ndarray:
    """HDBSCAN (EoM) labels (``-1`` noise) on the fused distance; ``fast=False`` is plain hdbscan.

    ``n_neighbors=None`` (or ``>= n - 1``) makes the fast path exact (complete candidate graph)."""
    descs = check_descs(descs)
    n = next(iter(descs.values())).shape[0]
    _check_params(n, min_cluster_size, min_samples)
    fused = FusedDistance(dict(alphas), dict(weights))
    if not fast:
        return plain_hdbscan(descs, fused, min_cluster_size, min_samples)
    graph = FusedGraph(descs, fused.alphas, n_neighbors=n_neighbors)
    return graph.cluster(fused.weights, min_cluster_size, min_samples, mst_neighbors)


def _check_params(n: int, min_cluster_size: int, min_samples: int) -> None:
    if n < 3:
        raise ClusteringInputError(f"too few samples to cluster: {n} (need >= 3)")
    if int(min_cluster_size) < 2:
        raise ClusteringInputError(f"min_cluster_size must be >= 2, got {min_cluster_size}")
    if int(min_samples) < 1:
        raise ClusteringInputError(f"min_samples must be >= 1, got {min_samples}")
