"""Image transport between two processes: Fast DDS default transport vs the SHM-only profile.

    python bench/bench_transport.py [--width 640 --height 480 --rates 30,120,240 --seconds 3]

A publisher process sends reliable rgb8 images stamped with the send time; a subscriber process
measures delivery, latency (receive - stamp, same host clock) and throughput. Both transports run
in the same invocation, so the ratio is meaningful even on a loaded machine.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]


def role_pub(rate: float, seconds: float, w: int, h: int) -> None:
    import rclpy
    from rclpy.qos import HistoryPolicy, QoSProfile, ReliabilityPolicy
    from sensor_msgs.msg import Image

    rclpy.init()
    node = rclpy.create_node("bench_pub")
    qos = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=10, reliability=ReliabilityPolicy.RELIABLE)
    pub = node.create_publisher(Image, "/bench/image", qos)
    t = time.monotonic()
    while pub.get_subscription_count() < 1 and time.monotonic() - t < 20:
        time.sleep(0.02)
    time.sleep(0.5)
    data = bytes(w * h * 3)
    n = int(rate * seconds)
    t0 = time.monotonic()
    for i in range(n):
        target = t0 + i / rate
        while (dt := target - time.monotonic()) > 0:
            time.sleep(dt)
        now = time.time_ns()
        msg = Image(height=h, width=w, encoding="rgb8", step=w * 3, data=data)
        msg.header.stamp.sec, msg.header.stamp.nanosec = now // 10**9, now % 10**9
        msg.header.frame_id = str(i)
        pub.publish(msg)
    print(json.dumps({"sent": n}), flush=True)
    time.sleep(1.0)
    rclpy.try_shutdown()


def role_sub(seconds: float) -> None:
    import rclpy
    from rclpy.qos import HistoryPolicy, QoSProfile, ReliabilityPolicy
    from sensor_msgs.msg import Image

    rclpy.init()
    node = rclpy.create_node("bench_sub")
    lat, sizes, first = [], [], [None]

    def cb(msg: Image) -> None:
        now = time.time_ns()
        lat.append((now - (msg.header.stamp.sec * 10**9 + msg.header.stamp.nanosec)) / 1e6)
        sizes.append(len(msg.data))
        if first[0] is None:
            first[0] = time.monotonic()

    qos = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=10, reliability=ReliabilityPolicy.RELIABLE)
    node.create_subscription(Image, "/bench/image", cb, qos)
    print("ready", flush=True)
    t_end = time.monotonic() + seconds + 25
    last_n, last_t = 0, time.monotonic()
    while time.monotonic() < t_end:
        rclpy.spin_once(node, timeout_sec=0.05)
        if len(lat) != last_n:
            last_n, last_t = len(lat), time.monotonic()
        elif lat and time.monotonic() - last_t > 2.0:
            break
    dur = (last_t - first[0]) if first[0] else 0.0
    lat.sort()
    print(json.dumps({"received": len(lat), "mean_ms": sum(lat) / len(lat) if lat else None,
                      "p95_ms": lat[int(0.95 * (len(lat) - 1))] if lat else None,
                      "mb_s": sum(sizes) / dur / 1e6 if dur > 0 else None}), flush=True)
    rclpy.try_shutdown()


def run_pair(transport: str, rate: float, seconds: float, w: int, h: int, domain: int) -> dict:
    env = dict(os.environ, ROS_DOMAIN_ID=str(domain), ROS_AUTOMATIC_DISCOVERY_RANGE="LOCALHOST",
               RMW_IMPLEMENTATION="rmw_fastrtps_cpp")
    env.pop("FASTRTPS_DEFAULT_PROFILES_FILE", None)
    env.pop("FASTDDS_DEFAULT_PROFILES_FILE", None)
    if transport == "shm":
        env["FASTRTPS_DEFAULT_PROFILES_FILE"] = str(REPO / "scim_ros" / "config" / "fastdds_shm.xml")
    me = [sys.executable, __file__]
    sub = subprocess.Popen([*me, "--role", "sub", "--seconds", str(seconds)], stdout=subprocess.PIPE, text=True, env=env)
    assert sub.stdout.readline().strip() == "ready"
    pub = subprocess.run([*me, "--role", "pub", "--rate", str(rate), "--seconds", str(seconds), "--width", str(w),
                          "--height", str(h)], capture_output=True, text=True, env=env, timeout=seconds + 60)
    sent = json.loads(pub.stdout.strip().splitlines()[-1])["sent"]
    res = json.loads(sub.communicate(timeout=seconds + 60)[0].strip().splitlines()[-1])
    res.update(sent=sent, delivery=res["received"] / sent if sent else 0.0)
    return res


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--role", choices=("pub", "sub"))
    ap.add_argument("--rate", type=float, default=30.0)
    ap.add_argument("--rates", default="30,120,240")
    ap.add_argument("--seconds", type=float, default=3.0)
    ap.add_argument("--width", type=int, default=640)
    ap.add_argument("--height", type=int, default=480)
    a = ap.parse_args()
    if a.role == "pub":
        return role_pub(a.rate, a.seconds, a.width, a.height)
    if a.role == "sub":
        return role_sub(a.seconds)
    domain = 200 + os.getpid() % 30
    print(f"image transport, {a.width}x{a.height} rgb8 ({a.width * a.height * 3 / 1e6:.2f} MB), reliable, "
          f"{a.seconds:.0f} s per run, CPU threads shared (contended machine: figures as measured)")
    print(f"{'rate Hz':>8} | {'transport':>9} | {'delivered':>9} | {'MB/s':>7} | {'mean ms':>8} | {'p95 ms':>7} | "
          f"{'latency vs default':>18}")
    for rate in [float(r) for r in a.rates.split(",")]:
        base = None
        for tr in ("default", "shm"):
            r = run_pair(tr, rate, a.seconds, a.width, a.height, domain)
            if tr == "default":
                base = r
            ratio = (r["mean_ms"] / base["mean_ms"]) if r["mean_ms"] and base and base["mean_ms"] else float("nan")
            print(f"{rate:8.0f} | {tr:>9} | {100 * r['delivery']:8.1f}% | {r['mb_s'] or 0:7.1f} | "
                  f"{r['mean_ms'] or float('nan'):8.2f} | {r['p95_ms'] or float('nan'):7.2f} | {ratio:18.2f}")


if __name__ == "__main__":
    main()
