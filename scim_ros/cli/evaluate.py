"""``scim evaluate GT --model [NAME=]CKPT | --pred [NAME=]DIR | --pred-bag [NAME=]BAG[:TOPIC] ...``

Evaluates predictions against ground truth with the paper's protocol (locked Hungarian matching,
mIoU over the classes present, out IoU of the novel class, V-measure) and prints one table row per
prediction source; ``--json`` writes every result. Sources can be repeated and mixed, so the base
model, the map rendering, the clustering, the pseudo-labels and the adapted model are compared on
the same frames:

* ``--model CKPT``: run a segmentation checkpoint on the colour frames of GT.
* ``--pred DIR``: PNG label images named by header stamp (``<stamp_ns>.png``) or frame index
  (``<index>.png``, zero padding allowed).
* ``--pred-bag BAG[:TOPIC]``: images on TOPIC (default ``/scim/pseudolabels``) of a bag, matched to
  GT by header stamp. ``32SC1`` images are clusterings (-1 = noise) and are evaluated unsupervised.

GT is a scene folder / ``.sens`` (labels of the scene) or a bag with ``/scim/gt/labels``.
Clusterings (``--unsupervised`` or ``32SC1`` topics) use plain Hungarian matching (no column is
locked). Frames without a prediction are counted and reported, not guessed.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from pathlib import Path

from scim_ros.data.atomic import atomic_write
from scim_ros.evaluation.metrics import format_table
from scim_ros.evaluation.sources import EvaluateError, Source, evaluate_sources


def _split_name(spec: str, kind: str, n: int) -> tuple[str, str]:
    if "=" in spec and not os.path.exists(spec):
        name, _, path = spec.partition("=")
        return name, path
    return f"{kind}{n}" if n else Path(spec.split(":")[0]).name or kind, spec


def main(argv: list[str]) -> int:
    ap = argparse.ArgumentParser(prog="scim evaluate", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("gt", help="scene folder / .sens with labels, or a bag with /scim/gt/labels")
    ap.add_argument("--model", action="append", default=[], metavar="[NAME=]CKPT",
                    help="checkpoint to run (without any source: the default base model, $SCIM_MODEL or the "
                         "shipped one, as 'base')")
    ap.add_argument("--pred", action="append", default=[], metavar="[NAME=]DIR", help="folder of PNG predictions")
    ap.add_argument("--pred-bag", action="append", default=[], metavar="[NAME=]BAG[:TOPIC]",
                    help="bag with predictions (default topic /scim/pseudolabels)")
    ap.add_argument("--topic", default=None, help="default topic for --pred-bag sources without one")
    ap.add_argument("--unsupervised", action="store_true",
                    help="treat every --pred/--pred-bag source as a clustering (plain Hungarian matching)")
    ap.add_argument("--novel", type=int, nargs="*", default=None,
                    help="novel (outlier) GT class ids for out IoU (default: scene_meta.json, else 25 23 27)")
    ap.add_argument("--ignore-gt", type=int, nargs="*", default=[],
                    help="GT classes to leave out besides 0 (the paper ignores bookshelf, 10, in scene 0598)")
    ap.add_argument("--label-map", default=None, metavar="TSV",
                    help="ScanNet label tsv of a GT scene folder (default: in the folder, then its parent)")
    ap.add_argument("--every", type=int, default=1, help="evaluate every N-th GT frame")
    ap.add_argument("--max-frames", type=int, default=0, help="evaluate at most N GT frames (0 = all)")
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--threads", type=int, default=None)
    ap.add_argument("--batch-size", type=int, default=4)
    ap.add_argument("--json", type=Path, default=None, help="write all results to this JSON file")
    args = ap.parse_args(argv)

    sources: list[Source] = []
    for k, spec in enumerate(args.model):
        name, path = _split_name(spec, "model", k if len(args.model) > 1 else 0)
        sources.append(Source(name, "model", path))
    for k, spec in enumerate(args.pred):
        name, path = _split_name(spec, "pred", k if len(args.pred) > 1 else 0)
        sources.append(Source(name, "pred", path, unsupervised=args.unsupervised))
    for k, spec in enumerate(args.pred_bag):
        name, path = _split_name(spec, "bag", k if len(args.pred_bag) > 1 else 0)
        bag, sep, topic = path.partition(":")
        sources.append(Source(name, "pred-bag", bag, topic if sep else (args.topic or "/scim/pseudolabels"),
                              unsupervised=args.unsupervised))
    if not sources:
        from scim_ros.perception.segmentation import default_checkpoint_path

        sources.append(Source("base", "model", str(default_checkpoint_path())))
    names = [s.name for s in sources]
    if len(set(names)) != len(names):
        print(f"scim evaluate: source names must be unique, got {names} (use NAME=PATH)", file=sys.stderr)
        return 2
    if args.every < 1:
        print("scim evaluate: --every must be >= 1", file=sys.stderr)
        return 2
    if args.max_frames < 0:
        print(f"scim evaluate: --max-frames must be >= 0 (0 = all frames), got {args.max_frames}", file=sys.stderr)
        return 2
    if args.threads:
        import torch

        torch.set_num_threads(args.threads)
    try:
        results = evaluate_sources(args.gt, sources, args.every, args.max_frames or None, args.novel, args.device,
                                   args.batch_size, ignore_gt=tuple(sorted({0, *args.ignore_gt})),
                                   label_map=args.label_map)
    except (EvaluateError, ValueError, FileNotFoundError) as e:
        print(f"scim evaluate: {e}", file=sys.stderr)
        return 1
    table = {n: {**r, "per_class_iou": {int(k): v for k, v in r["per_class_iou"].items()}}
             for n, r in results.items()}
    novel = next(iter(results.values()))["novel_class_ids"] if results else []
    print(format_table(table, novel or (args.novel or [])))
    for n, r in results.items():
        if r["frames_without_prediction"]:
            print(f"{n}: {r['frames_without_prediction']} of {r['gt_frames']} GT frames had no prediction (skipped)")
    if args.json is not None:
        results_doc = {"gt": str(args.gt), "results": results}
        try:
            atomic_write(args.json, lambda fh: json.dump(results_doc, fh, indent=1, default=float))
        except OSError as e:
            from scim_ros.cli.output import write_failure

            print(f"scim evaluate: {write_failure(args.json, e)}", file=sys.stderr)
            return 1
        print(f"wrote {args.json}")
    return 0
