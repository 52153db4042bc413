"""What every node process shares: counters, a bounded queue, the ``/scim/status`` publisher,
callbacks that never take a node down and ``main()`` (init, spin, clean exit).

:class:`Counters` and :class:`BoundedQueue` import no ROS, so they are unit-tested without a graph."""

from __future__ import annotations

import collections
import json
import threading
import time
from collections.abc import Callable
from typing import Any

import numpy as np

from scim_ros.ros.qos import status_qos

STATUS_TOPIC = "/scim/status"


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

