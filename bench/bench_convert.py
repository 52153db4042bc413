"""Scene -> bag conversion speed (frames/s) at 640x480, mcap vs sqlite3, against a serialise-only baseline.

    python bench/bench_convert.py [--frames 60 --width 640 --height 480]

The baseline builds and CDR-serialises the same messages without writing a bag, in the same run, so
the ratio shows the cost of the storage. Frames come from memory (no image decoding) — add the scene
reader's own cost for real scenes (reported separately for the shared ScanNet sample when present).
"""

from __future__ import annotations

import argparse
import shutil
import tempfile
import time
from pathlib import Path

import numpy as np

from scim_ros.data import bag
from scim_ros.data import conversions as cv
from scim_ros.data.images import depth_to_mm
from scim_ros.data.scene import Frame


class MemScene:
    name, skipped_invalid_pose = "bench", 0

    def __init__(self, n: int, w: int, h: int) -> None:
        rng = np.random.default_rng(0)
        K = np.array([[525.0, 0, w / 2], [0, 525.0, h / 2], [0, 0, 1]])
        self._f = [Frame(index=i, stamp_ns=i * 33_333_333, color=rng.integers(0, 255, (h, w, 3), dtype=np.uint8),
                         depth=rng.uniform(0.3, 5, (h, w)).astype(np.float32), pose=np.eye(4), K=K,
                         labels=rng.integers(0, 41, (h, w)).astype(np.uint16)) for i in range(n)]

    def frames(self):
        return iter(self._f)


def serialise_only(scene: MemScene) -> float:
    ts = bag.typestore()
    t0 = time.perf_counter()
    for fr in scene.frames():
        hdr = cv.make_header(fr.stamp_ns, "c", backend="rosbags")
        for enc, a in (("rgb8", fr.color), ("16UC1", depth_to_mm(fr.depth)), ("mono16", fr.labels)):
            ts.serialize_cdr(cv.numpy_to_image(a, enc, hdr, backend="rosbags"), "sensor_msgs/msg/Image")
        ts.serialize_cdr(cv.make_camera_info(fr.K, 640, 480, hdr, backend="rosbags"), "sensor_msgs/msg/CameraInfo")
        ts.serialize_cdr(cv.matrix_to_pose_stamped(fr.pose, hdr, backend="rosbags"), "geometry_msgs/msg/PoseStamped")
    return time.perf_counter() - t0


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--frames", type=int, default=60)
    ap.add_argument("--width", type=int, default=640)
    ap.add_argument("--height", type=int, default=480)
    a = ap.parse_args()
    scene = MemScene(a.frames, a.width, a.height)
    tmp = Path(tempfile.mkdtemp(prefix="bench_convert_"))
    try:
        base = serialise_only(scene)
        print(f"{a.frames} frames {a.width}x{a.height} (rgb8 + 16UC1 + mono16 labels + info + pose), 1 thread, "
              f"contended machine: as measured")
        print(f"{'what':>22} | {'frames/s':>9} | {'MB/s':>7} | {'time vs serialise-only':>22}")
        print(f"{'serialise only':>22} | {a.frames / base:9.1f} | {'-':>7} | {1.0:22.2f}")
        for storage in bag.STORAGES:
            out = tmp / storage
            rep = bag.convert_scene(scene, out, storage=storage)
            size = sum(p.stat().st_size for p in out.iterdir()) / 1e6
            print(f"{'convert ' + storage:>22} | {rep.frames / rep.seconds:9.1f} | {size / rep.seconds:7.1f} | "
                  f"{rep.seconds / base:22.2f}")
            t0 = time.perf_counter()
            n = sum(1 for _ in bag.read_messages(out, ["/camera/color/image_raw"]))
            dt = time.perf_counter() - t0
            print(f"{'read back ' + storage:>22} | {n / dt:9.1f} | {'':>7} | {'(colour topic only)':>22}")
        sample = Path(__file__).resolve().parents[2] / "shared" / "data" / "scannet-export-sample" / "scene0707_00"
        if sample.exists():
            rep = bag.convert_scene(sample, tmp / "s707")
            print(f"{'ScanNet scene0707_00':>22} | {rep.frames / rep.seconds:9.1f} | {'':>7} | "
                  f"{'(incl. jpeg/png decode)':>22}")
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


if __name__ == "__main__":
    main()
