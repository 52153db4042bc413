"""``scim demo``: the main job on the embedded default, end to end through the ROS node graph.

Steps (progress printed at each): base model (the one shipped in the package, or ``--model`` /
``$SCIM_MODEL``) → synthetic scene with a
novel object (two trajectories) → rosbag2 of the training trajectory → ``scim launch`` of
``graph_demo.yaml`` (lossless player, segmentation, mapper/discovery, recorder) → finalize →
recorded ``/scim/pseudolabels`` → adapted model (``adaptation.training``) → evaluation of base vs
adapted on both trajectories → table + pictures in the output folder (``scim_ros.experiments.demo``).
"""

from __future__ import annotations

import argparse
import sys

from scim_ros.experiments.demo import DemoConfig, DemoError, run_demo

DEFAULT_OUT = "runs/demo"


def build_parser() -> argparse.ArgumentParser:
    d = DemoConfig()
    ap = argparse.ArgumentParser(prog="scim demo", description=__doc__.split("\n\n")[0])
    ap.add_argument("-o", "--out", default=DEFAULT_OUT,
                    help=f"output folder (replaced; default: {DEFAULT_OUT} in the current folder)")
    ap.add_argument("--seed", type=int, default=d.seed, help="scene seed (evaluation seeds are 0..99)")
    ap.add_argument("--novel", default=d.novel, help="novel object: television, books or towel")
    ap.add_argument("--frames", type=int, default=d.frames, help="frames per trajectory")
    ap.add_argument("--size", default=f"{d.width}x{d.height}", help="frame size WxH")
    ap.add_argument("--n-calls", type=int, default=d.n_calls, help="clustering optimisation calls (paper: 200)")
    ap.add_argument("--voxel-size", type=float, default=d.voxel_size, help="map voxel size in metres (paper: 0.03)")
    ap.add_argument("--epochs", type=int, default=d.epochs,
                    help=f"fine-tuning epochs ({d.epochs} keeps the demo short on 2 cores; the trainer's own default "
                         "is 8)")
    ap.add_argument("--eval-every", type=int, default=d.eval_every, help="evaluate every k-th frame of each trajectory")
    ap.add_argument("--model", default=d.model, help="base checkpoint (default: $SCIM_MODEL, else the base model "
                                                    "shipped in the package)")
    ap.add_argument("--device", default=d.device)
    return ap


def main(argv: list[str]) -> int:
    args = build_parser().parse_args(argv)
    width, height = (int(v) for v in args.size.lower().split("x"))
    config = DemoConfig(seed=args.seed, novel=args.novel, frames=args.frames, width=width, height=height,
                        n_calls=args.n_calls, voxel_size=args.voxel_size, epochs=args.epochs,
                        eval_every=args.eval_every, model=args.model, device=args.device)
    try:
        res = run_demo(args.out, config)
    except DemoError as e:
        print(f"scim demo: {e}", file=sys.stderr)
        return e.exit_code
    print(res.table)
    print(f"\npictures: {', '.join(str(p) for p in res.pictures)}")
    print(f"report:   {res.report}\ntotal {res.seconds:.0f} s")
    return 0
