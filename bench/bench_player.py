"""Player throughput at 640x480: lossless (paced by a downstream echo node, and unpaced) and real time.

    python bench/bench_player.py [--frames 90 --width 640 --height 480]

An echo process subscribes to the colour images and republishes a mono16 image with the same
header on /scim/semantics/labels (what a pipeline node does); the player waits for it in lossless
mode. Real-time mode reports the achieved rate against the bag's 30 Hz (the baseline).
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from bench_convert import MemScene  # noqa: E402

from scim_ros.data import bag  # noqa: E402

ECHO = """
import json, os, sys, time
import rclpy
from rclpy.qos import HistoryPolicy, QoSProfile, ReliabilityPolicy
from sensor_msgs.msg import Image
rclpy.init()
node = rclpy.create_node("echo")
q = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=100, reliability=ReliabilityPolicy.RELIABLE)
pub = node.create_publisher(Image, "/scim/semantics/labels", q)
times = []
def cb(m):
    times.append(time.monotonic())
    pub.publish(Image(header=m.header, height=m.height, width=m.width, encoding="mono16", step=m.width * 2,
                      data=bytes(m.width * m.height * 2)))
node.create_subscription(Image, "/camera/color/image_raw", cb, q)
print("ready", flush=True)
try:
    while rclpy.ok():
        rclpy.spin_once(node, timeout_sec=0.1)
        if os.path.exists(sys.argv[1] + ".stop"):
            break
except KeyboardInterrupt:
    pass
json.dump(times, open(sys.argv[1], "w"))
"""


def run(bag_path: Path, tmp: Path, env: dict, *params: str) -> tuple[float, int]:
    log = tmp / f"echo_{time.monotonic_ns()}.json"
    script = tmp / "echo.py"
    script.write_text(ECHO)
    echo = subprocess.Popen([sys.executable, str(script), str(log)], stdout=subprocess.PIPE, text=True, env=env)
    line = echo.stdout.readline().strip()
    assert line == "ready", line
    args = [sys.executable, "-m", "scim_ros.ros.nodes.player_node", "--ros-args", "-p", f"bag:={bag_path}",
            "-p", "done_linger_s:=0.2"]
    for p in params:
        args += ["-p", p]
    subprocess.run(args, capture_output=True, text=True, env=env, timeout=300, check=True)
    Path(str(log) + ".stop").touch()
    echo.wait(timeout=30)
    times = json.loads(log.read_text())
    return ((len(times) - 1) / (times[-1] - times[0]) if len(times) > 1 else 0.0), len(times)


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--frames", type=int, default=90)
    ap.add_argument("--width", type=int, default=640)
    ap.add_argument("--height", type=int, default=480)
    a = ap.parse_args()
    tmp = Path(tempfile.mkdtemp(prefix="bench_player_"))
    env = dict(os.environ, ROS_DOMAIN_ID=str(205 + os.getpid() % 25), ROS_AUTOMATIC_DISCOVERY_RANGE="LOCALHOST",
               FASTRTPS_DEFAULT_PROFILES_FILE=str(Path(__file__).resolve().parents[1] / "scim_ros" / "config" / "fastdds_shm.xml"))
    try:
        b = tmp / "b"
        bag.convert_scene(MemScene(a.frames, a.width, a.height), b)
        print(f"player, {a.frames} frames {a.width}x{a.height} (colour, depth, info, pose), SHM transport, "
              f"contended machine: as measured; frames/s as received by the echo node")
        rows = [("realtime x1 (baseline 30 Hz)", ("mode:=realtime", "rate:=1.0")),
                ("realtime x2 (target 60 Hz)", ("mode:=realtime", "rate:=2.0")),
                ("lossless, unpaced", ("mode:=lossless",)),
                ("lossless, max_in_flight 1", ("mode:=lossless", "wait_for_topics:=['/scim/semantics/labels']",
                                               "max_in_flight:=1")),
                ("lossless, max_in_flight 4", ("mode:=lossless", "wait_for_topics:=['/scim/semantics/labels']",
                                               "max_in_flight:=4"))]
        print(f"{'mode':>30} | {'frames/s':>8} | {'received':>8} | {'vs 30 Hz':>8}")
        for name, params in rows:
            fps, n = run(b, tmp, env, *params)
            print(f"{name:>30} | {fps:8.1f} | {n:4d}/{a.frames:<3d} | {fps / 30.0:8.2f}")
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


if __name__ == "__main__":
    main()
