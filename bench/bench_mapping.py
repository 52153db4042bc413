"""Benchmark the semantic TSDF map: integration and rendering time per frame, map memory.

Runs on the real 7-Scenes frames (``../shared/data/7scenes-redkitchen-300``, 640x480) or,
when absent, on a synthetic scene (``scim_ros.synth.cache.cached_scene``).  Per voxel size it integrates the
frames with the semantic update (labels + uncertainty + colour) and, as the baselines in the same
run, TSDF + colour integration of the same frames by Open3D itself (``VoxelBlockGrid.integrate``, same voxel
size, block resolution, truncation and depth range: ``o3d ms``) and the map's own TSDF + colour path without
semantics (``tsdf-only ms``); then renders every
``--render-every``-th pose.  ``--threads`` / ``--torch-threads`` compare Open3D (TBB,
``o3d.utility.set_max_threads``) and torch thread counts of the map at the first voxel size.  Labels are a colour quantisation
(40 classes) and uncertainty the inverse brightness: realistic spatial structure, no network.

Rendering is timed four ways on the same poses, interleaved: ``render ms`` (the default ``mesh``
method, the map's threads), ``raycast ms`` (open3d's TSDF ray caster, the previous default: the
baseline), ``ref ms`` (mesh with ``fast=False``: every pixel's voxel on the float64 path), and
``--render-threads`` overrides (``o3d/torch`` pairs, e.g. ``2/1``).  Every fast rendering is
checked to equal the reference one; coverage and depth error are reported for both methods.
Then the same poses are rendered once more back to back, as the rendering node renders keyframes
(``seq ms``: the default method; ``seq rc ms``: the ray caster, the baseline of that pass), with
no other rendering in between to evict the caches.

  python bench/bench_mapping.py                      # 300 frames, 2/3/5 cm, o3d 1 / torch 1 threads
  python bench/bench_mapping.py --frames 60 --voxels 0.03 --threads 1,2 --torch-threads 1,2
  python bench/bench_mapping.py --voxels 0.02,0.03,0.05 --render-threads 2/1,2/2

The run keeps freed memory as the node processes do (``scim_ros.allocator``; ``--system-malloc``: glibc's
defaults) and prints the minor page faults per integrate call of the map and of Open3D.  ``--torch-threads``
matters for the baseline too: a 2-thread torch pool keeps spinning after the map's call and slows Open3D's
next one, so the 1-thread row is the fair comparison of the two integrators.

Timings on a shared machine are distorted by other load: compare the ratios of one run.
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]


def _frames_7scenes(root: Path, n: int, stride: int):
    from PIL import Image

    K = np.loadtxt(root / "camera-intrinsics.txt")
    for i in range(0, min(n * stride, 300), stride):
        d = np.asarray(Image.open(root / f"frame-{i:06d}.depth.png")).astype(np.float32) / 1000.0
        d[d > 60] = 0  # 65535 mm = invalid
        c = np.asarray(Image.open(root / f"frame-{i:06d}.color.jpg").convert("RGB"))
        T = np.loadtxt(root / f"frame-{i:06d}.pose.txt")
        yield d, c, T, K


def _frames_synth(n: int, stride: int):
    from scim_ros.data.scene import Scene
    from scim_ros.synth.cache import cached_scene

    sc = Scene.open(cached_scene(0, n_frames=n * stride, width=640, height=480)[0])
    for k, fr in enumerate(sc.frames()):
        if k % stride == 0:
            yield fr.depth, fr.color, fr.pose, fr.K


def _semantics(c: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    q = (c[..., 0] // 64).astype(np.int32) * 16 + (c[..., 1] // 64) * 4 + c[..., 2] // 64
    labels = (q % 40 + 1).astype(np.uint16)
    unc = (1.0 - c.mean(-1) / 255.0).astype(np.float32)
    return labels, unc


def _same(a, b) -> bool:
    return (np.array_equal(a.depth, b.depth) and np.array_equal(a.labels, b.labels)
            and np.array_equal(a.uncertainty, b.uncertainty, equal_nan=True) and np.array_equal(a.voxel_ids, b.voxel_ids))


def _faults() -> int:
    """Minor page faults of this process so far (a fresh allocation is zero-filled page by page)."""
    import resource

    return resource.getrusage(resource.RUSAGE_SELF).ru_minflt


def _open3d_grid(sem):
    """Open3D's own TSDF + colour voxel block grid with the map's voxel size, block resolution and capacity."""
    import open3d as o3d
    import open3d.core as o3c

    v = sem.volume
    return o3d.t.geometry.VoxelBlockGrid(attr_names=("tsdf", "weight", "color"),
                                         attr_dtypes=(o3c.float32, o3c.float32, o3c.float32),
                                         attr_channels=((1), (1), (3)), voxel_size=v.voxel_size,
                                         block_resolution=v.block_resolution, block_count=200000,
                                         device=o3c.Device("CPU:0"))


def _open3d_integrate(grid, sem, d: np.ndarray, c: np.ndarray, K: np.ndarray, T: np.ndarray) -> None:
    """One frame as Open3D integrates it (its tutorial's two calls), from the same numpy inputs as the map."""
    import open3d as o3d
    import open3d.core as o3c

    v = sem.volume
    depth = o3d.t.geometry.Image(o3c.Tensor(np.ascontiguousarray(d, dtype=np.float32)))
    color = o3d.t.geometry.Image(o3c.Tensor(np.ascontiguousarray(c, dtype=np.float32) / 255.0))
    Kt, E = o3c.Tensor(K.astype(np.float64)), o3c.Tensor(np.linalg.inv(T))
    blocks = grid.compute_unique_block_coordinates(depth, Kt, E, 1.0, v.depth_max, v.trunc_voxels)
    grid.integrate(blocks, depth, color, Kt, Kt, E, 1.0, v.depth_max, v.trunc_voxels)


def run(frames, voxel: float, o3d_threads: int, torch_threads: int, render_every: int, baseline: bool,
        render_threads: list[tuple[int, int]] = ()) -> dict:
    from scim_ros.mapping.semantic_map import SemanticMap
    from scim_ros.mapping.threads import thread_limits

    kw = dict(voxel_size=voxel, o3d_threads=o3d_threads, torch_threads=torch_threads, block_count=200000)
    sem = SemanticMap(**kw)
    base = SemanticMap(**kw) if baseline else None
    o3d_grid = _open3d_grid(sem) if baseline else None
    t_sem, t_sem_part, t_base, t_o3d, t_render, poses = [], [], [], [], [], []
    f_sem, f_o3d = [], []
    K = None
    for d, c, T, K in frames:
        labels, unc = _semantics(c)
        f0, t0 = _faults(), time.perf_counter()
        sem.integrate(d, K, T, labels, unc, c)
        t_sem.append(time.perf_counter() - t0)
        f_sem.append(_faults() - f0)
        t_sem_part.append(sem.stats()["last_semantic_ms"] / 1e3)
        if base is not None:
            t0 = time.perf_counter()
            base.integrate(d, K, T, color=c)
            t_base.append(time.perf_counter() - t0)
            with thread_limits(torch_threads, o3d_threads):
                f0, t0 = _faults(), time.perf_counter()
                _open3d_integrate(o3d_grid, sem, d, c, K, T)
                t_o3d.append(time.perf_counter() - t0)
                f_o3d.append(_faults() - f0)
        poses.append((T, d))
    h, w = poses[0][1].shape
    errs, errs_rc, cover, cover_rc = [], [], [], []
    sem.render(K, poses[0][0], w, h, method="raycast")  # first ray cast sizes open3d's buffers (one-off, excluded)
    t0 = time.perf_counter()
    sem.render(K, poses[0][0], w, h)  # first mesh render: marching cubes once for the finished map
    t_first_mesh = time.perf_counter() - t0
    t_ref, t_rc, t_thr, mismatches = [], [], {rt: [] for rt in render_threads}, 0
    load0 = os.getloadavg()[0]
    for T, d in poses[::render_every]:
        t0 = time.perf_counter()
        ref = sem.render(K, T, w, h, fast=False)
        t_ref.append(time.perf_counter() - t0)
        t0 = time.perf_counter()
        r = sem.render(K, T, w, h)
        t_render.append(time.perf_counter() - t0)
        t0 = time.perf_counter()
        rc = sem.render(K, T, w, h, method="raycast")
        t_rc.append(time.perf_counter() - t0)
        mismatches += not _same(r, ref)
        for ot, tt in render_threads:
            t0 = time.perf_counter()
            rt = sem.render(K, T, w, h, o3d_threads=ot, torch_threads=tt)
            t_thr[(ot, tt)].append(time.perf_counter() - t0)
            mismatches += not _same(rt, ref)
        for out, e, c in ((r, errs, cover), (rc, errs_rc, cover_rc)):
            ok = out.valid & (d > 0)
            e.append(np.abs(out.depth[ok] - d[ok]))
            c.append(out.valid[d > 0].mean())
    # back to back, as the rendering node renders keyframes: one method at a time, same poses
    t_seq, t_seq_rc = [], []
    for method, acc in (("mesh", t_seq), ("raycast", t_seq_rc)):
        for T, _d in poses[::render_every]:
            t0 = time.perf_counter()
            sem.render(K, T, w, h, method=method)
            acc.append(time.perf_counter() - t0)
    load1 = os.getloadavg()[0]
    t0 = time.perf_counter()
    surf = sem.surface()
    t_surface = time.perf_counter() - t0
    st = sem.stats()
    e = np.concatenate(errs) if errs else np.zeros(1)
    e_rc = np.concatenate(errs_rc) if errs_rc else np.zeros(1)
    ms = lambda v: 1e3 * float(np.median(v)) if len(v) else float("nan")  # noqa: E731
    return {
        "voxel": voxel, "threads": o3d_threads, "torch_threads": torch_threads, "frames": len(t_sem), "size": f"{w}x{h}",
        "integrate_ms": ms(t_sem), "semantic_part_ms": ms(t_sem_part), "tsdf_only_ms": ms(t_base),
        "open3d_ms": ms(t_o3d), "faults_per_frame": float(np.mean(f_sem)),
        "open3d_faults_per_frame": float(np.mean(f_o3d)) if f_o3d else float("nan"),
        "render_ms": ms(t_render), "ref_render_ms": ms(t_ref), "raycast_render_ms": ms(t_rc),
        "seq_render_ms": ms(t_seq), "seq_raycast_render_ms": ms(t_seq_rc),
        "first_mesh_render_ms": 1e3 * t_first_mesh, "renders": len(t_render), "render_mismatches": mismatches,
        "coverage": float(np.mean(cover)) if cover else float("nan"),
        "coverage_raycast": float(np.mean(cover_rc)) if cover_rc else float("nan"),
        "depth_err_median_raycast_m": float(np.median(e_rc)),
        "render_threads_ms": {f"{a}/{b}": ms(v) for (a, b), v in t_thr.items()}, "load": (load0, load1),
        "surface_s": t_surface, "surface_points": len(surf),
        "depth_err_median_m": float(np.median(e)), "depth_err_p90_m": float(np.percentile(e, 90)),
        "blocks": st["blocks_used"], "mb_used": st["bytes_used"] / 1e6, "mb_allocated": st["bytes_allocated"] / 1e6,
    }


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--frames", type=int, default=300, help="frames to integrate (after --stride)")
    ap.add_argument("--stride", type=int, default=1)
    ap.add_argument("--voxels", default="0.02,0.03,0.05", help="voxel sizes in metres, comma separated")
    ap.add_argument("--threads", default="1", help="Open3D thread counts to compare at the first voxel size")
    ap.add_argument("--render-every", type=int, default=10, help="render every n-th integrated pose")
    ap.add_argument("--torch-threads", default="1", help="torch thread counts of the map (scoped) to compare")
    ap.add_argument("--render-threads", default="",
                    help="extra o3d/torch thread pairs to time rendering with, e.g. 2/1,2/2 (every voxel size)")
    ap.add_argument("--synthetic", action="store_true", help="use the synthetic scene even if 7-Scenes exists")
    ap.add_argument("--system-malloc", action="store_true",
                    help="keep glibc's default allocator thresholds (the nodes raise them: scim_ros.allocator)")
    args = ap.parse_args(argv)
    from scim_ros.allocator import keep_freed_memory

    kept = False if args.system_malloc else keep_freed_memory()

    import torch
    data = Path(os.environ.get("SCIM_SHARED_DATA", REPO.parent / "shared" / "data")) / "7scenes-redkitchen-300"
    use_real = data.exists() and not args.synthetic
    src = f"7-Scenes redkitchen ({data})" if use_real else "synthetic scene synth_0_00 640x480"

    def frames():
        return _frames_7scenes(data, args.frames, args.stride) if use_real else _frames_synth(args.frames, args.stride)

    voxels = [float(v) for v in args.voxels.split(",")]
    threads = [int(t) for t in args.threads.split(",")]
    tthreads = [int(t) for t in args.torch_threads.split(",")]
    rthreads = [tuple(int(x) for x in p.split("/")) for p in args.render_threads.split(",") if p]
    print(f"data: {src}; torch default threads {torch.get_num_threads()}; cpu count {os.cpu_count()}; "
          f"load avg {os.getloadavg()[0]:.1f}; allocator thresholds raised (as in the nodes): {kept}", flush=True)
    rows = []
    for i, v in enumerate(voxels):
        combos = [(th, tthreads[0]) for th in threads] + [(threads[0], tt) for tt in tthreads[1:]]
        for th, tt in combos if i == 0 else combos[:1]:
            res = run(frames(), v, th, tt, args.render_every, baseline=True, render_threads=rthreads)
            rows.append(res)
            print({k: (round(x, 4) if isinstance(x, float) else x) for k, x in res.items()}, flush=True)
    print()
    print(f"{'voxel':>6} {'o3d thr':>7} {'tch thr':>7} {'frames':>6} {'integr+sem ms':>13} {'sem part ms':>11} {'o3d ms':>7} "
          f"{'ratio':>6} {'tsdf-only ms':>12} {'ratio':>6} {'render ms':>9} {'depth err med':>13} {'blocks':>7} {'MB used':>8} "
          f"{'MB alloc':>8} {'faults':>7} {'o3d flt':>7}")
    for r in rows:
        ratio = r["integrate_ms"] / r["open3d_ms"]
        ratio_own = r["integrate_ms"] / r["tsdf_only_ms"]
        print(f"{r['voxel']:>6.3f} {r['threads']:>7d} {r['torch_threads']:>7d} {r['frames']:>6d} {r['integrate_ms']:>13.1f} "
              f"{r['semantic_part_ms']:>11.1f} {r['open3d_ms']:>7.1f} {ratio:>6.2f} {r['tsdf_only_ms']:>12.1f} "
              f"{ratio_own:>6.2f} {r['render_ms']:>9.1f} "
              f"{r['depth_err_median_m'] * 100:>11.2f}cm {r['blocks']:>7d} {r['mb_used']:>8.0f} {r['mb_allocated']:>8.0f}"
              f" {r['faults_per_frame']:>7.0f} {r['open3d_faults_per_frame']:>7.0f}")
    print(f"\nrendering {rows[0]['size']} (ms per frame, median; render = the default 'mesh' method, raycast = "
          "open3d's TSDF ray caster (the baseline), ref = mesh with fast=False, the float64 per-pixel path; same poses, "
          "interleaved; 1st mesh = the first render of the finished map, marching cubes included; coverage = share of "
          "valid-depth pixels hit; depth err = median |rendered - measured|):")
    extra = [k for k in rows[0]["render_threads_ms"]]
    print(f"{'voxel':>6} {'o3d thr':>7} {'tch thr':>7} {'raycast ms':>10} {'render ms':>9} {'rc/new':>6} {'ref ms':>7} "
          f"{'1st mesh':>8} {'seq ms':>6} {'seq rc ms':>9} " + "".join(f"{'thr ' + k + ' ms':>13}" for k in extra)
          + f" {'cover':>6} {'cover rc':>8} {'err':>6} {'err rc':>6} {'mismatch':>8} {'load avg':>13}")
    for r in rows:
        ratio = r["raycast_render_ms"] / r["render_ms"]
        print(f"{r['voxel']:>6.3f} {r['threads']:>7d} {r['torch_threads']:>7d} {r['raycast_render_ms']:>10.1f} "
              f"{r['render_ms']:>9.1f} {ratio:>6.2f} {r['ref_render_ms']:>7.1f} {r['first_mesh_render_ms']:>8.1f} "
              f"{r['seq_render_ms']:>6.1f} {r['seq_raycast_render_ms']:>9.1f} "
              + "".join(f"{r['render_threads_ms'][k]:>13.1f}" for k in extra)
              + f" {r['coverage']:>6.3f} {r['coverage_raycast']:>8.3f} {r['depth_err_median_m'] * 100:>4.2f}cm"
              f" {r['depth_err_median_raycast_m'] * 100:>4.2f}cm {r['render_mismatches']:>8d}"
              f" {r['load'][0]:>6.2f}-{r['load'][1]:<6.2f}")
    print(f"\ngoals: integration with semantics <= 30 ms/frame at 3 cm and within 1.3x of Open3D's own TSDF + colour "
          f"integration (o3d ms), rendering <= 40 ms/frame ({rows[0]['size']})")
    return 0


if __name__ == "__main__":
    sys.path.insert(0, str(REPO))
    raise SystemExit(main())
