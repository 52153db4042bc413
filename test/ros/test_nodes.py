"""Each node in-process with rclpy, fed with synthetic messages; bad messages are drops, not crashes."""

from __future__ import annotations

import json
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import pytest

rclpy = pytest.importorskip("rclpy")

from node_graph import frame_messages, frame_topics, tiny_scene_frames, write_pseudolabel_bag  # noqa: E402
from rclpy.executors import MultiThreadedExecutor  # noqa: E402
from rclpy.parameter import Parameter  # noqa: E402
from sensor_msgs.msg import CameraInfo, Image, PointCloud2  # noqa: E402
from std_msgs.msg import String  # noqa: E402
from std_srvs.srv import Trigger  # noqa: E402

from scim_ros.data import conversions as cv  # noqa: E402
from scim_ros.ros.qos import latched_qos, make_qos  # noqa: E402

pytestmark = pytest.mark.ros
W, H = 64, 48
STATUS_QOS = make_qos("reliable", 100, "transient_local")


class Harness:
    """An rclpy context of its own, a probe node and an executor spun until a condition holds."""

    def __init__(self) -> None:
        self.ctx = rclpy.Context()
        rclpy.init(context=self.ctx)
        self.ex = MultiThreadedExecutor(num_threads=3, context=self.ctx)
        self.probe = rclpy.create_node("probe", context=self.ctx)
        self.ex.add_node(self.probe)
        self.nodes: list[Any] = []
        self.got: dict[str, list[Any]] = {}

    def add(self, node: Any) -> Any:
        self.nodes.append(node)
        self.ex.add_node(node)
        return node

    def listen(self, topic: str, msg_type: Any, qos: Any = None) -> list[Any]:
        box = self.got.setdefault(topic, [])
        self.probe.create_subscription(msg_type, topic, box.append, qos or make_qos("reliable", 100))
        return box

    def pub(self, topic: str, msg_type: Any) -> Any:
        return self.probe.create_publisher(msg_type, topic, make_qos("reliable", 100))

    def spin_until(self, cond: Callable[[], bool], timeout: float = 20.0) -> bool:
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            if cond():
                return True
            self.ex.spin_once(timeout_sec=0.02)
        return cond()

    def wait_matched(self, publisher: Any, n: int = 1, timeout: float = 10.0) -> None:
        assert self.spin_until(lambda: publisher.get_subscription_count() >= n, timeout), "no subscriber matched"

    def close(self) -> None:
        for n in self.nodes:
            if hasattr(n, "close"):
                n.close()
            self.ex.remove_node(n)
            n.destroy_node()
        self.probe.destroy_node()
        self.ex.shutdown()
        rclpy.shutdown(context=self.ctx)


@pytest.fixture
def h():
    harness = Harness()
    yield harness
    harness.close()


def statuses(box: list[Any], node: str) -> list[dict]:
    return [d for d in (json.loads(m.data) for m in box) if d["node"] == node]


def overrides(**kw: Any) -> list[Parameter]:
    return [Parameter(k, value=v) for k, v in kw.items()]


# ------------------------------------------------------------------ segmentation
@pytest.fixture(scope="module")
def tiny_checkpoint(tmp_path_factory) -> Path:
    """A randomly initialised light model: enough to check shapes, headers, ids and drops."""
    import torch

    from scim_ros.perception import segmentation as seg

    torch.manual_seed(0)
    model = seg.build_model("deeplabv3plus", "resnet18", num_classes=42, output_stride=16,
                            aspp_channels=32, decoder_channels=32)
    meta = seg.model_meta(model, class_ids=list(range(1, 43)))
    return seg.save_checkpoint(tmp_path_factory.mktemp("model") / "tiny.pt", model, meta)


def color_msg(stamp_ns: int, enc: str = "rgb8", w: int = W, h: int = H) -> Image:
    rng = np.random.default_rng(stamp_ns)
    if enc == "mono16":
        img = rng.integers(0, 255, (h, w), dtype=np.uint16)
    else:
        img = rng.integers(0, 255, (h, w, 3), dtype=np.uint8)
    return cv.numpy_to_image(img, enc, cv.make_header(stamp_ns, "camera", "rclpy"), "rclpy")


def test_segmentation_publishes_three_outputs_with_the_colour_header(h, tiny_checkpoint):
    from scim_ros.ros.nodes.segmentation_node import SegmentationNode

    node = h.add(SegmentationNode(context=h.ctx, parameter_overrides=overrides(
        model_path=str(tiny_checkpoint), feature_every=2, queue_size=8, threads=1, status_period_s=0.2)))
    labels = h.listen("/scim/semantics/labels", Image)
    unc = h.listen("/scim/semantics/uncertainty", Image)
    feats = h.listen("/scim/semantics/features", Image)
    status = h.listen("/scim/status", String, STATUS_QOS)
    pub = h.pub("/camera/color/image_raw", Image)
    h.wait_matched(pub)
    stamps = [1_000_000_000 + i * 33_000_000 for i in range(4)]
    for s in stamps:
        pub.publish(color_msg(s))
    pub.publish(color_msg(5, enc="mono16"))  # wrong encoding: counted, not a crash
    bad = color_msg(6)
    bad.data = bad.data[:-7]  # size mismatch
    pub.publish(bad)
    # all three outputs: the uncertainty and features of the last frame are published after its labels
    assert h.spin_until(lambda: (len(labels), len(unc), len(feats)) == (4, 4, 2)
                        and node.counters.get("drop_bad_image") == 2, 60)
    assert [cv.stamp_to_ns(m.header.stamp) for m in labels] == stamps
    assert [cv.stamp_to_ns(m.header.stamp) for m in unc] == stamps
    assert [cv.stamp_to_ns(m.header.stamp) for m in feats] == stamps[::2]  # every 2nd frame
    for m in labels + unc + feats:
        assert m.header.frame_id == "camera"
    lab = cv.image_to_numpy(labels[0], "mono16")
    assert lab.shape == (H, W) and lab.min() >= 1 and lab.max() <= 42
    u = cv.image_to_numpy(unc[0], "32FC1")
    assert u.shape == (H, W) and np.isfinite(u).all()
    f = cv.image_to_numpy(feats[0])
    assert f.shape[:2] == (H // 8, W // 8) and feats[0].encoding == f"32FC{f.shape[2]}"
    assert h.spin_until(lambda: any(d["counters"].get("drop_bad_image") == 2
                                    for d in statuses(status, "segmentation")), 10)


def test_segmentation_bounded_queue_drops_oldest(h, tiny_checkpoint):
    from scim_ros.ros.nodes.segmentation_node import SegmentationNode

    node = h.add(SegmentationNode(context=h.ctx, parameter_overrides=overrides(
        model_path=str(tiny_checkpoint), queue_size=1, threads=1, feature_every=0, qos_depth=50)))
    labels = h.listen("/scim/semantics/labels", Image)
    pub = h.pub("/camera/color/image_raw", Image)
    h.wait_matched(pub)
    n = 30
    for i in range(n):
        pub.publish(color_msg(10 + i, w=320, h=240))
    assert h.spin_until(lambda: node.counters.get("frames_in") == n, 30)
    assert h.spin_until(lambda: len(labels) + node.counters.get("drop_queue_full") == n, 60)
    assert node.counters.get("drop_queue_full") > 0 and len(labels) >= 1
    got = [cv.stamp_to_ns(m.header.stamp) for m in labels]
    assert got == sorted(got) and got[-1] == 10 + n - 1  # newest wins


# ------------------------------------------------------------------ mapping + rendering
MW, MH = 160, 120  # (the ray caster reads its range map at 1/8: tiny images render poorly)
K = np.array([[100.0, 0, MW / 2], [0, 100.0, MH / 2], [0, 0, 1.0]])


def frame_msgs(stamp_ns: int, x: float = 0.0, depth_m: float = 1.0, label: int = 5, mm: bool = True):
    """Depth (a wall at depth_m), labels, uncertainty, camera info and pose of one frame."""
    hdr = cv.make_header(stamp_ns, "camera", "rclpy")
    if mm:
        depth = cv.numpy_to_image(np.full((MH, MW), int(depth_m * 1000), np.uint16), "16UC1", hdr, "rclpy")
    else:
        depth = cv.numpy_to_image(np.full((MH, MW), depth_m, np.float32), "32FC1", hdr, "rclpy")
    labels = np.full((MH, MW), label, np.uint16)
    labels[:, : MW // 4] = 41  # a novel id of an adapted model: does not vote in a 40-class map
    T = np.eye(4)
    T[0, 3] = x
    return {
        "/camera/depth/image_raw": depth,
        "/scim/semantics/labels": cv.numpy_to_image(labels, "mono16", hdr, "rclpy"),
        "/scim/semantics/uncertainty": cv.numpy_to_image(np.full((MH, MW), 0.1, np.float32), "32FC1", hdr, "rclpy"),
        "/camera/color/camera_info": cv.make_camera_info(K, MW, MH, hdr, "rclpy"),
        "/camera/pose": cv.matrix_to_pose_stamped(T, cv.make_header(stamp_ns, "map", "rclpy"), "rclpy"),
    }


MAP_OVERRIDES = dict(voxel_size=0.05, block_count=2000, publish_period_s=0.2, status_period_s=0.2,
                     sync_timeout_s=1.0, pose_type="pose_stamped", threads=1)


def start_mapping(h: Harness, **kw: Any):
    from geometry_msgs.msg import PoseStamped

    from scim_ros.ros.map_store import MapStore
    from scim_ros.ros.nodes.mapping_node import MappingNode
    from scim_ros.ros.nodes.rendering_node import RenderingNode

    store = MapStore()
    mapping = h.add(MappingNode(store, context=h.ctx, parameter_overrides=overrides(**{**MAP_OVERRIDES, **kw})))
    rendering = h.add(RenderingNode(store, context=h.ctx))
    types = {"/camera/depth/image_raw": Image, "/scim/semantics/labels": Image,
             "/scim/semantics/uncertainty": Image, "/camera/color/camera_info": CameraInfo,
             "/camera/pose": PoseStamped}
    pubs = {t: h.pub(t, ty) for t, ty in types.items()}
    for p in pubs.values():
        h.wait_matched(p)
    return store, mapping, rendering, pubs


def send(pubs: dict, msgs: dict, order: list[str] | None = None) -> None:
    for t in order or list(msgs):
        pubs[t].publish(msgs[t])


def test_mapping_integrates_and_publishes_voxels(h):
    from geometry_msgs.msg import PoseStamped

    store, mapping, rendering, pubs = start_mapping(h)
    voxels = h.listen("/scim/map/voxels", PointCloud2)
    keyframes = h.listen("/scim/map/keyframes", PoseStamped)
    stamps = [2_000_000_000 + i * 100_000_000 for i in range(3)]
    for i, s in enumerate(stamps):
        msgs = frame_msgs(s, x=0.02 * i, mm=(i != 1))
        order = list(msgs)[::-1] if i == 2 else None  # pose + info before the images: any order works
        send(pubs, msgs, order)
    assert h.spin_until(lambda: len(keyframes) == 3, 30), mapping.counters.snapshot()
    assert [cv.stamp_to_ns(m.header.stamp) for m in keyframes] == stamps
    assert [k.stamp_ns for k in store.keyframes] == stamps and store.map.frames_integrated == 3
    assert mapping.counters.get("label_pixels_out_of_range") == 3 * MH * (MW // 4)
    assert h.spin_until(lambda: len(voxels) > 0 and voxels[-1].width > 100, 10)
    arrays = cv.pointcloud2_to_arrays(voxels[-1])
    assert list(arrays) == ["x", "y", "z", "rgb", "label", "uncertainty", "weight"]
    assert np.all(np.abs(arrays["z"] - 1.0) < 0.11)  # the wall at 1 m
    assert set(np.unique(arrays["label"])) <= {0, 5}
    # the rendering of a keyframe sees the wall with its label
    r = rendering.render_keyframe(store.keyframes[0], publish=False)
    hit = r.voxel_ids >= 0
    assert hit.mean() > 0.5 and np.all(np.abs(r.depth[hit] - 1.0) < 0.11)
    right = hit.copy()
    right[:, : MW // 2] = False  # the left quarter had novel ids that did not vote: label 0 there
    assert np.mean(r.labels[right] == 5) > 0.95 and np.mean(r.labels[:, :10][hit[:, :10]] == 0) > 0.9


@pytest.mark.slow
def test_mapping_burst_of_frames_keeps_every_frame(h):
    """Frames published back to back: each stream keeps its order through the executor threads (one
    mutually exclusive callback group per stream), so nothing is dropped as superseded or late."""
    from geometry_msgs.msg import PoseStamped

    store, mapping, _rendering, pubs = start_mapping(h)
    assert len({id(g) for g in mapping.stream_groups.values()}) == len(mapping.stream_groups) >= 3
    keyframes = h.listen("/scim/map/keyframes", PoseStamped)
    stamps = [3_000_000_000 + i * 33_333_333 for i in range(8)]  # within the input QoS depth (10)
    for i, s in enumerate(stamps):
        send(pubs, frame_msgs(s, x=0.01 * i))
    assert h.spin_until(lambda: len(keyframes) == len(stamps), 60), mapping.counters.snapshot()
    assert [cv.stamp_to_ns(m.header.stamp) for m in keyframes] == stamps
    snap = mapping.counters.snapshot()
    assert not {k: v for k, v in snap.items() if k.startswith("drop_") and v}, snap
    # nobody subscribes to /scim/map/voxels here: the map goes out once it stopped changing, and only once
    assert h.spin_until(lambda: mapping.counters.get("voxel_msgs") == 1, 10), mapping.counters.snapshot()
    h.spin_until(lambda: False, 0.6)  # three more timer periods: the same map is not sent again
    assert mapping.counters.get("voxel_msgs") == 1


VOXEL_LAYOUT = [("x", 0, 7), ("y", 4, 7), ("z", 8, 7), ("rgb", 12, 7), ("label", 16, 6), ("uncertainty", 20, 7),
                ("weight", 24, 7)]  # (name, offset, PointField datatype: 7 FLOAT32, 6 UINT32)


def color_frame(stamp_ns: int, rgb: tuple[int, int, int]) -> Image:
    img = np.empty((MH, MW, 3), np.uint8)
    img[:] = rgb
    return cv.numpy_to_image(img, "rgb8", cv.make_header(stamp_ns, "camera", "rclpy"), "rclpy")


@pytest.mark.parametrize("integrate_color", [False, True])
def test_mapping_voxels_are_latched_for_a_late_subscriber(h, integrate_color):
    """Nobody subscribes while the map is built: it still goes out (once it stopped changing) on the
    transient-local topic, and a subscriber created afterwards gets it, with the aligned layout and an
    rgb field of the map's colour (integrate_color) or of the class palette of the label."""
    from geometry_msgs.msg import PoseStamped
    from rclpy.qos import DurabilityPolicy, ReliabilityPolicy

    from scim_ros.data.classes import palette

    store, mapping, _rendering, pubs = start_mapping(h, integrate_color=integrate_color)
    keyframes = h.listen("/scim/map/keyframes", PoseStamped)
    if integrate_color:
        pubs["/camera/color/image_raw"] = h.pub("/camera/color/image_raw", Image)
        h.wait_matched(pubs["/camera/color/image_raw"])
    colour = (200, 30, 90)
    for i, s in enumerate([5_000_000_000, 5_100_000_000]):
        msgs = frame_msgs(s, x=0.02 * i)
        if integrate_color:
            msgs["/camera/color/image_raw"] = color_frame(s, colour)
        send(pubs, msgs)
    assert h.spin_until(lambda: len(keyframes) == 2, 30), mapping.counters.snapshot()
    assert mapping.pub_voxels.get_subscription_count() == 0
    assert h.spin_until(lambda: mapping.counters.get("voxel_msgs") == 1, 10), mapping.counters.snapshot()
    info = h.probe.get_publishers_info_by_topic("/scim/map/voxels")
    assert len(info) == 1 and info[0].qos_profile.durability == DurabilityPolicy.TRANSIENT_LOCAL
    assert info[0].qos_profile.reliability == ReliabilityPolicy.RELIABLE
    assert mapping.pub_voxels.qos_profile.depth == 1  # (the graph does not report a writer's history depth)

    late = h.listen("/scim/map/voxels", PointCloud2, latched_qos())  # created after the message went out
    assert h.spin_until(lambda: len(late) == 1, 10)
    msg = late[0]
    assert msg.header.frame_id == "map" and msg.width > 100 and msg.height == 1
    assert [(f.name, f.offset, f.datatype) for f in msg.fields] == VOXEL_LAYOUT
    assert msg.point_step == 28 and msg.row_step == 28 * msg.width and not msg.is_bigendian
    arrays = cv.pointcloud2_to_arrays(msg)
    rgb = cv.unpack_rgb(arrays["rgb"])
    labels = arrays["label"]
    assert set(np.unique(labels)) == {0, 5}  # the novel id 41 of the left quarter did not vote
    if integrate_color:
        assert np.abs(rgb.astype(int) - colour).max() <= 1
    else:
        np.testing.assert_array_equal(rgb, palette()[labels])
        assert (rgb[labels == 0] == 0).all() and (rgb[labels == 5] == palette()[5]).all()
    h.spin_until(lambda: False, 0.5)
    assert mapping.counters.get("voxel_msgs") == 1 and len(late) == 1  # the map did not change: not sent again


def test_finalize_puts_the_final_map_on_the_latched_voxels(h):
    """No voxel timer (publish_period_s 0) and no subscriber: /scim/finalize publishes the map once the
    queued frames are integrated, before discovery (which fails here: no colour frame), so a viewer
    opened after the run gets the final map."""
    from geometry_msgs.msg import PoseStamped

    from scim_ros.ros.nodes.discovery_node import DiscoveryNode

    store, mapping, rendering, pubs = start_mapping(h, publish_period_s=0.0)
    disc = h.add(DiscoveryNode(store, rendering, mapping, segmenter=object(), context=h.ctx,
                               parameter_overrides=overrides(delta="1.0", drain_timeout_s=0.5)))
    keyframes = h.listen("/scim/map/keyframes", PoseStamped)
    status = h.listen("/scim/status", String, STATUS_QOS)
    for i, s in enumerate([6_000_000_000, 6_100_000_000]):
        send(pubs, frame_msgs(s, x=0.02 * i))
    assert h.spin_until(lambda: len(keyframes) == 2, 30), mapping.counters.snapshot()
    h.spin_until(lambda: False, 0.3)
    assert mapping.counters.get("voxel_msgs") == 0
    cli = h.probe.create_client(Trigger, "/scim/finalize")
    assert cli.wait_for_service(timeout_sec=5)
    fut = cli.call_async(Trigger.Request())
    assert h.spin_until(fut.done, 10) and fut.result().success, fut.result()
    assert h.spin_until(lambda: any(d["stage"] == "failed" for d in statuses(status, "discovery")), 30)
    assert mapping.counters.get("voxel_msgs") == 1 and disc.counters.get("error_final_voxels") == 0
    late = h.listen("/scim/map/voxels", PointCloud2, latched_qos())
    assert h.spin_until(lambda: len(late) == 1, 10)
    assert late[0].width > 100 and [f.name for f in late[0].fields] == [n for n, _, _ in VOXEL_LAYOUT]


def test_mapping_voxel_messages_keep_to_their_duty_share(h):
    """The surface is extracted under the map lock: after a message that took t s the next waits
    t * (1 / voxels_max_duty - 1) s, so a slow extraction cannot starve integration."""
    from geometry_msgs.msg import PoseStamped

    store, mapping, _rendering, pubs = start_mapping(h, publish_period_s=0.0, voxels_max_duty=0.001)
    voxels = h.listen("/scim/map/voxels", PointCloud2)
    keyframes = h.listen("/scim/map/keyframes", PoseStamped)
    assert h.spin_until(lambda: mapping.pub_voxels.get_subscription_count() > 0, 10)
    send(pubs, frame_msgs(4_000_000_000))
    assert h.spin_until(lambda: len(keyframes) == 1, 30), mapping.counters.snapshot()
    assert mapping.publish_voxels() > 0
    send(pubs, frame_msgs(4_100_000_000, x=0.02))
    assert h.spin_until(lambda: len(keyframes) == 2, 30), mapping.counters.snapshot()
    # the map changed, but 999 x the last message's time has not passed: deferred, counted
    assert mapping.publish_voxels() == -1 and mapping.counters.get("voxel_msgs_deferred") == 1
    mapping.values["voxels_max_duty"] = 1.0  # no limit from the next message on
    assert mapping.publish_voxels(force=True) > 0  # a forced message ignores the limit
    assert h.spin_until(lambda: len(voxels) == 2, 10) and mapping.counters.get("voxel_msgs") == 2
    send(pubs, frame_msgs(4_200_000_000, x=0.04))
    assert h.spin_until(lambda: len(keyframes) == 3, 30), mapping.counters.snapshot()
    assert mapping.publish_voxels() > 0 and mapping.counters.get("voxel_msgs_deferred") == 1


def test_mapping_integrates_while_the_voxel_surface_is_extracted(h, monkeypatch):
    """Only the copy of the grid's arrays holds the map lock: a frame integrates while a (here
    stalled) surface extraction for /scim/map/voxels runs on the copy."""
    from geometry_msgs.msg import PoseStamped

    from scim_ros.mapping import surface as map_surface

    store, mapping, _rendering, pubs = start_mapping(h, publish_period_s=0.0)
    keyframes = h.listen("/scim/map/keyframes", PoseStamped)
    h.listen("/scim/map/voxels", PointCloud2)
    assert h.spin_until(lambda: mapping.pub_voxels.get_subscription_count() > 0, 10)
    send(pubs, frame_msgs(4_000_000_000))
    assert h.spin_until(lambda: len(keyframes) == 1, 30), mapping.counters.snapshot()
    started, release = threading.Event(), threading.Event()
    extract = map_surface.SurfaceSnapshot.surface

    def stalled(self):
        started.set()
        assert release.wait(60)
        return extract(self)

    monkeypatch.setattr(map_surface.SurfaceSnapshot, "surface", stalled)
    sent: list[int] = []
    th = threading.Thread(target=lambda: sent.append(mapping.publish_voxels(force=True)))
    th.start()
    try:
        assert started.wait(10)
        send(pubs, frame_msgs(4_100_000_000, x=0.02))
        assert h.spin_until(lambda: len(keyframes) == 2, 30), mapping.counters.snapshot()
    finally:
        release.set()
        th.join(30)
    assert sent and sent[0] > 0
    assert 0 <= mapping.counters.get("voxels_lock_ms") <= mapping.counters.get("voxels_surface_ms")


def test_mapping_bad_messages_are_counted_drops(h):
    from geometry_msgs.msg import PoseStamped

    store, mapping, rendering, pubs = start_mapping(h)
    keyframes = h.listen("/scim/map/keyframes", PoseStamped)
    status = h.listen("/scim/status", String, STATUS_QOS)
    # 1: depth with a wrong encoding
    m = frame_msgs(10)
    hdr = m["/camera/depth/image_raw"].header
    m["/camera/depth/image_raw"] = cv.numpy_to_image(np.zeros((MH, MW, 3), np.uint8), "rgb8", hdr, "rclpy")
    send(pubs, m)
    # 2: NaN pose
    m = frame_msgs(20)
    m["/camera/pose"].pose.position.x = float("nan")
    send(pubs, m)
    # 3: labels of another size
    m = frame_msgs(30)
    m["/scim/semantics/labels"] = cv.numpy_to_image(np.ones((MH // 2, MW // 2), np.uint16), "mono16",
                                                    m["/scim/semantics/labels"].header, "rclpy")
    send(pubs, m)
    # 4: no labels at all (times out after sync_timeout_s), 5: depth without one valid pixel, 6: a good frame
    m = frame_msgs(40)
    del m["/scim/semantics/labels"]
    send(pubs, m)
    m = frame_msgs(45)
    m["/camera/depth/image_raw"] = cv.numpy_to_image(np.zeros((MH, MW), np.uint16), "16UC1",
                                                     m["/camera/depth/image_raw"].header, "rclpy")
    send(pubs, m)
    send(pubs, frame_msgs(50))
    assert h.spin_until(lambda: len(keyframes) == 1, 20), mapping.counters.snapshot()
    c = mapping.counters
    assert h.spin_until(lambda: c.get("drop_bad_frame") == 2 and c.get("drop_bad_pose") == 1, 10), c.snapshot()
    assert h.spin_until(lambda: c.get("drop_no_valid_depth") == 1, 10), c.snapshot()
    # frame 40 lacked labels: superseded by the labels of frame 50
    assert c.get("drop_superseded") == 1 and c.get("missing_labels") == 1, c.snapshot()
    assert c.get("bad_pose_msgs") == 1
    assert [k.stamp_ns for k in store.keyframes] == [50] and store.map.frames_integrated == 1
    assert h.spin_until(lambda: any(d["counters"].get("drop_bad_frame") == 2 and d.get("keyframes") == 1
                                    for d in statuses(status, "mapping")), 10)


def _trigger(h, name: str):
    cli = h.probe.create_client(Trigger, name)
    assert cli.wait_for_service(timeout_sec=5)
    fut = cli.call_async(Trigger.Request())
    assert h.spin_until(fut.done, 20)
    return fut.result()


def test_mapping_save_without_a_path_fails(h):
    start_mapping(h)
    r = _trigger(h, "/scim/map/save")
    assert not r.success and "map_path" in r.message  # no path given at launch


def test_mapping_save_load_services(h, tmp_path):
    from geometry_msgs.msg import PoseStamped

    path = tmp_path / "m.npz"
    store, mapping, rendering, pubs = start_mapping(h, map_path=str(path))
    keyframes = h.listen("/scim/map/keyframes", PoseStamped)
    send(pubs, frame_msgs(100))
    assert h.spin_until(lambda: len(keyframes) == 1, 20)
    r = _trigger(h, "/scim/map/load")
    assert not r.success and "does not exist" in r.message
    assert [k.stamp_ns for k in store.keyframes] == [100]  # a failed load leaves the map alone
    # the file is fixed at launch: nobody on the graph can point the save at another one
    res = mapping.set_parameters([Parameter("map_path", value=str(tmp_path / "elsewhere.npz"))])
    assert not res[0].successful and mapping.get_parameter("map_path").value == str(path)
    r = _trigger(h, "/scim/map/save")
    assert r.success, r.message
    assert path.is_file() and (tmp_path / "m.npz.keyframes.json").is_file()
    assert not (tmp_path / "elsewhere.npz").exists()
    send(pubs, frame_msgs(200, x=0.05))
    assert h.spin_until(lambda: len(keyframes) == 2, 20)
    r = _trigger(h, "/scim/map/load")
    assert r.success and "1 keyframes" in r.message, r.message
    assert [k.stamp_ns for k in store.keyframes] == [100] and store.map.frames_integrated == 1


def test_render_keyframes_service_publishes_with_source_header(h):
    from geometry_msgs.msg import PoseStamped
    from std_srvs.srv import Trigger

    store, mapping, rendering, pubs = start_mapping(h)
    keyframes = h.listen("/scim/map/keyframes", PoseStamped)
    outs = {k: h.listen(f"/scim/render/{k}", Image) for k in ("depth", "labels", "uncertainty", "voxel_ids")}
    cli = h.probe.create_client(Trigger, "/scim/render/keyframes")
    assert cli.wait_for_service(timeout_sec=5)
    fut = cli.call_async(Trigger.Request())
    assert h.spin_until(fut.done, 10) and not fut.result().success  # nothing integrated yet
    for s in (300, 400):
        send(pubs, frame_msgs(s))
    assert h.spin_until(lambda: len(keyframes) == 2, 20)
    fut = cli.call_async(Trigger.Request())
    assert h.spin_until(fut.done, 10) and fut.result().success
    assert h.spin_until(lambda: all(len(v) == 2 for v in outs.values()), 60), {k: len(v) for k, v in outs.items()}
    enc = {"depth": "32FC1", "labels": "mono16", "uncertainty": "32FC1", "voxel_ids": "32SC1"}
    for k, box in outs.items():
        assert [cv.stamp_to_ns(m.header.stamp) for m in box] == [300, 400]
        assert all(m.encoding == enc[k] and m.header.frame_id == "camera" for m in box)
    ids = cv.image_to_numpy(outs["voxel_ids"][0], "32SC1")
    assert (ids >= 0).mean() > 0.5


# ------------------------------------------------------------------ discovery (mapper composition)
@pytest.fixture(scope="module")
def tiny_scene():
    return tiny_scene_frames()


DISCOVERY_OVERRIDES = dict(delta="1.0", frame_step=2, samples_per_frame=40, n_calls=6, descriptors=["segmentation", "visual"],
                           min_novel_pixels=200, threads=1, ack_timeout_s=1.0)


@pytest.mark.slow
@pytest.mark.parametrize("max_frames", [0, 6], ids=["all_kept", "thinned"])
def test_discovery_finalize_before_frames_twice_and_done(h, tiny_checkpoint, tiny_scene, max_frames):
    """Finalize refuses before frames and while running, then publishes pseudo-labels for every kept frame. With
    ``max_frames`` 6 of 12 frames, the buffer keeps every other frame of the whole trajectory (counted)."""
    from geometry_msgs.msg import PoseStamped
    from std_srvs.srv import Trigger

    from scim_ros.perception import segmentation as seg
    from scim_ros.ros.map_store import MapStore
    from scim_ros.ros.nodes.discovery_node import DiscoveryNode
    from scim_ros.ros.nodes.mapping_node import MappingNode
    from scim_ros.ros.nodes.rendering_node import RenderingNode

    segmenter = seg.load_checkpoint(tiny_checkpoint)
    store = MapStore()
    mapping = h.add(MappingNode(store, context=h.ctx, parameter_overrides=overrides(**MAP_OVERRIDES)))
    rendering = h.add(RenderingNode(store, context=h.ctx))
    extra = {"max_frames": max_frames} if max_frames else {}
    disc = h.add(DiscoveryNode(store, rendering, mapping, segmenter=segmenter, context=h.ctx,
                               parameter_overrides=overrides(**DISCOVERY_OVERRIDES, **extra)))
    pseudo = h.listen("/scim/pseudolabels", Image)
    clusters = h.listen("/scim/clusters", Image)
    classes = h.listen("/scim/pseudolabels/classes", String, latched_qos())
    status = h.listen("/scim/status", String, STATUS_QOS)
    keyframes = h.listen("/scim/map/keyframes", PoseStamped)
    cli = h.probe.create_client(Trigger, "/scim/finalize")
    assert cli.wait_for_service(timeout_sec=5)

    def finalize():
        fut = cli.call_async(Trigger.Request())
        assert h.spin_until(fut.done, 10)
        return fut.result()

    r = finalize()
    assert not r.success and "no frame" in r.message
    pubs = {t: h.pub(t, ty) for t, ty in frame_topics().items()}
    for p in pubs.values():
        h.wait_matched(p)
    stamps = []
    for fr in tiny_scene:
        # features of one frame come from the stream, the rest are recomputed
        f = segmenter.predict(fr.color, return_logits=False).features[0] if fr.index == tiny_scene[0].index else None
        for t, msg in frame_messages(fr, f).items():
            pubs[t].publish(msg)
        stamps.append(fr.stamp_ns)
        assert h.spin_until(lambda n=len(stamps): len(keyframes) == n, 30), mapping.counters.snapshot()
    assert h.spin_until(lambda: disc.counters.get("color_in") == len(stamps) and disc.counters.get("features_in") == 1)
    r = finalize()
    assert r.success and "started" in r.message, r.message
    r2 = finalize()
    assert not r2.success and "already running" in r2.message
    done = lambda: [d for d in statuses(status, "discovery") if d["stage"] in ("done", "failed")]  # noqa: E731
    assert h.spin_until(lambda: bool(done()), 240), statuses(status, "discovery")[-3:]
    final = done()[-1]
    assert final["stage"] == "done", final
    kept = stamps[::2] if max_frames else stamps
    frames = [fr for fr in tiny_scene if fr.stamp_ns in set(kept)]
    assert h.spin_until(lambda: len(pseudo) == len(kept) == len(clusters) and len(classes) == 1, 60)
    assert [cv.stamp_to_ns(m.header.stamp) for m in pseudo] == kept
    assert [cv.stamp_to_ns(m.header.stamp) for m in clusters] == kept
    assert final["frames"] == len(kept) and final["counters"]["pseudolabels_out"] == len(kept)
    thinned = final["counters"].get("frame_buffer_thinned", 0) + final["counters"].get("frame_buffer_skipped", 0)
    assert thinned == len(stamps) - len(kept) and "skipped_no_color" not in final["counters"]
    stages = [d["stage"] for d in statuses(status, "discovery")]
    assert {"rendering", "search", "assignment"} <= set(stages)
    table = json.loads(classes[0].data)
    novel = [int(k) for k, c in table.items() if c["kind"] == "novel"]
    assert final["novel"] == len(novel)
    # the oracle marked the TV uncertain: a novel id covers it
    assert novel and min(novel) >= 41
    gt = np.concatenate([(fr.labels == 25).ravel() for fr in frames])
    pl = np.concatenate([cv.image_to_numpy(m, "mono16").ravel() for m in pseudo])
    # (random features may split it into several clusters: the node's job is that uncertain pixels end up
    # with novel ids, so the union of the novel ids is compared)
    nov = pl >= 41
    iou = float((nov & gt).sum() / max((nov | gt).sum(), 1))
    assert iou >= 0.5, (iou, {n: table[str(n)] for n in novel})
    assert sum(1 for s in stages if s == "done") == 1


def test_mapping_accepts_odometry_poses_auto_typed(h):
    from geometry_msgs.msg import PoseStamped
    from nav_msgs.msg import Odometry

    from scim_ros.ros.map_store import MapStore
    from scim_ros.ros.nodes.mapping_node import MappingNode

    store = MapStore()
    odom = h.pub("/camera/pose", Odometry)  # advertised first: pose_type auto finds Odometry in the graph
    mapping = h.add(MappingNode(store, context=h.ctx, parameter_overrides=overrides(
        **{**MAP_OVERRIDES, "pose_type": "auto"})))
    keyframes = h.listen("/scim/map/keyframes", PoseStamped)
    assert h.spin_until(lambda: mapping.pose_source.pose_type == "odometry", 10)
    pubs = {t: h.pub(t, ty) for t, ty in (("/camera/depth/image_raw", Image), ("/scim/semantics/labels", Image),
                                          ("/scim/semantics/uncertainty", Image),
                                          ("/camera/color/camera_info", CameraInfo))}
    pubs["/camera/pose"] = odom
    for p in pubs.values():
        h.wait_matched(p)
    m = frame_msgs(700, x=0.3)
    T = cv.pose_to_matrix(m["/camera/pose"])
    m["/camera/pose"] = cv.matrix_to_odometry(T, m["/camera/pose"].header, backend="rclpy")
    send(pubs, m)
    assert h.spin_until(lambda: len(keyframes) == 1, 20), mapping.counters.snapshot()
    assert abs(store.keyframes[0].pose[0, 3] - 0.3) < 1e-9


def test_pose_source_tf_without_tf2_fails_clearly(h):
    from scim_ros.ros.map_store import MapStore
    from scim_ros.ros.nodes.mapping_node import MappingNode
    from scim_ros.ros.poses import tf2_available

    if tf2_available():
        pytest.skip("tf2_ros is installed here")
    with pytest.raises(RuntimeError, match="tf2_ros"):
        MappingNode(MapStore(), context=h.ctx, parameter_overrides=overrides(pose_source="tf", voxel_size=0.05))


def test_topics_are_remappable(h, tiny_checkpoint):
    from scim_ros.ros.nodes.segmentation_node import SegmentationNode

    h.add(SegmentationNode(context=h.ctx, cli_args=["--ros-args", "-r", "/camera/color/image_raw:=/cam/rgb",
                                                    "-r", "/scim/semantics/labels:=/seg/labels"],
                           parameter_overrides=overrides(model_path=str(tiny_checkpoint), threads=1)))
    labels = h.listen("/seg/labels", Image)
    pub = h.pub("/cam/rgb", Image)
    h.wait_matched(pub)
    pub.publish(color_msg(77))
    assert h.spin_until(lambda: len(labels) == 1, 30)
    assert cv.stamp_to_ns(labels[0].header.stamp) == 77


# ------------------------------------------------------------------ trainer
@pytest.mark.slow
def test_trainer_node_trains_on_a_bag_and_exits(h, tiny_checkpoint, tmp_path):
    from scim_ros.perception import segmentation as seg
    from scim_ros.ros.nodes.trainer_node import TrainerNode

    bag = write_pseudolabel_bag(tmp_path / "pl", H, W)
    out = tmp_path / "adapted.pt"
    status = h.listen("/scim/status", String, STATUS_QOS)
    node = h.add(TrainerNode(context=h.ctx, parameter_overrides=overrides(
        bag=str(bag), base_model=str(tiny_checkpoint), out=str(out), epochs=2, batch_size=2, crop=32,
        max_iters_per_epoch=1, threads=1)))
    assert h.spin_until(node.done.is_set, 120)
    assert node.exit_code == 0, statuses(status, "trainer")
    assert h.spin_until(lambda: any(d["stage"] == "done" for d in statuses(status, "trainer")), 10)
    stages = [d["stage"] for d in statuses(status, "trainer")]
    assert stages.count("training") == 2 and stages[-1] == "done"
    adapted = seg.load_checkpoint(out)
    assert 43 in adapted.class_ids


def test_trainer_node_needs_bag_and_out(h):
    from scim_ros.ros.nodes.trainer_node import TrainerNode

    with pytest.raises(ValueError, match="'bag' is required"):
        TrainerNode(context=h.ctx)
