"""Paper steps 4-5 over a finished trajectory: sample, describe, cluster, assign densely, pseudo-label.

:func:`run_discovery` is the one entry point used by the offline ``scim discover`` command, the
ROS finalize service and the demo. :func:`build_records` is the map-building loop they share
(segment every frame -> integrate into the semantic map -> render the map into every pose).

Choices (documented here because they shape the pseudo-labels):

- **Dense assignment needs features on every frame.** The segmentation node publishes features
  only every k-th frame, so frames without features have them recomputed offline with the
  segmentation model (``features_fn``, e.g. :func:`segmenter_features_fn`); then every cell of
  every frame gets the cluster of its nearest sample under the fused distance of the search
  (``clustering.assign_nearest``, exact, all samples incl. noise). Without ``features_fn`` a
  record lacking features is an error when the ``segmentation`` descriptor is used.
- Cells are upsampled to image resolution with nearest neighbour; pixels without a map hit are
  cluster -1 and pseudo-label 0.
- The contingency between rendered classes and clusters is counted over pixels
  (``core.pseudolabels``).
- ``delta`` (the confidence threshold on the rendered uncertainty) has no universal default: it
  depends on the network; ``scim discover`` takes the checkpoint's calibrated
  ``meta["uncertainty"]["delta"]``.
"""

from __future__ import annotations

import json
import os
import tempfile
import time
from collections.abc import Callable, Iterable, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from scim_ros.core import clustering
from scim_ros.core import descriptors as ds
from scim_ros.core import pseudolabels as pl
from scim_ros.core.samples import FEATURE_STRIDE, FrameRecord, Samples, draw_samples, frame_cells, pixel_cells

Progress = Callable[[dict[str, Any]], None]


class DiscoveryError(ValueError):
    """Discovery cannot run on this input (no records, too few samples, missing delta, ...)."""


@dataclass
class DiscoveryConfig:
    """Parameters of discovery (paper defaults where the paper gives them)."""

    frame_step: int = 5                  # sample every k-th frame (paper: 5)
    samples_per_frame: int = 100         # random cells per sampled frame (paper: 100)
    descriptors: tuple[str, ...] = ("segmentation", "geometric", "visual")
    n_calls: int = 200                   # GP optimiser calls (paper: 200)
    delta: float | None = None           # confident iff rendered uncertainty < delta (required)
    max_novel: int = 10                  # at most this many novel classes (41..)
    min_novel_pixels: int = 1000         # a novel class needs this many pseudo-labelled pixels
    iou_threshold: float = 0.5           # cluster merges into a class above this IoU (paper: .5)
    min_cluster_size: tuple[int, int] = (2, 100)   # HDBSCAN search range
    min_samples: tuple[int, int] = (1, 5)          # HDBSCAN search range
    n_neighbors: int | None = 24         # candidate graph of the fast HDBSCAN path (None: complete)
    min_total_samples: int = 20          # fewer samples than this is an error
    include_noise: bool = True           # dense assignment searches noise samples too (-> ignore)
    seed: int = 0
    feature_stride: int = FEATURE_STRIDE
    descriptor_settings: ds.DescriptorSettings = field(default_factory=ds.DescriptorSettings)

    def validate(self) -> None:
        if self.delta is None or not np.isfinite(float(self.delta)):
            raise DiscoveryError("DiscoveryConfig.delta is required (the confidence threshold of the rendered "
                                 "uncertainty; scim discover uses the checkpoint's meta['uncertainty']['delta'])")
        for name in ("frame_step", "samples_per_frame", "n_calls"):
            if int(getattr(self, name)) < 1:
                raise DiscoveryError(f"DiscoveryConfig.{name} must be >= 1, got {getattr(self, name)}")
        if self.max_novel < 0 or self.min_novel_pixels < 0:
            raise DiscoveryError("DiscoveryConfig.max_novel and min_novel_pixels must be >= 0")
        ds.check_names(self.descriptors)

    def to_dict(self) -> dict[str, Any]:
        d = asdict(self)
        d["descriptors"] = list(self.descriptors)
        return d

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> DiscoveryConfig:
        d = dict(d)
        if "descriptor_settings" in d and isinstance(d["descriptor_settings"], dict):
            d["descriptor_settings"] = ds.DescriptorSettings(**d["descriptor_settings"])
        for k in ("descriptors", "min_cluster_size", "min_samples"):
            if k in d:
                d[k] = tuple(d[k])
        unknown = set(d) - set(cls.__dataclass_fields__)
        if unknown:
            raise DiscoveryError(f"unknown discovery parameter(s): {sorted(unknown)}")
        return cls(**d)


@dataclass
class DiscoveryResult:
    """Per frame (in record order): pseudo-labels (uint16) and clusters (int32, -1 = noise / no hit)."""

    pseudolabels: list[np.ndarray]
    clusters: list[np.ndarray]
    classes: dict[int, dict[str, Any]]
    trace: list[dict[str, Any]]
    weights: dict[str, float]
    alphas: dict[str, float]
    params: dict[str, Any]
    timings: dict[str, float]
    samples: Samples
    sample_clusters: np.ndarray
    frame_indices: list[int]
    stamps_ns: list[int]
    delta: float
    merged: dict[int, int] = field(default_factory=dict)
    novel: dict[int, int] = field(default_factory=dict)

    @property
    def n_novel(self) -> int:
        return len(self.novel)

    def classes_json(self) -> str:
        return pl.classes_json(self.classes)

    def summary(self) -> dict[str, Any]:
        return {"classes": {str(k): v for k, v in self.classes.items()}, "weights": self.weights,
                "alphas": self.alphas, "params": self.params, "timings": self.timings, "delta": self.delta,
                "n_samples": len(self.samples), "n_frames": len(self.pseudolabels),
                "merged": {str(k): v for k, v in self.merged.items()},
                "novel": {str(k): v for k, v in self.novel.items()}}


def segmenter_features_fn(segmenter: Any) -> Callable[[FrameRecord], np.ndarray]:
    """``features_fn`` recomputing a frame's features with a ``core.segmentation.Segmenter``."""

    def fn(record: FrameRecord) -> np.ndarray:
        return segmenter.predict(record.color, batch_size=1, return_logits=False).features[0]

    return fn


def _emit(progress: Progress | None, stage: str, done: int, total: int, **info: Any) -> None:
    if progress is not None:
        progress({"stage": stage, "done": int(done), "total": int(total), **info})


def upsample_cells(grid: np.ndarray, height: int, width: int) -> np.ndarray:
    """Nearest-neighbour upsampling of a feature-grid map to image resolution."""
    rows, cols = pixel_cells(grid.shape, height, width)
    return grid[rows[:, None], cols[None, :]]


def assign_frame(record: FrameRecord, pos: int, records: Sequence[FrameRecord], ctx: ds.DescriptorContext,
                 names: Sequence[str], sample_desc: dict[str, np.ndarray], sample_clusters: np.ndarray,
                 weights: dict[str, float], alphas: dict[str, float], stride: int = FEATURE_STRIDE,
                 include_noise: bool = True) -> np.ndarray:
    """Cluster id per pixel (int32, -1 = noise / no map hit) of one frame, by nearest sample."""
    H, W = record.height, record.width
    h, w = record.grid_shape(stride)
    grid = np.full((h, w), -1, np.int32)
    cells = frame_cells(record, pos, stride)
    if len(cells):
        q = ds.compute_descriptors(names, records, cells, context=ctx)
        lab = clustering.assign_nearest(q, sample_desc, sample_clusters, weights, alphas,
                                        include_noise=include_noise)
        grid[cells.row, cells.col] = lab
    out = upsample_cells(grid, H, W)
    out[np.asarray(record.rendering.voxel_ids) < 0] = -1
    return out


def run_discovery(records: Sequence[FrameRecord], surface: Any, config: DiscoveryConfig,
                  progress: Progress | None = None, out_dir: str | os.PathLike | None = None,
                  features_fn: Callable[[FrameRecord], np.ndarray] | None = None) -> DiscoveryResult:
    """Cluster a finished trajectory and compile its pseudo-labels (see the module docstring).

    ``progress(dict)`` gets ``{"stage", "done", "total", ...}`` (for ``/scim/status``). With
    ``out_dir``, the optimisation trace (``trace.csv``), its plot (``trace.png``) and
    ``discovery.json`` (classes, weights, parameters, timings) are written there.
    """
    config.validate()
    if not records:
        raise DiscoveryError("no frame records: nothing to discover")
    delta = float(config.delta)
    names = list(config.descriptors)
    timings: dict[str, float] = {}
    out_path = Path(out_dir) if out_dir is not None else None
    if out_path is not None:
        out_path.mkdir(parents=True, exist_ok=True)

    t0 = time.perf_counter()
    _emit(progress, "sampling", 0, 1)
    samples = draw_samples(records, config.frame_step, config.samples_per_frame, config.seed, config.feature_stride)
    n_min = max(config.min_total_samples, 2 * int(config.min_cluster_size[0]), 10)
    if len(samples) < n_min:
        raise DiscoveryError(f"too few samples: {len(samples)} from {len(records)} frames (need >= {n_min}); "
                             f"use more frames, a smaller frame_step or more samples_per_frame")
    timings["sampling"] = time.perf_counter() - t0

    t0 = time.perf_counter()
    ctx = ds.DescriptorContext(surface=surface, settings=config.descriptor_settings, features_fn=features_fn)
    _emit(progress, "descriptors", 0, len(names))
    samples.descriptors = ds.compute_descriptors(names, records, samples, context=ctx)
    timings["descriptors"] = time.perf_counter() - t0

    t0 = time.perf_counter()
    unc = samples.rendered_uncertainty.astype(np.float64)
    labels = samples.rendered_label.astype(np.int64)
    confident = np.isfinite(unc) & (unc < delta) & (labels > 0)
    if not confident.any():
        raise DiscoveryError(f"no sample is confident (rendered uncertainty < delta={delta:g} with a class): "
                             "the search has nothing to optimise against; check delta")
    search = clustering.ClusterSearch(
        n_calls=config.n_calls, min_cluster_size=tuple(config.min_cluster_size),
        min_samples=tuple(config.min_samples), seed=config.seed, n_neighbors=config.n_neighbors,
        trace_csv=(out_path / "trace.csv") if out_path is not None else None,
        progress=lambda i, n, best: _emit(progress, "search", i, n, best=float(best)))
    try:
        search.fit(samples.descriptors, confident, labels)
    except clustering.ClusteringInputError as exc:
        raise DiscoveryError(f"clustering search failed: {exc}") from exc
    sample_clusters = np.asarray(search.labels_, dtype=np.int64)
    n_clusters = int(sample_clusters.max() + 1) if sample_clusters.size else 0
    timings["search"] = time.perf_counter() - t0
    for k, v in getattr(search, "timing_", {}).items():
        timings[f"search_{k}"] = float(v)

    t0 = time.perf_counter()
    labeler = pl.PseudoLabeler(n_clusters, delta, config.iou_threshold, config.max_novel, config.min_novel_pixels)
    clusters: list[np.ndarray] = []
    for pos, rec in enumerate(records):
        cl = assign_frame(rec, pos, records, ctx, names, samples.descriptors, sample_clusters, search.weights_,
                          search.alphas_, config.feature_stride, config.include_noise)
        clusters.append(cl)
        r = rec.rendering
        labeler.update(r.labels, r.uncertainty, cl, pl.hit_mask(r.labels, r.uncertainty, r.voxel_ids))
        _emit(progress, "assignment", pos + 1, len(records))
    timings["assignment"] = time.perf_counter() - t0

    t0 = time.perf_counter()
    labeler.fit()
    pseudo = []
    for rec, cl in zip(records, clusters):
        r = rec.rendering
        pseudo.append(labeler.label(r.labels, r.uncertainty, cl, pl.hit_mask(r.labels, r.uncertainty, r.voxel_ids)))
    timings["pseudolabels"] = time.perf_counter() - t0
    _emit(progress, "pseudolabels", len(records), len(records), novel=len(labeler.novel))

    result = DiscoveryResult(
        pseudolabels=pseudo, clusters=clusters, classes=labeler.classes(), trace=list(search.trace_),
        weights=dict(search.weights_), alphas=dict(search.alphas_),
        params={**search.best_params_, "objective": float(search.best_objective_), "n_clusters": n_clusters},
        timings=timings, samples=samples, sample_clusters=sample_clusters,
        frame_indices=[int(r.index) for r in records], stamps_ns=[int(r.stamp_ns) for r in records],
        delta=delta, merged=dict(labeler.merged), novel=dict(labeler.novel))
    if out_path is not None:
        write_search_outputs(result, out_path, config)
    return result


def _atomic_write_text(path: Path, text: str) -> None:
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", dir=path.parent)
    try:
        with os.fdopen(fd, "w") as fh:
            fh.write(text)
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


def write_search_outputs(result: DiscoveryResult, out_dir: Path, config: DiscoveryConfig | None = None) -> None:
    """``trace.csv`` (rewritten complete), ``trace.png`` and ``discovery.json`` in ``out_dir``."""
    out_dir.mkdir(parents=True, exist_ok=True)
    if result.trace:
        clustering._write_csv(result.trace, out_dir / "trace.csv")
        clustering.plot_trace(result.trace, out_dir / "trace.png")
    summary = result.summary()
    if config is not None:
        summary["config"] = config.to_dict()
    _atomic_write_text(out_dir / "discovery.json", json.dumps(summary, indent=1, sort_keys=True, default=float))


# ------------------------------------------------------------------------------------------------
# map building: segment -> integrate -> render (shared by scim discover, the nodes and the demo)
# ------------------------------------------------------------------------------------------------


def build_records(frames: Iterable[Any], segmenter: Any, semantic_map: Any, feature_step: int = 5,
                  batch_size: int = 4, keep_entropy: bool = True, progress: Progress | None = None,
                  frame_id: str = "camera",
                  predict_fn: Callable[[Sequence[Any]], Any] | None = None) -> list[FrameRecord]:
    """Run the trajectory through the map and return one :class:`FrameRecord` per frame.

    ``frames`` yield objects with ``index, stamp_ns, color, depth, pose, K`` (``core.scene.Frame``).
    Pass 1 segments (batches of ``batch_size``) and integrates every frame into ``semantic_map``
    (``integrate(depth, K, pose, labels, uncertainty)``); features are kept every ``feature_step``-th
    frame (memory). Pass 2 renders the finished map into every pose (``render(K, pose, W, H)``).
    ``predict_fn(frames) -> SegmentationResult`` replaces ``segmenter.predict`` (e.g. ground-truth-derived
    predictions in tests).
    """
    if feature_step < 1:
        raise DiscoveryError(f"feature_step must be >= 1, got {feature_step}")
    if segmenter is None and predict_fn is None:
        raise DiscoveryError("build_records needs a segmenter or a predict_fn")
    kept: list[FrameRecord] = []
    batch: list[Any] = []

    def flush() -> None:
        if not batch:
            return
        if predict_fn is not None:
            res = predict_fn(list(batch))
        else:
            res = segmenter.predict(np.stack([np.asarray(f.color) for f in batch]), batch_size=batch_size,
                                    return_logits=False)
        for i, f in enumerate(batch):
            pos = len(kept)
            semantic_map.integrate(np.asarray(f.depth, np.float32), np.asarray(f.K, np.float64),
                                   np.asarray(f.pose, np.float64), res.labels[i], res.uncertainty[i])
            kept.append(FrameRecord(
                index=int(f.index), stamp_ns=int(f.stamp_ns), color=np.asarray(f.color), pose=np.asarray(f.pose),
                K=np.asarray(f.K), rendering=None, pred_labels=res.labels[i],
                entropy=res.entropy[i] if keep_entropy else None,
                features=res.features[i].copy() if pos % feature_step == 0 else None, frame_id=frame_id))
        _emit(progress, "mapping", len(kept), 0)
        batch.clear()

    for f in frames:
        batch.append(f)
        if len(batch) >= batch_size:
            flush()
    flush()
    if not kept:
        raise DiscoveryError("no frames to build the map from")
    for i, rec in enumerate(kept):
        rec.rendering = semantic_map.render(rec.K, rec.pose, rec.width, rec.height)
        _emit(progress, "rendering", i + 1, len(kept))
    return kept
