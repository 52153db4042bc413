"""scim_ros.data.bag: scene -> bag conversion, rosbag2 metadata, atomic writes, crash-safe recording."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest
import yaml
from shared_data import shared_path

from scim_ros.data import bag
from scim_ros.data import conversions as cv
from scim_ros.data.scene import Frame, Scene, write_export, write_sens
from scim_ros.data.stamps import EPOCH_NS, absolute_stamp

H, W, N = 48, 64, 12
K = np.array([[50.0, 0, 32], [0, 50.0, 24], [0, 0, 1]])


def _frames(n: int = N, labels: bool = True, bad_pose_at: int | None = None) -> list[Frame]:
    rng = np.random.default_rng(0)
    out = []
    for i in range(n):
        T = np.eye(4)
        T[:3, 3] = [0.05 * i, 0.0, 1.0]
        if i == bad_pose_at:
            T[0, 0] = np.nan
        depth = rng.uniform(0.5, 4.0, (H, W)).astype(np.float32)
        depth[0, :5] = 0.0
        out.append(Frame(index=i, stamp_ns=i * 33_333_333 + 5, color=rng.integers(0, 255, (H, W, 3), dtype=np.uint8),
                         depth=depth, pose=T, K=K.copy(),
                         labels=rng.integers(0, 41, (H, W)).astype(np.uint16) if labels else None))
    return out


class _ListScene:
    """A scene held in memory (convert_scene accepts any object with frames())."""

    def __init__(self, frames: list[Frame], skipped: int = 0) -> None:
        self.name, self._frames, self.skipped_invalid_pose = "mem", frames, skipped

    def frames(self):
        return iter(self._frames)


def _check_bag_equals_scene(path: Path, frames: list[Frame]) -> None:
    """Every message of the bag matches the scene frame with the same stamp."""
    by_stamp = {absolute_stamp(f.stamp_ns): f for f in frames}
    seen: dict[str, int] = {}
    for topic, typ, stamp, msg in bag.read_messages(path):
        fr = by_stamp[stamp]
        assert cv.stamp_to_ns((msg.transforms[0] if topic.startswith("/tf") else msg).header.stamp) == stamp
        seen[topic] = seen.get(topic, 0) + 1
        if topic == "/camera/color/image_raw":
            assert msg.encoding == "rgb8" and msg.header.frame_id == "camera_color_optical_frame"
            np.testing.assert_array_equal(cv.image_to_numpy(msg), fr.color)
        elif topic == "/camera/depth/image_raw":
            assert msg.encoding == "16UC1"
            np.testing.assert_array_equal(cv.image_to_numpy(msg), np.rint(fr.depth.astype(np.float64) * 1000).astype(np.uint16))
        elif topic == "/camera/color/camera_info":
            K2, w, h = cv.camera_info_to_intrinsics(msg)
            np.testing.assert_allclose(K2, fr.K)
            assert (w, h) == (fr.color.shape[1], fr.color.shape[0])
        elif topic == "/camera/pose":
            assert typ == "geometry_msgs/msg/PoseStamped" and msg.header.frame_id == "map"
            np.testing.assert_allclose(cv.pose_to_matrix(msg), fr.pose, atol=1e-5)  # text poses: ~1e-6 off-orthonormal
        elif topic == "/scim/gt/labels":
            assert msg.encoding == "mono16"
            np.testing.assert_array_equal(cv.image_to_numpy(msg), fr.labels)
        elif topic == "/tf":
            (tf,) = msg.transforms
            assert tf.header.frame_id == "map" and tf.child_frame_id == "camera_link"
            # map -> camera_link -> (static) optical frame is the pose of the images' frame
            np.testing.assert_allclose(cv.transform_to_matrix(tf.transform) @ cv.OPTICAL_IN_BODY, fr.pose, atol=1e-5)
        elif topic == "/tf_static":
            (tf,) = msg.transforms
            assert (tf.header.frame_id, tf.child_frame_id) == ("camera_link", "camera_color_optical_frame")
            assert stamp == min(by_stamp), "written once, with the first frame"
            np.testing.assert_allclose(cv.transform_to_matrix(tf.transform), cv.OPTICAL_IN_BODY, atol=1e-12)
        else:
            raise AssertionError(f"unexpected topic {topic}")
    n = len(frames)
    want = {"/camera/color/image_raw": n, "/camera/depth/image_raw": n, "/camera/color/camera_info": n,
            "/camera/pose": n, "/tf": n, "/tf_static": 1}
    if frames[0].labels is not None:
        want["/scim/gt/labels"] = n
    assert seen == want


@pytest.mark.parametrize("storage", bag.STORAGES)
def test_convert_roundtrip_and_metadata(tmp_path: Path, storage: str) -> None:
    frames = _frames()
    rep = bag.convert_scene(_ListScene(frames, skipped=2), tmp_path / "b", storage=storage)
    assert rep.frames == N and rep.has_labels and rep.skipped == {"invalid pose (scene reader)": 2}
    _check_bag_equals_scene(tmp_path / "b", frames)
    assert bag.bag_info(tmp_path / "b").latched == {"/tf_static"}
    # metadata.yaml as ros2 bag (Jazzy, rosbag2 metadata v9) reads it
    meta = yaml.safe_load((tmp_path / "b" / "metadata.yaml").read_text())["rosbag2_bagfile_information"]
    for key in ("version", "storage_identifier", "duration", "starting_time", "message_count",
                "topics_with_message_count", "compression_format", "compression_mode", "relative_file_paths",
                "files", "custom_data", "ros_distro"):
        assert key in meta, key
    assert meta["version"] == 9 and meta["storage_identifier"] == storage
    assert meta["message_count"] == 6 * N + 1 and meta["starting_time"]["nanoseconds_since_epoch"] == EPOCH_NS + 5
    assert meta["ros_distro"] == "jazzy" and meta["custom_data"]["scim.frames"] == str(N)
    assert meta["duration"]["nanoseconds"] == (N - 1) * 33_333_333
    ext = ".mcap" if storage == "mcap" else ".db3"
    assert meta["relative_file_paths"] == [f"b{ext}"] and (tmp_path / "b" / f"b{ext}").exists()
    assert meta["files"][0]["path"] == f"b{ext}" and meta["files"][0]["message_count"] == 6 * N + 1
    for t in meta["topics_with_message_count"]:
        tm = t["topic_metadata"]
        static = tm["name"] == "/tf_static"
        assert t["message_count"] == (1 if static else N)
        assert (tm["offered_qos_profiles"][0]["durability"] == "transient_local") == static
        assert tm["serialization_format"] == "cdr" and tm["type_description_hash"].startswith("RIHS01_")
        qos = tm["offered_qos_profiles"]
        assert isinstance(qos, list) and qos[0]["reliability"] == "reliable" and qos[0]["history"] == "keep_last"
    # the type hash is the one of the installed ROS 2 messages
    image = next(t for t in meta["topics_with_message_count"] if t["topic_metadata"]["name"] == "/camera/color/image_raw")
    import json

    import sensor_msgs
    from sensor_msgs.msg import Image  # noqa: F401 - installed messages ship their type description
    share = Path(sensor_msgs.__file__).resolve().parents[3] / "share" / "sensor_msgs" / "msg" / "Image.json"
    if share.exists():
        assert json.loads(share.read_text())["type_hashes"][0]["hash_string"] == \
            image["topic_metadata"]["type_description_hash"]
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".")], "temp folders left behind"


def test_convert_export_folder_and_sens(tmp_path: Path) -> None:
    """Real scene readers: a ScanNet export folder and a .sens file written by the scene module."""
    frames = _frames(8)
    folder = write_export(tmp_path / "scene", frames, K, identity_label_map=True)
    scene_frames = list(Scene.open(folder).frames())
    rep = bag.convert_scene(folder, tmp_path / "from_folder")
    assert rep.frames == len(scene_frames) == 8 and rep.has_labels
    _check_bag_equals_scene(tmp_path / "from_folder", scene_frames)

    sens = write_sens(tmp_path / "s.sens", frames, K)
    sens_frames = list(Scene.open(sens).frames())
    rep = bag.convert_scene(sens, tmp_path / "from_sens", storage="sqlite3")
    assert rep.frames == 8 and not rep.has_labels
    _check_bag_equals_scene(tmp_path / "from_sens", sens_frames)
    stamps = [s for _t, _y, s, _m in bag.read_raw(tmp_path / "from_sens", ["/camera/color/image_raw"])]
    assert stamps == [f.stamp_ns for f in sens_frames]


def test_convert_shared_scannet_sample(tmp_path: Path) -> None:
    src = shared_path("scannet-export-sample/scene0707_00")
    scene_frames = list(Scene.open(src).frames())
    rep = bag.convert_scene(src, tmp_path / "s707")
    assert rep.frames == len(scene_frames) > 0 and not rep.has_labels
    _check_bag_equals_scene(tmp_path / "s707", scene_frames)


def test_convert_skips_bad_frames_and_refuses_existing(tmp_path: Path) -> None:
    frames = _frames(6, bad_pose_at=2)
    rep = bag.convert_scene(_ListScene(frames), tmp_path / "b")
    assert rep.frames == 5 and rep.skipped_total == 1
    before = sorted((p.name, p.stat().st_size) for p in (tmp_path / "b").iterdir())
    with pytest.raises(bag.BagExistsError, match="exists"):
        bag.convert_scene(_ListScene(_frames(3)), tmp_path / "b")

    class Boom(_ListScene):
        def frames(self):
            yield from self._frames[:2]
            raise RuntimeError("disk on fire")

    with pytest.raises(RuntimeError, match="disk on fire"):
        bag.convert_scene(Boom(_frames(3)), tmp_path / "b", force=True)
    # the old bag is untouched, no temp folder is left
    assert sorted((p.name, p.stat().st_size) for p in (tmp_path / "b").iterdir()) == before
    assert bag.bag_info(tmp_path / "b").topics["/camera/pose"][1] == 5
    assert [p.name for p in tmp_path.iterdir()] == ["b"]
    bag.convert_scene(_ListScene(_frames(3)), tmp_path / "b", force=True)
    assert bag.bag_info(tmp_path / "b").topics["/camera/pose"][1] == 3
    with pytest.raises(bag.BagError, match="no convertible frame"):
        bag.convert_scene(_ListScene(_frames(2, bad_pose_at=0)[:1]), tmp_path / "c")
    assert not (tmp_path / "c").exists()
    with pytest.raises(bag.BagError, match="max_frames must be >= 1"):
        bag.convert_scene(_ListScene(_frames(2)), tmp_path / "c", max_frames=0)
    assert not (tmp_path / "c").exists()


def test_cli_convert(tmp_path: Path) -> None:
    from scim_ros.cli.main import main

    folder = write_export(tmp_path / "scene", _frames(4), K, identity_label_map=True)
    assert main(["convert", str(folder), "-o", str(tmp_path / "b"), "--storage", "sqlite3"]) == 0
    assert bag.bag_info(tmp_path / "b").storage == "sqlite3"
    assert main(["convert", str(folder), "-o", str(tmp_path / "b")]) == 1  # exists, no --force
    assert main(["convert", str(folder), "-o", str(tmp_path / "b"), "--force"]) == 0
    assert bag.bag_info(tmp_path / "b").storage == "mcap"


@pytest.mark.parametrize("storage", bag.STORAGES)
def test_corrupt_bags_give_clear_errors(tmp_path: Path, storage: str) -> None:
    bag.convert_scene(_ListScene(_frames(4)), tmp_path / "b", storage=storage)
    data = next(p for p in (tmp_path / "b").iterdir() if p.suffix in (".mcap", ".db3"))
    # truncated storage file
    raw = data.read_bytes()
    data.write_bytes(raw[: len(raw) // 2])
    with pytest.raises(bag.BagError, match=str(tmp_path / "b")):
        list(bag.read_messages(tmp_path / "b"))
    # garbage metadata
    (tmp_path / "b" / "metadata.yaml").write_text("rosbag2_bagfile_information: [1, 2\n")
    with pytest.raises(bag.BagError, match="unreadable"):
        bag.bag_info(tmp_path / "b")
    # missing storage file
    bag.convert_scene(_ListScene(_frames(2)), tmp_path / "c", storage=storage)
    next(p for p in (tmp_path / "c").iterdir() if p.suffix in (".mcap", ".db3")).unlink()
    with pytest.raises(bag.BagError, match="c"):
        list(bag.read_raw(tmp_path / "c"))
    with pytest.raises(bag.BagError, match="does not exist"):
        bag.bag_info(tmp_path / "nope")
    bag.convert_scene(_ListScene(_frames(2)), tmp_path / "d", storage=storage)
    with pytest.raises(bag.BagError, match="no topic"):
        list(bag.read_raw(tmp_path / "d", ["/nope"]))


_KILL_WRITER = textwrap.dedent("""
    import sys, numpy as np
    from scim_ros.data import bag
    from scim_ros.data import conversions as cv
    w = bag.RecordingWriter(sys.argv[1], storage=sys.argv[2], flush_every_s=0).open()
    for i in range(100000):
        img = cv.numpy_to_image(np.full((30, 40), i % 256, np.uint8), "mono8",
                                cv.make_header(i * 1000, "f", backend="rosbags"), backend="rosbags")
        w.write("/img", i * 1000, img)
        if i % 7 == 6:
            w.flush()
            print(i + 1, flush=True)
""")


@pytest.mark.parametrize("storage", bag.STORAGES)
def test_recording_writer_survives_sigkill(tmp_path: Path, storage: str) -> None:
    script = tmp_path / "w.py"
    script.write_text(_KILL_WRITER)
    target = tmp_path / "rec"
    p = subprocess.Popen([sys.executable, str(script), str(target), storage], stdout=subprocess.PIPE, text=True)
    flushed = 0
    while flushed < 200:
        line = p.stdout.readline()
        assert line, "writer died early"
        flushed = int(line)
    os.kill(p.pid, signal.SIGKILL)
    p.wait()
    # never looks whole: no bag at the target, an INCOMPLETE marker, no metadata.yaml
    assert not target.exists()
    part = bag.partial_path(target)
    assert (part / bag.INCOMPLETE).exists() and not list(part.rglob("metadata.yaml"))
    with pytest.raises(bag.IncompleteBagError, match="interrupted"):
        list(bag.read_raw(target))
    stamps = [s for _t, _y, s, _d in bag.read_raw(target, allow_incomplete=True)]
    assert len(stamps) >= flushed and stamps == [i * 1000 for i in range(len(stamps))]
    rep = bag.recover(target)
    assert rep.path == target and rep.messages == len(stamps) and not part.exists()
    msgs = list(bag.read_messages(target))
    assert len(msgs) == len(stamps)
    for i, (_t, _y, s, m) in enumerate(msgs):
        assert s == i * 1000 and cv.image_to_numpy(m)[0, 0] == i % 256
    assert bag.bag_info(target).metadata["custom_data"]["recovered_from"] == "rec.partial"


def test_recording_writer_clean_close(tmp_path: Path) -> None:
    w = bag.RecordingWriter(tmp_path / "r", flush_every_s=0.0).open()
    assert bag.partial_path(tmp_path / "r").exists() and not (tmp_path / "r").exists()
    for i in range(5):
        w.write("/s", i, cv.msg_types("rosbags").String(data=f"m{i}"))
    w.flush()
    assert w.close() == tmp_path / "r"
    assert not bag.partial_path(tmp_path / "r").exists()
    assert [m.data for _t, _y, _s, m in bag.read_messages(tmp_path / "r")] == [f"m{i}" for i in range(5)]
    with pytest.raises(bag.BagExistsError):
        bag.RecordingWriter(tmp_path / "r").open()


def test_header_stamp_without_deserialising() -> None:
    ts = cv.msg_types("rosbags").typestore
    msg = cv.numpy_to_image(np.zeros((2, 2), np.uint8), "mono8", cv.make_header(12_000_000_345, "x", backend="rosbags"),
                            backend="rosbags")
    assert bag.header_stamp_ns(ts.serialize_cdr(msg, "sensor_msgs/msg/Image")) == 12_000_000_345
    assert bag.has_header("sensor_msgs/msg/Image") and not bag.has_header("std_msgs/msg/String")


def test_converted_bag_reads_with_the_mcap_library(tmp_path: Path) -> None:
    """An independent reader (mcap + mcap-ros2-support) sees every topic, real stamps and the camera TF."""
    mcap_reader = pytest.importorskip("mcap.reader")
    decoder = pytest.importorskip("mcap_ros2.decoder")
    frames = _frames()
    bag.convert_scene(_ListScene(frames), tmp_path / "b")
    with open(tmp_path / "b" / "b.mcap", "rb") as f:
        reader = mcap_reader.make_reader(f, decoder_factories=[decoder.DecoderFactory()])
        summary = reader.get_summary()   # the seeking reader: summary, statistics and index are in place
        assert summary is not None and summary.statistics.message_count == 6 * N + 1
        topics = {c.topic: summary.schemas[c.schema_id].name for c in summary.channels.values()}
        assert topics["/tf"] == topics["/tf_static"] == "tf2_msgs/msg/TFMessage"
        assert topics["/camera/pose"] == "geometry_msgs/msg/PoseStamped"
        durability = {c.topic: c.metadata.get("offered_qos_profiles", "") for c in summary.channels.values()}
        assert "transient_local" in durability["/tf_static"] and "transient_local" not in durability["/tf"]
        seen: dict[str, list[int]] = {}
        links: dict[str, tuple[str, str]] = {}
        for _schema, channel, message, msg in reader.iter_decoded_messages():
            header = msg.transforms[0].header if channel.topic.startswith("/tf") else msg.header
            stamp = header.stamp.sec * 10**9 + header.stamp.nanosec
            assert stamp == message.log_time >= EPOCH_NS   # bag time = header time, never 0
            seen.setdefault(channel.topic, []).append(stamp)
            if channel.topic.startswith("/tf"):
                tf = msg.transforms[0]
                links[channel.topic] = (tf.header.frame_id, tf.child_frame_id)
    assert links == {"/tf": ("map", "camera_link"), "/tf_static": ("camera_link", "camera_color_optical_frame")}
    assert len(seen.pop("/tf_static")) == 1
    assert all(len(v) == N for v in seen.values()) and len(seen) == 6
    meta = yaml.safe_load((tmp_path / "b" / "metadata.yaml").read_text())["rosbag2_bagfile_information"]
    stamps = seen["/camera/color/image_raw"]
    assert meta["duration"]["nanoseconds"] == stamps[-1] - stamps[0] == (N - 1) * 33_333_333
