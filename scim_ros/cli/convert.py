"""``scim convert SCENE -o bags/NAME``: a ScanNet scene folder or ``.sens`` file to a rosbag2.

Frames that cannot be converted (zero or NaN intrinsics, a bad pose, colour without a depth image, ...) are
skipped and listed by reason; the bag appears only once it is complete."""

from __future__ import annotations

import argparse
import sys


def main(argv: list[str]) -> int:
    ap = argparse.ArgumentParser(prog="scim convert", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("scene", help="ScanNet export folder or .sens file")
    ap.add_argument("-o", "--out", required=True, help="bag folder to create (e.g. bags/scene0707_00)")
    ap.add_argument("--storage", choices=("mcap", "sqlite3"), default="mcap")
    ap.add_argument("--frame-id", default="camera_color_optical_frame", help="frame_id of the camera messages")
    ap.add_argument("--body-frame", default="camera_link",
                    help="camera body frame of /tf (map -> it) and /tf_static (it -> --frame-id, REP 103); "
                         "'' = /tf map -> --frame-id and no /tf_static")
    ap.add_argument("--max-frames", type=int, default=0, help="convert only the first N valid frames (0 = all)")
    ap.add_argument("--label-map", default=None, metavar="TSV",
                    help="ScanNet label tsv (scannetv2-labels.combined.tsv) for label-filt/; default: in the scene "
                         "folder, then its parent (ScanNet keeps it at the dataset root: pass it)")
    ap.add_argument("--force", action="store_true",
                    help="replace an existing bag (the old one is removed only once the new one is complete)")
    args = ap.parse_args(argv)
    if args.max_frames < 0:
        print(f"scim convert: --max-frames must be >= 0 (0 = all frames), got {args.max_frames}", file=sys.stderr)
        return 1

    from scim_ros.cli.output import write_failure
    from scim_ros.data.bag import BagError, convert_scene

    try:
        rep = convert_scene(args.scene, args.out, storage=args.storage, frame_id=args.frame_id,
                            body_frame=args.body_frame, force=args.force, max_frames=args.max_frames or None,
                            label_map=args.label_map)
    except (BagError, FileNotFoundError, ValueError) as exc:
        print(f"scim convert: {exc}", file=sys.stderr)
        return 1
    except OSError as exc:
        print(f"scim convert: {write_failure(args.out, exc)}", file=sys.stderr)
        return 1
    rate = rep.frames / rep.seconds if rep.seconds > 0 else float("inf")
    print(f"{rep.path}: {rep.frames} frames ({rate:.1f} frames/s), storage {rep.storage}, "
          f"labels {'yes' if rep.has_labels else 'no'}")
    for topic, n in rep.topics.items():
        print(f"  {topic}: {n}")
    if rep.skipped:
        print(f"skipped {rep.skipped_total} frames:")
        for reason, n in rep.skipped.items():
            print(f"  {n} x {reason}")
    return 0
