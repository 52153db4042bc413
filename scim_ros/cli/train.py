"""``scim train BAG [--model BASE_CKPT] -o OUT_CKPT``: fine-tune on recorded pseudo-labels.

BAG holds ``/scim/pseudolabels`` (mono16) and ``/camera/color/image_raw`` (matched by header
stamp) and the class table on ``/scim/pseudolabels/classes`` (or a ``classes.json`` beside it).
The last layer is extended by the novel classes (c1, c2, ...); the checkpoint best on a fixed
held-out split is written atomically to OUT_CKPT, the resume state to ``OUT_CKPT.state``. OUT_CKPT is never
the base model, and an existing one is replaced only with --overwrite (or continued with --resume when its
state file exists). Pseudo-labels or colour frames repeating a header stamp are left out (the first is kept)
and counted.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from pathlib import Path

from scim_ros import settings


def main(argv: list[str]) -> int:
    from scim_ros.adaptation.training import CLASSES_TOPIC, COLOR_TOPIC, LABEL_TOPIC, PAPER_CONFIG, TrainConfig

    ap = argparse.ArgumentParser(prog="scim train", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("bag", help="rosbag2 with pseudo-labels and colour frames")
    ap.add_argument("--model", default=None, help="base checkpoint (default: $SCIM_MODEL, else the shipped base model)")
    ap.add_argument("-o", "--out", required=True, type=Path, help="adapted checkpoint to write")
    ap.add_argument("--overwrite", action="store_true", help="replace an existing checkpoint at --out (never --model)")
    ap.add_argument("--paper-defaults", action="store_true",
                    help="the paper's recipe as defaults: " + ", ".join(f"{k}={v}" for k, v in PAPER_CONFIG.items()))
    settings.add_arguments(ap, TrainConfig)
    ap.add_argument("--max-frames", type=int, default=0, help="use only the first N matched frames (0 = all)")
    ap.add_argument("--resume", action="store_true", help="continue from OUT.state if it exists")
    ap.add_argument("--classes", type=Path, default=None, help="classes.json when the bag has no class table")
    ap.add_argument("--label-topic", default=LABEL_TOPIC)
    ap.add_argument("--color-topic", default=COLOR_TOPIC)
    ap.add_argument("--classes-topic", default=CLASSES_TOPIC)
    ap.add_argument("--no-progress", action="store_true", help="no progress bar")
    args = ap.parse_args(argv)
    if args.paper_defaults:  # the paper's values replace the defaults; options given still win
        ap.set_defaults(**PAPER_CONFIG)
        args = ap.parse_args(argv)

    from scim_ros.adaptation.training import Trainer, TrainingError, load_pseudolabel_bag, state_path
    from scim_ros.cli.output import write_failure
    from scim_ros.data.atomic import check_writable
    from scim_ros.perception.segmentation import default_checkpoint_path

    if args.max_frames < 0:
        print(f"scim train: --max-frames must be >= 0 (0 = all frames), got {args.max_frames}", file=sys.stderr)
        return 1
    model = Path(args.model) if args.model else default_checkpoint_path()
    if args.out.exists() and model.exists() and os.path.samefile(args.out, model):
        print(f"scim train: -o {args.out} is the base model itself; write the adapted model elsewhere", file=sys.stderr)
        return 1
    if args.out.exists() and not (args.overwrite or (args.resume and state_path(args.out).is_file())):
        print(f"scim train: {args.out} exists; pass --overwrite to replace it", file=sys.stderr)
        return 1

    try:
        check_writable(args.out)
        cfg = settings.from_args(TrainConfig, args)
        ds = load_pseudolabel_bag(args.bag, args.label_topic, args.color_topic, args.classes_topic, args.classes,
                                  args.max_frames or None)
        rep = ds.report
        print(f"{args.bag}: {rep['matched']} frames with pseudo-labels and colour "
              f"({rep['labels']} pseudo-labels, {rep['colour_frames']} colour frames, class table: "
              f"{rep['classes_source']})")
        if rep["duplicate_labels"] or rep["duplicate_colour"]:
            print(f"  left out as duplicates (a header stamp seen before, the first kept): {rep['duplicate_labels']} "
                  f"pseudo-labels, {rep['duplicate_colour']} colour frames")
        if rep["colour_without_label"]:
            print(f"  {rep['colour_without_label']} colour frames have no pseudo-label (not used)")
        if rep["unmatched_labels"]:
            u = rep["unmatched_labels"]
            print(f"  {len(u)} pseudo-labels have no colour frame with the same stamp and are left out "
                  f"(first stamps: {u[:5]})")
        trainer = Trainer(model, ds, args.out, cfg, progress=not args.no_progress)
        if args.resume:
            trainer.resume()
        res = trainer.fit()
    except (TrainingError, settings.SettingsError, ValueError, FileNotFoundError) as e:
        print(f"scim train: {e}", file=sys.stderr)
        return 1
    except OSError as e:
        print(f"scim train: {write_failure(args.out, e)}", file=sys.stderr)
        return 1
    novel = [f"{i}={n}" for i, n in zip(res.meta["class_ids"], res.meta["class_names"]) if i > 40]
    print(f"wrote {res.checkpoint}: best epoch {res.best_epoch} (held-out pseudo-label mIoU "
          f"{res.best_score:.3f}), {res.meta['num_classes']} outputs, novel classes {novel}, {res.seconds:.0f} s")
    print(json.dumps({"history": res.history}, default=float))
    return 0
