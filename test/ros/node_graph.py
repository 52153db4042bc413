"""Node processes and an in-process probe node: the graph tests start nodes as processes (as a launcher does) and
watch them from the test through ``/scim/status`` and the finalize service."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import rclpy

REPO = Path(__file__).resolve().parents[2]


class Graph:
    """Node processes with their logs; every process is stopped (by its pid) at the end. ``env``: variables set
    for every process besides the test's own environment (a private domain, a transport profile)."""

    def __init__(self, log_dir: Path, env: dict[str, str] | None = None) -> None:
        self.log_dir = log_dir
        self.procs: dict[str, subprocess.Popen] = {}
        self.env = dict(os.environ, PYTHONUNBUFFERED="1", PYTHONFAULTHANDLER="1", OMP_NUM_THREADS="1", **(env or {}))

    def start(self, name: str, module: str, ros_args: list[str]) -> subprocess.Popen:
        log = open(self.log_dir / f"{name}.log", "w")  # noqa: SIM115 - closed with the process
        p = subprocess.Popen([sys.executable, "-m", module, "--ros-args", *ros_args], cwd=REPO, env=self.env,
                             stdout=log, stderr=subprocess.STDOUT)
        self.procs[name] = p
        return p

    def log(self, name: str) -> str:
        return (self.log_dir / f"{name}.log").read_text()

    def stop(self, name: str, timeout: float = 15.0) -> int | None:
        p = self.procs[name]
        if p.poll() is None:
            p.send_signal(signal.SIGINT)
            try:
                p.wait(timeout)
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait(5)
        return p.returncode

    def stop_all(self) -> None:
        for name in list(self.procs):
            self.stop(name)

    def check_alive(self) -> None:
        for name, p in self.procs.items():
            if name != "player" and p.poll() is not None:
                log = self.log(name)
                fatal = log.find("Fatal Python error")  # faulthandler: the stacks of every thread
                raise AssertionError(f"{name} exited with {p.returncode}:\n"
                                     + (log[fatal:fatal + 6000] if fatal >= 0 else log[-3000:]))


class Probe:
    """An rclpy node in the test process: status messages, pseudo-labels, the finalize client (in the test's
    ROS domain, or ``domain_id``)."""

    def __init__(self, domain_id: int | None = None) -> None:
        from std_msgs.msg import String
        from std_srvs.srv import Trigger

        from scim_ros.ros.qos import make_qos

        self.ctx = rclpy.Context()
        rclpy.init(context=self.ctx, domain_id=domain_id)
        self.node = rclpy.create_node("e2e_probe", context=self.ctx)
        self.ex = rclpy.executors.SingleThreadedExecutor(context=self.ctx)
        self.ex.add_node(self.node)
        self.status: list[dict] = []
        on_status = lambda m: self.status.append(json.loads(m.data))  # noqa: E731
        # volatile: matches every publisher; transient-local as well: the nodes' StatusPublisher keeps its
        # last stages, so a "ready" sent before the probe was matched still arrives (a status published
        # before both matched may arrive twice: the checks filter, they do not count)
        self.node.create_subscription(String, "/scim/status", on_status, make_qos("reliable", 100))
        self.node.create_subscription(String, "/scim/status", on_status,
                                      make_qos("reliable", 100, "transient_local"))
        self.finalize_cli = self.node.create_client(Trigger, "/scim/finalize")
        self._Trigger = Trigger

    def spin_until(self, cond, timeout: float, graph: Graph | None = None) -> bool:
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            if cond():
                return True
            self.ex.spin_once(timeout_sec=0.05)
            if graph is not None:
                graph.check_alive()
        return bool(cond())

    def finalize(self) -> Any:
        assert self.finalize_cli.wait_for_service(timeout_sec=60), "no /scim/finalize service"
        fut = self.finalize_cli.call_async(self._Trigger.Request())
        assert self.spin_until(fut.done, 30), "finalize did not answer"
        return fut.result()

    def of(self, node: str) -> list[dict]:
        return [d for d in self.status if d.get("node") == node]

    def close(self) -> None:
        self.node.destroy_node()
        self.ex.shutdown()
        rclpy.shutdown(context=self.ctx)


def tiny_scene_frames(n: int = 12) -> list[Any]:
    """The first ``n`` frames of the small synthetic scene with a television (160x120, cached)."""
    from scim_ros.data.scene import Scene
    from scim_ros.synth.cache import cached_scene

    path = cached_scene(0, novel=("television",), n_frames=20, width=160, height=120)[0]
    return list(Scene.open(path).frames())[:n]


def oracle_semantics(fr: Any) -> tuple[Any, Any]:
    """A perfect base model: ground truth for known classes, the novel TV predicted as wall with
    high uncertainty (what the paper's uncertainty is for)."""
    import numpy as np

    novel = fr.labels == 25
    labels = np.where(novel, 1, fr.labels).astype(np.uint16)
    unc = np.where(novel, 5.0, 0.1).astype(np.float32)
    return labels, unc


def frame_topics() -> dict[str, Any]:
    """What the mapper process subscribes, topic -> message type, in the order :func:`frame_messages` sends."""
    from geometry_msgs.msg import PoseStamped
    from sensor_msgs.msg import CameraInfo, Image

    return {"/camera/color/image_raw": Image, "/camera/depth/image_raw": Image, "/camera/color/camera_info": CameraInfo,
            "/camera/pose": PoseStamped, "/scim/semantics/features": Image, "/scim/semantics/uncertainty": Image,
            "/scim/semantics/labels": Image}


def frame_messages(fr: Any, features: Any = None) -> dict[str, Any]:
    """One scene frame as the mapper's input messages (oracle semantics; ``features`` F x h x w when given),
    labels last as the segmentation node sends them."""
    import numpy as np

    from scim_ros.data import conversions as cv

    hdr = cv.make_header(fr.stamp_ns, "camera", "rclpy")
    labels, unc = oracle_semantics(fr)
    msgs = {"/camera/color/image_raw": cv.numpy_to_image(fr.color, "rgb8", hdr, "rclpy"),
            "/camera/depth/image_raw": cv.numpy_to_image(np.round(fr.depth * 1000).astype(np.uint16), "16UC1", hdr,
                                                         "rclpy"),
            "/camera/color/camera_info": cv.make_camera_info(fr.K, fr.color.shape[1], fr.color.shape[0], hdr, "rclpy"),
            "/camera/pose": cv.matrix_to_pose_stamped(fr.pose, hdr, "rclpy")}
    if features is not None:
        msgs["/scim/semantics/features"] = cv.numpy_to_image(
            np.ascontiguousarray(features.transpose(1, 2, 0)), f"32FC{features.shape[0]}", hdr, "rclpy")
    msgs["/scim/semantics/uncertainty"] = cv.numpy_to_image(unc, "32FC1", hdr, "rclpy")
    msgs["/scim/semantics/labels"] = cv.numpy_to_image(labels, "mono16", hdr, "rclpy")
    return msgs


def write_pseudolabel_bag(path: Path, height: int, width: int, frames: int = 6) -> Path:
    """A recorded pseudo-label bag as the trainer reads it: random colour, the known class 5 below the novel
    class 43, and the class table."""
    import numpy as np

    from scim_ros.data import bag as bagmod
    from scim_ros.data import conversions as cv

    rng = np.random.default_rng(0)
    with bagmod.BagWriter(path) as w:
        for t, ty in (("/camera/color/image_raw", "sensor_msgs/msg/Image"), ("/scim/pseudolabels", "sensor_msgs/msg/Image"),
                      ("/scim/pseudolabels/classes", "std_msgs/msg/String")):
            w.add_topic(t, ty)
        for i in range(frames):
            s = 1_000 + i
            hdr = cv.make_header(s, "camera", "rosbags")
            w.write("/camera/color/image_raw", s, cv.numpy_to_image(
                rng.integers(0, 255, (height, width, 3), dtype=np.uint8), "rgb8", hdr, "rosbags"))
            pl = np.full((height, width), 5, np.uint16)
            pl[: height // 2] = 43
            w.write("/scim/pseudolabels", s, cv.numpy_to_image(pl, "mono16", hdr, "rosbags"))
        classes = '{"5": {"name": "bed", "kind": "known"}, "43": {"name": "c1", "kind": "novel"}}'
        w.write("/scim/pseudolabels/classes", 2_000, cv.msg_types("rosbags").String(data=classes))
    return path
