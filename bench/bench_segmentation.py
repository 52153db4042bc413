"""Segmentation inference speed: ms per frame, batch 1 and batched, with baselines in the same run.

Models (random weights; speed does not depend on them):
- the default light model (ResNet-18 DeepLabv3+, OS 16, ASPP/decoder 128) at 320x240;
- torchvision-layout DeepLabv3-ResNet101 (OS 8) at 640x480 (the released SCIM architecture).
Baselines in the same run: contiguous (NCHW) vs channels_last, threads 1 vs N, and for the light
model the torchvision-style OS 8 / 256-channel variant it replaces. Also times the SML uncertainty.

    python bench/bench_segmentation.py [--threads 2] [--repeats 5] [--skip-r101]
"""

from __future__ import annotations

import argparse
import time

import torch

from scim_ros.perception import segmentation as seg
from scim_ros.perception import uncertainty as unc


def time_model(model: torch.nn.Module, x: torch.Tensor, repeats: int, channels_last: bool) -> float:
    """Median seconds per call (after one warm-up)."""
    m = model.to(memory_format=torch.channels_last if channels_last else torch.contiguous_format)
    xx = x.contiguous(memory_format=torch.channels_last) if channels_last else x.contiguous()
    times = []
    with torch.inference_mode():
        m(xx)
        for _ in range(repeats):
            t = time.perf_counter()
            m(xx)
            times.append(time.perf_counter() - t)
    return sorted(times)[len(times) // 2]


def row(name: str, threads: int, res: tuple[int, int], batch: int, cl: bool, sec: float, base: float | None) -> None:
    ms = 1000 * sec / batch
    ratio = f"  x{base / sec:.2f} vs baseline (per frame)" if base else ""
    print(f"{name:<34} thr={threads} {res[0]}x{res[1]} batch={batch} {'channels_last' if cl else 'NCHW         '}"
          f" {ms:8.1f} ms/frame  {1000 / ms:6.2f} fps{ratio}", flush=True)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--batch", type=int, default=4)
    ap.add_argument("--skip-r101", action="store_true")
    args = ap.parse_args()
    torch.manual_seed(0)
    n = args.threads
    print(f"torch {torch.__version__}, intra-op threads {n} (machine shared: absolute times are distorted, "
          "compare ratios)")

    light = seg.build_default_model(40).eval()
    tv_like = seg.build_model("deeplabv3plus", "resnet18", 40, output_stride=8).eval()
    x1 = torch.rand(1, 3, 240, 320)
    xb = torch.rand(args.batch, 3, 240, 320)
    torch.set_num_threads(n)
    base = time_model(tv_like, x1, args.repeats, False)
    row("r18 v3+ OS8 256ch (baseline)", n, (320, 240), 1, False, base, None)
    for cl in (False, True):
        row("default r18 v3+ OS16 128ch", n, (320, 240), 1, cl, time_model(light, x1, args.repeats, cl), base)
    row("default r18 v3+ OS16 128ch", n, (320, 240), args.batch, False,
        time_model(light, xb, args.repeats, False), base * args.batch)
    torch.set_num_threads(1)
    row("default r18 v3+ OS16 128ch", 1, (320, 240), 1, False, time_model(light, x1, args.repeats, False), base)
    torch.set_num_threads(n)

    logits = torch.randn(1, 40, 240, 320)
    t = time.perf_counter()
    for _ in range(args.repeats):
        unc.sml_uncertainty(logits)
    print(f"{'SML uncertainty (40 classes)':<34} thr={n} 320x240 batch=1 "
          f"{1000 * (time.perf_counter() - t) / args.repeats:8.1f} ms/frame")

    # end-to-end Segmenter.predict (preprocess + net + labels + SML + entropy) at batch 1 and batched
    s = seg.Segmenter(light, seg.model_meta(light))
    rgb = (torch.rand(args.batch * 2, 240, 320, 3) * 255).to(torch.uint8).numpy()
    for bs in (1, args.batch):
        s.predict(rgb[:bs], batch_size=bs)
        t = time.perf_counter()
        s.predict(rgb, batch_size=bs)
        dt = (time.perf_counter() - t) / len(rgb)
        print(f"{'Segmenter.predict default':<34} thr={n} 320x240 batch={bs} {1000 * dt:8.1f} ms/frame "
              f"{1 / dt:6.2f} fps")

    if not args.skip_r101:
        r101 = seg.build_model("deeplabv3", "resnet101", 40).eval()
        x = torch.rand(1, 3, 480, 640)
        reps = max(1, args.repeats // 2)
        b = time_model(r101, x, reps, False)
        row("deeplabv3 r101 OS8 (torchvision)", n, (640, 480), 1, False, b, None)
        row("deeplabv3 r101 OS8 (torchvision)", n, (640, 480), 1, True, time_model(r101, x, reps, True), b)
        xb2 = torch.rand(2, 3, 480, 640)
        row("deeplabv3 r101 OS8 (torchvision)", n, (640, 480), 2, False, time_model(r101, xb2, reps, False), b * 2)


if __name__ == "__main__":
    main()
