"""The two baselines of the paper ("Adaptation of Baselines"), on the same data and evaluation as SCIM.

**Nakajima et al.** (pure clustering): every sample carries a segmentation feature, a geometric
feature and the normalised entropy ``h`` of its prediction. The distance is

    e(i, j) = ||(1-h_i) f_segm(i) - (1-h_j) f_segm(j)|| + ||h_i f_geo(i) - h_j f_geo(j)||

(the segmentation-only variant drops the geometric term), the affinity ``exp(-eta * e)`` and the
graph is clustered with Markov clustering (MCL). ``eta`` and the MCL inflation are found with
the same black-box optimiser as SCIM (``gp_minimize``) against the same objective: the matched
mIoU between clusters and the confident rendered predictions. Every other observation takes the
cluster of its nearest sample under the same distance. MCL is implemented here (numpy/scipy):
the PyPI package is unmaintained.

**Uhlemeyer et al.** (pseudo-labels): connected components of the prediction per class; a
segment is novel when its mean uncertainty exceeds ``delta``; features are averaged per novel
segment, reduced with PCA(50) and t-SNE(2) and clustered with DBSCAN (eps 3.5, min_samples 10,
the paper's hand-tuned values). The largest cluster becomes novel class 41; other uncertain
segments are ignored; confident segments keep the prediction. The "+ map" variant uses the
rendered map labels / uncertainty instead of the single-frame ones. Deviation from the paper:
the segment features are the segmentation network's own (no ImageNet ResNet is available here).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from scipy import ndimage, sparse
from scipy.sparse.csgraph import connected_components
from scipy.spatial.distance import cdist

from scim_ros.data.classes import FIRST_NOVEL_ID, NUM_CLASSES, class_name
from scim_ros.errors import BaselineError
from scim_ros.evaluation.metrics import iou_from_matching, locked_hungarian, mean_iou

__all__ = [
    "BaselineError", "markov_cluster", "normalised_entropy", "nakajima_embedding", "nakajima_distance",
    "NakajimaClustering", "optimise_nakajima", "matched_miou_fallback", "nakajima_on_samples",
    "NakajimaResult", "nakajima_discover", "sample_positions",
    "Segments", "label_segments", "segment_features", "UhlemeyerResult", "uhlemeyer_pseudolabels",
    "uhlemeyer_from_records",
]


# =============================================================================================
# Markov clustering
# =============================================================================================
def _col_normalise(M: np.ndarray | sparse.csc_matrix) -> np.ndarray | sparse.csc_matrix:
    if sparse.issparse(M):
        s = np.asarray(M.sum(axis=0)).ravel()
        s[s == 0] = 1.0
        return sparse.csc_matrix(M @ sparse.diags(1.0 / s))
    s = M.sum(axis=0, keepdims=True)
    s[s == 0] = 1.0
    return M / s


def _prune(M: np.ndarray | sparse.csc_matrix, threshold: float) -> np.ndarray | sparse.csc_matrix:
    """Drop entries below ``threshold`` but always keep each column's maximum (no empty columns)."""
    if sparse.issparse(M):
        M = sparse.csc_matrix(M)
        colmax = np.asarray(M.max(axis=0).todense()).ravel()
        cols = np.repeat(np.arange(M.shape[1]), np.diff(M.indptr))
        keep = (M.data >= threshold) | (M.data >= colmax[cols])
        M.data[~keep] = 0.0
        M.eliminate_zeros()
        return M
    colmax = M.max(axis=0, keepdims=True)
    return np.where((M >= threshold) | (M >= colmax), M, 0.0)


def markov_cluster(affinity: np.ndarray | sparse.spmatrix, inflation: float = 2.0, expansion: int = 2,
                   loop_value: float = 1.0, prune_threshold: float = 1e-4, max_iter: int = 100,
                   tol: float = 1e-6, sparse_below: float = 0.1) -> np.ndarray:
    """Markov clustering (van Dongen) of a non-negative affinity matrix; returns labels ``0..k-1``.

    Iterates expansion (matrix power ``expansion``), inflation (elementwise power ``inflation``,
    then column normalisation) and pruning until the matrix stops changing (``tol``). Clusters
    are the connected components of the final flow graph (attractors and the nodes they attract;
    overlapping clusters are merged). Labels are numbered by their first node. Switches to sparse
    matrices once the density falls below ``sparse_below``.
    """
    if inflation <= 1.0:
        raise BaselineError(f"MCL inflation must be > 1, got {inflation}")
    if expansion < 2 or int(expansion) != expansion:
        raise BaselineError(f"MCL expansion must be an integer >= 2, got {expansion}")
    A = affinity
    n = A.shape[0]
    if A.ndim != 2 or A.shape[1] != n:
        raise BaselineError(f"MCL affinity must be square, got shape {A.shape}")
    if n == 0:
        return np.zeros(0, np.int64)
    if sparse.issparse(A):
        M: Any = sparse.csc_matrix(A, dtype=np.float64, copy=True)
        if M.data.size and (M.data.min() < 0 or not np.isfinite(M.data).all()):
            raise BaselineError("MCL affinity must be finite and non-negative")
        M = M.tolil()
        M.setdiag(np.maximum(M.diagonal(), loop_value))
        M = sparse.csc_matrix(M)
    else:
        M = np.array(A, dtype=np.float64)
        if not np.isfinite(M).all() or M.min() < 0:
            raise BaselineError("MCL affinity must be finite and non-negative")
        idx = np.arange(n)
        M[idx, idx] = np.maximum(M[idx, idx], loop_value)
    M = _prune(_col_normalise(M), prune_threshold)
    M = _col_normalise(M)
    for _ in range(int(max_iter)):
        prev = M
        if not sparse.issparse(M) and np.count_nonzero(M) < sparse_below * n * n:
            M = sparse.csc_matrix(M)
        E = M
        for _ in range(int(expansion) - 1):
            E = E @ M
        E = sparse.csc_matrix(E).power(inflation) if sparse.issparse(E) else np.power(E, inflation)
        M = _col_normalise(_prune(_col_normalise(E), prune_threshold))
        diff = prev - M
        delta = abs(diff).max() if sparse.issparse(diff) else float(np.abs(diff).max())
        if delta < tol:
            break
    G = sparse.csr_matrix(M) if sparse.issparse(M) else sparse.csr_matrix(M > 0)
    G = G.astype(bool)
    _, comp = connected_components(G, directed=True, connection="weak")
    # renumber by first occurrence so labels do not depend on scipy's component order
    _, first = np.unique(comp, return_index=True)
    order = np.argsort(first)
    remap = np.empty(order.size, np.int64)
    remap[order] = np.arange(order.size)
    return remap[comp]


# =============================================================================================
# Nakajima et al.
# =============================================================================================
def normalised_entropy(entropy: np.ndarray, num_classes: int = NUM_CLASSES) -> np.ndarray:
    """Softmax entropy in nats -> ``[0, 1]`` (divided by ``log C``); NaN (unknown) -> 1 (uncertain)."""
    h = np.asarray(entropy, dtype=np.float64) / math.log(max(num_classes, 2))
    return np.clip(np.nan_to_num(h, nan=1.0), 0.0, 1.0)


def _unit(x: np.ndarray) -> np.ndarray:
    x = np.nan_to_num(np.asarray(x, dtype=np.float64))
    n = np.linalg.norm(x, axis=1, keepdims=True)
    return x / np.where(n > 0, n, 1.0)


def nakajima_embedding(seg: np.ndarray, h: np.ndarray, geo: np.ndarray | None = None
                       ) -> tuple[np.ndarray, np.ndarray | None]:
    """The two entropy-weighted parts ``((1-h) f_segm, h f_geo)`` (features L2-normalised first)."""
    seg = np.asarray(seg)
    h = np.asarray(h, dtype=np.float64).reshape(-1, 1)
    if seg.ndim != 2 or seg.shape[0] != h.shape[0]:
        raise BaselineError(f"segmentation features {seg.shape} and entropy {h.shape[0]} do not match (n x F, n)")
    a = (1.0 - h) * _unit(seg)
    b = None
    if geo is not None:
        geo = np.asarray(geo)
        if geo.ndim != 2 or geo.shape[0] != seg.shape[0]:
            raise BaselineError(f"geometric features {geo.shape} do not match {seg.shape[0]} samples")
        b = h * _unit(geo)   # missing (NaN) geometric features become zero vectors
    return a, b


def nakajima_distance(a1: np.ndarray, b1: np.ndarray | None, a2: np.ndarray, b2: np.ndarray | None) -> np.ndarray:
    """Pairwise ``||a_i - a_j|| + ||b_i - b_j||`` between two sets of embeddings."""
    d = cdist(a1, a2)
    if b1 is not None and b2 is not None:
        d += cdist(b1, b2)
    return d


@dataclass
class NakajimaClustering:
    """Nakajima's clustering: entropy-weighted distance, affinity ``exp(-eta d)``, MCL.

    ``fit(seg, h, geo)`` clusters the samples (``labels_``); ``predict`` assigns new observations
    to the cluster of their nearest sample under the same distance.
    """

    eta: float = 5.0
    inflation: float = 2.0
    use_geometry: bool = True
    prune_threshold: float = 1e-4
    max_iter: int = 60
    labels_: np.ndarray | None = field(default=None, init=False, repr=False)
    _a: np.ndarray | None = field(default=None, init=False, repr=False)
    _b: np.ndarray | None = field(default=None, init=False, repr=False)

    def _embed(self, seg: np.ndarray, h: np.ndarray, geo: np.ndarray | None) -> tuple[np.ndarray, np.ndarray | None]:
        if self.use_geometry and geo is None:
            raise BaselineError("NakajimaClustering(use_geometry=True) needs geometric features")
        return nakajima_embedding(seg, h, geo if self.use_geometry else None)

    def fit_distance(self, d: np.ndarray) -> np.ndarray:
        """Cluster from a precomputed distance matrix (reused across the optimiser's calls)."""
        if self.eta <= 0:
            raise BaselineError(f"eta must be > 0, got {self.eta}")
        return markov_cluster(np.exp(-self.eta * d), self.inflation, prune_threshold=self.prune_threshold,
                              max_iter=self.max_iter)

    def fit(self, seg: np.ndarray, h: np.ndarray, geo: np.ndarray | None = None) -> NakajimaClustering:
        a, b = self._embed(seg, h, geo)
        if a.shape[0] == 0:
            raise BaselineError("NakajimaClustering.fit got no samples")
        self._a, self._b = a, b
        self.labels_ = self.fit_distance(nakajima_distance(a, b, a, b))
        return self

    def predict(self, seg: np.ndarray, h: np.ndarray, geo: np.ndarray | None = None,
                batch: int = 4096) -> np.ndarray:
        """Cluster of the nearest fitted sample for every observation (same distance)."""
        if self.labels_ is None or self._a is None:
            raise BaselineError("NakajimaClustering.predict called before fit()")
        a, b = self._embed(seg, h, geo)
        out = np.empty(a.shape[0], np.int64)
        for s in range(0, a.shape[0], batch):
            d = nakajima_distance(a[s:s + batch], None if b is None else b[s:s + batch], self._a, self._b)
            out[s:s + batch] = self.labels_[np.argmin(d, axis=1)]
        return out


def matched_miou_fallback(clusters: np.ndarray, labels: np.ndarray) -> float:
    """mIoU of the best one-to-one (Hungarian) matching between clusters and labels (labels > 0)."""
    clusters = np.asarray(clusters).ravel().astype(np.int64)
    labels = np.asarray(labels).ravel().astype(np.int64)
    keep = labels > 0
    clusters, labels = clusters[keep], labels[keep]
    if labels.size == 0:
        return 0.0
    nl = int(labels.max()) + 1
    nc = int(clusters.max()) + 2
    conf = np.bincount(labels * nc + clusters + 1, minlength=nl * nc).reshape(nl, nc)
    match = locked_hungarian(conf, supervised_ids=(), ignore_gt=(0,), ignore_pred=(0,))
    iou = iou_from_matching(conf, match, ignore_gt=(0,))
    return mean_iou(iou, empty=0.0)


def _objective_fn() -> Callable[[np.ndarray, np.ndarray], float]:
    """SCIM's objective ``search.matched_miou`` (same objective as SCIM), else the fallback."""
    try:
        from scim_ros.discovery.search import matched_miou
    except ImportError:
        return matched_miou_fallback

    def score(clusters: np.ndarray, labels: np.ndarray) -> float:
        return float(matched_miou(clusters, labels, np.ones(len(labels), bool)))

    return score


def optimise_nakajima(seg: np.ndarray, h: np.ndarray, geo: np.ndarray | None, target: np.ndarray,
                      confident: np.ndarray, use_geometry: bool = True, n_calls: int = 100, seed: int = 0,
                      eta_range: tuple[float, float] = (0.1, 50.0),
                      inflation_range: tuple[float, float] = (1.2, 6.0),
                      objective: Callable[[np.ndarray, np.ndarray], float] | None = None,
                      progress: Callable[[int, float], None] | None = None) -> dict[str, Any]:
    """Find ``eta`` and the inflation with ``gp_minimize`` maximising the matched mIoU of the
    clusters against ``target`` (the rendered predictions) on the ``confident`` samples.

    Returns ``dict(eta, inflation, score, labels, history)`` of the best call.
    """
    from skopt import gp_minimize
    from skopt.space import Real

    confident = np.asarray(confident, dtype=bool)
    target = np.asarray(target)
    if confident.shape != target.shape or target.shape[0] != np.asarray(seg).shape[0]:
        raise BaselineError(f"target {target.shape}, confident {confident.shape} and features "
                            f"{np.asarray(seg).shape} must describe the same samples")
    if not confident.any():
        raise BaselineError("no confident samples to optimise the Nakajima parameters against")
    score_fn = objective or _objective_fn()
    model = NakajimaClustering(use_geometry=use_geometry)
    a, b = model._embed(seg, h, geo)
    d = nakajima_distance(a, b, a, b)
    history: list[dict[str, float]] = []
    best: dict[str, Any] = {"score": -1.0}

    def f(x: list[float]) -> float:
        model.eta, model.inflation = float(x[0]), float(x[1])
        labels = model.fit_distance(d)
        s = float(score_fn(labels[confident], target[confident]))
        history.append({"eta": model.eta, "inflation": model.inflation, "score": s,
                        "clusters": int(labels.max()) + 1})
        if s > best["score"]:
            best.update(eta=model.eta, inflation=model.inflation, score=s, labels=labels)
        if progress is not None:
            progress(len(history), s)
        return -s

    n_calls = max(int(n_calls), 2)
    gp_minimize(f, [Real(*eta_range, prior="log-uniform", name="eta"), Real(*inflation_range, name="inflation")],
                n_calls=n_calls, n_initial_points=min(10, n_calls), random_state=seed)
    best["history"] = history
    return best


def nakajima_on_samples(samples: Any, delta: float, use_geometry: bool = True, seg_key: str = "segmentation",
                        geo_key: str = "geometric", n_calls: int = 100, seed: int = 0,
                        num_classes: int = NUM_CLASSES) -> tuple[NakajimaClustering, dict[str, Any]]:
    """Optimise and fit Nakajima's clustering on ``core.samples.Samples`` (descriptors by key).

    The objective uses samples with a rendered class and rendered uncertainty < ``delta``.
    Returns the fitted clustering (``labels_`` per sample) and the optimisation record.
    """
    desc = samples.descriptors
    if seg_key not in desc:
        raise BaselineError(f"samples lack the {seg_key!r} descriptor (have {sorted(desc)})")
    if use_geometry and geo_key not in desc:
        raise BaselineError(f"samples lack the {geo_key!r} descriptor for the seg + geometry variant "
                            f"(have {sorted(desc)})")
    seg = desc[seg_key]
    geo = desc[geo_key] if use_geometry else None
    h = normalised_entropy(samples.entropy, num_classes)
    unc = np.asarray(samples.rendered_uncertainty, dtype=np.float64)
    target = np.asarray(samples.rendered_label).astype(np.int64)
    confident = (target > 0) & np.isfinite(unc) & (unc < delta)
    rec = optimise_nakajima(seg, h, geo, target, confident, use_geometry, n_calls, seed)
    model = NakajimaClustering(eta=rec["eta"], inflation=rec["inflation"], use_geometry=use_geometry)
    a, b = model._embed(seg, h, geo)
    model._a, model._b, model.labels_ = a, b, np.asarray(rec["labels"])
    return model, rec


@dataclass
class NakajimaResult:
    """Dense clustering per frame (int32, -1 = no map hit) + the fitted model and its optimisation."""

    clusters: list[np.ndarray]
    model: NakajimaClustering
    optimisation: dict[str, Any]
    n_samples: int
    stamps_ns: list[int]


def _cell_entropy(record: Any, cells: Any, num_classes: int) -> np.ndarray:
    from scim_ros.discovery.samples import values_at

    return normalised_entropy(values_at(record.entropy, cells.v, cells.u, record.height, record.width, np.nan), num_classes)


def sample_positions(records: Sequence[Any], frame_step: int, can_compute_features: bool = False) -> list[int]:
    """Record positions Nakajima samples from: the first frame of every ``frame_step`` window.

    Only frames with features qualify unless ``can_compute_features`` (a ``features_fn`` is given);
    unlike ``samples.select_sample_frames`` this keeps the stronger subsampling when the
    segmentation node published features on every k-th frame only.
    """
    if frame_step < 1:
        raise BaselineError(f"frame_step must be >= 1, got {frame_step}")
    ok = [can_compute_features or getattr(r, "features", None) is not None for r in records]
    if not any(ok):
        raise BaselineError("no frame record has features and no features_fn was given")
    out, last = [], None
    for p, good in enumerate(ok):
        if good and p // frame_step != last:
            out.append(p)
            last = p // frame_step
    return out


def nakajima_discover(records: Sequence[Any], delta: float, surface: Any = None, use_geometry: bool = True,
                      n_calls: int = 100, frame_step: int = 20, samples_per_frame: int = 100, seed: int = 0,
                      features_fn: Callable[[Any], np.ndarray] | None = None, num_classes: int = NUM_CLASSES,
                      progress: Callable[[str, int, int], None] | None = None) -> NakajimaResult:
    """Nakajima et al. over a finished trajectory (``core.samples.FrameRecord`` s and the map surface).

    Samples every ``frame_step``-th frame (stronger subsampling than SCIM: MCL is slower than
    HDBSCAN), optimises ``eta`` / inflation, then assigns every feature cell with a map hit to its
    nearest sample's cluster. ``features_fn(record)`` supplies features of frames without them.
    """
    from scim_ros.discovery import descriptors as ds
    from scim_ros.discovery.samples import draw_samples, frame_cells, pixel_cells

    if not records:
        raise BaselineError("no frame records for the Nakajima baseline")
    names = ["segmentation"] + (["geometric"] if use_geometry else [])
    if use_geometry and surface is None:
        raise BaselineError("the seg + geometry variant of Nakajima needs the map surface")
    chosen = sample_positions(records, frame_step, features_fn is not None)
    sample_records = [records[p] for p in chosen]
    samples = draw_samples(sample_records, 1, samples_per_frame, seed)
    if len(samples) < 10:
        raise BaselineError(f"too few samples ({len(samples)}) for the Nakajima baseline; use a smaller frame_step")
    ctx = ds.DescriptorContext(surface=surface, features_fn=features_fn)
    samples.descriptors = ds.compute_descriptors(names, sample_records, samples, context=ctx)
    model, rec = nakajima_on_samples(samples, delta, use_geometry, n_calls=n_calls, seed=seed,
                                     num_classes=num_classes)
    out: list[np.ndarray] = []
    for pos, r in enumerate(records):
        h, w = r.grid_shape()
        grid = np.full((h, w), -1, np.int32)
        cells = frame_cells(r, pos)
        if len(cells):
            q = ds.compute_descriptors(names, records, cells, context=ctx)
            lab = model.predict(q["segmentation"], _cell_entropy(r, cells, num_classes), q.get("geometric"))
            grid[cells.row, cells.col] = lab
        rows, cols = pixel_cells((h, w), r.height, r.width)
        dense = grid[rows[:, None], cols[None, :]]
        dense[np.asarray(r.rendering.voxel_ids) < 0] = -1
        out.append(dense)
        if progress is not None:
            progress("assignment", pos + 1, len(records))
    return NakajimaResult(out, model, rec, len(samples), [int(r.stamp_ns) for r in records])


# =============================================================================================
# Uhlemeyer et al.
# =============================================================================================
_EIGHT = np.ones((3, 3), dtype=bool)


@dataclass
class Segments:
    """Connected components of one label image.

    ``image``: int32 segment index per pixel (-1 = no segment: label 0); per segment: ``label``
    (class id), ``size`` (pixels), ``uncertainty`` (mean, NaN-aware), ``novel`` (mean > delta and
    at least ``min_pixels``), ``small`` (fewer than ``min_pixels``).
    """

    image: np.ndarray
    label: np.ndarray
    size: np.ndarray
    uncertainty: np.ndarray
    novel: np.ndarray
    small: np.ndarray

    def __len__(self) -> int:
        return int(self.label.size)


def label_segments(labels: np.ndarray, uncertainty: np.ndarray, delta: float, min_pixels: int = 1,
                   connectivity: int = 8) -> Segments:
    """Connected components per class (``scipy.ndimage.label``), each scored by mean uncertainty."""
    labels = np.asarray(labels)
    unc = np.asarray(uncertainty, dtype=np.float64)
    if labels.ndim != 2 or labels.shape != unc.shape:
        raise BaselineError(f"labels {labels.shape} and uncertainty {unc.shape} must be one H x W shape")
    structure = _EIGHT if connectivity == 8 else None
    image = np.full(labels.shape, -1, np.int32)
    seg_label: list[int] = []
    n_total = 0
    for c in np.unique(labels):
        if c == 0:
            continue
        comp, n = ndimage.label(labels == c, structure=structure)
        if n == 0:
            continue
        m = comp > 0
        image[m] = comp[m] - 1 + n_total
        seg_label += [int(c)] * n
        n_total += n
    flat = image.ravel()
    valid = flat >= 0
    size = np.bincount(flat[valid], minlength=n_total)
    finite = valid & np.isfinite(unc.ravel())
    s = np.bincount(flat[finite], weights=unc.ravel()[finite], minlength=n_total)
    cnt = np.bincount(flat[finite], minlength=n_total)
    with np.errstate(invalid="ignore", divide="ignore"):
        mean = np.where(cnt > 0, s / np.maximum(cnt, 1), np.nan)
    small = size < max(1, int(min_pixels))
    novel = (mean > delta) & ~small
    return Segments(image=image, label=np.array(seg_label, np.int64), size=size, uncertainty=mean,
                    novel=novel, small=small)


def segment_features(segments: Segments, features: np.ndarray, which: np.ndarray | None = None) -> np.ndarray:
    """Mean feature (``F x h x w`` at any grid resolution) of each selected segment, pixel-weighted."""
    features = np.asarray(features, dtype=np.float64)
    if features.ndim != 3:
        raise BaselineError(f"features must be F x h x w, got shape {features.shape}")
    F_, h, w = features.shape
    H, W = segments.image.shape
    idx = np.arange(len(segments)) if which is None else np.flatnonzero(which)
    if idx.size == 0:
        return np.zeros((0, F_))
    rows = np.minimum(np.arange(H) * h // H, h - 1)
    cols = np.minimum(np.arange(W) * w // W, w - 1)
    cell = (rows[:, None] * w + cols[None, :]).ravel()
    seg = segments.image.ravel()
    pos = np.full(len(segments) + 1, -1, np.int64)
    pos[idx] = np.arange(idx.size)
    sel = pos[seg] if seg.size else seg
    keep = (seg >= 0) & (sel >= 0)
    S = sparse.coo_matrix((np.ones(int(keep.sum())), (sel[keep], cell[keep])), shape=(idx.size, h * w)).tocsr()
    counts = np.asarray(S.sum(axis=1)).ravel()
    return (S @ features.reshape(F_, -1).T) / np.maximum(counts, 1)[:, None]


@dataclass
class UhlemeyerResult:
    """Pseudo-labels per frame (uint16: 0 ignore, known ids, 41 = the discovered class) and details."""

    pseudolabels: list[np.ndarray]
    classes: dict[int, dict[str, Any]]
    n_novel_segments: int
    cluster_sizes: dict[int, int]        # DBSCAN cluster -> number of segments (-1 = noise)
    chosen_cluster: int | None
    embedding: np.ndarray                # t-SNE coordinates of the novel segments


def uhlemeyer_pseudolabels(labels: Sequence[np.ndarray], uncertainty: Sequence[np.ndarray],
                           features: Sequence[np.ndarray], delta: float, eps: float = 3.5,
                           min_samples: int = 10, pca_components: int = 50, min_segment_pixels: int = 20,
                           perplexity: float = 30.0, seed: int = 0, novel_id: int = FIRST_NOVEL_ID
                           ) -> UhlemeyerResult:
    """Uhlemeyer et al. over a trajectory: segments -> novel segments -> PCA/t-SNE/DBSCAN -> pseudo-labels.

    ``labels``/``uncertainty`` per frame (``H x W``; predictions or map renderings), ``features``
    per frame ``F x h x w``. Uncertain segments outside the largest cluster and segments smaller
    than ``min_segment_pixels`` that are uncertain are ignored (0).
    """
    from sklearn.cluster import DBSCAN
    from sklearn.decomposition import PCA
    from sklearn.manifold import TSNE

    if not (len(labels) == len(uncertainty) == len(features)):
        raise BaselineError(f"got {len(labels)} label, {len(uncertainty)} uncertainty and {len(features)} "
                            f"feature frames; they must be equal")
    if len(labels) == 0:
        raise BaselineError("no frames for the Uhlemeyer baseline")
    segs = [label_segments(lab, unc, delta, min_segment_pixels) for lab, unc in zip(labels, uncertainty)]
    feats = [segment_features(s, f, s.novel) for s, f in zip(segs, features)]
    X = np.concatenate(feats) if feats else np.zeros((0, 1))
    n = X.shape[0]
    cluster = np.full(n, -1, np.int64)
    emb = np.zeros((n, 2))
    if n >= max(min_samples, 2):
        k = max(1, min(pca_components, n, X.shape[1]))
        Z = PCA(n_components=k, random_state=seed).fit_transform(X)
        perp = float(min(perplexity, max(1.0, (n - 1) / 3.0)))
        emb = TSNE(n_components=2, perplexity=perp, init="pca", random_state=seed).fit_transform(Z)
        cluster = DBSCAN(eps=eps, min_samples=min_samples).fit_predict(emb)
    sizes = {int(c): int((cluster == c).sum()) for c in np.unique(cluster)} if n else {}
    real = {c: s for c, s in sizes.items() if c >= 0}
    chosen = min(real, key=lambda c: (-real[c], c)) if real else None
    out: list[np.ndarray] = []
    counts = np.zeros(novel_id + 1, np.int64)
    start = 0
    for s, lab in zip(segs, labels):
        k = int(s.novel.sum())
        seg_cluster = cluster[start:start + k]
        start += k
        lut = np.asarray(s.label, np.int64).copy()          # confident segments keep their class
        uncertain = s.novel | (s.small & ~(s.uncertainty <= delta))
        lut[uncertain] = 0
        if chosen is not None:
            lut[np.flatnonzero(s.novel)[seg_cluster == chosen]] = novel_id
        pl = np.zeros(np.asarray(lab).shape, np.uint16)
        m = s.image >= 0
        pl[m] = lut[s.image[m]]
        counts += np.bincount(pl.ravel(), minlength=counts.size)[:counts.size]
        out.append(pl)
    classes: dict[int, dict[str, Any]] = {}
    for i in range(1, min(counts.size, FIRST_NOVEL_ID)):
        if counts[i] > 0:
            classes[i] = {"name": class_name(i), "kind": "known", "pixels": int(counts[i])}
    if chosen is not None:
        classes[novel_id] = {"name": class_name(novel_id), "kind": "novel", "cluster": int(chosen),
                             "pixels": int(counts[novel_id])}
    return UhlemeyerResult(out, classes, n, sizes, chosen, emb)


def uhlemeyer_from_records(records: Sequence[Any], delta: float, use_map: bool = False, segmenter: Any = None,
                           batch_size: int = 4, **kwargs: Any) -> UhlemeyerResult:
    """Run the Uhlemeyer baseline on ``core.samples.FrameRecord`` s of a finished trajectory.

    Without the map the single-frame prediction, uncertainty and features come from ``segmenter``
    (a ``core.segmentation.Segmenter``, run on every frame's colour); with the map the rendered
    labels / uncertainty replace the single-frame ones (features still from the network: a record's
    own ``features`` when every record has them, else the segmenter's).
    """
    if not records:
        raise BaselineError("no frame records for the Uhlemeyer baseline")
    have_feats = all(getattr(r, "features", None) is not None for r in records)
    if segmenter is None and (not use_map or not have_feats):
        raise BaselineError("the Uhlemeyer baseline needs a segmenter (single-frame predictions or features)")
    labels, unc, feats = [], [], []
    for s in range(0, len(records), batch_size):
        chunk = records[s:s + batch_size]
        res = None
        if segmenter is not None and (not use_map or not have_feats):
            res = segmenter.predict(np.stack([r.color for r in chunk]), batch_size=batch_size, return_logits=False)
        for i, r in enumerate(chunk):
            if use_map:
                labels.append(np.asarray(r.rendering.labels))
                unc.append(np.asarray(r.rendering.uncertainty, dtype=np.float64))
            else:
                labels.append(res.labels[i])
                unc.append(res.uncertainty[i])
            feats.append(np.asarray(r.features) if have_feats and use_map else res.features[i])
    return uhlemeyer_pseudolabels(labels, unc, feats, delta, **kwargs)
