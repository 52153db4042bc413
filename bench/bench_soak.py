"""Soak benchmark: the online graph fed many frames, each process's resident memory sampled.

Builds a bag of ``--frames`` frames (a synthetic trajectory repeated with fresh stamps, ``--size``), launches player
(lossless) -> segmentation -> mapper (mapping, rendering, discovery) with the suite's small test model (or
``--model``), samples every node process's resident memory (``/proc/<pid>/status`` VmRSS) every
``--sample-s`` seconds, and prints per process: the RSS after warm-up, at the end, and the growth over the last
half of the frames; the player's lost frames (timeouts) and the frames the mapper integrated. The baseline in the
same run is each process's RSS at the end of the first tenth of the frames (after warm-up).

  python bench/bench_soak.py                          # 10,000 frames at 80x60
  python bench/bench_soak.py --frames 1000            # a shorter soak

Goal: memory flat after warm-up (growth under 5 % over the last half of the frames) and 0 frames lost.
The mapper keeps frames for the finalize step within ``discovery.max_frame_mb``: a soak longer than that
budget (or than ``discovery.max_frames``) shows it as a plateau, and ``frame_buffer_thinned`` in its status.
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import yaml

REPO = Path(__file__).resolve().parents[1]


def rss_mb(pid: int) -> float | None:
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024.0
    except OSError:
        return None
    return None


def build_bag(path: Path, frames: int, width: int, height: int) -> Path:
    from scim_ros.data import bag
    from scim_ros.data.scene import Scene
    from scim_ros.synth.cache import cached_scene

    base = list(Scene.open(cached_scene(0, novel=("television",), n_frames=60, width=width, height=height)[0]).frames())

    class Repeated:
        name, skipped_invalid_pose = "soak", 0

        def frames(self):
            for i in range(frames):
                fr = base[i % len(base)]
                yield type(fr)(**{**fr.__dict__, "index": i, "stamp_ns": int(round(i * 1e9 / 30))})

    return bag.convert_scene(Repeated(), path, force=True).path


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--frames", type=int, default=10000)
    ap.add_argument("--size", default="80x60")
    ap.add_argument("--model", default=None, help="segmentation checkpoint (default: the suite's test model)")
    ap.add_argument("--sample-s", type=float, default=2.0)
    ap.add_argument("--keep-frames", type=int, default=0, help="discovery.max_frames for the run (0: its default)")
    args = ap.parse_args(argv)
    width, height = (int(v) for v in args.size.split("x"))
    from scim_ros.adaptation.pretrain import cached_base_model
    from scim_ros.ros.launcher import node_processes

    model = args.model or str(cached_base_model("test"))
    tmp = Path(tempfile.mkdtemp(prefix="scim_soak_"))
    t0 = time.monotonic()
    src = build_bag(tmp / "bag", args.frames, width, height)
    print(f"bag of {args.frames} frames at {width}x{height}: {time.monotonic() - t0:.0f} s")
    cfg = tmp / "graph.yaml"
    cfg.write_text(yaml.safe_dump({"launch": {"transport": "shm"}, "nodes": [
        {"name": "player", "module": "scim_ros.ros.nodes.player_node", "end": True, "parameters": [{
            "bag": str(src), "wait_for_topics": ["/scim/map/keyframes"], "wait_for_subscribers": 2,
            "status_period_s": 5.0}]},
        {"name": "segmentation", "module": "scim_ros.ros.nodes.segmentation_node",
         "parameters": [{"model_path": model, "threads": 1, "feature_every": 1}]},
        {"name": "mapper", "module": "scim_ros.ros.nodes.discovery_node", "ros_nodes": ["mapping", "rendering", "discovery"],
         "parameters": [{"mapping": {"threads": 1, "voxel_size": 0.05}, "discovery": {"model_path": model, "threads": 1, **({"max_frames": args.keep_frames} if args.keep_frames else {})}}]},
    ]}))
    launch = subprocess.Popen([sys.executable, "-m", "scim_ros.cli.main", "launch", str(cfg)], cwd=REPO,
                              stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                              env=dict(os.environ, OMP_NUM_THREADS="1"))
    log: list[str] = []
    threading.Thread(target=lambda: [log.append(x) for x in launch.stdout], daemon=True).start()
    samples: dict[str, list[tuple[float, float]]] = {}
    t_start = time.monotonic()
    while launch.poll() is None:
        for name, pid in node_processes(launch.pid).items():
            r = rss_mb(pid)
            if r is not None:
                samples.setdefault(name, []).append((time.monotonic() - t_start, r))
        time.sleep(args.sample_s)
    seconds = time.monotonic() - t_start
    summary = next((x for x in reversed(log) if "[player" in x and "done:" in x), "")
    print(f"{seconds:.0f} s: {summary.strip()}")
    ok = "timeouts 0" in summary and f"done: {args.frames} frames" in summary
    for name, s in sorted(samples.items()):
        n = len(s)
        warm = s[max(0, n // 10)][1]
        half = s[n // 2][1]
        end = s[-1][1]
        growth = 100.0 * (end - half) / max(half, 1e-6)
        ok &= growth < 5.0
        print(f"  {name:20s} RSS after warm-up {warm:7.1f} MB, at half {half:7.1f} MB, at the end {end:7.1f} MB "
              f"(last half {growth:+.1f} %, end vs warm-up {end / max(warm, 1e-6):.2f}x)")
    print(f"goal (0 frames lost, growth under 5 % over the last half): {'PASS' if ok else 'FAIL'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
