"""Benchmark the map's growth: no integrate call may stall while the map grows.

Integrates real 640x480 frames (``../shared/data/7scenes-redkitchen-300``; a synthetic 640x480 scene when absent)
with the semantic update into a map that starts small (``--initial-blocks``, default 64), so it doubles several
times, and prints the worst integrate call, the p99 and the calls that grew the map. Baselines measured in the same
run: the same frames into a map sized for all of them from the start (no growth: the cost of integration alone),
and Open3D's own ``hashmap().reserve`` on a grid of the final size (what growing cost before the map moved its blocks
by one bulk tensor copy per attribute).

  python bench/bench_map_growth.py                   # 300 frames (every one), 3 cm, 2 threads
  python bench/bench_map_growth.py --frames 100 --voxel 0.05

Goal: no integrate call over 100 ms while the map grows. Timings on a shared machine are distorted by other
load: compare the ratios of one run.
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO / "bench"))
from bench_mapping import _frames_7scenes, _frames_synth, _semantics  # noqa: E402


def integrate_all(frames: list, voxel: float, threads: int, initial_blocks: int) -> tuple[list[float], list[int], object]:
    from scim_ros.mapping.semantic_map import SemanticMap

    m = SemanticMap(voxel_size=voxel, block_count=200000, o3d_threads=threads, torch_threads=threads,
                    initial_block_count=initial_blocks)
    times, caps = [], []
    for d, c, T, K in frames:
        labels, unc = _semantics(c)
        t0 = time.perf_counter()
        m.integrate(d, K, T, labels, unc, c)
        times.append(1e3 * (time.perf_counter() - t0))
        caps.append(int(m.grid.hashmap().capacity()))
    return times, caps, m


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--frames", type=int, default=300)
    ap.add_argument("--voxel", type=float, default=0.03)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--initial-blocks", type=int, default=64)
    args = ap.parse_args(argv)
    data = Path(os.environ.get("SCIM_SHARED_DATA", REPO.parent / "shared" / "data")) / "7scenes-redkitchen-300"
    frames = list(_frames_7scenes(data, args.frames, 1) if data.is_dir() else _frames_synth(args.frames, 1))
    src = "7-Scenes redkitchen" if data.is_dir() else "synthetic scene"
    print(f"{len(frames)} frames of {src}, {frames[0][0].shape[1]}x{frames[0][0].shape[0]}, voxel {args.voxel} m, "
          f"{args.threads} threads")

    grow_t, caps, m = integrate_all(frames, args.voxel, args.threads, args.initial_blocks)
    final = int(m.grid.hashmap().size())
    fixed_t, _, _ = integrate_all(frames, args.voxel, args.threads, max(final + 1024, 2 * final))
    grew = [i for i in range(1, len(caps)) if caps[i] != caps[i - 1]]

    def stats(t: list[float]) -> str:
        a = np.asarray(t[1:])   # the first call pays one-time set-up (kernels, allocations)
        return f"median {np.median(a):6.1f} ms, p99 {np.percentile(a, 99):6.1f} ms, worst {a.max():6.1f} ms"

    print(f"growing map  (from {args.initial_blocks} blocks): {stats(grow_t)}")
    print(f"sized map    (no growth, baseline):       {stats(fixed_t)}")
    print(f"the map grew {len(grew)} times, to {caps[-1]} blocks ({final} used); integrate calls that grew it:")
    for i in grew:
        print(f"  frame {i:4d}: {caps[i - 1]:6d} -> {caps[i]:6d} blocks  {grow_t[i]:7.1f} ms "
              f"(the same frame without growth {fixed_t[i]:6.1f} ms)")
    worst_growth = max([grow_t[i] for i in grew] or [0.0])
    # what the same growth cost with Open3D's reserve: a grid as large as the final map, doubled in place
    import open3d.core as o3c

    from scim_ros.mapping.semantic_map import SemanticMap

    probe = SemanticMap(voxel_size=args.voxel, block_count=200000, o3d_threads=args.threads,
                        torch_threads=args.threads, initial_block_count=final + 1)
    hm_src = m.grid.hashmap()
    keys = hm_src.key_tensor()[hm_src.active_buf_indices().to(o3c.int64)]
    probe.grid.hashmap().activate(keys)
    t0 = time.perf_counter()
    probe.grid.hashmap().reserve(2 * (final + 1))
    reserve_ms = 1e3 * (time.perf_counter() - t0)
    print(f"Open3D's hashmap().reserve of a {final}-block map to {2 * (final + 1)} blocks: {reserve_ms:.0f} ms "
          f"(the growth path it replaces; ratio to the worst growing call here: {reserve_ms / max(worst_growth, 1e-3):.1f})")
    worst = max(grow_t[1:])
    print(f"goal: no integrate call over 100 ms while the map grows: worst {worst:.1f} ms -> "
          f"{'PASS' if worst <= 100 else 'FAIL'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
