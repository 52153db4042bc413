"""Mapping node (paper step 2): fuse depth + labels + uncertainty into the semantic TSDF map.

Synchronises, by header stamp, ``/camera/depth/image_raw`` (16UC1 mm or 32FC1 m),
``/scim/semantics/labels`` (mono16), ``/scim/semantics/uncertainty`` (32FC1), the camera pose
(``/camera/pose`` PoseStamped / Odometry, or TF; see ``poses.POSE_PARAMS``) and
``/camera/color/camera_info`` (exact stamp, or the latest one with ``camera_info_sync: latest``),
with a bounded wait; every dropped item is counted per reason on ``/scim/status``. Synchronised
frames go through a bounded queue to a worker thread that calls ``SemanticMap.integrate``; bad
frames (encodings, sizes, NaN poses, ``MapInputError``) and ``MapFullError`` are counted, never
fatal, and never touch the map (the core validates before it writes).

Publishes ``/scim/map/voxels`` (PointCloud2 x, y, z, rgb, label, uncertainty, weight, every field aligned;
reliable, transient-local, depth 1, so a late subscriber such as RViz gets the last map) when the map
changed: every ``publish_period_s`` while somebody subscribes, else once the map stopped changing for a
period (the stream paused or ended), and at ``/scim/finalize`` -- at most ``voxels_max_duty`` of the time
(the map lock is held only to copy the grid's arrays, the surface is extracted from the copy),
and ``/scim/map/keyframes`` (PoseStamped, header of the frame) once per integrated frame -- the list
of keyframes the finalize step renders, and the per-frame acknowledgement a lossless player can wait for.

Services (std_srvs/Trigger): ``/scim/map/save`` and ``/scim/map/load`` write / read the map at the
``map_path`` parameter (read-only: fixed at launch, so nobody on the graph can point the save at another
file); the keyframe list travels in ``<map_path>.keyframes.json`` beside it.

The map lives in a :class:`~scim_ros.ros.map_store.MapStore` that the rendering and discovery nodes
of the same process share (``discovery_node`` runs mapping + rendering + discovery in one process, so
the map is never shipped between processes).
"""

from __future__ import annotations

import threading
import time
from typing import Any

import numpy as np
from geometry_msgs.msg import PoseStamped
from rclpy.callback_groups import MutuallyExclusiveCallbackGroup, ReentrantCallbackGroup
from rclpy.node import Node
from sensor_msgs.msg import CameraInfo, Image, PointCloud2
from std_srvs.srv import Trigger

from scim_ros import settings
from scim_ros.data import conversions as cv
from scim_ros.errors import MapError, MapFullError, NoValidDepthError
from scim_ros.mapping.config import MapConfig
from scim_ros.ros import poses, runtime, sync
from scim_ros.ros.map_store import Keyframe, MapStore
from scim_ros.ros.nodes.rendering_node import RenderingNode
from scim_ros.ros.params import declare
from scim_ros.ros.qos import latched_qos, make_qos, qos_from_params
from scim_ros.ros.settings import node_settings

NODE_NAME = "mapping"
DEPTH_TOPIC = "/camera/depth/image_raw"
LABELS_TOPIC = "/scim/semantics/labels"
UNCERTAINTY_TOPIC = "/scim/semantics/uncertainty"
INFO_TOPIC = "/camera/color/camera_info"
COLOR_TOPIC = "/camera/color/image_raw"
VOXELS_TOPIC = "/scim/map/voxels"
KEYFRAMES_TOPIC = "/scim/map/keyframes"
SAVE_SERVICE = "/scim/map/save"
LOAD_SERVICE = "/scim/map/load"

PARAMS = node_settings(NODE_NAME)


def map_kwargs(v: dict[str, Any]) -> dict[str, Any]:
    """``SemanticMap`` constructor arguments from the node parameters (the node declares MapConfig's settings)."""
    return settings.build(MapConfig, v).map_kwargs()


class MappingNode(Node):
    """Thin shell around :class:`scim_ros.mapping.semantic_map.SemanticMap`."""

    def __init__(self, store: MapStore | None = None, **node_kwargs: Any) -> None:
        super().__init__(NODE_NAME, **node_kwargs)
        self.values = v = declare(self, PARAMS)
        if v["camera_info_sync"] not in ("exact", "latest"):
            raise ValueError(f"camera_info_sync must be 'exact' or 'latest', not {v['camera_info_sync']!r}")
        self.counters = runtime.Counters()
        self.store = store if store is not None else MapStore()
        if self.store.map is None:
            from scim_ros.mapping.semantic_map import SemanticMap

            self.store.map = SemanticMap(**map_kwargs(v))
        self.num_classes = int(v["num_classes"])
        self.cbg = ReentrantCallbackGroup()  # every shared structure below is locked
        qos = qos_from_params(v)
        topics = ["depth", "labels", "uncertainty"] + (["color"] if v["integrate_color"] else [])
        # one mutually exclusive group per synchronised stream and per lookup (pose, camera info): the
        # synchroniser assumes each arrives in stamp order (FIFO); in the reentrant group two executor
        # threads could hand it two messages of one topic out of order (the older dropped as superseded /
        # late, or frames completed out of stamp order)
        self.stream_groups = {t: MutuallyExclusiveCallbackGroup() for t in [*topics, "pose", "camera_info"]}
        self.pose_source = poses.PoseSource(self, v, qos, self.counters, on_pose=self._poll,
                                             callback_group=self.stream_groups["pose"])
        self._infos: dict[int, tuple[np.ndarray, int, int]] = {}
        self._latest_info: tuple[np.ndarray, int, int] | None = None
        self._info_lock = threading.Lock()
        self.sync = sync.StampSynchronizer(
            topics, lookups={"pose": self.pose_source.lookup, "camera_info": self._info_lookup},
            timeout_s=float(v["sync_timeout_s"]), max_pending=int(v["sync_max_pending"]),
            callback=self._on_synced, counters=self.counters)
        self.queue = runtime.BoundedQueue(int(v["integrate_queue"]), self.counters, "drop_integrate_queue_full")
        self._work_lock = threading.Lock()
        self._unfinished = 0  # synchronised frames not integrated (or dropped) yet
        sub = self.create_subscription
        g = lambda name, fn: runtime.guarded(self, self.counters, name, fn)  # noqa: E731
        sub(Image, DEPTH_TOPIC, g("depth_in", lambda m: self._add("depth", m)), qos,
            callback_group=self.stream_groups["depth"])
        sub(Image, LABELS_TOPIC, g("labels_in", lambda m: self._add("labels", m)), qos,
            callback_group=self.stream_groups["labels"])
        sub(Image, UNCERTAINTY_TOPIC, g("uncertainty_in", lambda m: self._add("uncertainty", m)), qos,
            callback_group=self.stream_groups["uncertainty"])
        if v["integrate_color"]:
            sub(Image, COLOR_TOPIC, g("color_in", lambda m: self._add("color", m)), qos,
                callback_group=self.stream_groups["color"])
        sub(CameraInfo, INFO_TOPIC, g("camera_info", self._on_info), qos,
            callback_group=self.stream_groups["camera_info"])
        # latched: a subscriber that comes later (RViz opened after the run, ros2 topic echo --once) gets the last map
        self.pub_voxels = self.create_publisher(PointCloud2, VOXELS_TOPIC, latched_qos())
        self.pub_keyframes = self.create_publisher(PoseStamped, KEYFRAMES_TOPIC, make_qos("reliable", 100))
        self.status = runtime.StatusPublisher(self, counters=self.counters)
        self._svc_cbg = MutuallyExclusiveCallbackGroup()
        self.create_service(Trigger, SAVE_SERVICE, self._on_save, callback_group=self._svc_cbg)
        self.create_service(Trigger, LOAD_SERVICE, self._on_load, callback_group=self._svc_cbg)
        self._published_version = -1
        self._voxels_seen_version = -1  # the map version the previous timed call saw (unchanged since: settled)
        self._voxels_lock = threading.Lock()  # the timer and the finalize step may both publish
        self._voxels_not_before = 0.0  # perf_counter time before which no voxel message is built (duty limit)
        self._voxel_cbg = MutuallyExclusiveCallbackGroup()
        if float(v["publish_period_s"]) > 0:
            runtime.wall_timer(self, float(v["publish_period_s"]), g("voxels", self.publish_voxels),
                              callback_group=self._voxel_cbg)
        runtime.wall_timer(self, 0.5, g("sync", self._poll), callback_group=self.cbg)  # expire waiting frames
        runtime.wall_timer(self, float(v["status_period_s"]), g("status", self.publish_status), callback_group=self.cbg)
        self._stop = threading.Event()
        self.worker = threading.Thread(target=self._work, name="mapping-worker", daemon=True)
        self.worker.start()
        self.status.publish("ready")

    # ------------------------------------------------------------------ inputs (executor threads)
    def _add(self, name: str, msg: Any) -> None:
        self.counters.inc(f"{name}_in")
        stamp = cv.stamp_to_ns(msg.header.stamp)
        self.pose_source.note_frame(stamp, msg.header.frame_id)  # TF mode: the image's frame is the camera's
        self.sync.add(name, stamp, msg)

    def _on_info(self, msg: Any) -> None:
        try:
            info = cv.camera_info_to_intrinsics(msg)
        except cv.ConversionError as e:
            self.counters.inc("bad_camera_info_msgs")
            self.get_logger().warn(f"bad camera info: {e}", throttle_duration_sec=5.0)
            return
        with self._info_lock:
            self._infos[cv.stamp_to_ns(msg.header.stamp)] = info
            while len(self._infos) > 2 * int(self.values["sync_max_pending"]) + 10:
                del self._infos[min(self._infos)]
            self._latest_info = info
        self._poll()

    def _info_lookup(self, stamp_ns: int) -> tuple[np.ndarray, int, int] | None:
        with self._info_lock:
            if self.values["camera_info_sync"] == "latest":
                return self._latest_info
            return self._infos.get(stamp_ns)

    def _poll(self) -> None:
        self.sync.poll()

    def _on_synced(self, group: sync.SyncGroup) -> None:
        with self._work_lock:
            self._unfinished += 1
        if self.queue.put(group) is not None:  # the oldest waiting frame was dropped
            self._finished()

    def _finished(self) -> None:
        with self._work_lock:
            self._unfinished -= 1

    # ------------------------------------------------------------------ integration (worker thread)
    def _work(self) -> None:
        while not self._stop.is_set():
            group = self.queue.get(timeout=0.2)
            if group is not None:
                try:
                    self.integrate_group(group)
                except Exception as e:  # never kill the worker
                    if self._stop.is_set():  # the node is being destroyed under this frame: shutdown, not an error
                        return
                    self.counters.inc("error_integrate")
                    self.get_logger().error(f"integration failed: {type(e).__name__}: {e}")
                finally:
                    self._finished()

    def integrate_group(self, g: sync.SyncGroup) -> bool:
        """Convert one synchronised frame and integrate it; False (and counted) when it was dropped."""
        header = g["depth"].header
        try:
            depth = cv.image_to_depth(g["depth"])
            labels = cv.image_to_numpy(g["labels"], expect=("mono16", "16UC1"))
            unc = cv.image_to_numpy(g["uncertainty"], expect="32FC1")
            color = cv.image_to_numpy(g["color"], expect="rgb8") if "color" in g.items else None
            K, w, h = g["camera_info"]
            pose = cv.check_pose_matrix(g["pose"], "pose")
            for name, arr in (("labels", labels), ("uncertainty", unc), ("color", color)):
                if arr is not None and arr.shape[:2] != depth.shape:
                    raise cv.ConversionError(f"{name} is {arr.shape[1]}x{arr.shape[0]}, depth is "
                                             f"{depth.shape[1]}x{depth.shape[0]}")
            if (w, h) != (depth.shape[1], depth.shape[0]):
                raise cv.ConversionError(f"camera info is {w}x{h}, depth is {depth.shape[1]}x{depth.shape[0]}")
        except cv.ConversionError as e:
            reason = "bad_pose" if "pose" in str(e) else "bad_frame"
            self.counters.inc(f"drop_{reason}")
            self.get_logger().warn(f"dropped frame {g.stamp_ns}: {e}", throttle_duration_sec=5.0)
            return False
        over = labels > self.num_classes
        if over.any():  # e.g. novel ids 41.. of an adapted model in a 40-class map: they do not vote
            self.counters.inc("label_pixels_out_of_range", int(over.sum()))
            labels = np.where(over, 0, labels).astype(np.uint16)
        try:
            t0 = time.perf_counter()
            with self.store.lock:
                self.store.map.integrate(depth, K, pose, labels, unc, color)
                self.store.add_keyframe(Keyframe(g.stamp_ns, str(header.frame_id), pose, K, w, h))
            self.counters.inc("integrate_ms", int(round(1000 * (time.perf_counter() - t0))))
        except MapFullError as e:
            self.counters.inc("drop_map_full")
            self.get_logger().error(f"dropped frame {g.stamp_ns}: {e}", throttle_duration_sec=10.0)
            return False
        except NoValidDepthError as e:
            self.counters.inc("drop_no_valid_depth")
            self.get_logger().warn(f"dropped frame {g.stamp_ns}: {e}", throttle_duration_sec=5.0)
            return False
        except (MapError, ValueError) as e:
            self.counters.inc("drop_bad_frame")
            self.get_logger().warn(f"dropped frame {g.stamp_ns}: {e}", throttle_duration_sec=5.0)
            return False
        self.counters.inc("integrated")
        self.pub_keyframes.publish(cv.matrix_to_pose_stamped(pose, header, "rclpy"))
        return True

    # ------------------------------------------------------------------ outputs
    def publish_voxels(self, force: bool = False) -> int:
        """Publish the map's surface voxels on the latched ``/scim/map/voxels`` when the map changed since
        the last message; returns the number of points (-1: nothing sent).

        A timed call (``force`` false) sends when somebody subscribes, or when nobody does but the map did
        not change since the previous call (the stream paused or ended: the latched message then holds the
        final map for whoever subscribes later), and only after the duty wait. ``force`` (the finalize step)
        skips those conditions and the wait, not the change check. Only the copy of the grid's arrays holds
        the map lock (``SemanticMap.surface_snapshot``: 22 of 83 ms per message in ``bench/bench_graph.py``);
        the extraction works on the copy while frames integrate. It still takes CPU from them, so
        ``voxels_max_duty`` caps the share of time spent here."""
        with self._voxels_lock:
            t0 = time.perf_counter()
            current = self.store.version
            if current == self._published_version:
                self._voxels_seen_version = current
                return -1
            if not force:
                settled = current == self._voxels_seen_version
                self._voxels_seen_version = current
                if not settled and self.pub_voxels.get_subscription_count() == 0:
                    return -1
                if t0 < self._voxels_not_before:  # a change to send, but not yet: counted
                    self.counters.inc("voxel_msgs_deferred")
                    return -1
            with self.store.lock:
                version = self.store.version
                snapshot = self.store.map.surface_snapshot(float(self.values["voxels_weight_threshold"]))
                # the map as of its newest frame: stamped in the data's time (bag time on a replay)
                stamp = self.store.keyframes[-1].stamp_ns if self.store.keyframes else self.get_clock().now().nanoseconds
            t_lock = time.perf_counter()
            surface = snapshot.surface()
            del snapshot
            t1 = time.perf_counter()
            header = cv.make_header(stamp, str(self.values["frame_id"]), "rclpy")
            fields = surface.pointcloud_fields(map_colors=bool(self.values["integrate_color"]))
            self.pub_voxels.publish(cv.arrays_to_pointcloud2(fields, header, "rclpy"))
            t2 = time.perf_counter()
            self._published_version = version
            self.counters.inc("voxel_msgs")
            self.counters.inc("voxels_lock_ms", int(round(1000 * (t_lock - t0))))  # map locked for this long
            self.counters.inc("voxels_surface_ms", int(round(1000 * (t1 - t0))))  # copy + extraction
            self.counters.inc("voxels_publish_ms", int(round(1000 * (t2 - t1))))
            duty = min(max(float(self.values["voxels_max_duty"]), 1e-3), 1.0)
            self._voxels_not_before = t2 + (t2 - t0) * (1.0 / duty - 1.0)
            return len(surface)

    def publish_status(self) -> None:
        with self.store.lock:
            stats = self.store.map.stats()
            n_kf = len(self.store.keyframes)
        self.status.publish("mapping", keyframes=n_kf, pending=self.sync.pending, queue=len(self.queue),
                            map={k: stats[k] for k in ("blocks_used", "block_count", "bytes_used",
                                                       "frames_integrated", "frames_rejected")})

    # ------------------------------------------------------------------ services
    def _on_save(self, request: Any, response: Any) -> Any:
        path = str(self.get_parameter("map_path").value)
        if not path:
            response.success, response.message = False, "parameter map_path is empty: set it to a .npz file first"
            return response
        try:
            self.store.save(path)
            response.success, response.message = True, f"saved {len(self.store.keyframes)} keyframes to {path}"
        except Exception as e:
            response.success, response.message = False, f"saving {path} failed: {type(e).__name__}: {e}"
        return response

    def _on_load(self, request: Any, response: Any) -> Any:
        path = str(self.get_parameter("map_path").value)
        if not path:
            response.success, response.message = False, "parameter map_path is empty: set it to a saved map first"
            return response
        try:
            n = self.store.load(path, device=str(self.values["map_device"]))
            response.success, response.message = True, f"loaded {path} ({n} keyframes)"
        except Exception as e:
            response.success, response.message = False, f"loading {path} failed: {type(e).__name__}: {e}"
        return response

    def close(self) -> None:
        """Stop the worker (the frame it is on is integrated; queued frames are dropped)."""
        self._stop.set()
        self.queue.close()
        if self.worker.is_alive():
            self.worker.join(timeout=runtime.JOIN_TIMEOUT_S)

    def drain(self, timeout: float = 30.0, stop: threading.Event | None = None) -> bool:
        """Wait until every queued frame is integrated (finalize calls this first); False on timeout or when
        ``stop`` (the caller's) or this node's stop is set."""
        end = time.monotonic() + timeout
        while time.monotonic() < end and not self._stop.is_set() and not (stop is not None and stop.is_set()):
            with self._work_lock:
                if self._unfinished == 0:
                    return True
            time.sleep(0.01)
        return False


def main(args: list[str] | None = None) -> int:
    """Mapping + rendering in one process (the rendering node shares the map)."""

    def make() -> list[Node]:
        store = MapStore()
        mapping = MappingNode(store)
        return [mapping, RenderingNode(store)]

    return runtime.run_node(make, args)


if __name__ == "__main__":
    import sys

    sys.exit(main())
