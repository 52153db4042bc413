"""scim_ros.ros.runtime: synchroniser, pose buffer, queues, QoS parameters (pure Python parts first)."""

from __future__ import annotations

import json
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from scim_ros.ros.poses import PoseBuffer
from scim_ros.ros.qos import parse_qos
from scim_ros.ros.runtime import BoundedQueue, Counters
from scim_ros.ros.sync import StampSynchronizer

REPO = Path(__file__).resolve().parents[2]
NODES = ["segmentation", "mapping", "rendering", "discovery", "trainer"]


class FakeClock:
    def __init__(self) -> None:
        self.t = 0.0

    def __call__(self) -> float:
        return self.t


def pose(x: float) -> np.ndarray:
    T = np.eye(4)
    T[0, 3] = x
    return T


# ------------------------------------------------------------------ synchroniser
def test_sync_matches_by_stamp_in_any_order():
    got = []
    s = StampSynchronizer(["depth", "labels"], callback=got.append, clock=FakeClock())
    assert s.add("depth", 1, "d1") == []
    assert s.add("depth", 2, "d2") == []
    out = s.add("labels", 1, "l1")
    assert [g.stamp_ns for g in out] == [1] and out[0]["depth"] == "d1" and out[0]["labels"] == "l1"
    s.add("labels", 2, "l2")
    assert [g.stamp_ns for g in got] == [1, 2] and got[1].items == {"depth": "d2", "labels": "l2"}
    assert s.pending == 0 and s.counters.get("synced") == 2 and s.drops() == {}


def test_sync_lookup_waits_then_completes_on_poll():
    poses = PoseBuffer(10)
    s = StampSynchronizer(["depth"], lookups={"pose": poses.lookup}, timeout_s=5, clock=FakeClock())
    assert s.add("depth", 10, "d") == []  # complete except for the pose
    assert s.pending == 1
    poses.add(10, pose(1.0))
    (g,) = s.poll()
    assert g.stamp_ns == 10 and g["pose"][0, 3] == 1.0 and s.pending == 0


def test_sync_timeout_counts_missing_stream():
    clock = FakeClock()
    s = StampSynchronizer(["depth", "labels"], timeout_s=1.0, assume_ordered=False, clock=clock)
    s.add("depth", 1, "d1")
    clock.t = 0.5
    assert s.poll() == [] and s.pending == 1
    clock.t = 1.6
    assert s.poll() == []
    assert s.pending == 0
    assert s.drops() == {"timeout": 1}
    assert s.counters.get("missing_labels") == 1 and s.counters.get("missing_depth") == 0
    # the labels arriving afterwards are late, not a new pending group
    assert s.add("labels", 1, "l1") == [] and s.pending == 0 and s.drops()["late"] == 1


def test_sync_max_pending_drops_oldest():
    s = StampSynchronizer(["depth", "labels"], max_pending=3, assume_ordered=False, clock=FakeClock())
    for i in range(5):
        s.add("depth", i, i)
    assert s.pending == 3 and s.drops() == {"overflow": 2}
    assert [g.stamp_ns for g in s.add("labels", 4, "l")] == [4]
    assert s.add("labels", 0, "l") == [] and s.drops()["late"] == 1  # 0 was dropped


def test_sync_superseded_when_stream_moved_on():
    s = StampSynchronizer(["depth", "labels"], clock=FakeClock())
    for i in range(4):
        s.add("depth", i, i)
    # segmentation skipped frames 0..2: labels for 3 mean 0..2 never get labels
    (g,) = s.add("labels", 3, "l3")
    assert g.stamp_ns == 3 and s.pending == 0 and s.drops() == {"superseded": 3}
    assert s.counters.get("missing_labels") == 3


def test_sync_completes_older_groups_first():
    """A lookup stored without a poll (another thread) makes an older group complete: the next add
    hands on both, oldest first, not the added stamp first."""
    poses: dict[int, str] = {}
    s = StampSynchronizer(["depth"], lookups={"pose": poses.get}, clock=FakeClock())
    assert s.add("depth", 1, "d1") == []
    poses[1], poses[2] = "p1", "p2"
    assert [g.stamp_ns for g in s.add("depth", 2, "d2")] == [1, 2]


def test_sync_hands_groups_on_in_stamp_order_from_concurrent_streams():
    """One thread per FIFO stream (as the mapping node's callback groups): every group reaches the
    callback, in stamp order, although the callback is slow and the streams race."""
    import random

    got: list[int] = []

    def slow_append(g) -> None:
        time.sleep(random.random() * 5e-4)  # widens the window in which another thread could overtake
        got.append(g.stamp_ns)

    n = 300
    # max_pending above n: the threads are not paced here, one may run far ahead of the others
    s = StampSynchronizer(["depth", "labels", "uncertainty"], callback=slow_append, max_pending=n + 1)

    def feed(topic: str, seed: int) -> None:
        rng = random.Random(seed)
        for i in range(n):
            s.add(topic, i, i)
            if rng.random() < 0.3:
                time.sleep(rng.random() * 2e-4)

    threads = [threading.Thread(target=feed, args=(t, k)) for k, t in enumerate(s.topics)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert got == list(range(n)) and s.drops() == {}


def test_sync_duplicate_and_unknown_topic():
    s = StampSynchronizer(["a", "b"], clock=FakeClock())
    s.add("a", 1, "first")
    s.add("a", 1, "second")
    (g,) = s.add("b", 1, "b")
    assert g["a"] == "first" and s.drops() == {"duplicate": 1}
    with pytest.raises(KeyError, match="unknown synchroniser topic"):
        s.add("c", 1, None)
    with pytest.raises(ValueError):
        StampSynchronizer([])
    with pytest.raises(ValueError):
        StampSynchronizer(["a"], timeout_s=0)


def test_sync_is_thread_safe():
    s = StampSynchronizer(["a", "b"], max_pending=10_000, assume_ordered=False)
    n = 500

    def feed(topic: str) -> None:
        for i in range(n):
            s.add(topic, i, i)

    ts = [threading.Thread(target=feed, args=(t,)) for t in ("a", "b")]
    [t.start() for t in ts]
    [t.join() for t in ts]
    assert s.counters.get("synced") == n and s.pending == 0 and s.drops() == {}


# ------------------------------------------------------------------ pose buffer
def test_pose_buffer_exact_nearest_bounded():
    b = PoseBuffer(maxlen=3, tolerance_ns=10)
    for s in (100, 200, 300):
        b.add(s, pose(s))
    assert b.lookup(200)[0, 3] == 200
    assert b.lookup(205)[0, 3] == 200  # nearest within tolerance
    assert b.lookup(296)[0, 3] == 300
    assert b.lookup(250) is None  # 50 ns away from both
    assert b.lookup(205, tolerance_ns=0) is None  # exact only
    b.add(400, pose(400))
    assert len(b) == 3 and b.lookup(100) is None and b.latest_stamp() == 400  # oldest evicted
    out = b.lookup(400)
    out[0, 3] = -1  # a copy: the buffer is unchanged
    assert b.lookup(400)[0, 3] == 400
    with pytest.raises(ValueError, match="finite 4x4"):
        b.add(500, np.full((4, 4), np.nan))
    with pytest.raises(ValueError):
        PoseBuffer(0)


# ------------------------------------------------------------------ queue / counters
def test_bounded_queue_drops_oldest_and_counts():
    c = Counters()
    q = BoundedQueue(2, c, "drop_queue")
    assert q.put(1) is None and q.put(2) is None
    assert q.put(3) == 1  # oldest dropped
    assert c.snapshot() == {"drop_queue": 1} and len(q) == 2
    assert q.get(0.01) == 2 and q.get(0.01) == 3 and q.get(0.01) is None
    q.close()
    t0 = time.monotonic()
    assert q.get(5.0) is None and time.monotonic() - t0 < 1.0  # closed: no wait


def test_parse_qos():
    assert parse_qos("reliable", 10) == ("reliable", 10, "volatile")
    assert parse_qos("BEST-EFFORT", 1, "transient_local") == ("best_effort", 1, "transient_local")
    with pytest.raises(ValueError, match="qos_reliability"):
        parse_qos("sometimes", 10)
    with pytest.raises(ValueError, match="qos_depth"):
        parse_qos("reliable", 0)
    with pytest.raises(ValueError, match="durability"):
        parse_qos("reliable", 1, "forever")


def test_make_qos_profile():
    pytest.importorskip("rclpy")
    from rclpy.qos import DurabilityPolicy, ReliabilityPolicy

    from scim_ros.ros.qos import make_qos, qos_from_params

    q = qos_from_params({"qos_reliability": "best_effort", "qos_depth": 3})
    assert q.reliability == ReliabilityPolicy.BEST_EFFORT and q.depth == 3
    q = make_qos("reliable", 1, "transient_local")
    assert q.reliability == ReliabilityPolicy.RELIABLE and q.durability == DurabilityPolicy.TRANSIENT_LOCAL


def test_status_publisher_json():
    rclpy = pytest.importorskip("rclpy")
    from std_msgs.msg import String

    from scim_ros.ros.qos import latched_qos
    from scim_ros.ros.runtime import StatusPublisher

    ctx = rclpy.Context()
    rclpy.init(context=ctx)
    try:
        node = rclpy.create_node("status_test", context=ctx)
        c = Counters()
        c.inc("frames", 3)
        st = StatusPublisher(node, "/scim/status_test", counters=c)
        got = []
        node.create_subscription(String, "/scim/status_test", lambda m: got.append(json.loads(m.data)), latched_qos())
        doc = st.publish("integrating", 0.5, extra_field=np.int64(2))
        ex = rclpy.executors.SingleThreadedExecutor(context=ctx)
        ex.add_node(node)
        t0 = time.monotonic()
        while not got and time.monotonic() - t0 < 5:
            ex.spin_once(timeout_sec=0.05)
        assert got and got[0] == doc
        assert got[0] == {"node": "status_test", "stage": "integrating", "progress": 0.5,
                          "counters": {"frames": 3}, "extra_field": 2}
        node.destroy_node()
    finally:
        rclpy.shutdown(context=ctx)


def test_guarded_counts_errors_but_not_shutdown() -> None:
    from scim_ros.ros.runtime import guarded

    logged: list[str] = []

    class Logger:
        def error(self, msg: str, **_kw) -> None:
            logged.append(msg)

    class Node:
        def get_logger(self) -> Logger:
            return Logger()

    class InvalidHandle(RuntimeError):  # rclpy's type name for a handle of a node being destroyed
        pass

    def fail(exc: Exception):
        def fn() -> None:
            raise exc
        return fn

    c = Counters()
    assert guarded(Node(), c, "tick", lambda: 7)() == 7
    assert guarded(Node(), c, "tick", fail(ValueError("bad")))() is None
    assert c.get("error_tick") == 1 and logged == ["tick failed: ValueError: bad"]
    guarded(Node(), c, "tick", fail(InvalidHandle("cannot use Destroyable because destruction was requested")))()
    assert c.get("error_tick") == 1 and len(logged) == 1  # shutdown, not an error
    guarded(Node(), c, "tick", fail(InvalidHandle("other")))()
    assert c.get("error_tick") == 2


def test_publishing_once_shut_down_is_dropped_not_raised() -> None:
    """A worker thread that outlives its node's shutdown publishes nothing instead of raising RCLError /
    InvalidHandle (the tracebacks of a discovery run stopped by a signal)."""
    rclpy = pytest.importorskip("rclpy")
    from std_msgs.msg import String

    from scim_ros.ros.runtime import StatusPublisher, publish

    ctx = rclpy.Context()
    rclpy.init(context=ctx)
    node = rclpy.create_node("shutdown_test", context=ctx)
    status = StatusPublisher(node, "/scim/status_shutdown_test")
    pub = node.create_publisher(String, "/shutdown_test", 10)
    assert publish(node, pub, String(data="before"))
    rclpy.shutdown(context=ctx)
    assert not publish(node, pub, String(data="context shut down"))
    assert status.publish("late")["stage"] == "late" and status.last["node"] == "shutdown_test"
    node.destroy_node()
    assert not publish(node, pub, String(data="node destroyed"))
    ctx = rclpy.Context()
    rclpy.init(context=ctx)
    try:
        live = rclpy.create_node("shutdown_test_live", context=ctx)
        with pytest.raises(TypeError):  # while running, a bad publish is still an error
            publish(live, live.create_publisher(String, "/shutdown_test", 10), "not a message")
    finally:
        rclpy.shutdown(context=ctx)


class _Publisher:
    """Stands in for an rclpy publisher: counts the waits for acknowledgements."""

    def __init__(self) -> None:
        self.waits = 0

    def wait_for_all_acked(self, timeout) -> bool:  # noqa: ANN001 - rclpy's Duration
        self.waits += 1
        return True


def test_ack_pacer_waits_once_per_window_and_at_the_end() -> None:
    from scim_ros.ros.runtime import AckPacer

    pubs = [_Publisher(), _Publisher()]
    pacer = AckPacer(pubs, timeout_s=2.0, every=10)
    stop = threading.Event()
    for _ in range(25):
        pacer.sent(stop)
    assert [p.waits for p in pubs] == [2, 2]   # after the 10th and the 20th
    assert pacer.flush(stop)
    assert [p.waits for p in pubs] == [3, 3]   # the last 5
    assert pacer.flush(stop)                   # nothing outstanding: no wait
    assert [p.waits for p in pubs] == [3, 3]


def test_ack_pacer_without_timeout_never_waits() -> None:
    from scim_ros.ros.runtime import AckPacer

    pub = _Publisher()
    pacer = AckPacer([pub], timeout_s=0.0, every=1)
    for _ in range(5):
        pacer.sent(threading.Event())
    assert pacer.flush(threading.Event()) and pub.waits == 0
