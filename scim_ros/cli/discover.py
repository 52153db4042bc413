"""``scim discover BAG --model CKPT -o OUT_DIR``: cluster a recorded trajectory offline, write pseudo-labels.

Same core as the ROS graph: read colour / depth / pose / camera info from the bag, segment every frame,
integrate the semantic map, render it into every pose, run discovery (samples, descriptors, GP search
over HDBSCAN, dense nearest-sample assignment, pseudo-label compilation). Writes
``OUT_DIR/pseudolabels/<stamp>.png`` (uint16 ids), ``OUT_DIR/classes.json``, ``OUT_DIR/pseudolabels_bag``
(``/scim/pseudolabels`` + ``/camera/color/image_raw`` for the trainer), ``trace.csv`` / ``trace.png`` /
``discovery.json``; they are written aside and moved into OUT_DIR together when complete (a failed run changes
nothing), and replace the outputs of an earlier run only with --force.

Frames left out are counted by reason in the summary's ``skipped``: no valid depth pixel, a header stamp seen
before (the first frame is kept), a bad pose / colour / depth / camera info, colour and depth of different sizes.
"""

from __future__ import annotations

import argparse
import json
import sys

from scim_ros import settings
from scim_ros.cli.output import write_failure
from scim_ros.data.bag import BagError
from scim_ros.discovery.descriptors import DescriptorSettings
from scim_ros.discovery.offline import discover_bag
from scim_ros.discovery.pipeline import DiscoveryConfig
from scim_ros.mapping.config import MapConfig


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="scim discover", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("bag", help="rosbag2 folder with the topic contract's camera topics")
    ap.add_argument("--model", default=None, help="segmentation checkpoint (default: the base model)")
    ap.add_argument("-o", "--out", required=True, help="output folder")
    ap.add_argument("--delta", type=float, default=None,
                    help="confidence threshold on the rendered uncertainty (default: the checkpoint's calibrated delta)")
    ap.add_argument("--dino-weights", default=None, help="DINO ViT-S/16 state dict (for the dino descriptor)")
    ap.add_argument("--resnet-weights", default=None, help="ImageNet ResNet state dict (for the imagenet descriptor)")
    ap.add_argument("--resnet-arch", default="resnet101", choices=("resnet50", "resnet101"))
    settings.add_arguments(ap, DiscoveryConfig)  # the graph's discovery node declares the same settings
    # the map's settings as the mapping node declares them (num_classes comes from the model, threads below)
    settings.add_arguments(ap, MapConfig, exclude=("num_classes", "threads"))
    ap.add_argument("--max-frames", type=int, default=0, help="use only the first N frames of the bag (0 = all)")
    ap.add_argument("--keep-features", choices=("auto", "all", "sampled"), default="auto",
                    help="keep segmentation features of all frames (fast) or only of sampled ones and recompute "
                         "them for the dense assignment (memory); auto: all below 1 GiB")
    ap.add_argument("--batch-size", type=int, default=4)
    ap.add_argument("--threads", type=int, default=None, help="torch / open3d threads")
    ap.add_argument("--device", default="cpu", help="torch device of the segmentation model")
    ap.add_argument("--storage", choices=("mcap", "sqlite3"), default="mcap")
    ap.add_argument("--no-bag", action="store_true", help="write PNGs and classes.json only")
    ap.add_argument("--force", action="store_true",
                    help="replace the outputs of an earlier run in OUT_DIR (all of them, --no-bag too)")
    ap.add_argument("--quiet", action="store_true")
    return ap


def main(argv: list[str]) -> int:
    args = build_parser().parse_args(argv)
    log = (lambda *a: None) if args.quiet else (lambda *a: print(*a, file=sys.stderr, flush=True))
    if args.max_frames < 0:
        print(f"scim discover: --max-frames must be >= 0 (0 = all frames), got {args.max_frames}", file=sys.stderr)
        return 1
    try:
        args.descriptors = [n.strip() for item in args.descriptors for n in item.split(",") if n.strip()]
        config = settings.from_args(DiscoveryConfig, args,
                                    descriptor_settings=DescriptorSettings(dino_weights=args.dino_weights,
                                                                           resnet_weights=args.resnet_weights,
                                                                           resnet_arch=args.resnet_arch))
        summary = discover_bag(args.bag, args.out, config, model=args.model, delta=args.delta,
                               map_config=settings.from_args(MapConfig, args), keep_features=args.keep_features,
                               batch_size=args.batch_size, device=args.device, storage=args.storage,
                               max_frames=args.max_frames or None, threads=args.threads,
                               write_bag=not args.no_bag, force=args.force, log=log)
    except (BagError, FileNotFoundError, ValueError) as exc:
        print(f"scim discover: {exc}", file=sys.stderr)
        return 1
    except OSError as exc:
        print(f"scim discover: {write_failure(args.out, exc)}", file=sys.stderr)
        return 1
    print(json.dumps(summary, sort_keys=True))
    return 0
