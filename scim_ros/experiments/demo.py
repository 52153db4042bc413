"""The main job on the embedded default, end to end through the ROS node graph.

Steps (progress printed at each): base model (the one shipped in the package, or ``model`` /
``$SCIM_MODEL``) → synthetic scene with a novel object (two trajectories) → rosbag2 of the training
trajectory → the launcher on ``graph_demo.yaml`` (lossless player, segmentation, mapper/discovery,
recorder) → finalize → recorded ``/scim/pseudolabels`` → adapted model (``adaptation.training``) →
evaluation of base vs adapted on both trajectories → table + pictures in the output folder.
"""

from __future__ import annotations

import json
import os
import shutil
import time
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from scim_ros.adaptation import training
from scim_ros.data import bag as bagmod
from scim_ros.data import classes
from scim_ros.data import conversions as cv
from scim_ros.data.atomic import atomic_write_text
from scim_ros.discovery.pipeline import DiscoveryConfig
from scim_ros.errors import DemoError
from scim_ros.evaluation.metrics import result_to_json
from scim_ros.experiments import reporting as experiment
from scim_ros.mapping.config import DEFAULTS as MAP_DEFAULTS
from scim_ros.perception import segmentation
from scim_ros.ros import launcher
from scim_ros.synth.cache import cached_scene

GRAPH_CONFIG = "graph_demo.yaml"


@dataclass
class DemoConfig:
    """The demo's settings (defaults: the demo a user runs)."""

    seed: int = 0                 # scene seed (evaluation seeds are 0..99)
    novel: str = "television"     # novel object: television, books or towel (or its NYU40 id)
    frames: int = 150             # frames per trajectory
    width: int = 320
    height: int = 240
    n_calls: int = DiscoveryConfig.n_calls      # the graph's discovery setting (paper: 200)
    voxel_size: float = MAP_DEFAULTS.voxel_size  # the graph's map setting (paper: 0.03)
    epochs: int = 4               # fine-tuning epochs (4 keeps the demo short on 2 cores; the trainer's is 8)
    eval_every: int = 2           # evaluate every k-th frame of each trajectory
    model: str | None = None      # base checkpoint (None: $SCIM_MODEL, else the shipped base model)
    device: str = "cpu"

    @property
    def novel_id(self) -> int:
        return classes.nyu40_id(self.novel) if not self.novel.isdigit() else int(self.novel)


@dataclass
class DemoResult:
    """What the demo wrote: the results table (markdown), the report, the pictures."""

    table: str
    report: Path
    pictures: list[Path] = field(default_factory=list)
    seconds: float = 0.0


class Steps:
    """Numbered progress lines with elapsed time, so a user sees where a long run is."""

    def __init__(self, total: int) -> None:
        self.total, self.k, self.t0 = total, 0, time.time()

    def __call__(self, text: str) -> None:
        self.k += 1
        print(f"[demo {self.k}/{self.total} +{time.time() - self.t0:5.0f}s] {text}", flush=True)

    def info(self, text: str) -> None:
        print(f"            {text}", flush=True)


def run_graph(bag: Path, out_bag: Path, model: Path, run_dir: Path, config: DemoConfig) -> int:
    """Launch the demo graph on ``bag`` and wait until the recorder has the pseudo-labels."""
    overrides = [
        f"player.bag={bag}",
        f"recorder.bag={out_bag}",
        f"segmentation.model_path={model}",
        f"discovery.model_path={model}",
        f"discovery.out_dir={run_dir / 'discovery'}",
        f"discovery.n_calls={config.n_calls}",
        f"discovery.seed={config.seed}",
        f"mapping.voxel_size={config.voxel_size}",
    ]
    argv = [str(launcher.find_file(GRAPH_CONFIG, Path.cwd()))]
    for o in overrides:
        argv += ["-p", o]
    return launcher.main(argv)


def pseudolabel_pairs(pl_bag: Path, in_bag: Path) -> Iterator[tuple[np.ndarray, np.ndarray]]:
    """(ground truth, pseudo-label) per stamp: GT from the input bag's /scim/gt/labels."""
    gt = {s: cv.image_to_numpy(m) for _, _, s, m in bagmod.read_messages(in_bag, ["/scim/gt/labels"])}
    for _, _, stamp, msg in bagmod.read_messages(pl_bag, ["/scim/pseudolabels"]):
        ns = cv.stamp_to_ns(msg.header.stamp)
        if ns in gt:
            yield gt[ns], cv.image_to_numpy(msg)
        elif stamp in gt:
            yield gt[stamp], cv.image_to_numpy(msg)


def run_demo(out: Path, config: DemoConfig) -> DemoResult:
    """The whole demo into ``out`` (replaced); raises :class:`DemoError` when it cannot finish."""
    os.environ.setdefault("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")
    novel_id = config.novel_id
    size = f"{config.width}x{config.height}"
    out = Path(out)
    if out.exists():
        shutil.rmtree(out)
    out.mkdir(parents=True)
    step = Steps(7)
    t_start = time.time()

    step("base model")
    model = Path(config.model) if config.model else segmentation.default_checkpoint_path()
    try:
        base = segmentation.load_checkpoint(model, device=config.device)   # fails early on a missing / damaged file
    except segmentation.CheckpointError as e:
        raise DemoError(str(e)) from e
    step.info(f"checkpoint {model}")

    step(f"synthetic scene seed {config.seed} with a {classes.class_name(novel_id)} ({config.frames} frames, {size})")
    trajs = cached_scene(config.seed, novel=(novel_id,), n_frames=config.frames, width=config.width,
                               height=config.height)
    step.info(f"training trajectory {trajs[0]}\n            new trajectory      {trajs[1]}")

    step("rosbag2 of the training trajectory")
    in_bag = out / "input_bag"
    rep = bagmod.convert_scene(trajs[0], in_bag)
    step.info(f"{rep.frames} frames -> {rep.path} ({rep.seconds:.1f} s)")

    step("ROS graph: lossless player -> segmentation -> mapping -> finalize -> discovery -> recorder")
    pl_bag = out / "pseudolabels_bag"
    rc = run_graph(in_bag, pl_bag, model, out, config)
    if rc != 0:
        raise DemoError(f"the node graph failed (exit {rc}); logs above", rc)

    step("fine-tuning on the recorded pseudo-labels")
    ds = training.load_pseudolabel_bag(pl_bag)
    step.info(f"{len(ds.frames)} labelled frames, classes {json.dumps({k: v.get('name') for k, v in ds.classes.items() if int(k) > classes.NUM_CLASSES})}")
    cfg = training.TrainConfig(device=config.device, seed=config.seed, epochs=config.epochs)
    adapted_ckpt = out / "adapted.pt"
    tr = training.train(ds, base=model, out=adapted_ckpt, config=cfg, progress=True)
    step.info(f"adapted checkpoint {tr.checkpoint} (best epoch {tr.best_epoch}, {tr.seconds:.0f} s)")

    step("evaluation: base vs adapted on the training and the new trajectory")
    adapted = segmentation.load_checkpoint(adapted_ckpt, device=config.device)
    results: dict[str, dict[str, Any]] = {}
    for name, seg in (("base model", base), ("adapted (SCIM)", adapted)):
        results[name] = {}
        for traj_name, traj in (("training", trajs[0]), ("new", trajs[1])):
            results[name][traj_name] = experiment.evaluate_model(seg, traj, every=config.eval_every,
                                                                 novel_ids=(novel_id,))
    pl_res = experiment.evaluate_predictions(pseudolabel_pairs(pl_bag, in_bag), supervised=True, novel_ids=(novel_id,))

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
    atomic_write_text(report, f"# scim demo (seed {config.seed}, novel {classes.class_name(novel_id)})\n\n{table}\n\n"
                      f"Values in percent; out IoU = IoU of the {classes.class_name(novel_id)} after the paper's "
                      f"matching.\n\n" + "".join(f"![{p.stem}]({p.name})\n" for p in pics)
                      + (f"![optimisation](discovery/{trace_png.name})\n" if trace_png.exists() else ""))
    atomic_write_text(out / "results.json", json.dumps(
        {"results": {m: {t: result_to_json(v) for t, v in r.items()} for m, r in results.items()},
         "pseudolabels": result_to_json(pl_res), "seconds": time.time() - t_start}, indent=1))
    if trace_png.exists():
        pics.append(trace_png)
    return DemoResult(table=table, report=report, pictures=pics, seconds=time.time() - t_start)
