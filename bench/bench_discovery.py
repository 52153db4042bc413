"""Seconds per discovery stage on a synthetic scene (default 300 frames, 160x120).

    python bench/bench_discovery.py [--frames 300] [--width 160 --height 120] [--n-calls 200]
                                    [--predict gt|test|PATH] [--threads 2] [--baseline-step 10]

Stages: map building (segment + integrate + render; not part of discovery, shown for scale),
sampling, descriptors (of the samples), search (GP + HDBSCAN), dense assignment (descriptors of every
cell of every frame + nearest sample), pseudo-labels. ``--predict gt`` uses ground-truth-derived
predictions (television predicted as wall, uncertain) so the benchmark needs no trained model;
``test`` uses ``pretrain.cached_base_model("test")``.

Baseline in the same run: discovery again with ``frame_step=--baseline-step`` (fewer samples), to
show how each stage scales with the number of samples (ratios = paper setting / baseline).
Timings on a shared machine are noisy: compare ratios, not absolute seconds.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

import numpy as np

STAGES = ("sampling", "descriptors", "search", "assignment", "pseudolabels")
TV = 25



def gt_predict_fn(F: int = 32, seed: int = 0, confuse: int = 1):
    """The television predicted as wall, uncertain (see experiment.oracle_predict_fn)."""
    from scim_ros.experiments.reporting import oracle_predict_fn

    return oracle_predict_fn(TV, F, seed, confuse)


def tv_iou(frames, result) -> dict[int, float]:
    G = np.stack([f.labels for f in frames])
    P = np.stack(result.pseudolabels)
    out = {}
    for k, v in result.classes.items():
        if v["kind"] == "novel":
            out[k] = float(((P == k) & (G == TV)).sum() / max(1, ((P == k) | (G == TV)).sum()))
    return out


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--frames", type=int, default=300)
    ap.add_argument("--width", type=int, default=160)
    ap.add_argument("--height", type=int, default=120)
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--n-calls", type=int, default=200)
    ap.add_argument("--frame-step", type=int, default=5)
    ap.add_argument("--samples-per-frame", type=int, default=100)
    ap.add_argument("--baseline-step", type=int, default=10, help="0 = no baseline run")
    ap.add_argument("--predict", default="gt", help="gt | test | checkpoint path")
    ap.add_argument("--voxel-size", type=float, default=0.05)
    ap.add_argument("--threads", type=int, default=int(os.environ.get("OMP_NUM_THREADS", "2")))
    ap.add_argument("--json", default=None, help="also write the figures to this JSON file")
    args = ap.parse_args()

    import torch

    from scim_ros.data.scene import Scene
    from scim_ros.discovery import pipeline as dc
    from scim_ros.mapping.semantic_map import SemanticMap
    from scim_ros.synth.cache import cached_scene

    torch.set_num_threads(args.threads)
    path = cached_scene(seed=args.seed, novel=("television",), n_frames=args.frames, width=args.width,
                        height=args.height, trajectories=1)[0]
    frames = list(Scene.open(path).frames())
    segmenter, predict_fn, delta = None, None, 0.0
    if args.predict == "gt":
        predict_fn = gt_predict_fn()
    else:
        from scim_ros.perception import segmentation as seg

        ckpt = args.predict
        if ckpt == "test":
            from scim_ros.adaptation.pretrain import cached_base_model

            ckpt = str(cached_base_model("test"))
        segmenter = seg.load_checkpoint(ckpt)
        delta = segmenter.delta
        if delta is None:
            print(f"checkpoint {ckpt} has no calibrated delta", file=sys.stderr)
            return 1
    smap = SemanticMap(voxel_size=args.voxel_size, o3d_threads=args.threads, torch_threads=args.threads)
    t0 = time.perf_counter()
    records = dc.build_records(frames, segmenter, smap, feature_step=1, predict_fn=predict_fn)
    surface = smap.surface()
    t_build = time.perf_counter() - t0

    def run(step: int):
        cfg = dc.DiscoveryConfig(frame_step=step, samples_per_frame=args.samples_per_frame, n_calls=args.n_calls,
                                 delta=float(delta), min_novel_pixels=200, seed=0)
        t = time.perf_counter()
        res = dc.run_discovery(records, surface, cfg)
        return res, time.perf_counter() - t

    res, total = run(args.frame_step)
    print(f"scene synth seed {args.seed}: {len(frames)} frames {args.width}x{args.height}, "
          f"predictions {args.predict}, threads {args.threads} (shared machine: noisy)")
    print(f"map build (segment+integrate+render): {t_build:.1f} s ({t_build / len(frames) * 1000:.0f} ms/frame)")
    print(f"discovery frame_step={args.frame_step}: {len(res.samples)} samples, {args.n_calls} calls, "
          f"{res.params['n_clusters']} clusters, novel IoU with TV {tv_iou(frames, res)}")
    figures: dict = {"frames": len(frames), "width": args.width, "height": args.height, "threads": args.threads,
                     "build_s": t_build, "main": {"samples": len(res.samples), "total_s": total,
                                                   "stages": {s: res.timings[s] for s in STAGES}}}
    base = None
    if args.baseline_step:
        base, btotal = run(args.baseline_step)
        figures["baseline"] = {"frame_step": args.baseline_step, "samples": len(base.samples), "total_s": btotal,
                               "stages": {s: base.timings[s] for s in STAGES}}
    hdr = f"{'stage':<14}{'seconds':>10}{'share':>8}"
    if base is not None:
        hdr += f"{'baseline s':>12}{'ratio':>8}"
    print(hdr)
    for s in STAGES:
        line = f"{s:<14}{res.timings[s]:>10.2f}{res.timings[s] / total:>8.1%}"
        if base is not None:
            line += f"{base.timings[s]:>12.2f}{res.timings[s] / max(base.timings[s], 1e-9):>8.2f}"
        print(line)
    line = f"{'total':<14}{total:>10.2f}{1:>8.0%}"
    if base is not None:
        line += f"{figures['baseline']['total_s']:>12.2f}{total / figures['baseline']['total_s']:>8.2f}"
        print(line)
        print(f"(baseline: frame_step={args.baseline_step}, {len(base.samples)} samples vs {len(res.samples)})")
    else:
        print(line)
    print("search breakdown:", {k: round(v, 2) for k, v in res.timings.items() if k.startswith("search_")})
    if args.json:
        Path(args.json).write_text(json.dumps(figures, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
