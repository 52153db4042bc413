"""The fused distance of SCIM's clustering (paper step 4), its descriptor scales and the dense assignment.

The fused edge weight is ``D(i, j) = sum_d w_d * alpha_d * ||f_d(i) - f_d(j)||_2`` (unsquared Euclidean
per descriptor, ``w`` on the simplex, ``alpha_d`` such that ``P(alpha_d * d < 1) = 0.9`` over confident
same-class pairs). This module holds what every clustering module builds on: the input checks, the
blocked distance kernels (shared by the dense :class:`FusedDistance` and the sparse
:class:`~scim_ros.discovery.graph.FusedGraph` so both see bitwise identical distances), the scales
(:func:`compute_scales`) and the exact nearest-sample labelling of new observations
(:func:`assign_nearest`).
"""

from __future__ import annotations

import math
from collections.abc import Iterator, Mapping
from dataclasses import dataclass

import numpy as np

from scim_ros.errors import ClusteringInputError

__all__ = [
    "BLOCK",
    "ClusteringInputError",
    "FusedDistance",
    "assign_nearest",
    "check_descs",
    "check_mask_labels",
    "compute_scales",
    "dist_block",
    "iter_self_blocks",
    "pair_distances",
    "sqnorm64",
]

BLOCK = 512  # rows per block of dense distance computations (memory: BLOCK * n * 8 bytes per descriptor)


# --------------------------------------------------------------------------------------------- inputs
def check_descs(descs: Mapping[str, np.ndarray], name: str = "descs", n: int | None = None) -> dict[str, np.ndarray]:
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


def check_mask_labels(confident: np.ndarray, labels: np.ndarray, n: int) -> tuple[np.ndarray, np.ndarray]:
    """Validate the confidence mask and the class ids of ``n`` samples; return them as bool / int64."""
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
def sqnorm64(x: np.ndarray) -> np.ndarray:
    """Squared L2 norm of every row, accumulated in float64."""
    return np.einsum("ij,ij->i", x, x, dtype=np.float64)


def dist_block(a: np.ndarray, b: np.ndarray, na: np.ndarray, nb: np.ndarray) -> np.ndarray:
    """Euclidean distances (float64) of rows ``a`` to rows ``b`` via the Gram expansion."""
    g = a.astype(np.float64) @ b.astype(np.float64).T
    g *= -2.0
    g += na[:, None]
    g += nb[None, :]
    np.maximum(g, 0.0, out=g)
    return np.sqrt(g, out=g)


def iter_self_blocks(x: np.ndarray, block: int = BLOCK) -> Iterator[tuple[int, int, np.ndarray]]:
    """Yield ``(r0, r1, D[r0:r1, r0:])`` for the upper part of the self-distance matrix of ``x``.

    Shared by :meth:`FusedDistance.pairwise` and the complete
    :class:`~scim_ros.discovery.graph.FusedGraph` so both see bitwise
    identical distances (the diagonal is exactly 0, the matrix exactly symmetric after mirroring).
    """
    n = x.shape[0]
    nx = sqnorm64(x)
    for r0 in range(0, n, block):
        r1 = min(n, r0 + block)
        d = dist_block(x[r0:r1], x[r0:], nx[r0:r1], nx[r0:])
        d[np.arange(r1 - r0), np.arange(r1 - r0)] = 0.0
        yield r0, r1, d


def pair_distances(x: np.ndarray, i: np.ndarray, j: np.ndarray, chunk: int = 1 << 15) -> np.ndarray:
    """``||x[i] - x[j]||`` per pair from direct differences (no Gram cancellation), symmetric in (i, j)."""
    out = np.empty(i.shape[0], dtype=np.float64)
    for s in range(0, i.shape[0], chunk):
        diff = x[i[s:s + chunk]] - x[j[s:s + chunk]]
        out[s:s + chunk] = np.einsum("ij,ij->i", diff, diff)
    return np.sqrt(out, out=out)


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
        d = check_descs(d, name)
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
                for r0, r1, d in iter_self_blocks(a[k]):
                    if i == 0:
                        np.multiply(d, coef[k], out=out[r0:r1, r0:])
                    else:
                        out[r0:r1, r0:] += coef[k] * d
            for r0 in range(0, na, BLOCK):  # mirror the upper part: exact symmetry
                r1 = min(na, r0 + BLOCK)
                out[r1:, r0:r1] = out[r0:r1, r1:].T
                blk = out[r0:r1, r0:r1]
                iu = np.triu_indices(r1 - r0, 1)
                blk[iu[1], iu[0]] = blk[iu]
            return out
        b = self._check(b, "b")
        nb = next(iter(b.values())).shape[0]
        out = np.zeros((na, nb), dtype=np.float64)
        for k in self.names:
            out += coef[k] * dist_block(a[k], b[k], sqnorm64(a[k]), sqnorm64(b[k]))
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
    descs = check_descs(descs)
    n = next(iter(descs.values())).shape[0]
    conf, lab = check_mask_labels(confident, labels, n)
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
        q = float(np.quantile(pair_distances(x, i, j), quantile))
        if not q > 0:
            raise ClusteringInputError(
                f"descriptor {k!r}: the {quantile} quantile of same-class distances is 0 (identical descriptors)")
        alphas[k] = 1.0 / q
    return alphas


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
    samples = check_descs(samples, "samples")
    if set(samples) != set(fused.names):
        raise ClusteringInputError(f"samples have descriptors {sorted(samples)}, expected {fused.names}")
    n = next(iter(samples.values())).shape[0]
    lab = np.asarray(sample_labels)
    if lab.shape != (n,):
        raise ClusteringInputError(f"sample_labels must have shape ({n},), got {lab.shape} (mismatched lengths)")
    query = check_descs(query, "query")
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
    sx = {k: -2 * v for k, v in sx.items()}   # q . (-2 s) is -2 (q . s) exactly: one pass fewer per block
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
