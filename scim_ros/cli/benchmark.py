"""``scim benchmark``: the paper's comparison, offline, on synthetic scenes -> a markdown report.

For every scene (``seed:novel``; evaluation seeds 0..99 are disjoint from the pretraining seeds, so
the base model has never seen the room nor the novel object) the ROS-free core runs once through
the map (``core.discovery.build_records``: segment -> integrate -> render every pose of the
training trajectory ``_00``); everything else shares those records:

- the base model and the rendered map, evaluated on ``_00`` (and the base model on ``_01``);
- SCIM (``core.discovery.run_discovery``) with every descriptor set of the ablation; the clusters
  (unsupervised: cluster c -> id c+1, noise 0) and the pseudo-labels are evaluated on ``_00``;
- Nakajima (MCL; seg + geom and seg only): its clusters are compiled into pseudo-labels with
  SCIM's own rules (``core.pseudolabels.PseudoLabeler``) so the comparison is fair;
- Uhlemeyer (with and without the map);
- beyond the paper (``--keep-uncertain-novel``, on by default, 0 = off): the clusters of the SCIM
  row recompiled with one extra pseudo-label rule (a cluster with at least that share of uncertain
  pixels never merges into a known class; ``PseudoLabeler(keep_uncertain_novel=...)``), no new
  optimisation; its own Table-1 row and ablation line, never used by the goals;
- "adapted X": the base model fine-tuned (``core.training.train``) on X's pseudo-labels of
  ``_00``, then evaluated (``core.experiment.evaluate_model``) on ``_00`` and on the new ``_01``.

Writes ``report.md`` (Table 1 with per-scene and average rows, the goals, per-scene ablation
tables with the optimised descriptor weights, pictures), ``results.json`` and per-scene folders
(``scenes/<name>/``: adapted checkpoints, discovery traces, pictures, ``scene.json``). A finished
scene's ``scene.json`` is reused when the configuration matches, so a re-run after a crash resumes.
"""

from __future__ import annotations

import argparse
import copy
import hashlib
import json
import sys
import time
from collections.abc import Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

REPO = Path(__file__).resolve().parents[2]
NAMES_SHORT = {"segmentation": "seg", "geometric": "geom", "visual": "visual", "dino": "dino", "imagenet": "imgn"}
BASE_DESCRIPTORS = ("segmentation", "geometric", "visual")
DEFAULT_SCENES = "0:television,1:books,2:towel"

# method names of Table 1 (row order)
M_BASE = "base model"
M_NAK_GEOM = "adapted Nakajima: seg + geom"
M_NAK_SEG = "adapted Nakajima: seg only"
M_UHL = "adapted Uhlemeyer"
M_UHL_MAP = "adapted Uhlemeyer + map"
M_SCIM = "SCIM (all descriptors)"
M_SCIM_NOFM = "SCIM without foundation features"
M_SCIM_UNC = "SCIM + uncertain-cluster rule (beyond the paper)"
BASELINES = (M_NAK_GEOM, M_NAK_SEG, M_UHL, M_UHL_MAP)
METHODS = (M_BASE, M_NAK_GEOM, M_NAK_SEG, M_UHL, M_UHL_MAP, M_SCIM, M_SCIM_NOFM, M_SCIM_UNC)   # Table 1 order
METHOD_SLUGS = {M_NAK_GEOM: "nakajima_seg_geom", M_NAK_SEG: "nakajima_seg", M_UHL: "uhlemeyer",
                M_UHL_MAP: "uhlemeyer_map", M_SCIM: "scim", M_SCIM_NOFM: "scim_no_foundation",
                M_SCIM_UNC: "scim_uncertain_rule"}
UNC_SUFFIX = " + uncertain-cluster rule"   # ablation line of the variant: "pseudo-labels: <SCIM set>" + this
DEFAULT_KEEP_UNCERTAIN = 0.6


class BenchmarkError(ValueError):
    """Bad benchmark arguments (scene list, sizes, weights)."""


# ------------------------------------------------------------------------------------------------
# configuration
# ------------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class SceneSpec:
    seed: int
    novel: int

    @property
    def name(self) -> str:
        from scim_ros.data.classes import class_name

        return f"synth_{self.seed}_{class_name(self.novel).replace(' ', '_')}"


def parse_scenes(text: str) -> list[SceneSpec]:
    """``"0:25,1:books,2:towel"`` -> scene specs (novel by NYU40 id or name)."""
    from scim_ros.data import classes

    out = []
    for part in (p.strip() for p in text.split(",")):
        if not part:
            continue
        seed_s, sep, novel_s = part.partition(":")
        if not sep:
            raise BenchmarkError(f"--scenes entry {part!r} must be SEED:NOVEL (e.g. 0:television or 0:25)")
        try:
            seed = int(seed_s)
        except ValueError:
            raise BenchmarkError(f"--scenes entry {part!r}: seed {seed_s!r} is not an integer") from None
        try:
            novel = int(novel_s) if novel_s.strip().isdigit() else classes.nyu40_id(novel_s.strip())
        except KeyError as e:
            raise BenchmarkError(f"--scenes entry {part!r}: {e}") from None
        if novel not in classes.NOVEL_CLASS_IDS:
            raise BenchmarkError(f"--scenes entry {part!r}: novel class {novel} is not one of the outlier classes "
                                 f"{classes.NOVEL_CLASS_IDS} (television, books, towel)")
        if not 0 <= seed < 100:
            raise BenchmarkError(f"--scenes entry {part!r}: evaluation seeds are 0..99 (others are pretraining "
                                 f"or validation scenes the base model may have seen)")
        out.append(SceneSpec(seed, novel))
    if not out:
        raise BenchmarkError("--scenes is empty")
    return out


def _discovery_default(name: str) -> Any:
    """A default of :class:`core.discovery.DiscoveryConfig` (the graph's and `scim discover`'s too)."""
    from scim_ros.discovery.pipeline import DiscoveryConfig

    return getattr(DiscoveryConfig(), name)


def _trainer_default(name: str) -> Any:
    """A default of the trainer's :class:`TrainConfig` (one place for the fine-tuning defaults)."""
    from scim_ros.adaptation.training import TrainConfig

    return getattr(TrainConfig(), name)


@dataclass
class BenchConfig:
    """Everything that changes the numbers (stored in results.json and in each scene's cache key)."""

    frames: int = 60
    width: int = 320
    height: int = 240
    n_calls: int = 100
    epochs: int = field(default_factory=lambda: _trainer_default("epochs"))
    seed: int = 0
    frame_step: int = 5
    samples_per_frame: int = 100
    nakajima_calls: int = 50
    nakajima_frame_step: int = 20
    voxel_size: float = 0.03
    lr: float = field(default_factory=lambda: _trainer_default("lr"))
    batch_size: int = 8
    # beyond the paper: the trainer's distillation weight on unlabelled pixels (0 = the paper's fine-tuning)
    distill: float = field(default_factory=lambda: _trainer_default("distill"))
    # beyond the paper: the trainer's choice of fine-tuning the backbone too (False = the heads only)
    train_backbone: bool = field(default_factory=lambda: _trainer_default("train_backbone"))
    threads: int = 2
    ablation: tuple[tuple[str, ...], ...] = (("segmentation",), ("segmentation", "geometric"),
                                             ("segmentation", "visual"), BASE_DESCRIPTORS)
    foundation: tuple[str, ...] = ()
    dino_weights: str | None = None
    imagenet_weights: str | None = None
    resnet_arch: str = "resnet101"
    min_novel_pixels: int = 1000
    opt_points: int = 40             # traced calls re-evaluated for the optimisation figure
    # beyond the paper: share of uncertain pixels from which a SCIM cluster never merges (0 = no such row)
    keep_uncertain_novel: float = DEFAULT_KEEP_UNCERTAIN
    # beyond the paper: SCIM keeps the fewest-clusters call within this of the best objective (0 = argmax)
    select_tolerance: float = field(default_factory=lambda: _discovery_default("select_tolerance"))
    model: str = ""
    model_digest: str = ""
    extra: dict[str, Any] = field(default_factory=dict)

    @property
    def scim_descriptors(self) -> tuple[str, ...]:
        return BASE_DESCRIPTORS + tuple(self.foundation)

    def variants(self) -> list[tuple[str, ...]]:
        """Descriptor sets to run: the ablation plus SCIM's (with and without foundation features)."""
        out: list[tuple[str, ...]] = []
        for v in [*self.ablation, BASE_DESCRIPTORS, self.scim_descriptors]:
            if tuple(v) not in out:
                out.append(tuple(v))
        return out

    def key(self) -> str:
        d = asdict(self)
        d.pop("threads")
        d.pop("opt_points")
        if not d["keep_uncertain_novel"]:   # variant off: the key of a configuration without it (old caches)
            d.pop("keep_uncertain_novel")
        return hashlib.sha1(json.dumps(d, sort_keys=True, default=str).encode()).hexdigest()[:16]


def variant_label(names: Sequence[str]) -> str:
    return " + ".join(NAMES_SHORT.get(n, n) for n in names)


def variant_slug(names: Sequence[str]) -> str:
    return "_".join(NAMES_SHORT.get(n, n) for n in names)


# ------------------------------------------------------------------------------------------------
# logging
# ------------------------------------------------------------------------------------------------


class Log:
    """Progress lines with elapsed time; ``quiet`` keeps only the step lines."""

    def __init__(self, quiet: bool = False) -> None:
        self.t0 = time.time()
        self.quiet = quiet
        self.prefix = ""

    def __call__(self, text: str) -> None:
        print(f"[benchmark +{time.time() - self.t0:6.0f}s] {self.prefix}{text}", flush=True)

    def info(self, text: str) -> None:
        if not self.quiet:
            print(f"{'':21}{self.prefix}  {text}", flush=True)


# ------------------------------------------------------------------------------------------------
# helpers
# ------------------------------------------------------------------------------------------------


def _atomic_text(path: Path, text: str) -> None:
    from scim_ros.data.atomic import atomic_write_text

    atomic_write_text(path, text)


def _jsonable(res: dict[str, Any] | None) -> dict[str, Any] | None:
    from scim_ros.evaluation.metrics import result_to_json

    return None if res is None else result_to_json(res)


def compile_from_clusters(records: Sequence[Any], clusters: Sequence[np.ndarray], delta: float,
                          min_novel_pixels: int = 1000, max_novel: int = 10, iou_threshold: float = 0.5,
                          keep_uncertain_novel: float | None = None, n_clusters: int | None = None
                          ) -> tuple[list[np.ndarray], dict[int, dict[str, Any]]]:
    """Pseudo-labels from any dense clustering with SCIM's rules.

    Used for Nakajima (its clusters get SCIM's rules: a fair comparison) and for the beyond-the-paper
    variant (SCIM's own clusters recompiled with ``keep_uncertain_novel``: a cluster with at least this
    share of uncertain pixels never merges). With ``keep_uncertain_novel=None`` and SCIM's clusters it
    gives ``run_discovery``'s pseudo-labels (same labeler, same ids: novel ids after the rendered ones).
    """
    out, labeler = compile_labeler(records, clusters, delta, min_novel_pixels, max_novel, iou_threshold,
                                   keep_uncertain_novel, n_clusters)
    return out, labeler.classes()


def compile_labeler(records: Sequence[Any], clusters: Sequence[np.ndarray], delta: float,
                    min_novel_pixels: int = 1000, max_novel: int = 10, iou_threshold: float = 0.5,
                    keep_uncertain_novel: float | None = None, n_clusters: int | None = None
                    ) -> tuple[list[np.ndarray], Any]:
    """:func:`compile_from_clusters` returning the fitted ``PseudoLabeler`` (its merges and novel ids)."""
    from scim_ros.discovery import pipeline as discovery
    from scim_ros.discovery import pseudolabels as pl

    if len(records) != len(clusters):
        raise ValueError(f"compile_from_clusters: {len(records)} records but {len(clusters)} cluster frames")
    top = max((int(np.max(c)) for c in clusters if np.size(c)), default=-1) + 1
    n_clusters = max(top, int(n_clusters or 0), 0)
    labeler = discovery.new_labeler(records, n_clusters, delta, iou_threshold, max_novel, min_novel_pixels,
                                    keep_uncertain_novel)
    hits = []
    for rec, cl in zip(records, clusters):
        r = rec.rendering
        hit = pl.hit_mask(r.labels, r.uncertainty, r.voxel_ids)
        hits.append(hit)
        labeler.update(r.labels, r.uncertainty, cl, hit)
    labeler.fit()
    out = [labeler.label(rec.rendering.labels, rec.rendering.uncertainty, cl, hit)
           for rec, cl, hit in zip(records, clusters, hits)]
    return out, labeler


def same_pseudolabels(a: Sequence[np.ndarray], table_a: dict[int, Any], b: Sequence[np.ndarray],
                      table_b: dict[int, Any]) -> bool:
    """Whether two compilations are identical (then fine-tuning on either gives the same model)."""
    return (len(a) == len(b) and {int(k): v for k, v in table_a.items()} == {int(k): v for k, v in table_b.items()}
            and all(np.array_equal(x, y) for x, y in zip(a, b)))


def objective_vs_truth(result: Any, gts: Sequence[np.ndarray], points: int = 40, seed: int = 0,
                       n_neighbors: int | None = 16, mst_neighbors: int | None = 10) -> dict[str, list[float]]:
    """Re-cluster every k-th traced call of a discovery search; objective and true sample mIoU per call.

    The search's fast HDBSCAN path is rebuilt with the same graph parameters (``FusedGraph``), so the
    labels are the ones the search scored; the truth is the Hungarian mIoU against the ground truth
    of the sample pixels (all samples with a label, not only the confident ones).
    """
    from scim_ros.discovery.graph import FusedGraph
    from scim_ros.discovery.search import matched_miou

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


def _corr(a: Sequence[float], b: Sequence[float]) -> dict[str, float | None]:
    from scipy import stats

    a, b = np.asarray(a, float), np.asarray(b, float)
    if a.size < 3 or np.std(a) == 0 or np.std(b) == 0:
        return {"pearson": None, "spearman": None}
    return {"pearson": float(np.corrcoef(a, b)[0, 1]), "spearman": float(stats.spearmanr(a, b).statistic)}


def world_up(poses: Sequence[np.ndarray]) -> np.ndarray:
    """Up direction of the world from camera poses (optical frame: y points down)."""
    down = np.mean([np.asarray(p)[:3, 1] for p in poses], axis=0)
    n = np.linalg.norm(down)
    return -down / n if n > 0 else np.array([0.0, 0.0, 1.0])


def map_picture(surface: Any, up: np.ndarray, path: Path, max_points: int = 25000, seed: int = 0) -> Path:
    """The semantic map in 3D: voxels coloured by class and by mean uncertainty (ceiling left out)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from scim_ros.data import classes

    pts = np.asarray(surface.points, np.float64)
    lab = np.asarray(surface.labels)
    unc = np.asarray(surface.uncertainty, np.float64)
    keep = lab != 22  # ceiling hides the room
    idx = np.flatnonzero(keep)
    if idx.size > max_points:
        idx = np.sort(np.random.default_rng(seed).choice(idx, max_points, replace=False))
    pts, lab, unc = pts[idx], lab[idx], unc[idx]
    # rotate so that "up" is z
    z = up / np.linalg.norm(up)
    x = np.cross(z, [1.0, 0, 0]) if abs(z[0]) < 0.9 else np.cross(z, [0, 1.0, 0])
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    P = (pts - pts.mean(0)) @ np.stack([x, y, z], 1)
    fig = plt.figure(figsize=(11, 5))
    for k, (title, colours) in enumerate((
            ("map: class", classes.palette()[np.clip(lab, 0, 255)] / 255.0),
            ("map: uncertainty (brighter = more uncertain)", None))):
        ax = fig.add_subplot(1, 2, k + 1, projection="3d")
        if colours is None:
            ok = np.isfinite(unc)
            lo, hi = (np.percentile(unc[ok], [2, 98]) if ok.any() else (0.0, 1.0))
            sc = ax.scatter(P[:, 0], P[:, 1], P[:, 2], c=np.where(ok, unc, lo), cmap="magma", vmin=lo, vmax=hi,
                            s=0.5, linewidths=0)
            fig.colorbar(sc, ax=ax, shrink=0.6)
        else:
            ax.scatter(P[:, 0], P[:, 1], P[:, 2], c=colours, s=0.5, linewidths=0)
        ax.set_title(title, fontsize=9)
        ax.view_init(elev=55, azim=-60)
        ax.set_axis_off()
    fig.tight_layout()
    from scim_ros.data.atomic import atomic_save_figure

    return atomic_save_figure(fig, path, dpi=100)


def pipeline_picture(path: Path, records: Sequence[Any], gts: Sequence[np.ndarray], clusters: Sequence[np.ndarray],
                     pseudolabels: Sequence[np.ndarray], n_frames: int = 3,
                     extra: dict[str, Sequence[np.ndarray]] | None = None) -> Path:
    """Training trajectory: rgb / ground truth / base prediction / rendered map / rendered uncertainty /
    SCIM clusters / SCIM pseudo-labels (then ``extra``: title -> label images per record), a few frames."""
    from scim_ros.experiments import reporting as ex

    picks = np.unique(np.linspace(0, len(records) - 1, n_frames).round().astype(int))
    rows = []
    for i in picks:
        r = records[i]
        rows.append([r.color, ex.colorize(gts[i]), ex.colorize(r.pred_labels), ex.colorize(r.rendering.labels),
                     ex.heat(r.rendering.uncertainty), ex.colorize(ex.cluster_ids(clusters[i])),
                     ex.colorize(pseudolabels[i]), *[ex.colorize(imgs[i]) for imgs in (extra or {}).values()]])
    titles = ["rgb", "ground truth", "base prediction", "rendered map", "rendered uncertainty", "SCIM clusters",
              "SCIM pseudo-labels", *(extra or {})]
    return ex.save_png(path, ex.side_by_side(rows, titles))


# ------------------------------------------------------------------------------------------------
# one scene
# ------------------------------------------------------------------------------------------------


def run_scene(spec: SceneSpec, cfg: BenchConfig, model_path: Path, scene_dir: Path, log: Log,
              optimisation_figure: bool = False) -> dict[str, Any]:
    """Everything for one scene; returns the JSON-able scene result (also written to ``scene.json``)."""
    from scim_ros.adaptation import training
    from scim_ros.data import classes
    from scim_ros.data.scene import Scene
    from scim_ros.discovery import descriptors as ds
    from scim_ros.discovery import pipeline as dc
    from scim_ros.evaluation import baselines
    from scim_ros.experiments import reporting as experiment
    from scim_ros.mapping.semantic_map import SemanticMap
    from scim_ros.perception import segmentation as seg
    from scim_ros.synth.cache import cached_scene

    scene_dir.mkdir(parents=True, exist_ok=True)
    timings: dict[str, float] = {}
    novel_ids = (spec.novel,)
    t_scene = time.perf_counter()

    def timed(name: str, t0: float) -> None:
        timings[name] = round(time.perf_counter() - t0, 1)

    def evaluate(pairs: Any, supervised: bool = True) -> dict[str, Any]:
        return experiment.evaluate_predictions(pairs, supervised=supervised, novel_ids=novel_ids)

    t0 = time.perf_counter()
    log(f"scene: synthetic seed {spec.seed} with a {classes.class_name(spec.novel)} "
        f"({cfg.frames} frames, {cfg.width}x{cfg.height})")
    trajs = cached_scene(spec.seed, novel=novel_ids, n_frames=cfg.frames, width=cfg.width, height=cfg.height,
                         threads=cfg.threads)
    frames = list(Scene.open(trajs[0]).frames())
    gts = [f.labels for f in frames]
    new_frames = [(f.color, f.labels) for f in Scene.open(trajs[1]).frames()]
    new_colors, new_gts = [c for c, _ in new_frames], [g for _, g in new_frames]
    del new_frames
    if any(g is None for g in gts) or any(g is None for g in new_gts):
        raise BenchmarkError(f"{trajs[0].parent} has frames without ground truth")
    timed("scene", t0)
    log.info(f"training trajectory {trajs[0]}; new trajectory {trajs[1]}")

    t0 = time.perf_counter()
    log("map: segment -> integrate -> render every pose of the training trajectory")
    base_model, base_meta = seg.load_model(model_path)   # in memory: the file may be replaced meanwhile
    segmenter = seg.Segmenter(copy.deepcopy(base_model), base_meta)
    delta = segmenter.delta
    if delta is None:
        raise BenchmarkError(f"model {model_path} has no calibrated delta (meta['uncertainty']['delta'])")
    smap = SemanticMap(voxel_size=cfg.voxel_size, num_classes=max(segmenter.class_ids), o3d_threads=cfg.threads,
                       torch_threads=cfg.threads)
    records = dc.build_records(frames, segmenter, smap, feature_step=1, batch_size=4)
    surface = smap.surface()
    del frames
    timed("map", t0)
    log.info(f"{len(records)} frames, {len(surface.points)} surface voxels, delta {delta:.3f}")

    t0 = time.perf_counter()
    log("evaluation: base model (both trajectories) and the rendered map")
    base_train = evaluate(experiment.records_to_eval_pairs(records, gts, "pred"))
    base_new = experiment.evaluate_arrays(segmenter, new_colors, new_gts, novel_ids=novel_ids)
    map_res = evaluate(experiment.records_to_eval_pairs(records, gts, "render"))
    adaptation: dict[str, dict[str, Any]] = {M_BASE: {"training": _jsonable(base_train), "new": _jsonable(base_new)}}
    ablation: dict[str, dict[str, Any]] = {
        "base model": {"kind": "base", "info": {"3D": "-"}, "result": _jsonable(base_train)},
        "semantic map": {"kind": "map", "info": {"3D": "yes"}, "result": _jsonable(map_res)},
    }
    timed("base_eval", t0)

    adapted_models: dict[str, Any] = {}

    train_colors = [r.color for r in records]

    def adapt(method: str, pseudolabels: Sequence[np.ndarray], table: dict[int, Any]) -> None:
        t1 = time.perf_counter()
        ckpt = scene_dir / f"adapted_{METHOD_SLUGS[method]}.pt"
        n_novel = sum(1 for v in table.values() if v.get("kind") == "novel")
        log(f"fine-tuning: {method} ({n_novel} novel class(es), {cfg.epochs} epoch(s))")
        tcfg = training.TrainConfig(epochs=cfg.epochs, lr=cfg.lr, batch_size=cfg.batch_size, seed=cfg.seed,
                                    threads=cfg.threads, distill=cfg.distill, train_backbone=cfg.train_backbone)
        tr = training.train([(r.color, p) for r, p in zip(records, pseudolabels)], base=(base_model, base_meta),
                            out=ckpt,
                            config=tcfg, progress=False, classes=table, log=log.info)
        st = training.state_path(ckpt)
        if st.exists():
            st.unlink()
        model = seg.load_checkpoint(ckpt)
        adapted_models[method] = model
        res = {"training": _jsonable(experiment.evaluate_arrays(model, train_colors, gts, novel_ids=novel_ids)),
               "new": _jsonable(experiment.evaluate_arrays(model, new_colors, new_gts, novel_ids=novel_ids)),
               "checkpoint": str(ckpt), "novel_classes": n_novel, "best_epoch": tr.best_epoch,
               "train_seconds": round(tr.seconds, 1)}
        adaptation[method] = res
        timings[f"adapt {method}"] = round(time.perf_counter() - t1, 1)
        log.info(f"-> out IoU {experiment.pct(res['training']['out_iou'])}/{experiment.pct(res['new']['out_iou'])}, "
                 f"mIoU {experiment.pct(res['training']['miou'])}/{experiment.pct(res['new']['miou'])} "
                 f"(training/new trajectory)")

    # --- SCIM, every descriptor set of the ablation -------------------------------------------------
    settings = ds.DescriptorSettings(dino_weights=cfg.dino_weights, resnet_weights=cfg.imagenet_weights,
                                     resnet_arch=cfg.resnet_arch)
    discovery: dict[str, Any] = {}
    kept: dict[tuple[str, ...], Any] = {}
    opt: dict[str, Any] | None = None
    for names in cfg.variants():
        t1 = time.perf_counter()
        label = variant_label(names)
        log(f"SCIM discovery: {label} ({cfg.n_calls} optimisation calls)")
        dcfg = dc.DiscoveryConfig(frame_step=cfg.frame_step, samples_per_frame=cfg.samples_per_frame,
                                  descriptors=names, n_calls=cfg.n_calls, delta=float(delta), seed=cfg.seed,
                                  min_novel_pixels=cfg.min_novel_pixels, descriptor_settings=settings,
                                  select_tolerance=cfg.select_tolerance)
        res = dc.run_discovery(records, surface, dcfg, out_dir=scene_dir / f"discovery_{variant_slug(names)}")
        clus = experiment.evaluate_clusters(gts, res.clusters, novel_ids)
        pls = evaluate(experiment.records_to_eval_pairs(records, gts, res.pseudolabels))
        weights = {NAMES_SHORT.get(k, k): f"{v:.2f}" for k, v in res.weights.items()}
        ablation[f"clustering: {label}"] = {"kind": "clustering", "descriptors": list(names),
                                            "info": {"3D": "-", **weights}, "result": _jsonable(clus)}
        ablation[f"pseudo-labels: {label}"] = {"kind": "pseudolabels", "descriptors": list(names),
                                               "info": {"3D": "yes", **weights}, "result": _jsonable(pls)}
        discovery[label] = {**res.summary(), "clusters_eval": experiment.summary_of(clus),
                            "pseudolabels_eval": experiment.summary_of(pls)}
        log.info(f"weights {weights}, {res.params['n_clusters']} clusters, {res.n_novel} novel class(es); "
                 f"clusters mIoU {experiment.pct(clus['miou'])}, pseudo-labels mIoU {experiment.pct(pls['miou'])} "
                 f"out IoU {experiment.pct(pls['out_iou'])}")
        if optimisation_figure and names == cfg.scim_descriptors:
            log("optimisation figure: objective vs true clustering mIoU over the calls")
            opt = objective_vs_truth(res, gts, cfg.opt_points, cfg.seed)
            opt["correlation"] = _corr(opt["objective"], opt["true_miou"])
            opt["descriptors"] = list(names)
            experiment.plot_objective_vs_truth(
                opt["call"], opt["objective"], opt["true_miou"], scene_dir / "optimisation.png",
                title=f"{spec.name}, SCIM {label}: objective vs true clustering mIoU of the samples")
        if names in (BASE_DESCRIPTORS, cfg.scim_descriptors):
            kept[names] = res
        timings[f"discovery {label}"] = round(time.perf_counter() - t1, 1)

    scim_res = kept[cfg.scim_descriptors]
    adapt(M_SCIM, scim_res.pseudolabels, scim_res.classes)
    if cfg.foundation:
        nofm = kept[BASE_DESCRIPTORS]
        adapt(M_SCIM_NOFM, nofm.pseudolabels, nofm.classes)
    else:   # the same descriptors: the same pseudo-labels and the same adapted model
        adaptation[M_SCIM_NOFM] = {**adaptation[M_SCIM], "same_as": M_SCIM}

    # --- beyond the paper: SCIM's clusters, pseudo-labels recompiled with the uncertain-cluster rule -----
    extra_pics: dict[str, Sequence[np.ndarray]] = {}
    if cfg.keep_uncertain_novel > 0:
        t1 = time.perf_counter()
        label = variant_label(cfg.scim_descriptors)
        share = float(cfg.keep_uncertain_novel)
        log(f"SCIM + uncertain-cluster rule (beyond the paper): the {label} clusters recompiled, clusters with "
            f">= {100 * share:.0f}% uncertain pixels never merge")
        unc_imgs, labeler = compile_labeler(records, scim_res.clusters, float(delta), cfg.min_novel_pixels,
                                            keep_uncertain_novel=share, n_clusters=int(scim_res.params["n_clusters"]))
        unc_table = labeler.classes()
        pls = evaluate(experiment.records_to_eval_pairs(records, gts, unc_imgs))
        weights = {NAMES_SHORT.get(k, k): f"{v:.2f}" for k, v in scim_res.weights.items()}
        ablation[f"pseudo-labels: {label}{UNC_SUFFIX}"] = {
            "kind": "pseudolabels", "descriptors": list(cfg.scim_descriptors), "beyond_paper": True,
            "keep_uncertain_novel": share, "info": {"3D": "yes", **weights}, "result": _jsonable(pls)}
        identical = same_pseudolabels(unc_imgs, unc_table, scim_res.pseudolabels, scim_res.classes)
        unmerged = sorted(int(k) for k in set(scim_res.merged) - set(labeler.merged))
        discovery[f"{label}{UNC_SUFFIX}"] = {
            "keep_uncertain_novel": share, "same_as_scim": identical, "unmerged_clusters": unmerged,
            "merged": {str(k): int(v) for k, v in labeler.merged.items()},
            "novel": {str(k): int(v) for k, v in labeler.novel.items()},
            "pseudolabels_eval": experiment.summary_of(pls),
            "classes": {str(k): v for k, v in unc_table.items()}}
        n_novel = sum(1 for v in unc_table.values() if v.get("kind") == "novel")
        log.info(f"{len(unmerged)} cluster(s) kept from merging, {n_novel} novel class(es) (SCIM: "
                 f"{scim_res.n_novel}); pseudo-labels mIoU "
                 f"{experiment.pct(pls['miou'])} out IoU {experiment.pct(pls['out_iou'])}")
        timings["discovery uncertain-cluster rule"] = round(time.perf_counter() - t1, 1)
        if identical:   # the rule changed nothing: the same pseudo-labels, the same adapted model
            log.info("the rule changes no merge here: the SCIM model is reused")
            adaptation[M_SCIM_UNC] = {**adaptation[M_SCIM], "same_as": M_SCIM}
        else:
            adapt(M_SCIM_UNC, unc_imgs, unc_table)
        extra_pics["pseudo-labels + rule"] = unc_imgs
    pipeline_picture(scene_dir / "pipeline.png", records, gts, scim_res.clusters, scim_res.pseudolabels,
                     extra=extra_pics)
    extra_pics.clear()
    kept.clear()
    del scim_res

    # --- Nakajima -------------------------------------------------------------------------------------
    nak_step = max(1, min(cfg.nakajima_frame_step, len(records) // 4))
    for method, use_geom in ((M_NAK_GEOM, True), (M_NAK_SEG, False)):
        t1 = time.perf_counter()
        label = "seg + geom" if use_geom else "seg only"
        log(f"Nakajima: {label} ({cfg.nakajima_calls} calls, every {nak_step}th frame)")
        nr = baselines.nakajima_discover(records, float(delta), surface, use_geometry=use_geom,
                                         n_calls=cfg.nakajima_calls, frame_step=nak_step,
                                         samples_per_frame=cfg.samples_per_frame, seed=cfg.seed)
        clus = experiment.evaluate_clusters(gts, nr.clusters, novel_ids)
        pls_imgs, table = compile_from_clusters(records, nr.clusters, float(delta), cfg.min_novel_pixels)
        pls = evaluate(experiment.records_to_eval_pairs(records, gts, pls_imgs))
        ablation[f"Nakajima clustering: {label}"] = {"kind": "clustering", "info": {"3D": "-"},
                                                     "result": _jsonable(clus)}
        ablation[f"Nakajima pseudo-labels: {label}"] = {"kind": "pseudolabels", "info": {"3D": "yes"},
                                                        "result": _jsonable(pls)}
        discovery[f"Nakajima {label}"] = {
            "eta": float(nr.model.eta), "inflation": float(nr.model.inflation), "n_samples": nr.n_samples,
            "clusters_eval": experiment.summary_of(clus), "pseudolabels_eval": experiment.summary_of(pls),
            "classes": {str(k): v for k, v in table.items()}}
        timings[f"discovery Nakajima {label}"] = round(time.perf_counter() - t1, 1)
        adapt(method, pls_imgs, table)

    # --- Uhlemeyer ------------------------------------------------------------------------------------
    for method, use_map in ((M_UHL, False), (M_UHL_MAP, True)):
        t1 = time.perf_counter()
        log(f"Uhlemeyer: {'with' if use_map else 'without'} the map")
        ur = baselines.uhlemeyer_from_records(records, float(delta), use_map=use_map, segmenter=segmenter,
                                              seed=cfg.seed)
        pls = evaluate(experiment.records_to_eval_pairs(records, gts, ur.pseudolabels))
        ablation[f"Uhlemeyer pseudo-labels{' + map' if use_map else ''}"] = {
            "kind": "pseudolabels", "info": {"3D": "yes" if use_map else "-"}, "result": _jsonable(pls)}
        discovery[f"Uhlemeyer{' + map' if use_map else ''}"] = {
            "n_novel_segments": ur.n_novel_segments, "chosen_cluster": ur.chosen_cluster,
            "pseudolabels_eval": experiment.summary_of(pls), "classes": {str(k): v for k, v in ur.classes.items()}}
        timings[f"discovery Uhlemeyer{' + map' if use_map else ''}"] = round(time.perf_counter() - t1, 1)
        adapt(method, ur.pseudolabels, ur.classes)

    # --- pictures -------------------------------------------------------------------------------------
    t0 = time.perf_counter()
    log("pictures")
    pics = {"pipeline": "pipeline.png"}
    shown = {"base": segmenter, "SCIM": adapted_models[M_SCIM], "Nakajima seg+geom": adapted_models[M_NAK_GEOM],
             "Nakajima seg": adapted_models[M_NAK_SEG], "Uhlemeyer": adapted_models[M_UHL],
             "Uhlemeyer+map": adapted_models[M_UHL_MAP]}
    if M_SCIM_UNC in adapted_models:
        shown["SCIM + rule"] = adapted_models[M_SCIM_UNC]
    for t, traj in (("training", trajs[0]), ("new", trajs[1])):
        experiment.comparison_picture(scene_dir / f"comparison_{t}.png", traj, shown)
        pics[f"comparison_{t}"] = f"comparison_{t}.png"
    map_picture(surface, world_up([r.pose for r in records]), scene_dir / "map.png", seed=cfg.seed)
    pics["map"] = "map.png"
    if opt is not None:
        pics["optimisation"] = "optimisation.png"
    timed("pictures", t0)

    class_pixels = np.zeros(classes.NUM_CLASSES + 1, np.int64)
    for g in gts:
        class_pixels += np.bincount(np.asarray(g, np.int64).ravel(), minlength=class_pixels.size)[:class_pixels.size]
    timings["total"] = round(time.perf_counter() - t_scene, 1)
    out = {"seed": spec.seed, "novel": spec.novel, "novel_name": classes.class_name(spec.novel), "name": spec.name,
           "trajectories": [str(p) for p in trajs], "frames": len(records), "delta": float(delta),
           "novel_pixels_training": int(class_pixels[spec.novel]),
           "class_pixels": {str(i): int(c) for i, c in enumerate(class_pixels) if i > 0 and c > 0},
           "adaptation": adaptation, "ablation": ablation, "discovery": discovery, "optimisation": opt,
           "pictures": pics, "timings": timings, "key": cfg.key()}
    _atomic_text(scene_dir / "scene.json", json.dumps(out, indent=1, default=float))
    return out


# ------------------------------------------------------------------------------------------------
# report
# ------------------------------------------------------------------------------------------------


def goals(scenes: Sequence[dict[str, Any]], average: dict[str, Any]) -> list[dict[str, Any]]:
    """The benchmark's goals, each with the values it was judged on."""
    from scim_ros.experiments.reporting import mean_of

    out = []
    better = []
    for sc in scenes:
        a = sc["adaptation"]
        for t in ("training", "new"):
            s, b = a[M_SCIM][t]["miou"], a[M_BASE][t]["miou"]
            better.append((sc["name"], t, s, b, s is not None and b is not None and s > b))
    out.append({"goal": "SCIM improves mIoU over the base model on both trajectories in every scene",
                "met": all(x[-1] for x in better),
                "detail": "; ".join(f"{n} {t}: {100 * s:.1f} vs {100 * b:.1f}" for n, t, s, b, _ in better)})
    per_t = {t: average[M_SCIM][t]["out_iou"] for t in ("training", "new")}
    both = mean_of(per_t.values())
    out.append({"goal": "SCIM reaches an out IoU of at least 40 on average (each trajectory's mean over scenes)",
                "met": all(v is not None and v >= 0.40 for v in per_t.values()),
                "detail": ", ".join(f"{t}: {'-' if v is None else f'{100 * v:.1f}'}" for t, v in per_t.items())
                + (f" (both: {100 * both:.1f})" if both is not None else "")})
    rows = []
    ok = True
    for m in BASELINES:
        for t in ("training", "new"):
            for k in ("out_iou", "miou"):
                s, b = average[M_SCIM][t][k], average[m][t][k]
                win = s is not None and (b is None or s > b)
                ok &= win
                if not win:
                    rows.append(f"{m} {t} {k.replace('_', ' ')}: {'-' if s is None else f'{100 * s:.1f}'} vs "
                                f"{'-' if b is None else f'{100 * b:.1f}'}")
    out.append({"goal": "SCIM beats both baselines (every variant) on average: out IoU and mIoU, both trajectories",
                "met": ok, "detail": "all higher" if ok else "not higher: " + "; ".join(rows)})
    return out


def rule_text(share: float) -> str:
    """What the beyond-the-paper row is, in the report's words."""
    return (f"**Beyond the paper:** the row '{M_SCIM_UNC}' is not the paper's method. It reuses the clustering "
            f"of '{M_SCIM}' (the same descriptors, optimised weights and HDBSCAN parameters: no new optimisation) "
            "and recompiles only its pseudo-labels with one extra rule: a cluster of which at least "
            f"{100 * share:.0f}% of the pixels (those the map renders with a class) are uncertain (rendered "
            "uncertainty >= delta) never merges into a "
            "known class, even when its IoU with a rendered class is above 0.5 (the paper's merge rule); it can "
            "then become a novel class (if it has enough uncertain pixels). Why: a novel object that the map "
            "renders as a known class passes the paper's merge rule, so its cluster is folded into that class "
            "and lost to the pseudo-labels. The model is then fine-tuned and evaluated like the SCIM row (where "
            "the rule changes no merge, the SCIM model is reused). Off with `--keep-uncertain-novel 0`.")


def variant_note(scenes: Sequence[dict[str, Any]], average: dict[str, Any]) -> dict[str, Any] | None:
    """The beyond-the-paper row against the paper's SCIM row on average (None when the row was not run)."""
    if not scenes or any(M_SCIM_UNC not in sc["adaptation"] for sc in scenes):
        return None
    shares = {float(sc["ablation"].get(k, {}).get("keep_uncertain_novel", 0.0))
              for sc in scenes for k in sc["ablation"] if k.endswith(UNC_SUFFIX)}
    share = shares.pop() if len(shares) == 1 else float("nan")

    def f(v: float | None) -> str:
        return "-" if v is None else f"{100 * v:.1f}"

    parts = []
    for t in ("training", "new"):
        u, s = average[M_SCIM_UNC][t], average[M_SCIM][t]
        parts.append(f"{t}: out IoU {f(u['out_iou'])} (SCIM {f(s['out_iou'])}), mIoU {f(u['miou'])} "
                     f"(SCIM {f(s['miou'])})")
    same = [sc["name"] for sc in scenes if sc["adaptation"][M_SCIM_UNC].get("same_as") == M_SCIM]
    text = (f"{M_SCIM_UNC}, share {share:g}, on average: " + "; ".join(parts)
            + (f"; the rule changed no merge in {', '.join(same)}" if same else ""))
    return {"keep_uncertain_novel": share, "average": average[M_SCIM_UNC], "unchanged_scenes": same, "text": text}


def write_report(out_dir: Path, cfg: BenchConfig, scenes: Sequence[dict[str, Any]], seconds: float) -> Path:
    """``report.md`` + ``results.json`` from the scene results."""
    from scim_ros.experiments import reporting as ex

    sections = {}
    for sc in scenes:
        sections[f"{sc['novel_name']} / {sc['name']}"] = {m: sc["adaptation"][m] for m in METHODS
                                                          if m in sc["adaptation"]}
    average = ex.average_results(list(sections.values()))
    sections_avg = {**sections, f"average over {len(scenes)} scenes": average}
    gl = goals(scenes, average)
    note = variant_note(scenes, average)

    fm = ", ".join(cfg.foundation)
    lines = [f"# SCIM benchmark ({len(scenes)} synthetic scenes)", "",
             f"Offline, ROS-free core; base model `{cfg.model}`; {cfg.frames} frames per trajectory at "
             f"{cfg.width}x{cfg.height}; {cfg.n_calls} optimisation calls (Nakajima: {cfg.nakajima_calls}); "
             f"{cfg.epochs} fine-tuning epoch(s) at lr {cfg.lr:g}; seed {cfg.seed}; {seconds / 60:.1f} min in all.",
             "Values in percent. _training_ = the trajectory the pseudo-labels come from (`_00`), _new_ = a new "
             "trajectory in the same room (`_01`). out IoU = IoU of the novel object after the locked Hungarian "
             "matching (the base model cannot score it: its outputs are locked to the known classes).", ""]
    if cfg.foundation:
        lines.append(f"**Foundation-model features used:** {fm} (SCIM row = seg + geom + visual + {fm}).")
    else:
        lines.append("**No foundation-model weights were given** (`--dino` / `--imagenet`): the rows "
                     f"'{M_SCIM}' and '{M_SCIM_NOFM}' use the same descriptors (segmentation + geometric + "
                     "visual), the same pseudo-labels and the same adapted model.")
    if cfg.distill > 0:
        lines += ["", f"**Fine-tuning (beyond the paper), every method alike:** besides the cross-entropy on the "
                      f"pseudo-labels, a distillation loss (weight {cfg.distill:g}) keeps the base model's class "
                      "distribution on the pixels the pseudo-labels leave unlabelled (`core.training`, "
                      "`TrainConfig.distill`; the paper fine-tunes on the pseudo-labels alone: `--distill 0`)."]
    if not cfg.train_backbone:
        lines += ["", "**Fine-tuning (beyond the paper), every method alike:** the heads only (ASPP, decoder, "
                      "classifiers); the backbone keeps the base model's weights (`TrainConfig.train_backbone`; the "
                      "paper fine-tunes the whole network: `--train-backbone`)."]
    if cfg.select_tolerance > 0:
        lines += ["", f"**SCIM's parameter choice (beyond the paper):** of the search calls whose objective is within "
                      f"{cfg.select_tolerance:g} of the best, the one with the fewest clusters is kept (the paper keeps "
                      "the best; `--select-tolerance 0`)."]
    if note is not None:
        lines += ["", rule_text(note["keep_uncertain_novel"])]
    lines += ["", "## Adaptation (the paper's Table 1)", "", ex.adaptation_table(sections_avg), "", "## Goals", ""]
    if note is not None:
        lines += [f"The goals judge the paper's method, the row '{M_SCIM}'; the row '{M_SCIM_UNC}' is not "
                  "judged (its line below is for comparison only).", ""]
    for g in gl:
        lines.append(f"- **{'met' if g['met'] else 'NOT met'}** — {g['goal']}: {g['detail']}")
    if note is not None:
        lines.append(f"- _not a goal (beyond the paper)_ — {note['text']}")
    lines += ["", "## Ablation of the information sources (the paper's Tables 2 and 3)", "",
              "Evaluated on the training trajectory. _clustering_ rows: the dense clusters evaluated unsupervised "
              "(Hungarian matching; noise = no prediction); _pseudo-labels_ rows: the compiled pseudo-labels "
              "(supervised ids locked). The descriptor columns are the optimised weights of the fused distance; "
              "3D = uses the map. Nakajima's clusters are compiled with SCIM's pseudo-label rules."
              + (f" _pseudo-labels: ...{UNC_SUFFIX}_ (beyond the paper): the clusters of the SCIM row above it "
                 f"compiled with the uncertain-cluster rule (share {note['keep_uncertain_novel']:g})."
                 if note is not None else ""), ""]
    for sc in scenes:
        cp = {int(k): v for k, v in sc["class_pixels"].items()}
        top = sorted((c for c in cp if c != sc["novel"]), key=lambda c: -cp[c])[:9]
        cols = sorted(top + ([sc["novel"]] if sc["novel"] in cp else []))
        desc_cols = []
        for row in sc["ablation"].values():
            desc_cols += [k for k in row.get("info", {}) if k != "3D" and k not in desc_cols]
        lines += [f"### {sc['name']} ({sc['novel_name']}, {sc['novel_pixels_training']} novel pixels in the "
                  f"training trajectory)", "",
                  ex.ablation_table(sc["ablation"], cols, (sc["novel"],), ["3D", *desc_cols]), "",
                  f"Per-class columns: the {len(top)} largest classes and the novel one (*); mIoU is over every "
                  f"class present.", ""]
    lines += ["## Pictures", ""]
    for sc in scenes:
        rel = f"scenes/{sc['name']}"
        p = sc["pictures"]
        lines += [f"### {sc['name']}", "",
                  "Training trajectory: ground truth, base prediction, rendered map and its uncertainty, SCIM "
                  "clusters and pseudo-labels" + (" (last column: the pseudo-labels with the uncertain-cluster rule, "
                                                  "beyond the paper)" if M_SCIM_UNC in sc["adaptation"] else "")
                  + ":", "", f"![pipeline]({rel}/{p['pipeline']})", "",
                  "Predictions of the base and the adapted models (last column: the base model's uncertainty), "
                  "training and new trajectory:", "",
                  f"![comparison training]({rel}/{p['comparison_training']})", "",
                  f"![comparison new]({rel}/{p['comparison_new']})", "",
                  "The semantic map (class / mean uncertainty per voxel, ceiling hidden):", "",
                  f"![map]({rel}/{p['map']})", ""]
    opt_sc = next((sc for sc in scenes if sc.get("optimisation")), None)
    if opt_sc is not None:
        o = opt_sc["optimisation"]
        c = o["correlation"]
        every = max(1, cfg.n_calls // max(1, cfg.opt_points))
        lines += ["## Optimisation objective vs true clustering performance", "",
                  f"{opt_sc['name']}, SCIM with {variant_label(o['descriptors'])}: "
                  + (f"every {every}-th" if every > 1 else "every")
                  + " optimisation call re-clustered (same fast HDBSCAN graph as the search) and scored "
                  "against the ground truth of all samples (the objective only sees confident rendered labels). "
                  + (f"Pearson r = {c['pearson']:.2f}, Spearman rho = {c['spearman']:.2f} over {len(o['call'])} "
                     "calls." if c["pearson"] is not None else "Too few distinct values for a correlation."), "",
                  f"![optimisation](scenes/{opt_sc['name']}/optimisation.png)", ""]
    lines += ["## Timings (seconds, shared CPU)", "",
              ex.markdown_table(["scene", "map", "total"],
                                [[sc["name"], sc["timings"].get("map"), sc["timings"].get("total")] for sc in scenes]),
              ""]
    report = out_dir / "report.md"
    _atomic_text(report, "\n".join(lines))
    _atomic_text(out_dir / "results.json", json.dumps(
        {"config": asdict(cfg), "scenes": scenes, "average": average, "goals": gl, "beyond_paper": note,
         "seconds": round(seconds, 1)},
        indent=1, default=float))
    return report


# ------------------------------------------------------------------------------------------------
# command line
# ------------------------------------------------------------------------------------------------


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="scim benchmark", description=__doc__.split("\n\n")[0],
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--scenes", default=None, help=f"SEED:NOVEL list (default {DEFAULT_SCENES}; "
                                                  "quick: the same three scenes)")
    ap.add_argument("--frames", type=int, default=None, help="frames per trajectory (default 60; quick 16)")
    ap.add_argument("--size", default=None, help="frame size WxH (default 320x240; quick 160x120)")
    ap.add_argument("--n-calls", type=int, default=None, help="SCIM optimisation calls (default 100, paper 200; quick 8)")
    ap.add_argument("--nakajima-calls", type=int, default=None, help="Nakajima optimisation calls (default 50; quick 6)")
    ap.add_argument("--epochs", type=int, default=None, help="fine-tuning epochs (default 8, the trainer's; quick 1)")
    ap.add_argument("--distill", type=float, default=None,
                    help="beyond the paper: weight of the fine-tuning loss that keeps the base model's answer on "
                         "pixels without a pseudo-label, for every method (default: the trainer's, 1; 0 = the paper)")
    ap.add_argument("--train-backbone", action="store_true",
                    help="fine-tune the backbone too, for every method, as the paper (default: the trainer's, the "
                         "heads only)")
    ap.add_argument("--lr", type=float, default=_trainer_default("lr"),
                    help="fine-tuning learning rate (default: the trainer's; 1e-4 did not learn the novel class on the small model)")
    ap.add_argument("--model", default=None,
                    help="base checkpoint path, or a pretraining config name ('default', 'os16', 'test'); default: 'default'")
    ap.add_argument("--dino", default=None, help="DINO ViT-S/16 weights: adds the dino descriptor to SCIM")
    ap.add_argument("--imagenet", default=None, help="ImageNet ResNet weights: adds the imagenet descriptor to SCIM")
    ap.add_argument("--resnet-arch", default="resnet101", choices=("resnet50", "resnet101"))
    ap.add_argument("--ablation", default=None,
                    help="descriptor sets of the ablation, ';'-separated, each ','-separated "
                         "(default: segmentation;segmentation,geometric;segmentation,visual;"
                         "segmentation,geometric,visual; quick: segmentation;segmentation,geometric,visual)")
    ap.add_argument("--keep-uncertain-novel", type=float, default=DEFAULT_KEEP_UNCERTAIN, metavar="SHARE",
                    help="beyond the paper: adds the row 'SCIM + uncertain-cluster rule' (SCIM's clusters, "
                         "pseudo-labels recompiled so that a cluster with at least SHARE uncertain pixels never "
                         f"merges into a known class); 0 = no such row (default {DEFAULT_KEEP_UNCERTAIN})")
    ap.add_argument("--select-tolerance", type=float, default=_discovery_default("select_tolerance"),
                    help="beyond the paper: SCIM keeps the search call with the fewest clusters among those within "
                         "this of the best objective (0 = the paper's argmax; default: discovery's)")
    ap.add_argument("--quick", action="store_true", help="smoke-test configuration (few frames, few calls, 1 epoch)")
    ap.add_argument("-o", "--out", default=str(REPO / "runs" / "benchmark" / "report.md"),
                    help="report path (pictures, results.json and scenes/ go next to it)")
    ap.add_argument("--seed", type=int, default=0, help="seed of sampling, optimisation and training")
    ap.add_argument("--threads", type=int, default=2, help="torch / open3d threads")
    ap.add_argument("--no-resume", action="store_true", help="recompute scenes even when scene.json matches")
    ap.add_argument("--quiet", action="store_true", help="step lines only")
    return ap


def config_from_args(args: argparse.Namespace) -> tuple[BenchConfig, list[SceneSpec]]:
    from scim_ros.discovery import descriptors as ds

    q = args.quick
    size = args.size or ("160x120" if q else "320x240")
    try:
        width, height = (int(v) for v in size.lower().split("x"))
    except ValueError:
        raise BenchmarkError(f"--size {size!r} must be WxH, e.g. 320x240") from None
    if width < 32 or height < 32:
        raise BenchmarkError(f"--size {size!r}: frames must be at least 32x32")
    frames = args.frames if args.frames is not None else (16 if q else 60)
    if frames < 8:
        raise BenchmarkError(f"--frames {frames}: need at least 8 frames per trajectory")
    ablation_text = args.ablation or ("segmentation;segmentation,geometric,visual" if q else None)
    kw: dict[str, Any] = {}
    if ablation_text:
        sets = tuple(tuple(n.strip() for n in s.split(",") if n.strip()) for s in ablation_text.split(";") if s.strip())
        for s in sets:
            ds.check_names(s)
        kw["ablation"] = sets
    foundation = tuple(n for n, w in (("dino", args.dino), ("imagenet", args.imagenet)) if w)
    for flag, w in (("--dino", args.dino), ("--imagenet", args.imagenet)):
        if w and not Path(w).is_file():
            raise BenchmarkError(f"{flag} {w}: no such weights file")
    cfg = BenchConfig(
        frames=frames, width=width, height=height,
        n_calls=args.n_calls if args.n_calls is not None else (8 if q else 100),
        nakajima_calls=args.nakajima_calls if args.nakajima_calls is not None else (6 if q else 50),
        epochs=args.epochs if args.epochs is not None else (1 if q else _trainer_default("epochs")),
        distill=args.distill if args.distill is not None else _trainer_default("distill"),
        train_backbone=bool(args.train_backbone) or _trainer_default("train_backbone"),
        seed=args.seed, lr=args.lr, threads=args.threads, foundation=foundation,
        dino_weights=args.dino, imagenet_weights=args.imagenet, resnet_arch=args.resnet_arch,
        frame_step=5 if frames >= 40 else 4, min_novel_pixels=1000 if width * height >= 320 * 240 else 250,
        opt_points=10 if q else 40, keep_uncertain_novel=float(args.keep_uncertain_novel),
        select_tolerance=float(args.select_tolerance), **kw)
    if cfg.select_tolerance < 0:
        raise BenchmarkError(f"--select-tolerance {args.select_tolerance:g} must be >= 0")
    if not 0.0 <= cfg.keep_uncertain_novel <= 1.0:
        raise BenchmarkError(f"--keep-uncertain-novel {args.keep_uncertain_novel:g}: a share in 0..1 (0 = off)")
    if not cfg.distill >= 0:
        raise BenchmarkError(f"--distill {args.distill:g} must be >= 0 (0 = off)")
    if cfg.n_calls < 1 or cfg.nakajima_calls < 1 or cfg.epochs < 1:
        raise BenchmarkError("--n-calls, --nakajima-calls and --epochs must be >= 1")
    return cfg, parse_scenes(args.scenes or DEFAULT_SCENES)


def resolve_model(model: str | None) -> Path:
    from scim_ros.adaptation import pretrain
    from scim_ros.perception import segmentation as seg

    name = model or "default"
    if name == "default":   # $SCIM_MODEL, else the shipped model
        return seg.default_checkpoint_path()
    if name in pretrain.CONFIGS:
        return pretrain.cached_base_model(name, progress=True)
    p = Path(name)
    if not p.is_file():
        raise BenchmarkError(f"--model {name}: no such checkpoint (or pretraining config: {sorted(pretrain.CONFIGS)})")
    return p


def _digest(path: Path) -> str:
    st = path.stat()
    return f"{st.st_size}-{int(st.st_mtime)}"


def main(argv: list[str]) -> int:
    import warnings

    args = build_parser().parse_args(argv)
    with warnings.catch_warnings():
        # skopt re-proposing an evaluated integer point is expected with integer dimensions; not news per call
        warnings.filterwarnings("ignore", message="The objective has been evaluated at point", category=UserWarning)
        return _run(args)


def _run(args: argparse.Namespace) -> int:
    t_start = time.time()
    lg = Log(quiet=args.quiet)
    try:
        cfg, scenes = config_from_args(args)
        import torch

        torch.set_num_threads(max(1, args.threads))
        lg("base model")
        model_path = resolve_model(args.model)
        cfg.model = str(model_path)
        cfg.model_digest = _digest(model_path)
        lg.info(f"checkpoint {model_path}")
        out = Path(args.out)
        if out.suffix != ".md":
            raise BenchmarkError(f"--out {out}: the report must be a .md file (pictures go next to it)")
        out_dir = out.parent
        out_dir.mkdir(parents=True, exist_ok=True)
        results = []
        for k, spec in enumerate(scenes):
            lg.prefix = f"[{k + 1}/{len(scenes)} {spec.name}] "
            scene_dir = out_dir / "scenes" / spec.name
            cached = scene_dir / "scene.json"
            if cached.is_file() and not args.no_resume:
                try:
                    prev = json.loads(cached.read_text())
                except json.JSONDecodeError:
                    prev = {}
                if prev.get("key") == cfg.key() and bool(prev.get("optimisation")) == (k == 0):
                    lg(f"reusing {cached} (same configuration)")
                    results.append(prev)
                    continue
            results.append(run_scene(spec, cfg, model_path, scene_dir, lg, optimisation_figure=(k == 0)))
        lg.prefix = ""
        lg("report")
        report = write_report(out_dir, cfg, results, time.time() - t_start)
        text = report.read_text()
        table = text.split("## Adaptation (the paper's Table 1)")[1].split("## Ablation")[0]
        print(table.strip())
        print(f"\nreport:  {report}\nresults: {out_dir / 'results.json'}\ntotal {time.time() - t_start:.0f} s")
    except (BenchmarkError, ValueError, FileNotFoundError) as exc:
        print(f"scim benchmark: {exc}", file=sys.stderr)
        return 1
    return 0
