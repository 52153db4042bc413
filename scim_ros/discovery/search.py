"""Black-box search of the clustering parameters (paper Eq. 2), its objective and its trace.

``min_cluster_size``, ``min_samples`` and the descriptor weights ``w`` are chosen by scikit-optimize's
Gaussian process against the Hungarian-matched mIoU of the clusters with the confident predictions
(:func:`matched_miou`). Noise is never a cluster there: it cannot be matched to a class, so a noise
sample of class ``k`` counts in the union of ``k`` but never in an intersection (a miss).

The trace of the calls is written as CSV (:func:`write_trace_csv`) and plotted (:func:`plot_trace`);
the plot lives here rather than with the experiments' figures because the discovery pipeline draws
it and may not import :mod:`scim_ros.experiments`.
"""

from __future__ import annotations

import copy
import csv
import math
import os
import time
import typing
from collections import OrderedDict
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field

import numpy as np
from scipy.optimize import linear_sum_assignment

from scim_ros.data.atomic import atomic_save_figure, atomic_write
from scim_ros.discovery.distance import (
    ClusteringInputError,
    FusedDistance,
    check_descs,
    check_mask_labels,
    compute_scales,
)
from scim_ros.discovery.graph import FusedGraph
from scim_ros.discovery.hdbscan import eom_labels, plain_hdbscan

__all__ = [
    "ClusterSearch",
    "matched_miou",
    "plot_trace",
    "simplex_from_unit",
    "unit_from_simplex",
    "write_trace_csv",
]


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


# --------------------------------------------------------------------------------------------- search
def _gp_estimator(space: list, n_restarts: int) -> typing.Any:
    from skopt.utils import cook_estimator

    return cook_estimator("GP", space=space, n_restarts_optimizer=n_restarts)


def _frozen_gp(model: typing.Any) -> typing.Any:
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
        descs = check_descs(descs)
        self.names_ = list(descs)
        n = next(iter(descs.values())).shape[0]
        conf, lab = check_mask_labels(confident, labels, n)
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
                write_trace_csv(self.trace_, self.trace_csv)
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
            self.labels_ = eom_labels(slt, rb["min_cluster_size"])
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
            return plain_hdbscan(self._descs, FusedDistance(self.alphas_, dict(zip(self.names_, w))), mcs, ms)
        key = (tuple(np.round(w, 12)), ms)
        slt = self._trees.get(key)
        if slt is None:
            slt = self._graph.single_linkage(w, ms, self.mst_neighbors)
            self._trees[key] = slt
            if len(self._trees) > self.cache_size:
                self._trees.popitem(last=False)
        else:
            self._trees.move_to_end(key)
        return eom_labels(slt, mcs)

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


def write_trace_csv(rows: list[dict], path: str | os.PathLike) -> None:
    """The search trace as CSV (one row per call), written atomically."""
    def write(fh: typing.IO[str]) -> None:
        w = csv.DictWriter(fh, fieldnames=list(rows[0]))
        w.writeheader()
        w.writerows(rows)

    atomic_write(path, write, suffix=".csv", newline="")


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
    atomic_save_figure(fig, path)
