"""Camera poses by image stamp: a bounded stamp-indexed buffer and the source that fills it from a
pose topic (PoseStamped / Odometry) or TF. :class:`PoseBuffer` imports no ROS (unit-tested alone)."""

from __future__ import annotations

import bisect
import collections
import threading
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np

from scim_ros.ros import runtime
from scim_ros.ros.runtime import Counters, guarded
from scim_ros.settings import setting

BAD_POSE = np.full((4, 4), np.nan)


class PoseBuffer:
    """Stamp-indexed, bounded buffer of 4x4 poses: exact lookup, or the nearest pose within a
    tolerance (poses and images of one frame rarely share a stamp on real robots)."""

    def __init__(self, maxlen: int = 1000, tolerance_ns: int = 0):
        if int(maxlen) < 1:
            raise ValueError(f"pose buffer length must be >= 1, not {maxlen!r}")
        if int(tolerance_ns) < 0:
            raise ValueError(f"pose tolerance must be >= 0 ns, not {tolerance_ns!r}")
        self.maxlen = int(maxlen)
        self.tolerance_ns = int(tolerance_ns)
        self._stamps: list[int] = []
        self._poses: dict[int, np.ndarray] = {}
        self._bad: collections.OrderedDict[int, None] = collections.OrderedDict()
        self._lock = threading.Lock()

    def mark_bad(self, stamp_ns: int) -> None:
        """Remember that the pose of this stamp was invalid: :meth:`lookup` of exactly this stamp then
        returns :data:`BAD_POSE` (NaN), so whoever waits for it drops the frame at once instead of
        waiting for a timeout."""
        with self._lock:
            self._bad[int(stamp_ns)] = None
            while len(self._bad) > self.maxlen:
                self._bad.popitem(last=False)

    def add(self, stamp_ns: int, pose: np.ndarray) -> None:
        T = np.asarray(pose, dtype=np.float64)
        if T.shape != (4, 4) or not np.all(np.isfinite(T)):
            raise ValueError(f"pose at stamp {stamp_ns} must be a finite 4x4 matrix, got shape {T.shape}")
        s = int(stamp_ns)
        with self._lock:
            if s not in self._poses:
                bisect.insort(self._stamps, s)
            self._poses[s] = T.copy()
            while len(self._stamps) > self.maxlen:
                del self._poses[self._stamps.pop(0)]

    def lookup(self, stamp_ns: int, tolerance_ns: int | None = None) -> np.ndarray | None:
        """The pose at ``stamp_ns`` (exact), else the nearest within the tolerance, else None."""
        tol = self.tolerance_ns if tolerance_ns is None else int(tolerance_ns)
        s = int(stamp_ns)
        with self._lock:
            T = self._poses.get(s)
            if T is not None:
                return T.copy()
            if s in self._bad:
                return BAD_POSE.copy()
            if tol <= 0 or not self._stamps:
                return None
            i = bisect.bisect_left(self._stamps, s)
            best = None
            for j in (i - 1, i):
                if 0 <= j < len(self._stamps):
                    d = abs(self._stamps[j] - s)
                    if d <= tol and (best is None or d < best[0]):
                        best = (d, self._stamps[j])
            return None if best is None else self._poses[best[1]].copy()

    def latest_stamp(self) -> int | None:
        with self._lock:
            return self._stamps[-1] if self._stamps else None

    def __len__(self) -> int:
        with self._lock:
            return len(self._stamps)




@dataclass
class PoseSettings:
    """Where a node gets camera poses: a pose topic or TF."""

    pose_source: str = setting('topic', "where camera poses come from: 'topic' (pose_topic) or 'tf' (needs tf2_ros)")
    pose_topic: str = setting('/camera/pose', 'pose topic (geometry_msgs/PoseStamped or nav_msgs/Odometry)')
    pose_type: str = setting('auto', "type of pose_topic: 'pose_stamped', 'odometry' or 'auto' (from the ROS graph)")
    pose_tolerance_s: float = setting(0.0, 'use the nearest pose within this many seconds when no pose has the exact stamp')
    pose_buffer: int = setting(2000, 'poses kept for stamp lookup')
    world_frame: str = setting('map', "world frame of the TF lookup (pose_source 'tf')")
    camera_frame: str = setting('', "camera optical frame of the TF lookup; empty = the image's header.frame_id")
    tf_cache_s: float = setting(60.0, "history the TF buffer keeps, seconds (pose_source 'tf'; tf2's default is 10): labels may lag their images by up to this much")
POSE_TYPES = ("auto", "pose_stamped", "odometry")


def tf2_available() -> bool:
    try:
        import tf2_ros  # noqa: F401
    except ImportError:
        return False
    return True


class PoseSource:
    """Camera-to-world poses by image stamp, from a pose topic (PoseStamped / Odometry) or TF.

    ``lookup(stamp_ns, frame_id)`` returns a 4x4 pose, :data:`BAD_POSE` (NaN: that stamp's pose
    message or TF transform was invalid, counted as ``bad_pose_msgs``) or None (not known yet). ``on_pose`` is called after each stored pose, so a
    synchroniser can re-try groups that waited for it.

    With ``pose_source: tf`` the pose is ``lookup_transform(world_frame, camera_frame, stamp)``: the
    camera frame's pose in the world frame. A transform TF cannot give (yet) is None, so the
    synchroniser waits and at its timeout drops the frame counting ``missing_pose``. A synchroniser
    looks poses up by stamp alone: with ``camera_frame`` empty, the node tells the frame of each image
    with :meth:`note_frame`.
    """

    def __init__(self, node: Any, values: dict[str, Any], qos: Any, counters: Counters,
                 on_pose: Callable[[], None] | None = None, callback_group: Any = None):
        self.node = node
        self.counters = counters
        self.on_pose = on_pose
        self.source = str(values["pose_source"]).lower()
        self.topic = str(values["pose_topic"])
        self.pose_type = str(values["pose_type"]).lower()
        self.world_frame = str(values["world_frame"])
        self.camera_frame = str(values["camera_frame"])
        self.tolerance_ns = int(round(float(values["pose_tolerance_s"]) * 1e9))
        self.buffer = PoseBuffer(int(values["pose_buffer"]), self.tolerance_ns)
        self._qos = qos
        self._cbg = callback_group
        self._sub = None
        self._timer = None
        self.tf_buffer = None   # tf2_ros.Buffer with pose_source 'tf' (public: a caller may add static transforms)
        self._tf_errors: tuple[type[BaseException], ...] = ()
        self._frames: collections.OrderedDict[int, str] = collections.OrderedDict()  # stamp -> image frame
        self._no_frame: collections.OrderedDict[int, None] = collections.OrderedDict()
        self._frames_lock = threading.Lock()
        if self.source not in ("topic", "tf"):
            raise ValueError(f"pose_source must be 'topic' or 'tf', not {values['pose_source']!r}")
        if self.pose_type not in POSE_TYPES:
            raise ValueError(f"pose_type must be one of {POSE_TYPES}, not {values['pose_type']!r}")
        if self.source == "tf":
            if not tf2_available():
                raise RuntimeError("pose_source is 'tf' but tf2_ros does not import (it comes with a full "
                                   "ROS 2 install, not with the PyPI wheels); use pose_source:=topic")
            import tf2_ros

            # TransformException is the base of Lookup/Connectivity/Extrapolation/InvalidArgument/Timeout
            base = getattr(tf2_ros, "TransformException", None)
            self._tf_errors = (base,) if base is not None else (
                tf2_ros.LookupException, tf2_ros.ConnectivityException, tf2_ros.ExtrapolationException)
            from rclpy.duration import Duration

            cache_s = float(values.get("tf_cache_s", 60.0))
            if not cache_s > 0:
                raise ValueError(f"tf_cache_s must be > 0 seconds, got {cache_s}")
            self.tf_buffer = tf2_ros.Buffer(cache_time=Duration(nanoseconds=int(cache_s * 1e9)))
            self._tf_listener = tf2_ros.TransformListener(self.tf_buffer, node)
        elif self.pose_type == "auto":
            self._timer = runtime.wall_timer(node, 0.2, self._resolve_type, callback_group=callback_group)
            self._resolve_type()
        else:
            self._subscribe(self.pose_type)

    def _subscribe(self, kind: str) -> None:
        if kind == "odometry":
            from nav_msgs.msg import Odometry as T
        else:
            from geometry_msgs.msg import PoseStamped as T
        self.pose_type = kind
        self._sub = self.node.create_subscription(T, self.topic, guarded(self.node, self.counters, "pose", self._on_msg),
                                                  self._qos, callback_group=self._cbg)

    def _resolve_type(self) -> None:
        """``pose_type: auto``: subscribe with the type the graph advertises on the topic."""
        if self._sub is not None:
            return
        name = self.node.resolve_topic_name(self.topic)
        for topic, types in self.node.get_topic_names_and_types():
            if topic == name and types:
                kind = "odometry" if "nav_msgs/msg/Odometry" in types else (
                    "pose_stamped" if "geometry_msgs/msg/PoseStamped" in types else None)
                if kind is None:
                    self.node.get_logger().error(f"pose topic {name} has unsupported types {types}")
                    self.counters.inc("error_pose_type")
                    return
                self._subscribe(kind)
                if self._timer is not None:
                    self._timer.cancel()
                self.node.get_logger().info(f"pose topic {name}: subscribed as {kind}")
                return

    def _on_msg(self, msg: Any) -> None:
        from scim_ros.data import conversions as cv

        stamp = cv.stamp_to_ns(msg.header.stamp)
        try:
            T = cv.pose_to_matrix(msg)
            self.buffer.add(stamp, T)
        except (ValueError, cv.ConversionError) as e:
            self.counters.inc("bad_pose_msgs")
            self.buffer.mark_bad(stamp)
            self.node.get_logger().warn(f"bad pose at {stamp} ns: {e}", throttle_duration_sec=5.0)
            if self.on_pose is not None:
                self.on_pose()
            return
        self.counters.inc("poses")
        if self.on_pose is not None:
            self.on_pose()

    def add(self, stamp_ns: int, pose: np.ndarray) -> None:
        """Store a pose directly (tests, offline use)."""
        self.buffer.add(stamp_ns, pose)

    def noted_stamps(self) -> list[int]:
        """Stamps whose image frame id is remembered for a later TF lookup (bounded by ``pose_buffer``)."""
        with self._frames_lock:
            return list(self._frames)

    def note_frame(self, stamp_ns: int, frame_id: str) -> None:
        """Remember the frame of the image with this stamp, for a TF lookup by stamp alone (bounded
        like the pose buffer); a no-op for the topic source or an empty frame."""
        if self.tf_buffer is None or not frame_id:
            return
        with self._frames_lock:
            self._frames[int(stamp_ns)] = str(frame_id)
            while len(self._frames) > self.buffer.maxlen:
                self._frames.popitem(last=False)

    def lookup(self, stamp_ns: int, frame_id: str = "") -> np.ndarray | None:
        if self.tf_buffer is None:
            return self.buffer.lookup(stamp_ns)
        from rclpy.duration import Duration
        from rclpy.time import Time

        from scim_ros.data import conversions as cv

        s = int(stamp_ns)
        bad = self.buffer.lookup(s, tolerance_ns=0)  # BAD_POSE once a stamp's transform was rejected
        if bad is not None:
            return bad
        with self._frames_lock:
            frame = self.camera_frame or frame_id or self._frames.get(s, "")
            if not frame:
                if s not in self._no_frame:  # once per stamp: the synchroniser re-tries lookups
                    self._no_frame[s] = None
                    while len(self._no_frame) > self.buffer.maxlen:
                        self._no_frame.popitem(last=False)
                    self.counters.inc("no_camera_frame")
                    self.node.get_logger().error(
                        f"no camera frame for the TF pose at {s} ns: set camera_frame or give the image's "
                        "header.frame_id", throttle_duration_sec=5.0)
                return None
        try:
            tf = self.tf_buffer.lookup_transform(self.world_frame, frame, Time(nanoseconds=s),
                                                  timeout=Duration(seconds=0.0))
        except self._tf_errors:  # not there (yet), or never will be: the synchroniser times the frame out
            return None
        try:
            return cv.transform_to_matrix(tf)
        except cv.ConversionError as e:  # counted once: the synchroniser may look the stamp up again
            self.counters.inc("bad_pose_msgs")
            self.buffer.mark_bad(s)
            self.node.get_logger().warn(f"bad TF transform {self.world_frame} <- {frame} at {s} ns: {e}",
                                        throttle_duration_sec=5.0)
            return BAD_POSE.copy()


