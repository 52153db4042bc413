"""Discovery node (paper steps 4-5) and the mapper process (mapping + rendering + discovery).

``python -m scim_ros.ros.nodes.discovery_node`` runs ONE process with three nodes that share one
semantic map (:class:`~scim_ros.ros.map_store.MapStore`): ``mapping`` (integrates frames,
publishes ``/scim/map/voxels``), ``rendering`` (``/scim/render/*``) and ``discovery``. Keeping them
together means the map, the renderings and the surface are never serialised between processes;
the topic contract is still served by each node. Parameters: a params file keyed by the node names
(``mapping``, ``rendering``, ``discovery``) overrides the settings' defaults (docs/parameters.md).

The discovery node keeps, per stamp, what the finalize step needs from the stream: colour
(``/camera/color/image_raw``), single-frame labels (``/scim/semantics/labels``) and the features
the segmentation node publishes every k-th frame (``/scim/semantics/features``), in a
``discovery.frame_buffer.FrameBuffer`` of at most ``max_frames`` frames and ``max_frame_mb``: beyond
either, it thins the trajectory evenly (every other kept frame goes, counted), so the frames left
still cover the whole room. Frames without features get them recomputed with the checkpoint
(``model_path``) during discovery.

``/scim/finalize`` (std_srvs/Trigger) answers at once -- ``success=True "started ..."``; ``False``
while a run is going on ("already running") or before any frame was integrated -- and a worker
thread then waits for the queued frames to integrate, publishes the final map on the latched
``/scim/map/voxels``, renders every keyframe (published on ``/scim/render/*``), builds the frame records,
clusters and compiles pseudo-labels (``core.discovery.run_discovery``), with progress on
``/scim/status``. Only when the whole run succeeded it publishes one ``/scim/pseudolabels``
(mono16) and one ``/scim/clusters`` (32SC1) image per frame (header of the colour frame), then
``/scim/pseudolabels/classes`` (std_msgs/String JSON, transient-local) and the status ``done``
with counts. A failed run publishes no pseudo-label and the status ``failed`` with the reason.
"""

from __future__ import annotations

import math
import threading
import time
import traceback
from pathlib import Path
from typing import Any

import numpy as np
from rclpy.callback_groups import MutuallyExclusiveCallbackGroup, ReentrantCallbackGroup
from rclpy.node import Node
from sensor_msgs.msg import Image
from std_msgs.msg import String
from std_srvs.srv import Trigger

from scim_ros import settings
from scim_ros.data import conversions as cv
from scim_ros.discovery.frame_buffer import FrameBuffer
from scim_ros.discovery.pipeline import DiscoveryConfig
from scim_ros.errors import ShutdownRequested
from scim_ros.ros import runtime
from scim_ros.ros.map_store import MapStore
from scim_ros.ros.nodes.mapping_node import MappingNode
from scim_ros.ros.nodes.rendering_node import RenderingNode
from scim_ros.ros.params import declare
from scim_ros.ros.qos import latched_qos, make_qos, qos_from_params
from scim_ros.ros.settings import node_settings

NODE_NAME = "discovery"
COLOR_TOPIC = "/camera/color/image_raw"
LABELS_TOPIC = "/scim/semantics/labels"
FEATURES_TOPIC = "/scim/semantics/features"
PSEUDO_TOPIC = "/scim/pseudolabels"
CLASSES_TOPIC = "/scim/pseudolabels/classes"
CLUSTERS_TOPIC = "/scim/clusters"
FINALIZE_SERVICE = "/scim/finalize"

PARAMS = node_settings(NODE_NAME)


def resolve_delta(spec: str, segmenter: Any) -> float | None:
    """The ``delta`` parameter: 'checkpoint', 'percentile' or a number (None when the checkpoint has none)."""
    spec = spec.strip().lower()
    unc = dict(getattr(segmenter, "meta", {}).get("uncertainty", {}) or {})
    if spec in ("checkpoint", ""):
        d = segmenter.delta
    elif spec == "percentile":
        d = unc.get("percentile_delta")
    else:
        try:
            d = float(spec)
        except ValueError:
            raise ValueError(f"parameter delta must be 'checkpoint', 'percentile' or a number, not {spec!r}") from None
    return None if d is None else float(d)


def discovery_config(v: dict[str, Any], delta: float) -> DiscoveryConfig:
    """The method's settings from the node parameters (the node declares DiscoveryConfig's settings)."""
    return settings.build(DiscoveryConfig, v, delta=float(delta))


class DiscoveryNode(Node):
    """Thin shell around ``core.discovery.run_discovery`` on the map of its process."""

    def __init__(self, store: MapStore, renderer: RenderingNode, mapping: MappingNode | None = None,
                 segmenter: Any = None, **node_kwargs: Any) -> None:
        super().__init__(NODE_NAME, **node_kwargs)
        self.values = v = declare(self, PARAMS)
        self.store, self.renderer, self.mapping = store, renderer, mapping
        self.counters = runtime.Counters()
        discovery_config(v, 1.0).validate()  # bad parameters fail at start, not at finalize
        if segmenter is None:
            from scim_ros.perception import segmentation as seg

            seg.set_threads(int(v["threads"]) or None)
            path = v["model_path"] or str(seg.default_checkpoint_path())
            segmenter = seg.load_checkpoint(path, device=str(v["device"]))
        self.segmenter = segmenter
        self.delta = resolve_delta(str(v["delta"]), segmenter)
        self.frames = FrameBuffer(int(v["max_frames"]), max_bytes=int(float(v["max_frame_mb"]) * 2**20),
                                  on_drop=self.counters.inc)
        cbg = ReentrantCallbackGroup()
        qos = qos_from_params(v)
        g = lambda name, fn: runtime.guarded(self, self.counters, name, fn)  # noqa: E731
        self.create_subscription(Image, COLOR_TOPIC, g("color_in", self._on_color), qos, callback_group=cbg)
        self.create_subscription(Image, LABELS_TOPIC, g("labels_in", self._on_labels), qos, callback_group=cbg)
        self.create_subscription(Image, FEATURES_TOPIC, g("features_in", self._on_features), qos, callback_group=cbg)
        out_qos = make_qos("reliable", 100)
        self.pub_pseudo = self.create_publisher(Image, PSEUDO_TOPIC, out_qos)
        self.pub_clusters = self.create_publisher(Image, CLUSTERS_TOPIC, out_qos)
        self.pub_classes = self.create_publisher(String, CLASSES_TOPIC, latched_qos())
        self.status = runtime.StatusPublisher(self, counters=self.counters)
        self.create_service(Trigger, FINALIZE_SERVICE, g("finalize", self._on_finalize),
                            callback_group=MutuallyExclusiveCallbackGroup())
        self._run_lock = threading.Lock()
        self._job: threading.Thread | None = None
        self._stop = threading.Event()
        self.last_result: Any = None
        self.runs = 0
        self.status.publish("ready", delta=self.delta)

    # ------------------------------------------------------------------ stream (executor threads)
    def _on_color(self, msg: Any) -> None:
        try:
            img = cv.image_to_rgb(msg)
        except cv.ConversionError as e:
            self.counters.inc("drop_bad_color")
            self.get_logger().warn(f"bad colour frame: {e}", throttle_duration_sec=5.0)
            return
        self.frames.put(cv.stamp_to_ns(msg.header.stamp), color=img, frame_id=str(msg.header.frame_id))
        self.counters.inc("color_in")

    def _on_labels(self, msg: Any) -> None:
        try:
            lab = cv.image_to_numpy(msg, expect=("mono16", "16UC1"))
        except cv.ConversionError:
            self.counters.inc("drop_bad_labels")
            return
        self.frames.put(cv.stamp_to_ns(msg.header.stamp), labels=lab)

    def _on_features(self, msg: Any) -> None:
        try:
            f = cv.image_to_numpy(msg)
            if f.dtype != np.float32:
                raise cv.ConversionError(f"features must be 32FC(n), got {msg.encoding}")
        except cv.ConversionError:
            self.counters.inc("drop_bad_features")
            return
        f = f[..., None] if f.ndim == 2 else f
        self.frames.put(cv.stamp_to_ns(msg.header.stamp), features=np.ascontiguousarray(np.transpose(f, (2, 0, 1))))
        self.counters.inc("features_in")

    # ------------------------------------------------------------------ finalize
    def _on_finalize(self, request: Any, response: Any) -> Any:
        with self._run_lock:
            if self._job is not None and self._job.is_alive():
                response.success, response.message = False, "already running: wait for status 'done' or 'failed'"
                return response
            n = len(self.store.snapshot_keyframes())
            queued = 0 if self.mapping is None else self.mapping._unfinished
            if n == 0 and queued == 0:
                response.success = False
                response.message = ("no frame has been integrated into the map yet: play the trajectory "
                                    "(colour, depth, pose, camera info + segmentation) before /scim/finalize")
                return response
            if self.delta is None or not math.isfinite(self.delta):
                response.success = False
                response.message = "no delta: set parameter delta or use a checkpoint with a calibrated delta"
                return response
            self.runs += 1
            self._job = threading.Thread(target=self._run, name="discovery", daemon=True)
            self._job.start()
        response.success, response.message = True, f"started discovery on {n + queued} frames"
        return response

    def _check_stop(self) -> None:
        """Ends the run (``ShutdownRequested``) once the node is closing; checked between the steps of a run."""
        if self._stop.is_set():
            raise ShutdownRequested("discovery stopped: the node is shutting down")

    def _progress(self, d: dict[str, Any]) -> None:
        self._check_stop()
        total = max(int(d.get("total", 0)), 0)
        prog = d["done"] / total if total else None
        extra = {k: val for k, val in d.items() if k not in ("stage", "done", "total")}
        self.status.publish(str(d["stage"]), prog, done=d.get("done"), total=total, **extra)

    def _run(self) -> None:
        t0 = time.perf_counter()
        try:
            result, records = self.discover()
            self.publish_result(result, records)
        except Exception as e:
            if self._stop.is_set():  # ShutdownRequested, or an error of the shutdown under the run: no result
                return
            self.counters.inc("runs_failed")
            self.get_logger().error(f"discovery failed: {type(e).__name__}: {e}\n{traceback.format_exc()}")
            self.status.publish("failed", None, error=f"{type(e).__name__}: {e}")
            return
        self.counters.inc("runs_done")
        self.status.publish("done", 1.0, frames=len(records), novel=int(result.n_novel),
                            classes={str(k): c for k, c in result.classes.items()},
                            seconds=round(time.perf_counter() - t0, 2), timings=result.timings)

    def _has_color(self, stamp_ns: int) -> bool:
        fr = self.frames.get(stamp_ns)
        return fr is not None and fr.color is not None

    def discover(self) -> tuple[Any, list[Any]]:
        """Render every keyframe, build the records, run discovery (no publishing of results)."""
        from scim_ros.discovery.pipeline import run_discovery, segmenter_features_fn
        from scim_ros.discovery.samples import FrameRecord

        v = self.values
        if self.mapping is not None:
            self.status.publish("draining")
            if not self.mapping.drain(float(v["drain_timeout_s"]), self._stop):
                self._check_stop()
                self.get_logger().warn("mapping queue did not drain in time; using the frames integrated so far")
            self.publish_final_voxels()
        kfs = self.store.snapshot_keyframes()
        # the colour of the last frames may still be in this node's subscription queue
        end = time.monotonic() + float(v["drain_timeout_s"])
        while time.monotonic() < end and not all(self._has_color(k.stamp_ns) or not self.frames.expects(k.stamp_ns)
                                                 for k in kfs[-5:]):
            self._check_stop()
            time.sleep(0.05)
        records: list[Any] = []
        for i, kf in enumerate(kfs):
            self._check_stop()
            fr = self.frames.get(kf.stamp_ns)
            if fr is None and not self.frames.expects(kf.stamp_ns):
                continue   # thinned away by the frame buffer (counted there)
            if fr is None or fr.color is None:
                self.counters.inc("skipped_no_color")
                continue
            if fr.color.shape[:2] != (kf.height, kf.width):
                self.counters.inc("skipped_size_mismatch")
                continue
            rendering = self.renderer.render_keyframe(kf, publish=True, stop=self._stop)
            records.append(FrameRecord(index=len(records), stamp_ns=kf.stamp_ns, color=fr.color, pose=kf.pose,
                                       K=kf.K, rendering=rendering, pred_labels=fr.labels, features=fr.features,
                                       frame_id=fr.frame_id or kf.frame_id))
            self.status.publish("rendering", (i + 1) / len(kfs), done=i + 1, total=len(kfs))
        self.renderer.flush_acks(self._stop)
        if not records:
            raise RuntimeError(f"none of the {len(kfs)} keyframes has its colour frame (received "
                               f"{self.counters.get('color_in')} colour frames)")
        with self.store.lock:
            surface = self.store.map.surface()
        out_dir = Path(v["out_dir"]) / f"run_{self.runs:03d}" if v["out_dir"] else None
        result = run_discovery(records, surface, discovery_config(v, self.delta), progress=self._progress,
                               out_dir=out_dir, features_fn=segmenter_features_fn(self.segmenter))
        self.last_result = result
        return result, records

    def publish_final_voxels(self) -> None:
        """The end of the trajectory: the map as it is now on the latched ``/scim/map/voxels`` (unless that
        version went out already), whoever subscribes, so a viewer opened after the run gets the final
        map. A failure here is counted and logged; discovery goes on."""
        try:
            self.mapping.publish_voxels(force=True)
        except Exception as e:
            self.counters.inc("error_final_voxels")
            self.get_logger().warn(f"publishing the final /scim/map/voxels failed: {type(e).__name__}: {e}")

    def publish_result(self, result: Any, records: list[Any]) -> None:
        """Pseudo-labels (+ clusters) per frame, then the classes (the 'complete' marker); a stop in between
        leaves the classes out, so no reader takes the partial set as complete."""
        acks = runtime.AckPacer([self.pub_pseudo, self.pub_clusters], float(self.values["ack_timeout_s"]),
                                 int(self.values["ack_every"]))
        for rec, pseudo, clusters in zip(records, result.pseudolabels, result.clusters):
            self._check_stop()
            header = cv.make_header(rec.stamp_ns, rec.frame_id, "rclpy")
            self.pub_pseudo.publish(cv.numpy_to_image(pseudo.astype(np.uint16), "mono16", header, "rclpy"))
            if self.values["publish_clusters"]:
                self.pub_clusters.publish(cv.numpy_to_image(clusters.astype(np.int32), "32SC1", header, "rclpy"))
            acks.sent(self._stop)
            self.counters.inc("pseudolabels_out")
        acks.flush(self._stop)  # every pseudo-label is with its subscribers before the 'complete' marker
        self._check_stop()
        self.pub_classes.publish(String(data=result.classes_json()))

    def close(self) -> None:
        """Stop a finalize run at its next step (it publishes nothing more) and wait for it."""
        self._stop.set()
        if self._job is not None:
            self._job.join(timeout=runtime.JOIN_TIMEOUT_S)


def make_mapper(**node_kwargs: Any) -> list[Node]:
    """The mapper composition: mapping + rendering + discovery nodes sharing one map."""
    store = MapStore()
    mapping = MappingNode(store, **node_kwargs)
    rendering = RenderingNode(store, **node_kwargs)
    return [mapping, rendering, DiscoveryNode(store, rendering, mapping, **node_kwargs)]


def main(args: list[str] | None = None) -> int:
    return runtime.run_node(make_mapper, args, threads=4)


if __name__ == "__main__":
    import sys

    sys.exit(main())
