"""Recorder node, multi-process: records what the player publishes, stops on done / N messages / SIGINT,
and a SIGKILL mid-recording leaves a recording that is clearly incomplete and recoverable."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import yaml
from builders import RandomScene

from scim_ros.data import bag
from scim_ros.data import conversions as cv
from scim_ros.data.stamps import EPOCH_NS

pytestmark = pytest.mark.ros
N, H, W = 60, 48, 64
IMG = "/camera/color/image_raw:sensor_msgs/msg/Image"


@pytest.fixture(scope="module")
def small_bag(tmp_path_factory: pytest.TempPathFactory) -> Path:
    p = tmp_path_factory.mktemp("rec") / "b60"
    bag.convert_scene(RandomScene("recorder-test", N, seed=3, start_ns=2_000_000_000), p)
    return p


def own_domain() -> dict[str, str]:
    """The environment with a ROS domain of its own (200..229, outside conftest's 100..199): no
    participant left over by an earlier test of this run can count as a matched subscriber."""
    return dict(os.environ, ROS_DOMAIN_ID=str(200 + os.getpid() % 30))


def recorder(out: Path, *params: str, env: dict[str, str] | None = None) -> subprocess.Popen:
    args = [sys.executable, "-m", "scim_ros.ros.nodes.recorder_node", "--ros-args", "-p", f"bag:={out}"]
    for prm in params:
        args += ["-p", prm]
    return subprocess.Popen(args, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                            env=env or dict(os.environ))


def wait_line(p: subprocess.Popen, text: str, timeout: float = 30.0) -> list[str]:
    lines, t = [], time.monotonic()
    while time.monotonic() - t < timeout:
        line = p.stdout.readline()
        if not line:
            break
        lines.append(line)
        if text in line:
            return lines
    raise AssertionError(f"{text!r} not seen in:\n{''.join(lines)}")


def player(bag_path: Path, *params: str, env: dict[str, str] | None = None) -> subprocess.Popen:
    args = [sys.executable, "-m", "scim_ros.ros.nodes.player_node", "--ros-args", "-p", f"bag:={bag_path}",
            "-p", "done_linger_s:=0.5"]
    for prm in params:
        args += ["-p", prm]
    return subprocess.Popen(args, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                            env=env or dict(os.environ))


def images(path: Path, allow_incomplete: bool = False) -> list[tuple[int, np.ndarray]]:
    return [(s, cv.image_to_numpy(m)) for _t, _y, s, m in
            bag.read_messages(path, ["/camera/color/image_raw"] if not allow_incomplete else None, allow_incomplete)]


@pytest.mark.slow
def test_records_until_player_done(small_bag: Path, tmp_path: Path) -> None:
    out = tmp_path / "out"
    env = own_domain()
    rec = recorder(out, f"topics:=['{IMG}', '/camera/pose:geometry_msgs/msg/PoseStamped', '/scim/status']",
                   "stop_delay_s:=0.5", "status_period_s:=0.2", env=env)
    wait_line(rec, "recording /camera/color/image_raw")
    # the player waits until the recorder's image and pose subscriptions are both matched, and then until the
    # recorder acknowledged every message (delivery_timeout_s): without the latter the recorder, matching the
    # pose writer after the player had exited, got 0 of 60 poses (3 of 5 runs beside two busy loops; 6 of 6
    # pass now). The domain of its own keeps subscribers left by earlier tests out. /scim/status is not a
    # played topic (the player does not wait for it): the recorder's own reports every 0.2 s make sure some
    # status is recorded even when the player's status publisher matches late
    pl = player(small_bag, "mode:=lossless", "topics:=['/camera/color/image_raw', '/camera/pose']", "wait_for_subscribers:=1",
                "subscribers_on_all_topics:=true", "start_delay_s:=0.2", "startup_timeout_s:=30.0", env=env)
    pl_rc = pl.wait(timeout=60)
    pl_log = pl.stdout.read()
    rec_rc = rec.wait(timeout=30)
    rec_log = rec.stdout.read()
    logs = f"player (rc {pl_rc}):\n{pl_log}\nrecorder (rc {rec_rc}):\n{rec_log}"
    assert pl_rc == 0 and rec_rc == 0, logs
    want = images(small_bag)
    got = images(out)
    assert [s for s, _ in got] == [s for s, _ in want], f"header stamps are the bag timestamps\n{logs}"
    assert all(np.array_equal(a, b) for (_, a), (_, b) in zip(got, want))
    info = bag.bag_info(out)
    assert info.topics["/camera/pose"][1] == N and info.topics["/scim/status"][1] >= 1, f"{info.topics}\n{logs}"
    assert not bag.partial_path(out).exists()
    # the bag keeps the QoS its publishers offered: /scim/status is latched (a replay latches it again)
    meta = yaml.safe_load((out / "metadata.yaml").read_text())["rosbag2_bagfile_information"]
    qos = {t["topic_metadata"]["name"]: t["topic_metadata"]["offered_qos_profiles"][0]["durability"]
           for t in meta["topics_with_message_count"]}
    assert qos == {"/camera/color/image_raw": "volatile", "/camera/pose": "volatile",
                   "/scim/status": "transient_local"}, qos
    assert meta["ros_distro"] == "jazzy"
    # an independent reader sees the same messages at the same stamps
    mcap_reader = pytest.importorskip("mcap.reader")
    decoder = pytest.importorskip("mcap_ros2.decoder")
    with open(next(out.glob("*.mcap")), "rb") as f:
        got_mcap = [(m.log_time, msg.header.stamp.sec * 10**9 + msg.header.stamp.nanosec) for _s, c, m, msg in
                    mcap_reader.make_reader(f, decoder_factories=[decoder.DecoderFactory()]).iter_decoded_messages(
                        topics=["/camera/color/image_raw"])]
    assert [a for a, _ in got_mcap] == [b for _, b in got_mcap] == [s for s, _ in want]


@pytest.mark.slow
def test_stop_after_n_messages_and_sigint(small_bag: Path, tmp_path: Path) -> None:
    rec = recorder(tmp_path / "n", f"topics:=['{IMG}']", "stop_after:=['/camera/color/image_raw:10']",
                   "stop_delay_s:=0.0", "stop_on_topic:=''", "storage:=sqlite3")
    wait_line(rec, "recording")
    pl = player(small_bag, "mode:=realtime", "rate:=2.0")
    assert rec.wait(timeout=60) == 0
    pl.wait(timeout=60)
    n = len(images(tmp_path / "n"))
    assert 10 <= n < N
    # SIGINT ends the recording cleanly: complete bag, exit 0
    rec = recorder(tmp_path / "i", f"topics:=['{IMG}']", "stop_on_topic:=''")
    wait_line(rec, "recording")
    pl = player(small_bag, "mode:=realtime", "rate:=1.0")
    time.sleep(4.0)
    rec.send_signal(signal.SIGINT)
    assert rec.wait(timeout=30) == 0
    pl.wait(timeout=60)
    got = images(tmp_path / "i")
    assert len(got) > 0 and [s for s, _ in got] == sorted(s for s, _ in got)


@pytest.mark.slow
def test_sigkill_mid_recording_is_marked_incomplete_and_recoverable(small_bag: Path, tmp_path: Path) -> None:
    out = tmp_path / "k"
    rec = recorder(out, f"topics:=['{IMG}']", "flush_period_s:=0.2", "stop_on_topic:=''")
    wait_line(rec, "recording")
    pl = player(small_bag, "mode:=realtime", "rate:=1.0")
    # kill once a good part of the bag was played and flushed
    part = bag.partial_path(out)
    t = time.monotonic()
    while time.monotonic() - t < 30:
        marker = part / bag.INCOMPLETE
        if marker.exists():
            import json

            try:
                if json.loads(marker.read_text())["flushed_messages"] >= 20:
                    break
            except (ValueError, KeyError):
                pass
        time.sleep(0.05)
    os.kill(rec.pid, signal.SIGKILL)
    rec.wait()
    pl.wait(timeout=60)
    assert not out.exists(), "a killed recording must not look like a bag"
    assert (part / bag.INCOMPLETE).exists()
    with pytest.raises(bag.IncompleteBagError):
        bag.bag_info(out)
    partial = images(out, allow_incomplete=True)
    assert len(partial) >= 20
    want = dict(images(small_bag))
    assert all(np.array_equal(a, want[s]) for s, a in partial)
    # `scim recover` makes it a complete bag that the seeking mcap reader (summary, index) and rosbags open
    mcap_reader = pytest.importorskip("mcap.reader")
    from mcap.exceptions import McapError

    with open(next(part.rglob("*.mcap")), "rb") as f, pytest.raises(McapError):
        mcap_reader.SeekingReader(f).get_summary()   # the partial file has no summary: a seeking reader fails
    from scim_ros.cli import recover

    assert recover.main([str(out)]) == 0
    assert not part.exists() and bag.bag_info(out).message_count == len(partial)
    with open(next(out.glob("*.mcap")), "rb") as f:
        summary = mcap_reader.make_reader(f).get_summary()
    assert summary is not None and summary.statistics.message_count == len(partial)
    assert recover.main([str(out)]) == 1   # nothing left to recover: a one-line error


def test_done_flags_on_the_stop_topic() -> None:
    """A Bool, any node's status JSON (``stage``, or the older ``state``) or the plain word."""
    from scim_ros.ros.nodes.recorder_node import is_done

    assert is_done(True) and not is_done(False)
    assert is_done('{"node": "discovery", "stage": "done"}') and is_done('{"node": "player", "state": "done"}')
    assert not is_done('{"node": "discovery", "stage": "clustering"}') and not is_done("[1, 2]")
    assert is_done(" Done ") and not is_done("running")


@pytest.mark.slow
def test_a_replay_records_in_the_bags_time(small_bag: Path, tmp_path: Path) -> None:
    """With ``use_sim_time`` (as the shipped replay graphs) headerless topics are stamped with the player's
    /clock: the recorded bag starts at the first frame and lasts exactly the trajectory."""
    out = tmp_path / "sim"
    env = own_domain()
    rec = recorder(out, f"topics:=['{IMG}', '/scim/status:std_msgs/msg/String']", "use_sim_time:=true",
                   "stop_delay_s:=0.5", "status_period_s:=0.2", env=env)
    wait_line(rec, "recording /camera/color/image_raw")
    pl = player(small_bag, "mode:=lossless", "topics:=['/camera/color/image_raw']", "wait_for_subscribers:=1",
                "start_delay_s:=0.2", "startup_timeout_s:=30.0", env=env)
    assert pl.wait(timeout=60) == 0, pl.stdout.read()
    assert rec.wait(timeout=30) == 0, rec.stdout.read()
    meta = yaml.safe_load((out / "metadata.yaml").read_text())["rosbag2_bagfile_information"]
    stamps = [s for s, _ in images(small_bag)]
    counts = {t["topic_metadata"]["name"]: t["message_count"] for t in meta["topics_with_message_count"]}
    assert counts["/scim/status"] >= 1 and counts["/camera/color/image_raw"] == N, counts
    assert meta["starting_time"]["nanoseconds_since_epoch"] == stamps[0] >= EPOCH_NS
    assert meta["duration"]["nanoseconds"] == stamps[-1] - stamps[0], meta["duration"]
