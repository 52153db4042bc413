"""The benchmark's protocol: tuning vs held-out scenes, discovery seeds, aggregation over them, the goals.

Fast unit tests on made-up run results; only the smoke test in ``test_experiment.py`` runs the pipeline.
"""

from __future__ import annotations

import json
from collections import Counter
from pathlib import Path

import numpy as np
import pytest

from scim_ros.cli import benchmark as bench_cli
from scim_ros.experiments import benchmark_config as bc
from scim_ros.experiments import benchmark_report as br

TV, BOOKS, TOWEL = 25, 23, 27
NOVEL = {TV: "television", BOOKS: "books", TOWEL: "towel"}


def _res(out: float | None, miou: float | None) -> dict:
    return {"out_iou": out, "miou": miou, "v_measure": 0.5, "per_class_iou": {"1": 0.8, "2": 0.7}}


def _run(seed: int, novel: int = TV, discovery_seed: int = 0, scim: tuple[float, float, float, float] = (
        0.50, 0.60, 0.45, 0.55), base: tuple[float, float] = (0.50, 0.45), baseline: tuple[float, float, float, float]
        = (0.30, 0.52, 0.25, 0.48), baselines: dict[str, tuple[float, float, float, float]] | None = None) -> dict:
    """One made-up run: figures are (out IoU training, mIoU training, out IoU new, mIoU new); base (mIoU training,
    mIoU new); every baseline variant ``baseline`` unless ``baselines`` names it."""
    name = f"synth_{seed}_{NOVEL[novel]}"

    def pair(f: tuple[float, float, float, float]) -> dict:
        return {"training": _res(f[0], f[1]), "new": _res(f[2], f[3])}

    adaptation = {bc.M_BASE: {"training": _res(0.0, base[0]), "new": _res(0.0, base[1])},
                  bc.M_SCIM: pair(scim), bc.M_SCIM_NOFM: {**pair(scim), "same_as": bc.M_SCIM}}
    for m in bc.BASELINES:
        adaptation[m] = pair((baselines or {}).get(m, baseline))
    ablation = {"base model": {"info": {"3D": "-"}, "result": _res(0.0, base[0])},
                "pseudo-labels: seg + geom": {"info": {"3D": "yes", "seg": f"{0.6 + 0.1 * discovery_seed:.2f}",
                                                       "geom": f"{0.4 - 0.1 * discovery_seed:.2f}"},
                                              "result": _res(scim[0], scim[1])}}
    return {"name": name, "seed": seed, "novel": novel, "novel_name": NOVEL[novel], "discovery_seed": discovery_seed,
            "folder": bc.run_folder(name, discovery_seed), "novel_pixels_training": 1000,
            "class_pixels": {"1": 100, "2": 50, str(novel): 10}, "adaptation": adaptation, "ablation": ablation,
            "pictures": ({"pipeline": "pipeline.png", "comparison_training": "comparison_training.png",
                          "comparison_new": "comparison_new.png", "map": "map.png"} if discovery_seed == 0 else {}),
            "optimisation": None, "timings": {"map": 1.0, "total": 2.0}}


def _held_out(**kw) -> list[dict]:
    """Nine held-out scenes x three seeds, every run alike."""
    return [_run(s.seed, s.novel, d, **kw) for s in bc.select_scenes(None) for d in (0, 1, 2)]


# ------------------------------------------------------------------------------------------------
# scene selection
# ------------------------------------------------------------------------------------------------


def test_tuning_scenes_are_named_and_the_default_scenes_are_nine_held_out_ones() -> None:
    assert bc.TUNING_SCENES == "0:television,1:books,2:towel" and bc.TUNING_SEEDS == {0, 1, 2}
    assert bc.scene_names(bc.TUNING_SCENES) == ["synth_0_television", "synth_1_books", "synth_2_towel"]
    specs = bc.select_scenes(None)
    assert [(s.seed, s.novel) for s in specs] == [(10, TV), (11, BOOKS), (12, TOWEL), (13, TV), (14, BOOKS),
                                                  (15, TOWEL), (16, TV), (17, BOOKS), (18, TOWEL)]
    assert Counter(s.novel for s in specs) == {TV: 3, BOOKS: 3, TOWEL: 3}
    assert not any(bc.is_tuning(s.seed) for s in specs) and all(s.seed in bc.EVALUATION_SEEDS for s in specs)
    assert bc.select_scenes("held-out") == specs == bc.configure()[1]
    assert [(s.seed, s.novel) for s in bc.select_scenes("tuning")] == [(0, TV), (1, BOOKS), (2, TOWEL)]
    quick = bc.select_scenes(None, quick=True)
    assert quick == specs[:3] and not any(bc.is_tuning(s.seed) for s in quick)
    cfg, scenes = bench_cli.config_from_args(bench_cli.build_parser().parse_args(["--scenes", "tuning"]))
    assert [s.name for s in scenes] == bc.scene_names(bc.TUNING_SCENES)


def test_random_scenes_are_deterministic_balanced_and_never_tuning() -> None:
    a = bc.select_scenes("random:9:5")
    assert a == bc.select_scenes("random:9:5") == bc.random_scenes(9, 5)
    assert Counter(s.novel for s in a) == {TV: 3, BOOKS: 3, TOWEL: 3}
    assert len({s.seed for s in a}) == 9 and [s.seed for s in a] == sorted(s.seed for s in a)
    assert bc.select_scenes("random:9") == bc.random_scenes(9, 0) != a
    for seed in range(20):
        for n in (3, 6, 12):
            got = bc.random_scenes(n, seed)
            assert not any(bc.is_tuning(s.seed) for s in got) and all(s.seed in bc.EVALUATION_SEEDS for s in got)
            assert Counter(s.novel for s in got) == {TV: n // 3, BOOKS: n // 3, TOWEL: n // 3}
    assert sorted(Counter(s.novel for s in bc.random_scenes(4, 1)).values()) == [1, 1, 2]
    every = bc.random_scenes(97, 3)
    assert {s.seed for s in every} == set(range(3, 100))
    for bad, msg in (("random:0", "draw 1..97"), ("random:98", "draw 1..97"), ("random:x", "random:N"),
                     ("random:3:y", "random:N"), ("random:3:1:2", "random:N")):
        with pytest.raises(bc.BenchmarkError, match=msg):
            bc.select_scenes(bad)


def test_a_list_mixing_tuning_and_held_out_seeds_is_refused_unless_allowed() -> None:
    with pytest.raises(bc.BenchmarkError, match=r"mixes tuning scenes \(synth_0_television, synth_2_towel\) with "
                                                r"held-out scenes \(synth_10_books\).*--allow-tuning-scenes"):
        bc.select_scenes("0:television,10:books,2:towel")
    mixed = bc.select_scenes("0:television,10:books", allow_tuning=True)
    assert [s.name for s in mixed] == ["synth_0_television", "synth_10_books"]
    assert [s.name for s in bc.select_scenes("0:television")] == ["synth_0_television"]   # tuning alone: fine
    assert [s.name for s in bc.select_scenes("20:towel,30:books")] == ["synth_20_towel", "synth_30_books"]
    with pytest.raises(bc.BenchmarkError, match="listed twice"):
        bc.select_scenes("20:towel,20:towel")
    parser = bench_cli.build_parser()
    with pytest.raises(bc.BenchmarkError, match="--allow-tuning-scenes"):
        bench_cli.config_from_args(parser.parse_args(["--scenes", "1:books,11:books"]))
    _, scenes = bench_cli.config_from_args(parser.parse_args(["--scenes", "1:books,11:books",
                                                              "--allow-tuning-scenes"]))
    assert [s.seed for s in scenes] == [1, 11]


def test_discovery_seeds_option_and_the_cache_key_of_each_seed() -> None:
    cfg, _ = bc.configure()
    assert cfg.discovery_seeds == (0, 1, 2) and cfg.seed == 0
    two, _ = bc.configure(discovery_seeds="3, 5")
    assert two.discovery_seeds == (3, 5) and two.seed == 3
    assert bc.configure(quick=True)[0].discovery_seeds == (0,)
    assert bc.configure(quick=True, discovery_seeds="1,2")[0].discovery_seeds == (1, 2)
    # the key of a run is that of its seed; the list of seeds is not part of it
    assert cfg.for_seed(1).seed == 1 and cfg.for_seed(1).key() != cfg.for_seed(0).key()
    assert bc.configure(discovery_seeds="0")[0].for_seed(0).key() == cfg.for_seed(0).key() == cfg.key()
    assert two.for_seed(5).key() == cfg.for_seed(5).key()
    for bad, msg in (("", "empty"), ("a", "integers"), ("1,1", "each seed once"), ("-1", "each seed once")):
        with pytest.raises(bc.BenchmarkError, match="--discovery-seeds"):
            bc.configure(discovery_seeds=bad)
        with pytest.raises(bc.BenchmarkError, match=msg):
            bc.parse_discovery_seeds(bad)
    args = bench_cli.build_parser().parse_args(["--discovery-seeds", "4,2"])
    assert bench_cli.config_from_args(args)[0].discovery_seeds == (4, 2)
    assert bc.run_folder("synth_10_television", 2) == "scenes/synth_10_television/seed_2"


# ------------------------------------------------------------------------------------------------
# aggregation over scenes x seeds
# ------------------------------------------------------------------------------------------------


def test_mean_and_standard_deviation_over_scenes_and_seeds() -> None:
    vals = {(10, 0): 0.40, (10, 1): 0.50, (10, 2): 0.60, (11, 0): 0.70, (11, 1): 0.80, (11, 2): 0.90}
    runs = [_run(s, TV if s == 10 else BOOKS, d, scim=(v, 0.6, v / 2, 0.55)) for (s, d), v in vals.items()]
    st = br.spread(runs)
    v = np.array(list(vals.values()))
    assert st[bc.M_SCIM]["training"]["out_iou"]["mean"] == pytest.approx(v.mean())
    assert st[bc.M_SCIM]["training"]["out_iou"]["std"] == pytest.approx(v.std(ddof=1))
    assert st[bc.M_SCIM]["training"]["out_iou"]["n"] == 6
    assert st[bc.M_SCIM]["new"]["out_iou"]["std"] == pytest.approx((v / 2).std(ddof=1))
    assert st[bc.M_BASE]["new"]["miou"] == {"mean": pytest.approx(0.45), "std": pytest.approx(0.0), "n": 6}
    assert list(st)[0] == bc.M_BASE and bc.M_SCIM_UNC not in st          # Table 1 order, only methods present
    per = br.by_scene(runs)
    assert list(per) == ["synth_10_television", "synth_11_books"] and [len(r) for r in per.values()] == [3, 3]
    assert br.seed_means(per["synth_10_television"])[bc.M_SCIM]["training"]["out_iou"] == pytest.approx(0.50)
    assert br.seed_means(per["synth_11_books"])[bc.M_SCIM]["training"]["out_iou"] == pytest.approx(0.80)
    one = br.spread(runs[:1])[bc.M_SCIM]["training"]["out_iou"]
    assert one == {"mean": pytest.approx(0.40), "std": None, "n": 1}
    # a missing figure is left out of the mean and the count
    runs[0]["adaptation"][bc.M_SCIM]["training"]["out_iou"] = None
    assert br.spread(runs)[bc.M_SCIM]["training"]["out_iou"]["mean"] == pytest.approx(v[1:].mean())
    assert br.spread(runs)[bc.M_SCIM]["training"]["out_iou"]["n"] == 5


def test_report_shows_per_scene_means_over_seeds_and_mean_sd_of_the_held_out_scenes(tmp_path: Path) -> None:
    runs = [_run(10, TV, d, scim=(0.40 + 0.1 * d, 0.6, 0.45, 0.55)) for d in (0, 1, 2)]
    runs += [_run(11, BOOKS, d, scim=(0.70 + 0.1 * d, 0.6, 0.45, 0.55)) for d in (0, 1, 2)]
    cfg, _ = bc.configure()
    text = br.write_report(tmp_path, cfg, runs, seconds=1.0).read_text()
    assert "# SCIM benchmark (2 synthetic scenes x 3 discovery seed(s))" in text
    assert "Per scene: the mean over discovery seeds 0, 1, 2." in text
    table = text.split("## Adaptation (the paper's Table 1)")[1].split("###")[0]
    assert "|  | SCIM (all descriptors) | 50 | 60 | 45 | 55 |" in table        # synth_10: 40, 50, 60
    assert "|  | SCIM (all descriptors) | 80 | 60 | 45 | 55 |" in table        # synth_11: 70, 80, 90
    assert "| held-out: mean over 2 scene(s) x 3 seed(s) | base model | 0 | 50 | 0 | 45 |" in table
    sd = 100 * np.std([0.4, 0.5, 0.6, 0.7, 0.8, 0.9], ddof=1)
    assert "### Held-out scenes: mean ± standard deviation over 2 scene(s) x 3 seed(s)" in text
    assert f"| SCIM (all descriptors) | 65.0 ± {sd:.1f} | 60.0 ± 0.0 | 45.0 ± 0.0 | 55.0 ± 0.0 |" in text
    # the ablation rows are means over the seeds too, the optimised weights included
    assert "| pseudo-labels: seg + geom | yes | 0.70 | 0.30 |" in text
    # pictures of the first seed, timings of every run
    assert "![pipeline](scenes/synth_10_television/seed_0/pipeline.png)" in text and "seed_1/pipeline" not in text
    assert "| synth_11_books | 2 | 1.0 | 2.0 |" in text
    res = json.loads((tmp_path / "results.json").read_text())
    assert res["held_out"]["scenes"] == ["synth_10_television", "synth_11_books"] and res["tuning"] is None
    assert res["held_out"]["discovery_seeds"] == [0, 1, 2] and res["held_out"]["runs"] == 6
    assert res["held_out"]["stats"][bc.M_SCIM]["training"]["out_iou"]["std"] == pytest.approx(sd / 100)
    assert res["per_scene"]["synth_11_books"][bc.M_SCIM]["training"]["out_iou"] == pytest.approx(0.80)
    assert len(res["scenes"]) == 6 and res["average"][bc.M_SCIM]["training"]["out_iou"] == pytest.approx(0.65)


# ------------------------------------------------------------------------------------------------
# goals
# ------------------------------------------------------------------------------------------------


def _met(runs: list[dict]) -> list[bool]:
    return [g["met"] for g in br.goals(runs)]


def test_goals_pass_and_fail_with_their_numbers() -> None:
    assert _met(_held_out()) == [True, True, True, True]
    gl = br.goals(_held_out())
    assert gl[0]["detail"] == "training: 50.0 ± 0.0, new: 45.0 ± 0.0"
    assert gl[1]["detail"] == "training: SCIM 60.0 vs base 50.0 (+10.0); new: SCIM 55.0 vs base 45.0 (+10.0)"
    assert "SCIM ahead or level on all 16 figures" in gl[2]["detail"]
    # out IoU 39.9 on the new trajectory: the first goal fails; exactly 40 passes
    gl = br.goals(_held_out(scim=(0.50, 0.60, 0.399, 0.55)))
    assert [g["met"] for g in gl] == [False, True, True, True] and "new: 39.9 ± 0.0" in gl[0]["detail"]
    assert _met(_held_out(scim=(0.40, 0.60, 0.40, 0.55)))[0]
    # mIoU only 2.9 above the base model on the training trajectory: the second goal fails; 3.0 passes
    gl = br.goals(_held_out(scim=(0.50, 0.529, 0.45, 0.55), base=(0.50, 0.45)))
    assert [g["met"] for g in gl] == [True, False, True, True] and "SCIM 52.9 vs base 50.0 (+2.9)" in gl[1]["detail"]
    assert _met(_held_out(scim=(0.50, 0.53, 0.45, 0.55), base=(0.50, 0.45)))[1]
    # one baseline variant ahead on one averaged figure fails the third goal and is named
    gl = br.goals(_held_out(baselines={bc.M_UHL_MAP: (0.30, 0.52, 0.46, 0.48)}))
    assert [g["met"] for g in gl] == [True, True, False, True]
    assert gl[2]["detail"] == f"ahead: {bc.M_UHL_MAP} new out IoU: 46.0 vs SCIM 45.0"
    assert _met(_held_out(baselines={bc.M_NAK_SEG: (0.50, 0.60, 0.45, 0.55)}))[2]      # level is not ahead
    gl = br.goals(_held_out(baselines={bc.M_NAK_GEOM: (0.30, 0.52, 0.25, 0.5501)}))     # shown apart
    assert not gl[2]["met"] and gl[2]["detail"] == f"ahead: {bc.M_NAK_GEOM} new mIoU: 55.01 vs SCIM 55.00"


def test_do_no_harm_judges_every_scene_on_its_mean_over_seeds() -> None:
    runs = _held_out()
    # one scene's adapted model 1.5 points below the base model on the new trajectory (every seed): FAIL, named,
    # although the averages still pass
    for r in runs:
        if r["name"] == "synth_14_books":
            r["adaptation"][bc.M_SCIM]["new"]["miou"] = 0.435
    gl = br.goals(runs)
    assert [g["met"] for g in gl] == [True, True, True, False]
    assert gl[3]["detail"] == "below: synth_14_books new: SCIM 43.5 vs base 45.0 (-1.5)"
    # 0.9 points below: PASS, and the detail shows the worst scene
    for r in runs:
        if r["name"] == "synth_14_books":
            r["adaptation"][bc.M_SCIM]["new"]["miou"] = 0.441
    gl = br.goals(runs)
    assert gl[3]["met"] and gl[3]["detail"] == "worst: synth_14_books new: SCIM 44.1 vs base 45.0 (-0.9)"
    # one bad seed in a scene whose mean over seeds is fine: no harm in that scene
    runs = _held_out()
    for r in runs:
        if r["name"] == "synth_12_towel":
            r["adaptation"][bc.M_SCIM]["training"]["miou"] = {0: 0.40, 1: 0.55, 2: 0.56}[r["discovery_seed"]]
    assert br.goals(runs)[3]["met"]
    # a missing figure fails
    for r in runs:
        if r["name"] == runs[0]["name"]:
            r["adaptation"][bc.M_SCIM]["new"]["miou"] = None
    assert not br.goals(runs)[3]["met"]


def test_goals_are_judged_on_held_out_scenes_and_tuning_scenes_are_marked(tmp_path: Path) -> None:
    cfg, _ = bc.configure()
    held = _held_out()
    flattering = [_run(s.seed, s.novel, d, scim=(0.9, 0.9, 0.9, 0.9)) for s in bc.select_scenes("tuning")
                  for d in (0, 1, 2)]
    poor = [_run(s.seed, s.novel, d, scim=(0.1, 0.3, 0.1, 0.3)) for s in bc.select_scenes("tuning")
            for d in (0, 1, 2)]
    for tuning in (flattering, poor):
        text = br.write_report(tmp_path, cfg, held + tuning, seconds=1.0).read_text()
        assert ("were chosen on `synth_0_television`, `synth_1_books`, `synth_2_towel` (room seeds 0, 1, 2)"
                in text)
        assert ("**Evaluation (held-out) scenes of this run:** " + ", ".join(
            f"`{n}`" for n in bc.scene_names(bc.DEFAULT_SCENES))) + "." in text
        assert "**This run includes tuning scenes:** `synth_0_television`, `synth_1_books`, `synth_2_towel`" in text
        assert "television / synth_0_television (tuning scene)" in text and "### synth_1_books (tuning scene) (" in text
        assert "synth_10_television (tuning scene)" not in text
        assert "## Goals (held-out scenes)" in text and text.count("**PASS**") == 4     # tuning scenes never count
        assert "### Tuning scenes (settings were chosen here): mean ± standard deviation over 3 scene(s)" in text
        res = json.loads((tmp_path / "results.json").read_text())
        assert res["protocol"]["tuning_scenes"] == bc.scene_names(bc.TUNING_SCENES)
        assert res["protocol"]["evaluation_scenes"] == bc.scene_names(bc.DEFAULT_SCENES)
        assert res["protocol"]["goals_judged_on"] == "held-out" and res["tuning"]["runs"] == 9
        assert res["average"][bc.M_SCIM]["training"]["out_iou"] == pytest.approx(0.50)   # held-out scenes only
    # a run of the tuning scenes alone: goals judged there, and the report says they do not count
    text = br.write_report(tmp_path, cfg, flattering, seconds=1.0).read_text()
    assert "**Evaluation (held-out) scenes of this run:** none." in text
    assert "No held-out scene in this run: the goals below are judged on the tuning scenes" in text
    assert "## Goals (tuning scenes)" in text and "### Held-out scenes" not in text
    assert json.loads((tmp_path / "results.json").read_text())["held_out"] is None
