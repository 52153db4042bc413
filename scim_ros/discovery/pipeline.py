"""Paper steps 4-5 over a finished trajectory: sample, describe, cluster, assign densely, pseudo-label.

:func:`run_discovery` is the one entry point used by the offline ``scim discover`` command, the
ROS finalize service and the demo. :func:`build_records` is the map-building loop they share
(segment every frame -> integrate into the semantic map -> render the map into every pose).

Choices (documented here because they shape the pseudo-labels):

- **Dense assignment needs features on every frame.** The segmentation node publishes features
  only every k-th frame, so frames without features have them recomputed offline with the
  segmentation model (``features_fn``, e.g. :func:`segmenter_features_fn`); then every cell of
  every frame gets the cluster of its nearest sample under the fused distance of the search
  (:func:`~scim_ros.discovery.distance.assign_nearest`, exact, all samples incl. noise). Without
  ``features_fn`` a record lacking features is an error when the ``segmentation`` descriptor is used.
- Cells are upsampled to image resolution with nearest neighbour; pixels without a map hit are
  cluster -1 and pseudo-label 0.
- The contingency between rendered classes and clusters is counted over pixels
  (``discovery.pseudolabels``).
- ``delta`` (the confidence threshold on the rendered uncertainty) has no universal default: it
  depends on the network; ``scim discover`` takes the checkpoint's calibrated
  ``meta["uncertainty"]["delta"]``.
"""

from __future__ import annotations

import json
import os
import time
from collections.abc import Callable, Iterable, Sequence
from concurrent.futures import ThreadPoolExecutor
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from scim_ros.data import conversions as cv
from scim_ros.data.atomic import atomic_save_png, atomic_write_text
from scim_ros.data.bag import BagWriter, default_qos, read_messages
from scim_ros.discovery import descriptors as ds
from scim_ros.discovery import pseudolabels as pl
from scim_ros.discovery.distance import ClusteringInputError, assign_nearest
from scim_ros.discovery.samples import FEATURE_STRIDE, FrameRecord, Samples, draw_samples, frame_cells, pixel_cells
from scim_ros.discovery.search import ClusterSearch, plot_trace, write_trace_csv
from scim_ros.errors import DiscoveryError, NoValidDepthError
from scim_ros.settings import setting

Progress = Callable[[dict[str, Any]], None]


# Beyond the paper: the search keeps the call with the fewest clusters among those whose objective is
# within this of the best (0 = the paper's argmax).  The objective only sees confident samples, so
# settings that shred an uncertain object into many small clusters (or noise) cost it nothing and
# near-ties are common (e.g. 0.420 with 61 clusters vs 0.412 with 13).  Measured with
# bench/bench_select_tolerance.py (40 frames, 60 calls, seeds 0-4): pseudo-label out IoU on the
# benchmark's tuning scenes 0-2 53.3 -> 69.2 (the value was picked there), on scenes 3-5 19.8 -> 20.9
# (seeds 0-2); mIoU 45.9 -> 47.2 / 44.4 -> 44.5.
SELECT_TOLERANCE = 0.08


@dataclass
class DiscoveryConfig:
    """Parameters of discovery (paper defaults where the paper gives them)."""

    frame_step: int = setting(5, "sample every k-th frame (paper: 5)")
    samples_per_frame: int = setting(100, "random feature cells per sampled frame (paper: 100)")
    descriptors: tuple[str, ...] = setting(("segmentation", "geometric", "visual"), "descriptors fused in the clustering")
    n_calls: int = setting(200, "GP optimisation calls of the clustering parameters (paper: 200)")
    max_novel: int = setting(10, "at most this many novel classes (ids 41..)")
    min_novel_pixels: int = setting(1000, "pseudo-labelled pixels a novel class needs")
    iou_threshold: float = setting(0.5, "a cluster merges into a known class above this IoU (paper: 0.5)")
    keep_uncertain_novel: float = setting(0.0, "beyond the paper: a cluster with at least this share of uncertain "
                                               "pixels never merges into a known class (0 = off, the paper's rule)")
    select_tolerance: float = setting(SELECT_TOLERANCE, "beyond the paper: keep the search call with the fewest "
                                                        "clusters among those within this of the best objective "
                                                        "(0 = the paper's argmax)")
    min_cluster_size: tuple[int, int] = setting((2, 100), "HDBSCAN min_cluster_size search range")
    min_samples: tuple[int, int] = setting((1, 5), "HDBSCAN min_samples search range")
    n_neighbors: int = setting(24, "candidate graph of the fast HDBSCAN path (0 = complete graph)")
    min_total_samples: int = setting(20, "fewer samples than this is an error")
    include_noise: bool = setting(True, "the dense assignment searches noise samples too (they map to ignore)")
    assign_threads: int = setting(2, "frames assigned in parallel (the same result; 1 = one at a time)")
    seed: int = setting(0, "seed of sampling and optimisation")
    # computed by the caller, not user settings
    delta: float | None = None           # confident iff rendered uncertainty < delta (required)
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
    """``features_fn`` recomputing a frame's features with a ``perception.segmentation.Segmenter``."""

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
        lab = assign_nearest(q, sample_desc, sample_clusters, weights, alphas, include_noise=include_noise)
        grid[cells.row, cells.col] = lab
    out = upsample_cells(grid, H, W)
    out[np.asarray(record.rendering.voxel_ids) < 0] = -1
    return out


def check_records(records: Sequence[FrameRecord]) -> None:
    """Every record has a colour image and a rendering of the same size (raise naming the frame)."""
    for r in records:
        c = np.asarray(r.color)
        if c.ndim != 3 or c.shape[2] != 3:
            raise DiscoveryError(f"frame {r.index}: color must be H x W x 3, got {c.shape}")
        if r.rendering is None:
            raise DiscoveryError(f"frame {r.index} has no rendering (render the map into its pose first)")
        for name in ("depth", "labels", "uncertainty", "voxel_ids"):
            a = getattr(r.rendering, name, None)
            if a is None or np.shape(a) != c.shape[:2]:
                raise DiscoveryError(f"frame {r.index}: rendering.{name} has shape {np.shape(a)}, expected "
                                     f"{c.shape[:2]}")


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
    check_records(records)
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
    search = ClusterSearch(
        n_calls=config.n_calls, min_cluster_size=tuple(config.min_cluster_size),
        min_samples=tuple(config.min_samples), seed=config.seed, select_tolerance=float(config.select_tolerance),
        trace_csv=(out_path / "trace.csv") if out_path is not None else None,
        progress=lambda i, n, best: _emit(progress, "search", i, n, best=float(best)),
        n_neighbors=int(config.n_neighbors or 0) or None)
    try:
        search.fit(samples.descriptors, confident, labels)
    except ClusteringInputError as exc:
        raise DiscoveryError(f"clustering search failed: {exc}") from exc
    sample_clusters = np.asarray(search.labels_, dtype=np.int64)
    n_clusters = int(sample_clusters.max() + 1) if sample_clusters.size else 0
    timings["search"] = time.perf_counter() - t0
    for k, v in getattr(search, "timing_", {}).items():
        timings[f"search_{k}"] = float(v)

    t0 = time.perf_counter()
    labeler = new_labeler(records, n_clusters, delta, config.iou_threshold, config.max_novel,
                          config.min_novel_pixels, config.keep_uncertain_novel or None)
    clusters: list[np.ndarray] = []

    def assign(pos: int) -> np.ndarray:
        return assign_frame(records[pos], pos, records, ctx, names, samples.descriptors, sample_clusters,
                            search.weights_, search.alphas_, config.feature_stride, config.include_noise)

    # frames are independent: threads overlap their numpy work (which releases the GIL); results in order
    with ThreadPoolExecutor(max_workers=max(1, int(config.assign_threads))) as pool:
        assigned = pool.map(assign, range(len(records)))
        for pos, (rec, cl) in enumerate(zip(records, assigned)):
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


def new_labeler(records: Sequence[Any], n_clusters: int, delta: float, iou_threshold: float = 0.5,
                max_novel: int = 10, min_novel_pixels: int = 1000,
                keep_uncertain_novel: float | None = None) -> pl.PseudoLabeler:
    """The pseudo-labeler of a trajectory: after a class-incremental round the map may already
    render ids 41..; new novel ids come after the largest rendered id."""
    max_label = max((int(np.max(r.rendering.labels)) for r in records if np.size(r.rendering.labels)), default=0)
    n_labels = max(pl.FIRST_NOVEL_ID, max_label + 1)
    return pl.PseudoLabeler(n_clusters, delta, iou_threshold, max_novel, min_novel_pixels, n_labels=n_labels,
                            first_novel_id=n_labels, keep_uncertain_novel=keep_uncertain_novel)


def _atomic_write_text(path: Path, text: str) -> None:
    atomic_write_text(path, text)


def write_search_outputs(result: DiscoveryResult, out_dir: Path, config: DiscoveryConfig | None = None) -> None:
    """``trace.csv`` (rewritten complete), ``trace.png`` and ``discovery.json`` in ``out_dir``."""
    out_dir.mkdir(parents=True, exist_ok=True)
    if result.trace:
        write_trace_csv(result.trace, out_dir / "trace.csv")
        plot_trace(result.trace, out_dir / "trace.png")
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
                  predict_fn: Callable[[Sequence[Any]], Any] | None = None,
                  skipped: dict[str, int] | None = None) -> list[FrameRecord]:
    """Run the trajectory through the map and return one :class:`FrameRecord` per frame.

    ``frames`` yield objects with ``index, stamp_ns, color, depth, pose, K`` (``data.scene.Frame``).
    Pass 1 segments (batches of ``batch_size``) and integrates every frame into ``semantic_map``
    (``integrate(depth, K, pose, labels, uncertainty)``); features are kept every ``feature_step``-th
    frame (memory). Pass 2 renders the finished map into every pose (``render(K, pose, W, H)``).
    ``predict_fn(frames) -> SegmentationResult`` replaces ``segmenter.predict`` (e.g. ground-truth-derived
    predictions in tests). A frame without one valid depth pixel raises :class:`NoValidDepthError` naming
    it, or, when ``skipped`` is given, is left out and counted in ``skipped["no_valid_depth"]``.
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
            try:
                semantic_map.integrate(np.asarray(f.depth, np.float32), np.asarray(f.K, np.float64),
                                       np.asarray(f.pose, np.float64), res.labels[i], res.uncertainty[i])
            except NoValidDepthError as exc:
                if skipped is None:
                    raise NoValidDepthError(f"frame {f.index} (stamp {f.stamp_ns}): {exc}") from exc
                skipped["no_valid_depth"] = skipped.get("no_valid_depth", 0) + 1
                continue
            kept.append(FrameRecord(
                index=int(f.index), stamp_ns=int(f.stamp_ns), color=np.asarray(f.color), pose=np.asarray(f.pose),
                K=np.asarray(f.K), rendering=None, pred_labels=res.labels[i],
                entropy=res.entropy[i].astype(np.float16) if keep_entropy else None,
                features=res.features[i].copy() if pos % feature_step == 0 else None,
                frame_id=str(getattr(f, "frame_id", None) or frame_id)))
        _emit(progress, "mapping", len(kept), 0)
        batch.clear()

    for f in frames:
        batch.append(f)
        if len(batch) >= batch_size:
            flush()
    flush()
    if not kept:
        raise DiscoveryError("no frames to build the map from"
                             + (f" (dropped: {describe_drops(skipped)})" if skipped and any(skipped.values()) else ""))
    for i, rec in enumerate(kept):
        r = semantic_map.render(rec.K, rec.pose, rec.width, rec.height)
        if hasattr(r, "voxel_ids_int32"):  # ids are < 2**31: halve the memory of the longest-lived array
            r.voxel_ids = r.voxel_ids_int32()
        rec.rendering = r
        _emit(progress, "rendering", i + 1, len(kept))
    return kept


# ------------------------------------------------------------------------------------------------
# offline I/O: frames from a bag, pseudo-labels to PNGs + a bag for the trainer
# ------------------------------------------------------------------------------------------------

BAG_TOPICS = {
    "color": "/camera/color/image_raw",
    "camera_info": "/camera/color/camera_info",
    "depth": "/camera/depth/image_raw",
    "pose": "/camera/pose",
}


# why a frame of a bag is left out (``bag_frames`` / ``build_records`` count each in ``stats``)
FRAME_DROPS = {
    "incomplete": "colour, depth or pose never arrived for the stamp",
    "duplicate_stamp": "an earlier frame has the same header stamp (the first is kept)",
    "bad_pose": "non-finite pose or non-unit quaternion",
    "bad_color": "colour image of an unsupported encoding or a wrong size",
    "bad_depth": "depth image of an unsupported encoding or a wrong size",
    "size_mismatch": "depth and colour differ in size",
    "bad_camera_info": "the latest camera info has zero, NaN or non-pinhole intrinsics",
    "no_valid_depth": "no valid depth pixel (all 0, NaN or out of range)",
}


def describe_drops(stats: dict[str, int] | None) -> str:
    """``"3 bad_pose (non-finite pose ...), 1 incomplete (...)"``: the non-zero counts with their reasons."""
    items = [(k, int(v)) for k, v in (stats or {}).items() if v]
    if not items:
        return "none"
    return ", ".join(f"{n} {k}" + (f" ({FRAME_DROPS[k]})" if k in FRAME_DROPS else "") for k, n in items)


def bag_frames(bag: str | os.PathLike, topics: dict[str, str] | None = None, max_frames: int | None = None,
               stats: dict[str, int] | None = None) -> Iterable[Any]:
    """Frames (``index, stamp_ns, color, depth, pose, K, frame_id``) of a bag, paired by header stamp.

    Colour, depth and pose with one header stamp make a frame; the intrinsics are the latest camera
    info. Frames left out are counted by reason in ``stats`` (the keys of :data:`FRAME_DROPS`): stamps
    that stay incomplete, a second frame with a stamp already seen (the first is kept), undecodable
    colour / depth / pose messages, colour and depth of different sizes, a frame whose latest camera
    info is invalid. ``max_frames``: at most this many frames (None: all).
    """
    if max_frames is not None and int(max_frames) < 1:
        raise DiscoveryError(f"max_frames must be >= 1 (or None for all frames), got {max_frames}")
    t = {**BAG_TOPICS, **(topics or {})}
    by_topic = {v: k for k, v in t.items()}
    stats = stats if stats is not None else {}
    for reason in FRAME_DROPS:
        if reason != "no_valid_depth":
            stats.setdefault(reason, 0)
    pending: dict[int, dict[str, Any]] = {}
    yielded: set[int] = set()
    dropped: set[int] = set()
    K: np.ndarray | None = None
    K_bad = False
    n = 0

    def complete(stamp: int) -> SimpleFrame | None:
        """The pending entry of ``stamp`` as a frame (None: dropped and counted)."""
        entry = pending.pop(stamp)
        if K_bad:
            stats["bad_camera_info"] += 1
            dropped.add(stamp)
            return None
        if entry["depth"].shape != entry["color"].shape[:2]:
            stats["size_mismatch"] += 1
            dropped.add(stamp)
            return None
        yielded.add(stamp)
        return SimpleFrame(index=n, stamp_ns=stamp, color=entry["color"], depth=entry["depth"], pose=entry["pose"],
                           K=K.copy(), frame_id=entry["frame_id"])

    for topic, _typ, _t, msg in read_messages(bag, list(t.values())):
        kind = by_topic[topic]
        ready: list[int] = []
        if kind == "camera_info":
            try:
                K, _, _ = cv.camera_info_to_intrinsics(msg)
                K_bad = False
            except cv.ConversionError:
                K_bad = True
            # frames that waited for a camera info
            ready = sorted(s for s, e in pending.items() if {"color", "depth", "pose"} <= set(e))
        else:
            stamp = cv.stamp_to_ns(msg.header.stamp)
            if stamp in yielded or stamp in dropped:
                stats["duplicate_stamp"] += int(kind == "color" and stamp in yielded)
                continue
            entry = pending.setdefault(stamp, {})
            if kind in entry:  # a second message of this kind with the stamp: the first is kept
                stats["duplicate_stamp"] += int(kind == "color")
                continue
            try:
                if kind == "color":
                    entry["color"] = cv.image_to_rgb(msg)
                    entry["frame_id"] = str(msg.header.frame_id)
                elif kind == "depth":
                    entry["depth"] = cv.image_to_depth(msg)
                else:
                    entry["pose"] = cv.pose_to_matrix(msg)
            except (cv.ConversionError, ValueError):
                stats[{"color": "bad_color", "depth": "bad_depth"}.get(kind, "bad_pose")] += 1
                pending.pop(stamp, None)
                dropped.add(stamp)
                continue
            if K is not None and {"color", "depth", "pose"} <= set(entry):
                ready = [stamp]
        for stamp in ready:
            frame = complete(stamp)
            if frame is None:
                continue
            yield frame
            n += 1
            if max_frames is not None and n >= max_frames:
                return
        while len(pending) > 64:  # a stamp that never completed
            pending.pop(min(pending))
            stats["incomplete"] += 1
    stats["incomplete"] += len(pending)


@dataclass
class SimpleFrame:
    index: int
    stamp_ns: int
    color: np.ndarray
    depth: np.ndarray
    pose: np.ndarray
    K: np.ndarray
    frame_id: str = "camera"
    labels: np.ndarray | None = None


def read_pseudolabel_png(path: str | os.PathLike) -> np.ndarray:
    """A pseudo-label PNG back as ``H x W`` uint16."""
    from PIL import Image

    return np.asarray(Image.open(path)).astype(np.uint16)


def write_outputs(result: DiscoveryResult, records: Sequence[FrameRecord], out_dir: str | os.PathLike,
                  storage: str = "mcap", force: bool = False, write_bag: bool = True) -> dict[str, Any]:
    """``pseudolabels/<stamp>.png`` (uint16), ``classes.json`` and the trainer's bag ``pseudolabels_bag``.

    The bag holds ``/scim/pseudolabels`` (mono16), ``/scim/clusters`` (32SC1), ``/camera/color/image_raw``,
    ``/camera/color/camera_info`` (each with its source frame's header) and ``/scim/pseudolabels/classes``
    (std_msgs/String JSON, transient-local). Records with one stamp are an error (the PNGs are named by stamp).
    """
    out = Path(out_dir)
    pdir = out / "pseudolabels"
    if len(records) != len(result.pseudolabels):
        raise DiscoveryError(f"{len(records)} records but {len(result.pseudolabels)} pseudo-labels")
    stamps = [int(r.stamp_ns) for r in records]
    if len(set(stamps)) != len(stamps):
        raise DiscoveryError(f"{len(stamps) - len(set(stamps))} of {len(stamps)} records repeat the header stamp of "
                             "an earlier one; the pseudo-label PNGs are named by stamp (drop the duplicates first)")
    pdir.mkdir(parents=True, exist_ok=True)
    for rec, p in zip(records, result.pseudolabels):
        atomic_save_png(pdir / f"{int(rec.stamp_ns)}.png", p.astype(np.uint16))
    _atomic_write_text(out / "classes.json", json.dumps({str(k): v for k, v in sorted(result.classes.items())},
                                                        indent=1, sort_keys=True))
    report: dict[str, Any] = {"pngs": len(records), "pseudolabels_dir": str(pdir)}
    if write_bag:
        bag_path = out / "pseudolabels_bag"
        w = BagWriter(bag_path, storage=storage, force=force, custom_data={"scim.kind": "pseudolabels"}).open()
        try:
            w.add_topic("/scim/pseudolabels", "sensor_msgs/msg/Image")
            w.add_topic("/scim/clusters", "sensor_msgs/msg/Image")
            w.add_topic("/camera/color/image_raw", "sensor_msgs/msg/Image")
            w.add_topic("/camera/color/camera_info", "sensor_msgs/msg/CameraInfo")
            w.add_topic("/scim/pseudolabels/classes", "std_msgs/msg/String", qos=default_qos(1, transient_local=True))
            t = cv.msg_types("rosbags")
            first = int(records[0].stamp_ns) if records else 0
            w.write("/scim/pseudolabels/classes", first, t.String(data=result.classes_json()))
            for rec, p, c in zip(records, result.pseudolabels, result.clusters):
                hdr = cv.make_header(int(rec.stamp_ns), rec.frame_id, backend="rosbags")
                s = int(rec.stamp_ns)
                w.write("/camera/color/image_raw", s, cv.numpy_to_image(rec.color, "rgb8", hdr, backend="rosbags"))
                w.write("/camera/color/camera_info", s,
                        cv.make_camera_info(rec.K, rec.width, rec.height, hdr, backend="rosbags"))
                w.write("/scim/pseudolabels", s, cv.numpy_to_image(p.astype(np.uint16), "mono16", hdr,
                                                                  backend="rosbags"))
                w.write("/scim/clusters", s, cv.numpy_to_image(c.astype(np.int32), "32SC1", hdr, backend="rosbags"))
            w.close()
        except BaseException:
            w.abort()
            raise
        report["bag"] = str(bag_path)
    return report
