"""Clean exits: every node process, stopped with SIGINT in each phase a test can reach on purpose, exits 0 within the
launchers' grace period without a traceback or a "fatal" line: idle right after its first status ("ready"), the
mapper process while its module is imported, while its nodes are built, while it integrates and while its discovery
runs, the segmentation node with frames queued, the trainer between epochs, and a launched graph stopped with
SIGINT to the launcher.

The processes run as a launcher starts them (``python -m scim_ros.ros.nodes.<name>_node --ros-args ...``) with the
shared-memory transport profile in a ROS domain of their own; the probe node of the test joins that domain.
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import pytest
import yaml

rclpy = pytest.importorskip("rclpy")

from node_graph import (  # noqa: E402
    Graph,
    Probe,
    frame_messages,
    frame_topics,
    tiny_scene_frames,
    write_pseudolabel_bag,
)

pytestmark = [pytest.mark.ros, pytest.mark.slow]
REPO = Path(__file__).resolve().parents[2]
DOMAIN = 230 - os.getpid() % 29  # 202..230: beside conftest's 100..199, the test's own graph
ENV = {"ROS_AUTOMATIC_DISCOVERY_RANGE": "LOCALHOST", "ROS_DOMAIN_ID": str(DOMAIN),
       "FASTDDS_DEFAULT_PROFILES_FILE": str(REPO / "scim_ros" / "config" / "fastdds_shm.xml")}
IMAGE = "/camera/color/image_raw:sensor_msgs/msg/Image"
GRACE_S = 5.0  # the launchers' time between SIGINT and SIGTERM
# the mapper on the tiny scene (oracle semantics): a small map, and a discovery whose search outlasts the test
MAPPER_PARAMS = {
    "mapping": {"voxel_size": 0.05, "block_count": 2000, "threads": 1, "pose_type": "pose_stamped",
                "status_period_s": 0.5},
    "discovery": {"delta": "1.0", "frame_step": 2, "samples_per_frame": 40, "n_calls": 500, "threads": 1,
                  "descriptors": ["segmentation", "visual"], "min_novel_pixels": 200, "ack_timeout_s": 1.0},
}


@pytest.fixture
def graph(tmp_path: Path):
    g, probe = Graph(tmp_path, ENV), Probe(domain_id=DOMAIN)
    try:
        yield g, probe
    finally:
        g.stop_all()
        probe.close()


def stage_seen(probe: Probe, node: str, stages: tuple[str, ...] | None = None) -> bool:
    """Whether ``node`` reported on /scim/status (in one of ``stages``)."""
    return any(stages is None or d.get("stage") in stages for d in probe.of(node))


def assert_clean_stop(g: Graph, name: str) -> str:
    """SIGINT, then exit 0 within the launchers' grace period, with nothing in the log that looks like a crash."""
    t0 = time.monotonic()
    rc = g.stop(name, timeout=10.0)
    took = time.monotonic() - t0
    log = g.log(name)
    assert rc == 0, f"{name} exited with {rc}:\n{log[-4000:]}"
    assert took < GRACE_S, f"{name} took {took:.1f} s to stop"
    assert "Traceback" not in log and "fatal" not in log.lower(), log[-4000:]
    return log


def mapper_params(tmp: Path) -> list[str]:
    path = tmp / "mapper.yaml"
    path.write_text(yaml.safe_dump({n: {"ros__parameters": v} for n, v in MAPPER_PARAMS.items()}))
    return ["--params-file", str(path)]


def feed(probe: Probe, frames: list[Any]) -> list[Any]:
    """Publish ``frames`` to the mapper once it subscribes; returns the box its keyframes arrive in."""
    from geometry_msgs.msg import PoseStamped

    from scim_ros.ros.qos import make_qos

    keyframes: list[Any] = []
    probe.node.create_subscription(PoseStamped, "/scim/map/keyframes", keyframes.append, make_qos("reliable", 100))
    pubs = {t: probe.node.create_publisher(ty, t, make_qos("reliable", 100)) for t, ty in frame_topics().items()}
    assert probe.spin_until(lambda: all(p.get_subscription_count() > 0 for p in pubs.values()), 30), "mapper did not subscribe"
    for fr in frames:
        for t, msg in frame_messages(fr).items():
            pubs[t].publish(msg)
    return keyframes


@pytest.fixture(scope="module")
def scene_bag(tmp_path_factory) -> Path:
    from scim_ros.data import bag as bagmod
    from scim_ros.synth.cache import cached_scene

    scene = cached_scene(0, novel=("television",), n_frames=20, width=160, height=120)[0]
    return bagmod.convert_scene(scene, tmp_path_factory.mktemp("shutdown") / "scene").path


# kind -> (module, ros args, node whose first status says it is up); the player waits for subscribers that never come
IDLE = {
    "segmentation": ("segmentation_node", ["-p", "threads:=1"], "segmentation"),
    "mapper": ("discovery_node", ["-p", "threads:=1"], "discovery"),
    "mapping": ("mapping_node", ["-p", "threads:=1"], "mapping"),
    "player": ("player_node", ["-p", "wait_for_subscribers:=5", "-p", "startup_timeout_s:=120.0",
                               "-p", "status_period_s:=0.2"], "player"),
    "recorder": ("recorder_node", ["-p", f"topics:=['{IMAGE}']", "-p", "stop_on_topic:=''",
                                   "-p", "status_period_s:=0.2"], "recorder"),
}


@pytest.mark.parametrize("kind", sorted(IDLE))
def test_sigint_when_idle_exits_0(graph, kind: str, tmp_path: Path, scene_bag: Path) -> None:
    g, probe = graph
    module, args, node = IDLE[kind]
    if kind == "player":
        args = [*args, "-p", f"bag:={scene_bag}"]
    elif kind == "recorder":
        args = [*args, "-p", f"bag:={tmp_path / 'out'}"]
    g.start(kind, f"scim_ros.ros.nodes.{module}", args)
    assert probe.spin_until(lambda: stage_seen(probe, node), 120, g), f"{kind} did not come up:\n{g.log(kind)}"
    assert_clean_stop(g, kind)
    if kind == "recorder":  # stopped by the signal, the recording is complete
        from scim_ros.data import bag as bagmod

        assert bagmod.bag_info(tmp_path / "out").message_count == 0


def handles_sigterm(pid: int) -> bool:
    """Whether the process catches SIGTERM (Linux): Python does not by default, so the node package's handlers
    are in place (the node module goes on importing rclpy and torch for seconds after that)."""
    status = Path(f"/proc/{pid}/status").read_text()
    caught = int(next(line for line in status.splitlines() if line.startswith("SigCgt:")).split()[1], 16)
    return bool(caught >> (signal.SIGTERM - 1) & 1)


@pytest.mark.parametrize("phase", ["import", "start-up"])
def test_sigint_while_the_mapper_starts_exits_0(graph, phase: str) -> None:
    """While the node module is imported (its handlers are in place), and while the nodes are built (the mapping
    node is on the graph, discovery still loads its model)."""
    g, probe = graph
    p = g.start("mapper", "scim_ros.ros.nodes.discovery_node", ["-p", "threads:=1"])
    if phase == "import":
        assert probe.spin_until(lambda: p.poll() is not None or handles_sigterm(p.pid), 60), g.log("mapper")
    else:
        assert probe.spin_until(lambda: "mapping" in probe.node.get_node_names(), 120, g), g.log("mapper")
        assert not stage_seen(probe, "discovery", ("ready",))
    assert_clean_stop(g, "mapper")
    assert not stage_seen(probe, "discovery", ("ready",))


def test_sigint_while_the_mapper_integrates_exits_0(graph, tmp_path: Path) -> None:
    g, probe = graph
    g.start("mapper", "scim_ros.ros.nodes.discovery_node", mapper_params(tmp_path))
    assert probe.spin_until(lambda: stage_seen(probe, "discovery", ("ready",)), 120, g), g.log("mapper")
    frames = tiny_scene_frames()
    keyframes = feed(probe, frames)
    assert probe.spin_until(lambda: len(keyframes) > 0, 60, g), g.log("mapper")  # the rest are queued or on the way
    assert_clean_stop(g, "mapper")


def test_sigint_while_discovery_runs_exits_0(graph, tmp_path: Path) -> None:
    g, probe = graph
    g.start("mapper", "scim_ros.ros.nodes.discovery_node", mapper_params(tmp_path))
    assert probe.spin_until(lambda: stage_seen(probe, "discovery", ("ready",)), 120, g), g.log("mapper")
    frames = tiny_scene_frames()
    keyframes = feed(probe, frames)
    # the mapper's readers may match the probe's writers after their first frame went out: that one is lost
    assert probe.spin_until(lambda: len(keyframes) >= len(frames) - 2, 120, g), (len(keyframes), probe.of("mapping")[-1:])
    probe.spin_until(lambda: False, 1.0)  # the last ones integrate
    r = probe.finalize()
    assert r.success, r.message
    assert probe.spin_until(lambda: stage_seen(probe, "discovery", ("search",)), 240, g), probe.of("discovery")[-3:]
    assert_clean_stop(g, "mapper")
    assert not stage_seen(probe, "discovery", ("done", "failed")), probe.of("discovery")[-1]


def test_sigint_with_frames_queued_for_segmentation_exits_0(graph) -> None:
    import numpy as np
    from sensor_msgs.msg import Image

    from scim_ros.data import conversions as cv
    from scim_ros.ros.qos import make_qos

    g, probe = graph
    g.start("segmentation", "scim_ros.ros.nodes.segmentation_node",
            ["-p", "threads:=1", "-p", "queue_size:=50", "-p", "batch_size:=1"])
    assert probe.spin_until(lambda: stage_seen(probe, "segmentation", ("ready",)), 120, g), g.log("segmentation")
    labels: list[Any] = []
    probe.node.create_subscription(Image, "/scim/semantics/labels", labels.append, make_qos("reliable", 100))
    pub = probe.node.create_publisher(Image, "/camera/color/image_raw", make_qos("reliable", 100))
    assert probe.spin_until(lambda: pub.get_subscription_count() > 0, 30), "segmentation did not subscribe"
    rng = np.random.default_rng(0)
    for i in range(30):
        img = rng.integers(0, 255, (480, 640, 3), dtype=np.uint8)
        pub.publish(cv.numpy_to_image(img, "rgb8", cv.make_header(1_000_000_000 + i, "camera", "rclpy"), "rclpy"))
    assert probe.spin_until(lambda: len(labels) > 0, 120, g), g.log("segmentation")  # busy, the rest queued
    assert len(labels) < 30
    assert_clean_stop(g, "segmentation")


def test_sigint_while_the_trainer_trains_exits_0(graph, tmp_path: Path) -> None:
    """Between epochs (the trainer has no idle phase): it stops after the epoch in progress."""
    g, probe = graph
    bag = write_pseudolabel_bag(tmp_path / "pl", 48, 64)
    g.start("trainer", "scim_ros.ros.nodes.trainer_node",
            ["-p", f"bag:={bag}", "-p", f"out:={tmp_path / 'adapted.pt'}", "-p", "epochs:=1000", "-p", "batch_size:=2",
             "-p", "crop:=32", "-p", "max_iters_per_epoch:=1", "-p", "threads:=1"])
    assert probe.spin_until(lambda: stage_seen(probe, "trainer", ("training",)), 180, g), g.log("trainer")
    assert_clean_stop(g, "trainer")
    assert not stage_seen(probe, "trainer", ("done", "failed"))


def test_launched_graph_stopped_by_sigint_exits_0(tmp_path: Path) -> None:
    """SIGINT to the launcher: it stops both nodes, reports each one's exit code (0) and exits 0."""
    cfg = tmp_path / "graph.yaml"
    cfg.write_text(yaml.safe_dump({
        "launch": {"transport": "shm", "domain_id": DOMAIN, "grace_period_s": GRACE_S},
        "nodes": [
            {"name": "segmentation", "module": "scim_ros.ros.nodes.segmentation_node",
             "parameters": [{"threads": 1}], "env": {"OMP_NUM_THREADS": "1"}},
            {"name": "recorder", "module": "scim_ros.ros.nodes.recorder_node",
             "parameters": [{"bag": str(tmp_path / "out"), "topics": [IMAGE], "stop_on_topic": ""}]},
        ]}))
    p = subprocess.Popen([sys.executable, "-m", "scim_ros.cli.main", "launch", str(cfg)], cwd=REPO, text=True,
                         stdout=subprocess.PIPE, stderr=subprocess.STDOUT, env=dict(os.environ, PYTHONUNBUFFERED="1"))
    seen: list[str] = []
    try:
        while not (any("[segmentation" in s and "loaded" in s for s in seen)
                   and any("[recorder" in s and "recording" in s for s in seen)):
            line = p.stdout.readline()
            assert line, "".join(seen)
            seen.append(line)
        p.send_signal(signal.SIGINT)
        out, _ = p.communicate(timeout=60)
    finally:
        if p.poll() is None:
            p.kill()
            p.wait()
    out = "".join(seen) + out
    assert p.returncode == 0, out
    assert "segmentation stopped (exit 0)" in out and "recorder stopped (exit 0)" in out, out
    assert "Traceback" not in out and "fatal" not in out.lower() and "escalating" not in out, out
