"""Fault injection: each node process of the graph is killed (SIGKILL) in turn mid-run. The launcher must stop the
others cleanly, say which node died, and leave the recorded bag either complete or marked incomplete and
recoverable (`scim recover`)."""

from __future__ import annotations

import json
import os
import queue
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest
import yaml

from scim_ros.data import bag
from scim_ros.ros import launcher

pytestmark = [pytest.mark.ros, pytest.mark.slow]
REPO = Path(__file__).resolve().parents[2]
PROCESSES = {"player": "player_node", "segmentation": "segmentation_node", "mapper": "discovery_node",
             "recorder": "recorder_node"}


@pytest.fixture(scope="module")
def inputs(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path]:
    from scim_ros.adaptation.pretrain import cached_base_model
    from scim_ros.synth.cache import cached_scene

    tmp = tmp_path_factory.mktemp("faults")
    scene = cached_scene(0, novel=("television",), n_frames=40, width=160, height=120)[0]
    return bag.convert_scene(scene, tmp / "scene").path, cached_base_model("test")


def graph_config(path: Path, src: Path, model: Path, out: Path) -> Path:
    nodes = [
        {"name": "player", "module": "scim_ros.ros.nodes.player_node", "parameters": [{
            "bag": str(src), "wait_for_topics": ["/scim/map/keyframes"], "wait_for_subscribers": 3,
            "call_finalize": True, "start_delay_s": 1.0}]},
        {"name": "segmentation", "module": "scim_ros.ros.nodes.segmentation_node",
         "parameters": [{"model_path": str(model), "threads": 1, "feature_every": 2}]},
        {"name": "mapper", "module": "scim_ros.ros.nodes.discovery_node", "ros_nodes": ["mapping", "rendering", "discovery"],
         "parameters": [{"mapping": {"voxel_size": 0.05, "threads": 1},
                         "discovery": {"model_path": str(model), "threads": 1, "n_calls": 20, "frame_step": 2,
                                       "samples_per_frame": 40, "min_novel_pixels": 200}}]},
        {"name": "recorder", "module": "scim_ros.ros.nodes.recorder_node", "end": True, "parameters": [{
            "bag": str(out), "flush_period_s": 0.2, "stop_on_topic": "", "stop_after": ["/scim/pseudolabels/classes:1"],
            "topics": ["/camera/color/image_raw:sensor_msgs/msg/Image", "/scim/pseudolabels:sensor_msgs/msg/Image",
                       "/scim/pseudolabels/classes:std_msgs/msg/String"]}]},
    ]
    path.write_text(yaml.safe_dump({"launch": {"transport": "shm", "grace_period_s": 5.0, "check_domain_s": 0,
                                               "domain_id": 203 + os.getpid() % 25}, "nodes": nodes}))
    return path


@pytest.mark.parametrize("victim", sorted(PROCESSES))
def test_a_killed_node_stops_the_graph_cleanly(victim: str, inputs: tuple[Path, Path], tmp_path: Path) -> None:
    src, model = inputs
    out = tmp_path / "recorded"
    cfg = graph_config(tmp_path / "graph.yaml", src, model, out)
    launch = subprocess.Popen([sys.executable, "-m", "scim_ros.cli.main", "launch", str(cfg)], cwd=REPO,
                              stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                              env=dict(os.environ, OMP_NUM_THREADS="1"))
    lines: queue.Queue[str] = queue.Queue()
    log: list[str] = []
    threading.Thread(target=lambda: [lines.put(x) for x in launch.stdout], daemon=True).start()
    try:
        t0 = time.monotonic()
        while time.monotonic() - t0 < 180:   # mid-run: the player is playing and the recorder has flushed frames
            try:
                line = lines.get(timeout=1.0)
            except queue.Empty:
                continue
            log.append(line)
            if "[player" in line and "playing" in line:
                break
        else:
            raise AssertionError("the graph did not start playing:\n" + "".join(log[-60:]))
        marker = bag.partial_path(out) / bag.INCOMPLETE
        t1 = time.monotonic()
        while time.monotonic() - t1 < 120:   # until the recorder has made frames durable
            try:
                if json.loads(marker.read_text())["flushed_messages"] >= 5:
                    break
            except (OSError, ValueError, KeyError):
                pass
            time.sleep(0.1)
        else:
            raise AssertionError("nothing was recorded:\n" + "".join(log[-60:]))
        pid = launcher.node_processes(launch.pid).get(PROCESSES[victim])
        assert pid is not None, f"no {victim} process under the launcher"
        os.kill(pid, signal.SIGKILL)
        rc = launch.wait(timeout=90)
    finally:
        if launch.poll() is None:
            launch.kill()
            launch.wait()
    time.sleep(0.5)
    while not lines.empty():
        log.append(lines.get())
    text = "".join(log)
    assert rc == 1, text[-4000:]
    assert f"{victim} failed (exit -9): stopping all nodes" in text, text[-4000:]
    for other in set(PROCESSES) - {victim}:   # every other node was stopped cleanly, or had already finished
        assert (f"{other} stopped (exit 0)" in text or f"{other} finished" in text
                or f"{other} exited with 0" in text), (other, text[-4000:])
    assert "Traceback" not in text, text[-4000:]
    # the recording: a complete bag, or an interrupted one that `scim recover` completes
    if (out / "metadata.yaml").exists():
        assert bag.bag_info(out).message_count > 0
    else:
        partial = bag.partial_path(out)
        assert (partial / bag.INCOMPLETE).exists(), text[-3000:]
        from scim_ros.cli import recover

        assert recover.main([str(out)]) == 0 and bag.bag_info(out).message_count > 0
