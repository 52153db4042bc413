"""Shared experiment helpers (tables, evaluation of in-memory results) and ``scim benchmark``."""

from __future__ import annotations

import hashlib
import json
from dataclasses import asdict
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest

from scim_ros.cli.main import main as scim
from scim_ros.data.classes import FIRST_NOVEL_ID
from scim_ros.experiments import benchmark_config as bc
from scim_ros.experiments import benchmark_report as br
from scim_ros.experiments import compile_clusters as cc
from scim_ros.experiments import reporting as ex

TV = 25


# ------------------------------------------------------------------------------------------------
# tables
# ------------------------------------------------------------------------------------------------


def test_markdown_table_layout_escaping_and_errors() -> None:
    t = ex.markdown_table(["a", "b", "c"], [[1, None, "x|y"], ["long name", 2.5, ""]], align="lrc")
    lines = t.splitlines()
    assert lines[0] == "| a | b | c |"
    assert lines[1] == "|:---|---:|:---:|"
    assert lines[2] == "| 1 | - | x\\|y |"
    assert lines[3] == "| long name | 2.5 |  |"
    with pytest.raises(ValueError, match="row 0 has 2 cells"):
        ex.markdown_table(["a", "b", "c"], [[1, 2]])
    with pytest.raises(ValueError, match="align"):
        ex.markdown_table(["a", "b"], [], align="lx")
    with pytest.raises(ValueError, match="no columns"):
        ex.markdown_table([], [])


def _res(miou: float | None, out: float | None, per: dict[int, float] | None = None, v: float = 0.5) -> dict:
    return {"miou": miou, "out_iou": out, "v_measure": v, "per_class_iou": per or {}}


def test_adaptation_table_and_average_on_hand_made_results() -> None:
    s1 = {"base model": {"training": _res(0.40, 0.0), "new": _res(0.30, 0.0)},
          "SCIM": {"training": _res(0.50, 0.60), "new": _res(0.45, 0.40)}}
    s2 = {"base model": {"training": _res(0.60, 0.0), "new": _res(0.50, None)},
          "SCIM": {"training": _res(0.70, 0.20), "new": None}}
    avg = ex.average_results([s1, s2])
    assert avg["base model"]["training"]["miou"] == pytest.approx(0.50)
    assert avg["base model"]["new"]["out_iou"] == pytest.approx(0.0)       # None skipped
    assert avg["SCIM"]["training"]["out_iou"] == pytest.approx(0.40)
    assert avg["SCIM"]["new"]["miou"] == pytest.approx(0.45)               # the missing result is skipped
    t = ex.adaptation_table({"tv / s1": s1, "tv / s2": s2, "average": avg})
    lines = t.splitlines()
    assert lines[0] == "| scene | method | out IoU (training) | mIoU (training) | out IoU (new) | mIoU (new) |"
    assert lines[2] == "| tv / s1 | base model | 0 | 40 | 0 | 30 |"
    assert lines[3] == "|  | SCIM | 60 | 50 | 40 | 45 |"
    assert lines[5] == "|  | SCIM | 20 | 70 | - | - |"
    assert lines[6] == "| average | base model | 0 | 50 | 0 | 40 |"
    assert len(lines) == 2 + 6


def test_ablation_table_columns_marks_novel_and_reads_string_keys() -> None:
    rows = {"base model": {"info": {"3D": "-"}, "result": _res(0.5, 0.0, {1: 0.8, 2: 0.7, TV: 0.0}, v=0.61)},
            "pseudo-labels: seg + geom": {"info": {"3D": "yes", "seg": "0.70", "geom": "0.30"},
                                          "result": _res(0.6, 0.4, {"1": 0.81, "2": 0.6, str(TV): 0.4})}}
    t = ex.ablation_table(rows, [1, 2, TV], (TV,), ["3D", "seg", "geom"])
    lines = t.splitlines()
    assert lines[0] == "| variant | 3D | seg | geom | wall | floor | television* | mIoU | V |"
    assert lines[2] == "| base model | - | - | - | 80 | 70 | 0 | 50 | 61 |"
    assert lines[3] == "| pseudo-labels: seg + geom | yes | 0.70 | 0.30 | 81 | 60 | 40 | 60 | 50 |"


# ------------------------------------------------------------------------------------------------
# evaluation of in-memory predictions
# ------------------------------------------------------------------------------------------------


def _scene_gt() -> np.ndarray:
    gt = np.zeros((4, 6), np.uint16)
    gt[:, :3] = 1      # wall
    gt[:, 3:5] = 2     # floor
    gt[:, 5] = TV      # the novel object
    gt[0, 0] = 0       # unlabelled
    return gt


def test_evaluate_predictions_supervised_and_novel_matching() -> None:
    gt = _scene_gt()
    pred = gt.copy()
    pred[gt == TV] = FIRST_NOVEL_ID            # the adapted model's novel output on the TV
    pred[0, 0] = 2                              # unlabelled pixel: not counted
    pred[1, 3] = 1                              # one floor pixel called wall
    r = ex.evaluate_predictions([(gt, pred)], novel_ids=(TV,))
    assert r["matching"][FIRST_NOVEL_ID] == TV
    assert r["out_iou"] == pytest.approx(1.0)
    assert r["per_class_iou"][1] == pytest.approx(11 / 12)  # 11 wall pixels + 1 false positive
    assert r["per_class_iou"][2] == pytest.approx(7 / 8)
    assert r["miou"] == pytest.approx((11 / 12 + 7 / 8 + 1) / 3)
    # a base model predicting a known class on the TV cannot score it (locked matching)
    base = gt.copy()
    base[gt == TV] = 2
    rb = ex.evaluate_predictions([(gt, base)], novel_ids=(TV,))
    assert rb["out_iou"] == 0.0 and rb["matching"].get(2) == 2
    with pytest.raises(ValueError, match="no frames"):
        ex.evaluate_predictions([], novel_ids=(TV,))


def test_clusters_are_evaluated_unsupervised_after_cluster_ids() -> None:
    gt = _scene_gt()
    clusters = np.full(gt.shape, -1, np.int32)
    clusters[gt == 1] = 7
    clusters[gt == 2] = 0
    clusters[gt == TV] = 3
    ids = ex.cluster_ids(clusters)
    assert ids.dtype == np.uint16 and ids[1, 0] == 8 and ids[1, 3] == 1
    assert ex.cluster_ids(np.array([-1, 500]))[0] == 0 and ex.cluster_ids(np.array([-1, 500]))[1] == 199
    r = ex.evaluate_predictions([(gt, ids)], supervised=False, novel_ids=(TV,))
    assert r["miou"] == pytest.approx(1.0) and r["v_measure"] == pytest.approx(1.0)
    assert r["matching"] == {8: 1, 1: 2, 4: TV}
    # noise never matches: noise on half of the wall halves its IoU
    clusters[:2, :3] = -1
    r2 = ex.evaluate_predictions([(gt, ex.cluster_ids(clusters))], supervised=False, novel_ids=(TV,))
    assert r2["per_class_iou"][1] == pytest.approx(6 / 11)


def test_evaluate_clusters_keeps_hundreds_of_clusters_apart() -> None:
    """MCL makes hundreds of clusters: folding them into one id would merge unrelated ones."""
    gt = np.zeros((10, 60), np.uint16)
    gt[:, :30] = 1
    gt[:, 30:] = 2
    clusters = np.arange(600, dtype=np.int32).reshape(10, 60)    # every pixel its own cluster
    clusters[:, :30] = 300                                       # ... except the wall: one big cluster
    clusters[:, 30:] = 450                                       # and the floor: another one, id > 200
    r = ex.evaluate_clusters([gt], [clusters], novel_ids=(TV,))
    assert r["miou"] == pytest.approx(1.0)
    assert r["matching"] == {301: 1, 451: 2}
    with pytest.raises(ValueError, match="1 ground-truth frames but 2"):
        ex.evaluate_clusters([gt], [clusters, clusters])


def test_records_to_eval_pairs_sources_and_errors() -> None:
    gt = _scene_gt()
    rec = SimpleNamespace(pred_labels=np.ones_like(gt), rendering=SimpleNamespace(labels=np.full_like(gt, 2)))
    (g, p), = ex.records_to_eval_pairs([rec], [gt], "pred")
    assert g is not None and np.all(p == 1)
    (_, p), = ex.records_to_eval_pairs([rec], [gt], "render")
    assert np.all(p == 2)
    (_, p), = ex.records_to_eval_pairs([rec], [gt], [np.full_like(gt, 9)])
    assert np.all(p == 9)
    with pytest.raises(ValueError, match="1 records but 2"):
        list(ex.records_to_eval_pairs([rec], [gt, gt], "pred"))
    with pytest.raises(ValueError, match="source"):
        list(ex.records_to_eval_pairs([rec], [gt], "labels"))


def test_predict_labels_matches_segmenter_predict() -> None:
    from scim_ros.adaptation.pretrain import cached_base_model
    from scim_ros.perception.segmentation import load_checkpoint

    seg = load_checkpoint(cached_base_model("test"))
    rgb = np.random.default_rng(0).integers(0, 255, (3, 48, 64, 3), dtype=np.uint8)
    ref = seg.predict(rgb, batch_size=2, return_logits=False).labels
    got = ex.predict_labels(seg, rgb, batch_size=2)
    assert got.dtype == np.uint16 and got.shape == (3, 48, 64)
    np.testing.assert_array_equal(got, ref)
    gts = [ref[0], ref[1], ref[2]]
    r = ex.evaluate_arrays(seg, list(rgb), gts, novel_ids=(TV,))
    assert r["miou"] == pytest.approx(1.0)


# ------------------------------------------------------------------------------------------------
# benchmark pieces
# ------------------------------------------------------------------------------------------------


def test_parse_scenes() -> None:
    specs = bc.parse_scenes("0:television, 1:23,2:towel")
    assert [(s.seed, s.novel) for s in specs] == [(0, 25), (1, 23), (2, 27)]
    assert specs[0].name == "synth_0_television"
    for bad, msg in (("0", "SEED:NOVEL"), ("x:25", "not an integer"), ("0:chair", "not one of the outlier"),
                     ("0:sofax", "unknown NYU40"), ("1000:25", "evaluation seeds"), ("", "empty")):
        with pytest.raises(bc.BenchmarkError, match=msg):
            bc.parse_scenes(bad)


def test_compile_from_clusters_uses_scim_rules() -> None:
    """An uncertain cluster becomes novel id 41, a confident one merges into its class."""
    H, W = 8, 8
    labels = np.ones((H, W), np.uint16)
    labels[:, 4:] = 2
    unc = np.full((H, W), 0.1, np.float32)
    unc[:, 6:] = 5.0
    clusters = np.zeros((H, W), np.int32)
    clusters[:, 4:6] = 1
    clusters[:, 6:] = 2
    rec = SimpleNamespace(rendering=SimpleNamespace(labels=labels, uncertainty=unc,
                                                    voxel_ids=np.arange(H * W).reshape(H, W)))
    out, table = cc.compile_from_clusters([rec, rec], [clusters, clusters], delta=1.0, min_novel_pixels=4)
    assert table[41]["kind"] == "novel"
    assert np.all(out[0][:, :4] == 1) and np.all(out[0][:, 4:6] == 2) and np.all(out[0][:, 6:] == 41)
    with pytest.raises(ValueError, match="2 records but 1 cluster frames"):
        cc.compile_from_clusters([rec, rec], [clusters], delta=1.0)


def test_uncertain_cluster_rule_keeps_an_uncertain_cluster_out_of_a_known_class() -> None:
    """The map renders the uncertain object as "floor": the paper's IoU > 0.5 rule merges its cluster
    into floor; with the rule (share >= 0.6 uncertain) it stays out and becomes novel id 41."""
    H, W = 8, 8
    labels = np.ones((H, W), np.uint16)
    labels[:, 4:] = 2                      # the object (cols 6, 7) is rendered as floor
    unc = np.full((H, W), 0.1, np.float32)
    unc[:, 6:] = 5.0
    unc[0, 6] = 0.1                        # one confident pixel: the cluster is 15/16 uncertain
    clusters = np.zeros((H, W), np.int32)
    clusters[:, 4:] = 1                    # floor and object: one cluster, IoU 1 with floor
    rec = SimpleNamespace(rendering=SimpleNamespace(labels=labels, uncertainty=unc,
                                                    voxel_ids=np.arange(H * W).reshape(H, W)))
    paper, t_paper = cc.compile_from_clusters([rec], [clusters], delta=1.0, min_novel_pixels=4)
    assert 41 not in t_paper and np.all(paper[0][:, 4:] == 2)             # merged: the object is lost
    # the cluster is 15/32 uncertain: below a share of 0.6 it still merges
    same, t_same = cc.compile_from_clusters([rec], [clusters], delta=1.0, min_novel_pixels=4,
                                            keep_uncertain_novel=0.6)
    assert cc.same_pseudolabels(same, t_same, paper, t_paper)
    clusters[:, 4:6] = 2                   # floor alone; the object alone in cluster 1 ...
    labels[:, 6:] = 3                      # ... rendered as cabinet: IoU 1 with cabinet, merges under the paper's rule
    paper, t_paper = cc.compile_from_clusters([rec], [clusters], delta=1.0, min_novel_pixels=4)
    assert 41 not in t_paper and np.all(paper[0][:, 6:] == 3)
    kept, t_kept = cc.compile_from_clusters([rec], [clusters], delta=1.0, min_novel_pixels=4,
                                            keep_uncertain_novel=0.6)
    assert t_kept[41]["kind"] == "novel" and t_kept[41]["cluster"] == 1
    assert np.all(kept[0][1:, 6:] == 41) and kept[0][0, 6] == 3             # the confident pixel keeps its class
    assert np.all(kept[0][:, :6] == paper[0][:, :6])                          # nothing else changes
    assert not cc.same_pseudolabels(kept, t_kept, paper, t_paper)
    _, lab = cc.compile_labeler([rec], [clusters], delta=1.0, min_novel_pixels=4, keep_uncertain_novel=0.6)
    assert 1 not in lab.merged and lab.novel == {1: 41}


def _rule_records(n: int = 12) -> list:
    """Wall | floor | object; the map renders the unsure object as cabinet (the paper's rule merges it)."""
    from builders import fake_records

    return fake_records(n=n, split=False, colour_noise=False)


def test_uncertain_cluster_rule_recompiles_the_clusters_of_a_discovery_run() -> None:
    """What the benchmark does for its beyond-the-paper row: run_discovery once, then recompile its clusters.

    Without the rule the recompilation is run_discovery's own pseudo-labels; with it the object is novel.
    """
    from scim_ros.discovery import pipeline as dc

    recs = _rule_records()
    res = dc.run_discovery(recs, None, dc.DiscoveryConfig(
        frame_step=2, samples_per_frame=30, descriptors=("segmentation", "visual"), n_calls=10, delta=1.0,
        min_novel_pixels=50, seed=0))
    assert res.n_novel == 0                                     # the paper's rule folds the object into cabinet
    n = int(res.params["n_clusters"])
    same, t_same = cc.compile_from_clusters(recs, res.clusters, 1.0, 50, n_clusters=n)
    assert cc.same_pseudolabels(same, t_same, res.pseudolabels, res.classes)
    kept, t_kept = cc.compile_from_clusters(recs, res.clusters, 1.0, 50, keep_uncertain_novel=0.6, n_clusters=n)
    assert [k for k, v in t_kept.items() if v["kind"] == "novel"] == [41]
    P = np.stack(kept)
    assert np.mean(P[:, :, 32:] == 41) > 0.95 and np.all(P[:, :, :32] == np.stack(res.pseudolabels)[:, :, :32])


def _fake_scene(name: str, seed: int, scim_new: float, rule: dict | None = None, discovery_seed: int = 0) -> dict:
    per = {"1": 0.8, "2": 0.7, str(TV): 0.4}
    r = {"miou": 0.6, "out_iou": 0.5, "v_measure": 0.6, "per_class_iou": per}
    base = {"miou": 0.5, "out_iou": 0.0, "v_measure": 0.5, "per_class_iou": {**per, str(TV): 0.0}}
    weak = {"miou": 0.3, "out_iou": 0.1, "v_measure": 0.4, "per_class_iou": per}
    adaptation = {bc.M_BASE: {"training": base, "new": base},
                  bc.M_SCIM: {"training": r, "new": {**r, "miou": scim_new}},
                  bc.M_SCIM_NOFM: {"training": r, "new": {**r, "miou": scim_new}, "same_as": bc.M_SCIM}}
    for m in bc.BASELINES:
        adaptation[m] = {"training": weak, "new": weak}
    ablation = {"base model": {"info": {"3D": "-"}, "result": base},
                "clustering: seg + geom": {"info": {"3D": "-", "seg": "0.70", "geom": "0.30"}, "result": weak},
                "pseudo-labels: seg + geom": {"info": {"3D": "yes", "seg": "0.70", "geom": "0.30"}, "result": r}}
    if rule is not None:     # the beyond-the-paper row
        adaptation[bc.M_SCIM_UNC] = {"training": rule, "new": rule}
        ablation["pseudo-labels: seg + geom" + bc.UNC_SUFFIX] = {
            "info": {"3D": "yes", "seg": "0.70", "geom": "0.30"}, "keep_uncertain_novel": 0.6, "result": rule}
    return {"name": name, "seed": seed, "discovery_seed": discovery_seed, "novel": TV, "novel_name": "television",
            "novel_pixels_training": 1234,
            "class_pixels": {"1": 100, "2": 50, str(TV): 10}, "adaptation": adaptation, "ablation": ablation,
            "pictures": {"pipeline": "pipeline.png", "comparison_training": "comparison_training.png",
                         "comparison_new": "comparison_new.png", "map": "map.png"},
            "optimisation": None, "timings": {"map": 1.0, "total": 2.0}}


def test_report_and_goals_from_hand_made_scene_results(tmp_path: Path) -> None:
    cfg = bc.BenchConfig(frames=16, n_calls=5, epochs=1, model="m.pt")
    good = [_fake_scene("synth_10_television", 10, 0.55), _fake_scene("synth_13_television", 13, 0.58)]
    report = br.write_report(tmp_path, cfg, good, seconds=12.0)
    text = report.read_text()
    assert "## Adaptation (the paper's Table 1)" in text and "## Ablation" in text and "## Goals" in text
    assert "No foundation-model weights were given" in text
    assert "| held-out: mean over 2 scene(s) x 1 seed(s) | base model | 0 | 50 | 0 | 50 |" in text
    assert text.count("**PASS**") == 4 and "**FAIL**" not in text
    assert "| variant | 3D | seg | geom | wall | floor | television* | mIoU | V |" in text
    res = json.loads((tmp_path / "results.json").read_text())
    assert [g["met"] for g in res["goals"]] == [True, True, True, True]
    assert "Beyond the paper" not in text and bc.M_SCIM_UNC not in text and res["beyond_paper"] is None
    # SCIM worse than the base model on one new trajectory: do no harm fails and says where (and the mean
    # new-trajectory mIoU, 50.0, is then less than 3 above the base model's)
    bad = [good[0], _fake_scene("synth_13_television", 13, 0.45)]
    gl = br.goals(bad)
    assert [g["met"] for g in gl] == [True, False, True, False]
    assert "synth_13_television new: SCIM 45.0 vs base 50.0 (-5.0)" in gl[3]["detail"]


def test_report_adds_the_uncertain_cluster_row_but_judges_the_papers_scim(tmp_path: Path) -> None:
    cfg = bc.BenchConfig(frames=16, n_calls=5, epochs=1, model="m.pt")
    awful = {"miou": 0.1, "out_iou": 0.0, "v_measure": 0.1, "per_class_iou": {"1": 0.1, "2": 0.1, str(TV): 0.0}}
    great = {"miou": 0.9, "out_iou": 0.8, "v_measure": 0.9, "per_class_iou": {"1": 0.9, "2": 0.9, str(TV): 0.8}}
    for variant in (awful, great):
        scenes = [_fake_scene("synth_10_television", 10, 0.55, variant),
                  _fake_scene("synth_13_television", 13, 0.57, variant)]
        text = br.write_report(tmp_path, cfg, scenes, seconds=1.0).read_text()
        assert text.count("**PASS**") == 4                      # the variant never changes a goal
        table = text.split("## Adaptation (the paper's Table 1)")[1].split("###")[0]
        lines = [ln for ln in table.splitlines() if ln.startswith("|")]
        assert lines[-2] == f"|  | {bc.M_SCIM_NOFM} | 50 | 60 | 50 | 56 |"      # the paper's rows come first
        v = f"{100 * variant['out_iou']:.0f} | {100 * variant['miou']:.0f}"
        assert lines[-1] == f"|  | {bc.M_SCIM_UNC} | {v} | {v} |"
        assert sum(bc.M_SCIM_UNC in ln for ln in lines) == 3    # two scenes and the average
        assert "**Beyond the paper:**" in text and "not the paper's method" in text and "60% of the pixels" in text
        assert f"The goals judge the paper's method, the row '{bc.M_SCIM}'" in text
        assert ("_not a goal (beyond the paper)_ — " + bc.M_SCIM_UNC + ", share 0.6, on average: training: out IoU "
                f"{100 * variant['out_iou']:.1f} (SCIM 50.0)") in text
        assert "| pseudo-labels: seg + geom + uncertain-cluster rule | yes | 0.70 | 0.30 |" in text
        res = json.loads((tmp_path / "results.json").read_text())
        assert res["beyond_paper"]["keep_uncertain_novel"] == 0.6
        assert res["beyond_paper"]["average"]["training"]["miou"] == pytest.approx(variant["miou"])
        assert [g["met"] for g in res["goals"]] == [True, True, True, True]


def test_keep_uncertain_novel_option_and_cache_key() -> None:
    cfg, _ = bc.configure(quick=True)
    assert cfg.keep_uncertain_novel == bc.DEFAULT_KEEP_UNCERTAIN == 0.6
    off, _ = bc.configure(quick=True, keep_uncertain_novel=0)
    assert off.keep_uncertain_novel == 0 and off.key() != cfg.key()
    # off: the key of a configuration without the variant, so scene.json files from before it are reused
    d = {k: v for k, v in asdict(off).items() if k not in ("threads", "opt_points", "discovery_seeds", "keep_uncertain_novel")}
    assert off.key() == hashlib.sha1(json.dumps(d, sort_keys=True, default=str).encode()).hexdigest()[:16]
    for bad in ("1.5", "-0.1", "nan"):
        with pytest.raises(bc.BenchmarkError, match="--keep-uncertain-novel"):
            bc.configure(quick=True, keep_uncertain_novel=float(bad))


def test_distill_option_defaults_to_the_trainer_and_changes_the_cache_key() -> None:
    from scim_ros.adaptation.training import TrainConfig

    cfg, _ = bc.configure()
    assert cfg.distill == TrainConfig().distill == 1.0 and cfg.epochs == TrainConfig().epochs
    off, _ = bc.configure(distill=0)
    assert off.distill == 0 and off.key() != cfg.key()
    for bad in ("-1", "nan"):
        with pytest.raises(bc.BenchmarkError, match="--distill"):
            bc.configure(distill=float(bad))


def test_bench_config_defaults_are_the_ones_that_run() -> None:
    """The dataclass is the one source: the trainer's fine-tuning defaults, the command line's defaults."""
    from scim_ros.adaptation.training import TrainConfig
    from scim_ros.cli import benchmark as bench_cli

    d, t = bc.BenchConfig(), TrainConfig()
    assert (d.epochs, d.lr, d.distill, d.train_backbone) == (t.epochs, t.lr, t.distill, t.train_backbone) == (8, 1e-3, 1.0, False)
    cfg, scenes = bench_cli.config_from_args(bench_cli.build_parser().parse_args([]))
    assert cfg == bc.configure()[0] == d and [s.name for s in scenes] == [s.name for s in bc.parse_scenes(bc.DEFAULT_SCENES)]
    assert cfg.discovery_seeds == bc.DEFAULT_DISCOVERY_SEEDS == (0, 1, 2) and cfg.seed == 0
    quick, quick_scenes = bc.configure(quick=True)
    assert (quick.frames, quick.width, quick.height, quick.n_calls, quick.nakajima_calls, quick.epochs) == (16, 160, 120, 8, 6, 1)
    assert quick.discovery_seeds == (0,) and [s.name for s in quick_scenes] == bc.scene_names(bc.QUICK_SCENES)


@pytest.mark.slow
def test_benchmark_quick_smoke_run(tmp_path: Path) -> None:
    """One tiny scene end to end (test model): both tables, goals and every picture exist; the scene is a
    tuning scene, and the report says so."""
    from scim_ros.adaptation.pretrain import cached_base_model

    model = cached_base_model("test")
    out = tmp_path / "report.md"
    rc = scim(["benchmark", "--quick", "--model", str(model), "--scenes", "0:television", "--frames", "12",
                  "--size", "128x96", "--n-calls", "6", "--nakajima-calls", "4", "--epochs", "1",
                  "--ablation", "segmentation,geometric,visual", "--out", str(out), "--quiet"])
    assert rc == 0
    text = out.read_text()
    assert "## Adaptation (the paper's Table 1)" in text and "## Ablation" in text and "## Goals" in text
    for method in bc.METHODS:
        assert f"| {method} |" in text
    assert "pseudo-labels: seg + geom + visual" in text and "clustering: seg + geom + visual" in text
    assert "| pseudo-labels: seg + geom + visual + uncertain-cluster rule | yes |" in text
    assert "**Beyond the paper:**" in text and "_not a goal (beyond the paper)_" in text
    assert "synth_0_television (tuning scene)" in text and "## Goals (tuning scenes)" in text
    assert "No held-out scene in this run" in text and text.count("**PASS**") + text.count("**FAIL**") == 4
    scene = tmp_path / "scenes" / "synth_0_television" / "seed_0"
    for pic in ("pipeline.png", "comparison_training.png", "comparison_new.png", "map.png", "optimisation.png"):
        assert (scene / pic).stat().st_size > 1000, pic
        assert f"scenes/synth_0_television/seed_0/{pic}" in text
    res = json.loads((tmp_path / "results.json").read_text())
    assert res["protocol"]["tuning_scenes_in_run"] == ["synth_0_television"] and res["held_out"] is None
    sc = res["scenes"][0]
    assert sc["discovery_seed"] == 0 and sc["folder"] == "scenes/synth_0_television/seed_0"
    assert sc["adaptation"][bc.M_SCIM_NOFM]["same_as"] == bc.M_SCIM
    unc = sc["discovery"]["seg + geom + visual" + bc.UNC_SUFFIX]
    assert unc["keep_uncertain_novel"] == 0.6
    # the rule either changed a merge (own fine-tuned model) or changed nothing (SCIM's model reused)
    if unc["same_as_scim"]:
        assert sc["adaptation"][bc.M_SCIM_UNC]["same_as"] == bc.M_SCIM and not unc["unmerged_clusters"]
    else:
        assert Path(sc["adaptation"][bc.M_SCIM_UNC]["checkpoint"]).is_file()
    assert 0.0 <= sc["adaptation"][bc.M_SCIM_UNC]["new"]["miou"] <= 1.0
    assert 0.0 <= sc["adaptation"][bc.M_BASE]["training"]["miou"] <= 1.0
    assert len(sc["optimisation"]["call"]) >= 3
    # a re-run with a second discovery seed reuses the finished seed and runs the new one on a map of its own
    rc = scim(["benchmark", "--quick", "--model", str(model), "--scenes", "0:television", "--frames", "12",
                  "--size", "128x96", "--n-calls", "6", "--nakajima-calls", "4", "--epochs", "1",
                  "--ablation", "segmentation,geometric,visual", "--out", str(out), "--quiet",
                  "--discovery-seeds", "0,1"])
    assert rc == 0
    res = json.loads((tmp_path / "results.json").read_text())
    assert [r["discovery_seed"] for r in res["scenes"]] == [0, 1] and res["scenes"][0]["timings"] == sc["timings"]
    again = res["scenes"][1]
    assert again["key"] != sc["key"] and again["pictures"] == {} and again["optimisation"] is None
    assert (tmp_path / "scenes" / "synth_0_television" / "seed_1" / "scene.json").is_file()
    assert again["adaptation"][bc.M_BASE] == sc["adaptation"][bc.M_BASE]      # the base model: the same figures
    assert res["tuning"]["runs"] == 2 and res["tuning"]["discovery_seeds"] == [0, 1]
    assert "synth_0_television (tuning scene), discovery seed 0" in out.read_text()
