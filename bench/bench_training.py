"""Tune the fine-tuning defaults for the small CPU model (``python bench/bench_training.py``).

Pseudo-labels are the ground truth of a synthetic training trajectory with the novel class
relabelled 41 (a perfect discovery), so the figures isolate the trainer. For each setting it
prints the held-out pseudo-label mIoU, out IoU / mIoU of the adapted model on the *new*
trajectory and the wall time; the paper's setting (lr 1e-5) is the baseline row of the same run.

    python bench/bench_training.py --model test --frames 40 --size 160x120 --threads 2
"""

from __future__ import annotations

import argparse
import json
import tempfile
import time
from pathlib import Path

import numpy as np


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--model", default="test", help="pretrain config name of the base model (test|default)")
    ap.add_argument("--seed", type=int, default=0, help="synthetic scene seed")
    ap.add_argument("--frames", type=int, default=40)
    ap.add_argument("--size", default="160x120")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--settings", default="paper,lr1e-4,lr3e-4,lr1e-3",
                    help="comma list of: paper, lr<LR>, e<EPOCHS>, ls<LOSS_STRIDE> parts like lr1e-4_e4_ls1")
    ap.add_argument("--epochs", type=int, default=4)
    ap.add_argument("--crop", type=int, default=96)
    ap.add_argument("--batch-size", type=int, default=8)
    ap.add_argument("--json", type=Path, default=None)
    args = ap.parse_args()

    import torch

    from scim_ros.adaptation.pretrain import cached_base_model
    from scim_ros.adaptation.training import PseudoLabelDataset, TrainConfig, parse_classes, train
    from scim_ros.data.classes import FIRST_NOVEL_ID
    from scim_ros.data.scene import Scene
    from scim_ros.evaluation.metrics import Evaluator
    from scim_ros.perception.segmentation import load_checkpoint
    from scim_ros.synth.cache import cached_scene

    torch.set_num_threads(args.threads)
    w, h = (int(x) for x in args.size.split("x"))
    train_traj, new_traj = cached_scene(args.seed, n_frames=args.frames, width=w, height=h)
    novel = json.loads((train_traj / "scene_meta.json").read_text())["novel_present"]
    base = cached_base_model(args.model)

    def pseudo(f) -> np.ndarray:
        pl = f.labels.copy()
        for k, c in enumerate(novel):
            pl[f.labels == c] = FIRST_NOVEL_ID + k
        return pl

    frames = [(f.color, pseudo(f)) for f in Scene.open(train_traj).frames()]
    classes = parse_classes({str(FIRST_NOVEL_ID + k): {"name": f"c{k + 1}"} for k in range(len(novel))})
    new_frames = list(Scene.open(new_traj).frames())

    def evaluate(ckpt: Path) -> dict:
        s = load_checkpoint(ckpt)
        pred = s.predict(np.stack([f.color for f in new_frames]), batch_size=4, return_logits=False).labels
        ev = Evaluator()
        for f, p in zip(new_frames, pred):
            ev.update(f.labels, p)
        return ev.result(novel_class_ids=novel)

    t0 = time.perf_counter()
    b = evaluate(base)
    rows = [{"setting": "base model", "out_iou": b["out_iou"], "miou": b["miou"], "seconds": 0.0,
             "heldout_miou": float("nan"), "eval_s": time.perf_counter() - t0}]
    for name in args.settings.split(","):
        cfg = dict(epochs=args.epochs, lr=1e-4, batch_size=args.batch_size, crop=args.crop)
        if name == "paper":
            cfg.update(lr=1e-5, loss_stride=1)
        for part in name.split("_"):
            if part.startswith("lr"):
                cfg["lr"] = float(part[2:])
            elif part.startswith("e") and part[1:].isdigit():
                cfg["epochs"] = int(part[1:])
            elif part.startswith("ls") and part[2:].isdigit():
                cfg["loss_stride"] = int(part[2:])
        with tempfile.TemporaryDirectory() as tmp:
            t0 = time.perf_counter()
            res = train(PseudoLabelDataset(frames, classes), base, Path(tmp) / "a.pt",
                        TrainConfig(**cfg, threads=args.threads, seed=0), progress=False, log=None)
            secs = time.perf_counter() - t0
            r = evaluate(res.checkpoint)
        rows.append({"setting": f"{name} ({cfg})", "out_iou": r["out_iou"], "miou": r["miou"], "seconds": secs,
                     "heldout_miou": res.best_score})
        print(json.dumps(rows[-1], default=float), flush=True)
    print(f"\nscene synth_{args.seed} {args.frames} frames {args.size}, base model {args.model!r}, "
          f"{args.threads} threads (timings distorted by shared CPUs)")
    print(f"{'setting':<60} {'out IoU':>8} {'mIoU':>6} {'held-out':>9} {'train s':>8}")
    for r in rows:
        out = "-" if r["out_iou"] is None else f"{100 * r['out_iou']:.1f}"
        print(f"{r['setting']:<60} {out:>8} {100 * r['miou']:6.1f} {100 * r['heldout_miou']:9.1f} {r['seconds']:8.0f}")
    if args.json:
        args.json.write_text(json.dumps(rows, indent=1, default=float))


if __name__ == "__main__":
    main()
