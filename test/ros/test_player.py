"""Player node, multi-process: lossless pacing by a downstream node, real-time rate, end announcement,
`use_sim_time` on its `/clock`."""

from __future__ import annotations

import hashlib
import json
import os
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import numpy as np
import pytest
from builders import RandomScene

from scim_ros.data import bag
from scim_ros.data import conversions as cv

pytestmark = pytest.mark.ros
N_FRAMES, H, W = 60, 48, 64

# A fake pipeline node: subscribes to the colour images (history depth given, so a slow node loses
# frames when fed too fast), optionally sleeps per frame and republishes a mono16 "labels" image with
# the same header, and logs stamp + content hash of what it received.
ECHO = textwrap.dedent("""
    import hashlib, json, os, sys, time
    import rclpy
    from rclpy.qos import HistoryPolicy, QoSProfile, ReliabilityPolicy
    from sensor_msgs.msg import Image
    out, delay, republish, depth = sys.argv[1], float(sys.argv[2]), sys.argv[3] == "1", int(sys.argv[4])
    rclpy.init()
    node = rclpy.create_node("echo")
    pub = node.create_publisher(Image, "/scim/semantics/labels",
                                QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=100,
                                           reliability=ReliabilityPolicy.RELIABLE))
    log = []
    def cb(msg):
        log.append({"stamp": msg.header.stamp.sec * 10**9 + msg.header.stamp.nanosec, "t": time.monotonic(),
                    "md5": hashlib.md5(bytes(msg.data)).hexdigest()})
        if delay:
            time.sleep(delay)
        if republish:
            pub.publish(Image(header=msg.header, height=msg.height, width=msg.width, encoding="mono16",
                              step=msg.width * 2, data=bytes(msg.width * msg.height * 2)))
        with open(out + ".tmp", "w") as f:
            json.dump(log, f)
        os.replace(out + ".tmp", out)
    node.create_subscription(Image, "/camera/color/image_raw", cb,
                             QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=depth,
                                        reliability=ReliabilityPolicy.RELIABLE))
    print("echo ready", flush=True)
    try:
        rclpy.spin(node)
    except (KeyboardInterrupt, Exception):
        pass
""")


@pytest.fixture(scope="module")
def small_bag(tmp_path_factory: pytest.TempPathFactory) -> Path:
    p = tmp_path_factory.mktemp("player") / "b60"
    bag.convert_scene(RandomScene("player-test", N_FRAMES, seed=7, start_ns=1_000_000_000, step_x=0.01), p)
    return p


def bag_images(path: Path) -> dict[int, str]:
    out = {}
    for _t, _y, _s, msg in bag.read_messages(path, ["/camera/color/image_raw"]):
        out[msg.header.stamp.sec * 10**9 + msg.header.stamp.nanosec] = hashlib.md5(bytes(msg.data)).hexdigest()
    return out


def start_echo(tmp: Path, delay: float, republish: bool, depth: int) -> tuple[subprocess.Popen, Path]:
    script, log = tmp / "echo.py", tmp / "echo.json"
    script.write_text(ECHO)
    p = subprocess.Popen([sys.executable, str(script), str(log), str(delay), "1" if republish else "0", str(depth)],
                         stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, env=dict(os.environ))
    assert p.stdout.readline().strip() == "echo ready"
    return p, log


def run_player(*params: str, timeout: float = 60.0) -> subprocess.CompletedProcess:
    args = [sys.executable, "-m", "scim_ros.ros.nodes.player_node", "--ros-args"]
    for prm in params:
        args += ["-p", prm]
    return subprocess.run(args, capture_output=True, text=True, timeout=timeout, env=dict(os.environ))


def stop(p: subprocess.Popen) -> None:
    p.send_signal(2)
    try:
        p.wait(timeout=10)
    except subprocess.TimeoutExpired:
        p.kill()
        p.wait()


@pytest.mark.slow
def test_lossless_feeds_a_slow_node_every_frame(small_bag: Path, tmp_path: Path) -> None:
    # the node keeps only 1 message of history and needs 40 ms per frame: without pacing it would lose frames
    echo, log = start_echo(tmp_path, delay=0.04, republish=True, depth=1)
    try:
        res = run_player(f"bag:={small_bag}", "mode:=lossless", "wait_for_topics:=['/scim/semantics/labels']",
                         "max_in_flight:=1", "frame_timeout_s:=10.0", "done_linger_s:=0.2")
    finally:
        stop(echo)
    assert res.returncode == 0, res.stdout + res.stderr
    got = json.loads(log.read_text())
    want = bag_images(small_bag)
    assert [g["stamp"] for g in got] == sorted(want), "every frame, in order, with its stamp"
    assert all(g["md5"] == want[g["stamp"]] for g in got), "content differs from the bag"
    assert "timeouts 0" in res.stdout + res.stderr


@pytest.mark.slow
def test_lossless_counts_timeouts_when_nothing_answers(small_bag: Path) -> None:
    t0 = time.monotonic()
    res = run_player(f"bag:={small_bag}", "mode:=lossless", "wait_for_topics:=['/nobody:sensor_msgs/msg/Image']",
                     "max_in_flight:=4", "frame_timeout_s:=0.05", "max_frames:=8", "wait_for_subscribers:=0",
                     "startup_timeout_s:=0.5", "done_linger_s:=0.1")
    assert res.returncode == 0, res.stdout + res.stderr
    assert "8 frames" in res.stderr + res.stdout and "timeouts 8" in res.stderr + res.stdout
    assert time.monotonic() - t0 < 30


@pytest.mark.slow
def test_realtime_holds_rate(small_bag: Path, tmp_path: Path) -> None:
    echo, log = start_echo(tmp_path, delay=0.0, republish=False, depth=100)
    try:
        res = run_player(f"bag:={small_bag}", "mode:=realtime", "rate:=1.0", "done_linger_s:=0.2")
    finally:
        stop(echo)
    assert res.returncode == 0, res.stdout + res.stderr
    got = json.loads(log.read_text())
    assert len(got) == N_FRAMES
    rate = (len(got) - 1) / (got[-1]["t"] - got[0]["t"])
    assert abs(rate - 30.0) / 30.0 < 0.10, f"received at {rate:.2f} Hz, expected 30 Hz +-10%"


@pytest.mark.slow
def test_done_announcement_and_bad_parameters(small_bag: Path, tmp_path: Path) -> None:
    """A late subscriber still gets the transient-local done flag while the player stays up."""
    listener = tmp_path / "done.py"
    listener.write_text(textwrap.dedent("""
        import json, sys, rclpy
        from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy
        from std_msgs.msg import Bool, String
        rclpy.init()
        node = rclpy.create_node("done_listener")
        q = QoSProfile(depth=1, reliability=ReliabilityPolicy.RELIABLE, durability=DurabilityPolicy.TRANSIENT_LOCAL)
        got = {}
        node.create_subscription(Bool, "/scim/player/done", lambda m: got.__setitem__("done", m.data), q)
        node.create_subscription(String, "/scim/status", lambda m: got.__setitem__("status", json.loads(m.data)), q)
        import time
        t = time.monotonic()
        while time.monotonic() - t < 20 and not (got.get("done") and got.get("status", {}).get("state") == "done"):
            rclpy.spin_once(node, timeout_sec=0.1)
        print(json.dumps(got))
    """))
    player = subprocess.Popen([sys.executable, "-m", "scim_ros.ros.nodes.player_node", "--ros-args", "-p", f"bag:={small_bag}",
                               "-p", "mode:=lossless", "-p", "wait_for_subscribers:=0", "-p", "exit_on_done:=false",
                               "-p", "max_frames:=5"], stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    try:
        time.sleep(3.0)  # the player has finished by now; the listener joins late
        out = subprocess.run([sys.executable, str(listener)], capture_output=True, text=True, timeout=40)
        got = json.loads(out.stdout.strip().splitlines()[-1])
        assert got["done"] is True and got["status"]["state"] == "done" and got["status"]["frames"] == 5
    finally:
        stop(player)
    res = run_player("bag:=/nonexistent/bag")
    assert res.returncode == 1 and "does not exist" in res.stdout + res.stderr
    res = run_player(f"bag:={small_bag}", "mode:=fast")
    assert res.returncode == 1 and "mode" in res.stdout + res.stderr


@pytest.mark.slow
def test_a_bag_without_the_graphs_inputs_fails_at_once(small_bag: Path, tmp_path: Path) -> None:
    """A bag without depth: an error naming the topic before the first frame, not a timeout per frame."""
    no_depth = tmp_path / "no_depth"
    with bag.BagWriter(no_depth) as w:
        for topic, typ, _stamp, raw in bag.read_raw(small_bag):
            if topic != "/camera/depth/image_raw":
                if topic not in w.counts:
                    w.add_topic(topic, typ)
                w.write_raw(topic, _stamp, raw, typ)
    t0 = time.monotonic()
    res = run_player(f"bag:={no_depth}", "mode:=lossless", "wait_for_topics:=['/scim/map/keyframes']")
    out = res.stdout + res.stderr
    assert res.returncode == 1 and "/camera/depth/image_raw" in out and "require_topics" in out, out
    assert time.monotonic() - t0 < 20 and "Traceback" not in out


@pytest.mark.slow
def test_use_sim_time_follows_the_players_clock(small_bag: Path) -> None:
    """A node with ``use_sim_time`` takes its time from the player's ``/clock`` (the bag's stamps), not the wall."""
    import threading

    import rclpy
    from rclpy.parameter import Parameter
    from sensor_msgs.msg import Image

    from scim_ros.ros.qos import make_qos

    stamps = sorted(bag_images(small_bag))
    ctx = rclpy.Context()
    rclpy.init(context=ctx)
    node = rclpy.create_node("sim_time_probe", context=ctx,
                             parameter_overrides=[Parameter("use_sim_time", Parameter.Type.BOOL, True)])
    seen: list[tuple[int, int]] = []  # (header stamp, node time) per image
    node.create_subscription(Image, "/camera/color/image_raw",
                             lambda m: seen.append((m.header.stamp.sec * 10**9 + m.header.stamp.nanosec,
                                                    node.get_clock().now().nanoseconds)),
                             make_qos("reliable", 100))
    ex = rclpy.executors.SingleThreadedExecutor(context=ctx)
    ex.add_node(node)
    stop_spin = threading.Event()

    def spin() -> None:
        while not stop_spin.is_set():
            ex.spin_once(timeout_sec=0.05)

    spinner = threading.Thread(target=spin)
    spinner.start()
    try:
        time.sleep(1.0)  # discovery
        res = run_player(f"bag:={small_bag}", "mode:=realtime", "rate:=2.0", "done_linger_s:=0.5")
        time.sleep(0.5)
        end_time = node.get_clock().now().nanoseconds
        assert node.get_clock().ros_time_is_active
    finally:
        stop_spin.set()
        spinner.join(5)
        node.destroy_node()
        ex.shutdown()
        rclpy.shutdown(context=ctx)
    assert res.returncode == 0, res.stdout + res.stderr
    assert len(seen) == N_FRAMES
    period = stamps[1] - stamps[0]
    times = [t for _s, t in seen if t > 0]
    assert len(times) >= N_FRAMES - 2  # /clock arrives with the first frame at the latest
    # the node's clock is bag time: within a frame period of each image's stamp, never wall-clock time
    assert all(abs(t - s) <= period for s, t in seen if t > 0), seen[:5]
    assert times == sorted(times)
    assert end_time == stamps[-1]


# Listens to the colour images and /tf and logs both (stamps; for /tf frames, translation, rotation).
TF_LISTENER = textwrap.dedent("""
    import json, os, sys
    import rclpy
    from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy
    from sensor_msgs.msg import Image
    from tf2_msgs.msg import TFMessage
    out = sys.argv[1]
    rclpy.init()
    node = rclpy.create_node("tf_listener")
    log = {"images": [], "tf": [], "tf_static": []}
    def save():
        with open(out + ".tmp", "w") as f:
            json.dump(log, f)
        os.replace(out + ".tmp", out)
    def on_image(msg):
        log["images"].append(msg.header.stamp.sec * 10**9 + msg.header.stamp.nanosec)
        save()
    def on_tf(msg, key="tf"):
        for t in msg.transforms:
            tr, q = t.transform.translation, t.transform.rotation
            log[key].append({"stamp": t.header.stamp.sec * 10**9 + t.header.stamp.nanosec,
                             "parent": t.header.frame_id, "child": t.child_frame_id,
                             "xyz": [tr.x, tr.y, tr.z], "xyzw": [q.x, q.y, q.z, q.w]})
        save()
    q = QoSProfile(depth=100, reliability=ReliabilityPolicy.RELIABLE)
    node.create_subscription(Image, "/camera/color/image_raw", on_image, q)
    node.create_subscription(TFMessage, "/tf", on_tf, q)
    # as tf2's static listener subscribes: transient-local, so a late subscriber still gets it
    node.create_subscription(TFMessage, "/tf_static", lambda m: on_tf(m, "tf_static"),
                             QoSProfile(depth=100, reliability=ReliabilityPolicy.RELIABLE,
                                        durability=DurabilityPolicy.TRANSIENT_LOCAL))
    print("listener ready", flush=True)
    try:
        rclpy.spin(node)
    except (KeyboardInterrupt, Exception):
        pass
""")


def tf2_msgs_env() -> dict[str, str]:
    """The environment of a process that imports tf2_msgs from ``$SCIM_TF2_MSGS`` (tools/build_tf2_msgs.sh)."""
    root = Path(os.environ.get("SCIM_TF2_MSGS", ""))
    if not os.environ.get("SCIM_TF2_MSGS") or not (root / "COMPLETE").is_file():
        pytest.skip("tf2_msgs is not installed here: build it with tools/build_tf2_msgs.sh PREFIX and set "
                    "SCIM_TF2_MSGS=PREFIX/install (CI does)")
    site = sorted(root.glob("lib/python*/site-packages"))
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join([str(site[0]), *filter(None, [env.get("PYTHONPATH")])])
    env["LD_LIBRARY_PATH"] = os.pathsep.join([str(root / "lib"), *filter(None, [env.get("LD_LIBRARY_PATH")])])
    return env


@pytest.mark.slow
def test_the_player_replays_tf_where_tf2_msgs_is_installed(small_bag: Path, tmp_path: Path) -> None:
    """With tf2_msgs (a full ROS install, or tools/build_tf2_msgs.sh) the bag's ``/tf`` goes out with every
    frame (``map`` -> ``camera_link`` at the images' stamps) and its ``/tf_static`` latched (``camera_link`` ->
    the images' frame), and the two compose to the bag's poses; without tf2_msgs the player says it does not
    play them and plays the rest."""
    env = tf2_msgs_env()
    script, log = tmp_path / "listener.py", tmp_path / "listener.json"
    script.write_text(TF_LISTENER)
    listener = subprocess.Popen([sys.executable, str(script), str(log)], stdout=subprocess.PIPE,
                                stderr=subprocess.STDOUT, text=True, env=env)
    try:
        assert listener.stdout.readline().strip() == "listener ready"
        args = [sys.executable, "-m", "scim_ros.ros.nodes.player_node", "--ros-args", "-p", f"bag:={small_bag}",
                "-p", "mode:=lossless", "-p", "done_linger_s:=0.2"]
        res = subprocess.run(args, capture_output=True, text=True, timeout=60, env=env)
        time.sleep(0.5)
    finally:
        stop(listener)
    out = res.stdout + res.stderr
    assert res.returncode == 0 and "not playing" not in out, out
    got = json.loads(log.read_text())
    want = {}
    for _t, _typ, _s, msg in bag.read_messages(small_bag, ["/tf"]):
        for t in msg.transforms:
            want[t.header.stamp.sec * 10**9 + t.header.stamp.nanosec] = t
    poses = {cv.stamp_to_ns(m.header.stamp): cv.pose_to_matrix(m)
             for *_x, m in bag.read_messages(small_bag, ["/camera/pose"])}
    frame_ids = {m.header.frame_id for *_x, m in bag.read_messages(small_bag, ["/camera/color/image_raw"])}
    assert len(want) == N_FRAMES and sorted(got["images"]) == sorted(want) == sorted(poses), \
        "a transform per frame, at its stamp"
    assert sorted(g["stamp"] for g in got["tf"]) == sorted(want), "every transform of the bag, once"
    (static,) = got["tf_static"]
    assert (static["parent"], {static["child"]}) == ("camera_link", frame_ids)
    optical = tf_matrix(static)
    for g in got["tf"]:
        w = want[g["stamp"]]
        assert (g["parent"], g["child"]) == ("map", "camera_link")
        tr, q = w.transform.translation, w.transform.rotation
        assert g["xyz"] == [tr.x, tr.y, tr.z] and g["xyzw"] == [q.x, q.y, q.z, q.w]
        # what tf2 looks up for the images' frame: the camera pose of the bag
        np.testing.assert_allclose(tf_matrix(g) @ optical, poses[g["stamp"]], atol=1e-6)
    # the same bag without tf2_msgs: /tf and /tf_static are named as not played, every frame still goes out
    res = run_player(f"bag:={small_bag}", "mode:=lossless", "wait_for_subscribers:=0", "done_linger_s:=0.2")
    out = res.stdout + res.stderr
    assert res.returncode == 0 and "not playing /tf:" in out and "not playing /tf_static" in out, out
    assert f"{N_FRAMES} frames" in out, out


def tf_matrix(t: dict) -> np.ndarray:
    """4x4 of a logged transform (xyz, quaternion xyzw)."""
    from scipy.spatial.transform import Rotation

    T = np.eye(4)
    T[:3, :3] = Rotation.from_quat(t["xyzw"]).as_matrix()
    T[:3, 3] = t["xyz"]
    return T
