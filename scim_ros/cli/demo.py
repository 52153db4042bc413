"""``scim demo``: the main job on the embedded default, end to end through the ROS node graph.

Steps (progress printed at each): base model (the one shipped in the package, or ``--model`` /
``$SCIM_MODEL``) → synthetic scene with a
novel object (two trajectories) → rosbag2 of the training trajectory → ``scim launch`` of
``config/graph_demo.yaml`` (lossless player, segmentation, mapper/discovery, recorder) → finalize →
recorded ``/scim/pseudolabels`` → adapted model (``core.training``) → evaluation of base vs
adapted on both trajectories → table + pictures in the output folder.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import sys
import time
from pathlib import Path
from typing import Any

REPO = Path(__file__).resolve().parents[2]


class Steps:
    """Numbered progress lines with elapsed time, so a user sees where a long run is."""

    def __init__(self, total: int) -> None:
        self.total, self.k, self.t0 = total, 0, time.time()

    def __call__(self, text: str) -> None:
        self.k += 1
        print(f"[demo {self.k}/{self.total} +{time.time() - self.t0:5.0f}s] {text}", flush=True)

    def info(self, text: str) -> None:
        print(f"            {text}", flush=True)


def run_graph(bag: Path, out_bag: Path, model: Path, run_dir: Path, args: argparse.Namespace) -> int:
    """Launch the demo graph on ``bag`` and wait until the recorder has the pseudo-labels."""
    from scim_ros.ros import launcher

    overrides = [
        f"player.bag={bag}",
        f"recorder.bag={out_bag}",
        f"segmentation.model_path={model}",
        f"discovery.model_path={model}",
        f"discovery.out_dir={run_dir / 'discovery'}",
        f"discovery.n_calls={args.n_calls}",
        f"discovery.seed={args.seed}",
        f"mapping.voxel_size={args.voxel_size}",
    ]
    argv = [str(REPO / "config" / "graph_demo.yaml")]
    for o in overrides:
        argv += ["-p", o]
    return launcher.main(argv)


def main(argv: list[str]) -> int:
    ap = argparse.ArgumentParser(prog="scim demo", description=__doc__.split("\n\n")[0])
    ap.add_argument("-o", "--out", default=str(REPO / "runs" / "demo"), help="output folder (replaced)")
    ap.add_argument("--seed", type=int, default=0, help="scene seed (evaluation seeds are 0..99)")
    ap.add_argument("--novel", default="television", help="novel object: television, books or towel")
    ap.add_argument("--frames", type=int, default=150, help="frames per trajectory")
    ap.add_argument("--size", default="320x240", help="frame size WxH")
    ap.add_argument("--n-calls", type=int, default=200, help="clustering optimisation calls (paper: 200)")
    ap.add_argument("--voxel-size", type=float, default=0.03, help="map voxel size in metres (paper: 0.03)")
    ap.add_argument("--epochs", type=int, default=4, help="fine-tuning epochs (4 keeps the demo short on 2 cores; "
                                                        "the trainer's own default is 8)")
    ap.add_argument("--eval-every", type=int, default=2, help="evaluate every k-th frame of each trajectory")
    ap.add_argument("--model", default=None, help="base checkpoint (default: $SCIM_MODEL, else the base model "
                                                 "shipped in the package)")
    ap.add_argument("--device", default="cpu")
    args = ap.parse_args(argv)

    from scim_ros.adaptation import training
    from scim_ros.data import bag as bagmod
    from scim_ros.data import classes
    from scim_ros.experiments import reporting as experiment
    from scim_ros.perception import segmentation
    from scim_ros.synth.cache import cached_scene

    os.environ.setdefault("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")
    width, height = (int(v) for v in args.size.lower().split("x"))
    novel_id = classes.nyu40_id(args.novel) if not args.novel.isdigit() else int(args.novel)
    out = Path(args.out)
    if out.exists():
        shutil.rmtree(out)
    out.mkdir(parents=True)
    step = Steps(7)
    t_start = time.time()

    step("base model")
    model = Path(args.model) if args.model else segmentation.default_checkpoint_path()
    try:
        base = segmentation.load_checkpoint(model, device=args.device)   # fails early on a missing / damaged file
    except segmentation.CheckpointError as e:
        print(f"scim demo: {e}", file=sys.stderr)
        return 1
    step.info(f"checkpoint {model}")

    step(f"synthetic scene seed {args.seed} with a {classes.class_name(novel_id)} ({args.frames} frames, {args.size})")
    trajs = cached_scene(args.seed, novel=(novel_id,), n_frames=args.frames, width=width, height=height)
    step.info(f"training trajectory {trajs[0]}\n            new trajectory      {trajs[1]}")

    step("rosbag2 of the training trajectory")
    in_bag = out / "input_bag"
    rep = bagmod.convert_scene(trajs[0], in_bag)
    step.info(f"{rep.frames} frames -> {rep.path} ({rep.seconds:.1f} s)")

    step("ROS graph: lossless player -> segmentation -> mapping -> finalize -> discovery -> recorder")
    pl_bag = out / "pseudolabels_bag"
    rc = run_graph(in_bag, pl_bag, model, out, args)
    if rc != 0:
        print(f"scim demo: the node graph failed (exit {rc}); logs above", file=sys.stderr)
        return rc

    step("fine-tuning on the recorded pseudo-labels")
    ds = training.load_pseudolabel_bag(pl_bag)
    step.info(f"{len(ds.frames)} labelled frames, classes {json.dumps({k: v.get('name') for k, v in ds.classes.items() if int(k) > classes.NUM_CLASSES})}")
    cfg = training.TrainConfig(device=args.device, seed=args.seed, epochs=args.epochs)
    adapted_ckpt = out / "adapted.pt"
    tr = training.train(ds, base=model, out=adapted_ckpt, config=cfg, progress=True)
    step.info(f"adapted checkpoint {tr.checkpoint} (best epoch {tr.best_epoch}, {tr.seconds:.0f} s)")

    step("evaluation: base vs adapted on the training and the new trajectory")
    adapted = segmentation.load_checkpoint(adapted_ckpt, device=args.device)
    results: dict[str, dict[str, Any]] = {}
    for name, seg in (("base model", base), ("adapted (SCIM)", adapted)):
        results[name] = {}
        for traj_name, traj in (("training", trajs[0]), ("new", trajs[1])):
            results[name][traj_name] = experiment.evaluate_model(seg, traj, every=args.eval_every,
                                                                 novel_ids=(novel_id,))
    pl_res = experiment.evaluate_predictions(
        _pseudolabel_pairs(pl_bag, in_bag), supervised=True, novel_ids=(novel_id,))

    step("results")
    lines = ["| method | out IoU (train) | mIoU (train) | out IoU (new) | mIoU (new) |", "|---|---|---|---|---|"]
    for name, r in results.items():
        lines.append(f"| {name} | {experiment.pct(r['training']['out_iou'])} | {experiment.pct(r['training']['miou'])}"
                     f" | {experiment.pct(r['new']['out_iou'])} | {experiment.pct(r['new']['miou'])} |")
    lines.append(f"| pseudo-labels | {experiment.pct(pl_res['out_iou'])} | {experiment.pct(pl_res['miou'])} | - | - |")
    table = "\n".join(lines)
    pics = [experiment.comparison_picture(out / f"comparison_{t}.png", traj, {"base": base, "adapted": adapted})
            for t, traj in (("training", trajs[0]), ("new", trajs[1]))]
    trace_png = out / "discovery" / "trace.png"
    report = out / "results.md"
    report.write_text(f"# scim demo (seed {args.seed}, novel {classes.class_name(novel_id)})\n\n{table}\n\n"
                      f"Values in percent; out IoU = IoU of the {classes.class_name(novel_id)} after the paper's "
                      f"matching.\n\n" + "".join(f"![{p.stem}]({p.name})\n" for p in pics)
                      + (f"![optimisation](discovery/{trace_png.name})\n" if trace_png.exists() else ""))
    (out / "results.json").write_text(json.dumps(
        {"results": {m: {t: _jsonable(v) for t, v in r.items()} for m, r in results.items()},
         "pseudolabels": _jsonable(pl_res), "seconds": time.time() - t_start}, indent=1))
    print(table)
    print(f"\npictures: {', '.join(str(p) for p in pics)}" + (f", {trace_png}" if trace_png.exists() else ""))
    print(f"report:   {report}\ntotal {time.time() - t_start:.0f} s")
    return 0


def _pseudolabel_pairs(pl_bag: Path, in_bag: Path):
    """(ground truth, pseudo-label) per stamp: GT from the input bag's /scim/gt/labels."""
    from scim_ros.data import bag as bagmod
    from scim_ros.data import conversions as cv

    gt = {s: cv.image_to_numpy(m) for _, _, s, m in bagmod.read_messages(in_bag, ["/scim/gt/labels"])}
    for _, _, stamp, msg in bagmod.read_messages(pl_bag, ["/scim/pseudolabels"]):
        ns = cv.stamp_to_ns(msg.header.stamp)
        if ns in gt:
            yield gt[ns], cv.image_to_numpy(msg)
        elif stamp in gt:
            yield gt[stamp], cv.image_to_numpy(msg)


def _jsonable(res: dict[str, Any]) -> dict[str, Any]:
    from scim_ros.evaluation.metrics import result_to_json

    return result_to_json(res)
