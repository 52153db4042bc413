"""Bag player: publishes a bag's topics (raw CDR bytes, lossless) with ``/clock``.

Two modes:

* ``realtime``: messages go out at their bag time, scaled by ``rate``.
* ``lossless``: paced by the slowest downstream node. Each frame (the messages sharing a bag
  timestamp with a ``frame_topic`` message) is published only while fewer than ``max_in_flight``
  frames are waiting for their stamp to come back on every ``wait_for_topics`` topic (matched by
  header stamp); a frame not back after ``frame_timeout_s`` is counted as timed out and released.
  Offline processing thus drops no frame and runs as fast as the graph allows.

At the end it optionally calls ``/scim/finalize`` (std_srvs/Trigger), then publishes ``True`` on
``/scim/player/done`` (std_msgs/Bool, transient-local) and a JSON ``done`` event on ``/scim/status``,
and exits (``exit_on_done``) or stays.
"""

from __future__ import annotations

import importlib
import json
import sys
import threading
import time
from typing import Any

from rclpy.node import Node

from scim_ros.ros import runtime
from scim_ros.ros.params import declare
from scim_ros.ros.qos import latched_qos, make_qos
from scim_ros.ros.settings import node_settings

NODE_NAME = "player"
PARAMS = node_settings(NODE_NAME)


def message_class(typename: str) -> Any:
    """``sensor_msgs/msg/Image`` (or ``sensor_msgs/Image``) to the rclpy message class."""
    parts = typename.split("/")
    if len(parts) == 2:
        parts = [parts[0], "msg", parts[1]]
    if len(parts) != 3:
        raise ValueError(f"message type {typename!r} is not of the form pkg/msg/Name")
    try:
        return getattr(importlib.import_module(f"{parts[0]}.{parts[1]}"), parts[2])
    except (ImportError, AttributeError) as exc:
        raise ValueError(f"message type {typename!r} is not installed: {exc}") from exc


def split_topic_spec(spec: str) -> tuple[str, str | None]:
    """``/a:pkg/msg/T`` -> (``/a``, ``pkg/msg/T``); ``/a`` -> (``/a``, None)."""
    if ":" in spec:
        name, typ = spec.split(":", 1)
        return name.strip(), typ.strip() or None
    return spec.strip(), None


class Player:
    """The playback logic around one rclpy node (publishing happens on the caller's thread)."""

    def __init__(self, node: Any, cfg: dict[str, Any]) -> None:
        from std_msgs.msg import Bool, String

        from scim_ros.data import bag as bagmod

        self.node, self.cfg, self.log = node, cfg, node.get_logger()
        if not cfg["bag"]:
            raise ValueError("parameter 'bag' is empty: which bag should be played?")
        if cfg["mode"] not in ("lossless", "realtime"):
            raise ValueError(f"parameter 'mode' must be 'lossless' or 'realtime', not {cfg['mode']!r}")
        if float(cfg["rate"]) <= 0:
            raise ValueError(f"parameter 'rate' must be > 0, not {cfg['rate']}")
        self.info = bagmod.bag_info(cfg["bag"])
        topics = list(cfg["topics"]) or list(self.info.topics)
        unknown = [t for t in topics if t not in self.info.topics]
        if unknown:
            raise ValueError(f"bag {cfg['bag']} has no topic {unknown} (it has {sorted(self.info.topics)})")
        missing = [t for t in cfg["require_topics"] if self.info.topics.get(t, ("", 0))[1] == 0]
        if missing:   # fail in seconds, not after a frame timeout per frame
            raise ValueError(f"bag {cfg['bag']} has no messages on {missing}, which the graph needs "
                             f"(player.require_topics); it has {sorted(self.info.topics)}")
        self.total_frames = self.info.topics.get(cfg["frame_topic"], ("", 0))[1]
        if cfg["max_frames"] > 0:
            self.total_frames = min(self.total_frames, int(cfg["max_frames"]))
        qos = make_qos("reliable", int(cfg["qos_depth"]))
        self.pubs: dict[str, Any] = {}
        self.not_played: dict[str, str] = {}   # topic -> why (a type this install lacks, e.g. tf2_msgs)
        for t in topics:
            try:
                cls = message_class(self.info.topics[t][0])
            except ValueError as exc:
                if cfg["topics"]:   # asked for by name: an error
                    raise
                self.not_played[t] = str(exc)
                self.log.warning(f"not playing {t}: {exc}")
                continue
            # a topic recorded latched (/tf_static, a class table) is offered latched again, as ros2 bag play does
            self.pubs[t] = node.create_publisher(cls, t, latched_qos() if t in self.info.latched else qos)
        self.topics = list(self.pubs)
        self.clock_pub = None
        if cfg["publish_clock"]:
            from rosgraph_msgs.msg import Clock

            self.clock_pub = node.create_publisher(Clock, "/clock", 10)
            self._Clock = Clock
        latched = latched_qos()
        self.done_pub = node.create_publisher(Bool, cfg["done_topic"], latched)
        self.status_pub = node.create_publisher(String, cfg["status_topic"], latched)
        self._Bool, self._String = Bool, String
        self.done_pub.publish(Bool(data=False))

        self.stop = threading.Event()
        self.cv = threading.Condition()
        self.pending: dict[int, tuple[set[str], float]] = {}
        self.frames = self.acked = self.timeouts = self.late = self.messages = 0
        self.unacknowledged: set[str] = set()  # topics a reliable subscriber had not acknowledged in time
        self.t_start = time.monotonic()
        self.wait_topics: list[str] = []
        self._wait_specs = [split_topic_spec(s) for s in cfg["wait_for_topics"]] if cfg["mode"] == "lossless" else []
        self._echo_subs: list[Any] = []
        self.finished = False  # the latched status keeps the final summary once set
        self._status_timer = runtime.wall_timer(node, max(0.05, float(cfg["status_period_s"])), self._report)

    # -- acknowledgements
    def _subscribe_acks(self) -> None:

        qos = make_qos("reliable", max(10, int(self.cfg["max_in_flight"]) * 4))
        deadline = time.monotonic() + float(self.cfg["startup_timeout_s"])
        for name, typ in self._wait_specs:
            while typ is None and time.monotonic() < deadline and not self.stop.is_set():
                found = dict(self.node.get_topic_names_and_types()).get(name)
                if found:
                    typ = found[0]
                    break
                time.sleep(0.05)
            if typ is None:
                typ = "sensor_msgs/msg/Image"
                self.log.warning(f"type of {name} not discovered within startup_timeout_s; assuming {typ}")
            self._echo_subs.append(self.node.create_subscription(
                message_class(typ), name, lambda raw, n=name: self._on_ack(n, raw), qos, raw=True))
            self.wait_topics.append(name)

    def _on_ack(self, topic: str, raw: bytes) -> None:
        from scim_ros.data.bag import BagError, header_stamp_ns

        try:
            stamp = header_stamp_ns(raw)
        except BagError:
            return
        with self.cv:
            entry = self.pending.get(stamp)
            if entry is None:
                self.late += 1
                return
            entry[0].discard(topic)
            if not entry[0]:
                del self.pending[stamp]
                self.acked += 1
                self.cv.notify_all()

    def _expire(self, now: float) -> None:
        for stamp, (_left, t) in list(self.pending.items()):
            if now - t > float(self.cfg["frame_timeout_s"]):
                del self.pending[stamp]
                self.timeouts += 1
                self.log.warning(f"frame {stamp} not acknowledged on {sorted(_left)} within "
                                 f"{self.cfg['frame_timeout_s']} s (timeouts: {self.timeouts})")

    def _acquire(self, stamp: int) -> bool:
        """Wait for a free slot in the window, then register ``stamp`` as in flight."""
        if not self.wait_topics:
            return True
        with self.cv:
            while not self.stop.is_set():
                self._expire(time.monotonic())
                if len(self.pending) < max(1, int(self.cfg["max_in_flight"])):
                    self.pending[stamp] = (set(self.wait_topics), time.monotonic())
                    return True
                self.cv.wait(0.05)
        return False

    def _drain(self) -> None:
        with self.cv:
            while self.pending and not self.stop.is_set():
                self._expire(time.monotonic())
                self.cv.wait(0.05)

    # -- startup
    def _wait_for_graph(self) -> None:
        deadline = time.monotonic() + float(self.cfg["startup_timeout_s"])
        need = int(self.cfg["wait_for_subscribers"])
        fpub = self.pubs.get(self.cfg["frame_topic"])
        watched = list(self.pubs.values()) if self.cfg["subscribers_on_all_topics"] else [fpub] if fpub else []
        while not self.stop.is_set() and time.monotonic() < deadline:
            subs_ok = all(p.get_subscription_count() >= need for p in watched)
            acks_ok = all(self.node.count_publishers(t) > 0 for t in self.wait_topics)
            if subs_ok and acks_ok:
                break
            time.sleep(0.05)
        else:
            if not self.stop.is_set():
                self.log.warning("startup_timeout_s passed before subscribers/acknowledging publishers appeared; "
                                 "starting anyway")
        self.stop.wait(float(self.cfg["start_delay_s"]))

    def _wait_delivered(self, when: str) -> None:
        """Block until every reliable subscriber acknowledged every message so far (bounded, ends on a stop).

        Why: the player sees a subscriber before that subscriber has matched the player's writer; samples
        it gets meanwhile are resent from the history only while the writer lives. Waiting after the
        first frame (lossless mode) makes every later sample go to matched readers; waiting at the end
        keeps the writers alive until the last samples are delivered (a recorder once got 0 of 60 poses:
        it matched the pose writer after the player had exited)."""
        timeout = float(self.cfg["delivery_timeout_s"])
        if timeout <= 0:
            return
        t0 = time.monotonic()
        deadline = t0 + timeout
        for topic, pub in self.pubs.items():
            if not runtime.wait_acked([pub], deadline - time.monotonic(), self.stop) and not self.stop.is_set():
                self.unacknowledged.add(topic)
                self.log.warning(f"{when}: a subscriber of {topic} had not acknowledged every message after "
                                 f"delivery_timeout_s={timeout}")
        waited = time.monotonic() - t0
        if waited > 0.5:
            self.log.info(f"{when}: waited {waited:.1f} s until the subscribers acknowledged every message")

    # -- reporting
    def status(self, state: str) -> dict[str, Any]:
        dt = max(1e-9, time.monotonic() - self.t_start)
        # "stage" as every node's /scim/status (runtime.StatusPublisher) and "state"
        return {"node": self.node.get_name(), "stage": state, "state": state, "mode": self.cfg["mode"],
                "bag": str(self.cfg["bag"]), "frames": self.frames, "total_frames": self.total_frames, "acknowledged": self.acked,
                "in_flight": len(self.pending), "timeouts": self.timeouts, "messages": self.messages,
                "unacknowledged": sorted(self.unacknowledged), "not_played": sorted(self.not_played),
                "fps": round(self.frames / dt, 3), "seconds": round(dt, 3)}

    def _publish_status(self, state: str) -> None:
        try:
            self.status_pub.publish(self._String(data=json.dumps(self.status(state))))
        except Exception:  # noqa: S110 - the context may be shutting down
            pass

    def _report(self) -> None:
        if not self.stop.is_set() and not self.finished:
            self._publish_status("playing")

    # -- playback
    def _groups(self) -> Any:
        from scim_ros.data.bag import read_raw

        group: list[tuple[str, int, bytes]] = []
        for topic, _typ, stamp, data in read_raw(self.cfg["bag"], self.topics):
            if group and stamp != group[0][1]:
                yield group
                group = []
            group.append((topic, stamp, data))
        if group:
            yield group

    def run(self) -> dict[str, Any]:
        from builtin_interfaces.msg import Time

        from scim_ros.data.bag import header_stamp_ns

        self._subscribe_acks()
        self._wait_for_graph()
        self.t_start = time.monotonic()
        realtime = self.cfg["mode"] == "realtime"
        rate = float(self.cfg["rate"])
        ftopic = self.cfg["frame_topic"]
        t0_bag: int | None = None
        max_frames = int(self.cfg["max_frames"])
        if not self.stop.is_set():  # stopped while waiting for the graph: nothing is played
            self.log.info(f"playing {self.cfg['bag']} ({self.total_frames} frames, {self.cfg['mode']}"
                          + (f" x{rate}" if realtime else f", waiting for {self.wait_topics or 'nothing'}") + ")")
        for group in self._groups():
            if self.stop.is_set():
                break
            stamp = group[0][1]
            frame = [m for m in group if m[0] == ftopic]
            if frame and max_frames and self.frames >= max_frames:
                break
            if realtime:
                if t0_bag is None:
                    t0_bag, t0_wall = stamp, time.monotonic()
                target = t0_wall + (stamp - t0_bag) / 1e9 / rate
                while not self.stop.is_set():
                    dt = target - time.monotonic()
                    if dt <= 0:
                        break
                    time.sleep(min(dt, 0.05))
            elif frame:
                if not self._acquire(header_stamp_ns(frame[0][2])):
                    break
            if self.clock_pub is not None:
                self.clock_pub.publish(self._Clock(clock=Time(sec=stamp // 1_000_000_000,
                                                              nanosec=stamp % 1_000_000_000)))
            for topic, _stamp, data in group:
                self.pubs[topic].publish(data)
                self.messages += 1
            if frame:
                self.frames += 1
                if self.frames == 1 and not realtime:  # realtime mode keeps the bag's timing instead
                    self._wait_delivered("first frame")
        if not self.stop.is_set():
            self._drain()
            self._wait_delivered("end of the bag")
        return self.status("interrupted" if self.stop.is_set() else "done")

    def finish(self, summary: dict[str, Any]) -> None:
        from std_srvs.srv import Trigger

        if self.cfg["call_finalize"] and not self.stop.is_set():
            cli = self.node.create_client(Trigger, self.cfg["finalize_service"])
            if not cli.wait_for_service(timeout_sec=float(self.cfg["startup_timeout_s"])):
                self.log.error(f"finalize service {self.cfg['finalize_service']} is not available")
                summary["finalize"] = "unavailable"
            else:
                fut = cli.call_async(Trigger.Request())
                t_end = time.monotonic() + float(self.cfg["finalize_timeout_s"])
                while not fut.done() and time.monotonic() < t_end and not self.stop.is_set():
                    time.sleep(0.02)
                res = fut.result() if fut.done() else None
                summary["finalize"] = ("ok" if res.success else "failed: " + res.message) if res else "timeout"
                self.log.info(f"finalize: {summary['finalize']}")
        summary["stage"] = summary["state"] = "interrupted" if self.stop.is_set() else "done"
        self.finished = True
        self.status_pub.publish(self._String(data=json.dumps(summary)))
        self.done_pub.publish(self._Bool(data=True))
        self.log.info(f"{summary['state']}: {summary['frames']} frames in {summary['seconds']} s "
                      f"({summary['fps']} frames/s), timeouts {summary['timeouts']}")


class PlayerNode(Node):
    """The player process's node: plays the bag in a worker thread, so the executor (the acknowledgements, the
    finalize call) keeps spinning on the main thread; then sets ``done`` (:func:`runtime.run_node` exits)."""

    def __init__(self, **node_kwargs: Any) -> None:
        super().__init__(NODE_NAME, **node_kwargs)
        self.cfg = declare(self, PARAMS)
        self.player = Player(self, self.cfg)
        self.done = threading.Event()
        self.exit_code = 0
        self.worker = threading.Thread(target=self._play, name="player", daemon=True)
        self.worker.start()

    def _play(self) -> None:
        stop = self.player.stop
        try:
            self.player.finish(self.player.run())
            if not stop.is_set():  # serve the done flag for a while, or until stopped
                stop.wait(float(self.cfg["done_linger_s"]) if self.cfg["exit_on_done"] else None)
        except Exception as exc:  # a clear one-line reason for the launcher's log
            if not stop.is_set():
                self.get_logger().error(f"player failed: {exc}")
                self.exit_code = 1
        finally:
            self.done.set()

    def close(self) -> None:
        """Stop playing (the messages sent so far stay sent) and wait for the worker."""
        self.player.stop.set()
        self.worker.join(timeout=runtime.JOIN_TIMEOUT_S)


def main(args: list[str] | None = None) -> int:
    return runtime.run_node(PlayerNode, args)


if __name__ == "__main__":
    sys.exit(main())
