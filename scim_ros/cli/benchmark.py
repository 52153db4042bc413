"""``scim benchmark``: the paper's comparison, offline, on synthetic scenes -> a markdown report.

SCIM (every descriptor set of the ablation), Nakajima and Uhlemeyer on the same map of each scene's
training trajectory, the base model fine-tuned on each method's pseudo-labels, everything evaluated on
the training and a new trajectory (``scim_ros.experiments.benchmark``), once per discovery seed. The
default scenes are held out from the choice of the settings beyond the paper (made on the tuning scenes
0:television,1:books,2:towel). Writes ``report.md``, ``results.json`` and ``scenes/<name>/seed_<s>/``
next to it; a finished run of a scene and seed is reused when the configuration matches, so a re-run
after a crash resumes.
"""

from __future__ import annotations

import argparse
import sys
import time

from scim_ros.experiments.benchmark import Log, run_benchmark
from scim_ros.experiments.benchmark_config import (
    DEFAULT_SCENES,
    QUICK_DISCOVERY_SEEDS,
    QUICK_SCENES,
    TUNING_SCENES,
    BenchConfig,
    BenchmarkError,
    SceneSpec,
    configure,
)

DEFAULT_REPORT = "runs/benchmark/report.md"


def build_parser() -> argparse.ArgumentParser:
    d = BenchConfig()
    ap = argparse.ArgumentParser(prog="scim benchmark", description=__doc__.split("\n\n")[0],
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--scenes", default=None,
                    help=f"the held-out evaluation scenes by default ({DEFAULT_SCENES}; quick: {QUICK_SCENES}); "
                         f"'tuning': the scenes the settings beyond the paper were chosen on ({TUNING_SCENES}); "
                         "'held-out': the default; 'random:N[:SEED]': N held-out scenes drawn at random (never a "
                         "tuning seed; the novel classes in turn, balanced when N is a multiple of 3; SEED 0 by "
                         "default); or a SEED:NOVEL list (seeds 0..99), which may not mix tuning and held-out seeds")
    ap.add_argument("--allow-tuning-scenes", action="store_true",
                    help="accept a --scenes list that mixes tuning and held-out seeds (the report keeps the tuning "
                         "scenes out of the held-out averages and goals)")
    ap.add_argument("--discovery-seeds", default=None,
                    help="seeds of sampling, optimisation and training: discovery and fine-tuning run once per scene "
                         f"and seed (default {','.join(map(str, d.discovery_seeds))}; quick "
                         f"{','.join(map(str, QUICK_DISCOVERY_SEEDS))})")
    ap.add_argument("--frames", type=int, default=None, help=f"frames per trajectory (default {d.frames}; quick 16)")
    ap.add_argument("--size", default=None, help=f"frame size WxH (default {d.width}x{d.height}; quick 160x120)")
    ap.add_argument("--n-calls", type=int, default=None,
                    help=f"SCIM optimisation calls (default {d.n_calls}, paper 200; quick 8)")
    ap.add_argument("--nakajima-calls", type=int, default=None,
                    help=f"Nakajima optimisation calls (default {d.nakajima_calls}; quick 6)")
    ap.add_argument("--epochs", type=int, default=None,
                    help=f"fine-tuning epochs (default {d.epochs}, the trainer's; quick 1)")
    ap.add_argument("--distill", type=float, default=None,
                    help="beyond the paper: weight of the fine-tuning loss that keeps the base model's answer on "
                         f"pixels without a pseudo-label, for every method (default: the trainer's, {d.distill:g}; "
                         "0 = the paper)")
    ap.add_argument("--train-backbone", action="store_true",
                    help="fine-tune the backbone too, for every method, as the paper (default: the trainer's, the "
                         "heads only)")
    ap.add_argument("--lr", type=float, default=d.lr,
                    help="fine-tuning learning rate (default: the trainer's; 1e-4 did not learn the novel class on "
                         "the small model)")
    ap.add_argument("--model", default=None,
                    help="base checkpoint path, or a pretraining config name ('default', 'os16', 'test'); default: 'default'")
    ap.add_argument("--dino", default=None, help="DINO ViT-S/16 weights: adds the dino descriptor to SCIM")
    ap.add_argument("--imagenet", default=None, help="ImageNet ResNet weights: adds the imagenet descriptor to SCIM")
    ap.add_argument("--resnet-arch", default=d.resnet_arch, choices=("resnet50", "resnet101"))
    ap.add_argument("--ablation", default=None,
                    help="descriptor sets of the ablation, ';'-separated, each ','-separated "
                         "(default: segmentation;segmentation,geometric;segmentation,visual;"
                         "segmentation,geometric,visual; quick: segmentation;segmentation,geometric,visual)")
    ap.add_argument("--keep-uncertain-novel", type=float, default=d.keep_uncertain_novel, metavar="SHARE",
                    help="beyond the paper: adds the row 'SCIM + uncertain-cluster rule' (SCIM's clusters, "
                         "pseudo-labels recompiled so that a cluster with at least SHARE uncertain pixels never "
                         f"merges into a known class); 0 = no such row (default {d.keep_uncertain_novel:g})")
    ap.add_argument("--select-tolerance", type=float, default=d.select_tolerance,
                    help="beyond the paper: SCIM keeps the search call with the fewest clusters among those within "
                         "this of the best objective (0 = the paper's argmax; default: discovery's)")
    ap.add_argument("--quick", action="store_true", help="smoke-test configuration (few frames, few calls, 1 epoch)")
    ap.add_argument("-o", "--out", default=DEFAULT_REPORT,
                    help="report path (pictures, results.json and scenes/ go next to it; default: "
                         f"{DEFAULT_REPORT} in the current folder)")
    ap.add_argument("--threads", type=int, default=d.threads, help="torch / open3d threads")
    ap.add_argument("--no-resume", action="store_true", help="recompute scenes even when scene.json matches")
    ap.add_argument("--quiet", action="store_true", help="step lines only")
    return ap


def config_from_args(args: argparse.Namespace) -> tuple[BenchConfig, list[SceneSpec]]:
    """The configuration and scenes the options ask for (checked)."""
    return configure(args.scenes, quick=args.quick, frames=args.frames, size=args.size, n_calls=args.n_calls,
                     nakajima_calls=args.nakajima_calls, epochs=args.epochs, distill=args.distill,
                     train_backbone=args.train_backbone, lr=args.lr, dino=args.dino, imagenet=args.imagenet,
                     resnet_arch=args.resnet_arch, ablation=args.ablation,
                     keep_uncertain_novel=args.keep_uncertain_novel, select_tolerance=args.select_tolerance,
                     discovery_seeds=args.discovery_seeds, threads=args.threads,
                     allow_tuning_scenes=args.allow_tuning_scenes)


def main(argv: list[str]) -> int:
    args = build_parser().parse_args(argv)
    t_start = time.time()
    log = Log(quiet=args.quiet)
    try:
        cfg, scenes = config_from_args(args)
        report = run_benchmark(cfg, scenes, args.model, args.out, log, resume=not args.no_resume, t_start=t_start)
        text = report.read_text()
        table = text.split("## Adaptation (the paper's Table 1)")[1].split("## Ablation")[0]
        print(table.strip())
        print(f"\nreport:  {report}\nresults: {report.parent / 'results.json'}\ntotal {time.time() - t_start:.0f} s")
    except (BenchmarkError, ValueError, FileNotFoundError) as exc:
        print(f"scim benchmark: {exc}", file=sys.stderr)
        return 1
    return 0
