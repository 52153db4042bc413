"""Shared utilities of the scim_ros nodes: QoS from parameters, pose buffer and sources, a stamp
synchroniser, bounded queues, counters and the ``/scim/status`` publisher.

The pure-Python parts (:class:`PoseBuffer`, :class:`StampSynchronizer`, :class:`BoundedQueue`,
:class:`Counters`, :func:`parse_qos`) import no ROS, so they are unit-tested without a ROS graph and
stand in for ``message_filters`` (which is not on PyPI). The rclpy-facing helpers import rclpy
lazily.

Timeouts of the synchroniser are measured on the *monotonic wall clock* of the receiving process,
not on ROS time: with ``use_sim_time`` the ``/clock`` of the player may pause (lossless mode waits
for the graph) and a sim-time timeout would then never fire.
"""

from __future__ import annotations

import bisect
import collections
import json
import threading
import time
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from scim_ros.ros.params import Param

__all__ = [
    "QOS_PARAMS", "BAD_POSE", "parse_qos", "make_qos", "qos_from_params", "PoseBuffer", "PoseSource", "POSE_PARAMS",
    "StampSynchronizer", "SyncGroup", "BoundedQueue", "Counters", "StatusPublisher", "STATUS_TOPIC",
    "run_node", "tf2_available", "guarded", "latched_qos",
]

STATUS_TOPIC = "/scim/status"
RELIABILITIES = ("reliable", "best_effort")
DURABILITIES = ("volatile", "transient_local")


# ---------------------------------------------------------------------------------------------
# QoS
QOS_PARAMS: list[Param] = [
    Param("qos_reliability", "reliable",
          "input QoS reliability: 'reliable' (default; best-effort loses most large images between "
          "processes with Fast DDS's default transport) or 'best_effort'"),
    Param("qos_depth", 10, "input QoS history depth (KEEP_LAST)"),
]


def parse_qos(reliability: str, depth: int, durability: str = "volatile") -> tuple[str, int, str]:
    """Validate QoS settings from parameters; raises ValueError naming the parameter."""
    rel = str(reliability).strip().lower().replace("-", "_")
    if rel not in RELIABILITIES:
        raise ValueError(f"qos_reliability must be one of {RELIABILITIES}, not {reliability!r}")
    dur = str(durability).strip().lower().replace("-", "_")
    if dur not in DURABILITIES:
        raise ValueError(f"qos durability must be one of {DURABILITIES}, not {durability!r}")
    if isinstance(depth, bool) or int(depth) != depth or int(depth) < 1:
        raise ValueError(f"qos_depth must be an integer >= 1, not {depth!r}")
    return rel, int(depth), dur


def make_qos(reliability: str = "reliable", depth: int = 10, durability: str = "volatile") -> Any:
    """An rclpy ``QoSProfile`` (KEEP_LAST ``depth``) from validated strings."""
    from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy

    rel, depth, dur = parse_qos(reliability, depth, durability)
    return QoSProfile(
        history=HistoryPolicy.KEEP_LAST, depth=depth,
        reliability=ReliabilityPolicy.RELIABLE if rel == "reliable" else ReliabilityPolicy.BEST_EFFORT,
        durability=DurabilityPolicy.VOLATILE if dur == "volatile" else DurabilityPolicy.TRANSIENT_LOCAL,
    )


def qos_from_params(values: dict[str, Any]) -> Any:
    """The input QoS of a node from its ``qos_reliability`` / ``qos_depth`` parameters."""
    return make_qos(values.get("qos_reliability", "reliable"), values.get("qos_depth", 10))


def status_qos() -> Any:
    """``/scim/status`` publishers: reliable, transient-local, depth 10 (a late subscriber gets the last stages)."""
    return make_qos("reliable", 10, "transient_local")


def latched_qos() -> Any:
    """Reliable, transient-local, depth 1: late subscribers still get the last message."""
    return make_qos("reliable", 1, "transient_local")


# ---------------------------------------------------------------------------------------------
# Counters / bounded queue
class Counters:
    """Thread-safe named counters (drops per reason, frames, errors) for ``/scim/status``."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._c: dict[str, int] = collections.defaultdict(int)

    def inc(self, name: str, n: int = 1) -> None:
        with self._lock:
            self._c[name] += int(n)

    def get(self, name: str) -> int:
        with self._lock:
            return self._c.get(name, 0)

    def snapshot(self) -> dict[str, int]:
        with self._lock:
            return dict(sorted(self._c.items()))


class BoundedQueue:
    """A FIFO of at most ``maxsize`` items for a worker thread; a full queue drops its *oldest*
    item (newest data wins for live input) and counts it, so a slow consumer never blocks the
    executor and memory stays bounded."""

    def __init__(self, maxsize: int, counters: Counters | None = None, drop_name: str = "dropped_queue_full"):
        if int(maxsize) < 1:
            raise ValueError(f"queue size must be >= 1, not {maxsize!r}")
        self.maxsize = int(maxsize)
        self._q: collections.deque[Any] = collections.deque()
        self._cv = threading.Condition()
        self._closed = False
        self.counters = counters if counters is not None else Counters()
        self.drop_name = drop_name

    def put(self, item: Any) -> Any | None:
        """Append ``item``; returns the dropped oldest item (or None)."""
        with self._cv:
            dropped = None
            if len(self._q) >= self.maxsize:
                dropped = self._q.popleft()
                self.counters.inc(self.drop_name)
            self._q.append(item)
            self._cv.notify()
            return dropped

    def get(self, timeout: float | None = None) -> Any | None:
        """Next item, or None on timeout / when closed and empty."""
        with self._cv:
            end = None if timeout is None else time.monotonic() + timeout
            while not self._q and not self._closed:
                left = None if end is None else end - time.monotonic()
                if left is not None and left <= 0:
                    return None
                self._cv.wait(left)
            return self._q.popleft() if self._q else None

    def close(self) -> None:
        with self._cv:
            self._closed = True
            self._cv.notify_all()

    def __len__(self) -> int:
        with self._cv:
            return len(self._q)


# ---------------------------------------------------------------------------------------------
# Pose buffer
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


# ---------------------------------------------------------------------------------------------
# Stamp synchroniser
@dataclass
class SyncGroup:
    """A complete set of items that share one header stamp."""

    stamp_ns: int
    items: dict[str, Any]

    def __getitem__(self, name: str) -> Any:
        return self.items[name]


@dataclass
class _Pending:
    items: dict[str, Any] = field(default_factory=dict)
    since: float = 0.0


class StampSynchronizer:
    """Groups items of several streams by exact header stamp, with a bounded wait.

    ``topics`` must all deliver an item with the same stamp; ``lookups`` are filled at completion
    time by a function ``stamp_ns -> item | None`` (e.g. a pose buffer with tolerance, or the latest
    camera info), re-tried on every :meth:`poll`. A group is emitted (callback and return value) when
    complete. Items are dropped -- and counted per reason in :attr:`counters` as ``drop_<reason>`` --
    when a group waits longer than ``timeout_s`` (``timeout``, also per missing stream as
    ``missing_<name>``), when more than ``max_pending`` stamps are pending (``overflow``: oldest
    first), when a stream already delivered a newer stamp (``superseded``, with ``assume_ordered``:
    reliable FIFO streams never deliver older stamps later, so the missing item was dropped
    upstream), for a repeated item (``duplicate``) or for an item of a stamp already emitted or
    dropped (``late``). The callback is called under the synchroniser's lock, so groups reach it in
    completion order (stamp order for FIFO streams) whichever thread adds; it must not block.
    """

    def __init__(self, topics: Iterable[str], lookups: dict[str, Callable[[int], Any]] | None = None,
                 timeout_s: float = 10.0, max_pending: int = 60, assume_ordered: bool = True,
                 callback: Callable[[SyncGroup], None] | None = None, counters: Counters | None = None,
                 clock: Callable[[], float] = time.monotonic):
        self.topics = list(topics)
        if not self.topics:
            raise ValueError("a synchroniser needs at least one topic")
        if len(set(self.topics)) != len(self.topics):
            raise ValueError(f"synchroniser topics repeat: {self.topics}")
        self.lookups = dict(lookups or {})
        if float(timeout_s) <= 0:
            raise ValueError(f"sync timeout must be > 0 s, not {timeout_s!r}")
        if int(max_pending) < 1:
            raise ValueError(f"sync max_pending must be >= 1, not {max_pending!r}")
        self.timeout_s = float(timeout_s)
        self.max_pending = int(max_pending)
        self.assume_ordered = bool(assume_ordered)
        self.callback = callback
        self.counters = counters if counters is not None else Counters()
        self.clock = clock
        self._pending: dict[int, _Pending] = {}
        self._newest: dict[str, int] = {}
        self._done: collections.OrderedDict[int, None] = collections.OrderedDict()
        self._lock = threading.RLock()

    # -- bookkeeping
    def _drop(self, stamp: int, reason: str) -> None:
        p = self._pending.pop(stamp, None)
        self.counters.inc(f"drop_{reason}")
        if p is not None:
            for name in self.topics:
                if name not in p.items:
                    self.counters.inc(f"missing_{name}")
            for name, fn in self.lookups.items():
                if fn(stamp) is None:
                    self.counters.inc(f"missing_{name}")
        self._mark_done(stamp)

    def _mark_done(self, stamp: int) -> None:
        self._done[stamp] = None
        while len(self._done) > 4 * self.max_pending + 100:
            self._done.popitem(last=False)

    def _try_complete(self, stamp: int) -> SyncGroup | None:
        p = self._pending.get(stamp)
        if p is None or any(t not in p.items for t in self.topics):
            return None
        extra = {}
        for name, fn in self.lookups.items():
            v = fn(stamp)
            if v is None:
                return None
            extra[name] = v
        del self._pending[stamp]
        self._mark_done(stamp)
        self.counters.inc("synced")
        return SyncGroup(stamp, {**p.items, **extra})

    def _emit(self, groups: list[SyncGroup]) -> list[SyncGroup]:
        if self.callback is not None:
            for g in groups:
                self.callback(g)
        return groups

    # -- API
    def add(self, topic: str, stamp_ns: int, item: Any) -> list[SyncGroup]:
        """Add one item; returns (and calls back with) the groups this completed, oldest first."""
        if topic not in self.topics:
            raise KeyError(f"unknown synchroniser topic {topic!r} (known: {self.topics})")
        s = int(stamp_ns)
        out: list[SyncGroup] = []
        with self._lock:
            if s in self._done:
                self.counters.inc("drop_late")
                return []
            p = self._pending.get(s)
            if p is None:
                p = self._pending[s] = _Pending(since=self.clock())
            if topic in p.items:
                self.counters.inc("drop_duplicate")
            else:
                p.items[topic] = item
            if self.assume_ordered:
                newest = self._newest.get(topic)
                if newest is None or s > newest:
                    self._newest[topic] = s
                    for old in [t for t in self._pending if t < s and topic not in self._pending[t].items]:
                        self._drop(old, "superseded")
            # every completable group in stamp order (an older one may have become complete through a
            # lookup stored by another thread since its last poll)
            out += self._expire()
            while len(self._pending) > self.max_pending:
                self._drop(min(self._pending), "overflow")
            # the callback runs under the lock: two threads completing consecutive stamps would
            # otherwise hand them on in either order (a burst integrated 3.2 s before 3.17 s once)
            return self._emit(out)

    def poll(self) -> list[SyncGroup]:
        """Re-try lookups of complete-but-waiting groups and expire old ones (call from a timer or
        whenever a looked-up source changes)."""
        with self._lock:
            return self._emit(self._expire())

    def _expire(self) -> list[SyncGroup]:
        out: list[SyncGroup] = []
        now = self.clock()
        for s in sorted(self._pending):
            g = self._try_complete(s)
            if g is not None:
                out.append(g)
            elif now - self._pending[s].since > self.timeout_s:
                self._drop(s, "timeout")
        return out

    def flush(self) -> int:
        """Drop everything pending (counted as ``timeout``); returns how many stamps were dropped."""
        with self._lock:
            stamps = list(self._pending)
            for s in stamps:
                self._drop(s, "timeout")
            return len(stamps)

    @property
    def pending(self) -> int:
        with self._lock:
            return len(self._pending)

    def drops(self) -> dict[str, int]:
        """Dropped stamps per reason."""
        return {k[5:]: v for k, v in self.counters.snapshot().items() if k.startswith("drop_")}


# ---------------------------------------------------------------------------------------------
# Pose source (topic or TF)
POSE_PARAMS: list[Param] = [
    Param("pose_source", "topic", "where camera poses come from: 'topic' (pose_topic) or 'tf' (needs tf2_ros)"),
    Param("pose_topic", "/camera/pose", "pose topic (geometry_msgs/PoseStamped or nav_msgs/Odometry)"),
    Param("pose_type", "auto", "type of pose_topic: 'pose_stamped', 'odometry' or 'auto' (from the ROS graph)"),
    Param("pose_tolerance_s", 0.0, "use the nearest pose within this many seconds when no pose has the exact stamp"),
    Param("pose_buffer", 2000, "poses kept for stamp lookup"),
    Param("world_frame", "map", "world frame of the TF lookup (pose_source 'tf')"),
    Param("camera_frame", "", "camera optical frame of the TF lookup; empty = the image's header.frame_id"),
    Param("tf_cache_s", 60.0, "history the TF buffer keeps, seconds (pose_source 'tf'; tf2's default is 10): "
          "labels may lag their images by up to this much"),
]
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
        self._tf_buffer = None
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
            self._tf_buffer = tf2_ros.Buffer(cache_time=Duration(nanoseconds=int(cache_s * 1e9)))
            self._tf_listener = tf2_ros.TransformListener(self._tf_buffer, node)
        elif self.pose_type == "auto":
            self._timer = node.create_timer(0.2, self._resolve_type, callback_group=callback_group)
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

    def note_frame(self, stamp_ns: int, frame_id: str) -> None:
        """Remember the frame of the image with this stamp, for a TF lookup by stamp alone (bounded
        like the pose buffer); a no-op for the topic source or an empty frame."""
        if self._tf_buffer is None or not frame_id:
            return
        with self._frames_lock:
            self._frames[int(stamp_ns)] = str(frame_id)
            while len(self._frames) > self.buffer.maxlen:
                self._frames.popitem(last=False)

    def lookup(self, stamp_ns: int, frame_id: str = "") -> np.ndarray | None:
        if self._tf_buffer is None:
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
            tf = self._tf_buffer.lookup_transform(self.world_frame, frame, Time(nanoseconds=s),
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


# ---------------------------------------------------------------------------------------------
# Status
class StatusPublisher:
    """Publishes ``/scim/status`` (std_msgs/String, JSON ``{"node", "stage", "progress", "counters",
    ...}``); transient-local (depth 10) so a late subscriber still sees the last stages."""

    def __init__(self, node: Any, topic: str = STATUS_TOPIC, counters: Counters | None = None):
        from std_msgs.msg import String

        self._String = String
        self.node = node
        self.counters = counters
        self.pub = node.create_publisher(String, topic, status_qos())
        self.last: dict[str, Any] = {}

    def publish(self, stage: str, progress: float | None = None, counters: dict[str, int] | None = None,
                **extra: Any) -> dict[str, Any]:
        if counters is None and self.counters is not None:
            counters = self.counters.snapshot()
        doc: dict[str, Any] = {"node": self.node.get_name(), "stage": stage,
                               "progress": None if progress is None else round(float(progress), 4),
                               "counters": dict(counters or {})}
        doc.update(extra)
        self.last = doc
        self.pub.publish(self._String(data=json.dumps(doc, default=_json_default)))
        return doc


def _json_default(o: Any) -> Any:
    if isinstance(o, np.generic):
        return o.item()
    if isinstance(o, np.ndarray):
        return o.tolist()
    return str(o)


# ---------------------------------------------------------------------------------------------
# callbacks that never take the node down
def guarded(node: Any, counters: Counters, name: str, fn: Callable[..., Any]) -> Callable[..., Any]:
    """Wrap a timer / subscription callback: an exception is logged (throttled) and counted as
    ``error_<name>`` instead of escaping into the executor (which would end ``spin``)."""

    def wrapper(*args: Any, **kwargs: Any) -> Any:
        try:
            return fn(*args, **kwargs)
        except Exception as e:
            if type(e).__name__ == "InvalidHandle" and "destruction was requested" in str(e):
                return None  # a timer firing while the node is being destroyed: shutdown, not an error
            counters.inc(f"error_{name}")
            node.get_logger().error(f"{name} failed: {type(e).__name__}: {e}", throttle_duration_sec=5.0)
            return None

    wrapper.__name__ = getattr(fn, "__name__", name)
    return wrapper


# ---------------------------------------------------------------------------------------------
# main() helper
def run_node(factory: Callable[[], Any], args: list[str] | None = None, threads: int = 2) -> int:
    """``rclpy.init`` -> node(s) from ``factory`` -> spin (multi-threaded) until Ctrl-C / shutdown.

    ``factory`` returns a node or a list of nodes (a composition in one process). A node may
    define ``close()`` (stop worker threads) and ``done`` (a threading.Event; spinning stops when it
    is set, e.g. the trainer exits after its job). Returns the exit code.
    """
    import rclpy
    from rclpy.executors import ExternalShutdownException, MultiThreadedExecutor

    rclpy.init(args=args)
    nodes: list[Any] = []
    code = 0
    try:
        made = factory()
        nodes = list(made) if isinstance(made, (list, tuple)) else [made]
        ex = MultiThreadedExecutor(num_threads=max(2, int(threads)))
        for n in nodes:
            ex.add_node(n)
        events = [n.done for n in nodes if isinstance(getattr(n, "done", None), threading.Event)]
        while rclpy.ok() and not any(e.is_set() for e in events):
            ex.spin_once(timeout_sec=0.1)
        code = max([int(getattr(n, "exit_code", 0)) for n in nodes] + [0])
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    except Exception as e:  # a clear message, then a non-zero exit (e.g. bad parameters)
        import sys

        print(f"[scim_ros] fatal: {type(e).__name__}: {e}", file=sys.stderr)
        code = 1
    finally:
        for n in nodes:
            close = getattr(n, "close", None)
            if callable(close):
                try:
                    close()
                except Exception:
                    pass
            try:
                n.destroy_node()
            except Exception:
                pass
        if rclpy.ok():
            rclpy.try_shutdown()
    return code
