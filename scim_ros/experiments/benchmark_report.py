"""The comparison study's report: Table 1 with averages, the goals, the ablation tables, pictures, timings.

Why apart from the runs: the report is rebuilt from the scene results alone (``scene.json``), so a
resumed run and a test with made-up results write it the same way.
"""

from __future__ import annotations

import json
from collections.abc import Sequence
from dataclasses import asdict
from pathlib import Path
from typing import Any

from scim_ros.data.atomic import atomic_write_text
from scim_ros.experiments import reporting as ex
from scim_ros.experiments.benchmark_config import (
    BASELINES,
    M_BASE,
    M_SCIM,
    M_SCIM_NOFM,
    M_SCIM_UNC,
    METHODS,
    UNC_SUFFIX,
    BenchConfig,
    variant_label,
)


def goals(scenes: Sequence[dict[str, Any]], average: dict[str, Any]) -> list[dict[str, Any]]:
    """The benchmark's goals, each with the values it was judged on."""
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
    both = ex.mean_of(per_t.values())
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
    atomic_write_text(report, "\n".join(lines))
    atomic_write_text(out_dir / "results.json", json.dumps(
        {"config": asdict(cfg), "scenes": scenes, "average": average, "goals": gl, "beyond_paper": note,
         "seconds": round(seconds, 1)},
        indent=1, default=float))
    return report
