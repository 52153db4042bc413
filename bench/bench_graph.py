"""Online ROS graph vs the same core loop offline: frames/s on a synthetic bag.

Online: three processes -- the lossless player (paced by /scim/map/keyframes, i.e. by the slowest
of segmentation and mapping), the segmentation node and the mapping node (mapping_node: mapping +
rendering) -- with the contract topics between them (reliable QoS). Offline: one process,
``Segmenter.predict`` (batch 1) + ``SemanticMap.integrate`` per frame, same model, map parameters
and thread counts. The ratio online/offline is the cost of the graph (serialisation, transport,
synchronisation, pacing round trips).

    python bench/bench_graph.py [--frames 300] [--width 320] [--height 240] [--model CKPT] [--threads 2]

Numbers on a shared machine are distorted by other load; compare the ratio, measured in one run.
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import yaml

REPO = Path(__file__).resolve().parents[1]


def offline(scene_path: Path, model: Path, threads: int, voxel_size: float, n: int) -> dict:
    from scim_ros.data.scene import Scene
    from scim_ros.mapping.semantic_map import SemanticMap
    from scim_ros.perception import segmentation as seg

    seg.set_threads(threads)
    segmenter = seg.load_checkpoint(model)
    m = SemanticMap(voxel_size=voxel_size, o3d_threads=threads, torch_threads=threads)
    frames = list(Scene.open(scene_path).frames())[:n]
    segmenter.predict(frames[0].color, batch_size=1, return_logits=False)  # warm-up, like the node's first frame
    t0 = time.perf_counter()
    t_seg = t_map = 0.0
    for fr in frames:
        a = time.perf_counter()
        r = segmenter.predict(fr.color, batch_size=1, return_logits=False)
        b = time.perf_counter()
        labels = np.where(r.labels[0] > 40, 0, r.labels[0]).astype(np.uint16)
        m.integrate(fr.depth, fr.K, fr.pose, labels, r.uncertainty[0])
        t_seg += b - a
        t_map += time.perf_counter() - b
    dt = time.perf_counter() - t0
    return {"frames": len(frames), "seconds": dt, "fps": len(frames) / dt,
            "segment_ms": 1000 * t_seg / len(frames), "integrate_ms": 1000 * t_map / len(frames)}


def online(bag: Path, model: Path, threads: int, voxel_size: float, n: int, tmp: Path, transport: str = "shm",
           voxels_period: float = 2.0, subscribe_voxels: bool = False, max_in_flight: int = 0) -> dict:
    import rclpy
    from std_msgs.msg import String

    from scim_ros.ros.launcher import LaunchConfig, graph_env
    from scim_ros.ros.qos import make_qos

    # the environment `scim launch` gives its nodes (LOCALHOST discovery, the transport, passive OpenMP
    # waiting), so the figure is the one users get; --transport default measures without shared memory
    env = graph_env(LaunchConfig(path=REPO / "scim_ros" / "config" / "graph_online.yaml", nodes=[], transport=transport,
                                 domain_id=int(os.environ.get("ROS_DOMAIN_ID", str(200 + os.getpid() % 30)))),
                    dict(os.environ, OMP_NUM_THREADS=str(threads)))
    # the probe below joins the graph as the nodes do: the same domain, discovery range and transport profile
    os.environ.update({k: env[k] for k in ("ROS_AUTOMATIC_DISCOVERY_RANGE", "ROS_DOMAIN_ID", "FASTRTPS_DEFAULT_PROFILES_FILE",
                                           "FASTDDS_DEFAULT_PROFILES_FILE") if k in env})

    def params(node: str, **kw) -> Path:
        doc = {node: {"ros__parameters": dict(kw)}}
        p = tmp / f"{node}.yaml"
        p.write_text(yaml.safe_dump(doc))
        return p

    seg_p = params("segmentation", model_path=str(model), threads=threads, feature_every=0)
    map_p = params("mapping", voxel_size=voxel_size, threads=threads, publish_period_s=voxels_period)
    procs: list[subprocess.Popen] = []
    logs = []

    def start(name: str, args: list[str]) -> subprocess.Popen:
        log = open(tmp / f"{name}.log", "w")  # noqa: SIM115
        logs.append(log)
        p = subprocess.Popen([sys.executable, "-m", f"scim_ros.ros.nodes.{name}_node", "--ros-args", *args],
                             cwd=REPO, env=env, stdout=log, stderr=subprocess.STDOUT)
        procs.append(p)
        return p

    rclpy.init()
    node = rclpy.create_node("bench_probe")
    done: list[dict] = []
    last: dict[str, dict] = {}  # node -> its latest status (counters: frames in / out, drops)

    def on_status(m: String) -> None:
        d = json.loads(m.data)
        last[str(d.get("node"))] = d
        if d.get("state") == "done":
            done.append(d)

    node.create_subscription(String, "/scim/status", on_status, make_qos("reliable", 50, "transient_local"))
    if subscribe_voxels:  # as RViz would: the mapping node only extracts the surface for a subscriber
        from sensor_msgs.msg import PointCloud2

        node.create_subscription(PointCloud2, "/scim/map/voxels", lambda m: None, make_qos("reliable", 1))
    try:
        start("mapping", ["--params-file", str(map_p)])
        start("segmentation", ["--params-file", str(seg_p)])
        player = start("player", ["-p", f"bag:={bag}", "-p", "mode:=lossless", "-p", "wait_for_subscribers:=1",
                                  "-p", "wait_for_topics:=[/scim/map/keyframes]", "-p", f"max_frames:={n}",
                                  "-p", "startup_timeout_s:=120.0", "-p", "start_delay_s:=2.0",
                                  *(["-p", f"max_in_flight:={max_in_flight}"] if max_in_flight else [])])
        while player.poll() is None or not done:
            rclpy.spin_once(node, timeout_sec=0.1)
            if player.poll() is not None and not done:
                for _ in range(30):
                    rclpy.spin_once(node, timeout_sec=0.1)
                break
        if not done:
            raise RuntimeError("player finished without a done status:\n" + (tmp / "player.log").read_text()[-2000:])
        d = done[-1]
        for _ in range(40):  # the nodes' next status messages (counters after the last frame)
            rclpy.spin_once(node, timeout_sec=0.1)
        counters = {n: s.get("counters", {}) for n, s in last.items() if n in ("segmentation", "mapping")}
        return {"frames": d["frames"], "seconds": d["seconds"], "fps": d["fps"], "timeouts": d["timeouts"],
                "counters": counters}
    finally:
        for p in procs:
            if p.poll() is None:
                p.send_signal(signal.SIGINT)
        for p in procs:
            try:
                p.wait(20)
            except subprocess.TimeoutExpired:
                p.kill()
        for log in logs:
            log.close()
        node.destroy_node()
        rclpy.try_shutdown()


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--frames", type=int, default=300)
    ap.add_argument("--width", type=int, default=320)
    ap.add_argument("--height", type=int, default=240)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--model", default="", help="checkpoint (default: the default one if cached, else the test model)")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--voxel-size", type=float, default=0.05)
    ap.add_argument("--transport", choices=("shm", "default"), default="shm", help="as scim launch's transport:=")
    ap.add_argument("--voxels-period", type=float, default=2.0, help="mapping publish_period_s of /scim/map/voxels (0 = never)")
    ap.add_argument("--subscribe-voxels", action="store_true", help="subscribe to /scim/map/voxels (as RViz would)")
    ap.add_argument("--max-in-flight", type=int, default=0, help="the player's max_in_flight (0 = its default)")
    a = ap.parse_args()
    from scim_ros.allocator import keep_freed_memory

    keep_freed_memory()  # the offline loop runs as the node processes do (scim_ros.allocator)

    from scim_ros.data import bag as bagmod
    from scim_ros.perception import segmentation as seg
    from scim_ros.synth.cache import cached_scene

    model = Path(a.model) if a.model else seg.default_checkpoint_path()
    if not model.is_file():
        from scim_ros.adaptation.pretrain import cached_base_model

        model = cached_base_model("test")
    scene = cached_scene(a.seed, n_frames=a.frames, width=a.width, height=a.height)[0]
    with tempfile.TemporaryDirectory(prefix="bench_graph_") as td:
        tmp = Path(td)
        bag = bagmod.convert_scene(scene, tmp / "scene").path
        print(f"scene {scene.name}: {a.frames} frames {a.width}x{a.height}, model {model.name}, "
              f"{a.threads} threads per process, voxel {a.voxel_size} m")
        off = offline(scene, model, a.threads, a.voxel_size, a.frames)
        print(f"offline (one process, segment + integrate): {off['fps']:.2f} frames/s "
              f"({off['segment_ms']:.0f} ms segment + {off['integrate_ms']:.0f} ms integrate per frame)")
        on = online(bag, model, a.threads, a.voxel_size, a.frames, tmp, a.transport, a.voxels_period,
                    a.subscribe_voxels, a.max_in_flight)
        print(f"online graph (player lossless + segmentation + mapping): {on['fps']:.2f} frames/s "
              f"({on['frames']} frames, {on['timeouts']} timeouts)")
        print(f"ratio online / offline: {on['fps'] / off['fps']:.2f}")
        for n, c in on["counters"].items():
            print(f"{n} counters: " + ", ".join(f"{k} {v}" for k, v in sorted(c.items()) if not k.endswith("_ms")))
            ms = {k: v for k, v in sorted(c.items()) if k.endswith("_ms")}
            if ms:
                print(f"{n} time totals: " + ", ".join(f"{k[:-3]} {v / 1000:.1f} s" for k, v in ms.items()))
    return 0


if __name__ == "__main__":
    sys.exit(main())
