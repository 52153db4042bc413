"""The comparison study (the paper's Table 1 and ablation), offline, on synthetic scenes.

For every scene (``seed:novel``; evaluation seeds 0..99 are disjoint from the pretraining seeds, so
the base model has never seen the room nor the novel object) the ROS-free core runs once through
the map (:func:`prepare_scene`: segment -> integrate -> render every pose of the training trajectory
``_00``, then the base model and the rendered map evaluated); then, once per discovery seed
(``BenchConfig.discovery_seeds``), :func:`run_scene` runs everything that depends on the seed on those
shared records:

- SCIM (``discovery.pipeline.run_discovery``) with every descriptor set of the ablation; the clusters
  (unsupervised: cluster c -> id c+1, noise 0) and the pseudo-labels are evaluated on ``_00``;
- Nakajima (MCL; seg + geom and seg only): its clusters are compiled into pseudo-labels with
  SCIM's own rules (``compile_clusters``) so the comparison is fair;
- Uhlemeyer (with and without the map);
- beyond the paper (``keep_uncertain_novel``, 0 = off): the clusters of the SCIM row recompiled with
  one extra pseudo-label rule (a cluster with at least that share of uncertain pixels never merges
  into a known class), no new optimisation; its own Table-1 row and ablation line, never used by the goals;
- "adapted X": the base model fine-tuned (``adaptation.training.train``) on X's pseudo-labels of
  ``_00``, then evaluated on ``_00`` and on the new ``_01``.

:func:`run_benchmark` writes ``report.md`` (``benchmark_report``), ``results.json`` and one folder per
scene and discovery seed (``scenes/<name>/seed_<s>/``: adapted checkpoints, discovery traces, pictures
of the first seed, ``scene.json``). A finished run's ``scene.json`` is reused when its configuration
(with its seed) matches, so a re-run after a crash resumes.
"""

from __future__ import annotations

import copy
import json
import time
import warnings
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from scim_ros.adaptation import training
from scim_ros.data import classes
from scim_ros.data.atomic import atomic_write_text
from scim_ros.data.scene import Scene
from scim_ros.discovery import descriptors as ds
from scim_ros.discovery import pipeline as dc
from scim_ros.evaluation import baselines
from scim_ros.evaluation.metrics import result_to_json
from scim_ros.experiments import reporting as experiment
from scim_ros.experiments.benchmark_config import (
    BASE_DESCRIPTORS,
    M_BASE,
    M_NAK_GEOM,
    M_NAK_SEG,
    M_SCIM,
    M_SCIM_NOFM,
    M_SCIM_UNC,
    M_UHL,
    M_UHL_MAP,
    METHOD_SLUGS,
    NAMES_SHORT,
    UNC_SUFFIX,
    BenchConfig,
    BenchmarkError,
    SceneSpec,
    model_digest,
    resolve_model,
    run_folder,
    variant_label,
    variant_slug,
)
from scim_ros.experiments.benchmark_pictures import map_picture, pipeline_picture, world_up
from scim_ros.experiments.benchmark_report import write_report
from scim_ros.experiments.compile_clusters import compile_from_clusters, compile_labeler, same_pseudolabels
from scim_ros.experiments.objective_truth import correlation, objective_vs_truth
from scim_ros.mapping.semantic_map import SemanticMap
from scim_ros.perception import segmentation as seg
from scim_ros.synth.cache import cached_scene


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


def run_benchmark(cfg: BenchConfig, scenes: Sequence[SceneSpec], model: str | None, report: Path, log: Log,
                  resume: bool = True, t_start: float | None = None) -> Path:
    """Every scene (reusing a finished ``scene.json`` of the same configuration when ``resume``), then the report.

    ``model``: see :func:`resolve_model` (its path and digest go into ``cfg``); ``report``: the ``.md``
    path, next to which ``results.json`` and ``scenes/`` go. Returns the report's path.
    """
    import torch

    t_start = time.time() if t_start is None else t_start
    torch.set_num_threads(max(1, cfg.threads))
    log("base model")
    model_path = resolve_model(model)
    cfg.model = str(model_path)
    cfg.model_digest = model_digest(model_path)
    log.info(f"checkpoint {model_path}")
    report = Path(report)
    if report.suffix != ".md":
        raise BenchmarkError(f"--out {report}: the report must be a .md file (pictures go next to it)")
    out_dir = report.parent
    out_dir.mkdir(parents=True, exist_ok=True)
    results = []
    seeds = cfg.discovery_seeds
    with warnings.catch_warnings():
        # skopt re-proposing an evaluated integer point is expected with integer dimensions; not news per call
        warnings.filterwarnings("ignore", message="The objective has been evaluated at point", category=UserWarning)
        for k, spec in enumerate(scenes):
            runs: dict[int, dict[str, Any]] = {}
            for j, s in enumerate(seeds):
                log.prefix = f"[{k + 1}/{len(scenes)} {spec.name} seed {s}] "
                prev = reusable(out_dir / run_folder(spec.name, s) / "scene.json", cfg.for_seed(s),
                                optimisation=(k == 0 and j == 0), pictures=(j == 0)) if resume else None
                if prev is not None:
                    log(f"reusing {run_folder(spec.name, s)}/scene.json (same configuration)")
                    runs[s] = prev
            todo = [s for s in seeds if s not in runs]
            if todo:
                log.prefix = f"[{k + 1}/{len(scenes)} {spec.name}] "
                data = prepare_scene(spec, cfg, model_path, log)
                for s in todo:
                    j = seeds.index(s)
                    log.prefix = f"[{k + 1}/{len(scenes)} {spec.name} seed {s}] "
                    runs[s] = run_scene(data, cfg.for_seed(s), out_dir / run_folder(spec.name, s), log,
                                        optimisation_figure=(k == 0 and j == 0), pictures=(j == 0))
                del data
            results += [runs[s] for s in seeds]
    log.prefix = ""
    log("report")
    return write_report(out_dir, cfg, results, time.time() - t_start)


def reusable(path: Path, cfg: BenchConfig, optimisation: bool, pictures: bool) -> dict[str, Any] | None:
    """The finished run at ``path`` when it has ``cfg``'s key (and the optimisation figure / pictures asked for)."""
    if not path.is_file():
        return None
    try:
        prev = json.loads(path.read_text())
    except json.JSONDecodeError:
        return None
    if prev.get("key") != cfg.key() or prev.get("discovery_seed") != cfg.seed:
        return None
    if (optimisation and not prev.get("optimisation")) or (pictures and "pipeline" not in prev.get("pictures", {})):
        return None
    return prev


@dataclass
class SceneData:
    """What every discovery seed of a scene shares: the frames, the map, the base model and its figures."""

    spec: SceneSpec
    trajs: list[Path]
    records: list[Any]
    surface: Any
    gts: list[np.ndarray]
    new_colors: list[np.ndarray]
    new_gts: list[np.ndarray]
    base_model: Any
    base_meta: dict[str, Any]
    segmenter: Any
    delta: float
    adaptation: dict[str, dict[str, Any]]     # the base model's row of Table 1
    ablation: dict[str, dict[str, Any]]       # the base model's and the rendered map's ablation rows
    class_pixels: dict[str, int]
    timings: dict[str, float] = field(default_factory=dict)


def prepare_scene(spec: SceneSpec, cfg: BenchConfig, model_path: Path, log: Log) -> SceneData:
    """The scene's frames, its map (segment -> integrate -> render) and the base model's figures (no seed)."""
    timings: dict[str, float] = {}
    novel_ids = (spec.novel,)

    def timed(name: str, t0: float) -> None:
        timings[name] = round(time.perf_counter() - t0, 1)

    def evaluate(pairs: Any) -> dict[str, Any]:
        return experiment.evaluate_predictions(pairs, supervised=True, novel_ids=novel_ids)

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
    class_pixels = np.zeros(classes.NUM_CLASSES + 1, np.int64)
    for g in gts:
        class_pixels += np.bincount(np.asarray(g, np.int64).ravel(), minlength=class_pixels.size)[:class_pixels.size]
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
    adaptation: dict[str, dict[str, Any]] = {M_BASE: {"training": result_to_json(base_train), "new": result_to_json(base_new)}}
    ablation: dict[str, dict[str, Any]] = {
        "base model": {"kind": "base", "info": {"3D": "-"}, "result": result_to_json(base_train)},
        "semantic map": {"kind": "map", "info": {"3D": "yes"}, "result": result_to_json(map_res)},
    }
    timed("base_eval", t0)
    return SceneData(spec=spec, trajs=list(trajs), records=records, surface=surface, gts=gts, new_colors=new_colors,
                     new_gts=new_gts, base_model=base_model, base_meta=base_meta, segmenter=segmenter,
                     delta=float(delta), adaptation=adaptation, ablation=ablation,
                     class_pixels={str(i): int(c) for i, c in enumerate(class_pixels) if i > 0 and c > 0},
                     timings=timings)


def run_scene(data: SceneData, cfg: BenchConfig, scene_dir: Path, log: Log, optimisation_figure: bool = False,
              pictures: bool = True) -> dict[str, Any]:
    """Everything of one scene that depends on the discovery seed (``cfg.seed``, see :meth:`BenchConfig.for_seed`).

    Returns the JSON-able result of that run (also written to ``scene_dir/scene.json``); ``pictures``:
    draw the pipeline, comparison and map pictures.
    """
    scene_dir.mkdir(parents=True, exist_ok=True)
    spec, records, surface, gts, segmenter = data.spec, data.records, data.surface, data.gts, data.segmenter
    new_colors, new_gts, trajs = data.new_colors, data.new_gts, data.trajs
    base_model, base_meta, delta = data.base_model, data.base_meta, data.delta
    timings: dict[str, float] = dict(data.timings)
    novel_ids = (spec.novel,)
    t_scene = time.perf_counter()

    def timed(name: str, t0: float) -> None:
        timings[name] = round(time.perf_counter() - t0, 1)

    def evaluate(pairs: Any, supervised: bool = True) -> dict[str, Any]:
        return experiment.evaluate_predictions(pairs, supervised=supervised, novel_ids=novel_ids)

    adaptation = copy.deepcopy(data.adaptation)
    ablation = copy.deepcopy(data.ablation)
    adapted_models: dict[str, Any] = {}

    train_colors = [r.color for r in records]
    # every method fine-tunes the same base model on the same frames with the same seed: the same crops,
    # so the frozen backbone's output and the base model's targets are computed once for all of them
    teacher_cache = training.TeacherCache()

    def adapt(method: str, pseudolabels: Sequence[np.ndarray], table: dict[int, Any]) -> None:
        t1 = time.perf_counter()
        ckpt = scene_dir / f"adapted_{METHOD_SLUGS[method]}.pt"
        n_novel = sum(1 for v in table.values() if v.get("kind") == "novel")
        log(f"fine-tuning: {method} ({n_novel} novel class(es), {cfg.epochs} epoch(s))")
        tcfg = training.TrainConfig(epochs=cfg.epochs, lr=cfg.lr, batch_size=cfg.batch_size, seed=cfg.seed,
                                    threads=cfg.threads, distill=cfg.distill, train_backbone=cfg.train_backbone)
        tr = training.train([(r.color, p) for r, p in zip(records, pseudolabels)], base=(base_model, base_meta),
                            out=ckpt,
                            config=tcfg, progress=False, classes=table, log=log.info, cache=teacher_cache)
        st = training.state_path(ckpt)
        if st.exists():
            st.unlink()
        model = seg.load_checkpoint(ckpt)
        adapted_models[method] = model
        res = {"training": result_to_json(experiment.evaluate_arrays(model, train_colors, gts, novel_ids=novel_ids)),
               "new": result_to_json(experiment.evaluate_arrays(model, new_colors, new_gts, novel_ids=novel_ids)),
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
                                            "info": {"3D": "-", **weights}, "result": result_to_json(clus)}
        ablation[f"pseudo-labels: {label}"] = {"kind": "pseudolabels", "descriptors": list(names),
                                               "info": {"3D": "yes", **weights}, "result": result_to_json(pls)}
        discovery[label] = {**res.summary(), "clusters_eval": experiment.summary_of(clus),
                            "pseudolabels_eval": experiment.summary_of(pls)}
        log.info(f"weights {weights}, {res.params['n_clusters']} clusters, {res.n_novel} novel class(es); "
                 f"clusters mIoU {experiment.pct(clus['miou'])}, pseudo-labels mIoU {experiment.pct(pls['miou'])} "
                 f"out IoU {experiment.pct(pls['out_iou'])}")
        if optimisation_figure and names == cfg.scim_descriptors:
            log("optimisation figure: objective vs true clustering mIoU over the calls")
            opt = objective_vs_truth(res, gts, cfg.opt_points, cfg.seed)
            opt["correlation"] = correlation(opt["objective"], opt["true_miou"])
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
            "keep_uncertain_novel": share, "info": {"3D": "yes", **weights}, "result": result_to_json(pls)}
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
    if pictures:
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
                                                     "result": result_to_json(clus)}
        ablation[f"Nakajima pseudo-labels: {label}"] = {"kind": "pseudolabels", "info": {"3D": "yes"},
                                                        "result": result_to_json(pls)}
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
            "kind": "pseudolabels", "info": {"3D": "yes" if use_map else "-"}, "result": result_to_json(pls)}
        discovery[f"Uhlemeyer{' + map' if use_map else ''}"] = {
            "n_novel_segments": ur.n_novel_segments, "chosen_cluster": ur.chosen_cluster,
            "pseudolabels_eval": experiment.summary_of(pls), "classes": {str(k): v for k, v in ur.classes.items()}}
        timings[f"discovery Uhlemeyer{' + map' if use_map else ''}"] = round(time.perf_counter() - t1, 1)
        adapt(method, ur.pseudolabels, ur.classes)

    # --- pictures (the first discovery seed's) ----------------------------------------------------------
    pics: dict[str, str] = {}
    if pictures:
        t0 = time.perf_counter()
        log("pictures")
        pics["pipeline"] = "pipeline.png"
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
        timed("pictures", t0)
    if opt is not None:
        pics["optimisation"] = "optimisation.png"

    timings["total"] = round(time.perf_counter() - t_scene, 1)
    out = {"seed": spec.seed, "novel": spec.novel, "novel_name": classes.class_name(spec.novel), "name": spec.name,
           "discovery_seed": cfg.seed, "folder": run_folder(spec.name, cfg.seed),
           "trajectories": [str(p) for p in trajs], "frames": len(records), "delta": float(delta),
           "novel_pixels_training": int(data.class_pixels.get(str(spec.novel), 0)),
           "class_pixels": dict(data.class_pixels),
           "adaptation": adaptation, "ablation": ablation, "discovery": discovery, "optimisation": opt,
           "pictures": pics, "timings": timings, "key": cfg.key()}
    atomic_write_text(scene_dir / "scene.json", json.dumps(out, indent=1, default=float))
    return out
