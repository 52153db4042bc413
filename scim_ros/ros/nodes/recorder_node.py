"""Bag recorder: raw subscriptions to chosen topics, written crash-safe to a rosbag2.

Messages go through a bounded queue to a writer thread (:class:`scim_ros.data.bag.RecordingWriter`),
which flushes every ``flush_period_s``: a recorder killed with SIGKILL leaves ``<bag>.partial``,
recoverable up to the last flush. SIGINT/SIGTERM, shutdown, ``stop_on_topic`` (the player's done
flag), ``stop_after`` (``topic:N`` message counts) or ``max_duration_s`` end the recording cleanly:
the queue is drained, the bag finalised and the node exits 0, so a launch marked with this node as
its end ends there.

Bag timestamps: the header stamp for messages that start with a ``std_msgs/Header``
(``timestamp: header``), else the node's clock (sim time when ``use_sim_time`` is set and the
player publishes ``/clock``).
"""

from __future__ import annotations

import json
import queue
import sys
import threading
import time
from typing import Any

from rclpy.node import Node

from scim_ros.data.bag import default_qos
from scim_ros.ros import runtime
from scim_ros.ros.nodes.player_node import message_class, split_topic_spec
from scim_ros.ros.params import declare
from scim_ros.ros.qos import make_qos, status_qos
from scim_ros.ros.settings import node_settings

NODE_NAME = "recorder"
PARAMS = node_settings(NODE_NAME)

_INTERNAL = {"/rosout", "/parameter_events"}


def is_done(data: Any) -> bool:
    """Whether a ``stop_on_topic`` message says done: a Bool true, a status JSON whose ``stage`` (every
    node's /scim/status) or ``state`` (older player / recorder reports) is ``done``, or the word itself."""
    if isinstance(data, bool):
        return data
    try:
        obj = json.loads(data)
    except (TypeError, ValueError):
        return str(data).strip().lower() == "done"
    return isinstance(obj, dict) and "done" in (obj.get("stage"), obj.get("state"))


class Recorder:
    def __init__(self, node: Any, cfg: dict[str, Any]) -> None:
        from std_msgs.msg import String

        from scim_ros.data.bag import RecordingWriter

        self.node, self.cfg, self.log = node, cfg, node.get_logger()
        if not cfg["bag"]:
            raise ValueError("parameter 'bag' is empty: where should the recording go?")
        if cfg["timestamp"] not in ("header", "receive"):
            raise ValueError(f"parameter 'timestamp' must be 'header' or 'receive', not {cfg['timestamp']!r}")
        self.wanted: dict[str, str | None] = dict(split_topic_spec(s) for s in cfg["topics"])
        if not self.wanted and not cfg["all_topics"]:
            raise ValueError("no topics to record: set 'topics' (or all_topics: true)")
        self.stop_after: dict[str, int] = {}
        for spec in cfg["stop_after"]:
            name, _, n = str(spec).rpartition(":")
            if not name or not n.isdigit():
                raise ValueError(f"stop_after entry {spec!r} is not 'topic:N'")
            self.stop_after[name] = int(n)
        # the writer lives in its own thread (sqlite3 connections must stay in the thread that made them)
        self.writer = RecordingWriter(cfg["bag"], storage=cfg["storage"], force=bool(cfg["force"]), flush_every_s=0)
        self._opened = threading.Event()
        self.qos = make_qos("reliable", int(cfg["qos_depth"]))
        self.latched_qos = make_qos("reliable", int(cfg["qos_depth"]), "transient_local")
        self.added: set[str] = set()
        self._held: list[tuple[str, bytes]] = []
        self._held_lock = threading.Lock()
        self.q: queue.Queue = queue.Queue(maxsize=max(1, int(cfg["queue_size"])))
        self.subs: dict[str, Any] = {}
        self.types: dict[str, str] = {}
        self.counts: dict[str, int] = {}
        self.dropped = 0
        self.stop = threading.Event()
        self.stop_reason = ""
        self.error: BaseException | None = None
        self.t0 = time.monotonic()
        self._stop_at: float | None = None
        self._String = String
        # transient-local as the other /scim/status publishers: a subscriber asking for the last stages
        # (transient-local) would not match a volatile publisher and would never hear the recorder
        self.status_pub = node.create_publisher(String, cfg["status_topic"], status_qos())
        self._subscribe_known()
        self._disc_timer = runtime.wall_timer(node, max(0.05, float(cfg["discovery_period_s"])), self._discover)
        self._status_timer = runtime.wall_timer(node, max(0.1, float(cfg["status_period_s"])), self._report)
        self._stop_timer = runtime.wall_timer(node, 0.05, self._check_stop)
        self._stop_sub = None
        if cfg["stop_on_topic"]:
            latched = make_qos("reliable", 10, "transient_local" if cfg["stop_on_type"].endswith("Bool")
                                      else "volatile")
            self._stop_sub = node.create_subscription(message_class(cfg["stop_on_type"]), cfg["stop_on_topic"],
                                                      self._on_stop_msg, latched)
        self.thread = threading.Thread(target=self._write_loop, name="recorder-writer", daemon=True)
        self.thread.start()
        self._opened.wait()
        if self.error is not None:
            raise self.error

    # -- subscriptions
    def _subscribe(self, topic: str, typ: str) -> None:
        from scim_ros.data.bag import has_header

        cls = message_class(typ)
        self.types[topic] = typ
        self.counts.setdefault(topic, 0)
        header = self.cfg["timestamp"] == "header" and has_header(typ)
        # a latched publisher (transient-local) is subscribed to as such, so its last message is recorded too
        qos = self.latched_qos if self.offered_latched(topic) else self.qos
        self.subs[topic] = self.node.create_subscription(
            cls, topic, lambda raw, t=topic, h=header: self._on_msg(t, h, raw), qos, raw=True)
        self.log.info(f"recording {topic} [{typ}]")

    def offered_latched(self, topic: str) -> bool:
        """Whether every publisher of ``topic`` offers transient-local durability (as the bag will say)."""
        from rclpy.qos import DurabilityPolicy

        infos = self.node.get_publishers_info_by_topic(topic)
        return bool(infos) and all(i.qos_profile.durability == DurabilityPolicy.TRANSIENT_LOCAL for i in infos)

    def _subscribe_known(self) -> None:
        for topic, typ in self.wanted.items():
            if typ and topic not in self.subs:
                self._subscribe(topic, typ)

    def _discover(self) -> None:
        if self.stop.is_set():
            return
        graph = dict(self.node.get_topic_names_and_types())
        names = list(self.wanted) if self.wanted else [t for t in graph if t not in _INTERNAL
                                                         and t != self.cfg["status_topic"]]
        for topic in names:
            if topic in self.subs or topic not in graph:
                continue
            self._subscribe(topic, self.wanted.get(topic) or graph[topic][0])
        if self.wanted and all(t in self.subs for t in self.wanted):
            self._disc_timer.cancel()

    def _on_msg(self, topic: str, header: bool, raw: bytes) -> None:
        from scim_ros.data.bag import BagError, header_stamp_ns

        if self.stop.is_set() and self._stop_at is None:
            return
        stamp = None
        if header:
            try:
                stamp = header_stamp_ns(raw)
            except BagError:
                stamp = None
        if stamp is None:
            stamp = self.node.get_clock().now().nanoseconds
        with self._held_lock:
            if stamp <= 0:   # sim time before the first /clock: the bag's time is not known yet, hold it
                if len(self._held) < 1000:
                    self._held.append((topic, raw))
                else:
                    self.dropped += 1
                return
            held, self._held = self._held, []
        for h_topic, h_raw in held:   # stamped at the first time the recording learnt
            self._enqueue(h_topic, stamp, h_raw)
        self._enqueue(topic, stamp, raw)

    def flush_held(self) -> None:
        """Messages still waiting for the bag's time when the recording ends: stamped with the wall clock."""
        with self._held_lock:
            held, self._held = self._held, []
        for topic, raw in held:
            self._enqueue(topic, time.time_ns(), raw)

    def _enqueue(self, topic: str, stamp: int, raw: bytes) -> None:
        if topic not in self.added:   # the bag's topic keeps the QoS its publishers offer (known once one sent)
            self.added.add(topic)
            self.q.put(("add", topic, self.types[topic], int(self.offered_latched(topic)), b""))
        try:
            self.q.put(("msg", topic, self.types[topic], stamp, raw), timeout=float(self.cfg["queue_block_s"]))
        except queue.Full:
            self.dropped += 1
            if self.dropped in (1, 10, 100) or self.dropped % 1000 == 0:
                self.log.warning(f"queue full: {self.dropped} messages dropped so far")
            return
        self.counts[topic] += 1
        n = self.stop_after.get(topic)
        if n is not None and self.counts[topic] >= n:
            self.request_stop(f"{n} messages on {topic}")

    def _on_stop_msg(self, msg: Any) -> None:
        if is_done(msg.data):
            self.request_stop(f"done on {self.cfg['stop_on_topic']}")

    def request_stop(self, reason: str, delay: float | None = None) -> None:
        if self._stop_at is None and not self.stop.is_set():
            self.stop_reason = reason
            d = float(self.cfg["stop_delay_s"]) if delay is None else delay
            self._stop_at = time.monotonic() + d
            self.log.info(f"stopping in {d:.1f} s: {reason}")

    def _check_stop(self) -> None:
        now = time.monotonic()
        if float(self.cfg["max_duration_s"]) > 0 and now - self.t0 > float(self.cfg["max_duration_s"]):
            self.request_stop("max_duration_s", delay=0.0)
        if self._stop_at is not None and now >= self._stop_at:
            self.stop.set()

    # -- writing
    def _write_loop(self) -> None:
        period = float(self.cfg["flush_period_s"])
        last = time.monotonic()
        written: set[str] = set()
        try:
            self.writer.open()
        except BaseException as exc:
            self.error = exc
            self._opened.set()
            return
        self._opened.set()
        try:
            while True:
                try:
                    item = self.q.get(timeout=0.1)
                except queue.Empty:
                    item = None
                if item is not None:
                    if item[0] == "end":
                        for topic, typ in self.types.items():   # subscribed, never heard: still in the bag
                            if topic not in written:
                                self.writer.add_topic(topic, typ)
                        break
                    kind, topic, typ, stamp, raw = item
                    if kind == "add":   # ``stamp`` holds whether the publishers are latched
                        self.writer.add_topic(topic, typ, qos=default_qos(transient_local=bool(stamp)))
                        written.add(topic)
                    else:
                        self.writer.write_raw(topic, stamp, raw, typ)
                if period > 0 and time.monotonic() - last >= period:
                    self.writer.flush()
                    last = time.monotonic()
            self.writer.close()  # in this thread: sqlite3 objects may not change threads
        except BaseException as exc:  # a writer failure ends the recording, visibly; flushed data stays
            self.error = exc
            self.stop.set()
            try:
                self.writer.abort()
            except Exception:  # noqa: S110 - best effort, the partial folder is kept
                pass

    def _report(self) -> None:
        try:
            self.status_pub.publish(self._String(data=json.dumps(self.status("recording"))))
        except Exception:  # noqa: S110 - shutting down
            pass

    def status(self, state: str) -> dict[str, Any]:
        return {"node": self.node.get_name(), "stage": state, "state": state, "bag": str(self.cfg["bag"]),
                "messages": sum(self.counts.values()), "dropped": self.dropped, "topics": dict(self.counts),
                "seconds": round(time.monotonic() - self.t0, 3)}

    def close(self) -> None:
        """Stop receiving, drain the queue, finish the bag."""
        for sub in list(self.subs.values()):
            self.node.destroy_subscription(sub)
        self.subs.clear()
        if self.thread.is_alive():
            self.flush_held()
            self.q.put(("end", "", "", 0, b""))
            self.thread.join()
        if self.error is not None:
            raise RuntimeError(f"recording {self.cfg['bag']} failed: {self.error}") from self.error
        path = self.writer.path
        self.log.info(f"wrote {path}: {self.writer.message_count} messages ({self.dropped} dropped)"
                      + (f", stopped: {self.stop_reason}" if self.stop_reason else ""))


class RecorderNode(Node):
    """The recorder process's node: ``done`` when the recording ends by itself (``stop_on_topic``,
    ``stop_after``, ``max_duration_s``, a writer failure); :meth:`close` finishes the bag in every case."""

    def __init__(self, **node_kwargs: Any) -> None:
        super().__init__(NODE_NAME, **node_kwargs)
        self.recorder = Recorder(self, declare(self, PARAMS))
        self.done = self.recorder.stop
        self.exit_code = 0

    def close(self) -> None:
        """Stop receiving, write what is queued and finalise the bag (exit code 1 when that fails)."""
        rec = self.recorder
        rec.stop_reason = rec.stop_reason or runtime.STOP.reason or "shutdown"
        rec.stop.set()
        try:
            rec.close()
        except Exception as exc:
            self.get_logger().error(f"recorder failed: {exc}")
            self.exit_code = 1


def main(args: list[str] | None = None) -> int:
    return runtime.run_node(RecorderNode, args)


if __name__ == "__main__":
    sys.exit(main())
