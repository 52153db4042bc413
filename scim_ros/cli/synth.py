"""``scim synth``: generate synthetic ScanNet-format scenes (two trajectories per seed) with ground truth.

Sizes are 8..4096 pixels a side, 1..100000 frames a trajectory, 1..100 trajectories; each trajectory folder
appears only when it is complete."""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path


def _size(text: str) -> tuple[int, int]:
    try:
        w, h = (int(x) for x in text.lower().split("x"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"size must look like 320x240, got {text!r}") from None
    return w, h


def main(argv: list[str]) -> int:
    ap = argparse.ArgumentParser(prog="scim synth", description=__doc__)
    ap.add_argument("-o", "--out", required=True, type=Path, help="folder that receives synth_<seed>_<kk>/")
    ap.add_argument("--seed", type=int, nargs="+", required=True, help="one or more room seeds")
    ap.add_argument("--novel", nargs="*", default=["television"],
                    help="novel classes to place: television books towel (names or ids; none for no novel object)")
    ap.add_argument("--frames", type=int, default=300, help="frames per trajectory")
    ap.add_argument("--size", type=_size, default=(320, 240), help="WxH of colour/depth/labels (8..4096 a side)")
    ap.add_argument("--trajectories", type=int, default=2, help="trajectories per room (_00 train, _01 new, ...)")
    ap.add_argument("--threads", type=int, default=None, help="ray-casting threads (default OMP_NUM_THREADS)")
    ap.add_argument("--overwrite", action="store_true", help="replace existing trajectory folders")
    args = ap.parse_args(argv)

    from scim_ros.cli.output import write_failure
    from scim_ros.data.atomic import check_writable
    from scim_ros.synth.generator import check_scene_size, generate_scene, parse_novel

    novel = [] if args.novel in ([], ["none"]) else args.novel
    try:  # every argument checked before the first scene is rendered
        check_scene_size(args.frames, args.size[0], args.size[1], args.trajectories)
        parse_novel(novel)
    except (ValueError, KeyError) as e:
        print(f"scim synth: {e.args[0] if isinstance(e, KeyError) else e}", file=sys.stderr)
        return 1
    for seed in args.seed:
        t0 = time.perf_counter()
        try:
            check_writable(args.out / f"synth_{seed}_00")
            folders = generate_scene(args.out, seed, novel=novel, n_frames=args.frames, width=args.size[0],
                                     height=args.size[1], trajectories=args.trajectories, threads=args.threads,
                                     overwrite=args.overwrite)
        except (ValueError, KeyError, FileExistsError, RuntimeError) as e:
            print(f"scim synth: {e.args[0] if isinstance(e, KeyError) else e}", file=sys.stderr)
            return 1
        except OSError as e:
            print(f"scim synth: {write_failure(args.out, e)}", file=sys.stderr)
            return 1
        dt = time.perf_counter() - t0
        n = args.frames * args.trajectories
        print(f"seed {seed}: {n} frames in {dt:.1f} s ({n / dt:.1f} frames/s) -> " + ", ".join(str(f) for f in folders))
    return 0
