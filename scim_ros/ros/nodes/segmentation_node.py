"""Segmentation node (paper step 1): colour frames in, NYU40 labels + uncertainty (+ features) out.

Subscribes ``/camera/color/image_raw`` (rgb8; bgr8 accepted) and publishes, each with the colour
frame's header, ``/scim/semantics/uncertainty`` (32FC1), ``/scim/semantics/features`` (32FC(n), the
1/8 feature map, every ``feature_every``-th processed frame) and -- last, so that whoever waits for
it (the lossless player) knows the frame is complete -- ``/scim/semantics/labels`` (mono16; ids of
the checkpoint, 41.. for novel classes of an adapted checkpoint).

Inference runs in a worker thread fed by a bounded queue (``queue_size``; a full queue drops its
oldest frame and counts it), so the executor never blocks. Counters go to ``/scim/status``.

Run: ``python -m scim_ros.ros.nodes.segmentation_node --ros-args -p model_path:=CKPT`` (parameters: docs/parameters.md).
"""

from __future__ import annotations

import threading
import time
from typing import Any

import numpy as np
from rclpy.node import Node
from sensor_msgs.msg import Image

from scim_ros.data import conversions as cv
from scim_ros.ros import runtime
from scim_ros.ros.params import declare
from scim_ros.ros.qos import make_qos, qos_from_params
from scim_ros.ros.settings import node_settings

NODE_NAME = "segmentation"
COLOR_TOPIC = "/camera/color/image_raw"
LABELS_TOPIC = "/scim/semantics/labels"
UNCERTAINTY_TOPIC = "/scim/semantics/uncertainty"
FEATURES_TOPIC = "/scim/semantics/features"

PARAMS = node_settings(NODE_NAME)


class SegmentationNode(Node):
    """Thin shell around :class:`scim_ros.perception.segmentation.Segmenter`."""

    def __init__(self, segmenter: Any = None, **node_kwargs: Any) -> None:
        super().__init__(NODE_NAME, **node_kwargs)
        self.values = declare(self, PARAMS)
        v = self.values
        self.counters = runtime.Counters()
        self.feature_every = int(v["feature_every"])
        if self.feature_every < 0:
            raise ValueError(f"feature_every must be >= 0, not {self.feature_every}")
        self.batch_size = max(1, int(v["batch_size"]))
        if segmenter is None:
            from scim_ros.perception import segmentation as seg

            seg.set_threads(int(v["threads"]) or None)
            path = v["model_path"] or str(seg.default_checkpoint_path())
            kwargs = {"uncertainty": v["uncertainty"]} if v["uncertainty"] else {}
            segmenter = seg.load_checkpoint(path, device=v["device"], **kwargs)
            self.get_logger().info(f"loaded {path} on {v['device']}: {segmenter.num_classes} classes "
                                   f"(ids {min(segmenter.class_ids)}..{max(segmenter.class_ids)})")
        self.segmenter = segmenter
        self.queue = runtime.BoundedQueue(int(v["queue_size"]), self.counters, "drop_queue_full")
        qos = qos_from_params(v)
        out_qos = make_qos("reliable", 10)
        self.pub_labels = self.create_publisher(Image, LABELS_TOPIC, out_qos)
        self.pub_unc = self.create_publisher(Image, UNCERTAINTY_TOPIC, out_qos)
        self.pub_feat = self.create_publisher(Image, FEATURES_TOPIC, out_qos)
        self.sub = self.create_subscription(Image, COLOR_TOPIC, runtime.guarded(self, self.counters, "color_in",
                                                                               self._on_color), qos)
        self.status = runtime.StatusPublisher(self, counters=self.counters)
        self.status_timer = runtime.wall_timer(self, float(v["status_period_s"]),
                                               runtime.guarded(self, self.counters, "status", self._publish_status))
        self.processed = 0
        self.infer_s = 0.0
        self._stop = threading.Event()
        self.worker = threading.Thread(target=self._work, name="segmentation-worker", daemon=True)
        self.worker.start()
        self.status.publish("ready", counters=self.counters.snapshot(), classes=self.segmenter.class_ids)

    # executor thread: never blocks
    def _on_color(self, msg: Any) -> None:
        self.counters.inc("frames_in")
        self.queue.put(msg)

    def _publish_status(self) -> None:
        mean_ms = 1000.0 * self.infer_s / self.processed if self.processed else None
        self.status.publish("running", counters=self.counters.snapshot(), queue=len(self.queue),
                            mean_inference_ms=None if mean_ms is None else round(mean_ms, 1))

    # worker thread
    def _work(self) -> None:
        while not self._stop.is_set():
            first = self.queue.get(timeout=0.2)
            if first is None:
                continue
            batch = [first]
            while len(batch) < self.batch_size:
                nxt = self.queue.get(timeout=0.0)
                if nxt is None:
                    break
                batch.append(nxt)
            try:
                self._process(batch)
            except Exception as e:  # never kill the worker: count and go on
                if self._stop.is_set():  # the node is being destroyed under this batch: shutdown, not an error
                    return
                self.counters.inc("error_inference", len(batch))
                self.get_logger().error(f"inference failed: {type(e).__name__}: {e}")

    def _process(self, msgs: list[Any]) -> None:
        frames, headers = [], []
        for m in msgs:
            try:
                frames.append(cv.image_to_rgb(m))
                headers.append(m.header)
            except cv.ConversionError as e:
                self.counters.inc("drop_bad_image")
                self.get_logger().warn(f"dropped colour frame: {e}", throttle_duration_sec=5.0)
        # a batch needs one size; frames of another size go alone
        while frames:
            shape = frames[0].shape
            idx = [i for i, f in enumerate(frames) if f.shape == shape]
            self._infer([frames[i] for i in idx], [headers[i] for i in idx])
            frames = [f for i, f in enumerate(frames) if i not in idx]
            headers = [h for i, h in enumerate(headers) if i not in idx]

    def _infer(self, frames: list[np.ndarray], headers: list[Any]) -> None:
        t0 = time.perf_counter()
        res = self.segmenter.predict(np.stack(frames), batch_size=len(frames), return_logits=False)
        self.infer_s += time.perf_counter() - t0
        for i, header in enumerate(headers):
            if self.feature_every and self.processed % self.feature_every == 0:
                feat = np.ascontiguousarray(np.transpose(res.features[i], (1, 2, 0)), dtype=np.float32)
                self.pub_feat.publish(cv.numpy_to_image(feat, f"32FC{feat.shape[2]}", header, "rclpy"))
                self.counters.inc("features_out")
            self.pub_unc.publish(cv.numpy_to_image(res.uncertainty[i].astype(np.float32), "32FC1", header, "rclpy"))
            self.pub_labels.publish(cv.numpy_to_image(res.labels[i].astype(np.uint16), "mono16", header, "rclpy"))
            self.processed += 1
            self.counters.inc("frames_out")

    def close(self) -> None:
        """Stop the worker (the batch it is on is finished and published; queued frames are dropped)."""
        self._stop.set()
        self.queue.close()
        if self.worker.is_alive():
            self.worker.join(timeout=runtime.JOIN_TIMEOUT_S)



def main(args: list[str] | None = None) -> int:
    return runtime.run_node(SegmentationNode, args)


if __name__ == "__main__":
    import sys

    sys.exit(main())
