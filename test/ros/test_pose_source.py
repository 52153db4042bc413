"""scim_ros.ros.poses.PoseSource: camera poses from TF (with a stand-in ``tf2_ros``) and from the pose
topic (PoseStamped / Odometry), on a real rclpy node.

tf2_ros is not on PyPI, so the TF path is exercised against a small fake module installed into
``sys.modules``. It mimics the real API where PoseSource touches it: ``Buffer()``,
``TransformListener(buffer, node)``, ``Buffer.lookup_transform(target_frame, source_frame, time,
timeout)`` returning a ``geometry_msgs/TransformStamped`` that maps ``source_frame`` points into
``target_frame`` (the inverse when only the opposite edge is stored, as tf2 does), and the exception
tree of tf2_py (``TransformException`` > Lookup / Connectivity / Extrapolation). Unlike tf2 it
serves exact stamps only (no interpolation) and raises ExtrapolationException for any other stamp.
"""

from __future__ import annotations

import sys
import time
import types

import numpy as np
import pytest

rclpy = pytest.importorskip("rclpy")

from geometry_msgs.msg import TransformStamped  # noqa: E402
from scipy.spatial.transform import Rotation  # noqa: E402

from scim_ros.data import conversions as cv  # noqa: E402
from scim_ros.ros import poses  # noqa: E402
from scim_ros.ros.poses import PoseSettings, PoseSource  # noqa: E402
from scim_ros.ros.qos import make_qos  # noqa: E402
from scim_ros.ros.runtime import Counters  # noqa: E402
from scim_ros.ros.sync import StampSynchronizer  # noqa: E402
from scim_ros.settings import settings_of  # noqa: E402

STAMPS = [1_000_000_000, 1_033_333_333, 1_066_666_666, 2_000_000_123]


# ------------------------------------------------------------------ fake tf2_ros
class _TransformException(Exception):
    pass


class _LookupException(_TransformException):
    pass


class _ConnectivityException(_TransformException):
    pass


class _ExtrapolationException(_TransformException):
    pass


def _inverse(ts: TransformStamped) -> TransformStamped:
    """The opposite edge (what tf2 returns when asked child -> parent)."""
    T = cv.transform_to_matrix(ts)
    R, t = T[:3, :3], T[:3, 3]
    ti = -R.T @ t
    q = ts.transform.rotation
    out = TransformStamped()
    out.header.stamp = ts.header.stamp
    out.header.frame_id = ts.child_frame_id
    out.child_frame_id = ts.header.frame_id
    out.transform.translation.x, out.transform.translation.y, out.transform.translation.z = map(float, ti)
    out.transform.rotation.x, out.transform.rotation.y, out.transform.rotation.z = -q.x, -q.y, -q.z
    out.transform.rotation.w = q.w
    return out


class FakeBuffer:
    """Exact-stamp transform store with tf2's lookup semantics and exception types."""

    def __init__(self, cache_time=None, node=None) -> None:
        self.cache_time = cache_time
        self.edges: dict[tuple[str, str], dict[int, TransformStamped]] = {}
        self.calls: list[tuple[str, str, int, int]] = []
        self.fail_with: BaseException | None = None
        FAKE.buffers.append(self)

    def set_transform(self, ts: TransformStamped, authority: str) -> None:
        ns = cv.stamp_to_ns(ts.header.stamp)
        self.edges.setdefault((ts.header.frame_id, ts.child_frame_id), {})[ns] = ts

    def _find(self, target: str, source: str, ns: int) -> TransformStamped:
        inverse = False
        edge = self.edges.get((target, source))
        if edge is None:
            edge, inverse = self.edges.get((source, target)), True
        if edge is None:
            known = {f for e in self.edges for f in e}
            missing = source if source not in known else target
            if target in known and source in known:
                raise _ConnectivityException(f"Could not find a connection between '{target}' and '{source}'")
            raise _LookupException(f'"{missing}" passed to lookupTransform does not exist.')
        if ns not in edge:
            raise _ExtrapolationException(
                f"Lookup would require extrapolation at time {ns * 1e-9:.9f}, but only {sorted(edge)} are known")
        return _inverse(edge[ns]) if inverse else edge[ns]

    def can_transform(self, target_frame: str, source_frame: str, time, timeout=None) -> bool:
        try:
            self._find(target_frame, source_frame, int(time.nanoseconds))
        except _TransformException:
            return False
        return True

    def lookup_transform(self, target_frame: str, source_frame: str, time, timeout=None) -> TransformStamped:
        # the real Buffer reads time.nanoseconds / timeout.nanoseconds (rclpy Time / Duration)
        self.calls.append((target_frame, source_frame, int(time.nanoseconds),
                           int(timeout.nanoseconds) if timeout is not None else 0))
        if self.fail_with is not None:
            raise self.fail_with
        return self._find(target_frame, source_frame, int(time.nanoseconds))


class FakeListener:
    """Does nothing (the real one subscribes /tf and /tf_static and fills the buffer)."""

    def __init__(self, buffer: FakeBuffer, node, *, spin_thread: bool = False, qos=None, static_qos=None) -> None:
        FAKE.listeners.append((buffer, node))


FAKE = types.ModuleType("tf2_ros")
FAKE.TransformException = _TransformException
FAKE.LookupException = _LookupException
FAKE.ConnectivityException = _ConnectivityException
FAKE.ExtrapolationException = _ExtrapolationException
FAKE.Buffer = FakeBuffer
FAKE.TransformListener = FakeListener
FAKE.buffers = []
FAKE.listeners = []


@pytest.fixture
def fake_tf2(monkeypatch):
    FAKE.buffers.clear()
    FAKE.listeners.clear()
    monkeypatch.setitem(sys.modules, "tf2_ros", FAKE)
    return FAKE


@pytest.fixture
def node():
    ctx = rclpy.Context()
    rclpy.init(context=ctx)
    n = rclpy.create_node("pose_source_test", context=ctx)
    try:
        yield n
    finally:
        n.destroy_node()
        rclpy.shutdown(context=ctx)


# ------------------------------------------------------------------ helpers
def known_poses(seed: int = 0) -> dict[int, tuple[np.ndarray, np.ndarray]]:
    """stamp -> (unit quaternion xyzw, translation), seeded."""
    rng = np.random.default_rng(seed)
    out = {}
    for s in STAMPS:
        q = rng.normal(size=4)
        q /= np.linalg.norm(q)
        out[s] = (q, rng.uniform(-3, 3, size=3))
    return out


def expected(q: np.ndarray, t: np.ndarray) -> np.ndarray:
    """Independent reference: scipy's quaternion -> rotation."""
    T = np.eye(4)
    T[:3, :3] = Rotation.from_quat(q).as_matrix()
    T[:3, 3] = t
    return T


def make_tf(stamp: int, parent: str, child: str, q, t) -> TransformStamped:
    ts = TransformStamped()
    ts.header = cv.make_header(stamp, parent, "rclpy")
    ts.child_frame_id = child
    ts.transform.translation.x, ts.transform.translation.y, ts.transform.translation.z = map(float, t)
    ts.transform.rotation.x, ts.transform.rotation.y, ts.transform.rotation.z, ts.transform.rotation.w = map(float, q)
    return ts


def values(**over) -> dict:
    v = {s.name: s.default for s in settings_of(PoseSettings)}
    v.update(over)
    return v


def tf_source(node, counters: Counters | None = None, **over) -> tuple[PoseSource, FakeBuffer]:
    ps = PoseSource(node, values(pose_source="tf", **over), make_qos(), counters or Counters())
    return ps, FAKE.buffers[-1]


# ------------------------------------------------------------------ TF source
def test_tf_pose_equals_transform_camera_in_world(fake_tf2, node):
    ps, buf = tf_source(node, camera_frame="cam_optical")
    assert fake_tf2.listeners == [(buf, node)]  # TransformListener(buffer, node)
    poses = known_poses()
    for s, (q, t) in poses.items():
        buf.set_transform(make_tf(s, "map", "cam_optical", q, t), "test")
    for s, (q, t) in poses.items():
        T = ps.lookup(s)
        assert T is not None and T.shape == (4, 4)
        np.testing.assert_allclose(T, expected(q, t), atol=1e-12)
        cv.check_pose_matrix(T)
    # target = world frame, source = camera frame (camera pose in map), at the image stamp, no blocking wait
    assert buf.calls == [("map", "cam_optical", s, 0) for s in poses]


def test_tf_buffer_history_from_parameter(fake_tf2, node):
    _, buf = tf_source(node)
    assert buf.cache_time.nanoseconds == 60 * 10**9  # default: 60 s, not tf2's 10 s
    _, buf = tf_source(node, tf_cache_s=5.5)
    assert buf.cache_time.nanoseconds == 5_500_000_000
    with pytest.raises(ValueError, match="tf_cache_s"):
        tf_source(node, tf_cache_s=0.0)


def test_tf_frame_order_is_world_then_camera(fake_tf2, node):
    """Only the edge cam -> map is stored: asking map <- cam gets its inverse (as tf2 does); a swapped
    frame order would return the stored transform instead of the camera pose."""
    ps, buf = tf_source(node, world_frame="odom", camera_frame="cam")
    q, t = known_poses()[STAMPS[0]]
    world_in_cam = np.linalg.inv(expected(q, t))
    buf.set_transform(make_tf(STAMPS[0], "cam", "odom", Rotation.from_matrix(world_in_cam[:3, :3]).as_quat(),
                              world_in_cam[:3, 3]), "test")
    np.testing.assert_allclose(ps.lookup(STAMPS[0]), expected(q, t), atol=1e-9)
    assert buf.calls[-1][:2] == ("odom", "cam")


def test_tf_camera_frame_from_param_image_or_note(fake_tf2, node):
    q, t = known_poses()[STAMPS[0]]
    # camera_frame set: it wins over the image's frame
    ps, buf = tf_source(node, camera_frame="cam_param")
    buf.set_transform(make_tf(STAMPS[0], "map", "cam_param", q, t), "test")
    np.testing.assert_allclose(ps.lookup(STAMPS[0], "cam_image"), expected(q, t), atol=1e-12)
    assert buf.calls[-1][1] == "cam_param"
    # camera_frame empty: the image's header.frame_id, given to lookup or noted per stamp beforehand
    c = Counters()
    ps, buf = tf_source(node, counters=c)
    buf.set_transform(make_tf(STAMPS[0], "map", "cam_image", q, t), "test")
    np.testing.assert_allclose(ps.lookup(STAMPS[0], "cam_image"), expected(q, t), atol=1e-12)
    assert ps.lookup(STAMPS[0]) is None  # no frame known for the stamp
    assert ps.lookup(STAMPS[0]) is None  # re-tried by the synchroniser: counted once per stamp
    assert c.get("no_camera_frame") == 1
    ps.note_frame(STAMPS[0], "cam_image")
    np.testing.assert_allclose(ps.lookup(STAMPS[0]), expected(q, t), atol=1e-12)
    assert [call[1] for call in buf.calls] == ["cam_image", "cam_image"]


def test_tf_note_frame_is_bounded(fake_tf2, node):
    ps, _ = tf_source(node, pose_buffer=3)
    for s in range(10):
        ps.note_frame(s, "cam")
    assert ps.noted_stamps() == [7, 8, 9]


def test_tf_missing_transform_is_none_then_counted_timeout_drop(fake_tf2, node):
    c = Counters()
    ps, buf = tf_source(node, counters=c, camera_frame="cam")
    q, t = known_poses()[STAMPS[0]]
    assert ps.lookup(STAMPS[0]) is None  # LookupException: no frames at all
    buf.set_transform(make_tf(STAMPS[0], "map", "cam", q, t), "test")
    assert ps.lookup(STAMPS[1]) is None  # ExtrapolationException: stamp not covered
    buf.set_transform(make_tf(STAMPS[0], "odom", "base", q, t), "test")
    ps2, buf2 = tf_source(node, camera_frame="base")
    buf2.edges = buf.edges
    assert ps2.lookup(STAMPS[0]) is None  # ConnectivityException: map and base not connected
    assert not buf.can_transform("map", "cam", rclpy.time.Time(nanoseconds=STAMPS[1]))

    # in a synchroniser: a frame whose transform never comes times out, counted; a late one completes
    now = [0.0]
    synced = []
    sync = StampSynchronizer(["depth"], lookups={"pose": ps.lookup}, timeout_s=1.0, counters=c,
                             callback=synced.append, clock=lambda: now[0])
    sync.add("depth", STAMPS[0], "d0")
    sync.add("depth", STAMPS[1], "d1")
    sync.add("depth", STAMPS[2], "d2")
    assert [g.stamp_ns for g in synced] == [STAMPS[0]]
    np.testing.assert_allclose(synced[0].items["pose"], expected(q, t), atol=1e-12)
    q2, t2 = known_poses()[STAMPS[2]]
    buf.set_transform(make_tf(STAMPS[2], "map", "cam", q2, t2), "test")  # TF of frame 2 arrives late
    now[0] = 0.5
    sync.poll()
    assert [g.stamp_ns for g in synced] == [STAMPS[0], STAMPS[2]]
    now[0] = 2.0
    sync.poll()
    assert sync.pending == 0 and len(synced) == 2
    assert sync.drops() == {"timeout": 1} and c.get("missing_pose") == 1


def test_tf_other_errors_are_not_swallowed(fake_tf2, node):
    """Only tf2's TransformException family means 'not there yet'; anything else is a bug and surfaces."""
    ps, buf = tf_source(node, camera_frame="cam")
    buf.fail_with = TypeError("lookup_transform() got an unexpected keyword argument")
    with pytest.raises(TypeError):
        ps.lookup(STAMPS[0])
    buf.fail_with = _TransformException("generic tf2 error")
    assert ps.lookup(STAMPS[0]) is None


@pytest.mark.parametrize("q, t, match", [
    ((0.0, 0.0, 0.0, 2.0), (0.0, 0.0, 0.0), "not a unit quaternion"),  # scaled rotation, not orthonormal
    ((0.0, 0.0, 0.0, 0.0), (0.0, 0.0, 0.0), "not a unit quaternion"),
    ((0.0, 0.0, 0.0, 1.0), (float("nan"), 0.0, 0.0), "non-finite"),
    ((float("nan"), 0.0, 0.0, 1.0), (0.0, 0.0, 0.0), "non-finite"),
    ((0.0, 0.0, 0.0, 1.0), (float("inf"), 0.0, 0.0), "non-finite"),
])
def test_tf_bad_transform_rejected(fake_tf2, node, q, t, match):
    ts = make_tf(STAMPS[0], "map", "cam", q, t)
    with pytest.raises(cv.ConversionError, match=f"transform .*{match}"):
        cv.transform_to_matrix(ts)
    c = Counters()
    ps, buf = tf_source(node, counters=c, camera_frame="cam")
    buf.set_transform(ts, "test")
    T = ps.lookup(STAMPS[0])
    assert T is not None and np.isnan(T).all()  # BAD_POSE: the waiting frame is dropped at once
    assert np.isnan(ps.lookup(STAMPS[0])).all()  # looked up again (the synchroniser re-tries)
    assert c.get("bad_pose_msgs") == 1 and len(buf.calls) == 1  # counted once, TF not asked again


def test_transform_to_matrix_accepts_transform_and_matches_pose():
    q, t = known_poses(3)[STAMPS[1]]
    ts = make_tf(STAMPS[1], "map", "cam", q, t)
    np.testing.assert_allclose(cv.transform_to_matrix(ts), expected(q, t), atol=1e-12)
    np.testing.assert_allclose(cv.transform_to_matrix(ts.transform), expected(q, t), atol=1e-12)
    ps_msg = cv.matrix_to_pose_stamped(expected(q, t), cv.make_header(STAMPS[1], "map", "rclpy"), "rclpy")
    np.testing.assert_allclose(cv.pose_to_matrix(ps_msg), cv.transform_to_matrix(ts), atol=1e-9)


def test_tf_without_tf2_ros_is_clear_runtime_error(monkeypatch, node):
    monkeypatch.setitem(sys.modules, "tf2_ros", None)  # import tf2_ros -> ImportError, even on a full install
    assert not poses.tf2_available()
    with pytest.raises(RuntimeError, match="pose_source is 'tf' but tf2_ros does not import.*pose_source:=topic"):
        PoseSource(node, values(pose_source="tf"), make_qos(), Counters())


def test_tf2_available_with_fake(fake_tf2):
    assert poses.tf2_available()


@pytest.mark.parametrize("bad", ["tff", "", "odometry", "TF2"])
def test_invalid_pose_source_is_value_error(node, bad):
    with pytest.raises(ValueError, match="pose_source must be 'topic' or 'tf'"):
        PoseSource(node, values(pose_source=bad), make_qos(), Counters())


def test_invalid_pose_type_is_value_error(node):
    with pytest.raises(ValueError, match="pose_type must be one of"):
        PoseSource(node, values(pose_type="twist"), make_qos(), Counters())


def test_pose_source_is_case_insensitive(fake_tf2, node):
    ps, _ = tf_source(node)
    assert ps.source == "tf"
    ps = PoseSource(node, values(pose_source="TF"), make_qos(), Counters())
    assert ps.source == "tf" and ps.tf_buffer is FAKE.buffers[-1]


# ------------------------------------------------------------------ topic source agrees with TF
def test_topic_pose_stamped_and_odometry_agree_with_tf(fake_tf2, node):
    from geometry_msgs.msg import PoseStamped
    from nav_msgs.msg import Odometry

    poses = known_poses(7)
    ps_tf, buf = tf_source(node, camera_frame="cam")
    for s, (q, t) in poses.items():
        buf.set_transform(make_tf(s, "map", "cam", q, t), "test")
    counters = Counters()
    notified = []
    src_ps = PoseSource(node, values(pose_topic="/pose_source_test/pose", pose_type="pose_stamped"),
                        make_qos(), counters, on_pose=lambda: notified.append(1))
    src_odom = PoseSource(node, values(pose_topic="/pose_source_test/odom", pose_type="auto"),
                          make_qos(), counters)
    pub_ps = node.create_publisher(PoseStamped, "/pose_source_test/pose", make_qos())
    pub_odom = node.create_publisher(Odometry, "/pose_source_test/odom", make_qos())
    msgs = []
    for s, (q, t) in poses.items():
        header = cv.make_header(s, "map", "rclpy")
        # the conversion writers take the pose as a matrix; build it independently of conversions
        msgs.append((cv.matrix_to_pose_stamped(expected(q, t), header, "rclpy"),
                     cv.matrix_to_odometry(expected(q, t), header, "cam", "rclpy")))
    ex = rclpy.executors.SingleThreadedExecutor(context=node.context)
    ex.add_node(node)

    def complete() -> bool:
        return all(src.lookup(s) is not None for src in (src_ps, src_odom) for s in poses)

    t0 = time.monotonic()
    while not complete() and time.monotonic() - t0 < 10:
        for m_ps, m_odom in msgs:  # re-sent until discovery matched; a stamp is stored once
            pub_ps.publish(m_ps)
            pub_odom.publish(m_odom)
        for _ in range(10):
            ex.spin_once(timeout_sec=0.02)
    ex.remove_node(node)
    assert complete(), counters.snapshot()
    assert src_odom.pose_type == "odometry"  # auto resolved from the graph
    assert notified and counters.get("bad_pose_msgs") == 0
    for s, (q, t) in poses.items():
        ref = expected(q, t)
        T_tf = ps_tf.lookup(s)
        np.testing.assert_allclose(T_tf, ref, atol=1e-12)
        np.testing.assert_allclose(src_ps.lookup(s), T_tf, atol=1e-9)
        np.testing.assert_allclose(src_odom.lookup(s), T_tf, atol=1e-9)
    assert src_ps.lookup(STAMPS[0] + 1) is None  # exact stamps only with pose_tolerance_s 0


# ------------------------------------------------------------------ the mapping node on TF poses
def _mapping_frame(stamp: int, frame: str = "camera") -> dict:
    from scim_ros.ros.nodes import mapping_node as mn

    mw, mh = 64, 48
    K = np.array([[50.0, 0, mw / 2], [0, 50.0, mh / 2], [0, 0, 1.0]])
    hdr = cv.make_header(stamp, frame, "rclpy")
    return {
        mn.DEPTH_TOPIC: cv.numpy_to_image(np.full((mh, mw), 1000, np.uint16), "16UC1", hdr, "rclpy"),
        mn.LABELS_TOPIC: cv.numpy_to_image(np.full((mh, mw), 5, np.uint16), "mono16", hdr, "rclpy"),
        mn.UNCERTAINTY_TOPIC: cv.numpy_to_image(np.full((mh, mw), 0.1, np.float32), "32FC1", hdr, "rclpy"),
        mn.INFO_TOPIC: cv.make_camera_info(K, mw, mh, hdr, "rclpy"),
    }


def _run_mapping_on_tf(camera_frame: str) -> None:
    """Three frames, poses from TF only: one good, one whose transform never comes, one NaN."""
    from rclpy.executors import MultiThreadedExecutor
    from rclpy.parameter import Parameter
    from sensor_msgs.msg import CameraInfo, Image

    from scim_ros.ros.map_store import MapStore
    from scim_ros.ros.nodes import mapping_node as mn

    ctx = rclpy.Context()
    rclpy.init(context=ctx)
    ex = MultiThreadedExecutor(num_threads=3, context=ctx)
    probe = rclpy.create_node("pose_source_probe", context=ctx)
    mapping = None
    try:
        params = dict(voxel_size=0.05, block_count=2000, publish_period_s=0.0, status_period_s=0.5,
                      sync_timeout_s=1.0, threads=1, pose_source="tf", camera_frame=camera_frame)
        store = MapStore()
        mapping = mn.MappingNode(store, context=ctx,
                                 parameter_overrides=[Parameter(k, value=v) for k, v in params.items()])
        ex.add_node(probe)
        ex.add_node(mapping)
        buf = FAKE.buffers[-1]
        assert mapping.pose_source.tf_buffer is buf and FAKE.listeners[-1] == (buf, mapping)
        good, never, nan = 3_000_000_000, 3_100_000_000, 3_200_000_000
        q, t = known_poses(11)[STAMPS[0]]
        buf.set_transform(make_tf(good, "map", "camera", q, t), "test")
        buf.set_transform(make_tf(nan, "map", "camera", (0.0, 0.0, 0.0, 1.0), (float("nan"), 0, 0)), "test")
        types_ = {mn.DEPTH_TOPIC: Image, mn.LABELS_TOPIC: Image, mn.UNCERTAINTY_TOPIC: Image,
                  mn.INFO_TOPIC: CameraInfo}
        pubs = {k: probe.create_publisher(v, k, make_qos("reliable", 100)) for k, v in types_.items()}

        def spin_until(cond, timeout: float) -> bool:
            end = time.monotonic() + timeout
            while time.monotonic() < end and not cond():
                ex.spin_once(timeout_sec=0.02)
            return cond()

        assert spin_until(lambda: all(p.get_subscription_count() >= 1 for p in pubs.values()), 10)
        c = mapping.counters

        def send(stamp: int) -> None:  # one frame at a time: the executor threads may reorder a burst
            for topic, msg in _mapping_frame(stamp).items():
                pubs[topic].publish(msg)

        send(good)
        assert spin_until(lambda: len(store.keyframes) == 1, 5), c.snapshot()
        send(nan)
        assert spin_until(lambda: c.get("drop_bad_pose") == 1, 5), c.snapshot()
        send(never)
        assert spin_until(lambda: c.get("drop_timeout") == 1, 5), c.snapshot()
        np.testing.assert_allclose(store.keyframes[0].pose, expected(q, t), atol=1e-9)
        assert store.keyframes[0].stamp_ns == good and store.map.frames_integrated == 1
        assert c.get("missing_pose") == 1 and c.get("bad_pose_msgs") == 1, c.snapshot()
        assert ("map", "camera", good, 0) in buf.calls
    finally:
        if mapping is not None:
            mapping.close()
            ex.remove_node(mapping)
            mapping.destroy_node()
        probe.destroy_node()
        ex.shutdown()
        rclpy.shutdown(context=ctx)


@pytest.mark.slow
def test_mapping_node_takes_poses_from_tf(fake_tf2):
    _run_mapping_on_tf(camera_frame="camera")


@pytest.mark.slow
def test_mapping_node_tf_camera_frame_from_image_header(fake_tf2):
    _run_mapping_on_tf(camera_frame="")
