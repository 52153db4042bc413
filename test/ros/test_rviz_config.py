"""The shipped RViz 2 config (scim_ros/config/scim.rviz): RViz 2's file structure, the displays it needs, and
topics that the graph publishes with a QoS the displays' subscriptions match."""

from __future__ import annotations

import time
from pathlib import Path

import pytest
import yaml

from scim_ros.mapping.config import MapConfig
from scim_ros.ros.settings import MappingNodeSettings

REPO = Path(__file__).resolve().parents[2]
RVIZ = REPO / "scim_ros" / "config" / "scim.rviz"
VOXELS = "/scim/map/voxels"
IMAGES = {"/camera/color/image_raw", "/scim/render/labels", "/scim/pseudolabels"}
RELIABILITY = {"Reliable": "reliable", "Best Effort": "best_effort"}
DURABILITY = {"Volatile": "volatile", "Transient Local": "transient_local"}


def load() -> dict:
    return yaml.safe_load(RVIZ.read_text())


def displays() -> list[dict]:
    return load()["Visualization Manager"]["Displays"]


def topic_displays() -> dict[str, dict]:
    return {d["Topic"]["Value"]: d for d in displays() if "Topic" in d}


def reader_qos(d: dict) -> tuple[str, str]:
    t = d["Topic"]
    return RELIABILITY[t["Reliability Policy"]], DURABILITY[t["Durability Policy"]]


def matches(reader: tuple[str, str], writer: tuple[str, str]) -> bool:
    """DDS request-offered rule: a reliable reader needs a reliable writer, a transient-local reader a
    transient-local writer; best-effort and volatile readers match any writer."""
    return (reader[0] == "best_effort" or writer[0] == "reliable") and \
        (reader[1] == "volatile" or writer[1] == "transient_local")


def test_rviz_file_has_rviz2_structure() -> None:
    cfg = load()
    assert {"Panels", "Visualization Manager", "Window Geometry"} <= set(cfg)
    assert all(p["Class"].startswith("rviz_common/") and p["Name"] for p in cfg["Panels"])
    vm = cfg["Visualization Manager"]
    assert vm["Class"] == "" and vm["Enabled"] is True and vm["Name"] == "root"
    assert vm["Global Options"]["Fixed Frame"] == "map" == MappingNodeSettings().frame_id
    assert all(t["Class"].startswith("rviz_default_plugins/") for t in vm["Tools"])
    assert vm["Views"]["Current"]["Class"] == "rviz_default_plugins/Orbit"
    assert {"Width", "Height"} <= set(cfg["Window Geometry"])
    names = [d["Name"] for d in vm["Displays"]]
    assert len(set(names)) == len(names)
    classes = {d["Class"] for d in vm["Displays"]}
    assert classes == {f"rviz_default_plugins/{c}" for c in ("Grid", "TF", "PointCloud2", "Image")}
    for d in vm["Displays"]:
        assert d["Enabled"] is True and d["Value"] is True, d["Name"]
        if "Topic" in d:
            t = d["Topic"]
            assert set(t) >= {"Value", "Depth", "Durability Policy", "History Policy", "Reliability Policy"}, d["Name"]
            assert t["History Policy"] in ("Keep Last", "Keep All") and int(t["Depth"]) >= 1
            reader_qos(d)  # known policy names


def test_rviz_shows_the_latched_voxel_map_and_the_images() -> None:
    by_topic = topic_displays()
    assert set(by_topic) == {VOXELS} | IMAGES
    cloud = by_topic[VOXELS]
    assert cloud["Class"] == "rviz_default_plugins/PointCloud2"
    assert reader_qos(cloud) == ("reliable", "transient_local")  # the last map, for RViz opened after the run
    assert cloud["Color Transformer"] == "RGB8" and cloud["Position Transformer"] == "XYZ"
    assert cloud["Style"] in ("Points", "Boxes")
    assert float(cloud["Size (m)"]) == pytest.approx(MapConfig().voxel_size)
    for topic in IMAGES:
        assert by_topic[topic]["Class"] == "rviz_default_plugins/Image", topic
        # best-effort volatile matches any writer and never holds back a publisher waiting for acknowledgements
        assert reader_qos(by_topic[topic]) == ("best_effort", "volatile"), topic


@pytest.mark.ros
def test_rviz_topics_are_published_by_the_graph_with_matching_qos() -> None:
    """The mapper process's nodes (mapping, rendering, discovery) in-process: every topic RViz shows that
    they publish is offered with a QoS its display's subscription matches; the colour is the topic the
    player plays from a converted bag (and a camera driver's, which a best-effort reader matches too)."""
    rclpy = pytest.importorskip("rclpy")
    from rclpy.executors import SingleThreadedExecutor
    from rclpy.parameter import Parameter
    from rclpy.qos import DurabilityPolicy, ReliabilityPolicy

    from scim_ros.data.bag import TOPICS
    from scim_ros.ros.map_store import MapStore
    from scim_ros.ros.nodes.discovery_node import DiscoveryNode
    from scim_ros.ros.nodes.mapping_node import MappingNode
    from scim_ros.ros.nodes.rendering_node import RenderingNode

    by_topic = topic_displays()
    assert TOPICS["color"][0] == "/camera/color/image_raw" and reader_qos(by_topic[TOPICS["color"][0]])[0] == "best_effort"
    ctx = rclpy.Context()
    rclpy.init(context=ctx)
    ex = SingleThreadedExecutor(context=ctx)
    nodes = []
    try:
        store = MapStore()
        mapping = MappingNode(store, context=ctx)
        rendering = RenderingNode(store, context=ctx)
        disc = DiscoveryNode(store, rendering, mapping, segmenter=object(), context=ctx,
                             parameter_overrides=[Parameter("delta", value="1.0")])
        probe = rclpy.create_node("rviz_probe", context=ctx)
        nodes = [mapping, rendering, disc, probe]
        for n in nodes:
            ex.add_node(n)
        graph_topics = set(by_topic) - {TOPICS["color"][0]}
        end = time.monotonic() + 10
        while time.monotonic() < end and not all(probe.get_publishers_info_by_topic(t) for t in graph_topics):
            ex.spin_once(timeout_sec=0.05)
        for topic in sorted(graph_topics):
            infos = probe.get_publishers_info_by_topic(topic)
            assert infos, f"nobody in the mapper process publishes {topic}"
            for info in infos:
                q = info.qos_profile
                writer = ("reliable" if q.reliability == ReliabilityPolicy.RELIABLE else "best_effort",
                          "transient_local" if q.durability == DurabilityPolicy.TRANSIENT_LOCAL else "volatile")
                assert matches(reader_qos(by_topic[topic]), writer), (topic, writer, reader_qos(by_topic[topic]))
    finally:
        for n in nodes:
            if hasattr(n, "close"):
                n.close()
            ex.remove_node(n)
            n.destroy_node()
        ex.shutdown()
        rclpy.shutdown(context=ctx)


def test_qos_rule_of_the_check() -> None:
    assert matches(("best_effort", "volatile"), ("reliable", "transient_local"))
    assert matches(("reliable", "transient_local"), ("reliable", "transient_local"))
    assert not matches(("reliable", "transient_local"), ("reliable", "volatile"))
    assert not matches(("reliable", "volatile"), ("best_effort", "volatile"))
