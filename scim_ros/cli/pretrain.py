"""``scim pretrain``: train the base segmentation model on synthetic scenes (novel classes ignored)."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path


def main(argv: list[str]) -> int:
    from scim_ros.adaptation import pretrain
    from scim_ros.perception import precision

    ap = argparse.ArgumentParser(prog="scim pretrain", description=__doc__)
    ap.add_argument("-o", "--out", default=None,
                    help="checkpoint path (default: the package's shipped model for the default recipe, which this "
                         "reproduces; <cache>/models/<file> for the others); a manifest is written beside it")
    ap.add_argument("--overwrite", action="store_true", help="replace an existing checkpoint at the output path")
    ap.add_argument("--config", default="default", choices=sorted(pretrain.CONFIGS), help="training configuration")
    ap.add_argument("--epochs", type=float, default=None,
                    help="passes over the training frames (sets the number of iterations; poly LR follows)")
    ap.add_argument("--iterations", type=int, default=None, help="number of iterations (overrides --epochs)")
    ap.add_argument("--resume", action="store_true", help="continue from <out>.last (optimizer/scheduler/RNG state)")
    ap.add_argument("--device", default="cpu", help="cpu or cuda[:i]")
    ap.add_argument("--threads", type=int, default=None, help="torch threads (default: the config's: 2 for default, 1 for test; on a busy machine 1 can be faster)")
    ap.add_argument("--seed", type=int, default=None, help="training seed")
    ap.add_argument("--amp", choices=precision.AMP_CHOICES, default=None,
                    help="precision: 'auto' (the default recipe's) takes bfloat16 autocast where the CPU or GPU "
                         "computes it natively (AVX512-BF16, AMX) and float32 elsewhere; 'bf16' and 'none' force one")
    ap.add_argument("--novel-share", type=float, default=None,
                    help="share of training scenes with novel objects, their pixels ignored (default: the config's, "
                         "0.5); 0 trains on scenes without any, as the paper's data (another recipe: use --out)")
    ap.add_argument("--outlier-paste", type=float, default=None,
                    help="share of the training crops given a pasted procedural object whose max logit is pushed "
                         "down (outlier exposure without the novel classes; default: the config's)")
    ap.add_argument("--no-progress", action="store_true", help="no tqdm bar")
    args = ap.parse_args(argv)

    cfg = pretrain.get_config(args.config, num_threads=args.threads, seed=args.seed, amp=args.amp,
                             novel_share=args.novel_share, outlier_paste=args.outlier_paste)
    iterations = args.iterations
    if iterations is None and args.epochs is not None:
        if args.epochs <= 0:
            ap.error("--epochs must be positive")
        frames = len(cfg.train_seeds) * cfg.frames_per_scene
        iterations = max(1, round(args.epochs * frames / cfg.batch_size))
    if iterations is not None:
        if iterations < 1:
            ap.error("--iterations must be >= 1")
        cfg = pretrain.get_config(cfg, iterations=iterations, val_every=min(cfg.val_every, iterations))
    out = Path(args.out) if args.out else pretrain.default_out(cfg)
    if out.exists() and not (args.overwrite or args.resume):
        print(f"scim pretrain: {out} exists; pass --overwrite to replace it (or --out elsewhere)", file=sys.stderr)
        return 1
    from scim_ros.cli.output import write_failure
    from scim_ros.perception.segmentation import load_checkpoint

    try:
        path = pretrain.train(cfg, out=out, resume=args.resume, device=args.device,
                              progress=not args.no_progress)
        meta = load_checkpoint(path).meta
    except (ValueError, FileNotFoundError) as e:
        print(f"scim pretrain: {e}", file=sys.stderr)
        return 1
    except OSError as e:
        print(f"scim pretrain: {write_failure(out, e)}", file=sys.stderr)
        return 1
    summary = {"checkpoint": str(path), "val": {k: v for k, v in meta["train"]["val"].items() if k != "iou"},
               "delta": meta["uncertainty"]["delta"], "train_time_s": meta["train"]["train_time_s"],
               "it_per_s": meta["train"]["it_per_s"]}
    print(json.dumps(summary, indent=1))
    return 0
