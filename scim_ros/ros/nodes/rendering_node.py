"""Rendering node (paper step 3): ray-cast the semantic map into camera poses.

Publishes ``/scim/render/depth`` (32FC1 m, 0 = no hit), ``/scim/render/labels`` (mono16),
``/scim/render/uncertainty`` (32FC1, NaN = no hit) and ``/scim/render/voxel_ids`` (32SC1, -1 = no
hit), each with the header (stamp, frame_id) of the frame whose pose was rendered.

It shares the map of its process (:class:`scim_ros.ros.map_store.MapStore`): ``mapping_node``
and ``discovery_node`` start it beside the mapping node. Renders happen

* for the finalize step (the discovery node calls :meth:`RenderingNode.render_keyframe` for every
  recorded keyframe),
* on ``/scim/render/keyframes`` (std_srvs/Trigger): every keyframe is rendered again and
  published, in a worker thread (the call answers at once with the number of keyframes),
* with ``render_requests: true``, for every PoseStamped on ``/scim/render/request`` (intrinsics and
  size from the latest ``/camera/color/camera_info``).

Standalone (``python -m scim_ros.ros.nodes.rendering_node``) it loads ``map_path`` (a map saved by the
mapping node's ``/scim/map/save``, keyframes included) and serves the same requests.
"""

from __future__ import annotations

import threading
from typing import Any

import numpy as np
from geometry_msgs.msg import PoseStamped
from rclpy.callback_groups import MutuallyExclusiveCallbackGroup
from rclpy.node import Node
from sensor_msgs.msg import CameraInfo, Image
from std_srvs.srv import Trigger

from scim_ros.data import conversions as cv
from scim_ros.ros import runtime
from scim_ros.ros.map_store import Keyframe, MapStore
from scim_ros.ros.params import declare
from scim_ros.ros.qos import make_qos, qos_from_params
from scim_ros.ros.settings import node_settings

NODE_NAME = "rendering"
INFO_TOPIC = "/camera/color/camera_info"
RENDER_TOPICS = {"depth": "/scim/render/depth", "labels": "/scim/render/labels",
                 "uncertainty": "/scim/render/uncertainty", "voxel_ids": "/scim/render/voxel_ids"}
KEYFRAMES_SERVICE = "/scim/render/keyframes"
REQUEST_TOPIC = "/scim/render/request"

PARAMS = node_settings(NODE_NAME)


class RenderingNode(Node):
    """Thin shell around ``SemanticMap.render`` (``scim_ros.mapping.rendering``)."""

    def __init__(self, store: MapStore | None = None, **node_kwargs: Any) -> None:
        super().__init__(NODE_NAME, **node_kwargs)
        self.values = v = declare(self, PARAMS)
        self.counters = runtime.Counters()
        if store is None:
            store = MapStore()
            if not v["map_path"]:
                raise ValueError("the standalone rendering node needs parameter map_path (a map saved by "
                                 "/scim/map/save); inside mapping_node / discovery_node it shares their map")
            n = store.load(v["map_path"], device=str(v["map_device"]))
            self.get_logger().info(f"loaded {v['map_path']} with {n} keyframes")
        self.store = store
        qos_out = make_qos("reliable", int(v["publish_depth"]))
        self.pubs = {k: self.create_publisher(Image, t, qos_out) for k, t in RENDER_TOPICS.items()}
        self.acks = runtime.AckPacer(self.pubs.values(), float(v["ack_timeout_s"]), int(v["ack_every"]))
        self.status = runtime.StatusPublisher(self, counters=self.counters)
        self._cbg = MutuallyExclusiveCallbackGroup()
        self.create_service(Trigger, KEYFRAMES_SERVICE, self._on_render_keyframes, callback_group=self._cbg)
        self._latest_info: tuple[np.ndarray, int, int] | None = None
        if v["render_requests"]:
            qos = qos_from_params(v)
            g = lambda name, fn: runtime.guarded(self, self.counters, name, fn)  # noqa: E731
            self.create_subscription(CameraInfo, INFO_TOPIC, g("camera_info", self._on_info), qos,
                                     callback_group=self._cbg)
            self.create_subscription(PoseStamped, REQUEST_TOPIC, g("request", self._on_request), qos,
                                     callback_group=self._cbg)
        self._job: threading.Thread | None = None
        self._stop = threading.Event()

    # ------------------------------------------------------------------ API (any thread)
    def render(self, K: np.ndarray, pose: np.ndarray, width: int, height: int) -> Any:
        """``scim_ros.mapping.rendering.Rendering`` of the shared map (holds the map lock while ray-casting)."""
        with self.store.lock:
            if self.store.map is None:
                raise RuntimeError("no map to render")
            return self.store.map.render(K, pose, int(width), int(height))

    def publish(self, rendering: Any, header: Any, stop: threading.Event | None = None) -> None:
        """The four render images with ``header``; every ``ack_every`` renderings waits for acknowledgements
        (``ack_timeout_s``) unless this node or the caller (``stop``) is stopping. The end of a burst calls
        :meth:`flush_acks`."""
        r = rendering
        msgs = {"depth": cv.numpy_to_image(r.depth.astype(np.float32), "32FC1", header, "rclpy"),
                "labels": cv.numpy_to_image(r.labels.astype(np.uint16), "mono16", header, "rclpy"),
                "uncertainty": cv.numpy_to_image(r.uncertainty.astype(np.float32), "32FC1", header, "rclpy"),
                "voxel_ids": cv.numpy_to_image(r.voxel_ids_int32(), "32SC1", header, "rclpy")}
        for k, m in msgs.items():
            self.pubs[k].publish(m)
        self.acks.sent(stop or self._stop)
        self.counters.inc("renderings_out")

    def flush_acks(self, stop: threading.Event | None = None) -> bool:
        """Wait (``ack_timeout_s``) until the subscribers acknowledged every rendering published so far."""
        return self.acks.flush(stop or self._stop)

    def render_keyframe(self, kf: Keyframe, publish: bool = True, stop: threading.Event | None = None) -> Any:
        """Render one keyframe (and publish it with its own stamp and frame id; ``stop`` as in :meth:`publish`)."""
        r = self.render(kf.K, kf.pose, kf.width, kf.height)
        if publish:
            self.publish(r, cv.make_header(kf.stamp_ns, kf.frame_id, "rclpy"), stop)
        return r

    # ------------------------------------------------------------------ ROS callbacks
    def _on_render_keyframes(self, request: Any, response: Any) -> Any:
        if self._job is not None and self._job.is_alive():
            response.success, response.message = False, "already rendering the keyframes"
            return response
        kfs = self.store.snapshot_keyframes()
        if not kfs:
            response.success, response.message = False, "no keyframes yet: nothing has been integrated into the map"
            return response
        self._job = threading.Thread(target=self._render_all, args=(kfs,), name="render-keyframes", daemon=True)
        self._job.start()
        response.success, response.message = True, f"rendering {len(kfs)} keyframes"
        return response

    def _render_all(self, kfs: list[Keyframe]) -> None:
        for i, kf in enumerate(kfs):
            if self._stop.is_set():
                return
            try:
                self.render_keyframe(kf)
            except Exception as e:  # count, go on with the next keyframe
                if self._stop.is_set():
                    return
                self.counters.inc("error_render")
                self.get_logger().error(f"rendering keyframe {kf.stamp_ns} failed: {e}")
            self.status.publish("rendering", (i + 1) / len(kfs))
        self.flush_acks()
        self.status.publish("rendered", 1.0, keyframes=len(kfs))

    def _on_info(self, msg: Any) -> None:
        try:
            self._latest_info = cv.camera_info_to_intrinsics(msg)
        except cv.ConversionError:
            self.counters.inc("bad_camera_info_msgs")

    def _on_request(self, msg: Any) -> None:
        if self._latest_info is None:
            self.counters.inc("drop_no_camera_info")
            return
        try:
            pose = cv.pose_to_matrix(msg)
        except cv.ConversionError:
            self.counters.inc("drop_bad_pose")
            return
        K, w, h = self._latest_info
        try:
            self.publish(self.render(K, pose, w, h), msg.header)
        except Exception as e:
            self.counters.inc("error_render")
            self.get_logger().error(f"render request failed: {e}", throttle_duration_sec=5.0)

    def close(self) -> None:
        """Stop re-rendering the keyframes after the one in progress."""
        self._stop.set()
        if self._job is not None:
            self._job.join(timeout=runtime.JOIN_TIMEOUT_S)


def main(args: list[str] | None = None) -> int:
    """Standalone: renders a saved map (``map_path``) on request."""
    return runtime.run_node(RenderingNode, args)


if __name__ == "__main__":
    import sys

    sys.exit(main())
