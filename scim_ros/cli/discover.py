"""``scim discover BAG --model CKPT -o OUT_DIR``: cluster a recorded trajectory offline, write pseudo-labels.

Same core as the ROS graph: read colour / depth / pose / camera info from the bag, segment every frame,
integrate the semantic map, render it into every pose, run discovery (samples, descriptors, GP search
over HDBSCAN, dense nearest-sample assignment, pseudo-label compilation). Writes
``OUT_DIR/pseudolabels/<stamp>.png`` (uint16 ids), ``OUT_DIR/classes.json``, ``OUT_DIR/pseudolabels_bag``
(``/scim/pseudolabels`` + ``/camera/color/image_raw`` for the trainer), ``trace.csv`` / ``trace.png`` /
``discovery.json``.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

from scim_ros import settings


def build_parser() -> argparse.ArgumentParser:
    from scim_ros.discovery.pipeline import DiscoveryConfig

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
    ap.add_argument("--voxel-size", type=float, default=0.03, help="map voxel size in metres (paper: 0.03)")
    ap.add_argument("--depth-max", type=float, default=5.0)
    ap.add_argument("--render-method", choices=("mesh", "raycast"), default="mesh",
                    help="how the map is rendered into each pose (see core.rendering)")
    ap.add_argument("--max-frames", type=int, default=None, help="use only the first N frames of the bag")
    ap.add_argument("--keep-features", choices=("auto", "all", "sampled"), default="auto",
                    help="keep segmentation features of all frames (fast) or only of sampled ones and recompute "
                         "them for the dense assignment (memory); auto: all below 1 GiB")
    ap.add_argument("--batch-size", type=int, default=4)
    ap.add_argument("--threads", type=int, default=None, help="torch / open3d threads")
    ap.add_argument("--device", default="cpu", help="torch device of the segmentation model")
    ap.add_argument("--storage", choices=("mcap", "sqlite3"), default="mcap")
    ap.add_argument("--no-bag", action="store_true", help="write PNGs and classes.json only")
    ap.add_argument("--force", action="store_true", help="replace an existing pseudolabels_bag")
    ap.add_argument("--quiet", action="store_true")
    return ap


def main(argv: list[str]) -> int:
    args = build_parser().parse_args(argv)
    from scim_ros.data.bag import BagError, bag_info
    from scim_ros.discovery import descriptors as ds
    from scim_ros.discovery import pipeline as dc

    out = Path(args.out)
    log = (lambda *a: None) if args.quiet else (lambda *a: print(*a, file=sys.stderr, flush=True))
    t_start = time.perf_counter()
    try:
        info = bag_info(args.bag)
        missing = [t for t in dc.BAG_TOPICS.values() if t not in info.topics]
        if missing:
            raise BagError(f"bag {args.bag} lacks topic(s) {missing} (has {sorted(info.topics)})")
        if (out / "pseudolabels_bag").exists() and not args.force and not args.no_bag:
            raise BagError(f"{out / 'pseudolabels_bag'} exists; pass --force to replace it")
        names = tuple(n.strip() for item in args.descriptors for n in item.split(",") if n.strip())
        ds.check_names(names)
        args.descriptors = names
        descriptor_settings = ds.DescriptorSettings(dino_weights=args.dino_weights, resnet_weights=args.resnet_weights,
                                                    resnet_arch=args.resnet_arch)

        from scim_ros.mapping.semantic_map import SemanticMap
        from scim_ros.perception import segmentation as seg

        seg.set_threads(args.threads)
        segmenter = seg.load_checkpoint(args.model, device=args.device)
        delta = args.delta if args.delta is not None else segmenter.delta
        if delta is None:
            raise ValueError(f"checkpoint {args.model or seg.default_checkpoint_path()} has no calibrated delta "
                             "(meta['uncertainty']['delta']); pass --delta")
        config = settings.from_args(dc.DiscoveryConfig, args, delta=float(delta),
                                    descriptor_settings=descriptor_settings)
        config.validate()
        n_color = info.topics[dc.BAG_TOPICS["color"]][1]
        n_frames = min(n_color, args.max_frames) if args.max_frames else n_color
        feature_step = 1
        if args.keep_features == "sampled" or (args.keep_features == "auto" and n_frames > 0):
            # features are 1/8 of the image, F channels float32
            first = next(dc.bag_frames(args.bag, max_frames=1), None)
            if first is None:
                raise BagError(f"bag {args.bag} has no complete frame (colour + depth + pose + camera info)")
            h, w = -(-first.color.shape[0] // 8), -(-first.color.shape[1] // 8)
            need = n_frames * 256 * h * w * 4
            if args.keep_features == "sampled" or need > (1 << 30):
                feature_step = args.frame_step
        smap = SemanticMap(voxel_size=args.voxel_size, depth_max=args.depth_max, num_classes=max(segmenter.class_ids),
                           o3d_threads=args.threads, torch_threads=args.threads, render_method=args.render_method)
        last = {"stage": None, "t": 0.0}

        def progress(ev: dict) -> None:
            now = time.perf_counter()
            done, total = ev.get("done", 0), ev.get("total", 0)
            if ev["stage"] != last["stage"] or now - last["t"] > 5 or (total and done == total):
                extra = f" best={ev['best']:.3f}" if "best" in ev else ""
                log(f"[{now - t_start:7.1f}s] {ev['stage']}: {done}/{total or '?'}{extra}")
                last.update(stage=ev["stage"], t=now)

        stats: dict[str, int] = {}
        frames = dc.bag_frames(args.bag, max_frames=args.max_frames, stats=stats)
        records = dc.build_records(frames, segmenter, smap, feature_step=feature_step, batch_size=args.batch_size,
                                   progress=progress)
        if stats.get("incomplete") or stats.get("bad"):
            log(f"skipped frames: {stats}")
        log(f"map: {len(records)} frames, {smap.stats().get('blocks_used', '?')} blocks")
        surface = smap.surface()
        features_fn = dc.segmenter_features_fn(segmenter) if feature_step > 1 else None
        result = dc.run_discovery(records, surface, config, progress=progress, out_dir=out, features_fn=features_fn)
        rep = dc.write_outputs(result, records, out, storage=args.storage, force=args.force,
                               write_bag=not args.no_bag)
    except (BagError, FileNotFoundError, ValueError) as exc:
        print(f"scim discover: {exc}", file=sys.stderr)
        return 1
    novel = {k: v for k, v in result.classes.items() if v["kind"] == "novel"}
    print(json.dumps({"frames": len(records), "samples": len(result.samples), "novel": len(novel),
                      "classes": {str(k): v["name"] for k, v in sorted(result.classes.items())},
                      "objective": result.params.get("objective"), "weights": result.weights,
                      "seconds": round(time.perf_counter() - t_start, 1), **rep}, sort_keys=True))
    return 0
