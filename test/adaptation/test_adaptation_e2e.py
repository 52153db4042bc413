"""End to end: fine-tuning on (ground-truth-derived) pseudo-labels teaches the base model a novel class.

The base model ("test" pretraining config) never saw televisions; pseudo-labels of the training
trajectory are the ground truth with the television relabelled as novel id 41 (a perfect
discovery). After fine-tuning, the adapted model predicts id 41 on the television of the *new*
trajectory, where the base model cannot (locked matching: its supervised outputs may not match
the outlier class).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from scim_ros.adaptation.training import PseudoLabelDataset, TrainConfig, parse_classes, train
from scim_ros.data.classes import FIRST_NOVEL_ID
from scim_ros.data.scene import Scene
from scim_ros.evaluation.metrics import Evaluator
from scim_ros.perception.segmentation import load_checkpoint

TV = 25


def _evaluate(ckpt: Path, scene: Path) -> dict:
    s = load_checkpoint(ckpt)
    frames = list(Scene.open(scene).frames())
    pred = s.predict(np.stack([f.color for f in frames]), batch_size=4, return_logits=False).labels
    ev = Evaluator()
    for f, p in zip(frames, pred):
        ev.update(f.labels, p)
    return ev.result(novel_class_ids=(TV,))


@pytest.mark.slow
def test_adapted_model_predicts_the_novel_class(tmp_path: Path) -> None:
    from scim_ros.adaptation.pretrain import cached_base_model
    from scim_ros.synth.cache import cached_scene

    train_traj, new_traj = cached_scene(0, n_frames=20, width=160, height=120)
    base = cached_base_model("test")
    frames = []
    for f in Scene.open(train_traj).frames():
        pl = f.labels.copy()
        pl[pl == TV] = FIRST_NOVEL_ID
        frames.append((f.color, pl))
    assert any((pl == FIRST_NOVEL_ID).any() for _, pl in frames), "the scene shows no television"
    ds = PseudoLabelDataset(frames, parse_classes({"41": {"name": "c1", "kind": "novel"}}))
    cfg = TrainConfig(epochs=6, lr=3e-3, batch_size=4, crop=96, val_block=2, val_every=10, seed=0, threads=2)
    res = train(ds, base, tmp_path / "adapted.pt", cfg, progress=False, log=None)
    before = _evaluate(base, new_traj)
    after = _evaluate(res.checkpoint, new_traj)
    assert before["out_iou"] == 0.0                 # the base model has no output that may match the TV
    # Both models are trained on this CPU, so these figures move with its rounding (the "test" recipe trained
    # with oneDNN held to AVX and ATen's scalar kernels reached val mIoU 0.32 instead of 0.29), but far less
    # than the bounds leave: over three base models (pretraining seeds 0 and 1, and seed 0 with those kernels)
    # and fine-tuning seeds 0-3, out IoU 0.86-0.90 and mIoU 0.33-0.44 against the base models' 0.27-0.28.
    assert after["matching"].get(FIRST_NOVEL_ID) == TV
    assert after["out_iou"] > 0.2
    assert after["miou"] > before["miou"] - 0.1     # the known classes are not forgotten
    print(f"base: out IoU {before['out_iou']:.3f} mIoU {before['miou']:.3f}; adapted: out IoU {after['out_iou']:.3f} "
          f"mIoU {after['miou']:.3f} ({res.seconds:.0f} s training)")
