"""From ``/scim/finalize`` to the published pseudo-labels, in the node graph.

Runs the demo graph (``scim launch graph_demo.yaml``: lossless player, segmentation, the mapper process with
mapping, rendering and discovery, the recorder) on a synthetic scene (default 300 frames at 320x240) with the
shipped model and the discovery defaults (200 optimisation calls), and listens on ``/scim/status`` and
``/scim/pseudolabels`` as an operator's tool would. It prints:

- finalize -> done: from the discovery node's first status of the run (``draining``, sent when the player's
  finalize call starts the run) to its ``done`` status (sent after the last pseudo-label); the node's own
  figure for the same span; and when the last ``/scim/pseudolabels`` message arrived;
- the progress the operator sees meanwhile: the number of discovery status messages, the stages, and the
  longest silence between two of them;
- the baseline, measured in the same run: the core's ``run_discovery`` offline in one process on the same
  frames (segmented, integrated and rendered first, not timed), with the same settings.

  python bench/bench_finalize.py                       # 300 frames, 320x240, shipped model, 200 calls
  python bench/bench_finalize.py --frames 100 --n-calls 60

Goal: finalize -> published pseudo-labels within 60 s on 2 cores.  Timings on a shared machine are noisy: the
ratio to the baseline of the same run is the more reliable figure.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]


def online(bag: Path, model: Path, n_calls: int, seed: int, tmp: Path, timeout_s: float) -> dict:
    """The demo graph on ``bag``; the discovery node's statuses and the pseudo-labels with their arrival times."""
    import rclpy
    from sensor_msgs.msg import Image
    from std_msgs.msg import String

    from scim_ros.ros.launcher import LaunchConfig, graph_env
    from scim_ros.ros.qos import make_qos

    config = REPO / "scim_ros" / "config" / "graph_demo.yaml"
    domain = int(os.environ.get("ROS_DOMAIN_ID", str(140 + os.getpid() % 30)))
    env = graph_env(LaunchConfig(path=config, nodes=[], transport="shm", domain_id=domain), dict(os.environ))
    # the listener joins the graph as the nodes do: the same domain, discovery range and transport profile
    os.environ.update({k: env[k] for k in ("ROS_AUTOMATIC_DISCOVERY_RANGE", "ROS_DOMAIN_ID", "FASTRTPS_DEFAULT_PROFILES_FILE",
                                           "FASTDDS_DEFAULT_PROFILES_FILE") if k in env})
    overrides = [f"player.bag={bag}", f"recorder.bag={tmp / 'pseudolabels_bag'}", f"segmentation.model_path={model}",
                 f"discovery.model_path={model}", f"discovery.out_dir={tmp / 'discovery'}",
                 f"discovery.n_calls={n_calls}", f"discovery.seed={seed}"]
    argv = [sys.executable, "-m", "scim_ros.cli.main", "launch", str(config), "--domain-id", str(domain)]
    for o in overrides:
        argv += ["-p", o]

    rclpy.init()
    node = rclpy.create_node("bench_finalize_listener")
    statuses: list[tuple[float, dict]] = []
    pseudo: list[float] = []

    def on_status(m: String) -> None:
        d = json.loads(m.data)
        if d.get("node") == "discovery":
            statuses.append((time.perf_counter(), d))

    node.create_subscription(String, "/scim/status", on_status, make_qos("reliable", 200, "transient_local"))
    node.create_subscription(Image, "/scim/pseudolabels", lambda m: pseudo.append(time.perf_counter()),
                             make_qos("reliable", 50))
    log = open(tmp / "launch.log", "w")  # noqa: SIM115
    proc = subprocess.Popen(argv, cwd=REPO, env=env, stdout=log, stderr=subprocess.STDOUT)
    try:
        end = time.monotonic() + timeout_s
        while proc.poll() is None and time.monotonic() < end:
            rclpy.spin_once(node, timeout_sec=0.1)
        for _ in range(10):
            rclpy.spin_once(node, timeout_sec=0.05)
        if proc.poll() is None:
            proc.terminate()
            raise RuntimeError(f"the graph did not finish within {timeout_s:.0f} s; log: {tmp / 'launch.log'}")
        if proc.returncode != 0:
            raise RuntimeError(f"the graph failed (exit {proc.returncode}):\n" + (tmp / "launch.log").read_text()[-3000:])
    finally:
        if proc.poll() is None:
            proc.kill()
        log.close()
        node.destroy_node()
        rclpy.try_shutdown()
    from scim_ros.data.bag import bag_info

    recorded = bag_info(tmp / "pseudolabels_bag").topics.get("/scim/pseudolabels", ("", 0))[1]
    run = [(t, d) for t, d in statuses if d.get("stage") not in ("ready",)]
    start = next((t for t, d in run if d.get("stage") == "draining"), None)
    done = next(((t, d) for t, d in run if d.get("stage") == "done"), None)
    if start is None or done is None:
        raise RuntimeError(f"no discovery run seen on /scim/status (stages: {[d.get('stage') for _, d in statuses]})")
    during = [t for t, _ in run if start <= t <= done[0]]
    firsts: dict[str, float] = {}
    for t, d in run:
        if start <= t <= done[0]:
            firsts.setdefault(str(d.get("stage")), t)
    names = list(firsts)
    spans = {n: (firsts[names[i + 1]] if i + 1 < len(names) else done[0]) - firsts[n] for i, n in enumerate(names[:-1])}
    return {"finalize_to_done_s": done[0] - start, "node_seconds": float(done[1].get("seconds", float("nan"))),
            "last_pseudolabel_s": (max(pseudo) - start) if pseudo else float("nan"), "pseudolabels": len(pseudo), "recorded": recorded,
            "status_messages": len(during), "longest_silence_s": float(np.max(np.diff(during))) if len(during) > 1 else 0.0,
            "stages": names, "spans": spans,
            "timings": done[1].get("timings", {}), "novel": done[1].get("novel"), "frames": done[1].get("frames")}


def offline(scene: Path, model: Path, n_calls: int, seed: int) -> dict:
    """The core alone: records of the same frames as the graph builds them, then ``run_discovery`` (timed)."""
    from scim_ros.data.scene import Scene
    from scim_ros.discovery import pipeline as dc
    from scim_ros.mapping.config import MapConfig
    from scim_ros.mapping.semantic_map import SemanticMap
    from scim_ros.perception import segmentation as seg

    segmenter = seg.load_checkpoint(model)
    smap = SemanticMap(**MapConfig().map_kwargs())
    records = dc.build_records(list(Scene.open(scene).frames()), segmenter, smap, feature_step=1)
    cfg = dc.DiscoveryConfig(n_calls=n_calls, seed=seed, delta=float(segmenter.delta))
    t0 = time.perf_counter()
    res = dc.run_discovery(records, smap.surface(), cfg, features_fn=dc.segmenter_features_fn(segmenter))
    return {"seconds": time.perf_counter() - t0, "timings": res.timings, "novel": res.n_novel}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--frames", type=int, default=300)
    ap.add_argument("--width", type=int, default=320)
    ap.add_argument("--height", type=int, default=240)
    ap.add_argument("--seed", type=int, default=0, help="scene and discovery seed")
    ap.add_argument("--n-calls", type=int, default=200)
    ap.add_argument("--model", default="", help="checkpoint (default: the shipped base model)")
    ap.add_argument("--timeout", type=float, default=1200.0, help="seconds the whole graph run may take")
    ap.add_argument("--no-baseline", action="store_true", help="skip the offline core run")
    a = ap.parse_args()

    from scim_ros.allocator import keep_freed_memory
    from scim_ros.data import bag as bagmod
    from scim_ros.perception import segmentation as seg
    from scim_ros.synth.cache import cached_scene

    keep_freed_memory()  # the offline core runs as the node processes do
    model = Path(a.model) if a.model else seg.default_checkpoint_path()
    scene = cached_scene(a.seed, n_frames=a.frames, width=a.width, height=a.height)[0]
    with tempfile.TemporaryDirectory(prefix="bench_finalize_") as td:
        tmp = Path(td)
        bag = bagmod.convert_scene(scene, tmp / "scene").path
        print(f"scene {scene.name}: {a.frames} frames {a.width}x{a.height}, model {model.name}, {a.n_calls} calls, "
              f"cpu count {os.cpu_count()}, load avg {os.getloadavg()[0]:.1f}", flush=True)
        on = online(bag, model, a.n_calls, a.seed, tmp, a.timeout)
    print(f"graph: finalize -> done {on['finalize_to_done_s']:.1f} s (the node's own figure {on['node_seconds']:.1f} s); "
          f"last of {on['pseudolabels']} pseudo-labels at {on['last_pseudolabel_s']:.1f} s ({on['recorded']} in the "
          f"recorder's bag); {on['frames']} frames, "
          f"{on['novel']} novel classes", flush=True)
    print(f"progress on /scim/status: {on['status_messages']} messages, longest silence {on['longest_silence_s']:.1f} s; "
          "seconds from each stage's first status to the next stage's: "
          + ", ".join(f"{k} {v:.1f}" for k, v in on["spans"].items()))
    t = on["timings"]
    core = sum(float(t.get(s, 0.0)) for s in ("sampling", "descriptors", "search", "assignment", "pseudolabels"))
    print(f"in the node: core discovery {core:.1f} s (search {t.get('search', 0):.1f}, assignment "
          f"{t.get('assignment', 0):.1f}); rendering, draining and publishing {on['node_seconds'] - core:.1f} s")
    if not a.no_baseline:
        off = offline(scene, model, a.n_calls, a.seed)
        print(f"baseline, the core offline on the same frames: {off['seconds']:.1f} s ({off['novel']} novel classes); "
              f"graph finalize -> done / core offline: {on['finalize_to_done_s'] / off['seconds']:.2f}")
    print(f"goal: finalize -> published pseudo-labels <= 60 s: {'met' if on['finalize_to_done_s'] <= 60 else 'NOT met'}")
    return 0


if __name__ == "__main__":
    sys.path.insert(0, str(REPO))
    raise SystemExit(main())
