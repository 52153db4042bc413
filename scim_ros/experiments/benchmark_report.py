"""The comparison study's report: the protocol, Table 1 with averages, the goals, the ablation tables, pictures.

Why apart from the runs: the report is rebuilt from the results of the runs alone (one ``scene.json``
per scene and discovery seed), so a resumed run and a test with made-up results write it the same way.

Protocol: scenes whose room seed is a tuning seed (``benchmark_config.TUNING_SCENES``, where the settings
beyond the paper were chosen) are marked as such and kept apart from the held-out scenes; the averages
(mean and sample standard deviation over scenes x discovery seeds) and the goals are those of the
held-out scenes, or of the tuning scenes, marked so, when a run has no held-out scene.
"""

from __future__ import annotations

import json
from collections.abc import Sequence
from dataclasses import asdict
from pathlib import Path
from typing import Any

import numpy as np

from scim_ros.data.atomic import atomic_write_text
from scim_ros.experiments import reporting as ex
from scim_ros.experiments.benchmark_config import (
    BASELINES,
    M_BASE,
    M_SCIM,
    M_SCIM_NOFM,
    M_SCIM_UNC,
    METHODS,
    TUNING_SCENES,
    TUNING_SEEDS,
    UNC_SUFFIX,
    BenchConfig,
    is_tuning,
    run_folder,
    scene_names,
    variant_label,
)

TRAJECTORIES = ex.TRAJECTORIES
FIGURES = ("out_iou", "miou")
FIGURE_NAMES = {"out_iou": "out IoU", "miou": "mIoU"}
GOAL_OUT_IOU = 0.40      # SCIM's out IoU on each trajectory (mean over held-out scenes x seeds)
GOAL_MIOU_GAIN = 0.03    # SCIM's mIoU over the base model's on each trajectory (the same means)
GOAL_NO_HARM = 0.01      # in no scene (mean over seeds) SCIM's mIoU more than this below the base model's
_EPS = 1e-9


def by_scene(runs: Sequence[dict[str, Any]]) -> dict[str, list[dict[str, Any]]]:
    """The runs (one per scene and discovery seed) grouped by scene name, in the order of first appearance."""
    out: dict[str, list[dict[str, Any]]] = {}
    for r in runs:
        out.setdefault(r["name"], []).append(r)
    return out


def seed_means(runs: Sequence[dict[str, Any]]) -> dict[str, dict[str, dict[str, float | None]]]:
    """Per method and trajectory, the mean of each figure over ``runs`` (a scene's discovery seeds)."""
    per = [{m: r["adaptation"][m] for m in METHODS if m in r["adaptation"]} for r in runs]
    return ex.average_results(per)


def spread(runs: Sequence[dict[str, Any]]) -> dict[str, dict[str, dict[str, dict[str, float | int | None]]]]:
    """Per method, trajectory and figure: ``mean``, ``std`` (sample, n - 1; None for one value) and ``n`` over
    every run (scenes x discovery seeds), methods in Table 1 order."""
    out: dict[str, dict[str, dict[str, dict[str, float | int | None]]]] = {}
    for m in METHODS:
        if not any(m in r["adaptation"] for r in runs):
            continue
        out[m] = {}
        for t in TRAJECTORIES:
            out[m][t] = {}
            for k in (*FIGURES, "v_measure"):
                vals = [float(v) for r in runs if m in r["adaptation"] and r["adaptation"][m].get(t)
                        for v in [r["adaptation"][m][t].get(k)] if v is not None and v == v]
                out[m][t][k] = {"mean": float(np.mean(vals)) if vals else None,
                                "std": float(np.std(vals, ddof=1)) if len(vals) > 1 else None, "n": len(vals)}
    return out


def means_of(stats: dict[str, Any]) -> dict[str, dict[str, dict[str, float | None]]]:
    """The means of :func:`spread` in :func:`seed_means`' shape."""
    return {m: {t: {k: v["mean"] for k, v in per.items()} for t, per in by_t.items()} for m, by_t in stats.items()}


def group(runs: Sequence[dict[str, Any]]) -> dict[str, Any] | None:
    """The scenes, discovery seeds and :func:`spread` of a set of runs (None for no run)."""
    if not runs:
        return None
    scenes = list(by_scene(runs))
    seeds = sorted({int(r["discovery_seed"]) for r in runs})
    return {"scenes": scenes, "discovery_seeds": seeds, "runs": len(runs), "stats": spread(runs)}


def split_runs(runs: Sequence[dict[str, Any]]) -> tuple[list[dict[str, Any]], list[dict[str, Any]]]:
    """(held-out runs, tuning runs): a run is a tuning run when its room seed is a tuning seed."""
    return [r for r in runs if not is_tuning(r["seed"])], [r for r in runs if is_tuning(r["seed"])]


def _f(v: float | None, signed: bool = False) -> str:
    return "-" if v is None else (f"{100 * v:+.1f}" if signed else f"{100 * v:.1f}")


def _apart(a: float | None, b: float | None) -> tuple[str, str]:
    """Two figures in percent with as many decimals (1 to 3) as it takes to tell them apart."""
    for d in (1, 2, 3):
        fa, fb = ("-" if v is None else f"{100 * v:.{d}f}" for v in (a, b))
        if fa != fb:
            break
    return fa, fb


def _pm(s: dict[str, Any]) -> str:
    if s["mean"] is None:
        return "-"
    return _f(s["mean"]) + ("" if s["std"] is None else f" ± {100 * s['std']:.1f}")


def goals(runs: Sequence[dict[str, Any]]) -> list[dict[str, Any]]:
    """The benchmark's goals on ``runs`` (the held-out scenes' runs), each with ``met`` and the numbers behind it.

    1. SCIM's out IoU >= 40 on both trajectories (mean over scenes x seeds);
    2. SCIM's mIoU >= the base model's + 3 on both trajectories (the same means);
    3. no baseline variant ahead of SCIM on any averaged figure (out IoU, mIoU; both trajectories);
    4. do no harm: in no scene (mean over its seeds) SCIM's mIoU more than 1 below the base model's on
       either trajectory.
    A missing figure fails its goal.
    """
    st = spread(runs)
    out = []
    scim = st.get(M_SCIM, {})
    base = st.get(M_BASE, {})

    def fig(stats: dict[str, Any], t: str, k: str) -> float | None:
        return stats.get(t, {}).get(k, {}).get("mean")

    vals = {t: fig(scim, t, "out_iou") for t in TRAJECTORIES}
    out.append({"goal": f"SCIM's out IoU >= {100 * GOAL_OUT_IOU:.0f} on both trajectories (mean over scenes x seeds)",
                "met": all(v is not None and v >= GOAL_OUT_IOU - _EPS for v in vals.values()),
                "values": vals,
                "detail": ", ".join(f"{t}: {_pm(scim[t]['out_iou']) if t in scim else '-'}" for t in TRAJECTORIES)})

    gains: dict[str, float | None] = {}
    parts = []
    for t in TRAJECTORIES:
        s, b = fig(scim, t, "miou"), fig(base, t, "miou")
        gains[t] = None if s is None or b is None else s - b
        parts.append(f"{t}: SCIM {_f(s)} vs base {_f(b)} ({_f(gains[t], True)})")
    out.append({"goal": f"SCIM's mIoU >= the base model's + {100 * GOAL_MIOU_GAIN:.0f} on both trajectories "
                        "(mean over scenes x seeds)",
                "met": all(g is not None and g >= GOAL_MIOU_GAIN - _EPS for g in gains.values()),
                "values": gains, "detail": "; ".join(parts)})

    ahead, closest = [], None
    for m in BASELINES:
        for t in TRAJECTORIES:
            for k in FIGURES:
                s, b = fig(scim, t, k), fig(st.get(m, {}), t, k)
                fb, fs = _apart(b, s)
                if s is None or (b is not None and b > s + _EPS):
                    ahead.append(f"{m} {t} {FIGURE_NAMES[k]}: {fb} vs SCIM {fs}")
                elif b is not None and (closest is None or s - b < closest[0]):
                    closest = (s - b, f"{m} {t} {FIGURE_NAMES[k]}: {fb} vs SCIM {fs}")
    n_fig = len(BASELINES) * len(TRAJECTORIES) * len(FIGURES)
    out.append({"goal": "no baseline variant ahead of SCIM on any averaged figure (out IoU and mIoU, both "
                        "trajectories, mean over scenes x seeds)",
                "met": not ahead, "values": {"ahead": ahead},
                "detail": ("ahead: " + "; ".join(ahead)) if ahead else
                f"SCIM ahead or level on all {n_fig} figures" + (f" (closest: {closest[1]})" if closest else "")})

    harm, worst = [], None
    for name, rs in by_scene(runs).items():
        mm = seed_means(rs)
        for t in TRAJECTORIES:
            s = mm.get(M_SCIM, {}).get(t, {}).get("miou")
            b = mm.get(M_BASE, {}).get(t, {}).get("miou")
            d = None if s is None or b is None else s - b
            text = f"{name} {t}: SCIM {_f(s)} vs base {_f(b)} ({_f(d, True)})"
            if d is None or d < -GOAL_NO_HARM - _EPS:
                harm.append(text)
            if d is not None and (worst is None or d < worst[0]):
                worst = (d, text)
    out.append({"goal": f"do no harm: in no scene (mean over its seeds) SCIM's mIoU more than "
                        f"{100 * GOAL_NO_HARM:.0f} point below the base model's, on either trajectory",
                "met": not harm and worst is not None, "values": {"below": harm},
                "detail": ("below: " + "; ".join(harm)) if harm else
                (f"worst: {worst[1]}" if worst else "no scene")})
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


def variant_note(runs: Sequence[dict[str, Any]], average: dict[str, Any]) -> dict[str, Any] | None:
    """The beyond-the-paper row against the paper's SCIM row on ``average`` (the means of ``runs``; None when
    the row was not run)."""
    if not runs or any(M_SCIM_UNC not in r["adaptation"] for r in runs):
        return None
    shares = {float(r["ablation"].get(k, {}).get("keep_uncertain_novel", 0.0))
              for r in runs for k in r["ablation"] if k.endswith(UNC_SUFFIX)}
    share = shares.pop() if len(shares) == 1 else float("nan")
    parts = []
    for t in TRAJECTORIES:
        u, s = average[M_SCIM_UNC][t], average[M_SCIM][t]
        parts.append(f"{t}: out IoU {_f(u['out_iou'])} (SCIM {_f(s['out_iou'])}), mIoU {_f(u['miou'])} "
                     f"(SCIM {_f(s['miou'])})")
    same = [f"{r['name']} seed {r['discovery_seed']}" for r in runs
            if r["adaptation"][M_SCIM_UNC].get("same_as") == M_SCIM]
    text = (f"{M_SCIM_UNC}, share {share:g}, on average: " + "; ".join(parts)
            + (f"; the rule changed no merge in {', '.join(same)}" if same else ""))
    return {"keep_uncertain_novel": share, "average": average[M_SCIM_UNC], "unchanged_runs": same, "text": text}


def mean_ablation(runs: Sequence[dict[str, Any]]) -> dict[str, dict[str, Any]]:
    """A scene's ablation rows, each the mean over the discovery seeds that have it (mIoU, V, per-class IoU and
    the optimised descriptor weights)."""
    keys: list[str] = []
    for r in runs:
        keys += [k for k in r["ablation"] if k not in keys]
    out = {}
    for key in keys:
        rows = [r["ablation"][key] for r in runs if key in r["ablation"]]
        res = [row.get("result") or {} for row in rows]
        per: dict[str, list[float]] = {}
        for x in res:
            for c, v in (x.get("per_class_iou") or {}).items():
                per.setdefault(str(c), []).append(v)
        info: dict[str, Any] = {}
        for row in rows:
            for c, v in (row.get("info") or {}).items():
                info.setdefault(c, []).append(v)
        mean_info = {}
        for c, vs in info.items():
            try:
                mean_info[c] = f"{np.mean([float(v) for v in vs]):.2f}"
            except ValueError:
                mean_info[c] = vs[0]
        out[key] = {**rows[0], "info": mean_info, "seeds": len(rows),
                    "result": {"miou": ex.mean_of(x.get("miou") for x in res),
                               "v_measure": ex.mean_of(x.get("v_measure") for x in res),
                               "per_class_iou": {c: ex.mean_of(vs) for c, vs in per.items()}}}
    return out


def spread_table(stats: dict[str, Any]) -> str:
    """Mean ± sample standard deviation per method, figure and trajectory (percent, one decimal)."""
    header = ["method"]
    for t in TRAJECTORIES:
        header += [f"{FIGURE_NAMES[k]} ({t})" for k in FIGURES]
    rows = [[m, *[_pm(stats[m][t][k]) for t in TRAJECTORIES for k in FIGURES]] for m in stats]
    return ex.markdown_table(header, rows)


def _label(run: dict[str, Any]) -> str:
    """A scene's name, marked when it is a tuning scene."""
    return run["name"] + (" (tuning scene)" if is_tuning(run["seed"]) else "")


def _names(names: Sequence[str]) -> str:
    return ", ".join(f"`{n}`" for n in names) if names else "none"


def write_report(out_dir: Path, cfg: BenchConfig, runs: Sequence[dict[str, Any]], seconds: float) -> Path:
    """``report.md`` + ``results.json`` from the results of the runs (one per scene and discovery seed)."""
    scenes = by_scene(runs)
    first = {name: rs[0] for name, rs in scenes.items()}
    held_runs, tuning_runs = split_runs(runs)
    held, tuning = group(held_runs), group(tuning_runs)
    judged_runs, judged_on = (held_runs, "held-out") if held_runs else (tuning_runs, "tuning")
    judged = held if held_runs else tuning
    average = means_of(judged["stats"]) if judged else {}
    gl = goals(judged_runs)
    note = variant_note(judged_runs, average)
    seeds = sorted({int(r["discovery_seed"]) for r in runs})
    seed_text = ", ".join(map(str, seeds))
    tuning_names = scene_names(TUNING_SCENES)
    held_names = [n for n in scenes if not is_tuning(first[n]["seed"])]
    tuning_in_run = [n for n in scenes if is_tuning(first[n]["seed"])]

    sections: dict[str, Any] = {}
    for name, rs in scenes.items():
        sections[f"{first[name]['novel_name']} / {_label(first[name])}"] = seed_means(rs)
    for g, label in ((held, "held-out"), (tuning, "tuning scenes")):
        if g is not None:
            sections[f"{label}: mean over {len(g['scenes'])} scene(s) x {len(g['discovery_seeds'])} seed(s)"] = \
                means_of(g["stats"])

    fm = ", ".join(cfg.foundation)
    lines = [f"# SCIM benchmark ({len(scenes)} synthetic scenes x {len(seeds)} discovery seed(s))", "",
             f"Offline, ROS-free core; base model `{cfg.model}`; {cfg.frames} frames per trajectory at "
             f"{cfg.width}x{cfg.height}; {cfg.n_calls} optimisation calls (Nakajima: {cfg.nakajima_calls}); "
             f"{cfg.epochs} fine-tuning epoch(s) at lr {cfg.lr:g}; discovery seeds {seed_text}; "
             f"{seconds / 60:.1f} min in all.",
             "Values in percent. _training_ = the trajectory the pseudo-labels come from (`_00`), _new_ = a new "
             "trajectory in the same room (`_01`). out IoU = IoU of the novel object after the locked Hungarian "
             "matching (the base model cannot score it: its outputs are locked to the known classes).", "",
             "## Protocol", "",
             f"- **Tuning scenes:** the settings beyond the paper (`select_tolerance`, the uncertain-cluster rule, "
             f"heads-only fine-tuning, distillation) were chosen on {_names(tuning_names)} (room seeds "
             f"{', '.join(map(str, sorted(TUNING_SEEDS)))}); figures of those scenes flatter them.",
             f"- **Evaluation (held-out) scenes of this run:** {_names(held_names)}.",
             f"- **Discovery seeds:** {seed_text}: discovery, the baselines and fine-tuning run once per scene and "
             "seed; the frames, the map and the base model's figures are shared by the seeds. Per-scene rows are "
             "means over the seeds; averages are over scenes x seeds (± the sample standard deviation)."]
    if tuning_in_run:
        lines.append(f"- **This run includes tuning scenes:** {_names(tuning_in_run)}. Their rows are marked "
                     "_(tuning scene)_ and they are kept out of the held-out average"
                     + (" and the goals." if held_runs else "."))
    if held_runs:
        lines.append("- **Goals** are judged on the held-out scenes only.")
    else:
        lines.append("- **No held-out scene in this run: the goals below are judged on the tuning scenes, whose "
                     "figures flatter the settings tuned there; they are not a held-out result.**")
    lines.append("")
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
    lines += ["", "## Adaptation (the paper's Table 1)", "",
              f"Per scene: the mean over discovery seeds {seed_text}.", "", ex.adaptation_table(sections), ""]
    for g, label in ((held, "Held-out scenes"), (tuning, "Tuning scenes (settings were chosen here)")):
        if g is not None:
            lines += [f"### {label}: mean ± standard deviation over {len(g['scenes'])} scene(s) x "
                      f"{len(g['discovery_seeds'])} seed(s)", "", spread_table(g["stats"]), ""]
    lines += [f"## Goals ({judged_on} scenes)", ""]
    if note is not None:
        lines += [f"The goals judge the paper's method, the row '{M_SCIM}'; the row '{M_SCIM_UNC}' is not "
                  "judged (its line below is for comparison only).", ""]
    for g in gl:
        lines.append(f"- **{'PASS' if g['met'] else 'FAIL'}** — {g['goal']}: {g['detail']}")
    if note is not None:
        lines.append(f"- _not a goal (beyond the paper)_ — {note['text']}")
    lines += ["", "## Ablation of the information sources (the paper's Tables 2 and 3)", "",
              "Evaluated on the training trajectory, the mean over the discovery seeds. _clustering_ rows: the dense "
              "clusters evaluated unsupervised (Hungarian matching; noise = no prediction); _pseudo-labels_ rows: "
              "the compiled pseudo-labels (supervised ids locked). The descriptor columns are the optimised weights "
              "of the fused distance (mean over the seeds); 3D = uses the map. Nakajima's clusters are compiled "
              "with SCIM's pseudo-label rules."
              + (f" _pseudo-labels: ...{UNC_SUFFIX}_ (beyond the paper): the clusters of the SCIM row above it "
                 f"compiled with the uncertain-cluster rule (share {note['keep_uncertain_novel']:g})."
                 if note is not None else ""), ""]
    for name, rs in scenes.items():
        sc = first[name]
        abl = mean_ablation(rs)
        cp = {int(k): v for k, v in sc["class_pixels"].items()}
        top = sorted((c for c in cp if c != sc["novel"]), key=lambda c: -cp[c])[:9]
        cols = sorted(top + ([sc["novel"]] if sc["novel"] in cp else []))
        desc_cols: list[str] = []
        for row in abl.values():
            desc_cols += [k for k in row.get("info", {}) if k != "3D" and k not in desc_cols]
        lines += [f"### {_label(first[name])} ({sc['novel_name']}, {sc['novel_pixels_training']} novel pixels in the "
                  f"training trajectory; {len(rs)} seed(s))", "",
                  ex.ablation_table(abl, cols, (sc["novel"],), ["3D", *desc_cols]), "",
                  f"Per-class columns: the {len(top)} largest classes and the novel one (*); mIoU is over every "
                  f"class present.", ""]
    lines += ["## Pictures", ""]
    for name, rs in scenes.items():
        pic = next((r for r in rs if "pipeline" in r.get("pictures", {})), None)
        if pic is None:
            continue
        rel = pic.get("folder") or run_folder(name, pic["discovery_seed"])
        p = pic["pictures"]
        lines += [f"### {_label(first[name])}, discovery seed {pic['discovery_seed']}", "",
                  "Training trajectory: ground truth, base prediction, rendered map and its uncertainty, SCIM "
                  "clusters and pseudo-labels" + (" (last column: the pseudo-labels with the uncertain-cluster rule, "
                                                  "beyond the paper)" if M_SCIM_UNC in pic["adaptation"] else "")
                  + ":", "", f"![pipeline]({rel}/{p['pipeline']})", "",
                  "Predictions of the base and the adapted models (last column: the base model's uncertainty), "
                  "training and new trajectory:", "",
                  f"![comparison training]({rel}/{p['comparison_training']})", "",
                  f"![comparison new]({rel}/{p['comparison_new']})", "",
                  "The semantic map (class / mean uncertainty per voxel, ceiling hidden):", "",
                  f"![map]({rel}/{p['map']})", ""]
    opt_sc = next((r for r in runs if r.get("optimisation")), None)
    if opt_sc is not None:
        o = opt_sc["optimisation"]
        c = o["correlation"]
        every = max(1, cfg.n_calls // max(1, cfg.opt_points))
        rel = opt_sc.get("folder") or run_folder(opt_sc["name"], opt_sc["discovery_seed"])
        lines += ["## Optimisation objective vs true clustering performance", "",
                  f"{_label(opt_sc)}, discovery seed {opt_sc['discovery_seed']}, SCIM with "
                  f"{variant_label(o['descriptors'])}: "
                  + (f"every {every}-th" if every > 1 else "every")
                  + " optimisation call re-clustered (same fast HDBSCAN graph as the search) and scored "
                  "against the ground truth of all samples (the objective only sees confident rendered labels). "
                  + (f"Pearson r = {c['pearson']:.2f}, Spearman rho = {c['spearman']:.2f} over {len(o['call'])} "
                     "calls." if c["pearson"] is not None else "Too few distinct values for a correlation."), "",
                  f"![optimisation]({rel}/optimisation.png)", ""]
    lines += ["## Timings (seconds, shared CPU)", "",
              "_map_: segmentation, map and base-model evaluation of the scene, shared by its seeds; _seed_: "
              "everything that seed ran.", "",
              ex.markdown_table(["scene", "discovery seed", "map", "seed"],
                                [[r["name"], r["discovery_seed"], r["timings"].get("map"), r["timings"].get("total")]
                                 for r in runs]),
              ""]
    report = out_dir / "report.md"
    atomic_write_text(report, "\n".join(lines))
    atomic_write_text(out_dir / "results.json", json.dumps(
        {"config": asdict(cfg),
         "protocol": {"tuning_scenes": tuning_names, "evaluation_scenes": held_names,
                      "tuning_scenes_in_run": tuning_in_run, "discovery_seeds": seeds, "goals_judged_on": judged_on},
         "scenes": list(runs), "per_scene": {name: seed_means(rs) for name, rs in scenes.items()},
         "held_out": held, "tuning": tuning, "average": average, "goals": gl, "beyond_paper": note,
         "seconds": round(seconds, 1)},
        indent=1, default=float))
    return report
