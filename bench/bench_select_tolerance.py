"""Benchmark SCIM's parameter choice: the paper's argmax vs the fewest-clusters-near-the-best rule.

``ClusterSearch(select_tolerance=t)`` keeps, of the search calls whose objective is within ``t`` of
the best, the one with the fewest clusters (``t = 0``: the paper's argmax, the baseline of this
run).  Per synthetic scene the training trajectory goes once through the map (segment ->
integrate -> render); then discovery runs on the same records for every seed and tolerance (the
search itself is the same for every tolerance of a seed; only the choice differs).  Printed per
run: the chosen parameters, novel classes, pseudo-label out IoU / mIoU against the ground truth;
then the averages over scenes and seeds per tolerance and their difference to ``t = 0``.

  python bench/bench_select_tolerance.py                                  # the tuning scenes, seeds 0-4
  python bench/bench_select_tolerance.py --scenes 3:television,4:books,5:towel --seeds 0,1,2   # other scenes
  python bench/bench_select_tolerance.py --scenes held-out --seeds 0,1,2  # scim benchmark's held-out scenes
"""

from __future__ import annotations

import argparse
import copy
import sys
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--scenes", default="tuning",
                    help="as scim benchmark's --scenes: 'tuning' (the scenes the default tolerance was picked on), "
                         "'held-out', 'random:N[:SEED]' or a SEED:NOVEL list (tuning and other seeds may mix)")
    ap.add_argument("--model", default="default", help="pretrain config name or checkpoint path")
    ap.add_argument("--frames", type=int, default=40)
    ap.add_argument("--n-calls", type=int, default=60)
    ap.add_argument("--seeds", default="0,1,2,3,4")
    ap.add_argument("--tolerances", default="0,0.03,0.05,0.08,0.12")
    ap.add_argument("--descriptors", default="segmentation,geometric,visual")
    ap.add_argument("--threads", type=int, default=2)
    args = ap.parse_args(argv)

    import torch

    from scim_ros.data.scene import Scene
    from scim_ros.discovery import pipeline as dc
    from scim_ros.experiments import reporting as experiment
    from scim_ros.experiments.benchmark_config import resolve_model, select_scenes
    from scim_ros.mapping.semantic_map import SemanticMap
    from scim_ros.perception import segmentation as seg
    from scim_ros.synth.cache import cached_scene

    torch.set_num_threads(args.threads)
    model_path = resolve_model(args.model)
    seeds = [int(s) for s in args.seeds.split(",")]
    tols = [float(t) for t in args.tolerances.split(",")]
    names = tuple(args.descriptors.split(","))
    rows = []
    for spec in select_scenes(args.scenes, allow_tuning=True):
        trajs = cached_scene(spec.seed, novel=(spec.novel,), n_frames=args.frames, width=320, height=240,
                             threads=args.threads)
        frames = list(Scene.open(trajs[0]).frames())
        gts = [f.labels for f in frames]
        model, meta = seg.load_model(model_path)
        segmenter = seg.Segmenter(copy.deepcopy(model), meta)
        smap = SemanticMap(voxel_size=0.03, num_classes=max(segmenter.class_ids), o3d_threads=args.threads,
                           torch_threads=args.threads)
        records = dc.build_records(frames, segmenter, smap, feature_step=1, batch_size=4)
        surface = smap.surface()
        for seed in seeds:
            for tol in tols:
                cfg = dc.DiscoveryConfig(descriptors=names, n_calls=args.n_calls, delta=float(segmenter.delta),
                                         seed=seed, select_tolerance=tol)
                t0 = time.perf_counter()
                res = dc.run_discovery(records, surface, cfg)
                sec = time.perf_counter() - t0
                pls = experiment.evaluate_predictions(experiment.records_to_eval_pairs(records, gts, res.pseudolabels),
                                                      novel_ids=(spec.novel,))
                row = {"scene": spec.name, "seed": seed, "tol": tol, "mcs": res.params["min_cluster_size"],
                       "ms": res.params["min_samples"], "clusters": res.params["n_clusters"],
                       "objective": res.params["objective"], "novel": res.n_novel,
                       "out_iou": 100 * (pls["out_iou"] or 0.0), "miou": 100 * pls["miou"], "seconds": sec}
                rows.append(row)
                print(f"{row['scene']:<22} seed {seed} tol {tol:<5g} mcs {row['mcs']:>3} ms {row['ms']} "
                      f"clusters {row['clusters']:>3} objective {row['objective']:.3f} novel {row['novel']:>2} "
                      f"out IoU {row['out_iou']:5.1f} mIoU {row['miou']:5.1f} ({sec:.1f} s)", flush=True)
    print(f"\n{len(set(r['scene'] for r in rows))} scenes x {len(seeds)} seeds, {args.n_calls} calls, {args.frames} "
          f"frames, descriptors {'+'.join(names)}; baseline = tolerance 0 (the paper's argmax)")
    print(f"{'tolerance':>9} {'out IoU':>8} {'(min)':>6} {'mIoU':>6} {'clusters':>8} {'d out IoU':>9} {'d mIoU':>7}")
    base = [r for r in rows if r["tol"] == tols[0]]
    for tol in tols:
        rs = [r for r in rows if r["tol"] == tol]
        out, miou = np.mean([r["out_iou"] for r in rs]), np.mean([r["miou"] for r in rs])
        print(f"{tol:>9g} {out:>8.1f} {min(r['out_iou'] for r in rs):>6.1f} {miou:>6.1f} "
              f"{np.mean([r['clusters'] for r in rs]):>8.1f} {out - np.mean([r['out_iou'] for r in base]):>+9.1f} "
              f"{miou - np.mean([r['miou'] for r in base]):>+7.1f}")
    return 0


if __name__ == "__main__":
    sys.path.insert(0, str(REPO))
    raise SystemExit(main())
