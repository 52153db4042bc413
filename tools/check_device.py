#!/usr/bin/env python3
"""Device check: the same work on ``--device`` (default cuda) and on the CPU must agree.

Why a script: it runs, in one short call on a GPU machine, what only such a machine can check: segmentation
(labels, uncertainty, features), the semantic map (integration + both renderers), a few fine-tuning iterations
and a stopped and resumed tiny base-model training on the device, each against the CPU on the same synthetic
frames. ``--device cpu`` runs the same comparisons CPU against CPU (a self-check of the script, run by the
suite). Prints one JSON object; exits 0 when every check passes, 1 when one fails, 2 when the device is absent
(a clear message, nothing run), 3 when every check that could run passed but the map was skipped (no Open3D,
or one without CUDA).

    python tools/check_device.py [--device cuda] [--model F.pt] [--frames 8] [--cache DIR] [--prepare]

Without a model file a randomly initialised default model is used: agreement of the two devices does not need
a trained one. On a GPU machine without Open3D (its wheel is about 400 MB) the map part cannot run and the
synthetic scenes (rendered with Open3D) must come ready-made: prepare them where Open3D is installed, copy the
folder over, and run the check there:

    python tools/check_device.py --prepare --cache .devcache      # scenes + the base model (~17 MB; the same
                                                                  # --frames as the run; --model F: another one)
    PYTHONUNBUFFERED=1 python3 tools/check_device.py --device cuda --cache .devcache
"""

from __future__ import annotations

import argparse
import copy
import json
import os
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np
import torch

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))


def _model(path: str | None) -> tuple[Any, dict[str, Any]]:
    from scim_ros.perception import segmentation as seg

    if path and Path(path).is_file():
        return seg.load_model(path)
    torch.manual_seed(0)
    model = seg.build_default_model(40).eval()
    meta = seg.model_meta(model, input_norm={"scale": 1 / 255, "mean": [0.5] * 3, "std": [0.25] * 3})
    meta["uncertainty"] = {"method": "sml", "delta": -3.0}
    return model, meta


def check_segmentation(model: Any, meta: dict[str, Any], rgb: np.ndarray, device: str) -> dict[str, Any]:
    from scim_ros.perception import segmentation as seg

    ref = seg.Segmenter(copy.deepcopy(model), meta).predict(rgb, batch_size=4)
    t = time.perf_counter()
    dev = seg.Segmenter(copy.deepcopy(model).to(device), meta, device=device).predict(rgb, batch_size=4)
    ms = 1000 * (time.perf_counter() - t) / len(rgb)
    agree = float((ref.labels == dev.labels).mean())
    unc = float(np.nanmedian(np.abs(ref.uncertainty - dev.uncertainty)))
    feat = float(np.abs(ref.features - dev.features).max()) if ref.features is not None else 0.0
    return {"label_agreement": agree, "uncertainty_median_abs_diff": unc, "features_max_abs_diff": feat,
            "ms_per_frame": round(ms, 1), "ok": agree > 0.99 and unc < 0.05}


def check_mapping(frames: list[Any], labels: list[np.ndarray], device: str) -> dict[str, Any]:
    """Integration on each device, then both renderers: the mesh one (surface pulled to the CPU) and
    Open3D's own ray cast on the grid's device, the path only a GPU run exercises."""
    from scim_ros.mapping.rendering import RENDER_METHODS
    from scim_ros.mapping.semantic_map import SemanticMap

    out: dict[str, Any] = {}
    maps = {}
    for name, dev in (("cpu", "cpu"), ("device", device)):   # the map takes torch's device names too
        smap = SemanticMap(voxel_size=0.03, num_classes=40, device=dev, block_count=20000)
        t = time.perf_counter()
        for f, lab in zip(frames, labels):
            smap.integrate(f.depth, f.K, f.pose, labels=lab, uncertainty=np.zeros(lab.shape, np.float32))
        out[f"{name}_integrate_ms"] = round(1000 * (time.perf_counter() - t) / len(frames), 1)
        maps[name] = smap
    f = frames[len(frames) // 2]
    ok = True
    for method in RENDER_METHODS:
        a, b = (maps[n].render(f.K, f.pose, f.depth.shape[1], f.depth.shape[0], method=method)
                for n in ("cpu", "device"))
        both = a.valid & b.valid
        r: dict[str, Any] = {"hit_agreement": float((a.valid == b.valid).mean())}
        r["depth_median_abs_diff_m"] = float(np.median(np.abs(a.depth[both] - b.depth[both]))) if both.any() else None
        r["label_agreement"] = float((a.labels[both] == b.labels[both]).mean()) if both.any() else None
        r["ok"] = bool(both.any() and r["hit_agreement"] > 0.98 and r["depth_median_abs_diff_m"] < 0.01
                       and r["label_agreement"] > 0.98)
        out[method], ok = r, ok and r["ok"]
    out["ok"] = ok
    return out


def check_pretrain_resume(device: str) -> dict[str, Any]:
    """A tiny base-model training (weight average, bf16 autocast, pasted outliers) run whole and run
    stopped after iteration 2 then resumed, on the device: the resume must restore every state there."""
    from scim_ros.adaptation import pretrain
    from scim_ros.perception import segmentation as seg

    cfg = pretrain.get_config("smoke", ema=0.9, amp="bf16", outlier_paste=0.5)
    with tempfile.TemporaryDirectory() as tmp:
        t = time.perf_counter()
        whole = pretrain.train(cfg, Path(tmp) / "whole.pt", device=device, progress=False, log=None)
        pretrain.train_interrupted(cfg, Path(tmp) / "cut.pt", 2, device=device)
        cut = pretrain.train(cfg, Path(tmp) / "cut.pt", resume=True, device=device, progress=False, log=None)
        (ma, ta), (mb, tb) = seg.load_model(whole), seg.load_model(cut)
        a, b = ma.state_dict(), mb.state_dict()
        diff = max(float((a[k].float() - b[k].float()).abs().max()) for k in a)
        # the checkpoint keeps the best state, which may predate the cut: the losses of the iterations after
        # it (in the history) show whether the resumed run went on as the whole one did
        la, lb = ([h["loss"] for h in m["train"]["history"]] for m in (ta, tb))
        loss_diff = max(abs(x - y) for x, y in zip(la, lb)) if len(la) == len(lb) else float("inf")
        return {"seconds": round(time.perf_counter() - t, 1), "max_abs_weight_diff": diff,
                "losses_whole": la, "losses_resumed": lb, "max_abs_loss_diff": loss_diff,
                "ok": bool(np.isfinite(diff) and diff < 1e-3 and loss_diff < 1e-3)}


def check_training(model: Any, meta: dict[str, Any], rgb: np.ndarray, labels: list[np.ndarray],
                   device: str) -> dict[str, Any]:
    from scim_ros.adaptation import training

    data = [(r, lab) for r, lab in zip(rgb, labels)]
    out: dict[str, Any] = {}
    with tempfile.TemporaryDirectory() as tmp:
        losses = {}
        for name, dev in (("cpu", "cpu"), ("device", device)):
            cfg = training.TrainConfig(epochs=2, batch_size=4, crop=96, seed=0, device=dev, threads=2,
                                       val_block=2, val_every=4)
            t = time.perf_counter()
            res = training.train(data, base=(copy.deepcopy(model), meta), out=Path(tmp) / f"{name}.pt", config=cfg,
                                 progress=False, log=None)
            out[f"{name}_seconds"] = round(time.perf_counter() - t, 1)
            losses[name] = [h["train_loss"] for h in res.history]
    out["train_loss_cpu"], out["train_loss_device"] = losses["cpu"], losses["device"]
    out["ok"] = bool(all(np.isfinite(losses["device"])) and
                     abs(losses["device"][-1] - losses["cpu"][-1]) < 0.1 * max(1.0, abs(losses["cpu"][-1])))
    return out


def _open3d_missing(device: torch.device) -> str | None:
    """Why the map cannot be checked here, or None: without Open3D (or without its CUDA build) the map part
    is skipped, and the report says so."""
    try:
        import open3d.core as o3c
    except ImportError as e:
        return f"open3d cannot be imported here ({e})"
    if device.type == "cuda" and not o3c.cuda.is_available():
        return "this Open3D build has no CUDA"
    return None


def _scene(frames: int) -> Path:
    """The check's scene: evaluation scene 0 with its television, at least 8 frames (one cache entry)."""
    from scim_ros.synth.cache import cached_scene

    return cached_scene(0, novel=("television",), n_frames=max(8, frames), width=320, height=240)[0]


def prepare(cache: Path, model: Path | None, frames: int) -> dict[str, Any]:
    """Generate, into ``cache``, every synthetic scene the check reads (rendering them needs Open3D) and
    copy the model there, under the name a run without ``--model`` reads: the folder is all a machine
    without Open3D needs. Returns the folders to copy over and the model's path in it (None: none was there)."""
    import shutil

    from scim_ros.adaptation import pretrain

    _scene(frames)
    with tempfile.TemporaryDirectory() as tmp:  # the smoke training on the CPU reads (so caches) its scenes
        pretrain.train("smoke", Path(tmp) / "smoke.pt", progress=False, log=None)
    from scim_ros.perception import segmentation as seg

    dest = cache / "models" / seg.DEFAULT_MODEL_FILE
    if model is not None and model.is_file():
        dest.parent.mkdir(parents=True, exist_ok=True)
        if model.resolve() != dest.resolve():
            shutil.copy2(model, dest)
    return {"carry": [str(cache)], "model": str(dest) if dest.is_file() else None, "frames": max(8, frames)}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--device", default="cuda", help="torch device to check against the CPU (default cuda)")
    ap.add_argument("--model", default=None, help="checkpoint (default: <cache>/models/base_resnet18_v3plus.pt)")
    ap.add_argument("--frames", type=int, default=8, help="synthetic frames (320x240) of evaluation scene 0")
    ap.add_argument("--cache", default=None, help="the project cache to read scenes from (default $SCIM_CACHE or ~/.cache/scim_ros)")
    ap.add_argument("--prepare", action="store_true",
                    help="only generate the scenes into --cache and copy the model there (for a machine without Open3D)")
    args = ap.parse_args(argv)
    if args.cache:
        os.environ["SCIM_CACHE"] = str(Path(args.cache).resolve())
    from scim_ros.data.scene import Scene
    from scim_ros.perception import segmentation as seg
    from scim_ros.synth.cache import cache_root

    cache = cache_root()
    model_path = args.model or str(cache / "models" / seg.DEFAULT_MODEL_FILE)
    if args.prepare:
        src = Path(args.model) if args.model else seg.default_checkpoint_path()
        if args.model and not src.is_file():
            print(f"--model {args.model} does not exist; nothing prepared", file=sys.stderr)
            return 2
        print(json.dumps(prepare(cache, src, args.frames)))
        return 0
    dev = torch.device(args.device)
    if dev.type == "cuda" and not torch.cuda.is_available():
        print(f"--device {args.device}: torch {torch.__version__} sees no CUDA device here; nothing checked",
              file=sys.stderr)
        return 2
    try:
        traj = _scene(args.frames)
    except ImportError as e:   # not cached, and no Open3D to render it
        print(f"the check's scene ({max(8, args.frames)} frames) is not in {cache} and cannot be rendered here "
              f"({e}): run --prepare with the same --cache and --frames where Open3D is; nothing checked",
              file=sys.stderr)
        return 2
    frames = list(Scene.open(traj).frames())[: args.frames]
    rgb = np.stack([f.color for f in frames])
    gts = [np.where(f.labels > 40, 0, f.labels).astype(np.uint16) for f in frames]
    model, meta = _model(model_path)
    report: dict[str, Any] = {"device": str(dev), "torch": torch.__version__,
                              "model": model_path if Path(model_path).is_file() else "random default model"}
    if dev.type == "cuda":
        report["gpu"] = torch.cuda.get_device_name(dev)
        # full fp32 on both sides: TF32 convolutions (cuDNN's default) would differ by ~1e-3 and blur the check
        torch.backends.cudnn.allow_tf32 = torch.backends.cuda.matmul.allow_tf32 = False
        torch.backends.cudnn.deterministic, torch.backends.cudnn.benchmark = True, False
    checks = {"segmentation": lambda: check_segmentation(model, meta, rgb, args.device),
              "mapping": lambda: check_mapping(frames, gts, args.device),
              "training": lambda: check_training(model, meta, rgb, gts, args.device),
              "pretrain_resume": lambda: check_pretrain_resume(args.device)}
    no_map = _open3d_missing(dev)
    for name, run in checks.items():
        report[name] = {"skipped": no_map} if name == "mapping" and no_map else run()
    ran = [k for k in checks if "skipped" not in report[k]]
    report["ok"] = all(report[k]["ok"] for k in ran)
    report["skipped"] = [k for k in checks if k not in ran]
    print(json.dumps(report, indent=1))
    return 1 if not report["ok"] else 3 if report["skipped"] else 0


if __name__ == "__main__":
    sys.exit(main())
