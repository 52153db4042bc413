"""Benchmark of the synthetic scene generator (``scim_ros.synth.generator``).

Goal: one 300-frame 320x240 scene (both trajectories, 600 frames) in under a minute on 2 cores.
Runs the default configuration (trajectories in 2 processes, background writer, ray casting on
OMP_NUM_THREADS threads) and, in the same run, a plain baseline (one process, one ray-casting
thread, no writer thread) plus a 160x120 resolution point, and prints seconds, frames/s and ratios.
Timings on a shared machine are distorted by other load: compare the ratios.

    python bench/bench_synth.py [--frames 300] [--seed 0] [--skip-baseline]
"""

from __future__ import annotations

import argparse
import os
import shutil
import tempfile
import time
from pathlib import Path

from scim_ros.synth.generator import generate_scene

base_cpu: list[float] = [0.0]


def run(label: str, root: Path, frames: int, seed: int, size: tuple[int, int], **kw) -> float:
    out = root / label
    shutil.rmtree(out, ignore_errors=True)
    t0, c0 = time.perf_counter(), time.process_time()
    generate_scene(out, seed, novel=("television", "books", "towel"), n_frames=frames, width=size[0],
                   height=size[1], trajectories=2, **kw)
    dt, cpu = time.perf_counter() - t0, time.process_time() - c0
    n = 2 * frames
    print(f"{label:<34} {size[0]}x{size[1]}  {n:4d} frames  {dt:6.1f} s  {n / dt:6.1f} frames/s  "
          f"(main-process CPU {cpu:5.1f} s)", flush=True)
    shutil.rmtree(out, ignore_errors=True)
    if kw.get("workers") == 1:
        base_cpu[0] = cpu
    return dt


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--frames", type=int, default=300)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--skip-baseline", action="store_true")
    args = ap.parse_args()
    print(f"OMP_NUM_THREADS={os.environ.get('OMP_NUM_THREADS')} cpus={os.cpu_count()} "
          f"load={os.getloadavg()[0]:.1f}")
    with tempfile.TemporaryDirectory(prefix="bench_synth_") as tmp:
        root = Path(tmp)
        # warm-up: imports and first Open3D scene
        generate_scene(root / "warm", args.seed, n_frames=2, width=64, height=48, trajectories=1)
        fast = run("default (2 procs + writer thread)", root, args.frames, args.seed, (320, 240))
        if not args.skip_baseline:
            base = run("baseline (1 proc, 1 thread, sync)", root, args.frames, args.seed, (320, 240), threads=1,
                       pipeline=False, workers=1)
            print(f"speed-up default vs baseline: {base / fast:.2f}x")
            print(f"baseline CPU per frame: {1000 * base_cpu[0] / (2 * args.frames):.0f} ms; two trajectories on two "
                  f"free cores would take about {base_cpu[0] / 2:.0f} s (+ ~5 s worker start-up)")
        low = run("default at 160x120", root, args.frames, args.seed, (160, 120))
        print(f"cost ratio 320x240 / 160x120: {fast / low:.2f}x (4x the pixels)")
        print(f"goal (< 60 s for {2 * args.frames} frames at 320x240): {'met' if fast < 60 else 'NOT met'} "
              f"({fast:.1f} s, load {os.getloadavg()[0]:.1f})")


if __name__ == "__main__":
    main()
